"""`python -m tools.synth phone NAME --out DIR`: an environment as a phone video of it would come
out of COLMAP and ``ns-process-data``: a nerfstudio transforms.json, JPEG frames, and the sparse
model COLMAP triangulates, with the exact shapes kept as the ground truth.

Why: real captures cannot be downloaded here, and every other data set this tool makes is clean
(alpha, a pinhole, exact poses, nothing beyond the box), which is exactly what a user's phone
video is not (issue 38). What is imitated, and how:

- **a world beyond the box**: for ``floor``, a hall around it (floor 16 x 12 units, walls 0.2
  thick at x = +-8 and y = +-6, a ceiling at z = 2.6, shelves along two walls), its surfaces
  textured with a 0.3-unit checker whose cells carry hashed tints, so features far away can be
  matched; the environment's own 2.6-unit floor slab is replaced by the hall's floor (same top,
  z = -0.9, same colour). ``room`` is closed already: nothing beyond its walls can be seen, so it
  gets no surroundings. Every frame is opaque: no alpha, no masks;
- **a glossy floor**: the shape named ``floor`` reflects one mirror bounce (Schlick's Fresnel
  term, base reflectance ``GLOSS_R0``, shaded Lambertian at the second hit, no further bounce and
  no blur of the reflection: a cheap stand-in for a polished floor, stated as such);
- **the lens**: OPENCV distortion (k1, k2, p1, p2) applied when rendering (each distorted pixel's
  ray found by inverting the model by fixed-point iteration) and written into transforms.json and
  the COLMAP camera; one camera for the whole video, ~69 degrees across (``WIDE_FOV``);
- **exposure**: each frame's linear radiance scaled by exp(N(0, ``exposure_sigma``)) (auto
  exposure hunting), a little sensor noise (sigma 0.01), clipped and written as JPEG (quality 92);
- **motion blur**: each of a pixel's 2 x 2 rays is traced at its own moment of the shutter (a
  share ``shutter`` of the frame interval, stratified), along the walked path;
- **a walked path**: ``floor``: one loop around the obstacles at a hand's height, radius 2.3-2.7,
  looking at a drifting point near the middle; ``room``: a closed walk through room A, the
  doorway, room B and back, looking about the walking direction. Frames are evenly spaced in time;
- **COLMAP-sized pose noise**: the poses written (transforms.json and the sparse model alike) are
  the true mid-exposure poses with a rotation of ``rot_noise_deg`` (rms, per axis) and a shift of
  ``shift_noise`` world units (rms, per axis); the images are rendered at the true poses;
- **the sparse model**: ``points`` surface points drawn over the shapes (area-weighted, the
  surroundings' share ``WORLD_SHARE``); a frame observes a point where it projects inside the
  image, faces the camera within ``MAX_VIEW_ANGLE_DEG`` of its normal, and the ray from the
  camera meets nothing first (embree on the exact meshes: occlusion checked); the keypoint is the
  true projection plus N(0, ``keypoint_sigma_px``) pixels; a point seen by at least
  ``MIN_TRACK`` frames with a triangulation angle of at least ``MIN_TRI_ANGLE_DEG`` is
  triangulated from its keypoints with the *noisy* poses (least squares over the rays), as COLMAP
  does, and observations reprojecting more than ``MAX_REPROJ_PX`` from their keypoint are dropped
  (COLMAP's filter). Written by pycolmap as a binary model, ``colmap/sparse/0`` (ns-process-data's
  layout), in COLMAP's world frame: nerfstudio's frame is ``applied_transform`` times it, which
  transforms.json records.

Output (``--out DIR``): ``transforms.json`` (OpenGL camera-to-world poses, world units of the
environment, z up; ``camera_model`` OPENCV; ``applied_transform``), ``images/frame_00001.jpg``
..., ``colmap/sparse/0/`` (cameras, images, points3D, with tracks), ``environment.json`` (every
shape, the surroundings included: the exact signed distance) and ``capture.json`` (what was drawn:
the true poses, exposures, the noise, the sparse points' distance to the exact surface).

Sizes: the defaults are a real capture's (100 frames at 848 x 480, ~6,000 sparse points; several
minutes on 2 cores); tests use a few frames at a few dozen pixels.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial.transform import Rotation, Slerp
from trimesh.ray.ray_pyembree import RayMeshIntersector

from tools.synth.environments import ENVIRONMENTS, FLOOR_TOP, WIDE_FOV, Environment
from tools.synth.primitives import Box, Primitive, truth_of
from tools.synth.render import AMBIENT, CHECKER, LIGHT, look_at

#: nerfstudio's applied_transform (colmap_utils.colmap_to_json): its frame = A @ COLMAP's world
APPLIED_TRANSFORM = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0]])
GLOSS_R0 = 0.12  # the floor's reflectance at normal incidence (polished stone ~0.05-0.15)
WORLD_CHECKER = 0.3  # world units per checker cell of the surroundings
WORLD_SHARE = 0.35  # of the sparse model's candidate points, drawn on the surroundings
MIN_TRACK = 3  # frames a point must be seen in
MIN_TRI_ANGLE_DEG = 2.0  # COLMAP's mapper keeps points triangulated at >= 1.5 degrees
MAX_REPROJ_PX = 4.0  # COLMAP's filter_max_reproj_error
MAX_VIEW_ANGLE_DEG = 75.0  # beyond this from the surface normal, features are not matched
SUPER = 2  # rays per pixel along each axis, each at its own moment of the shutter
JPEG_QUALITY = 92


@dataclass(frozen=True)
class PhoneConfig:
    """What the phone and its operator do; world units, radians unless named _deg, pixels _px."""

    frames: int = 100
    width: int = 848
    height: int = 480
    fov_x: float = WIDE_FOV
    k1: float = -0.06
    k2: float = 0.015
    p1: float = 4e-4
    p2: float = -3e-4
    exposure_sigma: float = 0.15  # log-exposure, per frame
    shutter: float = 0.3  # share of the frame interval the shutter is open
    rot_noise_deg: float = 0.1  # COLMAP's pose error on a good capture: ~0.1 degree
    shift_noise: float = 0.003  # world units (the scene is ~3 units across)
    points: int = 8000  # candidate surface points of the sparse model
    keypoint_sigma_px: float = 0.5
    seed: int = 0

    @property
    def focal(self) -> float:
        return 0.5 * self.width / math.tan(0.5 * self.fov_x)

    def lens(self) -> tuple[float, float, float, float, float, float, float, float]:
        """COLMAP's OPENCV parameters: fx, fy, cx, cy, k1, k2, p1, p2 (pixel centres at +0.5)."""
        f = self.focal
        return f, f, 0.5 * self.width, 0.5 * self.height, self.k1, self.k2, self.p1, self.p2


