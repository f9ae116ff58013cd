"""The data-set readers on small hand-written fixtures: NeRF-synthetic, nerfstudio and Instant-NGP
transforms.json, per-frame intrinsics, frames without alpha, the every-8th holdout, undistortion
(checked through the rays), the scene box, every bad input with its message, and `nerfgrad nerf
train` on a nerfstudio folder end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import torch
from PIL import Image
from test_nerf import _look_at, make_ball_dataset

from nerfgrad.pipeline.nerf.data import DATASET_SOURCE, camera_rays, load_split
from nerfgrad.pipeline.nerf.datasets import NERF_SYNTHETIC_HALF, read_dataset
from nerfgrad.pipeline.nerf.frames import DatasetError, DatasetNotFound
from nerfgrad.pipeline.nerf.lens import OPENCV, OPENCV_FISHEYE, Distortion
from nerfgrad.pipeline.nerf.scenebox import SceneBox
from nerfgrad.commands.nerf import main_train

torch.set_num_threads(1)


def _ring(n: int, radius: float = 4.0, height: float = 1.0) -> list[np.ndarray]:
    """n cameras on a circle about the origin, each looking at it (OpenGL c2w)."""
    return [_look_at(np.array([radius * math.cos(2 * math.pi * i / n), radius * math.sin(2 * math.pi * i / n), height]))
            for i in range(n)]


def _image(path: Path, w: int, h: int, seed: int, alpha: bool = False) -> None:
    rng = np.random.default_rng(seed)
    px = rng.integers(0, 256, (h, w, 4 if alpha else 3), dtype=np.uint8)
    if alpha:
        px[..., 3] = 0
        px[h // 4:3 * h // 4, w // 4:3 * w // 4, 3] = 255  # an opaque square on a transparent ground
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(px, "RGBA" if alpha else "RGB").save(path)


def nerfstudio_folder(root: Path, n: int = 10, w: int = 8, h: int = 6, suffix: str = ".png", alpha: bool = False,
                      **top: object) -> dict:
    """A nerfstudio-style capture: images/frame_00001.png ... and transforms.json with global
    intrinsics (``top`` adds or replaces top-level fields). Returns the JSON written."""
    frames = []
    for i, c2w in enumerate(_ring(n)):
        name = f"images/frame_{i + 1:05d}{suffix}"
        _image(root / name, w, h, seed=i, alpha=alpha)
        frames.append({"file_path": name, "transform_matrix": c2w.tolist(), "colmap_im_id": i + 1})
    meta = {"w": w, "h": h, "fl_x": 7.0, "fl_y": 7.5, "cx": 4.2, "cy": 2.9, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
            "camera_model": "OPENCV", "frames": frames,
            "applied_transform": [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [-0.0, -1.0, -0.0, -0.0]], **top}
    (root / "transforms.json").write_text(json.dumps(meta))
    return meta


def _rewrite(root: Path, edit: Callable[[dict], None]) -> None:
    meta = json.loads((root / "transforms.json").read_text())
    edit(meta)
    (root / "transforms.json").write_text(json.dumps(meta))


# --- NeRF-synthetic -----------------------------------------------------------------------------

def test_nerf_synthetic_reads_as_the_trainer_always_did(tmp_path: Path) -> None:
    make_ball_dataset(tmp_path, n_views=3, size=16)
    data = read_dataset(tmp_path, 8, ("train", "test"))
    assert (data.layout, data.flavour, data.camera_model, data.undistorted) == ("nerf-synthetic", "NeRF-synthetic",
                                                                                "PINHOLE", False)
    assert data.has_alpha and "composited on white" in data.background
    assert data.box == SceneBox.cube(NERF_SYNTHETIC_HALF, data.box.source) and "convention" in data.box.source
    v = data.train
    assert v.rgb.shape == (3, 8, 8, 3) and v.alpha.shape == (3, 8, 8) and v.names[0] == "./train/r_0"
    focal = 0.5 * 8 / math.tan(0.5 * 0.69)  # the original reader's formula, at the target width
    assert v.focal == focal and v.intrinsics[0].tolist() == [focal, focal, 4.0, 4.0]
    # load_split is the same reader, and the rays are camera_rays' bit for bit
    same = load_split(tmp_path, "train", 8)
    assert all(torch.equal(a, b) for a, b in ((same.rgb, v.rgb), (same.alpha, v.alpha), (same.c2w, v.c2w)))
    for a, b in zip(v.rays(), camera_rays(v.c2w, 8, 8, v.focal)):
        assert torch.equal(a, b)
    assert data.test.c2w.shape == (3, 4, 4) and data.split_rule.startswith("the data's own split files")


# --- transforms.json ----------------------------------------------------------------------------

def test_nerfstudio_transforms_json_without_alpha(tmp_path: Path) -> None:
    meta = nerfstudio_folder(tmp_path, n=10)
    data = read_dataset(tmp_path, 4)
    assert (data.layout, data.flavour, data.camera_model) == ("transforms.json", "nerfstudio", "OPENCV")
    # no split given: frames 0 and 8 (in file-name order) are the test frames
    assert data.test.names == ["images/frame_00001.png", "images/frame_00009.png"]
    assert len(data.train.names) == 8 and "every 8th frame" in data.split_rule
    # no alpha: said so, RGB as stored, nothing composited
    assert not data.has_alpha and data.train.alpha is None and "random background" in data.background
    raw = np.asarray(Image.open(tmp_path / "images/frame_00002.png"), dtype=np.float32) / 255.0
    assert np.allclose(data.train.rgb[0].numpy(), raw.reshape(3, 2, 4, 2, 3).mean(axis=(1, 3)), atol=1e-6)
    # 8x6 -> 4x3: the intrinsics halve; the poses are the file's, applied_transform recorded, not re-applied
    assert data.train.hw == (3, 4)
    assert data.train.intrinsics[0].tolist() == [3.5, 3.75, 2.1, 1.45] and not data.train.shared_pinhole
    assert np.allclose(data.train.c2w[0].numpy(), np.asarray(meta["frames"][1]["transform_matrix"]), atol=1e-6)
    assert data.applied_transform.shape == (3, 4) and any("applied_transform" in n for n in data.notes)
    with pytest.raises(DatasetError, match="Views.intrinsics"):
        _ = data.train.focal
    # the box: the cameras' common view, around the origin they all look at, inside the ring
    box = data.box
    assert "common view" in box.source and all(lo < 0 < hi for lo, hi in zip(box.lo, box.hi))
    assert max(box.size) < 8.0 and data.summary()["box"]["units"] == "world units of the poses"
    # --data may name the JSON itself
    assert read_dataset(tmp_path / "transforms.json", 4, ("test",)).test.names == data.test.names


def test_instant_ngp_per_frame_intrinsics_jpg_and_natural_order(tmp_path: Path) -> None:
    frames = []
    for i, c2w in enumerate(_ring(9)):
        _image(tmp_path / f"img_{i + 1}.jpg", 8, 8, seed=i)
        fr = {"file_path": f"./img_{i + 1}", "transform_matrix": c2w.tolist()}  # no extension: .jpg is found
        if i % 2:
            fr.update(fl_x=6.0 + i, cx=3.5 + 0.1 * i)  # a frame's own intrinsics win over the file's
        frames.append(fr)
    frames[3]["camera_angle_y"] = 1.2  # a field of view for one axis
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"camera_angle_x": 1.0, "aabb_scale": 1, "frames": frames[::-1]}))
    data = read_dataset(tmp_path, 8, ("train", "test"))
    assert data.flavour == "Instant-NGP" and data.aabb_scale == 1.0
    assert data.test.names == ["./img_1", "./img_9"]  # natural order: img_2 .. img_8 are training frames
    assert data.train.names[:2] == ["./img_2", "./img_3"] and data.train.paths[0].suffix == ".jpg"
    k = {name: row.tolist() for name, row in zip(data.train.names, data.train.intrinsics)}
    f_angle = 0.5 * 8 / math.tan(0.5)
    assert k["./img_2"] == [7.0, 7.0, 3.6, 4.0]  # i = 1: its own fl_x and cx, fy = fx (square pixels)
    assert k["./img_3"] == [f_angle, f_angle, 4.0, 4.0]  # the file's camera_angle_x, centred
    assert k["./img_4"] == pytest.approx([9.0, 0.5 * 8 / math.tan(0.6), 3.8, 4.0])
    # the rays go through each frame's own pixels: the centre ray of img_2 leaves at (cx, cy)
    o, d = data.train.rays()
    c2w = data.train.c2w[0].double()
    u, v = 5, 2
    cam = torch.tensor([(u + 0.5 - 3.6) / 7.0, -(v + 0.5 - 4.0) / 7.0, -1.0], dtype=torch.float64)
    expect = c2w[:3, :3] @ (cam / cam.norm())
    assert torch.allclose(d[0, v, u].double(), expect, atol=1e-6) and torch.equal(o[0, v, u], c2w[:3, 3].float())
    # aabb_scale 1: the common view is cut to Instant-NGP's unit cube, [-0.5/0.33, 0.5/0.33]^3 in world units
    assert all(-1.52 < lo and hi < 1.52 for lo, hi in zip(data.box.lo, data.box.hi)) and "aabb_scale" in data.box.source


def test_alpha_in_transforms_json_and_opaque_alpha(tmp_path: Path) -> None:
    nerfstudio_folder(tmp_path / "a", n=4, alpha=True)
    data = read_dataset(tmp_path / "a", 8, ("train",))
    assert data.has_alpha and data.train.alpha.shape == (3, 6, 8)
    assert data.train.alpha[0, 0, 0] == 0 and torch.allclose(data.train.rgb[0, 0, 0], torch.ones(3))  # white ground
    # RGBA files whose alpha is opaque everywhere carry no mask: read as no alpha, and said so
    nerfstudio_folder(tmp_path / "b", n=4)
    for p in (tmp_path / "b" / "images").iterdir():
        Image.open(p).convert("RGBA").save(p)
    data = read_dataset(tmp_path / "b", 8, ("train",))
    assert not data.has_alpha and any("fully opaque" in n for n in data.notes)


def test_splits_listed_in_the_file_and_an_explicit_aabb_and_box_override(tmp_path: Path) -> None:
    meta = nerfstudio_folder(tmp_path, n=6, aabb=[[-1, -1, -0.5], [1, 1, 1.5]])
    names = [f["file_path"] for f in meta["frames"]]
    _rewrite(tmp_path, lambda m: m.update(train_filenames=names[:4], test_filenames=names[4:]))
    data = read_dataset(tmp_path, 8, ("train", "test", "val"))
    assert data.train.names == names[:4] and data.test.names == names[4:] and data.splits["val"].names == names[4:]
    assert (data.box.lo, data.box.hi) == ((-1, -1, -0.5), (1, 1, 1.5)) and "aabb" in data.box.source
    for given, lo in (("0.5", (-0.5,) * 3), ("-1,-2,-3,1,2,3", (-1.0, -2.0, -3.0)), (SceneBox.cube(2.0, "x"), (-2.0,) * 3)):
        assert read_dataset(tmp_path, 8, ("train",), box=given).box.lo == lo


def test_nerfstudio_splits_with_limit_keep_order(tmp_path: Path) -> None:
    nerfstudio_folder(tmp_path, n=17)
    data = read_dataset(tmp_path, 4, ("train", "test"), limit=2)
    assert data.test.names == ["images/frame_00001.png", "images/frame_00009.png"]
    assert data.train.names == ["images/frame_00002.png", "images/frame_00003.png"]
    assert len(read_dataset(tmp_path, 4, ("test",)).test.names) == 3  # frames 0, 8 and 16 of 17


# --- undistortion: a synthetic distorted pinhole whose rays are known ----------------------------

def _pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth colour as a function of the normalised pinhole coordinates (y downwards)."""
    return np.stack([0.5 + 0.4 * np.sin(6 * x), 0.5 + 0.4 * np.cos(5 * y), 0.5 + 0.3 * np.sin(4 * (x - y))], -1)


