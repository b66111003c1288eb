"""Demonstrations in memory, and the frozen tokenizer's tokens cached per latent frame.

The tokenizer is causal and groups frames independently (the first frame alone, then every
``temporal_downsample`` frames), so the tokens of a segment's observation + target frames are a
selection of the tokens of its episode's video: each video is encoded once after tokenizer
pretraining, and the world-model / decoder loop only gathers token ids (no image encoder).
"""

from __future__ import annotations

import json
import os

import numpy as np
import torch

from sb3_worldvln.devices import to_device
from sb3_worldvln.envs.geometry import rotate_xy, to_local
from sb3_worldvln.envs.tasks import make_episode
from sb3_worldvln.model.tokenizer import VideoTokenizer
from sb3_worldvln.sft.demos import MANIFEST

GOAL_SCALE_M = 10.0  # goal offsets are divided by this, so typical ones lie in [-1, 1]
GOAL_VALUES = 5  # forward, left, up, sin and cos of the yaw to turn


class DemoData:
    """All shards of a demonstration folder, concatenated (frames uint8 in memory).

    :param path: folder written by :func:`~sb3_worldvln.sft.demos.collect_demonstrations`.
    :param part: ``(rank, world_size)``: only the ``rank``-th of ``world_size`` consecutive runs of the
        folder's episodes (:func:`episode_range`) is read, a data-parallel rank's share (default: all).
    Attributes: ``frames`` (F, H, W, 3) uint8, ``video_start`` / ``video_len`` (E,), ``episode_ids``
    (E,), ``categories`` (E,), and per sample ``sample_episode``, ``segment``, ``instruction``,
    ``state``, ``expert_action``, ``action`` (see the demos module); ``perturbed`` (N,) bool, the
    samples whose executed segment was a perturbed one, and ``labelled``, the indices of the others.

    A perturbed segment's frames show the noise while its label is the oracle's action, so stage 1
    (whose targets are a segment's frames and action together) does not train on it: it only takes the
    agent off the expert path, and the samples after it (the oracle's way back, executed as labelled)
    are what the policy learns from. Behaviour cloning, which maps the observation before a segment to
    its label, can use every sample.
    """

    def __init__(self, path: str | os.PathLike, part: tuple[int, int] = (0, 1)) -> None:
        with open(os.path.join(path, MANIFEST)) as f:
            self.manifest = json.load(f)
        if not self.manifest["shards"]:
            raise ValueError(f"{path} holds no finished shard; run collect_demonstrations first")
        self.env_config = dict(self.manifest["env_config"])
        self.segment_len = int(self.env_config["segment_len"])
        self.context_frames = int(self.env_config["context_frames"])
        self.part = part
        lo, hi = episode_range(sum(s["episodes"] for s in self.manifest["shards"]), *part)
        self.first_episode, self.first_sample = lo, 0
        parts: dict[str, list[np.ndarray]] = {}
        frame_offset = episode_offset = shard_start = 0
        for shard in self.manifest["shards"]:
            a, b = max(lo - shard_start, 0), min(hi - shard_start, shard["episodes"])
            shard_start += shard["episodes"]
            if a >= b:  # none of this part's episodes: not read
                self.first_sample += shard["samples"] if a > 0 else 0
                continue
            with np.load(os.path.join(path, shard["file"])) as d:
                arrays = {k: d[k] for k in d.files}
            self.first_sample += int(np.sum(arrays["sample_episode"] < a))
            arrays = _episodes_of(arrays, a, b)
            arrays["video_start"] = arrays["video_start"] + frame_offset
            arrays["sample_episode"] = arrays["sample_episode"] + episode_offset
            frame_offset += len(arrays["frames"])
            episode_offset += len(arrays["episode_ids"])
            for key, value in arrays.items():
                parts.setdefault(key, []).append(value)
        for key, value in parts.items():
            setattr(self, key, np.concatenate(value))
        self.video_len = np.diff(np.append(self.video_start, len(self.frames)))
        self.perturbed = np.any(self.action != self.expert_action, axis=(1, 2))
        self.labelled = np.flatnonzero(~self.perturbed)
        if not len(self.labelled):
            raise ValueError(f"{path}: every segment executed a perturbed action (noise_prob="
                             f"{self.manifest['spec'].get('noise_prob')}), so no sample has its own label; "
                             "collect with noise_prob < 1")

    def __len__(self) -> int:
        return len(self.segment)

    @property
    def samples(self) -> slice:
        """Where this part's samples lie among all samples of the folder."""
        return slice(self.first_sample, self.first_sample + len(self))

    @property
    def episodes(self) -> slice:
        """Where this part's episodes lie among all episodes of the folder."""
        return slice(self.first_episode, self.first_episode + len(self.episode_ids))

    def segment_frames(self, index: np.ndarray) -> np.ndarray:
        """(B, K + 1, H, W, 3) uint8: the frame before each sample's segment, then its K frames (the
        teacher's input and the tokenizer's training clips)."""
        k = self.segment_len
        start = self.video_start[self.sample_episode[index]] + self.segment[index] * k
        return self.frames[start[:, None] + np.arange(k + 1)]

    def observation_frames(self, index: np.ndarray) -> np.ndarray:
        """(B, 1 + context_frames, H, W, 3) uint8: each sample's ``frames`` observation, as the env's
        history holds it before the segment (:func:`~sb3_worldvln.sft.demos.observation_frames`)."""
        c = self.context_frames
        first = self.video_start[self.sample_episode[index]]
        # Recent frame t of a window that starts c frames back, padded with the first frame: video row
        # 1 + (segment * K - c + t), or row 0 before the video starts.
        back = (self.segment[index] * self.segment_len)[:, None] + np.arange(c)[None]
        recent = np.where(back < c, 0, back - c + 1)
        rows = first[:, None] + np.concatenate([np.zeros((len(first), 1), np.int64), recent], 1)
        return self.frames[rows]


