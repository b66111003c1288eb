"""Scene description shared by the renderer, the task suites and the simulated camera.

A scene is a ground plane plus a flat list of analytic primitives. World frame: metres, x forward
(east), y left (north), z up; the ground is the plane z = 0. Everything the renderer needs is in
plain numpy arrays so that one description serves the numba CPU kernel, the numpy reference and a
CUDA path alike.

Primitive kinds and the meaning of their six parameters (all metres):

======================  =====================================================
kind                    params
======================  =====================================================
``PRIM_BOX``            centre x, y, z, half extent x, y, z (axis aligned)
``PRIM_CYLINDER``       centre x, y, bottom z, top z, radius, unused (vertical)
``PRIM_SPHERE``         centre x, y, z, radius, unused, unused
``PRIM_DISC``           centre x, y, z, radius, unused, unused (horizontal, faces up)
======================  =====================================================

Landmarks are the semantic layer on top: a named object ("the red car") made of one or more
primitives, with the footprint the task suites use to place goals around it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PRIM_BOX = 0
PRIM_CYLINDER = 1
PRIM_SPHERE = 2
PRIM_DISC = 3
PRIM_KINDS = {"box": PRIM_BOX, "cylinder": PRIM_CYLINDER, "sphere": PRIM_SPHERE, "disc": PRIM_DISC}

# Named colours that instructions may mention. RGB in [0, 1].
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.12, 0.10),
    "blue": (0.12, 0.25, 0.85),
    "green": (0.12, 0.65, 0.18),
    "yellow": (0.95, 0.85, 0.10),
    "white": (0.93, 0.93, 0.93),
    "black": (0.08, 0.08, 0.08),
    "orange": (0.95, 0.50, 0.08),
    "purple": (0.55, 0.18, 0.70),
}


@dataclass
class Landmark:
    """A nameable object in the scene.

    :param kind: object kind as instructions say it ("car", "tree", "building", "landing pad", ...).
    :param colour: colour name, a key of :data:`COLOURS`.
    :param position: (3,) footprint centre x, y and the object's base z, metres.
    :param half_extent: (3,) half size along x, y and z, metres (z: half the height).
    :param primitives: indices into the scene's primitive arrays that draw this object.
    """

    kind: str
    colour: str
    position: np.ndarray
    half_extent: np.ndarray
    primitives: list[int] = field(default_factory=list)

    @property
    def name(self) -> str:
        """The phrase instructions use, e.g. ``"the red car"``."""
        return f"the {self.colour} {self.kind}"

    @property
    def radius(self) -> float:
        """Horizontal radius of the footprint's bounding circle, metres."""
        return float(np.hypot(self.half_extent[0], self.half_extent[1]))

    @property
    def height(self) -> float:
        """Height of the object, metres."""
        return float(2.0 * self.half_extent[2])


