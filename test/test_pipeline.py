"""Tests of the pipeline's stage functions that the sota tests do not reach."""

from __future__ import annotations

import pytest

from torchrl_opc.modules import PolicyAutoencoder, PolicySpec
from torchrl_opc.objectives import ActionKLLoss, OccupancyKLLoss
from torchrl_opc.pipeline import compression_loss, curate


def test_compression_loss_by_name() -> None:
    spec = PolicySpec.for_env("reacher")
    ae = PolicyAutoencoder(spec.num_params, 2)
    occupancy = compression_loss("occupancy_kl", ae, spec, k=7)
    assert isinstance(occupancy, OccupancyKLLoss) and occupancy.k == 7
    assert isinstance(compression_loss("action_kl", ae, spec), ActionKLLoss)
    with pytest.raises(ValueError, match="loss must be 'occupancy_kl' or 'action_kl'"):
        compression_loss("mse", ae, spec)


def test_curate_refuses_an_unknown_score(tmp_path) -> None:
    with pytest.raises(ValueError, match="score must be 'OPC' or 'APC'"):
        curate("mountain_car", tmp_path, num_policies=4, score="novelty", progress=False)


def test_curate_apc_keeps_the_top_fraction(tmp_path) -> None:
    curated = curate(
        "reacher", tmp_path, num_policies=40, fraction=0.1, score="APC", progress=False
    )
    assert len(curated.policy_ids) == 4
    assert curated.scores.min() >= curated.all_scores.sort(descending=True).values[3]
    again = curate("reacher", tmp_path, num_policies=40, fraction=0.1, score="APC", progress=False)
    assert again.policy_ids.tolist() == curated.policy_ids.tolist()  # loaded, not recomputed
