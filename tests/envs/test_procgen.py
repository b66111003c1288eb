import itertools

import numpy as np
import pytest

from sb3_worldvln.envs.procgen import (
    INDOOR_CLEARANCE,
    INDOOR_KINDS,
    LANDMARK_CLEARANCE,
    OPEN_AREA_HALF,
    OUTDOOR_KINDS,
    make_indoor_scene,
    make_outdoor_scene,
    occupied,
    open_area,
    sample_free_positions,
)
from sb3_worldvln.envs.scene import COLOURS, PRIM_BOX, PRIM_CYLINDER, PRIM_SPHERE, SceneBuilder

SEEDS = range(40)
MAKERS = {"outdoor": make_outdoor_scene, "indoor": make_indoor_scene}


def scene_arrays(scene) -> list[np.ndarray]:
    arrays = [scene.prim_kind, scene.prim_params, scene.prim_colour, scene.roads, scene.road_colour,
              scene.ground_colour, scene.light_dir, scene.bounds, np.array([scene.ambient])]
    for lm in scene.landmarks:
        arrays += [lm.position, lm.half_extent, np.array(lm.primitives)]
    return arrays


def gap(r1, r2) -> float:
    """Hand-written rectangle distance, independent of procgen.rect_gap."""
    dx = max(abs(r1[0] - r2[0]) - r1[2] - r2[2], 0.0)
    dy = max(abs(r1[1] - r2[1]) - r1[3] - r2[3], 0.0)
    return (dx * dx + dy * dy) ** 0.5


def footprint(lm):
    return (float(lm.position[0]), float(lm.position[1]), float(lm.half_extent[0]), float(lm.half_extent[1]))


