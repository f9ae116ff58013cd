"""The capture's sight lines as a training signal: space a camera saw a point through is empty.

A capture without masks gives the photometric loss no reason to clear the space between a camera
and what it sees. A haze there renders the same pixels as long as what lies behind shows through
it, and it is cheaper for the colours: the phone floor's build 2 kept 44% of the box's free space
above density 2 at the cameras' eye level, where they look across the box at the hall's walls
(docs/captures.md), and the bake served it as an opaque block.

Structure from motion proves where that space is: the segment from a registered camera to a
sparse point it observed crosses only free space (the self-check's carved share measures it;
:mod:`nerfgrad.evidence`). This module turns the training share of those segments (every point but
the held-out fifth, :func:`nerfgrad.evidence.held_out`) into a loss: the mean optical depth of a
sight line inside the box, estimated each step from density samples along them, as
depth-supervised NeRF's free-space term (Deng et al. 2022) and Urban Radiance Fields' empty-space
loss (Rematas et al. 2022) do with depth. Why density samples and not rendered rays: the lines
are known, so one trilinear lookup a sample is the whole cost (16,384 a step against the million
samples of a step's 4,096 rays), and their ends are not pixels.

Each line stops ``STOP_CELLS`` density cells short of its point: trilinear interpolation reads a
surface's value one cell away, and a point is known only to within its position uncertainty
(at most 0.01 world units by :data:`nerfgrad.evidence.POINT_SIGMA_SHARE`), so nearer than that the
loss would erode the surface the point lies on. Only the part of a line inside the box is used:
beyond it is the outer volume's, which is never baked or served.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

#: a sight line stops this many density cells (at the table's full resolution) short of its point
STOP_CELLS = 2.0
#: density samples along the sight lines a step
SAMPLES = 16384


class SightLines:
    """Segments known to be empty, clipped to the box: (L,) starts, unit directions and the
    in-box parameter range [t0, t1] along each, world units of the training frame."""

    def __init__(self, segments: np.ndarray, lo: tuple[float, ...], hi: tuple[float, ...], stop: float) -> None:
        c, p = segments[:, 0].astype(np.float64), segments[:, 1].astype(np.float64)
        length = np.linalg.norm(p - c, axis=1)
        u = (p - c) / np.maximum(length, 1e-12)[:, None]
        lo_, hi_ = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):  # slab test; a line parallel to a face divides by 0
            inv = 1.0 / u
            a, b = (lo_ - c) * inv, (hi_ - c) * inv
        near = np.nanmax(np.where(np.isnan(a), -np.inf, np.minimum(a, b)), axis=1)
        far = np.nanmin(np.where(np.isnan(b), np.inf, np.maximum(a, b)), axis=1)
        t0, t1 = np.maximum(near, 0.0), np.minimum(far, length - stop)
        keep = t1 > t0
        self.lines = int(len(segments))
        self.c = torch.as_tensor(c[keep], dtype=torch.float32)
        self.u = torch.as_tensor(u[keep], dtype=torch.float32)
        self.t0 = torch.as_tensor(t0[keep], dtype=torch.float32)
        self.span = torch.as_tensor((t1 - t0)[keep], dtype=torch.float32)
        # lines are drawn in proportion to their in-box length, so samples are uniform over the carved length
        self.cdf = torch.cumsum(self.span.double(), 0)
        self.mean_span = float(self.span.mean()) if len(self.span) else 0.0

    @staticmethod
    def from_capture(data: str | Path, lo: tuple[float, ...], hi: tuple[float, ...], cell: float,
                     held: bool = False) -> "SightLines | None":
        """The training share of the capture's sight lines (``held``: the held-out share, which
        only judges), or None where the data has no sparse model (a masked or synthetic data set).
        A capture that proves nothing raises CaptureError (the build has refused it before
        training)."""
        from nerfgrad.evidence import find_sparse, read_capture, sight_lines

        root = Path(data) if Path(data).is_dir() else Path(data).parent
        if find_sparse(root) is None:
            return None
        return SightLines(sight_lines(read_capture(data), held=held), lo, hi, STOP_CELLS * cell)

    def __len__(self) -> int:
        return int(self.span.numel())

    def to(self, dev: torch.device) -> "SightLines":
        for k in ("c", "u", "t0", "span", "cdf"):
            setattr(self, k, getattr(self, k).to(dev))
        return self

    def sample(self, n: int, gen: torch.Generator) -> torch.Tensor:
        """(n, 3) points uniform over the lines' in-box length."""
        dev = self.c.device
        r = torch.rand(n, generator=gen, dtype=torch.float64).to(dev) * self.cdf[-1]
        i = torch.searchsorted(self.cdf, r).clamp_max(len(self) - 1)
        s = torch.rand(n, generator=gen).to(dev)
        return self.c[i] + (self.t0[i] + s * self.span[i])[:, None] * self.u[i]

    def loss(self, density, n: int, gen: torch.Generator) -> torch.Tensor:
        """The mean optical depth (dimensionless) of a training sight line inside the box, from ``n``
        density samples: the lines' mean in-box length times the mean density on them."""
        return self.mean_span * density(self.sample(n, gen)).mean()

    def summary(self) -> dict:
        return {"lines": self.lines, "lines_in_box": len(self), "mean_in_box_length": self.mean_span}
