"""`nerfgrad eval-lipschitz NAME`: how steep a served distance can be, the figure a client cache needs.

A true distance field is 1-Lipschitz, so a client that knows d(c) knows d(x) >= d(c) - |x - c|
without asking. The served distance is learned: on Lego its gradient reaches 2.9, so that rule
with 1 would call points free that the server calls occupied. A client-side cache
(``nerfgrad_client.DistanceCache``) therefore uses the bound each scene declares in scene.json,
``distance.lipschitz.bound``, measured here:

- |grad d| of the bisection distance (exact, by the implicit function theorem) at ``points``
  seeded uniform points of the scene's box, and as many more jittered by ``JITTER`` around the
  uniform points within the trained radius range, where the steepest places are;
- the bound is the largest norm seen times ``SAFETY`` (1.25), rounded up to 0.05, and at least 1;
- ``clipped``: the same for min(d, tau) at a few tau (the norms where d <= tau): a client that
  clips its answers at tau may use that smaller bound (``nerfgrad_client.DistanceCache`` picks
  the tau that proves farthest).

For a continuously differentiable field the Lipschitz constant is the supremum of |grad d|, and
the clamps at the radius range's ends only flatten it; a sample's maximum can still miss a
steeper spot, which is what the safety factor is for. ``bench/ompl_cache.py`` checks the result
end to end: every state and motion the cache calls free is asked of the server directly.

``nerfgrad build`` and ``bake`` stamp every scene they write; ``--write`` stamps an existing one.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from nerfgrad.scene import MAX_LIPSCHITZ, Scene

SAFETY = 1.25
#: Clip levels tau, as fractions of the radius range's top, at which the bound of min(d, tau) is
#: measured: the learned distance is steepest just below its saturation (Lego: bound 2.4 for
#: min(d, 0.371), 3.7 unclipped), so a cache that clips its answers there proves 1.5 times farther.
CLIP_FRACTIONS = (0.25, 0.5, 0.75, 0.9, 0.95, 0.98, 0.99, 1.0)
JITTER = 0.01  # world units: how far from a near point its extra samples lie
POINTS = 100_000
SEED = 0


def measure(scene: Scene, points: int = POINTS, seed: int = SEED, safety: float = SAFETY) -> dict[str, Any]:
    """The ``distance.lipschitz`` record of a loaded scene (see the module docstring)."""
    from nerfgrad.engine import Engine

    engine = Engine(scene)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(scene.bounds.lo), np.asarray(scene.bounds.hi)
    r_max = scene.radius_range.world[1]

    def norms(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d, g = engine.gradient(p.astype(np.float32), "bisection")
        return np.asarray(d, dtype=np.float64), np.linalg.norm(np.asarray(g, dtype=np.float64), axis=1)

    uniform = rng.uniform(lo, hi, (points, 3))
    d, n_uniform = norms(uniform)
    near = uniform[d < r_max]
    if len(near):
        near = near[rng.integers(0, len(near), points)] + rng.normal(0.0, JITTER, (points, 3))
        d_near, n_near = norms(np.clip(near, lo, hi))
    else:
        d_near, n_near = np.zeros(0), np.zeros(0)
    all_norms = np.concatenate((n_uniform, n_near))
    all_d = np.concatenate((d, d_near))
    top = float(all_norms.max())
    table = []
    for f in CLIP_FRACTIONS:  # min(d, tau) is as steep as d is where d < tau, and no steeper
        tau = f * r_max
        below = all_norms[all_d <= tau]
        if len(below) and _rounded_bound(float(below.max()), safety) <= MAX_LIPSCHITZ:  # a steeper row helps no cache
            table.append([round(tau, 6), _rounded_bound(float(below.max()), safety)])
    return {"bound": _rounded_bound(top, safety), "max_gradient_norm": round(top, 4),
            "p999_gradient_norm": round(float(np.quantile(all_norms, 0.999)), 4),
            "clipped": table,
            "points": int(len(all_norms)), "seed": seed, "safety_factor": safety,
            "rule": "max |grad d| (bisection) over uniform and near-surface points, times the safety factor, "
                    "rounded up to 0.05, at least 1 (nerfgrad.build.lipschitz); 'clipped' lists [tau, bound] for "
                    "min(d, tau), from the points where d <= tau"}


def _rounded_bound(top: float, safety: float) -> float:
    return round(max(1.0, math.ceil(top * safety / 0.05 - 1e-9) * 0.05), 2)


def stamp(scenes_dir: str | Path, name: str, points: int = POINTS, seed: int = SEED) -> dict[str, Any]:
    """Measure a written scene and record the result as its scene.json ``distance.lipschitz``.

    The scene's version changes with it (scene.json is part of the version). A bound above
    :data:`~nerfgrad.scene.MAX_LIPSCHITZ` (an undertrained head: a tiny build measured 151) is
    not written, and an older one is removed: the scene then declares none, which a client cache
    refuses with a message, rather than a scene.json the loader refuses. The record is returned
    either way."""
    from nerfgrad.scene import load_scene, update_scene_json

    record = measure(load_scene(scenes_dir, name), points, seed)
    written = record["bound"] <= MAX_LIPSCHITZ

    def put(meta: dict) -> None:
        if written:
            meta["distance"]["lipschitz"] = record
        else:
            meta["distance"].pop("lipschitz", None)

    update_scene_json(scenes_dir, name, put)
    if not written:
        print(f"nerfgrad: scene {name}: measured Lipschitz bound {record['bound']} is above {MAX_LIPSCHITZ}; "
              "scene.json declares none, so client caches will not serve it", file=sys.stderr)
    return record


def main_eval_lipschitz(argv: list[str] | None = None) -> int:
    """`nerfgrad eval-lipschitz NAME [--write]`: see the module docstring."""
    ap = argparse.ArgumentParser(prog="nerfgrad eval-lipschitz", description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", help="served scene name, e.g. lego")
    ap.add_argument("--scenes", default=None, metavar="DIR", help="scenes dir [default: $NERFGRAD_SCENES or scenes/]")
    ap.add_argument("--points", type=int, default=POINTS,
                    help=f"uniform points, and as many near-surface ones [default {POINTS}]")
    ap.add_argument("--seed", type=int, default=SEED, help=f"seed of the points [default {SEED}]")
    ap.add_argument("--write", action="store_true", help="record the result in the scene's scene.json")
    a = ap.parse_args(argv)
    if a.points < 1:
        ap.error("--points must be at least 1")
    from nerfgrad.scene import SceneError, default_scenes_dir, load_scene

    scenes = a.scenes or default_scenes_dir()
    try:
        record = stamp(scenes, a.scene, a.points, a.seed) if a.write else measure(load_scene(scenes, a.scene),
                                                                                  a.points, a.seed)
    except (SceneError, OSError) as e:
        print(f"nerfgrad eval-lipschitz: {e}", file=sys.stderr)
        return 2
    print(json.dumps(record, indent=2))
    return 0
