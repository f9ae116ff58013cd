"""`nerfgrad build NAME --splat FILE.ply`: a 3D Gaussian Splatting scene in, a served scene out.

The same command, work dir, ledger, install step and flags (``--out``, ``--report``, ``--work``,
``--resume``, ``--box``) as a build from images (:mod:`nerfgrad.pipeline.build`), with the
splat's density (:mod:`nerfgrad.pipeline.splat`) where the NeRF's would be:

    data (read the PLY, the frame, the rules, the cameras) -> budget, nerf, nerf eval (none: no NeRF)
         -> bake (the splat's density) -> ground truth -> head -> calibration -> evaluation
         -> scene.json -> planning smoke test -> report -> install

Why the head stands where it stands for a grid NeRF (the seeded random trunk of
:func:`~nerfgrad.pipeline.stages.trunk_source`): a splat has no point layers either, and the
served scene format and the engine stay the same for every scene. Everything after the bake runs
as for any scene; the threshold is the splat's own (:data:`~nerfgrad.pipeline.splat.COVERAGE_THRESHOLD`
times the density's scale) unless ``--threshold`` is given.
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nerfgrad.pipeline.build import (
    BuildRun,
    PlanningCheck,
    _bake_config,
    _fmt,
    _run_bake_stages,
    log,
    served_rows,
    stage_rows,
)

if TYPE_CHECKING:
    from nerfgrad.pipeline.build import BuildConfig
    from nerfgrad.pipeline.splat import Cameras, Cleaned, Frame
    from nerfgrad.pipeline.stages import BakeSource, PipelineConfig


def _file_sha(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class SplatInput:
    """What the data stage reads and the bake stage reads again (the same bytes give the same result)."""

    ply: Path
    frame: Frame
    cleaned: Cleaned
    cameras: Cameras | None


def read_input(cfg: BuildConfig) -> SplatInput:
    """The PLY in the served frame, cleaned by the rules, its box and its cameras; SplatError on bad input."""
    from nerfgrad.pipeline.nerf.scenebox import SceneBox
    from nerfgrad.pipeline.splat import (
        Frame,
        SplatError,
        clean,
        dataparser_frame,
        find_cameras,
        read_splat,
    )

    s = cfg.splats
    ply = Path(s.splat).resolve()  # type: ignore[arg-type]
    frame = dataparser_frame(s.dataparser_transforms) if s.dataparser_transforms else Frame()
    g = frame.apply(read_splat(ply))
    try:
        box = SceneBox.parse(cfg.box) if cfg.box else None
    except ValueError as e:
        raise SplatError(str(e)) from None
    return SplatInput(ply, frame, clean(g, s.rules(), box), find_cameras(ply, s.cameras))


def splat_source(inp: SplatInput, cfg: PipelineConfig, work: Path, reuse: bool, timings: dict[str, float],
                 unseen_cameras: int | None = None) -> BakeSource:
    """The bake stage of a splat build: the splat's density on the grid (or the work dir's bake of
    the same splat and grid), the seeded random trunk, the splat's threshold and cameras."""
    import time

    import numpy as np

    from nerfgrad.pipeline.bake import BAKE_FILE, BakedDensity
    from nerfgrad.pipeline.splat import (
        COVERAGE_THRESHOLD,
        CUTOFF,
        bake_splat,
        density_scale,
        thickness_floor,
    )
    from nerfgrad.pipeline.stages import (
        GRID_TRUNK_K,
        GRID_TRUNK_SEED,
        BakeSource,
        bake_normalisation,
        trunk_source,
    )

    t = time.time()
    from nerfgrad.pipeline.build import UNSEEN_CAMERAS

    unseen_cameras = UNSEEN_CAMERAS if unseen_cameras is None else unseen_cameras
    sha = _file_sha(inp.ply)
    key = {"splat_sha256": sha, "frame": inp.frame.to_dict(), "counts": inp.cleaned.counts,
           "box": inp.cleaned.box.to_dict(), "res": cfg.bake.res, "lo": cfg.bake.lo, "hi": cfg.bake.hi,
           "floor": cfg.bake.floor, "exterior_occupied": cfg.bake.exterior_occupied}
    path, key_path = work / BAKE_FILE, work / "bake_key.json"
    work.mkdir(parents=True, exist_ok=True)
    if reuse and path.is_file() and key_path.is_file() and json.loads(key_path.read_text()) == key:
        log(f"reusing {path} (same splat and grid)")
        baked = BakedDensity.load(path)
    else:
        baked = bake_splat(inp.cleaned.gaussians, cfg.bake)
        baked.save(path)
        key_path.write_text(json.dumps(key, indent=2) + "\n")
    scale = density_scale(cfg.bake)
    trunk, _ = trunk_source(None, cfg.served.seed)  # type: ignore[arg-type] - not a NeRF: the seeded random trunk
    note = (f"a seeded random layer of the vanilla NeRF's shape (torch seed {GRID_TRUNK_SEED + cfg.served.seed}): a "
            "splat has no point layers; the trunk every grid-NeRF scene gets")
    # seen_optical_depth=None: a camera's ray stops at the first kept cell only. The optical-depth
    # stop is for a NeRF's faint walls (below its threshold, opaque in its renders); a splat's walls
    # are where its Gaussians sum past the coverage threshold, and what the stop would add is the
    # haze of its floaters: on the room capture it left 1.1 M cells of the room's free space unseen
    # (occupied), and the bake's reachable median error at 0.065 against the clean splat's 0.007
    cfg = replace(cfg, k=cfg.k or GRID_TRUNK_K, control=False, study_ks=(), study_at_served_sigma=False,
                  seen_optical_depth=None)
    timings["bake_s"] = round(time.time() - t, 1)
    bake_reused = timings["bake_s"] < 0.5 * baked.wall_s
    log(f"bake: the splat's density at {baked.evaluated} of {cfg.bake.res ** 3} cells (the rest beyond every "
        f"Gaussian's reach), {len(baked.cells)} at density >= {baked.floor}; {timings['bake_s']} s")
    threshold = {"chosen": float(np.float32(scale * COVERAGE_THRESHOLD)),
                 "rule": f"the splat's own: where its opacity-weighted Gaussians sum to {COVERAGE_THRESHOLD:g} "
                         f"(a pixel 3DGS renders half opaque), times the density's scale {scale:.4g}"}
    cams = inp.cameras.spread(unseen_cameras) if inp.cameras is not None else None
    meta = {"format": "3D Gaussian Splatting PLY (the Inria layout)", "gaussians": inp.cleaned.counts,
            "rules": {**cfg_rules(inp), "box": inp.cleaned.box.to_dict()}, "frame": inp.frame.to_dict(),
            "density": {"scale": scale, "thickness_floor": thickness_floor(cfg.bake), "cutoff_sigmas": CUTOFF,
                        "coverage_threshold": COVERAGE_THRESHOLD,
                        "definition": "sigma(x) = scale * sum_i opacity_i * exp(-1/2 (x - mu_i)^T Sigma_i^-1 (x - mu_i)), "
                                      "each axis widened to at least the thickness floor (docs/splats.md)"},
            "cameras": cams.source if cams is not None else None,
            "unseen": ("cells no camera saw count as occupied" if inp.cameras is not None else
                       "no cameras: nothing is known about what the cameras saw, so every cell the splat leaves "
                       "empty is free (inside closed shapes too)")}
    units = f"{inp.frame.units}; frame: {inp.frame.name}"

    return BakeSource(baked, bake_normalisation(cfg.bake), trunk,
                      note, inp.ply, sha, meta, cfg, bake_reused, kind="splat", threshold=threshold,
                      cameras=cams, units=units)


