"""The frame and unit a build serves its answers in (issue 38, item 3: a robot needs metres and
gravity).

A capture's poses come in some frame: COLMAP's (arbitrary orientation, arbitrary scale),
nerfstudio's re-oriented one (transforms.json; its ``applied_transform`` maps COLMAP's points
into it), or nerfstudio's training frame (``dataparser_transforms.json``: x_train = s (R x + t),
x in transforms.json's frame). ``nerfgrad build`` serves, in this order:

1. the capture's frame: the poses as transforms.json gives them, or, with
   ``--dataparser-transforms FILE`` (the poses are in nerfstudio's training frame), with that
   transform undone, x = R^T (x_train / s - t);
2. levelled with ``--up``: ``cameras`` (the cameras' mean up vector, OpenGL +y of each view) or a
   vector ``x,y,z`` in that frame is turned onto +z by the smallest rotation, so a floor the
   cameras stood on is level; no ``--up``: the frame as it is;
3. in metres with ``--scale S`` (metres per world unit of the poses, > 0): every length times S;
   or with ``--scale-from A,B,D``: two things a tape measure found D metres apart, either two
   cameras (the stems of their images' file names, ``frame_00012,frame_00080``: where the phone
   was at those frames) or two points ``x,y,z,x,y,z`` in the poses' frame (read off the viewer or
   the sparse model); S is then D over their distance in the capture's frame.

The composite is one similarity, served = M [x; 1] with M's 3x3 part c Q (Q a rotation, c > 0).
It is applied to the poses once, before anything is read: the build writes the transformed
transforms*.json into its work dir beside links to everything else of the data (images, a COLMAP
sparse model), so the NeRF is trained, the box chosen (``--box`` is in the served frame), the
bake, the ground truth and the served bounds all made in the served frame, with no transform at
query time. ``applied_transform`` is rewritten to map COLMAP's points into the served frame
(M times it), so a self-check against the sparse points still lines up. Instant-NGP's ``aabb``,
``aabb_scale``, ``scale`` and ``offset`` describe the old frame and are dropped when the frame
changes (the box then comes from the cameras' common view, or ``--box``).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerfgrad.pipeline.nerf.frames import DatasetError

#: transforms.json keys that describe the old frame and mean nothing after a change of it
OLD_FRAME_KEYS = ("aabb", "aabb_scale", "scale", "offset")


@dataclass(frozen=True)
class ServedFrame:
    """served = matrix @ [x, 1] for x in the poses' frame (4x4, a similarity); what scene.json says."""

    matrix: tuple[tuple[float, ...], ...]
    name: str
    units: str
    metres_per_unit: float | None  # metres per served unit's source unit: None where unknown
    up: str  # how it was levelled: "as given", "the cameras' mean up vector ...", "--up x,y,z"
    changed: bool  # False: the poses' own frame and units, nothing rewritten

    def to_dict(self) -> dict:
        return {"name": self.name, "units": self.units, "metres_per_unit": self.metres_per_unit, "up": self.up,
                "from_poses": [list(r) for r in self.matrix]}

    def units_line(self) -> str:
        """scene.json's ``units`` (what ``GET /scenes`` shows): the unit and the frame, in words."""
        return f"{self.units}; frame: {self.name}"


def parse_up(text: str | None) -> str | np.ndarray | None:
    """``--up``: None, ``"cameras"``, or a non-zero vector ``x,y,z``; DatasetError otherwise."""
    if text is None or text == "":
        return None
    if text == "cameras":
        return "cameras"
    try:
        v = np.asarray([float(t) for t in text.split(",")], dtype=np.float64)
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) == 0:
        raise DatasetError(f"--up {text!r}: expected 'cameras' or a non-zero vector x,y,z")
    return v / np.linalg.norm(v)


