"""Batched analytic ray casting of :mod:`~sb3_worldvln.envs.scene` scenes: (B, H, W, 3) uint8 frames.

Image model (every backend and both references implement exactly this):

* Camera: pinhole at the pose's (x, y, z), looking along yaw (counter-clockwise from +x) pitched by
  ``pitch_deg``; horizontal field of view ``fov_deg``; image u to the right, v down. The ray of
  pixel (row i, column j) goes through the pixel centre ``(j + 0.5 - W / 2, i + 0.5 - H / 2)``.
* Surfaces: the ground plane z = 0 (seen from above only), boxes, vertical cylinders with caps,
  spheres (inner faces are visible from inside a box, cylinder or sphere, so rooms can be drawn as
  boxes) and single-sided horizontal discs seen from above, drawn ``DISC_LIFT`` above their z so a
  pad lying on the ground wins over it. The nearest hit further than ``T_MIN`` wins.
* Primitives are clipped at ``fog_end`` (they would be fully fogged there anyway); the ground is not.
  This is what makes per-camera culling exact: a primitive whose bounding box lies beyond
  ``fog_end`` or outside the view frustum cannot change a pixel.
* Colour: albedo (primitive colour; on the ground the road colour inside a road rectangle, else the
  ground colour times ``1 + contrast`` or ``1 - contrast`` on a checker of ``ground_tile`` metres)
  times ``ambient + (1 - ambient) * max(0, n . light_dir)`` with n the normal facing the ray, then
  linear fog to ``fog_colour`` from ``fog_start`` to ``fog_end`` (Euclidean distance along the ray).
  Rays that hit nothing get the sky: ``horizon + (zenith - horizon) * clip(d_z, 0, 1)``.
* uint8 conversion: ``int(clip(c, 0, 1) * 255 + 0.5)``.

Backends: ``"numba"`` (the default, ``"auto"``) runs two parallel numba kernels: the first culls,
per camera, the primitives against the frustum and the fog distance and stores the survivors nearest
first with their parameters relative to the camera; the second is the fused pixel kernel: one task
per 8 x 8 pixel tile culls again against the tile's frustum, then generates, traces and shades each
ray and writes the uint8 pixel. A ray stops testing primitives once the nearest possible hit of the
next one is beyond its current hit. ``"numpy"`` is the plain vectorised reference
(:func:`~sb3_worldvln.envs.render_reference.render_numpy`), kept as the speed baseline. ``"cuda"``
runs the same per-ray code (:func:`_shade_ray`) as a numba.cuda kernel, one thread per pixel, after
the same per-camera culling on the CPU.

Cold start: numba compiles the kernels on first use (about 8 s of CPU on this machine) and caches
them next to this file (``cache=True``); later processes load them in well under a second.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.metadata
import math

import numba
import numpy as np
from numba import cuda, njit, prange

from sb3_worldvln.envs.render_reference import (
    DISC_LIFT,
    FAR,
    PARALLEL_EPS,
    T_MIN,
    camera_frames,
    focal_length,
    render_numpy,
)
from sb3_worldvln.envs.scene import PRIM_BOX, PRIM_CYLINDER, PRIM_DISC, PRIM_SPHERE, Scene, SceneBatch

BACKENDS = ("auto", "numba", "numpy", "cuda")
TILE = 8  # pixels: side of the square tiles the numba kernel culls primitives for
# Cameras per numba thread from which the tile tasks are ordered by shuffled camera, not by tile.
_CAMERAS_PER_THREAD = 8


def _load_tbb() -> None:
    """Make numba's TBB threading layer loadable where the ``tbb`` pip package is installed.

    Measured on a busy 2-core machine: with numba's OpenMP layer a parallel call waits for a worker
    thread that the OS has descheduled (a 1-frame render took ~35 ms instead of ~0.4 ms); TBB's work
    stealing lets the calling thread finish the work alone. numba picks TBB first when it can load
    libtbb, but pip's wheel puts the library outside the loader's search path, so it is loaded here
    by path. Without the package, or once numba has chosen a layer, nothing changes.
    """
    if numba.config.THREADING_LAYER not in ("default", "tbb", "safe"):
        return
    try:
        files = importlib.metadata.distribution("tbb").files or []
    except importlib.metadata.PackageNotFoundError:
        return
    for file in files:
        if file.name == "libtbb.so.12" and file.locate().exists():
            with contextlib.suppress(OSError):  # an unloadable libtbb: numba falls back to OpenMP
                ctypes.CDLL(str(file.locate()), mode=ctypes.RTLD_GLOBAL)
            return


_load_tbb()


class Renderer:
    """Renders batches of camera poses in packed scenes.

    :param height, width: frame size, pixels (1 to 4096).
    :param fov_deg: horizontal field of view, degrees (1 to 179).
    :param pitch_deg: camera pitch, degrees (-89 to 89; negative looks down).
    :param backend: ``"auto"`` (= ``"numba"``), ``"numba"``, ``"numpy"`` or ``"cuda"``.
    """

    def __init__(
        self, height: int = 64, width: int = 64, fov_deg: float = 90.0, pitch_deg: float = -15.0,
        backend: str = "auto",
    ) -> None:
        for name, value in (("height", height), ("width", width)):
            if not (isinstance(value, (int, np.integer)) and 1 <= value <= 4096):
                raise ValueError(f"{name}={value!r} must be an integer in [1, 4096]")
        if not 1.0 <= fov_deg <= 179.0:
            raise ValueError(f"fov_deg={fov_deg!r} must be in [1, 179] degrees")
        if not -89.0 <= pitch_deg <= 89.0:
            raise ValueError(f"pitch_deg={pitch_deg!r} must be in [-89, 89] degrees")
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r} is not valid; choose one of {BACKENDS}")
        if backend == "cuda" and not cuda_available():
            raise RuntimeError("backend='cuda' needs numba.cuda and a CUDA GPU; none is available here")
        self.height, self.width = int(height), int(width)
        self.fov_deg, self.pitch_deg = float(fov_deg), float(pitch_deg)
        self.backend = "numba" if backend == "auto" else backend
        self.focal = focal_length(self.width, self.fov_deg)
        self._scene_cache: tuple[Scene, SceneBatch] | None = None
        self._orders: dict[tuple[int, int, int], np.ndarray] = {}

    def render(self, batch: SceneBatch, scene_index: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """Render one frame per camera.

        :param batch: the packed scenes.
        :param scene_index: (B,) int, the scene each camera is in (0 to ``batch.num_scenes - 1``).
        :param poses: (B, 4) float (x, y, z, yaw): metres and radians, world frame.
        :return: (B, H, W, 3) uint8 RGB frames.
        """
        scene_index, poses = self._check(batch, scene_index, poses)
        n_cams = poses.shape[0]
        out = np.empty((n_cams, self.height, self.width, 3), np.uint8)
        if n_cams == 0:
            return out
        cams = camera_frames(poses, self.pitch_deg)
        if self.backend == "numpy":
            return render_numpy(batch, scene_index, cams, self.height, self.width, self.focal)
        style = pack_style(batch)
        cam_geo, cam_n, cam_roads, cam_nroads = _cull_cameras(
            batch.prim_kind, batch.prim_params, batch.prim_colour, batch.offsets, batch.roads,
            batch.road_offsets, batch.scalars, scene_index, cams, self.focal, self.height, self.width,
        )
        if self.backend == "cuda":
            return _render_cuda(cam_geo, cam_n, cam_roads, cam_nroads, style, scene_index, cams, self.focal, out)
        n_tiles = _cdiv(self.height, TILE) * _cdiv(self.width, TILE)
        _render_tiles(cam_geo, cam_n, cam_roads, cam_nroads, style, scene_index, cams, self.focal,
                      self._task_order(n_cams, n_tiles), out)
        return out

    def render_scene(self, scene: Scene, poses: np.ndarray) -> np.ndarray:
        """Render (B, 4) poses in one scene: (B, H, W, 3) uint8. The packed scene is cached."""
        if self._scene_cache is None or self._scene_cache[0] is not scene:
            self._scene_cache = (scene, SceneBatch.pack([scene]))
        poses = np.asarray(poses)
        n_cams = poses.shape[0] if poses.ndim == 2 else -1
        return self.render(self._scene_cache[1], np.zeros(max(n_cams, 0), np.int64), poses)

    def _check(self, batch: SceneBatch, scene_index, poses) -> tuple[np.ndarray, np.ndarray]:
        if not isinstance(batch, SceneBatch):
            raise TypeError(f"batch must be a SceneBatch (see SceneBatch.pack), got {type(batch).__name__}")
        poses = np.asarray(poses)
        if poses.ndim != 2 or poses.shape[1] != 4:
            raise ValueError(f"poses must have shape (B, 4) = (x, y, z, yaw), got {poses.shape}")
        if not np.issubdtype(poses.dtype, np.number) or not np.isfinite(poses).all():
            raise ValueError("poses must be finite numbers (got NaN, inf or a non-numeric dtype)")
        scene_index = np.asarray(scene_index)
        if scene_index.shape != (poses.shape[0],):
            raise ValueError(f"scene_index must have shape (B,) = ({poses.shape[0]},), "
                             f"got {scene_index.shape}")
        if scene_index.size and not np.issubdtype(scene_index.dtype, np.integer):
            raise ValueError(f"scene_index must be integers, got dtype {scene_index.dtype}")
        if scene_index.size and (scene_index.min() < 0 or scene_index.max() >= batch.num_scenes):
            raise ValueError(f"scene_index values must be in [0, {batch.num_scenes - 1}], got "
                             f"min {scene_index.min()}, max {scene_index.max()}")
        return scene_index.astype(np.int64), np.ascontiguousarray(poses, np.float64)

    def _task_order(self, n_cams: int, n_tiles: int) -> np.ndarray:
        """The order of the ``n_cams * n_tiles`` tile tasks (task = camera * n_tiles + tile).

        numba splits a prange into one contiguous chunk per thread, so the order must spread cheap
        (sky) and expensive (cluttered) work evenly over the threads. With many cameras per thread,
        shuffling whole cameras does that and keeps each camera's tiles together (its primitive
        records stay in cache: measured ~20% faster per frame at 128 frames than shuffled tiles);
        with few, the tiles themselves are shuffled.
        """
        key = (n_cams, n_tiles, numba_threads())
        order = self._orders.get(key)
        if order is None:
            rng = np.random.default_rng(0)
            if n_cams >= _CAMERAS_PER_THREAD * key[2]:
                order = (rng.permutation(n_cams)[:, None] * n_tiles + np.arange(n_tiles)).ravel()
            else:
                order = rng.permutation(n_cams * n_tiles)
            order = order.astype(np.int64)
            self._orders[key] = order
        return order


def cuda_available() -> bool:
    """Whether numba.cuda can see a CUDA GPU (False, never an error, where CUDA is absent)."""
    try:
        return bool(cuda.is_available())
    except Exception:  # noqa: BLE001 - a broken CUDA install means "not available"
        return False


def _cdiv(a: int, b: int) -> int:
    return -(-a // b)


def pack_style(batch: SceneBatch) -> np.ndarray:
    """Per-scene shading constants as one (S, STYLE_WIDTH) float64 array, columns ``S_*``."""
    return np.ascontiguousarray(np.concatenate(
        [batch.ground_colour, batch.road_colour, batch.sky_horizon, batch.sky_zenith, batch.fog_colour,
         batch.light_dir, batch.scalars], axis=1), np.float64)


# Columns of pack_style's rows.
S_GROUND, S_ROAD, S_HORIZON, S_ZENITH, S_FOG, S_LIGHT = 0, 3, 6, 9, 12, 15
S_TILE, S_CONTRAST, S_FOG_START, S_FOG_END, S_AMBIENT, STYLE_WIDTH = 18, 19, 20, 21, 22, 23

# Columns of the per-camera primitive records ``cam_geo`` (B, max primitives, G_WIDTH) float64:
# the axis-aligned bounding box (centre minus the camera origin, half extents); the nearest distance
# any hit can have (the distance to that box); the kind; the primitive's index in the batch (ties go
# to the lower index, as in the references); the albedo; then the parameters made relative to the
# camera origin, so that each ray test starts from precomputed differences:
#   box:      lo_x, lo_y, lo_z, hi_x, hi_y, hi_z (minus the origin)
#   cylinder: ox - cx, oy - cy, (ox - cx)^2 + (oy - cy)^2 - r^2, z0 - oz, z1 - oz, r^2, r
#   sphere:   ox - cx, oy - cy, oz - cz, |o - c|^2 - r^2, r
#   disc:     z + DISC_LIFT - oz, ox - cx, oy - cy, r^2
G_BOX, G_NEAR, G_KIND, G_INDEX, G_ALBEDO, G_REL, G_WIDTH = 0, 6, 7, 8, 9, 12, 19
GROUND = float(1 << 30)  # "primitive index" of the ground: primitives win ties with it


# ---------------------------------------------------------------------------------------------
# Kernels. The helpers are plain @njit functions: the CPU kernels and the CUDA kernel call the
# same ones (numba.cuda compiles @njit functions as device functions).


@njit(cache=True, fastmath=True)
def _bounding_box(kind, q):
    """(centre x, y, z, half extent x, y, z) of one primitive's axis-aligned bounding box."""
    x, y, z = float(q[0]), float(q[1]), float(q[2])
    if kind == PRIM_BOX:
        return x, y, z, float(q[3]), float(q[4]), float(q[5])
    if kind == PRIM_CYLINDER:
        hz = 0.5 * (float(q[3]) - z)
        return x, y, z + hz, float(q[4]), float(q[4]), hz
    if kind == PRIM_DISC:
        return x, y, z + DISC_LIFT, float(q[3]), float(q[3]), 0.0
    return x, y, z, float(q[3]), float(q[3]), float(q[3])


