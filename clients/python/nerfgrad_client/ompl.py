"""OMPL on a nerfgrad scene, through the DistanceCache: ``pip install 'nerfgrad-client[ompl]'``.

    from nerfgrad_client import DistanceCache, GrpcClient
    from nerfgrad_client.ompl import problem
    cache = DistanceCache(GrpcClient(), "lego"); cache.prefetch()
    p = problem(cache, margin=0.02, clearance_weight=0.5)
    path = p.solve(start, goal, planner="rrtstar", seconds=2.0)   # (K, 3) world units, or None

What it gives OMPL (the ``ompl`` wheel on PyPI, 2.0.1):
- :class:`ValidityChecker`: a state is valid when the cache proves d > margin (asking the server
  where it cannot), and ``clearance`` is the cache's proven lower bound on d;
- :class:`MotionValidator`: a motion is valid when the cache proves every point of the segment
  clear (sphere tracing; see nerfgrad_client.cache), so OMPL's discretised check, which can step
  over a thin obstacle, is not used;
- :class:`ClearanceObjective`: the integral of 1 / (clearance - margin + eps) along a motion, to be
  added to path length so that paths keep away from obstacles (RRT*-family planners only: with
  PRM a Python objective deadlocks OMPL 2.0.1's threads, see :func:`problem`).

Units: world units (the scene's), as the service's; states are (x, y, z) positions.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

try:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou
except ImportError as e:  # pragma: no cover - exercised where the extra is not installed
    raise ImportError("nerfgrad_client.ompl needs the ompl package: pip install 'nerfgrad-client[ompl]'") from e

from .cache import DistanceCache

#: Planners this module sets up by name.
PLANNERS = {"rrtstar": og.RRTstar, "rrtconnect": og.RRTConnect, "prm": og.PRM, "prmstar": og.PRMstar,
            "informedrrtstar": og.InformedRRTstar}
#: Planners whose threads deadlock on a Python objective (OMPL 2.0.1's PRM checks solutions on a
#: second thread while solve() holds the GIL): they plan for path length, a C++ objective.
NO_PYTHON_OBJECTIVE = ("prm", "prmstar")
EPS = 1e-3  # world units: keeps the clearance cost finite at the margin


@dataclass
class Counters:
    """Calls OMPL made into the validators, and the wall time they took; and the costs the
    planner priced through :class:`ClearanceObjective`.

    Why ``costs``: RRT* prices each new state against its k nearest tree nodes, and OMPL 2.0.1
    takes k = 2^(d+1) e (1 + 1/d) log n (d = 3: about 64 log n, 45 at the start and some 400 at
    700 nodes, nearly the whole tree), each a call from C++ into Python. At tens of such calls per
    validity check they, not the checks, can be most of a plan's wall time."""

    states: int = 0
    motions: int = 0
    seconds: float = 0.0   # wall time inside the validators (their waits on the server included)
    costs: int = 0         # motion and state costs priced by ClearanceObjective

    @property
    def checks(self) -> int:
        return self.states + self.motions


class ValidityChecker(ob.StateValidityChecker):
    """d > margin, proven by the cache or asked of the server. Returns a Python bool (OMPL needs one)."""

    def __init__(self, si: ob.SpaceInformation, cache: DistanceCache, margin: float, counters: Counters) -> None:
        super().__init__(si)
        self.cache, self.margin, self.counters = cache, float(margin), counters

    def isValid(self, s: Any) -> bool:
        t = time.perf_counter()
        ok = self.cache.state_free(s[0], s[1], s[2], self.margin)  # copy the values: s is OMPL's memory
        self.counters.states += 1
        self.counters.seconds += time.perf_counter() - t
        return bool(ok)

    def clearance(self, s: Any) -> float:
        lb = self.cache.lower_bound(s[0], s[1], s[2])
        return lb if math.isfinite(lb) else 0.0


class MotionValidator(ob.MotionValidator):
    """Every point of the segment s1 -> s2 has d > margin, proven by the cache (sphere tracing)."""

    def __init__(self, si: ob.SpaceInformation, cache: DistanceCache, margin: float, counters: Counters) -> None:
        super().__init__(si)
        self.cache, self.margin, self.counters = cache, float(margin), counters

    def checkMotion(self, s1: Any, s2: Any, *_: Any) -> bool:
        t = time.perf_counter()
        ok = self.cache.segment_free((s1[0], s1[1], s1[2]), (s2[0], s2[1], s2[2]), self.margin)
        self.counters.motions += 1
        self.counters.seconds += time.perf_counter() - t
        return bool(ok)


