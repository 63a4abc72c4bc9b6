"""The Q3 report, rebuilt from the run records alone: curves, tables, figures."""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

import matplotlib
import numpy as np
from omegaconf import DictConfig
from scipy import stats

from torchrl_opc._results import read_record

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

FAMILIES = ("WS-O-PGPE", "O-PGPE", "A-PGPE", "P-PGPE", "sac", "td3", "ddpg")
COLORS = dict(zip(FAMILIES, plt.get_cmap("tab10").colors, strict=False))  # one per family
FRACTIONS = (0.25, 0.5, 1.0)


def value_at(curve: dict, steps: float) -> float:
    """The solution's return a method had by ``steps`` env steps: its last evaluation at or
    before them (NaN before its first, e.g. inside a warm start)."""
    env_steps = np.asarray(curve["env_steps"])
    before = env_steps <= steps
    return float(np.asarray(curve["return_mean"])[before][-1]) if before.any() else float("nan")


def mean_interval(values: np.ndarray) -> tuple[float, float]:
    """Mean and 95 % t-interval half-width over runs (0 for one run); NaN if any run has no
    value there (e.g. still inside its warm start): a mean over the runs that are past it
    would compare a different set of runs."""
    if not len(values) or np.isnan(values).any():
        return float("nan"), float("nan")
    if len(values) < 2:
        return float(values.mean()), 0.0
    half = stats.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / np.sqrt(len(values))
    return float(values.mean()), float(half)


def label(record: dict) -> str:
    """A method and its latent dim: ``O-PGPE d3``; ``P-PGPE``, ``sac`` alone."""
    dim = record.get("latent_dim")
    return record["method"] + (f" d{dim}" if dim is not None else "")


def family(method_label: str) -> str:
    return method_label.split(" ")[0]


def table_order(method_label: str) -> tuple[int, str]:
    """Sort key of the tables' rows: by family (``FAMILIES``), then by label (latent dim)."""
    return FAMILIES.index(family(method_label)), method_label


def latent_methods(family_name: str) -> list[str]:
    """The searches of a latent space of ``family_name`` (``O``: also the warm-started one)."""
    return [f"{family_name}-PGPE"] + (["WS-O-PGPE"] if family_name == "O" else [])


def planned_runs(cfg: DictConfig) -> dict[str, int]:
    """Per method label, the runs per task the configuration makes (its seeds)."""
    planned = {}
    for dim in cfg.latent.dims_per_env[cfg.env]:
        for family_name in cfg.latent.families:
            for method in latent_methods(family_name):
                planned[f"{method} d{dim}"] = len(cfg.latent.seeds)
    planned["P-PGPE"] = len(cfg.pgpe.parameter_seeds)
    for algorithm in cfg.baselines.algorithms:
        planned[algorithm] = len(cfg.baselines.seeds)
    return planned


def load_curves(records_root: Path, budget: int) -> dict[str, dict[str, list[dict]]]:
    """``task -> method label -> [curve]`` of every search and baseline record.

    Raises:
        ValueError: naming a record made at another budget than ``budget``.
    """
    curves: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for kind in ("searches", "baselines"):
        for path in sorted((records_root / kind).glob("*.json")):
            record = read_record(path, f"a Q3 {kind} record")
            if record["budget"] != budget:
                raise ValueError(
                    f"{str(path)!r} was made at a budget of {record['budget']} env steps, not "
                    f"the configured {budget}: move the records of the other budget away."
                )
            curves[record["task"]][label(record)].append(record["curve"])
    return curves


def ninety_percent_of(best: float) -> float:
    """The return counted as reaching 90 % of ``best`` (10 % of its size below it)."""
    return best - 0.1 * abs(best)


