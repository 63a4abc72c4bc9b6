"""Helpers of the Q2 compression experiment: references, latent grids, figures and tables."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy import ndimage  # noqa: E402

from torchrl_opc._results import format_value, markdown_table, write_csv  # noqa: E402
from torchrl_opc.evaluation import box_grid  # noqa: E402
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


def high_regions(grid: torch.Tensor, best: float) -> tuple[float, int]:
    """How the grid cells whose return reaches half the dataset's ``best`` lie: their
    fraction of the grid, and the cells of the largest face-connected region of them (the
    paper's Fig. 2 reads "high-reward policies densely clustered in cohesive regions" off the
    maps; ``scipy.ndimage.label``). ``nan`` and 0 for a ``best`` of 0 or less.

    Examples:
        >>> import torch
        >>> grid = torch.tensor([[10.0, 9.0, 0.0], [0.0, 0.0, 0.0], [6.0, 0.0, 0.0]])
        >>> fraction, largest = high_regions(grid, best=10.0)  # 10 and 9 touch, 6 does not
        >>> round(fraction, 3), largest
        (0.333, 2)
    """
    if best <= 0:
        return float("nan"), 0
    high = (grid >= 0.5 * best).numpy()
    labels, count = ndimage.label(high)
    largest = int(np.bincount(labels.ravel())[1:].max()) if count else 0
    return float(high.mean()), largest


def summary_rows(env_name: str, results: dict) -> list[dict]:
    """Per combination, latent dim, seed, box and task: the dataset's median and best, the
    grid's best and mean, the fraction of grid cells beating the dataset's median, and the
    cells of half the dataset's best return (see :func:`high_regions`)."""
    rows = []
    for (score, loss_name, dim, seed), result in results.items():
        for box, grids in result["returns"].items():
            for task, grid in grids.items():
                dataset = result["dataset_returns"][task]
                high, largest = high_regions(grid, dataset["best"])
                rows.append(
                    {
                        "env": env_name,
                        "dataset": score,
                        "loss": loss_name,
                        "latent_dim": dim,
                        "seed": seed,
                        "box": box,
                        "task": task,
                        "dataset_median": dataset["median"],
                        "dataset_best": dataset["best"],
                        "grid_best": grid.max().item(),
                        "grid_mean": grid.mean().item(),
                        "grid_above_median": (grid > dataset["median"]).float().mean().item(),
                        "grid_above_half_best": high,
                        "largest_high_region": largest,
                    }
                )
    return rows


