"""OMPL planners on a served scene: the client-side DistanceCache against one request per state.

    .venv/bin/python -m bench.ompl_cache --scene lego --data data/nerf_synthetic/lego
    .venv/bin/python -m bench.ompl_cache --scenes scenes --scene floor --truth data/synth/floor/environment.json

One real server (``nerfgrad serve``, one torch thread, tools.testing.serve_process), driven from
this process over gRPC. The same seeded start/goal problems are planned twice per planner
(RRT* and PRM), for the same wall time each:

- **cache**: nerfgrad_client.ompl, the validators over one DistanceCache for the whole run
  (prefetched once: a 40^3 lattice over the planning box, counted apart), motions checked by
  sphere tracing;
- **per-state**: one Esdf request per state the planner asks about, and OMPL's own way of
  checking a motion (states along it at the space's resolution, one request each).

Reported per mode: validity checks per second (the planner's questions, isValid and checkMotion
calls, each counted once; the per-state mode's motion checks count once too, however many
states they ask), server requests and points per plan, plans found, path length, and the path's
clearance by the served distance and by ground truth (``--data``: the visual hull of the data
set's masks, a superset of the object; ``--truth``: the exact shapes of a tools.synth scene).

The safety check: every state and every motion the cache called free is asked of the server
again, directly: each state, and each motion at points ``--spacing`` apart (0.005 units). A
false free is one the server calls occupied (d <= margin). The target is 0, over every plan.

Writes ``--json`` and ``--md`` (default runs/reports/ompl-SCENE.*) and a picture of the paths.
Timings depend on the machine and what else runs on it: the ratio is what this run measured.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from bench.harness import ROOT, machine_line, stamp, write_json
from tools.testing import serve_process
from nerfgrad_client import CacheStats, DistanceCache, GrpcClient
from nerfgrad_client import ompl as ng_ompl
from nerfgrad_client.ompl import Counters, ob

PLANNERS = ("rrtstar", "prm")
SPACING = 0.005  # world units between the points a free motion is re-checked at
PREFETCH = 40


# --- ground truth ------------------------------------------------------------------------------

def hull_truth(data: Path, lo: np.ndarray, hi: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Distance to the visual hull of the data set's masks (128^3 cells, neither masks nor cells
    dilated): a superset of the object (it fills concavities no view sees into), the stand-in for
    a surface nobody has. Distance from a point to the nearest occupied cell's centre, less half a
    cell diagonal; 0 inside."""
    from scipy.spatial import cKDTree

    from nerfgrad.pipeline.nerf.datasets import read_dataset
    from nerfgrad.pipeline.nerf.render import visual_hull

    ds = read_dataset(data, 100, ("train",))
    v = ds.train
    grid = visual_hull(v.alpha, v.c2w, v.intrinsics, res=128, lo=tuple(lo), hi=tuple(hi), pad_px=0, dilate_cells=0)
    centres = grid.cell_centres().reshape(-1, 3)[grid.occupied.reshape(-1)].numpy().astype(np.float64)
    half_diag = 0.5 * math.sqrt(3) * float(np.max(hi - lo)) / 128
    tree = cKDTree(centres)
    return lambda p: np.maximum(tree.query(np.asarray(p, dtype=np.float64), workers=1)[0] - half_diag, 0.0)


