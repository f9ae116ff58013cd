"""`nerfgrad build NAME --data DIR`: images in, a served scene and its report out, in one command.

    data -> budget -> nerf -> nerf eval (test PSNR) -> bake -> ground truth -> head -> calibration
         -> evaluation -> scene.json -> planning smoke test -> report -> install

Each stage is an existing piece: :func:`~nerfgrad.pipeline.nerf.datasets.read_dataset` (any layout it
reads), :func:`~nerfgrad.pipeline.nerf.train.train` (the vanilla NeRF trainer),
:func:`~nerfgrad.pipeline.nerf.evaluate.evaluate`, :func:`~nerfgrad.pipeline.stages.run_bake` (bake to
scene.json, with the research extras off unless ``--study``) and ``nerfgrad eval-planning``.

Why a work dir and an install step: the server loads every directory under the scenes dir, so
nothing is written there until the scene is complete. Everything is built under ``--work``
(``runs/build-NAME/`` by default); at the end the finished scene is copied next to its place under
a dot-name (which the loader skips) and renamed into place, and an old scene of that name is
renamed away only then. A failed or interrupted build leaves the scenes dir as it was.

Why a ledger: ``--resume`` skips every stage whose record in ``<work>/ledger.json`` carries the same
key, a hash of the inputs that matter to it (the data's JSON files, the flags of that stage) and
of the previous stage's key, so a changed input reruns its stage and everything after it.

``--budget-min M``: the NeRF trainer runs ``PROBE_STEPS`` steps in a throwaway run dir first; the
measured seconds per step give the steps that fit ``NERF_SHARE`` of the budget (never more than
``--steps``). The bake resolution and head epochs are not scaled (set ``--bake-res`` and
``--head-epochs``); the later stages take a fixed, small share on the default settings.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from tqdm import tqdm

from nerfgrad.pipeline import REPORTS_DIR
from nerfgrad.settings import ConfigError, check, group, setting

#: the build's stages in order; the run_bake sub-stages ("bake" .. "scene.json") are timed by its hook
STAGES = ("data", "budget", "nerf", "nerf eval", "bake", "ground truth", "head", "calibration", "evaluation",
          "scene.json", "planning", "table", "self-check", "report", "install")
LEDGER = "ledger.json"
PROBE_STEPS = 10
NERF_SHARE = 0.6  # of --budget-min: the rest is the bake, the head, the evaluation and the planning check
#: NeRF steps by --model when --steps is not given (the grid figure: docs/training.md, "The grid NeRF")
DEFAULT_STEPS = {"grid": 1000, "mlp": 4000}
#: the served trunk's encoding low-pass when no study chooses it: the Lego study's choice (0.12 world
#: units on a half-box of 1.5), scaled by the scene's half-box
LEGO_SIGMA_PER_HALF_BOX = 0.12 / 1.5
SERVED_K = 1  # the attachment depth the Lego study chose
#: no alpha, no masks to choose the density threshold from: it is chosen where the training rays'
#: accumulated opacity crosses 1/2, checked by the capture's sparse points
#: (:func:`nerfgrad.pipeline.bake.surface_threshold`), unless --threshold is given
SURFACE_RULE = "rendered surface (opacity 1/2), checked by the sparse points"


def log(msg: str) -> None:
    tqdm.write(f"[build] {msg}")


def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def data_fingerprint(root: Path) -> dict:
    """The data's JSON files, hashed: a changed pose or frame list is a changed input (images are
    named by those files; their bytes are not hashed, which keeps a resume instant)."""
    files = [root] if root.is_file() else sorted(root.glob("transforms*.json"))
    return {str(p.name): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


@dataclass
class Ledger:
    """Finished stages, each with its key and what it produced; rewritten after every stage."""

    path: Path
    stages: dict[str, dict] = field(default_factory=dict)

    @staticmethod
    def open(path: Path) -> "Ledger":
        stages = json.loads(path.read_text())["stages"] if path.is_file() else {}
        return Ledger(path, stages)

    def done(self, stage: str, key: str) -> dict | None:
        rec = self.stages.get(stage)
        return rec if rec is not None and rec["key"] == key else None

    def finish(self, stage: str, key: str, wall_s: float, result: dict) -> None:
        self.stages[stage] = {"key": key, "wall_s": round(wall_s, 1), "result": result}
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"stages": self.stages}, indent=2) + "\n")
        tmp.replace(self.path)


class Build:
    """Runs the stages in order, skipping (with --resume) those the ledger has under the same key."""

    def __init__(self, ledger: Ledger, resume: bool, stop_after: str | None) -> None:
        self.ledger, self.resume, self.stop_after = ledger, resume, stop_after
        self.key = ""  # the key chain: each stage's key includes the previous one's
        self.times: dict[str, float] = {}
        self.skipped: list[str] = []
        self.bar = tqdm(total=len(STAGES), desc="build", unit="stage", ncols=100, position=0)

    def next_key(self, name: str, inputs: dict, previous: str | None = None) -> str:
        return _sha({"previous": self.key if previous is None else previous, "stage": name, "inputs": inputs})

    def all_done(self, names: tuple[str, ...], inputs: dict) -> bool:
        """Whether --resume would skip every one of ``names`` (run in order on the same inputs)."""
        key = self.key
        for n in names:
            key = self.next_key(n, inputs, key)
            if not (self.resume and self.ledger.done(n, key)):
                return False
        return True

    def stage(self, name: str, inputs: dict, fn: Callable[[], dict]) -> dict:
        self.key = self.next_key(name, inputs)
        rec = self.ledger.done(name, self.key) if self.resume else None
        if rec is not None:
            log(f"stage {name}: done in an earlier run (ledger key {self.key}), skipped")
            self.skipped.append(name)
            self.times[name] = rec["wall_s"]  # the earlier run's time: the summary says which were resumed
            result = rec["result"]
        else:
            self.bar.set_description(f"build: {name}")
            log(f"stage {name} ...")
            t = time.time()
            result = fn()
            self.times[name] = round(time.time() - t, 1)
            self.ledger.finish(name, self.key, self.times[name], result)
        self.bar.update(1)
        if self.stop_after == name:
            self.bar.close()
            log(f"stopped after stage {name} (--stop-after); `--resume` continues from here")
            raise SystemExit(0)
        return result


def _bake_config(a: "BuildConfig", box: dict):
    """The served head only (no study) unless --study. The bake grid spans the data's box (what
    the NeRF modelled), and that box is the scene's served bounds; everything beyond it is an
    obstacle to the ground truth and to the server (docs/decisions/0017-outside-the-box-is-occupied.md).
    The cube around the box, once the bake's box, served its margin as free (issue 38)."""
    from nerfgrad.pipeline.stages import PipelineConfig

    lo = tuple(float(v) for v in box["lo"])
    hi = tuple(float(v) for v in box["hi"])
    half = 0.5 * max(h - l for l, h in zip(lo, hi))  # the head's normalisation: the cube around the box
    cfg = PipelineConfig.quick() if a.quick else PipelineConfig.full()
    cfg = replace(cfg.with_threads(a.threads, 1), bake=replace(cfg.bake, res=a.head.bake_res, lo=lo, hi=hi, threads=a.threads,
                                                                   device=a.device))
    if a.head.head_epochs:
        cfg = replace(cfg, served=replace(cfg.served, epochs=a.head.head_epochs), baseline_epochs=a.head.head_epochs)
    if a.head.head_slope_penalty:
        cfg = replace(cfg, served=replace(cfg.served, slope_penalty=a.head.head_slope_penalty))
    cfg = replace(cfg, iou_resolution=a.nerf.resolution,  # the masks at the training images' width
                  unseen_occupied=a.unseen == "occupied")
    if not a.study:
        cfg = replace(cfg, sigma=round(LEGO_SIGMA_PER_HALF_BOX * half, 6), k=SERVED_K, control=False,
                      paper_heads=False, mse_baseline=False, study_ks=(), sigma_sweep=(), study_at_served_sigma=False)
    return cfg


