"""Helpers of the Q2 compression experiment: the latent grid, figures and tables."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

LOSS_NAMES = {"action_kl": "action KL (APC)", "occupancy_kl": "occupancy KL (OPC)"}


def latent_grid(encoded: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A uniform ``size x size`` grid over the box of the encoded codes ``[D, 2]``.

    Returns:
        ``[size * size, 2]`` codes (row-major: the first latent coordinate is the
        slow index) and the ``[2, 2]`` box ``[[low_0, high_0], [low_1, high_1]]``.
    """
    if encoded.ndim != 2 or encoded.shape[1] != 2:
        raise ValueError(f"the grid needs 2-dim codes [D, 2], got {list(encoded.shape)}.")
    box = torch.stack([encoded.min(0).values, encoded.max(0).values], dim=1)
    axes = [torch.linspace(low, high, size) for low, high in box.tolist()]
    codes = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 2)
    return codes, box


def summary_rows(env_name: str, results: dict) -> list[dict]:
    """Per combination and task: the dataset's median and best, the grid's best and mean,
    and the fraction of grid cells beating the dataset's median."""
    rows = []
    for (score, loss_name), result in results.items():
        for task, grid in result["returns"].items():
            dataset = result["dataset_returns"][task]
            median = dataset.median().item()
            rows.append(
                {
                    "env": env_name,
                    "dataset": score,
                    "loss": loss_name,
                    "task": task,
                    "dataset_median": median,
                    "dataset_best": dataset.max().item(),
                    "grid_best": grid.max().item(),
                    "grid_mean": grid.mean().item(),
                    "grid_above_median": (grid > median).float().mean().item(),
                }
            )
    return rows


def write_tables(rows: list[dict], results_dir: Path) -> None:
    """The Q2 table as CSV and Markdown."""
    with open(results_dir / "q2_table.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows({key: _fmt(value) for key, value in row.items()} for row in rows)
    header = [
        "env",
        "task",
        "dataset",
        "loss",
        "dataset median",
        "dataset best",
        "grid best",
        "grid mean",
        "cells > median",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in sorted(rows, key=lambda r: (r["env"], r["task"], r["dataset"], r["loss"])):
        cells = [row["env"], row["task"], row["dataset"], row["loss"]]
        cells += [
            _fmt(row[c]) for c in ("dataset_median", "dataset_best", "grid_best", "grid_mean")
        ]
        cells.append(f"{row['grid_above_median']:.0%}")
        lines.append("| " + " | ".join(cells) + " |")
    (results_dir / "q2_table.md").write_text("\n".join(lines) + "\n")


def _fmt(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def plot_env(env_name: str, results: dict, results_dir: Path) -> None:
    """Fig. 2 / App. F.2 for one env: latent maps coloured by return, one row per combination.

    The colour scale of a task is shared by all combinations; the black dots are
    the encoded dataset.
    """
    combos = list(results)
    tasks = list(results[combos[0]]["returns"])
    fig, axes = plt.subplots(
        len(combos), len(tasks), figsize=(3.2 * len(tasks), 3 * len(combos)), squeeze=False
    )
    for col, task in enumerate(tasks):
        low = min(results[c]["returns"][task].min().item() for c in combos)
        high = max(results[c]["returns"][task].max().item() for c in combos)
        for row, combo in enumerate(combos):
            result = results[combo]
            ax = axes[row, col]
            box = result["box"]
            image = ax.imshow(
                result["returns"][task].T.numpy(),  # rows: second coordinate
                origin="lower",
                extent=(*box[0].tolist(), *box[1].tolist()),
                aspect="auto",
                vmin=low,
                vmax=high,
                cmap="viridis",
            )
            codes = result["encoded"]
            ax.scatter(codes[:, 0], codes[:, 1], s=1, c="k", alpha=0.15, linewidths=0)
            ax.set_title(f"{combo[0]} data, {LOSS_NAMES[combo[1]]}\n{task}", fontsize=8)
            ax.tick_params(labelsize=6)
            fig.colorbar(image, ax=ax, fraction=0.046)
    fig.suptitle(f"{env_name}: latent maps (k = 2) coloured by return")
    fig.tight_layout()
    fig.savefig(results_dir / f"q2_{env_name}.png", dpi=110)
    plt.close(fig)
