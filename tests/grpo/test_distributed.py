"""GRPO and PPO(WorldVLNPolicy) data-parallel on 2 CPU processes (gloo, loopback): the ranks' weights
identical after every optimizer step, rank 0 the only writer, global timesteps, GRPO's zip resumed at
world size 1; world size 1 is the plain single-process run; the weighted gradient all-reduce and the
entry's config."""

import pathlib

import pytest
import torch as th
from distributed_util import enter_rank_folder, files_under
from stable_baselines3.common.callbacks import BaseCallback

pytest.importorskip("sb3_worldvln.envs.vec_env")
pytest.importorskip("sb3_worldvln.policy")

from sb3_worldvln.cli import build_parser  # noqa: E402
from sb3_worldvln.commands.train import config_of  # noqa: E402
from sb3_worldvln.distributed import (  # noqa: E402
    DistContext,
    all_reduce_gradients,
    module_digest,
    spawn_loopback_ranks,
)
from sb3_worldvln.errors import UsageError  # noqa: E402
from sb3_worldvln.grpo.distributed_train import DistributedTrainConfig, train  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

# The smallest shapes the tiny preset accepts (as in test_grpo_worldvln.py).
ENV = dict(height=32, width=32, context_frames=4, segment_len=4, max_segments=2)
TINY = dict(preset="tiny", n_steps=2, n_epochs=2, learning_rate=1e-3, seed=0, tensorboard=False, save_path="run",
            env_kwargs=ENV)
CONFIGS = {
    # 1 group of 4 per rank; 2 rollouts of at most 2 segments per env.
    "grpo": dict(algo="grpo", n_envs=4, group_size=4, batch_size=4, timesteps=24),
    "ppo": dict(algo="ppo", n_envs=2, batch_size=2, timesteps=8),
}
TIMEOUT_S = 120


class Recorder(BaseCallback):
    """Per optimizer step the digest of the policy's parameters; per update (rollout start, training
    end) the digests of every saved module's state and the logged training loss."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[int] = []
        self.states: list[list[int]] = []
        self.losses: list[float] = []

    def _on_training_start(self) -> None:
        policy = self.model.policy
        policy.optimizer.register_step_post_hook(lambda *_: self.steps.append(_parameter_digest(policy)))

    def _record(self) -> None:
        modules = [getattr(self.model, name) for name in ("policy", "ref_policy") if hasattr(self.model, name)]
        self.states.append([module_digest(m) for m in modules])
        if "train/loss" in self.model.logger.name_to_value:
            self.losses.append(self.model.logger.name_to_value["train/loss"])

    def _on_rollout_start(self) -> None:
        self._record()

    def _on_training_end(self) -> None:
        self._record()

    def _on_step(self) -> bool:
        return True

    def result(self) -> dict:
        return {"steps": self.steps, "states": self.states, "losses": self.losses,
                "num_timesteps": self.model.num_timesteps}


def _parameter_digest(module: th.nn.Module) -> int:
    holder = th.nn.Module()
    for i, p in enumerate(module.parameters()):
        holder.register_parameter(f"p{i}", p)
    return module_digest(holder)


def _config(algo: str, rank: int = 0, **changes) -> DistributedTrainConfig:
    config = {**TINY, **CONFIGS[algo], **changes}
    if algo == "grpo" and rank == 1:
        # Episodes of one segment: fewer valid segments than rank 0, so rank 1 makes zero-weight steps.
        config["env_kwargs"] = {**ENV, "max_segments": 1}
    return DistributedTrainConfig(**config)


def _reduce_check(ctx: DistContext) -> dict:
    """Rank r: a has grad r + 1 with weight r + 1, b a grad on rank 1 only, c none anywhere."""
    a, b, c = (th.nn.Parameter(th.zeros(3)) for _ in range(3))
    a.grad = th.full((3,), float(ctx.rank + 1))
    if ctx.rank == 1:
        b.grad = th.full((3,), 6.0)
    all_reduce_gradients([a, b, c], ctx, weight=ctx.rank + 1)
    return {"a": a.grad.tolist(), "b": b.grad.tolist(), "c": c.grad}


def _worker(rank: int, world_size: int, root: str, algo: str) -> dict:
    """One torchrun-like rank: its own working directory, a training run."""
    enter_rank_folder(rank, root)
    from sb3_worldvln.distributed import init_distributed, shutdown

    try:
        reduced = _reduce_check(init_distributed("cpu", timeout_s=TIMEOUT_S))
        recorder = Recorder()
        # Every writer on: tensorboard, checkpoints after every rollout, the model at the end.
        train(_config(algo, rank, tensorboard=True, checkpoint_every=1), recorder)
        return {**recorder.result(), "reduced": reduced}
    finally:
        shutdown()


@pytest.mark.parametrize("algo", ["grpo", "ppo"])
def test_two_ranks_stay_identical_and_only_rank_0_writes(tmp_path, algo):
    results = spawn_loopback_ranks(_worker, 2, str(tmp_path), algo)
    first, second = results[0], results[1]
    assert len(first["steps"]) >= 2, first["steps"]
    assert first["steps"] == second["steps"], "the ranks' weights differ after an optimizer step"
    assert len(set(first["steps"])) == len(first["steps"]), "an optimizer step left the weights unchanged"
    # The whole saved state (GRPO: policy and reference, buffers included) after every update.
    assert first["states"] == second["states"]
    # Each rank trains on its own episodes: its losses are its own.
    assert first["losses"] != second["losses"]
    # Timesteps are the run's, all ranks together, the same on both.
    assert first["num_timesteps"] == second["num_timesteps"] >= CONFIGS[algo]["timesteps"]

    assert files_under(tmp_path / "rank1") == []
    written = files_under(tmp_path / "rank0")
    assert {"run/config.yml", "run/model.zip"} <= set(written), written
    assert any(name.startswith(f"run/tensorboard/{algo.upper()}_1/events") for name in written), written
    assert any(name.startswith("run/checkpoints/") for name in written), written

    if algo == "grpo":
        _resume_at_world_size_one(tmp_path / "rank0/run/model.zip", first)
        for rank in (0, 1):
            reduced = results[rank]["reduced"]
            assert reduced["a"] == pytest.approx([5 / 3] * 3)  # (1 * 1 + 2 * 2) / (1 + 2)
            assert reduced["b"] == pytest.approx([4.0] * 3)  # (0 + 2 * 6) / 3: zeros where a rank has none
            assert reduced["c"] is None


def _resume_at_world_size_one(path: pathlib.Path, result: dict) -> None:
    """The world-size-2 zip, loaded in this plain process: the ranks' final state, and it trains on."""
    from sb3_worldvln.env_util import make_vec_env
    from sb3_worldvln.grpo import GRPO

    env = make_vec_env("worldvln/UAVFlow-v0", n_envs=4, env_kwargs=ENV)
    model = GRPO.load(path, env=env, tensorboard_log=None)  # the zip names rank 0's relative folder
    assert [module_digest(model.policy), module_digest(model.ref_policy)] == result["states"][-1]
    assert model.num_timesteps == result["num_timesteps"]
    model.learn(8, reset_num_timesteps=False)
    assert model.num_timesteps >= result["num_timesteps"] + 8


