"""`nerfgrad bake` and `nerfgrad report`: a NeRF artifact in, a served scene and its report out.

    NeRF -> density bake (res^3 cell centres, MLP only inside the NeRF's occupancy grid)
         -> threshold by silhouette IoU against the training masks -> kd-tree ground truth
         -> sigma sweep: the trunk encoding's low-pass, chosen on validation (k=2), + a random-trunk control
         -> attachment study k = 1..8 at sigma 0 and at the chosen sigma (the paper's Figure 2);
            the served k is chosen from it on validation
         -> served head, MSE-regression baseline, and both again on the paper's trunk (k=2, sigma 0)
         -> (a) logit calibration and (b) bisection distance, evaluated; the better one is served
         -> scenes/<name>/ via scene.write_scene, and runs/reports/<name>.md via report.py

Every choice (threshold, sigma, k, distance method) is made on training masks or validation
samples; the numbers reported as held-out or test use seeds no choice ever saw.

Everything expensive lands in the work dir (runs/bake-<name>/, outside the repo) and is reused:
the bake (``baked.npz``), the threshold sweep, the heads, the full metrics and the arrays the
figures are drawn from. The scene (tens of kB of JSON plus the head weights) goes to scenes/<name>,
the report with its pictures to runs/reports/ (reports/ keeps the ones the docs show). ``--quick`` is a smoke mode (small grid, short heads) that
writes to runs/ unless told otherwise, so it never overwrites the shipped scene.

An *epoch* is ``batches_per_epoch`` fresh batches of ``batch_size`` uniformly drawn samples
(x in the box, r in the trained range), so its size is a unit of work, not a pass over a set.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch
from safetensors.torch import save_file

from nerfgrad.pipeline.bake import (
    BAKE_FILE,
    SEEN_OPTICAL_DEPTH,
    BakeConfig,
    BakedDensity,
    ThresholdChoice,
    bake_density,
    choose_threshold,
    held_out_iou,
)
from nerfgrad.pipeline.evaluate import (
    ValidationSet,
    accuracy_on,
    batched,
    bisection_method,
    cosine_stats,
    distance_metrics,
    fit_logit_calibration,
    logit_method,
    near_points,
    paper_protocol_mae,
    regression_method,
    slice_points,
    uniform_points,
    with_box_faces,
)
from nerfgrad.groundtruth import GroundTruth, PointCloudTruth
from nerfgrad.pipeline.nerf.artifact import WEIGHTS as NERF_WEIGHTS
from nerfgrad.pipeline.nerf.artifact import NerfModel, load_nerf
from nerfgrad.pipeline.nerf.data import DATA_ENV, DATASET_SOURCE
from nerfgrad.pipeline.training import train_head
from nerfgrad.provenance import git_commit, sha256
from nerfgrad.model.config import HeadTrainConfig, Normalisation, RadiusRange
from nerfgrad.model.head import GeometryNet, LogitCalibration
from nerfgrad.model.nerf import NeRF, NerfConfig

if TYPE_CHECKING:
    from nerfgrad.pipeline.splat import Cameras

THRESHOLD_FILE = "threshold.json"
#: The bake's cells some training camera saw (packed bits) and how they were counted: load_truth
#: applies them, so the reports and the planning evaluation judge against the truth the head learned.
OBSERVED_FILE = "observed.npz"
METRICS_FILE = "metrics.json"
EVAL_FILE = "eval.npz"


@dataclass(frozen=True)
class PipelineConfig:
    """Every knob of one bake. ``full()`` fits the 60-minute, 2-core budget; ``quick()`` is a smoke test."""

    bake: BakeConfig = BakeConfig()
    served: HeadTrainConfig = HeadTrainConfig(k=2, epochs=300, batches_per_epoch=100, lr=2e-3, lr_final=5e-5, seed=0)
    baseline_epochs: int = 300  # the MSE baseline: the served head's config with loss="mse"
    study: HeadTrainConfig = HeadTrainConfig(k=1, epochs=50, batches_per_epoch=100, lr=2e-3, lr_final=5e-5, seed=10)
    study_ks: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    # the attachment study runs at sigma = 0 (the paper's trunk) and at the served head's sigma
    study_at_served_sigma: bool = True
    # encoding low-pass sigma (world units) of the served head: None = chosen on validation from the sweep
    # (run at the paper's depth, served.k = 2)
    sigma: float | None = None
    # attachment depth of the served head: None = chosen on validation from the study at the chosen sigma
    k: int | None = None
    sigma_sweep: tuple[float, ...] = (0.0, 0.03, 0.06, 0.12, 0.24)
    control: bool = True  # also train a head on a *random* (untrained) trunk: what does the NeRF contribute?
    paper_heads: bool = True  # also train the served head and the baseline on the paper's trunk (sigma 0), to compare
    mse_baseline: bool = True  # also train the MSE-regression baseline (a research extra: `nerfgrad build` skips it)
    baseline_pool: int = 1_000_000  # ESDF samples the MSE baseline draws its batches from
    iou_resolution: int = 100  # masks are compared at this many pixels square
    # cells no training camera saw (by the bake's own occlusion: bake.observed_cells) count as occupied
    # in the ground truth, so the head never learns clearance nobody measured (inside hollow shells,
    # behind walls, outside every frustum): the floor scene's false-free rate 13% -> 1.6% for the bake
    unseen_occupied: bool = True
    # ...and a camera's ray also stops where the bake's density it crossed reaches this optical depth
    # (ln 2: transmittance 1/2, the renders' median depth), so a wall the NeRF made faint (below the
    # threshold, opaque in the renders) still hides what is behind it: the room scene. None: `occ` only
    seen_optical_depth: float | None = round(SEEN_OPTICAL_DEPTH, 6)
    iou_views: int = 100  # training views used to choose the threshold
    held_out_views: int = 25  # test views used to check it
    curve_n: int = 20_000  # validation samples per learning-curve point
    acc_n: int = 100_000  # final held-out accuracy samples
    calib_n: int = 200_000  # points drawn for the logit calibration (those with ESDF in range are used)
    test_n: int = 100_000  # random evaluation points
    slice_n: int = 200  # the x=0 slice is slice_n x slice_n cell centres
    quiver_n: int = 40
    grad_n: int = 20_000  # points within `near` of an obstacle for the gradient cosine
    near: float = 0.25  # world units
    bisection_steps: int = 16
    logit_radii_normalised: tuple[float, ...] = (0.005, 0.025, 0.05, 0.1, 0.15, 0.2, 0.25)
    threads: int = 2  # the bake's big matmuls use both cores
    head_threads: int = 1  # a 1000-sample head step is too small to gain from a second thread (measured)
    parallel_heads: int = 2  # independent heads train this many at a time, in threads (see train_many)

    @staticmethod
    def full() -> "PipelineConfig":
        return PipelineConfig()

    @staticmethod
    def quick() -> "PipelineConfig":
        c = PipelineConfig()
        return replace(c, bake=replace(c.bake, res=160),
                       served=replace(c.served, epochs=20, batches_per_epoch=50),
                       baseline_epochs=20,
                       study=replace(c.study, epochs=4, batches_per_epoch=50),
                       iou_views=25, held_out_views=10, curve_n=5000, acc_n=20_000, calib_n=50_000,
                       test_n=20_000, slice_n=100, quiver_n=30, grad_n=5000, sigma_sweep=(0.0, 0.06, 0.12),
                       baseline_pool=100_000, study_ks=(1, 2, 4, 8))

    def with_threads(self, threads: int, head_threads: int) -> "PipelineConfig":
        return replace(self, threads=threads, head_threads=head_threads, bake=replace(self.bake, threads=threads),
                       served=replace(self.served, threads=head_threads), study=replace(self.study, threads=head_threads))

    def baseline(self, sigma: float, k: int) -> HeadTrainConfig:
        """The served head's architecture, trunk and schedule, with the MSE loss on the ESDF."""
        return replace(self.served, k=k, loss="mse", epochs=self.baseline_epochs, seed=self.served.seed + 1,
                       encoding_sigma=sigma, pool=self.baseline_pool)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["served"], d["study"] = self.served.to_dict(), self.study.to_dict()
        return d