# --- the world ---------------------------------------------------------------------------------

def surroundings(env: Environment) -> tuple[tuple[Primitive, ...], tuple[Primitive, ...]]:
    """(the environment's shapes as the phone sees them, the surroundings' shapes). ``floor``
    stands in a hall (the module doc); ``room`` is closed and gets none."""
    if env.name != "floor":
        return env.primitives, ()
    named = {p.name: p for p in env.primitives}
    colour = named["floor"].colour
    hx, hy, top, t = 8.0, 6.0, 2.6, 0.2
    z0 = FLOOR_TOP
    hall_floor = Box("floor", colour, (-hx, -hy, z0 - t), (hx, hy, z0))
    world = (
        Box("world: ceiling", (0.85, 0.85, 0.8), (-hx, -hy, top), (hx, hy, top + t)),
        Box("world: wall -x", (0.7, 0.72, 0.65), (-hx - t, -hy, z0), (-hx, hy, top)),
        Box("world: wall +x", (0.65, 0.7, 0.75), (hx, -hy, z0), (hx + t, hy, top)),
        Box("world: wall -y", (0.75, 0.65, 0.6), (-hx, -hy - t, z0), (hx, -hy, top)),
        Box("world: wall +y", (0.6, 0.7, 0.6), (-hx, hy, z0), (hx, hy + t, top)),
        Box("world: shelf 1", (0.5, 0.35, 0.25), (-hx, -2.0, z0), (-hx + 0.6, 1.5, 1.2)),
        Box("world: shelf 2", (0.35, 0.4, 0.5), (-3.0, hy - 0.6, z0), (2.5, hy, 0.9)),
        Box("world: crate", (0.6, 0.5, 0.3), (4.0, -3.5, z0), (5.0, -2.5, 0.1)),
    )
    return (hall_floor, *(p for p in env.primitives if p.name != "floor")), world


