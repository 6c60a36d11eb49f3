"""The pictures `evaluate` writes beside its table (matplotlib, no display needed):

* `curves.png`: per run, the training loss per step and the test AbsRel after each epoch;
* `predictions.png`: for a few test samples, one row each: the stack's first and last slices
  (the sweep's two ends), the registered ground truth, the classical depth from focus, every run's
  depth, and the confidence of the runs that give one. One colour scale per row (metres);
  black = no depth.
"""

from __future__ import annotations

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def learning_curves(runs: list[dict], path: str) -> None:
    """`runs`: dicts with `label` and `history` (a run's history.json list)."""
    plt = _pyplot()
    fig, (ax_loss, ax_test) = plt.subplots(1, 2, figsize=(11, 4))
    for r in runs:
        steps = [l for e in r["history"] for l in e.get("step_losses", [])]
        if steps:
            ax_loss.plot(np.arange(1, len(steps) + 1), steps, label=r["label"], linewidth=1)
        epochs = [e["epoch"] + 1 for e in r["history"] if e.get("test")]
        rel = [e["test"]["abs_rel"] for e in r["history"] if e.get("test")]
        if epochs:
            ax_test.plot(epochs, rel, marker="o", label=r["label"])
    ax_loss.set(title="training loss per step", xlabel="step", ylabel="loss (the model's own)", yscale="log")
    ax_test.set(title="test AbsRel after each epoch", xlabel="epoch", ylabel="AbsRel")
    for ax in (ax_loss, ax_test):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def predictions(rows: list[dict], path: str) -> None:
    """`rows`: one per sample, each a dict with `title`, `slices` (uint8 [N, H, W, 3]),
    `depth` (ground truth, 0 = invalid), and `panels`: a list of (label, array, kind) with kind
    "depth" (metres) or "confidence" ([0, 1])."""
    plt = _pyplot()
    cols = 3 + max(len(r["panels"]) for r in rows)
    fig, axes = plt.subplots(len(rows), cols, figsize=(2.2 * cols, 2.4 * len(rows)), squeeze=False)
    cmap = plt.get_cmap("turbo").copy()
    cmap.set_bad("black")
    for i, r in enumerate(rows):
        truth = np.where(r["depth"] > 0, r["depth"], np.nan)
        finite = truth[np.isfinite(truth)]
        lo, hi = (np.percentile(finite, 2), np.percentile(finite, 98)) if finite.size else (0.0, 1.0)
        ax = axes[i]
        ax[0].imshow(r["slices"][0])
        ax[0].set_title("first slice", fontsize=8)
        ax[1].imshow(r["slices"][-1])
        ax[1].set_title("last slice", fontsize=8)
        im = ax[2].imshow(truth, cmap=cmap, vmin=lo, vmax=hi)
        ax[2].set_title(f"ground truth\n{r['title']}", fontsize=8)
        for j, (label, a, kind) in enumerate(r["panels"]):
            a = np.asarray(a, dtype=np.float32)
            if kind == "confidence":
                ax[3 + j].imshow(a, cmap="gray", vmin=0, vmax=1)
            else:
                ax[3 + j].imshow(np.where(np.isfinite(a) & (a > 0), a, np.nan), cmap=cmap, vmin=lo, vmax=hi)
            ax[3 + j].set_title(label, fontsize=8)
        for a in ax:
            a.set_xticks([])
            a.set_yticks([])
        fig.colorbar(im, ax=list(ax), fraction=0.015, pad=0.01, label="m")
    fig.savefig(path, dpi=90)
    plt.close(fig)
