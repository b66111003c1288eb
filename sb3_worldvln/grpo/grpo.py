"""Action-aware GRPO: critic-free group-relative policy optimisation on decision segments."""

from __future__ import annotations

import copy
import importlib
import io
import pathlib
import warnings
import zipfile
from collections import defaultdict
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy, MultiInputActorCriticPolicy
from stable_baselines3.common.save_util import load_from_zip_file, open_path
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, check_for_correct_spaces
from stable_baselines3.common.vec_env import VecEnv, VecNormalize, unwrap_vec_wrapper

from sb3_worldvln.data_parallel import DataParallelAlgorithm
from sb3_worldvln.devices import obs_to_device
from sb3_worldvln.distributed import all_reduce_gradients, all_reduce_values
from sb3_worldvln.envs.instructions import check_training_source
from sb3_worldvln.episodes import supports_exact_reset
from sb3_worldvln.grpo.advantages import ADVANTAGE_MODES
from sb3_worldvln.grpo.buffer import GroupRolloutBuffer, GroupRolloutSamples, TensorObs
from sb3_worldvln.grpo.loss import grpo_loss
from sb3_worldvln.grpo.rewards import RewardConfig

SelfGRPO = TypeVar("SelfGRPO", bound="GRPO")

LOGPROB_REDUCTIONS = ("sum", "mean")
# Policies named by dotted path are imported on first use: the WorldVLN policy pulls in the whole
# world model, which plain MLP users should not pay for (or need installed).
LAZY_POLICIES = {"WorldVLNPolicy": "sb3_worldvln.policy.WorldVLNPolicy"}
MAX_EPISODE_ID = 2**31 - 1
# Per-step distance to the goal in metres: the simulator's key, then a generic one.
DISTANCE_KEYS = ("distance_to_goal", "goal_distance")
# Buffer key of the sampled latent tokens in latent mode.
LATENT_KEY = "latent_tokens"


