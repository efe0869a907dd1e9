"""Policies for COMBO: SB3's SAC actor with a *vectorised* critic ensemble.

SB3's ``ContinuousCritic`` keeps its Q-networks in a ``ModuleList`` and evaluates them one after the other. COMBO's
CQL term evaluates the critics on 31 x batch_size state-action pairs per gradient step, so here all critics are one
set of stacked weights and every layer is a single batched matmul for the whole ensemble.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from sb3_pnf.common.layers import EnsembleLinear

#: The actor's and each critic's hidden widths unless ``policy_kwargs`` names others (OfflineRL-Kit's COMBO).
DEFAULT_NET_ARCH = (256, 256, 256)


class EnsembleCritic(BaseModel):
    """
    ``n_critics`` Q-networks Q(s, a) evaluated in one batched pass.

    Drop-in for SB3's ``ContinuousCritic``: ``forward`` returns a tuple of (N, 1) tensors and ``q1_forward`` the
    first one, so SB3 code keeps working; :meth:`q_values` returns the stacked (n_critics, N, 1) tensor that the
    COMBO loss uses.
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = False,
    ) -> None:
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        action_dim = int(math.prod(action_space.shape))
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        sizes = [features_dim + action_dim, *net_arch, 1]
        layers: list[nn.Module] = []
        for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
            layers.append(EnsembleLinear(n_in, n_out, n_critics, init="linear"))
            if i < len(sizes) - 2:
                # In place: a layer's backward needs its input, never its output, so the ReLU may overwrite it (one
                # pass over the (n_critics, N, width) activations and one allocation less per layer).
                layers.append(nn.ReLU(inplace=True) if activation_fn is nn.ReLU else activation_fn())
        self.q_net = nn.Sequential(*layers)

    def q_values(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q-values of all critics, (n_critics, N, 1)."""
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        return self.q_net(th.cat([features, actions], dim=-1))

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        return tuple(self.q_values(obs, actions).unbind(0))  # type: ignore[arg-type]

    def q1_forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """The first critic's Q-values (SB3's ``ContinuousCritic.q1_forward``)."""
        return self.q_values(obs, actions)[0]  # type: ignore[arg-type]


class COMBOPolicy(SACPolicy):
    """
    SAC policy (squashed Gaussian actor) with the vectorised :class:`EnsembleCritic`.

    Defaults follow the public COMBO implementations: 3 x 256 ReLU for actor and critics.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        n_critics: int = 2,
        **kwargs: Any,
    ) -> None:
        if net_arch is None:
            net_arch = list(DEFAULT_NET_ARCH)
        if kwargs.get("optimizer_class", th.optim.Adam) is th.optim.Adam and kwargs.get("optimizer_kwargs") is None:
            # One fused kernel for all of a network's parameters instead of a Python loop over them (the
            # mathematics of Adam is unchanged); most of the fixed per-step cost outside the matmuls.
            kwargs["optimizer_kwargs"] = {"fused": True}
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            n_critics=n_critics,
            **kwargs,
        )

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> EnsembleCritic:  # type: ignore[override]
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return EnsembleCritic(**critic_kwargs).to(self.device)

    def action_log_prob(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Reparameterised tanh-Gaussian sample and its log-probability, (N, act_dim) and (N, 1).

        The same mathematics as SB3's ``SquashedDiagGaussianDistribution`` (including its 1e-6 in the tanh
        correction), written out so the hot path builds no ``torch.distributions`` objects (their argument
        validation costs more than the small matmuls it wraps).
        """
        return self.sample_action(*self.action_dist_params(obs))

    def action_dist_params(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The actor's Gaussian mean and log-std before the tanh squashing, (N, act_dim) each, in float32."""
        mean, log_std, _ = self.actor.get_action_dist_params(obs)
        # Under bf16 autocast the network outputs are bfloat16; the distribution maths stays in float32.
        return mean.float(), log_std.float()

    @staticmethod
    def sample_action(mean: th.Tensor, log_std: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        One reparameterised sample per row of :meth:`action_dist_params`' output and its log-probability.

        Separate from the network pass so that several samples of one state reuse one actor evaluation (repeat the
        rows of ``mean`` and ``log_std``): the COMBO loss draws ``cql_n_actions`` samples per state.

        :return: the squashed action (N, act_dim) and its log-probability (N, 1)
        """
        noise = th.randn_like(mean)
        pre_tanh = mean + noise * log_std.exp()
        action = th.tanh(pre_tanh)
        gaussian_log_prob = -0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        log_prob = (gaussian_log_prob - th.log(1.0 - action.pow(2) + 1e-6)).sum(dim=-1, keepdim=True)
        return action, log_prob


MlpPolicy = COMBOPolicy
