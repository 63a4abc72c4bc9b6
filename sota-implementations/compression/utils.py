"""Helpers of the Q2 compression experiment: references, latent grids, figures and tables."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchrl_opc._results import format_value, markdown_table, write_csv  # noqa: E402
from torchrl_opc.modules import PolicySpec  # noqa: E402

LOSS_NAMES = {"action_kl": "action KL (APC)", "occupancy_kl": "occupancy KL (OPC)"}
BOX_NAMES = {"minmax": "min-max box", "quantile": "1-99 % quantile box"}


def zero_means(params: torch.Tensor, spec: PolicySpec) -> torch.Tensor:
    """The same policies with their mean head zeroed: every mean action is 0."""
    out = params.clone()
    (mean_out, mean_in), (std_out, std_in) = spec.layer_shapes[-2:]
    head = mean_out * mean_in + mean_out
    start = spec.num_params - (std_out * std_in + std_out) - head
    out[:, start : start + head] = 0
    return out


def summary_rows(env_name: str, results: dict) -> list[dict]:
    """Per combination, seed, box and task: the dataset's median and best, the grid's best
    and mean, and the fraction of grid cells beating the dataset's median."""
    rows = []
    for (score, loss_name, seed), result in results.items():
        for box, grids in result["returns"].items():
            for task, grid in grids.items():
                dataset = result["dataset_returns"][task]
                median = dataset.median().item()
                rows.append(
                    {
                        "env": env_name,
                        "dataset": score,
                        "loss": loss_name,
                        "seed": seed,
                        "box": box,
                        "task": task,
                        "dataset_median": median,
                        "dataset_best": dataset.max().item(),
                        "grid_best": grid.max().item(),
                        "grid_mean": grid.mean().item(),
                        "grid_above_median": (grid > median).float().mean().item(),
                    }
                )
    return rows


def yardstick_rows(env_name: str, results: dict, references: dict) -> list[dict]:
    """The yardstick of every latent space, and of the references of its dataset."""
    rows = []

    def row(score: str, name: str, seed, values: dict) -> dict:
        errors = values["return_error"]
        return {
            "env": env_name,
            "dataset": score,
            "reconstruction": name,
            "seed": seed,
            "kl_forward": float(values["kl_forward"]),
            "kl_reverse": float(values["kl_reverse"]),
            "kl_per_policy": float(values["kl_per_policy"]),
            **{f"return_error_{task}": float(value) for task, value in errors.items()},
            **{
                f"return_{which}_{task}": float(value)
                for which in ("original", "reconstructed")
                for task, value in values[f"return_{which}"].items()
            },
        }

    for score, refs in references.items():
        for name, values in refs.items():
            rows.append(row(score, name, "", values))
    for (score, loss_name, seed), result in results.items():
        rows.append(row(score, LOSS_NAMES[loss_name], seed, result["yardstick"]))
    return rows


def write_tables(rows: list[dict], ruler: list[dict], results_dir: Path, scale: str) -> None:
    """The Q2 grid table and the yardstick table, each as CSV and Markdown.

    ``scale`` (what the tables were made at) heads both Markdown tables.
    """
    write_csv(rows, results_dir / "q2_table.csv")
    write_csv(ruler, results_dir / "q2_yardstick.csv")
    header = ["env", "task", "box", "dataset", "loss", "seed", "dataset median", "dataset best"]
    header += ["grid best", "grid mean", "cells > median"]
    order = ("env", "task", "box", "dataset", "loss", "seed")
    lines = []
    for row in sorted(rows, key=lambda r: tuple(str(r[c]) for c in order)):
        cells = [str(row[c]) for c in order]
        cells += [
            format_value(row[c])
            for c in ("dataset_median", "dataset_best", "grid_best", "grid_mean")
        ]
        cells.append(f"{row['grid_above_median']:.0%}")
        lines.append(cells)
    (results_dir / "q2_table.md").write_text(scale + "\n\n" + markdown_table(header, lines))
    header = ["env", "dataset", "reconstruction", "seed", "KL fwd", "KL rev", "KL per policy"]
    header += ["mean return error per task", "mean return per task: originals -> reconstructions"]
    lines = []
    for row in ruler:
        tasks = [
            key.removeprefix("return_error_") for key in row if key.startswith("return_error_")
        ]
        errors = ", ".join(f"{task} {format_value(row[f'return_error_{task}'])}" for task in tasks)
        means = ", ".join(
            f"{task} {format_value(row[f'return_original_{task}'])} -> "
            f"{format_value(row[f'return_reconstructed_{task}'])}"
            for task in tasks
        )
        cells = [row["env"], row["dataset"], row["reconstruction"], str(row["seed"])]
        cells += [format_value(row[c]) for c in ("kl_forward", "kl_reverse", "kl_per_policy")]
        lines.append([*cells, errors, means])
    (results_dir / "q2_yardstick.md").write_text(scale + "\n\n" + markdown_table(header, lines))


def plot_env(env_name: str, results: dict, seed: int, box: str, results_dir: Path) -> None:
    """Fig. 2 / App. F.2 for one env, seed and box: latent maps colored by return.

    One row per (dataset, loss), one column per task; the color scale of a task
    is shared by all rows; the black dots are the encoded dataset.
    """
    combos = [combo for combo in results if combo[2] == seed]
    if not combos:
        return
    tasks = list(results[combos[0]]["returns"][box])
    fig, axes = plt.subplots(
        len(combos), len(tasks), figsize=(3.2 * len(tasks), 3 * len(combos)), squeeze=False
    )
    for col, task in enumerate(tasks):
        low = min(results[c]["returns"][box][task].min().item() for c in combos)
        high = max(results[c]["returns"][box][task].max().item() for c in combos)
        for row, combo in enumerate(combos):
            result = results[combo]
            ax = axes[row, col]
            extent = result["boxes"][box]
            image = ax.imshow(
                result["returns"][box][task].T.numpy(),  # rows: second coordinate
                origin="lower",
                extent=(*extent[0].tolist(), *extent[1].tolist()),
                aspect="auto",
                vmin=low,
                vmax=high,
                cmap="viridis",
            )
            codes = result["encoded"]
            ax.scatter(codes[:, 0], codes[:, 1], s=1, c="k", alpha=0.15, linewidths=0)
            ax.set_xlim(*extent[0].tolist())
            ax.set_ylim(*extent[1].tolist())
            ax.set_title(f"{combo[0]} data, {LOSS_NAMES[combo[1]]}\n{task}", fontsize=8)
            ax.set_xlabel("latent 1", fontsize=7)
            ax.set_ylabel("latent 2", fontsize=7)
            ax.tick_params(labelsize=6)
            fig.colorbar(image, ax=ax, fraction=0.046, label="return")
    fig.suptitle(
        f"{env_name}: latent maps (latent_dim = 2, seed {seed}, {BOX_NAMES[box]}) colored by return"
    )
    fig.tight_layout()
    fig.savefig(results_dir / f"q2_{env_name}_seed{seed}_{box}.png", dpi=110)
    plt.close(fig)
