"""``WorldVLNPolicy``: the world-action model as an SB3 actor-critic policy (PPO, GRPO).

One decision segment: the extractor encodes the observation into the world model's cached context;
the world model predicts the next clip's latent scale by scale; the action decoder turns it into the
distribution of the (K, A) action; a value head reads the pooled context.

Two likelihoods (``latent_sampling``):

* ``False`` (default, what PPO uses): the next-clip latent is the world model's expected code vectors
  (deterministic, differentiable), and a segment's log-probability is the action distribution's
  alone.
* ``True`` (latent-then-action hierarchical policy): the latent tokens are sampled (temperature /
  top-k from the config) and the segment log-probability is log p(tokens) + log p(action | tokens).
  Re-evaluating it needs the sampled tokens: :meth:`WorldVLNPolicy.sample_segment` returns them and
  :meth:`WorldVLNPolicy.evaluate_segment` takes them back. PPO's buffer does not keep them, so
  :meth:`evaluate_actions` refuses this mode.

Log-probabilities are sums over all K x A action values (and over all latent tokens).
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass
from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.distributions import DiagGaussianDistribution, Distribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_worldvln.distributions import BinnedCategoricalDistribution, check_deterministic_mode
from sb3_worldvln.envs.config import InterfaceConfig
from sb3_worldvln.envs.spaces import ACTION_DIM
from sb3_worldvln.features import ObservationContext, WorldVLNExtractor, config_for_spaces
from sb3_worldvln.model.action_decoder import ActionDecoder
from sb3_worldvln.model.config import with_fields_added_later
from sb3_worldvln.model.world_model import ClipPrediction

# The drone envs' default stop rule in action units: a segment whose every waypoint moves less than 3 cm
# (0.06 of step_m = 0.5 m) and 1 degree (0.067 of step_yaw_deg = 15) ends the episode.
STOP_ACTION = min(InterfaceConfig.stop_translation_m / InterfaceConfig.step_m,
                  InterfaceConfig.stop_yaw_deg / InterfaceConfig.step_yaw_deg)
# A binned action head whose entropy is above this share of the uniform distribution's is untrained.
UNTRAINED_UNIFORMITY = 0.9
NORMALIZED_OBS_FIX = "VecNormalize(venv, norm_obs_keys=['state'])"


@dataclass
class SegmentSample:
    """One sampled decision segment per observation in the batch.

    :param actions: (B, K, A) in [-1, 1].
    :param values: (B, 1) value estimates.
    :param log_prob: (B,) segment log-probability (latent tokens + action when latent sampling).
    :param action_log_prob: (B,) log p(action | latent).
    :param latent_log_prob: (B,) log p(latent tokens), zeros without latent sampling.
    :param latent_tokens: (B, N_tokens) int64 flat token ids of the predicted clip (all scales; see
        :meth:`WorldVLNPolicy.unflatten_tokens`); store them to re-evaluate the segment later.
    :param latent: (B, T_lat, C, h, w) the predicted latent the actions were decoded from.
    """

    actions: torch.Tensor
    values: torch.Tensor
    log_prob: torch.Tensor
    action_log_prob: torch.Tensor
    latent_log_prob: torch.Tensor
    latent_tokens: torch.Tensor
    latent: torch.Tensor


@dataclass
class SegmentEvaluation:
    """Re-evaluation of stored segments under the current parameters (all (B,) except ``values``)."""

    values: torch.Tensor
    log_prob: torch.Tensor
    action_log_prob: torch.Tensor
    latent_log_prob: torch.Tensor
    entropy: torch.Tensor


def value_hidden_sizes(net_arch: list[int] | dict[str, list[int]] | None) -> list[int] | None:
    """The value head's hidden sizes from an SB3-style ``net_arch`` (``None``: the config's default)."""
    if net_arch is None:
        return None
    sizes = net_arch.get("vf", []) if isinstance(net_arch, dict) else net_arch
    if not isinstance(sizes, (list, tuple)) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in sizes):
        raise ValueError(f"net_arch={net_arch!r} is not valid; expected a list of positive ints (the value "
                         "head's hidden sizes) or a dict with such a list under 'vf'")
    return list(sizes)


class WorldVLNPolicy(ActorCriticPolicy):
    """WorldVLN world-action policy for Dict observations and Box(-1, 1, (K, A)) actions.

    Use with ``policy_kwargs={"preset": "tiny", **config_overrides}``; the frame size, T_ctx, K, A,
    instruction length, vocabulary and state size come from the env's spaces.

    :param observation_space: Dict with ``frames``, ``instruction`` and optionally ``state``.
    :param action_space: Box(-1, 1, (K, A)).
    :param lr_schedule: learning-rate schedule (SB3).
    :param preset: ``"tiny"``, ``"small"`` (CPU default) or ``"base"``.
    :param latent_sampling: sample latent tokens and include their log-probability (see module doc).
    :param deterministic_mode: binned head, ``deterministic=True``: ``"expected"`` bin centre (default),
        ``"argmax"`` bin centre, ``"local"`` (expected centre around the most likely bin) or
        ``"calibrated"`` (expected centre without the HL-Gauss targets' shortfall at the ends).
    :param freeze_tokenizer: keep the video tokenizer fixed (it is trained in stage 1, then frozen).
    :param log_std_init: initial log standard deviation of the Gaussian head (``action_head="gaussian"``).
    :param optimizer_class, optimizer_kwargs: as in SB3 (only trainable parameters are optimised).
    :param use_sde: passed by SB3 algorithms; must be False (gSDE is not supported).
    :param net_arch: hidden sizes of the value head, as SB3 spells them: a list of ints, or a dict whose
        ``vf`` entry is that list. The action comes from the action decoder, which the config sizes, so
        a ``pi`` entry has nothing to size and is not used. Default: one layer of ``value_hidden``.
        rl_zoo3's PPO and A2C ``-optimize`` samplers search over it.
    :param activation_fn: the value head's activation (default GELU).
    :param config_overrides: any :class:`~sb3_worldvln.model.config.WorldVLNConfig` field.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        preset: str = "small",
        latent_sampling: bool = False,
        deterministic_mode: str = "expected",
        freeze_tokenizer: bool = True,
        log_std_init: float = -1.0,
        optimizer_class: type[torch.optim.Optimizer] = torch.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        use_sde: bool = False,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.GELU,
        **config_overrides: Any,
    ) -> None:
        if use_sde:
            raise ValueError("WorldVLNPolicy does not support gSDE (use_sde=True)")
        self.value_net_arch = value_hidden_sizes(net_arch)
        config_overrides = with_fields_added_later(config_overrides)  # a zip saved by an older version
        self.config = config_for_spaces(observation_space, action_space, preset, **config_overrides)
        if latent_sampling and self.config.direct_mapping:
            raise ValueError("latent_sampling=True needs predicted latents; direct_mapping=True predicts none")
        self.preset = preset
        self.config_overrides = config_overrides
        self.latent_sampling = latent_sampling
        self.deterministic_mode = deterministic_mode
        self.freeze_tokenizer = freeze_tokenizer
        # The first deterministic segment is checked for an untrained stop (only drone actions have a stop rule).
        self._stop_checked = action_space.shape[-1] != ACTION_DIM
        self._obs_checked = False  # the first observations are checked for normalised frames or ids
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=[],
            activation_fn=activation_fn,
            ortho_init=False,  # orthogonal init is tuned for MLPs, not the transformers here
            log_std_init=log_std_init,
            features_extractor_class=WorldVLNExtractor,
            features_extractor_kwargs=dict(config=self.config, freeze_tokenizer=freeze_tokenizer),
            share_features_extractor=True,
            normalize_images=False,  # the extractor does its own / 255
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        config = self.config
        n_values = config.segment_len * config.action_dim
        self.action_decoder = ActionDecoder(config)
        self.action_dist = self._new_action_dist()
        if config.action_head == "gaussian":
            self.log_std = nn.Parameter(torch.full((n_values,), float(self.log_std_init)))
        layers: list[nn.Module] = []
        width = config.wm_width
        for hidden in [config.value_hidden] if self.value_net_arch is None else self.value_net_arch:
            layers += [nn.Linear(width, hidden), self.activation_fn()]
            width = hidden
        self.value_net = nn.Sequential(*layers, nn.Linear(width, 1))
        trainable = [p for p in self.parameters() if p.requires_grad]
        self.optimizer = self.optimizer_class(trainable, lr=lr_schedule(1), **self.optimizer_kwargs)

    def set_deterministic_mode(self, mode: str) -> None:
        """What ``predict(deterministic=True)`` returns from the binned head from now on: the expected
        (``"expected"``) or the most likely (``"argmax"``) bin centre of each action value, or the
        expected centre over the most likely bin and its neighbours (``"local"``), or the expected
        centre mapped back through the HL-Gauss targets' bias (``"calibrated"``). The Gaussian head's
        deterministic action is its mean either way."""
        check_deterministic_mode(mode)
        self.deterministic_mode = mode
        if isinstance(self.action_dist, BinnedCategoricalDistribution):
            self.action_dist.deterministic_mode = mode

    def _new_action_dist(self) -> Distribution:
        n_values = self.config.segment_len * self.config.action_dim
        if self.config.action_head == "categorical":
            return BinnedCategoricalDistribution(n_values, self.config.n_bins, self.deterministic_mode,
                                                 self.config.hl_gauss_sigma)
        return DiagGaussianDistribution(n_values)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return dict(
            observation_space=self.observation_space,
            action_space=self.action_space,
            lr_schedule=self._dummy_schedule,
            preset=self.preset,
            latent_sampling=self.latent_sampling,
            deterministic_mode=self.deterministic_mode,
            freeze_tokenizer=self.freeze_tokenizer,
            log_std_init=self.log_std_init,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            net_arch=self.value_net_arch,
            activation_fn=self.activation_fn,
            **self.resolved_kwargs(),
        )

    def resolved_kwargs(self) -> dict[str, Any]:
        """Every :class:`~sb3_worldvln.model.config.WorldVLNConfig` field of this policy, spelled out.

        Algorithms put these into their ``policy_kwargs`` (GRPO does; ``sft`` does for its PPO zips),
        so a saved zip rebuilds these exact sizes even if the preset it named is redefined later: a
        zip otherwise holds only the preset's name and the overrides it was given.
        """
        return self.config.to_dict()

    # --------------------------------------------------------------------------------------- pieces
    @property
    def extractor(self) -> WorldVLNExtractor:
        return self.features_extractor  # type: ignore[return-value]

    def encode_observation(self, obs: PyTorchObs) -> ObservationContext:
        """World-model context of a batch of observations (as SB3 passes them: float tensors)."""
        obs = preprocess_obs(obs, self.observation_space, normalize_images=False)
        if not self._obs_checked:  # once: the first batch shows a VecNormalize, and every batch would cost a pass
            check_unnormalized(obs)  # type: ignore[arg-type]
            self._obs_checked = True
        return self.extractor.context(obs)  # type: ignore[arg-type]

    def _latent_mode(self, deterministic: bool) -> str:
        if not self.latent_sampling:
            return "expected"
        return "argmax" if deterministic else "sample"

    def _next_clip(
        self, ctx: ObservationContext, mode: str, tokens: list[torch.Tensor] | None = None
    ) -> ClipPrediction:
        """The predicted next clip (``WorldModel.predict_clip``), or the held current latent of the
        direct-mapping variant."""
        if self.config.direct_mapping:
            return self.world_model.hold_clip(ctx.cache, ctx.last_latent)
        return self.world_model.predict_clip(ctx.cache, self.quantizer, mode, tokens=tokens)

    def _action_distribution(self, ctx: ObservationContext, pred: ClipPrediction) -> Distribution:
        output = self.action_decoder(ctx.last_latent, pred.latent, pred.world_state)
        if isinstance(self.action_dist, BinnedCategoricalDistribution):
            return self.action_dist.proba_distribution(output)
        return self.action_dist.proba_distribution(output.flatten(1), self.log_std)

    def flatten_tokens(self, tokens: list[torch.Tensor]) -> torch.Tensor:
        """Per-scale tokens (B, T_lat, rows, cols) -> (B, N_tokens) int64, coarse scales first."""
        return torch.cat([ids.flatten(1) for ids in tokens], 1)

    def unflatten_tokens(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Inverse of :meth:`flatten_tokens` (float ids from a buffer are rounded)."""
        flat = flat.round().long() if flat.is_floating_point() else flat.long()
        t = self.config.clip_latent_frames
        sizes = [t * rows * cols for rows, cols in self.config.scale_grids]
        if flat.shape[-1] != sum(sizes):
            raise ValueError(f"latent_tokens must be (B, {sum(sizes)}), got {tuple(flat.shape)}")
        parts = torch.split(flat, sizes, dim=1)
        return [p.reshape(-1, t, rows, cols) for p, (rows, cols) in zip(parts, self.config.scale_grids)]

    # ------------------------------------------------------------------------------------ sampling
    def sample_segment(self, obs: PyTorchObs, deterministic: bool = False) -> SegmentSample:
        """Predict the next latent, decode and choose a (K, A) action, with every log-probability."""
        ctx = self.encode_observation(obs)
        pred = self._next_clip(ctx, self._latent_mode(deterministic))
        dist = self._action_distribution(ctx, pred)
        flat_actions = dist.get_actions(deterministic=deterministic)
        if deterministic and not self._stop_checked:
            self._stop_checked = True
            warn_if_untrained_stop(dist, flat_actions)
        action_log_prob = dist.log_prob(flat_actions)
        latent_log_prob = pred.log_prob if self.latent_sampling else torch.zeros_like(action_log_prob)
        return SegmentSample(
            actions=flat_actions.reshape(-1, *self.action_space.shape),
            values=self.value_net(ctx.features),
            log_prob=action_log_prob + latent_log_prob,
            action_log_prob=action_log_prob,
            latent_log_prob=latent_log_prob,
            latent_tokens=self.flatten_tokens(pred.tokens),
            latent=pred.latent,
        )

    def evaluate_segment(
        self, obs: PyTorchObs, actions: torch.Tensor, latent_tokens: torch.Tensor | None = None
    ) -> SegmentEvaluation:
        """Log-probability of stored segments under the current parameters.

        :param actions: (B, K, A) or (B, K * A) actions taken.
        :param latent_tokens: (B, N_tokens) from :attr:`SegmentSample.latent_tokens`; required with
            latent sampling (the action is then evaluated given these tokens), ignored without.
        """
        ctx = self.encode_observation(obs)
        if self.latent_sampling:
            if latent_tokens is None:
                raise ValueError("latent_sampling=True: pass the sampled latent_tokens to re-evaluate a segment")
            tokens = self.unflatten_tokens(latent_tokens)
            pred = self._next_clip(ctx, "sample", tokens=tokens)
        else:
            pred = self._next_clip(ctx, "expected")
        dist = self._action_distribution(ctx, pred)
        action_log_prob = dist.log_prob(actions.reshape(actions.shape[0], -1))
        latent_log_prob = pred.log_prob if self.latent_sampling else torch.zeros_like(action_log_prob)
        entropy = dist.entropy()
        return SegmentEvaluation(
            values=self.value_net(ctx.features),
            log_prob=action_log_prob + latent_log_prob,
            action_log_prob=action_log_prob,
            latent_log_prob=latent_log_prob,
            entropy=entropy,
        )

    def make_reference(self) -> WorldVLNPolicy:
        """A frozen copy (eval mode, no gradients, no optimizer) to serve as GRPO's reference policy."""
        # The optimizer is not needed, and the distribution holds the last batch's autograd graph.
        optimizer, self.optimizer = self.optimizer, None
        dist, self.action_dist = self.action_dist, self._new_action_dist()
        try:
            reference = copy.deepcopy(self)
        finally:
            self.optimizer, self.action_dist = optimizer, dist
        reference.set_training_mode(False)
        reference.requires_grad_(False)
        return reference

    def freeze_world_model_blocks(self, n: int) -> None:
        """Stop training the first ``n`` world-model transformer blocks (GRPO's ``freeze_blocks``).

        The optimizer keeps them but skips them: frozen parameters never get a gradient.
        """
        blocks = self.world_model.blocks
        if not (isinstance(n, int) and 0 <= n <= len(blocks)):
            raise ValueError(f"n={n!r} is out of range; valid: an integer in [0, {len(blocks)}] (wm_layers)")
        for block in blocks[:n]:
            block.requires_grad_(False)

    @property
    def world_model(self):
        return self.extractor.world_model

    @property
    def quantizer(self):
        return self.extractor.tokenizer.quantizer

    # ---------------------------------------------------------------------------- SB3 entry points
    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        sample = self.sample_segment(obs, deterministic)
        return sample.actions, sample.values, sample.log_prob

    def evaluate_actions(
        self, obs: PyTorchObs, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        if self.latent_sampling:
            raise ValueError(
                "evaluate_actions cannot re-evaluate a sampled latent (the buffer holds no latent tokens); "
                "use latent_sampling=False with PPO, or evaluate_segment(obs, actions, latent_tokens)"
            )
        ev = self.evaluate_segment(obs, actions)
        return ev.values, ev.log_prob, ev.entropy

    def get_distribution(self, obs: PyTorchObs) -> Distribution:
        """The action distribution given the deterministic latent (expected, or argmax tokens)."""
        ctx = self.encode_observation(obs)
        return self._action_distribution(ctx, self._next_clip(ctx, self._latent_mode(True)))

    def predict_values(self, obs: PyTorchObs) -> torch.Tensor:
        return self.value_net(self.encode_observation(obs).features)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> torch.Tensor:
        return self.sample_segment(observation, deterministic).actions


def check_unnormalized(obs: dict[str, torch.Tensor]) -> None:
    """Refuse observations whose frames or instruction ids were normalised (VecNormalize's default
    normalises every key): the policy scales frames itself and embeds the ids as they are. GRPO refuses
    such a VecNormalize when it is built; with PPO the policy's first observations get here (the
    first rollout step).

    :param obs: ``frames`` (B, T, H, W, 3) pixels in [0, 255] and ``instruction`` (B, L) integer ids, as floats.
    :raises ValueError: naming VecNormalize and the ``norm_obs_keys`` to use.
    """
    ids, frames = obs["instruction"], obs["frames"]
    if not torch.equal(ids, ids.round()) or bool((frames < 0).any()):
        raise ValueError(f"the observation's frames or instruction ids are not raw pixels and integer ids "
                         f"(VecNormalize normalises every key by default); WorldVLNPolicy reads both unchanged: "
                         f"normalise only the state, {NORMALIZED_OBS_FIX}")


def warn_if_untrained_stop(dist: Distribution, actions: torch.Tensor) -> None:
    """Warn when deterministic segments are stops only because the binned action head is untrained.

    An untrained head's bins are near uniform, so its expected bin centre is about 0: under the drone
    envs' stop rule, and every deterministic episode would end after its first segment.

    :param actions: (B, K * A) the deterministic actions of ``dist``.
    """
    if not isinstance(dist, BinnedCategoricalDistribution):
        return
    largest = float(actions.abs().max())
    if largest < STOP_ACTION and float(dist.uniformity().min()) > UNTRAINED_UNIFORMITY:
        warnings.warn(
            f"WorldVLNPolicy's action head is untrained (near-uniform bins), so its deterministic action is "
            f"about 0 (largest |value| {largest:.3f} < {STOP_ACTION:.3f}), which the drone envs' stop rule "
            "(< 3 cm and < 1 deg per waypoint) reads as a stop: every deterministic episode (evaluate_policy, "
            "EvalCallback, zoo enjoy, sb3-worldvln eval) ends after one segment. Train it first (stage 1: "
            "sb3-worldvln sft) or evaluate with deterministic=False",
            UserWarning, stacklevel=3,
        )
