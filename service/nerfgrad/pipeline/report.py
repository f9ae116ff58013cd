"""<name>.md (under runs/reports/ unless --out): every number of a bake and every picture, each with the command that made it.

Reads only the bake's work dir (``metrics.json`` and ``eval.npz``, written by `nerfgrad bake`),
so the report can be redrawn at any time without re-running anything heavy.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from nerfgrad.pipeline import REPORTS_DIR
from nerfgrad.pipeline.evaluate import minmax
from nerfgrad.pipeline.figures import plot_attachment, plot_quiver, plot_slices, plot_threshold

TARGETS = {"accuracy_k2": 0.97, "mae_norm": 0.039, "mae_norm_aim": 0.02, "cos_median": 0.9}


LABELS = {
    "bisection": "(b) bisection, sigma*", "logit": "(a) calibrated logit, sigma*", "regression": "MSE regression, sigma*",
    "paper_logit": "paper: (a) calibrated logit, sigma 0", "paper_bisection": "(b) bisection, sigma 0",
    "paper_regression": "paper: MSE regression, sigma 0",
}


def _label(method: str, served: str) -> str:
    return LABELS.get(method, method) + (" **(served)**" if method == served else "")


def _f(v, nd: int = 4) -> str:
    return "n/a" if v is None or (isinstance(v, float) and v != v) else f"{v:.{nd}f}"


def _draw(name: str, m: dict, ev: np.lib.npyio.NpzFile, fig_dir: Path) -> dict[str, Path]:
    rr = m["radius_range_world"]
    # the evaluation's x = centre slice spans the head's normalisation cube (y, z), world units: centred
    # on the bake's box, half its longest edge (stages.bake_normalisation); the box may be per-axis
    lo3 = np.broadcast_to(np.asarray(m["config"]["bake"]["lo"], dtype=np.float64), (3,))
    hi3 = np.broadcast_to(np.asarray(m["config"]["bake"]["hi"], dtype=np.float64), (3,))
    c, half = 0.5 * (lo3 + hi3), 0.5 * float((hi3 - lo3).max())
    ext = (float(c[1] - half), float(c[1] + half), float(c[2] - half), float(c[2] + half))
    figs = {}
    th = m["threshold"]
    if "iou" in th:
        figs["threshold"] = plot_threshold(th["thresholds"], th["iou"], th["chosen"], fig_dir / "threshold.png")
    for sg, st in m["studies"].items():
        if not st:  # no attachment study (a grid NeRF has no trained layers to attach along)
            continue
        curves = {int(k): (list(np.asarray(ev[f"curve_s{sg}_k{k}"])[:, 0]), list(np.asarray(ev[f"curve_s{sg}_k{k}"])[:, 1]))
                  for k in st}
        figs[f"attachment_{sg}"] = plot_attachment(curves, {int(k): v["val_acc"] for k, v in st.items()},
                                                   fig_dir / f"attachment_sigma{sg}.png",
                                                   title=f"encoding sigma = {sg}" + (" (the paper's trunk)" if sg == "0" else ""))
    clip = lambda a: minmax(np.clip(np.asarray(a, dtype=np.float64), rr[0], rr[1]))  # noqa: E731
    served = m["distance_choice"]["method"]
    figs["slice"] = plot_slices([
        (f"(b) bisection{' [served]' if served == 'bisection' else ''}", clip(ev["slice_bisection"])),
        (f"(a) calibrated logit{' [served]' if served == 'logit' else ''}", clip(ev["slice_logit"])),
        ("ground-truth ESDF (kd-tree)", clip(ev["slice_esdf"])),
        ("MSE regression baseline", clip(ev["slice_regression"])),
    ], ext, fig_dir / "slice_x0.png")
    pk = "paper" if "slice_raw_logit_paper" in ev else "served"
    preg = "paper_regression" if "slice_paper_regression" in ev else "regression"
    figs["slice_paper"] = plot_slices([
        (f"negated raw logit, sigma {0 if pk == 'paper' else 'sigma*'} (the paper's network)",
         minmax(np.asarray(ev[f"slice_raw_logit_{pk}"], dtype=np.float64))),
        ("ground-truth ESDF, unclipped", minmax(np.asarray(ev["slice_esdf"], dtype=np.float64))),
        (f"MSE regression{', sigma 0' if preg == 'paper_regression' else ''}, unclipped",
         minmax(np.asarray(ev[f"slice_{preg}"], dtype=np.float64))),
    ], ext, fig_dir / "slice_x0_paper.png")
    occ_q = np.asarray(ev["quiver_inside"] if "quiver_inside" in ev else ev["slice_inside"], dtype=float)
    figs["quiver"] = plot_quiver(occ_q, np.asarray(ev[f"quiver_{served}"]), ext, fig_dir / "quiver_x0.png",
                                 f"{name}: served gradient ({served}, sigma*) at x=0, (y,z), unit length; occupancy black")
    if "quiver_paper_logit" in ev:
        figs["quiver_paper"] = plot_quiver(occ_q, np.asarray(ev["quiver_paper_logit"]), ext, fig_dir / "quiver_x0_paper.png",
                                           f"{name}: the paper's gradient (-dlambda/dx, sigma 0) at x=0; occupancy black")
    return figs


@dataclass(frozen=True)
class _Facts:
    """What every section of the report reads from the bake's metrics.json: loaded once, so each
    section is a function of its own."""

    name: str
    work: Path
    m: dict  # metrics.json
    rel: dict[str, str]  # picture -> its path relative to the report
    bake_cmd: str
    rep_cmd: str
    cfg: dict
    t: dict  # timings
    th: dict  # threshold
    mt: dict  # the summary metrics
    rr: list  # the trained radius range, world units
    served_k: int
    d: dict  # distance metrics per method
    sm: str  # the served distance method
    pl: str | None  # the paper's logit method, where its head was trained
    pp: dict  # the paper protocol on the x=0 slice
    acc: float  # the served head's held-out accuracy
    b: dict  # the bake
    st: dict  # the study heads' config
    sv: dict  # the served head's config
    sigma: float  # the served encoding low-pass


def _facts(name: str, work: Path, out_dir: Path, m: dict, rel: dict[str, str]) -> _Facts:
    bake_cmd = "nerfgrad " + " ".join(m["argv"])
    rep_cmd = f"nerfgrad report {name}" + (f" --work {work}" if str(work) != f"runs/bake-{name}" else "") + \
              (f" --out {out_dir}" if str(out_dir) != REPORTS_DIR else "")
    cfg, mt = m["config"], m["metrics"]
    d = mt["distance"]
    return _Facts(name, work, m, rel, bake_cmd, rep_cmd, cfg, m["timings"], m["threshold"], mt,
                  m["radius_range_world"], mt["served"]["k"], d, mt["distance_method"],
                  "paper_logit" if "paper_logit" in d else None, mt["paper_protocol"]["slice_x0"],
                  mt["served"]["held_out_accuracy"], m["bake"], cfg["study"], cfg["served"],
                  mt["served"]["encoding_sigma"])


def _title(f: _Facts, w: Callable[[str], None]) -> None:
    """The title, the commands that made the numbers and the pictures, and the units."""
    name, work, m, bake_cmd, rep_cmd, cfg, t, rr = f.name, f.work, f.m, f.bake_cmd, f.rep_cmd, f.cfg, f.t, f.rr
    w(f"# {name}: radius-occupancy heads on the NeRF, evaluated\n")
    w(f"Numbers: `{bake_cmd}` (git {str(m.get('git_commit'))[:10]}, {m['machine']['threads']} threads, "
      f"torch {m['machine']['torch']}), total {t['total_s'] / 60:.1f} min. "
      f"Pictures and this file: `{rep_cmd}`. Full record: `{work}/metrics.json`.\n")
    lo3 = np.broadcast_to(np.asarray(cfg["bake"]["lo"], dtype=np.float64), (3,))
    hi3 = np.broadcast_to(np.asarray(cfg["bake"]["hi"], dtype=np.float64), (3,))
    box = (f"[{float(lo3[0]):g}, {float(hi3[0]):g}]^3" if (lo3 == lo3[0]).all() and (hi3 == hi3[0]).all() else
           f"[{', '.join(f'{v:g}' for v in lo3)}] .. [{', '.join(f'{v:g}' for v in hi3)}]")
    w("Units: world units of the scene (Lego: the data set's camera-pose frame); the scene box is "
      f"{box}; trained radius range {rr[0]:.4f}..{rr[1]:.4f} "
      f"(normalised {cfg['served']['r_min']}..{cfg['served']['r_max']} of the half-box "
      f"{0.5 * float((hi3 - lo3).max()):g}: the normalisation cube's).\n")

def _summary(f: _Facts, w: Callable[[str], None]) -> None:
    """The summary table: the served head and the paper's method against the targets."""
    cfg, mt, served_k = f.cfg, f.mt, f.served_k
    w("## Summary against the targets\n")
    d = mt["distance"]
    sm = mt["distance_method"]
    g = mt["gradient_cosine_near"]
    acc = mt["served"]["held_out_accuracy"]
    pacc = (mt.get("paper_head") or {}).get("held_out_accuracy")
    has_paper = "paper_logit" in d
    sigma_s = mt["served"]["encoding_sigma"]
    w(f"sigma* = {sigma_s:g} is the served trunk's encoding low-pass (section 2); \"paper\" columns are the same "
      "head, schedule and evaluation on the paper's own trunk (sigma 0), serving the paper's distance (a).\n")
    w("| quantity | served | paper's method, reproduced | target |\n|---|---|---|---|")
    pk_ = (mt.get("paper_head") or {}).get("k", 2)
    w(f"| held-out accuracy (served k={served_k}, paper k={pk_}) | {_f(acc)} | {_f(pacc)} | "
      f">= {TARGETS['accuracy_k2']} at k=2 |")
    pl = "paper_logit" if has_paper else None
    for sname, key in (("x=0 slice", "slice_x0"), ("random points", "random")):
        w(f"| distance MAE normalised (clipped protocol), {sname} | {_f(d[sm][key]['mae_norm_clipped'])} | "
          f"{_f(d[pl][key]['mae_norm_clipped']) if pl else 'n/a'} | <= {TARGETS['mae_norm']} (aim {TARGETS['mae_norm_aim']}) |")
    reg = "paper_regression" if "paper_regression" in d else "regression"
    w(f"| MSE-regression baseline, same protocol, x=0 slice | {_f(d['regression']['slice_x0']['mae_norm_clipped'])} | "
      f"{_f(d[reg]['slice_x0']['mae_norm_clipped'])} | reported (paper: 0.175) |")
    w(f"| median gradient cosine within {cfg['near']} of an obstacle | {_f(g[sm]['median'])} | "
      f"{_f(g[pl]['median']) if pl else 'n/a'} | >= {TARGETS['cos_median']} |")
    pp = mt["paper_protocol"]["slice_x0"]
    w(f"| paper protocol (raw fields, unclipped), x=0 slice: network / MSE | "
      f"{_f(pp.get('logit_raw_served'))} / {_f(pp.get('regression_raw'))} | "
      f"{_f(pp.get('logit_raw_paper'))} / {_f(pp.get('paper_regression_raw'))} | paper: 0.039 / 0.175 |")
    w("")

