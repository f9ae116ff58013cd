"""`nerfgrad eval-capture NAME --data DIR`: a served scene judged by what its own capture proves.

No mesh exists for a real place, but a capture posed by COLMAP proves two things (issue 38):

- **Points on real surfaces.** Features matched between views and triangulated with the
  capture's poses lie on surfaces, so the true distance anywhere is at most the distance to the
  nearest such point. A served distance above that is clearance that is certainly not there.
  Measured at ``--queries`` points drawn uniformly in balls of radius r_max (the top of the
  served radius range) about sparse points inside the served bounds: the share of them where
  the served distance exceeds the distance to the nearest sparse point by more than
  ``--margin`` plus ``POINT_SIGMA_SHARE`` x margin (the kept points' position uncertainty, below),
  both clipped to the radius range, is a **lower bound on the false-free rate** at those points.
- **Sight lines are empty.** The segment from a camera to a point it observed crosses only free
  space, so the map must call it free. Measured at ``--samples`` stratified points along each of
  ``--lines`` observations (camera centre to point) of the held-out fifth of the points, whose
  sight lines no build trains on (the NeRF's free-space loss uses the rest,
  :func:`nerfgrad.evidence.held_out`). Every point seen by two views has lines, far ones too,
  each ending three of the point's position uncertainties short of it
  (:func:`nerfgrad.evidence.sight_lines`); the samples stop shorter still, by r_min plus
  the margin (the served distance means "in contact" at r_min, and the point itself is only
  known to within the margin), inside the served bounds: the **carved share** is the share of
  them where the served distance is above r_min by more than ``FREE_ABOVE`` of the radius range.
  Why not just above r_min: a bisection answers "in contact" a few millionths above it (its last
  step, 2^-16 of the range), and an opaque block then counted as carved (the phone floor's
  build 2, docs/captures.md).

The lower bound uses every kept point: training never places matter at them (it only clears
space short of them), so a NeRF that learnt from the rest cannot make it look better.

Which sparse points count as evidence (:func:`nerfgrad.evidence.read_capture`): those seen by at
least 2 registered images whose position
uncertainty, estimated from their own track (:func:`nerfgrad.evidence.position_sigma`: the rays' geometry, with
the point's reprojection error, at least 0.5 px, over the focal length as each ray's angular
error), is at most ``POINT_SIGMA_SHARE`` x margin. Far, thinly triangulated points (distant walls seen from one
side of a room) are not; they would claim matter where there is none.

Frames: the sparse model is in COLMAP's world frame; nerfstudio's transforms.json poses (the
frame the scene was trained and is served in) are ``applied_transform`` times it
(``ns-process-data`` writes it; absent, the two frames are the same). Both the points and the
camera centres are mapped so. World units are the poses'.

A bad capture (no sparse model, too few points seen by two views, poses in transforms.json that
disagree with the sparse model's images, a degenerate applied_transform) is a
:class:`CaptureError`: the command prints one line, exits 2 and writes nothing.

Given the capture's exact shapes (``environment.json`` beside it: ``python -m tools.synth
phone``), the same points are also judged against the truth: the exact false-free rate at the
query points (never below the lower bound, when the bound is sound), and the carved share the
exact shapes themselves reach (the metric's ceiling).

Writes ``capture-NAME.md``, ``.json``, ``.npz`` (the evidence for ``nerfgrad-view --capture``) and ``capture-NAME.png`` (a horizontal and a vertical slice
of the served distance with the sparse points, sight lines, and where the map claims too much)
under ``--out``.
"""

from __future__ import annotations

import json
import platform
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from nerfgrad.evidence import POINT_SIGMA_SHARE, Capture, CaptureError, read_capture, sight_lines
from nerfgrad.provenance import git_commit

#: the build's gate (issue 38): above this lower bound, or below this carved share, not installed
MAX_LOWER_BOUND = 0.01
MIN_CARVED = 0.90
#: a sight-line sample is served as free where the served distance exceeds r_min by more than this
#: share of the radius range: 256 of a 16-step bisection's last steps, far below the stop short of the point
FREE_ABOVE = 2.0 ** -8