def cfg_rules(inp: SplatInput) -> dict:
    """The rules as recorded (ledger key, report)."""
    return inp.cleaned.rules.to_dict()


class SplatRun(BuildRun):
    """``nerfgrad build NAME --splat FILE``: BuildRun's work dir, ledger, planning, install; the
    splat's data stage, no NeRF stages, and the splat's bake."""

    def __init__(self, cfg: BuildConfig, name: str, argv: list[str], planning: PlanningCheck | None) -> None:
        self.cfg, self.name, self.argv, self.planning = cfg, name, argv, planning
        self.data = Path(cfg.splats.splat).resolve()  # type: ignore[arg-type]
        self.work = Path(cfg.work or f"runs/build-{name}")
        self.nerf_dir = self.work / "nerf"  # never written: no NeRF
        self.bake_work, self.staged = self.work / "bake", self.work / "scene" / name
        self.inp: SplatInput | None = None

    def read_input(self) -> None:
        """The PLY read and cleaned, before the work dir or a progress bar exists: bad input is one
        line and exit 2, and nothing is written."""
        from nerfgrad.pipeline.nerf.datasets import exit_on_dataset_error

        with exit_on_dataset_error(self.prog):
            self.inp = read_input(self.cfg)

    def read_data(self) -> dict:
        """The data stage: what :meth:`read_input` read, recorded under the files' hashes."""
        s, inp = self.cfg.splats, self.inp
        assert inp is not None, "read_input first"
        files = {"ply": str(self.data), "dataparser_transforms": s.dataparser_transforms, "cameras": s.cameras}
        stamp = {k: (_file_sha(Path(v)) if v and Path(v).is_file() else v) for k, v in files.items()}

        def data_stage() -> dict:
            return {"format": "3D Gaussian Splatting PLY", "box": inp.cleaned.box.to_dict(),
                    "gaussians": inp.cleaned.counts, "frame": inp.frame.to_dict(),
                    "cameras": inp.cameras.source if inp.cameras else None,
                    "camera_views": len(inp.cameras.c2w) if inp.cameras else 0}

        return self.b.stage("data", {"files": stamp, "box": self.cfg.box, "rules": cfg_rules(inp)}, data_stage)

    def no_nerf(self) -> None:
        """budget, nerf and nerf eval: recorded as not run (the splat's density is the scene's)."""
        for s in ("budget", "nerf", "nerf eval"):
            self.b.stage(s, {"splat": True}, lambda: {"skipped": "a splat build has no NeRF"})

    def bake(self, d: dict) -> dict:
        cfg = _bake_config(self.cfg, d["box"])
        sub = ("bake", "ground truth", "head", "calibration", "evaluation", "scene.json")
        serve_inputs = {"cfg": cfg.to_dict(), "threshold": self.cfg.threshold, "splat": d,
                        "unseen_cameras": self.cfg.splats.unseen_cameras}
        if self.b.all_done(sub, {"serve": serve_inputs}):
            for s in sub:
                self.b.stage(s, {"serve": serve_inputs}, dict)
            return json.loads((self.bake_work / "metrics.json").read_text())
        inp, n_cams = self.inp, self.cfg.splats.unseen_cameras
        return _run_bake_stages(self.b, sub, serve_inputs, self.name, self.nerf_dir, self.staged, self.bake_work,
                                cfg, self.data, self.cfg.threshold, self.argv,
                                source=lambda c, w, r, t: splat_source(inp, c, w, r, t, n_cams))  # type: ignore[arg-type]

    def report(self, summary: dict) -> None:
        path, name, b = self.work / "report" / f"{self.name}.md", self.name, self.b

        def report_stage() -> dict:
            _splat_report(name, {**summary, "times_s": dict(b.times), "skipped": list(b.skipped)}, path)
            return {"path": str(path)}

        self.b.stage("report", {}, report_stage)


