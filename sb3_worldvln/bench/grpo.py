"""``sb3-worldvln bench grpo``: GRPO throughput beside PPO, and the advantage-mode / KL ablation.

* ``--what throughput``: GRPO and PPO with ``--policy``, and PPO with ``MultiInputPolicy``, on the same
  env with the same rollout size; env segments/s while collecting and optimizer steps/s while
  training, timed separately.
* ``--what ablation``: GRPO from one starting point (``--init``: any SB3 zip whose ``policy`` fits,
  e.g. a stage-1 model of ``--preset``) for every advantage mode x KL coefficient, with the
  comparison's other GRPO settings (:class:`~sb3_worldvln.experiments.compare.CompareConfig`); SR and NE on fixed
  val episodes before and after.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import torch as th
from stable_baselines3 import PPO

from sb3_worldvln.bench.common import best_rate, print_table, write_json
from sb3_worldvln.grpo.grpo import GRPO


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--what", choices=("throughput", "ablation"), default="throughput")
    parser.add_argument("--suite", default="uavflow", choices=("uavflow", "indoor"))
    parser.add_argument("--policy", default="MultiInputPolicy", help="policy alias or dotted class path")
    parser.add_argument("--init", default=None, help="SB3 zip whose policy parameters GRPO starts from")
    parser.add_argument("--preset", default=None, help="WorldVLNPolicy preset (policy_kwargs) of --init")
    parser.add_argument("--n-envs", type=int, default=16)
    parser.add_argument("--n-steps", type=int, default=20, help="segments per sub-env per rollout")
    parser.add_argument("--timesteps", type=int, default=2048)
    parser.add_argument("--modes", default="segment,group,mean,loo")
    parser.add_argument("--kl", default="0,0.04,0.9", help="comma-separated KL coefficients")
    parser.add_argument("--eval-episodes", type=int, default=40)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)


class _StepCounter:
    """Counts optimizer steps (an optimizer step post-hook)."""

    def __init__(self) -> None:
        self.steps = 0

    def __call__(self, *_: Any) -> None:
        self.steps += 1


def _env(args: argparse.Namespace):
    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv

    return AerialVLNVecEnv(args.n_envs, suite=args.suite, height=args.height, width=args.width)


def _policy(name: str) -> Any:
    if "." not in name:
        return name
    module, _, cls = name.rpartition(".")
    return getattr(__import__(module, fromlist=[cls]), cls)


def _throughput(args: argparse.Namespace) -> list[dict]:
    """Best of 3 rollouts (env segments/s, masked GRPO steps included) and of 3 updates (optimizer
    steps/s) each: the machine is shared, slow outliers are interference."""
    from sb3_worldvln.mlp_baseline import MLP_POLICY_KWARGS

    policy_kwargs = MLP_POLICY_KWARGS if args.policy == "MultiInputPolicy" else (
        {"preset": args.preset} if args.preset else None)
    runs = [("GRPO", GRPO, args.policy, policy_kwargs), ("PPO", PPO, args.policy, policy_kwargs)]
    if args.policy != "MultiInputPolicy":
        runs.append(("PPO", PPO, "MultiInputPolicy", MLP_POLICY_KWARGS))
    records = []
    for name, cls, policy, kwargs in runs:
        model = cls(_policy(policy), _env(args), n_steps=args.n_steps, batch_size=64, n_epochs=4,
                    seed=args.seed, policy_kwargs=kwargs)
        counter = _StepCounter()
        model.policy.optimizer.register_step_post_hook(counter)
        _, callback = model._setup_learn(10**9, None)

        def collect(model=model, callback=callback) -> int:
            before = model.num_timesteps
            model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
            return model.num_timesteps - before

        def update(model=model, counter=counter) -> int:
            before = counter.steps
            model.train()
            return counter.steps - before

        records.append({
            "algo": name, "policy": policy, "n_envs": args.n_envs, "n_steps": args.n_steps,
            "segments_per_s": best_rate(collect, min_time_s=0.0),
            "optimizer_steps_per_s": best_rate(update, min_time_s=0.0),
        })
    print_table(records, ["algo", "policy", "n_envs", "n_steps", "segments_per_s", "optimizer_steps_per_s"])
    return records


def _ablation(args: argparse.Namespace) -> list[dict]:
    from sb3_worldvln.evaluation import SB3Policy, evaluate

    def score(model: GRPO) -> dict:
        result = evaluate(SB3Policy(model), args.suite, split="val", episodes=args.eval_episodes,
                          progress=False, height=args.height, width=args.width).summary()
        return {"sr": result["sr"], "ne": result["ne"]}

    from sb3_worldvln.experiments.compare import CompareConfig

    settings = {**CompareConfig().grpo_kwargs, "n_steps": args.n_steps}
    settings.pop("kl_coef")
    policy_kwargs = {"preset": args.preset} if args.preset else None
    records = []
    before = None
    for mode in args.modes.split(","):
        for kl in (float(k) for k in args.kl.split(",")):
            th.manual_seed(args.seed)
            model = GRPO(_policy(args.policy), _env(args), advantage_mode=mode, kl_coef=kl, seed=args.seed,
                         policy_kwargs=policy_kwargs, **settings)
            if args.init:
                model.set_parameters(args.init, exact_match=False)
            before = before or score(model)
            start = time.perf_counter()
            model.learn(args.timesteps)
            after = score(model)
            records.append({"mode": mode, "kl_coef": kl, "sr_before": before["sr"], "sr_after": after["sr"],
                            "ne_before": before["ne"], "ne_after": after["ne"],
                            "train_s": time.perf_counter() - start})
    print_table(records, ["mode", "kl_coef", "sr_before", "sr_after", "ne_before", "ne_after", "train_s"])
    return records


def run(args: argparse.Namespace) -> int:
    records = _throughput(args) if args.what == "throughput" else _ablation(args)
    write_json(getattr(args, "json", None), records)
    return 0
