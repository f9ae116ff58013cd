"""How many head passes the served distance needs: bisection against safeguarded Newton and secant.

    .venv/bin/python -m bench.distance_solvers                     # scenes/lego, 65,536 points
    .venv/bin/python -m bench.distance_solvers --quick             # the demo scene, 4,096 points

The served (bisection) distance is the radius r* with lambda(x, r*) = 0, found by ``steps``
bisection passes of the radius half of the head on the feature term of one trunk pass
(nerfgrad.model.head.bisection_radius). The issue "a control loop close to the transport's
limit" asks whether a root finder with fewer passes gives the same answers: this measures it
before the engine changes (its lever 1: "measure, then choose").

Solvers, each from the calibrated logit's estimate r0 = scale * (-lambda(x, r_cal)) + offset
(one head pass), each keeping a bracket [lo, hi] with lambda(lo) < 0 <= lambda(hi) from every
value it computes, and stepping by bisection wherever its step leaves the bracket (rtsafe's
safeguard):

- **newton**: r <- r - lambda / (dlambda/dr), the derivative carried through the head by hand in
  forward mode (:func:`logit_and_slope`: one head pass on values and tangents stacked, about two
  passes' work);
- **secant**: r <- the secant of the last two points (the first step uses the calibration's slope
  1 / scale); one head pass per step.

Per solver and step budget K: the head passes (pass equivalents), the share of points whose
answer is within the bisection's own resolution ((r_max - r_min) / 2^steps) of the bisection's,
the largest difference, and the time of the radius search and of the whole distance (trunk pass
included) at the batch size, as a ratio to the bisection's, in one run (the plain network, one
torch thread). Writes runs/reports/distance-solvers.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from bench.harness import ROOT, bench_scene, machine_line, stamp, time_calls, write_json
from nerfgrad.model.head import GeometryNet, bisection_radius
from nerfgrad.scene import Scene, load_scene

#: Radii of the grid on which lambda's sign changes are counted, and how many points it is run for.
CROSSING_GRID, CROSSING_POINTS = 512, 4096

Solver = Callable[[GeometryNet, torch.Tensor, float, float, int], tuple[torch.Tensor, float]]


def _start(net: GeometryNet, ft: torch.Tensor, scene: Scene, r_lo: float, r_hi: float) -> torch.Tensor:
    """The calibrated logit's estimate of r*, in the trained range (one head pass)."""
    cal = scene.distance.logit_calibration
    lam = net.logit_from_feature_term(ft, torch.full((ft.shape[0],), cal.radius))
    return (cal.scale * -lam + cal.offset).clamp(r_lo, r_hi)


def _bracketed(r_new: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, r_lo: float, r_hi: float) -> torch.Tensor:
    """``r_new``, clamped to the trained range, where it lies in [lo, hi] and is finite, else the
    midpoint. Clamping lets a step that aims beyond the range land on its end, so that a point
    inside an obstacle (or beyond the range) is settled by one evaluation there, not halved
    towards it step after step."""
    r_new = r_new.clamp(r_lo, r_hi)
    ok = torch.isfinite(r_new) & (r_new >= lo) & (r_new <= hi)
    return torch.where(ok, r_new, 0.5 * (lo + hi))


