"""The sweep's heat-maps: per method, success rate and plane error over dx × dy, a panel per yaw."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np


def _grid(cells: list[dict[str, Any]], key: str, offsets: list[float]) -> np.ndarray:
    """(len(offsets) dy rows, len(offsets) dx columns) of `key`, NaN where there is no value."""
    idx = {v: i for i, v in enumerate(offsets)}
    grid = np.full((len(offsets), len(offsets)), np.nan)
    for c in cells:
        v = c.get(key)
        if v is not None and math.isfinite(float(v)):
            grid[idx[c["dy_mm"]], idx[c["dx_mm"]]] = float(v)
    return grid


def write_heatmaps(out: Path, result: dict[str, Any]) -> list[Path]:
    """`sweep_<method>.png` per method: row 1 success rate, row 2 plane error (mm), a column
    per yaw; each square is annotated with successes/runs or the mean error. Returns the paths.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    offsets = list(result["offsets_mm"])
    yaws = list(result["yaw_deg"])
    paths = []
    edges = _edges(offsets)
    for method in result["methods"]:
        cells = [c for c in result["cells"] if c["method"] == method]
        fig, axes = plt.subplots(
            2,
            len(yaws),
            figsize=(3.4 * len(yaws) + 1.4, 6.8),
            squeeze=False,
            layout="constrained",
        )
        for j, yaw in enumerate(yaws):
            at = [c for c in cells if c["yaw_deg"] == yaw]
            rate = _grid(at, "success_rate", offsets)
            err = _grid(at, "plane_error_mm_mean", offsets)
            im0 = axes[0][j].pcolormesh(
                edges, edges, rate, vmin=0.0, vmax=1.0, cmap="RdYlGn", shading="flat"
            )
            im1 = axes[1][j].pcolormesh(
                edges, edges, err, vmin=0.0, vmax=20.0, cmap="magma_r", shading="flat"
            )
            for c in at:
                runs = c["runs"] + c["failed"]
                label = f"{c['successes']}/{c['runs']}" + ("!" if c["failed"] else "")
                axes[0][j].text(
                    c["dx_mm"],
                    c["dy_mm"],
                    label if runs else "–",
                    ha="center",
                    va="center",
                    fontsize=7,
                )
                e = c["plane_error_mm_mean"]
                axes[1][j].text(
                    c["dx_mm"],
                    c["dy_mm"],
                    "–" if e is None else f"{e:.1f}" if e < 10.0 else f"{e:.0f}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="w" if e is not None and e > 12.0 else "k",  # legible on dark
                )
            axes[0][j].set_title(f"yaw {yaw:+g}°: success rate")
            axes[1][j].set_title(f"yaw {yaw:+g}°: plane error (mm)")
            for ax in (axes[0][j], axes[1][j]):
                ax.set_xlabel("dx (mm)")
                ax.set_ylabel("dy (mm)")
                if 0.0 in offsets:  # outline placement A's own square
                    k = offsets.index(0.0)
                    w = edges[k + 1] - edges[k]
                    ax.add_patch(Rectangle((edges[k], edges[k]), w, w, fill=False, lw=1.5, ec="k"))
                ax.set_aspect("equal")
        fig.colorbar(im0, ax=list(axes[0]), shrink=0.8)
        fig.colorbar(im1, ax=list(axes[1]), shrink=0.8, label="mm (clipped at 20)")
        fig.suptitle(
            f"{method}: scans around placement A ({result['runs']} per cell; "
            f"A outlined; '!' = a run crashed twice)"
        )
        path = out / f"sweep_{method}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _edges(offsets: list[float]) -> np.ndarray:
    """Square edges around each offset: midway between neighbours, as far out at the ends."""
    v = np.asarray(offsets, dtype=float)
    if len(v) == 1:
        return np.array([v[0] - 10.0, v[0] + 10.0])
    mid = (v[:-1] + v[1:]) / 2.0
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])