def run_splat_build(cfg: BuildConfig, argv: list[str], planning: PlanningCheck | None = None) -> int:
    """`nerfgrad build NAME --splat FILE` (see the module docstring); ``argv`` is recorded as the
    command, ``planning`` is run_build's. Returns the exit status."""
    from nerfgrad.pipeline.build import one_source
    from nerfgrad.scene import SceneError, check_scene_name

    if not one_source(cfg):
        return 2
    try:
        name = check_scene_name(cfg.name)
    except SceneError as e:
        print(f"nerfgrad build: {e}", file=sys.stderr)
        return 2
    run = SplatRun(cfg, name, argv, planning)
    run.read_input()
    if not run.open_work():
        return 2
    d = run.read_data()
    run.no_nerf()
    metrics = run.bake(d)
    m = metrics["metrics"]
    sm_ = m["distance_method"]
    summary: dict[str, Any] = {
        "command": "nerfgrad build " + " ".join(argv), "data": d, "splat": metrics.get("splat", {}),
        "metrics": {"held_out_accuracy": m["served"]["held_out_accuracy"], "distance_method": sm_,
                    "distance_mae_norm": m["distance"][sm_]["random"]["mae_norm_clipped"],
                    "gradient_cosine_median": m["gradient_cosine_near"][sm_]["median"],
                    "density_threshold": m["density_threshold"]}}
    dest = run.finish(summary)
    s = summary["metrics"]
    print(f"\nbuilt {name} from {run.data}: scene {dest}, report {Path(cfg.report) / f'{name}.md'}")
    print("time per stage (s): " + ", ".join(f"{k} {v}" for k, v in summary["times_s"].items()))
    print(f"held-out accuracy {_fmt(s['held_out_accuracy'])}; distance MAE (normalised) {_fmt(s['distance_mae_norm'])}; "
          f"gradient cosine (median) {_fmt(s['gradient_cosine_median'])}; planning {s['planning']}")
    return 0


