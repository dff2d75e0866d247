"""Reliability diagram of occupancy probabilities (:mod:`occplan.metrics.calibration`)."""

from __future__ import annotations

import os
from pathlib import Path

from occplan.errors import DataError
from occplan.viz.figures import new_figure, save_figure


def plot_reliability(curves: dict[str, dict], out_path: str | os.PathLike,
                     title: str = "Occupancy probability: reliability") -> Path:  # fmt: skip
    """Observed occupied share against the mean predicted probability per bin, one line
    per curve (``{label: CalibrationAccumulator.bins() | {"ece": %}}``), with the
    diagonal of perfect calibration and the share of scored cells per bin beneath.
    ``out_path``: .png / .pdf / .svg, written atomically."""
    if not isinstance(curves, dict) or not curves:
        raise DataError("plot_reliability: expected a non-empty {label: bins} mapping")
    fig = new_figure(6.4, 6.4)
    ax = fig.add_axes((0.12, 0.36, 0.83, 0.57))
    hist = fig.add_axes((0.12, 0.08, 0.83, 0.2), sharex=ax)
    ax.plot([0, 1], [0, 1], color="0.5", lw=1, ls="--", label="perfectly calibrated")
    n = len(curves)
    for i, (label, bins) in enumerate(curves.items()):
        for key in ("edges", "count", "mean_p", "observed"):
            if key not in bins:
                raise DataError(f"plot_reliability: curve {label!r} lacks {key!r}")
        pts = [(p, o) for p, o in zip(bins["mean_p"], bins["observed"], strict=True)
               if p is not None]  # fmt: skip
        ece = bins.get("ece")
        text = label if ece is None else f"{label} (ECE {ece:.1f} %)"
        ax.plot([p for p, _ in pts], [o for _, o in pts], marker="o", ms=4, color=f"C{i}",
                label=text)
        edges = bins["edges"]
        total = max(1, sum(bins["count"]))
        width = (edges[1] - edges[0]) / (n + 1)
        hist.bar([e + width * (i + 0.5) for e in edges[:-1]],
                 [100.0 * c / total for c in bins["count"]], width=width, color=f"C{i}",
                 align="edge")  # fmt: skip
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_ylabel("observed occupied share")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    hist.set_xlabel("predicted occupancy probability (bin)")
    hist.set_ylabel("cells [%]")
    hist.grid(True, alpha=0.3)
    return save_figure(fig, out_path)


__all__ = ["plot_reliability"]
