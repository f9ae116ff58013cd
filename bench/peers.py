"""Peers benchmark (issue 8): nerfgrad's served head against what a planner would use instead,
side by side in one run, on one seeded query set, with the command that reproduces it.

    .venv/bin/python -m bench.peers                 # scenes/lego + runs/bake-lego -> runs/reports/peers.md
    .venv/bin/python -m bench.peers --quick         # smoke run: small sets, coarse grids, short service run
    .venv/bin/python -m bench.peers --scenes DIR --scene NAME --nerf DIR --work DIR --out DIR

Needs a finished `nerfgrad bake` (the scene and its work dir: the baked densities, the chosen
threshold, the kd-tree ground truth) and the NeRF artifact the scene was baked from.

The methods, the query set and the accuracy metrics are nerfgrad.evaluation.peers' (its
docstring says how each is made); this module times them, runs the service part and writes the
report (runs/reports/peers.md by default, peers.json and the figures; reports/peers.md is the one the docs show).

The service part runs `nerfgrad serve` in a subprocess (tools.testing.serve_process, REST and
gRPC in one process), drives REST with bench.http1's load generator and gRPC with the asyncio
client: C closed-loop clients, each sending one gradient request of ``--service-points`` points
at a time, batching on and off. Client and server share the machine's cores.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from bench import http1
from bench.harness import (
    ROOT,
    add_bake_options,
    bake_work_dir,
    closed_loop,
    command,
    git_commit,
    load_snapshot,
    machine_line,
    stamp,
    time_calls,
    write_json,
)
from nerfgrad.pipeline.evaluate import cosine_stats
from nerfgrad.engine import Engine
from nerfgrad.evaluation import peers as baselines
from nerfgrad.evaluation.peers import (
    STENCILS,
    Method,
    QuerySet,
    accuracy,
    chunked,
    grid_method,
    kdtree_method,
    nerf_density,
    nerf_density_bytes,
    nerfgrad_method,
    sampling_method,
    sampling_query,
    stencil,
)
from tools.testing import serve_process

# --- measurement ------------------------------------------------------------------------------

def throughput(m: Method, qs: QuerySet, batches: list[int], min_time: float, max_calls: int, cap_s: float,
               bar: tqdm) -> dict[int, dict]:
    """points/s per batch size (ascending); a batch whose estimated call exceeds cap_s is skipped."""
    m.query(qs.batch(min(256, batches[0] if batches else 256)))  # first-call costs
    out: dict[int, dict] = {}
    rate = None
    for b in sorted(batches):
        x = qs.batch(b)
        est = b / rate if rate else 0.0
        if est > cap_s:
            out[b] = {"skipped": True, "est_call_s": est}
            bar.update()
            continue
        if est < 2.0:
            m.query(x)  # warm at this size (allocator growth); too dear for the slow ones
        ts = time_calls(lambda: m.query(x), seconds=min_time, max_calls=max_calls, warmup=0)
        rate = b / min(ts)  # best of the calls: other jobs on a shared machine only ever add time
        out[b] = {"points_per_s": rate, "best_call_s": float(min(ts)), "median_call_s": float(np.median(ts)),
                  "calls": len(ts)}
        bar.update()
    return out


# --- service ----------------------------------------------------------------------------------

def service_bench(scenes: Path, scene: str, qs: QuerySet, levels: list[int], seconds: float, points: int,
                  threads: int) -> dict:
    """points/s against concurrent clients: REST (bench.http1's load generator: raw HTTP/1.1,
    cheaper than any client library) and gRPC (unary Gradient through
    nerfgrad_client.AsyncGrpcClient, harness.closed_loop), batching on and off, one server each
    (`nerfgrad serve`, which serves both protocols)."""
    from nerfgrad_client import AsyncGrpcClient

    pts = qs.near_x[np.random.default_rng(99).integers(0, len(qs.near_x), points)].astype(np.float64)
    req = http1.request("POST", f"/scenes/{scene}/gradient", json.dumps({"points": pts.tolist()}).encode(),
                        {"Content-Type": "application/json"})

    async def grpc_levels(target: str, bar: tqdm) -> dict:
        out = {}
        async with AsyncGrpcClient(target, timeout=120, retries=0) as client:
            for c in levels:
                out[c] = await closed_loop(lambda i: client.gradient(scene, pts), c, seconds)
                bar.update()
        return out

    res: dict = {"points_per_request": points, "duration_s": seconds, "server_threads": threads}
    with tqdm(total=4 * len(levels), desc="service (REST + gRPC, batching on/off)") as bar:
        for label, extra in (("batching on", []), ("batching off", ["--no-batching"])):
            with serve_process(scenes, ["--threads", str(threads), *extra]) as srv:
                res[label] = {"REST": {}, "gRPC": asyncio.run(grpc_levels(srv.grpc_target, bar))}
                for c in levels:
                    res[label]["REST"][c] = asyncio.run(http1.load(srv.port, req, c, seconds))
                    bar.update()
                for proto in ("REST", "gRPC"):
                    for r in res[label][proto].values():
                        r["points_per_s"] = r["rps"] * points
    return res


# --- report -----------------------------------------------------------------------------------

def _fmt_rate(v: dict | None) -> str:
    if v is None:
        return "–"
    if v.get("skipped"):
        return f"not run (est. {v['est_call_s']:.0f} s/call)"
    return f"{v['points_per_s']:,.0f}"


def _fmt_bytes(b: int) -> str:
    for unit, k in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if b >= k:
            return f"{b / k:.3g} {unit}"
    return f"{b} B"


def _best_rate(r: dict) -> float:
    return max((v["points_per_s"] for v in r["throughput"].values() if not v.get("skipped")), default=float("nan"))


def _rate_at(r: dict, b: int) -> float:
    v = r["throughput"].get(b)
    return float("nan") if v is None or v.get("skipped") else v["points_per_s"]


def findings(res: dict) -> list[str]:
    """Plain sentences: the targets, and where a classical method wins and by how much."""
    out = []

    # target 1: >= 10x the sampling throughput at equal or better gradient accuracy
    rho_best = res.get("stencil_radius_sweep", {})
    ng = [r for r in res["methods"] if r["family"] == "nerfgrad"]
    for r in (x for x in res["methods"] if x["family"] == "sampling"):
        s = r["extra"]["S"]
        bs = [b for b in res["table_batches"]
              if _rate_at(r, b) == _rate_at(r, b) and all(_rate_at(n, b) == _rate_at(n, b) for n in ng)]
        if not bs:
            out.append(f"Target 1, S={s}: not timed at a table batch size together with nerfgrad.")
            continue
        cos_s = max([r["accuracy"]["cosine"]["median"]] + [v["cosine_median"] for v in rho_best.get(str(s), {}).values()])
        parts = []
        for n in ng:
            cos_n = n["accuracy"]["cosine"]["median"]
            speeds = {b: _rate_at(n, b) / _rate_at(r, b) for b in bs}
            met = [b for b, v in speeds.items() if v >= 10 and cos_n >= cos_s]
            verdict = ("met at every batch" if len(met) == len(bs) else
                       f"met at batch {', '.join(map(str, met))} only" if met else
                       "not met (" + " and ".join(w for w, bad in (("under 10x", max(speeds.values()) < 10),
                                                                    ("a lower cosine", cos_n < cos_s)) if bad) + ")")
            parts.append(f"{n['name']}: " + ", ".join(f"{v:,.1f}x the points/s at batch {b}" for b, v in speeds.items())
                         + f", median cosine {cos_n:.3f}, {verdict}")
        out.append(f"Target 1, S={s} (sampling's median cosine {cos_s:.3f}, its best over the table and the stencil "
                   "radii tried): " + "; ".join(parts) + ".")
    # target 2: at most 1/100 the memory of the dense grid that matches its accuracy
    grids = sorted((r for r in res["methods"] if r["family"] == "grid"), key=lambda r: r["extra"]["res"])
    for n in ng:
        nm = n["name"]
        mae_n, cos_n = n["accuracy"]["mae_clipped"], n["accuracy"]["cosine"]["median"]
        match = next((g for g in grids if g["accuracy"]["mae_clipped"] <= mae_n), None)
        if match is None:
            out.append(f"Target 2 ({nm}): no grid up to {grids[-1]['extra']['res']}^3 matches its clipped MAE "
                       f"{mae_n:.4f}; its memory is {n['memory_bytes'] / grids[-1]['memory_bytes']:.2e} of the finest.")
            continue
        ratio = n["memory_bytes"] / match["memory_bytes"]
        coarser = " (the coarsest grid tried: a coarser one might match too)" if match is grids[0] else ""
        out.append(f"Target 2 ({nm}, clipped MAE {mae_n:.4f}, cosine {cos_n:.3f}): the coarsest grid at least as accurate "
                   f"is {match['name']}{coarser}, MAE {match['accuracy']['mae_clipped']:.4f}, cosine "
                   f"{match['accuracy']['cosine']['median']:.3f}, {_fmt_bytes(match['memory_bytes'])}; nerfgrad needs "
                   f"{f'1/{1 / ratio:,.0f}' if ratio < 1 else f'{ratio:.3g}x'} of its memory "
                   f"({_fmt_bytes(n['memory_bytes'])}; the target is 1/100 or less). {'Met' if ratio <= 0.01 else 'Not met'}.")
    fr = [r["extra"]["mlp_fraction"] for r in res["methods"] if "mlp_fraction" in r["extra"]]
    if fr:
        out.append(f"NeRF sampling is as fast as it is because the NeRF's occupancy grid lets only "
                   f"{min(fr):.0%}-{max(fr):.0%} of its stencil points (on the 4096-point timing batch) reach the MLP: "
                   f"density is 0 outside the grid by definition. A NeRF without such a grid would run about "
                   f"{1 / max(float(np.mean(fr)), 1e-9):.0f}x as many MLP evaluations per query.")
    # where classical methods win: against the best nerfgrad variant on each axis
    peak = {r["name"]: max((_rate_at(r, b), b) for b in res["table_batches"] if _rate_at(r, b) == _rate_at(r, b))
            for r in res["methods"] if any(_rate_at(r, b) == _rate_at(r, b) for b in res["table_batches"])}
    fast = max(ng, key=lambda n: peak[n["name"]][0])
    exact = min(ng, key=lambda n: n["accuracy"]["mae_clipped"])
    aligned = max(ng, key=lambda n: n["accuracy"]["cosine"]["median"])
    small = min(n["memory_bytes"] for n in ng)
    for r in (x for x in res["methods"] if x["family"] in ("kdtree", "grid")):
        a, (cr, cb), (fr_, fb) = r["accuracy"], peak[r["name"]], peak[fast["name"]]
        wins = []
        if cr > fr_:
            wins.append(f"{cr / fr_:,.1f}x the peak throughput of {fast['name']} ({cr:,.0f} points/s at batch {cb} "
                        f"against {fr_:,.0f} at batch {fb})")
        ea, en = a["mae_clipped"], exact["accuracy"]["mae_clipped"]
        if ea < en:
            wins.append(f"a clipped MAE of {ea:.2g} against {en:.4f} ({exact['name']})" if ea < 1e-4
                        else f"{en / ea:.1f}x lower clipped MAE than {exact['name']} ({ea:.4f} vs {en:.4f})")
        ca, cn = a["cosine"]["median"], aligned["accuracy"]["cosine"]["median"]
        if ca > cn:
            wins.append(f"a higher median cosine than {aligned['name']} ({ca:.3f} vs {cn:.3f})")
        mem = f"{r['memory_bytes'] / small:,.3g}x nerfgrad's memory ({_fmt_bytes(r['memory_bytes'])} against {_fmt_bytes(small)})"
        out.append(f"{r['name']} beats every nerfgrad variant on " + "; ".join(wins) + f", with {mem}."
                   if wins else f"{r['name']} does not beat nerfgrad on throughput, MAE or cosine; {mem}.")
    return out


def write_figures(res: dict, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"nerfgrad": "tab:red", "sampling": "tab:blue", "kdtree": "tab:green", "grid": "tab:purple"}
    names = []

    def size(b: int) -> float:
        return 12.0 * max(np.log10(b) - 3.0, 0.3) ** 2

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    for ax, what in zip(axes, ("cosine", "mae")):
        for r in res["methods"]:
            if what == "mae" and not r["has_distance"]:
                continue
            y = r["accuracy"]["cosine"]["median"] if what == "cosine" else r["accuracy"]["mae_clipped"]
            x = _best_rate(r)
            ax.scatter(x, y, s=size(r["memory_bytes"]), c=colours[r["family"]], alpha=0.55, edgecolors="k")
            label = (r["name"].replace(" (served)", "*").replace("ESDF grid ", "grid ").replace("NeRF sampling ", "")
                     .replace("kd-tree, all occupied cells", "kd all").replace("kd-tree, surface cells", "kd surface"))
            k = sum(1 for q in res["methods"][:res["methods"].index(r)] if q["family"] == r["family"])
            ax.annotate(label, (x, y), fontsize=7, textcoords="offset points",
                        xytext=(5, 5 if k % 2 == 0 else -10))
        ax.set_xscale("log")
        ax.set_xlabel("distance + gradient throughput, points/s (best of the table's batch sizes)")
        ax.set_ylabel("median gradient cosine, near obstacles" if what == "cosine"
                      else "distance MAE, world units (clipped to the trained range)")
        ax.grid(alpha=0.3, which="both")
    for b in (1e4, 1e6, 1e8):
        axes[0].scatter([], [], s=size(int(b)), c="w", edgecolors="k", label=_fmt_bytes(int(b)))
    axes[0].legend(title="memory", loc="lower left", labelspacing=1.6, borderpad=1.0, fontsize=8)
    axes[1].set_yscale("log")
    fig.suptitle("Accuracy against throughput; marker area grows with log(memory); * = served; S=... = NeRF sampling")
    fig.tight_layout()
    fig.savefig(out / "peers_accuracy.png", dpi=120)
    plt.close(fig)
    names.append("peers_accuracy.png")

    fig, ax = plt.subplots(figsize=(9, 5.8))
    maps = {"nerfgrad": "Reds", "sampling": "Blues", "kdtree": "Greens", "grid": "Purples"}
    styles = {"nerfgrad": "-", "sampling": "--", "kdtree": ":", "grid": "-."}
    for fam, cmap in maps.items():
        members = [r for r in res["methods"] if r["family"] == fam]
        shades = plt.get_cmap(cmap)(np.linspace(0.45, 0.95, max(len(members), 1)))
        for r, c, mk in zip(members, shades, "osD^vP*X"):
            pts = sorted((int(b), v["points_per_s"]) for b, v in r["throughput"].items() if not v.get("skipped"))
            if pts:
                ax.plot(*zip(*pts), marker=mk, ms=4, label=r["name"], c=c, ls=styles[fam])
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("batch size (points per call)")
    ax.set_ylabel("distance + gradient, points/s")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("In-process throughput against batch size")
    fig.tight_layout()
    fig.savefig(out / "peers_batch.png", dpi=120)
    plt.close(fig)
    names.append("peers_batch.png")

    svc = res.get("service")
    if svc:
        fig, ax = plt.subplots(figsize=(8, 5.2))
        for label in ("batching on", "batching off"):
            for proto, mk in (("REST", "o"), ("gRPC", "s")):
                lv = svc[label][proto]
                xs = sorted(int(c) for c in lv)
                ax.plot(xs, [lv[c]["points_per_s"] if c in lv else lv[str(c)]["points_per_s"] for c in xs], marker=mk,
                        ls="-" if label == "batching on" else "--", label=f"{proto}, {label}")
        inproc = next(r for r in res["methods"] if r["family"] == "nerfgrad" and r["extra"]["served"])
        one = inproc["throughput"].get(1)
        if one and not one.get("skipped"):
            ax.axhline(one["points_per_s"], c="grey", ls=":", label=f"{inproc['name']}, in process, batch 1, {res['threads']} threads")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("concurrent clients (closed loop)")
        ax.set_ylabel(f"points/s ({svc['points_per_request']} point(s) per gradient request)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        ax.set_title("Through the service: nerfgrad serve, scene default method")
        fig.tight_layout()
        fig.savefig(out / "peers_service.png", dpi=120)
        plt.close(fig)
        names.append("peers_service.png")
    return names


def write_report(res: dict, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    write_figures(res, out)
    b_lo, b_hi = sorted(res["table_batches"])[:2] if len(res["table_batches"]) > 1 else (res["table_batches"][0],) * 2
    rr = res["radius_range_world"]
    lines = [
        f"# Peers: nerfgrad against what a planner would use instead ({res['scene']})",
        "",
        "Reproduce (from the repository root, after `nerfgrad bake " + res["scene"] + "`):",
        "",
        "```",
        res["command"],
        "```",
        "",
        f"`--work` is the work dir of the bake that wrote the scene (`nerfgrad bake {res['scene']}` uses "
        f"runs/bake-{res['scene']} unless told otherwise); here {res.get('work', '?')}.",
        "",
        f"Machine: {res['machine']}. {res['threads']} torch threads / kd-tree workers. Wall time of the run: "
        f"{res['wall_s']:.0f} s. Timings depend on the machine and on what else ran on it: 1-minute load average "
        f"{res['load']['start']['loadavg_1m']} at the start and {res['load']['end']['loadavg_1m']} at the end; other "
        f"processes busy at the start: {'; '.join(res['load']['start']['busy']) or 'none above 10% CPU'}.",
        "",
        f"Queries (seed {res['seed']}): {res['n_uniform']:,} uniform in the scene box and {res['n_near']:,} with "
        f"0 < true ESDF <= {res['near']} (outside obstacles, within {res['near']} of one). The trained radius range, "
        f"what nerfgrad resolves, is [{rr[0]:.4g}, {rr[1]:.4g}] world units; {res['band_fraction']:.1%} of the queries "
        f"have a true ESDF inside it. Ground truth: the bake's kd-tree ESDF at density threshold "
        f"{res['threshold']:g} ({res['truth_points']:,} surface cells of a {res['bake_res']}^3 bake).",
        "",
        f"| method | points/s @{b_lo} | points/s @{b_hi} | memory | MAE clipped | MAE band | MAE unclipped | "
        f"median cos (near) | build s | notes |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in res["methods"]:
        a = r["accuracy"]
        mae = (f"{a['mae_clipped']:.4f} | {a['mae_band']:.4f} | {a['mae_unclipped']:.4f}" if r["has_distance"]
               else "n/a | n/a | n/a")
        n_cos = a["cosine"]["n"]
        cos = f"{a['cosine']['median']:.3f}" + ("" if n_cos == res["n_near"] else f" (n={n_cos:,})")
        note = r["note"] + (f"; {r['extra']['mlp_fraction']:.0%} of its stencil points reach the MLP"
                            if "mlp_fraction" in r["extra"] else "")
        lines.append(f"| {r['name']} | {_fmt_rate(r['throughput'].get(b_lo))} | {_fmt_rate(r['throughput'].get(b_hi))} | "
                     f"{_fmt_bytes(r['memory_bytes'])} | {mae} | {cos} | {r['build_s']:.1f} | {note} |")
    lines += [
        "",
        "MAE in world units against the ground-truth ESDF over all queries: *clipped* clips both fields to the "
        "trained radius range (the headline; nerfgrad's bisection cannot say more than that range), *band* uses only "
        "queries whose true ESDF is in the range, unclipped; *unclipped* is every query, raw. NeRF sampling gives a "
        "density cost, not a distance: MAE is not applicable. Median cosine: on the near queries (or the first n of "
        "them where shown), zero gradients count as 0. kd-tree rows are exact outside obstacles by construction (the "
        "ground truth is such a tree); their error is inside obstacles, where they are unsigned.",
        "",
    ]
    sweep = res.get("stencil_radius_sweep")
    if sweep:
        radii = sorted({float(k) for v in sweep.values() for k in v})
        lines += ["NeRF sampling: median gradient cosine (and share of exactly-zero gradients) against the stencil "
                  f"radius rho, on the first {res['sweep_n']:,} near queries (the table uses rho = {res['stencil_radius']:g}):",
                  "", "| S | " + " | ".join(f"rho={x:g}" for x in radii) + " |",
                  "|---|" + "---:|" * len(radii)]
        for s, v in sweep.items():
            lines.append(f"| {s} | " + " | ".join(f"{v[f'{x:g}']['cosine_median']:.3f} ({v[f'{x:g}']['zero_fraction']:.0%} zero)"
                                                  for x in radii) + " |")
        lines.append("")
    lines += ["## Findings", ""] + [f"- {s}" for s in findings(res)] + [""]
    lines += ["## Figures", "", "![accuracy against throughput](peers_accuracy.png)", "",
              "![throughput against batch size](peers_batch.png)", ""]
    svc = res.get("service")
    if svc:
        lines += ["![throughput against concurrent clients](peers_service.png)", "",
                  f"Through the service: `nerfgrad serve` (REST and gRPC in one process, {svc['server_threads']} torch "
                  f"thread(s)), C closed-loop clients in this process, each sending one `gradient` request of "
                  f"{svc['points_per_request']} point(s) at a time for {svc['duration_s']:g} s per level, the scene's "
                  "default method. REST: bench.http1's raw HTTP/1.1 load generator (JSON bodies); gRPC: unary "
                  "Gradient through nerfgrad_client.AsyncGrpcClient on one channel. Client and server share the "
                  "machine's cores.", "",
                  "| protocol | batching | " + " | ".join(f"C={c}" for c in svc["levels"]) + " |",
                  "|---|---|" + "---:|" * len(svc["levels"])]
        for label in ("batching on", "batching off"):
            for proto in ("REST", "gRPC"):
                lv = svc[label][proto]
                lines.append(f"| {proto} | {label.split()[1]} | " + " | ".join(
                    f"{lv[str(c)]['points_per_s']:,.0f} pts/s, p50 {lv[str(c)]['p50_ms']:.1f} ms" for c in svc["levels"]) + " |")
        lines.append("")
    how = "The methods," + (baselines.__doc__ or "").split("The methods,", 1)[-1]
    service = "The service part" + (__doc__ or "").split("The service part", 1)[-1]
    lines += ["## How each number is made", "", "(nerfgrad.evaluation.peers' and bench.peers' docstrings.)", "",
              how.strip(), "", service.strip(), "",
              "## Left out", ""] + [f"- {s}" for s in res["left_out"]] + [""]
    path = out / "peers.md"
    path.write_text("\n".join(lines))
    write_json(out / "peers.json", res)
    return path


# --- the run ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Config:
    n_uniform: int = 100_000
    n_near: int = 100_000
    near: float = 0.3
    seed: int = 8
    grad_n_sampling: int = 5_000  # near queries the sampling methods' cosine is measured on
    sweep_n: int = 2_000  # near queries of the stencil-radius sweep
    sweep_radii: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3)
    stencil_radius: float = 0.3
    grids: tuple[int, ...] = (32, 64, 128, 256, 500)
    issue_grids: tuple[int, ...] = (128, 256, 500)
    batches: tuple[int, ...] = (1, 16, 256, 4096, 65536)
    table_batches: tuple[int, ...] = (4096, 65536)
    min_time: float = 1.0
    max_calls: int = 30
    cap_s: float = 60.0
    service_levels: tuple[int, ...] = (1, 4, 16, 64)
    service_duration: float = 3.0

    @staticmethod
    def quick() -> "Config":
        return Config(n_uniform=5_000, n_near=5_000, grad_n_sampling=500, sweep_n=300, sweep_radii=(0.1, 0.3),
                      grids=(32, 64, 128), batches=(1, 256, 4096, 65536), min_time=0.1, max_calls=5, cap_s=5.0,
                      service_levels=(1, 4), service_duration=1.0)


def run(cfg: Config, engine: Engine, density: Callable[[torch.Tensor], torch.Tensor], density_bytes: int,
        truth, qs: QuerySet, occ_index: np.ndarray, bake_res: int, lo: float, hi: float, threads: int,
        service: tuple[Path, str, int, int] | None, info: dict) -> dict:
    """Build every method, measure it, and return the results (what peers.json holds).

    ``truth`` is a PointCloudTruth (its surface points are the second kd-tree), ``occ_index`` the
    occupied cells (M,3) of the bake's ``bake_res``^3 grid over [lo, hi]^3, ``density`` the NeRF's
    sigma (world points in), ``service`` (scenes dir, scene, points per request, server threads) or None.
    """
    before = load_snapshot()
    rr = engine.scene.radius_range
    served = engine.scene.distance.method
    methods = [nerfgrad_method(engine, m, m == served) for m in ("logit", "bisection")]
    methods += [sampling_method(density, density_bytes, s, cfg.stencil_radius, cfg.seed) for s in STENCILS]
    centres = lo + (occ_index + 0.5) * ((hi - lo) / bake_res)
    methods += [kdtree_method(centres, "kd-tree, all occupied cells", threads),
                kdtree_method(truth.points, "kd-tree, surface cells", threads)]
    for res_ in tqdm(cfg.grids, desc="ESDF grids (distance_transform_edt)"):
        methods.append(grid_method(occ_index, bake_res, lo, hi, res_, res_ not in cfg.issue_grids))

    rows = []
    with tqdm(total=len(methods), desc="accuracy") as bar:
        for m in methods:
            rows.append({"name": m.name, "family": m.family, "has_distance": m.has_distance,
                         "memory_bytes": int(m.memory_bytes), "memory_note": m.memory_note, "build_s": m.build_s,
                         "note": m.note, "extra": m.extra,
                         "accuracy": accuracy(m, qs, rr, cfg.grad_n_sampling if m.family == "sampling" else None)})
            if m.family == "sampling" and hasattr(density, "asked"):
                # on the timing batch: the share of stencil points inside the NeRF's occupancy grid
                density.asked = density.live = 0  # type: ignore[attr-defined]
                m.query(qs.batch(min(4096, len(qs.x))))
                m.extra["mlp_fraction"] = density.live / max(density.asked, 1)  # type: ignore[attr-defined]
            bar.update()
    sweep: dict = {}
    n_sw = min(cfg.sweep_n, len(qs.near_x))
    with tqdm(total=len(STENCILS) * len(cfg.sweep_radii), desc="stencil radius sweep") as bar:
        for s in STENCILS:
            sweep[str(s)] = {}
            for rho in cfg.sweep_radii:
                _, g = chunked(sampling_query(density, stencil(s, rho, cfg.seed)), qs.near_x[:n_sw])
                sweep[str(s)][f"{rho:g}"] = {"cosine_median": cosine_stats(g, qs.near_grad[:n_sw])["median"],
                                             "zero_fraction": float((np.abs(g).sum(-1) == 0).mean())}
                bar.update()
    batches = sorted(set(cfg.batches) | set(cfg.table_batches))
    with tqdm(total=len(methods) * len(batches), desc="throughput") as bar:
        for m, row in zip(methods, rows):
            row["throughput"] = throughput(m, qs, batches, cfg.min_time, cfg.max_calls, cfg.cap_s, bar)

    svc = None
    if service is not None:
        svc = service_bench(service[0], service[1], qs, list(cfg.service_levels), cfg.service_duration,
                            service[2], service[3])
        svc["levels"] = list(cfg.service_levels)

    left_out = [
        "GPU timings: the service and this benchmark run on the CPU (the machine the product targets here).",
        "voxblox/nvblox themselves: the dense grid is built offline from the bake with an exact EDT, not "
        "integrated incrementally from depth images, and has no block hashing (its memory is the full box).",
        "NeRF sampling's gradient by autograd through the density (NeRF-Navigation differentiates its cost "
        "through the network); the issue asks for finite differences, which is what is measured.",
        "A distance for NeRF sampling: its cost is a density with no metric meaning (MAE n/a).",
    ]
    if any(v.get("skipped") for r in rows for v in r["throughput"].values()):
        left_out.append(f"(method, batch) pairs whose single call was estimated above {cfg.cap_s:g} s "
                        "(from the method's rate at the next smaller batch) were not timed; the table says so.")
    res = {
        "machine": machine_line(), "threads": threads, "seed": cfg.seed,
        "load": {"start": before, "end": load_snapshot()},
        "config": {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.__dict__.items()},
        "n_uniform": qs.n_uniform, "n_near": len(qs.near_x), "near": cfg.near,
        "radius_range_world": [rr.lo, rr.hi], "band_fraction": float(((qs.esdf >= rr.lo) & (qs.esdf <= rr.hi)).mean()),
        "truth_points": int(len(truth.points)), "stencil_radius": cfg.stencil_radius,
        "stencil_radius_sweep": sweep, "sweep_n": n_sw, "table_batches": list(cfg.table_batches),
        "methods": rows, "service": svc, "left_out": left_out, "wall_s": 0.0,
        "git_commit": git_commit(),
        **info,
    }
    res = json.loads(json.dumps(res))  # exactly what peers.json holds (int keys become strings)
    for r in res["methods"]:  # batch sizes back to int for the report helpers
        r["throughput"] = {int(b): v for b, v in r["throughput"].items()}
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_bake_options(ap)
    ap.add_argument("--nerf", type=Path, default=None, help="NeRF artifact (default <scenes>/<scene>/nerf)")
    ap.add_argument("--out", type=Path, default=None, help="report dir (default runs/reports/; --quick: a temp dir)")
    ap.add_argument("--quick", action="store_true", help="smoke run: small sets, coarse grids, short service run")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--stencil-radius", type=float, default=None, help="rho of the sampling stencils, world units")
    ap.add_argument("--service-points", type=int, default=1, help="points per gradient request through the service")
    ap.add_argument("--service-threads", type=int, default=1,
                    help="server torch threads (default 1, as bench.rest: the clients need the other core)")
    ap.add_argument("--no-service", action="store_true", help="skip the REST/gRPC part")
    ap.add_argument("--from-json", type=Path, default=None,
                    help="only rewrite the report and figures from a previous run's peers.json")
    args = ap.parse_args(argv)
    if args.from_json:
        res = json.loads(args.from_json.read_text())
        for r in res["methods"]:
            r["throughput"] = {int(b): v for b, v in r["throughput"].items()}
        print(f"[peers] wrote {write_report(res, args.out or args.from_json.parent)}")
        return 0
    t_all = time.time()
    cfg = Config.quick() if args.quick else Config()
    if args.stencil_radius is not None:
        cfg = replace(cfg, stencil_radius=args.stencil_radius)
    torch.set_num_threads(args.threads)

    from nerfgrad.pipeline.bake import BAKE_FILE, BakedDensity
    from nerfgrad.pipeline.nerf.artifact import WEIGHTS as NERF_WEIGHTS
    from nerfgrad.pipeline.nerf.artifact import load_nerf
    from nerfgrad.pipeline.stages import load_truth
    from nerfgrad.provenance import sha256
    from nerfgrad.scene import load_scene

    scene = load_scene(args.scenes, args.scene)
    nerf_dir = args.nerf or args.scenes / args.scene / "nerf"
    work = bake_work_dir(args)
    out = args.out or (Path(tempfile.gettempdir()) / "nerfgrad-peers-quick" if args.quick else ROOT / "runs" / "reports")
    if not (work / BAKE_FILE).is_file():
        raise SystemExit(f"{work}: no finished bake here ({BAKE_FILE} missing); pass --work, the work dir of the bake "
                         f"that wrote the scene (its provenance says: {scene.provenance.get('command', '?')})")
    print(f"[peers] scene {scene.path}, NeRF {nerf_dir}, bake {work}, report -> {out}", flush=True)

    truth, th = load_truth(work, workers=args.threads)
    baked = BakedDensity.load(work / BAKE_FILE)
    occ_index = baked.index(float(th["chosen"]))
    qs = QuerySet.draw(truth, scene.normalisation, cfg.n_uniform, cfg.n_near, cfg.near, cfg.seed)
    print(f"[peers] ground truth: {len(truth.points):,} surface cells, {len(occ_index):,} occupied cells; "
          f"{len(qs.x):,} queries", flush=True)

    want = scene.provenance.get("nerf", {}).get("sha256")
    if want and sha256(nerf_dir / NERF_WEIGHTS) != want:
        raise SystemExit(f"{nerf_dir}: not the NeRF {scene.path} was baked from (sha256 differs from its "
                         "provenance); pass --nerf with that artifact")
    engine = Engine(scene)
    engine.warm_up()
    model, grid, _, _ = load_nerf(nerf_dir)
    cmd = command("bench.peers", argv)
    res = run(cfg, engine, nerf_density(model, grid), nerf_density_bytes(model, grid), truth, qs, occ_index,
              baked.res, baked.lo, baked.hi, args.threads,
              service=None if args.no_service else (args.scenes, args.scene, args.service_points, args.service_threads),
              info={"scene": args.scene, "command": cmd, "quick": args.quick, "work": str(work),
                    "threshold": float(th["chosen"]), "bake_res": baked.res, "stamp": stamp("bench.peers", argv)})
    res["wall_s"] = time.time() - t_all
    path = write_report(res, out)
    print(f"[peers] wrote {path} ({res['wall_s']:.0f} s)")
    print("\n".join(line for line in path.read_text().splitlines() if line.startswith(("| ", "- Target"))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