def _bake(f: _Facts, w: Callable[[str], None]) -> None:
    """1. The density bake, its threshold sweep and the kd-tree ground truth."""
    work, m, rel, bake_cmd, t, th = f.work, f.m, f.rel, f.bake_cmd, f.t, f.th
    w("## 1. Density bake and threshold\n")
    b = m["bake"]
    bake_time = (f"reused from the work dir, baked in {b['wall_s']} s by an earlier run with the same NeRF and grid"
                 if b.get("reused") else f"{t['bake_s']} s")
    w(f"Produced by `{bake_cmd}` (stage *bake*: {bake_time}; threshold and kd-tree {t['threshold_and_truth_s']} s).\n")
    w(f"- Grid: {b['res']}^3 = {b['res'] ** 3:,} cell centres over the box. The NeRF's density is zero outside its "
      f"occupancy grid by definition, so the MLP ran on the {b['evaluated']:,} centres inside it "
      f"({b['evaluated'] / b['res'] ** 3:.2%}); {b['stored']:,} had density >= {b['floor']} and are stored in "
      f"`{work}/baked.npz` (uint32 cell index + float16 density).")
    if "iou" in th:
        w(f"- Threshold: {th['rule']}. Masks: alpha >= {th['mask_alpha']} at {th['resolution']}x{th['resolution']}, "
          f"{th['views']} training views; IoU pooled over all their pixels. Chosen sigma = **{th['chosen']:g}**, "
          f"IoU {th['chosen_iou']:.4f}, {th['kept']:,} cells kept.")
        if th.get("held_out"):
            ho = th["held_out"]
            w(f"- Held-out check (not used for the choice): IoU {ho['iou']:.4f} on the first {ho['views']} {ho['split']} views.")
        w("\n| sigma | IoU | cells kept |\n|---|---|---|")
        for s_, i_, k_ in zip(th["thresholds"], th["iou"], th["kept_cells"]):
            w(f"| {s_:g}{' (chosen)' if s_ == th['chosen'] else ''} | {i_:.4f} | {k_:,} |")
        w(f"\n![threshold sweep]({rel['threshold']})\n")
    elif "depth_error" in th:  # no masks: the rendered surface (nerfgrad.pipeline.bake.surface_threshold)
        w(f"- Threshold: {th['rule']}. Chosen sigma = **{th['chosen']:g}** ({th['by_opacity']:g} by the rendered "
          f"surface alone), {th['kept']:,} cells kept; {th['surface_rays']:,} of {th['rays']:,} training rays "
          "render a surface inside the box.")
        cov = th.get("sparse", {}).get("covered") or [None] * len(th["thresholds"])
        w("\n| sigma | median distance, first kept cell to the rendered surface | sparse points touching a kept cell "
          "| cells kept |\n|---|---|---|---|")
        for s_, e_, c_, k_ in zip(th["thresholds"], th["depth_error"], cov, th["kept_cells"]):
            w(f"| {s_:g}{' (chosen)' if s_ == th['chosen'] else ''} | {e_:.4f} | "
              f"{'-' if c_ is None else f'{c_:.1%}'} | {k_:,} |")
        w("")
    else:
        w(f"- Threshold: sigma = {th['chosen']:g} ({th['rule']}); {th['kept']:,} cells kept.\n")
    w(f"- Ground truth: the kept cells' centres in a kd-tree (scipy cKDTree); only the {b['surface_voxels']:,} surface "
      "voxels are needed for exact answers (see groundtruth.py). label(x, r) = 1 when a kept centre is within r of x "
      "or x lies in a kept cell; ESDF = distance to the nearest kept centre outside, minus the distance to the nearest "
      "free centre inside.\n")

