"""The comparison's table (Markdown) and figure (successes and plane error per method and
condition), from one or several `compare_methods` reports."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

METHOD_NAMES = {
    "enbip": "enBIP",
    "promp": "ProMP",
    "dmp": "DMP",
    "gmr": "GMM/GMR",
    "replay": "replay",
}


def _f(v: Any, spec: str) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def markdown(reports: Sequence[dict[str, Any]]) -> str:
    """One table: a row per condition and method."""
    first = reports[0]
    lines = [
        "# S2 methods compared (same S1, admittance, seeds and metrics)",
        "",
        f"enBIP model `{first.get('model', '?')}` and baselines fitted on its demos; "
        f"segmentation `{first.get('options', {}).get('seg_model', '?')}`; "
        f"strategy {first.get('options', {}).get('strategy', 'A')} for enBIP.",
        "",
        "| condition | method | successes | plane error mm, mean ± std (max) | plane error ° "
        "mean (max) | steady force N, mean ± std | S2 steps | outcomes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for rep in reports:
        for m, row in rep["methods"].items():
            outcomes = ", ".join(f"{k} {v}" for k, v in sorted(row.get("outcomes", {}).items()))
            lines.append(
                f"| {rep['condition']} | {METHOD_NAMES.get(m, m)} | "
                f"{row['successes']}/{row['runs']} | "
                f"{_f(row['plane_error_mm_mean'], '.2f')} ± {_f(row['plane_error_mm_std'], '.2f')}"
                f" ({_f(row['plane_error_mm_max'], '.2f')}) | "
                f"{_f(row['plane_error_deg_mean'], '.2f')} "
                f"({_f(row['plane_error_deg_max'], '.2f')}) | "
                f"{_f(row['force_steady_mean_n'], '.2f')} ± "
                f"{_f(row['force_steady_std_n'], '.2f')} | {_f(row['steps_mean'], '.0f')} | "
                f"{outcomes} |"
            )
    lines += [
        "",
        "Success: φ ≥ 0.98 without a stop and the final pose within 3 mm / 3° of the simulator's "
        "standard plane. Plane errors over every run (failed ones included); steady force: S2 "
        "in contact after its first second, per-run mean and std averaged over the runs. "
        "Run j of every method has seed seed + j.",
        "",
    ]
    return "\n".join(lines)


def write_figure(path: Path, reports: Sequence[dict[str, Any]]) -> Path:
    """Successes (bars) and plane errors (every run, and the mean) per method and condition."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(m for r in reports for m in r["methods"]))
    n_cond = len(reports)
    width = 0.8 / max(n_cond, 1)
    fig, (ax_s, ax_e) = plt.subplots(1, 2, figsize=(11, 4.2))
    colors = plt.get_cmap("tab10")
    top_runs, top_err = 1, 6.0
    for c, rep in enumerate(reports):
        xs, succ, runs = [], [], []
        for i, m in enumerate(methods):
            row = rep["methods"].get(m)
            if row is None:
                continue
            x = i - 0.4 + width * (c + 0.5)
            xs.append(x)
            succ.append(row["successes"])
            runs.append(row["runs"])
            errs = [e for e in row.get("plane_errors_mm", []) if e is not None and math.isfinite(e)]
            top_runs = max(top_runs, int(row["runs"]))
            top_err = max(top_err, 1.1 * max(errs, default=0.0))
            ax_e.scatter([x] * len(errs), errs, s=12, color=colors(c), alpha=0.7)
            mean = row["plane_error_mm_mean"]
            if mean is not None and math.isfinite(mean):
                ax_e.plot([x - width / 2.5, x + width / 2.5], [mean, mean], color="k", lw=1.5)
        ax_s.bar(xs, succ, width=width * 0.95, color=colors(c), label=rep["condition"])
        for x, s, n in zip(xs, succ, runs, strict=True):
            ax_s.text(
                x, s + 0.02 * top_runs, f"{s}/{n}", ha="center", va="bottom", fontsize=7,
                rotation=90 if n_cond > 2 else 0,  # side by side they would overlap
            )  # fmt: skip
    for ax in (ax_s, ax_e):
        ax.set_xticks(range(len(methods)), [METHOD_NAMES.get(m, m) for m in methods])
    ax_s.set_ylim(0, top_runs * (1.3 if n_cond > 2 else 1.15))
    ax_s.yaxis.get_major_locator().set_params(integer=True)
    ax_e.set_ylim(0, top_err)
    ax_s.set_ylabel("successes")
    ax_s.set_title("Successes per method and condition")
    # below the axes: full bars would hide a legend inside them
    ax_s.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    ax_e.axhline(3.0, color="r", ls="--", lw=1, label="3 mm tolerance")
    ax_e.set_ylabel("plane error (mm)")
    ax_e.set_title("Final plane error (dots: runs, bar: mean)")
    ax_e.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