def _hash01(cell: np.ndarray) -> np.ndarray:
    """A deterministic pseudo-random number in [0, 1) per integer cell (N, 3)."""
    h = (cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)
    return ((h * 2654435761) % 4294967296) / 4294967296.0


class PhoneRenderer:
    """Embree over every shape (the environment's and its surroundings'), shaded as in
    :class:`tools.synth.render.Renderer` (Lambertian, the same key light and 0.1-unit checker on
    the environment's shapes), the surroundings with a tinted 0.3-unit checker, the floor glossy."""

    def __init__(self, shapes: tuple[Primitive, ...], world: tuple[Primitive, ...], checker_dark: float) -> None:
        prims = (*shapes, *world)
        meshes = [p.mesh() for p in prims]
        self.mesh = trimesh.util.concatenate(meshes)
        self.face_colour = np.concatenate([np.tile(p.colour, (len(m.faces), 1)) for p, m in zip(prims, meshes)])
        self.face_world = np.concatenate([np.full(len(m.faces), p in world) for p, m in zip(prims, meshes)])
        self.face_glossy = np.concatenate([np.full(len(m.faces), p.name == "floor") for p, m in zip(prims, meshes)])
        self.rays = RayMeshIntersector(self.mesh)
        self.checker_dark = checker_dark

    def first_hit(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(face per ray, -1 where none; hit point (N, 3); distance along the unit ray, inf where none)."""
        tri, ray, loc = self.rays.intersects_id(o, d, multiple_hits=False, return_locations=True)
        face = np.full(len(o), -1)
        face[ray] = tri
        pts = np.zeros_like(o)
        pts[ray] = loc
        dist = np.full(len(o), np.inf)
        dist[ray] = np.linalg.norm(loc - o[ray], axis=1)
        return face, pts, dist

    def _diffuse(self, face: np.ndarray, p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(linear colour (N, 3) of the hit faces at points p seen along d, the seen side's normal)."""
        n = self.mesh.face_normals[face]
        n = np.where(((n * d).sum(-1) > 0)[:, None], -n, n)
        shade = AMBIENT + (1 - AMBIENT) * np.clip(n @ LIGHT, 0.0, 1.0)
        world = self.face_world[face]
        size = np.where(world, WORLD_CHECKER, CHECKER)[:, None]
        cell = np.floor(p / size).astype(np.int64)
        dark = cell.sum(-1) % 2 == 1
        tex = np.where(dark, self.checker_dark, 1.0)
        tex = np.where(world, tex * (0.6 + 0.4 * _hash01(cell)), tex)  # surroundings: cells of their own tint
        return self.face_colour[face] * (shade * tex)[:, None], n

    def radiance(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Linear colour (N, 3) along unit rays: the first hit shaded, the floor with one mirror bounce."""
        face, p, _ = self.first_hit(o, d)
        out = np.zeros((len(o), 3))
        hit = face >= 0
        col, n = self._diffuse(face[hit], p[hit], d[hit])
        out[hit] = col
        gl = np.flatnonzero(hit)[self.face_glossy[face[hit]]]
        if gl.size:
            k = np.flatnonzero(self.face_glossy[face[hit]])
            nn, dd = n[k], d[gl]
            cos = np.clip(-(nn * dd).sum(-1), 0.0, 1.0)
            fres = GLOSS_R0 + (1 - GLOSS_R0) * (1 - cos) ** 5
            r = dd - 2 * (dd * nn).sum(-1, keepdims=True) * nn
            f2, p2, _ = self.first_hit(p[gl] + 1e-4 * nn, r)
            refl = np.zeros((gl.size, 3))
            h2 = f2 >= 0
            if h2.any():
                refl[h2] = self._diffuse(f2[h2], p2[h2], r[h2])[0]
            out[gl] = (1 - fres[:, None]) * out[gl] + fres[:, None] * refl
        return out


# --- the lens ----------------------------------------------------------------------------------

def distort(x: np.ndarray, y: np.ndarray, cfg: PhoneConfig) -> tuple[np.ndarray, np.ndarray]:
    """OPENCV: undistorted normalised image coordinates (y down) -> distorted ones."""
    r2 = x * x + y * y
    rad = 1 + cfg.k1 * r2 + cfg.k2 * r2 * r2
    return (x * rad + 2 * cfg.p1 * x * y + cfg.p2 * (r2 + 2 * x * x),
            y * rad + 2 * cfg.p2 * x * y + cfg.p1 * (r2 + 2 * y * y))


def undistort_points(xd: np.ndarray, yd: np.ndarray, cfg: PhoneConfig, iters: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`distort` by fixed-point iteration (as OpenCV's undistortPoints);
    converges to ~1e-12 over the frame at these coefficients."""
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        r2 = x * x + y * y
        rad = 1 + cfg.k1 * r2 + cfg.k2 * r2 * r2
        x = (xd - 2 * cfg.p1 * x * y - cfg.p2 * (r2 + 2 * x * x)) / rad
        y = (yd - 2 * cfg.p2 * x * y - cfg.p1 * (r2 + 2 * y * y)) / rad
    return x, y


def project(points: np.ndarray, c2w: np.ndarray, cfg: PhoneConfig) -> tuple[np.ndarray, np.ndarray]:
    """(pixel coordinates (N, 2) through the distorted lens, depth in front of the camera (N,))
    of world points in an OpenGL camera-to-world pose; pixel centres at +0.5, v down."""
    fx, fy, cx, cy = cfg.lens()[:4]
    local = (points - c2w[:3, 3]) @ c2w[:3, :3]
    depth = -local[:, 2]
    safe = np.where(depth > 1e-9, depth, 1e-9)
    xd, yd = distort(local[:, 0] / safe, -local[:, 1] / safe, cfg)
    return np.stack([fx * xd + cx, fy * yd + cy], -1), depth


# --- the walk ----------------------------------------------------------------------------------

def _catmull_rom(points: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A closed Catmull-Rom curve through ``points`` (K, 3) at parameters t in [0, 1)."""
    k = len(points)
    s = (np.asarray(t) % 1.0) * k
    i = np.floor(s).astype(int)
    u = (s - i)[:, None]
    p0, p1, p2, p3 = (points[(i + j) % k] for j in (-1, 0, 1, 2))
    return 0.5 * (2 * p1 + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u ** 2 + (-p0 + 3 * p1 - 3 * p2 + p3) * u ** 3)


#: room: a closed walk through room A, the doorway (x 0.25..0.35, |y| < 0.25, z < 0.4), room B and back
ROOM_WALK = np.array([(-1.0, 0.15, 0.05), (-0.8, 0.8, 0.1), (-0.3, 0.85, 0.05), (-0.05, 0.3, 0.05),
                      (0.3, 0.02, 0.0), (0.7, -0.2, 0.05), (1.0, 0.1, 0.1), (0.95, 0.8, 0.05), (0.55, 0.35, 0.0),
                      (0.3, -0.02, -0.05), (-0.1, -0.15, 0.0), (-0.6, -0.35, 0.05)])


def walk(env: Environment, t: np.ndarray) -> np.ndarray:
    """True OpenGL camera-to-world poses (N, 4, 4) at times t in [0, 1) along the walked path."""
    t = np.asarray(t, dtype=np.float64)
    w = 2 * math.pi * t
    if env.name == "room":
        eye = _catmull_rom(ROOM_WALK, t)
        ahead = _catmull_rom(ROOM_WALK, t + 0.01) - eye
        yaw = np.arctan2(ahead[:, 1], ahead[:, 0]) + np.radians(55) * np.sin(3 * w)
        pitch = np.radians(-12) + np.radians(8) * np.sin(5 * w)
        fwd = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
        return np.stack([look_at(e, e + f) for e, f in zip(eye, fwd)])
    # floor (and anything seen from outside): one loop around, at a hand's height
    r = 2.5 + 0.2 * np.sin(3 * w)
    eye = np.stack([r * np.cos(w), r * np.sin(w), 0.45 + 0.12 * np.sin(5 * w)], -1)
    look = np.stack([0.3 * np.sin(2 * w), 0.3 * np.cos(3 * w), -0.2 + 0.15 * np.sin(4 * w)], -1)
    return np.stack([look_at(e, g) for e, g in zip(eye, look)])


def perturb(c2w: np.ndarray, rng: np.random.Generator, rot_deg: float, shift: float) -> np.ndarray:
    """Poses as COLMAP would return them: each rotated by a random small rotation (rms ``rot_deg``
    per axis, about the camera centre) and moved by N(0, ``shift``) per axis."""
    out = c2w.copy()
    rot = Rotation.from_rotvec(np.radians(rot_deg) * rng.normal(size=(len(c2w), 3))).as_matrix()
    out[:, :3, :3] = rot @ c2w[:, :3, :3]
    out[:, :3, 3] += shift * rng.normal(size=(len(c2w), 3))
    return out


# --- rendering ---------------------------------------------------------------------------------

def _interpolated(c2w_a: np.ndarray, c2w_b: np.ndarray, u: float) -> np.ndarray:
    """The pose a share u of the way from a to b (slerp, linear centre)."""
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([c2w_a[:3, :3], c2w_b[:3, :3]])))
    out = np.eye(4)
    out[:3, :3] = slerp([u]).as_matrix()[0]
    out[:3, 3] = (1 - u) * c2w_a[:3, 3] + u * c2w_b[:3, 3]
    return out


def render_frame(r: PhoneRenderer, env: Environment, t: float, dt: float, cfg: PhoneConfig) -> np.ndarray:
    """(H, W, 3) linear radiance of the frame at time t (the shutter open over t +- shutter dt / 2),
    through the distorted lens; each of a pixel's SUPER^2 rays at its own stratified moment."""
    fx, fy, cx, cy = cfg.lens()[:4]
    h, w = cfg.height, cfg.width
    jj, ii = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    ends = walk(env, np.array([t - 0.5 * cfg.shutter * dt, t + 0.5 * cfg.shutter * dt]))
    acc = np.zeros((h * w, 3))
    n = SUPER * SUPER
    for k in range(n):
        sy, sx = divmod(k, SUPER)
        u_time = (k + 0.5) / n  # stratified over the shutter
        c2w = _interpolated(ends[0], ends[1], u_time)
        xd = (ii + (sx + 0.5) / SUPER - cx) / fx
        yd = (jj + (sy + 0.5) / SUPER - cy) / fy
        x, y = undistort_points(xd.ravel(), yd.ravel(), cfg)
        dirs = np.stack([x, -y, -np.ones_like(x)], -1)  # OpenGL camera frame: y up, looks down -z
        d = dirs @ c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        acc += r.radiance(np.broadcast_to(c2w[:3, 3], d.shape).copy(), d)
    return (acc / n).reshape(h, w, 3)


# --- the sparse model --------------------------------------------------------------------------

def _surface_samples(r: PhoneRenderer, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n points on the shapes' faces (area-weighted; the surroundings' share WORLD_SHARE) and their normals."""
    area = r.mesh.area_faces
    wts = np.where(r.face_world, WORLD_SHARE * area / max(area[r.face_world].sum(), 1e-12),
                   (1 - WORLD_SHARE if r.face_world.any() else 1.0) * area / area[~r.face_world].sum())
    face = rng.choice(len(area), size=n, p=wts / wts.sum())
    tri = r.mesh.triangles[face]
    a, b = rng.uniform(size=(2, n, 1))
    flip = (a + b) > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    p = tri[:, 0] + a * (tri[:, 1] - tri[:, 0]) + b * (tri[:, 2] - tri[:, 0])
    return p, r.mesh.face_normals[face]


def observe(r: PhoneRenderer, points: np.ndarray, normals: np.ndarray, c2w: np.ndarray,
            cfg: PhoneConfig) -> tuple[np.ndarray, np.ndarray]:
    """(seen (N,) bool, pixel (N, 2)): the camera sees the point in frame, within
    MAX_VIEW_ANGLE_DEG of the side of the surface facing it, and nothing of the shapes lies
    between (the first hit along the camera's ray to it is the point itself, within 2e-3 units)."""
    px, depth = project(points, c2w, cfg)
    eye = c2w[:3, 3]
    to_cam = eye - points
    dist = np.linalg.norm(to_cam, axis=1)
    cos = (normals * to_cam).sum(-1) / np.maximum(dist, 1e-12)
    ok = ((depth > 0.05) & (px[:, 0] >= 0) & (px[:, 0] < cfg.width) & (px[:, 1] >= 0) & (px[:, 1] < cfg.height)
          & (np.abs(cos) >= math.cos(math.radians(MAX_VIEW_ANGLE_DEG))))
    idx = np.flatnonzero(ok)
    if idx.size:
        d = -to_cam[idx] / dist[idx, None]
        _, _, hit = r.first_hit(np.broadcast_to(eye, (idx.size, 3)).copy(), d)
        ok[idx] = hit >= dist[idx] - 2e-3
    return ok, px


def triangulate(pixels: np.ndarray, c2w: np.ndarray, cfg: PhoneConfig) -> np.ndarray:
    """The point nearest all the rays (least squares) of keypoints (K, 2) in posed cameras (K, 4, 4)."""
    fx, fy, cx, cy = cfg.lens()[:4]
    x, y = undistort_points((pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy, cfg)
    d = np.einsum("kij,kj->ki", c2w[:, :3, :3], np.stack([x, -y, -np.ones_like(x)], -1))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    return np.linalg.solve(proj.sum(0), np.einsum("kij,kj->i", proj, c2w[:, :3, 3]))


def sparse_model(r: PhoneRenderer, true_c2w: np.ndarray, noisy_c2w: np.ndarray, images: list[np.ndarray],
                 cfg: PhoneConfig, rng: np.random.Generator) -> dict:
    """The sparse points as COLMAP would triangulate them (module doc): world points (P, 3) in the
    transforms.json frame, their colours, their tracks [(frame, keypoint (u, v))...] and each
    point's true surface sample."""
    cand, normals = _surface_samples(r, cfg.points, rng)
    seen = np.zeros((len(true_c2w), len(cand)), dtype=bool)
    pix = np.zeros((len(true_c2w), len(cand), 2))
    for i, c in enumerate(true_c2w):
        seen[i], pix[i] = observe(r, cand, normals, c, cfg)
    pts, cols, tracks, truth = [], [], [], []
    for j in np.flatnonzero(seen.sum(0) >= MIN_TRACK):
        frames = np.flatnonzero(seen[:, j])
        rays = cand[j] - true_c2w[frames, :3, 3]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        if math.degrees(math.acos(float(np.clip((rays @ rays.T).min(), -1, 1)))) < MIN_TRI_ANGLE_DEG:
            continue
        kp = pix[frames, j] + rng.normal(0.0, cfg.keypoint_sigma_px, (len(frames), 2))
        x = triangulate(kp, noisy_c2w[frames], cfg)
        err = np.array([np.linalg.norm(project(x[None], noisy_c2w[f], cfg)[0][0] - k) for f, k in zip(frames, kp)])
        keep = err <= MAX_REPROJ_PX
        if keep.sum() < 2:
            continue
        if not keep.all():
            frames, kp = frames[keep], kp[keep]
            x = triangulate(kp, noisy_c2w[frames], cfg)
        colour = np.mean([images[f][min(int(k[1]), cfg.height - 1), min(int(k[0]), cfg.width - 1)]
                          for f, k in zip(frames, kp)], axis=0)
        pts.append(x), cols.append(colour), truth.append(cand[j])
        tracks.append([(int(f), (float(k[0]), float(k[1]))) for f, k in zip(frames, kp)])
    return {"points": np.asarray(pts).reshape(-1, 3), "colours": np.asarray(cols).reshape(-1, 3),
            "tracks": tracks, "true_points": np.asarray(truth).reshape(-1, 3)}


def write_colmap(path: Path, names: list[str], noisy_c2w: np.ndarray, sparse: dict, cfg: PhoneConfig) -> Path:
    """The sparse model as COLMAP writes it (binary, through pycolmap): one OPENCV camera, the
    images with their keypoints and world-to-camera poses (OpenCV camera axes), the points with
    their tracks, all in COLMAP's world frame (= APPLIED_TRANSFORM^T of the transforms.json frame)."""
    import pycolmap

    a = APPLIED_TRANSFORM[:, :3]
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="OPENCV", width=cfg.width, height=cfg.height,
                                                    params=list(cfg.lens()), camera_id=1))
    per_image: list[list[tuple[int, tuple[float, float]]]] = [[] for _ in names]  # (point index, keypoint)
    for j, tr in enumerate(sparse["tracks"]):
        for f, kp in tr:
            per_image[f].append((j, kp))
    flip = np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes -> OpenCV's
    index: dict[tuple[int, int], int] = {}
    for i, (name, c2w) in enumerate(zip(names, noisy_c2w)):
        kps = np.array([kp for _, kp in per_image[i]], dtype=np.float64).reshape(-1, 2)
        for k, (j, _) in enumerate(per_image[i]):
            index[(i, j)] = k
        r_cw = a.T @ c2w[:3, :3] @ flip  # camera (OpenCV) -> COLMAP world
        c = a.T @ c2w[:3, 3]
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(r_cw.T), -r_cw.T @ c)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, keypoints=kps, camera_id=1, image_id=i + 1), pose)
    for j, (x, col, tr) in enumerate(zip(sparse["points"], sparse["colours"], sparse["tracks"])):
        track = pycolmap.Track()
        for f, _ in tr:
            track.add_element(f + 1, index[(f, j)])
        rec.add_point3D(a.T @ x, track, np.clip(np.round(col * 255), 0, 255).astype(np.uint8))
    rec.update_point_3d_errors()
    path.mkdir(parents=True, exist_ok=True)
    rec.write(str(path))
    return path