def _encoding(f: _Facts, w: Callable[[str], None]) -> None:
    """2. The trunk's encoding low-pass: the sigma sweep and the random-trunk control."""
    m, bake_cmd, cfg, t, mt = f.m, f.bake_cmd, f.cfg, f.t, f.mt
    st = cfg["study"]
    sig = m["sigma"]
    sigma = mt["served"]["encoding_sigma"]
    w("## 2. The trunk's encoding: low-pass sigma (beyond the paper)\n")
    w(f"Produced by `{bake_cmd}` (stage *sigma sweep*, {t['sigma_sweep_s']} s). The frozen trunk reads the NeRF's "
      "positional encoding gamma(x), whose top frequencies (2^9 rad per unit: periods of 0.012 units) make the "
      "frozen features, and so d lambda / dx, rough far below the scale of any obstacle; a head on top cannot "
      "cancel that (in a development run on an early checkpoint, adding a loss aligning -d lambda / dx with the true "
      "ESDF gradient left the median cosine near 0.2). So the trunk may read "
      "E[gamma(x + n)], n ~ N(0, sigma^2 I) instead (mip-NeRF's integrated encoding: frequency 2^l scaled by "
      "exp(-(2^l sigma)^2 / 2)), folded exactly into the first layer's columns, so serving and the scene format are "
      "unchanged and sigma = 0 is the paper's trunk. Each sigma gets a short head "
      f"({st['epochs']} epochs of {st['batches_per_epoch']} batches, the paper's k={cfg['served']['k']}), judged on "
      "*validation* data only "
      "(accuracy seed 1001, gradients seed 5005, distances seed 6006; the test sets below use other seeds).\n")
    if sig.get("sweep"):
        w("| sigma | validation accuracy | validation distance MAE (normalised) | validation median gradient cosine |\n|---|---|---|---|")
        for r_ in sig["sweep"]:
            w(f"| {r_['sigma']:g}{' (chosen)' if r_['sigma'] == sig['chosen'] else ''} | {r_['val_acc']:.4f} | "
              f"{r_['val_mae_norm']:.4f} | {r_['val_cos_median']:.4f} |")
        c_ = sig.get("control_random_trunk")
        if c_:
            w(f"| control: *random* trunk, sigma {c_['sigma']:g} | {c_['val_acc']:.4f} | {c_['val_mae_norm']:.4f} | "
              f"{c_['val_cos_median']:.4f} |")
        w(f"\nRule: {sig['rule']}. Chosen sigma = **{sigma:g}** world units. The control row trains the same head on "
          "an untrained NeRF of the same shape: the gap to it is what the trained NeRF's layers contribute.")
        ch = next((r_ for r_ in sig["sweep"] if r_["sigma"] == sig["chosen"]), None)
        if c_ and ch:
            w(f" Here that gap is {ch['val_acc'] - c_['val_acc']:+.4f} in accuracy, "
              f"{ch['val_cos_median'] - c_['val_cos_median']:+.4f} in gradient cosine and "
              f"{ch['val_mae_norm'] - c_['val_mae_norm']:+.4f} in distance MAE"
              + (": small, so with a low-passed encoding the head learns most of the geometry from the kd-tree "
                 "labels rather than reading it out of the NeRF (the paper's premise is that the NeRF's layers hold it)."
                 if abs(ch["val_acc"] - c_["val_acc"]) < 0.01 else "."))
        w("")
    else:
        w(f"sigma = {sigma:g} ({sig['rule']}).\n")