class ClearanceObjective(ob.OptimizationObjective):
    """Cost of a motion: the mean of 1 / (clearance - margin + EPS) at its ends times its length,
    with the clearance the lower bound the cache's grid proves (one look-up, no request).

    Why a memo: RRT* prices a new state against each of its ~30-60 neighbours, every one a call
    from C++ into Python, so this is the planner's hottest Python (about half the local time per
    check on the floor scene). The penalty of a state is looked up once per solve and kept by its
    coordinates: the new state is priced once per iteration, a tree node once per solve. A kept
    penalty can only be too high (the grid's bound only rises as answers arrive), and RRT* keeps a
    node's cost once computed anyway. ``MEMO`` bounds the memory: the memo empties when full."""

    MEMO = 200_000

    def __init__(self, si: ob.SpaceInformation, cache: DistanceCache, margin: float) -> None:
        super().__init__(si)
        self.si, self.cache, self.margin = si, cache, float(margin)
        self._bound = cache._store.grid_bound  # one look-up, no lock: RRT* asks this ~50 times a check
        self._memo: dict[tuple[float, float, float], float] = {}
        self.calls = 0  # costs priced (Counters.costs): one integer add, no clock read, per call

    def _penalty(self, x: float, y: float, z: float) -> float:
        memo = self._memo
        key = (x, y, z)
        p = memo.get(key)
        if p is None:
            v = self._bound(x, y, z) - self.margin
            p = 1.0 / ((v if v > 0.0 else 0.0) + EPS)
            if len(memo) >= self.MEMO:
                memo.clear()
            memo[key] = p
        return p

    def stateCost(self, s: Any) -> Any:
        self.calls += 1
        return ob.Cost(self._penalty(s[0], s[1], s[2]))

    def motionCost(self, a: Any, b: Any) -> Any:
        self.calls += 1
        ax, ay, az, bx, by, bz = a[0], a[1], a[2], b[0], b[1], b[2]
        memo = self._memo  # _penalty inlined for the two hits, the common case
        pa, pb = memo.get((ax, ay, az)), memo.get((bx, by, bz))
        if pa is None:
            pa = self._penalty(ax, ay, az)
        if pb is None:
            pb = self._penalty(bx, by, bz)
        dx, dy, dz = bx - ax, by - ay, bz - az
        return ob.Cost(0.5 * (pa + pb) * math.sqrt(dx * dx + dy * dy + dz * dz))


@dataclass
class Problem:
    """A scene's OMPL setup: space, validators and objective, ready to solve start -> goal."""

    cache: DistanceCache
    margin: float
    clearance_weight: float
    si: Any
    counters: Counters = field(default_factory=Counters)

    def solve(self, start: Any, goal: Any, *, planner: str = "rrtstar", seconds: float = 1.0,
              range_: float | None = None, simplify: bool = True, first_solution: bool = False,
              rewire_factor: float | None = None) -> np.ndarray | None:
        """Plan start -> goal for ``seconds``; the path as (K, 3) world units, None if none was found.

        ``rewire_factor``: RRT*'s (OMPL's default 1.1), which scales how many tree nodes each new
        state is priced and rewired against (see :class:`Counters`); lower plans more iterations a
        second, each rewiring less. Planners without one ignore it.

        ``first_solution``: stop at the first path found, with ``seconds`` only the cap (an
        optimising planner such as RRT* otherwise spends all of it improving the path); for a
        check that a path exists, whose wall time then follows the machine, not a guess."""
        if planner not in PLANNERS:
            raise ValueError(f"unknown planner {planner!r}; known: {sorted(PLANNERS)}")
        if rewire_factor is not None and not (math.isfinite(rewire_factor) and rewire_factor > 0):
            raise ValueError(f"rewire_factor must be a finite number > 0, got {rewire_factor!r}")
        pdef = ob.ProblemDefinition(self.si)
        pdef.setStartAndGoalStates(self._state(start), self._state(goal))
        objective = ob.PathLengthOptimizationObjective(self.si)
        clearance = None
        if self.clearance_weight > 0 and planner not in NO_PYTHON_OBJECTIVE:
            multi = ob.MultiOptimizationObjective(self.si)
            multi.addObjective(objective, 1.0)
            clearance = ClearanceObjective(self.si, self.cache, self.margin)
            multi.addObjective(clearance, self.clearance_weight)
            objective = multi
        pdef.setOptimizationObjective(objective)
        p = PLANNERS[planner](self.si)
        if range_ is not None and hasattr(p, "setRange"):
            p.setRange(float(range_))
        if rewire_factor is not None and hasattr(p, "setRewireFactor"):
            p.setRewireFactor(float(rewire_factor))
        p.setProblemDefinition(pdef)
        p.setup()
        stop = ob.timedPlannerTerminationCondition(float(seconds))
        if first_solution:
            stop = ob.plannerOrTerminationCondition(stop, ob.exactSolnPlannerTerminationCondition(pdef))
        try:
            status = p.solve(stop)
        finally:
            if clearance is not None:
                self.counters.costs += clearance.calls
        if status != ob.PlannerStatus.EXACT_SOLUTION:
            return None
        path = og.PathGeometric(pdef.getSolutionPath())
        if simplify:
            og.PathSimplifier(self.si).simplifyMax(path)  # uses the validators: still proven clear
        return np.array([(s[0], s[1], s[2]) for s in path.getStates()], dtype=np.float64)

    def _state(self, v: Any) -> Any:
        a = np.asarray(v, dtype=np.float64).reshape(3)
        st = self.si.allocState()
        for i in range(3):
            st[i] = float(a[i])
        return st


