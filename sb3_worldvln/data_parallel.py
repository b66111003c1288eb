"""SB3 on-policy algorithms under torchrun: every rank its own envs, one model kept identical.

:class:`DataParallelAlgorithm` is a base for on-policy algorithms (GRPO derives from it; PPO through
:class:`DataParallelPPO`) that, once the process group is joined
(:func:`sb3_worldvln.distributed.init_distributed`), makes ``learn`` data-parallel:

* **Seeds**: rank r seeds torch, numpy and its envs with ``seed + r``, so ranks sample different
  episodes and actions; at world size 1 the seed is the user's, so a run reproduces the plain one.
* **Start**: at the start of ``learn`` (after the user's callbacks' ``on_training_start``, which may load
  a checkpoint) the settings that fix the number of collectives are compared across ranks and every
  module saved with the model (policy, GRPO's reference policy) is broadcast from rank 0.
* **Gradients**: averaged over ranks before every optimizer step (GRPO in its ``train``, weighted by
  minibatch sizes; PPO by :class:`~sb3_worldvln.distributed.GradientAllReduceHook`). With identical
  starting weights, identical averaged gradients and identical optimizer states the ranks stay
  bit-identical; the buffers that training forwards update (the text encoder's mask of seen words)
  are made to agree at the end of every ``train`` (:func:`~sb3_worldvln.distributed.sync_buffers`);
  :class:`CheckIdentical` verifies it.
* **Timesteps are global**: after each rollout ``num_timesteps`` grows by the steps of every rank, so
  ``learn(total_timesteps)`` is a budget for the whole run at any world size, the progress (learning
  rate, clip range schedules) is the same on every rank, and every rank stops at the same rollout. A
  callback that stops training on one rank stops every rank at the end of that rollout.
* **Writes**: only rank 0 logs (its logger; the others get a silent one), shows a progress bar and
  ``save``s. The logged rollout statistics are rank 0's envs' (a 1/N sample).

Collectives happen only inside ``learn``: every rank must call it, and nothing else is collective, so
rank 0 alone may load, evaluate or save a model outside it.
"""

from __future__ import annotations

from typing import Any

from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import VecEnv
from torch import nn

from sb3_worldvln.distributed import (
    DistContext,
    GradientAllReduceHook,
    all_gather_objects,
    all_reduce_values,
    broadcast_module,
    check_identical,
    current_context,
    sync_buffers,
)


class DataParallelAlgorithm(OnPolicyAlgorithm):
    """An on-policy algorithm whose ``learn`` is data-parallel in a joined process group (see the
    module docstring); at world size 1 it is exactly its parent."""

    @property
    def dist(self) -> DistContext:
        """This process's place in the process group (world size 1 when none was joined)."""
        return current_context(get_device(self.device))

    def rank_seed(self, seed: int | None) -> int | None:
        """``seed + rank`` (None stays None): each rank's own stream of episodes and samples."""
        return None if seed is None else seed + self.dist.rank

    def set_random_seed(self, seed: int | None = None) -> None:
        super().set_random_seed(self.rank_seed(seed))

    def _setup_learn(self, total_timesteps: int, callback: MaybeCallback = None, reset_num_timesteps: bool = True,
                     tb_log_name: str = "run", progress_bar: bool = False) -> tuple[int, BaseCallback]:
        if not self.dist.is_main and not self._custom_logger:
            self.set_logger(Logger(folder=None, output_formats=[]))  # no stdout, csv or tensorboard files
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name,
                                    progress_bar and self.dist.is_main)

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        if self.dist.active:
            # Last of the user's: its on_training_start runs after theirs (a checkpoint loaded there is
            # what gets broadcast).
            callbacks = [] if callback is None else list(callback) if isinstance(callback, list) else [callback]
            callback = [c if isinstance(c, BaseCallback) else ConvertCallback(c) for c in callbacks]
            callback.append(_DataParallelSync())
        return super()._init_callback(callback, progress_bar)

    def save(self, *args: Any, **kwargs: Any) -> None:
        """``BaseAlgorithm.save`` on rank 0; nothing on the other ranks (their weights are identical)."""
        if self.dist.is_main:
            super().save(*args, **kwargs)

    # ------------------------------------------------------------------------- subclass hooks
    def _data_parallel_settings(self) -> dict[str, Any]:
        """Settings that fix how many collectives a ``learn`` makes; they must agree across ranks."""
        return {
            "algorithm": type(self).__name__, "n_epochs": getattr(self, "n_epochs", None),
            "policy_parameters": [tuple(p.shape) for p in self.policy.parameters() if p.requires_grad],
        }

    def _start_data_parallel(self) -> None:
        """Check the settings agree and broadcast rank 0's modules (start of ``learn``)."""
        settings = all_gather_objects(self._data_parallel_settings(), self.dist)
        for rank, other in enumerate(settings):
            differing = sorted(k for k in other if other[k] != settings[0][k])
            if differing:
                raise ValueError(
                    f"rank {rank}'s {differing} differ from rank 0's ({ {k: other[k] for k in differing} } vs "
                    f"{ {k: settings[0][k] for k in differing} }); every rank must build the same algorithm"
                )
        for module in self._synced_modules():
            broadcast_module(module, self.dist)

    def _stop_data_parallel(self) -> None:
        """End of ``learn``: undo what :meth:`_start_data_parallel` installed (nothing here)."""

    def _synced_modules(self) -> list[nn.Module]:
        """The modules saved with the model (``policy``, GRPO's ``ref_policy``): identical on every rank."""
        names = self._get_torch_save_params()[0]
        return [m for m in (getattr(self, name, None) for name in names if "." not in name) if isinstance(m, nn.Module)]

    def _sync_buffers(self) -> None:
        """End of ``train``: make the policy's buffers that training forwards updated agree again."""
        sync_buffers(self.policy, self.dist)

    def _agree_on_rollout(self, started_at: int, completed: bool) -> bool:
        """After a rollout: ``num_timesteps`` becomes ``started_at`` plus every rank's steps, and the
        rollout counts as completed only if it completed on every rank (one stop stops all)."""
        if not self.dist.active:
            return completed
        steps, stops = all_reduce_values([self.num_timesteps - started_at, float(not completed)], self.dist)
        self.num_timesteps = started_at + int(steps)
        return stops == 0


