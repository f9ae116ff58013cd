"""``nerfgrad build``: the pipeline's build with the evaluation's planning smoke test and, where the
data has a COLMAP sparse model, its self-check against the capture (``eval-capture``), in process."""

from __future__ import annotations

import sys
from pathlib import Path

from nerfgrad.commands.flags import parse
from nerfgrad.evaluation.planning import EvalConfig, plan_on_scene
from nerfgrad.pipeline.build import BuildConfig, one_source, run_build
from nerfgrad.pipeline.splat_build import run_splat_build

#: The smoke test's budget: enough steps for a pair across a shipped scene, no pictures, and a
#: short control-rate benchmark (the build reports success and collisions, not speed).
SMOKE_MAX_STEPS = 600
SMOKE_BENCH_STEPS = 5


def planning_check(name: str, scenes_dir: Path, work: Path, pairs: int, threads: int, out: Path) -> dict:
    """Plan ``pairs`` seeded start-goal pairs on the staged scene, judged by its bake's ground truth;
    the summary (success_rate, collisions, pairs) and the report under ``out``."""
    import torch

    torch.set_num_threads(threads)
    cfg = EvalConfig(pairs=pairs, max_steps=SMOKE_MAX_STEPS, bench_steps=SMOKE_BENCH_STEPS, plots=0)
    command = (f"nerfgrad eval-planning {name} --scenes {scenes_dir} --work {work} --pairs {pairs} "
               f"--max-steps {SMOKE_MAX_STEPS} --bench-steps {SMOKE_BENCH_STEPS} --plots 0 --out {out} "
               f"--threads {threads}")
    return plan_on_scene(name, cfg, scenes=scenes_dir, work=work, out=out, command=command).summary


def capture_check(name: str, scenes_dir: Path, data: Path, threads: int, out: Path, dry: bool) -> dict | None:
    """The build's self-check (nerfgrad eval-capture) on the staged scene, where the data has a
    COLMAP sparse model (None where it has none). ``dry``: only read the capture, raising
    CaptureError (a ValueError, one line) for one that proves nothing, before the build starts;
    its kept sparse points ({"points"}), which check the threshold of a capture without masks."""
    from nerfgrad import evidence
    from nerfgrad.evaluation import capture

    root = data if data.is_dir() else data.parent
    if evidence.find_sparse(root) is None:
        return None
    if dry:
        return {"points": evidence.read_capture(data).points}
    import torch

    torch.set_num_threads(threads)
    command = f"nerfgrad eval-capture {name} --data {data} --scenes {scenes_dir} --out {out} --threads {threads}"
    keys = ("lower_bound_false_free", "carved_share", "lines_fully_carved", "queries", "line_samples")
    try:
        res, md = capture.check_scene(name, data, scenes=scenes_dir, out=out, command=command)
    except capture.CaptureError as e:  # e.g. no sparse point inside the served bounds: not a map to trust
        return {"figures": dict.fromkeys(keys), "failures": [f"the self-check could not run: {e}"], "report": ""}
    return {"figures": {k: res[k] for k in keys}, "failures": capture.failures(res), "report": str(md)}


def main_build(argv: list[str] | None = None) -> int:
    """`nerfgrad build NAME --data DIR` (images) or `--splat FILE.ply` (a 3D Gaussian Splatting
    scene): a served scene and its report out."""
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg, _ = parse(BuildConfig, argv, prog="nerfgrad build",
                   description="Build a served scene from posed images (--data: read the data, train the NeRF, bake, "
                               "ground truth, head, calibration, evaluation, scene.json, report and a planning smoke "
                               "test) or from a 3D Gaussian Splatting PLY (--splat: the splat's density is baked "
                               "instead of a NeRF's, and the same stages follow).")
    if not one_source(cfg):
        return 2
    if cfg.splats.splat is not None:
        return run_splat_build(cfg, argv, planning=planning_check)
    return run_build(cfg, argv, planning=planning_check, capture=capture_check)