# --- small helpers ----------------------------------------------------------------------------

def log(msg: str) -> None:
    print(f"[bake] {msg}", flush=True)


def save_head(net: GeometryNet, summary: dict, path: Path) -> None:
    """Head weights (safetensors) and their training summary (JSON) in the work dir."""
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().contiguous() for k, v in net.state_dict().items()}, str(path))
    path.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")


def load_truth(work: str | Path, workers: int = -1) -> tuple[PointCloudTruth, dict]:
    """The kd-tree ground truth of a finished bake (for the report and the planning evaluation).

    Returns the truth and the threshold record. World units, the scene box of the bake.
    """
    work = Path(work)
    baked = BakedDensity.load(work / BAKE_FILE)
    th = json.loads((work / THRESHOLD_FILE).read_text())
    seen = load_observed(work / OBSERVED_FILE, baked.res) if (work / OBSERVED_FILE).exists() else None
    return baked.truth(float(th["chosen"]), workers=workers, seen=seen), th


def load_observed(path: Path, res: int) -> np.ndarray:
    with np.load(path) as z:
        return np.unpackbits(z["seen"], count=res ** 3).astype(bool).reshape((res,) * 3)


def stage_unseen(baked: BakedDensity, threshold: float, data: str | None, cfg: "PipelineConfig",
                 work: Path, cameras: "Cameras | None" = None) -> np.ndarray | None:
    """The cells some training camera saw (:func:`observed_cells`, on the bake's occupancy at
    ``threshold``), saved in the work dir for :func:`load_truth`; None where unseen cells stay
    free (``--unseen free``, or no cameras). The cameras are ``cameras`` where given (a splat's,
    :mod:`nerfgrad.pipeline.splat`), else the training split of ``data``."""
    path = work / OBSERVED_FILE
    path.unlink(missing_ok=True)
    if not cfg.unseen_occupied or (data is None and cameras is None):
        log("unseen cells: left free (" + ("--no-unseen-occupied" if data or cameras else
                                           "no cameras: no --data, and none beside the splat") + ")")
        return None
    from nerfgrad.pipeline.bake import observed_cells

    if cameras is None:
        from nerfgrad.pipeline.nerf.datasets import read_dataset

        tr = read_dataset(data, cfg.iou_resolution, ("train",)).train
        (h, w), k0, c2w, views = tr.hw, tr.intrinsics.to(torch.float64), tr.c2w, len(tr.names)
        s = max(1.0, baked.res / max(h, w))  # about a ray per cell across the frame
    else:
        h, w, k0, c2w, views = cameras.h, cameras.w, torch.from_numpy(cameras.k), cameras.c2w, len(cameras.c2w)
        s = baked.res / max(h, w)  # a ray per cell across the frame (the cameras have no images to match)
    k = k0 * s
    occ = baked.occupancy(threshold)
    tau = cfg.seen_optical_depth
    stop_at = {} if tau is None else {"sigma": baked.density_grid(), "optical_depth": tau}
    seen = observed_cells(occ, baked.lo, baked.hi, c2w, k, int(round(h * s)), int(round(w * s)), progress=True,
                          **stop_at)
    np.savez_compressed(path, seen=np.packbits(seen.reshape(-1)))
    stop = "the first kept cell" + ("" if tau is None else f" or optical depth {tau:g}, whichever is first")
    log(f"unseen cells: {int((~seen & ~occ).sum())} free cells no training camera saw count as occupied "
        f"({views} cameras, {int(round(w * s))}x{int(round(h * s))} rays each, stopping at {stop})")
    return seen


# --- stages -----------------------------------------------------------------------------------

def stage_bake(model: NeRF, grid, nerf_sha: str, cfg: BakeConfig, work: Path, reuse: bool) -> BakedDensity:
    path = work / BAKE_FILE
    key_path = work / "bake_key.json"
    key = {"nerf_sha256": nerf_sha, **dataclasses.asdict(replace(cfg, threads=0, chunk=0, device="cpu"))}
    if reuse and path.is_file() and key_path.is_file() and json.loads(key_path.read_text()) == key:
        log(f"reusing {path} (same NeRF and bake config)")
        return BakedDensity.load(path)
    try:
        baked = bake_density(model.to(cfg.device), grid, cfg)
    finally:
        model.cpu()  # the heads train on the CPU
    baked.save(path)
    key_path.write_text(json.dumps(key, indent=2) + "\n")
    return baked


#: in a bake's work dir: the capture's sparse points in the served frame ((P, 3) float64, .npy), which
#: a build writes where its data has a sparse model; the threshold without masks is checked by them
SPARSE_POINTS_FILE = "capture-points.npy"