def logit_and_slope(net: GeometryNet, ft: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(lambda(x, r), dlambda/dr) on the feature term, the tangent carried through the head by hand
    (forward mode: each layer's product runs on the values and their tangents stacked, one matmul
    of twice the rows), which is what an engine would do; torch.func.jvp costs several times more."""
    head = net.head
    n = ft.shape[0]
    pre = head.l_ir((r * net.radius_scale)[:, None])
    on = pre > 0
    z = torch.relu(pre)
    dz = on * (head.l_ir.weight[:, 0] * net.radius_scale)
    first = head.l_add[0]
    wb = first.weight[:, first.a_features:]
    hd = torch.cat((ft + z @ wb.T, dz @ wb.T))  # values, then tangents: (2n, width)
    for layer in list(head.l_add)[1:]:
        if isinstance(layer, torch.nn.ReLU):
            mask = hd[:n] > 0
            hd = hd * torch.cat((mask, mask))
        else:
            hd = hd @ layer.weight.T
            hd[:n] += layer.bias
    return hd[:n, 0], hd[n:, 0]


def newton(scene: Scene) -> Solver:
    def solve(net: GeometryNet, ft: torch.Tensor, r_lo: float, r_hi: float, k: int) -> tuple[torch.Tensor, float]:
        n = ft.shape[0]
        lo, hi = torch.full((n,), r_lo), torch.full((n,), r_hi)
        r = _start(net, ft, scene, r_lo, r_hi)
        passes = 1.0
        for _ in range(k):
            lam, dlam = logit_and_slope(net, ft, r)
            passes += 2.0
            pos = lam >= 0
            hi, lo = torch.where(pos, r, hi), torch.where(pos, lo, r)
            r = _bracketed(r - lam / dlam, lo, hi, r_lo, r_hi)
        return r.clamp(r_lo, r_hi), passes

    return solve


def secant(scene: Scene) -> Solver:
    slope0 = 1.0 / scene.distance.logit_calibration.scale  # dlambda/dr as the calibration has it

    def solve(net: GeometryNet, ft: torch.Tensor, r_lo: float, r_hi: float, k: int) -> tuple[torch.Tensor, float]:
        n = ft.shape[0]
        lo, hi = torch.full((n,), r_lo), torch.full((n,), r_hi)
        r = _start(net, ft, scene, r_lo, r_hi)
        passes = 1.0
        r_prev = lam_prev = None
        for _ in range(k):
            lam = net.logit_from_feature_term(ft, r)
            passes += 1.0
            pos = lam >= 0
            hi, lo = torch.where(pos, r, hi), torch.where(pos, lo, r)
            if r_prev is None:
                step = r - lam / slope0
            else:
                den = lam - lam_prev
                step = torch.where(den != 0, r - lam * (r - r_prev) / torch.where(den != 0, den, torch.ones_like(den)),
                                   0.5 * (lo + hi))
            r_prev, lam_prev = r, lam
            r = _bracketed(step, lo, hi, r_lo, r_hi)
        return r.clamp(r_lo, r_hi), passes

    return solve


def _best_time(fn: Callable[[], Any], repeats: int) -> float:
    """The harness's loop, its best call (other jobs only ever add time): ``repeats`` calls, no warm-up
    beyond the first solve the caller already ran."""
    return float(time_calls(fn, min_calls=repeats, max_calls=repeats, warmup=0).min())


def run(scene: Scene, n: int, budgets: list[int], repeats: int, seed: int) -> dict[str, Any]:
    torch.set_num_threads(1)
    net = scene.net
    lo_b, hi_b = np.asarray(scene.bounds.lo), np.asarray(scene.bounds.hi)
    rng = np.random.default_rng(seed)
    x = torch.from_numpy(rng.uniform(lo_b, hi_b, (n, 3)).astype(np.float32))
    r_lo, r_hi = scene.radius_range.world
    steps = scene.distance.bisection_steps
    resolution = (r_hi - r_lo) / 2 ** steps
    with torch.no_grad():
        t_trunk = _best_time(lambda: net.feature_term(net.features(x)), repeats)
        ft = net.feature_term(net.features(x))
        ref = bisection_radius(net, ft, r_lo, r_hi, steps)
        t_bis = _best_time(lambda: bisection_radius(net, ft, r_lo, r_hi, steps), repeats)
        inside = ((ref > r_lo + resolution) & (ref < r_hi - resolution))
        # where lambda(x, .) crosses 0 more than once in the trained range, every bracketing solver
        # may converge to another crossing than the bisection's: count the sign changes on a fine grid
        radii = torch.linspace(r_lo, r_hi, CROSSING_GRID)
        m = min(n, CROSSING_POINTS)
        lam = net.logit_from_feature_term(ft[:m].repeat_interleave(CROSSING_GRID, 0), radii.repeat(m)).view(m, -1)
        crossings = ((lam[:, 1:] >= 0) != (lam[:, :-1] >= 0)).sum(1)
        single = torch.zeros(n, dtype=torch.bool)
        single[:m] = crossings <= 1
        sub = torch.zeros(n, dtype=torch.bool)
        sub[:m] = True
        rows = [{"solver": "bisection", "budget": steps, "passes": float(steps), "within_resolution": 1.0,
                 "within_resolution_single": 1.0,
                 "within_resolution_inside": 1.0, "max_diff": 0.0, "search_s": t_bis,
                 "search_ratio": 1.0, "distance_ratio": 1.0}]
        for name, make in (("secant", secant), ("newton", newton)):
            solve = make(scene)
            for k in budgets:
                r, passes = solve(net, ft, r_lo, r_hi, k)
                diff = (r - ref).abs()
                t = _best_time(lambda: solve(net, ft, r_lo, r_hi, k), repeats)
                rows.append({"solver": name, "budget": k, "passes": passes,
                             "within_resolution": float((diff <= resolution).float().mean()),
                             "within_resolution_single": float((diff[single] <= resolution).float().mean()),
                             "within_resolution_inside": float((diff[inside] <= resolution).float().mean()),
                             "max_diff": float(diff.max()), "search_s": t, "search_ratio": t_bis / t,
                             "distance_ratio": (t_trunk + t_bis) / (t_trunk + t)})
                print(f"{name} K={k}: {passes:g} passes, {rows[-1]['within_resolution']:.4f} within resolution, "
                      f"search {t_bis / t:.2f}x, distance {rows[-1]['distance_ratio']:.2f}x", flush=True)
    return {"scene": scene.name, "points": n, "steps": steps, "resolution": resolution, "trunk_s": t_trunk,
            "inside_share": float(inside.float().mean()), "crossing_points": m, "crossing_grid": CROSSING_GRID,
            "several_crossings_share": float((crossings > 1).float().mean()),
            "several_crossings_inside_share": float((crossings[inside[:m]] > 1).float().mean()), "rows": rows}


def markdown(r: dict[str, Any]) -> str:
    s = r["stamp"]
    lines = [f"# Head passes per distance on `{r['scene']}`: bisection, Newton, secant", "",
             f"Command: `{s['command']}` · commit {s['commit']}{' (dirty tree)' if s.get('dirty') else ''} · "
             f"machine: {machine_line()} · {s['date']}", "",
             f"{r['points']} uniform points in the scene's box, one torch thread, the plain network. Resolution: the "
             f"bisection's own, (r_max - r_min) / 2^{r['steps']} = {r['resolution']:.2e} world units. 'Inside': the "
             f"{r['inside_share']:.0%} of points whose distance is not clamped to the trained range. Times are the best "
             f"of the repeats; the trunk pass (features and the feature term) took {r['trunk_s'] * 1000:.0f} ms.", "",
             f"**Crossings**: on {r['crossing_grid']} radii over the trained range, lambda(x, .) changes sign more "
             f"than once at {r['several_crossings_share']:.1%} of {r['crossing_points']} points "
             f"({r['several_crossings_inside_share']:.1%} of those not clamped). Where it does, a bracketing solver may "
             "converge to another crossing than the bisection's; 'single' is the share within resolution among "
             "points with at most one crossing.", "",
             "| solver | steps | head passes (equivalent) | within resolution of bisection: all / inside / single | "
             "largest difference | radius search: x faster than bisection | whole distance: x faster |",
             "|---|---|---|---|---|---|---|"]
    for row in r["rows"]:
        lines.append(f"| {row['solver']} | {row['budget']} | {row['passes']:g} | {row['within_resolution']:.4f} / "
                     f"{row['within_resolution_inside']:.4f} / {row['within_resolution_single']:.4f} | {row['max_diff']:.2e} | {row['search_ratio']:.2f} | "
                     f"{row['distance_ratio']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.distance_solvers", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=Path, default=None, help="scenes dir [default scenes/]")
    ap.add_argument("--scene", default="lego")
    ap.add_argument("--points", type=int, default=65536)
    ap.add_argument("--budgets", type=lambda s: [int(v) for v in s.split(",")], default=[2, 3, 4, 6, 8])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="the demo scene, 4,096 points, one repeat")
    ap.add_argument("--json", type=Path, default=None, help="[default runs/reports/distance-solvers.json]")
    a = ap.parse_args(argv)
    if a.quick:
        a.points, a.repeats, a.budgets = 4096, 1, [2, 4]
    a.json = a.json or ROOT / "runs" / "reports" / ("distance-solvers-quick.json" if a.quick else "distance-solvers.json")
    st = stamp("bench.distance_solvers", argv)
    with bench_scene(a.scenes or (None if a.quick else ROOT / "scenes"), None if a.quick else a.scene,
                     demo=a.quick) as (scenes, name):
        r = run(load_scene(scenes, name), a.points, a.budgets, a.repeats, a.seed)
    r["stamp"] = st
    write_json(a.json, r)
    a.json.with_suffix(".md").write_text(markdown(r))
    print(markdown(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
