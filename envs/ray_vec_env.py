"""``RayVecEnv``: sub-envs in Ray actors, each actor holding one batched VecEnv (optional extra ``ray``).

Every actor builds its own VecEnv from a factory (typically an
:class:`~sb3_worldvln.envs.vec_env.AerialVLNVecEnv` of ``m`` sub-envs, which simulates and renders them
as one batch); the driver sees their concatenation as one SB3 ``VecEnv``: actor ``a``'s sub-envs are the
global indices ``offset_a .. offset_a + m_a - 1``, in the order of the factories. Each ``step`` sends every
actor its slice of the actions at once and waits for all of them, so the actors simulate in parallel
while the driver's policy waits.

GRPO groups are ``group_size`` consecutive sub-envs; with ``group_size`` given, every actor must hold
whole groups, so the members of a group share one process (and its exact reset) and a group never
waits on two actors. Seeds (``seed(s)`` gives sub-env ``i`` the seed ``s + i``, as every SB3 VecEnv
does), ``set_options`` and GRPO's pending per-sub-env seeds are forwarded to the actors at the next
``reset()``, so the observations are bit-identical to one in-process env of all sub-envs for the same
seeds, options and actions.

Ray: a process that has not called ``ray.init`` gets one here: ``address=None`` starts a local instance
with ``num_cpus`` CPUs, ``address="auto"`` (or ``"ray://host:10001"``, ``"host:6379"``) attaches to a
running cluster (``ray start --head`` on one node, ``ray start --address=HEAD:6379`` on the others;
every node needs sb3-worldvln installed). The dashboard is off and the actors' output is not copied to
the driver. ``close()`` ends the actors, and calls ``ray.shutdown()`` only if this env called ``ray.init``
(which stops a local instance it started, and only disconnects from a cluster).

A call that fails in an env (a bad action, an unknown attribute) raises the env's own exception. An
actor that dies raises :class:`RayWorkerError` naming it and its sub-envs; one that does not answer
within ``timeout_s`` raises :class:`TimeoutError` the same way: nothing waits forever.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

EnvFactory = Callable[[], VecEnv]
INSTALL_HINT = "pip install 'sb3-worldvln[ray]'"


class RayWorkerError(RuntimeError):
    """A Ray actor of a :class:`RayVecEnv` died (killed, crashed, or its node went away)."""


class _EnvWorker:
    """What runs inside one Ray actor: one VecEnv, driven by the calls of :class:`RayVecEnv`."""

    def __init__(self, env_fn: EnvFactory) -> None:
        self.env = env_fn()
        if not isinstance(self.env, VecEnv):
            raise TypeError(f"an env factory of RayVecEnv returned {type(self.env).__name__}; it must return an "
                            "SB3 VecEnv (e.g. AerialVLNVecEnv(n) or DummyVecEnv([make_env] * n))")

    def spec(self) -> dict[str, Any]:
        return {"num_envs": self.env.num_envs, "observation_space": self.env.observation_space,
                "action_space": self.env.action_space,
                "supports_exact_reset": getattr(self.env.unwrapped, "supports_exact_reset", None)}

    def reset(self, seeds: list[int | None], options: list[dict]) -> tuple[VecEnvObs, list[dict]]:
        # GRPO's way of giving each sub-env its own seed (VecEnv.seed only takes one base seed).
        self.env.unwrapped._seeds = list(seeds)
        self.env.set_options(options)
        obs = self.env.reset()
        return obs, list(self.env.unwrapped.reset_infos)

    def step(self, actions: np.ndarray) -> tuple[VecEnvStepReturn, dict[int, dict]]:
        """The step's results and the reset infos of the sub-envs that auto-reset in it."""
        obs, rewards, dones, infos = self.env.step(actions)
        reset_infos = self.env.unwrapped.reset_infos
        return (obs, rewards, dones, infos), {int(i): reset_infos[i] for i in np.flatnonzero(dones)}

    def call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        return getattr(self.env, name)(*args, **kwargs)


