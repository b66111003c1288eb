"""Human-facing pictures of an episode: the egocentric frame beside a top-down map."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from sb3_worldvln.envs.scene import PRIM_BOX, PRIM_CYLINDER, PRIM_DISC, Scene
from sb3_worldvln.envs.tasks import get_scene

_MAP_PX = 256
REFERENCE_RGB = (60, 160, 60)
AGENT_RGB = (230, 40, 40)
OTHER_RGB = (40, 90, 230)
_GOAL_RGB = (250, 200, 0)


def draw_topdown(scene: Scene, goal: np.ndarray, paths: Sequence[tuple[np.ndarray, tuple[int, int, int]]],
                 size: int = _MAP_PX, margin_m: float = 6.0) -> np.ndarray:
    """Top-down map (size, size, 3) uint8 RGB of ``scene`` with ``paths`` and the ``goal`` (4,) pose.

    :param paths: (poses (N, 4) world frame, RGB colour) pairs, drawn in order; the last one also gets
        a heading arrow at its end (the agent).
    The view spans every path with ``margin_m`` metres around; +x points right and +y up.
    """
    pts = np.concatenate([p[:, :2] for p, _ in paths] + [np.asarray(goal)[None, :2]])
    lo = pts.min(axis=0) - margin_m
    hi = pts.max(axis=0) + margin_m
    span = float(max(hi - lo))
    centre = (lo + hi) / 2
    lo = centre - span / 2
    scale = size / span

    def px(xy) -> np.ndarray:
        xy = np.atleast_2d(xy)
        uv = np.stack([(xy[:, 0] - lo[0]) * scale, size - (xy[:, 1] - lo[1]) * scale], 1)
        return uv.round().astype(np.int32)

    img = np.empty((size, size, 3), np.uint8)
    img[:] = (np.asarray(scene.ground_colour) * 255).astype(np.uint8)
    for x0, y0, x1, y1 in scene.roads:
        a, b = px([x0, y0])[0], px([x1, y1])[0]
        cv2.rectangle(img, tuple(int(v) for v in a), tuple(int(v) for v in b),
                      tuple(int(c) for c in np.asarray(scene.road_colour) * 255), -1)
    order = np.argsort(_top_height(scene))  # draw tall things last
    bottom = _bottom_height(scene)
    for i in order:
        if scene.ceiling is not None and bottom[i] >= scene.ceiling - 0.05:
            continue  # the ceiling would hide the room
        kind, p = scene.prim_kind[i], scene.prim_params[i]
        colour = tuple(int(c) for c in scene.prim_colour[i] * 255)
        if kind == PRIM_BOX:
            a, b = px([p[0] - p[3], p[1] - p[4]])[0], px([p[0] + p[3], p[1] + p[4]])[0]
            cv2.rectangle(img, tuple(int(v) for v in a), tuple(int(v) for v in b), colour, -1)
        else:
            radius = p[4] if kind == PRIM_CYLINDER else p[3]
            c = px(p[:2])[0]
            cv2.circle(img, (int(c[0]), int(c[1])), max(1, int(radius * scale)), colour, -1)
    for poses, colour in paths:
        cv2.polylines(img, [px(poses[:, :2])], False, colour, 2, cv2.LINE_AA)
    goal_px = px(np.asarray(goal)[:2])[0]
    cv2.drawMarker(img, (int(goal_px[0]), int(goal_px[1])), _GOAL_RGB, cv2.MARKER_STAR, 14, 2)
    here, colour = paths[-1][0][-1], paths[-1][1]
    tip = px(here[:2] + 1.5 * np.array([np.cos(here[3]), np.sin(here[3])]))[0]
    start = px(here[:2])[0]
    cv2.arrowedLine(img, (int(start[0]), int(start[1])), (int(tip[0]), int(tip[1])), colour, 2,
                    tipLength=0.4)
    return img


def render_overview(core, slot: int, size: int = _MAP_PX) -> np.ndarray:
    """Egocentric latest frame (upscaled) beside the top-down map: (size, 2 * size, 3) uint8."""
    s = core.slots[slot]
    frame = cv2.resize(core.frames[slot, -1], (size, size), interpolation=cv2.INTER_NEAREST)
    scene = get_scene(core.config.suite, s.episode.scene_seed)
    paths = [(s.episode.reference, REFERENCE_RGB), (np.asarray(s.trajectory), AGENT_RGB)]
    topdown = draw_topdown(scene, s.episode.goal, paths, size)
    return np.concatenate([frame, topdown], axis=1)


def _bottom_height(scene: Scene) -> np.ndarray:
    p, k = scene.prim_params, scene.prim_kind
    return np.where(k == PRIM_BOX, p[:, 2] - p[:, 5], np.where(k == PRIM_CYLINDER, p[:, 2], p[:, 2] - p[:, 3]))


def _top_height(scene: Scene) -> np.ndarray:
    p, k = scene.prim_params, scene.prim_kind
    top = np.where(k == PRIM_BOX, p[:, 2] + p[:, 5], np.where(k == PRIM_CYLINDER, p[:, 3], p[:, 2] + p[:, 3]))
    return np.where(k == PRIM_DISC, p[:, 2], top)
