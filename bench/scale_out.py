"""Replicas behind nginx: one drained under load, and a scene swapped under load.

    .venv/bin/python -m bench.scale_out                 # Lego, 3 replicas, 8 REST clients, 16 Plan streams
    .venv/bin/python -m bench.scale_out --quick         # the demo scene, small and short (what CI could run)

``--replicas`` `nerfgrad serve` processes (one torch thread each, a 4 GiB address-space cap
each) on loopback, behind Debian's nginx configured from deploy/nginx (tools.testing.Balancer).
Then the two drills of tools.drills:

- **drain**: ``--rest-clients`` threads call esdf (4 points) through the balancer in a loop and
  ``--streams`` Plan streams run a point robot at 50 Hz (``plan_stream(..., reconnect=True)``);
  after ``--before`` s one replica gets SIGTERM; the load goes on ``--after`` s more. Reported:
  unary calls made, failed and retried (by the client, by nginx), stream steps, streams that
  failed or reconnected, the longest gap between two answers a stream saw, and a timeline.
- **swap**: the scene's weights are replaced by another version and back ``--swaps`` times in a
  scenes dir every replica polls (``--scenes-poll-s 0.5``) while ``--swap-clients`` clients (half
  REST, half gRPC) ask for distances through the balancer; every answer is checked against the
  reference of the version it names. Reported: answers, failed, mixed-version, /readyz answers
  that were not 200, the longest time until every replica served a new version.

Targets (issue "scale out"): 0 failed unary calls and every stream resumed in the drain; 0 failed
or mixed-version answers in the swap. Writes runs/reports/scale-out.{json,md,png}; exit 1 when a
target is missed. The machine's 2 cores run 3 replicas, nginx and every client: the rates are
this run's, the counts are what the targets are about.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from bench.harness import ROOT, bench_scene, machine_line, stamp, write_json
from tools import drills
from nerfgrad.scene import load_scene
from tools.testing import cluster, find_nginx

def run(a: argparse.Namespace, scenes: Path, name: str) -> dict[str, Any]:
    s = load_scene(scenes, name)
    lo, hi = np.asarray(s.bounds.lo), np.asarray(s.bounds.hi)
    start, goal = (lo + 0.15 * (hi - lo)).tolist(), (hi - 0.15 * (hi - lo)).tolist()
    rng = np.random.default_rng(0)
    points = rng.uniform(lo, hi, (4, 3)).astype(np.float32)
    out: dict[str, Any] = {"scene": name, "replicas": a.replicas, "start": start, "goal": goal}
    print(f"drain: {a.replicas} replicas of {name}, {a.rest_clients} REST clients, {a.streams} Plan streams", flush=True)
    with cluster(scenes, a.replicas) as (replicas, lb):
        d = drills.drain(lb, replicas[0], name, points, start, goal, rest_clients=a.rest_clients, streams=a.streams,
                         before_s=a.before, after_s=a.after, period_s=a.period, rest_period_s=a.rest_period)
        out["served_by_survivors"] = [drills.requests_served(r.http_url, "rest", drills.ESDF_ENDPOINT) for r in replicas[1:]]
    out["drain"] = d.to_dict()
    print(f"swap: {a.swaps} swaps under {a.swap_clients} clients", flush=True)
    with tempfile.TemporaryDirectory(prefix="nerfgrad-swap-") as tmp:
        live = Path(tmp) / "scenes"
        shutil.copytree(scenes / name, live / name)
        with cluster(live, a.replicas, poll_s=0.5) as (replicas, lb):
            w = drills.swap(lb, replicas, live, name, rng.uniform(lo, hi, (16, 3)).astype(np.float32),
                            clients=a.swap_clients, swaps=a.swaps)
    out["swap"] = w.to_dict()
    out["targets_met"] = (d.unary_failed == 0 and d.streams_failed == 0 and d.streams_reconnected >= 1
                          and w.failed == 0 and w.mixed == 0 and w.swaps == a.swaps)
    return out


def picture(r: dict[str, Any], path: Path) -> Path:
    """Answers per second through the balancer over the drain, the SIGTERM marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = r["drain"]
    tl = np.asarray(d["timeline"], float).reshape(-1, 2) / drills.TIMELINE_BIN_S
    t = np.arange(len(tl)) * drills.TIMELINE_BIN_S
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=110)
    ax.plot(t, tl[:, 0], label=f"unary esdf ({d['rest_clients']} REST clients)")
    ax.plot(t, tl[:, 1], label=f"Plan stream steps ({d['streams']} streams)")
    ax.axvline(d["drain_at_s"], color="k", ls="--", lw=1)
    ax.text(d["drain_at_s"], ax.get_ylim()[1] * 0.95, " SIGTERM to one replica", va="top", fontsize=8)
    ax.set_xlabel("s from the start of the load")
    ax.set_ylabel("answers / s")
    ax.set_title(f"{r['replicas']} replicas of {r['scene']} behind nginx: "
                 f"{d['unary_failed']} failed unary calls, {d['streams_failed']} failed streams", fontsize=9)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def markdown(r: dict[str, Any]) -> str:
    s, d, w = r["stamp"], r["drain"], r["swap"]
    rate = d["stream_steps"] / max(d["streams"] * len(d["timeline"]) * drills.TIMELINE_BIN_S, 1e-9)
    pacing = "back to back" if not d["rest_period_s"] else f"one call every {d['rest_period_s'] * 1000:.0f} ms"
    lines = [f"# Scale out: {r['replicas']} replicas of `{r['scene']}` behind nginx", "",
             f"Command: `{s['command']}` · commit {s['commit']}{' (dirty tree)' if s.get('dirty') else ''} · "
             f"machine: {machine_line()} · {s['date']}", "",
             "## One replica drained under load", "",
             f"{d['rest_clients']} REST clients (esdf, 4 points, nerfgrad_client.Client, 5 retries, "
             f"{pacing}) and "
             f"{d['streams']} Plan streams (a point robot, one state every {d['period_s'] * 1000:.0f} ms plus the answer's "
             "time, `plan_stream(..., reconnect=True)`), all through "
             f"nginx; SIGTERM to one replica {d['drain_at_s']:.1f} s in. REST calls the other replicas answered "
             f"(their /metrics): {', '.join(f'{x:.0f}' for x in r['served_by_survivors'])}.", "",
             "| figure | value |", "|---|---|",
             f"| unary calls made | {d['unary_calls']} |",
             f"| **unary calls failed** | **{d['unary_failed']}** |",
             f"| unary attempts repeated by the client | {d['unary_retried_by_client']} |",
             f"| requests nginx sent on to another replica | {d['retried_by_nginx']} |",
             f"| longest unary call (retries included) | {d['longest_unary_s'] * 1000:.0f} ms |",
             f"| Plan stream steps | {d['stream_steps']} ({rate:.1f} per stream per s; asked: at most "
             f"{1 / d['period_s']:.0f}) |",
             f"| **streams failed** | **{d['streams_failed']}** |",
             f"| streams that reconnected (resumed on another replica) | {d['streams_reconnected']} of {d['streams']} |",
             f"| reconnections | {d['reconnects']} |",
             f"| **longest gap between two answers a stream saw** | **{d['longest_stream_gap_s'] * 1000:.0f} ms** |",
             f"| ... across a reconnection / between two answers on one stream | "
             f"{d['longest_reconnect_gap_s'] * 1000:.0f} ms / {d['longest_steady_gap_s'] * 1000:.0f} ms |",
             f"| drained replica's exit status, time to exit | {d['victim_exit']}, {d['victim_exit_s']:.1f} s |", "",
             "![drain](scale-out.png)", "",
             "## A scene swapped under load", "",
             f"The scene's weights replaced by another version and back, {w['swaps']} times, in the scenes dir every "
             "replica polls (`--scenes-poll-s 0.5`), under clients calling esdf through nginx (half REST, half gRPC); "
             "every answer checked against the reference of the version it names (computed from the files).", "",
             "| figure | value |", "|---|---|",
             f"| answers | {w['answers']} ({', '.join(f'{v}: {n}' for v, n in w['by_version'].items())}) |",
             f"| **failed answers** | **{w['failed']}** |",
             f"| **mixed-version answers** | **{w['mixed']}** |",
             f"| /readyz answers other than 200 (each replica, every 50 ms) | {w['readyz_not_200']} |",
             f"| longest time from the files' change to every replica serving it | {w['longest_swap_s']:.1f} s |", "",
             f"Targets met: **{'yes' if r['targets_met'] else 'no'}**.", ""]
    errors = d["errors"][:5] + w["errors"][:5]
    if errors:
        lines += ["Errors seen (first few):", "", *[f"- `{e}`" for e in errors], ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.scale_out", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=Path, default=None, help="scenes dir [default scenes/]")
    ap.add_argument("--scene", default="lego", help="scene [default lego]")
    ap.add_argument("--quick", action="store_true", help="the demo scene, small load, short drills")
    ap.add_argument("--replicas", type=int, default=3)
    ap.add_argument("--rest-clients", type=int, default=8)
    ap.add_argument("--streams", type=int, default=16)
    ap.add_argument("--before", type=float, default=10.0, help="seconds of load before the SIGTERM [10]")
    ap.add_argument("--after", type=float, default=10.0, help="seconds of load after it [10]")
    ap.add_argument("--period", type=float, default=0.02, help="a stream's control period, s [0.02: 50 Hz]")
    ap.add_argument("--rest-period", type=float, default=0.0,
                    help="a REST client's wait between calls, s [0: none, as much load as it makes]")
    ap.add_argument("--swaps", type=int, default=4)
    ap.add_argument("--swap-clients", type=int, default=8)
    ap.add_argument("--json", type=Path, default=None, help="[default runs/reports/scale-out.json]")
    a = ap.parse_args(argv)
    if find_nginx() is None:
        ap.error("nginx is not installed (Debian: apt-get install nginx)")
    if a.quick:
        a.rest_clients, a.streams, a.before, a.after, a.swaps, a.swap_clients = 2, 4, 2.0, 2.0, 2, 2
    a.json = a.json or ROOT / "runs" / "reports" / ("scale-out-quick.json" if a.quick else "scale-out.json")
    st = stamp("bench.scale_out", argv)
    with bench_scene(a.scenes or (None if a.quick else ROOT / "scenes"), None if a.quick else a.scene,
                     demo=a.quick) as (scenes, name):
        r = run(a, scenes, name)
    r["stamp"] = st
    write_json(a.json, r)
    picture(r, a.json.with_suffix(".png"))
    md = markdown(r).replace("scale-out.png", a.json.with_suffix(".png").name)
    a.json.with_suffix(".md").write_text(md)
    print(md)
    return 0 if r["targets_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