def prim_bounds(scene, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned (lo, hi) of primitive i, hand-derived from the parameter table in scene.py."""
    k, q = scene.prim_kind[i], scene.prim_params[i].astype(np.float64)
    if k == PRIM_BOX:
        return q[:3] - q[3:6], q[:3] + q[3:6]
    if k == PRIM_CYLINDER:
        return np.array([q[0] - q[4], q[1] - q[4], q[2]]), np.array([q[0] + q[4], q[1] + q[4], q[3]])
    if k == PRIM_SPHERE:
        return q[:3] - q[3], q[:3] + q[3]
    return np.array([q[0] - q[3], q[1] - q[3], q[2]]), np.array([q[0] + q[3], q[1] + q[3], q[2]])


def prim_size(scene, i: int) -> float:
    """Volume, or area for a flat disc: what makes a part visually dominant."""
    k, q = scene.prim_kind[i], scene.prim_params[i]
    if k == PRIM_BOX:
        return float(8 * q[3] * q[4] * q[5])
    if k == PRIM_CYLINDER:
        return float(np.pi * q[4] ** 2 * (q[3] - q[2]))
    if k == PRIM_SPHERE:
        return float(4 / 3 * np.pi * q[3] ** 3)
    return float(np.pi * q[3] ** 2)


@pytest.mark.parametrize("kind", MAKERS)
def test_same_seed_is_bit_identical_and_seeds_differ(kind):
    make = MAKERS[kind]
    a, b = make(123), make(123)
    for x, y in zip(scene_arrays(a), scene_arrays(b), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()
    assert [(lm.kind, lm.colour) for lm in a.landmarks] == [(lm.kind, lm.colour) for lm in b.landmarks]
    layouts = {make(s).prim_params.tobytes() for s in range(6)}
    assert len(layouts) == 6


def test_generation_leaves_the_global_rng_alone():
    before = np.random.get_state()[1].copy()  # noqa: NPY002 -- the legacy global state is what we check
    make_outdoor_scene(5)
    make_indoor_scene(5)
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # noqa: NPY002


@pytest.mark.parametrize("kind", MAKERS)
def test_colour_kind_pairs_unique_and_valid(kind):
    kinds = OUTDOOR_KINDS if kind == "outdoor" else INDOOR_KINDS
    for seed in SEEDS:
        scene = MAKERS[kind](seed)
        pairs = [(lm.colour, lm.kind) for lm in scene.landmarks]
        assert len(pairs) == len(set(pairs)), (seed, pairs)
        for lm in scene.landmarks:
            assert lm.kind in kinds and lm.colour in COLOURS
            assert lm.primitives, lm.name


@pytest.mark.parametrize("kind", MAKERS)
def test_landmark_box_contains_its_primitives_and_dominant_part_has_its_colour(kind):
    for seed in range(15):
        scene = MAKERS[kind](seed)
        for lm in scene.landmarks:
            lo = np.array([*(lm.position[:2] - lm.half_extent[:2]), lm.position[2]])
            hi = np.array([*(lm.position[:2] + lm.half_extent[:2]), lm.position[2] + 2 * lm.half_extent[2]])
            for i in lm.primitives:
                p_lo, p_hi = prim_bounds(scene, i)
                assert np.all(p_lo >= lo - 1e-4) and np.all(p_hi <= hi + 1e-4), (seed, lm.name, i)
            biggest = max(lm.primitives, key=lambda i: prim_size(scene, i))
            np.testing.assert_allclose(scene.prim_colour[biggest], COLOURS[lm.colour], atol=1e-6)


def test_outdoor_counts_and_open_area():
    for seed in SEEDS:
        scene = make_outdoor_scene(seed)
        assert 30 <= scene.num_primitives <= 80, (seed, scene.num_primitives)
        small = [lm for lm in scene.landmarks if lm.kind != "building"]
        buildings = [lm for lm in scene.landmarks if lm.kind == "building"]
        assert 10 <= len(small) <= 20, (seed, len(small))
        assert {lm.kind for lm in small} == set(OUTDOOR_KINDS) - {"building"}
        assert 4 <= len(buildings) <= 8
        for lm in small:  # footprints lie inside the open area
            x, y, hx, hy = footprint(lm)
            assert abs(x) + hx <= OPEN_AREA_HALF and abs(y) + hy <= OPEN_AREA_HALF, (seed, lm.name)
        for a, b in itertools.combinations(small, 2):
            assert gap(footprint(a), footprint(b)) >= LANDMARK_CLEARANCE - 1e-6, (seed, a.name, b.name)
        for lm in buildings:
            assert 6.0 - 1e-4 <= lm.height <= 25.0 + 1e-4


def test_open_area_has_no_buildings():
    for seed in SEEDS:
        scene = make_outdoor_scene(seed)
        small_prims = {i for lm in scene.landmarks if lm.kind != "building" for i in lm.primitives}
        for i in range(scene.num_primitives):
            lo, hi = prim_bounds(scene, i)
            inside = hi[0] > -OPEN_AREA_HALF and lo[0] < OPEN_AREA_HALF and hi[1] > -OPEN_AREA_HALF \
                and lo[1] < OPEN_AREA_HALF
            if inside:
                assert i in small_prims, (seed, i)
                assert hi[2] < 7.0, (seed, i)  # nothing building-tall in the open area
    np.testing.assert_array_equal(open_area(make_outdoor_scene(0)), [-20, 20, -20, 20])


def test_only_cars_stand_on_the_crossing_roads():
    for seed in SEEDS:
        scene = make_outdoor_scene(seed)
        cross = [r for r in scene.roads if r[0] > -OPEN_AREA_HALF or r[1] > -OPEN_AREA_HALF]
        cross = [r for r in cross if min(r[2] - r[0], r[3] - r[1]) < 8.0 and abs(r[0] + r[2]) < 1e-3
                 and abs(r[1] + r[3]) < 1e-3]  # centred on the origin: the crossing roads
        for lm in scene.landmarks:
            if lm.kind in ("building", "car"):
                continue
            x, y, hx, hy = footprint(lm)
            for x0, y0, x1, y1 in cross:
                overlap = x + hx > x0 and x - hx < x1 and y + hy > y0 and y - hy < y1
                assert not overlap, (seed, lm.name)


def test_landmark_name():
    scene = make_outdoor_scene(3)
    for lm in scene.landmarks:
        assert lm.name == f"the {lm.colour} {lm.kind}"
    names = {lm.name for seed in SEEDS for lm in make_outdoor_scene(seed).landmarks}
    assert "the red car" in names and "the green tree" in names and "the white landing pad" in names


def test_indoor_walls_enclose_bounds_and_ceiling_covers_them():
    for seed in SEEDS:
        scene = make_indoor_scene(seed)
        assert scene.indoor and scene.ceiling is not None and 2.8 <= scene.ceiling <= 3.5
        x0, x1, y0, y1 = (float(v) for v in scene.bounds)
        assert 8.0 <= x1 - x0 <= 14.0 and 6.0 <= y1 - y0 <= 10.0
        # The perimeter just outside the interior, every 5 cm.
        t = np.arange(0.0, 1.0, 0.005)
        ring = np.concatenate([
            np.stack([x0 + (x1 - x0) * t, np.full_like(t, y0 - 0.05)], 1),
            np.stack([x0 + (x1 - x0) * t, np.full_like(t, y1 + 0.05)], 1),
            np.stack([np.full_like(t, x0 - 0.05), y0 + (y1 - y0) * t], 1),
            np.stack([np.full_like(t, x1 + 0.05), y0 + (y1 - y0) * t], 1),
        ])
        high = occupied(scene, np.column_stack([ring, np.full(len(ring), scene.ceiling - 0.3)]))
        assert high.all(), seed  # above any doorway the walls are closed
        low = occupied(scene, np.column_stack([ring, np.full(len(ring), 1.0)]))
        step = (x1 - x0) * 0.005, (y1 - y0) * 0.005
        assert (~low).sum() * min(step) <= 2.05 + 2 * max(step), seed  # at most one opening <= 2 m wide
        grid = np.stack(np.meshgrid(np.linspace(x0, x1, 9), np.linspace(y0, y1, 7)), -1).reshape(-1, 2)
        assert occupied(scene, np.column_stack([grid, np.full(len(grid), scene.ceiling + 0.05)])).all()
        # Indoors the fog never shows inside the room.
        assert scene.fog_start >= np.hypot(x1 - x0, y1 - y0)


def test_indoor_middle_is_free_and_furniture_keeps_apart():
    for seed in SEEDS:
        scene = make_indoor_scene(seed)
        g = np.linspace(-1.0, 1.0, 9)
        zs = np.linspace(0.05, scene.ceiling - 0.05, 12)
        pts = np.stack(np.meshgrid(g, g, zs), -1).reshape(-1, 3)
        assert not occupied(scene, pts).any(), seed
        x0, x1, y0, y1 = scene.bounds
        for lm in scene.landmarks:
            x, y, hx, hy = footprint(lm)
            assert x - hx >= x0 - 1e-4 and x + hx <= x1 + 1e-4 and y - hy >= y0 - 1e-4 and y + hy <= y1 + 1e-4
        for a, b in itertools.combinations(scene.landmarks, 2):
            assert gap(footprint(a), footprint(b)) >= INDOOR_CLEARANCE - 1e-6, (seed, a.name, b.name)
        assert {"door", "stairs", "sofa", "table", "cabinet", "chair"} <= {lm.kind for lm in scene.landmarks}
        assert scene.num_primitives <= 80


def hand_scene():
    b = SceneBuilder()
    b.box((0.0, 0.0, 1.0), (1.0, 2.0, 1.0), (1, 0, 0))
    b.cylinder(10.0, 0.0, 0.5, 3.0, 1.0, (0, 1, 0))
    b.sphere((20.0, 0.0, 5.0), 2.0, (0, 0, 1))
    b.disc(30.0, 0.0, 0.0, 1.5, (1, 1, 1))
    return b.build(ground_colour=(0.5, 0.5, 0.5), roads=np.zeros((0, 4)), road_colour=(0.2, 0.2, 0.2))


def test_occupied_hand_built_primitives():
    scene = hand_scene()
    pts = np.array([
        [0.9, 1.9, 1.9],  # box: inside near a corner
        [1.1, 0.0, 1.0],  # box: just outside in x
        [0.0, 0.0, 2.05],  # box: just above
        [10.7, 0.0, 2.9],  # cylinder: inside (r = 0.7)
        [10.8, 0.8, 2.0],  # cylinder: outside (r = 1.13)
        [10.0, 0.0, 0.4],  # cylinder: below its bottom
        [21.9, 0.0, 5.0],  # sphere: inside
        [21.5, 1.5, 5.0],  # sphere: outside (r = 2.12)
        [30.0, 1.4, 0.0],  # disc: on it
        [30.0, 0.0, 0.3],  # disc: above it
        [5.0, 0.0, 1.0],  # nothing
    ])
    np.testing.assert_array_equal(occupied(scene, pts),
                                  [True, False, False, True, False, False, True, False, True, False, False])
    # With a 0.5 m margin the near misses count as occupied, the far ones still do not.
    np.testing.assert_array_equal(occupied(scene, pts, margin=0.5),
                                  [True, True, True, True, True, True, True, True, True, True, False])
    assert occupied(scene, np.zeros((0, 3))).shape == (0,)
    with pytest.raises(ValueError, match="margin"):
        occupied(scene, pts, margin=-1.0)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        occupied(scene, pts[:, :2])


def test_occupied_chunks_agree():
    scene = make_outdoor_scene(0)
    pts = np.random.default_rng(0).uniform([-30, -30, 0], [30, 30, 8], size=(3000, 3))
    np.testing.assert_array_equal(occupied(scene, pts, 0.3), occupied(scene, pts, 0.3, chunk=7))


@pytest.mark.parametrize("kind", MAKERS)
def test_sample_free_positions(kind):
    scene = MAKERS[kind](4)
    z_range = (1.0, 2.0) if kind == "indoor" else (1.0, 10.0)
    pts = sample_free_positions(scene, np.random.default_rng(7), 200, z_range, margin=0.8)
    assert pts.shape == (200, 3)
    assert not occupied(scene, pts, margin=0.8).any()
    x0, x1, y0, y1 = scene.bounds
    assert (pts[:, 0] >= x0).all() and (pts[:, 0] <= x1).all() and (pts[:, 1] >= y0).all()
    assert (pts[:, 1] <= y1).all() and (pts[:, 2] >= 1.0).all() and (pts[:, 2] <= z_range[1]).all()
    again = sample_free_positions(scene, np.random.default_rng(7), 200, z_range, margin=0.8)
    assert again.tobytes() == pts.tobytes()
    region = (-2.0, 2.0, -1.0, 1.0)
    sub = sample_free_positions(scene, np.random.default_rng(1), 10, z_range, region=region)
    assert (np.abs(sub[:, 0]) <= 2.0).all() and (np.abs(sub[:, 1]) <= 1.0).all()


def test_sample_free_positions_errors():
    scene = hand_scene()
    with pytest.raises(RuntimeError, match="found only 0 of 5"):  # the region lies inside the box
        sample_free_positions(scene, np.random.default_rng(0), 5, (0.5, 1.5), region=(-0.5, 0.5, -1, 1),
                              margin=0.1, max_candidates=1000)
    with pytest.raises(ValueError, match="z_range"):
        sample_free_positions(scene, np.random.default_rng(0), 5, (2.0, 1.0))
    with pytest.raises(ValueError, match="region"):
        sample_free_positions(scene, np.random.default_rng(0), 5, (1.0, 2.0), region=(1, 0, 0, 1))