@njit(cache=True, fastmath=True)
def _relative_params(kind, q, ox, oy, oz, g):
    """Write the camera-relative parameters of one primitive into ``g`` (``cam_geo[..., G_REL:]``)."""
    if kind == PRIM_BOX:
        g[0] = q[0] - q[3] - ox
        g[1] = q[1] - q[4] - oy
        g[2] = q[2] - q[5] - oz
        g[3] = q[0] + q[3] - ox
        g[4] = q[1] + q[4] - oy
        g[5] = q[2] + q[5] - oz
    elif kind == PRIM_CYLINDER:
        rx = ox - q[0]
        ry = oy - q[1]
        g[0] = rx
        g[1] = ry
        g[2] = rx * rx + ry * ry - q[4] * q[4]
        g[3] = q[2] - oz
        g[4] = q[3] - oz
        g[5] = q[4] * q[4]
        g[6] = q[4]
    elif kind == PRIM_SPHERE:
        cx = ox - q[0]
        cy = oy - q[1]
        cz = oz - q[2]
        g[0] = cx
        g[1] = cy
        g[2] = cz
        g[3] = cx * cx + cy * cy + cz * cz - q[3] * q[3]
        g[4] = q[3]
    else:
        g[0] = q[2] + DISC_LIFT - oz
        g[1] = ox - q[0]
        g[2] = oy - q[1]
        g[3] = q[3] * q[3]


