"""Oracle demonstrations for stage 1, written as resumable shards.

A shard holds whole episodes. Instead of one (T_ctx, H, W, 3) observation per segment (the history
repeats almost every frame), it stores each episode's video once: the first frame, then the K frames
rendered by every executed segment. :func:`observation_frames` rebuilds any segment's observation
frames from it exactly as the env's frame history holds them. Arrays of a shard (``np.load``):

* ``frames`` (F, H, W, 3) uint8: the videos of the shard's episodes, concatenated.
* ``video_start`` (E,) int64: index of each episode's first frame in ``frames``; episode e has
  ``1 + n_e * K`` frames.
* ``episode_ids`` (E,) int64, ``categories`` (E,) str (UAV-Flow class or indoor difficulty).
* per segment sample (N = sum n_e): ``sample_episode`` (N,) int64 index into the shard's episodes,
  ``segment`` (N,) int64 segment index in its episode, ``instruction`` (N, L) int64, ``state`` (N, S)
  float32, ``expert_action`` (N, K, A) float32 (the oracle's label from the visited state), ``action``
  (N, K, A) float32 (what was executed: the label, or a perturbed one with DAgger-style noise).

The manifest (``manifest.json``, written atomically after every shard) records the suite, split, seed,
episode ids, env config and noise, the grammar's ``phrasing_version``, and the finished shards with
their counts; rerunning with the same arguments skips finished shards, other arguments raise (and so
does an Open or mixed folder collected before the train/held-out phrasing split).
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import asdict, dataclass, field

import numpy as np
from tqdm.auto import tqdm

from sb3_worldvln.envs.config import SPLITS, EnvConfig
from sb3_worldvln.envs.core import SimulatorCore
from sb3_worldvln.envs.instructions import PHRASING_VERSION, check_training_source
from sb3_worldvln.evaluation import SUITE_ALIASES
from sb3_worldvln.io import atomic_write_bytes, atomic_write_text

MANIFEST = "manifest.json"
INSTRUCTION_STYLES = ("fixed", "open", "mixed")


@dataclass
class DemoSpec:
    """What a demonstration folder holds; a rerun must ask for the same.

    :param suite: ``"uavflow"`` or ``"indoor"``.
    :param split: ``"train"`` (ids ``first_episode ..``), ``"val"`` or ``"test"``.
    :param n_episodes: episodes in all.
    :param first_episode: id of the first episode (ids are consecutive).
    :param shard_episodes: episodes per shard.
    :param seed: seed of the noise (per shard: ``seed`` and the shard index).
    :param instructions: ``"fixed"``, ``"open"`` (the train phrasings), ``"mixed"`` or a user file.
        ``"mixed"`` gives each episode the Fixed or an Open-train phrasing with equal odds (drawn from
        ``seed`` and the episode id): a policy trained on Fixed phrasings alone reached a third of its
        Fixed SR on Open ones; mixed phrasings narrow that gap but learn slower in the same budget
        (docs/training.md). The held-out phrasings (``"heldout"``) are refused: stage 1 never sees them
        (:mod:`sb3_worldvln.envs.instructions`).
    :param noise_prob: probability that a segment executes a perturbed action (DAgger-style states off
        the expert path). Training keeps such a segment as history only (see
        :class:`~sb3_worldvln.sft.data.DemoData`); the oracle's labelled segments after it show the way back.
    :param noise_scale: standard deviation of the Gaussian perturbation, normalised action units.
    :param env_config: :class:`EnvConfig` fields (frame size, K, ...), suite excluded.
    """

    suite: str = "uavflow"
    split: str = "train"
    n_episodes: int = 1000
    first_episode: int = 0
    shard_episodes: int = 64
    seed: int = 0
    instructions: str = "fixed"
    noise_prob: float = 0.0
    noise_scale: float = 0.5
    env_config: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.suite not in SUITE_ALIASES:
            raise ValueError(f"suite={self.suite!r} is not valid; choose one of {sorted(SUITE_ALIASES)}")
        self.suite = SUITE_ALIASES[self.suite]
        if self.split not in SPLITS:
            raise ValueError(f"split={self.split!r} is not valid; choose one of {SPLITS}")
        for name, low in (("n_episodes", 1), ("first_episode", 0), ("shard_episodes", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name}={value!r} must be an integer >= {low}")
        check_training_source(self.instructions, "instructions")
        if self.instructions not in INSTRUCTION_STYLES and not os.path.isfile(self.instructions):
            raise ValueError(f"instructions={self.instructions!r} is neither one of {INSTRUCTION_STYLES} nor a "
                             "file of user templates")
        if not 0 <= self.noise_prob <= 1:
            raise ValueError(f"noise_prob={self.noise_prob} is out of range; valid: [0, 1]")
        if not self.noise_scale >= 0:
            raise ValueError(f"noise_scale={self.noise_scale} must be >= 0")
        config = self.make_env_config()
        if config.context_frames < config.segment_len:
            raise ValueError(
                f"context_frames={config.context_frames} < segment_len={config.segment_len}: the frame history "
                "would not hold a whole segment, so its video could not be recorded"
            )

    def make_env_config(self) -> EnvConfig:
        return EnvConfig.from_kwargs(suite=self.suite, **self.env_config)

    def episode_instructions(self, episode_id: int) -> str:
        """The instruction source of episode ``episode_id`` (``"mixed"`` resolved per episode)."""
        if self.instructions != "mixed":
            return self.instructions
        return "open" if np.random.default_rng([self.seed, episode_id]).random() < 0.5 else "fixed"

    @property
    def n_shards(self) -> int:
        return -(-self.n_episodes // self.shard_episodes)

    def shard_ids(self, shard: int) -> list[int]:
        start = self.first_episode + shard * self.shard_episodes
        stop = min(self.first_episode + self.n_episodes, start + self.shard_episodes)
        return list(range(start, stop))


def collect_demonstrations(
    suite: str,
    out_dir: str | os.PathLike,
    n_episodes: int,
    split: str = "train",
    seed: int = 0,
    n_envs: int = 16,
    first_episode: int = 0,
    shard_episodes: int = 64,
    instructions: str = "fixed",
    noise_prob: float = 0.0,
    noise_scale: float = 0.5,
    progress: bool = True,
    **env_config,
) -> dict:
    """Roll out the oracle on ``n_episodes`` episodes and write them as shards under ``out_dir``.

    Resumable: shards listed in an existing manifest are skipped (its spec must equal this call's).
    :param suite: ``"uavflow"``, ``"indoor"`` or their env ids.
    :param n_envs: episodes simulated side by side (one batched render per segment).
    :param env_config: :class:`EnvConfig` fields, e.g. ``height=32, width=32``.
    :return: the manifest dict.
    """
    spec = DemoSpec(suite, split, n_episodes, first_episode, shard_episodes, seed, instructions, noise_prob,
                    noise_scale, dict(env_config))
    os.makedirs(out_dir, exist_ok=True)
    manifest = _open_manifest(out_dir, spec)
    done = {s["index"] for s in manifest["shards"]}
    bar = tqdm(total=spec.n_episodes, desc=f"demos {spec.suite}/{spec.split}", unit="ep", disable=not progress)
    bar.update(sum(s["episodes"] for s in manifest["shards"]))
    core: SimulatorCore | None = None
    for shard in range(spec.n_shards):
        if shard in done:
            continue
        ids = spec.shard_ids(shard)
        if core is None or core.num_slots != min(n_envs, len(ids)):
            core = SimulatorCore(spec.make_env_config(), min(n_envs, len(ids)), split=spec.split)
        arrays = _rollout(core, spec, ids, np.random.default_rng([spec.seed, shard]), bar)
        name = f"shard_{shard:05d}.npz"
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **arrays)
        atomic_write_bytes(os.path.join(out_dir, name), buffer.getvalue())
        manifest["shards"].append({"index": shard, "file": name, "episodes": len(ids),
                                   "samples": int(len(arrays["segment"])), "frames": int(len(arrays["frames"]))})
        manifest["shards"].sort(key=lambda s: s["index"])
        _update_counts(manifest)
        atomic_write_text(os.path.join(out_dir, MANIFEST), json.dumps(manifest, indent=1))
    bar.close()
    return manifest


def _open_manifest(out_dir, spec: DemoSpec) -> dict:
    path = os.path.join(out_dir, MANIFEST)
    if os.path.exists(path):
        with open(path) as f:
            manifest = json.load(f)
        if not _same_collection(manifest, spec):
            raise ValueError(f"{path} was written for a different collection: {manifest['spec']}; asked for "
                             f"{asdict(spec)} (use another folder or the same arguments)")
        if spec.instructions in ("open", "mixed") and manifest.get("phrasing_version", 1) != PHRASING_VERSION:
            raise ValueError(f"{path} holds Open phrasings from before the train/held-out split (phrasing "
                             f"version {manifest.get('phrasing_version', 1)}, now {PHRASING_VERSION}), so some are "
                             "held-out wording; collect them again into another folder")
        # A shard whose file vanished is collected again.
        manifest["shards"] = [s for s in manifest["shards"] if os.path.exists(os.path.join(out_dir, s["file"]))]
        return manifest
    manifest = {"format": 1, "spec": asdict(spec), "env_config": asdict(spec.make_env_config()),
                "phrasing_version": PHRASING_VERSION, "shards": []}
    _update_counts(manifest)
    return manifest


def _same_collection(manifest: dict, spec: DemoSpec) -> bool:
    """Whether ``manifest`` was written for ``spec``. Env settings compare as the resolved
    :class:`EnvConfig`, so ``height=64`` spelled out matches the default left implicit."""
    asked = json.loads(json.dumps(asdict(spec)))
    written = dict(manifest["spec"])
    same_env = manifest["env_config"] == json.loads(json.dumps(asdict(spec.make_env_config())))
    asked.pop("env_config")
    written.pop("env_config")
    return same_env and asked == written


def _update_counts(manifest: dict) -> None:
    manifest["episodes"] = sum(s["episodes"] for s in manifest["shards"])
    manifest["samples"] = sum(s["samples"] for s in manifest["shards"])
    manifest["complete"] = manifest["episodes"] == manifest["spec"]["n_episodes"]


def _rollout(core: SimulatorCore, spec: DemoSpec, ids: list[int], rng: np.random.Generator, bar) -> dict:
    """Oracle episodes ``ids`` on ``core``'s slots -> the shard's arrays (see the module docstring)."""
    k = core.config.segment_len
    pending = list(ids)
    videos: dict[int, list[np.ndarray]] = {}
    samples: dict[int, list[tuple]] = {}
    categories: dict[int, str] = {}
    slot_episode: dict[int, int] = {}
    seed_rng = np.random.default_rng(0)  # never drawn from: every reset names its episode

    def start(slots: list[int]) -> list[dict]:
        opts = []
        for i in slots:
            slot_episode[i] = pending.pop(0)
            opts.append({"episode_id": slot_episode[i], "split": spec.split,
                         "instructions": spec.episode_instructions(slot_episode[i])})
        infos = core.reset_slots(slots, [seed_rng] * len(slots), opts)
        for i, info in zip(slots, infos):
            videos[slot_episode[i]] = [core.frames[i, :1].copy()]
            samples[slot_episode[i]] = []
            categories[slot_episode[i]] = info["category"]
        return infos

    n = core.num_slots
    infos = start(list(range(n)))
    running = set(range(n))
    while running:
        obs = core.observations()
        labels = np.stack([info["expert_action"] for info in infos]).astype(np.float32)
        executed = labels.copy()
        noisy = rng.random(n) < spec.noise_prob
        if noisy.any():
            executed[noisy] += rng.normal(0.0, spec.noise_scale, executed[noisy].shape).astype(np.float32)
            np.clip(executed, -1.0, 1.0, out=executed)
        _, terminated, truncated, new_infos = core.step(core.check_actions(executed))
        for i in sorted(running):
            ep = slot_episode[i]
            samples[ep].append((len(samples[ep]), obs["instruction"][i], obs["state"][i], labels[i], executed[i]))
            videos[ep].append(core.frames[i, -k:].copy())
            if terminated[i] or truncated[i]:
                bar.update(1)
                if pending:
                    new_infos[i] = start([i])[0]
                else:
                    running.discard(i)  # idles in place; its steps are ignored
        infos = new_infos
    frames, video_start, rows = [], [], []
    for e, ep in enumerate(ids):
        video_start.append(sum(len(f) for f in frames))
        frames.append(np.concatenate(videos[ep]))
        rows += [(e, *s) for s in samples[ep]]
    return {
        "frames": np.concatenate(frames),
        "video_start": np.asarray(video_start, np.int64),
        "episode_ids": np.asarray(ids, np.int64),
        "categories": np.asarray([categories[ep] for ep in ids]),
        "sample_episode": np.asarray([r[0] for r in rows], np.int64),
        "segment": np.asarray([r[1] for r in rows], np.int64),
        "instruction": np.stack([r[2] for r in rows]).astype(np.int64),
        "state": np.stack([r[3] for r in rows]).astype(np.float32),
        "expert_action": np.stack([r[4] for r in rows]).astype(np.float32),
        "action": np.stack([r[5] for r in rows]).astype(np.float32),
    }


def observation_frames(video: np.ndarray, segment: int, context_frames: int, segment_len: int) -> np.ndarray:
    """The ``frames`` observation before ``segment`` of an episode video, as the env's history holds it.

    :param video: (1 + n * K, H, W, 3) uint8, first frame then the frames of each executed segment.
    :return: (1 + context_frames, H, W, 3) uint8: the first frame, then the ``context_frames`` most recent
        frames, oldest first, padded with copies of the first frame at the start of the episode.
    """
    end = 1 + segment * segment_len
    pad = np.repeat(video[:1], context_frames, axis=0)
    history = np.concatenate([pad, video[1:end]])
    return np.concatenate([video[:1], history[len(history) - context_frames:]])
