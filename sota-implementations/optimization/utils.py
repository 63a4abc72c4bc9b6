"""Helpers of the Q3 optimization experiment: aggregating seeds, figures and tables."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib
import numpy as np
from scipy import stats

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def mean_band(curves: list[dict], points: int = 100) -> tuple[np.ndarray, ...]:
    """Seeds interpolated on a common env-step grid: grid, mean, 95 % t-interval half-width."""
    low = max(float(c["env_steps"][0]) for c in curves)
    high = min(float(c["env_steps"][-1]) for c in curves)
    grid = np.linspace(low, high, points)
    values = np.stack([np.interp(grid, c["env_steps"], c["returns"]) for c in curves])
    mean = values.mean(0)
    if len(curves) < 2:
        return grid, mean, np.zeros_like(mean)
    half = stats.t.ppf(0.975, len(curves) - 1) * values.std(0, ddof=1) / np.sqrt(len(curves))
    return grid, mean, half


def value_at(curve: dict, steps: float) -> float:
    """The curve's last value at or before ``steps`` env steps (NaN if it starts later)."""
    before = curve["env_steps"] <= steps
    return float(curve["returns"][before][-1]) if before.any() else float("nan")


def summary_rows(env_name: str, task: str, curves: dict, dataset_best: float) -> list[dict]:
    """Per method: final return, return at the smallest budget of all methods, and the mean
    of the curve over its own range (area under the curve per env step), over seeds."""
    budget = min(float(c["env_steps"][-1]) for runs in curves.values() for c in runs)
    rows = []
    for method, runs in curves.items():
        finals = np.array([float(c["returns"][-1]) for c in runs])
        at_budget = np.array([value_at(c, budget) for c in runs])
        _, mean, _ = mean_band(runs)
        rows.append(
            {
                "env": env_name,
                "task": task,
                "method": method,
                "seeds": len(runs),
                "final_mean": finals.mean(),
                "final_std": finals.std(ddof=1) if len(runs) > 1 else 0.0,
                "budget": budget,
                "at_budget_mean": np.nanmean(at_budget)
                if not np.isnan(at_budget).all()
                else np.nan,
                "auc_mean": mean.mean(),
                "env_steps": float(np.mean([float(c["env_steps"][-1]) for c in runs])),
                "dataset_best": dataset_best,
            }
        )
    return rows


def write_tables(rows: list[dict], results_dir: Path, env_name: str, scale: str) -> None:
    """The Q3 table of one env as CSV and Markdown; ``scale`` heads the Markdown."""
    with open(results_dir / f"q3_{env_name}.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows({key: _fmt(value) for key, value in row.items()} for row in rows)
    header = [
        "task",
        "method",
        "seeds",
        "final return (mean ± std)",
        "return at the common budget",
        "curve mean (AUC / steps)",
        "env steps used",
        "best curated policy",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [
            row["task"],
            row["method"],
            str(row["seeds"]),
            f"{row['final_mean']:.1f} ± {row['final_std']:.1f}",
            f"{row['at_budget_mean']:.1f} (at {row['budget']:,.0f})",
            f"{row['auc_mean']:.1f}",
            f"{row['env_steps']:,.0f}",
            f"{row['dataset_best']:.1f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    (results_dir / f"q3_{env_name}.md").write_text(scale + "\n\n" + "\n".join(lines) + "\n")


def _fmt(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def plot_task(
    env_name: str, task: str, curves: dict, dataset_best: float, results_dir: Path
) -> None:
    """Fig. 3 / App. F.3 for one task: return against env steps, mean and 95 % band."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for method, runs in curves.items():
        grid, mean, half = mean_band(runs)
        (line,) = ax.plot(grid, mean, label=f"{method} ({len(runs)} seeds)")
        ax.fill_between(grid, mean - half, mean + half, color=line.get_color(), alpha=0.2)
    ax.axhline(dataset_best, color="k", linestyle="--", label="best curated policy")
    ax.set_xscale("log")
    ax.set_xlabel("env steps (log)")
    ax.set_ylabel(f"return ({task})")
    ax.set_title(f"{env_name}, {task} (PGPE: population mean per generation)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(results_dir / f"q3_{env_name}_{task}.png", dpi=110)
    plt.close(fig)
