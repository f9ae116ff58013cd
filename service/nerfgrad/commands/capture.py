"""``nerfgrad eval-capture NAME --data DIR``: a served scene judged by its own capture's sparse
points and sight lines (:mod:`nerfgrad.evaluation.capture`)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass

from nerfgrad.commands.flags import REPORTS, optional_dir, parse, scene_name, scenes_dir
from nerfgrad.evaluation import capture
from nerfgrad.settings import check, setting


@dataclass(kw_only=True)
class CaptureCommand:
    """``nerfgrad eval-capture``'s flags."""

    scene: str = scene_name("floor")
    data: str = setting(metavar="DIR", help="the capture: transforms.json and its COLMAP sparse model "
                                            "(colmap/sparse/0, as ns-process-data writes it, or sparse/0)")
    scenes: str | None = scenes_dir()
    method: str | None = setting(None, metavar="METHOD", none="", default_text="the scene's",
                                 help="distance method to judge (bisection, logit, table)")
    margin: float = setting(0.02, min=1e-4, max=1.0, metavar="MARGIN", help="false-free margin, world units")
    queries: int = setting(20_000, min=1, metavar="N", help="points near the sparse points for the lower bound")
    lines: int = setting(4000, min=1, metavar="N", help="sight lines (camera to observed point) sampled")
    samples: int = setting(16, min=1, metavar="N", help="samples along each sight line")
    seed: int = setting(3803, metavar="SEED", help="seed of the query points and the sight lines")
    slice_z: float | None = setting(None, metavar="Z", default_text="above the points' median height",
                                    help="the picture's horizontal plane")
    slice_y: float | None = setting(None, metavar="Y", default_text="the points' median y",
                                    help="the picture's vertical plane")
    truth: str | None = optional_dir("environment.json beside the capture, if any",
                                     "the capture's exact shapes (python -m tools.synth phone), for the exact "
                                     "figures beside the bound", metavar="FILE")
    out: str = setting(REPORTS, metavar="DIR", help="where capture-NAME.md, .json and .png go")
    threads: int = setting(2, min=1, help="torch threads")

    def __post_init__(self) -> None:
        check(self)


def _command(argv: Sequence[str] | None) -> str:
    return "nerfgrad eval-capture " + " ".join(sys.argv[1:] if argv is None else argv)


def main_eval_capture(argv: list[str] | None = None) -> int:
    """`nerfgrad eval-capture NAME --data DIR`: see nerfgrad.evaluation.capture."""
    prog = "nerfgrad eval-capture"
    a, _ = parse(CaptureCommand, argv, prog=prog, description=capture.__doc__.split("\n\n")[0])
    import torch

    from nerfgrad.scene import SceneError

    torch.set_num_threads(a.threads)
    try:
        res, md = capture.check_scene(a.scene, a.data, scenes=a.scenes, method=a.method, margin=a.margin,
                                      queries=a.queries, lines=a.lines, samples=a.samples, seed=a.seed,
                                      slice_z=a.slice_z, slice_y=a.slice_y, truth_file=a.truth, out=a.out,
                                      command=_command(argv))
    except (capture.CaptureError, SceneError) as e:  # a bad capture or scene: one line, nothing written
        print(f"{prog}: {' '.join(str(e).splitlines())}", file=sys.stderr)
        return 2
    print(capture.summary_line(a.scene, res, md))
    return 0