# --- the capture -------------------------------------------------------------------------------

def write_capture(env: Environment, out: Path, cfg: PhoneConfig = PhoneConfig(), progress: bool = True) -> dict:
    """Render ``env`` as a phone video into ``out`` (the module doc's layout); a summary."""
    from tqdm import tqdm

    rng = np.random.default_rng(cfg.seed + 4242)
    shapes, world = surroundings(env)
    r = PhoneRenderer(shapes, world, env.checker_dark)
    n = cfg.frames
    times = (np.arange(n) + 0.5) / n
    true_c2w = walk(env, times)
    noisy = perturb(true_c2w, rng, cfg.rot_noise_deg, cfg.shift_noise)
    exposure = np.exp(cfg.exposure_sigma * rng.normal(size=n))
    (out / "images").mkdir(parents=True, exist_ok=True)
    names, frames, images = [], [], []
    for i in tqdm(range(n), desc="render phone frames", disable=not progress, ncols=100):
        img = render_frame(r, env, float(times[i]), 1.0 / n, cfg) * exposure[i]
        img = np.clip(img + rng.normal(0.0, 0.01, img.shape), 0.0, 1.0)
        images.append(img)
        name = f"frame_{i + 1:05d}.jpg"
        Image.fromarray((img * 255).round().astype(np.uint8), "RGB").save(out / "images" / name, quality=JPEG_QUALITY)
        names.append(name)
        frames.append({"file_path": f"images/{name}", "transform_matrix": noisy[i].tolist(),
                       "colmap_im_id": i + 1})
    fx, fy, cx, cy, k1, k2, p1, p2 = cfg.lens()
    meta = {"w": cfg.width, "h": cfg.height, "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "k1": k1, "k2": k2,
            "p1": p1, "p2": p2, "camera_model": "OPENCV", "frames": frames,
            "applied_transform": APPLIED_TRANSFORM.tolist()}
    (out / "transforms.json").write_text(json.dumps(meta, indent=1) + "\n")
    sparse = sparse_model(r, true_c2w, noisy, images, cfg, rng)
    write_colmap(out / "colmap" / "sparse" / "0", names, noisy, sparse, cfg)
    truth = truth_of([*shapes, *world])
    off = np.abs(truth.signed_distance(sparse["points"])) if len(sparse["points"]) else np.zeros(0)
    phone_env = replace(env, primitives=(*shapes, *world))
    (out / "environment.json").write_text(json.dumps(phone_env.to_dict(), indent=2) + "\n")
    lengths = [len(t) for t in sparse["tracks"]]
    summary = {"frames": n, "size": [cfg.width, cfg.height], "points": len(sparse["points"]),
               "mean_track_length": float(np.mean(lengths)) if lengths else 0.0,
               "point_off_surface_median": float(np.median(off)) if off.size else None,
               "point_off_surface_p99": float(np.percentile(off, 99)) if off.size else None}
    (out / "capture.json").write_text(json.dumps({
        "what": "tools.synth phone capture: what was drawn (the true poses are the rendered ones; transforms.json "
                "and colmap/ hold the noisy ones a COLMAP run would give)",
        "environment": env.name, "config": asdict(cfg), "times": times.tolist(), "true_c2w": true_c2w.tolist(),
        "exposure": exposure.tolist(), "summary": summary}, indent=1) + "\n")
    return summary


