"""The curated policy dataset D_Theta (Sec. 4 item 1), persisted beside its trajectory store."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_opc.data.trajectory_store import write_json_atomic
from torchrl_opc.modules.policy import PolicyPopulation, PolicySpec

__all__ = ["CuratedDataset"]


@dataclass
class CuratedDataset:
    """The policies kept by a curation score: parameters, ids and scores.

    Args:
        params: ``[D, P]`` parameters of the kept policies.
        policy_ids: ``[D]`` their indices in the population (and its trajectory store).
        all_scores: ``[M]`` the score of every policy of the population.
        name: which score curated it (e.g. ``"OPC"``, ``"APC"``).

    Examples:
        >>> import tempfile, torch
        >>> from torchrl_opc.curation import CuratedDataset, select_top
        >>> from torchrl_opc.modules import PolicyPopulation, PolicySpec
        >>> spec = PolicySpec.for_env("reacher")
        >>> pop = PolicyPopulation.uniform(spec, 40, generator=torch.Generator().manual_seed(0))
        >>> scores = torch.randn(40, generator=torch.Generator().manual_seed(1))
        >>> data = CuratedDataset.from_scores(pop, scores, select_top(scores, 0.05), name="OPC")
        >>> path = tempfile.mkdtemp() + "/curated"
        >>> data.save(path)
        >>> loaded = CuratedDataset.load(path)
        >>> loaded.params.shape, loaded.policy_ids.tolist() == data.policy_ids.tolist()
        (torch.Size([2, 1412]), True)
        >>> len(loaded.population(spec))
        2
    """

    params: torch.Tensor
    policy_ids: torch.Tensor
    all_scores: torch.Tensor
    name: str

    @classmethod
    def from_scores(
        cls, population: PolicyPopulation, scores: torch.Tensor, ids: torch.Tensor, name: str
    ) -> CuratedDataset:
        """Keep the policies ``ids`` of ``population`` (e.g. from :func:`select_top`)."""
        if scores.shape != (len(population),):
            raise ValueError(
                f"scores must have shape [{len(population)}] (one per policy), "
                f"got {list(scores.shape)}."
            )
        ids = torch.as_tensor(ids, dtype=torch.long)
        return cls(population.params[ids].detach().clone(), ids, scores.detach().clone(), name)

    @property
    def scores(self) -> torch.Tensor:
        """``[D]`` scores of the kept policies."""
        return self.all_scores[self.policy_ids]

    def population(self, spec: PolicySpec, **kwargs) -> PolicyPopulation:
        """The kept policies as a :class:`PolicyPopulation`."""
        return PolicyPopulation(spec, self.params, **kwargs)

    def save(self, path: str | os.PathLike) -> None:
        """Write the dataset to directory ``path``, atomically (a complete one or none)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        TensorDict(
            params=self.params, policy_id=self.policy_ids, all_scores=self.all_scores
        ).memmap(tmp / "tensors")
        write_json_atomic(tmp / "meta.json", {"name": self.name, "size": len(self.policy_ids)})
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> CuratedDataset:
        """Read a dataset written by :meth:`save`."""
        path = Path(path)
        if not (path / "meta.json").is_file():
            raise ValueError(f"{str(path)!r} is not a curated dataset: it has no meta.json.")
        meta = json.loads((path / "meta.json").read_text())
        tensors = TensorDict.load_memmap(path / "tensors")
        return cls(
            tensors["params"].clone(),
            tensors["policy_id"].clone(),
            tensors["all_scores"].clone(),
            meta["name"],
        )
