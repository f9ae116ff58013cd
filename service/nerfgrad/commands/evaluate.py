"""``nerfgrad eval-geometry``, ``eval-lipschitz`` and ``eval-planning``: a served scene judged
against its exact geometry (:mod:`nerfgrad.evaluation.geometry`), its distance's steepness
(:mod:`nerfgrad.pipeline.lipschitz`, which the bake stamps too) and reactive planning on it
(:mod:`nerfgrad.evaluation.planning`)."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from nerfgrad.commands.flags import REPORTS, optional_dir, parse, scene_name, scenes_dir
from nerfgrad.evaluation import geometry, planning
from nerfgrad.motion.guide import GUIDES
from nerfgrad.pipeline import lipschitz
from nerfgrad.settings import ConfigError, check, setting


def _command(prog: str, argv: Sequence[str] | None) -> str:
    """The command line as run, for the report (the words parse_args read)."""
    return f"{prog} " + " ".join(sys.argv[1:] if argv is None else argv)


# --- eval-geometry -----------------------------------------------------------------------------

@dataclass(kw_only=True)
class GeometryCommand:
    """``nerfgrad eval-geometry``'s flags."""

    scene: str = scene_name("floor")
    truth: str = setting(metavar="FILE", help="the scene's environment.json (python -m tools.synth)")
    scenes: str | None = scenes_dir()
    work: str | None = optional_dir("none", "the scene's bake work dir, for the split (optional)")
    points: int = setting(20_000, metavar="POINTS", help="uniform points, and as many near ones")
    margin: float = setting(0.02, metavar="MARGIN", help="false-free margin, world units")
    slice_y: float = setting(0.0, metavar="SLICE_Y", help="the picture's vertical plane")
    seed: int = setting(5005, metavar="SEED", help="seed of the evaluation points")
    unseen_occupied: bool = setting(False, switch=True,
                                    help="with --work and the data's training cameras: also measure the bake with "
                                         "the cells no camera saw counted as occupied (a lever on the false-free rate)")
    out: str = setting(REPORTS, metavar="DIR", help="where geometry-NAME.md, .json and the slice picture go")

    def __post_init__(self) -> None:
        check(self)


def main_eval_geometry(argv: list[str] | None = None) -> int:
    """`nerfgrad eval-geometry NAME --truth FILE`: see nerfgrad.evaluation.geometry."""
    prog = "nerfgrad eval-geometry"
    a, _ = parse(GeometryCommand, argv, prog=prog, description=geometry.__doc__.split("\n\n")[0])
    from nerfgrad.scene import SceneError

    try:
        name, res, md = geometry.judge_scene(a.scene, a.truth, scenes=a.scenes, work=a.work, points=a.points,
                                             seed=a.seed, margin=a.margin, slice_y=a.slice_y,
                                             unseen_occupied=a.unseen_occupied, out=a.out,
                                             command=_command(prog, argv))
    except (ValueError, SceneError) as e:  # a bad environment file or a scene that cannot be served
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    print(geometry.summary_line(name, res, md))
    return 0


# --- eval-lipschitz ----------------------------------------------------------------------------

@dataclass(kw_only=True)
class LipschitzCommand:
    """``nerfgrad eval-lipschitz``'s flags."""

    scene: str = scene_name("lego")
    scenes: str | None = scenes_dir()
    points: int = setting(lipschitz.POINTS, min=1, metavar="POINTS", help="uniform points, and as many near-surface ones")
    seed: int = setting(lipschitz.SEED, metavar="SEED", help="seed of the points")
    write: bool = setting(False, switch=True, help="record the result in the scene's scene.json")
    secant: float | None = setting(None, metavar="TAU", default_text="not measured",
                                   help="also measure the steepest slope between two points of min(d, TAU) at a few "
                                        "pair lengths (world units), where a client cache's proofs live; printed, "
                                        "never written")

    def __post_init__(self) -> None:
        check(self)
        if self.secant is not None and not (math.isfinite(self.secant) and self.secant > 0):
            raise ConfigError("secant", "--secant must be a positive number of world units")