class RayVecEnv(VecEnv):
    """Sub-envs in Ray actors behind the SB3 ``VecEnv`` interface (see the module docstring).

    :param env_fns: one zero-argument factory per actor, each returning an SB3 ``VecEnv`` (run inside the
        actor, so it must be picklable: a module-level function or ``functools.partial(AerialVLNVecEnv, 8,
        height=64)``; a lambda works too, Ray pickles it by value).
    :param group_size: GRPO's G: when given, every actor's sub-env count must be a multiple of it.
    :param address: Ray cluster to attach to when this process has no Ray yet (``"auto"``, ``"host:6379"``,
        ``"ray://host:10001"``); None starts a local instance. Ignored when Ray is already initialised.
    :param num_cpus: CPUs of a local instance (None: all of this machine's); not used with ``address``.
    :param actor_options: Ray options of each actor (``num_cpus``, ``num_gpus``, ``resources``, ...);
        default ``{"num_cpus": 1}``.
    :param timeout_s: the longest one call (a step, a reset, ...) may wait for the actors, seconds.
    :param start_timeout_s: the longest the actors may take to start and build their envs, seconds (a new
        worker process imports torch and numba; a cluster may first have to free the resources).
    :param ray_init_kwargs: extra ``ray.init`` arguments when Ray is started here (e.g. ``runtime_env``).
    """

    def __init__(self, env_fns: Sequence[EnvFactory], group_size: int | None = None, address: str | None = None,
                 num_cpus: int | None = None, actor_options: dict[str, Any] | None = None,
                 timeout_s: float = 60.0, start_timeout_s: float = 300.0,
                 ray_init_kwargs: dict[str, Any] | None = None) -> None:
        try:
            import ray
        except ImportError as err:
            raise ImportError(f"RayVecEnv needs Ray, which is not installed: {INSTALL_HINT}") from err
        if len(env_fns) < 1:
            raise ValueError("env_fns is empty; RayVecEnv needs one env factory per actor")
        if group_size is not None and not (isinstance(group_size, (int, np.integer)) and group_size >= 1):
            raise ValueError(f"group_size={group_size!r} is not valid; valid: None or an integer >= 1")
        for name, value in (("timeout_s", timeout_s), ("start_timeout_s", start_timeout_s)):
            if not value > 0:
                raise ValueError(f"{name}={value!r} must be > 0 seconds")
        self._ray = ray
        self.timeout_s = float(timeout_s)
        self._closed = False
        self._owns_ray = False
        self._actors: list[Any] = []
        self._pending: list[Any] | None = None
        if not ray.is_initialized():
            init: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                    "logging_level": logging.WARNING, **(ray_init_kwargs or {})}
            if address is None:
                init["num_cpus"] = num_cpus
            ray.init(address=address, **init)
            self._owns_ray = True
        remote = ray.remote(_EnvWorker).options(**(actor_options or {"num_cpus": 1}))
        self._actors = [remote.remote(fn) for fn in env_fns]
        # Placeholder slices until the specs say how many sub-envs each actor holds (for error messages).
        self.actor_slices = [slice(0, 0)] * len(self._actors)
        try:
            self._start(start_timeout_s, group_size)
        except BaseException:
            self.close()  # no actor outlives a failed construction
            raise

    def _start(self, start_timeout_s: float, group_size: int | None) -> None:
        """Wait for the actors' envs, check them, and set up the VecEnv over all their sub-envs."""
        specs = self._gather([actor.spec.remote() for actor in self._actors], "start", timeout_s=start_timeout_s)
        self._check_specs(specs, group_size)
        starts = np.cumsum([0, *(spec["num_envs"] for spec in specs)]).tolist()
        #: actor a holds the global sub-envs ``actor_slices[a]``.
        self.actor_slices = [slice(starts[a], starts[a + 1]) for a in range(len(specs))]
        exact = [spec["supports_exact_reset"] for spec in specs]
        # GRPO reads this on the VecEnv itself; None lets it ask the sub-envs (get_attr) instead.
        self.supports_exact_reset = True if all(e is True for e in exact) else (
            False if any(e is False for e in exact) else None)
        super().__init__(starts[-1], specs[0]["observation_space"], specs[0]["action_space"])

    @staticmethod
    def _check_specs(specs: list[dict[str, Any]], group_size: int | None) -> None:
        for a, spec in enumerate(specs):
            if group_size is not None and spec["num_envs"] % group_size:
                raise ValueError(f"actor {a} holds {spec['num_envs']} sub-envs, not a multiple of group_size="
                                 f"{group_size}; give every actor whole GRPO groups (k * {group_size} sub-envs)")
            for name in ("observation_space", "action_space"):
                if spec[name] != specs[0][name]:
                    raise ValueError(f"actor {a}'s {name} {spec[name]} differs from actor 0's {specs[0][name]}; "
                                     "every env factory must build envs with the same spaces")

    # -------------------------------------------------------------------------------- VecEnv API

    def reset(self) -> VecEnvObs:
        self._check_open()
        results = self._gather([actor.reset.remote(self._seeds[s], self._options[s])
                                for actor, s in zip(self._actors, self.actor_slices)], "reset")
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = _owned([info for _, infos in results for info in infos])
        return _concat_obs([obs for obs, _ in results])

    def step_async(self, actions: np.ndarray) -> None:
        self._check_open()
        actions = np.asarray(actions)
        if len(actions) != self.num_envs:
            raise ValueError(f"actions have {len(actions)} rows; expected one per sub-env ({self.num_envs})")
        self._pending = [actor.step.remote(actions[s]) for actor, s in zip(self._actors, self.actor_slices)]

    def step_wait(self) -> VecEnvStepReturn:
        if self._pending is None:
            raise RuntimeError("step_wait() called without step_async()")
        pending, self._pending = self._pending, None
        results = self._gather(pending, "step")
        infos: list[dict] = []
        for (result, reset_infos), s in zip(results, self.actor_slices):
            infos.extend(_owned(result[3]))
            for i, info in reset_infos.items():
                self.reset_infos[s.start + i] = _owned(info)
        obs = _concat_obs([result[0] for result, _ in results])
        rewards = np.concatenate([result[1] for result, _ in results])
        dones = np.concatenate([result[2] for result, _ in results])
        return obs, rewards, dones, infos

    def close(self) -> None:
        """Close every actor's env and end the actors (and ``ray.shutdown()`` if this env called
        ``ray.init``); idempotent, and bounded in time even when an actor is dead or stuck."""
        if self._closed:
            return
        self._closed = True
        ray = self._ray
        try:
            refs = [actor.call.remote("close") for actor in self._actors]
            ray.wait(refs, num_returns=len(refs), timeout=min(self.timeout_s, 10.0))
        except Exception:
            pass  # a dead actor has nothing left to close
        for actor in self._actors:
            ray.kill(actor)
        if self._owns_ray:
            ray.shutdown()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._per_env("get_attr", indices, attr_name)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._per_env("set_attr", indices, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list:
        return self._per_env("env_method", indices, method_name, *method_args, **method_kwargs)

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return self._per_env("env_is_wrapped", indices, wrapper_class)

    def get_images(self) -> Sequence[np.ndarray | None]:
        self._check_open()
        images = self._gather([actor.call.remote("get_images") for actor in self._actors], "get_images")
        return [image for actor_images in _owned(images) for image in actor_images]

    # ----------------------------------------------------------------------------------- helpers

    def _per_env(self, method: str, indices: VecEnvIndices, *args: Any, **kwargs: Any) -> list:
        """Call the VecEnv ``method`` of the actors that hold ``indices`` (their local indices passed as
        ``indices=``) and return the per-sub-env results in the order of ``indices``.

        Runs during ``VecEnv.__init__`` (it asks ``get_attr("render_mode")``), before ``num_envs`` is set.
        """
        self._check_open()
        wanted = self._get_indices(indices) if indices is not None else range(self.actor_slices[-1].stop)
        by_actor: dict[int, list[int]] = {}
        for i in wanted:
            by_actor.setdefault(self._actor_of(i), []).append(i)
        actors = list(by_actor)
        refs = [self._actors[a].call.remote(method, *args, indices=[i - self.actor_slices[a].start
                                                                     for i in by_actor[a]], **kwargs)
                for a in actors]
        results = self._gather(refs, method, actors)
        found = {i: value for a, values in zip(actors, results) for i, value in zip(by_actor[a], _owned(values or []))}
        return [found.get(i) for i in wanted]

    def _actor_of(self, i: int) -> int:
        for a, s in enumerate(self.actor_slices):
            if s.start <= i < s.stop:
                return a
        raise IndexError(f"sub-env index {i} is out of range; valid: 0 to {self.actor_slices[-1].stop - 1}")

    def _gather(self, refs: list, what: str, actors: Sequence[int] | None = None,
                timeout_s: float | None = None) -> list:
        """``ray.get`` of one ref per actor (``actors[k]`` answers ``refs[k]``; default all, in order), all
        within ``timeout_s`` (default ``self.timeout_s``); an actor that died is reported as soon as it is
        seen, without waiting for the slower ones.

        :raises TimeoutError: naming the first actor that did not answer in time.
        :raises RayWorkerError: naming the first actor seen dead.
        """
        ray = self._ray
        actors = list(range(len(refs))) if actors is None else list(actors)
        limit = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + limit
        results: dict[int, Any] = {}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=max(0.0, deadline - time.monotonic()))
            if not ready:
                a = actors[refs.index(pending[0])]
                hint = ("is Ray short of the CPUs/GPUs of actor_options (ray status lists them)?" if what == "start"
                        else "close() this env (its state is unknown) and check the actor's logs")
                raise TimeoutError(f"{self._name(a)} did not finish {what} within {limit:g} s; {hint}")
            for ref in ready:
                k = refs.index(ref)
                results[k] = self._get(ref, what, actors[k])
        return [results[k] for k in range(len(refs))]

    def _get(self, ref: Any, what: str, a: int) -> Any:
        """The result of a finished call of actor ``a``, with Ray's errors mapped (see :meth:`_gather`)."""
        ray = self._ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayActorError as err:
            reason = next((line.strip() for line in reversed(str(err).splitlines()) if line.strip()), "")
            raise RayWorkerError(f"{self._name(a)} died during {what}: {reason}") from err
        except ray.exceptions.RayTaskError as err:
            # The env's own exception (a bad action, an unknown attribute) with its one-line message;
            # Ray's error, chained, keeps the actor's traceback.
            if isinstance(err.cause, Exception):
                raise err.cause from err
            raise

    def _name(self, a: int) -> str:
        s = self.actor_slices[a]
        held = f"sub-envs {s.start} to {s.stop - 1}" if s.stop > s.start else "its sub-envs not yet known"
        return f"Ray actor {a} of RayVecEnv ({held})"

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this RayVecEnv is closed; build a new one")


def _concat_obs(parts: list[VecEnvObs]) -> VecEnvObs:
    """One batch of observations from the actors' batches (dict, tuple or array observations)."""
    first = parts[0]
    if isinstance(first, dict):
        return {key: np.concatenate([part[key] for part in parts]) for key in first}
    if isinstance(first, tuple):
        return tuple(np.concatenate([part[k] for part in parts]) for k in range(len(first)))
    return np.concatenate(parts)


def _owned(value: Any) -> Any:
    """``value`` with every read-only array in its dicts, lists and tuples copied: Ray hands arrays back as
    read-only views of its object store, an in-process env hands out arrays the caller may change."""
    if isinstance(value, np.ndarray):
        return value if value.flags.writeable else value.copy()
    if isinstance(value, dict):
        return {key: _owned(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)) and not hasattr(value, "_fields"):
        return type(value)(_owned(item) for item in value)
    return value