def stage_threshold(baked: BakedDensity, data: str | None, fixed: float | None, cfg: PipelineConfig,
                    work: Path) -> dict:
    if fixed is not None:
        th = {"chosen": float(fixed), "rule": "given on the command line (--threshold)", "kept": int((baked.sigma >= fixed).sum())}
    else:  # any layout read_dataset takes, each view through its own intrinsics; bad data: one line, exit 2
        from nerfgrad.pipeline.nerf.datasets import exit_on_dataset_error, read_dataset
        from nerfgrad.pipeline.nerf.frames import DatasetNotFound

        with exit_on_dataset_error("nerfgrad bake"):
            if data is None:
                raise DatasetNotFound(f"no --data given: the density threshold is chosen from the training masks; pass "
                                      f"--data DIR (or set {DATA_ENV}), or --threshold SIGMA to fix it. For the "
                                      f"NeRF-synthetic scenes download {DATASET_SOURCE}")
            tr = read_dataset(data, cfg.iou_resolution, ("train",)).train
        if tr.alpha is None:  # no masks: the rendered surface of the training rays, checked by the sparse points
            from nerfgrad.pipeline.bake import surface_threshold

            pts_file = work / SPARSE_POINTS_FILE
            points = np.load(pts_file) if pts_file.is_file() else None
            h, w = tr.hw
            try:
                th = surface_threshold(baked, tr.c2w, tr.intrinsics, h, w, points=points).to_dict()
            except ValueError as e:
                raise SystemExit(f"nerfgrad bake: {data}: {e}") from None
            (work / THRESHOLD_FILE).write_text(json.dumps(th, indent=2) + "\n")
            log(f"density threshold {th['chosen']:g} ({th['rule']}); {th['kept']} cells kept")
            return th
        with exit_on_dataset_error("nerfgrad bake"):
            sel = np.linspace(0, len(tr.names) - 1, min(cfg.iou_views, len(tr.names))).round().astype(int)
            choice: ThresholdChoice = choose_threshold(baked, tr.alpha[sel], tr.c2w[sel], tr.intrinsics[sel])
            te = None
            if cfg.held_out_views:
                try:
                    te = read_dataset(data, cfg.iou_resolution, ("test",), limit=cfg.held_out_views).test
                except DatasetNotFound:  # a NeRF-synthetic folder without transforms_test.json: no held-out check
                    pass
            if te is not None and te.alpha is not None:
                choice.held_out = {"split": "test", "views": len(te.names),
                                   "iou": held_out_iou(baked, choice.chosen, te.alpha, te.c2w, te.intrinsics,
                                                       choice.mask_alpha)}
        th = choice.to_dict()
    (work / THRESHOLD_FILE).write_text(json.dumps(th, indent=2) + "\n")
    log(f"density threshold {th['chosen']:g} ({th['rule']}); {th['kept']} cells kept"
        + (f", IoU {th['chosen_iou']:.4f}" if "chosen_iou" in th else ""))
    return th


@dataclass
class HeadJob:
    """One head to train: which trunk, which config, and what to record each epoch."""

    label: str
    model: NeRF
    cfg: HeadTrainConfig
    on_epoch: Callable[[int, GeometryNet], dict | None] | None = None


def train_many(jobs: list[HeadJob], truth: GroundTruth, norm: Normalisation,
               workers: int) -> list[tuple[GeometryNet, dict]]:
    """Train independent heads, ``workers`` at a time in threads (results in job order).

    Why threads: a head step is a few small matmuls plus a kd-tree query, all of which release
    the GIL, so two 1-thread heads keep both cores busy where one 2-thread head cannot (its
    matmuls are too small to split). Each head's result depends only on its own seed.
    """
    if workers <= 1 or len(jobs) <= 1:
        return [train_head(j.model, truth, norm, j.cfg, desc=j.label, on_epoch=j.on_epoch) for j in jobs]
    with ThreadPoolExecutor(max_workers=workers) as ex:
        futs = [ex.submit(train_head, j.model, truth, norm, j.cfg, True, j.label, j.on_epoch, i % workers)
                for i, j in enumerate(jobs)]
        return [f.result() for f in futs]


def study_jobs(model: NeRF, cfg: PipelineConfig, sigma: float, curve_set: ValidationSet) -> list[HeadJob]:
    """Attachment study: the same head trained on trunks cut after k = 1..8 NeRF layers."""
    return [HeadJob(f"study k={k} sigma={sigma:g}", model, replace(cfg.study, k=k, seed=cfg.study.seed + k,
                                                                  encoding_sigma=sigma),
                    lambda e, n: {"val_acc": accuracy_on(n, curve_set)}) for k in cfg.study_ks]


def study_record(jobs: list[HeadJob], results: list[tuple[GeometryNet, dict]], acc_set: ValidationSet,
                 probe: "ValidationProbe", rr: RadiusRange, steps: int) -> dict:
    """Per depth: ``val_acc`` is the held-out accuracy on the test samples (seed 12345, the paper's
    Figure 2 measure, reported); ``validation_acc``, ``val_cos_median`` and ``val_mae_norm`` are on
    validation samples and are what :func:`choose_k` selects by, so no test number picks k."""
    out = {}
    for job, (net, summ) in zip(jobs, results):
        acc = accuracy_on(net, acc_set)
        sc = probe.score(net, rr, steps)
        out[str(job.cfg.k)] = {"val_acc": acc, "validation_acc": sc["val_acc"], "val_cos_median": sc["val_cos_median"],
                               "val_mae_norm": sc["val_mae_norm"],
                               "wall_s": summ["wall_s"], "steps": summ["steps"],
                               "curve": [[h["epoch"], h["val_acc"]] for h in summ["history"]]}
        log(f"{job.label}: held-out accuracy {acc:.4f}, validation cosine {sc['val_cos_median']:.4f}, "
            f"MAE {sc['val_mae_norm']:.4f} ({summ['wall_s']} s)")
    return out