@dataclass
class Scene:
    """A renderable scene.

    :param prim_kind: (N,) int32 primitive kinds (``PRIM_*``).
    :param prim_params: (N, 6) float32 parameters, see the module docstring.
    :param prim_colour: (N, 3) float32 albedo in [0, 1].
    :param ground_colour: (3,) ground albedo; a checker texture of ``ground_tile`` metres modulates it
        by ``1 +/- ground_contrast``.
    :param roads: (M, 4) float32 axis-aligned rectangles (x0, y0, x1, y1) painted ``road_colour``.
    :param sky_horizon, sky_zenith: (3,) sky gradient colours.
    :param fog_colour: (3,) colour distant surfaces fade to.
    :param fog_start, fog_end: metres; linear fog from start to end, fully fogged beyond.
    :param light_dir: (3,) unit vector towards the sun.
    :param ambient: ambient light term in [0, 1].
    :param bounds: (4,) flyable area (x_min, x_max, y_min, y_max), metres.
    :param ceiling: ceiling height for indoor scenes (drawn as a primitive; used for altitude
        limits), ``None`` outdoors.
    :param landmarks: the nameable objects.
    :param indoor: whether the scene is a room layout.
    """

    prim_kind: np.ndarray
    prim_params: np.ndarray
    prim_colour: np.ndarray
    ground_colour: np.ndarray
    roads: np.ndarray
    road_colour: np.ndarray
    ground_tile: float = 2.0
    ground_contrast: float = 0.08
    sky_horizon: np.ndarray = field(default_factory=lambda: np.array([0.78, 0.85, 0.95], np.float32))
    sky_zenith: np.ndarray = field(default_factory=lambda: np.array([0.30, 0.50, 0.85], np.float32))
    fog_colour: np.ndarray = field(default_factory=lambda: np.array([0.78, 0.85, 0.95], np.float32))
    fog_start: float = 25.0
    fog_end: float = 80.0
    light_dir: np.ndarray = field(default_factory=lambda: np.array([0.4, 0.3, 0.866], np.float32))
    ambient: float = 0.35
    bounds: np.ndarray = field(default_factory=lambda: np.array([-50, 50, -50, 50], np.float32))
    ceiling: float | None = None
    landmarks: list[Landmark] = field(default_factory=list)
    indoor: bool = False

    def __post_init__(self) -> None:
        self.prim_kind = np.ascontiguousarray(self.prim_kind, dtype=np.int32).reshape(-1)
        n = self.prim_kind.shape[0]
        self.prim_params = np.ascontiguousarray(self.prim_params, dtype=np.float32).reshape(n, 6)
        self.prim_colour = np.ascontiguousarray(self.prim_colour, dtype=np.float32).reshape(n, 3)
        self.roads = np.ascontiguousarray(self.roads, dtype=np.float32).reshape(-1, 4)
        for name in ("ground_colour", "road_colour", "sky_horizon", "sky_zenith", "fog_colour", "light_dir"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float32).reshape(3))
        self.light_dir = self.light_dir / np.linalg.norm(self.light_dir)
        self.bounds = np.asarray(self.bounds, dtype=np.float32).reshape(4)
        if not set(np.unique(self.prim_kind)) <= set(PRIM_KINDS.values()):
            raise ValueError(f"unknown primitive kinds {sorted(set(np.unique(self.prim_kind)))}; "
                             f"valid: {PRIM_KINDS}")
        if not self.fog_end > self.fog_start >= 0:
            raise ValueError(f"need 0 <= fog_start < fog_end, got {self.fog_start}, {self.fog_end}")

    @property
    def num_primitives(self) -> int:
        return int(self.prim_kind.shape[0])


class SceneBuilder:
    """Accumulates primitives and landmarks, then builds a :class:`Scene`."""

    def __init__(self) -> None:
        self._kind: list[int] = []
        self._params: list[tuple[float, ...]] = []
        self._colour: list[tuple[float, float, float]] = []
        self.landmarks: list[Landmark] = []

    def add(self, kind: int, params: tuple[float, ...], colour: tuple[float, float, float]) -> int:
        """Add one primitive; returns its index. ``params`` may be shorter than 6 (zero padded)."""
        if kind not in PRIM_KINDS.values():
            raise ValueError(f"unknown primitive kind {kind}; valid: {PRIM_KINDS}")
        if len(params) > 6:
            raise ValueError(f"a primitive has at most 6 parameters, got {len(params)}")
        self._kind.append(kind)
        self._params.append(tuple(float(p) for p in params) + (0.0,) * (6 - len(params)))
        self._colour.append(tuple(float(c) for c in colour))
        return len(self._kind) - 1

    def box(self, centre, half_extent, colour) -> int:
        return self.add(PRIM_BOX, (*centre, *half_extent), colour)

    def cylinder(self, x: float, y: float, z0: float, z1: float, radius: float, colour) -> int:
        return self.add(PRIM_CYLINDER, (x, y, z0, z1, radius), colour)

    def sphere(self, centre, radius: float, colour) -> int:
        return self.add(PRIM_SPHERE, (*centre, radius), colour)

    def disc(self, x: float, y: float, z: float, radius: float, colour) -> int:
        return self.add(PRIM_DISC, (x, y, z, radius), colour)

    def landmark(self, kind: str, colour: str, position, half_extent, primitives: list[int]) -> Landmark:
        if colour not in COLOURS:
            raise ValueError(f"unknown colour {colour!r}; valid: {sorted(COLOURS)}")
        lm = Landmark(kind, colour, np.asarray(position, np.float32), np.asarray(half_extent, np.float32),
                      list(primitives))
        self.landmarks.append(lm)
        return lm

    def build(self, **scene_kwargs) -> Scene:
        n = len(self._kind)
        return Scene(
            prim_kind=np.array(self._kind, np.int32),
            prim_params=np.array(self._params, np.float32).reshape(n, 6),
            prim_colour=np.array(self._colour, np.float32).reshape(n, 3),
            landmarks=self.landmarks,
            **scene_kwargs,
        )


