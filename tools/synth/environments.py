"""Environments a robot moves among, made of primitives, deterministic from a seed.

``room``: a closed room and a doorway into a second space, seen from inside (below).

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
#: NeRF-synthetic's (Lego's) horizontal field of view, radians
NERF_SYNTHETIC_FOV = 0.6911112070083618
#: a phone camera's, about 69 degrees: an interior seen through NeRF-synthetic's 40 degrees is a
#: mosaic of close-ups, each wall patch in few views
WIDE_FOV = 1.2


#: the dark checker cells' brightness (light ones: 1), in every environment. Why this strong: where
#: no silhouette carves the space (a room seen from inside; the middle of a floor seen from above),
#: nothing but the texture's edges tells a surface from a haze in front of it, and at a weak
#: checker (0.78) a haze that blurs them costs a few dB at most, so the NeRF settles on the haze:
#: the room's walls became a shell in front of each camera, and the floor's top floated 0.12-0.30
#: above the true one (docs/training.md, "The room scene" and "A scene that fills its box: the floor scene")
CONTRAST = 0.35

#: the room's dark checker cells, stronger still. Why: a room seen from inside has no silhouette
#: anywhere, so every surface rests on its texture alone; at 0.2 against 0.35, the same build
#: served the room closer to its mesh on every measure (reachable false-free 1.04% against 1.38%,
#: guided planning 81.0% against 77.5%: docs/training.md, "The room scene")
ROOM_CONTRAST = 0.2


#: an axis-aligned region, world units: (lo corner, hi corner)
Region = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class Passage:
    """A narrow way through (a gate, a doorway): a free point on each side, world units, whose
    straight line goes through the opening. Why: random start/goal pairs almost never ask a
    planner to thread one, and threading one is what clearance is for; ``nerfgrad eval-planning
    --truth`` draws a share of its pairs around these two points."""

    name: str
    a: tuple[float, float, float]
    b: tuple[float, float, float]

    def to_dict(self) -> dict:
        return {"name": self.name, "a": list(self.a), "b": list(self.b)}


@dataclass(frozen=True)
class Environment:
    """The shapes and where the cameras are: around ``look_at`` (outside-in), or, with
    ``camera_region``, at seeded points of that region each looking at a seeded point of
    ``look_region`` (inside, e.g. a room)."""

    name: str
    primitives: tuple[Primitive, ...]
    look_at: tuple[float, float, float]
    seed: int
    camera_region: Region | None = None
    look_region: Region | None = None
    passages: tuple[Passage, ...] = ()
    camera_angle_x: float = NERF_SYNTHETIC_FOV  # the views' horizontal field of view, radians
    checker_dark: float = CONTRAST  # brightness of the texture's dark checker cells (light ones: 1)

    def to_dict(self) -> dict:
        return {"name": self.name, "seed": self.seed, "look_at": list(self.look_at), "units": "world units, z up",
                "sdf_sign": "positive outside, negative inside", "camera_region": self.camera_region,
                "look_region": self.look_region, "primitives": [p.to_dict() for p in self.primitives],
                "passages": [q.to_dict() for q in self.passages], "camera_angle_x": self.camera_angle_x,
                "checker_dark": self.checker_dark}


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
    mid = 0.5 * (a + 0.1 + b)  # the opening's centre line, 0.15 from either post
    gate = Passage("gate", (mid, -1.15, -0.45), (mid, -0.25, -0.45))
    return Environment("floor", tuple(prims), (0.0, 0.0, 0.1), seed, passages=(gate,))


def room(seed: int = 0) -> Environment:
    """A closed room with a doorway into a second space, seen from inside (no background, so the
    images have no alpha and the NeRF no visual hull). Room A is x in [-1.3, 0.25], room B x in
    [0.35, 1.3], both y in [-1.1, 1.1], floor top z = -0.9, ceiling z = 0.9; the dividing wall's
    doorway is 0.5 wide (y in [-0.25, 0.25]) and 1.3 high. Furniture in A: a table on thin legs, a
    cabinet, a pillar and a lamp hanging from the ceiling on a rod; in B: a crate and a ball.

    The cameras stand in both spaces, as a capture walked through them would: with cameras in A
    only, B was seen through the doorway alone, and its served distance was off by 0.080 at the
    median (A: 0.024), with 32 of 71 plans into B stalled (docs/training.md, "The room scene")."""
    rng = np.random.default_rng(seed)
    tint = lambda c: tuple(float(np.clip(v + rng.uniform(-0.05, 0.05), 0, 1)) for v in c)  # noqa: E731
    z0, z1, t = FLOOR_TOP, 0.9, 0.1  # floor top, ceiling, wall thickness
    wall = (0.8, 0.78, 0.7)
    prims: list[Primitive] = [
        Box("floor", tint((0.5, 0.45, 0.4)), (-1.4, -1.2, z0 - t), (1.4, 1.2, z0)),
        Box("ceiling", tint((0.9, 0.9, 0.88)), (-1.4, -1.2, z1), (1.4, 1.2, z1 + t)),
        Box("wall -x", tint(wall), (-1.4, -1.2, z0), (-1.3, 1.2, z1)),
        Box("wall +x", tint(wall), (1.3, -1.2, z0), (1.4, 1.2, z1)),
        Box("wall -y", tint((0.7, 0.75, 0.8)), (-1.3, -1.2, z0), (1.3, -1.1, z1)),
        Box("wall +y", tint((0.75, 0.7, 0.8)), (-1.3, 1.1, z0), (1.3, 1.2, z1)),
        # the dividing wall at x in [0.25, 0.35], with a doorway y in [-0.25, 0.25], z up to 0.4
        Box("divider -y", tint((0.65, 0.55, 0.5)), (0.25, -1.1, z0), (0.35, -0.25, z1)),
        Box("divider +y", tint((0.65, 0.55, 0.5)), (0.25, 0.25, z0), (0.35, 1.1, z1)),
        Box("divider lintel", tint((0.65, 0.55, 0.5)), (0.25, -0.25, 0.4), (0.35, 0.25, z1)),
        Box("table top", tint((0.45, 0.65, 0.35)), (-0.9, 0.3, -0.35), (-0.3, 0.8, -0.3)),
        Box("cabinet", tint((0.35, 0.3, 0.55)), (-1.3, -1.1, z0), (-0.9, -0.6, 0.2)),
        Cylinder("pillar", tint((0.75, 0.3, 0.25)), (-0.2, -0.5), 0.08, z0, z1),
        Cylinder("lamp rod", tint((0.2, 0.2, 0.2)), (-0.6, 0.0), 0.012, 0.45, z1),
        Sphere("lamp", tint((0.9, 0.8, 0.3)), (-0.6, 0.0, 0.35), 0.1),
        Box("crate", tint((0.7, 0.45, 0.2)), (0.8, -0.9, z0), (1.2, -0.5, -0.5)),
        Sphere("ball", tint((0.3, 0.6, 0.8)), (0.9, 0.5, -0.65), 0.25),
    ]
    for k, (x, y) in enumerate(((-0.85, 0.35), (-0.35, 0.35), (-0.85, 0.75), (-0.35, 0.75))):
        prims.append(Cylinder(f"table leg {k + 1}", tint((0.3, 0.45, 0.25)), (x, y), 0.02, z0, -0.35))
    return Environment("room", tuple(prims), (0.0, 0.0, 0.0), seed,
                       camera_region=((-1.1, -0.9, -0.4), (1.1, 0.9, 0.6)),
                       look_region=((-1.3, -1.1, z0), (1.3, 1.1, z1)),
                       passages=(Passage("doorway", (-0.15, 0.0, -0.25), (0.75, 0.0, -0.25)),),
                       camera_angle_x=WIDE_FOV, checker_dark=ROOM_CONTRAST)


def box_room(seed: int = 0) -> Environment:
    """A 1.2-unit closed box room with a ball and a crate, seen from inside: the smallest interior,
    for debugging why an inside-out capture's NeRF does not form its geometry (docs/training.md,
    "The room scene: not built yet"); at 48 px and 80 views it trains in minutes."""
    rng = np.random.default_rng(seed)
    tint = lambda c: tuple(float(np.clip(v + rng.uniform(-0.05, 0.05), 0, 1)) for v in c)  # noqa: E731
    prims: tuple[Primitive, ...] = (
        Box("floor", tint((0.5, 0.45, 0.4)), (-0.7, -0.7, -0.7), (0.7, 0.7, -0.6)),
        Box("ceiling", tint((0.9, 0.9, 0.88)), (-0.7, -0.7, 0.6), (0.7, 0.7, 0.7)),
        Box("wall -x", tint((0.8, 0.78, 0.7)), (-0.7, -0.6, -0.6), (-0.6, 0.6, 0.6)),
        Box("wall +x", tint((0.7, 0.75, 0.8)), (0.6, -0.6, -0.6), (0.7, 0.6, 0.6)),
        Box("wall -y", tint((0.75, 0.7, 0.8)), (-0.6, -0.7, -0.6), (0.6, -0.6, 0.6)),
        Box("wall +y", tint((0.65, 0.55, 0.5)), (-0.6, 0.6, -0.6), (0.6, 0.7, 0.6)),
        Sphere("ball", tint((0.3, 0.6, 0.8)), (0.35, 0.3, -0.4), 0.15),
        Box("crate", tint((0.7, 0.45, 0.2)), (-0.5, -0.5, -0.6), (-0.25, -0.25, -0.35)),
    )
    return Environment("box_room", prims, (0.0, 0.0, 0.0), seed,
                       camera_region=((-0.3, -0.3, -0.2), (0.3, 0.3, 0.3)),
                       look_region=((-0.6, -0.6, -0.6), (0.6, 0.6, 0.6)), camera_angle_x=WIDE_FOV)


ENVIRONMENTS = {"floor": floor, "room": room, "box_room": box_room}
