"""The scene artifact: one format, one writer, one validating loader.

A scene is a read-only directory ``<scenes_dir>/<name>/`` holding

- ``scene.json``: everything but the weights (format version, name, units, world bounds, the
  world-to-unit-cube normalisation, trunk architecture and attachment depth k, head
  architecture, trained radius range, distance settings, default motion-policy parameters,
  provenance and metrics);
- ``geometry.safetensors``: the :class:`~nerfgrad.model.head.GeometryNet` weights, keys
  ``trunk.*`` (NeRF point layers 1..k) and ``head.*`` (l_ir and l_add).

Why this shape: the server must load only JSON and safetensors (nothing that unpickles), every
producer (tests, the baking pipeline, imports) must write the same thing, so there is exactly
one :func:`write_scene`, and it validates what it writes with the same parser that
:func:`load_scene` uses. ``GeometryNet.radius_scale`` is *not* stored in the weights: it is
``1 / radius_range.world[1]`` by construction, so scene.json is its single source of truth.

Scene names match :data:`SCENE_NAME_RE` and are checked before any path is built from them.
Units: every length in scene.json except ``radius_range.normalised`` is in world (scene) units.

A damaged scene must never crash the server or hang its start: every way a scene directory can
be wrong (unreadable or oversized JSON, numbers no field can hold, a truncated or foreign weights
file, a FIFO, a link out of the scenes directory) is a :class:`SceneError` whose message names
the file and the field, which ``nerfgrad serve`` prints as one line before it exits 2.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
import os
import re
import stat
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from nerfgrad import __version__
from nerfgrad.model.config import HeadTrainConfig, Normalisation, RadiusRange
from nerfgrad.model.head import GeometryNet, HeadConfig, LogitCalibration
from nerfgrad.model.nerf import NerfConfig
from nerfgrad.motion.rmp import RmpInputError, RmpParams
from nerfgrad.table import MAX_RESOLUTION, MIN_RESOLUTION, TABLE_FILE, TABLE_KEY, DistanceTable, from_values

log = logging.getLogger("nerfgrad.scene")

FORMAT_VERSION = 1
SCENE_JSON = "scene.json"
WEIGHTS = "geometry.safetensors"
SCENE_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
METHODS = ("bisection", "logit")
MAX_BISECTION_STEPS = 40  # float32 radii stop changing long before this
#: The largest Lipschitz bound scene.json may declare: beyond it a cached bound proves nothing.
MAX_LIPSCHITZ = 100
#: Hex digits of a scene's version (a SHA-256 of its metadata and weights).
VERSION_DIGITS = 16
#: The largest scene.json read (Lego's is 11 KB); a bigger one is refused before it is read.
MAX_SCENE_JSON_BYTES = 4 << 20
#: The most digits of an integer in scene.json: every int64 fits. Python's own limit (4300
#: digits, sys.int_info) would raise a bare ValueError inside json.loads, naming no file.
MAX_INT_DIGITS = 19
_TOP_LEVEL = ("format_version", "name", "units", "bounds", "normalisation", "trunk", "head", "radius_range",
              "distance", "rmp", "provenance", "metrics")


class SceneError(ValueError):
    """A scene directory that cannot be served. The message names the file and the field."""


def check_scene_name(name: object) -> str:
    """Return ``name`` if it is a valid scene name, else raise :class:`SceneError`.

    Called before any path is joined, so ``..``, ``/`` and the like never reach the filesystem.
    """
    if not isinstance(name, str) or not SCENE_NAME_RE.fullmatch(name):
        raise SceneError(f"invalid scene name {name!r}: must match {SCENE_NAME_RE.pattern}")
    return name


def default_scenes_dir() -> Path:
    """Where scenes live unless told otherwise.

    ``$NERFGRAD_SCENES`` if set; else the repository's ``scenes/`` when running from a checkout
    (service/nerfgrad/scene.py -> ../../scenes); else ``./scenes`` (an installed package has no
    repository next to it, e.g. in a container whose working directory holds the scenes).
    """
    env = os.environ.get("NERFGRAD_SCENES")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[2] / "scenes"
    return repo if repo.is_dir() else Path.cwd() / "scenes"


# --- the metadata types ------------------------------------------------------------------------

@dataclass(frozen=True)
class Bounds:
    """Axis-aligned world box that holds every obstacle of the scene (world units)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @staticmethod
    def of(norm: Normalisation) -> "Bounds":
        """The normalisation cube centre +- scale: the region the head was trained on."""
        c, s = norm.centre, norm.scale
        return Bounds(tuple(float(ci - s) for ci in c), tuple(float(ci + s) for ci in c))  # type: ignore[arg-type]

    def to_dict(self) -> dict:
        return {"lo": list(self.lo), "hi": list(self.hi)}


