"""Q3 of the paper: solve every task by searching latent spaces, compared fairly.

Per env (Sec. 5.3, Fig. 3, App. F.3), for every latent dim of the paper and
latent seed: an occupancy autoencoder on the OPC-curated data, searched by
PGPE from the encoded dataset's mean (O-PGPE) and after the latent warm start
(WS-O-PGPE); an action autoencoder on the APC-curated data, searched from its
mean (A-PGPE); PGPE in the raw parameter space (P-PGPE); TorchRL's SAC, TD3 and
DDPG. Every method gets the same env-step budget (the warm start's episodes
count) and the same learning curve: its greedy solution's mean return on the
same seeded evaluation episodes, every ``budget / evaluation.points`` env steps.

    python sota-implementations/curation/curation.py                 # first: Q1's datasets
    python sota-implementations/optimization/optimization.py env=hopper part=[latent]
    python sota-implementations/optimization/optimization.py env=hopper report_only=true

Each finished run writes one small record (JSON: its settings, curve, wall
time, commit) under ``<results>/records/<env>/``; a run whose record exists is
skipped, so any number of processes may share the work (each run holds a lock
on its folder under ``paths.work_dir``; a held one is left to its holder), and
the work may continue on another machine from the committed records. The
tables and figures are rebuilt from the records alone. ``<results>`` is
``results/`` beside this script for the committed configuration (overrides of
``env``, ``part``, ``report_only``, ``stop_at``, ``paths.*`` and ``torch_threads``
only) and ``<work_dir>/results`` for any other, unless ``paths.results_dir`` is set.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Iterator
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from utils import latent_methods, ninety_percent_of, write_report

from torchrl_opc._io import tensor_digest
from torchrl_opc._loggers import quiet_torchrl_info
from torchrl_opc._results import (
    NEUTRAL_OVERRIDES,
    RunRecords,
    choose_results_dir,
    json_tree,
    made_with,
    read_record,
    run_locked,
    stop_reason,
    stop_time,
)
from torchrl_opc.baselines import make_baseline_trainer
from torchrl_opc.collectors import PolicyPopulationCollector, Search
from torchrl_opc.curation import CuratedDataset
from torchrl_opc.data import TrajectoryStore
from torchrl_opc.envs import ENV_CLASSES, TASKS, check_task, make_env
from torchrl_opc.evaluation import compression_yardstick, seeded_subset
from torchrl_opc.modules import LatentDecoderActor, PolicyPopulation, PolicySpec
from torchrl_opc.optim import PGPE
from torchrl_opc.pipeline import train_autoencoder
from torchrl_opc.trainers import PGPESearchTrainer
from torchrl_opc.trainers.evaluation import evaluation_returns
from torchrl_opc.trainers.pgpe import latent_warm_start

NEUTRAL = (*NEUTRAL_OVERRIDES, "env=", "part=", "report_only=", "stop_at=")

PARTS = ("latent", "kept", "parameter", "baseline")
"""The kinds of runs ``part`` chooses from (README: how to run)."""

TOP_POLICIES = 10
"""Per task, the best curated policies whose reconstructions each latent space's ``kept``
record measures: does the latent space hold the dataset's best behaviors?"""


def search_name(task: str, method: str, dim: int | None, seed: int) -> str:
    return f"{task}_{method}" + (f"_d{dim}" if dim is not None else "") + f"_s{seed}"


def curve_of(search: Search) -> dict:
    """A search's learning curve, as lists (JSON; no population mean at the start: null)."""
    return {
        key: [None if point[key] is None else float(point[key]) for point in search.curve]
        for key in ("env_steps", "return_mean", "population_return_mean")
    }


