"""OPC end to end for one env and task: curate, compress, warm start + PGPE (Sec. 4).

    python sota-implementations/pipeline/pipeline.py                         # the quickstart
    python sota-implementations/pipeline/pipeline.py env=reacher task=speed curation.stride=1

Each stage prints what it did and resumes from ``paths.work_dir``. The learning
curve, ``pipeline_{env}_{task}.png`` (its caption says the scale it was made
at), goes to ``results/`` beside this script only for the default
configuration (no overrides but ``paths.*``, ``logger.*`` and
``+overwrite``); any other run writes it to ``<work_dir>/results`` unless
``paths.results_dir`` is set. Every argument is checked before the first
stage starts, and before any folder is made. A stage whose cache in
``paths.work_dir`` was made with other arguments stops with the differing
fields: choose another ``paths.work_dir``, or add ``+overwrite=true`` to
replace those caches (only the files the stages wrote are removed). Hydra
makes no folder of its own (``config.yaml``: no ``outputs/``, no saved config,
no log file).
"""

from __future__ import annotations

import sys
import textwrap
import time
from contextlib import closing
from pathlib import Path

import hydra
import matplotlib
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torchrl.record.loggers import Logger

from torchrl_opc._io import safe_torch_load, torch_save_atomic
from torchrl_opc._loggers import check_logger_backend, quiet_torchrl_info, script_logger
from torchrl_opc._results import NEUTRAL_OVERRIDES, choose_results_dir
from torchrl_opc.data import TrajectoryStore
from torchrl_opc.evaluation import (
    CompressionYardstick,
    KeepMeasure,
    latent_grid,
    return_fraction,
    rollout_policies,
    task_returns,
)
from torchrl_opc.pipeline import check_pipeline, compress, curate, initial_autoencoder, optimize

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

NEUTRAL = (*NEUTRAL_OVERRIDES, "logger.", "overwrite")
"""Overrides that keep the default configuration (where files go, how it logs, overwriting)."""


def scale(cfg: DictConfig) -> str:
    """The scale a learning curve was made at, for its caption."""
    cur, comp, opt = cfg.curation, cfg.compression, cfg.optimization
    return (
        f"Made at: seed {cfg.seed}; curation {cur.num_policies} policies, top "
        f"{cur.fraction:.0%} by {cur.score} (stride {cur.stride}); compression "
        f"{comp.loss}, {comp.trajectories_per_policy} trajectories per policy, P = "
        f"{comp.batch_size}, I = {comp.inner_steps}, iterations "
        f"{comp.iterations or 'by coverage'}; PGPE {opt.generations} generations x "
        f"{opt.popsize}, warm start {opt.warm_start_codes} codes."
    )


def plot_curve(cfg: DictConfig, result: dict, dataset_best: float, path: Path) -> None:
    """PGPE's best and mean return per generation against env steps, captioned by its scale."""
    steps = [h["env_steps"] for h in result["history"]]
    fig, ax = plt.subplots(figsize=(6, 4.4))
    ax.plot(steps, [h["fitness_max"] for h in result["history"]], label="best of generation")
    ax.plot(steps, [h["fitness_mean"] for h in result["history"]], label="mean of generation")
    if result["warm_start_returns"] is not None:
        ax.scatter(
            [result["warm_start_steps"]],
            [result["warm_start_returns"].max()],
            c="k",
            label="warm start best",
        )
    ax.axhline(dataset_best, color="0.5", linestyle="--", label="best curated policy")
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"return ({cfg.task})")
    ax.set_title(f"{cfg.env}: warm start + PGPE, latent_dim = {cfg.compression.latent_dim}")
    ax.legend(fontsize=8)
    save_captioned(fig, cfg, path)


def save_captioned(fig: plt.Figure, cfg: DictConfig, path: Path) -> None:
    """Save ``fig`` with the scale it was made at as its caption (and PNG description)."""
    caption = scale(cfg)
    fig.text(0.01, 0.01, textwrap.fill(caption, 115), fontsize=6, va="bottom")
    fig.tight_layout(rect=(0, 0.09, 1, 1))
    fig.savefig(path, dpi=110, metadata={"Description": caption})
    plt.close(fig)


VERDICT_POLICIES = 50
"""Curated policies (a seeded subset) the compression verdict rolls out, 2 episodes each."""
HEALTHY_FRACTION = 0.9
"""A healthy run's best generation reaches this fraction of the best curated policy's return."""
KEEP_TOP = 10
"""The best curated policies of the task whose reconstructions the verdict's keep measure judges."""
MAP_SIZE = 15
"""Cells per coordinate of the latent map (one episode per decoded cell)."""


