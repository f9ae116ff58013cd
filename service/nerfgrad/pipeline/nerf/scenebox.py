"""The scene box: the axis-aligned region of the world that a scene is trained, baked and served in.

Units are the data's world units: those of the poses' translations in ``transform_matrix``
(NeRF-synthetic: Blender units; nerfstudio / Instant-NGP: whatever the capture's reconstruction
was scaled to). Where the data does not give a box, it is the cameras' common view
(:func:`common_view`): the part of space that at least 90% of the cameras see in frame.

The cameras here are pinholes in the OpenGL convention of ``camera_rays``: c2w maps camera to
world, the camera looks down its -z axis, +y is up in the image; intrinsics are fx, fy, cx, cy in
pixels with pixel centres at +0.5, for an image w x h.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SceneBox:
    """An axis-aligned box, world units; ``source`` says where it came from (for the report)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    source: str

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"a box is three finite lows and three finite highs, not {self.lo} / {self.hi}")
        if not (hi > lo).all():
            raise ValueError(f"a box needs lo < hi on every axis, not lo={list(self.lo)} hi={list(self.hi)}")

    @staticmethod
    def cube(half: float, source: str) -> "SceneBox":
        """[-half, half]^3, the trainer's ``--box`` convention."""
        return SceneBox((-half,) * 3, (half,) * 3, source)

    @staticmethod
    def parse(text: str, source: str = "--box") -> "SceneBox":
        """``"H"`` (the cube [-H, H]^3) or ``"x0,y0,z0,x1,y1,z1"`` (lows, then highs)."""
        try:
            vals = [float(t) for t in text.replace(" ", "").split(",")]
        except ValueError:
            raise ValueError(f"{source} {text!r}: expected H or x0,y0,z0,x1,y1,z1 (world units)") from None
        if len(vals) == 1 and vals[0] > 0:
            return SceneBox.cube(vals[0], source)
        if len(vals) == 6:
            return SceneBox(tuple(vals[:3]), tuple(vals[3:]), source)  # type: ignore[arg-type]
        raise ValueError(f"{source} {text!r}: expected H > 0 or x0,y0,z0,x1,y1,z1 (world units)")

    @property
    def centre(self) -> tuple[float, float, float]:
        return tuple(0.5 * (a + b) for a, b in zip(self.lo, self.hi))  # type: ignore[return-value]

    @property
    def size(self) -> tuple[float, float, float]:
        return tuple(b - a for a, b in zip(self.lo, self.hi))  # type: ignore[return-value]

    def clip(self, other: "SceneBox") -> "SceneBox":
        """This box cut to ``other`` (e.g. the fit cut to Instant-NGP's aabb_scale extent)."""
        lo = tuple(max(a, b) for a, b in zip(self.lo, other.lo))
        hi = tuple(min(a, b) for a, b in zip(self.hi, other.hi))
        return SceneBox(lo, hi, f"{self.source}, cut to {other.source}")  # type: ignore[arg-type]

    def to_dict(self) -> dict:
        return {"lo": list(self.lo), "hi": list(self.hi), "units": "world units of the poses", "source": self.source}


def in_frame(points: np.ndarray, c2w: np.ndarray, intrinsics: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(N_cameras, N_points) bool: the point projects inside camera i's frame, in front of it."""
    out = np.zeros((c2w.shape[0], points.shape[0]), dtype=bool)
    for i in range(c2w.shape[0]):
        rot, t = c2w[i, :3, :3], c2w[i, :3, 3]
        pc = (points - t) @ rot  # world -> camera: R^T (p - t)
        z = -pc[:, 2]
        front = z > 1e-9
        zs = np.where(front, z, 1.0)
        fx, fy, cx, cy = intrinsics[i]
        u = fx * pc[:, 0] / zs + cx
        v = -fy * pc[:, 1] / zs + cy
        w, h = sizes[i]
        out[i] = front & (u >= 0) & (u <= w) & (v >= 0) & (v <= h)
    return out


def cameras_seeing(box: SceneBox, c2w: np.ndarray, intrinsics: np.ndarray, sizes: np.ndarray,
                   samples: int = 9) -> int:
    """How many cameras see some of ``box`` (a samples^3 lattice over it, corners included)."""
    axes = [np.linspace(box.lo[a], box.hi[a], samples) for a in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return int(in_frame(pts, c2w, intrinsics, sizes).any(axis=1).sum())


def focus_point(c2w: np.ndarray) -> np.ndarray | None:
    """The point nearest every optical axis in the least-squares sense; None where the axes are
    (nearly) parallel, as in a forward-facing capture."""
    eye = np.eye(3)
    a, b = np.zeros((3, 3)), np.zeros(3)
    for m in c2w:
        f = -m[:3, 2] / np.linalg.norm(m[:3, 2])
        p = eye - np.outer(f, f)
        a += p
        b += p @ m[:3, 3]
    if np.linalg.cond(a) > 1e6:
        return None
    return np.linalg.solve(a, b)


def common_view(c2w: np.ndarray, intrinsics: np.ndarray, sizes: np.ndarray, min_fraction: float = 0.9,
                res: int = 48) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The box around the space that at least ``min_fraction`` of the cameras see in frame.

    Why 90% and not all: one stray camera (a frame that looks past the subject) must not shrink the
    box to nothing; on the NeRF-synthetic Lego cameras 90% gives about [-1.6, 1.6]^2 x [-1.8, 1.4],
    against the format's conventional [-1.5, 1.5]^3 (all cameras: [-1.5, 1.5]^3).

    Searched on a res^3 lattice over a cube about the cameras' focus point (:func:`focus_point`;
    for parallel axes, a point one camera spread ahead of the cameras) whose half-width is the
    median camera distance from it, so nothing beyond the cameras is searched. The result spans
    the kept lattice points, padded by one lattice step. ValueError where no point reaches
    ``min_fraction``.
    """
    centres = c2w[:, :3, 3]
    focus = focus_point(c2w)
    if focus is None:
        spread = float(np.linalg.norm(centres - centres.mean(0), axis=1).max()) or 1.0
        ahead = -c2w[:, :3, 2].mean(0)
        focus = centres.mean(0) + ahead / (np.linalg.norm(ahead) or 1.0) * spread
    half = float(np.median(np.linalg.norm(centres - focus, axis=1)))
    if not math.isfinite(half) or half <= 0:
        raise ValueError("the cameras all sit at one point")
    t = (np.arange(res) + 0.5) / res * 2 - 1
    grid = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3) * half + focus
    seen = in_frame(grid, c2w, intrinsics, sizes).mean(axis=0)
    kept = grid[seen >= min_fraction]
    if kept.shape[0] == 0:
        raise ValueError(f"no point within {half:.3g} world units of the cameras' focus is seen by "
                         f"{min_fraction:.0%} of the {c2w.shape[0]} cameras")
    cell = 2 * half / res
    return tuple((kept.min(0) - cell).tolist()), tuple((kept.max(0) + cell).tolist())