def _build_report(name: str, summary: dict, path: Path) -> None:
    """NAME.md of a build without --study: what was built from what, and how well it does."""
    s, d = summary["metrics"], summary["data"]
    lines = [f"# {name}: built by `nerfgrad build`", "", *self_check_rows(summary.get("self_check")),
             f"Command: `{summary['command']}`. Units: the data's world units; the scene box is "
             f"{d['box']['lo']} .. {d['box']['hi']} ({d['box'].get('source', 'the data')}).", "",
             f"Data: {d['format']}, {d['train_views']} training views at {d['hw'][1]}x{d['hw'][0]}, "
             f"alpha: {'yes' if d['has_alpha'] else 'no'}. Background: {d['background']}", "",
             "| quantity | value |", "|---|---|",
             f"| NeRF steps | {summary['nerf_steps']} |",
             f"| test PSNR (dB) | {_fmt(s['test_psnr_db'])} |",
             *served_rows(s), "", *stage_rows(summary), "",
             "The research extras (attachment study, sigma sweep, MSE baseline) were not run; "
             "`nerfgrad build --study` runs them and writes the full report.", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


def self_check_rows(check: dict | None) -> list[str]:
    """The report's lead: the self-check against the capture's own sparse points (nerfgrad
    eval-capture), what a user reads before trusting the map; nothing where the data has none."""
    if not check:
        return []
    f = check["figures"]
    verdict = "passes" if not check["failures"] else "FAILS: " + "; ".join(check["failures"])
    return ["Self-check against the capture (its COLMAP points and sight lines; "
            f"[the full check]({Path(check['report']).name})): **{verdict}**", "",
            "| self-check | value | gate |", "|---|---|---|",
            f"| lower bound on the false-free rate | {_pct(f['lower_bound_false_free'])} | at most 1% |",
            f"| sight-line samples served as free (carved) | {_pct(f['carved_share'])} | at least 90% |", ""]


def _pct(v: Any) -> str:
    return f"{v:.2%}" if isinstance(v, float) else str(v)


def served_rows(s: dict) -> list[str]:
    """The build report's rows on the served scene (a build from images and from a splat alike)."""
    tab = s.get("table")
    return [f"| held-out accuracy of the served head | {_fmt(s['held_out_accuracy'])} |",
            f"| distance MAE, normalised, random points ({s['distance_method']}) | {_fmt(s['distance_mae_norm'])} |",
            f"| median gradient cosine near obstacles | {_fmt(s['gradient_cosine_median'])} |",
            f"| planning smoke test: reached / collisions | {s['planning']} |",
            "| distance table (method 'table'): nodes per axis, margin, false frees against the head | "
            + (f"{tab['resolution']}, {_fmt(tab['margin'])}, {_fmt(tab['false_free_vs_head'])} |" if tab else "none |")]


def stage_rows(summary: dict) -> list[str]:
    """The build report's time per stage."""
    return ["Time per stage (s; a resumed stage shows the earlier run's time):", "",
            "| stage | s | |", "|---|---|---|",
            *[f"| {k} | {v} | {'resumed' if k in summary['skipped'] else ''} |" for k, v in summary["times_s"].items()]]


def _fmt(v: Any) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def install(staged: Path, scenes_dir: Path, name: str) -> Path:
    """Put the finished scene at scenes_dir/name: copy it beside its place under a dot-name the scene
    loader skips, then rename; an existing scene is renamed away only after the new one is complete."""
    scenes_dir.mkdir(parents=True, exist_ok=True)
    dest, tmp, old = scenes_dir / name, scenes_dir / f".{name}.new-{os.getpid()}", scenes_dir / f".{name}.old-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(staged, tmp)
    if dest.exists():
        dest.rename(old)
    tmp.rename(dest)
    shutil.rmtree(old, ignore_errors=True)
    return dest


@dataclass(kw_only=True)
class BuildNerf:
    """The NeRF flags of ``nerfgrad build`` (their meaning: ``nerfgrad nerf train``'s TrainConfig)."""

    model: str = setting("grid", choices=("grid", "mlp"),
                         help="the NeRF: grid (voxel tables, fast) or mlp (the vanilla NeRF, the paper's)")
    steps: int | None = setting(None, default_text=f"{DEFAULT_STEPS['grid']} grid, {DEFAULT_STEPS['mlp']} mlp",
                                help="NeRF steps")
    resolution: int = setting(100, metavar="PX", help="training image width")
    batch_rays: int = setting(4096, help="rays per step")
    width: int = setting(128, metavar="WIDTH", help="mlp: NeRF MLP width")
    density_res: int = setting(160, help="grid: density table cells per axis")
    feature_res: int = setting(80, help="grid: colour-feature table cells per axis")
    samples: int | None = setting(None, metavar="SAMPLES", default_text="256 grid, 128 mlp", help="samples per ray")
    density_init: float = setting(1.0, metavar="SIGMA",
                                  help="grid: density per world unit everywhere at the start; an inside-out capture "
                                       "wants far less, or its rays learn from the fog in front of each camera")
    lambertian: bool = setting(False, switch=True,
                               help="grid: colour from position alone, not the view direction (for scenes without "
                                    "shine, and inside-out captures, where view-dependent colour lets haze near each "
                                    "camera paint its view)")
    near: float | None = setting(None, metavar="D", default_text="the data's rule",
                                 help="no ray is sampled nearer its camera than D world units; an inside-out "
                                      "capture wants about its cameras' least clearance")
    density_res_start: int | None = setting(None, default_text="full size from the start",
                                            help="grid: coarse to fine, both tables start at N cells per axis and "
                                                 "grow to full size by half the steps")
    init: str = setting("fog", choices=("fog", "stereo"),
                        help="grid: the density table's start: fog everywhere, or stereo, a plane-sweep stereo guess "
                             "from the training views (an inside-out capture needs it)")
    depth_prior: float = setting(0.0, metavar="W",
                                 help="grid with --init stereo: weight of the loss that holds each ray's weight near "
                                      "its trusted stereo depth, so that surfaces stay where the stereo start put "
                                      "them (0: off)")
    free_space: float = setting(0.1, min=0.0, max=10.0, metavar="W",
                                help="grid, data with a COLMAP sparse model: weight of the loss that clears the "
                                     "capture's sight lines (camera to each point it saw) inside the box, from all "
                                     "but the held-out fifth of the points the self-check judges by (0: off)")
    outer: str = setting("auto", choices=("auto", "on", "off"),
                         help="grid: an outer volume learns what the cameras see beyond the box (never baked or "
                              "served), so that it is not painted onto matter inside the box; auto: on without alpha")
    grid_res: int = setting(128, help="occupancy grid cells per axis")
    eval_views: int = setting(200, help="test views for the PSNR")

    def __post_init__(self) -> None:
        check(self)


@dataclass(kw_only=True)
class BuildHead:
    """The bake and head flags of ``nerfgrad build``."""

    bake_res: int = setting(256, help="bake cells per axis")
    head_epochs: int | None = setting(None, default_text="300; quick 20", help="served head epochs")
    head_slope_penalty: float = setting(0.0, min=0.0, max=100.0, metavar="W",
                                        help="served head: weight of a penalty on the distance's slope above 1, which "
                                             "a client cache's Lipschitz bound rests on "
                                             "(HeadTrainConfig.slope_penalty; 0: off)")
    planning_pairs: int = setting(8, help="smoke-test start/goal pairs")
    table_res: int = setting(128, min=0, max=512, metavar="N",
                             help="the scene's distance table, N^3 nodes (the accelerated path of method 'table' "
                                  "and the box query: 4 N^3 bytes served; 0: none, or 2 to 512)")

    def __post_init__(self) -> None:
        if self.table_res == 1:
            raise ConfigError("table_res", "a distance table has at least 2 nodes per axis (0: none)")
        check(self)


#: a splat build's unseen rule marches at most this many of the cameras beside the PLY
#: (:meth:`nerfgrad.pipeline.splat.Cameras.spread`; ``--unseen-cameras``): each costs about 0.4 s at a
#: 256^3 bake on the 2-core machine after a one-off 7 s (``bench.unseen_march``: the leap over empty
#: space and the frustum's bricks), and a cell any of them sees is seen; one the dropped ones alone
#: saw stays occupied (conservative). 400 covers the captures nerfstudio and the Inria code write
#: (100 to 300 frames) whole; 48 left the room splat's failed plans starting where only others saw
UNSEEN_CAMERAS = 400


@dataclass(kw_only=True)
class BuildSplat:
    """The splat flags of ``nerfgrad build`` (``--splat`` instead of ``--data``)."""

    splat: str | None = setting(None, metavar="FILE.ply", none="", default_text="none: build from --data",
                                help="a 3D Gaussian Splatting PLY (the Inria layout: x y z, opacity, scale_0..2, "
                                     "rot_0..3) to build the scene from instead of images")
    dataparser_transforms: str | None = setting(None, metavar="FILE", none="", default_text="the PLY's own frame",
                                                help="nerfstudio's dataparser_transforms.json: serve the splat (or, "
                                                     "with --data, poses in nerfstudio's training frame) in the "
                                                     "capture's frame and units, not the training frame")
    cameras: str | None = setting(None, metavar="FILE", none="",
                                  default_text="transforms.json, transforms_train.json or cameras.json beside the PLY",
                                  help="the capture's cameras (for the unseen rule), in the frame the scene is served in")
    opacity_floor: float = setting(0.1, min=0.0, max=1.0, metavar="ALPHA",
                                   help="Gaussians fainter than this are dropped (floaters)")
    size_cap: float = setting(0.02, min=1e-4, max=1.0, metavar="SHARE",
                              help="Gaussians whose largest standard deviation exceeds this share of the box's "
                                   "longest edge are dropped (background)")
    unseen_cameras: int = setting(UNSEEN_CAMERAS, min=1, max=100_000, metavar="N",
                                  help="the unseen rule marches at most N of the cameras, evenly spaced through "
                                       "the file (each costs about 0.4 s at 256^3; space only the others saw stays "
                                       "occupied)")

    def __post_init__(self) -> None:
        check(self)

    def rules(self) -> "SplatRules":
        from nerfgrad.pipeline.splat import SplatRules

        return SplatRules(opacity_floor=self.opacity_floor, size_cap=self.size_cap)


@dataclass(kw_only=True)
class BuildConfig:
    """Everything ``nerfgrad build NAME --data DIR`` (or ``--splat FILE``) is told; each field is one of its flags."""

    name: str = setting(positional=True, help="scene name (letters, digits, - and _)")
    data: str | None = setting(None, metavar="DIR", none="", default_text="none: give --data or --splat",
                               help="NeRF-synthetic folder (transforms_{train,val,test}.json) or nerfstudio / "
                                    "Instant-NGP transforms.json (or its folder)")
    out: str = setting("scenes", metavar="SCENES_DIR", help="scenes dir to install into")
    report: str = setting(REPORTS_DIR, metavar="DIR", help="where NAME.md goes")
    work: str | None = setting(None, metavar="DIR", none="", default_text="runs/build-NAME", help="work dir")
    resume: bool = setting(False, switch=True, help="skip the stages the work dir's ledger has finished")
    stop_after: str | None = setting(None, choices=STAGES[:-1], metavar="STAGE", default_text="the last",
                                     help=f"stop after this stage (one of: {', '.join(STAGES[:-1])}); --resume goes on")
    budget_min: float | None = setting(None, metavar="M", default_text="--steps",
                                       help=f"fit the NeRF steps to {NERF_SHARE * 100:.0f}% of M minutes, from a "
                                            f"{PROBE_STEPS}-step timing")
    study: bool = setting(False, switch=True, help="also run the research extras (attachment study, sigma sweep, "
                                                   "MSE baseline, sigma-0 twins)")
    quick: bool = setting(False, switch=True, help="the bake's smoke sizes: short heads, fewer evaluation points")
    box: str | None = setting(None, metavar="H|x0,y0,z0,x1,y1,z1", none="", default_text="the data's",
                              help="scene box")
    unseen: str = setting("occupied", choices=("occupied", "free"),
                          help="cells of the box no training camera saw: 'occupied' (the distance never claims "
                               "clearance nobody measured, behind walls, inside hollow shells, outside every view) "
                               "or 'free' (the NeRF's density as it is)")
    scale: float | None = setting(None, metavar="S", default_text="none: the poses' units",
                                  help="metres per world unit of the poses: the scene is built and served in metres "
                                       "(docs/training.md, 'The served frame')")
    scale_from: str | None = setting(None, metavar="A,B,D", none="", default_text="none",
                                     help="the scale from two things D metres apart: two cameras by their images' "
                                          "stems (frame_00012,frame_00080,1.5) or two points in the poses' frame "
                                          "(x,y,z,x,y,z,D); instead of --scale")
    up: str | None = setting(None, metavar="cameras|x,y,z", none="", default_text="none: the poses' frame as it is",
                             help="the up direction, turned onto +z so the floor is level: 'cameras' (their mean up "
                                  "vector) or a vector in the poses' frame")
    threshold: float | None = setting(None, metavar="SIGMA",
                                      default_text="chosen on the masks; without alpha, where the training rays' "
                                                   "opacity crosses 1/2, checked by the sparse points",
                                      help="fix the density threshold")
    accept_unsafe: bool = setting(False, switch=True,
                                  help="install the scene even when its self-check against the capture's sparse "
                                       "points fails (nerfgrad eval-capture: false-free lower bound over 1% or "
                                       "under 90% of sight lines carved)")
    threads: int = setting(2, help="torch threads")
    device: str = setting("cpu", metavar="cpu|cuda",
                          help="train the NeRF and bake on this device: cpu (the one tested) or cuda")
    nerf: BuildNerf = group(BuildNerf, title="NeRF (see nerfgrad nerf train)")
    head: BuildHead = group(BuildHead, title="bake and head")
    splats: BuildSplat = group(BuildSplat, title="from a 3D Gaussian Splatting PLY (instead of --data; docs/splats.md)")

    def __post_init__(self) -> None:
        check(self)


#: The planning smoke test a build runs on its staged scene: (name, scenes_dir, bake_work, pairs,
#: threads, out_dir) -> the summary {"success_rate", "collisions", "pairs"}, raising on failure. The
#: pipeline never imports the evaluation; the command layer (nerfgrad.commands.build) passes it in.
PlanningCheck = Callable[[str, Path, Path, int, int, Path], dict]
#: The self-check a build runs where its data has a COLMAP sparse model (nerfgrad eval-capture):
#: (name, scenes_dir, data, threads, out_dir, dry) -> {"figures": ..., "failures": [lines], "report":
#: path}, or None where the data has no sparse model; with dry=True it only reads the capture, raising
#: ValueError (one line) for a bad one, so the build refuses it before anything is written, and
#: returns {"points": (P, 3) kept sparse points in the data's frame}.
CaptureCheck = Callable[[str, Path, Path, int, Path, bool], dict | None]


def _train_config(cfg: BuildConfig, data: Path, work: Path):
    """The NeRF trainer's config of a build; exits 2 naming the flag where TrainConfig refuses a value
    (the NeRF flags' bounds are TrainConfig's, the ones `nerf train` checks), before anything is written."""
    from nerfgrad.pipeline.nerf.train import TrainConfig
    from nerfgrad.settings import ConfigError

    n = cfg.nerf
    steps = DEFAULT_STEPS[n.model] if n.steps is None else n.steps
    tcfg = TrainConfig(data=str(data), run_dir=str(work / "nerf-run"), resolution=n.resolution, steps=steps,
                       model=n.model, density_res=n.density_res, feature_res=n.feature_res,
                       view_dependent=not n.lambertian, density_init=n.density_init, near=n.near,
                       density_res_start=n.density_res_start, init=n.init, depth_prior=n.depth_prior, free_space=n.free_space,
                       batch_rays=n.batch_rays, width=n.width, samples=n.samples, grid_res=n.grid_res, outer=n.outer,
                       box=cfg.box, threads=cfg.threads, checkpoint_every_s=60.0, device=cfg.device)
    # the floor-scene finding: refining the occupancy grid early is what keeps a step fast
    tcfg = replace(tcfg, grid_update_start=min(300, max(1, steps // 4)), grid_update_every=min(500, max(1, steps // 4)))
    try:
        tcfg.check()
    except ConfigError as e:
        print(f"nerfgrad build: --{e.field.replace('_', '-')}: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return tcfg


class BuildRun:
    """One ``nerfgrad build``: the stages in order, each a method, sharing the work dir, the ledger
    and the summary the report and the install step read."""

    prog = "nerfgrad build"
    capture: CaptureCheck | None = None  # the self-check the command layer gave (run_build sets it)

    def __init__(self, cfg: BuildConfig, name: str, argv: list[str], planning: PlanningCheck | None) -> None:
        self.cfg, self.name, self.argv, self.planning = cfg, name, argv, planning
        self.data = Path(cfg.data).resolve()
        self.work = Path(cfg.work or f"runs/build-{name}")
        self.tcfg = _train_config(cfg, self.data, self.work)
        self.nerf_dir = self.work / "nerf"
        self.bake_work, self.staged = self.work / "bake", self.work / "scene" / name

    def open_work(self) -> bool:
        """A fresh build clears only a previous build's work dir; False: the dir is something else."""
        if self.work.exists() and not self.cfg.resume:
            if any(self.work.iterdir()) and not (self.work / LEDGER).is_file():
                print(f"nerfgrad build: --work {self.work} exists and is not a build's work dir; choose another",
                      file=sys.stderr)
                return False
            shutil.rmtree(self.work)
        self.work.mkdir(parents=True, exist_ok=True)
        self.b = Build(Ledger.open(self.work / LEDGER), self.cfg.resume, self.cfg.stop_after)
        return True

    def read_data(self) -> dict:
        """The data stage; on bad data (exit 2) a work dir with nothing worth keeping is removed."""
        from nerfgrad.pipeline.nerf.datasets import exit_on_dataset_error, read_dataset

        from nerfgrad.pipeline.nerf.served_frame import served_frame, write_served_data

        res, box = self.cfg.nerf.resolution, self.cfg.box
        frame_flags = {"scale": self.cfg.scale, "up": self.cfg.up, "dataparser": self.cfg.splats.dataparser_transforms,
                       "scale_between": self.cfg.scale_from}
        source, framed = self.data, self.work / "data"

        def data_stage() -> dict:
            with exit_on_dataset_error(self.prog):  # bad data: one line naming the file and field, exit 2
                frame = served_frame(source, **frame_flags)
                data = source
                if frame.changed:  # the poses in the served frame, once, before anything reads them
                    shutil.rmtree(framed, ignore_errors=True)
                    data = write_served_data(source, frame, framed)
                ds = read_dataset(data, res, ("train",), box=box)
            sm = ds.summary()
            return {"format": sm["flavour"], "box": sm["box"], "has_alpha": ds.has_alpha,
                    "background": self.background_text(ds.has_alpha), "train_views": len(ds.train.names), "hw": list(ds.train.hw),
                    "notes": list(ds.notes), "frame": frame.to_dict(), "units": frame.units_line(),
                    "served_data": str(data)}

        try:
            d = self.b.stage("data", {"data": str(self.data), "json": data_fingerprint(self.data),
                                      "resolution": res, "box": box, **({"frame": frame_flags} if any(
                                          v is not None for v in frame_flags.values()) else {})}, data_stage)
        except SystemExit:
            self.b.bar.close()
            if not any(self.work.glob("*.json")) or not self.b.ledger.stages:
                shutil.rmtree(self.work, ignore_errors=True)  # nothing of this build is worth keeping
            raise
        if "served_data" in d:  # every later reader of the data reads it in the served frame
            self.data = Path(d["served_data"])
            self.tcfg = replace(self.tcfg, data=str(self.data))
        return d

    def stamp_frame(self, d: dict) -> None:
        """The served frame and unit into the staged scene.json: ``units`` (shown by GET /scenes)
        and ``provenance.frame`` (the similarity from the data's poses, how it was levelled)."""
        if "frame" not in d:
            return
        from nerfgrad.scene import update_scene_json

        def change(meta: dict) -> None:
            meta["units"] = d["units"]
            meta["provenance"]["frame"] = d["frame"]
        update_scene_json(self.staged.parent, self.name, change)

    def background_text(self, has_alpha: bool) -> str:
        """How the NeRF stage handles the background: the data's rule and the trainer's ``--outer``."""
        from nerfgrad.pipeline.nerf.datasets import background_plan

        return background_plan(has_alpha, self.tcfg.background, outer=self.tcfg.outer_on(has_alpha)).text

    def nerf_key(self) -> dict:
        """The NeRF settings that make a trained NeRF this build's (the ledger key of budget and nerf)."""
        key_cfg = {k: v for k, v in asdict(self.tcfg).items()
                   if k not in ("run_dir", "threads", "checkpoint_every_s", "device")}
        for k, default in (("view_dependent", True), ("density_init", 1.0), ("near", None),
                           ("density_res_start", None), ("init", "fog"), ("depth_prior", 0.0)):
            if key_cfg.get(k) == default:  # newer settings at their defaults: a work dir from before they
                del key_cfg[k]  # existed resumes rather than retrains
        from nerfgrad.evidence import find_sparse

        root = self.data if self.data.is_dir() else self.data.parent
        if find_sparse(root) is None or key_cfg.get("model") != "grid":
            del key_cfg["free_space"]  # no sight lines to train on: the setting changes nothing
        return key_cfg

    def budget(self, key_cfg: dict) -> None:
        """The budget stage: the NeRF steps that fit --budget-min, from a short timed probe run."""
        from nerfgrad.pipeline.nerf.train import train

        tcfg, budget_min, work = self.tcfg, self.cfg.budget_min, self.work

        def budget_stage() -> dict:
            if budget_min is None:
                return {"steps": tcfg.steps, "rule": "--steps (no --budget-min)"}
            probe = replace(tcfg, run_dir=str(work / "nerf-probe"), steps=PROBE_STEPS, checkpoint_every_s=1e9,
                            init="fog")  # a step costs the same from any start; the sweep is not a step
            per_step = train(probe)["wall_s"] / PROBE_STEPS
            shutil.rmtree(work / "nerf-probe", ignore_errors=True)
            steps = max(PROBE_STEPS, min(tcfg.steps, int(NERF_SHARE * budget_min * 60 / max(per_step, 1e-6))))
            rule = (f"{per_step:.3f} s a step over {PROBE_STEPS} steps: {steps} steps fit {NERF_SHARE:.0%} of "
                    f"{budget_min:g} min (at most --steps {tcfg.steps})")
            log(f"budget: {rule}")
            return {"steps": steps, "per_step_s": per_step, "rule": rule}

        bud = self.b.stage("budget", {"budget_min": budget_min, **key_cfg}, budget_stage)
        self.tcfg = replace(tcfg, steps=int(bud["steps"]))
        key_cfg["steps"] = self.tcfg.steps

    def train_nerf(self, key_cfg: dict) -> None:
        """The nerf stage: the trainer resumes from its checkpoint, right after an interruption, wrong
        after a changed input (then its run dir is cleared first)."""
        from nerfgrad.pipeline.nerf.train import train

        tcfg, nerf_dir = self.tcfg, self.nerf_dir

        def nerf_stage() -> dict:
            run, mark = Path(tcfg.run_dir), Path(tcfg.run_dir) / "build-key.json"
            if run.exists() and (not mark.is_file() or json.loads(mark.read_text()) != key_cfg):
                shutil.rmtree(run)
            run.mkdir(parents=True, exist_ok=True)
            mark.write_text(json.dumps(key_cfg) + "\n")
            return train(tcfg, export_dir=str(nerf_dir))

        self.b.stage("nerf", key_cfg, nerf_stage)

    def eval_nerf(self) -> dict:
        """The nerf eval stage: the test PSNR, or None for a data set without test views."""
        views, res, threads, nerf_dir, data = (self.cfg.nerf.eval_views, self.cfg.nerf.resolution, self.cfg.threads,
                                               self.nerf_dir, self.data)

        def eval_stage() -> dict:
            from nerfgrad.pipeline.nerf.evaluate import evaluate

            try:
                r = evaluate(nerf_dir, data, views, res, threads=threads)
            except Exception as e:  # noqa: BLE001 - a data set without test views has no PSNR; the build goes on
                log(f"no test PSNR: {e}")
                return {"psnr_db": None}
            return {"psnr_db": r["psnr_db"], "views": r["views"]}

        return self.b.stage("nerf eval", {"views": views}, eval_stage)

    def bake(self, d: dict) -> dict:
        """run_bake's stages (bake .. scene.json) on the trained NeRF; its metrics.json."""
        cfg = _bake_config(self.cfg, d["box"])
        threshold = self.cfg.threshold  # None: chosen on the masks, or without them on the rendered surface
        sub = ("bake", "ground truth", "head", "calibration", "evaluation", "scene.json")
        serve_inputs = {"cfg": cfg.to_dict(), "threshold": threshold}
        if threshold is None and not d["has_alpha"]:
            serve_inputs["threshold_rule"] = SURFACE_RULE
            self.sparse_points()
        if self.b.all_done(sub, {"serve": serve_inputs}):
            for s in sub:  # the whole bake was finished: skip its stages as one
                self.b.stage(s, {"serve": serve_inputs}, lambda: {})
            return json.loads((self.bake_work / "metrics.json").read_text())
        return _run_bake_stages(self.b, sub, serve_inputs, self.name, self.nerf_dir, self.staged, self.bake_work,
                                cfg, self.data, threshold, self.argv)

    def sparse_points(self) -> None:
        """The capture's sparse points in the served frame into the bake's work dir, where the data
        has a sparse model (the check of the threshold without masks); removed where it has none."""
        from nerfgrad.pipeline.stages import SPARSE_POINTS_FILE

        path = self.bake_work / SPARSE_POINTS_FILE
        path.unlink(missing_ok=True)
        if self.capture is None:
            return
        try:
            got = self.capture(self.name, Path(self.cfg.out), self.data, self.cfg.threads, self.work / "report", True)
        except ValueError as e:  # read once before the build; here only in the served frame
            log(f"the threshold is not checked by the sparse points: {e}")
            return
        if got and got.get("points") is not None:
            import numpy as np

            self.bake_work.mkdir(parents=True, exist_ok=True)
            np.save(path, np.asarray(got["points"], dtype=np.float64))

    def plan(self) -> dict:
        """The planning stage: the smoke test the command layer gave, or a record that none was."""
        name, staged, bake_work, pairs, threads = (self.name, self.staged, self.bake_work,
                                                   self.cfg.head.planning_pairs, self.cfg.threads)
        out, planning = self.work / "planning", self.planning

        def planning_stage() -> dict:
            out.mkdir(parents=True, exist_ok=True)
            if planning is None:
                return {"error": "no planning check was given to the pipeline"}
            try:
                s = planning(name, staged.parent, bake_work, pairs, threads, out)
            except Exception as e:  # noqa: BLE001 - the scene is built; the smoke test's failure is reported, not fatal
                log(f"planning smoke test failed: {type(e).__name__}: {e}")
                return {"error": f"eval-planning failed: {e}"}
            return {"success_rate": s["success_rate"], "collisions": s["collisions"], "pairs": s["pairs"]}

        return self.b.stage("planning", {"pairs": pairs}, planning_stage)

    def table(self) -> dict | None:
        """The table stage: the staged scene's distance table (nerfgrad.pipeline.table), so that a
        built scene answers method 'table' and box queries at grid speed from the start."""
        res = self.cfg.head.table_res

        def table_stage() -> dict:
            if res == 0:
                return {}
            from nerfgrad.pipeline.table import stamp

            return stamp(self.staged.parent, self.name, resolution=res)

        return self.b.stage("table", {"resolution": res}, table_stage) or None

    def self_check(self) -> dict | None:
        """The self-check stage: the staged scene against the capture's own evidence (sparse points
        and sight lines), where the data has a sparse model; its figures and failed gates."""
        check, name, staged, data, threads, out = (self.capture, self.name, self.staged, self.data,
                                                   self.cfg.threads, self.work / "report")

        def self_check_stage() -> dict:
            if check is None:
                return {}
            return check(name, staged.parent, data, threads, out, False) or {}

        return self.b.stage("self-check", {"data": str(data)}, self_check_stage) or None

    def report(self, summary: dict) -> None:
        """The report stage: the full bake report with --study, else the build's short one."""
        path, study, name, bake_work, b = self.work / "report" / f"{self.name}.md", self.cfg.study, self.name, \
            self.bake_work, self.b

        def report_stage() -> dict:
            if study:
                from nerfgrad.pipeline.report import write_report

                write_report(name, bake_work, path.parent)
            else:
                _build_report(name, {**summary, "times_s": dict(b.times), "skipped": list(b.skipped)}, path)
            return {"path": str(path)}

        self.b.stage("report", {}, report_stage)

    def finish(self, summary: dict) -> Path:
        """The stages after the bake: the planning smoke test (its result into ``summary``), the
        report, the install and ``summary.json``; the installed scene's path."""
        # the report needs the planning result, the planning check needs the scene: plan first, report after
        pl = self.plan()
        summary["metrics"]["planning"] = (f"failed: {pl['error']}" if "error" in pl else
                                          f"{pl['success_rate']:.0%} of {pl['pairs']} / {pl['collisions']}")
        tab = self.table()
        summary["metrics"]["table"] = ({"resolution": tab["resolution"], "margin": tab["margin"],
                                        "false_free_vs_head": tab["false_free_vs_head"]} if tab else None)
        summary["self_check"] = self.self_check()
        self.report(summary)
        fails = (summary["self_check"] or {}).get("failures") or []
        if fails and not self.cfg.accept_unsafe:  # a map its own capture proves unsafe is not installed
            self.b.bar.close()
            summary["times_s"], summary["skipped"] = dict(self.b.times), list(self.b.skipped)
            (self.work / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            print(f"{self.prog}: {self.name} not installed: its self-check against the capture failed "
                  f"({summary['self_check']['report']}):", file=sys.stderr)
            for f in fails:
                print(f"  {f}", file=sys.stderr)
            print("  (rerun with --resume --accept-unsafe to install it anyway)", file=sys.stderr)
            raise SystemExit(1)
        dest = self.install()
        summary["times_s"], summary["skipped"] = dict(self.b.times), list(self.b.skipped)
        (self.work / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        return dest

    def install(self) -> Path:
        """The install step: the staged scene into the scenes dir, the report into --report."""
        self.b.bar.set_description("build: install")
        dest = install(self.staged, Path(self.cfg.out), self.name)
        report_dir = Path(self.cfg.report)
        report_dir.mkdir(parents=True, exist_ok=True)
        for p in (self.work / "report").iterdir():
            target = report_dir / p.name
            if p.is_dir():
                shutil.copytree(p, target, dirs_exist_ok=True)
            else:
                shutil.copy2(p, target)
        self.b.times["install"] = 0.0
        self.b.bar.update(1)
        self.b.bar.close()
        return dest


def one_source(cfg: BuildConfig) -> bool:
    """Whether exactly one of --data and --splat is given (and no --scale or --up with --splat,
    whose frame is its --dataparser-transforms'); if not, says so in one line."""
    if (cfg.data is None) == (cfg.splats.splat is None):
        print("nerfgrad build: give one of --data DIR (posed images) and --splat FILE.ply (a 3D Gaussian Splatting "
              "scene)", file=sys.stderr)
        return False
    if cfg.splats.splat is not None and (cfg.scale is not None or cfg.up is not None or cfg.scale_from):
        print("nerfgrad build: --scale, --scale-from and --up apply to --data builds; a --splat build is served in its "
              "--dataparser-transforms frame", file=sys.stderr)
        return False
    return True


def run_build(cfg: BuildConfig, argv: list[str], planning: PlanningCheck | None = None,
              capture: CaptureCheck | None = None) -> int:
    """`nerfgrad build NAME --data DIR`: see the module docstring; ``argv`` is recorded as the command.
    ``planning`` runs the planning smoke test (nerfgrad.commands.build gives the evaluation's); None
    skips the stage, reported as such. Returns the exit status."""
    from nerfgrad.scene import SceneError, check_scene_name

    try:
        name = check_scene_name(cfg.name)
    except SceneError as e:
        print(f"nerfgrad build: {e}", file=sys.stderr)
        return 2
    if not one_source(cfg):
        return 2
    if cfg.scale is not None and not (math.isfinite(cfg.scale) and cfg.scale > 0):  # before anything is written
        print(f"nerfgrad build: --scale {cfg.scale:g}: metres per world unit must be a positive number", file=sys.stderr)
        return 2
    if cfg.scale is not None and cfg.scale_from:
        print("nerfgrad build: --scale and --scale-from: give one of them", file=sys.stderr)
        return 2
    if cfg.data is None:  # --splat: nerfgrad.pipeline.splat_build.run_splat_build, which the command calls
        print("nerfgrad build: run_build builds from --data; a --splat build is run_splat_build's", file=sys.stderr)
        return 2
    if capture is not None:  # a capture whose sparse model proves nothing is refused before anything is written
        try:
            capture(name, Path(cfg.out), Path(cfg.data), cfg.threads, Path(cfg.report), True)
        except ValueError as e:
            print(f"nerfgrad build: {' '.join(str(e).splitlines())}", file=sys.stderr)
            return 2
    run = BuildRun(cfg, name, argv, planning)
    run.capture = capture
    if not run.open_work():
        return 2
    d = run.read_data()
    key_cfg = run.nerf_key()
    run.budget(key_cfg)
    run.train_nerf(key_cfg)
    ev = run.eval_nerf()
    metrics = run.bake(d)
    run.stamp_frame(d)

    m = metrics["metrics"]
    sm_ = m["distance_method"]
    summary = {"command": "nerfgrad build " + " ".join(argv), "data": d, "nerf_steps": run.tcfg.steps, "metrics": {
        "test_psnr_db": ev.get("psnr_db"), "held_out_accuracy": m["served"]["held_out_accuracy"],
        "distance_method": sm_, "distance_mae_norm": m["distance"][sm_]["random"]["mae_norm_clipped"],
        "gradient_cosine_median": m["gradient_cosine_near"][sm_]["median"]}}
    dest = run.finish(summary)
    _print_summary(name, dest, Path(cfg.report) / f"{name}.md", summary, run.b.skipped)
    return 0


def _run_bake_stages(b: Build, sub: tuple[str, ...], serve_inputs: dict, name: str, nerf_dir: Path, staged: Path,
                     bake_work: Path, cfg, data: Path | None, threshold: float | None, argv: list[str],
                     source: Callable | None = None) -> dict:
    """run_bake, its sub-stages timed through its hook and recorded in the ledger as they finish;
    ``source`` is run_bake's bake stage where the density is not the trained NeRF's (a splat's)."""
    from nerfgrad.pipeline.stages import run_bake

    state: dict[str, Any] = {"name": None, "t": 0.0}

    def close() -> None:
        if state["name"] is not None:
            s = state["name"]
            b.times[s] = round(time.time() - state["t"], 1)
            b.key = b.next_key(s, {"serve": serve_inputs})
            b.ledger.finish(s, b.key, b.times[s], {})
            b.bar.update(1)
            if b.stop_after == s:
                b.bar.close()
                log(f"stopped after stage {s} (--stop-after); `--resume` continues from here")
                raise SystemExit(0)

    def on_stage(s: str) -> None:
        close()
        state["name"], state["t"] = s, time.time()
        b.bar.set_description(f"build: {s}")
        log(f"stage {s} ...")

    if staged.exists():
        shutil.rmtree(staged)
    # reuse=True: a bake in the work dir with the same NeRF and grid is loaded, not redone (resume)
    full = run_bake(name, nerf_dir, staged, bake_work, cfg, str(data) if source is None else None, threshold,
                    reuse=True, argv=["build", *argv], report_dir=None, on_stage=on_stage, source=source)
    close()
    return full


def _print_summary(name: str, dest: Path, report: Path, summary: dict, skipped: list[str]) -> None:
    m = summary["metrics"]
    print(f"\nbuilt {name}: scene {dest}, report {report}")
    if skipped:
        print(f"resumed: skipped {', '.join(skipped)} (their times below are the earlier run's)")
    print("time per stage (s): " + ", ".join(f"{k} {v}" for k, v in summary["times_s"].items()))
    print(f"test PSNR {_fmt(m['test_psnr_db'])} dB; held-out accuracy {_fmt(m['held_out_accuracy'])}; distance MAE "
          f"(normalised) {_fmt(m['distance_mae_norm'])}; gradient cosine (median) {_fmt(m['gradient_cosine_median'])}; "
          f"planning {m['planning']}")
