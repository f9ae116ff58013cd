"""`nerfgrad eval-geometry NAME --truth environment.json`: a served scene against its exact geometry.

Every other accuracy figure compares the head with the NeRF's own density bake; this one asks
how far the served distance is from the world. The truth is the scene's shapes
(``environment.json`` from ``python -m tools.synth``, read by
:meth:`~nerfgrad.groundtruth.AnalyticTruth.from_environment`): an exact signed distance,
positive outside, its gradient pointing away from obstacles, world units.

Measured on seeded points of the scene's box (``--points`` uniform ones, and as many "near" ones,
uniform points kept where the true distance is at most 0.25):

- **distance**: |served - true| where the true distance lies inside the trained radius range
  (the only place the served distance is defined to be metric): mean and median;
- **false-free rate**: the share of points within the radius range's top of an obstacle (true
  distance <= r_max, inside matter included) where the service claims more than ``--margin``
  (0.02) more clearance than there is, both distances clipped to the radius range (inside matter
  the true one counts as the range's floor, "in contact"). A planner's safety rests on this number;
- **gradient**: the median cosine between the served gradient and the true one where
  0 < true distance <= 0.25;
- **the split**: the same figures for the bake's kd-tree distance against the truth (how well the
  NeRF got the geometry: ``--work``, the scene's bake work dir) and for the served distance
  against the bake (how well the head learned what the NeRF gave it);
- **where a robot can be** (with the data's training cameras beside environment.json): the same
  figures over the free space connected to a camera and the matter near it
  (:func:`reachable_space`). An interior scene's box also holds the space beyond its walls, which
  no robot inside reaches and no camera sees, where the served distance is occupied by design;
  over the whole box that space sets the median error and the cosine. Both rows are reported;
- a picture: served distance, true distance and their difference on a vertical slice.

Writes ``geometry-NAME.md`` and ``.json`` under ``--out`` (default runs/reports/).
"""

from __future__ import annotations

import json
import math
import platform
from pathlib import Path
from typing import Callable

import numpy as np

from nerfgrad.groundtruth import AnalyticTruth, PointCloudTruth
from nerfgrad.pipeline import REPORTS_DIR
from nerfgrad.provenance import git_commit

NEAR = 0.25  # world units: "near an obstacle", for the gradient and the near point set
REACH_RES = 128  # grid nodes per axis of :func:`reachable_space`


def false_free(est: np.ndarray, true: np.ndarray, r_lo: float, r_hi: float, margin: float) -> np.ndarray:
    """Per point: the estimate claims more than ``margin`` more clearance than the truth, both
    clipped to the radius range [r_lo, r_hi] (at its floor the served distance means "in contact")."""
    return np.clip(est, r_lo, r_hi) - np.clip(true, r_lo, r_hi) > margin


def _metrics(est: np.ndarray, true: np.ndarray, r_lo: float, r_hi: float, margin: float,
             g_est: np.ndarray | None = None, g_true: np.ndarray | None = None) -> dict:
    """Distance error in range, false-free rate near obstacles, and (given gradients) the median cosine.

    Both fields are clipped to the radius range first (the repository's clipped protocol): the
    served distance is only defined there, and at its floor it means "in contact", so a point deep
    inside matter that the service puts at the floor is not false-free, while one it puts 0.1 away is."""
    est, true_c = np.clip(est, r_lo, r_hi), np.clip(true, r_lo, r_hi)
    inr = (true >= r_lo) & (true <= r_hi)
    err = np.abs(est - true)[inr]
    near = true <= r_hi
    ff = false_free(est, true, r_lo, r_hi, margin)[near]
    out = {"points_in_range": int(inr.sum()), "mae_in_range": float(err.mean()) if err.size else None,
           "median_abs_in_range": float(np.median(err)) if err.size else None,
           "p90_abs_in_range": float(np.percentile(err, 90)) if err.size else None,
           "points_near": int(near.sum()), "false_free_rate": float(ff.mean()) if ff.size else None,
           "false_free_max_excess": float((est - true_c)[near].max()) if near.any() else None}
    if g_est is not None and g_true is not None:
        sel = (true > 0) & (true <= NEAR)
        ge = g_est[sel] / np.maximum(np.linalg.norm(g_est[sel], axis=-1, keepdims=True), 1e-12)
        cos = (ge * g_true[sel]).sum(-1)
        out["gradient_points"] = int(sel.sum())
        out["gradient_cosine_median"] = float(np.median(cos)) if cos.size else None
    return out


