"""The curated policy dataset D_Theta (Sec. 4 item 1), persisted beside its trajectory store.

Layout of a saved dataset::

    curated/
        meta.json     the format and its version (the same for every dataset)
        tensors.pt    the dataset: a record of the ``torch.save`` bytes of the
                      three tensors, name and sizes, with their size and SHA-256
                      (read with ``weights_only=True``)

Saving replaces ``tensors.pt`` atomically (``os.replace`` of a fully written
temporary file): that one rename is the commit, so an interrupted save leaves
the previous dataset (or, for a new one, no dataset: the directory may hold
its ``meta.json`` alone, which :meth:`CuratedDataset.is_saved` tells apart and
the next save completes), and two concurrent saves leave one of them whole. Nothing is
ever deleted. Loading reads JSON and tensors only, checks the recorded size
and checksum, and never writes. Saving refuses any existing path other than
an empty directory or a dataset alone (leftover temporary files of an
interrupted save aside); a symbolic link is followed and its target held to
the same rule.

Datasets of format version 2 (``meta.json`` holding the checksum of a plain
``tensors.pt``) are still read.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from torchrl_opc._checks import non_finite_rows
from torchrl_opc._io import (
    check_format_version,
    damaged_error,
    pack_checked,
    read_json,
    safe_torch_load,
    sha256_bytes,
    torch_save_atomic,
    unpack_checked,
    write_json_atomic,
)
from torchrl_opc.modules.policy import PolicyPopulation, PolicySpec

__all__ = ["CuratedDataset"]

META_FILE = "meta.json"
TENSORS_FILE = "tensors.pt"
FORMAT = "torchrl_opc.CuratedDataset"
FORMAT_VERSION = 3
_READ_VERSIONS = (2, 3)
OWN_FILES = (META_FILE, TENSORS_FILE)
_TMP_FILE = re.compile(r"\.(meta\.json|tensors\.pt)\.[^/]+\.tmp")  # of an atomic write
_META = {"format": FORMAT, "format_version": FORMAT_VERSION}
_REMEDY = "delete it and curate again"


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
        >>> tmp = tempfile.TemporaryDirectory()
        >>> path = tmp.name + "/curated"
        >>> data.save(path)
        >>> loaded = CuratedDataset.load(path)
        >>> loaded.params.shape, loaded.policy_ids.tolist() == data.policy_ids.tolist()
        (torch.Size([2, 1412]), True)
        >>> len(loaded.population(spec))
        2
        >>> tmp.cleanup()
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
        nan_scores = scores.isnan().nonzero().flatten()
        if len(nan_scores):
            raise ValueError(
                f"scores must not be NaN, got NaN for policies {nan_scores[:8].tolist()}: "
                "their scoring failed."
            )
        params = population.params[ids].detach().clone()
        bad = non_finite_rows(params)
        if len(bad):
            raise ValueError(
                f"the policies {ids[bad][:8].tolist()} have NaN or infinite parameters: a dataset "
                "holds finite policies only (load would refuse it)."
            )
        return cls(params, ids, scores.detach().clone(), name)

    @property
    def scores(self) -> torch.Tensor:
        """``[D]`` scores of the kept policies."""
        return self.all_scores[self.policy_ids]

    def population(self, spec: PolicySpec, **kwargs) -> PolicyPopulation:
        """The kept policies as a :class:`PolicyPopulation`."""
        return PolicyPopulation(spec, self.params, **kwargs)

    @staticmethod
    def check_replaceable(path: Path) -> None:
        """Refuse to replace ``path`` unless it is an empty directory or a dataset alone.

        Leftover temporary files of an interrupted save count as the dataset's own.
        """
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
        foreign = [
            name for name in contents if name not in OWN_FILES and not _TMP_FILE.fullmatch(name)
        ]
        if foreign:
            raise ValueError(
                f"the curated dataset in {str(path)!r} also holds files it did not write "
                f"({foreign[:8]}); refusing to replace it: move them away, or choose another "
                "path."
            )

    @staticmethod
    def is_saved(path: str | os.PathLike) -> bool:
        """Whether a save into ``path`` committed (its ``tensors.pt`` exists).

        ``False`` for a directory a save was interrupted in before its commit
        (a kill or a full disk between ``meta.json`` and ``tensors.pt``): it
        holds no dataset, and :meth:`save` may write there again. Says nothing
        of damage: :meth:`load` checks that.
        """
        return (Path(path) / TENSORS_FILE).is_file()

    def save(self, path: str | os.PathLike) -> None:
        """Write the dataset to directory ``path``, atomically (a complete one or none).

        ``tensors.pt`` (the whole dataset, with its checksum) is replaced by one
        atomic rename: an interrupted save leaves the previous dataset loadable,
        and leaves no other directory or file behind (but, if killed outright,
        a hidden temporary file, which the next save tolerates). Nothing is
        deleted. An existing ``path`` is written to only if it is an empty
        directory or a dataset saved by :meth:`save` holding nothing else; a
        symbolic link is resolved first, and its target held to that rule.

        Raises:
            ValueError: if ``path`` (or the target of the link) exists and is
                anything else (nothing is written).
        """
        path = Path(path)
        if path.is_symlink():
            target = path.resolve()
            if not target.exists():
                raise ValueError(
                    f"{str(path)!r} is a symbolic link to {str(target)!r}, which does not "
                    "exist; refusing to save a curated dataset through it: choose another path."
                )
            path = target
        old_meta = None
        if path.exists():
            self.check_replaceable(path)
            if (path / META_FILE).is_file():
                old_meta = read_json(path / META_FILE, "curated dataset's metadata")
        path.mkdir(parents=True, exist_ok=True)
        record = pack_checked(FORMAT, FORMAT_VERSION, self._tensors())
        if old_meta is None or old_meta.get("format_version") == FORMAT_VERSION:
            if old_meta != _META:  # a new dataset: mark the directory as one first
                write_json_atomic(path / META_FILE, _META)
            torch_save_atomic(path / TENSORS_FILE, record)  # the commit
        else:  # an older dataset: its meta.json must keep describing its tensors.pt
            torch_save_atomic(path / TENSORS_FILE, record)  # the commit (read by content)
            write_json_atomic(path / META_FILE, _META)

    def _tensors(self) -> dict[str, Any]:
        """What ``tensors.pt`` records: the tensors, the name and the sizes."""
        return {
            "name": self.name,
            "size": len(self.policy_ids),
            "num_policies": len(self.all_scores),
            "params": self.params.detach().cpu().contiguous(),
            "policy_id": self.policy_ids.detach().cpu().to(torch.long).contiguous(),
            "all_scores": self.all_scores.detach().cpu().contiguous(),
        }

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
        what = f"the curated dataset in {str(path)!r}"

        def damaged(file: Path, problem: str) -> ValueError:
            return damaged_error(file, problem, what, _REMEDY)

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
        version = meta.get("format_version")
        if version not in _READ_VERSIONS or isinstance(version, bool):
            check_format_version(meta_file, version, FORMAT_VERSION)
        tensors_file = path / TENSORS_FILE
        if not tensors_file.is_file():
            raise ValueError(
                f"{str(path)!r} holds no curated dataset: it has its {META_FILE} but no "
                f"{TENSORS_FILE}, so a save there was interrupted before it completed (a kill "
                "or a full disk); save (or curate) into it again."
            )
        payload = tensors_file.read_bytes()
        record = None
        if version == 2:  # meta.json records the size and checksum of a plain tensors.pt
            files = meta.get("files")
            record = files.get(TENSORS_FILE) if isinstance(files, dict) else None
            if not isinstance(record, dict) or not isinstance(meta.get("name"), str):
                raise damaged(meta_file, "is malformed")
        if record is not None and (len(payload), sha256_bytes(payload)) == (
            record.get("size"),
            record.get("sha256"),
        ):
            tensors = safe_torch_load(payload, "curated dataset's tensors", name=str(tensors_file))
            if isinstance(tensors, dict):
                tensors = {
                    **tensors,
                    "name": meta["name"],
                    "size": meta.get("size"),
                    "num_policies": meta.get("num_policies"),
                }
        else:  # a dataset saved by this version (also under an older meta.json, mid-save)
            outer = safe_torch_load(payload, "curated dataset's tensors", name=str(tensors_file))
            if record is not None and not (isinstance(outer, dict) and "payload" in outer):
                if len(payload) != record.get("size"):
                    raise damaged(
                        tensors_file,
                        f"has {len(payload)} bytes, expected {record.get('size')} "
                        "(truncated or overwritten)",
                    )
                raise damaged(tensors_file, f"does not match its SHA-256 in {META_FILE}")
            tensors = unpack_checked(
                tensors_file, outer, FORMAT, FORMAT_VERSION, "a curated dataset", _REMEDY
            )
        return cls._from_tensors(tensors_file, tensors, damaged)

    @classmethod
    def _from_tensors(cls, tensors_file: Path, tensors: Any, damaged) -> CuratedDataset:
        """The dataset ``tensors_file`` holds, checked (shapes, sizes, ids, finite values)."""
        if not isinstance(tensors, dict) or not all(
            isinstance(tensors.get(key), torch.Tensor)
            for key in ("params", "policy_id", "all_scores")
        ):
            raise damaged(tensors_file, "does not hold params, policy_id and all_scores")
        if not isinstance(tensors.get("name"), str):
            raise damaged(tensors_file, "holds no dataset name")
        params, all_scores = tensors["params"], tensors["all_scores"]
        if all_scores.ndim != 1 or tensors.get("num_policies") != len(all_scores):
            raise damaged(
                tensors_file,
                f"holds all_scores of shape {list(all_scores.shape)}, expected one score per "
                f"policy of the population ({tensors.get('num_policies')!r} policies)",
            )
        try:
            ids = _check_ids(tensors["policy_id"], len(all_scores))
        except ValueError as error:
            raise damaged(tensors_file, f"holds bad policy ids ({error})") from None
        if params.ndim != 2 or len(params) != len(ids) or len(ids) != tensors.get("size"):
            raise damaged(
                tensors_file,
                f"holds params {list(params.shape)} for {len(ids)} ids (a dataset of "
                f"{tensors.get('size')!r} policies)",
            )
        if not params.is_floating_point() or not torch.isfinite(params).all():
            raise damaged(tensors_file, "holds NaN, infinite or non-float params")
        return cls(params, ids, all_scores, tensors["name"])
