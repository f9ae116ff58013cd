"""The evidence a capture posed by COLMAP carries about its place: the triangulated sparse points,
their position uncertainty, the registered cameras and which camera saw which point, read into
the frame the scene is trained and served in.

Both the pipeline (the NeRF's free-space loss along the sight lines, the bake's threshold check)
and the evaluation (``nerfgrad eval-capture``, the build's self-check) read it, so it lives below
both, and so does the rule that splits it between them: a fifth of the points (by COLMAP id) is
held out of training, so that the self-check's carved share is judged on sight lines no build has
trained on (:func:`held_out`). A map judged against its own training data is always green.

Which sparse points count as evidence: those seen by at least 2 registered images whose position
uncertainty, estimated from their own track (:func:`position_sigma`), is at most
``POINT_SIGMA_SHARE`` x margin. Frames: the sparse model is in COLMAP's world frame; nerfstudio's
transforms.json poses are ``applied_transform`` times it (``ns-process-data`` writes it; absent,
the two frames are the same). World units are the poses'.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: where a capture's sparse model may be, in order: ns-process-data's layout, then COLMAP's own
SPARSE_DIRS = ("colmap/sparse/0", "sparse/0", "sparse", "colmap/sparse")
#: a kept point's position uncertainty is at most this share of the margin (and the lower bound's
#: margin is widened by as much, so that a kept point off its surface by that much cannot make a
#: correct map look false-free)
POINT_SIGMA_SHARE = 0.5
MIN_POINTS = 20  # sparse points seen by two views, fewer and the capture proves nothing
#: median reprojection error (pixels) of the sparse points in the transforms.json poses above which
#: the poses are not the ones the points were triangulated with
MAX_POSE_REPROJ_PX = 8.0
#: every HELD_OUT_EVERY-th sparse point (by COLMAP point id) is held out of training: its sight
#: lines judge the map (the self-check's carved share) and never shape it
HELD_OUT_EVERY = 5
#: a sight line ends this many of its point's position uncertainties short of the point: a far,
#: thinly triangulated point (a hall's wall seen from one side) claims no matter, but the space
#: between the camera and it is still empty
SIGHT_STOP_SIGMAS = 3.0


class CaptureError(ValueError):
    """A capture that proves nothing about its map (the message says why, in one line)."""


@dataclass
class Capture:
    """The evidence, in the served frame (world units): kept sparse points (P, 3) with their
    position uncertainty (P,), the registered cameras' centres (I, 3), and the observations
    (O, 2) as (camera index, point index)."""

    points: np.ndarray
    sigma: np.ndarray
    centres: np.ndarray
    observations: np.ndarray
    sparse_dir: Path
    stats: dict
    point_ids: np.ndarray  # (P,) COLMAP point3D ids, which :func:`held_out` splits by
    #: every point seen by two registered images, kept or not, as (S, 3), (S,), (S,) ids and (OS, 2)
    #: observations: what the sight lines run to (:func:`sight_lines`)
    seen: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def find_sparse(data: Path) -> Path | None:
    """The capture's sparse model directory (cameras.bin or cameras.txt in it), or None."""
    for rel in SPARSE_DIRS:
        d = data / rel
        if (d / "cameras.bin").is_file() or (d / "cameras.txt").is_file():
            return d
    return None


def _transforms(data: Path) -> tuple[dict, Path]:
    f = data / "transforms.json" if data.is_dir() else data
    try:
        return json.loads(f.read_text()), f
    except (OSError, ValueError) as e:
        raise CaptureError(f"{f}: cannot read the capture's transforms.json ({e})") from None


def _applied(meta: dict, where: Path) -> np.ndarray:
    """nerfstudio's applied_transform as (3, 4): its frame = A @ COLMAP's; identity where absent."""
    if "applied_transform" not in meta:
        return np.eye(4)[:3]
    try:
        a = np.asarray(meta["applied_transform"], dtype=np.float64)[:3]
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (3, 4) or not np.isfinite(a).all():
        raise CaptureError(f"{where}: applied_transform must be a 3x4 matrix of numbers")
    if np.linalg.det(a[:, :3]) <= 1e-12:
        raise CaptureError(f"{where}: applied_transform has a scale that is not positive "
                           f"(determinant {np.linalg.det(a[:, :3]):.3g}); the sparse points cannot be put in the "
                           "poses' frame")
    return a