def training_cameras(truth_file: Path) -> tuple[np.ndarray, float] | None:
    """(camera-to-world (V, 4, 4), horizontal field of view in radians) of the
    ``transforms_train.json`` beside an environment.json (square frames), or None where there is none."""
    f = truth_file.parent / "transforms_train.json"
    if not f.is_file():
        return None
    meta = json.loads(f.read_text())
    c2w = np.asarray([fr["transform_matrix"] for fr in meta["frames"]], dtype=np.float64)
    return c2w, float(meta["camera_angle_x"])


def observed(points: np.ndarray, truth: AnalyticTruth, c2w: np.ndarray, fov_x: float, steps: int = 160,
             eps: float = 1e-4) -> np.ndarray:
    """True where a point of free space is in view of at least one camera (inside its square frame,
    nothing of the shapes between): sphere tracing with the exact distance from the point towards
    each camera in turn, only for the points no earlier camera saw. A point traced for ``steps``
    steps without reaching the camera counts as not seen (grazing rays; conservative)."""
    seen = np.zeros(len(points), dtype=bool)
    half = np.tan(0.5 * fov_x)
    for cam in c2w:
        todo = np.flatnonzero(~seen)
        if todo.size == 0:
            break
        q = points[todo]
        local = (q - cam[:3, 3]) @ cam[:3, :3]  # camera frame: looks down -z
        depth = -local[:, 2]
        inframe = (depth > 0) & (np.abs(local[:, 0]) <= half * depth) & (np.abs(local[:, 1]) <= half * depth)
        todo, q = todo[inframe], q[inframe]
        to_cam = cam[:3, 3] - q
        length = np.linalg.norm(to_cam, axis=1)
        d = to_cam / length[:, None]
        t = np.zeros(len(q))
        live = np.ones(len(q), dtype=bool)
        clear = np.zeros(len(q), dtype=bool)
        for _ in range(steps):
            idx = np.flatnonzero(live)
            if idx.size == 0:
                break
            sd = truth.signed_distance(q[idx] + d[idx] * t[idx, None])
            blocked = (sd < eps) & (t[idx] > 2 * eps)
            t[idx] += np.maximum(sd, eps)
            arrived = t[idx] >= length[idx]
            clear[idx[arrived & ~blocked]] = True
            live[idx[arrived | blocked]] = False
        seen[todo[clear]] = True
    return seen


def sample_points(truth: AnalyticTruth, lo: np.ndarray, hi: np.ndarray, n: int, seed: int) -> np.ndarray:
    """n uniform points of the box and n more within NEAR of an obstacle (rejection), world units."""
    rng = np.random.default_rng(seed)
    uni = rng.uniform(lo, hi, size=(n, 3))
    near: list[np.ndarray] = []
    got = 0
    while got < n:
        c = rng.uniform(lo, hi, size=(max(4 * n, 10_000), 3))
        c = c[truth.signed_distance(c) <= NEAR]
        near.append(c)
        got += len(c)
    return np.concatenate([uni, np.concatenate(near)[:n]])