@dataclass(frozen=True)
class DistanceSettings:
    """How the scene turns the head into a metric distance.

    method: ``"bisection"`` (the radius where P(obstacle within r) = 0.5, metric by
    construction, gradient by the implicit function theorem) or ``"logit"`` (the paper's
    ``scale * (-lambda(x, radius)) + offset``). Both stay selectable per request; ``method`` is
    the default. ``scale`` must be positive so that the gradient keeps pointing away from
    obstacles.
    """

    method: str
    logit_calibration: LogitCalibration
    bisection_steps: int = 16
    #: The measured Lipschitz bound of the bisection distance (``distance.lipschitz`` in scene.json,
    #: written by :mod:`nerfgrad.pipeline.lipschitz`): ``bound`` is what a client may assume,
    #: |d(x) - d(y)| <= bound * |x - y|, and the rest says how it was measured. None: never measured.
    #: A learned distance is not exactly 1-Lipschitz (Lego's gradient reaches 2.9), so a client that
    #: proves points free from cached answers needs this figure, not the textbook 1.
    lipschitz: Mapping[str, Any] | None = None
    #: The accelerated path's record (``distance.table`` in scene.json, written by ``nerfgrad
    #: table``; see :mod:`nerfgrad.table`): resolution, margin, and its error against the head.
    #: None: the scene has no table, and method "table" is refused.
    table: Mapping[str, Any] | None = None

    @property
    def lipschitz_bound(self) -> float | None:
        return None if self.lipschitz is None else float(self.lipschitz["bound"])

    def to_dict(self) -> dict:
        d = {"method": self.method, "logit_calibration": self.logit_calibration.to_dict(),
             "bisection": {"steps": self.bisection_steps}}
        if self.lipschitz is not None:
            d["lipschitz"] = copy.deepcopy(dict(self.lipschitz))
        if self.table is not None:
            d["table"] = copy.deepcopy(dict(self.table))
        return d


@dataclass(frozen=True, eq=False)
class Scene:
    """A loaded, validated scene: its metadata and its network (eval mode, no parameter grads)."""

    name: str
    path: Path
    units: str
    bounds: Bounds
    normalisation: Normalisation
    nerf_config: NerfConfig
    k: int
    head_config: HeadConfig
    radius_range: RadiusRange
    distance: DistanceSettings
    net: GeometryNet = field(repr=False)
    rmp: Mapping[str, Any] = field(default_factory=dict, repr=False)
    provenance: Mapping[str, Any] = field(default_factory=dict, repr=False)
    metrics: Mapping[str, Any] = field(default_factory=dict, repr=False)
    format_version: int = FORMAT_VERSION
    #: The accelerated path (nerfgrad.table), when scene.json's distance.table names one.
    table: DistanceTable | None = field(default=None, repr=False)
    #: What a client ties cached answers to: the SHA-256 (first 16 hex digits) of the metadata and the
    #: weights as loaded, so any change to either, and nothing else, gives another version.
    version: str = ""

    def metadata(self) -> dict:
        """scene.json's content as a fresh dict (what ``GET /scenes/{scene}`` returns)."""
        return {
            "format_version": self.format_version,
            "name": self.name,
            "units": self.units,
            "bounds": self.bounds.to_dict(),
            "normalisation": {"centre": list(self.normalisation.centre), "scale": self.normalisation.scale},
            "trunk": {"nerf": self.nerf_config.to_dict(), "k": self.k},
            "head": self.head_config.to_dict(),
            "radius_range": self.radius_range.to_dict(),
            "distance": self.distance.to_dict(),
            "rmp": copy.deepcopy(dict(self.rmp)),
            "provenance": copy.deepcopy(dict(self.provenance)),
            "metrics": copy.deepcopy(dict(self.metrics)),
        }


# --- scene.json reading ------------------------------------------------------------------------

