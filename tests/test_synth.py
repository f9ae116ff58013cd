"""tools.synth: the renderer against a known sphere and the NeRF reader's camera convention, the
shapes' exact distances against trimesh's closest points on their own meshes, and the floor
environment's determinism and stated dimensions."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from nerfgrad.pipeline.nerf.datasets import read_dataset
from tools.synth.environments import FLOOR_TOP, Environment, floor
from tools.synth.primitives import Box, Cylinder, Sphere, mesh_gap, primitive_from_dict, union_sdf, union_sdf_gradient
from tools.synth.render import CAMERA_ANGLE_X, Renderer, look_at, write_dataset

BALL = Environment("ball", (Sphere("ball", (0.8, 0.4, 0.2), (0.0, 0.0, 0.0), 0.5),), (0.0, 0.0, 0.0), 0)


def test_a_sphere_renders_with_its_silhouette_radius_and_its_depth() -> None:
    size, eye = 64, np.array([0.0, -4.0, 0.0])
    focal = 0.5 * size / math.tan(0.5 * CAMERA_ANGLE_X)
    r = Renderer(BALL)
    img = r.render(look_at(eye, np.zeros(3)), size, focal)
    # the silhouette of a ball of radius 0.5 seen from 4: a disc of f tan(asin(0.5 / 4)) pixels
    want = focal * math.tan(math.asin(0.5 / 4.0))
    assert abs(math.sqrt(img[..., 3].sum() / math.pi) - want) < 0.3
    assert img[size // 2, size // 2, 3] == 1.0 and img[0, 0, 3] == 0.0
    # the centre ray meets the ball at distance 4 - 0.5
    loc, _, _ = r.rays.intersects_location(eye[None], np.array([[0.0, 1.0, 0.0]]), multiple_hits=False)
    assert abs(np.linalg.norm(loc[0] - eye) - 3.5) < 0.5 * mesh_gap("sphere") + 1e-6


def test_what_is_written_is_what_the_nerf_reader_sees(tmp_path: Path) -> None:
    """Each pixel's alpha against an analytic ray-sphere test through the reader's own rays."""
    write_dataset(BALL, tmp_path / "ball", size=32, views={"train": 3, "val": 1, "test": 1}, progress=False)
    ds = read_dataset(tmp_path / "ball", 32, ("train",))
    o, d = ds.train.rays()
    b = (o * d).sum(-1)
    hit = b ** 2 - ((o * o).sum(-1) - 0.25) > 0
    seen = ds.train.alpha > 0.5
    assert (hit == seen).float().mean() > 0.98 and hit.any()
    env = json.loads((tmp_path / "ball" / "environment.json").read_text())
    assert [primitive_from_dict(p) for p in env["primitives"]] == list(BALL.primitives)
    assert trimesh.load(tmp_path / "ball" / "mesh.ply").is_watertight


@pytest.mark.parametrize("shape", [Box("b", lo=(-0.3, -0.2, -0.1), hi=(0.4, 0.2, 0.5)),
                                   Sphere("s", centre=(0.1, 0.0, -0.2), radius=0.4),
                                   Cylinder("c", centre=(0.0, 0.1), radius=0.2, z0=-0.5, z1=0.3)])
def test_exact_distance_matches_the_mesh_it_is_rendered_from(shape) -> None:
    rng = np.random.default_rng(3)
    p = rng.uniform(-1.0, 1.0, (400, 3))
    mesh = shape.mesh()
    _, dist, _ = trimesh.proximity.closest_point(mesh, p)
    inside = mesh.contains(p)
    sdf = shape.sdf(p)
    size = getattr(shape, "radius", 0.0)
    gap = mesh_gap("sphere" if isinstance(shape, Sphere) else "cylinder")
    tol = 0.5 * gap * (1 + gap) * size + 1e-9  # the mesh straddles the shape: within half the gap either side
    assert np.abs(np.abs(sdf) - dist).max() <= tol
    assert (np.sign(sdf) == np.where(inside, -1, 1))[np.abs(sdf) > tol].all()


def test_the_floor_environment_is_deterministic_and_as_described() -> None:
    a, b, c = floor(0), floor(0), floor(1)
    assert a.to_dict() == b.to_dict() and a.to_dict() != c.to_dict()
    named = {p.name: p for p in a.primitives}
    p1, p2 = named["gate post 1"], named["gate post 2"]
    assert math.isclose(p2.lo[0] - p1.hi[0], 0.30, abs_tol=1e-9)  # the gate's opening
    assert named["pole 1"].radius == 0.02 and named["floor"].hi[2] == FLOOR_TOP
    assert named["lamp"].centre[2] - named["lamp"].radius > FLOOR_TOP + 1.0  # hanging, well above the floor
    # every shape inside NeRF-synthetic's box
    lo = np.min([p.mesh().bounds[0] for p in a.primitives], axis=0)
    hi = np.max([p.mesh().bounds[1] for p in a.primitives], axis=0)
    assert (lo > -1.5).all() and (hi < 1.5).all()


def test_the_union_distance_and_its_gradient_point_away_from_obstacles() -> None:
    env = floor(0)
    above = np.array([[1.2, -1.2, FLOOR_TOP + 0.1], [-1.2, 1.2, FLOOR_TOP + 0.05]])
    assert np.allclose(union_sdf(list(env.primitives), above), [0.1, 0.05], atol=1e-9)
    g = union_sdf_gradient(list(env.primitives), above)
    assert np.allclose(g, [[0, 0, 1], [0, 0, 1]], atol=1e-6)
    post = {q.name: q for q in env.primitives}["gate post 1"]
    mid_gate = np.array([[post.hi[0] + 0.15, -0.7, -0.5]])  # the middle of the gate's opening
    assert math.isclose(float(union_sdf(list(env.primitives), mid_gate)[0]), 0.15, abs_tol=1e-9)


def test_the_room_is_seen_from_inside_and_read_as_images_without_alpha(tmp_path: Path) -> None:
    """A closed room: every pixel opaque, so the reader finds no alpha (no visual hull, no masks),
    and with the cameras inside the box the renderer samples from the camera on (near 0)."""
    from tools.synth.environments import room

    env = room(0)
    write_dataset(env, tmp_path / "room", size=16, views={"train": 12, "val": 1, "test": 1}, progress=False)
    ds = read_dataset(tmp_path / "room", 16, ("train",))
    assert not ds.has_alpha and ds.near_far == (0.0, math.inf)
    lo, hi = (np.asarray(c) for c in env.camera_region)
    eyes = ds.train.c2w[:, :3, 3].numpy()
    assert ((eyes >= lo) & (eyes <= hi)).all()
    truth = union_sdf(list(env.primitives), eyes)
    assert (truth >= 0.1).all()  # no camera inside, or within 0.1 of, furniture
    named = {p.name: p for p in env.primitives}
    door = named["divider +y"].lo[1] - named["divider -y"].hi[1]
    assert math.isclose(door, 0.5, abs_tol=1e-9)
    # the cameras stand in both spaces, as a walked capture's would: seen only through the
    # doorway, the far room was served off by 0.08 at the median (docs/training.md)
    wall_lo, wall_hi = named["divider -y"].lo[0], named["divider -y"].hi[0]
    assert (eyes[:, 0] < wall_lo).any() and (eyes[:, 0] > wall_hi).any()


@pytest.mark.parametrize("name", ["floor", "room"])
def test_each_passage_is_free_at_both_ends_and_its_line_threads_the_opening(name: str, tmp_path: Path) -> None:
    from nerfgrad.evaluation.planning import environment_passages
    from tools.synth.environments import ENVIRONMENTS

    env = ENVIRONMENTS[name](0)
    assert env.passages
    for q in env.passages:
        a, b = np.asarray(q.a), np.asarray(q.b)
        line = a + (b - a) * np.linspace(0, 1, 400)[:, None]
        clearance = union_sdf(list(env.primitives), line)
        assert clearance.min() >= 0.15 - 1e-9  # through the middle of a 0.30 (gate) or 0.50 (door) opening
        assert clearance.min() < union_sdf(list(env.primitives), np.stack([a, b])).min()  # it passes something close
    f = tmp_path / "environment.json"
    f.write_text(json.dumps(env.to_dict()))
    assert environment_passages(f) == tuple((q.a, q.b) for q in env.passages)  # what eval-planning reads back


def test_the_box_room_is_the_smallest_interior(tmp_path: Path) -> None:
    """The debugging interior: closed (every pixel opaque), cameras inside and clear of its shapes."""
    from tools.synth.environments import box_room

    env = box_room(0)
    assert env.to_dict() == box_room(0).to_dict()
    write_dataset(env, tmp_path / "box", size=16, views={"train": 6, "val": 1, "test": 1}, progress=False)
    ds = read_dataset(tmp_path / "box", 16, ("train",))
    assert not ds.has_alpha
    eyes = ds.train.c2w[:, :3, 3].numpy()
    assert (union_sdf(list(env.primitives), eyes) >= 0.1).all() and (np.abs(eyes) < 0.6).all()


def test_every_environment_carries_the_stronger_checker() -> None:
    """Every environment darkens its checker's dark cells to CONTRAST, the floor too (at 0.78 its
    top floated above the true one: docs/training.md, the floor scene), and the room, seen only
    from inside, to ROOM_CONTRAST: the same view differs from a 0.78 checker's only on those
    cells, by exactly the ratio of the two."""
    from dataclasses import replace

    from tools.synth.environments import CONTRAST, ROOM_CONTRAST, box_room, room

    assert box_room(0).checker_dark == floor(0).checker_dark == CONTRAST == 0.35
    assert room(0).checker_dark == ROOM_CONTRAST == 0.2
    env = box_room(0)
    c2w = look_at(np.array([0.0, 0.0, 0.1]), np.array([0.0, -0.6, -0.1]))
    strong = Renderer(env).render(c2w, 24, 20.0)[..., :3]
    weak = Renderer(replace(env, checker_dark=0.78)).render(c2w, 24, 20.0)[..., :3]
    ratio = strong.sum(-1) / weak.sum(-1)
    dark = ratio < 0.999  # pixels on a dark cell (pixels straddling an edge fall between)
    assert 0.2 < dark.mean() < 0.8
    assert np.isclose(np.median(ratio[dark]), CONTRAST / 0.78, atol=0.02) and np.allclose(ratio[~dark], 1.0)


@pytest.mark.slow
def test_a_nerf_seeded_with_the_truth_has_its_depth_and_an_untrained_one_does_not(tmp_path: Path) -> None:
    """~10 s: ``seed-truth`` puts the shapes into the density table, and ``depth`` reads them back
    from the renders (median depth within a table cell of the mesh's); an untrained NeRF's rays
    never turn opaque."""
    from tools.synth.depth import depth_report
    from tools.synth.environments import box_room
    from tools.synth.__main__ import main

    write_dataset(box_room(0), tmp_path / "box", size=16, views={"train": 4, "val": 1, "test": 2}, progress=False)
    flags = ["--data", str(tmp_path / "box"), "--resolution", "16", "--box", "0.75", "--density-res", "32",
             "--feature-res", "8", "--samples", "64", "--steps", "1", "--batch-rays", "64", "--threads", "1",
             "--grid-update-start", "100"]
    from nerfgrad.commands.nerf import main_train

    assert main(["seed-truth", *flags, "--run-dir", str(tmp_path / "seeded")]) == 0
    main_train([*flags, "--run-dir", str(tmp_path / "seeded"), "--export", str(tmp_path / "seeded-nerf")])
    main_train([*flags, "--run-dir", str(tmp_path / "fresh"), "--export", str(tmp_path / "fresh-nerf"),
                "--density-init", "0.01"])  # a thin fog: the same start but for the seeded table
    seeded = depth_report(tmp_path / "seeded-nerf", tmp_path / "box", views=2, threads=1)
    fresh = depth_report(tmp_path / "fresh-nerf", tmp_path / "box", views=2, threads=1)
    cell = 1.5 / 31
    for split in ("train", "test"):
        assert seeded[split]["never_opaque"] < 0.05 and seeded[split]["depth_error"] < cell
        assert 0.9 < seeded[split]["depth_ratio"] < 1.1
        assert fresh[split]["never_opaque"] > 0.9
    assert seeded["density_free_median"] < 0.01 < seeded["density_surface_median"]
