"""The occupancy head's configuration dataclasses: the scene normalisation, the trained radius
range and the head's training configuration.

Why a module of their own: the scene artifact records both (scene.json's ``normalisation`` and the
training configuration in its provenance), so serving reads them; here serving imports them
without importing the trainer (docs/architecture.md: serving never imports a trainer).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from nerfgrad.model.head import HeadConfig


@dataclass(frozen=True)
class Normalisation:
    """world = centre + scale * u for u in [-1, 1]^3; one isotropic scale so distances map too."""

    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.5

    def to_world(self, u: np.ndarray) -> np.ndarray:
        return np.asarray(self.centre) + self.scale * u


@dataclass(frozen=True)
class HeadTrainConfig:
    """How one head is trained (nerfgrad.pipeline.training.train_head); recorded in scene.json."""

    k: int = 2
    head: HeadConfig = HeadConfig()
    r_min: float = 0.005  # normalised radius range, as in the paper
    r_max: float = 0.25
    batch_size: int = 1000
    batches_per_epoch: int = 100
    epochs: int = 30
    lr: float = 1e-3
    lr_final: float = 1e-4
    seed: int = 0
    threads: int = 2
    loss: str = "bce"  # "bce": the paper's occupancy head; "mse": the naive ESDF regression baseline
    encoding_sigma: float = 0.0  # world units; > 0 low-passes the trunk's encoding (Trunk.from_nerf); 0 = the paper
    pool: int = 0  # loss="mse" only: draw x from a fixed pool of this many ESDF samples (0: fresh x every batch)
    #: loss="bce" only: weight of a penalty on the served distance's slope above ``slope_limit``. Why:
    #: a client cache proves balls of radius (d - margin) / L, L the distance's Lipschitz bound, and a
    #: learned distance is steeper than a true one (slope 1). The slope of the level set lambda = 0 is
    #: |grad_x lambda| / (d lambda / d r); the penalty is relu(|grad_x lambda| - limit * d lambda / d r)
    #: over their sum (unitless, in [0, 1)), weighted by 4 p (1 - p) to act near the level set, on a
    #: quarter of each batch. 0: off, the paper's loss.
    slope_penalty: float = 0.0
    slope_limit: float = 1.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["head"] = self.head.to_dict()
        if not self.slope_penalty:  # off: the record (and a build ledger's key) as before the option
            d.pop("slope_penalty")
            d.pop("slope_limit")
        return d


@dataclass(frozen=True)
class RadiusRange:
    """The radius range the head was trained on: normalised (as in the paper) and in world units.

    One class for the scene artifact and the build's evaluation alike: occupancy queries must use
    radii inside ``world``, bisection distances are clamped to it, and distance errors are
    clipped to it. ``lo`` and ``hi`` are the world-unit ends.
    """

    normalised: tuple[float, float]
    world: tuple[float, float]

    @property
    def lo(self) -> float:
        return self.world[0]

    @property
    def hi(self) -> float:
        return self.world[1]

    @staticmethod
    def of(norm: Normalisation, cfg: HeadTrainConfig) -> "RadiusRange":
        """The range a head trained with ``cfg`` resolves in the world of ``norm``."""
        return RadiusRange((float(cfg.r_min), float(cfg.r_max)),
                           (float(cfg.r_min * norm.scale), float(cfg.r_max * norm.scale)))

    @staticmethod
    def from_world(lo: float, hi: float, scale: float) -> "RadiusRange":
        """The range whose world ends are ``lo``, ``hi`` in a world of normalisation ``scale``."""
        return RadiusRange((float(lo) / scale, float(hi) / scale), (float(lo), float(hi)))

    def to_dict(self) -> dict:
        return {"normalised": list(self.normalised), "world": list(self.world)}