def exact_truth(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    from nerfgrad.groundtruth import AnalyticTruth

    t = AnalyticTruth.from_environment(path)
    return lambda p: t.signed_distance(np.asarray(p, dtype=np.float64))


# --- the per-state baseline -----------------------------------------------------------------------

class PerStateChecker(ob.StateValidityChecker):
    """One Esdf request per state: what a planner gets from the bare client."""

    def __init__(self, si: Any, client: GrpcClient, scene: str, margin: float, counters: Counters,
                 asked: CacheStats) -> None:
        super().__init__(si)
        self.client, self.scene, self.margin, self.counters, self.asked = client, scene, margin, counters, asked

    def isValid(self, s: Any) -> bool:
        t = time.perf_counter()
        d = float(self.client.esdf(self.scene, [(s[0], s[1], s[2])], method="bisection")[0])
        waited = time.perf_counter() - t
        self.asked.requests += 1  # counted as the cache counts its own (CacheStats)
        self.asked.request_seconds += waited
        self.counters.states += 1
        self.counters.seconds += waited
        return bool(d > self.margin)


class PerStateMotions(ob.MotionValidator):
    """OMPL's DiscreteMotionValidator, in Python so that it can be counted: the end state, then the
    states along the motion at the space's validity resolution, stopping at the first invalid."""

    def __init__(self, si: Any, checker: PerStateChecker, counters: Counters) -> None:
        super().__init__(si)
        self.si, self.checker, self.counters = si, checker, counters

    def checkMotion(self, s1: Any, s2: Any, *_: Any) -> bool:
        self.counters.motions += 1
        states = self.counters.states
        try:
            if not self.checker.isValid(s2):
                return False
            n = self.si.getStateSpace().validSegmentCount(s1, s2)
            a = np.array((s1[0], s1[1], s1[2]))
            b = np.array((s2[0], s2[1], s2[2]))
            st = self.si.allocState()
            for j in range(1, n):
                p = a + (b - a) * (j / n)
                st[0], st[1], st[2] = float(p[0]), float(p[1]), float(p[2])
                if not self.checker.isValid(st):
                    return False
            return True
        finally:
            self.counters.states = states  # the motion's states are this one check, not more


def per_state_problem(client: GrpcClient, scene: str, cache: DistanceCache, margin: float,
                      asked: CacheStats, lo: np.ndarray, hi: np.ndarray) -> ng_ompl.Problem:
    p = ng_ompl.problem(cache, margin, lo=lo, hi=hi)  # the same space and bounds; its validators replaced below
    checker = PerStateChecker(p.si, client, scene, margin, p.counters, asked)
    p.si.setStateValidityChecker(checker)
    p.si.setMotionValidator(PerStateMotions(p.si, checker, p.counters))
    p.si.setup()
    return p


# --- recording what the cache called free ---------------------------------------------------------

@dataclass
class Record:
    states: list[tuple[float, float, float]] = field(default_factory=list)
    motions: list[tuple[tuple[float, ...], tuple[float, ...]]] = field(default_factory=list)
    #: motions the cache could not settle without asking the server (free or not): what the
    #: requests per plan are spent on
    asked: list[tuple[tuple[float, ...], tuple[float, ...]]] = field(default_factory=list)
    checked_motions: int = 0


def record_frees(p: ng_ompl.Problem, rec: Record) -> None:
    """Wrap the cache's validators so that every state and motion they call free is kept."""
    sv, mv = p.si.getStateValidityChecker(), p.si.getMotionValidator()

    class RecChecker(ng_ompl.ValidityChecker):
        def isValid(self, s: Any) -> bool:
            ok = ng_ompl.ValidityChecker.isValid(self, s)
            if ok:
                rec.states.append((s[0], s[1], s[2]))
            return ok

    class RecMotions(ng_ompl.MotionValidator):
        def checkMotion(self, s1: Any, s2: Any, *_: Any) -> bool:
            r0 = self.cache.stats.requests
            ok = ng_ompl.MotionValidator.checkMotion(self, s1, s2)
            m = ((s1[0], s1[1], s1[2]), (s2[0], s2[1], s2[2]))
            rec.checked_motions += 1
            if ok:
                rec.motions.append(m)
            if self.cache.stats.requests > r0:  # (PRM's second thread may ask in between: a few too many)
                rec.asked.append(m)
            return ok

    p.si.setStateValidityChecker(RecChecker(p.si, sv.cache, sv.margin, p.counters))
    p.si.setMotionValidator(RecMotions(p.si, mv.cache, mv.margin, p.counters))
    p.si.setup()


def along(a: Any, b: Any, spacing: float) -> np.ndarray:
    """The points of the motion a -> b at most ``spacing`` apart, both ends included: where the
    server is asked again about a motion."""
    a_, b_ = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    n = max(2, int(math.ceil(np.linalg.norm(b_ - a_) / spacing)) + 1)
    return a_ + np.linspace(0.0, 1.0, n)[:, None] * (b_ - a_)


def verify(client: GrpcClient, scene: str, rec: Record, margin: float, spacing: float) -> dict[str, Any]:
    """Ask the server directly about everything the cache called free; count what it calls occupied."""
    out: dict[str, Any] = {"states": len(rec.states), "motions": len(rec.motions), "spacing": spacing}
    bad_states = 0
    S = np.asarray(rec.states, dtype=np.float64).reshape(-1, 3)
    for i in range(0, len(S), 50_000):
        bad_states += int((client.esdf(scene, S[i:i + 50_000], method="bisection") <= margin).sum())
    bad_motions, points, worst = 0, 0, math.inf
    batch: list[np.ndarray] = []
    owners: list[int] = []

    def flush() -> None:
        nonlocal bad_motions, points, worst
        if not batch:
            return
        pts = np.concatenate(batch)
        d = np.concatenate([client.esdf(scene, pts[i:i + 50_000], method="bisection")
                            for i in range(0, len(pts), 50_000)])
        points += len(pts)
        worst = min(worst, float(d.min()))
        own = np.concatenate([np.full(len(b), o) for b, o in zip(batch, owners)])
        bad_motions += len(np.unique(own[d <= margin]))
        batch.clear()
        owners.clear()

    for k, (a, b) in enumerate(rec.motions):
        batch.append(along(a, b, spacing))
        owners.append(k)
        if sum(len(x) for x in batch) > 200_000:
            flush()
    flush()
    out.update(false_free_states=bad_states, false_free_motions=bad_motions, motion_points=points,
               min_served_distance_on_free_motions=None if math.isinf(worst) else round(worst, 4))
    return out


def asked_motions(client: GrpcClient, scene: str, rec: Record, margin: float, spacing: float,
                  lipschitz: float) -> dict[str, Any]:
    """Why the cache asks: the motions it could not settle alone, and how near the server's
    obstacles they pass (the least served distance along each, at points ``spacing`` apart). A
    motion passing at d proves free from an answer no farther than (d - margin) / L from its
    nearest point, so a motion that grazes the margin needs an answer almost on it."""
    if not rec.asked:
        return {"motions": 0, "of": rec.checked_motions}
    pts = [along(a, b, spacing) for a, b in rec.asked]
    flat = np.concatenate(pts)
    served = np.concatenate([client.esdf(scene, flat[i:i + 50_000], method="bisection")
                             for i in range(0, len(flat), 50_000)])  # batched, as verify asks
    starts = np.cumsum([0] + [len(p) for p in pts[:-1]])
    d = np.minimum.reduceat(np.asarray(served, dtype=np.float64), starts)
    p5, p50, p95 = (float(v) for v in np.percentile(d, [5, 50, 95]))
    return {"motions": len(d), "of": rec.checked_motions, "share_blocked": round(float(np.mean(d <= margin)), 3),
            "share_within_2_margins": round(float(np.mean(d <= 2 * margin)), 3),
            "least_distance_p5_p50_p95": [round(p5, 4), round(p50, 4), round(p95, 4)],
            "proof_radius_at_p50": round(max(0.0, p50 - margin) / lipschitz, 4)}


# --- problems and the run -----------------------------------------------------------------------

def problems(client: GrpcClient, scene: str, lo: np.ndarray, hi: np.ndarray, n: int, seed: int,
             truth: Callable[[np.ndarray], np.ndarray] | None, clearance: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """n seeded start/goal pairs at least half the box apart, each end clear by ``clearance`` by the
    served distance and by the ground truth."""
    rng = np.random.default_rng(seed)
    inner_lo, inner_hi = lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo)
    c = rng.uniform(inner_lo, inner_hi, (4000, 3))
    ok = client.esdf(scene, c, method="bisection") > clearance
    if truth is not None:
        ok &= truth(c) > clearance
    c = c[ok]
    out = []
    for i in range(len(c)):
        for j in range(i + 1, len(c)):
            if np.linalg.norm(c[i] - c[j]) >= 0.5 * float(np.max(hi - lo)):
                out.append((c[i], c[j]))
                break
        if len(out) == n:
            break
    return out


def path_stats(path: np.ndarray | None, client: GrpcClient, scene: str,
               truth: Callable[[np.ndarray], np.ndarray] | None) -> dict[str, Any]:
    if path is None:
        return {"found": False}
    seg = np.concatenate([a + np.linspace(0.0, 1.0, 200)[:, None] * (b - a) for a, b in zip(path[:-1], path[1:])])
    out = {"found": True, "length": float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()),
           "waypoints": len(path), "min_clearance_served": float(client.esdf(scene, seg, method="bisection").min())}
    if truth is not None:
        out["min_clearance_truth"] = float(truth(seg).min())
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    scenes = args.scenes or ROOT / "scenes"
    results: dict[str, Any] = {"scene": args.scene, "margin": args.margin, "seconds": args.seconds,
                               "clearance_weight": args.clearance_weight, "rewire_factor": args.rewire_factor,
                               "problems": args.problems, "planners": args.planners, "plans": []}
    with serve_process(scenes, ["--threads", "1"]) as srv:
        client = GrpcClient(srv.grpc_target)
        cache = DistanceCache(client, args.scene)
        lo, hi = np.asarray(cache.info.bounds_min), np.asarray(cache.info.bounds_max)
        if args.box:
            lo, hi = np.asarray(args.box[:3]), np.asarray(args.box[3:])
        results["box"] = [lo.tolist(), hi.tolist()]
        slo, shi = np.asarray(cache.info.bounds_min), np.asarray(cache.info.bounds_max)
        truth = (hull_truth(args.data, slo, shi) if args.data else exact_truth(args.truth) if args.truth else None)
        t = time.perf_counter()
        asked = cache.prefetch(lo, hi, n=args.prefetch, refine=args.refine)  # the planner's workspace
        results["prefetch"] = {"points": asked, "refine": args.refine, "requests": cache.stats.requests - 1,
                               "seconds": round(time.perf_counter() - t, 2)}
        probs = problems(client, args.scene, lo, hi, args.problems, args.seed, truth, 0.1)
        rec = Record()
        paths: dict[str, list] = {}
        bar = tqdm(total=len(probs) * len(args.planners) * 2, desc="plans", unit="plan")
        for planner in args.planners:
            for k, (s, g) in enumerate(probs):
                for mode in ("cache", "per-state"):
                    per_state = CacheStats()
                    if mode == "cache":
                        p = ng_ompl.problem(cache, args.margin, clearance_weight=args.clearance_weight, lo=lo, hi=hi,
                                            seed=args.seed + k if not results["plans"] else None)
                        record_frees(p, rec)
                        r0, q0, w0 = cache.stats.requests, cache.stats.asked_points, cache.stats.request_seconds
                    else:
                        p = per_state_problem(client, args.scene, cache, args.margin, per_state, lo, hi)
                    t = time.perf_counter()
                    path = p.solve(s, g, planner=planner, seconds=args.seconds, simplify=True,
                                   rewire_factor=args.rewire_factor)
                    wall = time.perf_counter() - t
                    entry = {"planner": planner, "problem": k, "mode": mode, "wall_s": round(wall, 3),
                             "states": p.counters.states, "motions": p.counters.motions,
                             "checks_per_s": round(p.counters.checks / wall, 1),
                             "requests": (cache.stats.requests - r0) if mode == "cache" else per_state.requests,
                             "request_s": round((cache.stats.request_seconds - w0) if mode == "cache"
                                                else per_state.request_seconds, 4),
                             "validator_s": round(p.counters.seconds, 4), "costs": p.counters.costs,
                             **path_stats(path, client, args.scene, truth)}
                    if mode == "cache":
                        entry["points_asked"] = cache.stats.asked_points - q0
                        paths.setdefault(planner, []).append((s, g, path))
                    else:
                        entry["points_asked"] = per_state.requests  # one point a request
                    results["plans"].append(entry)
                    bar.update()
        bar.close()
        results["verification"] = verify(client, args.scene, rec, args.margin, args.spacing)
        results["asked"] = asked_motions(client, args.scene, rec, args.margin, args.spacing, cache.lipschitz)
        results["cache_stats"] = vars(cache.stats)
        results["lipschitz"] = cache.lipschitz
        results["clip"] = cache.clip if math.isfinite(cache.clip) else None  # None: not clipped
        results["scene_lipschitz"] = cache.info.lipschitz
        results["summary"] = summarise(results["plans"])
        if args.picture:
            pic = Path(ng_ompl.plot_paths(args.picture, cache, paths, args.margin)).resolve()
            results["picture"] = str(pic.relative_to(ROOT)) if pic.is_relative_to(ROOT) else pic.name
    return results


