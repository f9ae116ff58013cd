"""Lens distortion, and undistortion by resampling each image into a pinhole image.

Why resample the image rather than keep per-pixel distorted rays: the trainer, the visual hull,
the evaluation and the bake all speak one camera model, the pinhole (``camera_rays``). Turning
every distorted image into a pinhole image once, at load time, keeps it that way. Resampling
needs only the *forward* model (undistorted -> distorted normalised coordinates), evaluated at
each output pixel, so there is no iterative inversion and no error from one: the only error is the
bilinear interpolation of the source image (docs/training.md#data-formats has the measurement).

The models are the ones nerfstudio and Instant-NGP write into ``transforms.json``:

- ``OPENCV`` (Brown-Conrady): with r² = x² + y², d = 1 + k1 r² + k2 r⁴ + k3 r⁶ + k4 r⁸,
  x_d = x d + 2 p1 x y + p2 (r² + 2 x²), y_d = y d + 2 p2 x y + p1 (r² + 2 y²). k4 as an r⁸ term
  is nerfstudio's reading (OpenCV's own k4 is a rational term that these files never carry).
- ``OPENCV_FISHEYE`` (equidistant): θ = atan(r), θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸),
  (x_d, y_d) = (θ_d / r) (x, y).

Coordinates: x, y are normalised image coordinates, (u - cx) / fx and (v - cy) / fy, with u, v in
pixels from the image's top-left corner and pixel centres at +0.5 (the convention of
``camera_rays``); v, and so y, grows downwards here, which the models do not care about.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np

OPENCV = "OPENCV"
OPENCV_FISHEYE = "OPENCV_FISHEYE"
#: How far the output focal length may be scaled up to keep every output pixel inside the source.
MAX_ZOOM = 4.0


@dataclass(frozen=True)
class Distortion:
    """One lens's distortion coefficients (dimensionless, on normalised coordinates)."""

    model: str = OPENCV  # OPENCV or OPENCV_FISHEYE
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __str__(self) -> str:
        coef = " ".join(f"{f.name}={getattr(self, f.name):g}" for f in fields(self)
                        if f.name != "model" and getattr(self, f.name))
        return f"{self.model} {coef or '(no distortion)'}"

    @property
    def is_identity(self) -> bool:
        return all(getattr(self, f.name) == 0.0 for f in fields(self) if f.name != "model")

    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised coordinates -> the distorted ones where the lens puts them."""
        r2 = x * x + y * y
        if self.model == OPENCV_FISHEYE:
            r = np.sqrt(r2)
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1 + t2 * (self.k1 + t2 * (self.k2 + t2 * (self.k3 + t2 * self.k4))))
            scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
            return x * scale, y * scale
        d = 1 + r2 * (self.k1 + r2 * (self.k2 + r2 * (self.k3 + r2 * self.k4)))
        xd = x * d + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * d + 2 * self.p2 * x * y + self.p1 * (r2 + 2 * y * y)
        return xd, yd

    def radial_is_monotone(self, r_max: float, samples: int = 512) -> bool:
        """Whether the radial map grows over [0, r_max]: past its turning point the polynomial
        folds the image over itself and no longer describes a lens."""
        r = np.linspace(0.0, r_max, samples)
        rd, _ = Distortion(self.model, self.k1, self.k2, self.k3, self.k4).distort(r, np.zeros_like(r))
        return bool(np.all(np.diff(rd) > 0))


def _source_pixels(dist: Distortion, fx: float, fy: float, cx: float, cy: float, zoom: float,
                   u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where in the distorted source image the output pinhole pixel (u, v) (focal ``zoom`` x the
    source's, same principal point) looks."""
    xd, yd = dist.distort((u - cx) / (fx * zoom), (v - cy) / (fy * zoom))
    return fx * xd + cx, fy * yd + cy


def _border(w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres along the image's four edges (where a monotone lens map reaches furthest)."""
    us, vs = np.arange(w) + 0.5, np.arange(h) + 0.5
    u = np.concatenate([us, us, np.full(h, 0.5), np.full(h, w - 0.5)])
    v = np.concatenate([np.full(w, 0.5), np.full(w, h - 0.5), vs, vs])
    return u, v


def pinhole_zoom(dist: Distortion, fx: float, fy: float, cx: float, cy: float, w: int, h: int) -> float:
    """The smallest focal scale >= 1 at which every pixel of the output pinhole image samples the
    source inside its frame. 1 for barrel distortion (it keeps the source's focal length and drops
    the periphery the pinhole cannot show); above 1 for pincushion, which would otherwise reach
    past the source's edges. ValueError where the model folds over inside the image or even
    MAX_ZOOM is not enough."""
    bu, bv = _border(w, h)

    def inside(zoom: float) -> bool:
        su, sv = _source_pixels(dist, fx, fy, cx, cy, zoom, bu, bv)
        return bool(np.all((su >= 0) & (su <= w) & (sv >= 0) & (sv <= h)))

    lo, hi = 1.0, MAX_ZOOM
    if not inside(hi):
        raise ValueError(f"even a pinhole image zoomed {MAX_ZOOM:g}x reaches outside the distorted image")
    if not inside(lo):
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if inside(mid) else (mid, hi)
        lo = hi
    r_max = float(np.hypot(max(cx, w - cx) / (fx * lo), max(cy, h - cy) / (fy * lo)))
    if not dist.radial_is_monotone(r_max):
        raise ValueError(f"the radial distortion folds over inside the image (normalised radius <= {r_max:.3g}); "
                         "the coefficients do not describe this lens")
    return lo


@lru_cache(maxsize=2)  # a capture has one lens, or a few; a map is 4 x W x H indices and weights
def undistortion_map(dist: Distortion, fx: float, fy: float, cx: float, cy: float, w: int, h: int
                     ) -> tuple[np.ndarray, np.ndarray, float]:
    """For each output pinhole pixel, the four source pixels it interpolates (flat indices, (4,
    H*W)) and their bilinear weights, and the focal scale of the output (:func:`pinhole_zoom`).
    Sampling is edge-clamped: within half a pixel of the border the edge pixel is repeated."""
    zoom = pinhole_zoom(dist, fx, fy, cx, cy, w, h)
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    su, sv = _source_pixels(dist, fx, fy, cx, cy, zoom, u.ravel(), v.ravel())
    x, y = np.clip(su - 0.5, 0.0, w - 1.0), np.clip(sv - 0.5, 0.0, h - 1.0)  # pixel-centre coordinates
    x0, y0 = np.minimum(np.floor(x), max(w - 2, 0)).astype(np.int64), np.minimum(np.floor(y), max(h - 2, 0)).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = x - x0, y - y0
    index = np.stack([y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1])
    weight = np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay]).astype(np.float32)
    return index, weight, zoom


def undistort(img: np.ndarray, dist: Distortion, fx: float, fy: float, cx: float, cy: float
              ) -> tuple[np.ndarray, float, float]:
    """The pinhole image (same size and principal point) that the distorted ``img`` (H, W, C)
    float32 shows, and its focal lengths fx, fy in pixels: bilinear resampling through
    :func:`undistortion_map`."""
    h, w = img.shape[:2]
    index, weight, zoom = undistortion_map(dist, fx, fy, cx, cy, w, h)
    flat = img.reshape(h * w, -1)
    out = sum(flat[index[k]] * weight[k][:, None] for k in range(4))
    return out.reshape(img.shape).astype(np.float32), fx * zoom, fy * zoom
