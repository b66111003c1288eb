"""One evaluation loop over the SB3 ``VecEnv`` API: run a policy until each requested episode ends.

Works on any VecEnv (the drone suites' batched ``AerialVLNVecEnv``, SB3's ``DummyVecEnv`` /
``SubprocVecEnv`` over the highway tasks or a user's env, a ``MAVLinkVecEnv``) and returns one record
per episode built from its final ``info``. Simulator-specific tables (SR / NE / nDTW per class) are
layered on these records in :mod:`sb3_worldvln.evaluation`.

A policy here is anything with ``act(obs, infos) -> actions``: ``obs`` the batched observation,
``infos`` the sub-envs' latest infos (the reset info right after a reset), actions
``(n_envs, *action_space.shape)``. :class:`OraclePolicy`, :class:`HoverPolicy` and
:class:`RandomPolicy` are the built-in baselines; :class:`SB3Policy` wraps any Stable-Baselines3 model.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
from gymnasium import spaces
from tqdm.auto import tqdm

# Final-info keys copied into a record where the env reports them (metres, radians, labels).
INFO_KEYS = ("episode_id", "split", "class_id", "difficulty", "category", "distance_to_goal", "goal_distance",
             "yaw_error")
DEFAULT_MAX_STEPS = 10_000


class Policy(Protocol):
    def act(self, obs: dict[str, np.ndarray], infos: Sequence[dict]) -> np.ndarray: ...


class OraclePolicy:
    """The env's expert (``info["expert_action"]``): the upper bound, 100% on the drone suites by construction."""

    name = "oracle"

    def act(self, obs, infos):
        missing = [i for i, info in enumerate(infos) if "expert_action" not in info]
        if missing:
            raise ValueError(f"the oracle needs info['expert_action'] from every sub-env; sub-envs {missing} "
                             "have none (docs/custom_env.md: the info keys)")
        return np.stack([info["expert_action"] for info in infos])


class _ShapedBaseline:
    """A baseline whose actions take the env's action shape: ``action_space``'s, or else the shape of
    ``info["expert_action"]`` (which every env of this package reports)."""

    def __init__(self, action_space: spaces.Space | None = None) -> None:
        self.action_space = action_space

    def _shape(self, infos: Sequence[dict]) -> tuple[int, ...]:
        one = self.action_space.shape if self.action_space is not None else infos[0]["expert_action"].shape
        return (len(infos), *one)


class HoverPolicy(_ShapedBaseline):
    """Never moves: stops at once. Must stay near 0% SR on every suite."""

    name = "hover"

    def act(self, obs, infos):
        return np.zeros(self._shape(infos), np.float32)


class RandomPolicy(_ShapedBaseline):
    """Uniform random waypoints in [-1, 1]."""

    name = "random"

    def __init__(self, seed: int = 0, action_space: spaces.Space | None = None) -> None:
        super().__init__(action_space)
        self.rng = np.random.default_rng(seed)

    def act(self, obs, infos):
        return self.rng.uniform(-1.0, 1.0, self._shape(infos)).astype(np.float32)


class SB3Policy:
    """Any Stable-Baselines3 model (``model.predict``), deterministic by default."""

    def __init__(self, model, deterministic: bool = True, name: str = "model") -> None:
        self.model = model
        self.deterministic = deterministic
        self.name = name

    def act(self, obs, infos):
        actions, _ = self.model.predict(obs, deterministic=self.deterministic)
        return actions


BASELINES = {"oracle": OraclePolicy, "hover": HoverPolicy, "random": RandomPolicy}