def _attachment(f: _Facts, w: Callable[[str], None]) -> None:
    """3. The attachment study (the paper's Figure 2), or why it was not run."""
    name, m, rel, bake_cmd, t, mt = f.name, f.m, f.rel, f.bake_cmd, f.t, f.mt
    served_k, acc, st, sv, sigma = f.served_k, f.acc, f.st, f.sv, f.sigma
    w("## 3. Attachment study (the paper's Figure 2)\n")
    if not any(m["studies"].values()):
        w(f"Not run: the head's trunk is {m.get('trunk_source') or 'without trained layers'}, so there are no "
          f"trained layers to attach along (served depth k={served_k}).\n")
    else:
        w(f"Produced by `{bake_cmd}` (stage *study*, {t['study_s']} s). One head per depth k on the frozen trunk "
          f"(positional encoding + NeRF layers 1..k), head {st['head']}, BCE, Adam lr {st['lr']} -> {st['lr_final']} "
          f"(exponential), batch {st['batch_size']}. An epoch = {st['batches_per_epoch']} fresh batches "
          f"({st['batches_per_epoch'] * st['batch_size']:,} samples: x ~ U(box), r ~ U(trained range)); study heads: "
          f"{st['epochs']} epochs; the served head: {sv['epochs']} epochs of {sv['batches_per_epoch']} batches "
          "(the study is shorter to fit the time budget, so its accuracies are lower bounds of what each depth reaches). "
          f"Held-out accuracy: {mt['served']['acc_samples']:,} fresh samples (seed 12345, never trained on). "
          "The study runs on the paper's trunk (sigma 0) and on the served sigma.\n")
        sgs = list(m["studies"])
        w("Accuracy is held-out (test seed); the cosine (median, near obstacles) and the distance MAE (normalised, "
          "bisection) are on the validation points of section 2.\n")
        w("| k | " + " | ".join(f"sigma {sg}: accuracy / cosine / MAE" for sg in sgs) + " |\n|---|" + "---|" * len(sgs))

        def cell(r_: dict | None) -> str:
            if r_ is None:
                return ""
            return f"{r_['val_acc']:.4f} / {_f(r_.get('val_cos_median'), 3)} / {_f(r_.get('val_mae_norm'), 4)}"

        for k in m["studies"][sgs[0]]:
            w(f"| {k} | " + " | ".join(cell(m["studies"][sg].get(k)) for sg in sgs) + " |")
        w(f"\nServed head: k={served_k}, sigma {sigma:g}, {sv['epochs']} epochs: held-out accuracy **{acc:.4f}** "
          f"({m['served_training']['wall_s']} s).")
        at = m["studies"].get(f"{sigma:g}") or m["studies"][sgs[0]]
        krule = mt["served"].get("k_rule", "fixed")
        w(f"Served depth k={served_k}: {krule}.")
        if str(served_k) in at and "2" in at and served_k != 2:
            a2, ak = at["2"], at[str(served_k)]
            w(f" The paper serves k=2; in this study k={served_k} beats it on all we measure: accuracy "
              f"{ak['val_acc']:.4f} vs {a2['val_acc']:.4f}, median gradient cosine {_f(ak.get('val_cos_median'), 3)} vs "
              f"{_f(a2.get('val_cos_median'), 3)}, distance MAE {_f(ak.get('val_mae_norm'))} vs {_f(a2.get('val_mae_norm'))}. "
              f"To serve k=2 anyway: `nerfgrad bake {name} --k 2`.")
        w(f" The sigma sweep and the \"paper\" heads use the paper's k={mt.get('paper_head', {}).get('k', 2)}.\n")
        for sg in sgs:
            w(f"![attachment study, sigma {sg}]({rel[f'attachment_{sg}']})\n")

