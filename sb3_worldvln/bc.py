"""Behaviour cloning of any SB3 actor-critic policy on oracle demonstrations.

The comparison's fair PPO baseline starts from the same demonstrations WorldVLN's stage 1 sees: the
policy's own distribution is fitted to the expert segments by maximum likelihood
(``-policy.evaluate_actions(obs, expert).log_prob``), so a Gaussian policy learns its mean and its
standard deviation together and PPO continues from a sensible exploration width.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from tqdm.auto import tqdm

from sb3_worldvln.sft.data import DemoData


def demo_observations(data: DemoData, index: np.ndarray) -> dict[str, np.ndarray]:
    """The env observations (``frames``, ``instruction``, ``state``) of demonstration samples ``index``."""
    return {"frames": data.observation_frames(index), "instruction": data.instruction[index],
            "state": data.state[index]}


def behaviour_clone(
    model: BaseAlgorithm,
    data: DemoData,
    seconds: float,
    batch_size: int = 64,
    max_steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, float]:
    """Fit ``model.policy`` to the expert actions of ``data`` with its own optimizer.

    :param seconds: wall-clock budget; ``max_steps`` an optional step limit (whichever comes first).
    :return: ``steps``, ``seconds`` and the final negative log-likelihood ``nll`` (per segment).
    """
    if seconds <= 0 and not max_steps:
        raise ValueError(f"seconds={seconds} must be > 0 (or give max_steps)")
    policy = model.policy
    policy.set_training_mode(True)
    rng = np.random.default_rng(seed)
    start, steps, nll = time.perf_counter(), 0, float("nan")
    bar = tqdm(desc="behaviour cloning", unit="step", total=max_steps, disable=not progress)
    while time.perf_counter() - start < seconds and (max_steps is None or steps < max_steps):
        index = rng.integers(0, len(data), batch_size)
        obs, _ = policy.obs_to_tensor(demo_observations(data, index))
        actions = torch.as_tensor(data.expert_action[index], device=policy.device).flatten(1)
        _, log_prob, _ = policy.evaluate_actions(obs, actions)
        loss = -log_prob.mean()
        policy.optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        policy.optimizer.step()
        steps, nll = steps + 1, float(loss.detach())
        bar.update(1)
        bar.set_postfix(nll=f"{nll:.2f}")
    bar.close()
    policy.set_training_mode(False)
    return {"steps": steps, "seconds": time.perf_counter() - start, "nll": nll}