class _Unreadable:
    """A scene.json value that JSON text can hold but no field may: a NaN or infinity, a float
    beyond float64, an integer of more than MAX_INT_DIGITS digits. json.loads makes one in place
    of the value, so that :func:`_reject_unreadable` can name the field it sits in."""

    __slots__ = ("what",)

    def __init__(self, what: str) -> None:
        self.what = what


def _parse_int(text: str) -> int | _Unreadable:
    digits = len(text.lstrip("-"))
    return int(text) if digits <= MAX_INT_DIGITS else _Unreadable(f"an integer of {digits} digits (at most "
                                                                   f"{MAX_INT_DIGITS})")


def _parse_float(text: str) -> float | _Unreadable:
    v = float(text)
    return v if math.isfinite(v) else _Unreadable(f"{text[:32]} is beyond float64")


def _parse_constant(text: str) -> _Unreadable:
    return _Unreadable(f"{text} is not a finite number")


def _reject_unreadable(meta: Any, path: Path) -> None:
    """SceneError naming a field that holds an :class:`_Unreadable`, if any does (iteratively: the
    tree may be as deep as json.loads allows)."""
    todo: list[tuple[str, Any]] = [("", meta)]
    while todo:
        where, v = todo.pop()
        if isinstance(v, _Unreadable):
            raise SceneError(f"{path}: field '{where or '(top level)'}': {v.what}")
        if isinstance(v, dict):
            todo.extend((f"{where}.{k}".lstrip("."), x) for k, x in v.items())
        elif isinstance(v, list):
            todo.extend((f"{where}[{i}]", x) for i, x in enumerate(v))


def _loads(text: str, path: Path) -> Any:
    """scene.json's text as plain JSON values, or SceneError naming ``path`` (and the field,
    where one is at fault). The one JSON reader of the scene format (the loader's and the writer's)."""
    try:
        meta = json.loads(text, parse_int=_parse_int, parse_float=_parse_float, parse_constant=_parse_constant)
    except ValueError as e:  # json.JSONDecodeError is one
        raise SceneError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise SceneError(f"{path}: not valid JSON (nested too deeply)") from None
    _reject_unreadable(meta, path)
    return meta


def _kind(mode: int) -> str:
    """What a directory entry that is no directory is, in words."""
    for test, word in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISREG, "a file")):
        if test(mode):
            return word
    return "not a file or directory"