def _distance(f: _Facts, w: Callable[[str], None]) -> None:
    """4. The two distance methods, their calibration and MAE on both sets."""
    m, rel, bake_cmd, cfg, t, rr, d, sm, pp = f.m, f.rel, f.bake_cmd, f.cfg, f.t, f.rr, f.d, f.sm, f.pp
    w("## 4. Distance\n")
    cal = m["calibration"]["chosen"]
    w(f"Produced by `{bake_cmd}` (stage *evaluate*, {t['evaluate_s']} s; served head, MSE baseline and their sigma-0 twins trained two at a time in {t['served_and_baselines_s']} s).\n")
    w(f"- (a) logit: d = scale * (-lambda(x, R)) + offset. Fitted by least squares on validation points (seed 2002) whose "
      f"true ESDF lies in the trained range, for each candidate R; the R with the lowest validation MAE is kept: "
      f"R = {cal['radius']:.4f}, scale = {cal['scale']:.5f}, offset = {cal['offset']:.5f}.")
    w("\n| R | scale | offset | validation MAE in range |\n|---|---|---|---|")
    for row in m["calibration"]["sweep"]:
        w(f"| {row['radius']:.4f} | {row['scale']:.5f} | {row['offset']:.5f} | {row['val_mae_band']:.4f} |")
    w(f"\n- (b) bisection: the radius where P(obstacle within r) = 0.5, {cfg['bisection_steps']} bisection steps on "
      f"[{rr[0]:.4f}, {rr[1]:.4f}]; metric by construction, clamped to that range (inside an obstacle it reports "
      f"{rr[0]:.4f}, beyond {rr[1]:.4f} it reports {rr[1]:.4f}); gradient by the implicit function theorem.")
    w(f"- Served: **{sm}** — {m['distance_choice']['why']}. The other stays selectable per request "
      "(scene.json `distance.method` is the default).")
    bl = m["baseline_training"]["config"]
    w(f"- Baseline: the same architecture and trunk (k={bl['k']}, sigma {bl['encoding_sigma']:g}, same head, "
      f"{bl['epochs']} epochs) trained with MSE on the signed ESDF, queried at the middle radius; its batches are "
      f"drawn from a fixed pool of {bl['pool']:,} ESDF samples (an exact ESDF query costs ~10x a label query).")
    w("\nHow the MAE is measured (ground truth: the kd-tree ESDF, world units):\n")
    w(f"- *clipped*: both fields clipped to the trained range [{rr[0]:.4f}, {rr[1]:.4f}] (what (b) can resolve); "
      "*normalised*: then each field min-max normalised to [0,1] over the evaluated set, as the paper does, "
      f"which amounts to dividing by about {rr[1] - rr[0]:.3f};")
    w("- *in range*: no clipping, only points whose true ESDF lies in the trained range;")
    w("- *paper protocol*: the raw negated logit (or raw regression) and the unclipped ESDF, each min-max normalised "
      "over the x=0 slice (the paper's Figure 3 protocol; it rewards getting the far field's ordering right).\n")
    w(f"Sets: the x=0 slice ({cfg['slice_n']}x{cfg['slice_n']} cell centres over the box's y-z face) and "
      f"{cfg['test_n']:,} uniform random points in the box (seed 3003).\n")
    w("| method | set | MAE clipped (world) | MAE clipped, normalised | MAE in range (world) | share in range |\n|---|---|---|---|---|---|")
    for meth in d:
        for sname, key in (("x=0 slice", "slice_x0"), ("random", "random")):
            r_ = d[meth][key]
            w(f"| {_label(meth, sm)} | {sname} | {_f(r_['mae_world_clipped'])} | "
              f"{_f(r_['mae_norm_clipped'])} | {_f(r_['mae_world_band'])} | {r_['band_fraction']:.3f} |")
    w(f"\nPaper protocol on the x=0 slice (raw fields, unclipped, min-max normalised): negated raw logit at R, "
      f"sigma* {_f(pp.get('logit_raw_served'))}, sigma 0 {_f(pp.get('logit_raw_paper'))} (paper 0.039); MSE regression "
      f"sigma* {_f(pp.get('regression_raw'))}, sigma 0 {_f(pp.get('paper_regression_raw'))} (paper 0.175).\n")
    w(f"![x=0 slice, clipped protocol]({rel['slice']})\n")
    w(f"![x=0 slice, paper protocol]({rel['slice_paper']})\n")
    pc = (m["calibration"].get("paper") or {}).get("chosen")
    if pc:
        w(f"The paper's head (sigma 0) has its own calibration, fitted the same way: R = {pc['radius']:.4f}, "
          f"scale = {pc['scale']:.5f}, offset = {pc['offset']:.5f}.\n")