def position_sigma(rays: np.ndarray, depth: np.ndarray, angle_sigma: float) -> float:
    """A triangulated point's position uncertainty (its covariance's largest standard deviation,
    world units of the rays' frame) to first order: each view's ray, unit ``rays`` (K, 3) at
    ``depth`` (K,), misses by depth x angle_sigma (radians) across itself, and the least-squares
    point's covariance is angle_sigma^2 (sum_k (I - r_k r_k^T) / depth_k^2)^-1. A point seen along
    nearly parallel rays has a long axis along them, and is not kept."""
    info = (np.eye(3)[None] - rays[:, :, None] * rays[:, None, :]) / (depth ** 2)[:, None, None]
    w = np.linalg.eigvalsh(info.sum(0))
    return float(angle_sigma / math.sqrt(max(w[0], 1e-300)))


def read_capture(data: str | Path, margin: float = 0.02) -> Capture:
    """The capture's evidence in the served frame (module doc); CaptureError for a bad capture."""
    data = Path(data)
    if not data.exists():
        raise CaptureError(f"{data}: not found")
    root = data if data.is_dir() else data.parent
    sparse = find_sparse(root)
    if sparse is None:
        raise CaptureError(f"{root}: no COLMAP sparse model (looked in {', '.join(SPARSE_DIRS)}); run COLMAP or "
                           "ns-process-data, which write colmap/sparse/0")
    meta, tf = _transforms(root)
    a = _applied(meta, tf)
    try:
        import pycolmap
    except ImportError:
        raise CaptureError("reading a COLMAP model needs pycolmap (pip install 'nerfgrad[pipeline]')") from None
    try:
        rec = pycolmap.Reconstruction(str(sparse))
    except Exception as e:  # noqa: BLE001 - pycolmap raises its own errors for damaged files
        raise CaptureError(f"{sparse}: not a readable COLMAP sparse model ({e})") from None
    ids = sorted(rec.reg_image_ids())
    if len(ids) < 2:
        raise CaptureError(f"{sparse}: {len(ids)} registered image(s); a capture needs at least 2 views with a "
                           "common view")
    where = {iid: k for k, iid in enumerate(ids)}
    scale = float(np.cbrt(np.linalg.det(a[:, :3])))
    centres = np.array([a[:, :3] @ rec.images[iid].projection_center() + a[:, 3] for iid in ids])
    pts, sig, obs, errs, pids = [], [], [], [], []
    s_pts, s_sig, s_ids, s_obs = [], [], [], []  # every two-view point, for the sight lines
    total = seen2 = 0
    for pid, p in sorted(rec.points3D.items()):
        total += 1
        el = [e.image_id for e in p.track.elements if e.image_id in where]
        if len(set(el)) < 2:
            continue
        seen2 += 1
        cams = np.array([rec.images[i].projection_center() for i in el])
        rays = p.xyz - cams
        depth = np.linalg.norm(rays, axis=1)
        rays /= np.maximum(depth[:, None], 1e-12)
        f = rec.images[el[0]].camera.mean_focal_length()
        err = max(float(p.error) if p.has_error() else 0.5, 0.5)
        sigma = scale * position_sigma(rays, depth, err / f)
        errs.append(err)
        js = len(s_pts)
        s_pts.append(a[:, :3] @ p.xyz + a[:, 3])
        s_sig.append(sigma)
        s_ids.append(int(pid))
        s_obs += [(where[i], js) for i in sorted(set(el))]
        if sigma > POINT_SIGMA_SHARE * margin:
            continue
        j = len(pts)
        pts.append(a[:, :3] @ p.xyz + a[:, 3])
        sig.append(sigma)
        pids.append(int(pid))
        obs += [(where[i], j) for i in sorted(set(el))]
    if seen2 < MIN_POINTS:
        raise CaptureError(f"{sparse}: {seen2} sparse points are seen by two or more registered images (at least "
                           f"{MIN_POINTS} needed): too few views with a common view")
    _check_poses(rec, ids, meta, tf, a)
    if len(pts) < MIN_POINTS:
        raise CaptureError(f"{sparse}: {len(pts)} of {seen2} sparse points are triangulated to within "
                           f"{POINT_SIGMA_SHARE * margin:g} world units (at least {MIN_POINTS} needed): too few views with "
                           "a common view, or too little baseline between them")
    return Capture(np.array(pts), np.array(sig), centres, np.array(obs, dtype=np.int64), sparse,
                   {"points_total": total, "points_two_views": seen2, "points_kept": len(pts),
                    "registered_images": len(ids), "observations": len(obs),
                    "median_reprojection_px": float(np.median(errs)) if errs else None,
                    "kept_sigma_median": float(np.median(sig)), "kept_sigma_max": float(np.max(sig)),
                    "rule": f"seen by >= 2 images, position uncertainty <= {POINT_SIGMA_SHARE * margin:g}",
                    "sight_line_points": len(s_pts), "sight_lines": len(s_obs),
                    "sight_line_rule": f"camera to every point seen by >= 2 images, ending {SIGHT_STOP_SIGMAS:g} "
                                       "position uncertainties short of it"},
                   np.array(pids, dtype=np.int64),
                   (np.array(s_pts), np.array(s_sig), np.array(s_ids, dtype=np.int64), np.array(s_obs, dtype=np.int64)))