def main_phone(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.synth phone", description=__doc__.split("\n\n")[0])
    ap.add_argument("name", choices=("floor", "room"))
    ap.add_argument("--out", type=Path, required=True, metavar="DIR")
    ap.add_argument("--seed", type=int, default=0)
    d = PhoneConfig()
    ap.add_argument("--frames", type=int, default=d.frames, help=f"frames along the walk [{d.frames}]")
    ap.add_argument("--width", type=int, default=d.width, metavar="PX", help=f"[{d.width}]")
    ap.add_argument("--height", type=int, default=d.height, metavar="PX", help=f"[{d.height}]")
    ap.add_argument("--points", type=int, default=d.points, help=f"candidate sparse points [{d.points}]")
    a = ap.parse_args(argv)
    if a.frames < MIN_TRACK or a.width < 8 or a.height < 8 or a.points < 1:
        ap.error(f"expected --frames >= {MIN_TRACK}, --width/--height >= 8 px and --points >= 1")
    cfg = PhoneConfig(frames=a.frames, width=a.width, height=a.height, points=a.points, seed=a.seed)
    s = write_capture(ENVIRONMENTS[a.name](a.seed), a.out, cfg)
    print(f"wrote {a.out}: {s['frames']} frames at {a.width}x{a.height}, transforms.json, colmap/sparse/0 "
          f"({s['points']} points, mean track {s['mean_track_length']:.1f}), environment.json")
    return 0