def _gradient(f: _Facts, w: Callable[[str], None]) -> None:
    """5. The gradient cosine against the ground truth's near obstacles."""
    rel, bake_cmd, cfg, mt, sm = f.rel, f.bake_cmd, f.cfg, f.mt, f.sm
    w("## 5. Gradient\n")
    w(f"Produced by `{bake_cmd}` (stage *evaluate*). Cosine similarity between a method's gradient and the ground-truth "
      f"ESDF gradient (unit vector from the nearest kept centre to x) at {cfg['grad_n']:,} uniform points with "
      f"0 < ESDF <= {cfg['near']} (seed 4004). A zero gradient counts as cosine 0.\n")
    w("| method | median | p10 | p25 | mean | share >= 0.9 |\n|---|---|---|---|---|---|")
    for meth, s_ in mt["gradient_cosine_near"].items():
        w(f"| {_label(meth, sm)} | {_f(s_['median'])} | {_f(s_['p10'])} | {_f(s_['p25'])} | "
          f"{_f(s_['mean'])} | {_f(s_['share_ge_0.9'])} |")
    w(f"\n![gradient quiver at x=0]({rel['quiver']})\n")
    if "quiver_paper" in rel:
        w(f"![the paper's gradient at x=0]({rel['quiver_paper']})\n")

