"""``sb3-worldvln bench env``: the batched VecEnv against SB3's DummyVecEnv and SubprocVecEnv.

All three run the same env id with the same random actions in the same process, so the ratios are
fair on a shared machine. A segment is one ``step`` of one sub-env (K frames rendered).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time

import numpy as np

from sb3_worldvln.bench.common import positive_int, print_table, write_json
from sb3_worldvln.env_util import VEC_ENV_KINDS, make_vec_env


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", default="worldvln/UAVFlow-v0", help="env id (default: %(default)s)")
    parser.add_argument("--n-envs", type=positive_int, nargs="+", default=[16, 64], help="sub-env counts")
    parser.add_argument("--kinds", nargs="+", default=list(VEC_ENV_KINDS), choices=VEC_ENV_KINDS)
    parser.add_argument("--seconds", type=float, default=3.0, help="timed seconds per case")
    parser.add_argument("--resolution", type=int, nargs=2, default=[64, 64], metavar=("H", "W"))


def measure(env_id: str, kind: str, n_envs: int, seconds: float, height: int, width: int) -> dict:
    """Segments/s of ``n_envs`` sub-envs stepped with uniform random actions (auto-resets included)."""
    with _single_threaded_workers(kind == "subproc"):
        venv = make_vec_env(env_id, n_envs=n_envs, seed=0, vec_env_cls=kind,
                            env_kwargs={"height": height, "width": width})
    try:
        rng = np.random.default_rng(0)
        shape = (n_envs, *venv.action_space.shape)
        venv.reset()
        venv.step(rng.uniform(-1, 1, shape).astype(np.float32))  # warm-up (JIT, caches)
        steps = 0
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            venv.step(rng.uniform(-1, 1, shape).astype(np.float32))
            steps += 1
        elapsed = time.perf_counter() - start
    finally:
        venv.close()
    segments = steps * n_envs / elapsed
    return {"vec_env": kind, "n_envs": n_envs, "resolution": [height, width],
            "segments_per_s": segments, "frames_per_s": segments * venv.action_space.shape[0]}


@contextlib.contextmanager
def _single_threaded_workers(enabled: bool):
    """Subprocess workers get one numba thread each: N processes x all cores would oversubscribe."""
    old = os.environ.get("NUMBA_NUM_THREADS")
    if enabled:
        os.environ["NUMBA_NUM_THREADS"] = "1"
    try:
        yield
    finally:
        if enabled:
            if old is None:
                os.environ.pop("NUMBA_NUM_THREADS", None)
            else:
                os.environ["NUMBA_NUM_THREADS"] = old


def run(args: argparse.Namespace) -> int:
    records = []
    for n in args.n_envs:
        for kind in args.kinds:
            print(f"measuring {kind} n_envs={n} ...", flush=True)
            records.append(measure(args.env, kind, n, args.seconds, *args.resolution))
        same_n = [r for r in records if r["n_envs"] == n]
        base = next((r["segments_per_s"] for r in same_n if r["vec_env"] == "dummy"), None)
        for r in same_n:
            if base:
                r["speedup_vs_dummy"] = r["segments_per_s"] / base
    print_table(records, ["vec_env", "n_envs", "segments_per_s", "frames_per_s", "speedup_vs_dummy"])
    write_json(args.json, records)
    return 0
