"""A 3D Gaussian Splatting PLY as a density: reading it, the rules that clean it, and its bake.

Why a splat can stand in for the NeRF: the pipeline reads a scene's density in one place only,
the bake (``nerfgrad.pipeline.bake``: the density on a res^3 grid, thresholded into obstacle
cells for the ground truth). A splat *is* a density, a sum of Gaussians, so ``nerfgrad build NAME
--splat FILE.ply`` bakes that sum instead of a NeRF's, and everything after the bake (ground
truth, the head on the seeded random trunk, calibration, the Lipschitz bound, the planning check,
the report) runs as for any grid-NeRF scene.

**The layout read** (the Inria code's, which nerfstudio's ``ns-export gaussian-splat``, gsplat and
most viewers write): one ``vertex`` element with ``x y z``, ``opacity`` (a logit),
``scale_0..2`` (natural logs of the standard deviations along the Gaussian's own axes) and
``rot_0..3`` (a quaternion, w first, not necessarily of unit length); ``nx ny nz``,
``f_dc_*`` and ``f_rest_*`` (colour) may be there and are not used. plyfile reads it (binary or
ASCII); a file it cannot read, a missing property, a NaN or inf, zero Gaussians, a quaternion of
length 0, or more than :data:`MAX_GAUSSIANS` are :class:`SplatError` (one line, exit 2).

**The density**, world units^-1 (docs/splats.md says why each choice)::

    sigma(x) = scale * sum_i opacity_i * exp(-1/2 (x - mu_i)^T Sigma_i^-1 (x - mu_i))
    Sigma_i = R_i diag(s_i)^2 R_i^T,  scale = 1 / (sqrt(2 pi) * t),  t = half a bake cell

Each Gaussian counts within :data:`CUTOFF` standard deviations (a Mahalanobis radius) and no
further; a kd-tree over the centres (:class:`scipy.spatial.cKDTree`, one per size class) finds the
Gaussians within reach of a point, so no point ever sums over all of them.

**The bake** samples sigma at cell centres with every axis thinner than the thickness floor t
widened to t, the peak kept: a surface 3DGS fits is a sheet of flat Gaussians far thinner than a
bake cell, which would otherwise fall between the centres. The scale makes a Gaussian at the
floor, crossed through its centre along its thin axis, as opaque as its opacity (3DGS's alpha,
for small alphas), so the density is in a NeRF's units (optical depth per world unit); and the
threshold is :data:`COVERAGE_THRESHOLD` times the scale: an obstacle is where the opacity-weighted
Gaussians sum to one half.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from nerfgrad.pipeline.bake import BakeConfig, BakedDensity, axes3, bound_of
from nerfgrad.pipeline.nerf.frames import DatasetError
from nerfgrad.pipeline.nerf.scenebox import SceneBox

#: More Gaussians than this are refused before any is read: the bake holds about 200 bytes a
#: Gaussian (centre, precision, amplitude, a kd-tree), so 2*10^7 is about 4 GB; real captures
#: have 10^5 .. 6*10^6.
MAX_GAUSSIANS = 20_000_000
#: the properties every Gaussian needs (the Inria layout's names)
REQUIRED = ("x", "y", "z", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
#: a Gaussian counts within this many standard deviations (Mahalanobis radius) of its centre:
#: beyond, it adds less than exp(-4.5) = 1.1% of its peak
CUTOFF = 3.0
#: quaternions shorter than this are "of length 0" (their rotation is undefined)
MIN_QUATERNION = 1e-12


class SplatError(DatasetError):
    """A PLY that is not a splat the build can read: one line naming the file and the field."""


@dataclass
class Gaussians:
    """Activated Gaussians, world units: centres (N, 3), standard deviations along their own axes
    (N, 3), rotations (N, 3, 3) whose columns are those axes, opacities in (0, 1) (N,)."""

    means: np.ndarray
    scales: np.ndarray
    rotations: np.ndarray
    opacity: np.ndarray

    def __len__(self) -> int:
        return len(self.means)

    def subset(self, keep: np.ndarray) -> Gaussians:
        return Gaussians(self.means[keep], self.scales[keep], self.rotations[keep], self.opacity[keep])

    def covariances(self) -> np.ndarray:
        """(N, 3, 3): R diag(s^2) R^T."""
        return np.einsum("nij,nj,nkj->nik", self.rotations, self.scales ** 2, self.rotations)


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of unit quaternions (N, 4), w first (the 3DGS convention)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def read_splat(path: str | Path, limit: int | None = None) -> Gaussians:
    """The activated Gaussians of a 3DGS PLY: opacity = sigmoid(logit), s = exp(log scale), the
    quaternion normalised. Raises :class:`SplatError` naming the file and the field."""
    from plyfile import PlyData

    path = Path(path)
    limit = MAX_GAUSSIANS if limit is None else limit
    if not path.is_file():
        raise SplatError(f"{path}: no such file (--splat takes a 3D Gaussian Splatting .ply)")
    try:
        # memory-mapped where the file is binary: the count is known before any row is read
        ply = PlyData.read(str(path), mmap="r")
    except Exception as e:
        raise SplatError(f"{path}: not a readable PLY file ({' '.join(str(e).split()) or type(e).__name__})") from None
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise SplatError(f"{path}: no 'vertex' element (found {names or 'none'}): not a Gaussian splat")
    el = ply["vertex"]
    n = int(el.count)
    if n == 0:
        raise SplatError(f"{path}: vertex: zero Gaussians")
    if n > limit:
        raise SplatError(f"{path}: vertex: {n:,} Gaussians, more than this build takes ({limit:,}); "
                         "prune the splat first")
    have = {p.name for p in el.properties}
    missing = [p for p in REQUIRED if p not in have]
    if missing:
        raise SplatError(f"{path}: vertex: missing properties {', '.join(missing)} (a 3DGS PLY has x y z, opacity, "
                         "scale_0..2, rot_0..3)")
    cols = {}
    for p in REQUIRED:
        a = np.asarray(el[p], dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(a))
        if len(bad):
            raise SplatError(f"{path}: vertex[{int(bad[0])}].{p} is {a[bad[0]]} ({len(bad)} rows not finite)")
        cols[p] = a
    q = np.stack([cols[f"rot_{i}"] for i in range(4)], -1)
    qn = np.linalg.norm(q, axis=-1)
    zero = np.flatnonzero(qn < MIN_QUATERNION)
    if len(zero):
        raise SplatError(f"{path}: vertex[{int(zero[0])}].rot_0..3 is a quaternion of length 0 ({len(zero)} rows)")
    log_s = np.stack([cols[f"scale_{i}"] for i in range(3)], -1)
    if (log_s > 80).any():  # exp overflows float64 beyond ~709; no real scene has a Gaussian of e^80 units
        r = int(np.flatnonzero((log_s > 80).any(-1))[0])
        raise SplatError(f"{path}: vertex[{r}].scale_*: log scale {log_s[r].max():g} is not a size")
    means = np.stack([cols["x"], cols["y"], cols["z"]], -1)
    opacity = 1.0 / (1.0 + np.exp(-np.clip(cols["opacity"], -60, 60)))
    return Gaussians(means, np.exp(log_s), quaternion_matrices(q / qn[:, None]), opacity)


# --- the frame: nerfstudio's dataparser transform -------------------------------------------------

@dataclass(frozen=True)
class Frame:
    """How the PLY's coordinates map to the served ones: x_served = R^T (x_ply / scale - t), the
    inverse of nerfstudio's x_train = scale * (R x + t); ``name`` and ``units`` for scene.json."""

    rotation: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    name: str = "the PLY's own frame"
    units: str = "the PLY's units"

    def apply(self, g: Gaussians) -> Gaussians:
        r, t = np.asarray(self.rotation), np.asarray(self.translation)
        if np.allclose(r, np.eye(3)) and not t.any() and self.scale == 1.0:
            return g
        means = (g.means / self.scale - t) @ r  # row vectors: R^T x is x @ R
        return Gaussians(means, g.scales / self.scale, np.einsum("ji,njk->nik", r, g.rotations), g.opacity)

    def to_dict(self) -> dict:
        return asdict(self)


