"""Renderer: the numba kernel and the numpy backend against the per-pixel python reference, plus
behaviour checked against hand-computed colours and the camera conventions."""

from __future__ import annotations

import math
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from sb3_worldvln.envs.render import Renderer, cuda_available
from sb3_worldvln.envs.render_reference import reference_render
from sb3_worldvln.envs.scene import Scene, SceneBatch, SceneBuilder

H, W = 12, 16
FOV, PITCH = 90.0, -15.0
RED = (0.85, 0.12, 0.10)


def _every_kind_scene() -> Scene:
    """Every primitive kind, roads, fog within view, and a closed room (a hollow box) to stand in."""
    sb = SceneBuilder()
    sb.box((6.0, 0.3, 1.0), (1.0, 1.2, 1.0), RED)
    sb.box((15.0, -6.0, 4.0), (2.0, 3.0, 4.0), (0.7, 0.7, 0.6))
    sb.cylinder(8.0, 3.5, 0.0, 3.0, 0.7, (0.1, 0.6, 0.2))
    sb.cylinder(-4.0, -5.0, 1.0, 2.5, 1.5, (0.6, 0.3, 0.1))
    sb.sphere((7.0, -3.0, 1.5), 1.0, (0.1, 0.2, 0.8))
    sb.sphere((3.0, 6.0, 4.0), 2.0, (0.9, 0.5, 0.1))
    sb.disc(4.0, -1.0, 0.0, 1.2, (0.9, 0.9, 0.1))
    sb.disc(-6.0, 4.0, 2.0, 1.0, (0.5, 0.2, 0.7))
    sb.box((30.0, 2.0, 10.0), (3.0, 3.0, 10.0), (0.3, 0.3, 0.35))  # beyond fog_end from most poses
    # a room: the camera stands inside; its floor is below z = 0 so the ground shows (not coplanar)
    sb.box((-20.0, 20.0, 2.2), (4.0, 4.0, 2.5), (0.8, 0.8, 0.2))
    return sb.build(
        ground_colour=(0.40, 0.45, 0.35), ground_tile=1.5, ground_contrast=0.15,
        roads=np.array([[-50.0, -1.5, 50.0, 1.5], [9.5, -50.0, 12.0, 50.0]], np.float32),
        road_colour=(0.25, 0.25, 0.27), fog_start=6.0, fog_end=24.0,
        fog_colour=(0.7, 0.75, 0.8), light_dir=(0.4, 0.3, 0.866), ambient=0.3,
    )


POSES = np.array([
    [0.1, 0.2, 1.5, 0.05],
    [0.3, -0.4, 6.0, 0.7],
    [12.2, 1.3, 2.2, math.pi - 0.3],
    [2.0, 2.0, 0.4, -1.9],
    [-20.3, 19.6, 2.1, 0.9],  # inside the room box: inner walls, floor and ceiling
    [-17.5, 22.8, 3.5, -2.6],  # inside the room, near a corner
])


@pytest.fixture(scope="module")
def scene() -> Scene:
    return _every_kind_scene()


@pytest.fixture(scope="module")
def reference(scene) -> np.ndarray:
    return reference_render(scene, POSES, H, W, FOV, PITCH)


def _assert_close(actual: np.ndarray, expected: np.ndarray) -> None:
    # fastmath lets LLVM reorder and fuse float64 operations, so a value that lands within ~1e-12 of
    # a rounding boundary may round the other way: at most 1 of 255, on very few pixels.
    diff = np.abs(actual.astype(np.int64) - expected.astype(np.int64))
    assert diff.max() <= 1, f"max difference {diff.max()} at {np.argwhere(diff > 1)[:5].tolist()}"
    assert (diff > 0).mean() <= 0.01


def test_numba_matches_per_pixel_reference(scene, reference):
    out = Renderer(H, W, FOV, PITCH, backend="numba").render_scene(scene, POSES)
    assert out.shape == (len(POSES), H, W, 3) and out.dtype == np.uint8
    _assert_close(out, reference)


def test_numpy_matches_per_pixel_reference(scene, reference):
    _assert_close(Renderer(H, W, FOV, PITCH, backend="numpy").render_scene(scene, POSES), reference)