def run_episodes(policy, venv, episodes: int | Sequence[dict | None], *, deterministic: bool = True,
                 extras: Callable[[dict], dict] | None = None, max_steps: int = DEFAULT_MAX_STEPS,
                 progress: bool = False, desc: str = "eval") -> list[dict[str, Any]]:
    """Run ``policy`` on ``venv`` until each of ``episodes`` has ended; one record per episode, in order.

    A sub-env whose episode ends starts the next pending one; once none is pending it keeps stepping
    (the VecEnv's own auto-reset episode), ignored, until the others end.

    :param policy: an ``act(obs, infos)`` :class:`Policy`, or an SB3 model or policy (anything with
        ``predict``), run as :class:`SB3Policy` with ``deterministic``.
    :param venv: an SB3 VecEnv (``reset`` / ``step`` with auto-reset, per-episode ``infos``).
    :param episodes: how many episodes (each the one the env resets to: seed it with ``venv.seed``
        first for reproducible ones), or one reset-options dict per episode (e.g. ``{"episode_id": 3,
        "split": "test"}``: exact episodes on envs with ``supports_exact_reset``). The first
        ``num_envs`` start through ``venv.set_options`` and ``venv.reset()``; the later ones through
        the sub-env's own ``reset(options=...)`` (``venv.env_method``), as SB3's auto-reset takes no
        options, so ``venv`` must then be the VecEnv itself, not a ``VecEnvWrapper``.
    :param deterministic: for a model given as ``policy``: its mode (True) or sampled actions.
    :param extras: ``final_info -> dict`` of more record keys (they override the generic ones).
    :param max_steps: guard on one episode's length in ``venv.step`` calls: an episode still running
        after that many ends with ``end_reason = "max_steps"`` (its sub-env restarted through its own
        ``reset``, as for exact episodes).
    :return: per episode: ``return`` (sum of rewards), ``length`` (steps), ``success`` (bool, from
        ``is_success`` / ``success``, None where the env reports neither), ``end_reason``
        (``info["end_reason"]``, else ``"truncated"`` / ``"terminated"``), ``instructions`` (the reset
        option's style, else None), ``instruction`` (``info["instruction_text"]``, else None), the
        :data:`INFO_KEYS` the final info holds, then ``extras``.
    :raises ValueError: for a bad count, options or ``max_steps``, or a wrapped VecEnv with options.
    """
    options = _episode_options(episodes)
    if not callable(getattr(policy, "act", None)):
        policy = SB3Policy(policy, deterministic)
    if max_steps < 1:
        raise ValueError(f"max_steps={max_steps} must be >= 1")
    n = venv.num_envs
    refills = any(o is not None for o in options[n:])
    if refills and venv is not venv.unwrapped:
        raise ValueError(f"exact episodes beyond the first {n} restart sub-envs one by one, which a "
                         f"{type(venv).__name__} wrapper would not see; pass the VecEnv itself")
    first = options[:n]
    if any(o is not None for o in first):
        venv.set_options([o or {} for o in first] + [{}] * (n - len(first)))
    obs = venv.reset()
    infos = _reset_infos(venv)
    slot_episode: list[int | None] = [j if j < len(options) else None for j in range(n)]
    returns, lengths = np.zeros(n), np.zeros(n, np.int64)
    records: list[dict | None] = [None] * len(options)
    pending = min(n, len(options))
    bar = tqdm(total=len(options), desc=desc, disable=not progress, unit="ep")
    while any(e is not None for e in slot_episode):
        obs, rewards, dones, step_infos = venv.step(policy.act(obs, infos))
        reset_infos = _reset_infos(venv)
        infos = [reset_infos[i] if dones[i] else step_infos[i] for i in range(n)]
        for i, episode in enumerate(slot_episode):
            if episode is None:
                continue
            returns[i] += float(rewards[i])
            lengths[i] += 1
            if not (dones[i] or lengths[i] >= max_steps):
                continue
            reason = None if dones[i] else "max_steps"
            records[episode] = _record(step_infos[i], returns[i], lengths[i], options[episode], reason, extras)
            bar.update(1)
            returns[i], lengths[i] = 0.0, 0
            slot_episode[i] = pending if pending < len(options) else None
            if slot_episode[i] is None:
                continue
            if options[pending] is not None or not dones[i]:  # start exactly this episode in sub-env i
                sub_obs, infos[i] = venv.env_method("reset", options=options[pending], indices=[i])[0]
                _put_row(obs, i, sub_obs)
            pending += 1
    bar.close()
    return records  # type: ignore[return-value]


