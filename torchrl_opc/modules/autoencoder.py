"""The policy-parameter autoencoder of latent behavior compression (App. E).

The encoder ``f_xi`` maps a standardized policy parameter vector (``num_params``
entries) through fully connected layers of 25 and 10 units to a latent code
of ``latent_dim`` entries; the decoder ``g_zeta`` mirrors it
(``latent_dim -> 10 -> 25 -> num_params``) and
undoes the standardization. Hidden layers use ELU; both output layers are linear.
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_opc._checks import check_positive_int

__all__ = ["HIDDEN_SIZES", "PolicyAutoencoder"]

HIDDEN_SIZES = (25, 10)
"""Encoder hidden widths (App. E); the decoder uses them reversed."""


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(fan_in, fan_out))
        if i < len(sizes) - 2:
            layers.append(nn.ELU())
    return nn.Sequential(*layers)


class PolicyAutoencoder(nn.Module):
    """Symmetric MLP autoencoder of policy parameter vectors (App. E).

    Parameters are standardized per coordinate with the dataset's mean and
    standard deviation (buffers ``param_mean`` and ``param_std``, saved in the
    ``state_dict``), encoded ``num_params -> 25 -> 10 -> latent_dim`` and decoded
    ``latent_dim -> 10 -> 25 -> num_params``
    with ELU between layers and no activation on either output; :meth:`decode`
    returns parameters in the original, unstandardized space. Without statistics
    the standardization is the identity (mean 0, std 1); set them from a dataset
    with :meth:`from_dataset` or :meth:`set_standardization`.

    The decoder's last layer is linear, so every reconstruction lies in an
    affine subspace of parameter space of dimension at most the last hidden
    width (25 for App. E's widths): ``hidden_sizes`` widens it.

    Args:
        num_params: the size of a flat policy parameter vector.
        latent_dim: the bottleneck size (the paper uses 1, 2, 3, 5 or 8).
        hidden_sizes: the encoder's hidden widths, the decoder's reversed
            (default App. E's ``(25, 10)``).
        param_mean: ``[num_params]`` per-coordinate mean of the dataset (default zeros).
        param_std: ``[num_params]`` per-coordinate positive standard deviation (default ones).

    Raises:
        TypeError: if a size is not an int or a statistic not a tensor.
        ValueError: if a size is below 1 or a statistic is not a finite ``[num_params]``
            float tensor (``param_std`` also strictly positive).

    Examples:
        >>> import torch
        >>> from torchrl_opc.modules.autoencoder import PolicyAutoencoder
        >>> _ = torch.manual_seed(0)
        >>> dataset = torch.randn(64, 100) * 3 + 1  # 64 policies of 100 parameters
        >>> ae = PolicyAutoencoder.from_dataset(dataset, latent_dim=2)
        >>> ae.encode(dataset).shape, ae.decode(torch.zeros(2)).shape, ae(dataset).shape
        (torch.Size([64, 2]), torch.Size([100]), torch.Size([64, 100]))
        >>> [m.out_features for m in ae.encoder if isinstance(m, torch.nn.Linear)]
        [25, 10, 2]
        >>> [m.out_features for m in ae.decoder if isinstance(m, torch.nn.Linear)]
        [10, 25, 100]
    """

    param_mean: torch.Tensor
    param_std: torch.Tensor

    def __init__(
        self,
        num_params: int,
        latent_dim: int,
        *,
        hidden_sizes: tuple[int, ...] = HIDDEN_SIZES,
        param_mean: torch.Tensor | None = None,
        param_std: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.num_params = check_positive_int("num_params", num_params)
        self.latent_dim = check_positive_int("latent_dim", latent_dim)
        if not isinstance(hidden_sizes, tuple | list):
            raise TypeError(
                f"hidden_sizes must be a tuple of ints, got {type(hidden_sizes).__name__}."
            )
        self.hidden_sizes = tuple(check_positive_int("hidden_sizes", h) for h in hidden_sizes)
        self.encoder = _mlp([num_params, *self.hidden_sizes, latent_dim])
        self.decoder = _mlp([latent_dim, *reversed(self.hidden_sizes), num_params])
        self.register_buffer("param_mean", torch.zeros(num_params))
        self.register_buffer("param_std", torch.ones(num_params))
        if param_mean is not None or param_std is not None:
            mean = self.param_mean if param_mean is None else param_mean
            std = self.param_std if param_std is None else param_std
            self._set_stats(mean, std, "param_mean", "param_std")

    def _set_stats(
        self, mean: torch.Tensor, std: torch.Tensor, mean_name: str, std_name: str
    ) -> None:
        for name, value in ((mean_name, mean), (std_name, std)):
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}.")
            if value.shape != (self.num_params,) or not value.is_floating_point():
                raise ValueError(
                    f"{name} must be a float tensor [{self.num_params}], "
                    f"got {value.dtype} {list(value.shape)}."
                )
            if not torch.isfinite(value).all():
                raise ValueError(f"{name} must be finite.")
        if not (std > 0).all():
            raise ValueError(f"{std_name} must be strictly positive.")
        with torch.no_grad():
            self.param_mean.copy_(mean)
            self.param_std.copy_(std)

    @classmethod
    def from_dataset(
        cls,
        params: torch.Tensor,
        latent_dim: int,
        *,
        hidden_sizes: tuple[int, ...] = HIDDEN_SIZES,
    ) -> PolicyAutoencoder:
        """An autoencoder standardizing with the statistics of a ``[D, num_params]`` dataset.

        Args:
            params: ``[D, num_params]`` flat parameters of the ``D`` dataset policies.
            latent_dim: the bottleneck size.
            hidden_sizes: the hidden widths (see the class).

        Returns:
            A new :class:`PolicyAutoencoder` with ``num_params = params.shape[1]`` and its
            statistics set by :meth:`set_standardization`.

        Examples:
            >>> import torch
            >>> from torchrl_opc.modules.autoencoder import PolicyAutoencoder
            >>> ae = PolicyAutoencoder.from_dataset(torch.tensor([[0.0, 1.0], [2.0, 1.0]]), 1)
            >>> ae.param_mean.tolist(), ae.param_std.tolist()
            ([1.0, 1.0], [1.0, 1.0])
        """
        if not isinstance(params, torch.Tensor):
            raise TypeError(f"params must be a torch.Tensor, got {type(params).__name__}.")
        if params.ndim != 2 or not params.is_floating_point():
            raise ValueError(
                "params must be a float tensor [D, num_params], got "
                f"{params.dtype} {list(params.shape)}."
            )
        if params.shape[1] < 1:
            raise ValueError(f"params must have at least one column, got {list(params.shape)}.")
        module = cls(params.shape[1], latent_dim, hidden_sizes=hidden_sizes)
        module.set_standardization(params)
        return module

    def set_standardization(self, params: torch.Tensor) -> PolicyAutoencoder:
        """Set ``param_mean`` / ``param_std`` to the per-coordinate statistics of a dataset.

        The standard deviation is the population one (``correction=0``, unit
        variance after standardization); constant coordinates get ``std = 1``, so
        they are only centered.

        Args:
            params: ``[D, num_params]`` flat parameters of ``D >= 1`` dataset policies.

        Returns:
            ``self``.

        Raises:
            TypeError: if ``params`` is not a tensor.
            ValueError: if ``params`` is not a finite float ``[D, num_params]`` tensor with
                ``D >= 1``.

        Examples:
            >>> import torch
            >>> from torchrl_opc.modules.autoencoder import PolicyAutoencoder
            >>> data = torch.tensor([[0.0, 5.0], [4.0, 5.0]])
            >>> ae = PolicyAutoencoder(2, 1).set_standardization(data)
            >>> ae.standardize(data).tolist()
            [[-1.0, 0.0], [1.0, 0.0]]
        """
        if not isinstance(params, torch.Tensor):
            raise TypeError(f"params must be a torch.Tensor, got {type(params).__name__}.")
        if (
            params.ndim != 2
            or params.shape[0] < 1
            or params.shape[1] != self.num_params
            or not params.is_floating_point()
        ):
            raise ValueError(
                f"params must be a float tensor [D, {self.num_params}] with D >= 1, "
                f"got {params.dtype} {list(params.shape)}."
            )
        if not torch.isfinite(params).all():
            raise ValueError("params must be finite.")
        data = params.detach().to(self.param_mean.dtype)
        mean = data.mean(0)
        std = data.std(0, correction=0)
        std = torch.where(std > 0, std, torch.ones_like(std))
        self._set_stats(
            mean.to(self.param_mean.device), std.to(self.param_std.device), "params", "params"
        )
        return self

    def _check_input(self, name: str, value: object, size: int) -> torch.Tensor:
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}.")
        if value.ndim < 1 or value.shape[-1] != size or not value.is_floating_point():
            raise ValueError(
                f"{name} must be a float tensor [..., {size}], "
                f"got {value.dtype} {list(value.shape)}."
            )
        return value

    def standardize(self, params: torch.Tensor) -> torch.Tensor:
        """``(params - param_mean) / param_std``, coordinate-wise.

        Args:
            params: ``[..., num_params]`` parameters in the original space.

        Returns:
            ``[..., num_params]`` standardized parameters.

        Examples:
            >>> import torch
            >>> from torchrl_opc.modules.autoencoder import PolicyAutoencoder
            >>> std = torch.full((2,), 2.0)
            >>> ae = PolicyAutoencoder(2, 1, param_mean=torch.ones(2), param_std=std)
            >>> ae.standardize(torch.tensor([3.0, 1.0])).tolist()
            [1.0, 0.0]
        """
        params = self._check_input("params", params, self.num_params)
        return (params - self.param_mean) / self.param_std

    def unstandardize(self, params: torch.Tensor) -> torch.Tensor:
        """``params * param_std + param_mean``, the inverse of :meth:`standardize`.

        Args:
            params: ``[..., num_params]`` standardized parameters.

        Returns:
            ``[..., num_params]`` parameters in the original space.

        Examples:
            >>> import torch
            >>> from torchrl_opc.modules.autoencoder import PolicyAutoencoder
            >>> std = torch.full((2,), 2.0)
            >>> ae = PolicyAutoencoder(2, 1, param_mean=torch.ones(2), param_std=std)
            >>> ae.unstandardize(torch.tensor([1.0, 0.0])).tolist()
            [3.0, 1.0]
        """
        params = self._check_input("params", params, self.num_params)
        return params * self.param_std + self.param_mean

    def encode(self, params: torch.Tensor) -> torch.Tensor:
        """The latent code ``f_xi(params)`` of parameters in the original space.

        Args:
            params: ``[..., num_params]`` flat policy parameters.

        Returns:
            ``[..., latent_dim]`` latent codes.

        Examples:
            >>> import torch
            >>> from torchrl_opc.modules.autoencoder import PolicyAutoencoder
            >>> PolicyAutoencoder(30, 3).encode(torch.randn(4, 30)).shape
            torch.Size([4, 3])
        """
        return self.encoder(self.standardize(params))

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """The parameters ``g_zeta(latent)``, in the original (unstandardized) space.

        Args:
            latent: ``[..., latent_dim]`` latent codes.

        Returns:
            ``[..., num_params]`` flat policy parameters.

        Examples:
            >>> import torch
            >>> from torchrl_opc.modules.autoencoder import PolicyAutoencoder
            >>> PolicyAutoencoder(30, 3).decode(torch.zeros(5, 3)).shape
            torch.Size([5, 30])
        """
        latent = self._check_input("latent", latent, self.latent_dim)
        return self.unstandardize(self.decoder(latent))

    def forward(self, params: torch.Tensor) -> torch.Tensor:
        """The reconstruction ``(g_zeta o f_xi)(params)``, in the original space.

        Args:
            params: ``[..., num_params]`` flat policy parameters.

        Returns:
            ``[..., num_params]`` reconstructed parameters.

        Examples:
            >>> import torch
            >>> from torchrl_opc.modules.autoencoder import PolicyAutoencoder
            >>> PolicyAutoencoder(30, 3)(torch.randn(4, 30)).shape
            torch.Size([4, 30])
        """
        return self.decode(self.encode(params))

    def extra_repr(self) -> str:
        """The sizes, shown by ``repr``."""
        return f"num_params={self.num_params}, latent_dim={self.latent_dim}"
