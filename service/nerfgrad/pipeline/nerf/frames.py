"""The metadata of a data set's frames, read and checked before any pixel is: the JSON, each
frame's image file, pose and lens.

Field conventions (nerfstudio's and Instant-NGP's transforms.json, and NeRF-synthetic's): a
frame's own value of a field wins over the file's top-level one; the focal length is ``fl_x`` /
``fl_y`` in pixels, else ``camera_angle_x`` / ``camera_angle_y`` in radians (one axis alone
means square pixels); ``cx``, ``cy`` default to the image centre; ``w``, ``h``, where given, must
be the image's own size. Every problem is a :class:`DatasetError` naming the file and the field.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from nerfgrad.pipeline.nerf.lens import OPENCV, OPENCV_FISHEYE, Distortion

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
#: camera_model -> the distortion model its coefficients belong to.
CAMERA_MODELS = {"PINHOLE": OPENCV, "SIMPLE_PINHOLE": OPENCV, "SIMPLE_RADIAL": OPENCV, "RADIAL": OPENCV,
                 "OPENCV": OPENCV, "OPENCV_FISHEYE": OPENCV_FISHEYE}
#: Lens keys of Instant-NGP that this reader does not model; a file using one is refused.
UNSUPPORTED_LENS_KEYS = ("ftheta_p0", "latlong", "equirectangular")
#: How far a pose's 3x3 block may be from orthonormal (max |R^T R - I|) and still be a camera.
ROTATION_TOLERANCE = 1e-2


class DatasetError(ValueError):
    """The data cannot be read as it is; the message names the file and the field."""


class DatasetNotFound(DatasetError, FileNotFoundError):
    """No data set where one was named."""


@dataclass(frozen=True)
class Lens:
    """One frame's camera at the image's own resolution."""

    w: int
    h: int
    fx: float
    fy: float
    cx: float
    cy: float
    angle_x: float | None = None  # fx came from camera_angle_x: recomputed at the target width
    angle_y: float | None = None
    distortion: Distortion | None = None

    def at(self, wt: int, ht: int) -> tuple[float, float, float, float]:
        """fx, fy, cx, cy at a wt x ht resampling of the image."""
        sx, sy = wt / self.w, ht / self.h
        fx = 0.5 * wt / math.tan(0.5 * self.angle_x) if self.angle_x is not None else self.fx * sx
        if self.angle_y is not None:
            fy = 0.5 * ht / math.tan(0.5 * self.angle_y)
        elif self.angle_x is not None and self.fy == self.fx:  # square pixels from camera_angle_x alone
            fy = fx * (sy / sx)
        else:
            fy = self.fy * sy
        return fx, fy, self.cx * sx, self.cy * sy


@dataclass(frozen=True, eq=False)  # frames compare by identity: the same file twice is two frames
class Frame:
    meta_path: Path
    index: int  # in its file's frames list
    name: str  # file_path as written
    path: Path
    c2w: np.ndarray  # (4, 4) float32
    lens: Lens

    @property
    def where(self) -> str:
        return f"{self.meta_path}: frames[{self.index}]"


def read_json(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise DatasetError(f"{path}: not UTF-8 text") from None
    except OSError as e:
        raise DatasetError(f"{path}: cannot read it ({e.strerror or e})") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: expected a JSON object at the top, found {type(meta).__name__}")
    frames = meta.get("frames")
    if frames is None:
        raise DatasetError(f"{path}: no 'frames' list")
    if not isinstance(frames, list):
        raise DatasetError(f"{path}: 'frames' must be a list, not {type(frames).__name__}")
    if not frames:
        raise DatasetError(f"{path}: 'frames' is empty: no images to read")
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict):
            raise DatasetError(f"{path}: frames[{i}] must be an object, not {type(fr).__name__}")
    return meta


def number(value: Any, where: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DatasetError(f"{where} must be a finite number, not {value!r}")
    if positive and value <= 0:
        raise DatasetError(f"{where} must be > 0, not {value!r}")
    return float(value)


def _lookup(key: str, frame: dict, meta: dict, path: Path, i: int) -> tuple[Any, str] | None:
    """A field from the frame, else from the file's top level (a frame's own value wins), with
    where it was found for messages."""
    if key in frame:
        return frame[key], f"{path}: frames[{i}].{key}"
    if key in meta:
        return meta[key], f"{path}: {key}"
    return None


def natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def resolve_image(base: Path, name: str, where: str) -> Path:
    p = base / name.replace("\\", "/")
    if p.is_file():
        return p
    for suffix in IMAGE_SUFFIXES:
        q = p.with_name(p.name + suffix)
        if q.is_file():
            return q
    raise DatasetError(f"{where}.file_path {name!r}: no such image ({p}, also tried {'/'.join(IMAGE_SUFFIXES[:3])})")


def _image_size(path: Path, where: str) -> tuple[int, int]:
    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, ValueError, Image.DecompressionBombError) as e:
        raise DatasetError(f"{path}: cannot read the image ({where}.file_path): {e}") from None


def _pose(value: Any, where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where} must be a 4x4 matrix of numbers") from None
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise DatasetError(f"{where} must be 4x4 (or 3x4), not {'x'.join(map(str, m.shape)) or 'a scalar'}")
    if not np.isfinite(m).all():
        raise DatasetError(f"{where} holds a non-finite number")
    rot = m[:3, :3]
    off = float(np.abs(rot.T @ rot - np.eye(3)).max())
    if off > ROTATION_TOLERANCE or not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        raise DatasetError(f"{where} is not a rigid camera-to-world matrix (rotation off orthonormal by {off:.2g}, "
                           f"last row {m[3].tolist()})")
    return m.astype(np.float32)  # the float32 the original reader made: one rounding from the JSON's doubles


def camera_model(meta: dict, path: Path) -> str:
    for key in UNSUPPORTED_LENS_KEYS:
        if key in meta:
            raise DatasetError(f"{path}: {key}: this lens model is not supported (supported: "
                               f"{', '.join(sorted(CAMERA_MODELS))})")
    model = meta.get("camera_model")
    if model is None:
        return OPENCV_FISHEYE if meta.get("is_fisheye") else "PINHOLE"
    if not isinstance(model, str) or model.upper() not in CAMERA_MODELS:
        raise DatasetError(f"{path}: camera_model {model!r} is not supported "
                           f"(supported: {', '.join(sorted(CAMERA_MODELS))}); convert the capture to one of them")
    return model.upper()


def _lens(frame: dict, meta: dict, path: Path, i: int, size: tuple[int, int], model: str) -> Lens:
    """The frame's intrinsics, checked against the image's own size."""
    img_w, img_h = size
    for key in UNSUPPORTED_LENS_KEYS:
        if key in frame:
            raise DatasetError(f"{path}: frames[{i}].{key}: this lens model is not supported (supported: "
                               f"{', '.join(sorted(CAMERA_MODELS))})")
    for key, actual in (("w", img_w), ("h", img_h)):
        found = _lookup(key, frame, meta, path, i)
        if found is not None:
            v = number(found[0], found[1], positive=True)
            if v != int(v) or int(v) != actual:
                raise DatasetError(f"{found[1]} = {found[0]!r} but the image is {img_w}x{img_h} "
                                   f"(frames[{i}].file_path {frame.get('file_path')!r})")

    def focal(axis: str, res: int) -> tuple[float, float | None] | None:
        """(focal in pixels, the field of view it came from or None): fl_<axis>, else
        camera_angle_<axis> (radians), the frame's own before the file's."""
        for src, prefix in ((frame, f"frames[{i}]."), (meta, "")):
            for key in (f"fl_{axis}", f"camera_angle_{axis}"):
                if key in src:
                    v = number(src[key], f"{path}: {prefix}{key}", positive=True)
                    if key.startswith("fl_"):
                        return v, None
                    if v >= math.pi:
                        raise DatasetError(f"{path}: {prefix}{key} = {v!r}: "
                                           "a field of view in radians must be below pi")
                    return 0.5 * res / math.tan(0.5 * v), v
        return None

    fx_, fy_ = focal("x", img_w), focal("y", img_h)
    if fx_ is None and fy_ is None:
        raise DatasetError(f"{path}: frames[{i}] has no focal length: give fl_x (pixels) or camera_angle_x "
                           "(radians), for all frames or per frame")
    fx, ax = fx_ if fx_ is not None else (fy_[0], None)  # type: ignore[index]
    fy, ay = fy_ if fy_ is not None else (fx, None)
    cx = _lookup("cx", frame, meta, path, i)
    cy = _lookup("cy", frame, meta, path, i)
    coef = {}
    for key in ("k1", "k2", "k3", "k4", "p1", "p2"):
        found = _lookup(key, frame, meta, path, i)
        coef[key] = number(*found) if found is not None else 0.0
    dist = Distortion(CAMERA_MODELS[model], **coef)
    if dist.model == OPENCV_FISHEYE and (coef["p1"] or coef["p2"]):
        raise DatasetError(f"{path}: p1/p2 are set but camera_model {model} has no tangential terms")
    return Lens(w=img_w, h=img_h, fx=fx, fy=fy,
                cx=number(*cx) if cx is not None else 0.5 * img_w, cy=number(*cy) if cy is not None else 0.5 * img_h,
                angle_x=ax, angle_y=ay, distortion=None if dist.is_identity else dist)


def read_frames(meta: dict, path: Path, model: str) -> list[Frame]:
    out = []
    for i, fr in enumerate(meta["frames"]):
        where = f"{path}: frames[{i}]"
        name = fr.get("file_path")
        if not isinstance(name, str) or not name:
            raise DatasetError(f"{where}.file_path must be a non-empty string, not {name!r}")
        if "transform_matrix" not in fr:
            raise DatasetError(f"{where} has no transform_matrix")
        c2w = _pose(fr["transform_matrix"], f"{where}.transform_matrix")
        img = resolve_image(path.parent, name, where)
        out.append(Frame(path, i, name, img, c2w, _lens(fr, meta, path, i, _image_size(img, where), model)))
    return out