def compression_verdict(cfg: DictConfig, curated, autoencoder) -> tuple[str, bool]:
    """The rollout yardstick of the trained autoencoder beside the untrained one's, in words.

    The latent space covers the curated behaviors when the reconstructions'
    forward occupancy KL is below half the untrained autoencoder's (the one
    ``compress`` started from). The keep measure says whether it also holds
    the best ones: the best curated policy of the task reconstructed, as a
    fraction of its return, and the best fraction among the top 10. Returns
    the verdict in words and whether the latent space covers the behaviors.
    """
    yardstick = CompressionYardstick.on_subset(
        cfg.env,
        curated.params,
        min(VERDICT_POLICIES, len(curated.params)),
        subset_seed=cfg.seed,
        trajectories_per_policy=2,
        seed=cfg.seed,
    )
    trained = yardstick(autoencoder)
    untrained = yardstick(initial_autoencoder(curated.params, cfg.compression.latent_dim, cfg.seed))
    forward, reference = trained["kl_forward"].item(), untrained["kl_forward"].item()
    covers = forward < 0.5 * reference
    verdict = (
        "the latent space covers the curated behaviors"
        if covers
        else "the latent space covers them poorly (forward KL not below half the untrained "
        "one's): train longer (compression.iterations) or on more trajectories"
    )
    kept = KeepMeasure(
        cfg.env, curated.params, top=KEEP_TOP, trajectories_per_policy=2, seed=cfg.seed
    )(autoencoder)
    return (
        f"rollout yardstick on {len(yardstick.params)} curated policies: forward KL "
        f"{forward:.1f} (untrained {reference:.1f}), reverse KL "
        f"{trained['kl_reverse'].item():.1f} (untrained {untrained['kl_reverse'].item():.1f}), "
        f"{cfg.task} return {trained['return_reconstructed', cfg.task].item():.1f} "
        f"(originals {trained['return_original', cfg.task].item():.1f}): {verdict}; "
        f"the best curated {cfg.task} policy ({kept['best_original', cfg.task].item():.1f}) "
        f"is reconstructed at {kept['keep_best', cfg.task].item():.0%} of its return, the best "
        f"of its top {KEEP_TOP} at {kept['keep_top', cfg.task].item():.0%}",
        covers,
    )


def plot_latent_map(cfg: DictConfig, autoencoder, encoded: torch.Tensor, path: Path) -> None:
    """The latent map: the task's return of the policy decoded at each cell of the box.

    A ``MAP_SIZE x MAP_SIZE`` grid over the min-max box of the encoded curated
    policies (black dots), one episode per cell, as Q2's figures.
    """
    codes, box = latent_grid(encoded, MAP_SIZE)
    with torch.no_grad():
        decoded = autoencoder.decode(codes)
    rollouts = rollout_policies(cfg.env, decoded, trajectories_per_policy=1, seed=cfg.seed)
    returns = task_returns(cfg.env, rollouts)[cfg.task].reshape(MAP_SIZE, MAP_SIZE)
    fig, ax = plt.subplots(figsize=(5.5, 4.8))
    image = ax.imshow(
        returns.T.numpy(),  # rows: the second coordinate
        origin="lower",
        extent=(*box[0].tolist(), *box[1].tolist()),
        aspect="auto",
        cmap="viridis",
    )
    ax.scatter(encoded[:, 0], encoded[:, 1], s=3, c="k", alpha=0.3, linewidths=0)
    ax.set_xlim(*box[0].tolist())
    ax.set_ylim(*box[1].tolist())
    ax.set_xlabel("latent 1")
    ax.set_ylabel("latent 2")
    ax.set_title(f"{cfg.env}: {cfg.task} return of the decoded policies", fontsize=10)
    fig.colorbar(image, ax=ax, label="return")
    save_captioned(fig, cfg, path)