class Q3:
    """The runs of one env: what to do, in order, and how each is done."""

    def __init__(self, cfg: DictConfig, records: RunRecords) -> None:
        self.cfg, self.env, self.records = cfg, cfg.env, records
        if isinstance(cfg.part, str) or not set(cfg.part) <= set(PARTS):
            raise ValueError(
                f"part must be a list of {PARTS}, e.g. part=[latent]; got {cfg.part!r}."
            )
        self.work_dir = Path(cfg.paths.work_dir) / self.env
        self.spec = PolicySpec.for_env(self.env)
        tasks = list(cfg.tasks) if cfg.tasks else list(TASKS[self.env])
        for task in tasks:
            check_task(self.env, task)
        first = [t for t in cfg.first_tasks_per_env.get(self.env, []) if t in tasks]
        self.tasks = first + [task for task in tasks if task not in first]  # first ones first
        self.budget = int(cfg.budget_per_env[self.env])
        self.interval = max(1, self.budget // cfg.evaluation.points)
        self.threads = cfg.torch_threads
        self._curated: dict[str, CuratedDataset] = {}

    # ------------------------------------------------------------------ data
    def curated(self, dataset: str) -> CuratedDataset:
        """The curated dataset ``dataset`` (``"OPC"`` or ``"APC"``) of Q1, read once."""
        if dataset not in self._curated:
            folder = Path(self.cfg.paths.curation_dir) / self.env / f"curated_{dataset}"
            self._curated[dataset] = CuratedDataset.load(folder)
        return self._curated[dataset]

    def store(self, dataset: str, curated: CuratedDataset) -> TrajectoryStore:
        """The stored trajectories every latent space of ``dataset`` is trained on (as Q2)."""
        directory = self.work_dir / f"trajectories_{dataset}"
        directory.parent.mkdir(parents=True, exist_ok=True)
        return PolicyPopulationCollector(
            self.env,
            curated.population(self.spec),
            trajectories_per_policy=self.cfg.latent.trajectories_per_policy,
            storage_dir=directory,
            seed=self.cfg.latent.data_seed,
            progress=False,
        ).collect()

    def dataset_reference(self) -> None:
        """The best curated policy's return per task: Fig. 3's line, and the digests of the
        curated datasets every run of this env is made from.

        The line is measured as every method's curve is: the best mean return of the
        OPC-curated policies acting deterministically on the shared seeded evaluation
        episodes (``best``). Q1's one episode per policy gives ``best_q1_episode``, kept
        beside it. A reference record of other evaluation settings (or of the first format,
        Q1's episodes as the line, or without the ``top_policies`` of every configured task)
        is measured again. Records made on another machine join
        these only if its curation gave the same datasets: a reference record of other
        digests is refused, naming the file.
        """
        datasets = {
            name: self.curated(name)
            for name in sorted({family.dataset for family in self.cfg.latent.families.values()})
        }
        digests = {
            name: tensor_digest(curated.params.to(torch.float32))
            for name, curated in datasets.items()
        }
        evaluation = {"episodes": self.cfg.evaluation.episodes, "seed": self.cfg.evaluation.seed}
        if self.records.has("reference", "dataset_best"):
            path = self.records.path("reference", "dataset_best")
            record = read_record(path, "the Q3 reference record")
            if record.get("curated_params_sha256") != digests:
                raise ValueError(
                    f"{str(path)!r} records other curated datasets (digests "
                    f"{record.get('curated_params_sha256')}) than those in "
                    f"{self.cfg.paths.curation_dir!r} ({digests}): these records are not "
                    "comparable with new runs; curate with the committed Q1 configuration, or "
                    "write to another results_dir."
                )
            has = set(record.get("top_policies", {}))
            if record.get("evaluation") == evaluation and set(self.tasks) <= has:
                return  # else measured (again) on this configuration's evaluation episodes
        reference = TrajectoryStore.load(
            Path(self.cfg.paths.curation_dir) / self.env / "trajectories", verify=True
        )
        opc = datasets["OPC"]
        q1 = {
            task: float(reference.episode_returns(task).mean(-1)[opc.policy_ids].max())
            for task in self.tasks
        }
        means = {
            task: self.means_on_evaluation(opc.population(self.spec), task) for task in self.tasks
        }
        best = {task: float(value.max()) for task, value in means.items()}
        near = {  # how rare the best behavior is in the dataset
            task: int((value >= ninety_percent_of(best[task])).sum())
            for task, value in means.items()
        }
        record = {"env": self.env, "best": best, "best_q1_episode": q1, "evaluation": evaluation}
        record["policies_within_90pct_of_best"] = near
        record["top_policies"] = {  # the best ones, whose reconstructions "kept" records judge
            task: {"index": top.indices.tolist(), "mean": top.values.tolist()}
            for task, top in ((t, v.topk(min(TOP_POLICIES, len(v)))) for t, v in means.items())
        }
        record["curated_params_sha256"] = digests
        self.records.write("reference", "dataset_best", record)

    def means_on_evaluation(self, population: PolicyPopulation, task: str) -> torch.Tensor:
        """``[M]``: the mean return of each policy of ``population`` on the shared evaluation
        episodes."""
        episodes = self.cfg.evaluation.episodes
        chunk = max(1, 2500 // episodes)  # policies per batched env
        means = []
        for start in range(0, len(population), chunk):
            part = population[start : start + chunk]
            env = make_env(self.env, task, num_envs=len(part) * episodes)
            returns = evaluation_returns(env, part, self.cfg.evaluation.seed, groups=len(part))
            means.append(returns.reshape(len(part), episodes).mean(-1))
        return torch.cat(means)

    # ------------------------------------------------------------------ the run list
    def units(self) -> Iterator[tuple[str, tuple]]:
        """Every run of the configured parts, most needed first."""
        parts = set(self.cfg.part)
        if "latent" in parts:
            for dim in self.cfg.latent.dims_per_env[self.env]:
                for seed in self.cfg.latent.seeds:
                    for family in self.cfg.latent.families:
                        yield "latent", (family, int(dim), int(seed))
        if "kept" in parts:  # for latent spaces trained before their "kept" records existed
            for dim in self.cfg.latent.dims_per_env[self.env]:
                for seed in self.cfg.latent.seeds:
                    for family in self.cfg.latent.families:
                        yield "kept", (family, int(dim), int(seed))
        if "parameter" in parts:
            yield "parameter", ()
        if "baseline" in parts:  # every seed of a method and task at once; every task has
            for algorithm in self.cfg.baselines.algorithms:  # the first baseline before the next
                for task in self.tasks:
                    yield "baseline", (algorithm, task)

    def run(self, deadline: float | None = None) -> None:
        """Every missing run, in order; none started that would not end before ``deadline``
        (seconds since the epoch; see :func:`stop_time`)."""
        self.dataset_reference()
        for kind, key in self.units():
            name = "_".join(str(part) for part in (kind, *key))
            if not self.missing(kind, key):
                continue
            reason = stop_reason(deadline, functools.partial(self.expected_seconds, kind, key))
            if reason is not None:
                stop_at = self.cfg.stop_at
                print(f"[{self.env}] {name}: not started (stop_at {stop_at} UTC: {reason})")
                continue
            folder = self.work_dir / "runs" / name
            left = run_locked(
                folder,
                "running a Q3 run",
                functools.partial(self.missing, kind, key),
                functools.partial(self.run_unit, kind, key, folder),
            )
            if left is not None:  # another process runs it or collects its data
                print(f"[{self.env}] {name}: skipped: {left}")

    def run_unit(self, kind: str, key: tuple, folder: Path) -> None:
        """One unit of :meth:`units`, run in its ``folder`` (named after it), timed."""
        start = time.perf_counter()
        getattr(self, f"run_{kind}")(*key, folder=folder)
        print(f"[{self.env}] {folder.name}: done ({time.perf_counter() - start:.0f} s)")

    def expected_seconds(self, kind: str, key: tuple) -> float:
        """How long a run of ``kind`` takes, whole: the longest finished one like it (a latent
        space of the same family and dim with its searches, else of the same family at any
        dim; a baseline unit of the same algorithm, else of any); with none finished, a
        baseline unit 2 h, the others 0."""
        if kind == "baseline":
            records = list(self.records.read_all("baselines"))
            own = [r["wall_seconds_all_seeds"] for r in records if r["method"] == key[0]]
            return max(own or [r["wall_seconds_all_seeds"] for r in records], default=7200.0)
        if kind != "latent":
            return 0.0
        family, dim, _ = key
        searching = {}  # (dim, latent seed) -> the seconds its searches took (one batched env)
        for record in self.records.read_all("searches"):
            if record["method"] in latent_methods(family):
                space = (record["latent_dim"], record["latent_seed"])
                searching[space] = max(
                    searching.get(space, 0.0), record["wall_seconds_all_searches"]
                )
        spaces = [  # (dim, seconds) of every finished latent space of the family
            (r["latent_dim"], r["train_seconds"] + searching.get((r["latent_dim"], r["seed"]), 0.0))
            for r in self.records.read_all("latent")
            if r["family"] == family
        ]
        own = [seconds for space_dim, seconds in spaces if space_dim == dim]
        return max(own or [seconds for _, seconds in spaces], default=0.0)

    def missing(self, kind: str, key: tuple) -> bool:
        if kind == "latent":
            family, dim, seed = key
            names = [("latent", f"{family}_d{dim}_s{seed}")] + [
                ("searches", search_name(task, method, dim, seed))
                for task in self.tasks
                for method in latent_methods(family)
            ]
        elif kind == "kept":  # a finished latent space whose checkpoint is still here
            family, dim, seed = key
            name = f"{family}_d{dim}_s{seed}"
            checkpoint = self.work_dir / "runs" / f"latent_{family}_{dim}_{seed}" / "checkpoint.pt"
            if self.records.has("kept", name) or not self.records.has("latent", name):
                return False
            if not checkpoint.is_file():
                print(f"[{self.env}] kept_{family}_{dim}_{seed}: no checkpoint {checkpoint}")
            return checkpoint.is_file()
        elif kind == "parameter":
            names = [
                ("searches", search_name(task, "P-PGPE", None, seed))
                for task in self.tasks
                for seed in self.cfg.pgpe.parameter_seeds
            ]
        else:
            algorithm, task = key
            names = [
                ("baselines", f"{task}_{algorithm}_s{seed}") for seed in self.cfg.baselines.seeds
            ]
        return not all(self.records.has(*name) for name in names)

    # ------------------------------------------------------------------ latent spaces
    def run_latent(self, family: str, dim: int, seed: int, folder: Path) -> None:
        """One latent space: train it (resumable), judge it, search it on every task."""
        settings = self.cfg.latent.families[family]
        curated = self.curated(settings.dataset)
        start = time.perf_counter()
        autoencoder = self.autoencoder(family, dim, seed, folder / "checkpoint.pt")
        train_seconds = time.perf_counter() - start
        name = f"{family}_d{dim}_s{seed}"
        if not self.records.has("latent", name):
            train = self.cfg.latent.train
            yardstick = self.cfg.latent.yardstick
            evaluation = seeded_subset(curated.params, yardstick.policies, yardstick.seed)
            with torch.no_grad():
                reconstructed = autoencoder(evaluation)
            judged = compression_yardstick(
                self.env,
                evaluation,
                reconstructed,
                trajectories_per_policy=yardstick.trajectories_per_policy,
                seed=yardstick.seed,
            )
            self.records.write(
                "latent",
                name,
                {
                    "env": self.env,
                    "family": family,
                    "latent_dim": dim,
                    "seed": seed,
                    "dataset": settings.dataset,
                    "loss": settings.loss,
                    "train": OmegaConf.to_container(train),
                    "train_seconds": train_seconds,
                    "yardstick": json_tree(judged.to_dict()),
                },
            )
        if not self.records.has("kept", name):
            self.record_kept(name, family, dim, seed, autoencoder)
        with torch.no_grad():
            encoded = autoencoder.encode(curated.params)
        searches, names = [], []
        for task in self.tasks:
            for method in latent_methods(family):
                if self.records.has("searches", search_name(task, method, dim, seed)):
                    continue
                searches.append(self.latent_search(method, task, autoencoder, encoded))
                names.append((task, method))
        self.search(searches, names, dim, folder, extra={"latent_seed": seed})

    def autoencoder(self, family: str, dim: int, seed: int, checkpoint: Path):
        """The latent space of ``family``, ``dim`` and ``seed``: trained from ``checkpoint``
        on (a finished one is loaded), in eval mode."""
        settings, train = self.cfg.latent.families[family], self.cfg.latent.train
        curated = self.curated(settings.dataset)
        autoencoder = train_autoencoder(
            self.env,
            curated.params,
            self.store(settings.dataset, curated),
            checkpoint,
            loss=settings.loss,
            latent_dim=dim,
            batch_size=train.batch_size,
            inner_steps=train.inner_steps,
            k=train.k,
            action_std=train.action_std,
            bandwidth=train.bandwidth,
            particle_stride=train.particle_stride_per_env.get(self.env, 1),
            likelihood_stride=train.likelihood_stride_per_env.get(self.env, 1),
            self_normalized=train.self_normalized,
            length_normalized=train.length_normalized,
            lr=train.lr,
            iterations=train.iterations_per_env.get(self.env),
            seed=seed,
            progress=False,
        )
        return autoencoder.eval()

    def record_kept(self, name: str, family: str, dim: int, seed: int, autoencoder) -> None:
        """Does the latent space hold the dataset's best behaviors? Per task, the mean returns
        on the shared evaluation episodes of the reference's best OPC-curated policies
        (``TOP_POLICIES``) and of their reconstructions (for the A family, whose training data
        is the APC-curated one, these policies may be new to it)."""
        reference = self.records.read("reference", "dataset_best")
        top_policies = reference["top_policies"]
        opc = self.curated("OPC")
        tasks = {}
        for task in self.tasks:
            top = top_policies[task]
            with torch.no_grad():
                reconstructed = autoencoder(opc.params[top["index"]])
            means = self.means_on_evaluation(PolicyPopulation(self.spec, reconstructed), task)
            tasks[task] = {
                "index": top["index"],
                "original": top["mean"],
                "reconstructed": means.tolist(),
            }
        record = {"env": self.env, "family": family, "latent_dim": dim, "seed": seed}
        record.update(dataset="OPC", evaluation=reference["evaluation"], tasks=tasks)
        self.records.write("kept", name, record)

    def run_kept(self, family: str, dim: int, seed: int, folder: Path) -> None:
        """The ``kept`` record of a finished latent space, from its checkpoint."""
        checkpoint = self.work_dir / "runs" / f"latent_{family}_{dim}_{seed}" / "checkpoint.pt"
        autoencoder = self.autoencoder(family, dim, seed, checkpoint)
        self.record_kept(f"{family}_d{dim}_s{seed}", family, dim, seed, autoencoder)

    def latent_search(self, method: str, task: str, autoencoder, encoded: torch.Tensor) -> Search:
        """One search of a latent space; WS-O-PGPE's warm-start episodes count."""
        pgpe_cfg = self.cfg.pgpe
        hyper, start, used = pgpe_cfg.per_task[self.env][task], encoded.mean(0), 0
        if method == "WS-O-PGPE":
            hyper = pgpe_cfg.warm_start_per_env[self.env]
            rule = pgpe_cfg.warm_start_codes
            codes = int(rule.base + rule.per_dim * encoded.shape[1])
            env = make_env(
                self.env, task, num_envs=codes, seed=pgpe_cfg.seed, num_threads=self.threads
            )
            start, _, _, used = latent_warm_start(
                LatentDecoderActor(autoencoder, self.spec),
                env,
                encoded,
                int(ENV_CLASSES[self.env].MAX_STEPS),
                generator=torch.Generator().manual_seed(pgpe_cfg.seed),
            )
            env.close()
        return self.make_search(
            task, encoded.shape[1], start, hyper, pgpe_cfg.seed, autoencoder.decode, used
        )

    def make_search(self, task, dim, center, hyper, seed, decoder, used=0) -> Search:
        pgpe = PGPE(
            dim,
            self.cfg.pgpe.popsize,
            center_init=center,
            stdev_init=hyper.stdev_init,
            center_lr=hyper.center_lr,
            stdev_lr=hyper.stdev_lr,
            lr_decay=self.cfg.pgpe.lr_decay,
            seed=seed,
        )
        return Search(pgpe, task, self.budget, decoder=decoder, seed=seed, env_steps_used=used)

    def search(self, searches: list[Search], names: list, dim, folder: Path, extra: dict) -> None:
        """Run ``searches`` in one batched env (resumable) and record each one's curve."""
        if not searches:
            return
        trainer = PGPESearchTrainer(
            self.env,
            searches,
            evaluation_episodes=self.cfg.evaluation.episodes,
            evaluation_interval=self.interval,
            evaluation_seed=self.cfg.evaluation.seed,
            save_trainer_file=folder / "searches.pt",
            progress_bar=False,
            num_threads=self.threads,
        )
        if (folder / "searches.pt").is_file():
            trainer.load_from_file(folder / "searches.pt")
        start = time.perf_counter()
        trainer.train()
        seconds = time.perf_counter() - start
        for search, (task, method) in zip(searches, names, strict=True):
            seed = extra.get("latent_seed", search.seed)
            self.records.write(
                "searches",
                search_name(task, method, dim, seed),
                {
                    "env": self.env,
                    "task": task,
                    "method": method,
                    "latent_dim": dim,
                    **extra,
                    "pgpe_seed": search.seed,
                    "budget": self.budget,
                    "pgpe": {
                        "popsize": search.pgpe.popsize,
                        "lr_decay": self.cfg.pgpe.lr_decay,
                        "warm_start_steps": int(search.curve[0]["env_steps"]),
                    },
                    "searches_in_env": len(searches),
                    "wall_seconds_all_searches": seconds,
                    "curve": curve_of(search),
                },
            )

    # ------------------------------------------------------------------ P-PGPE
    def run_parameter(self, folder: Path) -> None:
        """PGPE in the parameter space: every task x seed in one batched env."""
        center = self.curated("OPC").params.mean(0)  # the dataset's mean policy
        searches, names = [], []
        for seed in self.cfg.pgpe.parameter_seeds:
            for task in self.tasks:
                if self.records.has("searches", search_name(task, "P-PGPE", None, seed)):
                    continue
                hyper = self.cfg.pgpe.per_task[self.env][task]
                searches.append(self.make_search(task, len(center), center, hyper, int(seed), None))
                names.append((task, "P-PGPE"))
        self.search(searches, names, None, folder, extra={})

    # ------------------------------------------------------------------ baselines
    def run_baseline(self, algorithm: str, task: str, folder: Path) -> None:
        """SAC / TD3 / DDPG: every missing seed at once (restarted from scratch if interrupted)."""
        cfg = self.cfg.baselines
        seeds = [
            int(seed)
            for seed in cfg.seeds
            if not self.records.has("baselines", f"{task}_{algorithm}_s{seed}")
        ]
        frames = cfg.frames_per_batch
        trainer = make_baseline_trainer(
            algorithm,
            self.env,
            task,
            total_frames=self.budget,
            frames_per_batch=frames,
            optim_steps_per_batch=cfg.optim_steps_per_batch,
            init_random_frames=cfg.init_random_frames_per_env[self.env],
            batch_size=cfg.batch_size,
            critic_cells=cfg.critic_cells,
            gsde=algorithm == "sac" and bool(cfg.sac_gsde_per_env[self.env]),
            exploration_std=cfg.exploration_std_per_env[self.env],
            eval_interval=max(1, self.interval // frames),
            evaluation_episodes=self.cfg.evaluation.episodes,
            evaluation_seed=self.cfg.evaluation.seed,
            seed=seeds,
            progress_bar=False,
        )
        torch.manual_seed(seeds[0])  # TorchRL's exploration and sampling draw from the global RNG
        start = time.perf_counter()
        trainer.train()
        seconds = time.perf_counter() - start
        for seed, curve in zip(seeds, trainer.evaluation.curves, strict=True):
            self.records.write(
                "baselines",
                f"{task}_{algorithm}_s{seed}",
                {
                    "env": self.env,
                    "task": task,
                    "method": algorithm,
                    "seed": seed,
                    "seeds_trained_together": seeds,
                    "budget": self.budget,
                    "settings": OmegaConf.to_container(cfg),
                    "wall_seconds_all_seeds": seconds,
                    "curve": {
                        "env_steps": [float(point["env_steps"]) for point in curve],
                        "return_mean": [float(point["return_mean"]) for point in curve],
                    },
                },
            )


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    results_dir = choose_results_dir(
        HydraConfig.get().overrides.task,
        explicit=cfg.paths.results_dir,
        committed=Path(__file__).parent / "results",
        refresh=cfg.refresh_results,
        elsewhere=Path(cfg.paths.work_dir) / "results",
        neutral=NEUTRAL,
    )
    records = RunRecords(results_dir / "records", cfg.env, "Q3")
    made_with()  # the code this process runs
    if not cfg.report_only:
        deadline = stop_time(cfg.stop_at)  # a bad value is refused before any work
        if deadline is not None and deadline <= time.time():
            print(f"[{cfg.env}] nothing started: stop_at {cfg.stop_at} UTC has passed")
            return
        Q3(cfg, records).run(deadline)
    write_report(cfg, records.root, results_dir)


if __name__ == "__main__":
    quiet_torchrl_info()  # TorchRL INFO lines off the output (RL_LOGGING_LEVEL overrides)
    main()
