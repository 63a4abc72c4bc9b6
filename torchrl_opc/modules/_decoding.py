"""Decoding latent codes on the decoder's device: modules that move keep working.

A decoder moved to a GPU (``autoencoder.to("cuda")``) decodes there, and its
policies come back to the codes' device (the CPU, where the envs run).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from torchrl_opc._checks import non_finite_rows


def decoder_device(decoder: Callable[[torch.Tensor], torch.Tensor]) -> torch.device | None:
    """The device of a decoder's parameters: a module's, or a bound method's module's.

    ``None`` for a plain function or a module without parameters (it decodes where
    the codes are).
    """
    module = decoder if isinstance(decoder, nn.Module) else getattr(decoder, "__self__", None)
    if not isinstance(module, nn.Module):
        return None
    first = next(module.parameters(), None)
    return None if first is None else first.device


def decode_codes(
    decoder: Callable[[torch.Tensor], torch.Tensor], codes: torch.Tensor
) -> torch.Tensor:
    """``decoder(codes)`` without gradient, on the decoder's device, returned on the codes'.

    Examples:
        >>> from torchrl_opc.modules import PolicyAutoencoder
        >>> ae = PolicyAutoencoder(10, latent_dim=2)
        >>> decode_codes(ae.decode, torch.zeros(3, 2)).shape
        torch.Size([3, 10])
    """
    device = decoder_device(decoder)
    with torch.no_grad():
        params = decoder(codes if device is None else codes.to(device))
    bad = non_finite_rows(params)
    if len(bad):
        raise ValueError(
            f"the decoder gave NaN or infinite parameters for {len(bad)} of "
            f"{len(params)} codes (first: {codes[bad[0]].tolist()}): such a policy cannot act."
        )
    return params.to(codes.device)
