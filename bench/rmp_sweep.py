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

``--goal-beta`` sweeps the goal attractor's damping as well. Why: the default attractor is
underdamped (docs/rmp.md; it overshoots a goal by ~0.15 units when it arrives at cruise speed,
which lets a purely reactive robot swing past a face's edge). A guided robot needs no swing, and
in a room a goal lies a tenth of a unit from a wall: an overshoot carries the robot to the wall,
where the served distance is least sure of itself.

Writes runs/reports/rmp-sweep-NAME.{md,json}: per setting, success and collisions summed over the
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
from nerfgrad.commands.evaluate import main_eval_planning


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.rmp_sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("--scenes", default=None, metavar="DIR", help="scenes dir [default: the repository's scenes/]")
    ap.add_argument("--truth", default=None, metavar="FILE", help="judge against exact shapes (eval-planning --truth)")
    ap.add_argument("--work", default=None, metavar="DIR", help="judge against this bake (eval-planning --work)")
    ap.add_argument("--eta", default="30,15,10", help="obstacle_eta_rep values [default 30,15,10]")
    ap.add_argument("--nu", default="0.08,0.05,0.04", help="obstacle_nu_rep values, world units [default 0.08,0.05,0.04]")
    ap.add_argument("--goal-beta", default=None, metavar="VALUES",
                    help="goal_beta values, 1/s, swept too (e.g. 1.5,3) [default: the scene's own, not swept]")
    ap.add_argument("--seeds", default="1,2", help="pair seeds, not the evaluation's 0 [default 1,2]")
    ap.add_argument("--pairs", type=int, default=100, help="pairs per seed [default 100]")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "reports", metavar="DIR")
    a = ap.parse_args(argv)
    st = stamp("bench.rmp_sweep", argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    betas: list[float | None] = [float(v) for v in a.goal_beta.split(",")] if a.goal_beta else [None]
    grid = list(itertools.product((float(v) for v in a.eta.split(",")), (float(v) for v in a.nu.split(",")), betas))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        bar = tqdm(total=len(grid) * len(seeds), desc=f"rmp sweep {a.scene}", unit="run")
        for eta, nu, beta in grid:
            params = {"obstacle_eta_rep": eta, "obstacle_nu_rep": nu} | ({"goal_beta": beta} if beta is not None else {})
            row = {**params, "pairs": 0, "successes": 0, "collisions": 0,
                   "stalled": 0, "passage_pairs": 0, "passage_successes": 0}
            for seed in seeds:
                argv_e = [a.scene, "--seed", str(seed), "--pairs", str(a.pairs), "--out", tmp, "--no-progress",
                          "--plots", "0", "--bench-steps", "2", "--threads", "1",
                          "--params", json.dumps(params)]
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
    best = choose(rows)
    out = {"scene": a.scene, "seeds": seeds, "rows": rows, "chosen": best, "stamp": st}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / f"rmp-sweep-{a.scene}.json").write_text(json.dumps(out, indent=1))
    swept_beta = a.goal_beta is not None
    lines = [f"# Obstacle repulsion{' and goal damping' if swept_beta else ''} on `{a.scene}`: a sweep", "",
             f"Command: `{st['command']}` · commit {st['commit']} · machine: {machine_line()}", "",
             f"Seeds {seeds} ({a.pairs} pairs each; the reported evaluation uses seed 0), judged against "
             + ("the exact shapes" if a.truth else "the bake") + ". The choice: the most successes with no "
             "ground-truth collision (among all where none is clean), then the fewest collisions, then the fewest "
             "stalls.", "",
             "| obstacle_eta_rep | obstacle_nu_rep |" + (" goal_beta |" if swept_beta else "")
             + " success | collisions | stalled | through a passage |",
             "|---:|---:|" + ("---:|" if swept_beta else "") + "---:|---:|---:|---:|"]
    for r in rows:
        mark = " **(chosen)**" if r is best else ""
        pas = f"{r['passage_successes']} of {r['passage_pairs']}" if r["passage_pairs"] else "-"
        beta = f" {r['goal_beta']:g} |" if swept_beta else ""
        lines.append(f"| {r['obstacle_eta_rep']:g} | {r['obstacle_nu_rep']:g}{mark} |{beta} "
                     f"{r['successes'] / r['pairs']:.1%} | {r['collisions']} | {r['stalled']} | {pas} |")
    (a.out / f"rmp-sweep-{a.scene}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def choose(rows: list[dict]) -> dict:
    """The sweep's pick: the most successes among settings with no ground-truth collision (among
    all settings where every one has some), then the fewest collisions, then the fewest stalls.
    Why collisions first: a setting that reaches more by grazing the true shapes is not safer."""
    clean = [r for r in rows if r["collisions"] == 0]
    return max(clean or rows, key=lambda r: (r["successes"], -r["collisions"], -r["stalled"]))


if __name__ == "__main__":
    raise SystemExit(main())
