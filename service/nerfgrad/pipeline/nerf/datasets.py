"""The one reader of the data a scene is made from: :func:`read_dataset`.

Two layouts, told apart by their files:

- **NeRF-synthetic** (``transforms_{train,val,test}.json``, one per split, ``camera_angle_x``,
  RGBA PNGs named by ``file_path`` without extension). Read exactly as the original reader did:
  composited on white at full resolution, then area-averaged; focal 0.5 W / tan(angle / 2) at
  the target width; the box is the format's convention, [-1.5, 1.5]^3.
- **transforms.json** (nerfstudio ``ns-process-data``, Instant-NGP ``colmap2nerf``): ``fl_x``,
  ``fl_y``, ``cx``, ``cy``, ``w``, ``h`` global or per frame (a frame's own value wins),
  ``camera_angle_x`` / ``camera_angle_y`` where there is no focal length, distortion ``k1 k2 k3 k4
  p1 p2`` (undistorted into pinhole images, :mod:`nerfgrad.pipeline.nerf.lens`), ``camera_model``
  (PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, OPENCV_FISHEYE; Instant-NGP's
  ``is_fisheye``), ``aabb`` / ``aabb_scale``, ``applied_transform``, relative image paths with or
  without extension, PNG or JPG, with or without alpha. Frames are put in natural file-name order
  (as both tools do); the split is ``train_filenames`` / ``test_filenames`` where given, else
  every 8th frame (0, 8, 16, ...) is held out for testing.

Conventions, the same for every layout: ``c2w`` is camera-to-world in the OpenGL convention
(the camera looks down -z, +y up in the image), which nerfstudio and Instant-NGP both write into
transforms.json (each converts to its own internal frame only after reading, so nothing is
converted here); intrinsics are fx, fy, cx, cy in pixels at the loaded resolution, pixel centres
at +0.5; world units are those of the poses. nerfstudio's ``applied_transform`` is the transform
it already applied to the COLMAP poses to get these ones: it is recorded (it maps COLMAP's own
points into this frame), never applied again.

Every problem with the data is a :class:`DatasetError` whose message names the file and the field.
"""

from __future__ import annotations

import math
import sys
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch
from PIL import Image

from nerfgrad.pipeline.nerf.frames import (
    DatasetError,
    DatasetNotFound,
    Frame,
    Lens,
    camera_model,
    natural_key,
    number,
    read_frames,
    read_json,
    resolve_image,
)
from nerfgrad.pipeline.nerf.lens import undistort
from nerfgrad.pipeline.nerf.scenebox import SceneBox, cameras_seeing, common_view
from nerfgrad.pipeline.nerf.views import Views, area_downsample

#: Where the NeRF-synthetic scenes come from: the NeRF authors' release (each scene, e.g. lego/,
#: is a folder of transforms_{train,val,test}.json and PNGs; no copy ships with this repository).
DATASET_SOURCE = ("nerf_synthetic.zip from the NeRF authors' data release, "
                  "https://drive.google.com/drive/folders/128yBriW1IG_3NJ5Rp7APSTZsJqdJdfc1 "
                  "(unzip it, e.g. into data/, and pass the scene's folder: --data data/nerf_synthetic/lego)")
SPLITS = ("train", "val", "test")
SINGLE_FILE = "transforms.json"
#: No split in the data: every HOLDOUT_EVERY-th frame, from the first, is a test frame (LLFF's and
#: mip-NeRF 360's convention, nerfstudio's ``--eval-mode interval``).
HOLDOUT_EVERY = 8
#: The NeRF-synthetic scenes sit in [-1.5, 1.5]^3 (the trainer's ``--box`` default, nerfstudio's Blender box).
NERF_SYNTHETIC_HALF = 1.5
#: Fraction of the cameras that must see a point for it to be in the cameras' common view.
COMMON_VIEW_FRACTION = 0.9
#: Instant-NGP's defaults for its world -> [0,1]^3 mapping, ngp = nerf * scale + offset.
NGP_SCALE, NGP_OFFSET = 0.33, 0.5


