"""``device=`` end to end, checked on the CPU: no forward, rollout or update path of the package, nor a
whole stage-1 run, makes a tensor without naming its device (on a GPU it would land on the CPU and fail,
or copy, at its first use beside CUDA tensors); a policy's forward syncs the host at most where it must; a
``--device cuda`` on a machine without CUDA is a one-line error with exit code 2, and a stage-1 checkpoint
a CUDA run wrote resumes on the CPU (the GPU benchmark's own tests are in tests/bench/test_gpu_bench.py).

:class:`DeviceAudit` is a ``TorchFunctionMode``: it sees every torch call, and records each tensor
factory called from the package without ``device=`` and each host sync, by op and file:line.
"""

from __future__ import annotations

import os
import sys
from collections import Counter

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

import sb3_worldvln
from sb3_worldvln.cli import main as cli_main
from sb3_worldvln.devices import obs_to_device, resolve_device, to_device
from sb3_worldvln.errors import UsageError

vec_env = pytest.importorskip("sb3_worldvln.envs.vec_env")

pytestmark = pytest.mark.usefixtures("one_thread")

PACKAGE = os.path.dirname(os.path.abspath(sb3_worldvln.__file__))
# 32x32 frames, 1 + 4 frames of context, K = 4: the smallest shapes the tiny preset accepts.
ENV = dict(height=32, width=32, context_frames=4, segment_len=4, max_segments=2)
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")

FACTORIES = {torch.zeros, torch.ones, torch.empty, torch.full, torch.arange, torch.linspace, torch.logspace,
             torch.rand, torch.randn, torch.randint, torch.randperm, torch.eye, torch.tensor, torch.as_tensor,
             torch.empty_strided, torch.normal, torch.tril_indices, torch.triu_indices}
HOST_SYNCS = {torch.Tensor.cpu, torch.Tensor.item, torch.Tensor.tolist, torch.Tensor.__bool__,
              torch.Tensor.__int__, torch.Tensor.__float__}


class DeviceAudit(TorchFunctionMode):
    """Records torch calls made directly by code under ``root``: ``strays``, the tensor factories called
    without ``device=`` (``as_tensor`` of a tensor keeps its device and is not one), and ``syncs``, the
    calls that copy a tensor to the host, each counted as ``"op file:line"``."""

    def __init__(self, root: str = PACKAGE) -> None:
        super().__init__()
        self.root = root
        self.strays: Counter[str] = Counter()
        self.syncs: Counter[str] = Counter()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and kwargs.get("device") is None and not (
                func is torch.as_tensor and isinstance(args[0], torch.Tensor)):
            self._record(self.strays, func)
        elif func in HOST_SYNCS:
            self._record(self.syncs, func)
        return func(*args, **kwargs)

    def _record(self, counter: Counter[str], func) -> None:
        caller = sys._getframe(2)  # the frame that called the torch function
        if caller.f_code.co_filename.startswith(self.root):
            where = os.path.relpath(caller.f_code.co_filename, os.path.dirname(PACKAGE))
            counter[f"{func.__name__} {where}:{caller.f_lineno} ({caller.f_code.co_name})"] += 1


def _stray_sum(n: int) -> torch.Tensor:
    return torch.zeros(n).sum()  # the stray a GPU run would trip on


def test_audit_names_a_tensor_made_without_a_device():
    with DeviceAudit(root=os.path.abspath(__file__)) as audit:
        _stray_sum(3)
        torch.zeros(3, device="cpu").sum().item()
    assert list(audit.strays) == [f"zeros tests/test_device.py:{_stray_sum.__code__.co_firstlineno + 1} (_stray_sum)"]
    assert len(audit.syncs) == 1 and next(iter(audit.syncs)).startswith("item tests/test_device.py:")


def _policy(tokenizer: str = "hashed", **overrides):
    from sb3_worldvln.policy import WorldVLNPolicy

    torch.manual_seed(0)
    env = vec_env.AerialVLNVecEnv(2, tokenizer=tokenizer, **ENV)
    policy = WorldVLNPolicy(env.observation_space, env.action_space, lambda _: 1e-3, preset="tiny", **overrides)
    return policy.to("cpu"), env


def _obs(env) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(v, device="cpu").float() for k, v in env.reset().items()}


