"""GRPO or PPO with the WorldVLN policy on N processes: the run behind ``sb3-worldvln train``, which
torchrun launches once per process.

::

    torchrun --nproc_per_node 2 -m sb3_worldvln.cli train --config run.yml
    torchrun --nproc_per_node 2 -m sb3_worldvln.cli train --env-id worldvln/UAVFlow-v0 \\
        --preset small --n-envs 16 --group-size 4 --timesteps 200000 --save-path runs/grpo_ddp

(multi-node: ``torchrun --nnodes 2 --node_rank R --rdzv_backend c10d --rdzv_endpoint HOST:PORT ...``, see
``docs/scaling.md``). Without torchrun it is one plain process, the same run as building the algorithm
by hand with the same seed. The yaml holds :class:`DistributedTrainConfig`'s fields; flags override it.

Each rank builds its own ``n_envs`` sub-envs (``make_vec_env``, the batched simulator for the project's
ids), seeded ``seed + rank``; the algorithm (:class:`~sb3_worldvln.grpo.GRPO` or
:class:`~sb3_worldvln.data_parallel.DataParallelPPO`) keeps the weights identical across ranks.
``timesteps`` is the whole run's budget, all ranks together. Rank 0 alone writes ``save_path``:
``config.yml`` (with the world size), ``model.zip`` at the end, ``checkpoints/`` and ``tensorboard/``.
"""

from __future__ import annotations

import dataclasses
import pathlib
from dataclasses import dataclass, field
from typing import Any

import yaml
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_worldvln import pretrained
from sb3_worldvln.distributed import DistContext, init_distributed, main_process_only
from sb3_worldvln.envs.spaces import interface_fields

ALGOS = ("grpo", "ppo")


@dataclass
class DistributedTrainConfig:
    """One data-parallel run.

    :param algo: ``"grpo"`` or ``"ppo"``.
    :param env_id: a registered env id (``worldvln/UAVFlow-v0``, ``worldvln/IndoorUAV-v0`` ...).
    :param env_kwargs: extra env constructor arguments (``height``, ``width``, ``max_segments`` ...).
    :param preset: WorldVLN model preset (``tiny``, ``small``, ``base``) of a policy started at random; with
        ``init`` the policy is built as the starting zip's (its config and its env's frame size, K and
        instruction ids, which ``env_kwargs`` may still override).
    :param n_envs: sub-envs per rank (GRPO: a multiple of ``group_size``).
    :param ray_actors: run each rank's sub-envs in this many Ray actors (``make_vec_env(...,
        vec_env_cls="ray")``, ``n_envs / ray_actors`` sub-envs each, whole GRPO groups); 0: in-process.
    :param group_size: GRPO's G (ignored by PPO).
    :param n_steps: GRPO's segment slots per round / PPO's segments per sub-env per rollout.
    :param batch_size: minibatch size per rank, in segments.
    :param n_epochs: passes over each rollout.
    :param learning_rate: Adam's learning rate.
    :param timesteps: env steps of the whole run, every rank's together.
    :param seed: base seed; rank r uses ``seed + r``.
    :param save_path: rank 0's output folder.
    :param checkpoint_every: timesteps (all ranks) between checkpoints; 0: none.
    :param init: an SB3 zip (stage 1, PPO or GRPO) or ``pretrained:NAME`` (a model shipped with the package,
        see docs/pretrained) to start the policy from; None: random.
    :param algo_kwargs: further constructor arguments of the algorithm (``kl_coef``, ``advantage_mode`` ...).
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"`` (rank r drives GPU ``LOCAL_RANK``).
    :param tensorboard: write tensorboard logs under ``save_path/tensorboard``.
    :param check_sync: check after every update that the ranks' weights are bit-identical (debug).
    """

    algo: str = "grpo"
    env_id: str = "worldvln/UAVFlow-v0"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    preset: str = "small"
    n_envs: int = 16
    ray_actors: int = 0
    group_size: int = 4
    n_steps: int = 20
    batch_size: int = 64
    n_epochs: int = 4
    learning_rate: float = 3e-5
    timesteps: int = 200_000
    seed: int = 0
    save_path: str = "runs/distributed"
    checkpoint_every: int = 0
    init: str | None = None
    algo_kwargs: dict[str, Any] = field(default_factory=dict)
    device: str = "auto"
    tensorboard: bool = True
    check_sync: bool = False

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo={self.algo!r} is not valid; choose one of {ALGOS}")
        for name in ("n_envs", "n_steps", "batch_size", "n_epochs", "timesteps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r} must be an integer >= 1")
        if self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every={self.checkpoint_every!r} must be >= 0 (0: no checkpoints)")
        if self.algo == "grpo" and self.n_envs % self.group_size:
            raise ValueError(f"n_envs={self.n_envs} must be a multiple of group_size={self.group_size} for GRPO")
        if self.ray_actors < 0 or (self.ray_actors and self.n_envs % self.ray_actors):
            raise ValueError(f"ray_actors={self.ray_actors!r} must be 0 (no Ray) or divide n_envs={self.n_envs}")
        if self.init:  # an unknown pretrained name fails here, before any env is built
            pretrained.resolve(self.init, "init")

    @classmethod
    def from_yaml(cls, path: str | pathlib.Path, **overrides: Any) -> DistributedTrainConfig:
        """The config of a yaml file of field names, with ``overrides`` (None values ignored) on top."""
        data = yaml.safe_load(pathlib.Path(path).read_text()) or {}
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"{path}: unknown keys {unknown}; valid: {[f.name for f in dataclasses.fields(cls)]}")
        return cls(**{**data, **{k: v for k, v in overrides.items() if v is not None}})