def level_rotation(up: np.ndarray) -> np.ndarray:
    """The smallest rotation (3x3) that turns the unit vector ``up`` onto +z (Rodrigues)."""
    u = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    c = float(u @ z)
    if c > 1 - 1e-12:
        return np.eye(3)
    if c < -1 + 1e-12:  # upside down: half a turn about x
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(u, z)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def read_dataparser(path: str | Path) -> tuple[np.ndarray, np.ndarray, float]:
    """nerfstudio's ``dataparser_transforms.json``: (R (3x3), t (3,), s) with x_train = s (R x + t)."""
    path = Path(path)
    try:
        meta = json.loads(path.read_text())
        m = np.asarray(meta["transform"], dtype=np.float64)
        s = float(meta["scale"])
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
        raise DatasetError(f"{path}: not a dataparser_transforms.json with 'transform' (3x4) and 'scale' ({e})") from None
    if m.shape == (4, 4):
        m = m[:3]
    if m.shape != (3, 4) or not np.isfinite(m).all():
        raise DatasetError(f"{path}: transform must be 3x4 finite numbers, not shape {m.shape}")
    if not (math.isfinite(s) and s > 0):
        raise DatasetError(f"{path}: scale must be a positive number, not {meta['scale']!r}")
    r = m[:, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > 1e-4:
        raise DatasetError(f"{path}: transform's 3x3 part is not a rotation")
    return r, m[:, 3], s


def pose_files(root: Path) -> list[Path]:
    """The data's pose files: a transforms.json itself, or every transforms*.json of the folder."""
    return [root] if root.is_file() else sorted(root.glob("transforms*.json"))


def _poses(files: list[Path]) -> np.ndarray:
    out = []
    for f in files:
        try:
            frames = json.loads(f.read_text())["frames"]
            out += [np.asarray(fr["transform_matrix"], dtype=np.float64)[:4] for fr in frames]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise DatasetError(f"{f}: cannot read the poses (frames[].transform_matrix): {e}") from None
    if not out:
        raise DatasetError(f"{files[0] if files else 'the data'}: no frames")
    return np.stack([np.vstack([p[:3], [0, 0, 0, 1]]) for p in out])


def _camera_centres(files: list[Path]) -> dict[str, np.ndarray]:
    """Each frame's camera centre in the poses' frame, by its image's path without the suffix
    (``images/frame_00012``) and, where no other frame shares it, by its stem (``frame_00012``)."""
    out: dict[str, np.ndarray] = {}
    stems: dict[str, list[np.ndarray]] = {}
    for f in files:
        try:
            for fr in json.loads(f.read_text())["frames"]:
                path = Path(str(fr["file_path"]))
                c = np.asarray(fr["transform_matrix"], dtype=np.float64)[:3, 3]
                out[str(path.with_suffix("")).removeprefix("./")] = c
                stems.setdefault(path.stem, []).append(c)
        except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
            raise DatasetError(f"{f}: cannot read the poses (frames[].file_path, transform_matrix): {e}") from None
    out.update({k: v[0] for k, v in stems.items() if len(v) == 1 and k not in out})
    return out


def scale_from(root: Path, text: str, m: np.ndarray) -> float:
    """``--scale-from``: metres per unit of the frame ``m`` maps the poses into (the capture's),
    from two cameras ``A,B,D`` or two points ``x,y,z,x,y,z,D`` that are D metres apart."""
    parts = [p.strip() for p in text.split(",")]
    usage = (f"--scale-from {text!r}: expected two cameras and their distance in metres (frame_00012,frame_00080,1.5) "
             "or two points in the poses' frame and theirs (x,y,z,x,y,z,D)")
    try:
        dist = float(parts[-1])
    except (ValueError, IndexError):
        raise DatasetError(usage) from None
    if len(parts) == 3:
        centres = _camera_centres(pose_files(root))
        keys = [str(Path(n).with_suffix("")).removeprefix("./") for n in parts[:2]]
        missing = [n for n, k in zip(parts[:2], keys) if k not in centres]
        if missing:
            some = ", ".join(sorted(centres)[:3])
            raise DatasetError(f"--scale-from: no frame named {missing[0]!r} in the poses (their images: {some}, ...)")
        a, b = (centres[k] for k in keys)
    elif len(parts) == 7:
        try:
            a, b = np.asarray([float(v) for v in parts[:3]]), np.asarray([float(v) for v in parts[3:6]])
        except ValueError:
            raise DatasetError(usage) from None
    else:
        raise DatasetError(usage)
    if not (math.isfinite(dist) and dist > 0):
        raise DatasetError(f"--scale-from: the distance {parts[-1]!r} must be a positive number of metres")
    apart = float(np.linalg.norm(m[:3, :3] @ (np.asarray(a) - np.asarray(b))))
    if not (math.isfinite(apart) and apart > 1e-9):
        raise DatasetError(f"--scale-from: {parts[0]} and {parts[1] if len(parts) == 3 else 'the second point'} are at "
                           "the same place; give two that are apart")
    return dist / apart


def served_frame(root: Path, scale: float | None, up: str | None, dataparser: str | None,
                 scale_between: str | None = None) -> ServedFrame:
    """The similarity from the data's poses to the served frame (see the module doc)."""
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise DatasetError(f"--scale {scale!r}: metres per world unit must be a positive number")
    if scale is not None and scale_between:
        raise DatasetError("--scale and --scale-from: give one of them")
    want_up = parse_up(up)
    m = np.eye(4)
    name, units = "the poses' frame (transforms.json)", "the poses' world units"
    if dataparser is not None:
        r, t, s = read_dataparser(dataparser)
        m[:3, :3], m[:3, 3] = r.T / s, -r.T @ t
        name = "the capture's frame (transforms.json's, nerfstudio's dataparser transform undone)"
        units = "the capture's units (those of its transforms.json poses)"
    scale_text = None
    if scale_between:
        scale = scale_from(root, scale_between, m)
        scale_text = f"--scale-from {scale_between}: {scale:.6g} metres per unit"
    up_text = "as given"
    if want_up is not None:
        poses = np.einsum("ij,njk->nik", m, _poses(pose_files(root)))
        if isinstance(want_up, str):
            u = poses[:, :3, 1].mean(0)  # each camera's image-up (OpenGL +y), rotated with the frame
            if np.linalg.norm(u) < 1e-6:
                raise DatasetError("--up cameras: the cameras' up vectors cancel out; give --up x,y,z")
            up_text = f"the cameras' mean up vector {np.round(u / np.linalg.norm(u), 4).tolist()} turned onto +z"
        else:
            u = m[:3, :3] @ want_up
            up_text = f"--up {up} turned onto +z"
        q = np.eye(4)
        q[:3, :3] = level_rotation(u / np.linalg.norm(u))
        m = q @ m
        name += ", levelled (+z up)"
    if scale is not None:
        m = np.diag([scale, scale, scale, 1.0]) @ m
        units = "metres" if scale_text is None else f"metres ({scale_text})"
    return ServedFrame(tuple(tuple(float(v) for v in row) for row in m), name, units,
                       None if scale is None else float(scale), up_text,
                       changed=dataparser is not None or want_up is not None or scale is not None)


def write_served_data(root: Path, frame: ServedFrame, out: Path) -> Path:
    """The data in the served frame under ``out``: each pose file rewritten (poses moved, the old
    frame's box keys dropped, ``applied_transform`` composed), every other entry of the data's
    folder linked. Returns what stands for the data (``out``, or ``out``/the file's name)."""
    m = np.asarray(frame.matrix, dtype=np.float64)
    c = float(np.cbrt(np.linalg.det(m[:3, :3])))
    q = m[:3, :3] / c
    base = root if root.is_dir() else root.parent
    files = pose_files(root)
    out.mkdir(parents=True, exist_ok=True)
    for entry in base.iterdir():
        link = out / entry.name
        if entry in files or entry.name.startswith("transforms") and entry.suffix == ".json" or link.exists():
            continue
        os.symlink(entry.resolve(), link)
    for f in files:
        meta = json.loads(f.read_text())
        for fr in meta["frames"]:
            p = np.vstack([np.asarray(fr["transform_matrix"], dtype=np.float64)[:3], [0, 0, 0, 1]])
            moved = np.eye(4)
            moved[:3, :3], moved[:3, 3] = q @ p[:3, :3], m[:3, :3] @ p[:3, 3] + m[:3, 3]
            fr["transform_matrix"] = moved.tolist()
        if "applied_transform" in meta:  # COLMAP -> the old poses, now -> the served frame
            a = np.vstack([np.asarray(meta["applied_transform"], dtype=np.float64)[:3], [0, 0, 0, 1]])
            meta["applied_transform"] = (m @ a)[:3].tolist()
        for k in OLD_FRAME_KEYS:
            meta.pop(k, None)
        meta["nerfgrad_served_frame"] = frame.to_dict()
        (out / f.name).write_text(json.dumps(meta, indent=1) + "\n")
    return out if root.is_dir() else out / root.name
