"""``curve.png``: meta-train and meta-test returns over meta-steps, with the baselines."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from pbomac.io import atomic_path  # noqa: E402


def plot_curve(rows: list[dict], summary: dict, path: str | Path) -> None:
    """Plot the evaluation rows of ``metrics.csv`` and the summary's baselines, atomically."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for column, label, style in (
        ("meta_test_return", "meta-test tasks (adapted)", "-o"),
        ("meta_train_return", "meta-train tasks (adapted)", "-s"),
        ("train_posterior_return", "meta-train posteriors", ":"),
    ):
        pts = [(r["step"], r[column]) for r in rows if r.get(column) is not None]
        if pts:
            ax.plot(*zip(*pts, strict=True), style, label=label, markersize=3)
    for key, label, color in (
        ("behaviour", "behaviour data (test tasks)", "tab:green"),
        ("random", "random policy", "tab:red"),
    ):
        if key in summary:
            ax.axhline(summary[key]["return_mean"], ls="--", color=color, label=label, lw=1)
    ax.set_xlabel("meta-steps")
    ax.set_ylabel("average return")
    ax.set_title(f"{summary.get('algo', 'pbomac')} on {summary.get('env', '')} (seed {summary.get('seed', '')})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