class _DataParallelSync(BaseCallback):
    """Starts and stops the data-parallel state of its :class:`DataParallelAlgorithm` around ``learn``."""

    def _on_training_start(self) -> None:
        self.model._start_data_parallel()

    def _on_training_end(self) -> None:
        self.model._stop_data_parallel()

    def _on_step(self) -> bool:
        return True


class CheckIdentical(BaseCallback):
    """Raise as soon as the ranks' modules (policy, reference) differ: checked at every rollout start
    (the first checks the broadcast, the others the update before) and at the end of training. A
    debugging aid: each check hashes the weights and gathers one number per rank."""

    def _check(self) -> None:
        for index, module in enumerate(self.model._synced_modules()):
            check_identical(module, self.model.dist, name=f"module {index} ({type(module).__name__})")

    def _on_rollout_start(self) -> None:
        self._check()

    def _on_training_end(self) -> None:
        self._check()

    def _on_step(self) -> bool:
        return True


class DataParallelPPO(DataParallelAlgorithm, PPO):
    """SB3's PPO, data-parallel under torchrun (see the module docstring); at world size 1, PPO.

    Each rank's rollout buffer holds its own ``n_steps * n_envs`` steps; advantages are normalised
    per minibatch on each rank (``normalize_advantage``), no statistic crosses ranks, and the
    gradients of each minibatch are averaged over ranks before PPO clips and steps. ``n_envs``,
    ``n_steps`` and ``batch_size`` must agree across ranks (they fix the number of optimizer steps),
    and ``target_kl`` is refused at world size > 1: its early stop is decided per rank from that
    rank's KL, so ranks would run different numbers of steps.
    """

    _grad_hook: GradientAllReduceHook | None = None

    def _data_parallel_settings(self) -> dict[str, Any]:
        return {**super()._data_parallel_settings(), "n_envs": self.n_envs, "n_steps": self.n_steps,
                "batch_size": self.batch_size}

    def _start_data_parallel(self) -> None:
        if self.target_kl is not None:
            raise ValueError(
                f"target_kl={self.target_kl} stops each rank's epochs on its own KL, which would desynchronise "
                "the ranks; use target_kl=None under torchrun"
            )
        super()._start_data_parallel()
        self._grad_hook = GradientAllReduceHook(self.policy.parameters(), self.dist)

    def _stop_data_parallel(self) -> None:
        if self._grad_hook is not None:
            self._grad_hook.remove()
            self._grad_hook = None

    def collect_rollouts(self, env: VecEnv, callback: BaseCallback, rollout_buffer: Any, n_rollout_steps: int) -> bool:
        started_at = self.num_timesteps
        return self._agree_on_rollout(started_at, super().collect_rollouts(env, callback, rollout_buffer,
                                                                           n_rollout_steps))

    def train(self) -> None:
        super().train()
        self._sync_buffers()

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_grad_hook"]
