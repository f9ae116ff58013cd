"""`python -m tools.synth NAME --out DIR`: render an environment's data set and write its ground truth.

`python -m tools.synth depth ...` and `... seed-truth ...`: a NeRF's depth against the exact
geometry, and a NeRF started from it (:mod:`tools.synth.depth`). `python -m tools.synth splat NAME
--out DIR`: a 3D Gaussian Splatting PLY of the environment's exact shapes (:mod:`tools.synth.splat`).
`python -m tools.synth phone NAME --out DIR`: the environment as a phone video through COLMAP, with
its sparse model (:mod:`tools.synth.phone`)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from tools.synth.environments import ENVIRONMENTS
from tools.synth.render import write_dataset


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["depth"]:
        from tools.synth.depth import main_depth
        return main_depth(argv[1:])
    if argv[:1] == ["splat"]:
        from tools.synth.splat import main_splat
        return main_splat(argv[1:])
    if argv[:1] == ["phone"]:
        from tools.synth.phone import main_phone
        return main_phone(argv[1:])
    if argv[:1] == ["seed-truth"]:
        from tools.synth.depth import seed_truth
        seed_truth(argv[1:])
        return 0
    ap = argparse.ArgumentParser(prog="python -m tools.synth", description=__doc__)
    ap.add_argument("name", choices=sorted(ENVIRONMENTS))
    ap.add_argument("--out", type=Path, required=True, metavar="DIR")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=200, metavar="PX", help="image width and height [default 200]")
    ap.add_argument("--train", type=int, default=100)
    ap.add_argument("--val", type=int, default=10)
    ap.add_argument("--test", type=int, default=200)
    ap.add_argument("--checker-dark", type=float, default=None, metavar="B",
                    help="brightness of the texture's dark checker cells, in (0, 1] [default: the environment's "
                         "own, 0.2 for room (ROOM_CONTRAST), 0.35 for the others (CONTRAST)]")
    a = ap.parse_args(argv)
    env = ENVIRONMENTS[a.name](a.seed)
    if a.checker_dark is not None:
        if not 0.0 < a.checker_dark <= 1.0:
            ap.error(f"--checker-dark {a.checker_dark:g}: expected a brightness in (0, 1]")
        env = replace(env, checker_dark=a.checker_dark)
    out = write_dataset(env, a.out, a.size, {"train": a.train, "val": a.val, "test": a.test})
    print(f"wrote {out}: {a.train} train, {a.val} val, {a.test} test views at {a.size}x{a.size}, mesh.ply, environment.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
