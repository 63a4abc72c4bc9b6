"""Device-agnostic pieces, tested on the CPU: a GPU run is untested until one is available.

The on-device neighbor search is tested against the tree in test_objectives_functional.py.
"""

import torch
from tensordict import TensorDict
from torch import nn

from torchrl_opc._checks import available_memory
from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicySpec
from torchrl_opc.modules._decoding import decode_codes, decoder_device
from torchrl_opc.objectives import OccupancyKLLoss
from torchrl_opc.trainers import CompressionTrainer

SPEC = PolicySpec(obs_low=(-1.0, -1.0), obs_high=(1.0, 1.0), action_dim=1, hidden=(4,))


class _MetaDecoder(nn.Module):
    """A decoder whose weights live on the meta device; it records where it is called."""

    def __init__(self) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(2, SPEC.num_params, device="meta"))
        self.seen: list[torch.device] = []

    def forward(self, codes: torch.Tensor) -> torch.Tensor:
        self.seen.append(codes.device)
        return torch.zeros(codes.shape[0], SPEC.num_params)  # as if copied back


def test_codes_are_decoded_on_the_decoders_device():
    decoder = _MetaDecoder()
    assert decoder_device(decoder) == torch.device("meta")
    assert decoder_device(PolicyAutoencoder(10, 2).decode) == torch.device("cpu")
    assert decoder_device(lambda codes: codes) is None
    params = decode_codes(decoder, torch.zeros(3, 2))
    assert decoder.seen == [torch.device("meta")] and params.device == torch.device("cpu")
    actor = LatentDecoderActor(decoder, SPEC, torch.zeros(2, 2))
    assert decoder.seen[-1] == torch.device("meta") and actor.population.params.device.type == "cpu"


def test_memory_check_reads_the_devices_memory(monkeypatch):
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device: (123, 456))
    assert available_memory(torch.device("cuda", 0)) == 123
    assert available_memory(torch.device("meta")) is None
    assert available_memory(torch.device("cpu")) > 0


def _dataset(n: int = 8) -> TensorDict:
    gen = torch.Generator().manual_seed(0)
    return TensorDict(
        params=torch.randn(n, SPEC.num_params, generator=gen),
        observation=torch.rand(n, 2, 6, 2, generator=gen) * 2 - 1,
        action=torch.rand(n, 2, 6, 1, generator=gen) * 2 - 1,
        collector=TensorDict(mask=torch.ones(n, 2, 6, dtype=torch.bool)),
        batch_size=[n],
    )


def test_compression_trainer_device_moves_the_loss_and_each_batch():
    """On the meta device (no GPU here): the loss module, the held-out batch and every
    mini-batch are moved there before ``prepare``; CPU-to-CPU could not tell."""
    data = _dataset()
    ae = PolicyAutoencoder.from_dataset(data["params"], latent_dim=2)
    trainer = CompressionTrainer(
        OccupancyKLLoss(ae, SPEC, k=4),
        data,
        batch_size=3,
        inner_steps=2,
        iterations=4,
        progress=False,
        device="meta",
        eval_batch=data[:3],
    )
    meta = torch.device("meta")
    assert {t.device for t in [*ae.parameters(), *ae.buffers()]} == {meta}  # moved in place
    assert {t.device for t in trainer.eval_batch.values(True, True)} == {meta}
    batch = next(iter(trainer.collector))  # a mini-batch as the trainer draws it, on the CPU
    moved = []
    trainer._prepare = lambda policies: moved.append(policies) or policies  # prepare's input
    trainer._process_batch_hook(batch)  # TorchRL's batch_process ops, in their order
    assert len(moved) == 1 and {t.device for t in moved[0].values(True, True)} == {meta}