def reachable_space(truth: AnalyticTruth, lo: np.ndarray, hi: np.ndarray, eyes: np.ndarray, reach: float,
                    res: int = REACH_RES) -> Callable[[np.ndarray], np.ndarray]:
    """A predicate (M,3) -> (M,) bool: the point lies in the free space a robot at the training
    cameras could move through (the connected free component of the box, on a ``res``^3 grid of
    the exact distance, that holds a camera), or in matter within ``reach`` of it (world units).

    Why: an interior scene's box holds space beyond its walls (the room: half its box) that no
    camera sees and no robot in the room can reach, where the served distance is occupied by
    design; over the whole box it dominates the median error and the gradient cosine of a room
    whose inside is right. Outside-in scenes (cameras outside the box) have one free component,
    so there the predicate is the whole box. A camera outside the box seeds the free nodes on the
    box's faces."""
    from scipy import ndimage

    axes = [np.linspace(a, b, res) for a, b in zip(lo, hi)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    free = (truth.signed_distance(nodes) > 0).reshape(res, res, res)
    labels, _ = ndimage.label(free)
    step = (hi - lo) / (res - 1)
    eyes = np.asarray(eyes, dtype=np.float64).reshape(-1, 3)
    inside = np.all((eyes >= lo) & (eyes <= hi), axis=1)
    keep = set(labels[tuple(np.round((eyes[inside] - lo) / step).astype(np.int64).T)].tolist())
    if not inside.all():
        faces = np.zeros_like(free)
        faces[[0, -1]] = faces[:, [0, -1]] = faces[:, :, [0, -1]] = True
        keep |= set(np.unique(labels[faces & free]).tolist())
    keep.discard(0)
    space = np.isin(labels, sorted(keep))
    # matter within reach of that space (a wall's inside, near the room); never another free
    # component, such as the space beyond a wall thinner than the reach
    near = space | (~free & (ndimage.distance_transform_edt(~space, sampling=step) <= reach + float(step.max())))

    def contains(points: np.ndarray) -> np.ndarray:
        ijk = np.clip(np.round((np.asarray(points, dtype=np.float64) - lo) / step), 0, res - 1).astype(np.int64)
        return near[tuple(ijk.T)]

    return contains


def evaluate_geometry(served: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], truth: AnalyticTruth,
                      lo: np.ndarray, hi: np.ndarray, radius_range: tuple[float, float], n: int = 20_000,
                      seed: int = 5005, margin: float = 0.02,
                      bake: Callable[[np.ndarray], np.ndarray] | None = None,
                      cameras: tuple[np.ndarray, float] | None = None,
                      bake_unseen: Callable[[np.ndarray], np.ndarray] | None = None,
                      table: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None) -> tuple[dict, dict]:
    """The figures (see the module doc) and the arrays they came from. ``cameras`` (camera-to-world
    poses and the horizontal field of view) adds the false-free rate by where a point is: inside
    matter, in free space any training camera saw, and in free space none saw. ``bake_unseen``:
    the bake's distance with the cells no training camera saw counted as occupied
    (:func:`nerfgrad.pipeline.bake.observed_cells`), a lever on the false-free rate, measured beside.
    ``table``: the scene's accelerated path (method "table"), judged beside the head on the same points."""
    x = sample_points(truth, lo, hi, n, seed)
    d_true = truth.signed_distance(x)
    g_true = truth.signed_distance_gradient(x)
    d_srv, g_srv = served(x)
    r_lo, r_hi = radius_range
    arrays = {"x": x, "true": d_true, "served": d_srv}
    d_bake = bake(x) if bake is not None else None
    d_tab, g_tab = table(x) if table is not None else (None, None)
    if d_bake is not None:
        arrays["bake"] = d_bake

    def split(m: np.ndarray | slice, suffix: str = "") -> dict:
        """The served distance against the truth and, with a bake, the split, over points m."""
        out = {"served_vs_truth" + suffix: _metrics(d_srv[m], d_true[m], r_lo, r_hi, margin, g_srv[m], g_true[m])}
        if d_tab is not None:
            out["table_vs_truth" + suffix] = _metrics(d_tab[m], d_true[m], r_lo, r_hi, margin, g_tab[m], g_true[m])
        if d_bake is not None:
            out["bake_vs_truth" + suffix] = _metrics(d_bake[m], d_true[m], r_lo, r_hi, margin)
            out["served_vs_bake" + suffix] = _metrics(d_srv[m], d_bake[m], r_lo, r_hi, margin)
        return out

    res = split(slice(None))
    if bake_unseen is not None:
        arrays["bake_unseen"] = bake_unseen(x)
        res["bake_unseen_vs_truth"] = _metrics(arrays["bake_unseen"], d_true, r_lo, r_hi, margin)
    near = d_true <= r_hi
    where = {"near obstacles (inside matter included)": near, "inside matter": d_true <= 0,
             "free space near obstacles": near & (d_true > 0)}
    if cameras is not None:
        inside = reachable_space(truth, lo, hi, cameras[0][:, :3, 3], r_hi)(x)
        res["reachable_points"] = {"share": float(inside.mean()), "points": int(inside.sum())}
        res.update(split(inside, "_reachable"))
        free = np.flatnonzero(near & (d_true > 0))
        seen = np.zeros(len(x), dtype=bool)
        seen[free] = observed(x[free], truth, cameras[0], cameras[1])
        where["free space a training camera saw"] = seen
        where["free space no training camera saw"] = near & (d_true > 0) & ~seen
    ff_served = false_free(d_srv, d_true, r_lo, r_hi, margin)
    ff_bake = false_free(d_bake, d_true, r_lo, r_hi, margin) if d_bake is not None else None
    ff_unseen = false_free(arrays["bake_unseen"], d_true, r_lo, r_hi, margin) if "bake_unseen" in arrays else None
    res["false_free_by_region"] = {
        k: {"points": int(m.sum()), "served": float(ff_served[m].mean()) if m.any() else None,
            "bake": float(ff_bake[m].mean()) if ff_bake is not None and m.any() else None,
            "bake_unseen": float(ff_unseen[m].mean()) if ff_unseen is not None and m.any() else None}
        for k, m in where.items()}
    return res, arrays