def main_eval_lipschitz(argv: list[str] | None = None) -> int:
    """`nerfgrad eval-lipschitz NAME [--write]`: see nerfgrad.pipeline.lipschitz."""
    a, _ = parse(LipschitzCommand, argv, prog="nerfgrad eval-lipschitz",
                 description=lipschitz.__doc__.split("\n\n")[0])
    from nerfgrad.scene import SceneError, default_scenes_dir, load_scene

    scenes = a.scenes or default_scenes_dir()
    try:
        record = (lipschitz.stamp(scenes, a.scene, a.points, a.seed) if a.write
                  else lipschitz.measure(load_scene(scenes, a.scene), a.points, a.seed))
        if a.secant is not None:
            record = {**record, "secant": lipschitz.secant(load_scene(scenes, a.scene), a.secant, a.points, a.seed)}
    except (SceneError, OSError) as e:
        print(f"nerfgrad eval-lipschitz: {e}", file=sys.stderr)
        return 2
    print(json.dumps(record, indent=2))
    return 0


# --- eval-planning -----------------------------------------------------------------------------

_DEFAULTS = planning.EvalConfig()


@dataclass(kw_only=True)
class PlanningCommand:
    """``nerfgrad eval-planning``'s flags: where the scene and its judge are, and EvalConfig's knobs."""

    scene: str | None = setting(None, positional=True, none="", default_text="none: give --analytic",
                                help="served scene name, e.g. lego (policy: the scene's engine; judge: the kd-tree "
                                     "ground truth of its bake)")
    analytic: bool = setting(False, switch=True, help="the built-in analytic toy scene instead (exact SDF for policy "
                                                      "and judge, no network)")
    scenes: str | None = scenes_dir()
    work: str | None = optional_dir("runs/bake-<scene>", "the scene's bake work dir holding its ground truth")
    truth: str | None = optional_dir("the bake", "judge collisions against the scene's exact shapes (an "
                                                 "environment.json of python -m tools.synth) instead of the bake's "
                                                 "kd-tree", metavar="FILE")
    anywhere: bool = setting(False, switch=True,
                             help="with --truth: also draw starts and goals where no training camera saw (by default "
                                  "they are points some camera saw: the served distance calls unseen space occupied)")
    pairs: int = setting(_DEFAULTS.pairs, help="start-goal pairs to plan between")
    seed: int = setting(_DEFAULTS.seed, help="seed of the start-goal pairs and of the rollout")
    max_steps: int = setting(_DEFAULTS.max_steps, help="control steps a pair may take; one still going then ends "
                                                       "with status max_steps")
    bench_steps: int = setting(_DEFAULTS.bench_steps, help="control steps timed for each of 1 and 1024 robots")
    params: dict | None = setting(None, default_text="the scene's",
                                  help="JSON object of RMP parameter overrides (world units, seconds), e.g. "
                                       "'{\"obstacle_r\": 0.25}'")
    plots: int = setting(_DEFAULTS.plots, help="trajectory pictures to write")
    guide: str = setting(_DEFAULTS.guide, choices=GUIDES,
                         help="grid: follow a shortest clear path on a grid of the served distance; none: the pure "
                              "reactive RMP (report planning-<scene>-rmp-only.md)")
    out: str = setting(REPORTS, metavar="DIR",
                       help="directory for the summary (planning-<scene>.md and .json) and pictures")
    threads: int = setting(2, help="torch threads")
    no_progress: bool = setting(False, switch=True, help="no progress bar")

    def __post_init__(self) -> None:
        check(self)

    def eval_config(self) -> planning.EvalConfig:
        return planning.EvalConfig(pairs=self.pairs, seed=self.seed, max_steps=self.max_steps,
                                   bench_steps=self.bench_steps, plots=self.plots, guide=self.guide)


def main_eval_planning(argv: Sequence[str] | None = None) -> int:
    """``nerfgrad eval-planning SCENE`` or ``nerfgrad eval-planning --analytic``; returns the exit code."""
    prog = "nerfgrad eval-planning"
    a, ap = parse(PlanningCommand, argv, prog=prog, description=planning.__doc__.splitlines()[0])
    if a.analytic == (a.scene is not None):
        ap.error("give a scene name or --analytic (not both)")
    import torch

    torch.set_num_threads(a.threads)
    command = _command(prog, argv)
    try:
        if a.analytic:
            rep = planning.plan_analytic(a.eval_config(), overrides=a.params, out=a.out, progress=not a.no_progress,
                                         command=command)
        else:
            rep = planning.plan_on_scene(a.scene, a.eval_config(), scenes=a.scenes, work=a.work, truth=a.truth,
                                         anywhere=a.anywhere, overrides=a.params, out=a.out,
                                         progress=not a.no_progress, command=command)
    except ValueError as e:
        ap.error(str(e))
    s = rep.summary
    print(f"success {s['success_rate']:.1%} over {s['pairs']} pairs, {s['collisions']} collisions, "
          f"status {s['status']}; report in {Path(a.out) / f'planning-{rep.name}.md'}")
    return 0
