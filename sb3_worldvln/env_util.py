"""``make_vec_env``: the batched simulator for the project's env ids, SB3 vec envs otherwise."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym

from sb3_worldvln.envs import AERIAL_VLN_IDS

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecEnv

VEC_ENV_KINDS = ("batched", "dummy", "subproc")


def make_vec_env(env_id: str, n_envs: int = 1, seed: int | None = None, vec_env_cls: str = "batched",
                 env_kwargs: dict[str, Any] | None = None) -> VecEnv:
    """Build ``n_envs`` copies of ``env_id`` as one VecEnv.

    :param env_id: a registered gymnasium id, e.g. ``"worldvln/UAVFlow-v0"``.
    :param n_envs: number of sub-envs.
    :param seed: seed of the first sub-env (sub-env i gets ``seed + i``), applied at the first reset.
    :param vec_env_cls: ``"batched"`` (one :class:`~sb3_worldvln.envs.vec_env.AerialVLNVecEnv`
        stepping all sub-envs as one batch; only for the aerial VLN ids, other ids fall back to
        ``"dummy"``), ``"dummy"`` (SB3 ``DummyVecEnv``) or ``"subproc"`` (SB3 ``SubprocVecEnv``).
    :param env_kwargs: extra constructor arguments (``split``, ``instructions``, config fields ...).

    Episode returns and lengths are reported in ``info["episode"]`` either way (the batched env does
    it itself; SB3's classes wrap each sub-env in ``Monitor``).
    """
    if vec_env_cls not in VEC_ENV_KINDS:
        raise ValueError(f"vec_env_cls={vec_env_cls!r} is not valid; choose one of {VEC_ENV_KINDS}")
    if env_id not in gym.registry:
        raise ValueError(f"unknown env id {env_id!r}; sb3_worldvln registers {sorted(AERIAL_VLN_IDS)}")
    env_kwargs = dict(env_kwargs or {})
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


def _make_env(env_id: str, **kwargs) -> gym.Env:
    # Imported here so that SubprocVecEnv workers (fresh interpreters) register the ids first.
    import sb3_worldvln.envs  # noqa: F401

    return gym.make(env_id, **kwargs)