def goal_in_body_frame(goal: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Where each goal lies as seen from its pose: (N, 5) float32 of the forward, left and up offsets
    (divided by :data:`GOAL_SCALE_M`) and the sine and cosine of the yaw still to turn.

    :param goal, pose: (N, 4) poses (x, y, z in metres, yaw in radians) in one frame.
    """
    offset = rotate_xy(goal[:, :3] - pose[:, :3], -pose[:, 3])  # forward, left, up
    turn = goal[:, 3:] - pose[:, 3:]
    return np.concatenate([offset / GOAL_SCALE_M, np.sin(turn), np.cos(turn)], 1).astype(np.float32)


def episode_range(n_episodes: int, rank: int, world_size: int) -> tuple[int, int]:
    """``[lo, hi)``: the episodes (of ``n_episodes``, in the folder's order) of part ``rank`` of
    ``world_size``, consecutive runs that differ in length by at most one.

    :raises ValueError: for a rank outside ``[0, world_size)``, or fewer episodes than parts.
    """
    if not 0 <= rank < world_size:
        raise ValueError(f"part ({rank}, {world_size}) is not valid; the rank must lie in [0, {world_size})")
    if n_episodes < world_size:
        raise ValueError(f"{n_episodes} demonstration episodes cannot be split over {world_size} ranks; "
                         f"collect at least {world_size}")
    return rank * n_episodes // world_size, (rank + 1) * n_episodes // world_size


_EPISODE_KEYS = ("episode_ids", "categories")
_SAMPLE_KEYS = ("segment", "instruction", "state", "expert_action", "action")


def _episodes_of(arrays: dict[str, np.ndarray], a: int, b: int) -> dict[str, np.ndarray]:
    """A shard's arrays (see the demos module) cut to its episodes ``a`` to ``b - 1``."""
    starts = np.append(arrays["video_start"], len(arrays["frames"]))
    keep = (arrays["sample_episode"] >= a) & (arrays["sample_episode"] < b)
    return {
        "frames": arrays["frames"][starts[a] : starts[b]],
        "video_start": arrays["video_start"][a:b] - starts[a],
        "sample_episode": arrays["sample_episode"][keep] - a,
        **{key: arrays[key][a:b] for key in _EPISODE_KEYS},
        **{key: arrays[key][keep] for key in _SAMPLE_KEYS},
    }


def demo_goals(data: DemoData) -> np.ndarray:
    """(N, 5) :func:`goal_in_body_frame` of every demonstration sample: its episode's goal (rebuilt
    from the episode id, so the demonstrations store nothing new) seen from the pose before the
    sample's segment. Privileged simulator knowledge for stage 1's auxiliary goal loss; no policy
    input holds it."""
    spec = data.manifest["spec"]
    episodes = [make_episode(spec["suite"], spec["split"], int(i)) for i in data.episode_ids]
    goals = np.stack([to_local(e.goal, e.start) for e in episodes])  # in the start frame, as the state is
    yaw = np.arctan2(data.state[:, 3], data.state[:, 4])
    pose = np.concatenate([data.state[:, :3], yaw[:, None]], 1).astype(np.float64)
    return goal_in_body_frame(goals[data.sample_episode], pose)


class TokenCache:
    """Token ids of every latent frame of every demonstration video, per quantisation scale.

    :param tokens: per scale (N_lat, rows_s, cols_s) int64; rows of episode e start at ``latent_start[e]``.
    :param sample_latents: (N, T_lat) int64 rows of each sample's latent frames: first frame, the
        observation's recent frames (padding = the first frame's latent, as the causal tokenizer
        encodes a group of repeated first frames), then the segment's target latent frames. This is
        what :meth:`WorldVLNExtractor.clip_tokens` gives for the observation frames followed by the
        segment's K frames.
    """

    def __init__(self, tokens: list[np.ndarray], latent_start: np.ndarray, sample_latents: np.ndarray) -> None:
        # On the host: a large run's cache outgrows GPU memory; a batch's gather goes to the device.
        self.tokens = [torch.as_tensor(t, dtype=torch.long, device="cpu") for t in tokens]
        self.latent_start = latent_start
        self.sample_latents = torch.as_tensor(sample_latents, dtype=torch.long, device="cpu")

    @classmethod
    @torch.no_grad()
    def build(cls, tokenizer: VideoTokenizer, data: DemoData, progress: bool = False,
              device: torch.device | str = "cpu") -> TokenCache:
        """Encode every video of ``data`` once with the (frozen) ``tokenizer``, which lives on ``device``
        (the cache itself is kept on the host)."""
        from tqdm.auto import tqdm

        r = tokenizer.config.temporal_downsample
        per_scale: list[list[np.ndarray]] = [[] for _ in tokenizer.config.scale_grids]
        latent_start, offset = [], 0
        for e in tqdm(range(len(data.video_start)), desc="cache tokens", unit="video", disable=not progress):
            start, n = int(data.video_start[e]), int(data.video_len[e])
            video = to_device(data.frames[start : start + n], device)[None]
            for s, ids in enumerate(tokenizer.encode(video)):
                per_scale[s].append(ids[0].cpu().numpy())
            latent_start.append(offset)
            offset += 1 + (n - 1) // r
        latent_start = np.asarray(latent_start, np.int64)
        return cls([np.concatenate(p) for p in per_scale], latent_start,
                   sample_latent_rows(data, latent_start, r))

    @classmethod
    def concatenate(cls, parts: list[TokenCache]) -> TokenCache:
        """The cache of consecutive parts' demonstrations together (``parts`` in episode order): what
        :meth:`build` gives for all of them at once."""
        offsets = np.cumsum([0] + [len(p.tokens[0]) for p in parts[:-1]])
        return cls([torch.cat([p.tokens[s] for p in parts]) for s in range(len(parts[0].tokens))],
                   np.concatenate([p.latent_start + o for p, o in zip(parts, offsets)]),
                   torch.cat([p.sample_latents + int(o) for p, o in zip(parts, offsets)]))

    def part(self, data: DemoData) -> TokenCache:
        """The cache of ``data``, a part of the demonstrations this cache holds (:attr:`DemoData.part`)."""
        starts = np.append(self.latent_start, len(self.tokens[0]))
        first, last = starts[data.episodes.start], starts[data.episodes.stop]
        return TokenCache([t[first:last] for t in self.tokens], self.latent_start[data.episodes] - first,
                          self.sample_latents[data.samples] - int(first))

    def save(self, path: str | os.PathLike) -> None:
        import io

        from sb3_worldvln.io import atomic_write_bytes

        buffer = io.BytesIO()
        arrays = {f"scale_{s}": t.numpy().astype(np.int32) for s, t in enumerate(self.tokens)}
        np.savez(buffer, latent_start=self.latent_start, sample_latents=self.sample_latents.numpy(), **arrays)
        atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> TokenCache:
        with np.load(path) as d:
            n_scales = sum(k.startswith("scale_") for k in d.files)
            return cls([d[f"scale_{s}"] for s in range(n_scales)], d["latent_start"], d["sample_latents"])

    def perturbed_rows(self, data: DemoData, k_lat: int) -> torch.Tensor:
        """(N_lat,) bool: which latent frames a perturbed segment rendered. A sample's last ``k_lat``
        rows are its own segment's; the first frame (and the padding that repeats it) never is."""
        rows = torch.zeros(len(self.tokens[0]), dtype=torch.bool, device="cpu")
        rows[self.sample_latents[torch.from_numpy(data.perturbed), -k_lat:].reshape(-1)] = True
        return rows

    def batch(self, index: np.ndarray) -> list[torch.Tensor]:
        """Per scale (B, T_lat, rows, cols) int64 tokens of samples ``index``."""
        rows = self.sample_latents[torch.as_tensor(index, device="cpu")]
        return [t[rows] for t in self.tokens]


def sample_latent_rows(data: DemoData, latent_start: np.ndarray, r: int) -> np.ndarray:
    """(N, 1 + (context_frames + K) / r) latent rows per sample (see :class:`TokenCache`)."""
    k, c = data.segment_len, data.context_frames
    if k % r or c % r:
        raise ValueError(f"segment_len={k} and context_frames={c} must be multiples of temporal_downsample={r}")
    k_lat, c_lat = k // r, c // r
    base = latent_start[data.sample_episode]
    first = np.zeros((len(data), 1), np.int64)
    # Padded history: c_lat copies of the first frame's latent, then the video's group latents 1, 2, ...
    padded = np.arange(c_lat)[None] + (data.segment * k_lat)[:, None]  # index into the padded history
    recent = np.where(padded < c_lat, 0, padded - c_lat + 1)
    target = 1 + (data.segment * k_lat)[:, None] + np.arange(k_lat)[None]
    return base[:, None] + np.concatenate([first, recent, target], 1)
