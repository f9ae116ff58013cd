"""``nerfgrad bake`` and ``nerfgrad report``: a NeRF artifact to a served scene and its report
(:func:`nerfgrad.pipeline.stages.run_bake`), and the report again from the bake's work dir."""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from pathlib import Path

from nerfgrad.commands.flags import REPORTS, optional_dir, parse
from nerfgrad.pipeline.nerf.data import DATA_ENV
from nerfgrad.settings import check, setting


@dataclass(kw_only=True)
class BakeCommand:
    """``nerfgrad bake``'s flags: where things are and go, and the few knobs of PipelineConfig a
    user turns (the rest are PipelineConfig.full() or .quick())."""

    name: str = setting(positional=True, help="scene name, e.g. lego (letters, digits, - and _)")
    quick: bool = setting(False, switch=True, help="smoke mode: 160^3 bake, short heads, writes under runs/")
    nerf: str | None = optional_dir("scenes/<name>/nerf", "NeRF artifact dir")
    out: str | None = optional_dir("scenes/<name>; with --quick runs/bake-<name>-quick/scenes/<name>",
                                   "scene dir to write")
    work: str | None = optional_dir("runs/bake-<name>[-quick]", "work dir for the bake and metrics; a rerun reuses "
                                                                "a matching bake from it")
    report: str | None = optional_dir(f"{REPORTS}; with --quick <work>/report", "where <name>.md and its figures go")
    no_report: bool = setting(False, switch=True, help="write no report (the scene and the work dir only)")
    data: str | None = setting(None, metavar="DIR", none="", env=DATA_ENV, default_text="none",
                               help="the NeRF's data folder: its training masks choose the density threshold, or "
                                    "without alpha its training rays' rendered surface (not needed with --threshold; the data path a NeRF artifact records is "
                                    "provenance from another machine and is never used)")
    threshold: float | None = setting(None, metavar="SIGMA",
                                      default_text="chosen from the masks; without alpha, where the training rays' "
                                                   "opacity crosses 1/2",
                                      help="fix the density threshold (NeRF density units, 1/world unit) instead of "
                                           "choosing it from the data")
    res: int | None = setting(None, default_text="500; quick 160", help="bake grid resolution, cells per axis")
    k: int | None = setting(None, metavar="K", default_text="chosen from the attachment study",
                            help="attachment depth of the served head, a trunk layer 1-8")
    sigma: float | None = setting(None, metavar="SIGMA", default_text="chosen by a validation sweep",
                                  help="encoding low-pass sigma of the served head, world units")
    rebake: bool = setting(False, switch=True, help="bake again even if the work dir has a matching bake")
    threads: int = setting(2, help="torch threads of the bake")
    head_threads: int = setting(1, help="torch threads of each head's training")
    parallel_heads: int = setting(2, help="independent heads trained at a time, in threads")
    epochs: int | None = setting(None, default_text="300; quick 20",
                                 help="epochs of the served head, the MSE baseline and their sigma-0 twins")
    study_epochs: int | None = setting(None, default_text="50; quick 4",
                                       help="epochs of each sigma-sweep, control and attachment-study head")

    def __post_init__(self) -> None:
        check(self)


@dataclass(kw_only=True)
class ReportCommand:
    """``nerfgrad report``'s flags."""

    name: str = setting(positional=True, help="scene name, e.g. lego")
    work: str | None = optional_dir("runs/bake-<name>", "work dir of the bake")
    out: str = setting(REPORTS, metavar="DIR", help="where <name>.md and its figures go")


def main_bake(argv: list[str] | None = None) -> int:
    """`nerfgrad bake NAME [--quick] [--nerf DIR] [--out DIR] [--work DIR]`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    a, _ = parse(BakeCommand, argv, prog="nerfgrad bake",
                 description="Turn a NeRF artifact into a served scene (density bake, threshold, ground truth, "
                             "heads, evaluation, scene.json, report).")
    from nerfgrad.pipeline.stages import PipelineConfig, run_bake
    from nerfgrad.scene import check_scene_name

    name = check_scene_name(a.name)
    cfg = (PipelineConfig.quick() if a.quick else PipelineConfig.full()).with_threads(a.threads, a.head_threads)
    if a.res:
        cfg = replace(cfg, bake=replace(cfg.bake, res=a.res))
    if a.k:
        cfg = replace(cfg, k=a.k)
    if a.sigma is not None:
        cfg = replace(cfg, sigma=a.sigma)
    cfg = replace(cfg, parallel_heads=a.parallel_heads)
    if a.epochs:
        cfg = replace(cfg, served=replace(cfg.served, epochs=a.epochs), baseline_epochs=a.epochs)
    if a.study_epochs:
        cfg = replace(cfg, study=replace(cfg.study, epochs=a.study_epochs))
    suffix = "-quick" if a.quick else ""
    work = Path(a.work or f"runs/bake-{name}{suffix}")
    out = Path(a.out or (work / "scenes" / name if a.quick else Path("scenes") / name))
    nerf = Path(a.nerf or Path("scenes") / name / "nerf")
    report = None if a.no_report else Path(a.report or (work / "report" if a.quick else REPORTS))
    run_bake(name, nerf, out, work, cfg, a.data, a.threshold, reuse=not a.rebake, argv=["bake", *argv],
             report_dir=report)
    return 0


def main_report(argv: list[str] | None = None) -> int:
    """`nerfgrad report NAME [--work DIR] [--out DIR]`: regenerate NAME.md and its pictures."""
    a, _ = parse(ReportCommand, argv, prog="nerfgrad report",
                 description="Regenerate the scene's report from its bake's work dir.")
    from nerfgrad.pipeline.report import write_report
    from nerfgrad.scene import check_scene_name

    name = check_scene_name(a.name)
    path = write_report(name, Path(a.work or f"runs/bake-{name}"), Path(a.out))
    print(f"wrote {path}")
    return 0
