"""Imagination probe (``sb3-worldvln imagine``): what the world model predicts, next to what happened.

The policy flies one episode. At every decision segment the world model's predicted latent (the one
the action decoder read) is decoded back to K frames by the tokenizer's decoder; the segment is then
executed and its K real frames rendered. Outputs, the paper's latent-prediction probe:

* ``imagine_<suite>_<split>_<id>.png``: one block per segment, real frames above, imagined below.
* ``imagine_<suite>_<split>_<id>.gif``: the episode frame by frame, real above imagined.
* the per-segment mean squared error between imagined and real frames (pixels in [0, 1]).
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from sb3_worldvln import pretrained
from sb3_worldvln.envs.instructions import STYLES
from sb3_worldvln.envs.spaces import interface_fields
from sb3_worldvln.episodes import run_episodes
from sb3_worldvln.errors import UsageError
from sb3_worldvln.evaluation import SUITE_ALIASES


def imagine_episode(model, suite: str, episode_id: int, split: str = "test", instructions: str = "fixed",
                    **env_config) -> dict:
    """Fly ``model`` (an SB3 model with a :class:`WorldVLNPolicy`) on one episode, deterministically.

    :return: ``real`` and ``imagined`` (n_segments, K, H, W, 3) uint8, ``mse`` (n_segments,) float,
        ``instruction`` (text), ``success`` (bool) and ``metrics``.
    """
    import torch  # here, so that `sb3-worldvln imagine --help` stays light

    with torch.no_grad():
        return _fly(model, suite, episode_id, split, instructions, **env_config)


def _fly(model, suite: str, episode_id: int, split: str, instructions: str, **env_config) -> dict:
    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv

    fields = interface_fields(model.observation_space, model.action_space)
    venv = AerialVLNVecEnv(1, suite=SUITE_ALIASES[suite], instructions=instructions, **{**fields, **env_config})
    imaginer = _Imaginer(model.policy)
    k = venv.config.segment_len
    # The real frames of a segment are the newest K of the observation after it: the next decision's, or
    # for the last segment the terminal observation (the env has auto-reset by then).
    (record,) = run_episodes(imaginer, venv, [{"episode_id": int(episode_id), "split": split}],
                             extras=lambda info: {"last_frames": info["terminal_observation"]["frames"][-k:],
                                                  "metrics": info["metrics"]})
    real_a = np.stack([frames[0, -k:] for frames in imaginer.observed[1:]] + [record["last_frames"]])
    imagined_a = np.stack(imaginer.imagined)
    mse = ((real_a / 255.0 - imagined_a / 255.0) ** 2).mean(axis=(1, 2, 3, 4))
    return {"real": real_a, "imagined": imagined_a, "mse": mse, "instruction": record["instruction"],
            "success": record["success"], "metrics": record["metrics"]}


class _Imaginer:
    """An ``act(obs, infos)`` policy: the WorldVLNPolicy's deterministic segment, keeping what it saw
    (``observed``: each decision's frames, (1, T, H, W, 3) uint8) and what its world model predicted
    (``imagined``: the decoded latent, (K, H, W, 3) uint8)."""

    def __init__(self, policy) -> None:
        policy.set_training_mode(False)
        self.policy = policy
        self.observed: list[np.ndarray] = []
        self.imagined: list[np.ndarray] = []

    def act(self, obs, infos):
        self.observed.append(obs["frames"].copy())
        sample = self.policy.sample_segment(self.policy.obs_to_tensor(obs)[0], deterministic=True)
        frames = self.policy.extractor.tokenizer.decode(sample.latent, first_frame=False)  # (1, K, 3, H, W) in [0, 1]
        self.imagined.append((frames[0].permute(0, 2, 3, 1).clamp(0, 1).numpy() * 255).round().astype(np.uint8))
        return sample.actions.numpy()


def strip_image(real: np.ndarray, imagined: np.ndarray, scale: int = 1, gap: int = 2) -> np.ndarray:
    """(S, K, H, W, 3) real and imagined -> one picture: per segment a row of real frames above a row
    of imagined ones, segments top to bottom, ``gap`` white pixels between blocks."""
    s, k, h, w, _ = real.shape
    block_h = 2 * h + gap
    out = np.full((s * block_h + (s - 1) * gap, k * w + (k - 1) * gap, 3), 255, np.uint8)
    for i in range(s):
        for j in range(k):
            x = j * (w + gap)
            y = i * (block_h + gap)
            out[y : y + h, x : x + w] = real[i, j]
            out[y + h + gap : y + 2 * h + gap, x : x + w] = imagined[i, j]
    return _upscale(out, scale)


def gif_frames(real: np.ndarray, imagined: np.ndarray, scale: int = 1, gap: int = 2) -> list[np.ndarray]:
    """One picture per time step, real above imagined."""
    h = real.shape[2]
    frames = []
    for r, m in zip(real.reshape(-1, *real.shape[2:]), imagined.reshape(-1, *imagined.shape[2:])):
        out = np.full((2 * h + gap, r.shape[1], 3), 255, np.uint8)
        out[:h], out[h + gap :] = r, m
        frames.append(_upscale(out, scale))
    return frames


def _upscale(image: np.ndarray, scale: int) -> np.ndarray:
    return image if scale == 1 else image.repeat(scale, 0).repeat(scale, 1)


def write_probe(result: dict, out_dir: str | os.PathLike, stem: str, scale: int = 2, fps: int = 8) -> dict:
    """Write the strip PNG, the GIF and a JSON summary; returns their paths."""
    import imageio.v2 as imageio

    os.makedirs(out_dir, exist_ok=True)
    paths = {ext: os.path.join(out_dir, f"{stem}.{ext}") for ext in ("png", "gif", "json")}
    imageio.imwrite(paths["png"], strip_image(result["real"], result["imagined"], scale))
    imageio.mimsave(paths["gif"], gif_frames(result["real"], result["imagined"], scale), duration=1.0 / fps, loop=0)
    summary = {"instruction": result["instruction"], "success": result["success"],
               "mse_per_segment": [float(x) for x in result["mse"]],
               "metrics": {k: float(v) for k, v in result["metrics"].items()}}
    with open(paths["json"], "w") as f:
        json.dump(summary, f, indent=1)
    return paths


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="a stage-1 (or PPO / GRPO) model zip with a WorldVLNPolicy, "
                                                       "or pretrained:NAME (a model shipped with the package)")
    parser.add_argument("--suite", default="uavflow", choices=sorted(SUITE_ALIASES))
    parser.add_argument("--episode-id", type=int, default=0)
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--instructions", default="fixed",
                        help="fixed, open, heldout, mixed or a user phrasing file (default: %(default)s)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--scale", type=int, default=2, help="pixel upscaling of the pictures")


def run(args: argparse.Namespace) -> int:
    model = _load_checked(args)
    if args.instructions not in STYLES:  # a user's file: say which of its words the model cannot read
        from sb3_worldvln.vocabulary import template_texts, warn_unknown_words

        warn_unknown_words(model, template_texts(args.instructions), args.instructions)
    result = imagine_episode(model, args.suite, args.episode_id, args.split, args.instructions)
    stem = f"imagine_{SUITE_ALIASES[args.suite]}_{args.split}_{args.episode_id}"
    paths = write_probe(result, args.out, stem, args.scale)
    print(f"instruction: {result['instruction']}")
    print(f"success: {result['success']}  segments: {len(result['mse'])}  imagined-vs-real MSE per segment: "
          + " ".join(f"{x:.4f}" for x in result["mse"]))
    for ext, path in paths.items():
        print(f"{ext}: {path}")
    return 0


def _load_checked(args: argparse.Namespace):
    """The model of ``--model``, after checking the cheap arguments first.

    :raises UsageError: naming the bad value and what is valid.
    """
    from sb3_worldvln.checkpoints import load_model
    from sb3_worldvln.envs.tasks import make_episode

    try:
        make_episode(SUITE_ALIASES[args.suite], args.split, args.episode_id)
    except ValueError as err:
        raise UsageError(f"--episode-id {args.episode_id}: {err}") from None
    if args.scale < 1:
        raise UsageError(f"--scale {args.scale} must be >= 1")
    path = pretrained.resolve(args.model)
    if not os.path.isfile(path):
        raise UsageError(f"--model {args.model!r}: no such file; imagine needs a model zip with a WorldVLNPolicy "
                         "(the baselines have no world model to imagine with)")
    model = load_model(path)
    if not callable(getattr(model.policy, "sample_segment", None)):
        raise UsageError(f"--model {args.model!r} holds a {type(model.policy).__name__}; imagine needs a "
                         "WorldVLNPolicy (its world model predicts the latents it decodes)")
    return model
