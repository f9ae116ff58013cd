"""``nerfgrad demo-scene``: the synthetic demo scene of :mod:`nerfgrad.pipeline.demo`, written to a
scenes directory (to try ``nerfgrad serve`` before a NeRF-derived scene exists)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from nerfgrad.commands.flags import parse, scenes_dir
from nerfgrad.settings import check, setting


@dataclass(kw_only=True)
class DemoCommand:
    """``nerfgrad demo-scene``'s flags."""

    scenes: Path | None = scenes_dir()
    name: str = setting("demo", metavar="NAME", help="the scene's name (its subdirectory)")
    seed: int = setting(0, help="seed of the random NeRF trunk, head training and the calibration samples")
    epochs: int = setting(6, help="head training epochs, 100 batches each")

    def __post_init__(self) -> None:
        check(self)


def main_demo_scene(argv: list[str] | None = None) -> None:
    """`nerfgrad demo-scene`: write the synthetic demo scene (e.g. to try `nerfgrad serve`)."""
    a, _ = parse(DemoCommand, argv, prog="nerfgrad demo-scene", description=main_demo_scene.__doc__)
    from nerfgrad.pipeline.demo import build_demo_scene
    from nerfgrad.scene import default_scenes_dir

    out = build_demo_scene(a.scenes or default_scenes_dir(), a.name, seed=a.seed, epochs=a.epochs, progress=True)
    print(out)
