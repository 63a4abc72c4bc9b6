"""A TorchRL actor that acts with the policies a frozen decoder makes of latent codes."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_opc.modules._decoding import decode_codes
from torchrl_opc.modules.autoencoder import PolicyAutoencoder
from torchrl_opc.modules.policy import PolicyPopulation, PolicySpec

__all__ = ["LatentDecoderActor"]


class LatentDecoderActor(TensorDictModuleBase):
    """Acting policies ``g(z)`` of latent codes ``z`` (Sec. 3 item 3, Sec. 4 item 3).

    The decoder ``g`` is frozen: codes are decoded under ``torch.no_grad`` into a
    :class:`~torchrl_opc.modules.PolicyPopulation`, which then acts as any
    TorchRL policy (deterministic mean actions by default, as the paper rolls
    out). The codes come from one of two places:

    * :meth:`set_latent` with ``[B, latent_dim]`` codes, decoded once and kept until
      the next call: in a batched env of ``num_slots = B * r`` slots, slot ``j`` is
      acted on by code ``j // r`` (policy-major, as ``PolicyPopulation``). With
      one code it is an ordinary policy for ``env.rollout`` or TorchRL's
      ``Collector``; PGPE writes each new generation here.
    * an entry ``latent_key`` of the input tensordict, ``[*batch, latent_dim]``: every
      slot decodes its own code at every call.

    Its ``state_dict`` holds the decoder's weights and the codes of
    :meth:`set_latent` (extra state); the decoded population is derived from them,
    decoded again after ``load_state_dict``, so a fresh actor loads it.

    Args:
        decoder: a :class:`~torchrl_opc.modules.PolicyAutoencoder` (its
            :meth:`~torchrl_opc.modules.PolicyAutoencoder.decode` is used) or any
            ``nn.Module`` mapping ``[B, latent_dim]`` codes to ``[B, num_params]``.
        policy_spec: the architecture of the decoded policies.
        latent: initial codes ``[B, latent_dim]`` or ``[latent_dim]``, or ``None``.

    Keyword Args:
        latent_key: key of per-slot codes in the input.
        in_keys: the observation key.
        out_keys: the action key.
        deterministic: mean actions (default) or sampled ones.
        generator: random generator of the sampled actions.

    Examples:
        >>> import torch
        >>> from torchrl_opc.envs import make_env
        >>> from torchrl_opc.modules import LatentDecoderActor, PolicyAutoencoder, PolicySpec
        >>> spec = PolicySpec.for_env("mountain_car")
        >>> ae = PolicyAutoencoder(spec.num_params, latent_dim=2)
        >>> actor = LatentDecoderActor(ae, spec, torch.zeros(2))  # one code: one policy
        >>> make_env("mountain_car", num_envs=1, seed=0).rollout(5, actor)["action"].shape
        torch.Size([1, 5, 1])
        >>> actor.set_latent(torch.randn(4, 2))  # a generation of 4 codes, 2 env slots each
        >>> make_env("mountain_car", num_envs=8, seed=0).rollout(5, actor)["action"].shape
        torch.Size([8, 5, 1])
    """

    def __init__(
        self,
        decoder: nn.Module,
        policy_spec: PolicySpec,
        latent: torch.Tensor | None = None,
        *,
        latent_key: str | tuple[str, ...] = "latent",
        in_keys: Sequence[str | tuple[str, ...]] = ("observation",),
        out_keys: Sequence[str | tuple[str, ...]] = ("action",),
        deterministic: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(decoder, nn.Module):
            raise TypeError(f"decoder must be an nn.Module, got {type(decoder).__name__}.")
        if not isinstance(policy_spec, PolicySpec):
            raise TypeError(f"policy_spec must be a PolicySpec, got {type(policy_spec).__name__}.")
        self.decoder = decoder
        self.policy_spec = policy_spec
        self.latent_key = latent_key
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)
        self.deterministic = deterministic
        self.generator = generator
        self.latent: torch.Tensor | None = None
        self.population: PolicyPopulation | None = None
        self.register_load_state_dict_post_hook(_decode_loaded_latent)
        if latent is not None:
            self.set_latent(latent)

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """Flat parameters ``[B, num_params]`` of the codes ``[B, latent_dim]`` (no gradient).

        Decoded on the decoder's device (the actor moves with ``.to()``), returned on
        the codes'.
        """
        if not isinstance(latent, torch.Tensor) or latent.ndim != 2:
            raise ValueError(
                f"latent must be a [B, latent_dim] tensor, got {type(latent).__name__} "
                f"{list(getattr(latent, 'shape', []))}."
            )
        decoder = self.decoder
        decode = decoder.decode if isinstance(decoder, PolicyAutoencoder) else decoder
        params = decode_codes(decode, latent.float())
        if params.shape != (latent.shape[0], self.policy_spec.num_params):
            raise ValueError(
                f"the decoder must map [B, latent_dim] codes to [B, {self.policy_spec.num_params}] "
                f"parameters, got {list(params.shape)}."
            )
        return params

    def set_latent(self, latent: torch.Tensor) -> None:
        """Decode ``[B, latent_dim]`` (or one ``[latent_dim]``) codes; the actor acts with them."""
        if isinstance(latent, torch.Tensor) and latent.ndim == 1:
            latent = latent.unsqueeze(0)
        self._set_population(self._population(self.decode(latent)))
        self.latent = latent.detach().clone()

    def _set_population(self, population: PolicyPopulation | None) -> None:
        # derived from the codes and the decoder: not a submodule, so not in the state_dict
        self.__dict__["population"] = population

    def get_extra_state(self) -> dict:
        """The codes the actor acts with (the ``state_dict`` holds them beside the decoder)."""
        return {"latent": self.latent}

    def set_extra_state(self, state: dict) -> None:
        """Keep the loaded codes; they are decoded once the decoder's weights are loaded too."""
        if not isinstance(state, dict) or set(state) != {"latent"}:
            raise ValueError(
                f"a LatentDecoderActor's extra state is {{'latent': ...}}, got {state!r}."
            )
        self._loaded_latent = state["latent"]

    def _population(self, params: torch.Tensor) -> PolicyPopulation:
        return PolicyPopulation(
            self.policy_spec,
            params,
            deterministic=self.deterministic,
            generator=self.generator,
            in_keys=self.in_keys,
            out_keys=self.out_keys,
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the actions of the decoded policies (see the class docstring)."""
        latent = tensordict.get(self.latent_key, None)
        if latent is not None:
            return self._population(self.decode(latent.reshape(-1, latent.shape[-1])))(tensordict)
        if self.population is None:
            raise RuntimeError(
                f"no latent codes: call set_latent or give the input a {self.latent_key!r} entry."
            )
        return self.population(tensordict)


def _decode_loaded_latent(actor: LatentDecoderActor, incompatible_keys) -> None:
    """After ``load_state_dict``: decode the loaded codes with the loaded decoder.

    A state without codes leaves the actor without codes (and without policies).
    """
    if "_loaded_latent" not in actor.__dict__:  # no extra state was loaded (strict=False)
        return
    latent = actor.__dict__.pop("_loaded_latent")
    if latent is None:
        actor.latent = None
        actor._set_population(None)
    else:
        actor.set_latent(latent)
