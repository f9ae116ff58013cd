"""Render an environment into the NeRF-synthetic layout with embree, and write its ground truth.

Output (``--out DIR``): ``transforms_{train,val,test}.json`` (``camera_angle_x``, OpenGL
camera-to-world poses: the camera looks down -z, +y up), RGBA PNGs under ``train/``, ``val/``,
``test/``, ``mesh.ply`` (every shape's mesh, what was rendered) and ``environment.json`` (the
shapes, for the exact signed distance; :mod:`tools.synth.primitives`).

How a pixel is made: 2x2 rays through the pixel, each through
:func:`nerfgrad.pipeline.nerf.views.pinhole_rays` (the reader's own camera model, so the data and
the reader cannot disagree on a convention), the first hit found by embree
(``trimesh.ray.ray_pyembree``), shaded Lambertian (ambient 0.35, a key light from above) times
the shape's colour times a 0.1-unit 3D checker (so views can be matched: flat colour cannot be
triangulated; its dark cells at ``Environment.checker_dark``), then averaged: colour and alpha are the pixel's coverage-weighted mean.

Cameras: on a sphere of radius 4.6 about the environment's look-at point, seeded azimuths and
elevations between 15 and 65 degrees (around and above), every camera looking at that point; or,
for an environment seen from inside (``camera_region``), at seeded points of that region, each
looking at a seeded point of its ``look_region``. A closed environment has no background: every
pixel is opaque, and the reader treats such RGBA as images without alpha.
Deterministic from the seed; the images are the user's to make (`python -m tools.synth`), the
repository ships only the tool and what is trained from its output.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import trimesh
from PIL import Image
from tqdm import tqdm
from trimesh.ray.ray_pyembree import RayMeshIntersector

from nerfgrad.pipeline.nerf.views import pinhole_rays
from tools.synth.environments import NERF_SYNTHETIC_FOV, Environment
from tools.synth.primitives import truth_of

CAMERA_ANGLE_X = NERF_SYNTHETIC_FOV  # the default horizontal field of view, radians (Environment.camera_angle_x)
LIGHT = np.array([0.4, 0.3, 1.0]) / np.linalg.norm([0.4, 0.3, 1.0])
AMBIENT = 0.35
CHECKER = 0.1  # world units per checker cell
SUPER = 2  # rays per pixel along each axis


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """OpenGL camera-to-world (4, 4): the camera at ``eye`` looks down its -z at ``target``, world z up."""
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, up, -fwd, eye
    return c2w


def cameras(n: int, rng: np.random.Generator, target: np.ndarray, radius: float = 4.6,
            elevation_deg: tuple[float, float] = (15.0, 65.0)) -> list[np.ndarray]:
    az = rng.uniform(0, 2 * math.pi, n)
    el = np.radians(rng.uniform(*elevation_deg, n))
    eyes = target + radius * np.stack((np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)), axis=-1)
    return [look_at(e, target) for e in eyes]


def cameras_inside(n: int, rng: np.random.Generator, region: tuple, look: tuple,
                   clearance: Callable[[np.ndarray], float], min_gap: float = 0.5,
                   min_clearance: float = 0.1) -> list[np.ndarray]:
    """n cameras at seeded points of ``region`` at least ``min_clearance`` from any shape (by the
    exact distance ``clearance``), each looking at a seeded point of ``look`` at least ``min_gap``
    away (world units; both regions are (lo, hi) corners)."""
    out = []
    while len(out) < n:
        eye = rng.uniform(region[0], region[1])
        target = rng.uniform(look[0], look[1])
        if clearance(eye) < min_clearance:
            continue
        if np.linalg.norm(target - eye) >= min_gap and abs((target - eye)[2]) < 0.95 * np.linalg.norm(target - eye):
            out.append(look_at(eye, target))
    return out


class Renderer:
    """Embree over the union of the environment's meshes, with each face's shape colour."""

    def __init__(self, env: Environment) -> None:
        meshes = [p.mesh() for p in env.primitives]
        self.mesh = trimesh.util.concatenate(meshes)
        self.face_colour = np.concatenate([np.tile(p.colour, (len(m.faces), 1)) for p, m in zip(env.primitives, meshes)])
        self.rays = RayMeshIntersector(self.mesh)
        self.checker_dark = env.checker_dark

    def render(self, c2w: np.ndarray, size: int, focal: float) -> np.ndarray:
        """(size, size, 4) RGBA in [0, 1]: the covered rays' mean colour, alpha the covered share of the pixel."""
        s = size * SUPER
        o, d = pinhole_rays(torch.tensor(c2w, dtype=torch.float32), s, s, focal * SUPER, focal * SUPER, s / 2, s / 2)
        o, d = o.reshape(-1, 3).double().numpy(), d.reshape(-1, 3).double().numpy()
        tri, ray, loc = self.rays.intersects_id(o, d, multiple_hits=False, return_locations=True)
        rgba = np.zeros((s * s, 4))
        n = self.mesh.face_normals[tri]
        n = np.where(((n * d[ray]).sum(-1) > 0)[:, None], -n, n)  # the side the ray sees
        shade = AMBIENT + (1 - AMBIENT) * np.clip(n @ LIGHT, 0.0, 1.0)
        cell = np.floor(loc / CHECKER).astype(np.int64).sum(-1) % 2
        rgba[ray, :3] = self.face_colour[tri] * shade[:, None] * np.where(cell == 0, 1.0, self.checker_dark)[:, None]
        rgba[ray, 3] = 1.0
        px = rgba.reshape(size, SUPER, size, SUPER, 4).mean(axis=(1, 3))
        # PNG alpha is straight, not premultiplied: a half-covered pixel keeps its surface's colour
        px[..., :3] /= np.maximum(px[..., 3:], 1e-12)
        return px


def camera_rig(env: Environment, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """n OpenGL camera-to-world poses of ``env``'s rig: around its ``look_at``, or inside its
    ``camera_region`` (at least 0.1 from any shape). One ``rng`` drawn in order, so a split's
    cameras depend only on the seed and the splits before it (:func:`write_dataset`, tools.synth.splat)."""
    if env.camera_region is None:
        return cameras(n, rng, np.asarray(env.look_at))
    exact = truth_of(list(env.primitives))
    return cameras_inside(n, rng, env.camera_region, env.look_region,
                          lambda eye: float(exact.signed_distance(eye[None])[0]))


def write_dataset(env: Environment, out: Path, size: int = 200, views: dict[str, int] | None = None,
                  progress: bool = True) -> Path:
    """Render ``env`` into ``out`` (NeRF-synthetic layout, ``size`` px square) and its ground truth."""
    views = views or {"train": 100, "val": 10, "test": 200}
    rng = np.random.default_rng(env.seed + 1000)
    focal = 0.5 * size / math.tan(0.5 * env.camera_angle_x)
    r = Renderer(env)
    out.mkdir(parents=True, exist_ok=True)
    for split, n in views.items():
        (out / split).mkdir(exist_ok=True)
        frames = []
        rig = camera_rig(env, n, rng)
        for i, c2w in enumerate(tqdm(rig, desc=f"render {split}", disable=not progress, ncols=100)):
            img = r.render(c2w, size, focal)
            Image.fromarray((np.clip(img, 0, 1) * 255).round().astype(np.uint8), "RGBA").save(out / split / f"r_{i}.png")
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": c2w.tolist()})
        (out / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": env.camera_angle_x, "frames": frames},
                                                                 indent=1) + "\n")
    r.mesh.export(out / "mesh.ply")
    (out / "environment.json").write_text(json.dumps(env.to_dict(), indent=2) + "\n")
    return out
