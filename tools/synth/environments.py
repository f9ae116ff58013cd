"""Environments a robot moves among, made of primitives, deterministic from a seed.

``floor``: obstacles standing on a floor, seen from around and above (the outside-in case):
two pillars carrying a beam with a lamp hanging from it on a thin rod, a table on four thin
legs, a gate whose opening is 0.30 units wide, and two thin poles (radius 0.02). World units: the
scene box is NeRF-synthetic's [-1.5, 1.5]^3, z up, the floor's top at z = -0.9. The seed moves
the free-standing pieces by up to 0.05 and changes the colours a little; the gate's opening and
the poles' radius stay as stated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tools.synth.primitives import Box, Cylinder, Primitive, Sphere

FLOOR_TOP = -0.9


@dataclass(frozen=True)
class Environment:
    """The shapes, the box cameras frame (world units) and the point the cameras look at."""

    name: str
    primitives: tuple[Primitive, ...]
    look_at: tuple[float, float, float]
    seed: int

    def to_dict(self) -> dict:
        return {"name": self.name, "seed": self.seed, "look_at": list(self.look_at), "units": "world units, z up",
                "sdf_sign": "positive outside, negative inside", "primitives": [p.to_dict() for p in self.primitives]}


def floor(seed: int = 0) -> Environment:
    rng = np.random.default_rng(seed)
    j = lambda: tuple(float(v) for v in rng.uniform(-0.05, 0.05, 2))  # noqa: E731
    tint = lambda c: tuple(float(np.clip(v + rng.uniform(-0.05, 0.05), 0, 1)) for v in c)  # noqa: E731
    z0 = FLOOR_TOP
    prims: list[Primitive] = [Box("floor", tint((0.55, 0.5, 0.45)), (-1.3, -1.3, -1.0), (1.3, 1.3, z0))]
    # two pillars carrying a beam, and a lamp hanging from the beam on a thin rod
    for i, x in enumerate((-0.9, 0.9)):
        prims.append(Cylinder(f"pillar {i + 1}", tint((0.75, 0.3, 0.25)), (x, 0.6), 0.12, z0, 1.2))
    prims.append(Box("beam", tint((0.35, 0.35, 0.6)), (-0.95, 0.55, 1.2), (0.95, 0.65, 1.3)))
    prims.append(Cylinder("lamp rod", tint((0.2, 0.2, 0.2)), (0.0, 0.6), 0.015, 0.62, 1.2))
    prims.append(Sphere("lamp", tint((0.9, 0.8, 0.3)), (0.0, 0.6, 0.5), 0.13))
    # a table on four thin legs
    tx, ty = j()
    x0, x1, y0, y1 = 0.25 + tx, 0.95 + tx, -0.35 + ty, 0.2 + ty
    prims.append(Box("table top", tint((0.45, 0.65, 0.35)), (x0, y0, -0.3), (x1, y1, -0.25)))
    for k, (x, y) in enumerate(((x0 + 0.05, y0 + 0.05), (x1 - 0.05, y0 + 0.05), (x0 + 0.05, y1 - 0.05), (x1 - 0.05, y1 - 0.05))):
        prims.append(Cylinder(f"table leg {k + 1}", tint((0.3, 0.45, 0.25)), (x, y), 0.025, z0, -0.3))
    # a gate: two posts 0.30 apart and a lintel
    gx, _ = j()
    a, b = -0.75 + gx, -0.35 + gx  # inner faces of the posts: a + 0.1 .. b
    for i, (u0, u1) in enumerate(((a, a + 0.1), (b, b + 0.1))):
        prims.append(Box(f"gate post {i + 1}", tint((0.6, 0.6, 0.65)), (u0, -0.75, z0), (u1, -0.65, 0.1)))
    prims.append(Box("gate lintel", tint((0.6, 0.6, 0.65)), (a, -0.75, 0.1), (b + 0.1, -0.65, 0.2)))
    # thin poles
    for i, base in enumerate(((0.6, -0.95), (-1.05, -0.15))):
        dx, dy = j()
        prims.append(Cylinder(f"pole {i + 1}", tint((0.85, 0.85, 0.85)), (base[0] + dx, base[1] + dy), 0.02, z0, 0.4))
    return Environment("floor", tuple(prims), (0.0, 0.0, 0.1), seed)


ENVIRONMENTS = {"floor": floor}