def init_architecture(path: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The policy kwargs a starting zip was built with (its spelled-out model config) and the drone env
    fields its spaces imply (frame size, K, context, instruction ids; none for another env's spaces),
    so that ``init`` is loaded into the architecture it was trained as, not into ``preset``'s.
    """
    from stable_baselines3.common.save_util import load_from_zip_file

    data, _, _ = load_from_zip_file(path, load_data=True, device="cpu")
    try:
        implied = interface_fields(data["observation_space"], data["action_space"])
    except ValueError:  # not the drone spaces (a highway model): the env is the user's to configure
        implied = {}
    return dict(data.get("policy_kwargs") or {}), implied


def build_model(config: DistributedTrainConfig, ctx: DistContext) -> OnPolicyAlgorithm:
    """This rank's envs and algorithm (the process group must be joined first: seeds follow the rank)."""
    from sb3_worldvln.data_parallel import DataParallelPPO
    from sb3_worldvln.env_util import make_vec_env
    from sb3_worldvln.grpo.grpo import GRPO
    from sb3_worldvln.policy import WorldVLNPolicy

    policy_kwargs, env_kwargs = {"preset": config.preset}, dict(config.env_kwargs)
    if config.init:
        policy_kwargs, implied = init_architecture(pretrained.resolve(config.init, "init"))
        env_kwargs = {**implied, **env_kwargs}
    ray = {}
    if config.ray_actors:  # GRPO's groups stay whole inside one actor
        ray = dict(vec_env_cls="ray", n_actors=config.ray_actors,
                   ray_kwargs={"group_size": config.group_size} if config.algo == "grpo" else {})
    env = make_vec_env(config.env_id, n_envs=config.n_envs, env_kwargs=env_kwargs, **ray)
    tensorboard_log = str(pathlib.Path(config.save_path) / "tensorboard") if config.tensorboard else None
    common = dict(
        n_steps=config.n_steps, batch_size=config.batch_size, n_epochs=config.n_epochs,
        learning_rate=config.learning_rate, seed=config.seed, device=ctx.device, tensorboard_log=tensorboard_log,
        policy_kwargs=policy_kwargs, verbose=1 if ctx.is_main else 0,
    )
    common.update(config.algo_kwargs)
    if config.algo == "grpo":
        return GRPO(WorldVLNPolicy, env, group_size=config.group_size, **common)
    return DataParallelPPO(WorldVLNPolicy, env, **common)


def callbacks_of(config: DistributedTrainConfig, ctx: DistContext) -> list[BaseCallback]:
    """The run's callbacks: start from ``init``, checkpoints (rank 0), the weight check."""
    from sb3_worldvln.data_parallel import CheckIdentical
    from sb3_worldvln.grpo.callbacks import InitFromCheckpoint

    callbacks: list[BaseCallback] = []
    if config.init:
        # every rank reads it; rank 0's is broadcast
        callbacks.append(InitFromCheckpoint(pretrained.resolve(config.init, "init")))
    if config.checkpoint_every and ctx.is_main:
        every = max(1, config.checkpoint_every // (config.n_envs * ctx.world_size))  # in steps of one rank's envs
        callbacks.append(CheckpointCallback(every, str(pathlib.Path(config.save_path) / "checkpoints"),
                                            name_prefix=config.algo))
    if config.check_sync:
        callbacks.append(CheckIdentical())
    return callbacks


@main_process_only
def _write_config(config: DistributedTrainConfig, ctx: DistContext) -> None:
    out = pathlib.Path(config.save_path)
    out.mkdir(parents=True, exist_ok=True)
    record = {**dataclasses.asdict(config), "world_size": ctx.world_size}
    (out / "config.yml").write_text(yaml.safe_dump(record, sort_keys=False))


def train(config: DistributedTrainConfig, callback: MaybeCallback = None) -> OnPolicyAlgorithm:
    """Join the process group (if launched by torchrun), train, and have rank 0 save ``model.zip``.

    :param callback: further callbacks (every rank), after the config's.
    """
    ctx = init_distributed(config.device)
    _write_config(config, ctx)
    model = build_model(config, ctx)
    extra = [] if callback is None else callback if isinstance(callback, list) else [callback]
    try:
        model.learn(config.timesteps, callback=[*callbacks_of(config, ctx), *extra], tb_log_name=config.algo.upper())
        model.save(pathlib.Path(config.save_path) / "model")  # rank 0 only
    finally:
        model.get_env().close()  # Ray actors and subprocess workers end with the run, not the interpreter
    return model