def _regular_file(p: Path) -> None:
    """SceneError unless ``p`` is a regular file (or a link to one): a FIFO would block the read forever."""
    try:
        st = p.stat()
    except FileNotFoundError:
        raise SceneError(f"{p}: missing" + (" (a symbolic link to nothing)" if p.is_symlink() else "")) from None
    except OSError as e:
        raise SceneError(f"{p}: cannot be read ({e.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        what = "a directory" if stat.S_ISDIR(st.st_mode) else _kind(st.st_mode)
        raise SceneError(f"{p}: {what}, not a regular file")


def _inside(root: Path, p: Path) -> None:
    """SceneError if ``p`` leads (through symbolic links) out of the scenes directory ``root``
    (already resolved)."""
    real = p.resolve()
    if real != root and not real.is_relative_to(root):
        raise SceneError(f"{p}: a symbolic link out of the scenes directory (to {real}): refused "
                         "(nerfgrad serve --follow-symlinks serves it)")


# --- scene.json parsing ------------------------------------------------------------------------

class _Reader:
    """Typed field access whose errors say ``<file>: field '<a.b.c>': <what is wrong>``."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, where: str, msg: str) -> SceneError:
        return SceneError(f"{self.path}: field '{where}': {msg}")

    def get(self, obj: dict, key: str, where: str) -> Any:
        if key not in obj:
            raise self.fail(f"{where}.{key}".lstrip("."), "missing")
        return obj[key]

    def obj(self, obj: dict, key: str, where: str = "") -> dict:
        v = self.get(obj, key, where)
        if not isinstance(v, dict):
            raise self.fail(f"{where}.{key}".lstrip("."), f"expected an object, got {type(v).__name__}")
        return v

    def num(self, obj: dict, key: str, where: str = "", *, positive: bool = False) -> float:
        name = f"{where}.{key}".lstrip(".")
        v = self.get(obj, key, where)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(name, f"expected a finite number, got {v!r}")
        if positive and v <= 0:
            raise self.fail(name, f"must be > 0, got {v!r}")
        return float(v)

    def int_(self, obj: dict, key: str, where: str = "", lo: int = 0, hi: int | None = None) -> int:
        name = f"{where}.{key}".lstrip(".")
        v = self.get(obj, key, where)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(name, f"expected an integer, got {v!r}")
        if v < lo or (hi is not None and v > hi):
            raise self.fail(name, f"must be in {lo}..{hi if hi is not None else 'inf'}, got {v}")
        return v

    def vec(self, obj: dict, key: str, where: str = "", n: int = 3) -> tuple[float, ...]:
        name = f"{where}.{key}".lstrip(".")
        v = self.get(obj, key, where)
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in v)):
            raise self.fail(name, f"expected {n} finite numbers, got {v!r}")
        return tuple(float(a) for a in v)

    def str_(self, obj: dict, key: str, where: str = "") -> str:
        v = self.get(obj, key, where)
        if not isinstance(v, str) or not v:
            raise self.fail(f"{where}.{key}".lstrip("."), f"expected a non-empty string, got {v!r}")
        return v


@dataclass(frozen=True)
class _Meta:
    name: str
    units: str
    bounds: Bounds
    normalisation: Normalisation
    nerf_config: NerfConfig
    k: int
    head_config: HeadConfig
    radius_range: RadiusRange
    distance: DistanceSettings
    rmp: dict
    provenance: dict
    metrics: dict


def _parse_meta(meta: Any, path: Path) -> _Meta:
    """Validate every field of scene.json. The single place that knows the format."""
    rd = _Reader(path)
    if not isinstance(meta, dict):
        raise SceneError(f"{path}: expected a JSON object at the top level")
    unknown = sorted(set(meta) - set(_TOP_LEVEL))
    if unknown:
        raise rd.fail(unknown[0], f"unknown field (known: {', '.join(_TOP_LEVEL)})")
    version = rd.int_(meta, "format_version")
    if version != FORMAT_VERSION:
        raise rd.fail("format_version", f"unsupported version {version} (this server reads {FORMAT_VERSION})")
    name = rd.str_(meta, "name")
    if not SCENE_NAME_RE.fullmatch(name):
        raise rd.fail("name", f"{name!r} does not match {SCENE_NAME_RE.pattern}")
    units = rd.str_(meta, "units")

    nm = rd.obj(meta, "normalisation")
    norm = Normalisation(centre=rd.vec(nm, "centre", "normalisation"),  # type: ignore[arg-type]
                         scale=rd.num(nm, "scale", "normalisation", positive=True))

    b = rd.obj(meta, "bounds")
    bounds = Bounds(rd.vec(b, "lo", "bounds"), rd.vec(b, "hi", "bounds"))  # type: ignore[arg-type]
    cube = Bounds.of(norm)
    tol = 1e-6 * norm.scale
    for i in range(3):
        if not bounds.lo[i] < bounds.hi[i]:
            raise rd.fail("bounds", f"lo must be below hi on every axis, got lo={list(bounds.lo)} hi={list(bounds.hi)}")
        if bounds.lo[i] < cube.lo[i] - tol or bounds.hi[i] > cube.hi[i] + tol:
            raise rd.fail("bounds", f"{bounds.to_dict()} leaves the normalisation cube {cube.to_dict()}, "
                                    "where the head was never trained")

    tr = rd.obj(meta, "trunk")
    nc = rd.obj(tr, "nerf", "trunk")
    depth = rd.int_(nc, "depth", "trunk.nerf", 1, 64)
    width = rd.int_(nc, "width", "trunk.nerf", 1, 4096)
    pos = rd.int_(nc, "pos_freqs", "trunk.nerf", 0, 32)
    dirf = rd.int_(nc, "dir_freqs", "trunk.nerf", 0, 32)
    skips = rd.get(nc, "skips", "trunk.nerf")
    if not isinstance(skips, list) or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < depth
                                              for s in skips):
        raise rd.fail("trunk.nerf.skips", f"expected a list of layer indices in 0..{depth - 1}, got {skips!r}")
    nerf_config = NerfConfig(depth=depth, width=width, pos_freqs=pos, dir_freqs=dirf, skips=tuple(skips))
    k = rd.int_(tr, "k", "trunk", 1, depth)

    hd = rd.obj(meta, "head")
    rw = rd.int_(hd, "radius_width", "head", 1, 4096)
    ah = rd.get(hd, "add_hidden", "head")
    if not isinstance(ah, list) or not all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 4096 for h in ah):
        raise rd.fail("head.add_hidden", f"expected a list of layer widths in 1..4096, got {ah!r}")
    head_config = HeadConfig(radius_width=rw, add_hidden=tuple(ah))

    rr = rd.obj(meta, "radius_range")
    rn = rd.vec(rr, "normalised", "radius_range", 2)
    rw_ = rd.vec(rr, "world", "radius_range", 2)
    if not 0 < rn[0] < rn[1]:
        raise rd.fail("radius_range.normalised", f"expected 0 < min < max, got {list(rn)}")
    expect = (rn[0] * norm.scale, rn[1] * norm.scale)
    if any(abs(a - e) > 1e-6 * max(1.0, abs(e)) for a, e in zip(rw_, expect)):
        raise rd.fail("radius_range.world", f"{list(rw_)} is not normalised * normalisation.scale = {list(expect)}")
    radius_range = RadiusRange(rn, rw_)  # type: ignore[arg-type]

    ds = rd.obj(meta, "distance")
    method = rd.get(ds, "method", "distance")
    if method not in METHODS:
        raise rd.fail("distance.method", f"expected one of {list(METHODS)}, got {method!r}")
    lc = rd.obj(ds, "logit_calibration", "distance")
    cal = LogitCalibration(radius=rd.num(lc, "radius", "distance.logit_calibration"),
                           scale=rd.num(lc, "scale", "distance.logit_calibration", positive=True),
                           offset=rd.num(lc, "offset", "distance.logit_calibration"))
    if not rw_[0] <= cal.radius <= rw_[1]:
        raise rd.fail("distance.logit_calibration.radius",
                      f"{cal.radius} outside the trained radius range {list(rw_)} (world units)")
    bis = rd.obj(ds, "bisection", "distance")
    steps = rd.int_(bis, "steps", "distance.bisection", 1, MAX_BISECTION_STEPS)
    lip = None
    if "lipschitz" in ds:
        lip = rd.obj(ds, "lipschitz", "distance")
        bound = rd.num(lip, "bound", "distance.lipschitz", positive=True)
        if not 1.0 <= bound <= MAX_LIPSCHITZ:
            raise rd.fail("distance.lipschitz.bound", f"{bound} outside [1, {MAX_LIPSCHITZ}]: a distance's "
                                                      "Lipschitz constant is at least 1")
        clipped = lip.get("clipped", [])
        if not isinstance(clipped, list):
            raise rd.fail("distance.lipschitz.clipped", "expected a list of [tau, bound] pairs")
        for i, row in enumerate(clipped):
            ok = (isinstance(row, list) and len(row) == 2
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in row))
            if not ok or not row[0] > 0 or not 1.0 <= row[1] <= MAX_LIPSCHITZ:
                raise rd.fail(f"distance.lipschitz.clipped[{i}]",
                              f"expected [tau > 0, bound in [1, {MAX_LIPSCHITZ}]], got {row!r}")
    tab = None
    if "table" in ds:
        tab = rd.obj(ds, "table", "distance")
        if tab.get("file") != TABLE_FILE:
            raise rd.fail("distance.table.file", f"expected {TABLE_FILE!r} (the table's fixed name), got {tab.get('file')!r}")
        rd.int_(tab, "resolution", "distance.table", MIN_RESOLUTION, MAX_RESOLUTION)
        margin = rd.num(tab, "margin", "distance.table")
        if not margin >= 0:
            raise rd.fail("distance.table.margin", f"{margin} is negative: the margin is subtracted, never added")
    distance = DistanceSettings(method=method, logit_calibration=cal, bisection_steps=steps, lipschitz=lip,
                                table=tab)

    extras = {}
    for key in ("rmp", "provenance", "metrics"):
        extras[key] = rd.obj(meta, key)
    if extras["rmp"]:  # the defaults every policy request starts from: checked now, not on first use
        try:
            params = RmpParams.from_dict(extras["rmp"])
            if method == "bisection":
                params.check_influence_radius(rw_[1])
        except RmpInputError as e:
            where = (e.field or "params").replace("params", "rmp", 1)
            raise rd.fail(where, str(e)) from None
    return _Meta(name=name, units=units, bounds=bounds, normalisation=norm, nerf_config=nerf_config, k=k,
                 head_config=head_config, radius_range=radius_range, distance=distance, **extras)


def _expected_tensors(net: GeometryNet) -> dict[str, torch.Tensor]:
    return {k: v for k, v in net.state_dict().items() if k != "radius_scale"}


def _build_net(m: _Meta) -> GeometryNet:
    return GeometryNet(m.nerf_config, m.k, m.head_config, radius_scale=1.0 / m.radius_range.world[1])


# --- public API --------------------------------------------------------------------------------

def _skip(entry: Path, why: str, *, quiet: bool = False) -> None:
    """Log an entry of the scenes directory that is not served, with the reason: at info for what
    is plainly no scene (a README, a hidden entry), else at warning (it may have been meant as one)."""
    log.log(logging.INFO if quiet else logging.WARNING, "skipped %s: %s", entry, why)


def list_scenes(scenes_dir: str | Path) -> list[str]:
    """Sorted names of the entries under ``scenes_dir`` that have a scene's name and are a
    directory (or a link to one) holding a scene.json.

    Every other entry is skipped, and logged with the reason (:func:`_skip`): hidden entries and
    plain files (a README) at info; a directory or link with an invalid name, a dangling link, a
    FIFO, socket or device, a directory without scene.json at warning. Whether a link may lead out
    of the scenes directory is :func:`load_scene`'s rule, so that a scene it lists and cannot
    serve stops the start instead of vanishing. Raises SceneError if the directory cannot be read.
    """
    d = Path(scenes_dir)
    if not d.is_dir():
        log.warning("scenes directory %s %s", d, "is not a directory" if d.exists() else "does not exist")
        return []
    try:
        entries = sorted(d.iterdir())
    except OSError as e:
        raise SceneError(f"{d}: the scenes directory cannot be listed ({e.strerror})") from None
    names = []
    for p in entries:
        try:
            link = p.is_symlink()
            st = p.stat()
        except FileNotFoundError:
            _skip(p, f"a symbolic link to {os.readlink(p)}, which does not exist" if link else "gone while listed")
            continue
        except OSError as e:
            _skip(p, f"cannot be read ({e.strerror})")
            continue
        if p.name.startswith("."):
            _skip(p, "hidden", quiet=True)
        elif not stat.S_ISDIR(st.st_mode):
            _skip(p, f"{_kind(st.st_mode)}{' (through a symbolic link)' if link else ''}, not a scene directory",
                  quiet=stat.S_ISREG(st.st_mode) and not link)
        elif not SCENE_NAME_RE.fullmatch(p.name):
            _skip(p, f"not a scene name (scene names match {SCENE_NAME_RE.pattern})")
        elif not (p / SCENE_JSON).exists():
            _skip(p, f"no {SCENE_JSON}")
        else:
            names.append(p.name)
    return names


def load_scene(scenes_dir: str | Path, name: str, *, follow_symlinks: bool = False) -> Scene:
    """Load and validate ``<scenes_dir>/<name>``; every failure is a :class:`SceneError` naming the
    file and the field (or tensor) at fault.

    Nothing is read until it is known to be a regular file inside ``scenes_dir``: a symbolic link
    (of the scene directory or of its files) that leads out of it is refused unless
    ``follow_symlinks`` (``nerfgrad serve --follow-symlinks``), so that a scenes volume cannot
    point the server at files elsewhere on the host. Links that stay inside are followed. The
    weights' names, dtypes and shapes are checked from the safetensors header before any tensor
    is read, so a wrong or oversized file costs no memory."""
    check_scene_name(name)
    root = Path(scenes_dir).resolve()  # the scenes directory may itself be a link (a mounted volume)
    d = Path(scenes_dir) / name
    meta_path, w_path = d / SCENE_JSON, d / WEIGHTS
    if not d.is_dir():
        raise SceneError(f"{d}: missing" if not d.exists() else f"{d}: not a directory")
    for p in (d, meta_path, w_path):
        if p is not d:
            _regular_file(p)
        if not follow_symlinks:
            _inside(root, p)
    size = meta_path.stat().st_size
    if size > MAX_SCENE_JSON_BYTES:
        raise SceneError(f"{meta_path}: {size} bytes, more than a scene.json may hold ({MAX_SCENE_JSON_BYTES})")
    try:
        text = meta_path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(f"{meta_path}: not valid JSON (not UTF-8: {e.reason} at byte {e.start})") from None
    except OSError as e:
        raise SceneError(f"{meta_path}: cannot be read ({e.strerror})") from None
    m = _parse_meta(_loads(text, meta_path), meta_path)
    if m.name != name:
        raise SceneError(f"{meta_path}: field 'name': {m.name!r} does not match its directory {name!r}")

    net = _build_net(m)
    expected = _expected_tensors(net)
    try:
        with safe_open(str(w_path), "pt") as f:
            header = {k: (f.get_slice(k).get_dtype(), list(f.get_slice(k).get_shape())) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise SceneError(f"{w_path}: not a readable safetensors file ({e})") from None
    missing = sorted(set(expected) - set(header))
    unexpected = sorted(set(header) - set(expected))
    if missing or unexpected:
        raise SceneError(f"{w_path}: tensors do not match {meta_path.name} fields 'trunk' and 'head' "
                         f"(missing {missing[:4]}, unexpected {unexpected[:4]})")
    for key, ref in expected.items():
        dtype, shape = header[key]
        if dtype != "F32":
            raise SceneError(f"{w_path}: tensor '{key}': dtype {dtype}, expected F32 (float32)")
        if shape != list(ref.shape):
            raise SceneError(f"{w_path}: tensor '{key}': shape {shape} does not match "
                             f"{meta_path.name} ({list(ref.shape)} from fields 'trunk' and 'head')")
    try:
        with safe_open(str(w_path), "pt") as f:
            tensors = {k: f.get_tensor(k) for k in expected}
    except (SafetensorError, OSError, ValueError) as e:
        raise SceneError(f"{w_path}: not a readable safetensors file ({e})") from None
    for key, t in tensors.items():
        if not torch.isfinite(t).all():
            raise SceneError(f"{w_path}: tensor '{key}': contains NaN or inf")
    net.load_state_dict(tensors, strict=False)  # radius_scale comes from scene.json, checked above
    net.eval().requires_grad_(False)
    table, hashed = None, dict(tensors)
    if m.distance.table is not None:
        table = _load_table(d, root, m, follow_symlinks)
        hashed["distance.table"] = table.values  # the table's answers are the scene's too: in its version
    return Scene(name=m.name, path=d, units=m.units, bounds=m.bounds, normalisation=m.normalisation,
                 nerf_config=m.nerf_config, k=m.k, head_config=m.head_config, radius_range=m.radius_range,
                 distance=m.distance, net=net, rmp=m.rmp, provenance=m.provenance, metrics=m.metrics,
                 version=scene_version(text, hashed), table=table)


def _load_table(d: Path, root: Path, m: Any, follow_symlinks: bool) -> DistanceTable:
    """The scene's distance table (``distance.table`` names it; the file name is fixed): one
    float16 tensor of resolution^3 finite values, checked from the header before it is read."""
    t_path = d / TABLE_FILE
    _regular_file(t_path)
    if not follow_symlinks:
        _inside(root, t_path)
    res = int(m.distance.table["resolution"])
    try:
        with safe_open(str(t_path), "pt") as f:
            keys = list(f.keys())
            if keys != [TABLE_KEY]:
                raise SceneError(f"{t_path}: expected one tensor {TABLE_KEY!r}, found {keys[:4]}")
            sl = f.get_slice(TABLE_KEY)
            if sl.get_dtype() != "F16" or list(sl.get_shape()) != [res] * 3:
                raise SceneError(f"{t_path}: tensor {TABLE_KEY!r} is {sl.get_dtype()} {list(sl.get_shape())}, expected "
                                 f"F16 {[res] * 3} (distance.table.resolution)")
            values = f.get_tensor(TABLE_KEY)
    except (SafetensorError, OSError, ValueError) as e:
        raise SceneError(f"{t_path}: not a readable safetensors file ({e})") from None
    if not torch.isfinite(values).all():
        raise SceneError(f"{t_path}: tensor {TABLE_KEY!r} contains NaN or inf")
    return from_values(values, m.distance.table, m.bounds.lo, m.bounds.hi, floor=m.radius_range.world[0])


def scene_version(scene_json: str, tensors: Mapping[str, torch.Tensor]) -> str:
    """The version of a scene: SHA-256 over scene.json's text and every tensor (name, shape, bytes),
    in name order. Computed from what was loaded, so it cannot disagree with what is served."""
    h = hashlib.sha256(scene_json.encode("utf-8"))
    for key in sorted(tensors):
        t = tensors[key].detach().to(torch.float32).contiguous()
        h.update(f"\0{key}{list(t.shape)}\0".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:VERSION_DIGITS]


def update_scene_json(scenes_dir: str | Path, name: str, change: Callable[[dict], None]) -> Path:
    """Apply ``change`` to a written scene's scene.json (a measurement added after the scene was
    written), validate the result with the loader's parser, and replace the file atomically."""
    check_scene_name(name)
    path = Path(scenes_dir) / name / SCENE_JSON
    meta = _loads(path.read_text(encoding="utf-8"), path)
    change(meta)
    meta = _loads(json.dumps(meta), path)
    _parse_meta(meta, path)
    _atomic(path, lambda p: Path(p).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8"))
    return path


def write_scene(scenes_dir: str | Path, name: str, net: GeometryNet, train_config: HeadTrainConfig,
                normalisation: Normalisation, distance: DistanceSettings, *,
                rmp: Mapping[str, Any] | None = None, provenance: Mapping[str, Any] | None = None,
                metrics: Mapping[str, Any] | None = None, units: str = "scene units",
                bounds: Bounds | None = None) -> Path:
    """Write ``<scenes_dir>/<name>/`` for a trained GeometryNet; the one writer every producer uses.

    ``train_config`` gives the attachment depth, head architecture and the trained (normalised)
    radius range; they are checked against ``net`` so a scene cannot claim what its weights are
    not. ``bounds`` defaults to the normalisation cube (the region the head was trained on).
    ``rmp`` holds the scene's default motion-policy parameters (may be empty), ``provenance``
    where it came from (the head-training config is added under ``head_training``), ``metrics``
    its evaluation. The metadata is validated by the loader's own parser before anything is
    written, and both files are replaced atomically. Returns the scene directory.
    """
    check_scene_name(name)
    if net.trunk.k != train_config.k:
        raise SceneError(f"net has attachment depth k={net.trunk.k}, train_config says k={train_config.k}")
    if net.head.config != train_config.head:
        raise SceneError(f"net head {net.head.config} differs from train_config.head {train_config.head}")
    norm = Normalisation(centre=tuple(float(c) for c in normalisation.centre),  # type: ignore[arg-type]
                         scale=float(normalisation.scale))
    rr = RadiusRange.of(norm, train_config)
    want_scale = 1.0 / rr.world[1]
    if abs(float(net.radius_scale) - want_scale) > 1e-5 * want_scale:
        raise SceneError(f"net.radius_scale {float(net.radius_scale)} != 1 / (normalisation.scale * r_max) "
                         f"= {want_scale}: the net was built for another normalisation or radius range")
    prov = {"written_by": f"nerfgrad {__version__}", "head_training": train_config.to_dict(), **dict(provenance or {})}
    meta = {
        "format_version": FORMAT_VERSION,
        "name": name,
        "units": units,
        "bounds": (bounds or Bounds.of(norm)).to_dict(),
        "normalisation": {"centre": list(norm.centre), "scale": norm.scale},
        "trunk": {"nerf": net.trunk.nerf_config.to_dict(), "k": net.trunk.k},
        "head": net.head.config.to_dict(),
        "radius_range": rr.to_dict(),
        "distance": distance.to_dict(),
        "rmp": dict(rmp or {}),
        "provenance": prov,
        "metrics": dict(metrics or {}),
    }
    out = Path(scenes_dir) / name
    meta = _loads(json.dumps(meta), out / SCENE_JSON)  # exactly what will be read back (tuples -> lists)
    _parse_meta(meta, out / SCENE_JSON)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to(torch.float32).contiguous().clone() for k, v in _expected_tensors(net).items()}
    _atomic(out / WEIGHTS, lambda p: save_file(tensors, p, metadata={"format": "nerfgrad-geometry",
                                                                     "format_version": str(FORMAT_VERSION)}))
    _atomic(out / SCENE_JSON, lambda p: Path(p).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8"))
    return out


def _atomic(target: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; scenes are read by whoever serves them
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