def yardstick_rows(env_name: str, results: dict, references: dict) -> list[dict]:
    """The yardstick of every latent space, and of the references of its dataset and dim."""
    rows = []

    def row(score: str, dim: int, name: str, seed, values: dict) -> dict:
        errors = values["return_error"]
        return {
            "env": env_name,
            "dataset": score,
            "latent_dim": dim,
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

    for (score, dim), refs in references.items():
        for name, values in refs.items():
            rows.append(row(score, dim, name, "", values))
        for (r_score, loss_name, r_dim, seed), result in results.items():
            if (r_score, r_dim) == (score, dim):
                rows.append(row(score, dim, LOSS_NAMES[loss_name], seed, result["yardstick"]))
    return rows


def write_tables(rows: list[dict], ruler: list[dict], results_dir: Path, scale: str) -> None:
    """The Q2 grid table and the yardstick table, each as CSV and Markdown.

    ``scale`` (what the tables were made at) heads both Markdown tables.
    """
    write_csv(rows, results_dir / "q2_table.csv")
    write_csv(ruler, results_dir / "q2_yardstick.csv")
    header = ["env", "latent dim", "task", "box", "dataset", "loss", "seed", "dataset median"]
    header += ["dataset best", "grid best", "grid mean", "cells > median"]
    header += ["cells >= best / 2", "largest region of them"]
    order = ("env", "latent_dim", "task", "box", "dataset", "loss", "seed")
    lines = []
    for row in sorted(rows, key=lambda r: tuple(str(r[c]) for c in order)):
        cells = [str(row[c]) for c in order]
        cells += [
            format_value(row[c])
            for c in ("dataset_median", "dataset_best", "grid_best", "grid_mean")
        ]
        cells.append(f"{row['grid_above_median']:.0%}")
        half = row["grid_above_half_best"]
        cells += ["-" if np.isnan(half) else f"{half:.1%}", str(row["largest_high_region"])]
        lines.append(cells)
    (results_dir / "q2_table.md").write_text(scale + "\n\n" + markdown_table(header, lines))
    header = ["env", "latent dim", "dataset", "reconstruction", "seed", "KL fwd", "KL rev"]
    header += ["KL per policy"]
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
        cells = [row["env"], str(row["latent_dim"]), row["dataset"], row["reconstruction"]]
        cells.append(str(row["seed"]))
        cells += [format_value(row[c]) for c in ("kl_forward", "kl_reverse", "kl_per_policy")]
        lines.append([*cells, errors, means])
    (results_dir / "q2_yardstick.md").write_text(scale + "\n\n" + markdown_table(header, lines))


def plot_env(
    env_name: str, results: dict, dim: int, seed: int, box: str, results_dir: Path
) -> None:
    """Fig. 2 / App. F.2 for one env, latent dim, seed and box: latent maps colored by return.

    One row per (dataset, loss), one column per task; the color scale of a task
    is shared by all rows; the black dots are the encoded dataset. At 2 dims
    each map is an image of the grid; at 3 dims a 3-D scatter of its cells.
    """
    combos = [combo for combo in results if combo[2:] == (dim, seed)]
    if not combos:
        return
    tasks = list(results[combos[0]]["returns"][box])
    three_d = dim == 3
    fig = plt.figure(figsize=(3.4 * len(tasks), 3.1 * len(combos)))
    for col, task in enumerate(tasks):
        low = min(results[c]["returns"][box][task].min().item() for c in combos)
        high = max(results[c]["returns"][box][task].max().item() for c in combos)
        for row, combo in enumerate(combos):
            result = results[combo]
            index = row * len(tasks) + col + 1
            ax = fig.add_subplot(len(combos), len(tasks), index, **_projection(three_d))
            extent, grid = result["boxes"][box], result["returns"][box][task]
            codes = result["encoded"]
            if three_d:
                image = _scatter_cells(ax, grid, extent, low, high)
                ax.scatter(*codes.T, s=1, c="k", alpha=0.1, linewidths=0)
                ax.set_zlabel("latent 3", fontsize=7)
            else:
                image = ax.imshow(
                    grid.T.numpy(),  # rows: second coordinate
                    origin="lower",
                    extent=(*extent[0].tolist(), *extent[1].tolist()),
                    aspect="auto",
                    vmin=low,
                    vmax=high,
                    cmap="viridis",
                )
                ax.scatter(codes[:, 0], codes[:, 1], s=1, c="k", alpha=0.15, linewidths=0)
            ax.set_xlim(*extent[0].tolist())
            ax.set_ylim(*extent[1].tolist())
            ax.set_title(f"{combo[0]} data, {LOSS_NAMES[combo[1]]}\n{task}", fontsize=8)
            ax.set_xlabel("latent 1", fontsize=7)
            ax.set_ylabel("latent 2", fontsize=7)
            ax.tick_params(labelsize=6)
            fig.colorbar(image, ax=ax, fraction=0.046, label="return")
    fig.suptitle(
        f"{env_name}: latent maps (latent_dim = {dim}, seed {seed}, {BOX_NAMES[box]}) colored "
        "by return"
    )
    fig.tight_layout()
    suffix = "" if dim == 2 else f"_d{dim}"
    fig.savefig(results_dir / f"q2_{env_name}_seed{seed}_{box}{suffix}.png", dpi=110)
    plt.close(fig)


def _projection(three_d: bool) -> dict:
    return {"projection": "3d"} if three_d else {}


def _scatter_cells(ax, grid: torch.Tensor, extent: torch.Tensor, low: float, high: float):
    """The cells of a 3-dim grid as colored points, the better ones more opaque."""
    cells = box_grid(extent, grid.shape[0])  # the grid latent_grid decoded
    values = grid.reshape(-1)
    scaled = (values - low) / max(high - low, 1e-12)
    return ax.scatter(
        *cells.T,
        c=values,
        s=6 + 30 * scaled,
        alpha=0.6,
        vmin=low,
        vmax=high,
        cmap="viridis",
        linewidths=0,
    )