@dataclass
class Dataset:
    """A data set read at one resolution: its splits, its box, and what the report must say about it."""

    root: Path
    layout: str  # "nerf-synthetic" (a JSON per split) or "transforms.json"
    flavour: str  # "NeRF-synthetic", "nerfstudio", "Instant-NGP" or "transforms.json": who wrote it, by its fields
    resolution: int  # target width, px
    splits: dict[str, Views]
    box: SceneBox  # world units of the poses
    split_rule: str
    camera_model: str
    undistorted: bool  # images were resampled from a distorted lens into pinhole images
    aabb_scale: float | None = None  # Instant-NGP's background extent, in units of its unit cube
    applied_transform: np.ndarray | None = None  # nerfstudio's 3x4 COLMAP -> these poses; already in the poses
    notes: tuple[str, ...] = ()
    near_far: tuple[float, float] = (0.0, math.inf)  # world units from the camera; see :func:`near_far`
    near_far_rule: str = ""

    def __getitem__(self, split: str) -> Views:
        if split not in self.splits:
            raise DatasetError(f"{self.root}: split {split!r} was not read (read: {', '.join(self.splits)})")
        return self.splits[split]

    @property
    def train(self) -> Views:
        return self["train"]

    @property
    def test(self) -> Views:
        return self["test"]

    @property
    def has_alpha(self) -> bool:
        """Every image read has a (not fully opaque) alpha channel: masks for a visual hull, and a
        known background (white). Without it the trainer has no hull and randomises the background."""
        return all(v.alpha is not None for v in self.splits.values())

    @property
    def background(self) -> str:
        """How the trainer handles the background by default (``--background auto``), in a sentence for the report."""
        return background_plan(self.has_alpha, outer=not self.has_alpha).text  # --outer auto: on without alpha

    def summary(self) -> dict:
        """What a report or scene.json records about the data."""
        return {"root": str(self.root), "layout": self.layout, "flavour": self.flavour, "resolution": self.resolution,
                "splits": {k: {"views": len(v.names), "hw": list(v.hw)} for k, v in self.splits.items()},
                "split_rule": self.split_rule, "has_alpha": self.has_alpha, "background": self.background,
                "camera_model": self.camera_model, "undistorted": self.undistorted, "box": self.box.to_dict(),
                "aabb_scale": self.aabb_scale,
                "near_far": [self.near_far[0], None if math.isinf(self.near_far[1]) else self.near_far[1]],
                "near_far_rule": self.near_far_rule,
                "applied_transform": None if self.applied_transform is None else self.applied_transform.tolist(),
                "notes": list(self.notes)}


#: ``nerfgrad nerf train --background``: auto is white where the images have alpha, random where not.
BACKGROUND_MODES = ("auto", "white", "random")
#: The grey level a NeRF trained on random backgrounds is rendered and evaluated on, where the
#: test images have no alpha: the mean of the uniform random colours it was trained against.
RANDOM_MEAN = 0.5


@dataclass(frozen=True)
class BackgroundPlan:
    """How the background is handled: in training (``mode``) and in every deterministic render
    (``render``, a grey level: what the evaluation compares and the artifact records)."""

    mode: str  # "white": every training ray is composited on white; "random": on its own uniform random colour
    render: float
    text: str  # the sentence the report and the artifact's provenance carry