def summary(runs: list[dict], budget: int, best: float, points: int) -> dict:
    """A method's table row: final return, returns at budget fractions, steps to 90 % of best."""
    row = {"runs": len(runs)}
    finals = np.array([c["return_mean"][-1] for c in runs], dtype=float)
    row["final"] = mean_interval(finals)
    for fraction in FRACTIONS:
        row[fraction] = mean_interval(np.array([value_at(c, fraction * budget) for c in runs]))
    grid = np.linspace(0, budget, points + 1)
    mean = np.array([mean_interval(np.array([value_at(c, x) for c in runs]))[0] for x in grid])
    reached = np.nonzero(mean >= ninety_percent_of(best))[0]
    row["to_90"] = float(grid[reached[0]]) if len(reached) else None
    return row


def best_of_family(summaries: dict[str, dict]) -> dict[str, str]:
    """Per family, its method (latent dim) with the highest final mean among the family's
    rows with the most runs: a dim with one finished run is not set against dims at ten."""
    members = defaultdict(list)
    for method in summaries:
        members[family(method)].append(method)
    return {
        fam: max(methods, key=lambda m: (summaries[m]["runs"], summaries[m]["final"][0]))
        for fam, methods in members.items()
    }


def fmt(pair: tuple[float, float], runs: int) -> str:
    """``mean ± half-width``; the mean alone for one run (no interval)."""
    mean, half = pair
    if np.isnan(mean):
        return "n/a"
    return f"{mean:.1f}" if runs < 2 else f"{mean:.1f} ± {half:.1f}"


def made_at(cfg: DictConfig, records_root: Path) -> str:
    commits = sorted(
        {
            read_record(path, "a Q3 record")["made_with"]["commit"][:12]
            for path in records_root.glob("*/*.json")
        }
    )
    return (
        f"Made at: {cfg.env}, budget {int(cfg.budget_per_env[cfg.env]):,} env steps per run "
        f"(warm start included), curves: the greedy solution's mean return on "
        f"{cfg.evaluation.episodes} evaluation episodes (seed {cfg.evaluation.seed}) every "
        f"{int(cfg.budget_per_env[cfg.env]) // cfg.evaluation.points:,} env steps; latent seeds "
        f"{list(cfg.latent.seeds)}, PGPE seed {cfg.pgpe.seed} (P-PGPE seeds "
        f"{list(cfg.pgpe.parameter_seeds)}), baseline seeds {list(cfg.baselines.seeds)} "
        f"(the runs column: what finished); records of commits {commits}."
    )


def write_report(cfg: DictConfig, records_root: Path, results_dir: Path) -> None:
    """Per env: the table (CSV, Markdown) and per task the figure of the best of each family."""
    env, budget, points = cfg.env, int(cfg.budget_per_env[cfg.env]), cfg.evaluation.points
    best_file = records_root / "reference" / "dataset_best.json"
    if not best_file.is_file():
        raise ValueError(f"no Q3 records of {env} under {str(records_root)!r} to report.")
    dataset_best = read_record(best_file, "the Q3 dataset reference")["best"]
    curves = load_curves(records_root, budget)
    results_dir.mkdir(parents=True, exist_ok=True)
    tasks = list(cfg.tasks or dataset_best)
    rows = []
    for task in tasks:
        methods = curves.get(task, {})
        summaries = {
            m: summary(runs, budget, dataset_best[task], points) for m, runs in methods.items()
        }
        best_of = best_of_family(summaries)
        for method in sorted(summaries, key=table_order):
            row = summaries[method]
            rows.append(
                {
                    "task": task,
                    "method": method,
                    "best_of_family": best_of[family(method)] == method,
                    "runs": row["runs"],
                    "final": row["final"],
                    **{f"at_{int(f * 100)}": row[f] for f in FRACTIONS},
                    "to_90": row["to_90"],
                    "dataset_best": dataset_best[task],
                }
            )
        if methods:
            plot_task(
                env,
                task,
                {m: methods[m] for m in best_of.values()},
                dataset_best[task],
                budget,
                points,
                results_dir,
            )
    for fam in ("O-PGPE", "WS-O-PGPE", "A-PGPE"):
        plot_family(env, fam, curves, dataset_best, budget, points, results_dir)
    made = made_at(cfg, records_root)
    write_tables(rows, results_dir, env, made)
    print((results_dir / f"q3_{env}.md").read_text())
    write_kept_table(records_root, results_dir, env, made)
    write_coverage(cfg, curves, tasks, results_dir, made)