@pytest.mark.parametrize("tokenizer, overrides", [
    ("hashed", dict(latent_sampling=True, number_embedding=True, frame_stem_downsample=8)),
    ("glove", dict(action_head="gaussian")),
    ("minilm", dict(direct_mapping=True)),
])
def test_policy_paths_make_no_tensor_without_a_device(tokenizer, overrides):
    policy, env = _policy(tokenizer, **overrides)
    obs = _obs(env)
    with DeviceAudit() as audit:
        sample = policy.sample_segment(obs)
        policy.evaluate_segment(obs, sample.actions, sample.latent_tokens)
        for mode in ("expected", "argmax", "local", "calibrated"):
            policy.set_deterministic_mode(mode)
            policy.sample_segment(obs, deterministic=True)
        policy.predict_values(obs)
        policy.get_distribution(obs)
        if not policy.latent_sampling:
            policy.evaluate_actions(obs, sample.actions)
        policy.predict(env.reset(), deterministic=True)
    assert not audit.strays, f"tensors made without device=: {dict(audit.strays)}"


def test_a_forward_syncs_the_host_only_to_trim_the_instructions():
    policy, env = _policy("minilm")
    obs = _obs(env)
    policy.sample_segment(obs)  # the first batch is checked once (normalised observations, untrained stop)
    with DeviceAudit() as audit:
        policy.sample_segment(obs)
    sites = Counter()
    for site, n in audit.syncs.items():
        _, where, function = site.split(" ")
        sites[f"{where.rsplit(':', 1)[0]} {function}"] += n
    # Each one copy: the used instruction width, the ids' range check, the frozen MiniLM's cache keys.
    assert sites == {"sb3_worldvln/features.py (world_model_inputs)": 1, "sb3_worldvln/model/text.py (forward)": 1,
                     "sb3_worldvln/model/minilm.py (forward)": 1}, audit.syncs


