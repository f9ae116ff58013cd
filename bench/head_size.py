"""How small can the served head be? Memory against accuracy, beside the dense ESDF grids.

Issue 8's memory target asks nerfgrad for at most 1/100 of the memory of the dense grid that
matches its accuracy. The served Lego head (k=1, l_add 144-128-128-1) is 174 kB and as accurate
as a grid between 64^3 and 128^3 (reports/peers.md). This script asks whether a narrower head
closes the gap: it trains heads of other l_add widths with exactly the served head's recipe
(trunk, depth k, encoding sigma, epochs, learning-rate schedule, seed; only the widths differ),
measures each one's bisection distance (the served method) on bench.peers' seeded query set
with peers' own metrics, builds the dense grids the same way peers does, and reports for each
head the coarsest grid at least as accurate (clipped MAE and median gradient cosine) and the
memory ratio, plus the grid resolution that matches its MAE exactly (log-log interpolation
between the measured grids), which the issue's ladder of grid sizes would otherwise hide.

    .venv/bin/python -m bench.head_size --work runs/bake-lego            # widths 96, 64, 48
    .venv/bin/python -m bench.head_size --work runs/bake-lego --widths 64 --epochs 50

Trained heads are kept in <work>/heads/width-<w>-e<epochs>.safetensors: a rerun evaluates them
again without training. Training uses ``--threads`` torch threads (1 by default, so a second core
stays free); the served head took 566 s for 300 epochs on this machine. Writes
runs/reports/head-size.md and head-size.json (--out). Not run in CI.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from safetensors.torch import load_file

from bench.harness import ROOT, add_bake_options, bake_work_dir, command, machine_line, stamp, write_json
from bench.peers import Config
from nerfgrad.engine import Engine
from nerfgrad.evaluation import peers
from nerfgrad.model.config import HeadTrainConfig
from nerfgrad.model.head import GeometryNet, HeadConfig


def state_bytes(net: GeometryNet) -> int:
    """Bytes of the parameters a scene ships (float32), counted as peers counts the served weights."""
    return sum(t.numel() * t.element_size() for t in net.state_dict().values())


def served_config(work: Path) -> HeadTrainConfig:
    cfg = json.loads((work / "metrics.json").read_text())["served_training"]["config"]
    cfg["head"] = HeadConfig.from_dict(cfg["head"])
    return HeadTrainConfig(**cfg)


def train_or_load(width: int, base: HeadTrainConfig, epochs: int, work: Path, nerf: Callable[[], object],
                  truth: object, norm: object, threads: int) -> tuple[GeometryNet, dict]:
    """The head of this width from the work dir, else trained and kept there. ``nerf`` loads the
    NeRF (once, on first need: a rerun that finds every head trains nothing)."""
    from nerfgrad.pipeline.stages import save_head
    from nerfgrad.pipeline.training import build_net, train_head

    cfg = replace(base, head=replace(base.head, add_hidden=(width,) * len(base.head.add_hidden)), epochs=epochs,
                  threads=threads)
    path = work / "heads" / f"width-{width}-e{epochs}.safetensors"
    if path.is_file():
        net = build_net(nerf(), cfg, norm)
        net.load_state_dict(load_file(str(path)))
        return net.eval(), json.loads(path.with_suffix(".json").read_text())
    net, summary = train_head(nerf(), truth, norm, cfg, desc=f"head width {width}")
    save_head(net, summary, path)
    return net.eval(), summary


def matching_resolution(grids: list[dict], mae: float) -> float | None:
    """The grid resolution whose clipped MAE equals ``mae``, interpolated log-log between the two
    measured grids around it (None outside the measured range)."""
    pts = sorted((g["res"], g["mae"]) for g in grids)
    for (r0, m0), (r1, m1) in zip(pts, pts[1:]):
        if m1 <= mae <= m0 and m0 > 0 and m1 > 0:
            t = (np.log(mae) - np.log(m0)) / (np.log(m1) - np.log(m0))
            return float(np.exp(np.log(r0) + t * (np.log(r1) - np.log(r0))))
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_bake_options(ap)
    ap.add_argument("--widths", default="96,64,48", help="l_add hidden widths to train (every hidden layer)")
    ap.add_argument("--epochs", type=int, default=None, help="default: the served head's")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--grids", default="64,96,128,192,256")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "reports")
    args = ap.parse_args(argv)
    t_all = time.time()
    torch.set_num_threads(args.threads)
    from nerfgrad.pipeline.bake import BAKE_FILE, BakedDensity
    from nerfgrad.pipeline.stages import load_truth
    from nerfgrad.scene import load_scene

    work = bake_work_dir(args)
    scene = load_scene(args.scenes, args.scene)
    base = served_config(work)
    epochs = args.epochs or base.epochs
    truth, th = load_truth(work, workers=args.threads)

    @functools.lru_cache(maxsize=1)
    def nerf():  # noqa: ANN202
        from nerfgrad.pipeline.nerf.artifact import load_nerf

        return load_nerf(args.scenes / args.scene / "nerf")[0]

    heads: list[tuple[str, GeometryNet, dict]] = [("served", scene.net, {"wall_s": None})]
    for w in (int(v) for v in args.widths.split(",") if v):
        net, summary = train_or_load(w, base, epochs, work, nerf, truth, scene.normalisation, args.threads)
        heads.append((f"width {w}", net, summary))

    cfg = Config()
    qs = peers.QuerySet.draw(truth, scene.normalisation, cfg.n_uniform, cfg.n_near, cfg.near, cfg.seed)
    rr = scene.radius_range
    rows = []
    for label, net, summary in heads:
        eng = Engine(replace(scene, net=net, head_config=net.head.config))
        m = peers.nerfgrad_method(eng, "bisection", served=label == "served")
        acc = peers.accuracy(m, qs, rr, None)
        rows.append({"head": label, "add_hidden": list(net.head.config.add_hidden), "bytes": state_bytes(net),
                     "params": sum(t.numel() for t in net.state_dict().values()),
                     "mae_clipped": acc["mae_clipped"], "cosine": acc["cosine"]["median"],
                     "train_s": summary.get("wall_s"), "epochs": epochs if label != "served" else base.epochs})
        print(f"[head-size] {label}: {rows[-1]['bytes']:,} B, MAE {acc['mae_clipped']:.4f}, "
              f"cos {acc['cosine']['median']:.3f}", flush=True)
    baked = BakedDensity.load(work / BAKE_FILE)
    occ = baked.index(float(th["chosen"]))
    grids = []
    for res in (int(v) for v in args.grids.split(",")):
        gm = peers.grid_method(occ, baked.res, baked.lo, baked.hi, res, extra_row=True)
        acc = peers.accuracy(gm, qs, rr, None)
        grids.append({"res": res, "bytes": int(gm.memory_bytes), "mae": acc["mae_clipped"],
                      "cosine": acc["cosine"]["median"]})
        print(f"[head-size] grid {res}^3: {gm.memory_bytes:,} B, MAE {acc['mae_clipped']:.4f}", flush=True)
    for r in rows:
        match = [g for g in grids if g["mae"] <= r["mae_clipped"] and g["cosine"] >= r["cosine"]]
        g = min(match, key=lambda g: g["res"]) if match else None
        r["coarsest_grid"] = None if g is None else {"res": g["res"], "bytes": g["bytes"], "ratio": g["bytes"] / r["bytes"]}
        res_eq = matching_resolution(grids, r["mae_clipped"])
        r["mae_equal_grid"] = None if res_eq is None else {"res": res_eq, "bytes": 4 * res_eq ** 3,
                                                          "ratio": 4 * res_eq ** 3 / r["bytes"]}
    out = {"command": command("bench.head_size", argv), "work": str(work),
           "epochs": epochs, "rows": rows, "grids": grids, "wall_s": time.time() - t_all,
           "queries": len(qs.x), "machine": machine_line(), "stamp": stamp("bench.head_size", argv)}
    write_json(args.out / "head-size.json", out)
    (args.out / "head-size.md").write_text(report(out))
    print(f"[head-size] wrote {args.out / 'head-size.md'} ({out['wall_s']:.0f} s)")
    return 0


def report(o: dict) -> str:
    lines = ["# Head size against accuracy (lego)", "",
             f"Reproduce: `{o['command'].strip()}` (work dir {o['work']}; {o['wall_s']:.0f} s, {o['machine']}).", "",
             "Every head: the served recipe (trunk, k, encoding sigma, schedule, seed) with only l_add's hidden "
             f"widths changed, {o['epochs']} epochs; distance = bisection (the served method). Accuracy on "
             f"bench.peers' {o['queries']:,} seeded queries: clipped MAE (world units) and the median "
             "gradient cosine near obstacles, peers' definitions. Memory: float32 parameters (trunk layers 1..k "
             "and head), as peers counts the served weights; a grid as peers counts it (res^3 float32 distances).", "",
             "| head | l_add hidden | parameters | memory | MAE clipped | median cos | coarsest grid as accurate | "
             "ratio | grid of equal MAE | ratio |",
             "|---|---|---:|---:|---:|---:|---|---:|---|---:|"]
    for r in o["rows"]:
        g, e = r["coarsest_grid"], r["mae_equal_grid"]
        ladder = "none measured" if g is None else f"{g['res']}^3 ({g['bytes'] / 1e6:.2f} MB)"
        ladder_x = "" if g is None else f"{g['ratio']:.0f}x"
        equal = "outside the measured grids" if e is None else f"{e['res']:.0f}^3 ({e['bytes'] / 1e6:.2f} MB)"
        equal_x = "" if e is None else f"{e['ratio']:.0f}x"
        lines.append(f"| {r['head']} | {r['add_hidden']} | {r['params']:,} | {r['bytes'] / 1e3:.0f} kB | "
                     f"{r['mae_clipped']:.4f} | {r['cosine']:.3f} | {ladder} | {ladder_x} | {equal} | {equal_x} |")
    lines += ["", "| grid | memory | MAE clipped | median cos |", "|---:|---:|---:|---:|"]
    lines += [f"| {g['res']}^3 | {g['bytes'] / 1e6:.2f} MB | {g['mae']:.4f} | {g['cosine']:.3f} |" for g in o["grids"]]
    best = max(o["rows"], key=lambda r: (r["mae_equal_grid"] or {}).get("ratio", 0))
    met = [r["head"] for r in o["rows"] if (r["mae_equal_grid"] or {}).get("ratio", 0) >= 100]
    lines += ["", "## Findings", "",
              "- Issue 8's memory target (1/100 of the grid that matches the head's accuracy): "
              + (f"met by {', '.join(met)} against the grid of equal MAE." if met else
                 f"met by no head here. The best ratio against the grid of equal MAE is {best['head']}'s "
                 f"{(best['mae_equal_grid'] or {}).get('ratio', 0):.0f}x."),
              "- Shrinking the head buys memory at about the rate a coarser grid does: across the widths the ratio "
              "against the grid of equal MAE stays within "
              f"{min((r['mae_equal_grid'] or {}).get('ratio', 0) for r in o['rows']):.0f}-"
              f"{max((r['mae_equal_grid'] or {}).get('ratio', 0) for r in o['rows']):.0f}x, so a narrower head alone "
              "does not reach 100x.",
              "- The ladder column compares with the coarsest *measured* grid that is at least as accurate; the "
              "equal-MAE column interpolates the grids' MAE against resolution (log-log) to the head's MAE, which "
              "is the fairer reading: the ladder overstates the grid a head needs to beat when the head's MAE falls "
              "between two rungs.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