@pytest.mark.parametrize("algo", ["grpo", "ppo"])
def test_world_size_one_is_the_plain_run(tmp_path, monkeypatch, algo):
    from stable_baselines3 import PPO

    from sb3_worldvln.env_util import make_vec_env
    from sb3_worldvln.grpo import GRPO
    from sb3_worldvln.policy import WorldVLNPolicy

    monkeypatch.chdir(tmp_path)
    for name, value in dict(RANK="0", WORLD_SIZE="1", LOCAL_RANK="0").items():
        monkeypatch.setenv(name, value)
    config = _config(algo)
    launched = Recorder()
    train(config, launched)

    kwargs = dict(n_steps=config.n_steps, batch_size=config.batch_size, n_epochs=config.n_epochs,
                  learning_rate=config.learning_rate, seed=config.seed, device="cpu",
                  policy_kwargs={"preset": config.preset})
    env = make_vec_env(config.env_id, n_envs=config.n_envs, env_kwargs=ENV)
    if algo == "grpo":
        plain = GRPO("WorldVLNPolicy", env, group_size=config.group_size, **kwargs)
    else:
        plain = PPO(WorldVLNPolicy, env, **kwargs)
    by_hand = Recorder()
    plain.learn(config.timesteps, callback=by_hand)

    assert launched.losses and launched.losses == by_hand.losses
    assert launched.steps == by_hand.steps
    assert launched.model.num_timesteps == plain.num_timesteps


def _cli_config(*argv):
    return config_of(build_parser(["train"]).parse_args(["train", *argv]))


def test_config_from_yaml_and_flags(tmp_path):
    path = tmp_path / "run.yml"
    path.write_text("algo: ppo\npreset: tiny\nn_envs: 8\nenv_kwargs: {height: 32}\n")
    config = _cli_config("--config", str(path), "--n-envs", "4", "--no-tensorboard", "--algo-kwargs", "{kl_coef: 0.1}")
    assert (config.algo, config.preset, config.n_envs, config.tensorboard) == ("ppo", "tiny", 4, False)
    assert config.env_kwargs == {"height": 32} and config.algo_kwargs == {"kl_coef": 0.1}
    path.write_text("n_env: 8\n")
    with pytest.raises(UsageError, match="unknown keys \\['n_env'\\]"):
        _cli_config("--config", str(path))
    with pytest.raises(UsageError, match="multiple of group_size=4"):
        _cli_config("--n-envs", "6")
    with pytest.raises(UsageError, match="is not a yaml mapping"):
        _cli_config("--env-kwargs", "64")
    with pytest.raises(UsageError, match=r"ray_actors=3 must be 0 \(no Ray\) or divide n_envs=16"):
        _cli_config("--ray-actors", "3")