def _invert(dist: Distortion, xd: np.ndarray, yd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The test's own inverse of the lens, by fixed-point iteration (the reader never inverts)."""
    if dist.model == OPENCV_FISHEYE:
        rd = np.hypot(xd, yd)
        theta = rd.copy()
        for _ in range(200):
            t2 = theta * theta
            theta = rd / (1 + t2 * (dist.k1 + t2 * (dist.k2 + t2 * (dist.k3 + t2 * dist.k4))))
        scale = np.where(rd > 1e-12, np.tan(theta) / np.maximum(rd, 1e-12), 1.0)
        x, y = xd * scale, yd * scale
    else:
        x, y = xd.copy(), yd.copy()
        for _ in range(200):
            r2 = x * x + y * y
            d = 1 + r2 * (dist.k1 + r2 * (dist.k2 + r2 * (dist.k3 + r2 * dist.k4)))
            x = (xd - 2 * dist.p1 * x * y - dist.p2 * (r2 + 2 * x * x)) / d
            y = (yd - 2 * dist.p2 * x * y - dist.p1 * (r2 + 2 * y * y)) / d
    bx, by = dist.distort(x, y)
    assert np.abs(bx - xd).max() < 1e-9 and np.abs(by - yd).max() < 1e-9  # converged
    return x, y


LENSES = {
    "barrel": ("OPENCV", Distortion(OPENCV, k1=-0.12, k2=0.02, p1=0.003, p2=-0.002)),
    "pincushion": ("OPENCV", Distortion(OPENCV, k1=0.1, k3=0.01)),
    "fisheye": ("OPENCV_FISHEYE", Distortion(OPENCV_FISHEYE, k1=0.05, k2=-0.01, k3=0.002)),
}


@pytest.mark.parametrize("lens", sorted(LENSES))
def test_undistortion_gives_the_pinhole_image_the_rays_see(tmp_path: Path, lens: str) -> None:
    model, dist = LENSES[lens]
    w, h, fx, fy, cx, cy = 64, 48, 50.0, 52.0, 32.4, 23.7
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    seen = _pattern(*_invert(dist, (u - cx) / fx, (v - cy) / fy))  # what the distorted lens records
    Image.fromarray(np.round(seen * 255).astype(np.uint8), "RGB").save(tmp_path / "distorted.png")
    c2w = _ring(1)[0]
    (tmp_path / "transforms.json").write_text(json.dumps({
        "camera_model": model, "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": w, "h": h,
        **{k: getattr(dist, k) for k in ("k1", "k2", "k3", "k4", "p1", "p2")},
        "frames": [{"file_path": "distorted.png", "transform_matrix": c2w.tolist()}],
        "train_filenames": ["distorted.png"], "test_filenames": ["distorted.png"]}))
    data = read_dataset(tmp_path, w, ("train",))
    views = data.train
    assert data.undistorted and any("distortion removed" in n for n in data.notes)
    kfx, kfy, kcx, kcy = views.intrinsics[0].tolist()
    assert (kcx, kcy) == (cx, cy) and (kfx > fx) == (lens == "pincushion") and kfx / kfy == pytest.approx(fx / fy)
    # each pixel shows the colour its pinhole ray points at: the ray, taken to camera coordinates
    _, d = views.rays()
    cam = d[0].double() @ torch.from_numpy(c2w[:3, :3])  # R^T d
    x, y = (cam[..., 0] / -cam[..., 2]).numpy(), (-cam[..., 1] / -cam[..., 2]).numpy()
    err = np.abs(views.rgb[0].numpy() - _pattern(x, y))
    assert err.mean() < 0.002 and err.max() < 0.03, (err.mean(), err.max())  # 8-bit rounding is 0.002
    raw = np.abs(seen - _pattern((u - cx) / fx, (v - cy) / fy))  # the distorted image taken as a pinhole
    assert raw.mean() > 3 * err.mean()


def test_distortion_that_folds_over_is_refused(tmp_path: Path) -> None:
    nerfstudio_folder(tmp_path, n=3, w=16, h=16, fl_x=4.0, fl_y=4.0, cx=8.0, cy=8.0, k1=-0.6)
    with pytest.raises(DatasetError, match=r"transforms\.json: frames\[1\]: cannot undistort frame_00002\.png \(OPENCV k1=-0\.6\): .*folds over"):
        read_dataset(tmp_path, 8, ("train",))


# --- bad input: each a DatasetError naming the file and the field -------------------------------

def _drop(key: str) -> Callable[[dict], None]:
    return lambda m: m.pop(key)


def _frame0(**kv: object) -> Callable[[dict], None]:
    return lambda m: m["frames"][0].update(kv)


def _outwards(meta: dict) -> None:
    """Turn every camera of the ring around: each looks away from the others."""
    for fr in meta["frames"]:
        m = np.asarray(fr["transform_matrix"])
        m[:3, 0] *= -1
        m[:3, 2] *= -1
        fr["transform_matrix"] = m.tolist()


BAD: dict[str, tuple[Callable[[Path], None], str]] = {
    "missing image": (lambda r: (r / "images/frame_00004.png").unlink(),
                      r"transforms\.json: frames\[3\]\.file_path 'images/frame_00004\.png': no such image"),
    "unreadable image": (lambda r: (r / "images/frame_00002.png").write_bytes(b"not a png"),
                         r"frame_00002\.png: cannot read the image \(.*frames\[1\]\.file_path\)"),
    "json that does not parse": (lambda r: (r / "transforms.json").write_text('{"frames": [,]}'),
                                 r"transforms\.json: not valid JSON \(Expecting value at line 1, column 13\)"),
    "no frames": (lambda r: _rewrite(r, lambda m: m.update(frames=[])), r"transforms\.json: 'frames' is empty"),
    "no frames list": (lambda r: _rewrite(r, _drop("frames")), r"transforms\.json: no 'frames' list"),
    "width that disagrees": (lambda r: _rewrite(r, lambda m: m.update(w=10)),
                             r"transforms\.json: w = 10 but the image is 8x6"),
    "per-frame height that disagrees": (lambda r: _rewrite(r, _frame0(h=5)),
                                        r"transforms\.json: frames\[0\]\.h = 5 but the image is 8x6"),
    "sizes that disagree": (lambda r: (_rewrite(r, lambda m: [m.pop(k) for k in ("w", "h")]),
                                       _image(r / "images/frame_00003.png", 16, 6, seed=0)),
                            r"frames\[2\]: frame_00003\.png is 16x6 .* but frames\[1\] \(frame_00002\.png\) is 8x6 .*share one size"),
    "split list naming no frame": (lambda r: _rewrite(r, lambda m: m.update(train_filenames=["images/nope.png"])),
                                   r"transforms\.json: train_filenames\[0\] 'images/nope\.png' names none of the 10"),
    "unknown camera model": (lambda r: _rewrite(r, lambda m: m.update(camera_model="EQUIRECTANGULAR")),
                             r"transforms\.json: camera_model 'EQUIRECTANGULAR' is not supported \(supported: "),
    "unsupported lens": (lambda r: _rewrite(r, lambda m: m.update(ftheta_p0=1.0)),
                         r"transforms\.json: ftheta_p0: this lens model is not supported"),
    "no focal length": (lambda r: _rewrite(r, lambda m: [m.pop(k) for k in ("fl_x", "fl_y")]),
                        r"transforms\.json: frames\[0\] has no focal length: give fl_x .* or camera_angle_x"),
    "focal that is not a number": (lambda r: _rewrite(r, _frame0(fl_x="7")),
                                   r"transforms\.json: frames\[0\]\.fl_x must be a finite number, not '7'"),
    "matrix of the wrong shape": (lambda r: _rewrite(r, _frame0(transform_matrix=[[1, 0, 0], [0, 1, 0], [0, 0, 1]])),
                                  r"frames\[0\]\.transform_matrix must be 4x4 \(or 3x4\), not 3x3"),
    "matrix that is not a pose": (lambda r: _rewrite(r, _frame0(transform_matrix=(2 * np.eye(4)).tolist())),
                                  r"frames\[0\]\.transform_matrix is not a rigid camera-to-world matrix"),
    "alpha in some images only": (lambda r: _image(r / "images/frame_00003.png", 8, 6, seed=0, alpha=True),
                                  r"frame_00002\.png: no alpha channel .* but frame_00003\.png has one"),
    "box with no views": (lambda r: _rewrite(r, lambda m: m.update(aabb=[[50, 50, 50], [51, 51, 51]])),
                          r"transforms\.json: aabb: the box \[50\.0, 50\.0, 50\.0\] .* is seen by none of the 10 cameras"),
    "aabb that is not a box": (lambda r: _rewrite(r, lambda m: m.update(aabb=[[0, 0, 0], [1, 1]])),
                               r"transforms\.json: aabb must be \[\[x0, y0, z0\], \[x1, y1, z1\]\]"),
    "cameras with no common view": (lambda r: _rewrite(r, _outwards),
                                    r"transforms\.json: frames: the cameras share no common view"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_names_the_file_and_field(tmp_path: Path, case: str) -> None:
    nerfstudio_folder(tmp_path, n=10)
    spoil, message = BAD[case]
    spoil(tmp_path)
    with pytest.raises(DatasetError, match=message):
        read_dataset(tmp_path, 4, ("train", "test"))


def test_bad_requests_of_the_reader(tmp_path: Path) -> None:
    with pytest.raises(DatasetNotFound, match="not found") as e:
        read_dataset(tmp_path / "nowhere", 4)
    assert isinstance(e.value, FileNotFoundError) and DATASET_SOURCE in str(e.value)
    with pytest.raises(DatasetNotFound, match="no data set here"):
        read_dataset(tmp_path, 4)
    nerfstudio_folder(tmp_path, n=10)
    with pytest.raises(DatasetError, match=r"resolution 16 px is wider than the image \(8 px\)"):
        read_dataset(tmp_path, 16)
    with pytest.raises(DatasetError, match=r"--box: the box \[9\.0, 9\.0, 9\.0\] .* seen by none of the 10 cameras"):
        read_dataset(tmp_path, 4, box="9,9,9,10,10,10")
    with pytest.raises(DatasetError, match=r"--box '1,2': expected H > 0 or x0,y0,z0,x1,y1,z1"):
        read_dataset(tmp_path, 4, box="1,2")
    make_ball_dataset(tmp_path / "synthetic", n_views=1, size=8)
    (tmp_path / "synthetic" / "transforms_test.json").unlink()
    with pytest.raises(DatasetNotFound, match="has no test split"):
        read_dataset(tmp_path / "synthetic", 8, ("test",))


def test_near_far_keeps_the_nerf_synthetic_planes_only_where_they_cut_nothing(tmp_path: Path) -> None:
    make_ball_dataset(tmp_path / "synthetic", n_views=3, size=8)  # cameras 4.27 from the origin, as Lego's 4.03
    assert read_dataset(tmp_path / "synthetic", 8, ("train",)).near_far == (2.0, 6.0)
    # a box whose inscribed ball reaches within 2 of a camera: the planes would cut it, so the box alone bounds rays
    assert read_dataset(tmp_path / "synthetic", 8, ("train",), box=3.0).near_far == (0.0, math.inf)
    nerfstudio_folder(tmp_path / "ns")
    data = read_dataset(tmp_path / "ns", 8)
    assert data.near_far == (0.0, math.inf) and data.summary()["near_far"] == [0.0, None]


# --- the trainer's command line -----------------------------------------------------------------

def test_nerf_train_refuses_bad_data_in_one_line_with_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    nerfstudio_folder(tmp_path / "data", n=10)
    _rewrite(tmp_path / "data", lambda m: m.update(camera_model="FISHEYE624"))
    with pytest.raises(SystemExit) as e:
        main_train(["--data", str(tmp_path / "data"), "--run-dir", str(tmp_path / "run"), "--resolution", "4"])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert err.strip().splitlines() == [f"nerfgrad nerf train: {tmp_path / 'data' / 'transforms.json'}: camera_model "
                                        f"'FISHEYE624' is not supported (supported: OPENCV, OPENCV_FISHEYE, PINHOLE, "
                                        "RADIAL, SIMPLE_PINHOLE, SIMPLE_RADIAL); convert the capture to one of them"]
    assert not (tmp_path / "run").exists()  # nothing written
    _rewrite(tmp_path / "data", lambda m: (m.update(camera_model="OPENCV"), _outwards(m)))
    with pytest.raises(SystemExit) as e:
        main_train(["--data", str(tmp_path / "data"), "--run-dir", str(tmp_path / "run"), "--box", "1.5"])
    assert e.value.code == 2 and not (tmp_path / "run").exists()
    assert capsys.readouterr().err.startswith("nerfgrad nerf train: --box: the box [-1.5, -1.5, -1.5] .. [1.5, 1.5, 1.5] "
                                              "(world units) is seen by none of the 10 cameras")


def test_nerf_train_takes_a_nerfstudio_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    nerfstudio_folder(tmp_path / "data", n=9, w=8, h=8, suffix=".jpg")
    main_train(["--data", str(tmp_path / "data"), "--run-dir", str(tmp_path / "run"), "--export", str(tmp_path / "nerf"),
                "--resolution", "4", "--steps", "2", "--batch-rays", "64", "--density-res", "8", "--feature-res", "4", "--samples", "8",
                "--grid-res", "8", "--checkpoint-every-s", "0", "--threads", "1"])
    out = capsys.readouterr().out
    assert "no visual hull (no alpha in the images)" in out and '"steps": 2' in out
    assert (tmp_path / "nerf" / "nerf.json").is_file() and (tmp_path / "run" / "summary.json").is_file()