@njit(cache=True, fastmath=True)
def _hit(kind, geo, dx, dy, dz):
    """Nearest hit distance > T_MIN (FAR on a miss) of a ray from the camera origin, and a face
    code for :func:`_normal`; ``geo`` is the primitive's ``cam_geo`` row."""
    g0 = geo[G_REL]
    g1 = geo[G_REL + 1]
    g2 = geo[G_REL + 2]
    g3 = geo[G_REL + 3]
    if kind == PRIM_BOX:
        t_near, t_far, ax_near, ax_far = -FAR, FAR, 0, 0
        for a in range(3):
            d_a = dx if a == 0 else (dy if a == 1 else dz)
            lo = geo[G_REL + a]
            hi = geo[G_REL + 3 + a]
            if abs(d_a) < PARALLEL_EPS:
                if lo > 0.0 or hi < 0.0:
                    return FAR, 0
                continue
            inv = 1.0 / d_a
            t1 = lo * inv
            t2 = hi * inv
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > t_near:
                t_near, ax_near = t1, a
            if t2 < t_far:
                t_far, ax_far = t2, a
        if t_far < t_near:
            return FAR, 0
        if t_near > T_MIN:
            return t_near, ax_near
        if t_far > T_MIN:
            return t_far, ax_far
        return FAR, 0
    if kind == PRIM_CYLINDER:
        z0 = geo[G_REL + 3]
        z1 = geo[G_REL + 4]
        r2 = geo[G_REL + 5]
        t = FAR
        face = 0
        a = dx * dx + dy * dy
        if a > PARALLEL_EPS:
            b = g0 * dx + g1 * dy
            disc = b * b - a * g2
            if disc >= 0.0:
                s = math.sqrt(disc)
                t0 = (-b - s) / a
                zt = t0 * dz
                if t0 > T_MIN and z0 <= zt <= z1:
                    t = t0
                else:
                    t1 = (-b + s) / a
                    zt = t1 * dz
                    if t1 > T_MIN and z0 <= zt <= z1:
                        t = t1
        if abs(dz) > PARALLEL_EPS:
            for zc in (z0, z1):
                tc = zc / dz
                if T_MIN < tc < t:
                    hx = g0 + tc * dx
                    hy = g1 + tc * dy
                    if hx * hx + hy * hy <= r2:
                        t = tc
                        face = 1
        return t, face
    if kind == PRIM_SPHERE:
        b = g0 * dx + g1 * dy + g2 * dz
        disc = b * b - g3
        if disc < 0.0:
            return FAR, 0
        s = math.sqrt(disc)
        t = -b - s
        if t <= T_MIN:
            t = -b + s
            if t <= T_MIN:
                return FAR, 0
        return t, 0
    # PRIM_DISC
    if dz >= -PARALLEL_EPS:
        return FAR, 0
    t = g0 / dz
    if t <= T_MIN:
        return FAR, 0
    hx = g1 + t * dx
    hy = g2 + t * dy
    if hx * hx + hy * hy > g3:
        return FAR, 0
    return t, 0