def slice_picture(path: Path, served: Callable[[np.ndarray], np.ndarray], truth: AnalyticTruth, lo: np.ndarray,
                  hi: np.ndarray, y: float, r_hi: float, n: int = 160) -> Path:
    """Served distance, true distance (both clipped to the radius range's top) and served - true on the
    vertical plane at ``y`` (x across, z up), world units."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs, zs = np.linspace(lo[0], hi[0], n), np.linspace(lo[2], hi[2], n)
    X, Z = np.meshgrid(xs, zs)
    p = np.stack((X.ravel(), np.full(X.size, y), Z.ravel()), axis=-1)
    ds = np.clip(served(p), None, r_hi).reshape(n, n)
    dt = np.clip(truth.signed_distance(p), None, r_hi).reshape(n, n)
    fig, ax = plt.subplots(1, 3, figsize=(13, 4.2), constrained_layout=True)
    ext = (lo[0], hi[0], lo[2], hi[2])
    for a, img, title, cmap, lim in ((ax[0], ds, "served distance", "viridis", (None, r_hi)),
                                     (ax[1], dt, "exact distance (shapes)", "viridis", (None, r_hi)),
                                     (ax[2], ds - dt, "served - exact (red: claims more clearance)", "RdBu_r",
                                      (-0.1, 0.1))):
        im = a.imshow(img, origin="lower", extent=ext, cmap=cmap, vmin=lim[0], vmax=lim[1])
        a.contour(X, Z, dt, levels=[0.0], colors="k", linewidths=0.8)
        a.set_title(title)
        a.set_xlabel("x (world units)")
        a.set_ylabel("z (world units)")
        fig.colorbar(im, ax=a, shrink=0.8, label="world units")
    fig.suptitle(f"vertical slice y = {y:g}; black: the exact surface")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _fmt(v: float | None, digits: int = 4) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def write_report(name: str, res: dict, out: Path, command: str, picture: Path | None, margin: float,
                 radius_range: tuple[float, float]) -> Path:
    labels = [("served_vs_truth", "served vs exact"), ("bake_vs_truth", "NeRF bake vs exact (the NeRF's share)"),
              ("served_vs_bake", "served vs bake (the head's share)"),
              ("table_vs_truth", "accelerated path (method table) vs exact"),
              ("bake_unseen_vs_truth", "NeRF bake, cells no camera saw as occupied, vs exact (a lever)"),
              ("served_vs_truth_reachable", "served vs exact, where a robot at the cameras can reach"),
              ("table_vs_truth_reachable", "accelerated path vs exact, reachable"),
              ("bake_vs_truth_reachable", "NeRF bake vs exact, reachable"),
              ("served_vs_bake_reachable", "served vs bake, reachable")]
    rows = [(label, res[key]) for key, label in labels if key in res]
    lines = [f"# {name}: the served distance against the exact geometry", "",
             f"Command: `{command}` · commit {git_commit()} · machine: {platform.machine()}, Python "
             f"{platform.python_version()}", "",
             f"Radius range (world units): {radius_range[0]:.4f} .. {radius_range[1]:.4f}. False-free: the served "
             f"distance exceeds the exact one by more than {margin:g} at a point within {radius_range[1]:.3f} of an "
             "obstacle (inside matter included).", "",
             "| comparison | median abs error in range | mean abs error in range | p90 | false-free rate | "
             "median gradient cosine | points in range / near |", "|---|---|---|---|---|---|---|"]
    for label, m in rows:
        lines.append(f"| {label} | {_fmt(m['median_abs_in_range'])} | {_fmt(m['mae_in_range'])} | "
                     f"{_fmt(m['p90_abs_in_range'])} | {_fmt(m['false_free_rate'])} | "
                     f"{_fmt(m.get('gradient_cosine_median'), 3)} | {m['points_in_range']} / {m['points_near']} |")
    lines.append("")
    if "reachable_points" in res:
        lines += [f"Reachable: the free space connected to a training camera (exact shapes, a {REACH_RES}^3 grid), and "
                  f"the matter within {radius_range[1]:.3f} of it; {res['reachable_points']['share']:.1%} of the points. "
                  "The rest (beyond an interior scene's walls) no robot in the scene can reach and no camera saw.", ""]
    by = res.get("false_free_by_region")
    if by:
        lines += ["False-free rate by where the point is (a NeRF can only know what a camera saw):", "",
                  "| points | count | served | NeRF bake | NeRF bake, unseen as occupied |", "|---|---|---|---|---|"]
        lines += [f"| {k} | {v['points']} | {_fmt(v['served'])} | {_fmt(v['bake'])} | {_fmt(v.get('bake_unseen'))} |"
                  for k, v in by.items()]
        lines.append("")
    if picture is not None:
        lines.append(f"![slice]({picture.name})")
        lines.append("")
    out.mkdir(parents=True, exist_ok=True)
    md = out / f"geometry-{name}.md"
    md.write_text("\n".join(lines) + "\n")
    (out / f"geometry-{name}.json").write_text(json.dumps({"name": name, "command": command, "commit": git_commit(),
                                                            "margin": margin, "radius_range": list(radius_range),
                                                            **res}, indent=2) + "\n")
    return md


def unseen_occupied_truth(work: Path, threshold: float, cameras: tuple[np.ndarray, float]) -> PointCloudTruth:
    """The kd-tree truth of a finished bake with every cell no training camera saw counted as
    occupied (:func:`nerfgrad.pipeline.bake.observed_cells`, on the bake's own occlusion)."""
    import torch

    from nerfgrad.pipeline.bake import BAKE_FILE, BakedDensity, observed_cells

    baked = BakedDensity.load(work / BAKE_FILE)
    c2w, fov_x = cameras
    side = baked.res  # a pixel per cell across the frame
    f = 0.5 * side / math.tan(0.5 * fov_x)
    k = torch.tensor([[f, f, 0.5 * side, 0.5 * side]], dtype=torch.float64)
    seen = observed_cells(baked.occupancy(threshold), baked.lo, baked.hi, c2w, k, side, side, progress=True)
    return baked.truth(threshold, seen=seen)


def judge_scene(scene_name: str, truth_file: str | Path, *, scenes: str | Path | None = None,
                work: str | Path | None = None, points: int = 20_000, seed: int = 5005, margin: float = 0.02,
                slice_y: float = 0.0, unseen_occupied: bool = False, out: str | Path = REPORTS_DIR,
                command: str = "") -> tuple[str, dict, Path]:
    """A served scene against its exact geometry (and its bake's, given the bake's ``work`` dir):
    the function ``nerfgrad eval-geometry`` runs. Returns (scene name, results, report path);
    raises ValueError on a bad environment file, SceneError on a scene that cannot be served."""
    from nerfgrad.engine import Engine
    from nerfgrad.scene import default_scenes_dir, load_scene

    truth = AnalyticTruth.from_environment(truth_file)
    scene = load_scene(scenes or default_scenes_dir(), scene_name)
    engine = Engine(scene)

    def served(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d, g = engine.gradient(p.astype(np.float32))
        return d.numpy().astype(np.float64), g.numpy().astype(np.float64)

    bake = bake_unseen = None
    cams = training_cameras(Path(truth_file))
    if work:
        from nerfgrad.pipeline.stages import load_truth

        kd, th = load_truth(work)
        bake = kd.signed_distance
        if unseen_occupied and cams is not None:
            bake_unseen = unseen_occupied_truth(Path(work), float(th["chosen"]), cams).signed_distance
    lo, hi = np.asarray(scene.bounds.lo, dtype=np.float64), np.asarray(scene.bounds.hi, dtype=np.float64)
    rr = (float(scene.radius_range.world[0]), float(scene.radius_range.world[1]))
    tabled = None
    if scene.table is not None:
        def tabled(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            d, g = engine.gradient(p.astype(np.float32), "table")
            return d.numpy().astype(np.float64), g.numpy().astype(np.float64)
    res, _ = evaluate_geometry(served, truth, lo, hi, rr, points, seed, margin, bake, cams, bake_unseen, tabled)
    out = Path(out)
    pic = slice_picture(out / f"geometry-{scene.name}-slice.png", lambda p: served(p)[0], truth, lo, hi, slice_y, rr[1])
    return scene.name, res, write_report(scene.name, res, out, command, pic, margin, rr)


def summary_line(name: str, res: dict, report: Path) -> str:
    """The one line ``nerfgrad eval-geometry`` prints: the served distance's error, false-free rate
    and gradient cosine against the exact geometry, and where the report is."""
    m = res["served_vs_truth"]
    return (f"{name}: median |served - exact| in range {_fmt(m['median_abs_in_range'])}, false-free rate "
            f"{_fmt(m['false_free_rate'])}, median gradient cosine {_fmt(m.get('gradient_cosine_median'), 3)}; "
            f"{report}")
