"""Does a policy read the numbers of its instructions? A/B of ``number_embedding`` on the numeric classes.

Rotate ("Rotate in place 60 degrees to the left.") has a 10-degree heading rule, so it shows whether a
policy turns by the angle it is told or by a typical one. Two steps:

1. ``subset``: a demonstration folder holding only some classes of a full one (same shards, frames
   and labels, the other episodes left out), so short runs spend their budget on those classes::

       python benchmarks/number_reading.py subset --demos runs/curve/demos --out runs/numeric_demos \
           --classes rotate shift ascend_descend

2. Train on it with and without ``--model number_embedding=True`` (same seed and budget), then::

       python benchmarks/number_reading.py eval --models runs/plain/model.zip runs/numbers/model.zip \
           --classes rotate shift ascend_descend --json number_reading.json --markdown number_reading.md

``eval`` runs every test episode of the classes and reports per class SR and the two halves of the
success rule, and for Rotate the executed against the commanded rotation: the least-squares slope of
executed on commanded (1 = turns by the angle it is told, 0 = the same turn whatever the number) and
the mean absolute difference, in degrees.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from sb3_worldvln.checkpoints import load_model, model_env_config
from sb3_worldvln.envs.tasks import UAVFLOW_CLASSES, episode_category, num_episodes
from sb3_worldvln.evaluation import SB3Policy, evaluate
from sb3_worldvln.io import atomic_write_bytes, atomic_write_text
from sb3_worldvln.sft.demos import MANIFEST


def subset_demos(demos: str, out: str, classes: list[str]) -> dict:
    """Write the episodes of ``classes`` of the demonstration folder ``demos`` to ``out``.

    Shards keep their index and file name (a shard with no episode of the classes is left out), the
    manifest keeps the source's spec and gains ``subset`` (source and classes); counts are recomputed.
    :return: the new manifest.
    """
    with open(os.path.join(demos, MANIFEST)) as f:
        manifest = json.load(f)
    os.makedirs(out, exist_ok=True)
    shards = []
    for shard in manifest["shards"]:
        with np.load(os.path.join(demos, shard["file"])) as d:
            arrays = {k: d[k] for k in d.files}
        keep = np.flatnonzero(np.isin(arrays["categories"], classes))
        if not len(keep):
            continue
        ends = np.append(arrays["video_start"][1:], len(arrays["frames"]))
        frames = [arrays["frames"][arrays["video_start"][e]:ends[e]] for e in keep]
        rows = np.flatnonzero(np.isin(arrays["sample_episode"], keep))
        new_index = np.full(len(arrays["episode_ids"]), -1)
        new_index[keep] = np.arange(len(keep))
        subset = {
            "frames": np.concatenate(frames),
            "video_start": np.cumsum([0] + [len(f) for f in frames[:-1]]).astype(np.int64),
            "episode_ids": arrays["episode_ids"][keep],
            "categories": arrays["categories"][keep],
            "sample_episode": new_index[arrays["sample_episode"][rows]].astype(np.int64),
            **{k: arrays[k][rows] for k in ("segment", "instruction", "state", "expert_action", "action")},
        }
        buffer = _npz_bytes(subset)
        atomic_write_bytes(os.path.join(out, shard["file"]), buffer)
        shards.append({"index": shard["index"], "file": shard["file"], "episodes": len(keep),
                       "samples": len(rows), "frames": len(subset["frames"])})
    if not shards:
        raise ValueError(f"{demos} holds no episode of the classes {classes}")
    manifest = {**manifest, "shards": shards, "subset": {"source": demos, "classes": list(classes)},
                "episodes": sum(s["episodes"] for s in shards), "samples": sum(s["samples"] for s in shards)}
    atomic_write_text(os.path.join(out, MANIFEST), json.dumps(manifest, indent=1))
    return manifest


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    import io

    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def rotation_fit(commanded: np.ndarray, executed: np.ndarray) -> dict:
    """Least-squares slope through the origin of executed on commanded rotation (degrees, signed) and
    the mean absolute difference."""
    slope = float(commanded @ executed / (commanded @ commanded))
    return {"slope": slope, "mean_abs_error_deg": float(np.mean(np.abs(executed - commanded)))}


def evaluate_test_episodes(model_path: str, classes: list[str]) -> list[dict]:
    """The eval records (``evaluation.evaluate``'s episodes) of every UAVFlow test episode of ``classes``,
    Fixed instructions, deterministic actions."""
    model = load_model(model_path)
    ids = [i for i in range(num_episodes("uavflow", "test")) if episode_category("uavflow", "test", i) in classes]
    return evaluate(SB3Policy(model), "uavflow", "test", "fixed", episodes=ids, progress=False,
                    **model_env_config(model)).episodes


def class_rates(episodes: list[dict], name: str) -> dict:
    """Episode count and SR / position_ok / yaw_ok (percent) of class ``name`` among ``episodes``."""
    chosen = [e for e in episodes if e["class_id"] == name]
    return {"episodes": len(chosen),
            **{key: 100.0 * float(np.mean([e[key] for e in chosen])) for key in ("success", "position_ok", "yaw_ok")}}


def evaluate_classes(model_path: str, classes: list[str]) -> dict:
    """Per class SR / position_ok / yaw_ok on every test episode of ``classes``, and Rotate's fit."""
    episodes = evaluate_test_episodes(model_path, classes)
    record: dict = {"model": model_path, "classes": {name: class_rates(episodes, name) for name in classes}}
    rotate = [e for e in episodes if e["class_id"] == "rotate"]
    if rotate:
        commanded = np.rad2deg([e["reference_end_pose"][3] for e in rotate])
        executed = np.rad2deg([e["final_pose"][3] for e in rotate])
        record["rotate_fit"] = rotation_fit(commanded, executed)
    return record


def model_label(path: str) -> str:
    """A table's name for a model zip: its run folder for ``RUN/model.zip`` or ``RUN/tokenizer.zip``,
    else the file's name without ``.zip``."""
    folder, name = os.path.split(os.path.normpath(path))
    if name in ("model.zip", "tokenizer.zip") and os.path.basename(folder):
        return os.path.basename(folder)
    return name.removesuffix(".zip")


def write_report(records: list[dict], table: str, json_path: str | None, markdown_path: str | None) -> None:
    """Print the markdown ``table``; write ``records`` as JSON and the table as markdown where asked."""
    print(table)
    if json_path:
        atomic_write_text(json_path, json.dumps(records, indent=2) + "\n")
    if markdown_path:
        atomic_write_text(markdown_path, table + "\n")


def format_markdown(records: list[dict]) -> str:
    classes = list(records[0]["classes"])
    head = ["Model", *(f"{c} SR / pos / yaw" for c in classes), "Rotate slope", "Rotate |error| deg"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in records:
        cells = [model_label(r["model"])]
        halves = ("success", "position_ok", "yaw_ok")
        cells += [" / ".join(f"{r['classes'][c][k]:.1f}" for k in halves) for c in classes]
        fit = r.get("rotate_fit")
        cells += [f"{fit['slope']:.2f}", f"{fit['mean_abs_error_deg']:.1f}"] if fit else ["-", "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    sub = commands.add_parser("subset", help="write a class subset of a demonstration folder")
    sub.add_argument("--demos", required=True)
    sub.add_argument("--out", required=True)
    sub.add_argument("--classes", nargs="+", required=True, choices=UAVFLOW_CLASSES)
    ev = commands.add_parser("eval", help="per-class SR and Rotate's fit of models on the test split")
    ev.add_argument("--models", nargs="+", required=True)
    ev.add_argument("--classes", nargs="+", required=True, choices=UAVFLOW_CLASSES)
    ev.add_argument("--json")
    ev.add_argument("--markdown")
    args = parser.parse_args(argv)
    if args.command == "subset":
        manifest = subset_demos(args.demos, args.out, args.classes)
        print(f"{args.out}: {manifest['episodes']} episodes, {manifest['samples']} segments of {args.classes}")
        return 0
    records = [evaluate_classes(path, args.classes) for path in args.models]
    write_report(records, format_markdown(records), args.json, args.markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