@njit(cache=True, fastmath=True)
def _normal(kind, face, geo, dx, dy, dz, t):
    """Unit normal at the hit, facing the ray."""
    if kind == PRIM_BOX:
        d_a = dx if face == 0 else (dy if face == 1 else dz)
        v = -1.0 if d_a > 0 else 1.0
        if face == 0:
            return v, 0.0, 0.0
        if face == 1:
            return 0.0, v, 0.0
        return 0.0, 0.0, v
    if kind == PRIM_DISC:
        return 0.0, 0.0, 1.0
    if kind == PRIM_CYLINDER:
        if face == 1:
            return 0.0, 0.0, (-1.0 if dz > 0 else 1.0)
        r = geo[G_REL + 6]
        nx = (geo[G_REL] + t * dx) / r
        ny = (geo[G_REL + 1] + t * dy) / r
        nz = 0.0
    else:
        r = geo[G_REL + 4]
        nx = (geo[G_REL] + t * dx) / r
        ny = (geo[G_REL + 1] + t * dy) / r
        nz = (geo[G_REL + 2] + t * dz) / r
    if nx * dx + ny * dy + nz * dz > 0.0:
        return -nx, -ny, -nz
    return nx, ny, nz


# The code shared with the CUDA kernel avoids the builtin min / max: numba.cuda fails to compile
# their star-args overloads when they are reached through an @njit function.
@njit(cache=True, fastmath=True)
def _clip01(x):
    return 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)