def test_reference_scene_is_not_trivial(reference):
    # the comparison above means something only if the frames show many different surfaces
    assert len(np.unique(reference.reshape(-1, 3), axis=0)) > 60
    room = reference[4]
    assert not np.array_equal(room[0], room[-1])


def test_numba_matches_numpy_on_large_cluttered_scenes():
    # Many primitives, most culled by distance or frustum; an image size that is not a multiple of
    # the tile size. Culling must never change a pixel.
    rng = np.random.default_rng(3)
    scenes = []
    for s in range(2):
        sb = SceneBuilder()
        for _ in range(300):
            x, y = rng.uniform(-120, 120, 2)
            colour = tuple(rng.uniform(0.05, 0.95, 3))
            kind = rng.integers(4)
            if kind == 0:
                sb.box((x, y, rng.uniform(0, 6)), rng.uniform(0.3, 4, 3), colour)
            elif kind == 1:
                sb.cylinder(x, y, rng.uniform(0, 2), rng.uniform(2.5, 9), rng.uniform(0.2, 2), colour)
            elif kind == 2:
                sb.sphere((x, y, rng.uniform(0, 6)), rng.uniform(0.3, 3), colour)
            else:
                sb.disc(x, y, rng.uniform(0, 1), rng.uniform(0.5, 3), colour)
        corner = rng.uniform(-60, 60, (8, 2))
        roads = np.c_[corner, corner + rng.uniform(3, 40, (8, 2))]
        scenes.append(sb.build(ground_colour=(0.4, 0.45, 0.35 + 0.1 * s), road_colour=(0.2, 0.2, 0.2),
                               roads=roads, fog_start=20.0, fog_end=60.0 + 10 * s))
    batch = SceneBatch.pack(scenes)
    n = 24
    poses = np.c_[rng.uniform(-60, 60, (n, 2)), rng.uniform(0.5, 25, n), rng.uniform(-np.pi, np.pi, n)]
    index = rng.integers(0, 2, n)
    renderer = Renderer(37, 53, 70.0, -25.0, backend="numba")
    fast = renderer.render(batch, index, poses)
    slow = Renderer(37, 53, 70.0, -25.0, backend="numpy").render(batch, index, poses)
    _assert_close(fast, slow)
    assert len(np.unique(fast.reshape(-1, 3), axis=0)) > 200
    # Few cameras are scheduled tile by tile, many camera by camera: the pixels are the same.
    np.testing.assert_array_equal(renderer.render(batch, index[:4], poses[:4]), fast[:4])


def test_batch_mixes_scenes_per_camera(scene):
    other = SceneBuilder().build(ground_colour=(0.1, 0.1, 0.9), roads=np.zeros((0, 4)), road_colour=(0, 0, 0))
    batch = SceneBatch.pack([other, scene])
    renderer = Renderer(H, W, FOV, PITCH)
    out = renderer.render(batch, np.array([1, 0, 1]), POSES[:3])
    np.testing.assert_array_equal(out[0], renderer.render_scene(scene, POSES[:1])[0])
    np.testing.assert_array_equal(out[1], renderer.render_scene(other, POSES[1:2])[0])
    np.testing.assert_array_equal(out[2], renderer.render_scene(scene, POSES[2:3])[0])