def _waits(ps: list[dict]) -> dict[str, Any]:
    """Where a mode's planning time goes: the share of it spent waiting on the server, and what a
    request cost; and the share spent outside the validators (the planner's own work, the Python
    clearance costs it prices included), with those costs per check. Why: the ratio is checks per
    wall second, so a request that costs more per point (the cache asks many points at once) or
    less (a one-point request on a quiet machine), or planner work that no check causes, moves it
    as much as the requests the cache saves. Plans made before a figure was recorded give None."""
    out: dict[str, Any] = {"server_share": None, "ms_per_request": None, "points_per_request": None,
                           "planner_share": None, "costs_per_check": None}
    wall = sum(p["wall_s"] for p in ps)
    if wall > 0 and all("validator_s" in p for p in ps):
        checks = sum(p["states"] + p["motions"] for p in ps)
        out["planner_share"] = round(max(0.0, wall - sum(p["validator_s"] for p in ps)) / wall, 3)
        out["costs_per_check"] = round(sum(p["costs"] for p in ps) / checks, 1) if checks else None
    if any("request_s" not in p for p in ps):
        return out
    wait = sum(p["request_s"] for p in ps)
    n, pts = sum(p["requests"] for p in ps), sum(p.get("points_asked", 0) for p in ps)
    out.update({"server_share": round(wait / wall, 3) if wall > 0 else None,
                "ms_per_request": round(1e3 * wait / n, 3) if n else None,
                "points_per_request": round(pts / n, 1) if n else None})
    return out