Served = Callable[[np.ndarray], np.ndarray]


def evaluate_capture(served: Served, cap: Capture, lo: np.ndarray, hi: np.ndarray, radius_range: tuple[float, float],
                     margin: float = 0.02, queries: int = 20_000, lines: int = 4000, samples: int = 16,
                     seed: int = 3803, truth=None) -> tuple[dict, dict]:
    """The two figures (module doc) and the arrays they came from; with ``truth`` (an exact signed
    distance) the exact figures on the same points beside them."""
    rng = np.random.default_rng(seed)
    r_lo, r_hi = radius_range
    inbox = np.all((cap.points >= lo) & (cap.points <= hi), axis=1)
    if not inbox.any():
        raise CaptureError(f"none of the {len(cap.points)} kept sparse points lies inside the served bounds "
                           f"{lo.tolist()} .. {hi.tolist()}: is the scene in the capture's frame?")
    tree = cKDTree(cap.points)
    # (a) the lower bound on the false-free rate, at points near the sparse points
    base = cap.points[inbox][rng.integers(0, int(inbox.sum()), 2 * queries)]
    u = rng.normal(size=base.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    q = base + u * r_hi * rng.uniform(size=(len(base), 1)) ** (1 / 3)
    q = q[np.all((q >= lo) & (q <= hi), axis=1)][:queries]
    d_pts = tree.query(q)[0]
    d_srv = served(q)
    excess = np.clip(d_srv, r_lo, r_hi) - np.clip(d_pts, r_lo, r_hi)
    widened = margin * (1 + POINT_SIGMA_SHARE)
    flagged = excess > widened
    # (b) the carved share along the sight lines
    held = sight_lines(cap, held=True)  # never trained on (nerfgrad.evidence.held_out)
    pick = held[rng.permutation(len(held))[:lines]]
    c, p = pick[:, 0], pick[:, 1]
    length = np.linalg.norm(p - c, axis=1)
    stop = r_lo + margin
    usable = length > stop
    c, p, length = c[usable], p[usable], length[usable]
    frac = (np.arange(samples)[None] + rng.uniform(size=(len(c), samples))) / samples  # stratified
    t = frac * ((length - stop) / length)[:, None]
    s = c[:, None] + t[..., None] * (p - c)[:, None]
    line_id = np.broadcast_to(np.arange(len(c))[:, None], t.shape)
    s, line_id = s.reshape(-1, 3), line_id.reshape(-1)
    keep = np.all((s >= lo) & (s <= hi), axis=1)
    s, line_id = s[keep], line_id[keep]
    d_line = served(s) if len(s) else np.zeros(0)
    free_above = r_lo + FREE_ABOVE * (r_hi - r_lo)
    free = d_line > free_above
    lines_in = np.unique(line_id)
    uncarved_lines = np.unique(line_id[~free])
    res = {"lower_bound_false_free": float(flagged.mean()) if len(q) else None, "queries": len(q),
           "carved_share": float(free.mean()) if len(s) else None, "line_samples": len(s),
           "lines": len(lines_in), "lines_from": "the held-out points (never trained on)", "lines_fully_carved": (float(1 - len(uncarved_lines) / len(lines_in))
                                                              if len(lines_in) else None),
           "margin": margin, "lower_bound_margin": widened, "stop_short": stop,
           "points_in_bounds": int(inbox.sum()), "radius_range": [r_lo, r_hi], "capture": cap.stats}
    arrays = {"q": q, "flagged": flagged, "s": s, "free": free, "lines": np.stack([c, p], 1), "inbox": inbox}
    if truth is not None:
        d_true = truth(q)
        res["exact_false_free_at_queries"] = float((np.clip(d_srv, r_lo, r_hi) - np.clip(d_true, r_lo, r_hi)
                                                    > margin).mean()) if len(q) else None
        res["exact_carved_ceiling"] = float((truth(s) > free_above).mean()) if len(s) else None
        off = np.abs(truth(cap.points))
        res["points_off_surface"] = {"median": float(np.median(off)), "p99": float(np.percentile(off, 99)),
                                     "max": float(off.max())}
        # the premise of the bound, checked: true distance <= distance to the nearest kept point (+ its uncertainty)
        res["bound_premise_share"] = float((d_true <= d_pts + widened - margin + 1e-9).mean()) if len(q) else None
    return res, arrays


def failures(res: dict) -> list[str]:
    """The build's gate: one line per failed figure, with what to try."""
    out = []
    lb, cv = res.get("lower_bound_false_free"), res.get("carved_share")
    if lb is not None and lb > MAX_LOWER_BOUND:
        out.append(f"lower bound on false-free {lb:.1%} > {MAX_LOWER_BOUND:.0%}: the map claims clearance next to "
                   "surfaces the capture triangulated; try --unseen occupied (the default), a box that holds only "
                   "what the cameras saw (--box), more NeRF steps, or a lower --threshold")
    if cv is not None and cv < MIN_CARVED:
        out.append(f"carved share {cv:.1%} < {MIN_CARVED:.0%}: the map fills space the cameras saw through; try a "
                   "higher --threshold, more NeRF steps, --lambertian for a capture with shine, or --near for "
                   "haze in front of the cameras")
    return out


def slice_picture(path: Path, served: Served, cap: Capture, arrays: dict, lo: np.ndarray, hi: np.ndarray,
                  r_hi: float, z: float, y: float, n: int = 140, slab: float = 0.06, max_lines: int = 60) -> Path:
    """Two slices of the served distance (clipped to r_max): horizontal at ``z`` (x, y; the cameras
    projected onto it) and vertical at ``y`` (x, z), each with the sparse points within ``slab``
    of the plane (black), sight lines to them (white), the query points where the map claims more
    than the capture allows (red x) and the sight-line samples it fills (magenta)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.6), constrained_layout=True)
    rng = np.random.default_rng(0)
    for ax, (a0, a1, fixed_axis, value, title) in zip(axes, ((0, 1, 2, z, f"horizontal slice z = {z:.2f}"),
                                                              (0, 2, 1, y, f"vertical slice y = {y:.2f}"))):
        u, v = np.linspace(lo[a0], hi[a0], n), np.linspace(lo[a1], hi[a1], n)
        U, V = np.meshgrid(u, v)
        pts = np.zeros((U.size, 3))
        pts[:, a0], pts[:, a1], pts[:, fixed_axis] = U.ravel(), V.ravel(), value
        d = np.clip(served(pts), None, r_hi).reshape(n, n)
        im = ax.imshow(d, origin="lower", extent=(lo[a0], hi[a0], lo[a1], hi[a1]), cmap="viridis", vmax=r_hi)
        fig.colorbar(im, ax=ax, shrink=0.8, label="served distance (world units)")
        near = np.flatnonzero(np.abs(cap.points[:, fixed_axis] - value) < slab)
        seg = arrays["lines"]
        idx = np.flatnonzero(np.abs(seg[:, 1, fixed_axis] - value) < slab)  # lines to the points in the slab
        for k in rng.permutation(idx)[:max_lines]:
            ax.plot(seg[k, :, a0], seg[k, :, a1], color="white", lw=0.5, alpha=0.5)
        ax.scatter(cap.points[near, a0], cap.points[near, a1], s=5, c="k", label="sparse points (in slab)")
        q, fl = arrays["q"], arrays["flagged"]
        m = fl & (np.abs(q[:, fixed_axis] - value) < slab)
        ax.scatter(q[m, a0], q[m, a1], s=14, c="red", marker="x", label="claims too much clearance")
        s, fr = arrays["s"], arrays["free"]
        m = ~fr & (np.abs(s[:, fixed_axis] - value) < slab)
        ax.scatter(s[m, a0], s[m, a1], s=4, c="magenta", label="sight line served as not free")
        xl, yl = (lo[a0], hi[a0]), (lo[a1], hi[a1])
        if fixed_axis == 2:  # the top view also shows where the cameras walked, beyond the bounds too
            ax.scatter(cap.centres[:, a0], cap.centres[:, a1], s=18, marker="^", c="orange", label="cameras")
            ax.add_patch(plt.Rectangle((lo[a0], lo[a1]), hi[a0] - lo[a0], hi[a1] - lo[a1], fill=False, ec="k",
                                       lw=0.8, ls="--"))
            pad = 0.05 * float(np.ptp(cap.centres[:, [a0, a1]]) + hi[a0] - lo[a0])
            xl = (min(lo[a0], cap.centres[:, a0].min()) - pad, max(hi[a0], cap.centres[:, a0].max()) + pad)
            yl = (min(lo[a1], cap.centres[:, a1].min()) - pad, max(hi[a1], cap.centres[:, a1].max()) + pad)
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.set_title(title)
        ax.set_xlabel("xyz"[a0] + " (world units)")
        ax.set_ylabel("xyz"[a1] + " (world units)")
    axes[0].legend(loc="upper right", fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2%}"


def write_report(name: str, res: dict, out: Path, command: str, picture: Path | None) -> Path:
    """capture-NAME.md and .json: the figures, what they mean, and the gate's verdict."""
    cs = res["capture"]
    fails = failures(res)
    lines = [f"# {name}: the map checked against its own capture", "",
             (f"Command: `{command}` · commit {git_commit()} · machine: {platform.machine()}, Python "
             f"{platform.python_version()}"), "",
             "| figure | value | gate |", "|---|---|---|",
             (f"| lower bound on the false-free rate (served distance > distance to the nearest sparse point + "
             f"{res['lower_bound_margin']:g}) | {_pct(res['lower_bound_false_free'])} of {res['queries']} points | "
             f"at most {MAX_LOWER_BOUND:.0%} |"),
             (f"| carved share (sight-line samples served as free) | {_pct(res['carved_share'])} of "
             f"{res['line_samples']} samples | at least {MIN_CARVED:.0%} |"),
             f"| sight lines carved from end to end | {_pct(res['lines_fully_carved'])} of {res['lines']} | |"]
    if "exact_false_free_at_queries" in res:
        lines += [(f"| exact false-free rate at the same points (the capture's exact shapes) | "
                  f"{_pct(res['exact_false_free_at_queries'])} | the bound's truth |"),
                  f"| carved share of the exact shapes (the figure's ceiling) | {_pct(res['exact_carved_ceiling'])} | |",
                  (f"| kept sparse points' distance to the exact surface, median / p99 | "
                  f"{res['points_off_surface']['median']:.4f} / {res['points_off_surface']['p99']:.4f} | |")]
    lines += ["", f"Verdict: {'**passes**' if not fails else '**fails**: ' + '; '.join(fails)}", "",
              (f"Evidence: {cs['points_kept']} of {cs['points_total']} sparse points kept ({cs['rule']}; "
              f"{res['points_in_bounds']} inside the served bounds), {cs['registered_images']} registered images, "
              f"{cs['observations']} observations; median reprojection error {cs['median_reprojection_px']:.2f} px. "
              f"Radius range {res['radius_range'][0]:.4f} .. {res['radius_range'][1]:.4f} world units; sight lines "
              f"stop {res['stop_short']:.4f} short of their point."), "",
              ("What the figures mean: every sparse point is on a real surface, so a served distance above the "
              "distance to the nearest one is clearance that is certainly not there (the first figure can only "
              "under-count: the map may be wrong where no point was triangulated). Every camera saw its points "
              "through empty space, so a sight line served as occupied is matter the map invented (fog, floaters, "
              "a wall painted in front of the camera)."), ""]
    if picture is not None:
        lines += [f"![slices]({picture.name})", ""]
    out.mkdir(parents=True, exist_ok=True)
    md = out / f"capture-{name}.md"
    md.write_text("\n".join(lines))
    (out / f"capture-{name}.json").write_text(json.dumps({"name": name, "command": command, "commit": git_commit(),
                                                           "failures": fails, **res}, indent=2, default=str) + "\n")
    return md


#: The overlay's keys (``capture-NAME.npz``), all world units in the served frame: what
#: ``nerfgrad-view --capture FILE`` draws over the scene.
OVERLAY_KEYS = ("cameras", "points", "flagged", "uncarved", "sight_lines")


def write_overlay(path: Path, scene: str, version: str, cap: Capture, arrays: dict, res: dict,
                  max_lines: int = 400) -> Path:
    """The evidence as arrays for the viewer (:data:`OVERLAY_KEYS`): the cameras' centres, the kept
    sparse points in the bounds, the query points where the map claims more clearance than the
    capture allows, the sight-line samples it fills, and a few sight lines (K, 2, 3); with the
    scene's name and version, and the two figures. numpy only, so the client reads it without the
    pipeline."""
    lines = arrays["lines"]
    if len(lines) > max_lines:
        lines = lines[np.linspace(0, len(lines) - 1, max_lines).round().astype(int)]
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, cameras=cap.centres.astype(np.float32),
                        points=cap.points[arrays["inbox"]].astype(np.float32),
                        flagged=arrays["q"][arrays["flagged"]].astype(np.float32),
                        uncarved=arrays["s"][~arrays["free"]].astype(np.float32),
                        sight_lines=np.asarray(lines, dtype=np.float32), scene=np.array(scene), version=np.array(version),
                        lower_bound=np.array(np.nan if res["lower_bound_false_free"] is None
                                             else res["lower_bound_false_free"]),
                        carved=np.array(np.nan if res["carved_share"] is None else res["carved_share"]))
    return path


