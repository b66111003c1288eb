"""Do a tokenizer's tokens keep the object an instruction names? Object recovery through encode and decode.

For every UAVFlow test episode of the object-relative classes, the start frame (the policy's first
view) is rendered twice: as the policy sees it, and with the named object erased (its primitives
removed from the scene). The object's pixels are those where the two differ. A model's tokenizer
encodes, quantises and decodes the real frame, and on the object's pixels, pooled over the episodes::

    recovery = 1 - sum of squared error (reconstruction vs real) / sum of squared error (erased vs real)

1 = the object comes back exactly; 0 = no closer than if it were not there (its tokens dropped it);
below 0 = worse than that; pooled (near objects, hundreds of pixels, weigh most) and the median of the
episodes' own. Beside it: the episodes whose object is in view, its median pixel count and the
reconstruction's mean squared error over all pixels. Per model zip (any ``sft`` zip; an sft
run's ``tokenizer.zip`` is there as soon as its tokenizer phase ends)::

    python benchmarks/tokenizer_objects.py --models runs/a/tokenizer.zip runs/b/tokenizer.zip \\
        --json objects.json --markdown objects.md --strip strip.png
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch
from number_reading import model_label, write_report

from sb3_worldvln.checkpoints import load_model
from sb3_worldvln.envs.config import EnvConfig
from sb3_worldvln.envs.render import Renderer
from sb3_worldvln.envs.scene import Scene
from sb3_worldvln.envs.tasks import episode_category, get_scene, make_episode, num_episodes
from sb3_worldvln.io import atomic_write_png

OBJECT_CLASSES = ("approach", "land", "pass", "turn", "surround", "move")


def erase_landmark(scene: Scene, landmark: int) -> Scene:
    """``scene`` without the primitives of ``scene.landmarks[landmark]`` (and without its landmarks)."""
    keep = np.setdiff1d(np.arange(scene.num_primitives), scene.landmarks[landmark].primitives)
    return replace(scene, prim_kind=scene.prim_kind[keep], prim_params=scene.prim_params[keep],
                   prim_colour=scene.prim_colour[keep], landmarks=[])


def start_views(classes: list[str], height: int, width: int) -> dict[str, np.ndarray]:
    """The start frame of every test episode of ``classes`` with its named object and without it.

    :return: ``real`` and ``erased`` (N, H, W, 3) uint8, ``episode_id`` (N,).
    """
    camera = EnvConfig(suite="uavflow", height=height, width=width)
    renderer = Renderer(height, width, camera.fov_deg, camera.camera_pitch_deg)
    real, erased, ids = [], [], []
    for episode_id in range(num_episodes("uavflow", "test")):
        if episode_category("uavflow", "test", episode_id) not in classes:
            continue
        episode = make_episode("uavflow", "test", episode_id)
        if episode.landmark is None:
            continue
        scene = get_scene("uavflow", episode.scene_seed)
        pose = episode.start[None]
        real.append(renderer.render_scene(scene, pose)[0])
        erased.append(renderer.render_scene(erase_landmark(scene, episode.landmark), pose)[0])
        ids.append(episode_id)
    return {"real": np.stack(real), "erased": np.stack(erased), "episode_id": np.array(ids)}


@torch.no_grad()
def reconstruct(tokenizer, frames: np.ndarray, batch: int = 64) -> np.ndarray:
    """Frames (N, H, W, 3) uint8 through the tokenizer (encode, quantise, decode): (N, H, W, 3) float in [0, 1]."""
    out = []
    for start in range(0, len(frames), batch):
        x = tokenizer.frames_to_float(torch.as_tensor(frames[start:start + batch, None]))
        out.append(tokenizer.reconstruct(x)[0][:, 0].permute(0, 2, 3, 1).numpy())
    return np.concatenate(out)


def object_recovery(real: np.ndarray, erased: np.ndarray, reconstruction: np.ndarray) -> dict:
    """The recovery of the objects' pixels (see the module docstring) and the counts beside it.

    :param real, erased: (N, H, W, 3) uint8 frames with and without the object.
    :param reconstruction: (N, H, W, 3) float in [0, 1].
    """
    real_f, erased_f = real / 255.0, erased / 255.0
    mask = np.any(real != erased, axis=-1)  # (N, H, W): the object's visible pixels
    pixels = mask.sum(axis=(1, 2))
    reconstruction_error = (((reconstruction - real_f) ** 2).sum(-1) * mask).sum(axis=(1, 2))  # (N,)
    erased_error = (((erased_f - real_f) ** 2).sum(-1) * mask).sum(axis=(1, 2))
    seen = pixels > 0
    return {"episodes": int(len(real)), "object_in_view": int(seen.sum()),
            "median_object_pixels": float(np.median(pixels[seen])) if seen.any() else 0.0,
            "recovery": 1.0 - reconstruction_error.sum() / erased_error.sum() if seen.any() else float("nan"),
            # Pooled, the near objects (hundreds of pixels) outweigh the far ones; the median does not.
            "median_episode_recovery": (float(np.median(1.0 - reconstruction_error[seen] / erased_error[seen]))
                                        if seen.any() else float("nan")),
            "frame_mse": float(((reconstruction - real_f) ** 2).mean())}


def format_markdown(records: list[dict]) -> str:
    lines = ["| Model | Tokens per frame | Object recovery: pooled / median episode | Frame MSE | Objects in view "
             "| Median object pixels |", "|---|---|---|---|---|---|"]
    for r in records:
        lines.append(f"| {r['name']} | {r['tokens_per_frame']} | {r['recovery']:.3f} / "
                     f"{r['median_episode_recovery']:.3f} | {r['frame_mse']:.4f} | "
                     f"{r['object_in_view']} / {r['episodes']} | {r['median_object_pixels']:.0f} |")
    return "\n".join(lines)


def strip_image(views: dict[str, np.ndarray], reconstructions: list[np.ndarray], count: int = 8) -> np.ndarray:
    """Rows: real frames, each model's reconstruction of them, the erased frames; first ``count``
    episodes, each pixel doubled: (rows * 2H, count * 2W, 3) uint8 RGB."""
    rows = [views["real"][:count]] + [(r[:count] * 255).round().astype(np.uint8) for r in reconstructions]
    rows.append(views["erased"][:count])
    image = np.concatenate([np.concatenate(list(row), axis=1) for row in rows], axis=0)
    return image.repeat(2, axis=0).repeat(2, axis=1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--models", nargs="+", required=True, help="model zips whose tokenizers to compare")
    parser.add_argument("--classes", nargs="+", default=list(OBJECT_CLASSES), choices=OBJECT_CLASSES)
    parser.add_argument("--json")
    parser.add_argument("--markdown")
    parser.add_argument("--strip", help="PNG: real frames, each model's reconstruction, the erased frames")
    args = parser.parse_args(argv)
    models = [load_model(path) for path in args.models]
    sizes = {(m.policy.config.height, m.policy.config.width) for m in models}
    if len(sizes) != 1:
        parser.error(f"the models see different frame sizes {sorted(sizes)}; compare models of one size")
    views = start_views(args.classes, *sizes.pop())
    records, reconstructions = [], []
    for path, model in zip(args.models, models):
        reconstructions.append(reconstruct(model.policy.extractor.tokenizer, views["real"]))
        config = model.policy.config
        records.append({"model": path, "name": model_label(path),
                        "spatial_downsample": config.spatial_downsample, "scales": list(config.scales),
                        "tokens_per_frame": config.tokens_per_latent_frame,
                        **object_recovery(views["real"], views["erased"], reconstructions[-1])})
    write_report(records, format_markdown(records), args.json, args.markdown)
    if args.strip:
        atomic_write_png(args.strip, strip_image(views, reconstructions))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