@njit(cache=True, fastmath=True)
def _to_u8(c):
    return np.uint8(int(_clip01(c) * 255.0 + 0.5))


@njit(cache=True, fastmath=True, inline="always")
def _shade_ray(geo, local, n_local, cam_roads, n_roads, style, ox, oy, oz, dx, dy, dz):
    """RGB in [0, 1] of the ray from (ox, oy, oz) along the unit (dx, dy, dz).

    Tested against the ground, the camera's primitive records ``geo[local[:n_local]]`` (nearest
    first) and road rectangles ``cam_roads[:n_roads]``; ``style`` is the scene's pack_style row.
    """
    fog_end = style[S_FOG_END]
    # nearest hit: the ground first, then primitives until none can be nearer
    best_t = FAR
    best_index = GROUND
    best_m = -1
    best_face = 0
    if oz > 0.0 and dz < -PARALLEL_EPS:
        best_t = -oz / dz
    limit = best_t if best_t < fog_end else fog_end
    for n in range(n_local):
        m = local[n]
        if geo[m, G_NEAR] > limit:
            break
        t, face = _hit(int(geo[m, G_KIND]), geo[m], dx, dy, dz)
        if t < fog_end and (t < best_t or (t == best_t and geo[m, G_INDEX] < best_index)):
            best_t, best_index, best_m, best_face = t, geo[m, G_INDEX], m, face
            limit = best_t
    if best_t >= FAR:
        sky = _clip01(dz)
        return (style[S_HORIZON] + (style[S_ZENITH] - style[S_HORIZON]) * sky,
                style[S_HORIZON + 1] + (style[S_ZENITH + 1] - style[S_HORIZON + 1]) * sky,
                style[S_HORIZON + 2] + (style[S_ZENITH + 2] - style[S_HORIZON + 2]) * sky)
    if best_m < 0:
        gx = ox + best_t * dx
        gy = oy + best_t * dy
        albedo = S_GROUND
        for n in range(n_roads):
            if cam_roads[n, 0] <= gx <= cam_roads[n, 2] and cam_roads[n, 1] <= gy <= cam_roads[n, 3]:
                albedo = S_ROAD
                break
        factor = 1.0
        if albedo == S_GROUND:
            tile = style[S_TILE]
            parity = (int(math.floor(gx / tile)) + int(math.floor(gy / tile))) & 1
            factor = 1.0 + style[S_CONTRAST] if parity == 0 else 1.0 - style[S_CONTRAST]
        r = style[albedo] * factor
        g = style[albedo + 1] * factor
        b = style[albedo + 2] * factor
        lam = style[S_LIGHT + 2]
    else:
        row = geo[best_m]
        nx, ny, nz = _normal(int(row[G_KIND]), best_face, row, dx, dy, dz, best_t)
        r, g, b = row[G_ALBEDO], row[G_ALBEDO + 1], row[G_ALBEDO + 2]
        lam = nx * style[S_LIGHT] + ny * style[S_LIGHT + 1] + nz * style[S_LIGHT + 2]
    ambient = style[S_AMBIENT]
    shade = ambient + (1.0 - ambient) * (lam if lam > 0.0 else 0.0)
    fog = _clip01((best_t - style[S_FOG_START]) / (fog_end - style[S_FOG_START]))
    r *= shade
    g *= shade
    b *= shade
    return (r + (style[S_FOG] - r) * fog, g + (style[S_FOG + 1] - g) * fog, b + (style[S_FOG + 2] - b) * fog)


