"""How strongly the obstacle policy should push in a scene: a sweep of the RMP's repulsion
(``obstacle_eta_rep``, ``obstacle_nu_rep``) through ``nerfgrad eval-planning``, on seeds other
than the reported evaluation's.

    .venv/bin/python -m bench.rmp_sweep floor --truth data/synth/floor/environment.json
    .venv/bin/python -m bench.rmp_sweep floor --scenes runs/bench-build-floor/scenes --seeds 1,2 --pairs 100

Why: the default repulsion (eta 30, nu 0.08, docs/rmp.md) was chosen on Lego, an object seen
from outside with wide free space around it. Among obstacles it stops a robot in front of a
0.30-wide gate: at 0.15 from each post the push back along the way through outweighs the goal's
pull, and the robot stalls in the opening. A weaker, shorter-range push threads it, and the sweep
says what that costs in collisions. The seeds are not the evaluation's (seed 0), so the chosen
values are not fitted to the pairs they are reported on; the chosen row goes into the scene's
``scene.json`` ``rmp``, which the server and ``eval-planning`` both read.

Writes reports/rmp-sweep-NAME.{md,json}: per setting, success and collisions summed over the
seeds; the choice is the most successes among settings with no ground-truth collision (among all
settings where every one has some), then the fewest collisions, then the fewest stalls.
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
from pathlib import Path

from tqdm import tqdm

from bench.harness import ROOT, machine_line, stamp
from nerfgrad.evaluation.planning import main_eval_planning


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.rmp_sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("--scenes", default=None, metavar="DIR", help="scenes dir [default: the repository's scenes/]")
    ap.add_argument("--truth", default=None, metavar="FILE", help="judge against exact shapes (eval-planning --truth)")
    ap.add_argument("--work", default=None, metavar="DIR", help="judge against this bake (eval-planning --work)")
    ap.add_argument("--eta", default="30,15,10", help="obstacle_eta_rep values [default 30,15,10]")
    ap.add_argument("--nu", default="0.08,0.05,0.04", help="obstacle_nu_rep values, world units [default 0.08,0.05,0.04]")
    ap.add_argument("--seeds", default="1,2", help="pair seeds, not the evaluation's 0 [default 1,2]")
    ap.add_argument("--pairs", type=int, default=100, help="pairs per seed [default 100]")
    ap.add_argument("--out", type=Path, default=ROOT / "reports", metavar="DIR")
    a = ap.parse_args(argv)
    st = stamp("bench.rmp_sweep", argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    grid = list(itertools.product((float(v) for v in a.eta.split(",")), (float(v) for v in a.nu.split(","))))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        bar = tqdm(total=len(grid) * len(seeds), desc=f"rmp sweep {a.scene}", unit="run")
        for eta, nu in grid:
            row = {"obstacle_eta_rep": eta, "obstacle_nu_rep": nu, "pairs": 0, "successes": 0, "collisions": 0,
                   "stalled": 0, "passage_pairs": 0, "passage_successes": 0}
            for seed in seeds:
                argv_e = [a.scene, "--seed", str(seed), "--pairs", str(a.pairs), "--out", tmp, "--no-progress",
                          "--plots", "0", "--bench-steps", "2", "--threads", "1",
                          "--params", json.dumps({"obstacle_eta_rep": eta, "obstacle_nu_rep": nu})]
                argv_e += ["--scenes", a.scenes] if a.scenes else []
                argv_e += ["--truth", a.truth] if a.truth else []
                argv_e += ["--work", a.work] if a.work else []
                main_eval_planning(argv_e)
                name = a.scene + ("-exact" if a.truth else "")
                rep = json.loads((Path(tmp) / f"planning-{name}.json").read_text())
                s, per = rep["summary"], rep["per_pair"]
                row["pairs"] += s["pairs"]
                row["successes"] += sum(p["success"] for p in per)
                row["collisions"] += s["collisions"]
                row["stalled"] += s["status"]["stalled"]
                row["passage_pairs"] += sum(p.get("passage", False) for p in per)
                row["passage_successes"] += sum(p["success"] for p in per if p.get("passage", False))
                bar.update(1)
            rows.append(row)
        bar.close()
    clean = [r for r in rows if r["collisions"] == 0]
    best = max(clean or rows, key=lambda r: (r["successes"], -r["collisions"], -r["stalled"]))
    out = {"scene": a.scene, "seeds": seeds, "rows": rows, "chosen": best, "stamp": st}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / f"rmp-sweep-{a.scene}.json").write_text(json.dumps(out, indent=1))
    lines = [f"# Obstacle repulsion on `{a.scene}`: a sweep", "",
             f"Command: `{st['command']}` · commit {st['commit']} · machine: {machine_line()}", "",
             f"Seeds {seeds} ({a.pairs} pairs each; the reported evaluation uses seed 0), judged against "
             + ("the exact shapes" if a.truth else "the bake") + ". The choice: the most successes with no "
             "ground-truth collision (among all where none is clean), then the fewest collisions, then the fewest "
             "stalls.", "",
             "| obstacle_eta_rep | obstacle_nu_rep | success | collisions | stalled | through a passage |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        mark = " **(chosen)**" if r is best else ""
        pas = f"{r['passage_successes']} of {r['passage_pairs']}" if r["passage_pairs"] else "-"
        lines.append(f"| {r['obstacle_eta_rep']:g} | {r['obstacle_nu_rep']:g}{mark} | "
                     f"{r['successes'] / r['pairs']:.1%} | {r['collisions']} | {r['stalled']} | {pas} |")
    (a.out / f"rmp-sweep-{a.scene}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