def summarise(plans: list[dict]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for planner in sorted({p["planner"] for p in plans}):
        row: dict[str, Any] = {}
        for mode in ("cache", "per-state"):
            ps = [p for p in plans if p["planner"] == planner and p["mode"] == mode]
            found = [p for p in ps if p["found"]]
            row[mode] = {
                "checks_per_s": round(sum(p["states"] + p["motions"] for p in ps) / sum(p["wall_s"] for p in ps), 1),
                "requests_per_plan": round(float(np.mean([p["requests"] for p in ps])), 1),
                **_waits(ps),
                "found": f"{len(found)}/{len(ps)}",
                "path_length_mean": round(float(np.mean([p["length"] for p in found])), 3) if found else None,
                "min_clearance_served": round(min(p["min_clearance_served"] for p in found), 4) if found else None,
                "min_clearance_truth": (round(min(p["min_clearance_truth"] for p in found), 4)
                                        if found and "min_clearance_truth" in found[0] else None),
            }
        row["ratio"] = round(row["cache"]["checks_per_s"] / max(row["per-state"]["checks_per_s"], 1e-9), 1)
        out[planner] = row
    return out


def markdown(r: dict[str, Any]) -> str:
    s = r["stamp"]
    lines = [f"# OMPL through the DistanceCache on `{r['scene']}`", "",
             f"Command: `{s['command']}` · commit {s['commit']} · machine: {machine_line()} · {s['date']}", "",
             f"{r['problems']} seeded problems x {len(r['planners'])} planners in the box {r['box']}, "
             f"{r['seconds']} s of planning each, "
             f"margin {r['margin']} world units; the cache proves with the Lipschitz bound {r['lipschitz']} of its "
             f"answers clipped at {r['clip'] or 'none (no clip proves farther)'} (the scene's unclipped bound: {r['scene_lipschitz']}). Prefetch: "
             f"{r['prefetch']['points']} points in {r['prefetch']['requests']} request(s), {r['prefetch']['seconds']} s "
             "(once for the run, not in the per-plan figures). Validity checks: the planner's isValid and checkMotion "
             "calls, each counted once in both modes."
             + (f" Objective: path length, plus {r['clearance_weight']} times nerfgrad_client.ompl's clearance objective "
                "in the cache mode's RRT* (a grid look-up per motion cost, no request; in the per-state mode such a cost "
                "would be a request, so it plans path length only)." if r.get("clearance_weight") else "")
             + (f" RRT*'s rewire factor: {r['rewire_factor']} in both modes (OMPL's default: 1.1)."
                if r.get("rewire_factor") else ""), "",
             "| planner | mode | checks/s | requests/plan | plans found | mean path length | min clearance (served) "
             "| min clearance (truth) |", "|---|---|---|---|---|---|---|---|"]
    for planner, row in r["summary"].items():
        for mode in ("cache", "per-state"):
            m = row[mode]
            lines.append(f"| {planner} | {mode} | {m['checks_per_s']} | {m['requests_per_plan']} | {m['found']} | "
                         f"{m['path_length_mean']} | {m['min_clearance_served']} | {m['min_clearance_truth']} |")
        lines.append(f"| {planner} | **cache / per-state** | **{row['ratio']}x** | | | | | |")
    waits = [(planner, row) for planner, row in r["summary"].items() if row["cache"].get("server_share") is not None]
    if waits:
        parts = [f"{planner}: the cache mode waits on the server for {row['cache']['server_share']:.0%} of its planning "
                 f"time, {row['cache']['ms_per_request']} ms a request of {row['cache']['points_per_request']} points "
                 f"on average" + _planner_part(row["cache"]) + f"; the per-state mode for "
                 f"{row['per-state']['server_share']:.0%}, {row['per-state']['ms_per_request']} ms a request of one point"
                 + _planner_part(row["per-state"]) for planner, row in waits]
        lines += ["", "Where the planning time goes (wall time waiting on the server's answers, over the plans' wall "
                      "time; PRM's second thread can wait while the first works; *outside the validators*: the "
                      "planner's own work, with the clearance costs it prices through the Python objective, each a "
                      "call from C++): " + "; ".join(parts) + "."]
    v = r["verification"]
    lines += ["", f"Safety: every state ({v['states']}) and motion ({v['motions']}, re-asked at points {v['spacing']} "
                  f"apart, {v['motion_points']} points) the cache called free was asked of the server directly: "
                  f"**{v['false_free_states']} states and {v['false_free_motions']} motions** it calls occupied "
                  f"(smallest served distance on a free motion: {v['min_served_distance_on_free_motions']}).", ""]
    q = r.get("asked")
    if q and q["motions"]:
        lo_, mid, hi_ = q["least_distance_p5_p50_p95"]
        lines += [f"What the requests are spent on: {q['motions']} of the cache mode's {q['of']} motion checks "
                  f"asked the server. By the served distance (points {v['spacing']} apart), they pass within "
                  f"{lo_} / {mid} / {hi_} of an obstacle (p5 / median / p95); {q['share_blocked']:.1%} enter the margin "
                  f"and {q['share_within_2_margins']:.1%} pass within twice it. At the median, an answer proves such a "
                  f"motion free only within (d - margin) / L = {q['proof_radius_at_p50']} of it, closer than any "
                  "prefetch lattice holds.", ""]
    if r.get("picture"):
        lines += [f"![paths]({Path(r['picture']).name})", ""]
    return "\n".join(lines) + "\n"


def _planner_part(m: dict[str, Any]) -> str:
    if m.get("planner_share") is None:
        return ""
    costs = f", {m['costs_per_check']} clearance costs a check" if m.get("costs_per_check") else ""
    return f", and spends {m['planner_share']:.0%} outside the validators{costs}"


def rewrite(json_path: Path) -> None:
    """Redraw a report's markdown from its JSON (the figures and stamp of the run that made them)."""
    import json

    r = json.loads(json_path.read_text())
    json_path.with_suffix(".md").write_text(markdown(r))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.ompl_cache", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=Path, default=None, help="scenes dir [default scenes/]")
    ap.add_argument("--scene", default="lego", help="scene name [default lego]")
    ap.add_argument("--data", type=Path, default=None, help="the scene's data set: its visual hull is the ground truth")
    ap.add_argument("--truth", type=Path, default=None, help="a tools.synth environment.json: exact ground truth")
    ap.add_argument("--problems", type=int, default=4, help="start/goal problems [default 4]")
    ap.add_argument("--planners", type=lambda s: s.split(","), default=list(PLANNERS),
                    help="comma-separated [default rrtstar,prm]")
    ap.add_argument("--seconds", type=float, default=2.0, help="planning time per plan [default 2]")
    ap.add_argument("--margin", type=float, default=0.02, help="clearance a state needs, world units [default 0.02]")
    ap.add_argument("--clearance-weight", type=float, default=0.2,
                    help="weight of the clearance objective beside path length (RRT* only) [default 0.2]")
    ap.add_argument("--prefetch", type=int, default=PREFETCH, help=f"prefetch lattice per axis [default {PREFETCH}]")
    ap.add_argument("--refine", type=int, default=0, help="prefetch refinements near surfaces and inside matter [default 0]")
    ap.add_argument("--rewire-factor", type=float, default=None,
                    help="RRT*'s rewire factor, in both modes [default: OMPL's, 1.1]")
    ap.add_argument("--spacing", type=float, default=SPACING, help="re-check spacing along free motions [0.005]")
    ap.add_argument("--seed", type=int, default=0, help="seed of the problems and of OMPL [default 0]")
    ap.add_argument("--box", type=float, nargs=6, default=None, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                    help="the planning box, world units [default: the scene's bounds]; e.g. above a floor")
    ap.add_argument("--json", type=Path, default=None, help="[default runs/reports/ompl-SCENE.json]")
    ap.add_argument("--md", type=Path, default=None, help="[default runs/reports/ompl-SCENE.md]")
    ap.add_argument("--picture", type=Path, default=None, help="[default runs/reports/ompl-SCENE.png]")
    a = ap.parse_args(argv)
    if a.data and a.truth:
        ap.error("give --data or --truth, not both")
    a.json = a.json or ROOT / "runs" / "reports" / f"ompl-{a.scene}.json"
    a.md = a.md or a.json.with_suffix(".md")
    a.picture = a.picture or a.json.with_suffix(".png")
    st = stamp("bench.ompl_cache", argv)  # before the run: its own picture must not read as a dirty tree
    r = run(a)
    r["stamp"] = st
    write_json(a.json, r)
    a.md.write_text(markdown(r))
    print(markdown(r))
    v = r["verification"]
    return 0 if v["false_free_states"] == 0 and v["false_free_motions"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
