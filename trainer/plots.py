"""Pictures of a run: the loss curves (train, smoothed, and held-out) and the learning curve."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")   # files only, no display
    import matplotlib.pyplot as plt
    return plt


def _ema(x: np.ndarray, a: float = 0.05) -> np.ndarray:
    out, acc = np.empty_like(x), x[0]
    for i, v in enumerate(x):
        acc = (1 - a) * acc + a * v
        out[i] = acc
    return out


def _save(plt, fig, ax, out, xlabel: str, ylabel: str) -> Path:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return Path(out)


def loss_curves(log_jsonl: str | Path, out: str | Path) -> Path:
    """The answer cross-entropy per step (raw and an exponential moving average), on held-out
    samples, and the auxiliary depth loss when it is on; log scale."""
    recs = [json.loads(line) for line in Path(log_jsonl).read_text().splitlines() if line.strip()]
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    if recs:
        steps = np.array([r["step"] for r in recs])
        loss = np.array([r.get("answer_loss", r["loss"]) for r in recs])
        ax.plot(steps, loss, color="tab:blue", alpha=0.25, lw=0.8, label="train (answer)")
        ax.plot(steps, _ema(loss), color="tab:blue", lw=1.6, label="train (smoothed)")
        if "depth_loss" in recs[-1]:
            depth = np.array([r.get("depth_loss", np.nan) for r in recs])
            ax.plot(steps, _ema(depth), color="tab:green", lw=1.2, ls="--", label="depth loss (train, smoothed)")
        val = [(r["step"], r["val_loss"]) for r in recs if "val_loss" in r]
        if val:
            ax.plot(*zip(*val), "o-", color="tab:orange", lw=1.4, ms=3, label="val (answer)")
        ax.set_yscale("log")
    return _save(plt, fig, ax, out, "step", "loss")


def learning_curve(points: list[dict], out: str | Path, key: str = "accuracy") -> Path:
    """Accuracy against training minutes, one line per series in `points` ({series, minutes, key})."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for name in dict.fromkeys(p["series"] for p in points):
        pts = sorted((p["minutes"], 100 * p[key]) for p in points if p["series"] == name)
        ax.plot(*zip(*pts), "o-", ms=3, label=name)
    ax.set_ylim(0, 100)
    return _save(plt, fig, ax, out, "training minutes", f"{key} (%)")