def _plain_scene(builder: SceneBuilder, **kwargs) -> Scene:
    style = dict(ground_colour=(0.4, 0.4, 0.4), ground_contrast=0.0, roads=np.zeros((0, 4)),
                 road_colour=(0.2, 0.2, 0.2), light_dir=(-1.0, 0.0, 0.0), ambient=0.3,
                 fog_start=50.0, fog_end=100.0)
    style.update(kwargs)
    return builder.build(**style)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_red_box_in_front_fills_the_centre(backend):
    sb = SceneBuilder()
    sb.box((5.0, 0.0, 2.0), (1.0, 1.0, 1.0), RED)
    renderer = Renderer(15, 15, 90.0, 0.0, backend=backend)
    out = renderer.render_scene(_plain_scene(sb), np.array([[0.0, 0.0, 2.0, 0.0]]))
    # the face x = 4 faces the camera, normal (-1, 0, 0) = light_dir: full Lambert, no fog at 4 m
    expected = [int(c * 255 + 0.5) for c in RED]
    centre = out[0, 6:9, 6:9].reshape(-1, 3)  # rays within 0.6 m of the face's centre
    assert (np.abs(centre.astype(int) - expected) <= 1).all()


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_sky_above_horizon_ground_below_with_zero_pitch(backend):
    scene = _plain_scene(SceneBuilder(), sky_horizon=(0.8, 0.8, 0.9), sky_zenith=(0.2, 0.4, 0.9))
    out = Renderer(16, 16, 90.0, 0.0, backend=backend).render_scene(scene, np.array([[0.0, 0.0, 3.0, 1.0]]))
    # the top row's centre pixels look up at elevation atan(7.5 / hypot(8, 0.5)), the sky gradient
    # there is horizon + (zenith - horizon) * sin(elevation)
    d = np.array([8.0, 0.5, 7.5]) / np.linalg.norm([8.0, 0.5, 7.5])
    sky = np.array([0.8, 0.8, 0.9]) + (np.array([0.2, 0.4, 0.9]) - [0.8, 0.8, 0.9]) * d[2]
    np.testing.assert_allclose(out[0, 0, 7], np.floor(sky * 255 + 0.5), atol=1)
    top, bottom = out[0, :8].astype(int), out[0, 8:].astype(int)
    assert (top[..., 2] > top[..., 0] + 10).all()  # bluish sky everywhere above the horizon
    # ground: grey albedo, lit by light_dir (-1, 0, 0) -> only ambient (n = +z), fog-free nearby
    ground = int(0.4 * 0.3 * 255 + 0.5)
    assert (np.abs(bottom[-1] - ground) <= 1).all()


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_fog_makes_far_objects_fade_to_fog_colour(backend):
    fog_colour = np.array([0.7, 0.75, 0.8])
    renderer = Renderer(15, 15, 90.0, 0.0, backend=backend)
    pose = np.array([[0.0, 0.0, 2.0, 0.0]])
    centres = []
    for distance in (4.0, 12.0, 20.0, 40.0):
        sb = SceneBuilder()
        sb.box((distance + 1.0, 0.0, 2.0), (1.0, 3.0, 1.5), RED)
        scene = _plain_scene(sb, fog_start=5.0, fog_end=25.0, fog_colour=tuple(fog_colour),
                             sky_horizon=(0.1, 0.1, 0.1), sky_zenith=(0.1, 0.1, 0.1))
        centres.append(renderer.render_scene(scene, pose)[0, 7, 7].astype(float))
    for distance, got in zip((4.0, 12.0), centres):
        fog = (distance - 5.0) / 20.0 if distance > 5.0 else 0.0
        expected = np.array(RED) + (fog_colour - RED) * fog
        np.testing.assert_allclose(got, np.floor(expected * 255 + 0.5), atol=1)
    to_fog = [np.abs(c - fog_colour * 255).sum() for c in centres[:3]]
    assert to_fog[0] > to_fog[1] > to_fog[2]
    # beyond fog_end primitives are clipped: the sky (dark here) shows instead
    np.testing.assert_allclose(centres[3], [26, 26, 26], atol=1)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_yaw_and_left_right_convention(backend):
    # x forward, y left, yaw counter-clockwise: an object at +y is on the LEFT half of the image.
    sb = SceneBuilder()
    sb.sphere((5.0, 3.0, 2.0), 1.0, RED)  # bearing atan2(3, 5) = 31 degrees left of +x
    bearing = math.atan2(3.0, 5.0)
    scene = _plain_scene(sb, ambient=1.0)
    renderer = Renderer(16, 32, 90.0, 0.0, backend=backend)

    def red_columns(yaw: float) -> np.ndarray:
        img = renderer.render_scene(scene, np.array([[0.0, 0.0, 2.0, yaw]]))[0].astype(int)
        return np.nonzero(((img[..., 0] > 150) & (img[..., 1] < 80)).any(axis=0))[0]

    left = red_columns(0.0)  # facing +x
    assert left.size and left.max() < 16
    centre = red_columns(bearing)  # turned left (CCW) onto it: straight ahead
    assert centre.size and centre.min() < 16 <= centre.max()
    right = red_columns(2 * bearing)  # turned further left: the sphere is now on the right
    assert right.size and right.min() >= 16


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_disc_on_the_ground_wins_and_is_single_sided(backend):
    sb = SceneBuilder()
    sb.disc(4.0, 0.0, 0.0, 1.5, RED)  # a landing pad lying on the ground
    sb.disc(4.0, 0.0, 6.0, 3.0, (0.1, 0.9, 0.1))  # seen from below: invisible
    scene = _plain_scene(sb, light_dir=(0.0, 0.0, 1.0), ambient=0.5)
    down = Renderer(15, 15, 90.0, -30.0, backend=backend).render_scene(scene, np.array([[0, 0, 2.3, 0.0]]))
    assert (down[0, 7, 7] == [int(c * 255 + 0.5) for c in RED]).all()  # n = +z = light_dir
    up = Renderer(15, 15, 90.0, 60.0, backend=backend).render_scene(scene, np.array([[4.0, 0.0, 2.0, 0.0]]))
    assert not ((up[0, ..., 1] > 150) & (up[0, ..., 0] < 100)).any()


