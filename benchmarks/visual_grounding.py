"""Does a policy steer by what it sees? Within-group fits of the end poses of object-relative classes.

Approach, Land, Pass and Turn name an object, and where it stands differs from episode to episode, so
the reference end pose differs too, even among episodes of one class and side ("the left side of the
blue car"). A policy that finds the object ends where the reference does; one that flies its class's
typical path ends at the same place whatever the scene shows. Per class, pooled over its groups (the
class and its ``side`` slot, if it has one), the least-squares slope of the executed end pose on the
reference end pose, each centred on its group's mean: 1 = it follows the object, 0 = the same path
whatever it sees. Yaw (degrees) and position (x and y in the start frame, metres) separately, with the
spread (standard deviation) of both about their group means::

    python benchmarks/visual_grounding.py --models runs/a/model.zip runs/b/model.zip \\
        --json grounding.json --markdown grounding.md
"""

from __future__ import annotations

import argparse

import numpy as np
from number_reading import class_rates, evaluate_test_episodes, model_label, write_report

from sb3_worldvln.envs.geometry import wrap_angle
from sb3_worldvln.envs.tasks import make_episode

OBJECT_CLASSES = ("approach", "land", "pass", "turn")


def within_group_fit(groups: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """Pooled slope of executed on reference deviations from their group means, and both spreads.

    :param groups: per group, ``(reference, executed)`` arrays of the same shape ``(n,)`` or ``(n, d)``;
        each is centred on its own group mean, then all groups are pooled.
    :return: ``slope`` (sum of reference * executed deviations over the sum of squared reference
        deviations; NaN when no reference varies), ``reference_spread`` and ``executed_spread`` (root
        mean square deviation).
    """
    reference = np.concatenate([np.ravel(r - np.mean(r, axis=0)) for r, _ in groups])
    executed = np.concatenate([np.ravel(e - np.mean(e, axis=0)) for _, e in groups])
    denominator = float(reference @ reference)
    return {"slope": float(reference @ executed) / denominator if denominator > 0 else float("nan"),
            "reference_spread": float(np.sqrt(np.mean(reference**2))),
            "executed_spread": float(np.sqrt(np.mean(executed**2)))}


def yaw_deviations(reference_rad: np.ndarray, executed_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both yaws in degrees, unwrapped about the reference's circular mean (so that a group facing
    back, at +-180 degrees, does not split in two)."""
    centre = np.arctan2(np.mean(np.sin(reference_rad)), np.mean(np.cos(reference_rad)))
    return np.rad2deg(wrap_angle(reference_rad - centre)), np.rad2deg(wrap_angle(executed_rad - centre))


def grounding_record(model_path: str, classes: list[str]) -> dict:
    """Per class: SR and the halves of the success rule, and the yaw and position fits."""
    episodes = evaluate_test_episodes(model_path, classes)
    record: dict = {"model": model_path, "classes": {}}
    for name in classes:
        groups: dict[str, list[dict]] = {}
        for e in (e for e in episodes if e["class_id"] == name):
            slots = make_episode("uavflow", "test", e["episode_id"]).steps[0][1]
            groups.setdefault(slots.get("side", ""), []).append(e)
        yaw, position = [], []
        for members in groups.values():
            reference = np.array([m["reference_end_pose"] for m in members])
            executed = np.array([m["final_pose"] for m in members])
            yaw.append(yaw_deviations(reference[:, 3], executed[:, 3]))
            position.append((reference[:, :2], executed[:, :2]))
        record["classes"][name] = {**class_rates(episodes, name), "groups": len(groups),
                                   "yaw_deg": within_group_fit(yaw), "position_m": within_group_fit(position)}
    return record


def format_markdown(records: list[dict]) -> str:
    head = ["Model", "Class", "SR / pos / yaw %", "yaw slope", "yaw spread ref / exec deg",
            "position slope", "position spread ref / exec m"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in records:
        name = model_label(r["model"])
        for cls, c in r["classes"].items():
            yaw, pos = c["yaw_deg"], c["position_m"]
            lines.append(f"| {name} | {cls} | {c['success']:.1f} / {c['position_ok']:.1f} / {c['yaw_ok']:.1f} | "
                         f"{yaw['slope']:.2f} | {yaw['reference_spread']:.1f} / {yaw['executed_spread']:.1f} | "
                         f"{pos['slope']:.2f} | {pos['reference_spread']:.2f} / {pos['executed_spread']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--models", nargs="+", required=True)
    parser.add_argument("--classes", nargs="+", default=list(OBJECT_CLASSES), choices=OBJECT_CLASSES)
    parser.add_argument("--json")
    parser.add_argument("--markdown")
    args = parser.parse_args(argv)
    records = [grounding_record(path, args.classes) for path in args.models]
    write_report(records, format_markdown(records), args.json, args.markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