def logger_for(cfg: DictConfig, work_dir: Path, name: str) -> Logger:
    """A TorchRL logger of the configured backend under ``work_dir/logs``.

    Each stage closes its own (``Logger.close``: a wandb run is finished), so
    the next stage's metrics go to a run of their own. wandb (the ``[wandb]``
    extra) is imported only here, when ``logger.backend=wandb``.
    """
    return script_logger(cfg.logger.backend, work_dir / "logs", name)


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Run the three stages; a stale cache's error says how to overwrite it from here.

    Ctrl-C ends the run with one line (exit status 130): every stage resumes
    from its folder when the same command is run again.
    """
    try:
        run(cfg)
    except ValueError as error:
        if "overwrite=True" not in str(error):
            raise
        raise ValueError(f"{error} (with this script: add +overwrite=true)") from None
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: rerun the same command to resume (every stage resumes from "
            f"{cfg.paths.work_dir})",
            file=sys.stderr,
        )
        raise SystemExit(130) from None


def run(cfg: DictConfig) -> None:
    """Curate, compress, warm start + PGPE, printing what each stage did."""
    work_dir = Path(cfg.paths.work_dir)
    overwrite = bool(cfg.get("overwrite", False))
    check_pipeline(  # every cheap check before the first expensive step (and any folder)
        cfg.env,
        cfg.task,
        seed=cfg.seed,
        curation=cfg.curation,
        compression=cfg.compression,
        optimization=cfg.optimization,
        work_dir=work_dir,
    )
    check_logger_backend(cfg.logger.backend)  # e.g. wandb not installed: before the curation
    results_dir = choose_results_dir(  # the committed results/ only at the default config
        HydraConfig.get().overrides.task,
        explicit=cfg.paths.results_dir,
        committed=Path(__file__).parent / "results",
        refresh=cfg.refresh_results,
        elsewhere=work_dir / "results",
        neutral=NEUTRAL,
    )
    if results_dir.exists() and not results_dir.is_dir():
        raise ValueError(
            f"the results folder {str(results_dir)!r} is a file, expected a directory "
            "(set paths.results_dir to another path)."
        )
    results_dir.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    print(f"[1/3 curation] {cfg.curation.num_policies} random policies, {cfg.curation.score} score")
    curated = curate(
        cfg.env, work_dir / "curation", seed=cfg.seed, overwrite=overwrite, **cfg.curation
    )
    store = TrajectoryStore.load(work_dir / "curation" / "trajectories", verify=True)
    returns = store.episode_returns(cfg.task)
    all_returns, kept = returns.mean(-1), returns.mean(-1)[curated.policy_ids]
    print(
        f"[1/3 curation] kept {len(curated.policy_ids)}; {cfg.task} return: "
        f"all {all_returns.mean():.1f} mean / {all_returns.max():.1f} best, "
        f"kept {kept.mean():.1f} / {kept.max():.1f} ({time.perf_counter() - start:.0f} s)"
    )

    start = time.perf_counter()
    print(f"[2/3 compression] {cfg.compression.loss}, latent_dim {cfg.compression.latent_dim}")
    with closing(logger_for(cfg, work_dir, "compression")) as logger:  # one run per stage
        autoencoder, codes = compress(
            cfg.env,
            curated,
            work_dir / "compression",
            logger=logger,
            seed=cfg.seed,
            overwrite=overwrite,
            **cfg.compression,
        )
    box = torch.stack([codes["latent"].min(0).values, codes["latent"].max(0).values], 1)
    print(
        f"[2/3 compression] the curated policies encode into the box "
        f"{[[round(v, 2) for v in row] for row in box.tolist()]} "
        f"({time.perf_counter() - start:.0f} s)"
    )
    verdict, covers = compression_verdict(cfg, curated, autoencoder)
    print(f"[2/3 compression] {verdict}")
    if cfg.compression.latent_dim == 2:
        map_path = results_dir / f"pipeline_{cfg.env}_latent_map.png"
        plot_latent_map(cfg, autoencoder, codes["latent"], map_path)
        print(f"[2/3 compression] latent map ({cfg.task} return): {map_path}")

    start = time.perf_counter()
    print(f"[3/3 optimization] warm start + PGPE on {cfg.task}")
    # a finished run of the same fingerprint returns its saved result without running
    with closing(logger_for(cfg, work_dir, f"pgpe_{cfg.task}")) as logger:
        result = optimize(
            cfg.env,
            cfg.task,
            autoencoder,
            codes["latent"],
            logger=logger,
            save_trainer_file=work_dir / f"pgpe_{cfg.task}" / "trainer",
            seed=cfg.seed,
            overwrite=overwrite,
            **cfg.optimization,
        )
    result_file = work_dir / f"pgpe_{cfg.task}" / "result.pt"  # a copy for the user
    torch_save_atomic(result_file, result)
    result = safe_torch_load(result_file, "pipeline result")  # plain containers only
    history = result["history"]
    if result["warm_start_returns"] is not None:
        print(
            f"[3/3 optimization] warm start: best of {len(result['warm_start_returns'])} codes "
            f"{result['warm_start_returns'].max():.1f}"
        )
    best = max(h["fitness_max"] for h in history)
    print(
        f"[3/3 optimization] {len(history)} generations, {history[-1]['env_steps']} env "
        f"steps: last generation mean {history[-1]['fitness_mean']:.1f}, best ever "
        f"{best:.1f} (best curated policy {kept.max():.1f}) ({time.perf_counter() - start:.0f} s)"
    )
    path = results_dir / f"pipeline_{cfg.env}_{cfg.task}.png"
    plot_curve(cfg, result, kept.max().item(), path)
    print(f"[3/3 optimization] learning curve: {path}")
    reached = return_fraction(torch.tensor(best), kept.max()).item()
    print(
        f"[summary] curation kept {len(curated.policy_ids)} of {cfg.curation.num_policies} "
        f"(best {cfg.task} {kept.max():.1f}); compression: "
        f"{'covers' if covers else 'does not cover'} them; optimization: best generation "
        f"{best:.1f}, {reached:.0%} of the best curated policy"
    )
    print(f"[summary] figures in {results_dir}")
    problems = [
        "the latent space does not cover the curated behaviors" * (not covers),
        f"the search stayed below {HEALTHY_FRACTION:.0%} of the best curated policy"
        * (reached < HEALTHY_FRACTION),
    ]
    problems = [problem for problem in problems if problem]
    print("[summary] healthy: " + ("no: " + "; ".join(problems) if problems else "yes"))


if __name__ == "__main__":
    quiet_torchrl_info()  # TorchRL INFO lines off the output (RL_LOGGING_LEVEL overrides)
    main()
