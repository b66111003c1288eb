"""Procedural scenes from a seed, and the free-space queries the task suites place poses with.

Two generators, both pure functions of an integer seed (``np.random.default_rng(seed)`` only, so the
same seed gives bit-identical arrays):

* :func:`make_outdoor_scene`: city blocks. A paved open area ``|x|, |y| <= OPEN_AREA_HALF`` around
  the origin, kept free of buildings, is where episodes happen; it may be crossed by one or two roads
  through the origin. A ring road (``|x|`` or ``|y|`` in ``[20, 28]`` m) surrounds it and buildings
  stand in the blocks beyond, front faces from about 29 m out. Inside the open area stand the small
  nameable objects: cars (on the crossing roads when there are any), trees, people, sunshades and
  landing pads, with at least ``LANDMARK_CLEARANCE`` metres between any two footprints.
* :func:`make_indoor_scene`: one main room (8-14 m by 6-10 m, ceiling 2.8-3.5 m) centred on the
  origin, furniture against the walls and a free middle, sometimes an adjoining room seen through an
  opening. ``Scene.bounds`` is the main room's interior.

Every nameable object is a :class:`~sb3_worldvln.envs.scene.Landmark` whose colour, a key of
:data:`~sb3_worldvln.envs.scene.COLOURS`, is that of its dominant part; within a scene each
(colour, kind) pair occurs at most once, so "the red car" is unambiguous. Parts that carry no name
(car cabins, trunks, heads, poles, headboards, unnamed buildings) use neutral colours outside the
named palette.
"""

from __future__ import annotations

import math

import numpy as np

from sb3_worldvln.envs.scene import (
    COLOURS,
    PRIM_BOX,
    PRIM_CYLINDER,
    PRIM_DISC,
    PRIM_SPHERE,
    Scene,
    SceneBuilder,
)

OUTDOOR_KINDS = ("building", "car", "tree", "person", "sunshade", "landing pad")
INDOOR_KINDS = ("table", "sofa", "bed", "cabinet", "chair", "stairs", "door")

OPEN_AREA_HALF = 20.0  # metres: the open area |x|, |y| <= this is free of buildings
LANDMARK_CLEARANCE = 2.5  # metres: least horizontal gap between two open-area landmark footprints
OUTDOOR_BOUNDS_HALF = 28.0  # metres: outdoor flyable bounds, the open area plus the ring road
RING_ROAD = (20.0, 28.0)  # metres: |x| or |y| band of the road around the open area
CROSS_ROAD_HALF_WIDTH = 3.5  # metres: half width of the roads crossing the open area
BUILDING_FRONT = 29.0  # metres: buildings start this far from the origin (beyond the ring road)
INDOOR_CLEARANCE = 0.5  # metres: least horizontal gap between two pieces of furniture

# Neutral colours for parts that carry no name; all far from every COLOURS entry.
_CAR_GLASS = (0.30, 0.36, 0.42)
_TRUNK = (0.40, 0.27, 0.16)
_POLE = (0.55, 0.55, 0.55)
_SKIN = ((0.87, 0.72, 0.60), (0.66, 0.48, 0.36), (0.42, 0.30, 0.22))
_PLAIN_BUILDING = ((0.50, 0.50, 0.52), (0.60, 0.58, 0.55), (0.44, 0.46, 0.50), (0.56, 0.52, 0.47))
_WALLS = ((0.80, 0.76, 0.68), (0.70, 0.73, 0.70), (0.78, 0.71, 0.64), (0.70, 0.72, 0.78))
_FLOORS = ((0.55, 0.40, 0.27), (0.45, 0.33, 0.24), (0.60, 0.58, 0.55))
_RUGS = ((0.30, 0.38, 0.42), (0.42, 0.36, 0.30), (0.36, 0.32, 0.40))
_CEILING = (0.88, 0.87, 0.84)
_WOOD = (0.38, 0.27, 0.18)

# Which named colours each kind may take (trees are not blue, white or black).
_PALETTE = {kind: tuple(COLOURS) for kind in OUTDOOR_KINDS + INDOOR_KINDS}
_PALETTE["tree"] = ("green", "yellow", "orange", "red", "purple")


class _Footprints:
    """Axis-aligned footprint rectangles placed so far, for clearance checks.

    A rectangle is (centre x, centre y, half x, half y), metres.
    """

    def __init__(self) -> None:
        self.rects = np.zeros((0, 4), np.float64)

    def fits(self, rect: tuple[float, float, float, float], clearance: float) -> bool:
        return bool(np.all(rect_gap(np.asarray(rect, np.float64), self.rects) >= clearance))

    def add(self, rect: tuple[float, float, float, float]) -> None:
        self.rects = np.vstack([self.rects, np.asarray(rect, np.float64)[None]])