@njit(cache=True, fastmath=True)
def _frustum(cam, focal, px_left, px_right, py_top, py_bottom):
    """Unit inward normals, in world coordinates, of the four planes through the camera origin that
    bound the rays through the pixel-plane rectangle [px_left, px_right] x [py_top, py_bottom]
    (v down): (4, 3) float64, one plane per row."""
    planes = np.empty((4, 3))
    # (right, up, forward) components of each plane's normal
    for p, (a, b, c) in enumerate(((focal, 0.0, -px_left), (-focal, 0.0, px_right), (0.0, -focal, -py_top),
                                   (0.0, focal, py_bottom))):
        inv = 1.0 / math.sqrt(a * a + b * b + c * c)
        for axis in range(3):
            planes[p, axis] = (a * cam[6 + axis] + b * cam[9 + axis] + c * cam[3 + axis]) * inv
    return planes


@njit(cache=True, fastmath=True)
def _box_in_frustum(planes, vx, vy, vz, hx, hy, hz):
    """Whether the box centred (vx, vy, vz) from the camera origin with half extents (hx, hy, hz) is
    on the inner side of all four :func:`_frustum` planes (conservative: may keep a box that only
    straddles the planes' corners)."""
    for p in range(4):
        nx, ny, nz = planes[p, 0], planes[p, 1], planes[p, 2]
        if nx * vx + ny * vy + nz * vz + abs(nx) * hx + abs(ny) * hy + abs(nz) * hz < 0.0:
            return False
    return True


