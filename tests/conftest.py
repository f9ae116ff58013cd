"""Shared fixtures: one small scene artifact built through the real pipeline, once per session.

Until the Lego scene ships, the tests serve :mod:`nerfgrad.pipeline.demo`'s scene: a seeded random NeRF
trunk (width 64), a head trained for a few seconds with the real ``train_head`` on analytic
spheres and a box, the real logit calibration, the real ``write_scene`` and ``load_scene``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from nerfgrad.pipeline.demo import build_demo_scene
from nerfgrad.engine import Engine
from nerfgrad.scene import Scene, load_scene

SCENE = "spheres"


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """No tests collected (pytest's exit status 5) is a failure here, not a pass."""
    if exitstatus == pytest.ExitCode.NO_TESTS_COLLECTED:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(scope="session", autouse=True)
def _one_thread() -> None:
    # 2 shared cores; one torch thread keeps the suite from fighting itself (and the NeRF job)
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def scenes_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scenes directory holding one trained scene, ``spheres`` (20 bisection steps, so finite
    differences of the distance resolve its gradient)."""
    d = tmp_path_factory.mktemp("scenes")
    build_demo_scene(d, SCENE, seed=0, epochs=6, bisection_steps=20, threads=1)
    return d


@pytest.fixture(scope="session")
def scene(scenes_dir: Path) -> Scene:
    return load_scene(scenes_dir, SCENE)


@pytest.fixture(scope="session")
def engine(scene: Scene) -> Engine:
    return Engine(scene)


@pytest.fixture()
def scene_copy(scenes_dir: Path, tmp_path: Path) -> Path:
    """A private, writable copy of the scene's directory (for tests that break it); returns the
    scenes directory that holds it."""
    shutil.copytree(scenes_dir / SCENE, tmp_path / SCENE)
    return tmp_path