def rect_gap(rect: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Horizontal distance between one footprint rectangle and each of several (0 where they overlap).

    :param rect: (4,) centre x, centre y, half x, half y, metres.
    :param rects: (M, 4) likewise.
    :return: (M,) float64 metres.
    """
    rects = np.asarray(rects, np.float64).reshape(-1, 4)
    gap = np.maximum(np.abs(rects[:, :2] - rect[:2]) - (rects[:, 2:] + rect[2:]), 0.0)
    return np.hypot(gap[:, 0], gap[:, 1])


def _choose_colours(rng: np.random.Generator, kind: str, n: int) -> list[str]:
    palette = _PALETTE[kind]
    return [palette[i] for i in rng.choice(len(palette), size=n, replace=False)]


# ---------------------------------------------------------------------------------------------
# Outdoor.


def make_outdoor_scene(seed: int) -> Scene:
    """City blocks around an open area at the origin.

    The open area (``|x|, |y| <= OPEN_AREA_HALF``) holds 11-16 landmarks (cars, trees, people,
    sunshades, landing pads, at least one of each) and no buildings; 12-16 buildings, 4-7 of them
    named landmarks, line the blocks beyond the ring road. 30-60 primitives in all (mean about 43).

    Typical sizes (metres): cars 3.8-4.8 x 1.7-2.0, 1.3-1.65 tall, in a lane (1.75 m off the centre
    line) of a crossing road and aligned with it, or anywhere when no road crosses the open area;
    trees 4.3-6.6 tall with crowns of radius 1.4-2.2 from about 1.3-2.5 m up; people 1.8-2.1 tall,
    radius 0.3-0.38; sunshades 2.2-2.7 tall, canopy radius 1.3-2.0; landing pads flat discs of
    radius 1.5-2.2; buildings 8-16 wide and deep, 6-25 tall.

    :param seed: any integer; the same seed gives the same scene, bit for bit.
    :return: the scene; ``bounds`` is ``+-OUTDOOR_BOUNDS_HALF`` in x and y.
    """
    rng = np.random.default_rng(seed)
    b = SceneBuilder()
    layout = ("crossing", "x_avenue", "y_avenue", "plaza")[rng.choice(4, p=[0.4, 0.2, 0.2, 0.2])]
    road_along_x = layout in ("crossing", "x_avenue")  # band |y| <= half width, running along x
    road_along_y = layout in ("crossing", "y_avenue")
    roads = _outdoor_roads(road_along_x, road_along_y)
    _add_buildings(b, rng, road_along_x, road_along_y)
    _add_open_area_objects(b, rng, road_along_x, road_along_y)

    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    elevation = math.radians(rng.uniform(40.0, 70.0))
    light = (math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
             math.sin(elevation))
    pavement = np.array([0.58, 0.57, 0.54]) + rng.uniform(-0.04, 0.04)
    return b.build(
        ground_colour=pavement,
        roads=roads,
        road_colour=(0.24, 0.24, 0.26),
        ground_tile=2.0,
        ground_contrast=0.08,
        fog_start=30.0,
        fog_end=110.0,
        light_dir=light,
        ambient=float(rng.uniform(0.35, 0.45)),
        bounds=(-OUTDOOR_BOUNDS_HALF, OUTDOOR_BOUNDS_HALF, -OUTDOOR_BOUNDS_HALF, OUTDOOR_BOUNDS_HALF),
    )


def _outdoor_roads(road_along_x: bool, road_along_y: bool) -> np.ndarray:
    """(M, 4) road rectangles (x0, y0, x1, y1); long enough to vanish into the fog."""
    far = 120.0
    lo, hi = RING_ROAD
    roads = []
    for s in (-1.0, 1.0):
        a, c = sorted((s * lo, s * hi))
        roads.append((a, -far, c, far))  # ring road parts running along y
        roads.append((-far, a, far, c))  # ring road parts running along x
    w = CROSS_ROAD_HALF_WIDTH
    if road_along_x:
        roads.append((-far, -w, far, w))
    if road_along_y:
        roads.append((-w, -far, w, far))
    return np.array(roads, np.float32)


def _frontage_lots(rng: np.random.Generator, lo: float, hi: float) -> list[tuple[float, float]]:
    """Split a street frontage [lo, hi] into building lots: (centre, half width) along it."""
    lots = []
    cursor = lo + rng.uniform(0.0, 2.0)
    while hi - cursor >= 7.0:
        width = min(rng.uniform(8.0, 16.0), hi - cursor)
        lots.append((cursor + 0.5 * width, 0.5 * width))
        cursor += width + rng.uniform(2.0, 4.0)
    return lots


def _add_buildings(b: SceneBuilder, rng: np.random.Generator, road_along_x: bool, road_along_y: bool) -> None:
    """Buildings along the four sides of the open area and at its four corners."""
    edge = OPEN_AREA_HALF - 0.5
    gap = CROSS_ROAD_HALF_WIDTH + 1.0
    footprints = []  # (x, y, half x, half y)
    # Sides: (normal axis, sign); the crossing road that runs along the normal axis cuts the frontage.
    for axis, sign in ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)):
        cut = road_along_x if axis == 0 else road_along_y
        spans = [(-edge, -gap), (gap, edge)] if cut else [(-edge, edge)]
        for lo, hi in spans:
            for centre, half_width in _frontage_lots(rng, lo, hi):
                half_depth = 0.5 * rng.uniform(8.0, 16.0)
                normal = sign * (BUILDING_FRONT + rng.uniform(0.0, 1.5) + half_depth)
                if axis == 0:
                    footprints.append((normal, centre, half_depth, half_width))
                else:
                    footprints.append((centre, normal, half_width, half_depth))
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            hx, hy = rng.uniform(4.0, 7.0, size=2)
            x = sx * (BUILDING_FRONT + rng.uniform(0.0, 1.5) + hx)
            y = sy * (BUILDING_FRONT + rng.uniform(0.0, 1.5) + hy)
            footprints.append((x, y, hx, hy))

    n_named = int(rng.integers(4, 8))
    named = rng.choice(len(footprints), size=n_named, replace=False)
    colours = dict(zip(named.tolist(), _choose_colours(rng, "building", n_named)))
    for i, (x, y, hx, hy) in enumerate(footprints):
        height = rng.uniform(6.0, 25.0)
        stacked = height >= 12.0 and rng.random() < 0.35
        colour_name = colours.get(i)
        plain = _PLAIN_BUILDING[int(rng.integers(len(_PLAIN_BUILDING)))]
        rgb = COLOURS[colour_name] if colour_name else plain
        if stacked:
            base = height * rng.uniform(0.55, 0.7)
            inset = rng.uniform(1.0, 2.5)
            prims = [
                b.box((x, y, 0.5 * base), (hx, hy, 0.5 * base), rgb),
                b.box((x, y, 0.5 * (base + height)), (hx - inset, hy - inset, 0.5 * (height - base)), rgb),
            ]
        else:
            prims = [b.box((x, y, 0.5 * height), (hx, hy, 0.5 * height), rgb)]
        if colour_name:
            b.landmark("building", colour_name, (x, y, 0.0), (hx, hy, 0.5 * height), prims)


def _object_counts(rng: np.random.Generator) -> dict[str, int]:
    """How many of each open-area kind: at least one each, 11-16 in all."""
    caps = {"car": 4, "tree": 4, "person": 4, "sunshade": 3, "landing pad": 3}
    counts = dict.fromkeys(caps, 1)
    total = int(rng.integers(11, 17))
    while sum(counts.values()) < total:
        open_kinds = [k for k in caps if counts[k] < caps[k]]
        counts[open_kinds[int(rng.integers(len(open_kinds)))]] += 1
    return counts


def _add_open_area_objects(
    b: SceneBuilder, rng: np.random.Generator, road_along_x: bool, road_along_y: bool
) -> None:
    """Cars, trees, people, sunshades and landing pads, each with a unique colour of its kind.

    An object that finds no free site in 200 tries is left out (rare: the counts leave room).
    """
    placed = _Footprints()
    w = CROSS_ROAD_HALF_WIDTH
    road_rects = []
    if road_along_x:
        road_rects.append((0.0, 0.0, OPEN_AREA_HALF, w))
    if road_along_y:
        road_rects.append((0.0, 0.0, w, OPEN_AREA_HALF))
    road_rects = np.array(road_rects, np.float64).reshape(-1, 4)
    limit = OPEN_AREA_HALF - 1.0  # footprints stay this far inside the open area's edge

    counts = _object_counts(rng)
    # Big footprints first, so the small ones fill the gaps.
    for kind in ("sunshade", "tree", "landing pad", "car", "person"):
        for colour in _choose_colours(rng, kind, counts[kind]):
            dims = _sample_dims(rng, kind)
            for _ in range(200):
                rect, along_x = _sample_site(rng, kind, dims, road_along_x, road_along_y, limit)
                on_road = bool(np.any(rect_gap(np.asarray(rect), road_rects) < 0.5))
                if kind != "car" and on_road:
                    continue
                if placed.fits(rect, LANDMARK_CLEARANCE):
                    placed.add(rect)
                    _build_object(b, kind, colour, rect, along_x, dims)
                    break


def _sample_dims(rng: np.random.Generator, kind: str) -> dict[str, float]:
    """Sizes of one object, metres. ``half_x``/``half_y`` are the footprint before any rotation."""
    if kind == "car":
        length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 2.0)
        return {"half_x": 0.5 * length, "half_y": 0.5 * width, "body": rng.uniform(0.8, 1.0),
                "cabin": rng.uniform(0.5, 0.65), "cabin_frac": rng.uniform(0.5, 0.6)}
    if kind == "tree":
        crown = rng.uniform(1.4, 2.2)
        return {"half_x": crown, "half_y": crown, "crown": crown, "trunk": rng.uniform(1.8, 2.8),
                "trunk_r": rng.uniform(0.18, 0.3)}
    if kind == "person":
        # A little larger than life so a person stays a few pixels wide at 64 x 64 from 10 m.
        r = rng.uniform(0.3, 0.38)
        return {"half_x": r, "half_y": r, "body": rng.uniform(1.4, 1.6), "head": rng.uniform(0.22, 0.26),
                "skin": float(rng.integers(len(_SKIN)))}
    if kind == "sunshade":
        r = rng.uniform(1.3, 2.0)
        return {"half_x": r, "half_y": r, "height": rng.uniform(2.2, 2.7)}
    r = rng.uniform(1.5, 2.2)  # landing pad
    return {"half_x": r, "half_y": r}


def _sample_site(
    rng: np.random.Generator, kind: str, dims: dict[str, float], road_along_x: bool, road_along_y: bool,
    limit: float,
) -> tuple[tuple[float, float, float, float], bool]:
    """A candidate footprint (x, y, half x, half y) and whether a car's long side runs along x."""
    along_x = bool(rng.random() < 0.5)
    lane = 0.5 * CROSS_ROAD_HALF_WIDTH
    if kind == "car" and (road_along_x or road_along_y):
        # Drive in a lane of one of the crossing roads, aligned with it.
        along_x = road_along_x if not (road_along_x and road_along_y) else along_x
        hx, hy = (dims["half_x"], dims["half_y"]) if along_x else (dims["half_y"], dims["half_x"])
        offset = lane * (1.0 if rng.random() < 0.5 else -1.0)
        run = rng.uniform(-limit + dims["half_x"], limit - dims["half_x"])
        x, y = (run, offset) if along_x else (offset, run)
        return (x, y, hx, hy), along_x
    hx, hy = (dims["half_x"], dims["half_y"]) if along_x else (dims["half_y"], dims["half_x"])
    x = rng.uniform(-limit + hx, limit - hx)
    y = rng.uniform(-limit + hy, limit - hy)
    return (x, y, hx, hy), along_x


def _build_object(
    b: SceneBuilder, kind: str, colour: str, rect: tuple[float, float, float, float], along_x: bool,
    dims: dict[str, float],
) -> None:
    x, y, hx, hy = rect
    rgb = COLOURS[colour]
    if kind == "car":
        body, cabin = dims["body"], dims["cabin"]
        prims = [b.box((x, y, 0.5 * body), (hx, hy, 0.5 * body), rgb)]
        # The cabin sits a little towards the rear, narrower than the body.
        shift = -0.15 * dims["half_x"]
        cx, cy = (x + shift, y) if along_x else (x, y + shift)
        chx = hx * dims["cabin_frac"] if along_x else hx - 0.08
        chy = hy - 0.08 if along_x else hy * dims["cabin_frac"]
        prims.append(b.box((cx, cy, body + 0.5 * cabin), (chx, chy, 0.5 * cabin), _CAR_GLASS))
        top = body + cabin
    elif kind == "tree":
        crown, trunk = dims["crown"], dims["trunk"]
        centre = trunk + 0.75 * crown
        prims = [b.cylinder(x, y, 0.0, trunk + 0.5 * crown, dims["trunk_r"], _TRUNK),
                 b.sphere((x, y, centre), crown, rgb)]
        top = centre + crown
    elif kind == "person":
        body, head = dims["body"], dims["head"]
        prims = [b.cylinder(x, y, 0.0, body, hx, rgb),
                 b.sphere((x, y, body + 0.9 * head), head, _SKIN[int(dims["skin"])])]
        top = body + 1.9 * head
    elif kind == "sunshade":
        top = dims["height"]
        prims = [b.cylinder(x, y, 0.0, top - 0.25, 0.06, _POLE),
                 b.cylinder(x, y, top - 0.25, top, hx, rgb)]
    else:  # landing pad: the renderer lifts discs slightly, so the pad at z = 0 is drawn over the ground
        marker = COLOURS["black"] if colour in ("white", "yellow") else COLOURS["white"]
        prims = [b.disc(x, y, 0.0, hx, rgb), b.disc(x, y, 0.005, 0.35 * hx, marker)]
        top = 0.04
    b.landmark(kind, colour, (x, y, 0.0), (hx, hy, 0.5 * top), prims)


# ---------------------------------------------------------------------------------------------
# Indoor.

_WALL_T = 0.2  # metres: wall thickness


class _Room:
    """The main room's interior ``[-a, a] x [-b, b]`` and the local frame of each wall.

    A wall's local frame: ``u`` along the wall (the world axis it runs along), ``v`` distance from its
    inner face into the room.
    """

    WALLS = ("east", "west", "north", "south")

    def __init__(self, a: float, b: float) -> None:
        self.a, self.b = a, b

    def half_length(self, wall: str) -> float:
        return self.b if wall in ("east", "west") else self.a

    def to_world(
        self, wall: str, u: float, v: float, hu: float, hv: float
    ) -> tuple[float, float, float, float]:
        """(u, v) centre and half sizes in the wall frame -> world footprint (x, y, half x, half y)."""
        if wall == "east":
            return self.a - v, u, hv, hu
        if wall == "west":
            return -self.a + v, u, hv, hu
        if wall == "north":
            return u, self.b - v, hu, hv
        return u, -self.b + v, hu, hv


def make_indoor_scene(seed: int) -> Scene:
    """A furnished room centred on the origin.

    Main room 8-14 m (x) by 6-10 m (y) with a ceiling at 2.8-3.5 m; with probability 0.6 an opening
    in one wall shows an adjoining room (furnished with unnamed pieces, outside ``bounds``). Landmarks:
    1-2 doors, one staircase, tables, a sofa, maybe a bed, cabinets, chairs (6-12 in all), all against
    the walls so the middle of the room (at least ``2 x 2`` m, usually much more) is free to fly in.
    Walls are 0.2 m boxes just outside ``bounds``; the opening is 1.4-2.0 m wide and 2.2 m high.

    Typical sizes (metres): doors 0.9-1.0 wide, 2.0-2.1 tall, 0.06 thick on a wall, with 1 m of
    floor kept clear in front; stairs 6-9 steps of 0.3 x 0.9-1.1, rising to 1.0-1.7 along a wall;
    beds 1.4-1.8 x 2.1, 0.5 high (1.0 headboard); sofas 1.8-2.4 x 0.9, 0.9 high; tables 1.2-1.8 x
    0.7-0.9, 0.76 high, up to 0.6 off the wall; cabinets 0.8-1.6 x 0.4-0.6, 0.9-2.0 tall; chairs
    0.46 square, 0.95 high.

    :param seed: any integer; the same seed gives the same scene, bit for bit.
    :return: the scene, ``indoor=True``, ``bounds`` the main room's interior, ``ceiling`` its height.
    """
    rng = np.random.default_rng(seed)
    room = _Room(0.5 * rng.uniform(8.0, 14.0), 0.5 * rng.uniform(6.0, 10.0))
    height = rng.uniform(2.8, 3.5)
    b = SceneBuilder()
    wall_rgb = _WALLS[int(rng.integers(len(_WALLS)))]
    placed = _Footprints()

    opening_wall = room.WALLS[int(rng.integers(4))] if rng.random() < 0.6 else None
    opening = None
    if opening_wall is not None:
        width = rng.uniform(1.4, 2.0)
        span = room.half_length(opening_wall) - 0.5 * width - 0.6
        opening = (opening_wall, rng.uniform(-span, span), width, 2.2)
        # Keep the doorway and the floor in front of it clear.
        placed.add(room.to_world(opening_wall, opening[1], 0.6, 0.5 * width + 0.3, 0.6))
    _add_room_shell(b, room, height, wall_rgb, opening, rng)

    free_zone = (0.0, 0.0, max(room.a - 2.4, 1.2), max(room.b - 2.4, 1.0))
    placed.add(free_zone)
    counts = {"door": int(rng.integers(1, 3)), "stairs": 1, "table": int(rng.integers(1, 3)), "sofa": 1,
              "bed": int(rng.random() < 0.5), "cabinet": int(rng.integers(1, 3)),
              "chair": int(rng.integers(1, 4))}
    for kind in ("door", "stairs", "bed", "sofa", "table", "cabinet", "chair"):
        for colour in _choose_colours(rng, kind, counts[kind]):
            _place_furniture(b, rng, room, placed, kind, colour, height, opening)

    ground = _FLOORS[int(rng.integers(len(_FLOORS)))]
    rug_half = (rng.uniform(0.4, 0.8) * free_zone[2], rng.uniform(0.4, 0.8) * free_zone[3])
    warm = (0.86, 0.80, 0.70)
    return b.build(
        ground_colour=ground,
        roads=np.array([[-rug_half[0], -rug_half[1], rug_half[0], rug_half[1]]], np.float32),
        road_colour=_RUGS[int(rng.integers(len(_RUGS)))],
        ground_tile=1.0,
        ground_contrast=0.06,
        sky_horizon=warm,
        sky_zenith=warm,
        fog_colour=warm,
        fog_start=40.0,
        fog_end=90.0,
        light_dir=(0.35, 0.25, 0.9),
        ambient=0.55,
        bounds=(-room.a, room.a, -room.b, room.b),
        ceiling=float(height),
        indoor=True,
    )


def _add_room_shell(
    b: SceneBuilder, room: _Room, height: float, wall_rgb, opening, rng: np.random.Generator
) -> None:
    """Walls, ceiling and, if ``opening`` = (wall, centre along it, width, height), the adjoining room."""
    a, bb, t = room.a, room.b, _WALL_T
    h = 0.5 * height
    walls = {  # centre x, y, half x, half y; corners are covered by the north/south walls
        "east": (a + 0.5 * t, 0.0, 0.5 * t, bb),
        "west": (-a - 0.5 * t, 0.0, 0.5 * t, bb),
        "north": (0.0, bb + 0.5 * t, a + t, 0.5 * t),
        "south": (0.0, -bb - 0.5 * t, a + t, 0.5 * t),
    }
    extent = [-a - t, a + t, -bb - t, bb + t]  # ceiling footprint, grows with the adjoining room
    for name, (x, y, hx, hy) in walls.items():
        if opening is None or opening[0] != name:
            b.box((x, y, h), (hx, hy, h), wall_rgb)
            continue
        _, centre, width, door_h = opening
        along_x = name in ("north", "south")
        lo, hi = (x - hx, x + hx) if along_x else (y - hy, y + hy)
        pieces = [(lo, centre - 0.5 * width), (centre + 0.5 * width, hi)]
        for p0, p1 in pieces:
            c, half = 0.5 * (p0 + p1), 0.5 * (p1 - p0)
            b.box((c, y, h) if along_x else (x, c, h), (half, hy, h) if along_x else (hx, half, h), wall_rgb)
        lintel_h = 0.5 * (height - door_h)
        lintel_c = (centre, y, door_h + lintel_h) if along_x else (x, centre, door_h + lintel_h)
        b.box(lintel_c, (0.5 * width, hy, lintel_h) if along_x else (hx, 0.5 * width, lintel_h), wall_rgb)

        # The adjoining room: same span as this wall, ``depth`` deep, its own three walls.
        depth = rng.uniform(3.5, 5.0)
        sign = 1.0 if name in ("east", "north") else -1.0
        inner = (a if not along_x else bb) + t  # outer face of the shared wall
        far = inner + depth + 0.5 * t
        mid = inner + 0.5 * depth
        span = (a if along_x else bb) + t
        if along_x:
            b.box((0.0, sign * far, h), (span, 0.5 * t, h), wall_rgb)
            for s in (-1.0, 1.0):
                b.box((s * (span - 0.5 * t), sign * mid, h), (0.5 * t, 0.5 * depth, h), wall_rgb)
            extent[3 if sign > 0 else 2] = sign * (far + 0.5 * t)
            # Unnamed furniture against the far wall, seen through the opening.
            b.box((centre, sign * (far - 0.5 * t - 0.35), 0.9), (0.7, 0.35, 0.9), _WOOD)
        else:
            b.box((sign * far, 0.0, h), (0.5 * t, span, h), wall_rgb)
            for s in (-1.0, 1.0):
                b.box((sign * mid, s * (span - 0.5 * t), h), (0.5 * depth, 0.5 * t, h), wall_rgb)
            extent[1 if sign > 0 else 0] = sign * (far + 0.5 * t)
            b.box((sign * (far - 0.5 * t - 0.35), centre, 0.9), (0.35, 0.7, 0.9), _WOOD)
    cx, cy = 0.5 * (extent[0] + extent[1]), 0.5 * (extent[2] + extent[3])
    hx, hy = 0.5 * (extent[1] - extent[0]), 0.5 * (extent[3] - extent[2])
    b.box((cx, cy, height + 0.06), (hx, hy, 0.06), _CEILING)


def _place_furniture(
    b: SceneBuilder, rng: np.random.Generator, room: _Room, placed: _Footprints, kind: str, colour: str,
    height: float, opening,
) -> None:
    """Put one piece against a wall where it keeps ``INDOOR_CLEARANCE`` from everything placed.

    Gives up silently after 100 tries (the room is full); counts in the docstrings allow for it.
    """
    rgb = COLOURS[colour]
    for _ in range(100):
        wall = room.WALLS[int(rng.integers(4))]
        parts, hu, hv, gap, keep_v = _furniture_parts(rng, kind, rgb, height)
        corner = 0.3 if kind == "door" else 0.05
        span = room.half_length(wall) - hu - corner
        if span <= 0:
            continue
        u = rng.uniform(-span, span)
        # Doors keep the floor in front of them clear; everything else keeps its own footprint.
        keep = room.to_world(wall, u, 0.5 * keep_v, hu, 0.5 * keep_v)
        if not placed.fits(keep, INDOOR_CLEARANCE):
            continue
        placed.add(keep)
        prims, top = [], 0.0
        for pu, pv, pz, phu, phv, phz, prgb in parts:
            x, y, hx, hy = room.to_world(wall, u + pu, gap + pv, phu, phv)
            prims.append(b.box((x, y, pz), (hx, hy, phz), prgb))
            top = max(top, pz + phz)
        x, y, hx, hy = room.to_world(wall, u, gap + hv, hu, hv)
        b.landmark(kind, colour, (x, y, 0.0), (hx, hy, 0.5 * top), prims)
        return


def _furniture_parts(rng: np.random.Generator, kind: str, rgb, height: float):
    """Boxes of one piece in its wall frame.

    :return: ``parts``, a list of (u, v, z, half u, half v, half z, rgb) with v measured from the
        piece's back (the side towards the wall); the piece's half sizes ``hu``, ``hv``; ``gap``, its
        distance from the wall; ``keep_v``, the depth from the wall kept clear for it.
    """
    if kind == "door":
        hu, hz = rng.uniform(0.45, 0.5), rng.uniform(1.0, 1.05)
        return [(0.0, 0.03, hz, hu, 0.03, hz, rgb)], hu, 0.03, 0.0, 1.0
    if kind == "stairs":
        n, tread, rise = int(rng.integers(6, 10)), 0.3, rng.uniform(0.16, 0.19)
        hu, hv = 0.5 * n * tread, 0.5 * rng.uniform(0.9, 1.1)
        up = 1.0 if rng.random() < 0.5 else -1.0
        parts = [(up * (-hu + (i + 0.5) * tread), hv, 0.5 * rise * (i + 1), 0.5 * tread, hv,
                  0.5 * rise * (i + 1), rgb) for i in range(n)]
        return parts, hu, hv, 0.02, 2.0 * hv + 0.02
    if kind == "bed":
        hu, hv, board = rng.uniform(0.7, 0.9), rng.uniform(1.0, 1.05), 0.08
        parts = [(0.0, 0.5 * board, 0.5, hu, 0.5 * board, 0.5, _WOOD),
                 (0.0, board + hv, 0.25, hu, hv, 0.25, rgb)]
        return parts, hu, hv + 0.5 * board, 0.02, 2.0 * hv + board + 0.02
    if kind == "sofa":
        hu, hv = rng.uniform(0.9, 1.2), 0.45
        parts = [(0.0, hv, 0.225, hu, hv, 0.225, rgb), (0.0, 0.1, 0.675, hu, 0.1, 0.225, rgb)]
        return parts, hu, hv, 0.05, 2.0 * hv + 0.05
    if kind == "table":
        hu, hv, gap = rng.uniform(0.6, 0.9), rng.uniform(0.35, 0.45), rng.uniform(0.05, 0.6)
        parts = [(0.0, hv, 0.735, hu, hv, 0.025, rgb)]
        parts += [(s * (hu - 0.025), hv, 0.355, 0.025, hv - 0.03, 0.355, rgb) for s in (-1.0, 1.0)]
        return parts, hu, hv, gap, 2.0 * hv + gap
    if kind == "cabinet":
        hu, hv = rng.uniform(0.4, 0.8), rng.uniform(0.2, 0.3)
        hz = 0.5 * rng.uniform(0.9, min(2.0, height - 0.5))
        return [(0.0, hv, hz, hu, hv, hz, rgb)], hu, hv, 0.02, 2.0 * hv + 0.02
    # chair, facing into the room
    hu = hv = 0.23
    gap = rng.uniform(0.1, 0.5)
    parts = [(0.0, hv, 0.225, hu, hv, 0.225, rgb), (0.0, 0.03, 0.7, hu, 0.03, 0.25, rgb)]
    return parts, hu, hv, gap, 2.0 * hv + gap


# ---------------------------------------------------------------------------------------------
# Free space.


def open_area(scene: Scene) -> np.ndarray:
    """Where episodes happen: (4,) float32 (x_min, x_max, y_min, y_max), metres.

    Outdoors the building-free open area ``+-OPEN_AREA_HALF``; indoors the main room's interior.
    """
    if scene.indoor:
        return scene.bounds.copy()
    h = OPEN_AREA_HALF
    return np.array([-h, h, -h, h], np.float32)


def occupied(scene: Scene, points: np.ndarray, margin: float = 0.0, chunk: int = 8192) -> np.ndarray:
    """Whether each point lies inside any primitive grown by ``margin``.

    Growing is conservative: boxes widen by ``margin`` on every side (square corners), cylinders and
    discs by ``margin`` in radius and in z, spheres in radius. The ground plane is not a primitive; keep
    points above it with the z range you sample from.

    :param points: (N, 3) world positions, metres.
    :param margin: metres, >= 0.
    :param chunk: points tested per vectorised block (bounds memory to ``chunk x primitives``).
    :return: (N,) bool.
    """
    if not margin >= 0:
        raise ValueError(f"margin={margin!r} must be >= 0 (metres)")
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    kind = scene.prim_kind
    prm = scene.prim_params.astype(np.float64)
    boxes, cyls = prm[kind == PRIM_BOX], prm[kind == PRIM_CYLINDER]
    spheres, discs = prm[kind == PRIM_SPHERE], prm[kind == PRIM_DISC]
    out = np.zeros(pts.shape[0], bool)
    for start in range(0, pts.shape[0], chunk):
        p = pts[start:start + chunk, None, :]  # (n, 1, 3) against (1, P, .)
        hit = np.zeros(p.shape[0], bool)
        if len(boxes):
            inside = np.abs(p - boxes[None, :, :3]) <= boxes[None, :, 3:6] + margin
            hit |= np.all(inside, axis=-1).any(axis=1)
        if len(cyls):
            r2 = (p[..., 0] - cyls[None, :, 0]) ** 2 + (p[..., 1] - cyls[None, :, 1]) ** 2
            hit |= ((r2 <= (cyls[None, :, 4] + margin) ** 2) & (p[..., 2] >= cyls[None, :, 2] - margin)
                    & (p[..., 2] <= cyls[None, :, 3] + margin)).any(axis=1)
        if len(spheres):
            d2 = np.sum((p - spheres[None, :, :3]) ** 2, axis=-1)
            hit |= (d2 <= (spheres[None, :, 3] + margin) ** 2).any(axis=1)
        if len(discs):
            r2 = (p[..., 0] - discs[None, :, 0]) ** 2 + (p[..., 1] - discs[None, :, 1]) ** 2
            hit |= ((r2 <= (discs[None, :, 3] + margin) ** 2)
                    & (np.abs(p[..., 2] - discs[None, :, 2]) <= margin)).any(axis=1)
        out[start:start + chunk] = hit
    return out


def sample_free_positions(
    scene: Scene,
    rng: np.random.Generator,
    n: int,
    z_range: tuple[float, float],
    region: np.ndarray | tuple[float, float, float, float] | None = None,
    margin: float = 1.0,
    max_candidates: int = 200_000,
) -> np.ndarray:
    """Uniform random positions at least ``margin`` (in the sense of :func:`occupied`) from every primitive.

    Rejection sampling in rounds of candidates, so the result depends only on ``rng``'s state.

    :param n: how many positions.
    :param z_range: (z_min, z_max) metres; indoors keep z_max below ``scene.ceiling - margin``.
    :param region: (x_min, x_max, y_min, y_max) metres; defaults to ``scene.bounds``.
    :param margin: metres of clearance.
    :param max_candidates: give up after drawing this many candidates in all.
    :return: (n, 3) float64 positions.
    :raises RuntimeError: when fewer than ``n`` free positions turn up in ``max_candidates`` draws.
    """
    if n < 0:
        raise ValueError(f"n={n} must be >= 0")
    z_lo, z_hi = (float(z) for z in z_range)
    if not z_lo <= z_hi:
        raise ValueError(f"z_range={z_range!r} must have z_min <= z_max")
    x0, x1, y0, y1 = (float(v) for v in (scene.bounds if region is None else region))
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"region={(x0, x1, y0, y1)!r} must have x_min < x_max and y_min < y_max")
    found = np.zeros((0, 3))
    drawn = 0
    batch = max(64, 4 * n)
    while found.shape[0] < n and drawn < max_candidates:
        m = min(batch, max_candidates - drawn)
        cand = np.stack([rng.uniform(x0, x1, m), rng.uniform(y0, y1, m), rng.uniform(z_lo, z_hi, m)], axis=1)
        drawn += m
        found = np.vstack([found, cand[~occupied(scene, cand, margin)]])
    if found.shape[0] < n:
        raise RuntimeError(
            f"found only {found.shape[0]} of {n} free positions with margin={margin} m in region "
            f"{(x0, x1, y0, y1)} and z_range {(z_lo, z_hi)} after {drawn} candidates; lower the margin or "
            "widen the region / z range")
    return found[:n]
