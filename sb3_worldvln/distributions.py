"""SB3 distribution over binned action values (the WorldVLN policy's default action distribution)."""

from __future__ import annotations

import math

import torch
from stable_baselines3.common.distributions import Distribution
from torch import nn

from sb3_worldvln.model.action_decoder import (
    bin_centers,
    calibrated_expected_action,
    expected_action,
    local_expected_action,
    value_to_bin,
)

DETERMINISTIC_MODES = ("expected", "argmax", "local", "calibrated")


def check_deterministic_mode(mode: str) -> None:
    """Raise ``ValueError`` naming ``mode`` unless it is one of :data:`DETERMINISTIC_MODES`."""
    if mode not in DETERMINISTIC_MODES:
        raise ValueError(f"deterministic_mode={mode!r} is not valid; choose one of {DETERMINISTIC_MODES}")


class BinnedCategoricalDistribution(Distribution):
    """Independent categorical distributions over ``n_bins`` equal bins of [-1, 1], one per action value.

    A (K, A) segment action is ``action_dim = K * A`` values (SB3 flattens Box actions). Semantics:

    * ``sample()`` picks a bin per value and returns its **centre**, so a sampled action maps back to
      the very bin it came from: ``log_prob(sample())`` is exact, also after a trip through a rollout
      buffer (float32) and the env's clipping to [-1, 1] (centres lie inside).
    * ``log_prob(actions)`` is the log-probability of the bin holding each value (values outside
      [-1, 1] count as the end bins), **summed over all K * A values**: the log-probability of the
      whole segment, (B,). The clip range of PPO / GRPO ratios refers to this sum.
    * ``entropy()`` is the sum of the per-value categorical entropies (nats), (B,).
    * ``mode()`` (``deterministic=True``) returns the expected bin centre under the logits by default
      (``deterministic_mode="expected"``: finer than the bin width; the calibration run's recipe), the
      most likely bin's centre (``"argmax"``), or the expected centre over the most likely bin and its
      two neighbours (``"local"``: finer than a bin without averaging separate modes; see
      :func:`~sb3_worldvln.model.action_decoder.local_expected_action`), or the expected centre mapped
      back through the HL-Gauss targets' bias near the ends of [-1, 1] (``"calibrated"``: a perfectly
      fit full-speed target decodes to 1.0, not 0.934; see
      :func:`~sb3_worldvln.model.action_decoder.calibrated_expected_action`). Either way ``log_prob``
      of it is that of the bin it falls in.

    :param action_dim: number of action values (K * A).
    :param n_bins: bins per value (odd, so one bin is centred on 0: exact hovering / stop).
    :param deterministic_mode: ``"expected"``, ``"argmax"``, ``"local"`` or ``"calibrated"``.
    :param hl_gauss_sigma: width of the HL-Gauss targets the logits were trained on, in bins (what
        ``"calibrated"`` undoes).
    """

    def __init__(self, action_dim: int, n_bins: int = 21, deterministic_mode: str = "expected",
                 hl_gauss_sigma: float = 0.75) -> None:
        super().__init__()
        check_deterministic_mode(deterministic_mode)
        if n_bins < 2:
            raise ValueError(f"n_bins={n_bins} must be >= 2")
        self.action_dim = action_dim
        self.n_bins = n_bins
        self.deterministic_mode = deterministic_mode
        self.hl_gauss_sigma = hl_gauss_sigma
        self.logits: torch.Tensor | None = None

    def proba_distribution_net(self, latent_dim: int) -> nn.Module:
        """A linear layer from ``latent_dim`` features to the flat (action_dim * n_bins) logits."""
        return nn.Linear(latent_dim, self.action_dim * self.n_bins)

    def proba_distribution(self, action_logits: torch.Tensor) -> BinnedCategoricalDistribution:
        """:param action_logits: (B, action_dim * n_bins), (B, action_dim, n_bins) or (B, K, A, n_bins)."""
        self.logits = action_logits.reshape(-1, self.action_dim, self.n_bins).log_softmax(-1)
        return self

    def _check(self) -> torch.Tensor:
        if self.logits is None:
            raise RuntimeError("call proba_distribution(logits) first")
        return self.logits

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        logits = self._check()
        bins = value_to_bin(actions.reshape(-1, self.action_dim), self.n_bins)
        return logits.gather(-1, bins[..., None]).squeeze(-1).sum(-1)

    def entropy(self) -> torch.Tensor:
        logits = self._check()
        return -(logits.exp() * logits).sum((-1, -2))

    def uniformity(self) -> torch.Tensor:
        """(B,) entropy as a share of the uniform distribution's (``action_dim * log(n_bins)``): 1 for
        an untrained head, near 0 for a confident one."""
        return self.entropy() / (self.action_dim * math.log(self.n_bins))

    def sample(self) -> torch.Tensor:
        logits = self._check()
        bins = torch.multinomial(logits.exp().reshape(-1, self.n_bins), 1).view(logits.shape[:-1])
        return bin_centers(self.n_bins, logits.device)[bins]

    def mode(self) -> torch.Tensor:
        logits = self._check()
        if self.deterministic_mode == "expected":
            return expected_action(logits)
        if self.deterministic_mode == "local":
            return local_expected_action(logits)
        if self.deterministic_mode == "calibrated":
            return calibrated_expected_action(logits, self.hl_gauss_sigma)
        return bin_centers(self.n_bins, logits.device)[logits.argmax(-1)]

    def actions_from_params(self, action_logits: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        self.proba_distribution(action_logits)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, action_logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        actions = self.actions_from_params(action_logits)
        return actions, self.log_prob(actions)