def _served(f: _Facts, w: Callable[[str], None]) -> None:
    """6. What the scene directory holds."""
    name, bake_cmd, served_k, sigma = f.name, f.bake_cmd, f.served_k, f.sigma
    w("## 6. What is served\n")
    w(f"- scenes/{name}/ (written by `{bake_cmd}` via scene.write_scene): trunk layers 1..{served_k} (encoding sigma "
      f"{sigma:g} folded in, recorded in scene.json `provenance.trunk`) and the head in "
      "geometry.safetensors, everything else in scene.json (`metrics` holds the summary above).")
    w("- Distances and gradients inside the box come from the network as described; points outside the box never "
      "reach it: the engine answers with the documented conservative bound from the nearest box point (engine.py).")

def _budget(f: _Facts, w: Callable[[str], None]) -> None:
    """7. Time per stage against the budget, and the rates."""
    name, m, cfg, t, b = f.name, f.m, f.cfg, f.t, f.b
    w("\n## 7. Time budget\n")
    total = t["total_s"] + (b["wall_s"] if b.get("reused") else 0.0)
    w(f"Budget: `nerfgrad bake {name}` within 60 minutes on 2 cores; this run: {total / 60:.1f} min"
      + (f" counting the reused bake's {b['wall_s']} s" if b.get("reused") else "")
      + f" (bake on {m['machine']['threads']} threads, heads {cfg.get('parallel_heads', 1)} at a time on "
        f"{cfg.get('head_threads', 1)} thread each)"
      + (f"; 1-minute load average {m['machine']['load_average_start_end'][0]} at the start and "
         f"{m['machine']['load_average_start_end'][1]} at the end on {m['machine']['cpus']} CPUs (other work slows "
         "every stage)" if "load_average_start_end" in m["machine"] else "") + ".\n")
    w("| stage | seconds |\n|---|---|")
    for k, v in t.items():
        w(f"| {k.removesuffix('_s')} | {v} |")
    w(f"\nRates: bake {b['evaluated'] / max(b['wall_s'], 1e-9):,.0f} MLP points/s; served head "
      f"{m['served_training']['steps'] / max(m['served_training']['wall_s'], 1e-9):.0f} steps/s.\n")

#: The report's sections in order, each writing its lines through ``w``.
SECTIONS = (_title, _summary, _bake, _encoding, _attachment, _distance, _gradient, _served, _budget)


def write_report(name: str, work: Path, out_dir: Path) -> Path:
    """``<out_dir>/<name>.md`` and its pictures from the bake's work dir; the report's path."""
    work, out_dir = Path(work), Path(out_dir)
    mpath = work / "metrics.json"
    if not mpath.is_file():
        raise SystemExit(f"{mpath}: missing; run `nerfgrad bake {name}` first (its work dir holds the evaluation)")
    m = json.loads(mpath.read_text())
    fig_dir = out_dir / name
    with np.load(work / "eval.npz") as ev:
        figs = _draw(name, m, ev, fig_dir)
    f = _facts(name, work, out_dir, m, {k: f"{name}/{p.name}" for k, p in figs.items()})
    L: list[str] = []
    for section in SECTIONS:
        section(f, L.append)
    L += ["## Reproduce\n", f"    {f.bake_cmd}\n    {f.rep_cmd}\n"]
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.md"
    path.write_text("\n".join(L) + "\n")
    return path
