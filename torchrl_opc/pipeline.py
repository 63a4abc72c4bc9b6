"""The three stages of OPC end to end, each resumable from its work folder.

* :func:`curate`: random policies, one reward-free trajectory each, a score, the
  top fraction (Sec. 4 item 1);
* :func:`compress`: trajectories of the curated policies and an autoencoder
  trained by Alg. 1 (Sec. 4 item 2);
* :func:`optimize`: latent warm start and PGPE on a task (Sec. 4 item 3);
* :func:`check_pipeline`: the cheap checks of all three, before any of them runs.

The sota driver ``sota-implementations/pipeline/`` (the README's main command)
calls them in turn; each takes plain arguments, so a script of one's own can
call any of them.

**Caches are never stale.** Every stage checks its arguments before any
expensive work, then writes a *fingerprint* beside what it caches: a JSON file
of the arguments that determine its output and of the digests of its inputs
(the population, the curated dataset's parameters, the decoder's weights, the
codes). A later call reuses (or resumes) the cache only if its fingerprint is
the same; otherwise it raises a ``ValueError`` listing every differing field
(found and requested). ``overwrite=True`` replaces such a cache instead,
removing only the files the stage itself wrote (a directory also holding a
file of the user's is refused, and nothing is removed).

Where each stage keeps them:

* :func:`curate`: ``work_dir/curated_{score}.fingerprint.json`` beside the
  dataset ``curated_{score}/`` and the trajectory store ``trajectories/`` (a
  store of another population, replaced with ``overwrite=True``, takes the
  datasets curated from it along);
* :func:`compress`: ``work_dir/compression.fingerprint.json`` beside
  ``trajectories/`` and ``checkpoint.pt`` (whose own fingerprint
  :class:`~torchrl_opc.trainers.CompressionTrainer` checks too);
* :func:`optimize` (with ``save_trainer_file``):
  ``{save_trainer_file}.fingerprint.json`` beside the trainer checkpoint and
  the finished run's result ``{save_trainer_file}.result.pt``.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.record.loggers import Logger
from torchrl.trainers import TrainerHookBase

from torchrl_opc import stage_cache
from torchrl_opc._checks import (
    MAX_SEED,
    check_bool,
    check_finite_float,
    check_memory_request,
    check_positive_int,
    check_seed,
    is_count,
)
from torchrl_opc._io import (
    DirectoryLock,
    damaged_error,
    is_checked_record,
    load_checked,
    module_digest,
    save_checked,
    tensor_digest,
)
from torchrl_opc._seeding import init_linear_layers_
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import (
    DEFAULT_NUM_NEIGHBORS,
    DEFAULT_REFERENCE_SIZE,
    CuratedDataset,
    action_novelty,
    occupancy_uniqueness,
    sample_states,
    select_top,
)
from torchrl_opc.data import DistinctPrioritizedSampler, policy_dataset, trajectory_store
from torchrl_opc.envs import ENV_CLASSES, check_env_name, check_task, make_env
from torchrl_opc.evaluation import CompressionYardstick
from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicyPopulation, PolicySpec
from torchrl_opc.modules.autoencoder import HIDDEN_SIZES
from torchrl_opc.objectives import (
    ACTION_STD_CHOICES,
    DEFAULT_BANDWIDTH,
    ActionKLLoss,
    OccupancyKLLoss,
)
from torchrl_opc.optim import PGPE
from torchrl_opc.trainers import (
    CompressionTrainer,
    PGPETrainer,
    latent_warm_start,
)
from torchrl_opc.trainers.compression import CHECKPOINT_FORMAT as COMPRESSION_CHECKPOINT

__all__ = [
    "check_pipeline",
    "compress",
    "compression_loss",
    "curate",
    "initial_autoencoder",
    "optimize",
    "train_autoencoder",
]

RESULT_FORMAT, RESULT_VERSION = "torchrl_opc.PGPEResult", 1
"""The record :func:`optimize` saves its result in (size and SHA-256 checked on read)."""

SCORES = ("OPC", "APC")
LOSSES = ("occupancy_kl", "action_kl")


def _is_result(path: Path) -> bool:
    """Whether ``path`` is a saved :func:`optimize` result (checked, or of an older version)."""
    return is_checked_record(path, RESULT_FORMAT) or stage_cache.loads_as(path, {"history"})


# ---------------------------------------------------------------- cheap argument checks


def _curate_arguments(
    env_name: str,
    *,
    num_policies: int = 50_000,
    fraction: float = 0.05,
    score: str = "OPC",
    stride: int = 1,
    k: int = DEFAULT_NUM_NEIGHBORS,
    seed: int = 0,
    **score_options: Any,
) -> dict[str, Any]:
    """Check :func:`curate`'s arguments; return those that determine its output."""
    check_env_name(env_name)
    check_positive_int("num_policies", num_policies)
    num_params = PolicySpec.for_env(env_name).num_params
    check_memory_request(
        "num_policies", num_policies, 4 * num_params * num_policies, "the population's parameters"
    )
    fraction = check_finite_float("fraction", fraction)
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}.")
    if score not in SCORES:
        raise ValueError(f"score must be 'OPC' or 'APC', got {score!r}.")
    check_positive_int("stride", stride)
    check_positive_int("k", k)
    arguments = {
        "env_name": env_name,
        "num_policies": num_policies,
        "fraction": fraction,
        "score": score,
        "seed": check_seed("seed", seed),
    }
    if score == "OPC":  # the APC score does not use the stride
        arguments["stride"] = stride
    else:  # nor the OPC score k
        if k >= num_policies:
            raise ValueError(
                f"k must be smaller than num_policies (k: the APC score's nearest neighbors "
                f"among the policies), got k={k} and num_policies={num_policies}: pass a "
                "smaller k or more policies."
            )
        if k != DEFAULT_NUM_NEIGHBORS:  # recorded only when set: older fingerprints still match
            arguments["k"] = k
    every = SCORE_OPTIONS["OPC"] | SCORE_OPTIONS["APC"]
    for name, value in score_options.items():
        if name not in every:
            raise TypeError(f"curate() got an unexpected keyword argument {name!r}.")
        default, choices = every[name]
        if choices is None:
            check_positive_int(name, value)
        elif value not in choices:
            raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}.")
        if name in SCORE_OPTIONS[score] and value != default:  # recorded when set, own score
            arguments[name] = value
    return arguments


