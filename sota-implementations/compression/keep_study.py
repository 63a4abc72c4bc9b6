"""Which compression keeps the dataset's best behaviors? Judged by the keep measure.

Issue 39: the paper's mixture-only occupancy loss (eq. 1) lets one reconstruction
stand in for any policy of its mini-batch, so the rare best policies of a task
are lost. Each variant here trains an autoencoder on Q1's OPC-curated dataset
of one env (the Q2 / Q3 data: 20 trajectories per policy, seed 0; Alg. 1 with
the Q2 defaults and the paper's stopping rule) and is judged by

* the keep measure (:class:`torchrl_opc.evaluation.KeepMeasure`): per task,
  the best curated policy's reconstructed return as a fraction of its own, and
  the best fraction among the reconstructions of the top 10;
* the rollout yardstick (:func:`torchrl_opc.evaluation.compression_yardstick`)
  on Q2's seeded subset of 250 policies: the mixture-occupancy KLs both ways
  and the mean per-policy KL;

beside the untrained autoencoder of the same seed. Variants: ``mixture`` (the
Q2 / Q3 default, eq. 1 only) and ``per_policy_<beta>`` (eq. 1 plus ``beta``
times the per-policy trajectory KL, ``OccupancyKLLoss(per_policy_weight=beta)``),
each with uniform mini-batches (Alg. 1) or, with ``+prio_<alpha>_<beta>``, drawn
by each policy's last per-policy KL (:class:`~torchrl_opc.data.DistinctPrioritizedSampler`),
and the controls ``+hidden_<h1>_<h2>`` (the autoencoder's widths), ``+lr_<x>`` and
``+iters_<n>`` (see :func:`variant_settings`). The untrained reference has App. E's
widths. References without training: ``--projections k`` (the best rank-``k`` linear
reconstructions, :class:`Projection`) and ``--perturbations r`` (each policy plus noise
of ``r`` times the dataset's spread, :class:`Perturbation`): how precisely parameters
must be matched.

    python sota-implementations/compression/keep_study.py --env hopper \
        --variants mixture per_policy_1
    python sota-implementations/compression/keep_study.py --env reacher --report-only

Each finished run writes one JSON record (its settings, the yardstick, the keep
measure, seconds) to ``--records`` and is skipped from then on; a record made
with other settings is refused, naming the file. The table is rebuilt from the
records. Records go to ``--work-dir``'s ``records/`` unless ``--records`` names
another folder (``results/keep_study`` for the committed ones).
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

import torch

from torchrl_opc._loggers import quiet_torchrl_info
from torchrl_opc._results import RunRecords, json_tree, markdown_table, read_record
from torchrl_opc.collectors import PolicyPopulationCollector
from torchrl_opc.curation import CuratedDataset
from torchrl_opc.envs import TASKS
from torchrl_opc.evaluation import KeepMeasure, compression_yardstick, seeded_subset
from torchrl_opc.modules import PolicySpec
from torchrl_opc.modules.autoencoder import HIDDEN_SIZES
from torchrl_opc.pipeline import initial_autoencoder, train_autoencoder

PARTICLE_STRIDE = {"mountain_car": 10}  # Q2's and Q3's defaults (1 elsewhere)
LIKELIHOOD_STRIDE = {"mountain_car": 10, "hopper": 4}
KEEP_TOP = 10  # Q3's kept records: the best 10 curated policies of each task
KEEP = {"top": KEEP_TOP, "trajectories_per_policy": 5, "seed": 0}  # KeepMeasure's arguments
YARDSTICK = {"policies": 250, "trajectories_per_policy": 5, "seed": 1}  # a seeded subset's
TRAINING_OPTIONS = ("priority_alpha", "priority_beta", "lr")  # train_autoencoder's, when set


OPTIONS = {  # a variant's option -> (its settings' names, how each value is read)
    "prio": (("priority_alpha", "priority_beta"), float),
    "hidden": (("hidden_sizes",), int),
    "lr": (("lr",), float),
    "iters": (("iterations",), int),
}


def variant_settings(variant: str) -> dict:
    """The settings of a variant name, ``<loss>[+<option>...]``.

    ``<loss>``: ``mixture`` or ``per_policy_<beta>``. Options: ``prio_<alpha>_<beta>``
    (mini-batches drawn by priority, importance exponent ``beta``; without it,
    uniform draws), ``hidden_<h1>_<h2>...`` (the autoencoder's hidden widths;
    without it, App. E's 25, 10), ``lr_<x>`` (Adam's learning rate; without it
    the Q2 / Q3 default 0.001), ``iters_<n>`` (``n`` mini-batches; without it
    ``--iterations``, by default the paper's coverage rule).
    """
    loss, *options = variant.split("+")
    try:
        if loss == "mixture":
            out = {"per_policy_weight": 0.0}
        elif loss.startswith("per_policy_"):
            out = {"per_policy_weight": float(loss.removeprefix("per_policy_"))}
        else:
            raise ValueError(loss)
        for option in options:
            name, *values = option.split("_")
            keys, cast = OPTIONS[name]
            if name == "hidden":
                out["hidden_sizes"] = [cast(value) for value in values]
            elif len(values) != len(keys):
                raise ValueError(option)
            else:
                out |= {key: cast(value) for key, value in zip(keys, values, strict=True)}
    except (ValueError, KeyError):
        raise ValueError(
            "variant must be 'mixture' or 'per_policy_<beta>', optionally followed by "
            f"'+prio_<alpha>_<beta>', '+hidden_<h1>_<h2>', '+lr_<x>' or '+iters_<n>', got "
            f"{variant!r}."
        ) from None
    return out


class Projection(torch.nn.Module):
    """The best rank-``k`` linear reconstruction of a dataset: its top ``k`` principal components.

    Each policy, standardized per coordinate as the autoencoder standardizes it, is
    projected onto the span of the top ``k`` right singular vectors of the standardized
    dataset and mapped back. The App. E decoder's last layer is linear, so its
    reconstructions lie in an affine subspace of dimension 25; this reference shows what
    the best subspace of a dimension keeps (best in parameter distance, not behavior).
    """

    def __init__(self, params: torch.Tensor, k: int) -> None:
        super().__init__()
        data = params.double()
        self.register_buffer("mean", data.mean(0))
        std = data.std(0, correction=0)
        self.register_buffer("std", torch.where(std > 0, std, torch.ones_like(std)))
        _, _, vh = torch.linalg.svd((data - self.mean) / self.std, full_matrices=False)
        self.register_buffer("basis", vh[:k])  # [k, num_params]

    def forward(self, params: torch.Tensor) -> torch.Tensor:
        z = (params.double() - self.mean) / self.std
        return ((z @ self.basis.T @ self.basis) * self.std + self.mean).to(params.dtype)


class Perturbation(torch.nn.Module):
    """Each policy plus Gaussian noise of ``scale`` times the dataset's spread per coordinate.

    ``psi + scale * std * eps`` with ``eps ~ N(0, I)`` from a generator seeded with 0 at
    every call (the same policies get the same noise). A reference for how precisely a
    reconstruction must match a policy's parameters to keep its behavior: the
    curated policies' coordinates are spread evenly (App. E's uniform initialization), so
    no low-rank subspace is close to any of them, and the autoencoder's reconstructions
    must be this close, or behave alike for another reason.
    """

    def __init__(self, params: torch.Tensor, scale: float) -> None:
        super().__init__()
        self.scale = scale
        self.register_buffer("std", params.double().std(0, correction=0))

    def forward(self, params: torch.Tensor) -> torch.Tensor:
        generator = torch.Generator().manual_seed(0)
        noise = torch.randn(params.shape, generator=generator, dtype=torch.float64)
        return (params.double() + self.scale * self.std * noise).to(params.dtype)


def settings(args, variant: str) -> dict:
    """Everything that shapes a run's numbers (its record holds them)."""
    return {
        "env": args.env,
        "dataset": "OPC",
        "variant": variant,
        "iterations": args.iterations,
        **variant_settings(variant),  # its iters_<n> before --iterations
        "latent_dim": args.latent_dim,
        "seed": args.seed,
        "trajectories_per_policy": 20,
        "particle_stride": PARTICLE_STRIDE.get(args.env, 1),
        "likelihood_stride": LIKELIHOOD_STRIDE.get(args.env, 1),
        "keep": KEEP,
        "yardstick": YARDSTICK,
    }


