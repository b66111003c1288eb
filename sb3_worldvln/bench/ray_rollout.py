"""``sb3-worldvln bench ray``: GRPO rollout segments/s, the in-process batched env beside RayVecEnv with 1
and 2 actors, same total sub-envs (needs the ``ray`` extra).

Each variant builds GRPO on its env and times ``collect_rollouts`` (one rollout = every group's episode,
at most ``--n-steps`` segments, masked slots of finished members included, as ``sb3-worldvln bench grpo``
counts them), best of ``--repeats`` after a warm-up (the median too): the machine may be shared, slow
outliers are interference, and the variants take turns repeat by repeat. One local Ray instance serves
the Ray variants, each actor holding ``n_envs / actors`` sub-envs (whole groups) and one logical CPU (all
variants live at once, so the instance has as many logical CPUs as the variants have actors)::

    OMP_NUM_THREADS=1 sb3-worldvln bench ray --json benchmarks/results/ray_rollout/tiny_32px.json

Beside it, the env alone: random segments stepped without a policy (the part the actors can run in
parallel). The record also gives the bytes one segment moves between an actor and the driver (observation and
action of one sub-env), the figure a scaling estimate for links between machines needs.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import time

import numpy as np

from sb3_worldvln.bench.common import positive_int, print_table, write_json
from sb3_worldvln.errors import UsageError


def rollout_counter(env, args: argparse.Namespace):
    """A function that runs one GRPO ``collect_rollouts`` on ``env`` and returns its segments."""
    from sb3_worldvln.grpo import GRPO

    model = GRPO(args.policy, env, group_size=args.group_size, n_steps=args.n_steps, batch_size=64, n_epochs=1,
                 seed=args.seed, policy_kwargs={"preset": args.preset})
    _, callback = model._setup_learn(10**9, None)

    def collect() -> int:
        before = model.num_timesteps
        model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
        return model.num_timesteps - before

    return collect


def step_counter(env, seed: int):
    """A function that steps ``env`` with random segments ``--n-steps`` times (no policy) and returns them."""
    rng = np.random.default_rng(seed)
    shape = (env.num_envs, *env.action_space.shape)
    env.reset()

    def step() -> int:
        env.step(rng.uniform(-1, 1, shape).astype(np.float32))
        return env.num_envs

    return step


def timed_rate(collect, min_time_s: float) -> float:
    """Segments/s of ``collect`` run until at least ``min_time_s`` has passed."""
    segments, start = 0, time.perf_counter()
    while time.perf_counter() - start < min_time_s or not segments:
        segments += collect()
    return segments / (time.perf_counter() - start)


def segment_bytes(env) -> int:
    """Bytes of one sub-env's observation and action: what a segment sends over an actor's link."""
    spaces = env.observation_space.spaces.values()
    return int(sum(np.prod(s.shape) * np.dtype(s.dtype).itemsize for s in spaces)
               + np.prod(env.action_space.shape) * np.dtype(env.action_space.dtype).itemsize)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n-envs", type=positive_int, default=16, help="sub-envs in total, every variant")
    parser.add_argument("--group-size", type=positive_int, default=4)
    parser.add_argument("--n-steps", type=positive_int, default=8, help="segment slots per round")
    parser.add_argument("--actors", default="1,2", help="comma-separated actor counts of the Ray variants")
    parser.add_argument("--policy", default="WorldVLNPolicy")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--height", type=positive_int, default=32)
    parser.add_argument("--width", type=positive_int, default=32)
    parser.add_argument("--repeats", type=positive_int, default=5)
    parser.add_argument("--min-time-s", type=float, default=1.0, help="least seconds per repeat")
    parser.add_argument("--seed", type=int, default=0)


def actor_counts(args: argparse.Namespace) -> list[int]:
    """``--actors`` as integers, each splitting ``--n-envs`` into whole groups per actor."""
    counts = []
    for entry in args.actors.split(","):
        actors = int(entry) if entry.strip().isdigit() else 0
        if actors < 1 or args.n_envs % (actors * args.group_size):
            raise UsageError(f"--actors {entry}: each count must be an integer >= 1 that splits n_envs={args.n_envs} "
                             f"into whole groups of {args.group_size} per actor")
        counts.append(actors)
    return counts


def run(args: argparse.Namespace) -> int:
    counts = actor_counts(args)
    try:
        import ray
    except ImportError:
        from sb3_worldvln.envs.ray_vec_env import INSTALL_HINT

        raise UsageError(f"bench ray needs Ray, which is not installed: {INSTALL_HINT}") from None
    import torch as th

    from sb3_worldvln.envs.ray_vec_env import RayVecEnv
    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv

    th.set_num_threads(1)
    env_kwargs = dict(height=args.height, width=args.width)
    ray.init(num_cpus=sum(counts), include_dashboard=False, log_to_driver=False, logging_level="warning")
    common = {"n_envs": args.n_envs, "group_size": args.group_size, "n_steps": args.n_steps,
              "policy": args.policy, "preset": args.preset, "height": args.height, "width": args.width}
    variants = [("in-process", 0)] + [("ray", actors) for actors in counts]
    envs, collectors, steppers = [], [], []
    rates, env_rates = [[] for _ in variants], [[] for _ in variants]
    try:
        for _, actors in variants:
            if actors:
                per_actor = functools.partial(AerialVLNVecEnv, args.n_envs // actors, **env_kwargs)
                envs.append(RayVecEnv([per_actor] * actors, group_size=args.group_size))
            else:
                envs.append(AerialVLNVecEnv(args.n_envs, **env_kwargs))
            collectors.append(rollout_counter(envs[-1], args))
            collectors[-1]()  # warm-up: JIT compilation, caches, the actors' first calls
            steppers.append(step_counter(envs[-1], args.seed))
        load = os.getloadavg()[0]
        # Interleaved repeats: on a shared machine a burst of load hits every variant alike.
        for _ in range(args.repeats):
            for k, (collect, step) in enumerate(zip(collectors, steppers)):
                rates[k].append(timed_rate(collect, args.min_time_s))
                env_rates[k].append(timed_rate(step, args.min_time_s / 2))
    finally:
        for env in envs:
            env.close()
        ray.shutdown()
    records = [{"env": name, "actors": actors, **common, "segments_per_s": max(rate),
                "segments_per_s_median": float(np.median(rate)), "env_only_segments_per_s": max(env_rate),
                "segment_bytes": segment_bytes(env),
                "load_1min_before": load, "cpus": os.cpu_count(), "ray": ray.__version__,
                "machine": platform.processor() or platform.machine()}
               for (name, actors), rate, env_rate, env in zip(variants, rates, env_rates, envs)]
    write_json(args.json, records)
    print_table(records, ["env", "actors", "n_envs", "segments_per_s", "segments_per_s_median",
                           "env_only_segments_per_s", "segment_bytes"])
    return 0