class GRPO(DataParallelAlgorithm):
    """
    Action-aware Group Relative Policy Optimisation (GRPO), stage 2 of WorldVLN.

    Paper: WorldVLN: Autoregressive World Action Model for Aerial Vision-Language Navigation.
    GRPO itself: DeepSeekMath, https://arxiv.org/abs/2402.03300

    Sub-envs are split into groups of ``group_size`` consecutive envs. Each round, every group's
    members are reset to the same episode (``env.set_options({"episode_id": i, "split": split})``,
    ids drawn from the algorithm's RNG) and stepped until every member has ended; a member that ends
    early is masked for the rest of the round (its sub-env auto-resets into an unrelated episode).
    Envs without exact resets (no ``supports_exact_reset`` attribute set to True) get a shared reset
    seed per group instead, with a warning: those groups are only approximate. Each executed segment
    gets a reward (see :mod:`sb3_worldvln.grpo.rewards`), advantages are group-relative
    (:mod:`sb3_worldvln.grpo.advantages`), and the policy maximises the clipped ratio objective
    minus ``kl_coef`` times the k3 KL to a frozen copy of the initial policy
    (:mod:`sb3_worldvln.grpo.loss`).

    GRPO is critic-free: the policy's value head (SB3's ActorCriticPolicy has one) is never in the
    loss, gets no gradient and stays as initialised.

    The reference policy is a frozen copy of the policy as built; ``set_parameters`` from a checkpoint
    without one (PPO, stage 1) copies the loaded policy into it, ``save``/``load`` keep it, and
    ``GRPO.load`` of such a checkpoint starts a new GRPO run from it (see :meth:`load`).
    ``num_timesteps`` counts every step of every sub-env, masked steps included (they cost
    simulation; ``rollout/masked_fraction`` says how many), of every rank under torchrun.

    Under torchrun (:mod:`sb3_worldvln.data_parallel`, launched by
    :mod:`sb3_worldvln.grpo.distributed_train`) each rank runs its own envs and groups (its episode ids
    drawn with ``seed + rank``), and the gradients of every minibatch are averaged over ranks weighted
    by their segment counts before clipping and the step. Advantages need no cross-rank statistic: a
    group lives inside one rank's envs, and its advantages are relative to its own members. Ranks
    whose rollouts hold fewer valid segments make zero-weight steps so that every rank makes the same
    number; ``total_timesteps`` is the whole run's budget.

    Latent mode (the :class:`~sb3_worldvln.policy.WorldVLNPolicy` segment API): a policy with
    ``sample_segment(obs)`` and ``evaluate_segment(obs, actions, latent_tokens)`` is sampled and
    evaluated through them. ``sample_segment`` returns an object with ``actions`` (N, ...),
    ``log_prob`` (N,) and ``latent_tokens`` (N, ...) (the sampled latent the actions were decoded
    from); the tokens are stored per segment and handed back to ``evaluate_segment``, which returns
    an object with ``log_prob`` (N,) and ``entropy`` (N,) or None. ``log_prob`` is the joint
    log-probability of the latent tokens and the actions (of the actions alone for a policy that does
    not sample its latent, which then ignores the tokens). Other policies go through SB3's
    ``forward`` / ``evaluate_actions``.

    The reference is made by the policy's ``make_reference()`` where it has one, else a frozen deep
    copy.

    :param policy: the policy model (``"WorldVLNPolicy"``, ``"MultiInputPolicy"``, ``"MlpPolicy"`` or
        a class).
    :param env: the environment (a VecEnv with ``n_envs`` a multiple of ``group_size``).
    :param learning_rate: learning rate, or a schedule of the remaining progress (1 to 0).
    :param n_steps: segment slots per round: the longest a group episode may run; members still
        going after it are cut there (logged as ``rollout/truncated_fraction``).
    :param n_rounds: rounds (group resets) per rollout; a rollout holds ``n_rounds * n_envs /
        group_size`` groups.
    :param group_size: G, rollouts per episode (paper 4), >= 2.
    :param batch_size: minibatch size, in segments.
    :param n_epochs: passes over the rollout per update.
    :param gamma: decay of the advantage per segment, applied after normalisation (segment j,
        0-based, weighs ``gamma ** j``), in (0, 1].
    :param clip_range: eps of the segment ratio clip (a float or a schedule). With
        ``logprob_reduction="sum"`` the ratio is that of the joint likelihood of all K x A values:
        0.2 (default) is PPO's usual range; the paper's 0.02 is very tight at that scale.
    :param kl_coef: beta, weight of the k3 KL to the reference policy (paper 0.9; 0 to 0.04 is
        common practice), >= 0.
    :param ent_coef: weight of an entropy bonus (0 in the paper).
    :param max_grad_norm: gradient-norm clip (paper 0.5).
    :param advantage_mode: ``"segment"`` (paper), ``"group"``, ``"mean"`` or ``"loo"``.
    :param advantage_eps: eps of ``(r - mean) / (std + eps)``.
    :param logprob_reduction: ``"sum"`` (segment log-probability, exact likelihood ratio) or
        ``"mean"`` (divided by K * A, a per-value geometric-mean ratio) for the ratio and the KL.
    :param traj_weight: lambda_traj (paper 0.2).
    :param task_weight: lambda_task (paper 0.7).
    :param ref_weight: lambda_ref (paper 0.1).
    :param success_bonus: outcome bonus added to every segment's task reward of a successful member.
    :param split: split whose episodes the groups run (passed as ``options["split"]``).
    :param n_episodes: episode ids are drawn uniformly from ``[0, n_episodes)`` of ``split``; None means
        any id in ``[0, 2**31 - 1)`` (the procedural train splits accept every id).
    :param reset_options: extra options merged into every group reset (e.g. ``{"instructions":
        "open"}``). The held-out phrasings (``"heldout"``) are refused here and as the env's default
        style: they exist to measure wording training never saw (:mod:`sb3_worldvln.envs.instructions`).
    :param exact_reset: force (True / False) or detect (None) whether the env supports exact resets.
    :param freeze_blocks: freeze the first N world-model blocks through the policy's
        ``freeze_world_model_blocks(n)``; policies without it ignore it with a warning.
    :param stats_window_size: episodes averaged in the rollout logs.
    :param tensorboard_log: tensorboard log directory (None: no tensorboard).
    :param policy_kwargs: extra arguments of the policy.
    :param verbose: 0 silent, 1 info, 2 debug.
    :param seed: seed of torch, numpy, the episode draws and the minibatch shuffles (rank r of a torchrun
        run uses ``seed + r``).
    :param device: torch device (``"auto"``: CUDA when available).
    :param _init_setup_model: build the networks now (``load`` passes False).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": ActorCriticPolicy,
        "MultiInputPolicy": MultiInputActorCriticPolicy,
    }
    rollout_buffer: GroupRolloutBuffer  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[ActorCriticPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 3e-5,
        n_steps: int = 32,
        n_rounds: int = 1,
        group_size: int = 4,
        batch_size: int = 64,
        n_epochs: int = 4,
        gamma: float = 0.9,
        clip_range: float | Schedule = 0.2,
        kl_coef: float = 0.04,
        ent_coef: float = 0.0,
        max_grad_norm: float = 0.5,
        advantage_mode: str = "segment",
        advantage_eps: float = 1e-4,
        logprob_reduction: str = "sum",
        traj_weight: float = 0.2,
        task_weight: float = 0.7,
        ref_weight: float = 0.1,
        success_bonus: float = 0.0,
        split: str = "train",
        n_episodes: int | None = None,
        reset_options: dict[str, Any] | None = None,
        exact_reset: bool | None = None,
        freeze_blocks: int = 0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            n_steps=n_steps,
            gamma=gamma,
            gae_lambda=1.0,  # no critic, no GAE
            ent_coef=ent_coef,
            vf_coef=0.0,  # critic-free
            max_grad_norm=max_grad_norm,
            use_sde=False,
            sde_sample_freq=-1,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            device=device,
            seed=seed,
            _init_setup_model=False,
            supported_action_spaces=(spaces.Box,),
        )
        _check_int("n_steps", n_steps, 1)
        _check_int("n_rounds", n_rounds, 1)
        _check_int("group_size", group_size, 2)
        _check_int("batch_size", batch_size, 1)
        _check_int("n_epochs", n_epochs, 1)
        _check_int("freeze_blocks", freeze_blocks, 0)
        if not (0.0 < gamma <= 1.0):
            raise ValueError(f"gamma={gamma!r} is out of range; valid: 0 < gamma <= 1")
        if isinstance(clip_range, (float, int)) and not clip_range > 0:
            raise ValueError(f"clip_range={clip_range!r} must be > 0")
        if not kl_coef >= 0:
            raise ValueError(f"kl_coef={kl_coef!r} must be >= 0")
        if advantage_mode not in ADVANTAGE_MODES:
            raise ValueError(
                f"advantage_mode={advantage_mode!r} is not valid; choose one of {ADVANTAGE_MODES}"
            )
        if logprob_reduction not in LOGPROB_REDUCTIONS:
            raise ValueError(
                f"logprob_reduction={logprob_reduction!r} is not valid; choose one of {LOGPROB_REDUCTIONS}"
            )
        if not advantage_eps > 0:
            raise ValueError(f"advantage_eps={advantage_eps!r} must be > 0")
        if n_episodes is not None:
            _check_int("n_episodes", n_episodes, 1)
        self.n_rounds = n_rounds
        self.group_size = group_size
        self.batch_size = batch_size
        self.n_epochs = n_epochs
        self.clip_range = clip_range
        self.kl_coef = kl_coef
        self.advantage_mode = advantage_mode
        self.advantage_eps = advantage_eps
        self.logprob_reduction = logprob_reduction
        self.reward_config = RewardConfig(
            traj_weight=traj_weight,
            task_weight=task_weight,
            ref_weight=ref_weight,
            success_bonus=success_bonus,
        )
        self.split = split
        self.n_episodes = n_episodes
        self.reset_options = dict(reset_options or {})
        check_training_source(self.reset_options.get("instructions"), "GRPO reset_options['instructions']")
        self.exact_reset = exact_reset
        self.freeze_blocks = freeze_blocks

        if _init_setup_model:
            self._setup_model()

    # ----------------------------------------------------------------------------------- setup
    def _get_policy_from_name(self, policy_name: str) -> type[BasePolicy]:
        if policy_name in LAZY_POLICIES:
            module_name, _, class_name = LAZY_POLICIES[policy_name].rpartition(".")
            try:
                return getattr(importlib.import_module(module_name), class_name)
            except (ImportError, AttributeError) as err:
                raise ValueError(
                    f"Policy {policy_name!r} needs {LAZY_POLICIES[policy_name]}, which could not be imported "
                    f"({err}); use 'MultiInputPolicy' or 'MlpPolicy', or pass a policy class"
                ) from err
        return super()._get_policy_from_name(policy_name)

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        if self.n_envs % self.group_size != 0:
            k = -(-self.n_envs // self.group_size)
            raise ValueError(
                f"n_envs={self.n_envs} is not a multiple of group_size={self.group_size}: every group needs "
                f"{self.group_size} sub-envs, and a gym.Env or an env id is one; pass a VecEnv of k * "
                f"{self.group_size} sub-envs, e.g. sb3_worldvln.make_vec_env(env_id, n_envs={k * self.group_size})"
            )
        if self.env is not None:
            _check_normalization(self.env)
        self.rollout_buffer = GroupRolloutBuffer(
            self.n_steps, self.n_rounds, self.observation_space, self.action_space,  # type: ignore[arg-type]
            self.n_envs, self.group_size, device=self.device,
        )
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, use_sde=False, **self.policy_kwargs
        )
        self.policy = self.policy.to(self.device)
        if callable(getattr(self.policy, "resolved_kwargs", None)):  # zips keep the sizes, not only a preset name
            self.policy_kwargs = {**self.policy_kwargs, **self.policy.resolved_kwargs()}
        self._freeze_blocks()
        self.ref_policy = _reference_of(self.policy)
        self.clip_range = FloatSchedule(self.clip_range)
        self._rng = np.random.default_rng(self.rank_seed(self.seed))
        self._latent_mode = callable(getattr(self.policy, "sample_segment", None)) and callable(
            getattr(self.policy, "evaluate_segment", None)
        )
        self._exact = self._detect_exact_reset() if self.env is not None else False
        self._check_env_instructions()

    def _freeze_blocks(self) -> None:
        if self.freeze_blocks == 0:
            return
        freeze = getattr(self.policy, "freeze_world_model_blocks", None)
        if callable(freeze):
            freeze(self.freeze_blocks)
        else:
            warnings.warn(
                f"freeze_blocks={self.freeze_blocks} is ignored: {type(self.policy).__name__} has no "
                "freeze_world_model_blocks(n)",
                stacklevel=2,
            )

    def _detect_exact_reset(self) -> bool:
        assert self.env is not None
        supported = self.exact_reset
        if supported is None:
            supported = supports_exact_reset(self.env)
        if not supported:
            warnings.warn(
                "The env does not declare supports_exact_reset: GRPO groups fall back to a shared reset seed "
                "per group, so members start from the same episode only if the env is deterministic given "
                "its seed (groups are approximate)",
                stacklevel=2,
            )
        return bool(supported)

    def _check_env_instructions(self) -> None:
        """Refuse an env whose resets default to held-out phrasings (auto-resets use the default)."""
        try:
            defaults = set(self.env.get_attr("instructions")) if self.env is not None else set()
        except (AttributeError, NotImplementedError):
            return  # an env without instruction styles
        for source in defaults:
            check_training_source(source, "GRPO's env instructions")

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        _check_normalization(self.env)
        self._exact = self._detect_exact_reset()
        self._check_env_instructions()

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfGRPO],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfGRPO:
        """Load a GRPO zip (as ``BaseAlgorithm.load``), or start GRPO from another algorithm's zip.

        A zip without GRPO's reference policy (a stage-1 SFT or PPO checkpoint) starts a new run: GRPO is
        built with the zip's policy class and ``policy_kwargs`` (so the architecture matches), GRPO's
        defaults or ``kwargs`` for everything else (not the other algorithm's ``n_steps``, ``batch_size``
        ...), on ``env``, which is then required; the zip's parameters are loaded as
        ``set_parameters(path, exact_match=False)`` does, so the loaded policy is also the reference.
        ``num_timesteps`` starts at 0. The same as building GRPO and loading the checkpoint with
        :class:`~sb3_worldvln.grpo.InitFromCheckpoint`, in one call.
        """
        if _saved_by_grpo(path):
            return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        data, params, _ = load_from_zip_file(
            path, device=device, custom_objects=custom_objects, print_system_info=print_system_info
        )
        if data is None or params is None or "policy" not in params:
            raise ValueError(f"{path!r} holds no policy to start GRPO from (saved by an SB3 model.save?)")
        if env is None:
            raise ValueError(
                f"{path!r} has no GRPO reference policy (a stage-1 SFT or PPO zip): GRPO.load starts a new GRPO "
                "run from its policy and needs env=, a VecEnv of k * group_size sub-envs, e.g. "
                "sb3_worldvln.make_vec_env(env_id, n_envs=16); to only predict, load it with PPO.load"
            )
        policy_kwargs = {k: v for k, v in data.get("policy_kwargs", {}).items() if k != "device"}
        model = cls(data["policy_class"], env, device=device, **{"policy_kwargs": policy_kwargs, **kwargs})
        check_for_correct_spaces(model.env, data["observation_space"], data["action_space"])  # type: ignore[arg-type]
        model.set_parameters(params, exact_match=False, device=device)
        return model

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer", "ref_policy"], []

    def set_parameters(
        self, load_path_or_dict: str | dict[str, Any], exact_match: bool = True, device: th.device | str = "auto"
    ) -> None:
        """Load parameters (see ``BaseAlgorithm.set_parameters``). Parameters without a reference policy
        (a PPO or stage-1 checkpoint, loaded with ``exact_match=False``) make the loaded policy the
        reference too, so GRPO regularises towards the checkpoint it starts from, not towards the
        random initialisation."""
        if isinstance(load_path_or_dict, dict):
            params = load_path_or_dict
        else:
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        super().set_parameters(params, exact_match=exact_match, device=device)
        if "ref_policy" not in params and "policy" in params:
            self.ref_policy.load_state_dict(self.policy.state_dict())

    # -------------------------------------------------------------------------------- rollouts
    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: GroupRolloutBuffer,  # type: ignore[override]
        n_rollout_steps: int,
    ) -> bool:
        """Fill the buffer with ``n_rounds`` rounds of group rollouts of at most ``n_rollout_steps``
        segments each, then compute the rewards and advantages.

        :return: False if a callback stopped training (on any rank under torchrun).
        """
        started_at = self.num_timesteps
        return self._agree_on_rollout(started_at, self._collect_rounds(env, callback, rollout_buffer, n_rollout_steps))

    def _collect_rounds(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: GroupRolloutBuffer, n_rollout_steps: int
    ) -> bool:
        self.policy.set_training_mode(False)
        rollout_buffer.reset()
        outcomes: dict[str, list[float]] = defaultdict(list)
        callback.on_rollout_start()
        for round_index in range(self.n_rounds):
            if not self._collect_round(env, callback, rollout_buffer, round_index, n_rollout_steps, outcomes):
                return False
        rollout_buffer.compute_rewards_and_advantages(
            self.reward_config, mode=self.advantage_mode, decay=self.gamma, eps=self.advantage_eps
        )
        self._record_rollout(rollout_buffer, outcomes)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _collect_round(
        self,
        env: VecEnv,
        callback: BaseCallback,
        buffer: GroupRolloutBuffer,
        round_index: int,
        n_rollout_steps: int,
        outcomes: dict[str, list[float]],
    ) -> bool:
        obs, last_infos = self._reset_groups(env)
        active = np.ones(env.num_envs, dtype=bool)
        dones = np.zeros(env.num_envs, dtype=bool)
        steps = 0
        for step in range(min(n_rollout_steps, buffer.n_steps)):
            steps += 1
            with th.no_grad():
                obs_tensor = obs_to_device(obs, self.device)  # type: ignore[arg-type]
                actions, log_prob, extras = self._sample(obs_tensor)
                ref_log_prob, _ = self._evaluate(self.ref_policy, obs_tensor, actions, extras)
            actions_np = actions.cpu().numpy()
            executed = self._to_env_action(actions_np)
            expert, has_expert = _expert_segments(last_infos, buffer.segment_shape)

            new_obs, rewards, dones, infos = env.step(executed)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False

            goal_distance, has_distance = _goal_distances(infos, dones)
            buffer.add(
                round_index, step, obs, actions_np, log_prob.cpu().numpy(), ref_log_prob.cpu().numpy(),
                executed, expert, has_expert, rewards, goal_distance, has_distance, active,
                extras={key: value.cpu().numpy() for key, value in extras.items()},
            )
            ended = np.flatnonzero(active & dones)
            self._record_outcomes(buffer, round_index, ended, infos, outcomes)
            active &= ~dones
            obs, last_infos = new_obs, infos
            if not active.any():
                break
        outcomes["masked"].append(1.0 - buffer.valid[round_index].sum() / (steps * env.num_envs))
        outcomes["truncated"].extend([1.0] * int(active.sum()))
        outcomes["truncated"].extend([0.0] * int((~active).sum()))
        self._last_obs = obs  # type: ignore[assignment]
        self._last_episode_starts = dones
        return True

    def _reset_groups(self, env: VecEnv) -> tuple[Any, list[dict[str, Any]]]:
        """Reset every sub-env, the members of each group to one episode; returns the observations
        and a copy of the reset infos."""
        high = self.n_episodes or MAX_EPISODE_ID
        group_ids = self._rng.integers(0, high, size=env.num_envs // self.group_size)
        episode_ids = np.repeat(group_ids, self.group_size)
        if self._exact:
            env.set_options(
                [{**self.reset_options, "episode_id": int(i), "split": self.split} for i in episode_ids]
            )
        else:
            # VecEnv.seed() gives each sub-env seed + index; a group needs one shared seed, which only the
            # base VecEnv's pending-seed list can express.
            env.unwrapped._seeds = [int(i) for i in episode_ids]
        obs = env.reset()
        return obs, [dict(info) for info in env.unwrapped.reset_infos]

    def _sample(self, obs: TensorObs) -> tuple[th.Tensor, th.Tensor, dict[str, th.Tensor]]:
        """Sample segments: (N, action_dim) actions, (N,) log-probabilities and the per-segment
        tensors to store (``{"latent_tokens": (N, ...)}`` in latent mode, else empty)."""
        if self._latent_mode:
            sample = self.policy.sample_segment(obs)  # type: ignore[operator]
            actions, log_prob = sample.actions, sample.log_prob
            extras = {LATENT_KEY: sample.latent_tokens}
        else:
            actions, _, log_prob = self.policy(obs)
            extras = {}
        return actions.reshape(actions.shape[0], -1), log_prob, extras

    def _evaluate(
        self, policy: BasePolicy, obs: TensorObs, actions: th.Tensor, extras: dict[str, th.Tensor]
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """Segment log-probability (N,) and entropy (N,) or None of given segments under ``policy``."""
        if self._latent_mode:
            evaluation = policy.evaluate_segment(obs, actions, extras[LATENT_KEY])  # type: ignore[operator]
            return evaluation.log_prob, evaluation.entropy
        _, log_prob, entropy = policy.evaluate_actions(obs, actions)  # type: ignore[operator]
        return log_prob, entropy

    def _to_env_action(self, actions: np.ndarray) -> np.ndarray:
        actions = actions.reshape((-1, *self.action_space.shape))  # type: ignore[misc]
        if self.policy.squash_output:
            return self.policy.unscale_action(actions)
        return np.clip(actions, self.action_space.low, self.action_space.high)  # type: ignore[attr-defined]

    def _record_outcomes(
        self,
        buffer: GroupRolloutBuffer,
        round_index: int,
        ended: np.ndarray,
        infos: list[dict[str, Any]],
        outcomes: dict[str, list[float]],
    ) -> None:
        """Book the end of the group episodes of sub-envs ``ended``: success, episode stats, class SR."""
        ended_infos = [infos[i] for i in ended]
        self._update_info_buffer(ended_infos, np.ones(len(ended), dtype=bool))
        for n, info in zip(ended, ended_infos):
            success = info.get("success", info.get("is_success"))
            if success is None:
                continue
            buffer.success[round_index, n] = bool(success)
            if "is_success" not in info:
                self.ep_success_buffer.append(float(success))  # type: ignore[union-attr]
            outcomes["success"].append(float(success))
            label = info.get("class_id", info.get("difficulty"))
            if label is not None:
                outcomes[f"success/{label}"].append(float(success))

    def _record_rollout(self, buffer: GroupRolloutBuffer, outcomes: dict[str, list[float]]) -> None:
        valid = buffer.valid
        for name in ("traj", "task", "ref", "total"):
            key = "reward" if name == "total" else f"r_{name}"
            self.logger.record(f"rollout/{key}", float(buffer.rewards[name][valid].mean()))
        self.logger.record("rollout/expert_fraction", float(buffer.has_expert[valid].mean()))
        self.logger.record("rollout/segments_per_episode", float(valid.sum(axis=1).mean()))
        self.logger.record("rollout/exact_reset", float(self._exact))
        for key, values in outcomes.items():
            name = f"{key}_fraction" if key in ("truncated", "masked") else f"group_{key}_rate"
            if key.startswith("success/"):
                name = f"success_rate/{key.split('/', 1)[1]}"
            self.logger.record(f"rollout/{name}", float(np.mean(values)))

    # ---------------------------------------------------------------------------------- update
    def train(self) -> None:
        """Update the policy on the current rollout: ``n_epochs`` passes of shuffled minibatches."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        stats: dict[str, list[float]] = defaultdict(list)
        n_valid = int(self.rollout_buffer.valid.sum())
        # Every rank makes as many optimizer steps as the one with the most segments (one collective
        # each); a rank out of minibatches steps with a zero-weight gradient.
        n_batches = int(all_reduce_values([-(-n_valid // self.batch_size)], self.dist, op="max")[0])
        for _ in range(self.n_epochs):
            batches = self.rollout_buffer.get(self.batch_size, self._rng)
            for _ in range(n_batches):
                batch = next(batches, None)
                self.policy.optimizer.zero_grad()
                if batch is not None:
                    loss, batch_stats = self.batch_loss(batch, clip_range)
                    loss.backward()
                weight = 0 if batch is None else len(batch.advantages)
                all_reduce_gradients(self.policy.parameters(), self.dist, weight=weight)
                grad_norm = th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
                if batch is None:
                    continue
                batch_stats["loss"], batch_stats["grad_norm"] = th.stack([loss.detach(), grad_norm]).tolist()
                for key, value in batch_stats.items():
                    stats[key].append(value)
        self._n_updates += self.n_epochs
        self._sync_buffers()

        advantages = self.rollout_buffer.advantages[self.rollout_buffer.valid]
        for key, values in stats.items():
            self.logger.record(f"train/{key}", float(np.mean(values)))
        self.logger.record("train/advantage_mean", float(advantages.mean()))
        self.logger.record("train/advantage_std", float(advantages.std()))
        self.logger.record("train/advantage_abs_max", float(np.abs(advantages).max()))
        zero_std = self.rollout_buffer.zero_std
        self.logger.record("train/zero_std_fraction", float(zero_std.mean()) if zero_std.size else 0.0)
        self.logger.record("train/clip_range", clip_range)
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def batch_loss(self, batch: GroupRolloutSamples, clip_range: float) -> tuple[th.Tensor, dict[str, float]]:
        """The GRPO loss of a minibatch of executed segments (with grad) and its statistics."""
        log_prob, entropy = self._evaluate(self.policy, batch.observations, batch.actions, batch.extras)
        scale = 1.0 / self.rollout_buffer.action_dim if self.logprob_reduction == "mean" else 1.0
        return grpo_loss(
            log_prob * scale,
            batch.old_log_prob * scale,
            batch.ref_log_prob * scale,
            batch.advantages,
            clip_range=clip_range,
            kl_coef=self.kl_coef,
            entropy=entropy,
            ent_coef=self.ent_coef,
        )

    def learn(
        self: SelfGRPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "GRPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfGRPO:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )


def _reference_of(policy: BasePolicy) -> BasePolicy:
    """The frozen reference: ``policy.make_reference()`` where the policy knows how to copy itself,
    else a deep copy without gradients or optimizer, in eval mode."""
    make_reference = getattr(policy, "make_reference", None)
    if callable(make_reference):
        return make_reference()
    reference = copy.deepcopy(policy)
    reference.optimizer = None  # type: ignore[assignment]
    reference.requires_grad_(False)
    reference.set_training_mode(False)
    return reference


def _expert_segments(
    infos: list[dict[str, Any]], segment_shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """(N, K, A) expert segments from the infos that came with the current observations, and (N,)
    whether each was present."""
    expert = np.zeros((len(infos), *segment_shape), dtype=np.float32)
    present = np.zeros(len(infos), dtype=bool)
    for n, info in enumerate(infos):
        if info.get("expert_action") is not None:
            expert[n] = np.asarray(info["expert_action"], dtype=np.float32).reshape(segment_shape)
            present[n] = True
    return expert, present


def _goal_distances(infos: list[dict[str, Any]], dones: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) distance to the goal after the step (metres) and (N,) whether the env reported it: one of
    ``DISTANCE_KEYS``, or at an episode end ``info["metrics"]["position_error"]``."""
    distance = np.zeros(len(infos), dtype=np.float32)
    present = np.zeros(len(infos), dtype=bool)
    for n, info in enumerate(infos):
        value = next((info[key] for key in DISTANCE_KEYS if info.get(key) is not None), None)
        if value is None and dones[n]:
            value = (info.get("metrics") or {}).get("position_error")
        if value is not None:
            distance[n], present[n] = float(value), True
    return distance, present


def _saved_by_grpo(path: str | pathlib.Path | io.BufferedIOBase) -> bool:
    """Whether an SB3 zip holds GRPO's reference policy (``ref_policy.pth``); True for what is not a
    readable zip, so that ``BaseAlgorithm.load`` gives its own error."""
    file = open_path(path, "r", verbose=0, suffix="zip")
    position = file.tell()
    try:
        with zipfile.ZipFile(file) as archive:
            return "ref_policy.pth" in archive.namelist()
    except zipfile.BadZipFile:
        return True
    finally:
        if isinstance(path, io.BufferedIOBase):
            file.seek(position)
        else:
            file.close()


def _check_normalization(env: VecEnv) -> None:
    """Refuse a ``VecNormalize`` that normalises integer-valued observation keys (image pixels, token ids):
    policies read them as they are (the WorldVLN policy embeds instruction ids and scales frames itself).

    :raises ValueError: naming the keys and the ``norm_obs_keys`` that keeps them raw.
    """
    normalize = unwrap_vec_wrapper(env, VecNormalize)
    if normalize is None or not normalize.norm_obs or not isinstance(env.observation_space, spaces.Dict):
        return
    space = env.observation_space.spaces
    raw = [key for key in normalize.norm_obs_keys or () if np.issubdtype(space[key].dtype, np.integer)]
    if raw:
        keep = [key for key, sub in space.items() if not np.issubdtype(sub.dtype, np.integer)]
        raise ValueError(
            f"VecNormalize normalises the observation keys {raw}, which hold integers (image pixels, token ids) "
            f"the policy must read unchanged; normalise only the others: VecNormalize(venv, norm_obs_keys={keep})"
        )


def _check_int(name: str, value: int, low: int) -> None:
    if not (isinstance(value, (int, np.integer)) and value >= low):
        raise ValueError(f"{name}={value!r} is out of range; valid: an integer >= {low}")
