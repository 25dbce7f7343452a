"""Figures and tables of runs and evaluations: the validation curve (the paper's Fig. 5), a
strip of left image / disparities for a few pairs (before / after, or per zoom as Fig. 3), the
markdown tables of metrics and their JSON, and the marked section of a markdown document that a
run rewrites (``replace_section``). Below both training and evaluation: neither imports the
other for these."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from zole.data import colorize_disparity
from zole.io import atomic_write, check_parent_folder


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


def section_markers(name: str) -> Tuple[str, str]:
    """The HTML comments (invisible in rendered markdown) around the section ``name``."""
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def _split_at_section(text: str, name: str, where) -> Optional[Tuple[str, str]]:
    """(what precedes the begin marker, what follows the end marker) of section ``name`` in
    ``text``; None when neither marker is there. ValueError for any other count or order."""
    begin, end = section_markers(name)
    starts, ends = text.count(begin), text.count(end)
    if starts == ends == 0:
        return None
    if starts != 1 or ends != 1 or text.index(begin) > text.index(end):
        raise ValueError(f"{where}: needs one {begin} followed by one {end}, "
                         f"found {starts} and {ends}")
    return text[:text.index(begin)], text[text.index(end) + len(end):]


def check_section(path, name: str) -> None:
    """What ``replace_section(path, name, ...)`` would refuse, raised now: a missing folder
    (FileNotFoundError), markers that are not one begin followed by one end (ValueError)."""
    path = Path(path)
    check_parent_folder(path)
    if path.exists():
        _split_at_section(path.read_text(encoding="utf-8"), name, path)


def replace_section(path, name: str, text: str) -> None:
    """Put ``text`` between the markers of section ``name`` (``section_markers``) in the markdown
    document ``path``, every character outside them kept. Without markers the section is
    appended to the end, after a blank line; a missing document is created. The file is
    replaced atomically (``zole.io.atomic_write``): a failure leaves it as it was."""
    path = Path(path)
    check_parent_folder(path)
    old = path.read_text(encoding="utf-8") if path.exists() else ""
    begin, end = section_markers(name)
    block = f"{begin}\n{text.strip()}\n{end}"
    parts = _split_at_section(old, name, path)
    if parts is None:
        new = (old.rstrip("\n") + "\n\n" if old.strip() else "") + block + "\n"
    else:
        new = parts[0] + block + parts[1]
    with atomic_write(path) as temporary:
        temporary.write_text(new, encoding="utf-8")


__all__ = ["check_section", "markdown_table", "plot_validation_curve", "replace_section",
           "save_comparison_strip", "section_markers", "write_json"]
