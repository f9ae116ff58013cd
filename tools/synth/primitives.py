"""The shapes an environment is made of: each one a trimesh mesh (what is rendered) and its exact
signed distance (what the served distance is judged against).

Why analytic distances beside the meshes: a closest-point query on a mesh is slow in trimesh
(rtree candidates, then exact triangle distances, in Python), and a report asks for hundreds of
thousands of points. Boxes are meshed exactly; spheres and cylinders are meshed finely
enough that the mesh and the analytic shape differ by far less than the accuracy being judged
(:func:`mesh_gap`: the meshes straddle the shapes, within 0.06% of a sphere's radius and 0.11% of a
cylinder's, under 0.0002 units here), and
tests/test_synth.py checks the analytic distance against trimesh's closest-point distance on
the mesh itself.

The distances themselves are the package's (:func:`nerfgrad.groundtruth.shape_from_dict`):
one formula per shape, which the evaluation reads back from ``environment.json``.

Conventions: world units of the scene; z is up; the signed distance is positive outside, negative
inside, and its gradient points away from the shape (the served field's convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import trimesh

from nerfgrad.groundtruth import AnalyticTruth, shape_from_dict

#: segments around a cylinder and the icosphere subdivision: mesh-to-shape gap <= 0.4% of the radius
CYLINDER_SECTIONS = 48
SPHERE_SUBDIVISIONS = 4


@dataclass(frozen=True)
class Primitive:
    """One shape with a base colour (linear RGB in [0, 1]) and a name for the report."""

    name: str
    colour: tuple[float, float, float] = field(default=(0.7, 0.7, 0.7))

    def mesh(self) -> trimesh.Trimesh:
        raise NotImplementedError

    def sdf(self, p: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def to_dict(self) -> dict:
        raise NotImplementedError


@dataclass(frozen=True)
class Box(Primitive):
    """An axis-aligned box from ``lo`` to ``hi``."""

    lo: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hi: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def mesh(self) -> trimesh.Trimesh:
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return trimesh.creation.box(extents=hi - lo, transform=trimesh.transformations.translation_matrix((lo + hi) / 2))

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return shape_from_dict(self.to_dict()).sdf(p)

    def to_dict(self) -> dict:
        return {"kind": "box", "name": self.name, "lo": list(self.lo), "hi": list(self.hi), "colour": list(self.colour)}


@dataclass(frozen=True)
class Sphere(Primitive):
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.5

    def mesh(self) -> trimesh.Trimesh:
        m = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=1.0)
        # the icosphere's vertices lie on the sphere and its faces inside: scale it out by the
        # face-centre deficit's half so the mesh straddles the true sphere
        m.apply_scale(self.radius * (1 + 0.5 * mesh_gap("sphere")))
        m.apply_translation(self.centre)
        return m

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return shape_from_dict(self.to_dict()).sdf(p)

    def to_dict(self) -> dict:
        return {"kind": "sphere", "name": self.name, "centre": list(self.centre), "radius": self.radius,
                "colour": list(self.colour)}


@dataclass(frozen=True)
class Cylinder(Primitive):
    """A vertical (z-axis) capped cylinder: ``centre`` of its axis, ``radius``, from ``z0`` to ``z1``."""

    centre: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.1
    z0: float = 0.0
    z1: float = 1.0

    def mesh(self) -> trimesh.Trimesh:
        m = trimesh.creation.cylinder(radius=self.radius * (1 + 0.5 * mesh_gap("cylinder")), height=self.z1 - self.z0,
                                      sections=CYLINDER_SECTIONS)
        m.apply_translation((self.centre[0], self.centre[1], (self.z0 + self.z1) / 2))
        return m

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return shape_from_dict(self.to_dict()).sdf(p)

    def to_dict(self) -> dict:
        return {"kind": "cylinder", "name": self.name, "centre": list(self.centre), "radius": self.radius,
                "z0": self.z0, "z1": self.z1, "colour": list(self.colour)}


def mesh_gap(kind: str) -> float:
    """Largest radial gap between a unit shape and its inscribed mesh (faces inside, vertices on it):
    1 - cos(pi / sections) for a cylinder; for the icosphere the measured face-centre deficit."""
    if kind == "cylinder":
        return 1.0 - math.cos(math.pi / CYLINDER_SECTIONS)
    m = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=1.0)
    return float(1.0 - np.linalg.norm(m.triangles_center, axis=1).min())


def union_sdf(prims: list[Primitive], p: np.ndarray) -> np.ndarray:
    """Signed distance of the union (world units, positive outside): the package's
    :class:`~nerfgrad.groundtruth.AnalyticTruth` over the shapes, the one judge of every scene."""
    return truth_of(prims).signed_distance(p)


def union_sdf_gradient(prims: list[Primitive], p: np.ndarray) -> np.ndarray:
    """Unit gradient of :func:`union_sdf`: away from obstacles."""
    return truth_of(prims).signed_distance_gradient(p)


def truth_of(prims: list[Primitive]) -> AnalyticTruth:
    return AnalyticTruth([shape_from_dict(p.to_dict()) for p in prims])


def primitive_from_dict(d: dict) -> Primitive:
    kind, colour = d["kind"], tuple(d.get("colour", (0.7, 0.7, 0.7)))
    if kind == "box":
        return Box(d["name"], colour, tuple(d["lo"]), tuple(d["hi"]))
    if kind == "sphere":
        return Sphere(d["name"], colour, tuple(d["centre"]), float(d["radius"]))
    if kind == "cylinder":
        return Cylinder(d["name"], colour, tuple(d["centre"]), float(d["radius"]), float(d["z0"]), float(d["z1"]))
    raise ValueError(f"unknown primitive kind {kind!r}")
