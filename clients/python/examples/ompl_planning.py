"""Plan with OMPL (RRT* and PRM) across a nerfgrad scene, through the client-side DistanceCache.

    python examples/ompl_planning.py                               # server on 127.0.0.1:50051, scene lego
    python examples/ompl_planning.py --scene floor --truth data/synth/floor/environment.json
    python examples/ompl_planning.py --seconds 0.5 --picture /tmp/paths.png

The cache is prefetched once (a lattice over the scene's box, one binary request), then each
planner plans start -> goal for ``--seconds``. OMPL asks its validity questions one at a time;
the cache answers most from what it holds (the distance's Lipschitz bound) and asks the server,
batched, only where it cannot prove the answer. For each plan it prints the checks per second,
the server requests made, the path's length and its clearance: by the served distance (asked
again along the path) and, with ``--truth`` (a tools.synth environment.json; needs the nerfgrad
server package for its shapes), by the exact geometry.

Needs nerfgrad-client with the ompl extra: pip install 'nerfgrad-client[ompl]' (matplotlib for
``--picture``). Units: scene (world) units, seconds.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from nerfgrad_client import DistanceCache, GrpcClient, NerfgradError


def clearance_along(client: GrpcClient, scene: str, path: np.ndarray, per_segment: int = 200) -> tuple[np.ndarray,
                                                                                                         np.ndarray]:
    """Points every 1/per_segment of each path segment, and the served distance at them."""
    pts = np.concatenate([a + np.linspace(0.0, 1.0, per_segment)[:, None] * (b - a) for a, b in zip(path[:-1], path[1:])])
    return pts, client.esdf(scene, pts, method="bisection")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", default="127.0.0.1:50051", help="gRPC host:port of the nerfgrad server")
    ap.add_argument("--scene", default="lego")
    ap.add_argument("--start", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                    help="default: near one corner of the scene's box")
    ap.add_argument("--goal", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                    help="default: near the opposite corner")
    ap.add_argument("--planners", default="rrtstar,prm", help="comma-separated: rrtstar, prm, rrtconnect, prmstar")
    ap.add_argument("--seconds", type=float, default=2.0, help="planning time per planner")
    ap.add_argument("--first-solution", action="store_true",
                    help="stop each planner at its first path, --seconds being only the cap")
    ap.add_argument("--margin", type=float, default=0.02, help="clearance every state needs (world units)")
    ap.add_argument("--clearance-weight", type=float, default=0.2,
                    help="weight of the clearance objective beside path length (RRT* only; 0: length alone)")
    ap.add_argument("--prefetch", type=int, default=32, help="prefetch lattice points per axis (0: none)")
    ap.add_argument("--refine", type=int, default=1, help="prefetch refinements near surfaces (0: none)")
    ap.add_argument("--truth", default=None, help="a tools.synth environment.json: judge paths by the exact shapes")
    ap.add_argument("--picture", default=None, help="write a picture of the paths here (needs matplotlib)")
    ap.add_argument("--seed", type=int, default=1, help="OMPL's random seed")
    a = ap.parse_args(argv)
    try:
        from nerfgrad_client import ompl as ng_ompl
    except ImportError as e:
        print(f"ompl_planning: {e}", file=sys.stderr)
        return 2
    truth = None
    if a.truth:
        from nerfgrad.groundtruth import AnalyticTruth  # the server package: the shapes' exact distance

        truth = AnalyticTruth.from_environment(a.truth)
    try:
        client = GrpcClient(a.target)
        cache = DistanceCache(client, a.scene)
        lo, hi = cache.info.bounds_min, cache.info.bounds_max
        start = np.asarray(a.start if a.start else lo + 0.1 * (hi - lo))
        goal = np.asarray(a.goal if a.goal else hi - 0.1 * (hi - lo))
        if a.prefetch:
            t = time.perf_counter()
            n = cache.prefetch(n=a.prefetch, refine=a.refine)
            print(f"prefetched {n} points in {time.perf_counter() - t:.2f} s; Lipschitz bound {cache.lipschitz}")
        paths: dict[str, list] = {}
        for k, planner in enumerate(a.planners.split(",")):
            p = ng_ompl.problem(cache, a.margin, clearance_weight=a.clearance_weight, seed=a.seed if k == 0 else None)
            r0 = cache.stats.requests
            t = time.perf_counter()
            path = p.solve(start, goal, planner=planner, seconds=a.seconds, first_solution=a.first_solution)
            wall = time.perf_counter() - t
            line = (f"{planner}: {p.counters.checks / wall:.0f} checks/s ({p.counters.states} states, "
                    f"{p.counters.motions} motions), {cache.stats.requests - r0} server requests")
            if path is None:
                print(line + ", no path found")
            else:
                pts, d = clearance_along(client, a.scene, path)
                length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
                line += f", path {len(path)} waypoints, length {length:.3f}, min clearance {d.min():.4f} (served)"
                if truth is not None:
                    line += f", {truth.signed_distance(pts).min():.4f} (exact)"
                print(line)
            paths[planner] = [(start, goal, path)]
        if a.picture:
            print(f"picture: {ng_ompl.plot_paths(a.picture, cache, paths, a.margin)}")
    except NerfgradError as e:
        print(f"ompl_planning: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