def supports_exact_reset(venv) -> bool:
    """Whether ``venv`` (or every sub-env) declares ``supports_exact_reset = True``: ``reset(options=
    {"episode_id": i, "split": s})`` then rebuilds episode i of split s bit for bit."""
    declared = getattr(venv.unwrapped, "supports_exact_reset", None)
    if declared is None:
        try:
            declared = all(venv.get_attr("supports_exact_reset"))
        except (AttributeError, NotImplementedError):
            declared = False
    return bool(declared)


def _episode_options(episodes: int | Sequence[dict | None]) -> list[dict | None]:
    if isinstance(episodes, (int, np.integer)):
        if isinstance(episodes, bool) or episodes < 1:
            raise ValueError(f"episodes={episodes!r} must be >= 1")
        return [None] * int(episodes)
    options = list(episodes)
    if not options:
        raise ValueError("episodes is an empty list; pass a count or one reset-options dict per episode")
    bad = [o for o in options if o is not None and not isinstance(o, dict)]
    if bad:
        raise ValueError(f"episodes holds {bad[0]!r}; each entry must be a reset-options dict or None")
    return options


def _reset_infos(venv) -> list[dict]:
    """The infos of the sub-envs' latest resets (``reset_infos`` of the innermost VecEnv)."""
    infos = list(getattr(venv.unwrapped, "reset_infos", None) or [])
    return infos if len(infos) == venv.num_envs else [{} for _ in range(venv.num_envs)]


def _put_row(obs, i: int, sub_obs) -> None:
    """Write one sub-env's observation into row ``i`` of the batched ``obs`` (a dict or an array)."""
    if isinstance(obs, dict):
        for key in obs:
            obs[key][i] = sub_obs[key]
    else:
        obs[i] = sub_obs


def _record(info: dict, episode_return: float, length: int, options: dict | None, reason: str | None,
            extras: Callable[[dict], dict] | None) -> dict[str, Any]:
    success = info.get("is_success", info.get("success"))
    if reason is None:
        reason = info.get("end_reason") or ("truncated" if info.get("TimeLimit.truncated") else "terminated")
    record = {"return": float(episode_return), "length": int(length),
              "success": None if success is None else bool(success), "end_reason": reason,
              "instructions": (options or {}).get("instructions"), "instruction": info.get("instruction_text"),
              **{key: info[key] for key in INFO_KEYS if key in info}}
    return {**record, **(extras(info) if extras is not None else {})}


def summarize(records: Sequence[dict], group_key: str | None = None) -> dict[str, Any]:
    """Mean statistics of :func:`run_episodes` records, overall and per ``group_key`` value.

    :return: ``n``, ``return``, ``length`` and, where every record has them, ``sr`` (% successes) and
        the mean final ``distance_to_goal`` / ``goal_distance`` (metres); ``classes`` maps each group to
        the same statistics when ``group_key`` is given.
    """
    if not records:
        raise ValueError("summarize needs at least one record")
    out = _stats(records)
    if group_key is not None:
        groups: dict[str, list[dict]] = {}
        for record in records:
            groups.setdefault(str(record.get(group_key)), []).append(record)
        out["classes"] = {g: _stats(groups[g]) for g in sorted(groups)}
    return out


def _stats(records: Sequence[dict]) -> dict[str, Any]:
    stats: dict[str, Any] = {"n": len(records), "return": float(np.mean([r["return"] for r in records])),
                             "length": float(np.mean([r["length"] for r in records]))}
    if all(r["success"] is not None for r in records):
        stats["sr"] = 100.0 * float(np.mean([r["success"] for r in records]))
    for key in ("distance_to_goal", "goal_distance"):
        if all(key in r for r in records):
            stats[key] = float(np.mean([r[key] for r in records]))
    return stats
