"""The curated policy dataset D_Theta (Sec. 4 item 1), persisted beside its trajectory store.

Layout of a saved dataset::

    curated/
        meta.json     format, name, sizes, and the size and SHA-256 of tensors.pt
        tensors.pt    ``torch.save`` of the three tensors (read with ``weights_only=True``)

Loading reads JSON and tensors only, checks the recorded size and checksum,
and never writes. Saving never deletes what it did not write: it replaces an
existing dataset directory (one with this format's ``meta.json`` and nothing
else) and refuses any other existing path.
"""

from __future__ import annotations

import io
import os
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path

import torch

from torchrl_opc._io import (
    read_json,
    safe_torch_load,
    sha256_bytes,
    write_bytes_atomic,
    write_json_atomic,
)
from torchrl_opc.modules.policy import PolicyPopulation, PolicySpec

__all__ = ["CuratedDataset"]

META_FILE = "meta.json"
TENSORS_FILE = "tensors.pt"
FORMAT = "torchrl_opc.CuratedDataset"
FORMAT_VERSION = 2
_OWN_FILES = (META_FILE, TENSORS_FILE)


def _check_ids(ids: object, num_policies: int) -> torch.Tensor:
    """``ids`` as distinct int64 indices in ``[0, num_policies)``, else a ``ValueError``."""
    try:
        tensor = torch.as_tensor(ids)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(
            f"ids must be integer policy indices, got {type(ids).__name__} {ids!r}."
        ) from None
    if tensor.ndim != 1 or not len(tensor):
        raise ValueError(f"ids must be a non-empty 1-D sequence, got shape {list(tensor.shape)}.")
    if tensor.dtype == torch.bool or tensor.is_floating_point() or tensor.is_complex():
        raise ValueError(f"ids must be integer policy indices, got dtype {tensor.dtype}: {ids!r}.")
    tensor = tensor.to(torch.long)
    bad = tensor[(tensor < 0) | (tensor >= num_policies)]
    if len(bad):
        raise ValueError(
            f"ids must be in [0, {num_policies}) (the population's policies), "
            f"got {bad[:8].tolist()}."
        )
    values, counts = tensor.unique(return_counts=True)
    if (counts > 1).any():
        raise ValueError(f"ids must be distinct, got duplicates {values[counts > 1][:8].tolist()}.")
    return tensor


