"""Helpers of the Q1 curation experiment: scoring one env, figures and tables."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchrl_opc._results import format_value, markdown_table, write_csv  # noqa: E402

SETS = ("full", "APC", "OPC")
COLORS = {"full": "0.6", "APC": "tab:orange", "OPC": "tab:blue"}


def summary_rows(env_name: str, returns: dict, curated: dict) -> list[dict]:
    """Per task: mean and 95th-percentile return of each set, top-1 % retention."""
    rows = []
    for task, ret in returns.items():
        top1 = set(torch.topk(ret, max(1, len(ret) // 100)).indices.tolist())
        row = {"env": env_name, "task": task}
        for name in SETS:
            ids = torch.arange(len(ret)) if name == "full" else curated[name]
            row[f"{name}_mean"] = ret[ids].mean().item()
            row[f"{name}_p95"] = ret[ids].quantile(0.95).item()
            if name != "full":
                row[f"{name}_top1_retained"] = len(top1 & set(ids.tolist())) / len(top1)
        rows.append(row)
    return rows


def write_tables(rows: list[dict], results_dir: Path, scale: str) -> None:
    """The Q1 table as CSV and Markdown; ``scale`` (what it was made at) heads the Markdown."""
    write_csv(rows, results_dir / "q1_table.csv")
    header = (
        ["env", "task"]
        + [f"{name} {stat}" for name in SETS for stat in ("mean", "p95")]
        + ["APC top-1% kept", "OPC top-1% kept"]
    )
    lines = []
    for row in rows:
        cells = [row["env"], row["task"]]
        cells += [format_value(row[f"{name}_{stat}"]) for name in SETS for stat in ("mean", "p95")]
        cells += [f"{row['APC_top1_retained']:.0%}", f"{row['OPC_top1_retained']:.0%}"]
        lines.append(cells)
    (results_dir / "q1_table.md").write_text(scale + "\n\n" + markdown_table(header, lines))


def plot_env(env_name: str, returns: dict, scores: dict, curated: dict, results_dir: Path) -> None:
    """Fig. 1 / App. F.1 for one env: return histograms and score-vs-return scatters."""
    tasks = list(returns)
    fig, axes = plt.subplots(3, len(tasks), figsize=(4 * len(tasks), 10), squeeze=False)
    for col, task in enumerate(tasks):
        ret = returns[task]
        bins = torch.linspace(ret.min().item(), ret.max().item() + 1e-9, 40).numpy()
        ax = axes[0, col]
        for name in SETS:
            ids = torch.arange(len(ret)) if name == "full" else curated[name]
            ax.hist(
                ret[ids].numpy(),
                bins=bins,
                log=True,
                alpha=0.6,
                color=COLORS[name],
                label=f"{name} ({len(ids)})",
            )
        ax.set_title(f"{env_name}, {task}")
        ax.set_xlabel("return")
        ax.set_ylabel("frequency (log)")
        ax.legend(fontsize=7)
        for row, name in ((1, "APC"), (2, "OPC")):
            ax = axes[row, col]
            score = scores[name]
            norm = (score - score.min()) / (score.max() - score.min()).clamp_min(1e-12)
            cut = norm[curated[name]].min().item()
            ax.scatter(norm.numpy(), ret.numpy(), s=2, alpha=0.3, color=COLORS[name])
            ax.axvline(cut, color="k", linestyle="--", linewidth=1, label="5 % cut-off")
            ax.set_xlabel(f"{name} score (min-max normalized)")
            ax.set_ylabel(f"{task} return")
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(results_dir / f"q1_{env_name}.png", dpi=110)
    plt.close(fig)