def check_scene(scene_name: str, data: str | Path, *, scenes: str | Path | None = None, method: str | None = None,
                margin: float = 0.02, queries: int = 20_000, lines: int = 4000, samples: int = 16,
                seed: int = 3803, slice_z: float | None = None, slice_y: float | None = None,
                truth_file: str | Path | None = None, out: str | Path = "runs/reports",
                command: str = "") -> tuple[dict, Path]:
    """What ``nerfgrad eval-capture`` runs: (the figures, the report's path). CaptureError for a
    bad capture and SceneError for a scene that cannot be served, both before anything is written."""
    from nerfgrad.engine import Engine
    from nerfgrad.groundtruth import AnalyticTruth
    from nerfgrad.scene import default_scenes_dir, load_scene

    cap = read_capture(data, margin)
    scene = load_scene(scenes or default_scenes_dir(), scene_name)
    engine = Engine(scene)
    try:
        engine.method(method)
    except ValueError as e:
        raise CaptureError(str(e)) from None

    def served(p: np.ndarray) -> np.ndarray:
        out_ = np.empty(len(p))
        for i in range(0, len(p), 65536):
            out_[i:i + 65536] = engine.esdf(p[i:i + 65536].astype(np.float32), method).numpy()
        return out_

    root = Path(data) if Path(data).is_dir() else Path(data).parent
    tf = Path(truth_file) if truth_file else root / "environment.json"
    truth = AnalyticTruth.from_environment(tf).signed_distance if tf.is_file() else None
    lo, hi = np.asarray(scene.bounds.lo, dtype=np.float64), np.asarray(scene.bounds.hi, dtype=np.float64)
    rr = (float(scene.radius_range.world[0]), float(scene.radius_range.world[1]))
    res, arrays = evaluate_capture(served, cap, lo, hi, rr, margin, queries, lines, samples, seed, truth)
    res["method"] = engine.method(method)
    res["truth"] = str(tf) if truth is not None else None
    inb = cap.points[arrays["inbox"]]
    z = float(np.median(inb[:, 2]) + 0.25 * (hi[2] - lo[2])) if slice_z is None else slice_z
    z = float(np.clip(z, lo[2], hi[2]))
    y = float(np.median(inb[:, 1])) if slice_y is None else slice_y
    out = Path(out)
    pic = slice_picture(out / f"capture-{scene.name}.png", served, cap, arrays, lo, hi, rr[1], z, y)
    write_overlay(out / f"capture-{scene.name}.npz", scene.name, scene.version, cap, arrays, res)
    return res, write_report(scene.name, res, out, command, pic)


def summary_line(name: str, res: dict, report: Path) -> str:
    fails = failures(res)
    return (f"{name}: lower bound on false-free {_pct(res['lower_bound_false_free'])}, carved "
            f"{_pct(res['carved_share'])} ({'passes' if not fails else 'FAILS'}); {report}")
