"""Evaluation of the reactive planner: ``nerfgrad eval-planning``.

Many seeded start/goal pairs in free space, driven in one batched rollout by the resolved RMP
(rmp.py), judged against a ground-truth ESDF that the policy never sees (the kd-tree over baked
NeRF points for a real scene, exact shapes for tests). Reports the success rate, ground-truth
collisions, minimum clearance, path length over straight-line distance and control steps/s,
with 3-D pictures of trajectories over the scene's occupied points (like the paper's Fig. 1).

The policy side is a ``distance_and_gradient`` callable (the engine's one forward + one
backward pass, or an analytic SDF); the judge side is a numpy ``signed_distance`` callable.
All lengths are world units, times seconds; gradients point away from obstacles.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from nerfgrad.groundtruth import AnalyticTruth, Box, Sphere
from nerfgrad.model.fields import DistanceAndGradient
from nerfgrad.motion.guide import FreeSpaceGrid, GuideConfig, follower
from nerfgrad.motion.rmp import RmpParams, RolloutResult, rollout
from nerfgrad.pipeline import REPORTS_DIR

#: points (N,3) float64 world units -> ground-truth ESDF (N,), positive outside obstacles
SignedDistance = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class EvalConfig:
    """What is evaluated and how it is judged (world units, seconds)."""

    pairs: int = 200
    seed: int = 0
    lo: tuple[float, float, float] = (-1.4, -1.4, -1.4)  # box that starts and goals are drawn in
    hi: tuple[float, float, float] = (1.4, 1.4, 1.4)
    margin: float = 0.1  # starts and goals have ground-truth clearance above this
    min_separation: float = 1.0  # |goal - start| at least this
    crossing_fraction: float = 0.6  # share of the random pairs whose straight line hits the model
    passages: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()  # (a, b) per passage
    passage_fraction: float = 0.15  # share of all pairs drawn through the passages, when there are any
    passage_jitter: float = 0.05  # passage pairs: a and b moved by up to this much per axis
    collision_margin: float = 0.01  # ground-truth ESDF <= this counts as a collision
    subsamples: int = 4  # ground-truth checks per control step along each segment
    max_steps: int = 3000
    tolerance: float = 0.05
    speed_tolerance: float = 0.1
    stall_time: float = 5.0
    stall_progress: float = 0.01
    policy_collision_distance: float = 0.0  # the policy's own "collided" threshold on its distance
    bench_robots: tuple[int, ...] = (1, 1024)
    bench_steps: int = 100
    plots: int = 6
    guide: str = "grid"  # "grid": follow a path on the served distance's grid (nerfgrad.motion.guide); "none": pure RMP


# ----------------------------------------------------------------------------------------------
# Analytic scenes: an exact SDF and gradient in torch, for tests and a network-free demo.


def _sdf_torch(shapes: Sequence[object], x: torch.Tensor) -> torch.Tensor:
    ds = []
    for s in shapes:
        if isinstance(s, Sphere):
            ds.append(torch.linalg.vector_norm(x - x.new_tensor(s.centre), dim=-1) - s.radius)
        elif isinstance(s, Box):
            q = (x - x.new_tensor(s.centre)).abs() - x.new_tensor(s.half)
            ds.append(torch.linalg.vector_norm(q.clamp_min(0.0), dim=-1) + q.max(-1).values.clamp_max(0.0))
        else:
            raise TypeError(f"unsupported analytic shape {type(s).__name__}")
    return torch.stack(ds).min(0).values


def analytic_distance_and_gradient(truth: AnalyticTruth) -> DistanceAndGradient:
    """The exact ESDF of a union of spheres and boxes and its gradient (autograd, one backward
    pass, pointing away from obstacles): the policy's input without a network."""

    def dg(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = points.detach().to(torch.float32).requires_grad_(True)
        with torch.enable_grad():
            d = _sdf_torch(truth.shapes, x)
            (grad,) = torch.autograd.grad(d.sum(), x)
        return d.detach(), grad

    return dg


def demo_scene() -> AnalyticTruth:
    """A Lego-sized toy loader (about 1.8 x 1.6 x 1.2 units): body, cabin, engine block, a thin
    shovel plate, a sphere and a beam, so that straight lines across it meet flat faces, edges,
    thin parts and a gap."""
    return AnalyticTruth([
        Box((0.0, 0.0, -0.3), (0.6, 0.4, 0.2)),  # body
        Box((-0.2, 0.0, 0.15), (0.22, 0.3, 0.25)),  # cabin
        Box((0.85, 0.0, -0.15), (0.03, 0.55, 0.3)),  # shovel: a thin plate
        Sphere((0.35, 0.0, 0.15), 0.22),  # engine dome
        Box((0.45, 0.0, 0.35), (0.3, 0.04, 0.04)),  # arm: a thin beam
        Sphere((-0.7, 0.5, -0.35), 0.15),  # a wheel
        Sphere((-0.7, -0.5, -0.35), 0.15),
    ])


def surface_points(signed_distance: SignedDistance, lo: Sequence[float], hi: Sequence[float],
                   n: int = 40_000, band: float = 0.02, seed: int = 0) -> np.ndarray:
    """Points within ``band`` of the zero level set, for pictures of an analytic scene."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    got = 0
    for _ in range(200):
        x = rng.uniform(lo, hi, size=(200_000, 3))
        keep = x[np.abs(signed_distance(x)) < band]
        out.append(keep)
        got += len(keep)
        if got >= n:
            break
    return np.concatenate(out)[:n]


# ----------------------------------------------------------------------------------------------
# Ground truth judging.


def segment_clearance(signed_distance: SignedDistance, a: np.ndarray, b: np.ndarray, subsamples: int) -> np.ndarray:
    """Minimum ground-truth ESDF over ``subsamples`` evenly spaced points of each segment a->b
    (the end point included, the start excluded: it was checked as the previous end)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    t = (np.arange(1, subsamples + 1) / subsamples)[:, None, None]
    pts = a[None] + t * (b - a)[None]
    return signed_distance(pts.reshape(-1, 3)).reshape(subsamples, -1).min(0)


def straight_line_clearance(signed_distance: SignedDistance, a: np.ndarray, b: np.ndarray, spacing: float = 0.01) -> np.ndarray:
    """Minimum ground-truth ESDF along straight segments a->b, sampled every ``spacing`` units."""
    if len(a) == 0:
        return np.empty(0)
    k = max(2, int(math.ceil(np.linalg.norm(b - a, axis=-1).max() / spacing)) + 1)
    return np.minimum(signed_distance(a), segment_clearance(signed_distance, a, b, k))


#: draws of 4 * pairs + 64 uniform points after which a box with not one free point among them is
#: refused as having no free space (an opaque block), rather than after all 1000 draws
NO_FREE_DRAWS = 10


@dataclass(frozen=True)
class Pairs:
    """Seeded start/goal pairs (world units) and what each tests: ``crossing``, a straight line
    through an obstacle; ``passage``, drawn through one of the scene's passages (a gate, a
    doorway); neither, a way around. ``unseen_excluded``: drawn free points that were dropped
    because no training camera saw them."""

    starts: np.ndarray  # (N, 3)
    goals: np.ndarray  # (N, 3)
    crossing: np.ndarray  # (N,) bool
    passage: np.ndarray  # (N,) bool
    unseen_excluded: int = 0


def sample_pairs(signed_distance: SignedDistance, cfg: EvalConfig,
                 seen: Callable[[np.ndarray], np.ndarray] | None = None) -> Pairs:
    """Seeded start/goal pairs in free space (clearance > margin, |goal-start| >= min_separation).

    With ``cfg.passages``, a share ``passage_fraction`` of the pairs goes through them, round
    robin and in both directions, each end jittered by up to ``passage_jitter`` per axis. Of the
    rest, a share ``crossing_fraction`` has a straight line that passes through an obstacle (these
    test avoidance); the others go around the scene. With ``seen`` ((N,3) -> (N,) bool), every
    start and goal is a point some training camera saw. Why: a map built from images knows nothing
    of space no camera saw, and the served distance calls it occupied by design (``nerfgrad build
    --unseen occupied``), so a pair that starts or ends there tests the camera rig, not the planner.
    """
    rng = np.random.default_rng(cfg.seed)
    n_pass = int(round(cfg.passage_fraction * cfg.pairs)) if cfg.passages else 0
    n_cross = int(round(cfg.crossing_fraction * (cfg.pairs - n_pass)))
    want = {"passage": n_pass, True: n_cross, False: cfg.pairs - n_pass - n_cross}
    got: dict[object, list[tuple[np.ndarray, np.ndarray]]] = {k: [] for k in want}
    excluded = 0

    def keep(pts: np.ndarray) -> np.ndarray:
        nonlocal excluded
        ok = signed_distance(pts) > cfg.margin
        if seen is not None and ok.any():
            vis = np.zeros(len(pts), dtype=bool)
            vis[ok] = seen(pts[ok])
            excluded += int((ok & ~vis).sum())
            ok &= vis
        return ok

    drawn = 0
    for attempt in range(1000):
        if attempt == NO_FREE_DRAWS and drawn == 0:  # a map with no free space: say so now, not after 1000 draws
            raise RuntimeError(f"no free space to plan in: none of the {NO_FREE_DRAWS * (4 * cfg.pairs + 64)} points "
                               f"drawn uniformly in the box has ground-truth clearance above margin {cfg.margin}"
                               + (" where a training camera saw" if seen is not None else ""))
        if len(got["passage"]) < n_pass:
            n_p, j0 = len(cfg.passages), len(got["passage"])
            ends = np.array([cfg.passages[j % n_p][::1 if (j // n_p) % 2 == 0 else -1]  # both ways, in turn
                             for j in range(j0, j0 + 2 * n_pass)], dtype=np.float64)  # (M, 2, 3): start, goal
            ends = ends + rng.uniform(-cfg.passage_jitter, cfg.passage_jitter, size=ends.shape)
            ok = keep(ends[:, 0]) & keep(ends[:, 1])
            for s, g in ends[ok][: n_pass - len(got["passage"])]:
                got["passage"].append((s, g))
        pts = rng.uniform(cfg.lo, cfg.hi, size=(4 * cfg.pairs + 64, 3))
        pts = pts[keep(pts)]
        drawn += len(pts)
        m = len(pts) // 2
        s, g = pts[:m], pts[m: 2 * m]
        ok = np.linalg.norm(g - s, axis=-1) >= cfg.min_separation
        s, g = s[ok], g[ok]
        crossing = straight_line_clearance(signed_distance, s, g) <= cfg.collision_margin
        for i in range(len(s)):
            c = bool(crossing[i])
            if len(got[c]) < want[c]:
                got[c].append((s[i], g[i]))
        if all(len(got[c]) >= want[c] for c in want):
            break
    else:
        raise RuntimeError(f"could not draw {cfg.pairs} pairs: the free space is too small for margin {cfg.margin}"
                           + (" among the points the training cameras saw" if seen is not None else ""))
    rows = [(s, g, c) for c in want for s, g in got[c]]
    order = np.random.default_rng(cfg.seed + 1).permutation(len(rows))
    rows = [rows[i] for i in order]
    starts, goals = np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])
    passage = np.array([r[2] == "passage" for r in rows])
    crossing = np.array([r[2] is True for r in rows])
    if passage.any():  # a passage pair crosses when its jittered line happens to clip a side
        crossing[passage] = straight_line_clearance(signed_distance, starts[passage], goals[passage]) <= cfg.collision_margin
    return Pairs(starts, goals, crossing, passage, excluded)


def environment_passages(path: str | Path) -> tuple[tuple[tuple[float, ...], tuple[float, ...]], ...]:
    """The (a, b) end points of every passage an ``environment.json`` of ``python -m tools.synth``
    names (none in one written before passages were); world units."""
    f = Path(path)
    try:
        return tuple((tuple(map(float, q["a"])), tuple(map(float, q["b"])))
                     for q in json.loads(f.read_text()).get("passages", []))
    except (OSError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{f}: unreadable passages ({e})") from None


def ground_truth_check(signed_distance: SignedDistance, cfg: EvalConfig) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """A rollout's collision check: the segment comes within collision_margin of an obstacle."""

    def check(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        c = segment_clearance(signed_distance, a.detach().double().numpy(), b.detach().double().numpy(), cfg.subsamples)
        return torch.from_numpy(c <= cfg.collision_margin)

    return check


def path_ground_truth_clearance(signed_distance: SignedDistance, res: RolloutResult, subsamples: int) -> np.ndarray:
    """Per robot: the minimum ground-truth ESDF over the whole sub-sampled path."""
    pos = res.positions.double().numpy()
    out = np.empty(len(pos))
    for i in range(len(pos)):
        p = pos[i, : int(res.steps[i]) + 1]
        c = signed_distance(p[:1])
        if len(p) > 1:
            c = np.minimum(c.min(), segment_clearance(signed_distance, p[:-1], p[1:], subsamples).min())
        out[i] = float(np.min(c))
    return out


# ----------------------------------------------------------------------------------------------
# Speed.


def control_rate(distance_and_gradient: DistanceAndGradient, params: RmpParams, starts: np.ndarray,
                 goals: np.ndarray, robots: int, steps: int) -> dict[str, float]:
    """Control steps/s for ``robots`` robots at once: each step is one distance_and_gradient call
    plus one policy evaluation and integration for all of them. Nobody stops early."""
    idx = np.arange(robots) % len(starts)
    kw = dict(dt=params.dt, tolerance=1e-12, speed_tolerance=1e-12, stall_time=1e9, record=False)
    rollout(distance_and_gradient, starts[idx[:1]], goals[idx[:1]], params, max_steps=3, **kw)  # warm-up
    t0 = time.perf_counter()
    res = rollout(distance_and_gradient, starts[idx], goals[idx], params, max_steps=steps, **kw)
    wall = time.perf_counter() - t0
    return {"robots": robots, "steps": steps, "seconds": wall, "steps_per_s": res.calls / wall,
            "robot_steps_per_s": float(res.steps.sum()) / wall, "collided_or_stopped": int((res.steps < steps).sum())}


# ----------------------------------------------------------------------------------------------
# The evaluation.


@dataclass
class PlanningReport:
    name: str
    params: dict
    config: dict
    summary: dict
    per_pair: list[dict] = field(default_factory=list)
    images: list[str] = field(default_factory=list)
    command: str = ""  # the command line that produced it, when run from the CLI


def _percentiles(v: np.ndarray) -> dict[str, float]:
    if len(v) == 0:
        return {}
    q = (0, 5, 25, 50, 75, 95, 100)
    return {f"p{p}": float(x) for p, x in zip(q, np.percentile(v, q))}


def evaluate_planning(distance_and_gradient: DistanceAndGradient, signed_distance: SignedDistance,
                      occupied_points: np.ndarray, params: RmpParams = RmpParams(),
                      cfg: EvalConfig = EvalConfig(), out_dir: Path | str | None = None,
                      name: str = "scene", progress: bool = True, command: str = "",
                      guide_grid: FreeSpaceGrid | None = None,
                      seen: Callable[[np.ndarray], np.ndarray] | None = None) -> PlanningReport:
    """Run cfg.pairs seeded start/goal pairs batched and judge them with the ground truth
    (``seen``: starts and goals only where a training camera saw, see :func:`sample_pairs`).

    A pair succeeds when its robot "reached" the goal and its sub-sampled path never came within
    collision_margin of an obstacle by the ground truth. Writes planning-<name>.{json,md} and
    PNGs into ``out_dir`` when given.
    """
    torch.manual_seed(cfg.seed)
    pairs = sample_pairs(signed_distance, cfg, seen)
    starts, goals, crossing, passage = pairs.starts, pairs.goals, pairs.crossing, pairs.passage
    if (cfg.guide == "grid") != (guide_grid is not None):
        raise ValueError(f"guide {cfg.guide!r} needs {'a' if cfg.guide == 'grid' else 'no'} guide grid")
    t_guide = time.perf_counter()
    guide = follower(guide_grid, starts, goals)
    t_guide = time.perf_counter() - t_guide
    bar = tqdm(total=cfg.max_steps, desc=f"rollout {name} ({len(starts)} robots)", disable=not progress, leave=False)
    t0 = time.perf_counter()
    res = rollout(distance_and_gradient, starts, goals, params, dt=params.dt, max_steps=cfg.max_steps,
                  tolerance=cfg.tolerance, speed_tolerance=cfg.speed_tolerance, stall_time=cfg.stall_time,
                  stall_progress=cfg.stall_progress, collision_distance=cfg.policy_collision_distance,
                  collision_check=ground_truth_check(signed_distance, cfg), guide=guide,
                  on_step=lambda t, n: (bar.update(1), bar.set_postfix(active=n)))
    wall = time.perf_counter() - t0
    bar.close()
    gt_clear = path_ground_truth_clearance(signed_distance, res, cfg.subsamples)
    status = np.array(res.status)
    collided = gt_clear <= cfg.collision_margin
    success = (status == "reached") & ~collided
    straight = np.linalg.norm(goals - starts, axis=-1)
    ratio = res.path_length.double().numpy() / straight
    bench = [control_rate(distance_and_gradient, params, starts, goals, n, cfg.bench_steps) for n in cfg.bench_robots]

    def rate(mask: np.ndarray) -> float:
        return float(success[mask].mean()) if mask.any() else float("nan")

    summary = {
        "pairs": int(len(starts)),
        "success_rate": float(success.mean()),
        "success_rate_crossing": rate(crossing & ~passage),
        "success_rate_around": rate(~crossing & ~passage),
        "success_rate_passage": rate(passage) if passage.any() else None,
        "crossing_pairs": int((crossing & ~passage).sum()),
        "passage_pairs": int(passage.sum()),
        "seen_only": seen is not None,
        "unseen_excluded": pairs.unseen_excluded,
        "collisions": int(collided.sum()),
        "status": {s: int((status == s).sum()) for s in ("reached", "collided", "stalled", "max_steps")},
        "min_clearance_ground_truth": _percentiles(gt_clear),
        "min_clearance_policy": _percentiles(res.min_clearance.double().numpy()),
        "path_ratio_reached": _percentiles(ratio[success]),
        "steps_reached": _percentiles(res.steps.numpy()[success].astype(float)),
        "rollout_seconds": wall,
        "guide": cfg.guide,
        "guide_config": guide_grid.config.to_dict() if guide_grid is not None else None,
        "guide_paths_found": (int(sum(g is not None for g in guide.paths)) if guide is not None else None),
        "guide_seconds_per_pair": t_guide / len(starts) if guide is not None else None,
        "control_rate": bench,
        "machine": {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                    "torch_threads": torch.get_num_threads()},
    }
    per_pair = [{"start": starts[i].tolist(), "goal": goals[i].tolist(), "crossing": bool(crossing[i]),
                 "passage": bool(passage[i]),
                 "status": res.status[i], "success": bool(success[i]), "steps": int(res.steps[i]),
                 "path_length": float(res.path_length[i]), "straight": float(straight[i]),
                 "min_clearance_ground_truth": float(gt_clear[i])} for i in range(len(starts))]
    report = PlanningReport(name=name, params=params.to_dict(), config=_config_dict(cfg), summary=summary, per_pair=per_pair,
                            command=command)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        report.images = plot_trajectories(res, goals, occupied_points, crossing, success, out, name, cfg.plots,
                                          guide.paths if guide is not None else None, passage)
        write_report(report, out)
    return report


def _config_dict(cfg: EvalConfig) -> dict:
    d = asdict(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


# ----------------------------------------------------------------------------------------------
# Output.


def plot_trajectories(res: RolloutResult, goals: np.ndarray, occupied_points: np.ndarray, crossing: np.ndarray,
                      success: np.ndarray, out: Path, name: str, count: int,
                      paths: Sequence[np.ndarray | None] | None = None,
                      passage: np.ndarray | None = None) -> list[str]:
    """3-D pictures of trajectories over the occupied points, coloured from start (purple) to
    goal (yellow) as in the paper's Figure 1: crossing successes first, then any failures
    (their goal is the star, where they stopped the cross). ``count`` 0: none (a negative slice
    bound would otherwise take every failure but one)."""
    if count <= 0:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    pts = occupied_points[rng.permutation(len(occupied_points))[:8000]] if len(occupied_points) else occupied_points
    chosen = [int(i) for i in np.flatnonzero(passage & success)[:1]] if passage is not None else []  # a passage first
    chosen += [int(i) for i in np.flatnonzero(crossing & success)[: max(1, count - 2 - len(chosen))]]
    chosen += [int(i) for i in np.flatnonzero(~success)[: max(0, count - len(chosen))]]
    chosen += [int(i) for i in np.flatnonzero(success & ~crossing)[: max(0, count - len(chosen))]]
    chosen = list(dict.fromkeys(chosen))[:count]  # a passage pair may cross too
    files = []
    for k, i in enumerate(chosen):
        tr = res.trajectory(int(i))["positions"].numpy()
        fig = plt.figure(figsize=(6, 6))
        ax = fig.add_subplot(projection="3d")
        if len(pts):
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=0.3, c="0.55", alpha=0.25, depthshade=False)
        col = plt.cm.plasma(np.linspace(0.0, 1.0, len(tr)))
        ax.scatter(tr[:, 0], tr[:, 1], tr[:, 2], s=2, c=col, depthshade=False)
        ax.scatter(*tr[0], s=60, c=[col[0]], marker="o", edgecolors="k")
        ax.scatter(*goals[int(i)], s=90, c=[col[-1]], marker="*", edgecolors="k")
        if paths is not None and paths[int(i)] is not None:  # the guide's path, dashed
            ax.plot(*paths[int(i)].T, "--", c="tab:green", lw=1)
        if not success[int(i)]:
            ax.scatter(*tr[-1], s=60, c="red", marker="x")
        ax.set_title(f"{name}: pair {int(i)}, {res.status[int(i)]}, {int(res.steps[int(i)])} steps", fontsize=9)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
        lim = np.abs(np.concatenate([pts, tr, goals[int(i)][None]]) if len(pts) else tr).max()
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_zlim(-lim, lim)
        f = out / f"planning-{name}-{k}.png"
        fig.savefig(f, dpi=80, bbox_inches="tight")  # ~70 KB a picture: the few a doc shows are committed
        plt.close(fig)
        files.append(f.name)
    return files


def write_report(report: PlanningReport, out: Path) -> tuple[Path, Path]:
    js = out / f"planning-{report.name}.json"
    js.write_text(json.dumps(asdict(report), indent=1))
    s = report.summary
    lines = [f"# Reactive planning on `{report.name}`", "",
             f"{s['pairs']} seeded start/goal pairs ({s['crossing_pairs']} whose straight line passes through the model"
             + (f", {s['passage_pairs']} through the scene's passages" if s.get("passage_pairs") else "") + "), "
             "one batched rollout of the resolved RMP (goal attractor + obstacle avoidance), judged with the "
             "ground-truth ESDF along sub-sampled segments. Units: world units and seconds.", "",
             *([f"Starts and goals are points some training camera saw ({s['unseen_excluded']} drawn free points no "
                "camera saw were dropped): the served distance calls unseen space occupied by design.", ""]
               if s.get("seen_only") else []),
             (f"Guide: `grid` ({s['guide_paths_found']} of {s['pairs']} pairs got a path, "
              f"{1e3 * s['guide_seconds_per_pair']:.0f} ms per pair): the goal attractor follows a shortest clear "
              "path on a grid of the served distance (nerfgrad/motion/guide.py; dashed green in the pictures), the "
              "obstacle policy reacts to the served distance and gradient at every step as without it."
              if s.get("guide") == "grid" else
              "Guide: `none`: the pure reactive RMP of docs/rmp.md, the goal attractor pulling straight at the goal."), "",
             "| metric | value |", "|---|---|",
             f"| success rate (reached, no collision) | {s['success_rate']:.1%} |",
             f"| success rate, crossing pairs | {s['success_rate_crossing']:.1%} |",
             f"| success rate, pairs around | {s['success_rate_around']:.1%} |",
             *([f"| success rate, pairs through a passage | {s['success_rate_passage']:.1%} |"]
               if s.get("success_rate_passage") is not None else []),
             f"| ground-truth collisions | {s['collisions']} |",
             f"| status counts | {', '.join(f'{k} {v}' for k, v in s['status'].items())} |"]
    for key, label in (("min_clearance_ground_truth", "min clearance (ground truth)"),
                       ("min_clearance_policy", "min clearance (policy's distance)"),
                       ("path_ratio_reached", "path length / straight line (successes)"),
                       ("steps_reached", "control steps to reach")):
        p = s[key]
        if p:
            lines.append(f"| {label}, p0/p5/p50/p95 | {p['p0']:.3f} / {p['p5']:.3f} / {p['p50']:.3f} / {p['p95']:.3f} |")
    for b in s["control_rate"]:
        lines.append(f"| control steps/s, {b['robots']} robot(s) | {b['steps_per_s']:.0f} "
                     f"({b['robot_steps_per_s']:.0f} robot-steps/s) |")
    m = s.get("machine")
    if m:
        lines += ["", f"Control rates: the batched policy (one distance-and-gradient call + rmp_step + Euler step for "
                      f"all robots) on {m['processor']}, {m['cpus']} CPUs, {m['torch_threads']} torch thread(s); "
                      "other work on the machine only adds time."]
    if report.command:
        lines += ["", f"Command: `{report.command}`"]
    lines += ["", "Parameters: `" + json.dumps(report.params) + "`", "",
              "Config: `" + json.dumps(report.config) + "`", ""]
    lines += [f"![trajectory]({f})" for f in report.images]
    md = out / f"planning-{report.name}.md"
    md.write_text("\n".join(lines) + "\n")
    return js, md


# ----------------------------------------------------------------------------------------------
# Entry point.


def plan_on_scene(scene_name: str, cfg: EvalConfig, *, scenes: str | Path | None = None, work: str | Path | None = None,
                  truth: str | Path | None = None, anywhere: bool = False, overrides: dict | None = None,
                  out: str | Path = REPORTS_DIR, progress: bool = True, command: str = "") -> PlanningReport:
    """Reactive planning on a served scene, judged by its bake's kd-tree ground truth or, with
    ``truth`` (an environment.json of tools.synth), by the world's exact shapes.

    The function ``nerfgrad eval-planning SCENE`` runs, and the one ``nerfgrad build`` calls in
    process for its smoke test (nerfgrad.commands.build). Raises ValueError on a bad environment
    file or RMP overrides, SceneError on a scene that cannot be served."""
    from nerfgrad.engine import Engine
    from nerfgrad.pipeline.stages import load_truth
    from nerfgrad.scene import default_scenes_dir, load_scene
    from nerfgrad.serving.motion import collision_distance

    seen = None
    scene = load_scene(scenes or default_scenes_dir(), scene_name)
    name = scene.name
    engine = Engine(scene)
    work = Path(work) if work else Path("runs") / f"bake-{name}"
    if truth:  # the world's own geometry judges, not the NeRF's bake of it
        exact = AnalyticTruth.from_environment(truth)
        sd = exact.signed_distance
        occupied = surface_points(sd, scene.bounds.lo, scene.bounds.hi, n=20_000)
        name = f"{scene.name}-exact"
        cfg = replace(cfg, passages=environment_passages(truth))
        from nerfgrad.evaluation.geometry import observed, training_cameras

        cams = training_cameras(Path(truth))
        if cams is not None and not anywhere:
            seen = lambda q: observed(q, exact, *cams)  # noqa: E731
    else:
        gt, _ = load_truth(work)
        sd, occupied = gt.signed_distance, gt.points
    dg = engine.distance_and_gradient
    params = RmpParams.for_scene(scene.rmp, overrides)
    if scene.distance.method == "bisection":  # clamped to the trained radius range
        params.check_influence_radius(scene.radius_range.world[1])
    # the same "collided" rule as REST /plan and gRPC Rollout (the bisection distance's floor)
    cfg = replace(cfg, policy_collision_distance=collision_distance(scene))
    pad = 0.1  # keep starts and goals a little inside the box the head was trained on
    cfg = replace(cfg, lo=tuple(v + pad for v in scene.bounds.lo), hi=tuple(v - pad for v in scene.bounds.hi))
    esdf = lambda p: engine.esdf(p).numpy()  # noqa: E731
    return _run(dg, sd, occupied, params, cfg, esdf, (scene.bounds.lo, scene.bounds.hi), name, out, progress,
                command, seen)


def _run(dg: DistanceAndGradient, sd: SignedDistance, occupied: np.ndarray, params: RmpParams, cfg: EvalConfig,
         esdf: Callable[[np.ndarray], np.ndarray], bounds: tuple, name: str, out: str | Path, progress: bool,
         command: str, seen: Callable[[np.ndarray], np.ndarray] | None) -> PlanningReport:
    """The guide grid (when the guide is on), then the rollouts and the report."""
    grid = None
    if cfg.guide == "grid":
        grid = FreeSpaceGrid.build(esdf, *bounds, GuideConfig())
    if cfg.guide == "none":
        name = f"{name}-rmp-only"
    return evaluate_planning(dg, sd, occupied, params, cfg, out_dir=out, name=name, progress=progress,
                             command=command, guide_grid=grid, seen=seen)


def plan_analytic(cfg: EvalConfig, *, overrides: dict | None = None, out: str | Path = REPORTS_DIR,
                  progress: bool = True, command: str = "") -> PlanningReport:
    """Reactive planning on the built-in analytic toy scene, its exact SDF both policy and judge (no
    network): ``nerfgrad eval-planning --analytic``. Raises ValueError on bad RMP overrides."""
    truth = demo_scene()
    occupied = surface_points(truth.signed_distance, cfg.lo, cfg.hi, n=8000)
    return _run(analytic_distance_and_gradient(truth), truth.signed_distance, occupied, RmpParams().replace(overrides),
                cfg, lambda q: truth.signed_distance(q.astype(np.float64)), ((-1.5,) * 3, (1.5,) * 3), "analytic",
                out, progress, command, None)