def write_coverage(
    cfg: DictConfig, curves: dict, tasks: list[str], results_dir: Path, made: str
) -> None:
    """``q3_<env>_coverage.md``: per method and task, the finished runs of those the
    configuration makes; what the tables do not yet hold is read here, not guessed.
    ``made``: the tables' "Made at" line, its first."""
    planned = planned_runs(cfg)
    finished = {m: [len(curves.get(t, {}).get(m, [])) for t in tasks] for m in planned}
    done = sum(map(sum, finished.values()))
    lines = [
        made,
        "",
        f"{cfg.env}: finished runs of the configured ones, per method and task "
        f"({done:,} of {sum(planned.values()) * len(tasks):,}; the tables average the "
        "finished ones).",
        "",
        "| method | " + " | ".join(tasks) + " |",
        "|---|" + "---|" * len(tasks),
    ]
    lines += [
        f"| {m} | " + " | ".join(f"{n} / {planned[m]}" for n in finished[m]) + " |"
        for m in sorted(planned, key=table_order)
    ]
    (results_dir / f"q3_{cfg.env}_coverage.md").write_text("\n".join(lines) + "\n")


def write_kept_table(records_root: Path, results_dir: Path, env: str, made: str) -> None:
    """``q3_<env>_kept.md``: per task, family and latent dim, how much of the dataset's best
    behaviors the latent spaces hold (their ``kept`` records; none: no table). ``made``: the
    tables' "Made at" line, its first."""
    paths = sorted((records_root / "kept").glob("*.json"))
    if not paths:
        return
    reference = read_record(records_root / "reference" / "dataset_best.json", "a Q3 record")
    groups: dict = {}
    for path in paths:
        record = read_record(path, "a Q3 kept record")
        if record["evaluation"] != reference["evaluation"]:
            raise ValueError(
                f"{str(path)!r} was measured on other evaluation episodes "
                f"({record['evaluation']}) than the reference ({reference['evaluation']}): "
                "delete it and make it again with part=[kept]."
            )
        for task, kept in record["tasks"].items():
            key = (task, record["family"], record["latent_dim"])
            groups.setdefault(key, []).append(kept)
    lines = [
        made,
        "",
        f"{env}: per task, the best OPC-curated policies (mean return on the shared evaluation "
        "episodes) and their reconstructions by each latent space; means over the latent "
        "spaces (runs).",
        "",
        "| task | family | latent dim | runs | best original | its reconstruction | best "
        "reconstruction of the top ones | reconstructions >= 90 % of the best original |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (task, fam, dim), kept in sorted(groups.items()):
        best = kept[0]["original"][0]
        own = np.mean([k["reconstructed"][0] for k in kept])
        top = np.mean([max(k["reconstructed"]) for k in kept])
        near = np.mean(
            [sum(r >= ninety_percent_of(best) for r in k["reconstructed"]) for k in kept]
        )
        lines.append(
            f"| {task} | {fam} | {dim} | {len(kept)} | {best:.1f} | {own:.1f} | {top:.1f} | "
            f"{near:.1f} |"
        )
    (results_dir / f"q3_{env}_kept.md").write_text("\n".join(lines) + "\n")
    print((results_dir / f"q3_{env}_kept.md").read_text())


def band(runs: list[dict], budget: int, points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    grid = np.linspace(0, budget, points + 1)
    values = np.array([[value_at(c, x) for x in grid] for c in runs])
    keep = ~np.isnan(values).any(0)
    grid, values = grid[keep], values[:, keep]
    pairs = [mean_interval(values[:, i]) for i in range(values.shape[1])]
    return grid, np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def focus(ax, means: list[np.ndarray], reference: float) -> None:
    """Y limits around the mean curves and the reference line (intervals may run past them:
    with few runs the t-interval is wide)."""
    values = np.concatenate([*means, [reference]])
    low, high = float(np.nanmin(values)), float(np.nanmax(values))
    margin = 0.08 * (high - low or 1.0)
    ax.set_ylim(low - margin, high + margin)


def plot_task(env, task, curves, dataset_best, budget, points, results_dir) -> None:
    """Fig. 3: the best curve of each family, mean and 95 % interval over runs."""
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    means = []
    for method in sorted(curves, key=lambda m: FAMILIES.index(family(m))):
        grid, mean, half = band(curves[method], budget, points)
        color = COLORS[family(method)]
        ax.plot(grid, mean, color=color, label=f"{method} ({len(curves[method])})")
        ax.fill_between(grid, mean - half, mean + half, alpha=0.2, color=color)
        means.append(mean)
    ax.axhline(dataset_best, color="k", linestyle="--", linewidth=1, label="best curated policy")
    focus(ax, means, dataset_best)
    ax.set(xlabel="env steps", ylabel=f"{task} return", title=f"{env}, {task}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(results_dir / f"q3_{env}_{task}.png", dpi=110)
    plt.close(fig)


def plot_family(env, fam, curves, dataset_best, budget, points, results_dir) -> None:
    """App. F.3: every latent dim of one family, per task."""
    tasks = [t for t in dataset_best if any(family(m) == fam for m in curves.get(t, {}))]
    if not tasks:
        return
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        means = []
        for method in sorted(m for m in curves[task] if family(m) == fam):
            grid, mean, half = band(curves[task][method], budget, points)
            (line,) = ax.plot(grid, mean, label=f"{method} ({len(curves[task][method])})")
            ax.fill_between(grid, mean - half, mean + half, alpha=0.2, color=line.get_color())
            means.append(mean)
        ax.axhline(dataset_best[task], color="k", linestyle="--", linewidth=1)
        focus(ax, means, dataset_best[task])
        ax.set(xlabel="env steps", title=f"{env}, {task}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(results_dir / f"q3_{env}_{fam}_dims.png", dpi=110)
    plt.close(fig)


def write_tables(rows: list[dict], results_dir: Path, env: str, scale: str) -> None:
    """``q3_<env>.csv`` and ``q3_<env>.md`` (best of each family in bold)."""
    columns = [
        "task",
        "method",
        "runs",
        "final",
        "at_25",
        "at_50",
        "at_100",
        "to_90",
        "dataset_best",
    ]
    with open(results_dir / f"q3_{env}.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(
            ["task", "method", "best_of_family", "runs"]
            + [
                f"{c}_{part}"
                for c in ("final", "at_25", "at_50", "at_100")
                for part in ("mean", "ci95")
            ]
            + ["steps_to_90pct_best", "dataset_best"]
        )
        for row in rows:
            writer.writerow(
                [row["task"], row["method"], row["best_of_family"], row["runs"]]
                + [f"{v:.4g}" for c in ("final", "at_25", "at_50", "at_100") for v in row[c]]
                + [row["to_90"] if row["to_90"] is not None else "", f"{row['dataset_best']:.4g}"]
            )
    header = (
        "| task | method | runs | final | at 25 % | at 50 % | at 100 % | env steps to 90 % of "
        "the best curated | best curated |"
    )
    legend = (
        "final: each run's last evaluation (a PGPE search ends with its last generation, up to "
        "one generation's env steps past the budget); at 100 %: its last evaluation at or "
        "before the budget. In bold: each family's best final mean among its rows with the "
        "most runs."
    )
    lines = [scale, "", legend, "", header, "|" + "---|" * len(columns)]
    for row in rows:
        cells = [fmt(row[c], row["runs"]) for c in ("final", "at_25", "at_50", "at_100")]
        method = f"**{row['method']}**" if row["best_of_family"] else row["method"]
        to_90 = f"{row['to_90']:,.0f}" if row["to_90"] is not None else "not reached"
        lines.append(
            f"| {row['task']} | {method} | {row['runs']} | "
            + " | ".join(cells)
            + f" | {to_90} | {row['dataset_best']:.1f} |"
        )
    (results_dir / f"q3_{env}.md").write_text("\n".join(lines) + "\n")
