"""Vectorised ensemble of Gaussian MLPs: all members are evaluated with one batched matmul per layer."""

from collections.abc import Sequence

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_pnf.common.layers import EnsembleLinear


class EnsembleGaussianMLP(nn.Module):
    """
    Ensemble of MLPs predicting a diagonal Gaussian ``(mean, logvar)`` per member.

    ``logvar`` is soft-clamped between the learnt ``min_logvar`` and ``max_logvar`` (shared by all members,
    shape ``(1, 1, out)``, init -10 / 0.5), as in PETS / MBPO / OfflineRL-Kit: the clamp keeps the NLL bounded
    while still letting the bounds move (they are pulled together by the ``logvar_loss_coef`` term).

    :param in_dim: input size
    :param out_dim: size of the predicted Gaussian
    :param n_members: number of members
    :param hidden_sizes: hidden layer widths
    :param weight_decays: L2 coefficient per linear layer, output layer included (``len(hidden_sizes) + 1`` values)
    :param activation_fn: activation between layers (SiLU, as OfflineRL-Kit)
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        n_members: int,
        hidden_sizes: Sequence[int],
        weight_decays: Sequence[float],
        activation_fn: type[nn.Module] = nn.SiLU,
    ) -> None:
        super().__init__()
        sizes = [in_dim, *hidden_sizes]
        self.layers = nn.ModuleList(
            EnsembleLinear(sizes[i], sizes[i + 1], n_members, weight_decays[i], init="trunc_normal")
            for i in range(len(hidden_sizes))
        )
        self.output_layer = EnsembleLinear(sizes[-1], 2 * out_dim, n_members, weight_decays[-1], init="trunc_normal")
        self.activation = activation_fn()
        self.max_logvar = nn.Parameter(th.full((1, 1, out_dim), 0.5))
        self.min_logvar = nn.Parameter(th.full((1, 1, out_dim), -10.0))
        self.out_dim = out_dim
        self.n_members = n_members

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        """
        :param x: ``(E', B, in)`` or shared ``(B, in)`` (already standardised)
        :param members: optional member indices (``E'`` of them), ``None`` for all
        :return: ``mean, logvar``, each ``(E', B, out_dim)``
        """
        for layer in self.layers:
            x = self.activation(layer(x, members))
        mean, logvar = self.output_layer(x, members).chunk(2, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def linear_layers(self) -> list[EnsembleLinear]:
        """:return: every ensemble layer, output layer last"""
        return [*self.layers, self.output_layer]

    def member_parameters(self) -> list[nn.Parameter]:
        """:return: the parameters indexed by member on dim 0 (weights and biases, not the shared logvar bounds)"""
        return [p for layer in self.linear_layers() for p in (layer.weight, layer.bias)]

    def decay_loss(self) -> th.Tensor:
        """:return: the summed per-layer L2 penalty"""
        return th.stack([layer.decay_loss() for layer in self.linear_layers()]).sum()
