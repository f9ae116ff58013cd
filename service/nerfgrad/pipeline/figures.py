"""The report's pictures (matplotlib, Agg: no display needed). Each takes plain arrays, so the
report can redraw them from the bake's saved evaluation without a network or a kd-tree."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_threshold(thresholds: list[float], iou: list[float], chosen: float, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogx(thresholds, iou, "o-")
    ax.axvline(chosen, color="k", ls="--", lw=1, label=f"chosen sigma = {chosen:g}")
    ax.set_xlabel("density threshold sigma")
    ax.set_ylabel("silhouette IoU vs training masks")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_attachment(curves: dict[int, tuple[list[int], list[float]]], final: dict[int, float], path: Path,
                    last: int | None = None, title: str = "") -> Path:
    """Like the paper's Figure 2: held-out accuracy over the last epochs, per attachment depth k."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.6))
    for k, (ep, acc) in sorted(curves.items()):
        ep, acc = np.asarray(ep), np.asarray(acc)
        if last:
            sel = ep > ep.max() - last
            ep, acc = ep[sel], acc[sel]
        a1.plot(ep, acc, label=f"k={k}")
    a1.set_xlabel("epoch")
    a1.set_ylabel("validation accuracy")
    a1.set_title("validation accuracy during training" + (f" (last {last} epochs)" if last else ""), fontsize=10)
    a1.grid(True, alpha=0.3)
    a1.legend(ncol=2, fontsize=8)
    ks = sorted(final)
    a2.bar([str(k) for k in ks], [final[k] for k in ks], color="tab:blue")
    lo = min(final.values())
    a2.set_ylim(max(0.0, lo - 0.02), min(1.0, max(final.values()) + 0.01))
    a2.set_xlabel("attachment depth k (last NeRF layer used)")
    a2.set_ylabel("final held-out accuracy")
    a2.grid(True, axis="y", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_slices(panels: list[tuple[str, np.ndarray]], extent: tuple[float, float, float, float], path: Path) -> Path:
    """Side-by-side [0,1]-normalised fields on the x=0 slice (arrays indexed [iy, iz]), like Figure 3."""
    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.4))
    for ax, (title, img) in zip(np.atleast_1d(axes), panels):
        im = ax.imshow(img.T, origin="lower", extent=extent, vmin=0, vmax=1, cmap="viridis")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("y")
    np.atleast_1d(axes)[0].set_ylabel("z")
    for ax in np.atleast_1d(axes)[1:]:
        ax.set_yticklabels([])
    fig.colorbar(im, ax=list(np.atleast_1d(axes)), shrink=0.8, label="normalised distance")
    return _save(fig, path)


def plot_quiver(occ: np.ndarray, grad_yz: np.ndarray, extent: tuple[float, float, float, float], path: Path,
                title: str) -> Path:
    """The served gradient's (y, z) components on the x=0 slice, occupancy in black (paper appendix)."""
    lo, hi = extent[0], extent[1]
    n = grad_yz.shape[0]
    ty = lo + (np.arange(n) + 0.5) * (hi - lo) / n
    tz = extent[2] + (np.arange(n) + 0.5) * (extent[3] - extent[2]) / n
    yy, zz = np.meshgrid(ty, tz, indexing="ij")
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.imshow(occ.T, origin="lower", extent=extent, cmap="gray_r", vmin=0, vmax=1, interpolation="nearest")
    g = grad_yz / np.maximum(np.linalg.norm(grad_yz, axis=-1, keepdims=True), 1e-12)
    ax.quiver(yy, zz, g[..., 0], g[..., 1], color="tab:red", angles="xy", scale_units="xy",
              scale=1.6 * grad_yz.shape[0] / (hi - lo), width=0.003)
    ax.set_xlabel("y")
    ax.set_ylabel("z")
    ax.set_title(title, fontsize=9)
    return _save(fig, path)
