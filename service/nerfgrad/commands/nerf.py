"""``nerfgrad nerf train``, ``nerf eval`` and ``nerf import``: the NeRF trainer
(:mod:`nerfgrad.pipeline.nerf.train`), its test-view PSNR (:mod:`nerfgrad.pipeline.nerf.evaluate`)
and the nerf-pytorch checkpoint importer (:mod:`nerfgrad.pipeline.nerf.artifact`)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from nerfgrad.commands.flags import REPORTS, parse
from nerfgrad.pipeline.nerf.data import DATASET_SOURCE, check_dataset, data_setting
from nerfgrad.pipeline.nerf.datasets import exit_on_dataset_error
from nerfgrad.pipeline.nerf.train import TrainConfig
from nerfgrad.settings import ConfigError, check, setting


# --- nerf train --------------------------------------------------------------------------------

@dataclass
class TrainCommand(TrainConfig):
    """``nerfgrad nerf train``'s flags: every TrainConfig field, and where the trained NeRF goes."""

    export: str | None = setting(None, metavar="DIR", none="", default_text="no export",
                                 help="write the trained NeRF artifact here (e.g. scenes/lego/nerf)")

    def train_config(self) -> TrainConfig:
        """The trainer's config alone (what its checkpoint records: no command-line extras)."""
        return TrainConfig.from_dict(vars(self))


def main_train(argv: list[str] | None = None) -> None:
    """`nerfgrad nerf train`: every TrainConfig field is a flag; rerunning resumes from --run-dir."""
    from nerfgrad.pipeline.nerf.train import train

    cmd, ap = parse(TrainCommand, argv, prog="nerfgrad nerf train", description=main_train.__doc__,
                    epilog=f"The data: {DATASET_SOURCE}.")
    cfg = cmd.train_config()
    try:
        cfg.check()
    except ConfigError as e:
        ap.error(str(e))
    with exit_on_dataset_error(ap.prog):  # bad data: one line naming the file and field, exit status 2
        check_dataset(cfg.data, "train")
        summary = train(cfg, export_dir=cmd.export)
    print(json.dumps(summary, indent=2))


# --- nerf eval ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class NerfEvalConfig:
    """What ``nerfgrad nerf eval`` measures and where it writes; each field is a flag."""

    scene_dir: Path = setting(positional=True, help="a scene directory holding nerf/ (e.g. scenes/lego) or a nerf/ "
                                                    "directory itself")
    data: str = data_setting()
    views: int = setting(200, min=1, help="evaluate the first N of the test views (NeRF-synthetic has 200)")
    resolution: int | None = setting(None, min=1, unit="px", default_text="the NeRF's training resolution",
                                     help="render and compare at this many pixels square")
    out: Path | None = setting(None, metavar="DIR", default_text=f"{REPORTS}/<scene>/nerf-eval",
                               help="report directory for test_metrics.json and the picture; never the scene's "
                                    "own directory (its shipped test_metrics.json and test_strip.png stay as they are)")
    strip: Path | None = setting(None, metavar="PNG", default_text="<out>/test_strip.png",
                                 help="picture of renders beside ground truth (the first 8 views)")
    threads: int = setting(2, min=1, help="torch threads")

    def __post_init__(self) -> None:
        check(self)


def main_eval(argv: list[str] | None = None) -> None:
    """`nerfgrad nerf eval SCENE_DIR --data DIR`: PSNR of a scene's NeRF on the data set's test views,
    written to a report directory (--out), never into the scene."""
    from nerfgrad.pipeline.nerf.evaluate import evaluate

    cfg, ap = parse(NerfEvalConfig, argv, prog="nerfgrad nerf eval", description=main_eval.__doc__,
                    epilog=f"The data: {DATASET_SOURCE}.")
    d = cfg.scene_dir
    nerf_dir = d / "nerf" if (d / "nerf" / "nerf.json").is_file() else d
    if not (nerf_dir / "nerf.json").is_file():
        ap.error(f"{d}: no NeRF artifact here (expected {d / 'nerf' / 'nerf.json'} or {d / 'nerf.json'})")
    scene = nerf_dir.parent.name if nerf_dir.name == "nerf" else nerf_dir.name
    out = cfg.out or Path(REPORTS) / scene / "nerf-eval"
    strip = cfg.strip or out / "test_strip.png"
    artifact = (nerf_dir.parent if nerf_dir.name == "nerf" else nerf_dir).resolve()
    for flag, path in (("--out", out), ("--strip", strip)):
        if path.resolve().is_relative_to(artifact):
            ap.error(f"{flag} {path}: inside the scene {artifact}; evaluation writes to a report directory, "
                     "never into a shipped artifact")
    with exit_on_dataset_error(ap.prog):  # bad data: one line naming the file and field, exit status 2
        check_dataset(cfg.data, "test")
        res = evaluate(nerf_dir, cfg.data, cfg.views, cfg.resolution, strip, cfg.threads)
    out.mkdir(parents=True, exist_ok=True)
    (out / "test_metrics.json").write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps({k: v for k, v in res.items() if k != "per_view_db"}))
    print(f"PSNR {res['psnr_db']:.2f} dB over {res['views']} test views; wrote {out / 'test_metrics.json'}")


# --- nerf import -------------------------------------------------------------------------------

@dataclass(kw_only=True)
class ImportCommand:
    """``nerfgrad nerf import``'s flags."""

    checkpoint: str = setting(positional=True, help="a nerf-pytorch checkpoint (.tar, e.g. 200000.tar) holding "
                                                    "network_fn_state_dict and, usually, network_fine_state_dict")
    out: str = setting(metavar="DIR", help="output NeRF artifact directory (nerf.json and nerf.safetensors), e.g. "
                                           "scenes/myscene/nerf")
    coarse: bool = setting(False, switch=True, help="take the coarse network (network_fn) even where a fine network "
                                                    "exists (by default the fine one)")


def main_import(argv: list[str] | None = None) -> None:
    """`nerfgrad nerf import CHECKPOINT --out DIR`: a nerf-pytorch checkpoint as a NeRF artifact."""
    from nerfgrad.pipeline.nerf.artifact import import_nerf_pytorch

    a, _ = parse(ImportCommand, argv, prog="nerfgrad nerf import",
                 description="Convert a nerf-pytorch .tar checkpoint to safetensors.")
    out = import_nerf_pytorch(a.checkpoint, a.out, use_fine=not a.coarse)
    print(f"wrote {out}")