def background_plan(has_alpha: bool, mode: str = "auto", outer: bool = False) -> BackgroundPlan:
    """The background handling for data with or without alpha.

    Why these: with alpha, the target is known on any background, so white (NeRF-synthetic's
    convention, the shipped Lego NeRF's) is kept by default and the visual hull carves empty
    space; ``random`` re-composites each target on the ray's own random colour (Instant-NGP's way
    with RGBA), which leaves transparency as the only way to match the background. Without alpha
    the target pixel *is* the captured background, so it is part of the scene: composited on a
    random colour per ray the render can match a pixel only with opaque matter, never by letting
    a fixed backdrop colour show through (white would let white-ish walls be learnt as empty
    space). Such a NeRF is rendered on mid grey, the mean of the colours it was trained against.
    ``outer``: the NeRF has an outer volume (:class:`~nerfgrad.pipeline.nerf.grid.OuterVolume`), so
    that matter may lie beyond the box as well as inside it.
    """
    if mode not in BACKGROUND_MODES:
        raise ValueError(f"background {mode!r}: expected one of {', '.join(BACKGROUND_MODES)}")
    if mode == "auto":
        mode = "white" if has_alpha else "random"
    if has_alpha and mode == "white":
        return BackgroundPlan(mode, 1.0, "alpha in every image: composited on white for training and evaluation "
                                         "(the NeRF-synthetic convention); the masks seed the visual hull")
    if has_alpha:
        return BackgroundPlan(mode, 1.0, "alpha in every image: each training ray composited on its own random "
                                         "background colour, so empty space must be transparent; evaluated on white; "
                                         "the masks seed the visual hull")
    if mode == "white":
        return BackgroundPlan(mode, 1.0, "no alpha: the images keep their captured background; rendered on white, so "
                                         "white-ish background may be learnt as empty space (right only for a white "
                                         "backdrop); no visual hull")
    where = ("inside the scene box or beyond it, in the outer volume (contracted coordinates; never baked or "
             "served)") if outer else "inside the scene box"
    return BackgroundPlan(mode, RANDOM_MEAN,
                          "no alpha: the images keep their captured background, which the NeRF must explain as matter "
                          f"{where}; each training ray is composited on a random background colour, so only "
                          f"opaque matter matches a pixel; rendered and evaluated on grey {RANDOM_MEAN:g}; no visual hull")


#: The NeRF paper's near and far planes for the NeRF-synthetic scenes, world units from the camera.
NERF_SYNTHETIC_NEAR_FAR = (2.0, 6.0)


def near_far(layout: str, box: SceneBox, c2w: np.ndarray) -> tuple[tuple[float, float], str]:
    """Where along a ray the renderer samples, beyond cutting the ray to the scene box.

    NeRF-synthetic keeps the NeRF paper's 2 to 6 (so the shipped Lego NeRF renders as it was
    trained; on its cameras, 4.03 from the origin, the planes cut only the box's corners) where
    they cut nothing of the box's inscribed ball from any camera; everything else takes the box
    alone: from the camera (near 0) to where the ray leaves the box (far infinite)."""
    centre, r_in = np.asarray(box.centre), 0.5 * min(box.size)
    dist = np.linalg.norm(c2w[:, :3, 3] - centre, axis=1)
    near, far = NERF_SYNTHETIC_NEAR_FAR
    if layout == "nerf-synthetic" and bool(((dist - r_in >= near) & (dist + r_in <= far)).all()):
        return (near, far), (f"the NeRF paper's near/far for NeRF-synthetic, {near:g} to {far:g} world units from "
                             "the camera, within the scene box")
    return (0.0, math.inf), "the ray's segment inside the scene box, from the camera on (near 0, no far plane)"


# --- pixels -------------------------------------------------------------------------------------

def _read_pixels(frame: Frame) -> tuple[np.ndarray, bool]:
    """(H, W, 4) RGBA or (H, W, 3) RGB float32 in [0,1], and whether it has an alpha channel."""
    try:
        with Image.open(frame.path) as im:
            im.load()
            if im.mode in ("I", "I;16", "I;16B", "I;16L", "F"):
                raise ValueError(f"{im.mode} (16-bit or float) images are not supported; save 8-bit PNG or JPG")
            alpha = im.mode in ("RGBA", "LA", "PA", "RGBa", "La") or "transparency" in im.info
            arr = np.asarray(im.convert("RGBA" if alpha else "RGB"), dtype=np.float32) / 255.0
    except (OSError, ValueError, Image.DecompressionBombError) as e:
        raise DatasetError(f"{frame.path}: cannot read the image ({frame.where}.file_path): {e}") from None
    if arr.shape[:2] != (frame.lens.h, frame.lens.w):
        raise DatasetError(f"{frame.path}: the image is {arr.shape[1]}x{arr.shape[0]} pixels, its header said "
                           f"{frame.lens.w}x{frame.lens.h}")
    return arr, alpha