def _check_poses(rec, ids: list[int], meta: dict, tf: Path, a: np.ndarray) -> None:
    """The transforms.json poses must be the ones the points were triangulated with: the sparse
    points reprojected through them (matched by image name) land near their keypoints."""
    by_name: dict[str, np.ndarray] = {}
    for fr in meta.get("frames", []):
        try:
            by_name[Path(str(fr["file_path"])).name] = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise CaptureError(f"{tf}: a frame without a file_path and a 4x4 transform_matrix") from None
    errs = []
    matched = 0
    ainv = np.linalg.inv(np.vstack([a, [0, 0, 0, 1]]))
    flip = np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes (transforms.json) -> OpenCV's (COLMAP)
    for iid in ids:
        im = rec.images[iid]
        c2w = by_name.get(Path(im.name).name)
        if c2w is None or c2w.shape != (4, 4):
            continue
        matched += 1
        c2w_colmap = ainv @ c2w  # camera (OpenGL) -> COLMAP world
        r = c2w_colmap[:3, :3] @ flip
        r_cw, c = r / np.cbrt(np.linalg.det(r)), c2w_colmap[:3, 3]
        kp, xyz = [], []
        for p2 in im.points2D:
            if p2.has_point3D():
                kp.append(p2.xy)
                xyz.append(rec.points3D[p2.point3D_id].xyz)
        if not xyz:
            continue
        local = (np.array(xyz) - c) @ r_cw
        front = local[:, 2] > 1e-9
        if front.any():
            px = im.camera.img_from_cam(local[front])
            errs += list(np.linalg.norm(px - np.array(kp)[front], axis=1))
        errs += [math.inf] * int((~front).sum())
    if matched == 0:
        raise CaptureError(f"{tf}: none of the sparse model's {len(ids)} images is a frame of this transforms.json")
    med = float(np.median(errs)) if errs else math.inf
    if not med <= MAX_POSE_REPROJ_PX:
        raise CaptureError(f"{tf}: the poses disagree with the images: the sparse points reproject "
                           f"{med:.1f} px (median) from their keypoints through them (at most {MAX_POSE_REPROJ_PX:g}); "
                           "the transforms.json is not from this COLMAP model")


def _held(ids: np.ndarray) -> np.ndarray:
    return ids % HELD_OUT_EVERY == 0


def held_out(cap: Capture) -> np.ndarray:
    """(P,) bool: the kept points whose sight lines no training sees (every ``HELD_OUT_EVERY``-th
    by COLMAP id, so the split is the same on every read of the same model)."""
    return _held(cap.point_ids)


def sight_lines(cap: Capture, held: bool) -> np.ndarray:
    """(L, 2, 3) segments from a camera centre towards a point it observed, in the served frame,
    ending ``SIGHT_STOP_SIGMAS`` of the point's position uncertainties short of it (a line that
    short leaves nothing is dropped): those of the held-out points (``held``), or those of the
    rest (what training may use). Every point seen by two views counts, kept or not: a far point
    pins no surface, but the camera saw it through the space in between."""
    pts, sig, ids, observations = cap.seen
    mask = _held(ids)[observations[:, 1]]
    obs = observations[mask if held else ~mask]
    c, p = cap.centres[obs[:, 0]], pts[obs[:, 1]]
    length = np.linalg.norm(p - c, axis=1)
    end = length - SIGHT_STOP_SIGMAS * sig[obs[:, 1]]
    ok = end > 0
    u = (p[ok] - c[ok]) / length[ok, None]
    return np.stack([c[ok], c[ok] + u * end[ok, None]], axis=1)
