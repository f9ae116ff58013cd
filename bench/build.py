"""Images to a served scene, timed: ``nerfgrad build`` as a user runs it, judged against issue 15's bars.

    .venv/bin/python -m bench.build lego --data data/nerf_synthetic/lego
    .venv/bin/python -m bench.build lego --data data/nerf_synthetic/lego -- --steps 800   # build flags after --

Runs ``nerfgrad build NAME --data DIR`` in its own process (wall clock from its start to the
installed scene), into ``--work`` (default ``runs/bench-build-NAME/``: the scene is installed in
``<work>/scenes``, never over a shipped one), then ``nerfgrad eval-planning`` on the built scene
with ``--pairs`` (200) seeded start/goal pairs judged against the build's own ground truth, and
writes ``runs/reports/build-NAME.md`` and ``.json``: the time of every stage, the targets with the
measured value beside each, and the stamp (command, commit, machine, load).

What "the bars" are (issue 15, on a 2-core machine): the whole build within ``--minutes`` (20),
test PSNR >= 26 dB over the data's test views, distance MAE (normalised, random points, the
served method, clipped protocol) <= 0.006, median gradient cosine near obstacles >= 0.95, and
planning >= 95% reached with no collision. The build's own PSNR, MAE and cosine are what its
report says; this script only reads them. Not run in CI (minutes of CPU, and the data set).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from bench.harness import ROOT, machine_line, stamp, write_json

#: (key, label, comparison, bar)
BARS = (
    ("wall_min", "images to a served scene, minutes", "<=", None),
    ("test_psnr_db", "test PSNR, dB (every test view)", ">=", 26.0),
    ("distance_mae_norm", "distance MAE, normalised, random points", "<=", 0.006),
    ("gradient_cosine_median", "median gradient cosine within 0.25 of an obstacle", ">=", 0.95),
    ("planning_success", "planning: share of pairs reached", ">=", 0.95),
    ("planning_collisions", "planning: collisions", "<=", 0),
)


def _ok(value: float | None, op: str, bar: float) -> str:
    if value is None:
        return "not measured"
    return "yes" if (value <= bar if op == "<=" else value >= bar) else "**no**"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ours, extra = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    ap = argparse.ArgumentParser(prog="python -m bench.build", description=__doc__.split("\n\n")[0])
    ap.add_argument("name")
    ap.add_argument("--data", required=True, metavar="DIR")
    ap.add_argument("--work", type=Path, default=None, metavar="DIR", help="[default runs/bench-build-NAME]")
    ap.add_argument("--pairs", type=int, default=200, help="planning pairs [default 200]")
    ap.add_argument("--minutes", type=float, default=20.0, help="the time bar [default 20]")
    ap.add_argument("--report", type=Path, default=ROOT / "runs" / "reports", metavar="DIR", help="[default runs/reports/]")
    a = ap.parse_args(ours)
    work = a.work or ROOT / "runs" / f"bench-build-{a.name}"
    scenes, build_work = work / "scenes", work / "build"
    cmd = [sys.executable, "-m", "nerfgrad.cli", "build", a.name, "--data", a.data, "--out", str(scenes),
           "--report", str(work / "reports"), "--work", str(build_work), *extra]
    print(f"[bench.build] {' '.join(cmd[2:])}", flush=True)
    started = stamp("bench.build", argv)  # the commit and load the build ran with, not those at its end
    t0 = time.time()
    rc = subprocess.run(cmd).returncode
    wall = time.time() - t0
    if rc != 0:
        print(f"[bench.build] the build exited {rc}", file=sys.stderr)
        return rc
    summary = json.loads((build_work / "summary.json").read_text())
    out = work / "planning"
    pcmd = [sys.executable, "-m", "nerfgrad.cli", "eval-planning", a.name, "--scenes", str(scenes), "--work",
            str(build_work / "bake"), "--pairs", str(a.pairs), "--plots", "2", "--out", str(out)]
    print(f"[bench.build] {' '.join(pcmd[2:])}", flush=True)
    t1 = time.time()
    prc = subprocess.run(pcmd).returncode
    plan = json.loads((out / f"planning-{a.name}.json").read_text())["summary"] if prc == 0 else None
    m = summary["metrics"]
    measured = {"wall_min": wall / 60, "test_psnr_db": m.get("test_psnr_db"),
                "distance_mae_norm": m.get("distance_mae_norm"), "gradient_cosine_median": m.get("gradient_cosine_median"),
                "planning_success": plan["success_rate"] if plan else None,
                "planning_collisions": plan["collisions"] if plan else None}
    shown = [str(Path(c).relative_to(ROOT)) if c.startswith(str(ROOT) + "/") else c for c in cmd[3:]]
    payload = {"name": a.name, "build_command": "nerfgrad " + " ".join(shown), "wall_s": round(wall, 1),
               "times_s": summary["times_s"], "measured": measured, "nerf_steps": summary.get("nerf_steps"),
               "held_out_accuracy": m.get("held_out_accuracy"), "distance_method": m.get("distance_method"),
               "planning": plan, "planning_wall_s": round(time.time() - t1, 1),
               "stamp": started, "load_at_end": stamp("bench.build", argv)["load"]}
    write_json(a.report / f"build-{a.name}.json", payload)
    _write_md(a.report / f"build-{a.name}.md", payload, a.minutes)
    print(f"[bench.build] wrote {a.report / f'build-{a.name}.md'}", flush=True)
    return 0


def rewrite(json_path: Path, minutes: float = 20.0) -> Path:
    """The Markdown of a finished run again from its JSON (e.g. after a change to this layout)."""
    payload = json.loads(json_path.read_text())
    md = json_path.with_suffix(".md")
    _write_md(md, payload, minutes)
    return md


def _write_md(path: Path, p: dict, minutes: float) -> None:
    st = p["stamp"]
    lines = [f"# Building `{p['name']}` from images: stage times and the bars", "",
             f"Command: `{st['command']}` · commit {st['commit']}{' (uncommitted changes)' if st['dirty'] else ''} · "
             f"machine: {machine_line()} · {st['date']}", ""] + ([f"Note: {p['note']}.", ""] if p.get("note") else []) + [

             f"The build: `{p['build_command']}` ({p['nerf_steps']} NeRF steps), then `nerfgrad eval-planning` "
             f"({p['planning']['pairs'] if p['planning'] else '?'} pairs, {p['planning_wall_s']} s, not part of the "
             "build's time).", "",
             "| target | bar | measured | met |", "|---|---|---|---|"]
    for key, label, op, bar in BARS:
        bar = minutes if key == "wall_min" else bar
        v = p["measured"][key]
        shown = "n/a" if v is None else (f"{v:.4f}" if isinstance(v, float) and v < 1 else
                                         f"{v:.2f}" if isinstance(v, float) else str(v))
        lines.append(f"| {label} | {op} {bar:g} | {shown} | {_ok(v, op, bar)} |")
    acc = p["held_out_accuracy"]
    lines += ["", f"Held-out occupancy accuracy: {acc if acc is None else round(acc, 4)}; served distance method: "
              f"{p['distance_method']}.", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in p["times_s"].items()]
    lines += [f"| **all (wall clock)** | **{p['wall_s']}** |", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