def test_render_scene_matches_render_and_empty_batch(scene):
    renderer = Renderer(H, W, FOV, PITCH)
    batch = SceneBatch.pack([scene])
    np.testing.assert_array_equal(renderer.render_scene(scene, POSES),
                                  renderer.render(batch, np.zeros(len(POSES), int), POSES))
    assert renderer.render(batch, np.zeros(0, int), np.zeros((0, 4))).shape == (0, H, W, 3)


def test_bad_inputs_are_rejected(scene):
    renderer = Renderer(H, W)
    batch = SceneBatch.pack([scene])
    with pytest.raises(ValueError, match=r"poses must have shape \(B, 4\)"):
        renderer.render(batch, np.zeros(2, int), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        renderer.render(batch, np.zeros(1, int), np.array([[0.0, np.nan, 1.0, 0.0]]))
    with pytest.raises(ValueError, match="finite"):
        renderer.render_scene(scene, np.array([[0.0, 0.0, np.inf, 0.0]]))
    with pytest.raises(ValueError, match=r"scene_index must have shape \(B,\)"):
        renderer.render(batch, np.zeros(3, int), np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"in \[0, 0\]"):
        renderer.render(batch, np.array([0, 1]), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="integers"):
        renderer.render(batch, np.array([0.0, 0.0]), np.zeros((2, 4)))
    with pytest.raises(TypeError, match="SceneBatch"):
        renderer.render(scene, np.zeros(1, int), np.zeros((1, 4)))
    with pytest.raises(ValueError, match=r"height=0 must be an integer in \[1, 4096\]"):
        Renderer(0, 16)
    with pytest.raises(ValueError, match=r"fov_deg=180.0 must be in \[1, 179\]"):
        Renderer(16, 16, fov_deg=180.0)
    with pytest.raises(ValueError, match=r"pitch_deg=-95 must be in \[-89, 89\]"):
        Renderer(16, 16, pitch_deg=-95)
    with pytest.raises(ValueError, match="backend='opengl'"):
        Renderer(16, 16, backend="opengl")


_CUDASIM_SCRIPT = """
import pickle, sys
import numpy as np
from sb3_worldvln.envs.render import Renderer
scene, poses, expected = pickle.load(open(sys.argv[1], "rb"))
out = Renderer(12, 16, 90.0, -15.0, backend="cuda").render_scene(scene, poses)
diff = np.abs(out.astype(int) - expected).max()
assert diff <= 1, f"CUDA kernel differs from the CPU kernel by {diff}"
"""


def test_cuda_kernel_matches_cpu_in_the_cuda_simulator(scene, reference, tmp_path):
    # No GPU here: numba's CUDA simulator runs the kernel (with the @njit helpers as plain Python,
    # which the simulator needs) in a subprocess, since both switches are read at numba's import.
    path = tmp_path / "case.pkl"
    with open(path, "wb") as f:
        pickle.dump((scene, POSES[[0, 4]], reference[[0, 4]]), f)
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1", NUMBA_DISABLE_JIT="1")
    result = subprocess.run([sys.executable, "-c", _CUDASIM_SCRIPT, str(path)], env=env, capture_output=True,
                            text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-2000:]


@pytest.mark.skipif(cuda_available(), reason="a CUDA GPU is present")
def test_cuda_backend_without_gpu_is_a_clear_error():
    with pytest.raises(RuntimeError, match="backend='cuda' needs numba.cuda and a CUDA GPU"):
        Renderer(16, 16, backend="cuda")