@dataclass
class ValidationProbe:
    """What the sigma sweep is judged on: validation samples disjoint from every test set."""

    acc: ValidationSet
    near_x: np.ndarray
    near_g: np.ndarray
    uni_x: np.ndarray
    uni_e: np.ndarray

    @staticmethod
    def draw(truth: GroundTruth, norm: Normalisation, cfg: PipelineConfig, acc: ValidationSet) -> "ValidationProbe":
        near_x = near_points(truth, norm, max(cfg.grad_n // 4, 1000), cfg.near, seed=5005)
        uni_x = uniform_points(norm, max(cfg.test_n // 5, 2000), seed=6006)
        return ValidationProbe(acc, near_x, truth.signed_distance_gradient(near_x), uni_x, truth.signed_distance(uni_x))

    def score(self, net: GeometryNet, rr: RadiusRange, steps: int) -> dict:
        fn = bisection_method(net, rr, steps)
        _, g = batched(fn, self.near_x, need_grad=True)
        d, _ = batched(fn, self.uni_x, need_grad=False)
        return {"val_acc": accuracy_on(net, self.acc), "val_cos_median": cosine_stats(g, self.near_g)["median"],
                "val_mae_norm": distance_metrics(d, self.uni_e, rr)["mae_norm_clipped"]}


def stage_sigma(model: NeRF, truth: GroundTruth, norm: Normalisation, cfg: PipelineConfig,
                probe: ValidationProbe, rr: RadiusRange, workers: int) -> tuple[float, dict]:
    """Short k-served heads for each encoding sigma; pick one on validation, never on test data.

    Rule: among the sigmas whose validation accuracy is within 0.005 of the sweep's best and
    whose validation distance MAE (normalised) is within 0.005 of the best, the one with the
    highest median gradient cosine near obstacles; cosines within 0.01 of that count as tied and
    the smallest sigma wins (it keeps the most geometric detail).
    """
    rows = []
    jobs = [HeadJob(f"sigma sweep {sg:g}", model, replace(cfg.study, k=cfg.served.k, seed=cfg.study.seed + 100,
                                                          encoding_sigma=sg)) for sg in cfg.sigma_sweep]
    for sg, (net, summ) in zip(cfg.sigma_sweep, train_many(jobs, truth, norm, workers)):
        rows.append({"sigma": sg, **probe.score(net, rr, cfg.bisection_steps), "wall_s": summ["wall_s"]})
        log(f"sigma {sg:g}: " + ", ".join(f"{k} {v:.4f}" for k, v in rows[-1].items() if k.startswith("val_")))
    pick = pick_by_validation(rows, "sigma")
    rule = ("highest validation median gradient cosine (ties within 0.01: the smallest sigma) among sigmas within "
            "0.005 of the best validation accuracy and of the best validation distance MAE")
    return float(pick["sigma"]), {"sweep": rows, "chosen": pick["sigma"], "rule": rule,
                                  "head": cfg.study.to_dict() | {"k": cfg.served.k}}


def pick_by_validation(rows: list[dict], key: str) -> dict:
    """Among the rows within 0.005 of the best validation accuracy and of the best validation MAE,
    the highest median gradient cosine; cosines within 0.01 of it are tied and the smallest ``key`` wins."""
    best_acc = max(r["val_acc"] for r in rows)
    best_mae = min(r["val_mae_norm"] for r in rows)
    ok = [r for r in rows if r["val_acc"] >= best_acc - 0.005 and r["val_mae_norm"] <= best_mae + 0.005] or rows
    top = max(r["val_cos_median"] for r in ok)
    return min((r for r in ok if r["val_cos_median"] >= top - 0.01), key=lambda r: r[key])


def choose_k(study: dict) -> tuple[int, str]:
    """The served attachment depth from the study at the served sigma, by the sweep's own rule."""
    rows = [{"k": int(k), "val_acc": v["validation_acc"], "val_mae_norm": v["val_mae_norm"],
             "val_cos_median": v["val_cos_median"]} for k, v in study.items()]
    pick = pick_by_validation(rows, "k")
    return pick["k"], ("highest validation median gradient cosine (ties within 0.01: the shallower k) among depths "
                       "within 0.005 of the study's best validation accuracy and of its best validation distance MAE")


#: the served depth on a grid NeRF's random trunk: one layer, as on Lego's trained trunk
GRID_TRUNK_K = 1
#: seed of a grid NeRF's random trunk (recorded in scene.json's provenance)
GRID_TRUNK_SEED = 7


def trunk_source(model: NerfModel, seed: int) -> tuple[NeRF, str]:
    """The MLP whose first k point layers the head attaches to, and a sentence that says which.

    A vanilla NeRF: its own layers (the paper's setting). A grid NeRF has none; its head attaches
    to the positional encoding through one seeded *random* layer of the vanilla shape (random
    Fourier features), so the served scene format and the serving engine are unchanged. Why not
    the grid's own trilinear features: their gradient jumps at every cell face, and the head's
    gradient is the product. What it costs: Lego's random-trunk control (reports/lego.md,
    section 2) trailed the trained trunk by 0.003 in accuracy, 0.014 in gradient cosine and 0.002
    in normalised distance MAE, with the encoding low-passed as served.
    """
    if isinstance(model, NeRF):
        return model, "the trained NeRF's own point layers"
    with torch.random.fork_rng(devices=[]):  # the caller's random stream is left as it was
        torch.manual_seed(GRID_TRUNK_SEED + seed)
        rand = NeRF(NerfConfig()).eval()
    return rand, (f"a seeded random layer of the vanilla NeRF's shape (torch seed {GRID_TRUNK_SEED + seed}): "
                  "the grid NeRF has no point layers, and Lego's random-trunk control showed the trained ones add little")


def control_job(model: NeRF, cfg: PipelineConfig, sigma: float) -> HeadJob:
    """The sweep's short head on an untrained NeRF trunk of the same shape (seeded): the NeRF's contribution."""
    torch.manual_seed(cfg.served.seed + 99)
    rand = NeRF(model.config).eval()
    return HeadJob("control: random trunk", rand,
                   replace(cfg.study, k=cfg.served.k, seed=cfg.study.seed + 100, encoding_sigma=sigma))


def control_record(result: tuple[GeometryNet, dict], sigma: float, probe: ValidationProbe, rr: RadiusRange,
                   steps: int) -> dict:
    net, summ = result
    row = {"sigma": sigma, **probe.score(net, rr, steps), "wall_s": summ["wall_s"]}
    log("control (random trunk): " + ", ".join(f"{k} {v:.4f}" for k, v in row.items() if k.startswith("val_")))
    return row


#: evaluated distance fields: name -> (net key, kind). "paper_*" are the sigma = 0 heads (the paper's trunk).
METHODS = {
    "bisection": ("served", "bisection"), "logit": ("served", "logit"), "regression": ("baseline", "regression"),
    "paper_logit": ("paper", "logit"), "paper_bisection": ("paper", "bisection"),
    "paper_regression": ("paper_baseline", "regression"),
}


def evaluate_fields(nets: dict[str, GeometryNet], cals: dict[str, LogitCalibration], truth: GroundTruth,
                    norm: Normalisation, rr: RadiusRange, cfg: PipelineConfig,
                    box: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[dict, dict]:
    """Distance and gradient metrics of every method on the slice, random points and near points;
    with ``box`` (the served bounds), each as the engine serves it there (the box's faces an
    obstacle: :func:`~nerfgrad.pipeline.evaluate.with_box_faces`)."""
    methods = {}
    for name, (key, kind) in METHODS.items():
        if key not in nets:
            continue
        net = nets[key]
        fn = (bisection_method(net, rr, cfg.bisection_steps) if kind == "bisection" else
              logit_method(net, cals[key]) if kind == "logit" else
              regression_method(net, 0.5 * (rr.lo + rr.hi)))
        methods[name] = fn if box is None else with_box_faces(fn, box[0], box[1], rr.lo, kind)
    # the slice x = centre through the normalisation cube (its y, z span), world units
    centre = np.asarray(norm.centre, dtype=np.float64)
    xs = slice_points(cfg.slice_n, -norm.scale, norm.scale, x0=0.0) + centre
    xr = uniform_points(norm, cfg.test_n, seed=3003)
    xn = near_points(truth, norm, cfg.grad_n, cfg.near, seed=4004)
    es, er = truth.signed_distance(xs), truth.signed_distance(xr)
    gt_near = truth.signed_distance_gradient(xn)
    metrics: dict = {"slice_x0": {}, "random": {}, "gradient_near": {}, "paper_protocol": {}}
    n = cfg.slice_n
    inside = truth.inside(xs) if hasattr(truth, "inside") else es < 0
    arrays: dict = {"slice_esdf": es.reshape(n, n).astype(np.float32), "slice_inside": inside.reshape(n, n)}
    for name, fn in methods.items():
        ds, _ = batched(fn, xs, need_grad=False)
        dr, _ = batched(fn, xr, need_grad=False)
        _, gn = batched(fn, xn, need_grad=True)
        metrics["slice_x0"][name] = distance_metrics(ds, es, rr)
        metrics["random"][name] = distance_metrics(dr, er, rr)
        metrics["gradient_near"][name] = cosine_stats(gn, gt_near)
        arrays[f"slice_{name}"] = ds.reshape(n, n).astype(np.float32)
    # the paper's Figure 3 protocol: raw negated logit / raw regression, min-max normalised, unclipped
    pp: dict = {"note": "both raw fields min-max normalised over the x=0 slice, no clipping, no calibration "
                        "(the paper's Figure 3 protocol)"}
    xt = torch.from_numpy(xs).float()
    for key in ("served", "paper"):
        if key in nets:
            with torch.no_grad():
                raw = -torch.cat([nets[key](xt[i:i + 32768], torch.full((len(xt[i:i + 32768]),), cals[key].radius))
                                  for i in range(0, len(xt), 32768)]).double().numpy()
            arrays[f"slice_raw_logit_{key}"] = raw.reshape(n, n).astype(np.float32)
            pp[f"logit_raw_{key}"] = paper_protocol_mae(raw, es)
    for name in ("regression", "paper_regression"):
        if f"slice_{name}" in arrays:
            pp[f"{name}_raw"] = paper_protocol_mae(arrays[f"slice_{name}"].reshape(-1).astype(np.float64), es)
    metrics["paper_protocol"] = {"slice_x0": pp}
    # gradients on a coarse slice for the quiver pictures
    xq = slice_points(cfg.quiver_n, -norm.scale, norm.scale, x0=0.0) + centre
    for name in ("bisection", "logit", "paper_logit", "paper_bisection"):
        if name in methods:
            _, gq = batched(methods[name], xq, need_grad=True)
            arrays[f"quiver_{name}"] = gq[:, 1:].reshape(cfg.quiver_n, cfg.quiver_n, 2).astype(np.float32)
    arrays["quiver_inside"] = (truth.inside(xq) if hasattr(truth, "inside") else truth.signed_distance(xq) < 0
                               ).reshape(cfg.quiver_n, cfg.quiver_n)
    return metrics, arrays


def choose_method(served: GeometryNet, cal: LogitCalibration, probe: ValidationProbe, rr: RadiusRange,
                  steps: int) -> tuple[str, str]:
    """Serve the method with the lower clipped world MAE on the *validation* points; say why."""
    maes = {}
    for name, fn in (("bisection", bisection_method(served, rr, steps)), ("logit", logit_method(served, cal))):
        d, _ = batched(fn, probe.uni_x, need_grad=False)
        maes[name] = distance_metrics(d, probe.uni_e, rr)["mae_world_clipped"]
    m = "bisection" if maes["bisection"] <= maes["logit"] else "logit"
    return m, (f"lower distance MAE on {len(probe.uni_e)} validation points (seed 6006), both fields clipped to the "
               f"trained radius range (bisection {maes['bisection']:.4f}, logit {maes['logit']:.4f} world units)")


# --- the command ------------------------------------------------------------------------------

@dataclass
class BakeSource:
    """What the bake stage hands on: the density on the grid, the trunk the head attaches to, and
    where both came from (for the report and scene.json's provenance)."""

    baked: BakedDensity
    norm: Normalisation
    trunk: NeRF  # the MLP whose first k point layers the head attaches to (:func:`trunk_source`)
    trunk_note: str
    source_dir: Path
    source_sha: str
    meta: dict  # the NeRF artifact's nerf.json
    cfg: PipelineConfig  # the config, narrowed where the trunk has no trained layers to study
    reused: bool
    kind: str = "nerf"  # what the density came from: "nerf", or "splat" (nerfgrad.pipeline.splat)
    #: a density threshold the source defines (its record, as stage_threshold writes one); None:
    #: chosen on the data's masks or given
    threshold: dict | None = None
    cameras: Cameras | None = None  # the source's own cameras for the unseen rule; None: the data's
    units: str | None = None  # scene.json's units (and frame); None: the data's world units


@dataclass
class Heads:
    """The heads stage's outcome: the encoding sigma, the attachment depth and the trained heads."""

    sigma: float
    sigma_rec: dict
    studies: dict
    k: int
    k_rule: str
    served_cfg: HeadTrainConfig
    paper_k: int
    nets: dict[str, GeometryNet]
    summaries: dict[str, dict]
    served_acc: float
    paper_acc: float | None
    probe: ValidationProbe | None = None  # the validation samples every choice was made on

    @property
    def served(self) -> GeometryNet:
        return self.nets["served"]


def bake_normalisation(bake: BakeConfig) -> Normalisation:
    """The head's normalisation cube: centred on the bake's box, half its longest edge (world
    units). The box is the scene's bounds; the cube around it is where the head is trained, the
    part beyond the box as the obstacle it is taken to be (``exterior_occupied``)."""
    lo, hi = np.broadcast_to(np.asarray(bake.lo, float), (3,)), np.broadcast_to(np.asarray(bake.hi, float), (3,))
    return Normalisation(centre=tuple(float(v) for v in 0.5 * (lo + hi)),  # type: ignore[arg-type]
                         scale=float(0.5 * (hi - lo).max()))


def bake_from_nerf(nerf_dir: Path, cfg: PipelineConfig, work: Path, reuse: bool,
                   timings: dict[str, float]) -> BakeSource:
    """The bake stage: the NeRF's density on the grid (or the work dir's bake of the same NeRF), and its trunk."""
    t = time.time()
    model, grid, _, nerf_meta = load_nerf(nerf_dir)
    nerf_sha = sha256(nerf_dir / NERF_WEIGHTS)
    norm = bake_normalisation(cfg.bake)
    baked = stage_bake(model, grid, nerf_sha, cfg.bake, work, reuse)
    trunk_nerf, trunk_note = trunk_source(model, cfg.served.seed)
    if trunk_nerf is not model:  # no trained layers to attach to or to study: the served depth, no control
        cfg = replace(cfg, k=cfg.k or GRID_TRUNK_K, control=False, study_ks=(), study_at_served_sigma=False)
    timings["bake_s"] = round(time.time() - t, 1)
    bake_reused = timings["bake_s"] < 0.5 * baked.wall_s  # loaded from the work dir, baked by an earlier run
    log(f"bake: {baked.evaluated} of {cfg.bake.res ** 3} cells inside the NeRF grid evaluated, {len(baked.cells)} "
        f"at density >= {baked.floor}; {timings['bake_s']} s")
    return BakeSource(baked, norm, trunk_nerf, trunk_note, nerf_dir, nerf_sha, nerf_meta, cfg, bake_reused)


def stage_ground_truth(src: BakeSource, data: str | None, threshold: float | None, cfg: PipelineConfig,
                       work: Path, timings: dict[str, float]) -> tuple[dict, PointCloudTruth]:
    """The ground-truth stage: the threshold, the cells no camera saw, and the kd-tree over the kept cells."""
    t = time.time()
    baked = src.baked
    if src.threshold is not None and threshold is None:
        th = dict(src.threshold, kept=int((baked.sigma >= src.threshold["chosen"]).sum()))
        (work / THRESHOLD_FILE).write_text(json.dumps(th, indent=2) + "\n")
        log(f"density threshold {th['chosen']:g} ({th['rule']}); {th['kept']} cells kept")
    else:
        th = stage_threshold(baked, data, threshold, cfg, work)
    if src.cameras is not None:
        # the march is many small ops, which a second thread slows on a shared machine (3.5x
        # measured on the 2-core one): a source's own cameras are marched on one thread
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            seen = stage_unseen(baked, float(th["chosen"]), data, cfg, work, src.cameras)
        finally:
            torch.set_num_threads(threads)
    else:
        seen = stage_unseen(baked, float(th["chosen"]), data, cfg, work)
    truth = baked.truth(float(th["chosen"]), seen=seen)
    timings["threshold_and_truth_s"] = round(time.time() - t, 1)
    log(f"ground truth: {len(truth.points)} surface voxels in the kd-tree; {timings['threshold_and_truth_s']} s")
    return th, truth


def stage_heads(trunk_nerf: NeRF, truth: GroundTruth, norm: Normalisation, cfg: PipelineConfig,
                curve_set: ValidationSet, acc_set: ValidationSet, rr: RadiusRange, work: Path,
                timings: dict[str, float]) -> Heads:
    """The head stage: the sigma sweep, the control and the attachment studies, then the served
    head (and its baselines), each saved in the work dir."""
    t = time.time()
    workers = cfg.parallel_heads
    probe = ValidationProbe.draw(truth, norm, cfg, curve_set)
    if cfg.sigma is None:
        sigma, sigma_rec = stage_sigma(trunk_nerf, truth, norm, cfg, probe, rr, workers)
    else:
        sigma, sigma_rec = float(cfg.sigma), {"chosen": float(cfg.sigma), "rule": "given (--sigma)", "sweep": []}
    timings["sigma_sweep_s"] = round(time.time() - t, 1)
    log(f"encoding sigma {sigma:g} ({sigma_rec['rule']})")
    t = time.time()
    studies, k, k_rule = stage_studies(trunk_nerf, truth, norm, cfg, sigma, sigma_rec, curve_set, acc_set, probe, rr)
    timings["study_s"] = round(time.time() - t, 1)
    log(f"attachment depth k={k} ({k_rule})")
    t = time.time()
    heads = stage_served_heads(trunk_nerf, truth, norm, cfg, sigma, sigma_rec, studies, k, k_rule, curve_set, acc_set,
                               work)
    timings["served_and_baselines_s"] = round(time.time() - t, 1)
    s_sum = heads.summaries["served"]
    log(f"served head k={k}: held-out accuracy {heads.served_acc:.4f} ({s_sum['wall_s']} s)"
        + (f"; paper head (sigma 0): {heads.paper_acc:.4f}" if heads.paper_acc is not None else ""))
    heads.probe = probe
    return heads


def stage_studies(trunk_nerf: NeRF, truth: GroundTruth, norm: Normalisation, cfg: PipelineConfig, sigma: float,
                  sigma_rec: dict, curve_set: ValidationSet, acc_set: ValidationSet, probe: ValidationProbe,
                  rr: RadiusRange) -> tuple[dict, int, str]:
    """The control and both attachment studies, independent of each other: one batch of heads.
    Records the control in ``sigma_rec``; returns the studies and the served depth k with its rule."""
    sigmas = [0.0] + ([sigma] if cfg.study_at_served_sigma and sigma != 0.0 else [])
    groups = [study_jobs(trunk_nerf, cfg, sg, curve_set) for sg in sigmas]
    jobs = ([control_job(trunk_nerf, cfg, sigma)] if cfg.control else []) + [j for g in groups for j in g]
    results = train_many(jobs, truth, norm, cfg.parallel_heads)
    if cfg.control:
        sigma_rec["control_random_trunk"] = control_record(results.pop(0), sigma, probe, rr, cfg.bisection_steps)
    studies = {}
    for sg, g in zip(sigmas, groups):
        studies[f"{sg:g}"] = study_record(g, results[:len(g)], acc_set, probe, rr, cfg.bisection_steps)
        results = results[len(g):]
    if cfg.k is None:
        k, k_rule = choose_k(studies[f"{sigma:g}"] if f"{sigma:g}" in studies else studies["0"])
    else:
        k, k_rule = cfg.k, "given (--k)"
    return studies, k, k_rule


def stage_served_heads(trunk_nerf: NeRF, truth: GroundTruth, norm: Normalisation, cfg: PipelineConfig, sigma: float,
                       sigma_rec: dict, studies: dict, k: int, k_rule: str, curve_set: ValidationSet,
                       acc_set: ValidationSet, work: Path) -> Heads:
    """The served head and the MSE baseline, and (for the comparison with the paper) the same two on
    the paper's trunk (sigma 0), all with the served head's schedule."""
    served_cfg = replace(cfg.served, k=k, encoding_sigma=sigma)
    pk = cfg.served.k  # the paper's configuration: its depth (2) on its own trunk (sigma 0)
    curve = lambda e, n: {"val_acc": accuracy_on(n, curve_set)}  # noqa: E731
    named = {"served": HeadJob(f"served head k={k} sigma={sigma:g}", trunk_nerf, served_cfg, curve)}
    if cfg.mse_baseline:
        named["baseline"] = HeadJob("baseline (MSE regression)", trunk_nerf, cfg.baseline(sigma, k))
    if cfg.paper_heads and (sigma != 0.0 or k != pk):
        named["paper"] = HeadJob(f"paper head k={pk} sigma=0", trunk_nerf, replace(cfg.served, encoding_sigma=0.0), curve)
        if cfg.mse_baseline:
            named["paper_baseline"] = HeadJob(f"paper baseline (MSE, k={pk}, sigma=0)", trunk_nerf, cfg.baseline(0.0, pk))
    trained = dict(zip(named, train_many(list(named.values()), truth, norm, cfg.parallel_heads)))
    nets = {key: v[0] for key, v in trained.items()}
    summaries = {key: v[1] for key, v in trained.items()}
    served_acc = accuracy_on(nets["served"], acc_set)
    paper_acc = accuracy_on(nets["paper"], acc_set) if "paper" in nets else None
    for key, (net_, summ_) in trained.items():
        save_head(net_, summ_, work / "heads" / f"{key}.safetensors")
    return Heads(sigma, sigma_rec, studies, k, k_rule, served_cfg, pk, nets, summaries, served_acc, paper_acc)


def stage_calibration(nets: dict[str, GeometryNet], truth: GroundTruth, norm: Normalisation, rr: RadiusRange,
                      cfg: PipelineConfig) -> tuple[dict[str, LogitCalibration], dict[str, list]]:
    """The calibration stage: the logit calibration of the served head (and the paper's), per head
    the chosen fit and its sweep over radii; a non-monotone head stops the bake."""
    torch.set_num_threads(cfg.threads)  # evaluation batches are large: both cores help again
    radii = [norm.scale * r for r in cfg.logit_radii_normalised]
    cals, cal_tables = {}, {}
    for key in ("served", "paper"):
        if key in nets:
            cals[key], cal_tables[key] = fit_logit_calibration(nets[key], truth, norm, rr, radii, cfg.calib_n, seed=2002)
    cal = cals["served"]
    log(f"logit calibration: radius {cal.radius:.4f}, d = {cal.scale:.5f} * (-logit) + {cal.offset:.5f}")
    if cal.scale <= 0:
        raise SystemExit(f"logit calibration has a non-positive scale {cal.scale}: the head is not monotone in distance")
    return cals, cal_tables


def save_eval_arrays(work: Path, arrays: dict, heads: Heads) -> None:
    """The evaluation's arrays and every head's learning curve, for the report's figures."""
    curves = {f"s{sg}_k{k}": v["curve"] for sg, st in heads.studies.items() for k, v in st.items()}
    curves["served"] = [[h["epoch"], h["val_acc"]] for h in heads.summaries["served"]["history"]]
    np.savez(work / EVAL_FILE, **arrays,
             **{f"curve_{k}": np.asarray(v, dtype=np.float64) for k, v in curves.items()})


def summarise_metrics(heads: Heads, cfg: PipelineConfig, method: str, metrics_eval: dict, th: dict) -> dict:
    """The metrics scene.json and the report carry."""
    k, studies = heads.k, heads.studies
    return {
        "served": {"k": k, "k_rule": heads.k_rule, "encoding_sigma": heads.sigma,
                   "held_out_accuracy": heads.served_acc, "acc_samples": cfg.acc_n},
        "paper_head": {"k": heads.paper_k, "encoding_sigma": 0.0, "held_out_accuracy": heads.paper_acc},
        "attachment_study": {f"sigma={sg}": {k: v["val_acc"] for k, v in st.items()} for sg, st in studies.items()},
        "encoding_sigma": {k: v for k, v in heads.sigma_rec.items() if k != "head"},
        "distance_method": method,
        "distance": {m: {"slice_x0": metrics_eval["slice_x0"][m], "random": metrics_eval["random"][m]}
                     for m in metrics_eval["slice_x0"]},
        "paper_protocol": metrics_eval["paper_protocol"],
        "gradient_cosine_near": metrics_eval["gradient_near"],
        "density_threshold": {k: th[k] for k in ("chosen", "rule", "kept", "chosen_iou", "held_out") if k in th},
    }


def bake_record(name: str, argv: list[str], src: BakeSource, th: dict, truth: PointCloudTruth, heads: Heads,
                cals: dict[str, LogitCalibration], cal_tables: dict[str, list], method: str, why: str,
                summary_metrics: dict, metrics_eval: dict, rr: RadiusRange, timings: dict[str, float],
                load_start: float) -> dict:
    """metrics.json: everything the bake did and measured, which the report is regenerated from."""
    cfg, baked, summaries = src.cfg, src.baked, heads.summaries
    s_sum = summaries["served"]
    return {
        "name": name, "argv": argv, "config": cfg.to_dict(), "timings": timings,
        "nerf": {"dir": str(src.source_dir), "sha256": src.source_sha, "provenance": src.meta.get("provenance"),
                 "training_summary": src.meta.get("training", {}).get("summary"),
                 "test_psnr": src.meta.get("eval") or src.meta.get("test_psnr")},
        **({} if src.kind == "nerf" else {src.kind: src.meta}),
        "bake": {"res": baked.res, "evaluated": baked.evaluated, "stored": int(len(baked.cells)), "floor": baked.floor,
                 "wall_s": baked.wall_s, "reused": src.reused, "surface_voxels": int(len(truth.points))},
        "threshold": th, "studies": heads.studies, "sigma": heads.sigma_rec, "trunk_source": src.trunk_note,
        "served_training": {k: v for k, v in s_sum.items() if k != "history"},
        "baseline_training": {k: v for k, v in summaries.get("baseline", {}).items() if k != "history"},
        "head_training": {key: {k: v for k, v in summ_.items() if k != "history"} for key, summ_ in summaries.items()},
        "calibration": {"chosen": cals["served"].to_dict(), "sweep": cal_tables["served"],
                        "paper": ({"chosen": cals["paper"].to_dict(), "sweep": cal_tables["paper"]} if "paper" in cals else None)},
        "distance_choice": {"method": method, "why": why},
        "metrics": summary_metrics, "evaluation": metrics_eval,
        "radius_range_world": [rr.lo, rr.hi],
        "machine": {"python": platform.python_version(), "torch": torch.__version__, "threads": cfg.threads,
                    "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                    # other work on the machine slows every stage: the 1-minute load at the start and the end
                    "load_average_start_end": [load_start, round(os.getloadavg()[0], 2)]},
        "git_commit": git_commit(),
    }


def stage_scene(name: str, out: Path, argv: list[str], src: BakeSource, th: dict, truth: PointCloudTruth,
                heads: Heads, cal: LogitCalibration, method: str, why: str, summary_metrics: dict,
                timings: dict[str, float], git: str) -> Path:
    """The scene.json stage: the served head, its distance method and its provenance, through the one writer."""
    from nerfgrad.scene import Bounds, DistanceSettings, write_scene

    cfg, baked = src.cfg, src.baked
    provenance = {
        "command": "nerfgrad " + " ".join(argv), "git_commit": git,
        src.kind: ({"dir": str(src.source_dir), "sha256": src.source_sha, "provenance": src.meta.get("provenance")}
                   if src.kind == "nerf" else {"file": str(src.source_dir), "sha256": src.source_sha, **src.meta}),
        "bake": {"res": baked.res, "box": [baked.lo, baked.hi], "exterior_occupied": baked.exterior_occupied,
                 "density_threshold": th["chosen"],
                 "threshold_rule": th["rule"], "kept_cells": th["kept"], "surface_voxels": int(len(truth.points))},
        "distance_choice": why,
        "timings_s": timings,
    }
    provenance["trunk"] = {"encoding_sigma": heads.sigma, "source": src.trunk_note,
                           "note": "layers 1..k with the encoding low-passed by exp(-(2^l sigma)^2/2) folded into "
                                   "the columns that read it (head.Trunk.from_nerf)"}
    return write_scene(out.parent, name, heads.served, heads.served_cfg, src.norm,
                       DistanceSettings(method=method, logit_calibration=cal, bisection_steps=cfg.bisection_steps),
                       rmp=_rmp_defaults(), provenance=provenance, metrics=summary_metrics,
                       # the served bounds are the box the bake spans (the data box), not the cube around it
                       bounds=Bounds(tuple(float(v) for v in baked.lo3), tuple(float(v) for v in baked.hi3)),  # type: ignore[arg-type]
                       units=src.units or ("Lego world units (the data set's camera-pose frame)" if name == "lego"
                                           else "scene units"))


def run_bake(name: str, nerf_dir: Path, out: Path, work: Path, cfg: PipelineConfig, data: str | None,
             threshold: float | None, reuse: bool, argv: list[str], report_dir: Path | None,
             on_stage: Callable[[str], None] | None = None,
             source: Callable[[PipelineConfig, Path, bool, dict[str, float]], BakeSource] | None = None) -> dict:
    """``on_stage(name)`` is called as each stage begins ("bake", "ground truth", "head", "calibration",
    "evaluation", "scene.json"): `nerfgrad build` times and announces them; `nerfgrad bake` passes none.
    ``source(cfg, work, reuse, timings)`` is the bake stage where the density is not the NeRF's at
    ``nerf_dir`` (a splat's: :func:`nerfgrad.pipeline.splat_build.splat_source`)."""
    stage = on_stage or (lambda _name: None)
    t_all = time.time()
    load_start = round(os.getloadavg()[0], 2)
    timings: dict[str, float] = {}
    torch.set_num_threads(cfg.threads)
    work.mkdir(parents=True, exist_ok=True)
    if out.name != name:
        raise SystemExit(f"--out {out}: the scene directory's name must be the scene name {name!r}")

    stage("bake")
    src = (source or (lambda c, w, r, t: bake_from_nerf(nerf_dir, c, w, r, t)))(cfg, work, reuse, timings)
    cfg, norm = src.cfg, src.norm
    stage("ground truth")
    th, truth = stage_ground_truth(src, data, threshold, cfg, work, timings)
    curve_set = ValidationSet.draw(truth, norm, cfg.served, cfg.curve_n, seed=1001)
    acc_set = ValidationSet.draw(truth, norm, cfg.served, cfg.acc_n, seed=12345)
    rr = RadiusRange.of(norm, cfg.served)

    stage("head")
    heads = stage_heads(src.trunk, truth, norm, cfg, curve_set, acc_set, rr, work, timings)

    t = time.time()
    stage("calibration")
    cals, cal_tables = stage_calibration(heads.nets, truth, norm, rr, cfg)
    stage("evaluation")
    metrics_eval, arrays = evaluate_fields(heads.nets, cals, truth, norm, rr, cfg,
                                           box=(np.asarray(src.baked.lo3), np.asarray(src.baked.hi3)))
    method, why = choose_method(heads.served, cals["served"], heads.probe, rr, cfg.bisection_steps)
    timings["evaluate_s"] = round(time.time() - t, 1)
    log(f"serving distance method {method!r}: {why}")
    save_eval_arrays(work, arrays, heads)

    summary_metrics = summarise_metrics(heads, cfg, method, metrics_eval, th)
    timings["total_s"] = round(time.time() - t_all, 1)
    full = bake_record(name, argv, src, th, truth, heads, cals, cal_tables, method, why, summary_metrics,
                       metrics_eval, rr, timings, load_start)

    stage("scene.json")
    scene_dir = stage_scene(name, out, argv, src, th, truth, heads, cals["served"], method, why, summary_metrics,
                            timings, full["git_commit"])
    from nerfgrad.pipeline.lipschitz import stamp as stamp_lipschitz

    full["lipschitz"] = stamp_lipschitz(out.parent, name)  # the bound client caches rely on (scene.json)
    full["scene_dir"] = str(scene_dir)
    (work / METRICS_FILE).write_text(json.dumps(full, indent=2) + "\n")
    log(f"wrote {scene_dir} and {work / METRICS_FILE}; total {timings['total_s']} s")
    if report_dir is not None:
        from nerfgrad.pipeline.report import write_report

        write_report(name, work, report_dir)
    return full


#: the RMP gains a built scene's scene.json carries (its ``rmp``; a request's own still win): a
#: weaker, shorter-range push and a better-damped goal than the defaults chosen on Lego, an object
#: seen from outside (decision 0021). Lego's push stops robots in front of a 0.30-unit gate: the
#: floor splat built with it reached 90.0% of 200 pairs (gate 11 of 30), with these 100% (30 of 30);
#: the room splat 99.5% and 100%, both with 0 collisions against the exact shapes
BUILT_SCENE_RMP = {"obstacle_eta_rep": 15.0, "obstacle_nu_rep": 0.04, "goal_beta": 2.25}


def _rmp_defaults() -> dict:
    """The planning defaults a build writes: RmpParams' with :data:`BUILT_SCENE_RMP` (else empty
    where rmp.py is absent: the planner fills it)."""
    try:
        from nerfgrad.motion.rmp import RmpParams
    except ImportError:
        return {}
    return RmpParams().replace(BUILT_SCENE_RMP).to_dict()