def problem(cache: DistanceCache, margin: float, *, clearance_weight: float = 0.0, lo: Any = None,
            hi: Any = None, seed: int | None = None) -> Problem:
    """The OMPL setup for ``cache``'s scene: a 3-D real vector space over the scene's bounds (or
    lo..hi), the cache's validity checker and motion validator, and, with ``clearance_weight`` > 0,
    path length plus that weight times :class:`ClearanceObjective` (RRT*-family planners only).
    ``seed`` seeds OMPL's random numbers (one seed per process: OMPL's RNG is global)."""
    if seed is not None:
        ou.RNG.setSeed(int(seed))
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    lo_ = np.asarray(cache.info.bounds_min if lo is None else lo, dtype=np.float64).reshape(3)
    hi_ = np.asarray(cache.info.bounds_max if hi is None else hi, dtype=np.float64).reshape(3)
    space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for i in range(3):
        bounds.setLow(i, float(lo_[i]))
        bounds.setHigh(i, float(hi_[i]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    out = Problem(cache=cache, margin=float(margin), clearance_weight=float(clearance_weight), si=si)
    si.setStateValidityChecker(ValidityChecker(si, cache, margin, out.counters))
    si.setMotionValidator(MotionValidator(si, cache, margin, out.counters))
    si.setup()
    return out


def plot_paths(out: Any, cache: DistanceCache, paths: dict[str, list], margin: float) -> Any:
    """A picture of planned paths over the obstacles (a 48^3 lattice's points the cache calls not
    free), from the top and the side. ``paths``: planner name -> [(start, goal, path or None)].
    Needs matplotlib; writes ``out`` (a path) and returns it."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lo, hi = np.asarray(cache.info.bounds_min), np.asarray(cache.info.bounds_max)
    pts = np.stack(np.meshgrid(*[np.linspace(lo[k], hi[k], 48) for k in range(3)], indexing="ij"), -1).reshape(-1, 3)
    occ = pts[~cache.is_free(pts, margin)]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    colours = {"rrtstar": "tab:blue", "prm": "tab:red", "rrtconnect": "tab:green", "prmstar": "tab:purple"}
    for ax, (i, j, name) in zip(axes, ((0, 1, "top (x, y)"), (0, 2, "side (x, z)"))):
        ax.scatter(occ[:, i], occ[:, j], s=2, c="0.75", label="not free (served d <= margin)")
        for planner, items in paths.items():
            for n, (s, g, p) in enumerate(items):
                if p is not None:
                    ax.plot(p[:, i], p[:, j], "-", c=colours.get(planner, "k"), lw=1.5,
                            label=planner if n == 0 else None)
                ax.plot(s[i], s[j], "go", ms=5)
                ax.plot(g[i], g[j], "k*", ms=7)
        ax.set_title(name)
        ax.set_aspect("equal")
        ax.set_xlim(lo[i], hi[i])
        ax.set_ylim(lo[j], hi[j])
    axes[0].legend(loc="upper left", fontsize=8)
    fig.suptitle(f"OMPL through the DistanceCache on {cache.scene}: start o, goal *, margin {margin} units")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