def judge(args, params: torch.Tensor, reconstructed_by, keep: KeepMeasure) -> dict:
    """The keep measure and the yardstick of one autoencoder, as plain values."""
    evaluation = seeded_subset(params, YARDSTICK["policies"], seed=YARDSTICK["seed"])
    with torch.no_grad():
        yardstick = compression_yardstick(
            args.env,
            evaluation,
            reconstructed_by(evaluation),
            trajectories_per_policy=YARDSTICK["trajectories_per_policy"],
            seed=YARDSTICK["seed"],
        )
    kept = keep(reconstructed_by)
    return {
        "yardstick": {
            name: float(yardstick[name]) for name in ("kl_forward", "kl_reverse", "kl_per_policy")
        },
        "keep": json_tree(kept.to_dict()),
    }


def run(args) -> None:
    spec = PolicySpec.for_env(args.env)
    records = RunRecords(Path(args.records), args.env, "keep study")
    curated = CuratedDataset.load(Path(args.curation_dir) / args.env / "curated_OPC")
    todo = []
    for variant in args.variants:
        name = f"{variant}_d{args.latent_dim}_s{args.seed}"
        wanted = settings(args, variant)
        if records.has("run", name):
            if records.read("run", name)["settings"] != wanted:
                raise ValueError(
                    f"{str(records.path('run', name))!r} was made with other settings than "
                    f"{wanted}: move it away to run this one."
                )
            continue
        todo.append((name, wanted))
    keep = functools.cache(lambda: KeepMeasure(args.env, curated.params, **KEEP))  # ranks once
    references = {f"projection_{k}": (Projection, k) for k in args.projections}
    references.update({f"perturbation_{r:g}": (Perturbation, r) for r in args.perturbations})
    for name, (reference_cls, size) in references.items():  # references without training
        if not records.has("reference", name):
            judged = judge(args, curated.params, reference_cls(curated.params, size), keep())
            records.write("reference", name, judged)
    if not todo:
        return
    store = PolicyPopulationCollector(
        args.env,
        curated.population(spec),
        trajectories_per_policy=20,
        storage_dir=Path(args.work_dir) / args.env / "trajectories_OPC",
        seed=0,
        progress=False,
    ).collect()
    reference = f"untrained_d{args.latent_dim}_s{args.seed}"
    if not records.has("reference", reference):
        untrained = initial_autoencoder(curated.params, args.latent_dim, args.seed)
        records.write("reference", reference, judge(args, curated.params, untrained, keep()))
    for name, wanted in todo:
        start = time.perf_counter()
        autoencoder = train_autoencoder(
            args.env,
            curated.params,
            store,
            Path(args.work_dir) / args.env / "runs" / name / "checkpoint.pt",
            latent_dim=args.latent_dim,
            particle_stride=wanted["particle_stride"],
            likelihood_stride=wanted["likelihood_stride"],
            per_policy_weight=wanted["per_policy_weight"],
            hidden_sizes=tuple(wanted.get("hidden_sizes", HIDDEN_SIZES)),
            **{option: wanted[option] for option in TRAINING_OPTIONS if option in wanted},
            iterations=wanted["iterations"],
            seed=args.seed,
            progress=False,
        )
        seconds = time.perf_counter() - start
        judged = judge(args, curated.params, autoencoder, keep())
        records.write("run", name, {"settings": wanted, "train_seconds": seconds, **judged})