class _Built(Exception):
    pass


def test_ray_actors_build_the_envs_in_ray_actors_with_whole_groups(monkeypatch):
    """``--ray-actors N``: make_vec_env(vec_env_cls="ray", n_actors=N), GRPO's group size checked per actor."""
    from sb3_worldvln.grpo.distributed_train import build_model

    def fake_make_vec_env(env_id, **kwargs):
        raise _Built(kwargs)

    monkeypatch.setattr("sb3_worldvln.env_util.make_vec_env", fake_make_vec_env)
    for algo, ray_kwargs in (("grpo", {"group_size": 4}), ("ppo", {})):
        with pytest.raises(_Built) as built:
            build_model(_cli_config("--ray-actors", "2", "--algo", algo), DistContext())
        assert built.value.args[0] == dict(n_envs=16, env_kwargs={}, vec_env_cls="ray", n_actors=2,
                                           ray_kwargs=ray_kwargs)
    with pytest.raises(_Built) as built:
        build_model(_cli_config(), DistContext())
    assert built.value.args[0] == dict(n_envs=16, env_kwargs={})  # no Ray by default


def test_cli_errors_are_one_line_with_exit_2(tmp_path, capsys):
    from sb3_worldvln.cli import main

    assert main(["train", "--n-envs", "6"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "multiple of group_size=4" in err


def test_placement_from_torchrun_variables(monkeypatch):
    from sb3_worldvln.distributed import init_distributed, torchrun_placement

    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    assert torchrun_placement() == (0, 1, 0)
    monkeypatch.setenv("RANK", "1")
    with pytest.raises(ValueError, match="only \\['RANK'\\] are set"):
        torchrun_placement()
    monkeypatch.setenv("WORLD_SIZE", "1")
    monkeypatch.setenv("LOCAL_RANK", "0")
    with pytest.raises(ValueError, match="valid is 0 <= RANK < WORLD_SIZE"):
        torchrun_placement()
    monkeypatch.setenv("RANK", "0")
    ctx = init_distributed("cpu")  # world size 1: no process group, every helper a no-op
    assert (ctx.rank, ctx.world_size, ctx.is_main, ctx.active) == (0, 1, True, False)


def test_init_builds_the_starting_zips_architecture_and_env(tmp_path):
    """A starting zip trained as another architecture than ``preset`` (here latent_dim 8 at 32x32, K 4)
    is loaded into its own architecture and env, with no env_kwargs: the run's first policy is its policy."""
    from sb3_worldvln.distributed import DistContext
    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.grpo import GRPO
    from sb3_worldvln.grpo.distributed_train import build_model, callbacks_of

    start = GRPO("WorldVLNPolicy", AerialVLNVecEnv(4, **ENV), n_steps=2, batch_size=4, n_epochs=1, seed=1,
                 policy_kwargs={"preset": "tiny", "latent_dim": 8})
    start.save(tmp_path / "start.zip")
    config = DistributedTrainConfig(**{**TINY, **CONFIGS["grpo"], "env_kwargs": {"max_segments": 2}},
                                    init=str(tmp_path / "start.zip"))
    assert config.preset == "tiny" and "height" not in config.env_kwargs
    model = build_model(config, DistContext())
    assert model.policy.config.latent_dim == 8 and model.observation_space == start.observation_space
    (init,) = [c for c in callbacks_of(config, DistContext()) if c.__class__.__name__ == "InitFromCheckpoint"]
    init.init_callback(model)
    init.on_training_start(locals(), globals())
    for ours, theirs in zip(model.policy.state_dict().values(), start.policy.state_dict().values(), strict=True):
        assert th.equal(ours, theirs)


class _CloseCounter(BaseCallback):
    """Counts calls of the run's VecEnv ``close`` (wrapped when training starts)."""

    def __init__(self, fail: bool = False) -> None:
        super().__init__()
        self.closed, self.fail = 0, fail

    def _on_training_start(self) -> None:
        env = self.model.get_env()
        close = env.close

        def counted() -> None:
            self.closed += 1
            close()

        env.close = counted

    def _on_step(self) -> bool:
        if self.fail:
            raise RuntimeError("planted failure")
        return True


def test_train_closes_its_env_at_the_end_and_on_a_failure(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    done = _CloseCounter()
    train(_config("grpo"), done)
    assert done.closed == 1
    failed = _CloseCounter(fail=True)
    with pytest.raises(RuntimeError, match="planted failure"):
        train(_config("grpo", save_path="failed"), failed)
    assert failed.closed == 1
