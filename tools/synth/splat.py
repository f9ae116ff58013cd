"""`python -m tools.synth splat NAME --out DIR`: a 3D Gaussian Splatting PLY of an environment,
made from its exact shapes, so a splat import can be judged against exact geometry.

Real splats cannot be downloaded here, so this makes what a 3DGS optimiser converges to on a
clean capture: flat Gaussians on the surfaces, each oriented by the surface normal (its thin
axis along it) and sized by the sampling spacing (tangential standard deviation 0.6 x the spacing,
so neighbours overlap into an even sheet; normal standard deviation a tenth of that), opaque,
coloured by the shape. Only the union's surface carries Gaussians: samples inside another shape
are dropped, as no camera sees them.

Two files, in the Inria layout (x y z, nx ny nz, f_dc_0..2, f_rest_0..44, opacity as a logit,
scale_0..2 as logs, rot_0..3 a quaternion w first), float32, binary, written by plyfile:

- ``splat.ply``: the clean splat;
- ``splat-capture.ply``: what a real capture adds: floaters (``--floaters``, 3% of the surface
  Gaussians; round, 0.5-3 spacings, opacity log-uniform in [0.005, 0.3], in free space at least
  0.05 from any shape), large background Gaussians beyond the box (1%; 0.2-1 units, opaque, at
  1.5-3 box half-diagonals from its centre), positions jittered by 0.2 spacings, scales by a
  log-normal factor (sigma 0.3), opacities drawn in [0.5, 1], and quaternions not of unit length.

Beside them: ``environment.json`` (the exact shapes: ``eval-geometry``, ``eval-planning
--truth``) and ``transforms_train.json``, the environment's training cameras (poses and field
of view, no images: the same rig ``python -m tools.synth NAME`` renders), which the build reads
for its unseen rule and the evaluation for where a robot can be.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from tools.synth.environments import ENVIRONMENTS, Environment
from tools.synth.primitives import Box, Cylinder, Primitive, Sphere, truth_of
from tools.synth.render import camera_rig

#: the zeroth spherical-harmonic basis constant: colour = 0.5 + C0 * f_dc
SH_C0 = 0.28209479177387814
#: tangential and normal standard deviations per sampling spacing
TANGENT_SIGMA = 0.6
NORMAL_SIGMA = 0.06
OPACITY = 0.95


def _grid(length: float, spacing: float) -> np.ndarray:
    """Cell-centred samples of [0, length], at most ``spacing`` apart."""
    n = max(1, math.ceil(length / spacing))
    return (np.arange(n) + 0.5) * (length / n)


def _frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents completing the normals n (N, 3) to right-handed frames."""
    a = np.where(np.abs(n[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(a, n)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    return t1, np.cross(n, t1)


def surface_samples(p: Primitive, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points on the shape's surface (N, 3), normals (N, 3), the two tangents' spacings (N, 2) and
    the tangents themselves stacked (N, 2, 3), about ``spacing`` apart."""
    pts, nrm, sp, tan = [], [], [], []
    if isinstance(p, Box):
        lo, hi = np.asarray(p.lo), np.asarray(p.hi)
        for ax in range(3):
            u, v = [a for a in range(3) if a != ax]
            gu, gv = _grid(hi[u] - lo[u], spacing), _grid(hi[v] - lo[v], spacing)
            su, sv = (hi[u] - lo[u]) / len(gu), (hi[v] - lo[v]) / len(gv)
            uu, vv = np.meshgrid(gu + lo[u], gv + lo[v], indexing="ij")
            for side, val in ((-1.0, lo[ax]), (1.0, hi[ax])):
                q = np.zeros((uu.size, 3))
                q[:, u], q[:, v], q[:, ax] = uu.ravel(), vv.ravel(), val
                n = np.zeros_like(q)
                n[:, ax] = side
                t = np.zeros((len(q), 2, 3))
                t[:, 0, u], t[:, 1, v] = 1.0, side * (1.0 if (v - u) % 3 == 1 else -1.0)
                pts.append(q), nrm.append(n), sp.append(np.tile([su, sv], (len(q), 1))), tan.append(t)
    elif isinstance(p, Sphere):
        n = max(8, math.ceil(4 * math.pi * p.radius ** 2 / spacing ** 2))
        k = np.arange(n) + 0.5
        phi, theta = np.arccos(1 - 2 * k / n), math.pi * (1 + 5 ** 0.5) * k
        d = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], -1)
        s = math.sqrt(4 * math.pi / n) * p.radius
        t1, t2 = _frame(d)
        pts.append(np.asarray(p.centre) + p.radius * d), nrm.append(d), sp.append(np.full((n, 2), s))
        tan.append(np.stack([t1, t2], 1))
    elif isinstance(p, Cylinder):
        cx, cy = p.centre
        na = max(6, math.ceil(2 * math.pi * p.radius / spacing))
        gz = _grid(p.z1 - p.z0, spacing)
        a, z = np.meshgrid(2 * math.pi * (np.arange(na) + 0.5) / na, gz + p.z0, indexing="ij")
        d = np.stack([np.cos(a.ravel()), np.sin(a.ravel()), np.zeros(a.size)], -1)
        q = np.stack([cx + p.radius * d[:, 0], cy + p.radius * d[:, 1], z.ravel()], -1)
        tz = np.tile([0.0, 0.0, 1.0], (len(q), 1))
        pts.append(q), nrm.append(d)
        sp.append(np.tile([2 * math.pi * p.radius / na, (p.z1 - p.z0) / len(gz)], (len(q), 1)))
        tan.append(np.stack([np.cross(tz, d), tz], 1))
        for side, zc in ((-1.0, p.z0), (1.0, p.z1)):  # caps: rings about spacing apart
            for rho in _grid(p.radius, spacing):
                m = max(3, math.ceil(2 * math.pi * rho / spacing))
                b = 2 * math.pi * (np.arange(m) + 0.5) / m
                q = np.stack([cx + rho * np.cos(b), cy + rho * np.sin(b), np.full(m, zc)], -1)
                n = np.tile([0.0, 0.0, side], (m, 1))
                t1, t2 = _frame(n)
                pts.append(q), nrm.append(n), tan.append(np.stack([t1, t2], 1))
                sp.append(np.tile([min(spacing, 2 * math.pi * rho / m), p.radius / len(_grid(p.radius, spacing))],
                                  (m, 1)))
    else:
        raise ValueError(f"no surface sampler for {type(p).__name__}")
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(sp), np.concatenate(tan)


def surface_splat(env: Environment, spacing: float) -> dict[str, np.ndarray]:
    """The clean splat's activated Gaussians: means, scales (N, 3), rotation matrices (N, 3, 3),
    opacity (N,), colour (N, 3); only on the union's surface."""
    truth = truth_of(list(env.primitives))
    out: dict[str, list] = {"means": [], "scales": [], "rot": [], "colour": []}
    for p in env.primitives:
        q, n, sp, tan = surface_samples(p, spacing)
        keep = truth.signed_distance(q) > -0.25 * spacing  # not inside another shape
        q, n, sp, tan = q[keep], n[keep], sp[keep], tan[keep]
        rot = np.stack([tan[:, 0], tan[:, 1], n], -1)  # columns: the Gaussian's axes, the thin one last
        sig_t = TANGENT_SIGMA * sp
        out["means"].append(q)
        out["scales"].append(np.concatenate([sig_t, NORMAL_SIGMA * sp.min(-1, keepdims=True)], -1))
        out["rot"].append(rot)
        out["colour"].append(np.tile(p.colour, (len(q), 1)))
    g = {k: np.concatenate(v) for k, v in out.items()}
    g["opacity"] = np.full(len(g["means"]), OPACITY)
    return g


def capture_splat(env: Environment, clean: dict[str, np.ndarray], spacing: float, seed: int,
                  floaters: float = 0.03, background: float = 0.01) -> dict[str, np.ndarray]:
    """``clean`` with what a real capture adds (the module docstring): jitter, floaters, background."""
    rng = np.random.default_rng(seed + 7000)
    truth = truth_of(list(env.primitives))
    n = len(clean["means"])
    g = {k: v.copy() for k, v in clean.items()}
    g["means"] += rng.normal(0.0, 0.2 * spacing, (n, 3))
    g["scales"] *= np.exp(rng.normal(0.0, 0.3, (n, 3)))
    g["opacity"] = rng.uniform(0.5, 1.0, n)
    lo, hi = np.full(3, -1.5), np.full(3, 1.5)  # the environments' box (NeRF-synthetic's)
    # floaters: in free space at least 0.05 from any shape
    m = int(round(floaters * n))
    pts = np.zeros((0, 3))
    while len(pts) < m:
        c = rng.uniform(lo, hi, (4 * m, 3))
        pts = np.concatenate([pts, c[truth.signed_distance(c) > 0.05]])[:m]
    fl = {"means": pts, "scales": np.repeat(rng.uniform(0.5, 3.0, (m, 1)) * spacing, 3, 1),
          "rot": Rotation.random(m, random_state=rng.integers(2 ** 31)).as_matrix(),
          "opacity": np.exp(rng.uniform(math.log(0.005), math.log(0.3), m)), "colour": rng.uniform(0, 1, (m, 3))}
    # background: large, opaque, beyond the box
    b = max(20, int(round(background * n)))
    half_diag = 0.5 * float(np.linalg.norm(hi - lo))
    d = rng.normal(size=(b, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    bg = {"means": d * rng.uniform(1.5, 3.0, (b, 1)) * half_diag, "scales": rng.uniform(0.2, 1.0, (b, 3)),
          "rot": Rotation.random(b, random_state=rng.integers(2 ** 31)).as_matrix(),
          "opacity": rng.uniform(0.7, 1.0, b), "colour": rng.uniform(0, 1, (b, 3))}
    return {k: np.concatenate([g[k], fl[k], bg[k]]) for k in g}


def write_ply(path: Path, g: dict[str, np.ndarray], quat_scale: np.ndarray | None = None) -> None:
    """The Inria layout, binary little-endian float32, through plyfile. ``quat_scale`` multiplies
    each quaternion (real splats store them unnormalised)."""
    from plyfile import PlyData, PlyElement

    n = len(g["means"])
    q = Rotation.from_matrix(g["rot"]).as_quat()[:, [3, 0, 1, 2]]  # scipy is w last; 3DGS w first
    if quat_scale is not None:
        q = q * quat_scale[:, None]
    names = (["x", "y", "z", "nx", "ny", "nz"] + [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(45)]
             + ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])
    arr = np.zeros(n, dtype=[(k, "<f4") for k in names])
    for i, k in enumerate("xyz"):
        arr[k] = g["means"][:, i]
        arr[f"n{k}"] = g["rot"][:, i, 2]
    for i in range(3):
        arr[f"f_dc_{i}"] = (g["colour"][:, i] - 0.5) / SH_C0
        arr[f"scale_{i}"] = np.log(g["scales"][:, i])
    op = np.clip(g["opacity"], 1e-6, 1 - 1e-6)
    arr["opacity"] = np.log(op / (1 - op))
    for i in range(4):
        arr[f"rot_{i}"] = q[:, i]
    path.parent.mkdir(parents=True, exist_ok=True)
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))


def write_splats(env: Environment, out: Path, spacing: float = 0.015, train: int = 100, seed: int = 0,
                 floaters: float = 0.03) -> dict[str, int]:
    """``splat.ply``, ``splat-capture.ply``, ``environment.json`` and ``transforms_train.json`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    clean = surface_splat(env, spacing)
    write_ply(out / "splat.ply", clean)
    cap = capture_splat(env, clean, spacing, seed, floaters=floaters)
    rng = np.random.default_rng(seed + 7001)
    write_ply(out / "splat-capture.ply", cap, quat_scale=rng.uniform(0.5, 2.0, len(cap["means"])))
    rig = camera_rig(env, train, np.random.default_rng(env.seed + 1000))  # write_dataset's train split
    frames = [{"file_path": f"./train/r_{i}", "transform_matrix": c.tolist()} for i, c in enumerate(rig)]
    (out / "transforms_train.json").write_text(json.dumps({"camera_angle_x": env.camera_angle_x, "frames": frames},
                                                          indent=1) + "\n")
    (out / "environment.json").write_text(json.dumps(env.to_dict(), indent=2) + "\n")
    return {"splat.ply": len(clean["means"]), "splat-capture.ply": len(cap["means"]), "cameras": len(rig)}


def main_splat(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.synth splat", description=__doc__.split("\n\n")[0])
    ap.add_argument("name", choices=sorted(ENVIRONMENTS))
    ap.add_argument("--out", type=Path, required=True, metavar="DIR")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--spacing", type=float, default=0.015, help="surface sampling spacing, world units [0.015]")
    ap.add_argument("--train", type=int, default=100, help="training cameras written beside the PLY [100]")
    ap.add_argument("--floaters", type=float, default=0.03, help="floaters per surface Gaussian [0.03]")
    a = ap.parse_args(argv)
    if not (0.002 <= a.spacing <= 0.5):
        ap.error(f"--spacing {a.spacing:g}: expected 0.002 .. 0.5 world units")
    if not (0.0 <= a.floaters <= 0.5):
        ap.error(f"--floaters {a.floaters:g}: expected 0 .. 0.5")
    n = write_splats(ENVIRONMENTS[a.name](a.seed), a.out, a.spacing, a.train, a.seed, a.floaters)
    print(f"wrote {a.out}: splat.ply ({n['splat.ply']:,} Gaussians), splat-capture.ply ({n['splat-capture.ply']:,}), "
          f"transforms_train.json ({n['cameras']} cameras), environment.json")
    return 0