def dataparser_frame(path: str | Path) -> Frame:
    """The frame of nerfstudio's ``dataparser_transforms.json`` (``transform``: 3x4 [R | t],
    ``scale``): the splat served in the capture's own frame and units."""
    path = Path(path)
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SplatError(f"{path}: not a readable dataparser_transforms.json ({e})") from None
    try:
        m = np.asarray(meta["transform"], dtype=np.float64)
        scale = float(meta["scale"])
    except (KeyError, TypeError, ValueError):
        raise SplatError(f"{path}: expected 'transform' (3x4 numbers) and 'scale' (a number)") from None
    if m.shape == (4, 4):
        m = m[:3]
    if m.shape != (3, 4) or not np.isfinite(m).all():
        raise SplatError(f"{path}: transform must be 3x4 finite numbers, not shape {m.shape}")
    if not (math.isfinite(scale) and scale > 0):
        raise SplatError(f"{path}: scale must be a positive number, not {meta['scale']!r}")
    r = m[:, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > 1e-4:
        raise SplatError(f"{path}: transform's 3x3 part is not a rotation")
    return Frame(tuple(map(tuple, r.tolist())), tuple(m[:, 3].tolist()), scale,  # type: ignore[arg-type]
                 "the capture's frame (nerfstudio's dataparser transform undone)",
                 "the capture's units (those of its transforms.json poses)")


# --- the rules: floaters, background, the box ---------------------------------------------------

@dataclass(frozen=True)
class SplatRules:
    """What is dropped before the bake, and why (docs/splats.md); each count goes in the report."""

    #: floaters: Gaussians fainter than this opacity are dropped (real captures leave haze of
    #: low-opacity Gaussians in free space; a surface is made of opaque ones)
    opacity_floor: float = 0.1
    #: huge Gaussians (background, sky, a blur over a whole wall) are dropped when their largest
    #: standard deviation exceeds this share of the box's longest edge
    size_cap: float = 0.02
    #: the box when not given: per axis, the ``box_percentile``-th and (100 - it)-th percentiles of
    #: the centres, grown by ``box_margin`` of the extent on each side (background Gaussians far
    #: beyond the scene, up to that share of all, do not stretch it)
    box_percentile: float = 1.0
    box_margin: float = 0.05

    def to_dict(self) -> dict:
        return asdict(self)


def splat_box(g: Gaussians, rules: SplatRules) -> SceneBox:
    """The box of the splat's own centres (the rule of :class:`SplatRules`): percentiles, so that
    far-off background Gaussians do not stretch it."""
    lo = np.percentile(g.means, rules.box_percentile, axis=0)
    hi = np.percentile(g.means, 100.0 - rules.box_percentile, axis=0)
    pad = rules.box_margin * np.maximum(hi - lo, 1e-6)
    return SceneBox(tuple((lo - pad).tolist()), tuple((hi + pad).tolist()),  # type: ignore[arg-type]
                    f"the splat's centres, per axis from their {rules.box_percentile:g} to "
                    f"{100 - rules.box_percentile:g} percentile, grown by {rules.box_margin:.0%} of that on each side")


@dataclass
class Cleaned:
    """The Gaussians the bake uses, the box, and what each rule dropped."""

    gaussians: Gaussians
    box: SceneBox
    rules: SplatRules
    counts: dict[str, int] = field(default_factory=dict)


def clean(g: Gaussians, rules: SplatRules, box: SceneBox | None) -> Cleaned:
    """Drop floaters (opacity floor), Gaussians whose centre lies outside the box, then huge ones
    (size cap); the box is ``box`` or :func:`splat_box`."""
    box = box or splat_box(g, rules)
    lo, hi = np.asarray(box.lo), np.asarray(box.hi)
    faint = g.opacity < rules.opacity_floor
    outside = ~faint & ~((g.means >= lo) & (g.means <= hi)).all(-1)
    cap = rules.size_cap * float((hi - lo).max())
    huge = ~faint & ~outside & (g.scales.max(-1) > cap)
    keep = ~(faint | outside | huge)
    counts = {"read": len(g), "below the opacity floor": int(faint.sum()), "centre outside the box": int(outside.sum()),
              "larger than the size cap": int(huge.sum()), "kept": int(keep.sum())}
    if not keep.any():
        raise SplatError(f"no Gaussian is left after the rules ({counts}); lower --opacity-floor, raise "
                         "--size-cap or give --box")
    return Cleaned(g.subset(keep), box, rules, counts)


# --- the density ----------------------------------------------------------------------------------

class SplatDensity:
    """sigma(x) of the module docstring, evaluated through kd-trees over the centres.

    ``min_sigma`` (world units) widens every axis thinner than it to it, the peak kept: 0 gives
    the density itself; the bake passes its thickness floor (half a cell), so that a sheet of
    flat Gaussians thinner than a cell cannot fall between the cell centres it is sampled at. The
    Gaussians are grouped by their cutoff radius (powers of 2), one kd-tree each, so a point is
    matched only with Gaussians whose own reach covers it."""

    def __init__(self, g: Gaussians, scale: float, min_sigma: float = 0.0, cutoff: float = CUTOFF) -> None:
        s = np.maximum(g.scales, max(min_sigma, 1e-9))  # a Gaussian of size 0 (exp of a huge negative log) has no axes
        self.amp = scale * g.opacity
        # Sigma^-1 = R diag(1/s^2) R^T
        self.prec = np.einsum("nij,nj,nkj->nik", g.rotations, 1.0 / (s * s), g.rotations)
        self.means = g.means
        self.cutoff = cutoff
        radius = cutoff * s.max(-1)  # the largest axis bounds the Mahalanobis ball
        r0 = float(radius.min())
        cls = np.floor(np.log2(radius / r0)).astype(np.int64)
        self.classes: list[tuple[float, np.ndarray, cKDTree]] = []  # (radius, Gaussian indices, their tree)
        for c in np.unique(cls):
            idx = np.flatnonzero(cls == c)
            self.classes.append((float(radius[idx].max()), idx, cKDTree(self.means[idx])))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(M,) density at points x (M, 3), world units^-1."""
        x = np.asarray(x, dtype=np.float64)
        out = np.zeros(len(x))
        if len(x) == 0:
            return out
        tx = cKDTree(x)
        for r, idx, tree in self.classes:
            pairs = tx.sparse_distance_matrix(tree, r, output_type="ndarray")
            if len(pairs) == 0:
                continue
            i, j = pairs["i"], idx[pairs["j"]]
            d = x[i] - self.means[j]
            q = np.einsum("ni,nij,nj->n", d, self.prec[j], d)
            w = np.where(q <= self.cutoff ** 2, self.amp[j] * np.exp(-0.5 * q), 0.0)
            out += np.bincount(i, weights=w, minlength=len(x))
        return out


def thickness_floor(cfg: BakeConfig) -> float:
    """The thinnest a Gaussian is sampled at by the bake: half a cell (:class:`SplatDensity`)."""
    return 0.5 * cfg.cell()


def density_scale(cfg: BakeConfig) -> float:
    """1 / (sqrt(2 pi) * the thickness floor): a Gaussian at the floor, crossed along its thin axis
    through its centre, has optical depth equal to its opacity (3DGS's alpha, for small alphas)."""
    return 1.0 / (math.sqrt(2.0 * math.pi) * thickness_floor(cfg))


#: a point is an obstacle where the opacity-weighted Gaussians sum to at least this (a pixel
#: 3DGS renders half opaque); the density threshold is this times the scale
COVERAGE_THRESHOLD = 0.5


def bake_splat(g: Gaussians, cfg: BakeConfig, chunk: int = 400_000, progress: bool = True) -> BakedDensity:
    """sigma (:class:`SplatDensity` at the bake's scale and thickness floor) at the centres of
    cfg.res^3 cells over [lo, hi]^3, evaluated only at cells within reach of some Gaussian
    (everything else is 0 by the cutoff); cells at density >= cfg.floor are stored, as
    :func:`~nerfgrad.pipeline.bake.bake_density` does."""
    from scipy.ndimage import binary_dilation

    t0 = time.time()
    res, cell, lo = cfg.res, cfg.cells3(), axes3(cfg.lo)  # per axis: the grid spans the data box
    if res > 2 ** 10:
        raise ValueError(f"res={res}: flat cell indices must fit uint32 (res <= 1024)")
    dens = SplatDensity(g, density_scale(cfg), min_sigma=thickness_floor(cfg))
    # candidate cells: those within a class's radius (in whole cells, a cube) of one of its centres
    near = np.zeros((res,) * 3, dtype=bool)
    for r, idx, _ in dens.classes:
        # a centre beyond the grid marks its nearest edge cell: the dilation still covers its reach
        ijk = np.clip(np.floor((g.means[idx] - lo) / cell).astype(np.int64), 0, res - 1)
        mark = np.zeros_like(near)
        mark[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
        near |= binary_dilation(mark, structure=np.ones((3, 3, 3), bool), iterations=int(math.ceil(r / cell.min())) + 1)
    flat = np.flatnonzero(near.reshape(-1))
    del near
    cells_out, sig_out = [], []
    bar = tqdm(total=len(flat), desc=f"splat bake {res}^3", disable=not progress, mininterval=5, ncols=100,
               unit="cell", unit_scale=True)
    for c0 in range(0, len(flat), chunk):
        f = flat[c0:c0 + chunk]
        ijk = np.stack(np.unravel_index(f, (res,) * 3), -1)
        s = dens(lo + (ijk + 0.5) * cell)
        keep = s >= cfg.floor
        cells_out.append(f[keep].astype(np.uint32))
        sig_out.append(s[keep].astype(np.float32))
        bar.update(len(f))
    bar.close()
    cells = np.concatenate(cells_out) if cells_out else np.zeros(0, np.uint32)
    # float16 as bake_density stores it (a fresh bake and a reloaded one threshold identically),
    # capped below float16's largest finite value, far above any threshold
    sigma = (np.minimum(np.concatenate(sig_out), 65000.0).astype(np.float16).astype(np.float32) if sig_out
             else np.zeros(0, np.float32))
    return BakedDensity(res=res, lo=bound_of(cfg.lo), hi=bound_of(cfg.hi), floor=cfg.floor, cells=cells, sigma=sigma,
                        evaluated=int(len(flat)), wall_s=round(time.time() - t0, 1),
                        exterior_occupied=cfg.exterior_occupied)


# --- cameras beside the PLY -------------------------------------------------------------------------

#: files beside the PLY whose cameras give the unseen rule, in the order tried
CAMERA_FILES = ("transforms.json", "transforms_train.json", "cameras.json")


@dataclass
class Cameras:
    """Pinhole cameras for :func:`~nerfgrad.pipeline.bake.observed_cells`: OpenGL camera-to-world
    (V, 4, 4), intrinsics (V, 4: fx, fy, cx, cy) in pixels of one h x w frame, and the file."""

    c2w: np.ndarray
    k: np.ndarray
    h: int
    w: int
    source: str

    def spread(self, n: int) -> Cameras:
        """At most ``n`` of the cameras, evenly spaced through the file's order (a capture's
        neighbours in time see nearly the same): the unseen rule's cost is per camera."""
        if len(self.c2w) <= n:
            return self
        sel = np.unique(np.linspace(0, len(self.c2w) - 1, n).round().astype(int))
        return Cameras(self.c2w[sel], self.k[sel], self.h, self.w, f"{self.source} ({len(sel)} of {len(self.c2w)})")


def read_cameras(path: Path) -> Cameras:
    """A nerfstudio / Instant-NGP / NeRF-synthetic transforms JSON (``frames`` with
    ``transform_matrix``, OpenGL, and ``fl_x``/``camera_angle_x``, ``w``, ``h``, ``cx``, ``cy``
    per frame or for all) or the Inria code's ``cameras.json`` (a list with ``position``,
    ``rotation`` (camera-to-world, OpenCV axes), ``fx``, ``fy``, ``width``, ``height``). Only the
    poses and intrinsics are read, never the images. Every view is rescaled to the first's size."""
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SplatError(f"{path}: not readable camera JSON ({e})") from None
    rows: list[tuple[np.ndarray, float, float, float, float, float, float]] = []  # c2w, fx, fy, cx, cy, w, h
    try:
        if isinstance(meta, list):  # Inria cameras.json
            flip = np.diag([1.0, -1.0, -1.0])  # OpenCV (x right, y down, looks down +z) to OpenGL
            for c in meta:
                m = np.eye(4)
                m[:3, :3] = np.asarray(c["rotation"], dtype=np.float64) @ flip
                m[:3, 3] = c["position"]
                w, h = float(c["width"]), float(c["height"])
                rows.append((m, float(c["fx"]), float(c["fy"]), 0.5 * w, 0.5 * h, w, h))
        else:
            frames = meta["frames"]
            for fr in frames:
                def get(k: str, d: object = None, fr: dict = fr) -> object:  # a frame's own value wins
                    return fr.get(k, meta.get(k, d))

                m = np.asarray(fr.get("transform_matrix", fr.get("transform")), dtype=np.float64)
                if m.shape == (3, 4):
                    m = np.vstack([m, [0, 0, 0, 1]])
                w, h = float(get("w", 800)), float(get("h", get("w", 800)))
                if get("fl_x") is not None:
                    fx = float(get("fl_x"))
                else:
                    fx = 0.5 * w / math.tan(0.5 * float(get("camera_angle_x")))
                fy = float(get("fl_y", fx))
                rows.append((m, fx, fy, float(get("cx", 0.5 * w)), float(get("cy", 0.5 * h)), w, h))
    except (KeyError, TypeError, ValueError) as e:
        raise SplatError(f"{path}: not a cameras file this build reads (expected frames with transform_matrix and "
                         f"a focal length, or Inria's cameras.json): {type(e).__name__} {e}") from None
    if not rows:
        raise SplatError(f"{path}: no cameras")
    c2w = np.stack([r[0] for r in rows])
    if c2w.shape[1:] != (4, 4) or not np.isfinite(c2w).all():
        raise SplatError(f"{path}: a camera pose is not 4x4 finite numbers")
    w0, h0 = rows[0][5], rows[0][6]
    k = np.array([[fx * w0 / w, fy * h0 / h, cx * w0 / w, cy * h0 / h] for _, fx, fy, cx, cy, w, h in rows])
    return Cameras(c2w, k, int(h0), int(w0), str(path))


def find_cameras(ply: Path, given: str | None) -> Cameras | None:
    """``--cameras FILE`` where given, else the first of :data:`CAMERA_FILES` beside the PLY, else None."""
    if given:
        return read_cameras(Path(given))
    for name in CAMERA_FILES:
        if (ply.parent / name).is_file():
            return read_cameras(ply.parent / name)
    return None
