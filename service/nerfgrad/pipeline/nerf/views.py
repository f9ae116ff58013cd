"""One split of a data set at one resolution (:class:`Views`), and the pinhole rays through its pixels.

The camera model everything downstream speaks: a pinhole in the OpenGL convention, c2w mapping
camera to world, the camera looking down its -z axis with +y up in the image; fx, fy, cx, cy in
pixels, measured from the image's top-left corner with pixel centres at +0.5.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from nerfgrad.pipeline.nerf.frames import DatasetError


@dataclass
class Views:
    """One split at one resolution: what the trainer, the evaluation and the bake read."""

    rgb: torch.Tensor  # (N, H, W, 3) float32 in [0,1]; composited on white where there is alpha
    alpha: torch.Tensor | None  # (N, H, W) float32 in [0,1], area-averaged coverage; None: the images have none
    c2w: torch.Tensor  # (N, 4, 4) float32 camera-to-world, OpenGL convention (camera looks down -z)
    intrinsics: torch.Tensor  # (N, 4) float64 fx, fy, cx, cy in pixels at this resolution
    names: list[str]  # each frame's file_path as the data writes it
    paths: list[Path] = field(default_factory=list)  # the image files read

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])

    @property
    def shared_pinhole(self) -> bool:
        """Every frame has one focal length, square pixels and the principal point at the centre."""
        h, w = self.hw
        k = self.intrinsics
        return bool((k == k[0]).all() and k[0, 0] == k[0, 1] and k[0, 2] == 0.5 * w and k[0, 3] == 0.5 * h)

    @property
    def focal(self) -> float:
        """The one focal length in pixels, for code that takes a single centred pinhole (``camera_rays``;
        the hull, the renderer and the bake take ``intrinsics``); DatasetError where frames differ or
        the principal point is off-centre."""
        if not self.shared_pinhole:
            raise DatasetError("these views have per-frame, non-square or off-centre intrinsics (fx, fy, cx, cy); "
                               "read Views.intrinsics and Views.rays() instead of one focal length")
        return float(self.intrinsics[0, 0])

    def rays(self) -> tuple[torch.Tensor, torch.Tensor]:
        """World-space ray origins and unit directions through every pixel centre, each (N, H, W, 3)."""
        h, w = self.hw
        k = self.intrinsics
        if bool((k == k[0]).all()):  # one camera: the same arithmetic as camera_rays, bit for bit
            fx, fy, cx, cy = (float(v) for v in k[0])
            return pinhole_rays(self.c2w, h, w, fx, fy, cx, cy)
        kf = k.float()
        return pinhole_rays(self.c2w, h, w, kf[:, 0], kf[:, 1], kf[:, 2], kf[:, 3])


def pinhole_rays(c2w: torch.Tensor, h: int, w: int, fx: float | torch.Tensor, fy: float | torch.Tensor,
                 cx: float | torch.Tensor, cy: float | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ray origins and unit directions through pixel centres, each (..., H, W, 3); fx, fy, cx, cy
    are pixels, each a number or one per camera ((N,) with c2w (N, 4, 4))."""
    j, i = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    per = [v.reshape(-1, 1, 1) if isinstance(v, torch.Tensor) else v for v in (fx, fy, cx, cy)]
    x = (i + 0.5 - per[2]) / per[0]
    y = -(j + 0.5 - per[3]) / per[1]
    x, y = torch.broadcast_tensors(x, y)
    dirs = torch.stack((x, y, -torch.ones_like(x)), dim=-1)
    rot = c2w[..., None, None, :3, :3]
    d = (rot @ dirs[..., None]).squeeze(-1)
    d = d / d.norm(dim=-1, keepdim=True)
    o = c2w[..., None, None, :3, 3].expand_as(d)
    return o, d


#: A camera as the renderer, the visual hull and the bake take it: one focal length in pixels (a
#: centred, square-pixel pinhole, NeRF-synthetic's camera) or fx, fy, cx, cy in pixels, one row
#: per view ((N, 4), e.g. ``Views.intrinsics``) or a single row ((4,)).
Camera = float | torch.Tensor


def intrinsics_of(camera: Camera, n: int, h: int, w: int) -> torch.Tensor:
    """(n, 4) float64 fx, fy, cx, cy per view from a :data:`Camera`; a focal length f becomes
    [f, f, w/2, h/2] in every row, the centred pinhole of ``camera_rays``."""
    if not isinstance(camera, torch.Tensor):
        return torch.tensor([[float(camera), float(camera), 0.5 * w, 0.5 * h]], dtype=torch.float64).expand(n, 4)
    k = camera.to(torch.float64).reshape(-1, 4)
    if k.shape[0] == 1:
        return k.expand(n, 4)
    if k.shape[0] != n:
        raise ValueError(f"intrinsics for {k.shape[0]} views, but there are {n}")
    return k


def image_coords(points: torch.Tensor, c2w: torch.Tensor, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(px, py, z) of world points (N, 3) in one pinhole view: continuous pixel coordinates from the
    image's top-left corner (pixel centres at +0.5, the convention of :func:`pinhole_rays`) and the
    depth along the optical axis (> 0 in front of the camera; px, py are meaningless elsewhere);
    ``k`` is that view's fx, fy, cx, cy in pixels, ``c2w`` its (4, 4) OpenGL camera-to-world pose."""
    fx, fy, cx, cy = (float(v) for v in k)
    w2c = torch.linalg.inv(c2w)
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = -pc[:, 2]
    zs = torch.where(z > 1e-6, z, torch.ones_like(z))
    return fx * pc[:, 0] / zs + cx, -fy * pc[:, 1] / zs + cy, z


def project(points: torch.Tensor, c2w: torch.Tensor, k: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Flat pixel index (N,) of world points in one pinhole view, -1 where a point is behind the
    camera or off-frame (:func:`image_coords`' conventions)."""
    px, py, z = image_coords(points, c2w, k)
    ix, iy = px.floor().long(), py.floor().long()
    ok = (z > 1e-6) & (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    return torch.where(ok, iy * w + ix, torch.full_like(ix, -1))


def camera_rays(c2w: torch.Tensor, h: int, w: int, focal: float) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space ray origins and unit directions through pixel centres of a centred square-pixel
    pinhole, each (..., H, W, 3)."""
    return pinhole_rays(c2w, h, w, focal, focal, 0.5 * w, 0.5 * h)


def area_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Mean over factor x factor blocks: the box filter that keeps sums, so coverage stays coverage."""
    if factor == 1:
        return img
    h, w = img.shape[:2]
    if h % factor or w % factor:
        raise ValueError(f"image {w}x{h} is not divisible by the downsampling factor {factor}")
    return img.reshape(h // factor, factor, w // factor, factor, *img.shape[2:]).mean(axis=(1, 3))
