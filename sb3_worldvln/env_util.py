"""``make_vec_env``: the batched simulator for the project's env ids, SB3 vec envs otherwise, or either
in Ray actors."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from sb3_worldvln.envs import AERIAL_VLN_IDS

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecEnv

# The kinds that run in this process or its children (what ``bench env`` compares), then Ray's.
VEC_ENV_KINDS = ("batched", "dummy", "subproc")
ALL_VEC_ENV_KINDS = (*VEC_ENV_KINDS, "ray")


def make_vec_env(env_id: str, n_envs: int = 1, seed: int | None = None, vec_env_cls: str = "batched",
                 env_kwargs: dict[str, Any] | None = None, n_actors: int = 1,
                 ray_kwargs: dict[str, Any] | None = None) -> VecEnv:
    """Build ``n_envs`` copies of ``env_id`` as one VecEnv.

    :param env_id: a registered gymnasium id, e.g. ``"worldvln/UAVFlow-v0"``.
    :param n_envs: number of sub-envs.
    :param seed: seed of the first sub-env (sub-env i gets ``seed + i``), applied at the first reset.
    :param vec_env_cls: ``"batched"`` (one :class:`~sb3_worldvln.envs.vec_env.AerialVLNVecEnv`
        stepping all sub-envs as one batch; only for the aerial VLN ids, other ids fall back to
        ``"dummy"``), ``"dummy"`` (SB3 ``DummyVecEnv``), ``"subproc"`` (SB3 ``SubprocVecEnv``) or
        ``"ray"`` (a :class:`~sb3_worldvln.envs.ray_vec_env.RayVecEnv` of ``n_actors`` Ray actors, each
        holding ``n_envs / n_actors`` consecutive sub-envs as one ``"batched"`` env: the same
        observations as ``"batched"`` for the same seed).
    :param env_kwargs: extra constructor arguments (``split``, ``instructions``, config fields ...).
    :param n_actors: Ray actors of ``"ray"`` (>= 1, dividing ``n_envs``).
    :param ray_kwargs: further :class:`~sb3_worldvln.envs.ray_vec_env.RayVecEnv` arguments of ``"ray"``
        (``group_size`` to check that every actor holds whole GRPO groups, ``address`` of a cluster,
        ``actor_options``, ``timeout_s`` ...).

    Episode returns and lengths are reported in ``info["episode"]`` either way (the batched env does
    it itself; SB3's classes wrap each sub-env in ``Monitor``).
    """
    if vec_env_cls not in ALL_VEC_ENV_KINDS:
        raise ValueError(f"vec_env_cls={vec_env_cls!r} is not valid; choose one of {ALL_VEC_ENV_KINDS}")
    if env_id not in gym.registry:
        raise ValueError(f"unknown env id {env_id!r}; sb3_worldvln registers {sorted(AERIAL_VLN_IDS)}")
    env_kwargs = dict(env_kwargs or {})
    if vec_env_cls == "ray":
        return _ray_vec_env(env_id, n_envs, seed, env_kwargs, n_actors, ray_kwargs or {})
    if n_actors != 1 or ray_kwargs:
        raise ValueError(f"n_actors={n_actors!r} and ray_kwargs={ray_kwargs!r} need vec_env_cls='ray', "
                         f"not {vec_env_cls!r}")
    if vec_env_cls == "batched" and env_id in AERIAL_VLN_IDS:
        from sb3_worldvln.envs.vec_env import AerialVLNVecEnv

        venv = AerialVLNVecEnv(n_envs, **{**AERIAL_VLN_IDS[env_id], **env_kwargs})
        if seed is not None:
            venv.seed(seed)
        return venv
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    cls = SubprocVecEnv if vec_env_cls == "subproc" else DummyVecEnv
    return sb3_make_vec_env(
        _make_env, n_envs=n_envs, seed=seed, vec_env_cls=cls,
        env_kwargs={"env_id": env_id, **env_kwargs},
    )


def _ray_vec_env(env_id: str, n_envs: int, seed: int | None, env_kwargs: dict[str, Any], n_actors: int,
                 ray_kwargs: dict[str, Any]) -> VecEnv:
    """``n_actors`` Ray actors of ``n_envs / n_actors`` sub-envs each, seeded as one VecEnv."""
    if isinstance(n_actors, bool) or not isinstance(n_actors, (int, np.integer)) or n_actors < 1 or n_envs % n_actors:
        raise ValueError(f"n_actors={n_actors!r} must be an integer >= 1 that divides n_envs={n_envs}")
    from sb3_worldvln.envs.ray_vec_env import RayVecEnv

    # Each actor builds its slice with this function ("batched": the drone ids' batched simulator).
    per_actor = functools.partial(make_vec_env, env_id, n_envs // n_actors, env_kwargs=env_kwargs)
    venv = RayVecEnv([per_actor] * n_actors, **ray_kwargs)
    if seed is not None:
        venv.seed(seed)
    return venv


def _make_env(env_id: str, **kwargs) -> gym.Env:
    # Imported here so that SubprocVecEnv workers (fresh interpreters) register the ids first.
    import sb3_worldvln.envs  # noqa: F401

    return gym.make(env_id, **kwargs)