def report(args) -> str:
    """The table of every record of the env, rebuilt from the records."""
    root = Path(args.records) / args.env
    tasks = list(TASKS[args.env])
    header = ["run", "KL fwd / rev / per policy"] + [f"{task}: best / top-10" for task in tasks]
    lines = []
    for kind in ("reference", "run"):
        for path in sorted((root / kind).glob("*.json")):
            record = read_record(path, "a keep study record")
            y, kept = record["yardstick"], record["keep"]
            cells = [f"{y['kl_forward']:.2f} / {y['kl_reverse']:.2f} / {y['kl_per_policy']:.2f}"]
            cells += [
                f"{kept['keep_best'][task]:.0%} / {kept['keep_top'][task]:.0%}" for task in tasks
            ]
            lines.append([path.stem, *cells])
    if not lines:
        return ""
    best = read_record(next((root / "reference").glob("*.json")), "a keep study record")["keep"]
    caption = (
        f"{args.env}, OPC-curated data: keep measure (the best curated policy's reconstructed "
        "return as a fraction of its own / the best fraction among the top 10) and the "
        "yardstick's KLs. Best curated returns: "
        + ", ".join(f"{task} {best['best_original'][task]:.1f}" for task in tasks)
        + ".\n\n"
    )
    table = caption + markdown_table(header, lines)
    (root / "keep_study.md").write_text(table)
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", required=True, choices=sorted(TASKS))
    parser.add_argument("--variants", nargs="*", default=["mixture", "per_policy_1"])
    parser.add_argument("--latent-dim", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=None, help="default: the coverage rule")
    parser.add_argument("--curation-dir", default="runs/curation")
    parser.add_argument("--work-dir", default="runs/keep_study")
    parser.add_argument("--records", default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument(
        "--projections",
        nargs="*",
        type=int,
        default=[],
        help="references: each policy projected on the dataset's top k principal components",
    )
    parser.add_argument(
        "--perturbations",
        nargs="*",
        type=float,
        default=[],
        help="references: each policy plus Gaussian noise of r times the dataset's spread",
    )
    args = parser.parse_args()
    args.records = args.records or str(Path(args.work_dir) / "records")
    for variant in args.variants:
        variant_settings(variant)  # refuse a bad name before any work
    if args.threads:
        torch.set_num_threads(args.threads)
    quiet_torchrl_info()
    if not args.report_only:
        run(args)
    print(report(args))


if __name__ == "__main__":
    main()
