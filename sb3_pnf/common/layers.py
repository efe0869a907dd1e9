"""The ensemble linear layer: ``n_members`` independent linear layers evaluated as one batched matmul.

Used by the critic ensemble (:mod:`sb3_pnf.combo.policies`) and the dynamics ensemble (:mod:`sb3_pnf.dynamics.model`).
"""

from __future__ import annotations

import math
from typing import Any

import torch as th
from torch import nn

#: Initialisations of :class:`EnsembleLinear`:
#: ``"linear"``: as ``nn.Linear`` (Kaiming-uniform weights, uniform bias), member by member (the critics);
#: ``"trunc_normal"``: as MBPO's / OfflineRL-Kit's ensemble (truncated normal, std ``1 / (2 sqrt(in))``, zero bias).
INITS = ("linear", "trunc_normal")


class EnsembleLinear(nn.Module):
    """
    ``n_members`` independent linear layers stored as one ``(E, in, out)`` weight and one ``(E, 1, out)`` bias.

    Input ``(E', N, in)`` (one batch per selected member) or ``(N, in)`` (the same batch for all of them) ->
    output ``(E', N, out)``.

    :param in_features: input size
    :param out_features: output size
    :param n_members: number of members ``E``
    :param weight_decay: coefficient of this layer's L2 penalty ``0.5 * wd * ||W||^2`` (see :meth:`decay_loss`)
    :param init: one of :data:`INITS`
    """

    def __init__(
        self, in_features: int, out_features: int, n_members: int, weight_decay: float = 0.0, init: str = "linear"
    ) -> None:
        super().__init__()
        if init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {init!r}.")
        self.in_features, self.out_features, self.n_members = in_features, out_features, n_members
        self.weight_decay = weight_decay
        self.init = init
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        if self.init == "trunc_normal":
            nn.init.trunc_normal_(self.weight, std=1.0 / (2.0 * math.sqrt(self.in_features)))
            nn.init.zeros_(self.bias)
            return
        bound = 1.0 / math.sqrt(self.in_features)
        for i in range(self.n_members):
            weight = th.empty(self.out_features, self.in_features)
            nn.init.kaiming_uniform_(weight, a=math.sqrt(5))
            with th.no_grad():
                self.weight[i].copy_(weight.T)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """
        :param x: ``(E', N, in)`` or a shared ``(N, in)``
        :param members: long tensor of the member indices to use (``E'`` of them); None uses all members
        :return: ``(E', N, out)``
        """
        weight, bias = self.weight, self.bias
        if members is not None:
            weight, bias = weight[members], bias[members]
        if x.ndim == 2:
            # Shared input: broadcast it to every member. Copying the narrow input is cheaper than one wide
            # (N, in) @ (in, E * out) matmul whose (N, E, out) result needs a transposing copy for the next layer
            # (measured on CPU: as fast or faster for the critics' and the dynamics' shapes, with and without grad).
            x = x.expand(weight.shape[0], *x.shape)
        if self.out_features == 1:
            return _EnsembleDot.apply(x, weight, bias)
        return th.baddbmm(bias, x, weight)

    def decay_loss(self) -> th.Tensor:
        """:return: ``0.5 * weight_decay * ||W||^2`` summed over members"""
        return 0.5 * self.weight_decay * self.weight.pow(2).sum()

    def extra_repr(self) -> str:
        return f"n_members={self.n_members}, in_features={self.in_features}, out_features={self.out_features}"


class _EnsembleDot(th.autograd.Function):
    """
    A one-output ensemble layer ``x @ w + b`` (the critics' Q-value head) as a multiply-and-sum.

    As a bmm, the forward is a matrix-vector product and its input gradient an outer product with a contraction of
    one, which BLAS runs at a few GFLOP/s: measured on CPU at the critic update's (2, 1664, 128) shape, this head's
    forward and backward took a third of the whole gradient step. Written out, each direction is one elementwise pass.
    The backward is made of differentiable operations, so double backward works as for ``baddbmm``.
    """

    @staticmethod
    def forward(ctx: Any, x: th.Tensor, weight: th.Tensor, bias: th.Tensor) -> th.Tensor:
        ctx.save_for_backward(x, weight)
        return (x * weight.transpose(1, 2)).sum(dim=-1, keepdim=True) + bias

    @staticmethod
    def backward(ctx: Any, grad: th.Tensor) -> tuple[th.Tensor | None, th.Tensor | None, th.Tensor | None]:
        x, weight = ctx.saved_tensors
        # Only what is asked for: the actor loss runs through frozen critics and needs the input gradient alone.
        need_x, need_weight, need_bias = ctx.needs_input_grad
        grad_x = grad * weight.transpose(1, 2) if need_x else None
        grad_weight = (x * grad).sum(dim=1, keepdim=True).transpose(1, 2) if need_weight else None
        grad_bias = grad.sum(dim=1, keepdim=True) if need_bias else None
        return grad_x, grad_weight, grad_bias
