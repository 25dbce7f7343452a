"""Figures and tables of runs and evaluations: the validation curve (the paper's Fig. 5), a
strip of left image / disparities for a few pairs (before / after, or per zoom as Fig. 3), the
markdown tables of metrics and their JSON. Below both training and evaluation: neither imports
the other for these."""
from __future__ import annotations

import json
import math
from typing import Dict, List, Sequence

import numpy as np

from zole.data import colorize_disparity


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_validation_curve(history: Sequence[dict], path: str, key: str = "psnr", title: str = "") -> None:
    plot_validation_curves({"": history}, path, key, title)


def plot_validation_curves(histories: Dict[str, Sequence[dict]], path: str, key: str = "psnr",
                           title: str = "") -> None:
    """Validation ``key`` over iterations, one line per named run (the paper's Fig. 5)."""
    plt = _pyplot()
    labelled = any(histories)
    fig, ax = plt.subplots(figsize=(8 if labelled else 5, 3.2), dpi=120)
    for name, history in histories.items():
        ax.plot([row["iteration"] for row in history], [row[key] for row in history], marker="o",
                label=name or None)
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"validation {key.upper()}" + (" (dB)" if key == "psnr" else ""))
    ax.set_title(title or f"validation {key} over training")
    ax.grid(alpha=0.3)
    if labelled:  # beside the axes, never over a curve
        ax.legend(fontsize="small", loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_comparison_strip(lefts: List[np.ndarray], columns: Dict[str, List[np.ndarray]], path: str) -> None:
    """One row per pair: the left image, then each named disparity (same colour scale per row)."""
    plt = _pyplot()
    rows, cols = len(lefts), 1 + len(columns)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.6 * rows), dpi=100, squeeze=False)
    for r, left in enumerate(lefts):
        axes[r][0].imshow(left[:, :, ::-1])
        axes[r][0].set_title("left" if r == 0 else "")
        top = max(float(np.nanmax(c[r])) for c in columns.values())
        for c, (name, disps) in enumerate(columns.items(), start=1):
            axes[r][c].imshow(colorize_disparity(disps[r], max_disp=top)[:, :, ::-1])
            axes[r][c].set_title(name if r == 0 else "")
    for ax in axes.flat:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _fmt(value, kind):
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if kind == "3px" or kind == "d1":
        return f"{100 * value:.2f}%"
    if kind == "ssim":
        return f"{value:.4f}"
    return f"{value:.3f}"


def markdown_table(rows: Dict[str, Dict[str, float]], columns: Sequence[str], first: str = "model") -> str:
    head = f"| {first} | " + " | ".join(c.upper() if c != "3px" else "3-px error" for c in columns) + " |"
    sep = "|---" * (len(columns) + 1) + "|"
    body = [f"| {name} | " + " | ".join(_fmt(vals.get(c), c) for c in columns) + " |"
            for name, vals in rows.items()]
    return "\n".join([head, sep] + body)


def write_json(path: str, value) -> None:
    with open(path, "w") as fh:
        json.dump(value, fh, indent=2)
        fh.write("\n")


__all__ = ["plot_validation_curve", "save_comparison_strip", "markdown_table", "write_json"]
