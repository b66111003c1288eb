"""``sb3-worldvln bench gpu``: GPU throughput of the ``small`` and ``base`` presets, stage-1 main-phase
samples/s and GRPO segments/s.

One command on a machine with a CUDA GPU, run from the repository's root, measures both presets and
writes ``benchmarks/results/gpu/<card>.json`` (``--out-dir``; ``--json FILE`` writes FILE instead), the
card named by ``torch.cuda.get_device_name``::

    sb3-worldvln bench gpu

* Stage 1, main phase: ``MainObjective`` (L_wm + L_act, what ``sb3-worldvln sft`` optimises after the
  tokenizer) on batches of ``SFTConfig().batch_size`` samples of the env's shapes, random frames tokenized
  by the model's own tokenizer and random expert actions; each step copies its batch from the host (as a
  data loader would) and runs AdamW with gradient clipping. Samples/s after warm-up steps.
* GRPO: ``GRPO(WorldVLNPolicy)`` at its defaults (``n_steps``, ``batch_size``, ``n_epochs``, ``group_size``)
  on ``--n-envs`` simulator sub-envs, on the CPU as always; ``collect_rollouts`` (env segments/s, masked
  segments of finished members included, as ``sb3-worldvln bench grpo`` counts them) and ``train`` (valid
  segments x epochs per second, and optimizer steps/s) timed separately, best of 3 after a warm-up.

CUDA timings end with ``torch.cuda.synchronize()``. Without CUDA it prints one line and exits 2;
``--device cpu`` runs a seconds-long smoke of the ``tiny`` preset at small sizes instead (``cpu.json``).
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import time
from typing import TYPE_CHECKING

import numpy as np

from sb3_worldvln.bench.common import best_rate, positive_int, print_table, write_json
from sb3_worldvln.errors import UsageError

if TYPE_CHECKING:  # torch and the package's models load when the benchmark runs, not for --help
    import torch

    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.policy import WorldVLNPolicy
    from sb3_worldvln.sft.losses import MainBatch

RESULTS = os.path.join("benchmarks", "results", "gpu")
# The smoke run: the smallest shapes the tiny preset accepts, a few steps of everything.
SMOKE = dict(presets=["tiny"], env_config=dict(height=32, width=32, context_frames=4, segment_len=4, max_segments=2),
             sft_batch=2, sft_steps=2, n_envs=4, grpo=dict(n_steps=2, batch_size=8, n_epochs=1))


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued kernels (CUDA runs them asynchronously), so a timing covers them."""
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def host_batch(policy: WorldVLNPolicy, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One main-phase batch on the host: frames (B, 1 + T_ctx + K, H, W, 3) uint8, instruction (B, L)
    int64 (the first 20 ids used, as typical instructions), expert_action (B, K, A) float32 in [-1, 1],
    state (B, S) float32."""
    config, space = policy.config, policy.observation_space
    frames = (batch, 1 + config.context_frames + config.segment_len, *space["frames"].shape[1:])
    instruction = np.zeros((batch, space["instruction"].shape[0]), np.int64)
    instruction[:, :20] = rng.integers(1, config.vocab_size, (batch, 20))
    return {"frames": rng.integers(0, 256, frames, dtype=np.uint8), "instruction": instruction,
            "expert_action": rng.uniform(-1, 1, (batch, config.segment_len, config.action_dim)).astype(np.float32),
            "state": np.zeros((batch, config.state_dim), np.float32)}


def main_batch(policy: WorldVLNPolicy, host: dict[str, np.ndarray], device: torch.device) -> MainBatch:
    """``host`` on ``device`` as the main phase reads it: the clips' tokens from the frozen tokenizer."""
    import torch

    from sb3_worldvln.devices import to_device
    from sb3_worldvln.sft.losses import MainBatch

    config = policy.config
    frames = to_device(host["frames"], device)
    with torch.no_grad():
        tokens = policy.extractor.tokenizer.encode(frames)
    return MainBatch(tokens=tokens, instruction=to_device(host["instruction"], device),
                     expert_action=to_device(host["expert_action"], device),
                     state=to_device(host["state"], device) if config.state_dim else None,
                     frames=frames[:, :1 + config.context_frames] if config.frame_stem_downsample else None)


def sft_samples_per_s(preset: str, env_config: dict, device: torch.device, batch: int, steps: int) -> dict:
    """Main-phase samples/s of ``preset`` (the model built by ``sft``'s own ``build_model`` for the drone env
    ``env_config``, on ``device``): ``steps`` timed steps after two warm-up steps."""
    import torch

    from sb3_worldvln.sft import SFTConfig
    from sb3_worldvln.sft.losses import MainObjective
    from sb3_worldvln.sft.train import build_model

    policy = build_model(env_config, preset, seed=0, device=device).policy
    config = SFTConfig(preset=preset)
    objective = MainObjective(policy, config)
    trained = [p for m in (policy.extractor.text_encoder, policy.extractor.world_model, policy.action_decoder)
               for p in m.parameters()]
    optimizer = torch.optim.AdamW(trained, lr=config.lr, weight_decay=config.weight_decay)
    host = host_batch(policy, batch, np.random.default_rng(0))

    def step() -> None:
        loss = objective(main_batch(policy, host, device))["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trained, config.grad_clip)
        optimizer.step()

    for _ in range(2):  # warm-up: kernel selection, the allocator's pools
        step()
    synchronize(device)
    start = time.perf_counter()
    for _ in range(steps):
        step()
    synchronize(device)
    seconds = time.perf_counter() - start
    return {"params": sum(p.numel() for p in policy.parameters()), "sft_batch": batch, "sft_steps": steps,
            "sft_main_samples_per_s": batch * steps / seconds}


def grpo_segments_per_s(preset: str, env: AerialVLNVecEnv, device: torch.device, kwargs: dict) -> dict:
    """GRPO rollout segments/s and update segments/s (and optimizer steps/s) of ``preset``."""
    from sb3_worldvln.grpo import GRPO
    from sb3_worldvln.policy import WorldVLNPolicy

    model = GRPO(WorldVLNPolicy, env, seed=0, device=device, policy_kwargs={"preset": preset}, **kwargs)
    steps = []  # optimizer steps of each update
    model.policy.optimizer.register_step_post_hook(lambda *_: steps.__setitem__(-1, steps[-1] + 1))
    _, callback = model._setup_learn(10**9, None)

    def collect() -> int:
        before = model.num_timesteps
        model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
        synchronize(device)
        return model.num_timesteps - before

    def update() -> int:
        steps.append(0)
        model.train()
        synchronize(device)
        return int(model.rollout_buffer.valid.sum()) * model.n_epochs

    rollout = best_rate(collect, min_time_s=0.0)
    updated = best_rate(update, min_time_s=0.0)  # the same rollout each time: as many segments and steps
    optimizer_steps = updated * steps[-1] / (int(model.rollout_buffer.valid.sum()) * model.n_epochs)
    return {"n_envs": env.num_envs, "grpo_n_steps": model.n_steps, "grpo_batch_size": model.batch_size,
            "grpo_n_epochs": model.n_epochs, "grpo_rollout_segments_per_s": rollout,
            "grpo_update_segments_per_s": updated, "grpo_optimizer_steps_per_s": optimizer_steps}


def card_name(device: torch.device) -> str:
    import torch

    return torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"


def result_path(out_dir: str, card: str) -> str:
    """``out_dir/<card>.json``, the card's name in lower case with runs of other characters as ``-``."""
    return os.path.join(out_dir, re.sub(r"[^a-z0-9]+", "-", card.lower()).strip("-") + ".json")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="cuda", help="cuda or cuda:N (default: cuda); cpu: a smoke run")
    parser.add_argument("--presets", nargs="+", default=None, help="default: small base (smoke: tiny)")
    parser.add_argument("--sft-steps", type=positive_int, default=20,
                        help="timed main-phase steps per preset (GPU run; the smoke times 2)")
    parser.add_argument("--n-envs", type=positive_int, default=16,
                        help="GRPO simulator sub-envs of the GPU run (default: 16; the smoke: 4)")
    parser.add_argument("--out-dir", default=RESULTS,
                        help="where <card>.json goes without --json (default: benchmarks/results/gpu)")


def run(args: argparse.Namespace) -> int:
    import torch

    from sb3_worldvln.devices import resolve_device
    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.model.config import PRESETS
    from sb3_worldvln.sft import SFTConfig

    unknown = sorted(set(args.presets or ()) - set(PRESETS))
    if unknown:
        raise UsageError(f"--presets {unknown} are not presets; valid: {sorted(PRESETS)}")
    try:
        device = resolve_device(args.device)
    except UsageError as err:
        raise UsageError(f"{err}; nothing was measured") from None
    smoke = device.type == "cpu"
    plan = SMOKE if smoke else dict(presets=["small", "base"], env_config={}, sft_batch=SFTConfig().batch_size,
                                    sft_steps=args.sft_steps, n_envs=args.n_envs, grpo={})
    env_config = plan["env_config"]
    rows = []
    for preset in args.presets or plan["presets"]:
        row = {"preset": preset}
        row.update(sft_samples_per_s(preset, env_config, device, plan["sft_batch"], plan["sft_steps"]))
        row.update(grpo_segments_per_s(preset, AerialVLNVecEnv(plan["n_envs"], **env_config), device, plan["grpo"]))
        rows.append(row)
        print_table([row], ["preset", "params", "sft_main_samples_per_s", "grpo_rollout_segments_per_s",
                            "grpo_update_segments_per_s", "grpo_optimizer_steps_per_s"])
    card = card_name(device)
    write_json(args.json or result_path(args.out_dir, card),
               {"card": card, "device": str(device), "smoke": smoke, "torch": torch.__version__,
                "cuda": torch.version.cuda, "cpu": platform.processor() or platform.machine(),
                "env_config": env_config or "the env's defaults", "rows": rows})
    return 0
