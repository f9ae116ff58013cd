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

``--secant`` checks the bound where a cache uses it. A sampled maximum of |grad d| grows with the
sample: the floor's rose from 2.44 at 200,000 points to 2.8 at 8,000,000, past the 2.2 its
clipped bound of 2.75 was made from. What a cache's proof needs is the slope between two points,
|d(x) - d(c)| / |x - c|, over the lengths its balls have: :func:`secant` measures the steepest
such slope of min(d, tau) across pairs of each length laid through the steepest points sampled,
along their gradient and in random directions, to say by how much a declared bound could
fall short, and at which lengths.
"""

from __future__ import annotations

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


def _grad(engine: Any, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d, g = engine.gradient(p.astype(np.float32), "bisection")
    return np.asarray(d, dtype=np.float64), np.asarray(g, dtype=np.float64)


def _sample(engine: Any, scene: Scene, points: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The points both checks look at, with d and grad d there: ``points`` uniform in the box, and
    as many jittered by JITTER around the uniform ones within the trained radius range."""
    lo, hi = np.asarray(scene.bounds.lo), np.asarray(scene.bounds.hi)
    uniform = rng.uniform(lo, hi, (points, 3))
    d, g = _grad(engine, uniform)
    near = uniform[d < scene.radius_range.world[1]]
    if not len(near):
        return uniform, d, g
    near = np.clip(near[rng.integers(0, len(near), points)] + rng.normal(0.0, JITTER, (points, 3)), lo, hi)
    d2, g2 = _grad(engine, near)
    return np.concatenate((uniform, near)), np.concatenate((d, d2)), np.concatenate((g, g2))


def measure(scene: Scene, points: int = POINTS, seed: int = SEED, safety: float = SAFETY) -> dict[str, Any]:
    """The ``distance.lipschitz`` record of a loaded scene (see the module docstring)."""
    from nerfgrad.engine import Engine

    r_max = scene.radius_range.world[1]
    _, all_d, g = _sample(Engine(scene), scene, points, np.random.default_rng(seed))
    all_norms = np.linalg.norm(g, axis=1)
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
                    "rounded up to 0.05, at least 1 (nerfgrad.pipeline.lipschitz); 'clipped' lists [tau, bound] for "
                    "min(d, tau), from the points where d <= tau"}


#: Pair lengths (world units) of the secant check: from a millimetre-scale ball to the largest a
#: cache proves (about tau / L).
SECANT_LENGTHS = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.05, 0.1)
SECANT_STEEPEST = 256  # the steepest points sampled, below tau, that the pairs are laid through
SECANT_PAIRS = 16      # pairs per point and length: half along its gradient, half in random directions


def secant(scene: Scene, tau: float, points: int = POINTS, seed: int = SEED) -> dict[str, Any]:
    """The steepest secant slope of min(d, tau) at each of SECANT_LENGTHS, over pairs laid through
    the SECANT_STEEPEST steepest of ``points`` uniform and as many near-surface points where d <= tau
    (the sampling of :func:`measure`); each pair is placed at a random offset along its line, so
    that the point lies somewhere between its ends."""
    from nerfgrad.engine import Engine

    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(scene.bounds.lo), np.asarray(scene.bounds.hi)
    engine = Engine(scene)
    pts, d, g = _sample(engine, scene, points, rng)

    def grad(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _grad(engine, np.clip(p, lo, hi))

    n = np.linalg.norm(g, axis=1)
    keep = np.flatnonzero(d <= tau)
    top = keep[np.argsort(n[keep])[-SECANT_STEEPEST:]]
    p0, u0 = pts[top], g[top] / np.maximum(n[top], 1e-12)[:, None]
    rows = []
    for length in SECANT_LENGTHS:
        worst = 0.0
        for j in range(SECANT_PAIRS):
            u = u0 if j < SECANT_PAIRS // 2 else rng.normal(size=u0.shape)
            u = u / np.linalg.norm(u, axis=1, keepdims=True)
            a = p0 - rng.uniform(0.0, 1.0, (len(p0), 1)) * length * u
            b = np.clip(a + length * u, lo, hi)
            a = b - length * u  # both ends inside the box, exactly `length` apart
            if not len(a):
                continue
            da, db = grad(a)[0], grad(b)[0]
            worst = max(worst, float((np.abs(np.minimum(db, tau) - np.minimum(da, tau)) / length).max()))
        rows.append([length, round(worst, 4)])
    return {"tau": round(tau, 6), "steepest_gradient_norm": round(float(n[top].max()) if len(top) else 0.0, 4),
            "points": int(len(pts)), "seed": seed, "max_secant_slope": rows,
            "rule": f"max |min(d, tau)(b) - min(d, tau)(a)| / |b - a| over {SECANT_PAIRS} pairs per length through "
                    f"each of the {SECANT_STEEPEST} steepest points with d <= tau (nerfgrad.pipeline.lipschitz.secant)"}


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
