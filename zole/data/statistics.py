"""Ground-truth statistics of a domain: the disparity histogram a domain is designed by.

``disparity_histogram`` pools the valid (finite) ground-truth pixels of a dataset's pairs
into bins and returns the share of pixels in each, so a reader can see whether one narrow
band holds most pixels (FlyingThings3D's spread) or the disparities are small (a phone's).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, List

import numpy as np


@dataclass
class DisparityHistogram:
    edges: np.ndarray     # bin edges, px (len = bins + 1)
    share: np.ndarray     # fraction of valid pixels per bin (sums to 1 over the bins)
    beyond: float         # fraction of valid pixels at or above the last edge
    pixels: int           # valid pixels counted
    mean: float
    percentiles: dict     # {50: px, 90: px, 99: px}

    def markdown(self) -> str:
        rows = ["| disparity (px) | share of pixels |", "|---|---|"]
        for low, high, share in zip(self.edges[:-1], self.edges[1:], self.share):
            rows.append(f"| {low:g}-{high:g} | {100 * share:.1f}% |")
        if self.beyond > 0:
            rows.append(f"| >= {self.edges[-1]:g} | {100 * self.beyond:.1f}% |")
        p = self.percentiles
        rows.append(f"\n{self.pixels} valid pixels; mean {self.mean:.2f} px; median "
                    f"{p[50]:.2f}, 90th percentile {p[90]:.2f}, 99th {p[99]:.2f} px")
        return "\n".join(rows)


def disparity_histogram(disparities: Iterable[np.ndarray], edges) -> DisparityHistogram:
    """Histogram of the finite values of every map in ``disparities`` over ``edges`` (px)."""
    edges = np.asarray(edges, dtype=np.float64)
    if edges.ndim != 1 or edges.size < 2 or not np.all(np.diff(edges) > 0):
        raise ValueError(f"edges must be increasing with at least 2 values, got {edges}")
    counts = np.zeros(edges.size - 1, dtype=np.int64)
    beyond = 0
    values: List[np.ndarray] = []
    for disp in disparities:
        if disp is None:
            raise ValueError("dataset has no ground truth to make a histogram of")
        finite = np.asarray(disp, dtype=np.float64)
        finite = finite[np.isfinite(finite)]
        counts += np.histogram(finite, bins=edges)[0]
        beyond += int((finite >= edges[-1]).sum())
        values.append(finite)
    pooled = np.concatenate(values) if values else np.zeros(0)
    if pooled.size == 0:
        raise ValueError("no valid ground-truth pixels")
    # np.histogram puts values equal to the last edge into the last bin; count them once
    counts[-1] -= int((pooled == edges[-1]).sum())
    total = pooled.size
    share = counts / total
    return DisparityHistogram(edges, share, beyond / total, total, float(pooled.mean()),
                              {q: float(np.percentile(pooled, q)) for q in (50, 90, 99)})


__all__ = ["DisparityHistogram", "disparity_histogram"]