@njit(cache=True, fastmath=True)
def _cull_camera(
    kinds, params, colours, roads, first, last, road_first, road_last, cam, focal, half_w, half_h, fog_end,
    cam_geo, cam_roads,
):
    """Fill ``cam_geo`` with records of the primitives ``first:last`` this camera can see, nearest
    first, and ``cam_roads`` with the road rectangles ``road_first:road_last`` it can see; returns
    both counts."""
    ox, oy, oz = cam[0], cam[1], cam[2]
    planes = _frustum(cam, focal, -half_w, half_w, -half_h, half_h)
    n = np.int64(0)  # not a literal 0: keeps numba from compiling callees for a Literal[int] too
    for k in range(first, last):
        cx, cy, cz, hx, hy, hz = _bounding_box(kinds[k], params[k])
        vx, vy, vz = cx - ox, cy - oy, cz - oz
        ex = abs(vx) - hx
        ey = abs(vy) - hy
        ez = abs(vz) - hz
        ex = ex if ex > 0.0 else 0.0
        ey = ey if ey > 0.0 else 0.0
        ez = ez if ez > 0.0 else 0.0
        near = math.sqrt(ex * ex + ey * ey + ez * ez)
        if near > fog_end or not _box_in_frustum(planes, vx, vy, vz, hx, hy, hz):
            continue
        # insertion sort by nearest distance (tens of primitives: cheaper than argsort + gather)
        i = n
        while i > 0 and cam_geo[i - 1, G_NEAR] > near:
            for col in range(G_WIDTH):
                cam_geo[i, col] = cam_geo[i - 1, col]
            i -= 1
        geo = cam_geo[i]
        geo[G_BOX] = vx
        geo[G_BOX + 1] = vy
        geo[G_BOX + 2] = vz
        geo[G_BOX + 3] = hx
        geo[G_BOX + 4] = hy
        geo[G_BOX + 5] = hz
        geo[G_NEAR] = near
        geo[G_KIND] = kinds[k]
        geo[G_INDEX] = k
        for col in range(3):
            geo[G_ALBEDO + col] = colours[k, col]
        _relative_params(kinds[k], params[k], ox, oy, oz, geo[G_REL:])
        n += 1
    # a road entirely beyond fog_end (horizontally) only ever shows fully fogged ground
    n_roads = np.int64(0)
    for r in range(road_first, road_last):
        ex = max(roads[r, 0] - ox, 0.0, ox - roads[r, 2])
        ey = max(roads[r, 1] - oy, 0.0, oy - roads[r, 3])
        if ex * ex + ey * ey <= fog_end * fog_end:
            for col in range(4):
                cam_roads[n_roads, col] = roads[r, col]
            n_roads += 1
    return n, n_roads


@njit(parallel=True, fastmath=True, cache=True)
def _cull_cameras(kinds, params, colours, offsets, roads, road_offsets, scalars, scene_index, cams, focal,
                  height, width):
    """Per camera, the primitives and roads it can see at all (bounding box within fog_end and the
    frustum): ``cam_geo`` (B, N, G_WIDTH), ``cam_n`` (B,), ``cam_roads`` (B, M, 4), ``cam_nroads`` (B,)."""
    n_cams = cams.shape[0]
    max_prims = 1
    max_roads = 1
    for s in range(offsets.shape[0] - 1):
        max_prims = max(max_prims, offsets[s + 1] - offsets[s])
        max_roads = max(max_roads, road_offsets[s + 1] - road_offsets[s])
    cam_geo = np.empty((n_cams, max_prims, G_WIDTH))
    cam_n = np.zeros(n_cams, np.int64)
    cam_roads = np.empty((n_cams, max_roads, 4))
    cam_nroads = np.zeros(n_cams, np.int64)
    for cam in prange(n_cams):
        s = scene_index[cam]
        cam_n[cam], cam_nroads[cam] = _cull_camera(
            kinds, params, colours, roads, offsets[s], offsets[s + 1], road_offsets[s], road_offsets[s + 1],
            cams[cam], focal, 0.5 * width, 0.5 * height, scalars[s, 3], cam_geo[cam], cam_roads[cam],
        )
    return cam_geo, cam_n, cam_roads, cam_nroads