def _splat_report(name: str, summary: dict, path: Path) -> None:
    """NAME.md of a splat build: the Gaussians and what each rule dropped, the density, the frame,
    the unseen rule, how well the head does, time per stage."""
    d, sp, s = summary["data"], summary["splat"], summary["metrics"]
    dens, rules = sp.get("density", {}), sp.get("rules", {})
    counts = d["gaussians"]
    lines = [f"# {name}: built by `nerfgrad build --splat`", "",
             f"Command: `{summary['command']}`. Units and frame: {d['frame']['units']}; {d['frame']['name']}. "
             f"The scene box is {[round(v, 4) for v in d['box']['lo']]} .. {[round(v, 4) for v in d['box']['hi']]} "
             f"({d['box']['source']}).", "",
             "## The Gaussians and the rules", "",
             "| rule | Gaussians |", "|---|---|",
             f"| read | {counts['read']:,} |",
             f"| dropped: opacity below the floor {rules.get('opacity_floor')} (floaters) | "
             f"{counts['below the opacity floor']:,} |",
             f"| dropped: centre outside the box | {counts['centre outside the box']:,} |",
             f"| dropped: largest standard deviation above {rules.get('size_cap')} of the box's longest edge "
             f"(background) | {counts['larger than the size cap']:,} |",
             f"| kept | {counts['kept']:,} |", "",
             f"Density: {dens.get('definition', '')}; scale {_fmt(dens.get('scale'))} per world unit "
             f"(1 / (sqrt(2 pi) x the thickness floor {_fmt(dens.get('thickness_floor'))}, half a bake cell), each "
             f"Gaussian counted within {dens.get('cutoff_sigmas')} standard deviations. Threshold: "
             f"{_fmt(s['density_threshold']['chosen'])} ({s['density_threshold']['rule']}).", "",
             f"Unseen space: {sp.get('unseen')}" + (f" (cameras: `{sp['cameras']}`; a ray stops at the first "
                                                    "obstacle cell)." if sp.get("cameras") else "."), "",
             "## The served scene", "",
             "| quantity | value |", "|---|---|",
             *served_rows(s), "",
             "These are against the bake's own ground truth; `nerfgrad eval-geometry` and `nerfgrad eval-planning "
             "--truth` judge the scene against exact shapes where there are any.", "",
             *stage_rows(summary), ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))

