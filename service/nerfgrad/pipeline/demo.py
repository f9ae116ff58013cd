"""A small synthetic scene built in seconds through the real pipeline: for tests, benchmarks and
trying the server before a NeRF-derived scene exists.

A randomly initialised (seeded) NeRF provides the frozen trunk, a head is trained on it with the
real :func:`~nerfgrad.pipeline.training.train_head` against exact analytic ground truth (two
spheres and a box), the logit calibration is fitted with the real
:func:`~nerfgrad.model.head.fit_affine`, and the result goes through the one
:func:`~nerfgrad.scene.write_scene`. Nothing here is mocked; the scene is just small and its
trunk has not seen images. This is a producer: serving code never imports it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from nerfgrad.groundtruth import AnalyticTruth, Box, Sphere
from nerfgrad.pipeline.training import accuracy, train_head
from nerfgrad.model.config import HeadTrainConfig, Normalisation
from nerfgrad.model.head import HeadConfig, LogitCalibration, fit_affine
from nerfgrad.model.nerf import NeRF, NerfConfig
from nerfgrad.scene import DistanceSettings, write_scene

#: The demo obstacles, world units, all inside the default [-1.5, 1.5]^3 box.
DEMO_TRUTH = AnalyticTruth([Sphere((0.5, 0.0, 0.0), 0.4), Sphere((-0.6, 0.5, 0.3), 0.3),
                            Box((0.0, -0.6, -0.4), (0.5, 0.2, 0.3))])


def build_demo_scene(scenes_dir: str | Path, name: str = "demo", *, seed: int = 0, epochs: int = 6,
                     width: int = 64, pos_freqs: int = 4, head: HeadConfig = HeadConfig(radius_width=8, add_hidden=(64, 64)),
                     bisection_steps: int = 16, threads: int = 1, progress: bool = False) -> Path:
    """Train and write the demo scene; returns its directory. ~3 s on one core at the defaults.

    ``pos_freqs`` is lower than a real NeRF's 10: an untrained trunk with high frequencies gives
    a needlessly rough field, and the point here is a smooth, checkable one.
    """
    torch.manual_seed(seed)
    nerf = NeRF(NerfConfig(width=width, pos_freqs=pos_freqs))
    norm = Normalisation()
    cfg = HeadTrainConfig(k=2, head=head, batches_per_epoch=100, epochs=epochs, lr=3e-3, lr_final=3e-4,
                          seed=seed, threads=threads)
    net, summary = train_head(nerf, DEMO_TRUTH, norm, cfg, progress=progress, desc=f"demo head {name}")
    # the paper's logit distance, calibrated at mid-range on fresh samples
    rng = np.random.default_rng(seed + 1)
    x = torch.from_numpy(norm.to_world(rng.uniform(-1, 1, size=(20000, 3)))).float()
    r_cal = 0.5 * norm.scale * (cfg.r_min + cfg.r_max)
    with torch.no_grad():
        logits = net(x, torch.full((len(x),), r_cal))
    scale, offset = fit_affine(logits, torch.from_numpy(DEMO_TRUTH.signed_distance(x.numpy())))
    cal = LogitCalibration(radius=r_cal, scale=scale, offset=offset)
    metrics = {"accuracy": accuracy(net, DEMO_TRUTH, norm, cfg, n=20000), "train_wall_s": summary["wall_s"]}
    return write_scene(scenes_dir, name, net, cfg, norm, DistanceSettings("bisection", cal, bisection_steps),
                       units="demo units (a synthetic scene, no images)",
                       provenance={"source": "nerfgrad.pipeline.demo: random NeRF trunk, analytic spheres and a box",
                                   "seed": seed},
                       metrics=metrics)