@njit(cache=True, fastmath=True)
def _render_tile(geo, n_cam, cam_roads, n_roads, style, cam, focal, i0, j0, out):
    """Trace, shade and write the TILE x TILE pixels from (i0, j0) of one camera's (H, W, 3) frame,
    testing only the camera's primitive records ``geo[:n_cam]`` that meet the tile's frustum."""
    height, width = out.shape[0], out.shape[1]
    half_w = 0.5 * width
    half_h = 0.5 * height
    i1 = min(i0 + TILE, height)
    j1 = min(j0 + TILE, width)
    local = np.empty(max(n_cam, 1), np.int32)
    n_local = np.int64(0)
    planes = _frustum(cam, focal, j0 - half_w, j1 - half_w, i0 - half_h, i1 - half_h)
    for m in range(n_cam):
        if _box_in_frustum(planes, geo[m, 0], geo[m, 1], geo[m, 2], geo[m, 3], geo[m, 4], geo[m, 5]):
            local[n_local] = m
            n_local += 1
    for i in range(i0, i1):
        py = i + 0.5 - half_h
        for j in range(j0, j1):
            px = j + 0.5 - half_w
            dx = focal * cam[3] + px * cam[6] - py * cam[9]
            dy = focal * cam[4] + px * cam[7] - py * cam[10]
            dz = focal * cam[5] + px * cam[8] - py * cam[11]
            norm = math.sqrt(dx * dx + dy * dy + dz * dz)
            r, g, b = _shade_ray(geo, local, n_local, cam_roads, n_roads, style, cam[0], cam[1], cam[2],
                                 dx / norm, dy / norm, dz / norm)
            out[i, j, 0] = _to_u8(r)
            out[i, j, 1] = _to_u8(g)
            out[i, j, 2] = _to_u8(b)


@njit(parallel=True, fastmath=True, cache=True)
def _render_tiles(cam_geo, cam_n, cam_roads, cam_nroads, style, scene_index, cams, focal, order, out):
    """Fill ``out`` (B, H, W, 3) uint8, one parallel task per tile; ``order`` permutes the tasks."""
    n_cams, height, width = out.shape[0], out.shape[1], out.shape[2]
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = tiles_x * ((height + TILE - 1) // TILE)
    for task in prange(n_cams * n_tiles):
        job = order[task]
        cam = job // n_tiles
        tile = job % n_tiles
        _render_tile(cam_geo[cam], cam_n[cam], cam_roads[cam], cam_nroads[cam], style[scene_index[cam]],
                     cams[cam], focal, (tile // tiles_x) * TILE, (tile % tiles_x) * TILE, out[cam])


def _cuda_pixel_kernel(cam_geo, cam_n, cam_roads, cam_nroads, style, scene_index, cams, focal, local, out):
    """CUDA kernel (compiled by :func:`_render_cuda` on first use): one thread per pixel of ``out``."""
    pixel = cuda.grid(1)
    height, width = out.shape[1], out.shape[2]
    if pixel >= out.shape[0] * height * width:
        return
    cam = pixel // (height * width)
    i = (pixel // width) % height
    j = pixel % width
    px = j + 0.5 - 0.5 * width
    py = i + 0.5 - 0.5 * height
    c = cams[cam]
    dx = focal * c[3] + px * c[6] - py * c[9]
    dy = focal * c[4] + px * c[7] - py * c[10]
    dz = focal * c[5] + px * c[8] - py * c[11]
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    r, g, b = _shade_ray(cam_geo[cam], local, cam_n[cam], cam_roads[cam], cam_nroads[cam], style[scene_index[cam]],
                         c[0], c[1], c[2], dx / norm, dy / norm, dz / norm)
    out[cam, i, j, 0] = _to_u8(r)
    out[cam, i, j, 1] = _to_u8(g)
    out[cam, i, j, 2] = _to_u8(b)


_CUDA_KERNEL = None
CUDA_THREADS = 128  # threads per block


def _render_cuda(cam_geo, cam_n, cam_roads, cam_nroads, style, scene_index, cams, focal, out) -> np.ndarray:
    """The numba.cuda path: one GPU thread per pixel over the CPU-culled per-camera records (no
    per-tile culling; the records are sorted nearest first, so rays still stop early)."""
    global _CUDA_KERNEL
    if _CUDA_KERNEL is None:
        _CUDA_KERNEL = cuda.jit(fastmath=True)(_cuda_pixel_kernel)
    local = np.arange(max(cam_geo.shape[1], 1), dtype=np.int32)
    d_out = cuda.device_array(out.shape, np.uint8)
    _CUDA_KERNEL[_cdiv(out.size // 3, CUDA_THREADS), CUDA_THREADS](
        cuda.to_device(cam_geo), cuda.to_device(cam_n), cuda.to_device(cam_roads), cuda.to_device(cam_nroads),
        cuda.to_device(style), cuda.to_device(scene_index), cuda.to_device(cams), focal, cuda.to_device(local),
        d_out,
    )
    return d_out.copy_to_host()


def numba_threads() -> int:
    """Threads the numba kernel runs on (numba's default: one per core)."""
    return int(numba.get_num_threads())