SCORE_OPTIONS = {
    "OPC": {
        "num_components": (3, None),
        "covariance_type": ("full", ("full", "diag")),
        "mixture_backend": ("torch", ("torch", "sklearn")),
        "reference": (DEFAULT_REFERENCE_SIZE, None),
        "num_particles": (128, None),
    },
    "APC": {"num_states": (100, None)},
}
"""Each score's options of :func:`curate` beyond ``stride`` / ``k``: (default, choices or None
for a positive int)."""


def _compress_arguments(
    env_name: str,
    *,
    loss: str = "occupancy_kl",
    latent_dim: int = 2,
    trajectories_per_policy: int = 20,
    batch_size: int = 5,
    inner_steps: int = 5,
    k: int = 30,
    action_std: str = "fixed",
    bandwidth: float = DEFAULT_BANDWIDTH,
    particle_stride: int = 1,
    likelihood_stride: int = 1,
    self_normalized: bool = False,
    length_normalized: bool = True,
    lr: float = 1e-3,
    iterations: int | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Check :func:`compress`'s arguments; return those that determine its output."""
    spec = PolicySpec.for_env(check_env_name(env_name))
    if loss not in LOSSES:
        raise ValueError(f"loss must be 'occupancy_kl' or 'action_kl', got {loss!r}.")
    check_positive_int("latent_dim", latent_dim)
    if latent_dim > spec.num_params:
        raise ValueError(
            f"latent_dim must be at most the {spec.num_params} parameters of a {env_name} "
            f"policy, got {latent_dim}."
        )
    arguments = {
        "env_name": env_name,
        "loss": loss,
        "latent_dim": latent_dim,
        "trajectories_per_policy": check_positive_int(
            "trajectories_per_policy", trajectories_per_policy
        ),
        "batch_size": check_positive_int("batch_size", batch_size),
        "inner_steps": check_positive_int("inner_steps", inner_steps),
        "lr": check_finite_float("lr", lr, positive=True),
        "iterations": None if iterations is None else check_positive_int("iterations", iterations),
        "seed": check_seed("seed", seed),
        "particle_stride": check_positive_int("particle_stride", particle_stride),
    }
    check_positive_int("k", k)
    most = (
        batch_size
        * trajectories_per_policy
        * -(-ENV_CLASSES[env_name].MAX_STEPS // particle_stride)
    )
    if loss == "occupancy_kl" and k > most:
        raise ValueError(
            f"k must not exceed the particles of a mini-batch, at most {most:,} here (batch_size "
            f"{batch_size} x trajectories_per_policy {trajectories_per_policy} x "
            f"{ENV_CLASSES[env_name].MAX_STEPS} steps / particle_stride {particle_stride}), "
            f"got {k}."
        )
    if action_std not in ACTION_STD_CHOICES:
        raise ValueError(
            f"action_std must be one of {list(ACTION_STD_CHOICES)}, got {action_std!r}."
        )
    bandwidth = check_finite_float("bandwidth", bandwidth, positive=True)
    check_bool("self_normalized", self_normalized)
    check_bool("length_normalized", length_normalized)
    check_positive_int("likelihood_stride", likelihood_stride)
    if loss == "occupancy_kl":  # the action loss does not use them
        arguments.update(
            k=k,
            action_std=action_std,
            bandwidth=bandwidth,
            self_normalized=self_normalized,
            length_normalized=length_normalized,
        )
        if likelihood_stride != 1:  # recorded only when set: older fingerprints still match
            arguments["likelihood_stride"] = likelihood_stride
    return arguments


def _check_device(device: torch.device | str | None) -> None:
    """Refuse, before any work, a ``device`` torch does not know or this machine lacks."""
    if device is None:
        return
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(f"device must be a torch device, got {device!r} ({error}).") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(device)!r} was asked for, and this machine has no CUDA.")


def _optimize_arguments(
    env_name: str,
    task: str,
    dim: int,
    *,
    generations: int = 50,
    popsize: int = 8,
    warm_start_codes: int | None = 40,
    stdev_init: float = 0.1,
    center_lr: float = 0.01,
    stdev_lr: float = 0.05,
    lr_decay: float = 1.0,
    seed: int = 0,
) -> dict[str, Any]:
    """Check :func:`optimize`'s arguments; return those that determine its output."""
    check_task(check_env_name(env_name), task)
    if task is None:
        raise ValueError(
            f"task must be a task of env {env_name!r} (PGPE needs a reward), got None."
        )
    seed = check_seed("seed", seed)
    if seed + check_positive_int("generations", generations) > MAX_SEED:
        raise ValueError(
            f"seed + generations must be <= 2**63 - 1, got seed={seed} and "
            f"generations={generations}."
        )
    if warm_start_codes is not None and (
        isinstance(warm_start_codes, bool)
        or not isinstance(warm_start_codes, int)
        or warm_start_codes < 0
    ):
        raise ValueError(f"warm_start_codes must be None or an int >= 0, got {warm_start_codes!r}.")
    # each evaluated code is decoded into a policy and rolled out: refuse what cannot fit first
    per_code = 4 * (PolicySpec.for_env(env_name).num_params + ENV_CLASSES[env_name].MAX_STEPS)
    what = "the decoded policies and their episodes' rewards (float32 [n, num_params + max_steps])"
    for name, value in (("warm_start_codes", warm_start_codes or 0), ("popsize", popsize)):
        if isinstance(value, int) and not isinstance(value, bool):
            check_memory_request(name, value, per_code * value, what)
    # PGPE's own checks of the hyperparameters, on a throwaway instance (cheap)
    PGPE(
        dim,
        popsize,
        stdev_init=stdev_init,
        center_lr=center_lr,
        stdev_lr=stdev_lr,
        lr_decay=lr_decay,
        seed=seed,
    )
    return {
        "env_name": env_name,
        "task": task,
        "generations": generations,
        "popsize": popsize,
        "warm_start_codes": warm_start_codes or None,
        "stdev_init": float(stdev_init),
        "center_lr": float(center_lr),
        "stdev_lr": float(stdev_lr),
        "lr_decay": float(lr_decay),
        "seed": seed,
    }


def check_pipeline(
    env_name: str,
    task: str,
    *,
    seed: int = 0,
    curation: Mapping[str, Any] | None = None,
    compression: Mapping[str, Any] | None = None,
    optimization: Mapping[str, Any] | None = None,
    work_dir: str | Path | None = None,
) -> None:
    """Run the cheap checks of all three stages at once, before any expensive work.

    A driver calls this first, so that a bad task or loss name is reported in
    a second, not after the collection of the first stage.

    Args:
        env_name: the env.
        task: the task of :func:`optimize`.
        seed: the seed every stage gets.
        curation: keyword arguments of :func:`curate` (its checked ones, and
            ``progress`` / ``overwrite`` / ``verify_store``, which are ignored here).
        compression: keyword arguments of :func:`compress` (likewise;
            ``logger`` is ignored).
        optimization: keyword arguments of :func:`optimize` (likewise).
        work_dir: the driver's work directory (must not be a file).

    Raises:
        ValueError: naming the first bad argument.
    """
    ignored = {
        "progress",
        "overwrite",
        "verify_store",
        "logger",
        "save_trainer_file",
        "yardstick_interval",
    }

    def kwargs(values: Mapping[str, Any] | None) -> dict[str, Any]:
        return {k: v for k, v in dict(values or {}).items() if k not in ignored}

    check_task(check_env_name(env_name), task)
    _curate_arguments(env_name, seed=seed, **kwargs(curation))
    latent_dim = _compress_arguments(env_name, seed=seed, **kwargs(compression))["latent_dim"]
    _optimize_arguments(env_name, task, latent_dim, seed=seed, **kwargs(optimization))
    if work_dir is not None:
        stage_cache.work_dir_path(work_dir)


# ---------------------------------------------------------------- the stages


def curate(
    env_name: str,
    work_dir: str | Path,
    *,
    num_policies: int = 50_000,
    fraction: float = 0.05,
    score: Literal["OPC", "APC"] = "OPC",
    stride: int = 1,
    k: int = DEFAULT_NUM_NEIGHBORS,
    num_components: int = 3,
    covariance_type: str = "full",
    mixture_backend: str = "torch",
    reference: int = DEFAULT_REFERENCE_SIZE,
    num_particles: int = 128,
    num_states: int = 100,
    seed: int = 0,
    progress: bool = True,
    overwrite: bool = False,
    verify_store: bool = True,
    backend: str = "local",
    backend_options: dict | None = None,
) -> CuratedDataset:
    """Stage 1: the top ``fraction`` of ``num_policies`` random policies by ``score``.

    The arguments are checked first. The fingerprint
    ``work_dir/curated_{score}.fingerprint.json`` records the arguments and
    the collection (its population's SHA-1); a finished dataset of the same
    fingerprint is loaded instead of recomputed, an interrupted collection of
    it resumes.

    Args:
        env_name: the env.
        work_dir: the trajectory store and the curated dataset go here.
        num_policies: random policies drawn (paper: 50,000).
        fraction: the kept fraction (paper: 5 %).
        score: ``"OPC"`` (:func:`~torchrl_opc.curation.occupancy_uniqueness`) or
            ``"APC"`` (:func:`~torchrl_opc.curation.action_novelty`).
        stride: temporal downsampling of the states the OPC score fits.
        k: nearest neighbors of the APC score (``k_n``, default
            :data:`~torchrl_opc.curation.DEFAULT_NUM_NEIGHBORS`), smaller than
            ``num_policies``; the OPC score does not use it.
        num_components: the OPC score's mixture components per policy (App. B).
        covariance_type: the OPC mixtures' covariances, ``"full"`` or ``"diag"``.
        mixture_backend: who fits the OPC mixtures, ``"torch"`` or ``"sklearn"``
            (:func:`~torchrl_opc.curation.fit_gmm`).
        reference: the OPC score's reference subset of policies (App. B.3).
        num_particles: the OPC score's Monte Carlo particles per KL.
        num_states: the APC score's shared states.
        seed: seed of the population, the collection and the score (an int,
            or a NumPy integer: it is used as the int it is).
        progress: progress bars on a terminal, else a plain progress line every 30 s.
        overwrite: replace a dataset (and a trajectory store) of other
            arguments in ``work_dir`` instead of raising; a store of another
            population takes along the datasets curated from it. Only files
            this stage wrote are removed.
        verify_store: check the SHA-256 of every chunk of the trajectory store
            before scoring it (once per process and store; 1.6 s for the
            paper-scale mountain_car store of 1.5 GB). ``False`` for a caller
            who verifies otherwise.
        backend: ``"local"`` or ``"ray"``: the collection's chunks and the OPC
            score's mixture fits run as Ray tasks (the same dataset, bit for bit).
        backend_options: the Ray options of
            :class:`~torchrl_opc.collectors.PolicyPopulationCollector`.

    Returns:
        The curated dataset.

    Raises:
        ValueError: on a bad argument (before any work), or if ``work_dir``
            holds a dataset or a store of other arguments (listing the
            differing fields) and ``overwrite`` is false.
    """
    arguments = _curate_arguments(
        env_name,
        num_policies=num_policies,
        fraction=fraction,
        score=score,
        stride=stride,
        k=k,
        seed=seed,
        num_components=num_components,
        covariance_type=covariance_type,
        mixture_backend=mixture_backend,
        reference=reference,
        num_particles=num_particles,
        num_states=num_states,
    )
    seed = arguments["seed"]  # the checked int (a NumPy integer is not a torch seed)
    check_bool("verify_store", verify_store)
    work_dir = stage_cache.work_dir_path(work_dir)
    stage_cache.check_own_work_dir(work_dir, "curate")
    work_dir.mkdir(parents=True, exist_ok=True)
    with DirectoryLock(work_dir, "curating", stage_cache.STAGE_LOCK):  # one writer per stage folder
        path = work_dir / f"curated_{score}"
        fingerprint_file = work_dir / f"curated_{score}.fingerprint.json"
        population = PolicyPopulation.uniform(
            PolicySpec.for_env(env_name),
            num_policies,
            generator=torch.Generator().manual_seed(seed),
        )
        collector = PolicyPopulationCollector(
            env_name,
            population,
            storage_dir=work_dir / "trajectories",
            seed=seed,
            progress=progress,
            verify=verify_store,
            backend=backend,
            backend_options=backend_options,
        )
        expected = {
            "stage": "curate",
            "version": stage_cache.FINGERPRINT_VERSION,
            **arguments,
            "trajectories": collector.expected_meta(),
        }
        problem = stage_cache.fingerprint_problem(fingerprint_file, expected, path.exists())
        store_diff = stage_cache.store_differences(collector)
        if not overwrite:
            if problem is not None:
                raise stage_cache.stale_error(
                    f"the curated {score} dataset in {str(work_dir)!r}", problem
                )
            if store_diff:
                raise stage_cache.stale_error(
                    f"the trajectory store {str(collector.storage_dir)!r}",
                    stage_cache.store_problem(store_diff)
                    + "; overwrite=True also removes the datasets curated from it",
                )
        removals = []
        if problem is not None or store_diff:
            scores = SCORES if store_diff else (score,)  # a replaced store takes its datasets
            for name in scores:
                if (work_dir / f"curated_{name}").exists():
                    removals.append(stage_cache.dataset_removal(work_dir / f"curated_{name}"))
                own = work_dir / f"curated_{name}.fingerprint.json"
                if own.exists() or own.is_symlink():
                    removals.append(
                        stage_cache.file_removal(
                            own, "a stage fingerprint", stage_cache.is_fingerprint
                        )
                    )
            if store_diff:
                removals.append(stage_cache.store_removal(collector.storage_dir))
        for remove in removals:  # every removal was checked before the first runs
            remove()
        if problem is None and not store_diff and CuratedDataset.is_saved(path):
            return CuratedDataset.load(path)  # else none, or a save cut before its commit
        stage_cache.write_fingerprint(fingerprint_file, expected)
        store = collector.collect()  # verified with verify_store
        if score == "OPC":
            scores = occupancy_uniqueness(
                store,
                num_components=num_components,
                covariance_type=covariance_type,
                backend=mixture_backend,
                reference=reference,
                num_particles=num_particles,
                stride=stride,
                seed=seed,
                executor=backend,
                executor_options=backend_options,
                progress=progress,
            )["score"]
        else:
            states = sample_states(store.trajectories(["observation"]), num_states, seed=seed)
            scores = action_novelty(population, states, k=k)
        curated = CuratedDataset.from_scores(
            population, scores, select_top(scores, fraction), score
        )
        curated.save(path)
        return curated


def initial_autoencoder(
    params: torch.Tensor,
    latent_dim: int,
    seed: int,
    hidden_sizes: tuple[int, ...] = HIDDEN_SIZES,
) -> PolicyAutoencoder:
    """The autoencoder :func:`compress` starts from: standardized on ``params``, seeded weights.

    What a trained one is judged against (the untrained reference of the yardstick).

    Args:
        params: ``[D, num_params]`` the dataset's parameters (the standardization's).
        latent_dim: the latent size.
        seed: seed of the weights (drawn from their own generator).
        hidden_sizes: :class:`~torchrl_opc.modules.PolicyAutoencoder`'s (App. E's by default).

    Examples:
        >>> import torch
        >>> from torchrl_opc.pipeline import initial_autoencoder
        >>> params = torch.randn(10, 1218, generator=torch.Generator().manual_seed(0))
        >>> a, b = initial_autoencoder(params, 2, 0), initial_autoencoder(params, 2, 0)
        >>> torch.equal(a(params), b(params))
        True
    """
    with torch.random.fork_rng(devices=[]):  # building draws weights: not from the caller's RNG
        autoencoder = PolicyAutoencoder.from_dataset(
            params, latent_dim=latent_dim, hidden_sizes=hidden_sizes
        )
    return init_linear_layers_(autoencoder, torch.Generator().manual_seed(seed))


def train_autoencoder(
    env_name: str,
    params: torch.Tensor,
    store: trajectory_store.TrajectoryStore,
    checkpoint: str | Path,
    *,
    loss: Literal["occupancy_kl", "action_kl"] = "occupancy_kl",
    latent_dim: int = 2,
    batch_size: int = 5,
    inner_steps: int = 5,
    k: int = 30,
    action_std: str = "fixed",
    bandwidth: float = DEFAULT_BANDWIDTH,
    particle_stride: int = 1,
    likelihood_stride: int = 1,
    self_normalized: bool = False,
    length_normalized: bool = True,
    per_policy_weight: float = 0.0,
    priority_alpha: float = 0.0,
    priority_beta: float = 1.0,
    hidden_sizes: tuple[int, ...] = HIDDEN_SIZES,
    lr: float = 1e-3,
    iterations: int | None = None,
    logger: Logger | None = None,
    yardstick_interval: int | None = None,
    seed: int = 0,
    progress: bool = True,
    device: torch.device | str | None = None,
) -> PolicyAutoencoder:
    """Alg. 1 on stored trajectories of ``params``: the training step of :func:`compress`.

    For many autoencoders on one stored dataset (seeds, latent sizes, losses),
    each trained from :func:`initial_autoencoder` with ``seed`` (its weights)
    and drawing its mini-batches from the trainer's own generator seeded with
    ``seed``; it resumes from ``checkpoint`` (a finished training is loaded,
    not rerun). The arguments are :func:`compress`'s; ``per_policy_weight`` is
    :class:`OccupancyKLLoss`'s (0: the paper's mixture-only loss); with
    ``priority_alpha > 0`` mini-batches are drawn by priority
    (:class:`~torchrl_opc.data.DistinctPrioritizedSampler` with these
    ``alpha`` and ``beta``; 0: uniform, Alg. 1); ``hidden_sizes`` are the
    autoencoder's (App. E's by default); ``device`` is where it trains
    (:class:`~torchrl_opc.trainers.CompressionTrainer`'s).

    Returns:
        The trained autoencoder, on the CPU.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_opc.collectors import PolicyPopulationCollector
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> from torchrl_opc.pipeline import train_autoencoder
        >>> spec = PolicySpec.for_env("mountain_car")
        >>> gen = torch.Generator().manual_seed(0)
        >>> population = PolicyPopulation.uniform(spec, 6, generator=gen)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     store = PolicyPopulationCollector(
        ...         "mountain_car", population, trajectories_per_policy=2,
        ...         storage_dir=Path(tmp) / "store", progress=False).collect()
        ...     ae = train_autoencoder("mountain_car", population.params, store,
        ...         Path(tmp) / "checkpoint.pt", loss="action_kl", batch_size=3,
        ...         iterations=2, progress=False)
        >>> ae.latent_dim
        2
    """
    autoencoder = initial_autoencoder(params, latent_dim, seed, hidden_sizes)
    sampler = (
        DistinctPrioritizedSampler(len(params), priority_alpha, priority_beta)
        if priority_alpha != 0
        else None
    )
    CompressionTrainer(
        compression_loss(
            loss,
            autoencoder,
            PolicySpec.for_env(env_name),
            k=k,
            action_std=action_std,
            bandwidth=bandwidth,
            particle_stride=particle_stride,
            self_normalized=self_normalized,
            length_normalized=length_normalized,
            likelihood_stride=likelihood_stride,
            per_policy_weight=per_policy_weight,
        ),
        policy_dataset(params, store),
        lr=lr,
        batch_size=batch_size,
        inner_steps=inner_steps,
        iterations=iterations,
        logger=logger,
        checkpoint_path=Path(checkpoint),
        seed=seed,
        progress=progress,
        device=device,
        sampler=sampler,
        **_yardstick_kwargs(env_name, params, yardstick_interval, seed),
    ).train()
    return autoencoder.cpu()


def compression_loss(
    name: Literal["occupancy_kl", "action_kl"],
    autoencoder: PolicyAutoencoder,
    spec: PolicySpec,
    **occupancy_kwargs,
) -> OccupancyKLLoss | ActionKLLoss:
    """The compression loss called ``name``: OPC's occupancy KL or APC's action KL.

    Args:
        name: ``"occupancy_kl"`` or ``"action_kl"``.
        autoencoder: the autoencoder the loss trains.
        spec: the policy architecture.
        **occupancy_kwargs: keyword arguments of :class:`OccupancyKLLoss`
            (``k``, ``action_std``, ``bandwidth``, ``particle_stride``,
            ``likelihood_stride``, ``self_normalized``, ``length_normalized``,
            ``per_policy_weight``); the
            action loss takes ``particle_stride`` (the states it compares at) and
            ignores the others.
    """
    if name == "occupancy_kl":
        return OccupancyKLLoss(autoencoder, spec, **occupancy_kwargs)
    if name == "action_kl":
        return ActionKLLoss(
            autoencoder, spec, particle_stride=occupancy_kwargs.get("particle_stride", 1)
        )
    raise ValueError(f"loss must be 'occupancy_kl' or 'action_kl', got {name!r}.")


def compress(
    env_name: str,
    curated: CuratedDataset,
    work_dir: str | Path,
    *,
    loss: Literal["occupancy_kl", "action_kl"] = "occupancy_kl",
    latent_dim: int = 2,
    trajectories_per_policy: int = 20,
    batch_size: int = 5,
    inner_steps: int = 5,
    k: int = 30,
    action_std: str = "fixed",
    bandwidth: float = DEFAULT_BANDWIDTH,
    particle_stride: int = 1,
    likelihood_stride: int = 1,
    self_normalized: bool = False,
    length_normalized: bool = True,
    lr: float = 1e-3,
    iterations: int | None = None,
    logger: Logger | None = None,
    yardstick_interval: int | None = None,
    seed: int = 0,
    progress: bool = True,
    overwrite: bool = False,
    verify_store: bool = True,
    device: torch.device | str | None = None,
) -> tuple[PolicyAutoencoder, TensorDict]:
    """Stage 2: collect trajectories of the curated policies and train an autoencoder (Alg. 1).

    The arguments are checked first. The fingerprint
    ``work_dir/compression.fingerprint.json`` records them and the curated
    dataset (name, size, SHA-256 of its parameters); with the same
    fingerprint, the collection and the training resume from ``work_dir`` (a
    finished training is loaded, not rerun). The autoencoder's initial weights
    are drawn from a generator seeded with ``seed`` (PyTorch's default
    initialization), its mini-batches from the trainer's own: torch's global
    RNG is neither seeded nor drawn from, and the same seed gives the same
    weights.

    Args:
        env_name: the env.
        curated: the dataset of :func:`curate`.
        work_dir: trajectory store and checkpoint (training resumes from it).
        loss: ``"occupancy_kl"`` (OPC) or ``"action_kl"`` (APC).
        latent_dim: the size of the latent codes.
        trajectories_per_policy: paper: 20. Every step is stored: the
            trajectory likelihoods of the occupancy loss sum over all of them.
        batch_size: policies per mini-batch, ``P`` in Alg. 1 (paper: 5).
        inner_steps: ``I``.
        k: neighbors of the estimator (paper: 30).
        action_std: the likelihood of :class:`OccupancyKLLoss`.
        bandwidth: its kernel std with ``action_std="fixed"``.
        self_normalized: its importance weights self-normalized (eq. 1) or not.
        length_normalized: its trajectory likelihoods tempered to the batch's
            mean length (see :class:`OccupancyKLLoss`).
        likelihood_stride: its likelihoods scored at every
            ``likelihood_stride``-th valid step (see :class:`OccupancyKLLoss`).
        yardstick_interval: log the rollout yardstick
            (:class:`~torchrl_opc.evaluation.CompressionYardstick`, 50 dataset
            policies x 2 episodes) every that many iterations; ``None``: never.
        particle_stride: every ``particle_stride``-th valid state is a particle (the
            occupancy loss) or a compared state (the action loss).
        lr: Adam learning rate.
        iterations: ``None`` for the coverage rule.
        logger: a TorchRL logger.
        seed: seed of the collection, the initialization and the batches.
        progress: progress bars on a terminal, else a plain progress line every 30 s.
        overwrite: replace a checkpoint (and a trajectory store) of other
            arguments in ``work_dir`` instead of raising; only files this
            stage wrote are removed.
        verify_store: check the SHA-256 of every chunk of the trajectory store
            before training on it (once per process and store). ``False`` for a
            caller who verifies otherwise.
        device: where the autoencoder trains (the envs and the store stay on
            the CPU; tested on the CPU only). It is not part of the fingerprint.

    Returns:
        The trained autoencoder (on the CPU) and the ``[D, latent_dim]`` codes of the dataset (under
        ``"latent"``, with the policies' ``"params"``).

    Raises:
        ValueError: on a bad argument (before any work), or if ``work_dir``
            holds a compression of other arguments (listing the differing
            fields) and ``overwrite`` is false.
    """
    arguments = _compress_arguments(
        env_name,
        loss=loss,
        latent_dim=latent_dim,
        trajectories_per_policy=trajectories_per_policy,
        batch_size=batch_size,
        inner_steps=inner_steps,
        k=k,
        action_std=action_std,
        bandwidth=bandwidth,
        particle_stride=particle_stride,
        likelihood_stride=likelihood_stride,
        self_normalized=self_normalized,
        length_normalized=length_normalized,
        lr=lr,
        iterations=iterations,
        seed=seed,
    )
    seed = arguments["seed"]  # the checked int (a NumPy integer is not a torch seed)
    spec = PolicySpec.for_env(env_name)
    _check_device(device)
    if not isinstance(curated, CuratedDataset):
        raise TypeError(f"curated must be a CuratedDataset, got {type(curated).__name__}.")
    if curated.params.ndim != 2 or curated.params.shape[1] != spec.num_params:
        raise ValueError(
            f"curated holds policies of {list(curated.params.shape[1:])} parameters, but a "
            f"{env_name} policy has {spec.num_params}: it was curated on another env."
        )
    if batch_size > len(curated.params):
        raise ValueError(
            f"batch_size must not exceed the curated dataset's {len(curated.params)} policies, "
            f"got {batch_size}."
        )
    check_bool("verify_store", verify_store)
    work_dir = stage_cache.work_dir_path(work_dir)
    stage_cache.check_own_work_dir(work_dir, "compress")
    work_dir.mkdir(parents=True, exist_ok=True)
    with DirectoryLock(
        work_dir, "compressing", stage_cache.STAGE_LOCK
    ):  # one writer per stage folder
        checkpoint = work_dir / "checkpoint.pt"
        fingerprint_file = work_dir / "compression.fingerprint.json"
        collector = PolicyPopulationCollector(
            env_name,
            curated.population(spec),
            trajectories_per_policy=trajectories_per_policy,
            storage_dir=work_dir / "trajectories",
            seed=seed,
            progress=progress,
            verify=verify_store,
        )
        expected = {
            "stage": "compress",
            "version": stage_cache.FINGERPRINT_VERSION,
            **arguments,
            "curated": {
                "name": curated.name,
                "size": len(curated.params),
                "params_sha256": tensor_digest(curated.params.to(torch.float32)),
            },
            "trajectories": collector.expected_meta(),
        }
        has_outputs = checkpoint.exists() or collector.storage_dir.exists()
        problem = stage_cache.fingerprint_problem(fingerprint_file, expected, has_outputs)
        store_diff = stage_cache.store_differences(collector)
        if not overwrite:
            if problem is not None:
                raise stage_cache.stale_error(f"the compression in {str(work_dir)!r}", problem)
            if store_diff:
                raise stage_cache.stale_error(
                    f"the trajectory store {str(collector.storage_dir)!r}",
                    stage_cache.store_problem(store_diff),
                )
        if problem is not None or store_diff:
            removals = []
            if checkpoint.exists() or checkpoint.is_symlink():
                removals.append(
                    stage_cache.file_removal(
                        checkpoint,
                        "a CompressionTrainer checkpoint",
                        lambda p: (
                            is_checked_record(p, COMPRESSION_CHECKPOINT)
                            or stage_cache.loads_as(p, {"loss_module", "optimizer", "generator"})
                        ),  # unchecked
                    )
                )
            if fingerprint_file.exists() or fingerprint_file.is_symlink():
                removals.append(
                    stage_cache.file_removal(
                        fingerprint_file, "a stage fingerprint", stage_cache.is_fingerprint
                    )
                )
            if store_diff:
                removals.append(stage_cache.store_removal(collector.storage_dir))
            for remove in removals:  # every removal was checked before the first runs
                remove()
        stage_cache.write_fingerprint(fingerprint_file, expected)
        store = collector.collect()  # verified with verify_store
        autoencoder = train_autoencoder(
            env_name,
            curated.params,
            store,
            checkpoint,
            loss=loss,
            latent_dim=latent_dim,
            batch_size=batch_size,
            inner_steps=inner_steps,
            k=k,
            action_std=action_std,
            bandwidth=bandwidth,
            particle_stride=particle_stride,
            likelihood_stride=likelihood_stride,
            self_normalized=self_normalized,
            length_normalized=length_normalized,
            lr=lr,
            iterations=iterations,
            seed=seed,
            logger=logger,
            progress=progress,
            yardstick_interval=yardstick_interval,
            device=device,
        )
        with torch.no_grad():
            latent = autoencoder.encode(curated.params)
        return autoencoder, TensorDict(
            params=curated.params, latent=latent, batch_size=[len(latent)]
        )


def _yardstick_kwargs(
    env_name: str, params: torch.Tensor, interval: int | None, seed: int
) -> dict[str, Any]:
    """The trainer's rollout yardstick: 50 seeded dataset policies, 2 episodes each."""
    if interval is None:
        return {}
    yardstick = CompressionYardstick.on_subset(
        env_name, params, 50, subset_seed=seed, trajectories_per_policy=2, seed=seed
    )
    return {"yardstick": yardstick, "yardstick_interval": interval}


HISTORY_MODULE = "pgpe_history"
"""The entry of an :func:`optimize` checkpoint holding the run's learning curve so far."""
_HISTORY_KEYS = ("env_steps", "fitness_mean", "fitness_max", "center")


class _PGPEHistory(TrainerHookBase):
    """The learning curve of an :func:`optimize` run, checkpointed with its trainer.

    Registered at ``post_steps_log`` (after the generation's update, before
    the checkpoint is written) and as a trainer module: every checkpoint holds
    the curve up to its generation, so a resumed run returns all of it.

    Args:
        trainer: the run's trainer.
        pgpe: its optimizer.
        warm_steps: env steps of the warm start, counted in every entry's ``env_steps``.
    """

    def __init__(self, trainer: PGPETrainer, pgpe: PGPE, warm_steps: int) -> None:
        self.trainer = trainer
        self.pgpe = pgpe
        self.warm_steps = warm_steps
        self.entries: list[dict[str, Any]] = []

    def __call__(self, batch: TensorDict) -> None:
        """Record the generation just run: env steps, fitness mean and max, the center after."""
        fitness = self.trainer.loss_module.fitness(batch)[0]
        self.entries.append(
            {
                "env_steps": self.warm_steps + self.trainer.collected_frames,
                "fitness_mean": fitness.mean().item(),
                "fitness_max": fitness.max().item(),
                "center": self.pgpe.center.detach().clone(),
            }
        )

    def state_dict(self) -> dict[str, Any]:
        """The entries so far (copies)."""
        return {"entries": [{**entry, "center": entry["center"].clone()} for entry in self.entries]}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Restore the entries of a checkpoint (checked by :meth:`check_state_dict`)."""
        self.entries = [
            {**entry, "center": entry["center"].clone()} for entry in state_dict["entries"]
        ]

    def check_state_dict(self, state_dict: object) -> None:
        """Refuse anything but the entries :meth:`state_dict` writes, of this run's center.

        Raises:
            ValueError: naming the first bad entry.
        """
        entries = state_dict.get("entries") if isinstance(state_dict, Mapping) else None
        if not isinstance(entries, list):
            raise ValueError(f"expected a dict of a list 'entries', got {state_dict!r}")
        shape = self.pgpe.center.shape
        for index, entry in enumerate(entries):
            if (
                not isinstance(entry, Mapping)
                or set(entry) != set(_HISTORY_KEYS)
                or not is_count(entry["env_steps"])
                or not all(isinstance(entry[key], float) for key in ("fitness_mean", "fitness_max"))
                or not isinstance(entry["center"], torch.Tensor)
                or entry["center"].shape != shape
            ):
                raise ValueError(
                    f"entry {index} is not a generation's record ({list(_HISTORY_KEYS)}, the "
                    f"center of shape {list(shape)})"
                )

    def register(self, trainer: PGPETrainer, module: bool = True) -> None:
        """Run at ``post_steps_log`` of ``trainer``; with ``module``, checkpoint the entries."""
        trainer.register_op("post_steps_log", self)
        if module:
            trainer.register_module(HISTORY_MODULE, self)


def _resume_history(trainer: PGPETrainer, history: _PGPEHistory, checkpoint: Path | None) -> None:
    """Register ``history`` on ``trainer`` and resume both from ``checkpoint`` if it exists.

    A checkpoint written before the curve was checkpointed (no
    :data:`HISTORY_MODULE` entry) resumes as it did then, with a warning: the
    history then starts at its generation.

    Raises:
        ValueError: naming ``checkpoint`` if it is damaged, or its curve is not
            one entry per generation it ran.
    """
    if checkpoint is None or not checkpoint.exists():
        history.register(trainer)
        return
    module = HISTORY_MODULE in PGPETrainer.read_checkpoint(checkpoint)
    history.register(trainer, module=module)
    if not module:
        warnings.warn(
            f"{str(checkpoint)!r} was written by an older torchrl_opc, without the learning "
            "curve: the resumed run's history starts at its generation (rerun with "
            "overwrite=True, or in another file, for the whole curve).",
            stacklevel=3,
        )
    trainer.load_from_file(checkpoint)
    if module and len(history.entries) != history.pgpe.generation:
        raise damaged_error(
            checkpoint,
            f"holds {len(history.entries)} generations of history, but PGPE ran "
            f"{history.pgpe.generation}",
            "a PGPETrainer checkpoint",
            "delete it to restart the run (or restore it from a backup)",
        )


def optimize(
    env_name: str,
    task: str,
    decoder: nn.Module,
    encoded: torch.Tensor,
    *,
    generations: int = 50,
    popsize: int = 8,
    warm_start_codes: int | None = 40,
    stdev_init: float = 0.1,
    center_lr: float = 0.01,
    stdev_lr: float = 0.05,
    lr_decay: float = 1.0,
    logger: Logger | None = None,
    save_trainer_file: str | Path | None = None,
    seed: int = 0,
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Stage 3: latent warm start, then PGPE on ``task`` with TorchRL's Trainer.

    The defaults are the paper's warm-start PGPE settings for mountain_car
    (App. E): center learning rate 0.01, initial stdev 0.1, stdev learning
    rate 0.05, population 8.

    The arguments are checked first (the task, PGPE's hyperparameters, the
    codes). With ``save_trainer_file``, the fingerprint
    ``{save_trainer_file}.fingerprint.json`` records them and the digests of
    the decoder's weights and of the codes; with the same fingerprint, an
    interrupted run resumes from the checkpoint and a finished one returns its
    result, saved to ``{save_trainer_file}.result.pt``, without running again.

    Args:
        env_name: the env.
        task: the downstream task.
        decoder: the trained autoencoder of :func:`compress` (its decoder is
            used), or any module mapping codes to policy parameters
            (``nn.Identity()`` searches the parameter space: P-PGPE). A decoder
            moved to another device (``.to("cuda")``) decodes there; the envs stay
            on the CPU.
        encoded: ``[D, latent_dim]`` codes of its dataset: the warm start draws in
            their box, and without a warm start PGPE starts at its center.
        generations: PGPE generations (one episode per solution each).
        popsize: solutions per generation.
        warm_start_codes: codes of the warm start, or ``None`` to start at the
            center of the box (plain O-PGPE).
        stdev_init: initial stdev of the hyper-policy.
        center_lr: Adam learning rate of the center.
        stdev_lr: stdev learning rate.
        lr_decay: exponential decay of both learning rates per generation.
        logger: a TorchRL logger.
        save_trainer_file: checkpoint of the PGPE trainer.
        seed: seed of the warm start, PGPE and the episodes.
        progress: progress bars on a terminal, else a plain progress line every 30 s.
        overwrite: replace a checkpoint and result of other arguments at
            ``save_trainer_file`` instead of raising; only files this stage
            wrote are removed.

    Returns:
        A dict of ``warm_start_returns`` (``[S]`` or ``None``), ``warm_start_steps``
        (an int), ``start`` (``[latent_dim]``) and ``history`` (a list of dicts),
        one history entry per generation of the
        run (a resumed run's too: the entries before the interruption are
        checkpointed with the trainer; a checkpoint of an older torchrl_opc,
        without them, resumes with a warning and its generations only), with
        ``env_steps`` (warm start included), ``fitness_mean``, ``fitness_max``
        and the center after the update.

    Raises:
        ValueError: on a bad argument (before any episode), or if
            ``save_trainer_file`` is of a run with other arguments (listing
            the differing fields) and ``overwrite`` is false.
    """
    if not isinstance(decoder, nn.Module):
        raise TypeError(f"decoder must be an nn.Module, got {type(decoder).__name__}.")
    if (
        not isinstance(encoded, torch.Tensor)
        or encoded.ndim != 2
        or not encoded.is_floating_point()
        or min(encoded.shape) < 1
    ):
        raise ValueError(
            "encoded must be a float tensor [D, latent_dim] with D, latent_dim >= 1, got "
            f"{getattr(encoded, 'dtype', type(encoded).__name__)} "
            f"{list(getattr(encoded, 'shape', []))}."
        )
    if not torch.isfinite(encoded).all():
        raise ValueError("encoded must be finite, got NaN or infinite codes.")
    arguments = _optimize_arguments(
        env_name,
        task,
        encoded.shape[1],
        generations=generations,
        popsize=popsize,
        warm_start_codes=warm_start_codes,
        stdev_init=stdev_init,
        center_lr=center_lr,
        stdev_lr=stdev_lr,
        lr_decay=lr_decay,
        seed=seed,
    )
    seed = arguments["seed"]  # the checked int (a NumPy integer is not a torch seed)
    result_file = None
    lock = contextlib.nullcontext()
    if save_trainer_file is not None:  # one writer per stage folder
        save_trainer_file = Path(save_trainer_file)
        save_trainer_file.parent.mkdir(parents=True, exist_ok=True)
        lock = DirectoryLock(save_trainer_file.parent, "optimizing", stage_cache.STAGE_LOCK)
    with lock:
        if save_trainer_file is not None:
            PGPETrainer.check_checkpoint_target(save_trainer_file)  # refuses a user's file
            result_file = save_trainer_file.with_name(save_trainer_file.name + ".result.pt")
            fingerprint_file = save_trainer_file.with_name(
                save_trainer_file.name + ".fingerprint.json"
            )
            expected = {
                "stage": "optimize",
                "version": stage_cache.FINGERPRINT_VERSION,
                **arguments,
                "decoder": {"class": type(decoder).__name__, "sha256": module_digest(decoder)},
                "encoded": {
                    "shape": list(encoded.shape),
                    "dtype": str(encoded.dtype),
                    "sha256": tensor_digest(encoded),
                },
            }
            has_outputs = save_trainer_file.exists() or result_file.exists()
            problem = stage_cache.fingerprint_problem(fingerprint_file, expected, has_outputs)
            if problem is not None:
                if not overwrite:
                    raise stage_cache.stale_error(
                        f"the PGPE run {str(save_trainer_file)!r}", problem
                    )
                removals = [
                    stage_cache.file_removal(path, what, is_own)
                    for path, what, is_own in (
                        (save_trainer_file, "a PGPETrainer checkpoint", lambda p: True),  # checked
                        (result_file, "a PGPE result", _is_result),
                        (fingerprint_file, "a stage fingerprint", stage_cache.is_fingerprint),
                    )
                    if path.exists() or path.is_symlink()
                ]
                for remove in removals:  # every removal was checked before the first runs
                    remove()
            elif result_file.is_file():
                return load_checked(
                    result_file,
                    RESULT_FORMAT,
                    RESULT_VERSION,
                    "a PGPE result",
                    "rerun with overwrite=True to compute it again",
                )
            stage_cache.write_fingerprint(fingerprint_file, expected)
        spec = PolicySpec.for_env(env_name)
        max_steps = ENV_CLASSES[env_name].MAX_STEPS
        actor = LatentDecoderActor(decoder, spec)
        warm_returns, start = None, (encoded.min(0).values + encoded.max(0).values) / 2
        warm_steps = 0
        if warm_start_codes:
            env = make_env(env_name, task, num_envs=warm_start_codes, seed=seed)
            start, _, warm_returns, warm_steps = latent_warm_start(
                actor, env, encoded, max_steps, generator=torch.Generator().manual_seed(seed)
            )
        pgpe = PGPE(
            encoded.shape[1],
            popsize,
            center_init=start,
            stdev_init=stdev_init,
            center_lr=center_lr,
            stdev_lr=stdev_lr,
            lr_decay=lr_decay,
            seed=seed,
        )
        trainer = PGPETrainer(
            pgpe,
            actor,
            make_env(env_name, task, num_envs=popsize, seed=seed),
            generations=generations,
            max_steps=max_steps,
            logger=logger,
            save_trainer_file=save_trainer_file,
            seed=seed,
            progress_bar=progress,
        )
        history = _PGPEHistory(trainer, pgpe, warm_steps)
        _resume_history(trainer, history, save_trainer_file)
        trainer.train()
        result = {
            "warm_start_returns": warm_returns,
            "warm_start_steps": warm_steps,
            "start": start,
            "history": history.entries,
        }
        if result_file is not None:
            save_checked(result_file, RESULT_FORMAT, RESULT_VERSION, result)
        return result