def _remove_own_files(directory: Path) -> None:
    """Delete the files a dataset save writes in ``directory``, then it if empty."""
    for name in _OWN_FILES:
        (directory / name).unlink(missing_ok=True)
    try:
        directory.rmdir()
    except OSError:  # not empty: something else is in it, leave it
        pass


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
        """Keep the policies ``ids`` of ``population`` (e.g. from :func:`select_top`).

        Raises:
            ValueError: if ``scores`` is not one score per policy, or ``ids`` are
                not distinct integer indices of the population's policies.
        """
        if not isinstance(scores, torch.Tensor) or scores.shape != (len(population),):
            raise ValueError(
                f"scores must be a tensor of shape [{len(population)}] (one per policy), "
                f"got {list(scores.shape) if isinstance(scores, torch.Tensor) else scores!r}."
            )
        if not isinstance(name, str):
            raise ValueError(f"name must be a str, got {type(name).__name__}.")
        ids = _check_ids(ids, len(population))
        return cls(population.params[ids].detach().clone(), ids, scores.detach().clone(), name)

    @property
    def scores(self) -> torch.Tensor:
        """``[D]`` scores of the kept policies."""
        return self.all_scores[self.policy_ids]

    def population(self, spec: PolicySpec, **kwargs) -> PolicyPopulation:
        """The kept policies as a :class:`PolicyPopulation`."""
        return PolicyPopulation(spec, self.params, **kwargs)

    @staticmethod
    def _check_replaceable(path: Path) -> None:
        """Refuse to replace ``path`` unless it is an empty directory or a dataset alone."""
        if not path.is_dir():
            raise ValueError(
                f"{str(path)!r} exists and is not a directory; refusing to replace it with a "
                "curated dataset: choose another path."
            )
        contents = sorted(p.relative_to(path).as_posix() for p in path.rglob("*"))
        if not contents:
            return
        meta = None
        if (path / META_FILE).is_file():
            try:
                meta = read_json(path / META_FILE, "curated dataset's metadata")
            except ValueError:
                meta = None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ValueError(
                f"{str(path)!r} exists and is not a curated dataset saved by this torchrl_opc "
                f"(no {FORMAT!r} {META_FILE}); refusing to replace it and its contents: "
                "choose another path, or move them away yourself."
            )
        foreign = [name for name in contents if name not in _OWN_FILES]
        if foreign:
            raise ValueError(
                f"the curated dataset in {str(path)!r} also holds files it did not write "
                f"({foreign[:8]}); refusing to replace it: move them away, or choose another "
                "path."
            )

    def save(self, path: str | os.PathLike) -> None:
        """Write the dataset to directory ``path``, atomically (a complete one or none).

        The dataset is written to a new directory beside ``path``, then renamed
        onto it. An existing ``path`` is replaced only if it is an empty
        directory or a dataset saved by :meth:`save` holding nothing else.

        Raises:
            ValueError: if ``path`` exists and is anything else (nothing is deleted).
        """
        path = Path(path)
        if path.exists() or path.is_symlink():
            self._check_replaceable(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        buffer = io.BytesIO()
        torch.save(
            {
                "params": self.params.detach().cpu().contiguous(),
                "policy_id": self.policy_ids.detach().cpu().to(torch.long).contiguous(),
                "all_scores": self.all_scores.detach().cpu().contiguous(),
            },
            buffer,
        )
        payload = buffer.getvalue()
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "size": len(self.policy_ids),
            "num_policies": len(self.all_scores),
            "files": {TENSORS_FILE: {"size": len(payload), "sha256": sha256_bytes(payload)}},
        }
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        try:
            write_bytes_atomic(tmp / TENSORS_FILE, payload)
            write_json_atomic(tmp / META_FILE, meta)
            if path.exists():
                backup = path.parent / f".{path.name}.replaced-{uuid.uuid4().hex}"
                os.rename(path, backup)
                try:
                    os.rename(tmp, path)
                except BaseException:
                    os.rename(backup, path)
                    raise
                _remove_own_files(backup)
            else:
                os.rename(tmp, path)
        except BaseException:
            _remove_own_files(tmp)
            raise

    @classmethod
    def load(cls, path: str | os.PathLike) -> CuratedDataset:
        """Read a dataset written by :meth:`save` (JSON and tensors only; nothing is written).

        Raises:
            ValueError: if ``path`` is not a curated dataset, or it is damaged
                (the message names the file and what to do).
        """
        path = Path(path)
        meta_file = path / META_FILE
        if not meta_file.is_file():
            raise ValueError(f"{str(path)!r} is not a curated dataset: it has no {META_FILE}.")
        meta = read_json(meta_file, "curated dataset's metadata")

        def damaged(problem: str) -> ValueError:
            return ValueError(
                f"{problem}: the curated dataset in {str(path)!r} is damaged; delete it and "
                "curate again."
            )

        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            if isinstance(meta, dict) and "format" not in meta and "name" in meta:
                raise ValueError(
                    f"{str(path)!r} is a curated dataset of an older torchrl_opc (TensorDict "
                    "memmap), which this version does not read because loading it could run "
                    "code: delete it and curate again."
                )
            raise ValueError(
                f"{str(path)!r} is not a curated dataset: {META_FILE} has no format {FORMAT!r}."
            )
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{str(meta_file)!r} has format_version {meta.get('format_version')!r}; this "
                f"torchrl_opc reads version {FORMAT_VERSION}: use the torchrl_opc that wrote it."
            )
        files = meta.get("files")
        record = files.get(TENSORS_FILE) if isinstance(files, dict) else None
        if not isinstance(record, dict) or not isinstance(meta.get("name"), str):
            raise damaged(f"{str(meta_file)!r} is malformed")
        tensors_file = path / TENSORS_FILE
        if not tensors_file.is_file():
            raise damaged(f"{str(tensors_file)!r} is missing")
        payload = tensors_file.read_bytes()
        if len(payload) != record.get("size"):
            raise damaged(
                f"{str(tensors_file)!r} has {len(payload)} bytes, expected {record.get('size')} "
                "(truncated or overwritten)"
            )
        if sha256_bytes(payload) != record.get("sha256"):
            raise damaged(f"{str(tensors_file)!r} does not match its SHA-256 in {META_FILE}")
        tensors = safe_torch_load(payload, "curated dataset's tensors", name=str(tensors_file))
        if not isinstance(tensors, dict) or not all(
            isinstance(tensors.get(key), torch.Tensor)
            for key in ("params", "policy_id", "all_scores")
        ):
            raise damaged(f"{str(tensors_file)!r} does not hold params, policy_id and all_scores")
        params, all_scores = tensors["params"], tensors["all_scores"]
        try:
            ids = _check_ids(tensors["policy_id"], len(all_scores))
        except ValueError as error:
            raise damaged(f"{str(tensors_file)!r}: {error}") from None
        if params.ndim != 2 or len(params) != len(ids) or len(ids) != meta.get("size"):
            raise damaged(
                f"{str(tensors_file)!r} holds params {list(params.shape)} for {len(ids)} ids "
                f"({META_FILE} says {meta.get('size')})"
            )
        return cls(params, ids, all_scores, meta["name"])