@pytest.mark.parametrize("latent_sampling", [True, False])
def test_grpo_rollout_and_update_make_no_tensor_without_a_device(latent_sampling):
    from sb3_worldvln.grpo import GRPO

    env = vec_env.AerialVLNVecEnv(4, **ENV)
    model = GRPO("WorldVLNPolicy", env, policy_kwargs={"preset": "tiny", "latent_sampling": latent_sampling},
                 n_steps=2, batch_size=8, n_epochs=1, seed=0, device="cpu")
    _, callback = model._setup_learn(10**6, None)
    with DeviceAudit() as rollout:
        model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    with DeviceAudit() as update:
        model.train()
    assert not rollout.strays and not update.strays, f"tensors made without device=: {rollout.strays + update.strays}"
    # Per minibatch: the two of the policy's forward, the loss statistics, the loss and gradient norm.
    n_batches = -(-int(model.rollout_buffer.valid.sum()) // model.batch_size)
    assert sum(update.syncs.values()) <= 4 * n_batches, update.syncs
    batch = next(model.rollout_buffer.get(4))
    assert {t.device.type for t in (*batch.observations.values(), batch.actions, batch.advantages)} == {"cpu"}


def test_ppo_with_the_policy_makes_no_tensor_without_a_device():
    from stable_baselines3 import PPO

    from sb3_worldvln.policy import WorldVLNPolicy

    model = PPO(WorldVLNPolicy, vec_env.AerialVLNVecEnv(2, **ENV), n_steps=2, batch_size=4, n_epochs=1, seed=0,
                device="cpu",
                policy_kwargs={"preset": "tiny"})
    with DeviceAudit() as audit:
        model.learn(4)
    assert not audit.strays, f"tensors made without device=: {dict(audit.strays)}"


def _main_batch(policy, batch: int = 2):
    """A stage-1 main-phase batch of the right shapes (random frames and actions), on the CPU."""
    from sb3_worldvln.sft.losses import MainBatch

    config, space = policy.config, policy.observation_space
    frames = torch.randint(0, 256, (batch, 1 + config.context_frames + config.segment_len, *space["frames"].shape[1:]),
                           dtype=torch.uint8, device="cpu")
    with torch.no_grad():
        tokens = policy.extractor.tokenizer.encode(frames)
    instruction = torch.zeros(batch, space["instruction"].shape[0], dtype=torch.long, device="cpu")
    instruction[:, :5] = torch.randint(1, config.vocab_size, (batch, 5), device="cpu")
    return MainBatch(tokens=tokens, instruction=instruction,
                     expert_action=torch.rand(batch, config.segment_len, config.action_dim, device="cpu") * 2 - 1,
                     state=torch.zeros(batch, config.state_dim, device="cpu") if config.state_dim else None,
                     frames=frames[:, :1 + config.context_frames] if config.frame_stem_downsample else None)


@pytest.mark.parametrize("overrides", [{}, dict(direct_mapping=True)])
def test_stage1_main_step_makes_no_tensor_without_a_device(overrides):
    from sb3_worldvln.sft import SFTConfig
    from sb3_worldvln.sft.losses import MainObjective

    policy, _ = _policy(**overrides)
    objective = MainObjective(policy, SFTConfig(preset="tiny"))
    batch = _main_batch(policy)
    optimizer = torch.optim.AdamW(objective.parameters(), lr=1e-3)
    with DeviceAudit() as audit:
        objective(batch)["loss"].backward()
        optimizer.step()
    assert not audit.strays, f"tensors made without device=: {dict(audit.strays)}"


def test_stage1_tokenizer_teacher_and_alignment_steps_make_no_tensor_without_a_device():
    from sb3_worldvln.model.action_decoder import VideoActionTeacher, alignment_loss

    policy, _ = _policy()
    config, tokenizer = policy.config, policy.extractor.tokenizer
    tokenizer.requires_grad_(True).train()
    quantizer = tokenizer.quantizer
    quantizer.usage_updates.fill_(quantizer.RESTART_EVERY - 1)  # this step looks for dead codes
    teacher = VideoActionTeacher(config).to("cpu")
    clips = torch.randint(0, 256, (2, config.segment_len + 1, config.height, config.width, 3), dtype=torch.uint8,
                          device="cpu")
    actions = torch.rand(2, config.segment_len, config.action_dim, device="cpu") * 2 - 1
    with DeviceAudit() as audit:
        tokenizer.losses(clips)["loss"].backward()
        teacher.action_loss(teacher(clips), actions).backward()
        tokenizer.eval()  # frozen after its phase, as stage 1 has it
        with torch.no_grad():
            latents = tokenizer.embed(tokenizer.encode(clips))
        k_lat = latents.shape[1] - 1
        tokens = policy.action_decoder.embed(latents[:, :1], latents[:, -k_lat:])
        alignment_loss(tokens, teacher.embed(clips).detach()).backward()
    assert int(quantizer.usage_updates) == quantizer.RESTART_EVERY
    assert not audit.strays, f"tensors made without device=: {dict(audit.strays)}"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Six 32x32 demonstration episodes, some segments perturbed (so L_wm skips clips)."""
    from sb3_worldvln.sft import collect_demonstrations

    path = tmp_path_factory.mktemp("demos")
    collect_demonstrations("uavflow", path, 6, n_envs=3, progress=False, noise_prob=0.3, height=32, width=32)
    return path


def _stage1(demos, out, **overrides):
    """A stage-1 trainer of the tiny preset with every phase and loss on, a few steps each, on the CPU."""
    from sb3_worldvln.sft import DemoData, SFTConfig, Trainer

    config = dict(preset="tiny", minutes=30, batch_size=4, tokenizer_batch_size=2, teacher=True,
                  decoder_latents="both", goal_weight=0.5, language_weight=0.5, device="cpu",
                  model_overrides={"frame_stem_downsample": 8},
                  max_steps=dict(tokenizer=2, teacher=1, align=1, main=2), eval_every_minutes=1e-9, eval_episodes=1,
                  final_eval_episodes=1)
    return Trainer(DemoData(demos), out, SFTConfig(**{**config, **overrides}), progress=False)


def test_a_whole_stage1_run_makes_no_tensor_without_a_device(demos, tmp_path):
    trainer = _stage1(demos, tmp_path / "run")
    quantizer = trainer.tokenizer.quantizer
    quantizer.usage_updates.fill_(quantizer.RESTART_EVERY - 1)  # the first tokenizer step looks for dead codes
    with DeviceAudit() as audit:
        trainer.run()
    assert int(quantizer.usage_updates) == quantizer.RESTART_EVERY + 1
    assert {phase: stats.steps for phase, stats in trainer.state.phase_stats.items()} == dict(
        tokenizer=2, cache=0, teacher=1, align=1, main=2)
    assert [record["episodes"] for record in trainer.state.history] == [1, 1, 1]  # after each main step, final
    assert not audit.strays, f"tensors made without device=: {dict(audit.strays)}"
    # The trainer itself waits for the device once a step: one copy of the step's logged losses.
    assert sum(n for site, n in audit.syncs.items() if "sft/train.py" in site) == trainer.state.total_steps == 6
    devices = {t.device for m in trainer._modules().values() for t in (*m.parameters(), *m.buffers())}
    assert devices == {torch.device("cpu")} == {trainer.ctx.device}


def test_a_checkpoint_a_cuda_run_wrote_resumes_on_the_cpu(demos, tmp_path, monkeypatch):
    from sb3_worldvln.sft.train import CHECKPOINT

    plain = dict(goal_weight=0.0, language_weight=0.0, model_overrides={}, eval_every_minutes=0.0,
                 final_eval_episodes=0, average_from_minutes=0, average_every=1)
    with monkeypatch.context() as patch:  # every tensor written as a CUDA run writes it
        patch.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
        _stage1(demos, tmp_path, **plain, max_steps=dict(tokenizer=1, teacher=1, align=1, main=1)).run()
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA"):  # what a load without map_location meets
            torch.load(tmp_path / CHECKPOINT, weights_only=False)
    resumed = _stage1(demos, tmp_path, **plain, max_steps=dict(tokenizer=1, teacher=1, align=1, main=2))
    resumed.run(resume=True)
    assert resumed.state.phase_stats["main"].steps == 2 and resumed.state.weight_average.count == 2
    tensors = [*resumed.policy.state_dict().values(), *resumed.state.weight_average.sums.values(),
               *(v for s in resumed.optimizer("main").state.values() for v in s.values())]
    assert {t.device.type for t in tensors} == {"cpu"}


@NO_CUDA
def test_sft_cuda_without_cuda_is_one_line_and_exit_2_before_the_demonstrations(tmp_path, capsys):
    assert cli_main(["sft", "--out", str(tmp_path / "run"), "--episodes", "1", "--device", "cuda"]) == 2
    out = capsys.readouterr()
    lines = (out.out + out.err).strip().splitlines()
    assert len(lines) == 1 and "--device 'cuda': CUDA is not available on this machine" in lines[0], lines
    assert not (tmp_path / "run").exists()


@NO_CUDA
def test_a_stage1_trainer_on_cuda_without_cuda_is_one_line(demos, tmp_path):
    with pytest.raises(UsageError, match="SFTConfig.device 'cuda': CUDA is not available on this machine") as err:
        _stage1(demos, tmp_path, device="cuda")
    assert "\n" not in str(err.value)


def test_a_rank_past_the_machines_gpus_is_one_line(monkeypatch):
    from sb3_worldvln.sft.train import stage1_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert stage1_device("cuda", local_rank=0) == torch.device("cuda", 0)
    assert stage1_device("auto", local_rank=0) == torch.device("cuda", 0)
    with pytest.raises(UsageError, match=r"--device 'auto': the process with LOCAL_RANK=1 would drive GPU 1, but this "
                                         r"machine has 1 CUDA device\(s\)"):
        stage1_device("auto", local_rank=1, flag="--device")
    assert stage1_device("cpu", local_rank=1) == torch.device("cpu")


# ------------------------------------------------------------------------------------------ devices
def test_resolve_device_reads_cpu_and_auto_and_refuses_nonsense():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(UsageError, match=r"--device 'gpu' is not a torch device; valid: auto, cpu, cuda"):
        resolve_device("gpu")


@NO_CUDA
def test_resolve_device_says_cuda_is_missing_in_one_line():
    with pytest.raises(UsageError, match="--device 'cuda:0': CUDA is not available on this machine") as err:
        resolve_device("cuda:0")
    assert "\n" not in str(err.value)


def test_to_device_keeps_values_and_dtypes_on_the_cpu():
    frames = np.arange(24, dtype=np.uint8).reshape(2, 3, 4)[:, ::2]  # not contiguous
    out = to_device(frames, "cpu")
    assert out.dtype == torch.uint8 and out.device.type == "cpu" and np.array_equal(out.numpy(), frames)
    obs = obs_to_device({"a": np.ones(2, np.float32), "b": np.zeros(3, np.int64)}, torch.device("cpu"))
    assert obs["a"].dtype == torch.float32 and obs["b"].dtype == torch.int64


def test_to_device_pins_and_does_not_block_for_cuda(monkeypatch):
    calls = []
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda self: calls.append("pin") or self)
    monkeypatch.setattr(torch.Tensor, "to", lambda self, device, non_blocking=False: calls.append(
        (torch.device(device).type, non_blocking)) or self)
    out = obs_to_device({"frames": np.zeros((2, 3), np.uint8)}, "cuda")
    assert calls == ["pin", ("cuda", True)] and out["frames"].dtype == torch.uint8


@NO_CUDA
@pytest.mark.parametrize("argv", [
    ["eval", "--model", "hover", "--suite", "uavflow", "--episodes", "1", "--device", "cuda"],
    ["bench", "policy", "--presets", "tiny", "--device", "cuda"],
    ["train", "--device", "cuda", "--timesteps", "1"],
])
def test_cli_cuda_without_cuda_is_one_line_and_exit_2(argv, capsys):
    assert cli_main(argv) == 2
    out = capsys.readouterr()
    lines = (out.out + out.err).strip().splitlines()
    assert len(lines) == 1 and "CUDA is not available on this machine" in lines[0], lines