@dataclass
class SceneBatch:
    """Several scenes packed into flat arrays so that one kernel call renders cameras in any of them.

    Primitives of scene ``s`` are rows ``offsets[s]:offsets[s + 1]`` of the concatenated arrays; the
    per-scene style arrays have one row per scene. Roads likewise use ``road_offsets``.
    """

    prim_kind: np.ndarray  # (N_total,) int32
    prim_params: np.ndarray  # (N_total, 6) float32
    prim_colour: np.ndarray  # (N_total, 3) float32
    offsets: np.ndarray  # (S + 1,) int64
    roads: np.ndarray  # (M_total, 4) float32
    road_offsets: np.ndarray  # (S + 1,) int64
    # Per-scene style, one row per scene: see :class:`Scene` for meanings.
    ground_colour: np.ndarray  # (S, 3)
    road_colour: np.ndarray  # (S, 3)
    sky_horizon: np.ndarray  # (S, 3)
    sky_zenith: np.ndarray  # (S, 3)
    fog_colour: np.ndarray  # (S, 3)
    light_dir: np.ndarray  # (S, 3)
    # (S, 5) float32: ground_tile, ground_contrast, fog_start, fog_end, ambient
    scalars: np.ndarray

    @classmethod
    def pack(cls, scenes: list[Scene]) -> SceneBatch:
        if not scenes:
            raise ValueError("SceneBatch.pack needs at least one scene")
        counts = [s.num_primitives for s in scenes]
        road_counts = [s.roads.shape[0] for s in scenes]

        def stack(name: str) -> np.ndarray:
            return np.ascontiguousarray(np.stack([getattr(s, name) for s in scenes]), dtype=np.float32)

        return cls(
            prim_kind=np.ascontiguousarray(np.concatenate([s.prim_kind for s in scenes]), dtype=np.int32),
            prim_params=np.ascontiguousarray(np.concatenate([s.prim_params for s in scenes]), np.float32),
            prim_colour=np.ascontiguousarray(np.concatenate([s.prim_colour for s in scenes]), np.float32),
            offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            roads=np.ascontiguousarray(np.concatenate([s.roads for s in scenes]).reshape(-1, 4), np.float32),
            road_offsets=np.concatenate([[0], np.cumsum(road_counts)]).astype(np.int64),
            ground_colour=stack("ground_colour"),
            road_colour=stack("road_colour"),
            sky_horizon=stack("sky_horizon"),
            sky_zenith=stack("sky_zenith"),
            fog_colour=stack("fog_colour"),
            light_dir=stack("light_dir"),
            scalars=np.array(
                [[s.ground_tile, s.ground_contrast, s.fog_start, s.fog_end, s.ambient] for s in scenes],
                np.float32,
            ),
        )

    @property
    def num_scenes(self) -> int:
        return int(self.offsets.shape[0] - 1)
