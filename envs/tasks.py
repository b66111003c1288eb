"""Task suites: which episode an (split, episode id) pair is, and how to build it.

An :class:`Episode` is everything needed to run one navigation case: the scene seed, the start pose,
the dense reference path ending at the goal, and the instruction's class and slot values. It is a pure
function of ``(suite, split, episode_id)``, which is what makes exact resets (and GRPO groups) work.

Splits: ``train`` accepts any non-negative id; ``val`` and ``test`` are fixed sets whose class counts
follow the benchmarks' test sets (UAV-Flow: 273 episodes, Turn 15, Move 15, Shift 49, Rotate 15,
Surround 12, A/D 19, Approach 42, Retreat 12, Pass 40, Land 54; IndoorUAV: about 32 / 52 / 15 % Easy /
Medium / Hard). Scene seeds carry the split in their low bits, so test scenes are never train scenes.

All geometry is in the world frame of the scene (see :mod:`sb3_worldvln.envs.geometry`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from sb3_worldvln.envs import procgen
from sb3_worldvln.envs.config import SPLITS, SUITES
from sb3_worldvln.envs.geometry import (
    arc_path,
    concat_paths,
    line_path,
    rotate_xy,
    rotation_path,
    wrap_angle,
    yaw_towards,
)
from sb3_worldvln.envs.scene import Scene

UAVFLOW_TEST_COUNTS: dict[str, int] = {
    "approach": 42, "retreat": 12, "pass": 40, "land": 54, "turn": 15,
    "move": 15, "shift": 49, "rotate": 15, "surround": 12, "ascend_descend": 19,
}
UAVFLOW_CLASSES = tuple(UAVFLOW_TEST_COUNTS)
INDOOR_TEST_COUNTS: dict[str, int] = {"easy": 96, "medium": 156, "hard": 48}
INDOOR_VAL_COUNTS: dict[str, int] = {"easy": 48, "medium": 78, "hard": 24}
INDOOR_DIFFICULTIES = tuple(INDOOR_TEST_COUNTS)
INDOOR_STEPS = ("forward", "yaw", "vertical", "lateral")
# Episodes that share one scene (keeps scene generation off the reset path and mirrors benchmarks
# where several instructions start in the same map).
EPISODES_PER_SCENE = 4

RETREAT_DISTANCE_M = 5.0  # a fixed convention: "retreat from X" means back away 5 m
STANDOFF_M = 2.0  # approach / land / turn goals stop this far from an object's footprint
PASS_CLEARANCE_M = 2.0
PASS_BEYOND_M = 4.0
LANDED_Z_M = 0.3  # Land goals: camera height once landed
_MAX_ATTEMPTS = 200
_SUITE_CODE = {"uavflow": 1, "indoor": 2}
_SPLIT_CODE = {name: i for i, name in enumerate(SPLITS)}
# Object kinds that are small enough to fly around or land beside.
_SMALL_KINDS = ("car", "tree", "person", "sunshade", "landing pad")


@dataclass
class Episode:
    """One navigation case.

    :param category: UAV-Flow class id, or ``easy`` / ``medium`` / ``hard`` for the indoor suite.
    :param steps: instruction content as ``(class_id, slots)`` pairs (one pair for UAV-Flow classes,
        1-3 motion steps indoors), rendered to text by the instruction grammar.
    :param start: (4,) start pose, world frame.
    :param reference: (M, 4) dense expert path from ``start`` to the goal (its last row).
    :param landmark: index of the landmark the instruction names, if any.
    :param instruction_seed: seed for choosing the phrasing, so Open paraphrases are exact too.
    """

    suite: str
    split: str
    episode_id: int
    scene_seed: int
    category: str
    steps: list[tuple[str, dict]]
    start: np.ndarray
    reference: np.ndarray
    landmark: int | None = None
    instruction_seed: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def goal(self) -> np.ndarray:
        return self.reference[-1]


def num_episodes(suite: str, split: str) -> int | None:
    """Size of a fixed split, or ``None`` for the open-ended train split."""
    _check(suite, split)
    if split == "train":
        return None
    return sum(_split_counts(suite, split).values())


def episode_category(suite: str, split: str, episode_id: int) -> str:
    """Class (UAV-Flow) or difficulty (indoor) of an episode of a fixed split, without building it."""
    _check(suite, split)
    if split == "train":
        raise ValueError("train categories are drawn per episode; build it with make_episode")
    return _fixed_assignment(suite, split)[int(episode_id)]


def make_episode(suite: str, split: str, episode_id: int) -> Episode:
    """Build episode ``episode_id`` of ``split``; the same arguments always give the same episode."""
    _check(suite, split)
    episode_id = int(episode_id)
    total = num_episodes(suite, split)
    if episode_id < 0 or (total is not None and episode_id >= total):
        valid = "any id >= 0" if total is None else f"0 to {total - 1}"
        raise ValueError(f"episode_id={episode_id} is not in the {suite} {split} split; valid: {valid}")
    seeds = np.random.SeedSequence([_SUITE_CODE[suite], _SPLIT_CODE[split], episode_id])
    rng = np.random.default_rng(seeds)
    category = _category(suite, split, episode_id, rng)
    scene_seed = scene_seed_for(suite, split, episode_id // EPISODES_PER_SCENE)
    scene = get_scene(suite, scene_seed)
    builder = _UAVFLOW_BUILDERS[category] if suite == "uavflow" else _build_indoor
    for _ in range(_MAX_ATTEMPTS):
        built = builder(scene, rng, category) if suite == "indoor" else builder(scene, rng)
        if built is not None:
            steps, start, reference, landmark = built
            return Episode(suite, split, episode_id, scene_seed, category, steps, start.astype(np.float64),
                           reference, landmark, int(rng.integers(2**31)))
    raise RuntimeError(f"could not build {suite} {split} episode {episode_id} ({category}) in scene "
                       f"{scene_seed} after {_MAX_ATTEMPTS} attempts")


def scene_seed_for(suite: str, split: str, scene_id: int) -> int:
    """64-bit scene seed; its two low bits are the split, so splits never share a scene."""
    h = int(np.random.SeedSequence([_SUITE_CODE[suite], 7919, scene_id, _SPLIT_CODE[split]])
            .generate_state(1, np.uint64)[0])
    return (h >> 2) << 2 | _SPLIT_CODE[split]


@functools.lru_cache(maxsize=256)
def get_scene(suite: str, scene_seed: int) -> Scene:
    """Procedural scene for a seed (cached: groups and neighbouring episodes share scenes)."""
    make = procgen.make_outdoor_scene if suite == "uavflow" else procgen.make_indoor_scene
    return make(scene_seed)


def _check(suite: str, split: str) -> None:
    if suite not in SUITES:
        raise ValueError(f"suite={suite!r} is not valid; choose one of {SUITES}")
    if split not in SPLITS:
        raise ValueError(f"split={split!r} is not valid; choose one of {SPLITS}")


def _split_counts(suite: str, split: str) -> dict[str, int]:
    if suite == "uavflow":
        if split == "test":
            return UAVFLOW_TEST_COUNTS
        return {k: (v + 1) // 2 for k, v in UAVFLOW_TEST_COUNTS.items()}
    return INDOOR_TEST_COUNTS if split == "test" else INDOOR_VAL_COUNTS


def _category(suite: str, split: str, episode_id: int, rng: np.random.Generator) -> str:
    counts = _split_counts(suite, "test" if split == "train" else split)
    names = list(counts)
    if split == "train":
        p = np.array([counts[n] for n in names], dtype=np.float64)
        return names[int(rng.choice(len(names), p=p / p.sum()))]
    return _fixed_assignment(suite, split)[episode_id]


@functools.lru_cache(maxsize=8)
def _fixed_assignment(suite: str, split: str) -> tuple[str, ...]:
    counts = _split_counts(suite, split)
    labels = [name for name, n in counts.items() for _ in range(n)]
    order = np.random.default_rng([_SUITE_CODE[suite], _SPLIT_CODE[split], 104729]).permutation(len(labels))
    return tuple(labels[i] for i in order)


# ------------------------------------------------------------------------------- UAV-Flow classes

_Built = tuple[list[tuple[str, dict]], np.ndarray, np.ndarray, int | None] | None


def _pick_landmark(scene: Scene, rng: np.random.Generator, kinds=None) -> int | None:
    x0, x1, y0, y1 = procgen.open_area(scene)
    candidates = [
        i for i, lm in enumerate(scene.landmarks)
        if (kinds is None or lm.kind in kinds) and x0 <= lm.position[0] <= x1 and y0 <= lm.position[1] <= y1
    ]
    return int(rng.choice(candidates)) if candidates else None


def _landmark_and_start(scene: Scene, rng: np.random.Generator, kinds, near: float, far: float, z_range,
                        yaw_jitter_deg: float = 20.0):
    """A landmark of ``kinds`` in the open area and a free start ``near`` to ``far`` metres beyond its
    footprint radius, looking at it: ``(index, landmark, start)``, or ``None`` to retry."""
    landmark = _pick_landmark(scene, rng, kinds)
    if landmark is None:
        return None
    lm = scene.landmarks[landmark]
    start = _start_facing(scene, rng, landmark, (lm.radius + near, lm.radius + far), z_range, yaw_jitter_deg)
    return None if start is None else (landmark, lm, start)


def _start_facing(scene: Scene, rng: np.random.Generator, landmark: int, dist_range, z_range,
                  yaw_jitter_deg: float = 20.0):
    """A free start pose at a horizontal distance (from the landmark centre) in ``dist_range``,
    looking at the landmark to within ``yaw_jitter_deg``; ``None`` if the sample is blocked."""
    lm = scene.landmarks[landmark]
    bearing = rng.uniform(-np.pi, np.pi)
    dist = rng.uniform(*dist_range)
    z = rng.uniform(*z_range)
    pos = np.array([lm.position[0] + dist * np.cos(bearing), lm.position[1] + dist * np.sin(bearing), z])
    if not _inside_bounds(scene, pos) or procgen.occupied(scene, pos[None], margin=1.0)[0]:
        return None
    yaw = yaw_towards(pos, lm.position) + np.deg2rad(rng.uniform(-yaw_jitter_deg, yaw_jitter_deg))
    return np.array([*pos, yaw])


def _inside_bounds(scene: Scene, pos, margin: float = 1.0) -> bool:
    b = scene.bounds
    return bool(b[0] + margin <= pos[0] <= b[1] - margin and b[2] + margin <= pos[1] <= b[3] - margin)


def _path_clear(scene: Scene, path: np.ndarray, margin: float = 0.4) -> bool:
    pts = path[::4, :3]
    inside = np.all([(_inside_bounds(scene, p, 0.5)) for p in pts])
    if scene.ceiling is not None and np.any(pts[:, 2] > scene.ceiling - 0.3):
        return False
    return bool(inside and np.all(pts[:, 2] >= 0.2) and not procgen.occupied(scene, pts, margin=margin).any())


def _side_direction(view_dir: np.ndarray, side: str) -> np.ndarray:
    """Unit vector from the object towards its ``side`` as seen by a viewer looking along ``view_dir``."""
    left = np.array([-view_dir[1], view_dir[0]])
    return {"front": -view_dir, "back": view_dir, "left": -left, "right": left}[side]


def _around_path(centre, radius: float, start: np.ndarray, target_theta: float, z_end: float) -> np.ndarray:
    """From ``start`` fly straight to the circle of ``radius`` around ``centre``, then along the shorter
    arc to polar angle ``target_theta``, facing the centre; altitude goes linearly to ``z_end``."""
    theta0 = yaw_towards(centre, start)
    entry = np.array([centre[0] + radius * np.cos(theta0), centre[1] + radius * np.sin(theta0)])
    sweep = float(wrap_angle(target_theta - theta0))
    total = np.hypot(*(entry - start[:2])) + abs(sweep) * radius
    z_mid = start[2] + (z_end - start[2]) * (np.hypot(*(entry - start[:2])) / max(total, 1e-9))
    face_entry = yaw_towards(entry, centre)
    leg = line_path(start[:3], [*entry, z_mid], start[3], float(wrap_angle(face_entry - start[3])))
    if abs(sweep) < 1e-6:
        return leg
    return concat_paths(leg, arc_path(centre, radius, theta0, sweep, z_mid, z_end))


def _line_facing(start: np.ndarray, end, target) -> np.ndarray:
    """Straight path from ``start`` pose to ``end`` position, ending turned towards ``target``."""
    return line_path(start[:3], end, start[3], float(wrap_angle(yaw_towards(end, target) - start[3])))


def _build_beside(scene, rng, class_id: str, kinds, standoff: float, start_range, z_range,
                  landing: bool) -> _Built:
    """Approach and Land: go around the object to its front/back/left/right (as seen from the start),
    ``standoff`` metres off its footprint, facing it; Land also glides down to the ground."""
    found = _landmark_and_start(scene, rng, kinds, standoff + start_range[0], standoff + start_range[1], z_range)
    if found is None:
        return None
    landmark, lm, start = found
    radius = lm.radius + standoff
    side = str(rng.choice(["front", "back", "left", "right"]))
    view = (lm.position[:2] - start[:2]) / np.linalg.norm(lm.position[:2] - start[:2])
    target = lm.position[:2] + radius * _side_direction(view, side)
    z_end = LANDED_Z_M if landing else start[2]
    reference = _around_path(lm.position, radius, start, yaw_towards(lm.position, target), z_end)
    # The last metre of a landing is near the ground, where the clearance margin would reject it.
    if not _path_clear(scene, reference[:-20] if landing else reference):
        return None
    return [(class_id, {"object": lm.name, "side": side})], start, reference, landmark


_build_approach = functools.partial(_build_beside, class_id="approach", kinds=None, standoff=STANDOFF_M,
                                    start_range=(4.5, 10.0), z_range=(2.0, 5.0), landing=False)
_build_land = functools.partial(_build_beside, class_id="land", kinds=_SMALL_KINDS, standoff=0.75 * STANDOFF_M,
                                start_range=(3.0, 9.0), z_range=(3.0, 6.0), landing=True)


def _build_retreat(scene, rng) -> _Built:
    found = _landmark_and_start(scene, rng, None, 2.5, 6.0, (2.0, 5.0), 10.0)
    if found is None:
        return None
    landmark, lm, start = found
    away = (start[:2] - lm.position[:2]) / np.linalg.norm(start[:2] - lm.position[:2])
    end = np.array([*(start[:2] + RETREAT_DISTANCE_M * away), start[2]])
    reference = _line_facing(start, end, lm.position)
    if not _path_clear(scene, reference):
        return None
    return [("retreat", {"object": lm.name})], start, reference, landmark


def _build_pass(scene, rng) -> _Built:
    found = _landmark_and_start(scene, rng, _SMALL_KINDS + ("building",), 5.0, 10.0, (2.0, 5.0), 10.0)
    if found is None:
        return None
    landmark, lm, start = found
    side = str(rng.choice(["left", "right"]))
    view = (lm.position[:2] - start[:2]) / np.linalg.norm(lm.position[:2] - start[:2])
    lane = _side_direction(view, side) * (lm.radius + PASS_CLEARANCE_M)
    beside = lm.position[:2] + lane
    beyond = lm.position[:2] + lane + view * (lm.radius + PASS_BEYOND_M)
    heading = yaw_towards(start, lm.position)
    first = line_path(start[:3], [*beside, start[2]], start[3], float(wrap_angle(heading - start[3])))
    second = line_path([*beside, start[2]], [*beyond, start[2]], heading, 0.0)
    reference = concat_paths(first, second)
    if not _path_clear(scene, reference):
        return None
    return [("pass", {"object": lm.name, "side": side})], start, reference, landmark


def _build_turn(scene, rng) -> _Built:
    found = _landmark_and_start(scene, rng, None, 4.0, 12.0, (2.0, 5.0), 0.0)
    if found is None:
        return None
    landmark, lm, start = found
    offset = np.deg2rad(rng.uniform(30.0, 75.0)) * rng.choice([-1.0, 1.0])
    start[3] = start[3] + offset
    reference = rotation_path(start, -offset)
    return [("turn", {"object": lm.name})], start, reference, landmark


def _build_move(scene, rng) -> _Built:
    landmark = _pick_landmark(scene, rng)
    if landmark is None:
        return None
    lm = scene.landmarks[landmark]
    distance = float(np.round(rng.uniform(2.0, 6.0) * 2) / 2)
    start = _start_facing(scene, rng, landmark, (lm.radius + distance + 4.0, lm.radius + distance + 12.0),
                          (2.0, 5.0), 10.0)
    if start is None:
        return None
    toward = (lm.position[:2] - start[:2]) / np.linalg.norm(lm.position[:2] - start[:2])
    end = np.array([*(lm.position[:2] - toward * (lm.radius + distance)), start[2]])
    reference = _line_facing(start, end, lm.position)
    if not _path_clear(scene, reference):
        return None
    return [("move", {"object": lm.name, "distance": distance})], start, reference, landmark


def _free_start(scene, rng, z_range) -> np.ndarray | None:
    try:
        pos = procgen.sample_free_positions(scene, rng, 1, z_range, region=procgen.open_area(scene), margin=1.5)[0]
    except RuntimeError:
        return None
    return np.array([*pos, rng.uniform(-np.pi, np.pi)])


def _build_shift(scene, rng) -> _Built:
    start = _free_start(scene, rng, (2.0, 5.0))
    if start is None:
        return None
    distance = float(np.round(rng.uniform(3.5, 10.0) * 2) / 2)
    angle = float(rng.choice(np.arange(30, 91, 5)))
    direction = str(rng.choice(["left", "right"]))
    local = np.deg2rad(angle) * (1.0 if direction == "left" else -1.0)
    offset = rotate_xy(np.array([distance * np.cos(local), distance * np.sin(local)]), start[3])
    reference = line_path(start[:3], [*(start[:2] + offset), start[2]], start[3], 0.0)
    if not _path_clear(scene, reference):
        return None
    return [("shift", {"distance": distance, "angle": angle, "direction": direction})], start, reference, None


def _build_rotate(scene, rng) -> _Built:
    start = _free_start(scene, rng, (2.0, 5.0))
    if start is None:
        return None
    angle = float(rng.choice(np.arange(30, 181, 5)))
    direction = str(rng.choice(["left", "right"]))
    reference = rotation_path(start, np.deg2rad(angle) * (1.0 if direction == "left" else -1.0))
    return [("rotate", {"angle": angle, "direction": direction})], start, reference, None


def _build_surround(scene, rng) -> _Built:
    landmark = _pick_landmark(scene, rng, _SMALL_KINDS)
    if landmark is None:
        return None
    lm = scene.landmarks[landmark]
    radius = float(np.round(rng.uniform(max(2.0, lm.radius + 1.5), 5.0) * 2) / 2)
    if radius < lm.radius + 1.0:
        return None
    start = _start_facing(scene, rng, landmark, (radius, radius), (2.0, 4.0), 0.0)
    if start is None:
        return None
    direction = str(rng.choice(["clockwise", "counterclockwise"]))
    theta0 = yaw_towards(lm.position, start)
    sweep = np.pi * (1.0 if direction == "counterclockwise" else -1.0)
    reference = arc_path(lm.position, radius, theta0, sweep, start[2], start[2])
    reference[:, 3] += start[3] - reference[0, 3]
    if not _path_clear(scene, reference):
        return None
    slots = {"object": lm.name, "radius": radius, "direction": direction}
    return [("surround", slots)], start, reference, landmark


def _build_ascend_descend(scene, rng) -> _Built:
    direction = str(rng.choice(["up", "down"]))
    distance = float(np.round(rng.uniform(3.0, 8.0) * 2) / 2)
    angle = float(rng.choice([30.0, 45.0, 60.0, 90.0]))
    z_range = (1.0, 4.0) if direction == "up" else (distance + 1.0, distance + 4.0)
    start = _free_start(scene, rng, z_range)
    if start is None:
        return None
    horizontal = distance / np.tan(np.deg2rad(angle)) if angle < 90 else 0.0
    dz = distance if direction == "up" else -distance
    end = np.array([start[0] + horizontal * np.cos(start[3]), start[1] + horizontal * np.sin(start[3]),
                    start[2] + dz])
    reference = line_path(start[:3], end, start[3], 0.0)
    if not _path_clear(scene, reference):
        return None
    slots = {"direction": direction, "distance": distance, "angle": angle}
    return [("ascend_descend", slots)], start, reference, None


_UAVFLOW_BUILDERS = {
    "approach": _build_approach, "retreat": _build_retreat, "pass": _build_pass, "land": _build_land,
    "turn": _build_turn, "move": _build_move, "shift": _build_shift, "rotate": _build_rotate,
    "surround": _build_surround, "ascend_descend": _build_ascend_descend,
}

# ------------------------------------------------------------------------------------ IndoorUAV

_INDOOR_NUM_STEPS = {"easy": (1,), "medium": (2,), "hard": (3,)}


def _indoor_step(kind: str, pose: np.ndarray, rng: np.random.Generator):
    """One motion step from ``pose``: its slots and path."""
    if kind == "forward":
        d = float(np.round(rng.uniform(1.0, 3.5) * 2) / 2)
        end = [pose[0] + d * np.cos(pose[3]), pose[1] + d * np.sin(pose[3]), pose[2]]
        return {"distance": d}, line_path(pose[:3], end, pose[3], 0.0)
    if kind == "yaw":
        angle = float(rng.choice(np.arange(60, 181, 15)))
        direction = str(rng.choice(["left", "right"]))
        return ({"angle": angle, "direction": direction},
                rotation_path(pose, np.deg2rad(angle) * (1.0 if direction == "left" else -1.0)))
    if kind == "vertical":
        d = float(rng.choice([0.8, 1.0, 1.2, 1.5]))
        direction = str(rng.choice(["up", "down"]))
        end = [pose[0], pose[1], pose[2] + (d if direction == "up" else -d)]
        return {"distance": d, "direction": direction}, line_path(pose[:3], end, pose[3], 0.0)
    d = float(np.round(rng.uniform(1.0, 3.0) * 2) / 2)
    direction = str(rng.choice(["left", "right"]))
    sign = 1.0 if direction == "left" else -1.0
    end = [pose[0] - sign * d * np.sin(pose[3]), pose[1] + sign * d * np.cos(pose[3]), pose[2]]
    return {"distance": d, "direction": direction}, line_path(pose[:3], end, pose[3], 0.0)


def _build_indoor(scene, rng, difficulty) -> _Built:
    n_steps = int(rng.choice(_INDOOR_NUM_STEPS[difficulty]))
    kinds = [str(k) for k in rng.choice(INDOOR_STEPS, size=n_steps, replace=False)]
    ceiling = scene.ceiling if scene.ceiling is not None else 3.0
    try:
        pos = procgen.sample_free_positions(scene, rng, 1, (1.2, ceiling - 1.2), margin=0.6)[0]
    except RuntimeError:
        return None
    start = np.array([*pos, rng.uniform(-np.pi, np.pi)])
    steps, paths, pose = [], [], start
    for kind in kinds:
        slots, path = _indoor_step(kind, pose, rng)
        steps.append((kind, slots))
        paths.append(path)
        pose = path[-1]
    reference = concat_paths(*paths)
    if not _path_clear(scene, reference, margin=0.3):
        return None
    return steps, start, reference, None