def _target(lens: Lens, resolution: int, where: str) -> tuple[int, int, int | None]:
    """The target size (width ``resolution``, the aspect kept) and the integer area factor, if one fits."""
    if resolution > lens.w:
        raise DatasetError(f"{where}: resolution {resolution} px is wider than the image ({lens.w} px); "
                           "images are only ever downsampled")
    if lens.w % resolution == 0 and lens.h % (lens.w // resolution) == 0:
        f = lens.w // resolution
        return resolution, lens.h // f, f
    return resolution, max(1, round(lens.h * resolution / lens.w)), None


def _resize(img: np.ndarray, wt: int, ht: int, factor: int | None) -> np.ndarray:
    """Area-average by ``factor``, or box-filter to wt x ht where no integer factor fits."""
    if factor is not None:
        return area_downsample(img, factor)
    chans = img[..., None] if img.ndim == 2 else img
    out = np.stack([np.asarray(Image.fromarray(np.ascontiguousarray(chans[..., c]), mode="F")
                               .resize((wt, ht), Image.Resampling.BOX)) for c in range(chans.shape[-1])], -1)
    return out[..., 0] if img.ndim == 2 else out


def _load_views(frames: list[Frame], resolution: int, split: str) -> tuple[Views, list[str]]:
    rgbs, alphas, poses, ks, notes = [], [], [], [], []
    with_alpha: list[bool] = []
    opaque: list[bool] = []
    size = None
    for fr in frames:
        arr, has_alpha = _read_pixels(fr)
        lens = fr.lens
        if lens.distortion is not None:
            try:
                arr, fx, fy = undistort(arr, lens.distortion, lens.fx, lens.fy, lens.cx, lens.cy)
            except ValueError as e:
                raise DatasetError(f"{fr.where}: cannot undistort {fr.path.name} ({lens.distortion}): {e}") from None
            lens = replace(lens, fx=fx, fy=fy, angle_x=None, angle_y=None, distortion=None)
        wt, ht, factor = _target(lens, resolution, fr.where)
        if size is None:
            size = (wt, ht, fr)
        elif (wt, ht) != size[:2]:
            raise DatasetError(f"{fr.where}: {fr.path.name} is {lens.w}x{lens.h} ({wt}x{ht} at resolution {resolution}) "
                               f"but frames[{size[2].index}] ({size[2].path.name}) is {size[2].lens.w}x{size[2].lens.h} "
                               f"({size[0]}x{size[1]}): "
                               f"the frames of the {split} split must share one size")
        if has_alpha:
            rgb = arr[..., :3] * arr[..., 3:] + (1.0 - arr[..., 3:])  # composite on white
            alphas.append(_resize(arr[..., 3], wt, ht, factor))
            opaque.append(bool((arr[..., 3] == 1.0).all()))
        else:
            rgb = arr
        with_alpha.append(has_alpha)
        rgbs.append(_resize(rgb, wt, ht, factor))
        poses.append(fr.c2w)
        ks.append(lens.at(wt, ht))
    if any(with_alpha) and not all(with_alpha):
        bare, other = frames[with_alpha.index(False)], frames[with_alpha.index(True)]
        raise DatasetError(f"{bare.path}: no alpha channel ({bare.where}.file_path), but {other.path.name} has one: "
                           f"the images of the {split} split must all have alpha or all have none")
    alpha = None
    if alphas:
        if all(opaque):
            notes.append(f"{split}: every alpha channel is fully opaque, so none is a mask: read as no alpha")
        else:
            alpha = torch.from_numpy(np.stack(alphas)).float()
    return Views(rgb=torch.from_numpy(np.stack(rgbs)).float(), alpha=alpha, c2w=torch.from_numpy(np.stack(poses)).float(),
                 intrinsics=torch.tensor(ks, dtype=torch.float64), names=[f.name for f in frames],
                 paths=[f.path for f in frames]), notes


# --- layouts ------------------------------------------------------------------------------------

def check_dataset(root: str | Path, split: str = "train") -> Path:
    """``root`` if a data set is there with ``split`` in it (NeRF-synthetic: its
    transforms_{split}.json; transforms.json: every split); else DatasetNotFound saying what was
    expected and where the NeRF-synthetic scenes come from."""
    root = Path(root)
    if root.is_file() and root.suffix == ".json":
        return root
    if (root / f"transforms_{split}.json").is_file() or (root / SINGLE_FILE).is_file():
        return root
    expected = (f"expected {root / f'transforms_{split}.json'} (NeRF-synthetic layout) or "
                f"{root / SINGLE_FILE} (nerfstudio / Instant-NGP)")
    if (root / "transforms_train.json").is_file():
        raise DatasetNotFound(f"{root}: this NeRF-synthetic scene has no {split} split ({expected})")
    where = f"{root}: not found" if not root.exists() else f"{root}: no data set here"
    raise DatasetNotFound(f"{where} ({expected}). For the NeRF-synthetic scenes download {DATASET_SOURCE}")


def _box_override(box: SceneBox | str | float | None) -> SceneBox | None:
    if box is None or isinstance(box, SceneBox):
        return box
    try:
        return SceneBox.parse(str(box)) if isinstance(box, str) else SceneBox.cube(float(box), "--box")
    except ValueError as e:
        raise DatasetError(str(e)) from None


def _check_seen(box: SceneBox, frames: list[Frame], where: str) -> SceneBox:
    """``box`` if some camera sees part of it; else DatasetError naming where the box came from."""
    if cameras_seeing(box, *_cameras(frames)) == 0:
        raise DatasetError(f"{where}: the box {list(box.lo)} .. {list(box.hi)} (world units) is seen by none of the "
                           f"{len(frames)} cameras; give a box the cameras look at (--box)")
    return box


def _cameras(frames: list[Frame]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c2w = np.stack([f.c2w.astype(np.float64) for f in frames])
    k = np.array([[f.lens.fx, f.lens.fy, f.lens.cx, f.lens.cy] for f in frames])
    sizes = np.array([[f.lens.w, f.lens.h] for f in frames])
    return c2w, k, sizes


def _ngp_extent(meta: dict, path: Path) -> SceneBox:
    """Instant-NGP's aabb_scale box in world units: the cube of side aabb_scale about the centre of
    its unit cube, mapped back through ngp = nerf * scale + offset."""
    a = number(meta["aabb_scale"], f"{path}: aabb_scale", positive=True)
    scale = number(meta.get("scale", NGP_SCALE), f"{path}: scale", positive=True)
    off = meta.get("offset", NGP_OFFSET)
    offs = [off] * 3 if not isinstance(off, list) else off
    if len(offs) != 3:
        raise DatasetError(f"{path}: offset must be a number or three numbers")
    o = [number(v, f"{path}: offset") for v in offs]
    return SceneBox(tuple((0.5 - a / 2 - oi) / scale for oi in o), tuple((0.5 + a / 2 - oi) / scale for oi in o),
                    f"{path.name}: aabb_scale {a:g}")  # type: ignore[arg-type]


def _file_box(meta: dict, path: Path) -> SceneBox | None:
    if "aabb" not in meta:
        return None
    try:
        lo, hi = (tuple(number(v, f"{path}: aabb") for v in row) for row in meta["aabb"])
        return SceneBox(lo, hi, f"{path.name}: aabb")  # type: ignore[arg-type]
    except (TypeError, ValueError) as e:
        if isinstance(e, DatasetError):
            raise
        raise DatasetError(f"{path}: aabb must be [[x0, y0, z0], [x1, y1, z1]] in world units ({e})") from None


def _split_by_names(meta: dict, path: Path, frames: list[Frame]) -> tuple[dict[str, list[Frame]], str] | None:
    keys = [k for k in ("train_filenames", "val_filenames", "test_filenames") if k in meta]
    if not keys:
        return None
    by_path = {f.path.resolve(): f for f in frames}
    chosen: dict[str, list[Frame]] = {}
    for key in keys:
        names = meta[key]
        if not isinstance(names, list):
            raise DatasetError(f"{path}: {key} must be a list of image paths")
        picked = []
        for j, n in enumerate(names):
            if not isinstance(n, str):
                raise DatasetError(f"{path}: {key}[{j}] must be a string, not {n!r}")
            try:
                p = resolve_image(path.parent, n, f"{path}: {key}[{j}]").resolve()
            except DatasetError:
                p = None
            if p not in by_path:
                raise DatasetError(f"{path}: {key}[{j}] {n!r} names none of the {len(frames)} frames")
            picked.append(by_path[p])
        chosen[key.removesuffix("_filenames")] = picked
    test = chosen.get("test") or chosen.get("val")
    if test is None:
        test = [f for f in frames if f not in chosen["train"]]
    train = chosen.get("train") or [f for f in frames if f not in test]
    if not train or not test:
        raise DatasetError(f"{path}: {', '.join(keys)} leave{'s' if len(keys) == 1 else ''} "
                           f"{'no training' if not train else 'no test'} frames")
    rule = f"as listed in {path.name} ({', '.join(keys)})"
    return {"train": train, "test": test, "val": chosen.get("val") or test}, rule


def _holdout(frames: list[Frame], path: Path) -> tuple[dict[str, list[Frame]], str]:
    if len(frames) < 2:
        raise DatasetError(f"{path}: 'frames' has {len(frames)} frame; holding out every {HOLDOUT_EVERY}th for "
                           "testing needs at least 2")
    test = frames[::HOLDOUT_EVERY]
    train = [f for i, f in enumerate(frames) if i % HOLDOUT_EVERY]
    rule = (f"no split in the data: every {HOLDOUT_EVERY}th frame in file-name order held out for testing "
            f"({len(test)} test, {len(train)} train)")
    return {"train": train, "test": test, "val": test}, rule


def _flavour(meta: dict) -> str:
    if "camera_model" in meta or "applied_transform" in meta:
        return "nerfstudio"
    if any(k in meta for k in ("aabb_scale", "is_fisheye", "scale", "offset", "aabb")):
        return "Instant-NGP"
    return "transforms.json"


@dataclass
class _Layout:
    """What the metadata says, before any pixel is read."""

    meta: dict  # the top-level fields (NeRF-synthetic: of the first split's file)
    meta_path: Path
    layout: str
    flavour: str
    model: str
    chosen: dict[str, list[Frame]]  # split -> its frames, in order
    rule: str
    frames: list[Frame]  # every frame read, for the box
    box: SceneBox | None  # the data's own box; None: take the cameras' common view
    box_field: str  # where the box comes from, for messages


def _split_files(root: Path, splits: Sequence[str]) -> _Layout:
    chosen: dict[str, list[Frame]] = {}
    for s in reversed(splits):  # ends on the first split's file: its top-level fields describe the data
        meta_path = root / f"transforms_{s}.json"
        meta = read_json(meta_path)
        model = camera_model(meta, meta_path)
        chosen[s] = read_frames(meta, meta_path, model)
    box = _file_box(meta, meta_path)
    return _Layout(meta, meta_path, "nerf-synthetic", "NeRF-synthetic", model, chosen,
                   "the data's own split files (transforms_<split>.json)", [f for s in splits for f in chosen[s]],
                   box or SceneBox.cube(NERF_SYNTHETIC_HALF, "the NeRF-synthetic convention, [-1.5, 1.5]^3"),
                   f"{meta_path}: aabb" if box else f"{meta_path}")


def _single_file(path: Path) -> _Layout:
    meta = read_json(path)
    model = camera_model(meta, path)
    frames = sorted(read_frames(meta, path, model), key=lambda f: natural_key(f.name))
    by_names = _split_by_names(meta, path, frames)
    chosen, rule = by_names if by_names is not None else _holdout(frames, path)
    box = _file_box(meta, path)
    return _Layout(meta, path, "transforms.json", _flavour(meta), model, chosen, rule, frames, box,
                   f"{path}: aabb" if box else f"{path}: frames")


def _common_view_box(lay: _Layout) -> SceneBox:
    """The cameras' common view, cut to Instant-NGP's aabb_scale extent where the file has one."""
    try:
        lo, hi = common_view(*_cameras(lay.frames), COMMON_VIEW_FRACTION)
    except ValueError as e:
        raise DatasetError(f"{lay.box_field}: the cameras share no common view to take the scene box from ({e}); "
                           "give the box (--box)") from None
    box = SceneBox(lo, hi, f"the cameras' common view (seen by {COMMON_VIEW_FRACTION:.0%} of "  # type: ignore[arg-type]
                           f"{len(lay.frames)} cameras)")
    if "aabb_scale" not in lay.meta:
        return box
    try:
        return box.clip(_ngp_extent(lay.meta, lay.meta_path))
    except ValueError:
        raise DatasetError(f"{lay.meta_path}: aabb_scale: the cameras' common view lies outside the aabb_scale box; "
                           "give the box (--box)") from None


def _applied_transform(meta: dict, path: Path) -> np.ndarray | None:
    if "applied_transform" not in meta:
        return None
    try:
        m = np.asarray(meta["applied_transform"], dtype=np.float64)
    except (TypeError, ValueError):
        m = np.zeros(0)
    if m.shape not in ((3, 4), (4, 4)) or not np.isfinite(m).all():
        raise DatasetError(f"{path}: applied_transform must be a 3x4 matrix of numbers")
    return m[:3]


def read_dataset(root: str | Path, resolution: int, splits: Sequence[str] = ("train", "test"), *,
                 limit: int | None = None, box: SceneBox | str | float | None = None) -> Dataset:
    """Read ``splits`` of the data set at ``root`` (a folder, or a transforms.json itself), each
    image resampled to ``resolution`` pixels wide (the aspect kept), the first ``limit`` frames of
    each split where given. ``box`` overrides the scene box (a SceneBox, ``"H"`` for [-H, H]^3, or
    ``"x0,y0,z0,x1,y1,z1"``), in world units. DatasetError for anything the data gets wrong."""
    if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 1:
        raise DatasetError(f"resolution must be a whole number of pixels >= 1, not {resolution!r}")
    for s in splits:
        if s not in SPLITS:
            raise DatasetError(f"split {s!r}: expected one of {', '.join(SPLITS)}")
    root = Path(root)
    override = _box_override(box)
    for s in splits:
        check_dataset(root, s)
    if not root.is_file() and (root / "transforms_train.json").is_file():
        lay = _split_files(root, splits)
    else:
        lay = _single_file(root if root.is_file() else root / SINGLE_FILE)
    if override is not None:
        scene_box = _check_seen(override, lay.frames, "--box")
    else:
        scene_box = _check_seen(lay.box, lay.frames, lay.box_field) if lay.box else _common_view_box(lay)
    applied = _applied_transform(lay.meta, lay.meta_path)
    notes = []
    if applied is not None:
        notes.append("applied_transform recorded, not applied: the poses in transforms.json already include it")
    aabb_scale = None
    if "aabb_scale" in lay.meta:
        aabb_scale = number(lay.meta["aabb_scale"], f"{lay.meta_path}: aabb_scale", positive=True)
    undistorted = any(f.lens.distortion is not None for s in splits for f in lay.chosen[s])
    if undistorted:
        notes.append(f"{lay.model} lens distortion removed: images resampled into pinhole images (bilinear)")
    views = {}
    for s in splits:
        views[s], split_notes = _load_views(lay.chosen[s][:limit] if limit else lay.chosen[s], resolution, s)
        notes += split_notes
    if not all(v.alpha is not None for v in views.values()):
        notes.append(background_plan(False, outer=True).text)  # --outer auto
    nf, nf_rule = near_far(lay.layout, scene_box, _cameras(lay.frames)[0])
    return Dataset(root=root, layout=lay.layout, flavour=lay.flavour, resolution=resolution, splits=views,
                   box=scene_box, split_rule=lay.rule, camera_model=lay.model, undistorted=undistorted,
                   aabb_scale=aabb_scale, applied_transform=applied, notes=tuple(notes), near_far=nf,
                   near_far_rule=nf_rule)


def load_split(root: str | Path, split: str, resolution: int, limit: int | None = None) -> Views:
    """One split of the data set at ``root``, ``resolution`` pixels wide (see :func:`read_dataset`)."""
    return read_dataset(root, resolution, (split,), limit=limit)[split]


@contextmanager
def exit_on_dataset_error(prog: str) -> Iterator[None]:
    """For a command's main: a DatasetError becomes its message on one line of stderr and exit
    status 2, with no traceback (the data, not the program, is what needs fixing)."""
    try:
        yield
    except DatasetError as e:
        print(f"{prog}: {' '.join(str(e).split())}", file=sys.stderr)
        raise SystemExit(2) from None
