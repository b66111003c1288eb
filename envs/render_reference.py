"""Reference renderers: a vectorised numpy renderer (the speed baseline) and a per-pixel pure-python
ray caster (the correctness oracle on tiny images).

Both implement exactly the image model documented in :mod:`sb3_worldvln.envs.render`; neither culls,
so the fast kernel's culling is checked against them too. They are written independently of the
numba kernel (only the scene format and the camera convention are shared).
"""

from __future__ import annotations

import math

import numpy as np

from sb3_worldvln.envs.scene import PRIM_BOX, PRIM_CYLINDER, PRIM_DISC, PRIM_SPHERE, Scene, SceneBatch

# Image-model constants, shared with the numba kernel (see the render module docstring).
T_MIN = 1e-4  # metres: hits closer than this along the ray are ignored (no self-hits)
PARALLEL_EPS = 1e-12  # a direction component below this counts as parallel to the axis / plane
DISC_LIFT = 0.01  # metres: discs are drawn this far above their z, so a pad at z = 0 beats the ground
FAR = 1e30  # "no hit yet"


def camera_frames(poses: np.ndarray, pitch_deg: float) -> np.ndarray:
    """Camera origin and axes for each pose.

    :param poses: (B, 4) float (x, y, z, yaw): metres and radians, world frame.
    :param pitch_deg: camera pitch, degrees (negative looks down).
    :return: (B, 12) float64: origin (3), forward (3), right (3), up (3), all unit axes.
    """
    poses = np.asarray(poses, np.float64)
    cy, sy = np.cos(poses[:, 3]), np.sin(poses[:, 3])
    p = math.radians(pitch_deg)
    cp, sp = math.cos(p), math.sin(p)
    zero = np.zeros_like(cy)
    forward = np.stack([cp * cy, cp * sy, sp + zero], axis=1)
    right = np.stack([sy, -cy, zero], axis=1)
    up = np.stack([-sp * cy, -sp * sy, cp + zero], axis=1)
    return np.concatenate([poses[:, :3], forward, right, up], axis=1)


def focal_length(width: int, fov_deg: float) -> float:
    """Pinhole focal length in pixels for a horizontal field of view."""
    return 0.5 * width / math.tan(0.5 * math.radians(fov_deg))


# ---------------------------------------------------------------------------------------------
# Per-pixel pure-python reference.


def reference_render_pixel(
    scene: Scene, pose, row: int, col: int, height: int, width: int, fov_deg: float, pitch_deg: float
) -> np.ndarray:
    """Colour of one pixel, traced with plain python floats: slow, for tests on tiny images only.

    :param pose: (4,) (x, y, z, yaw), metres and radians.
    :param row, col: pixel, row 0 at the top, column 0 at the left.
    :return: (3,) uint8 RGB.
    """
    x, y, z, yaw = (float(v) for v in pose)
    cy, sy = math.cos(yaw), math.sin(yaw)
    p = math.radians(pitch_deg)
    cp, sp = math.cos(p), math.sin(p)
    fwd = (cp * cy, cp * sy, sp)
    right = (sy, -cy, 0.0)
    up = (-sp * cy, -sp * sy, cp)
    focal = 0.5 * width / math.tan(0.5 * math.radians(fov_deg))
    px = col + 0.5 - 0.5 * width
    py = row + 0.5 - 0.5 * height
    d = [focal * fwd[k] + px * right[k] - py * up[k] for k in range(3)]
    norm = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    d = [v / norm for v in d]
    rgb = _trace_python(scene, (x, y, z), d)
    return np.array([int(min(max(c, 0.0), 1.0) * 255.0 + 0.5) for c in rgb], np.uint8)


def reference_render(
    scene: Scene, poses, height: int, width: int, fov_deg: float, pitch_deg: float
) -> np.ndarray:
    """Whole images with :func:`reference_render_pixel`: (B, H, W, 3) uint8. Seconds per tiny image."""
    poses = np.asarray(poses, np.float64).reshape(-1, 4)
    out = np.zeros((poses.shape[0], height, width, 3), np.uint8)
    for b in range(poses.shape[0]):
        for i in range(height):
            for j in range(width):
                out[b, i, j] = reference_render_pixel(scene, poses[b], i, j, height, width, fov_deg,
                                                      pitch_deg)
    return out


def _trace_python(scene: Scene, o, d) -> tuple[float, float, float]:
    fog_start, fog_end = float(scene.fog_start), float(scene.fog_end)
    best_t, best_normal, best_albedo = FAR, None, None
    for k in range(scene.num_primitives):
        hit = _intersect_python(int(scene.prim_kind[k]), [float(v) for v in scene.prim_params[k]], o, d)
        if hit is not None and hit[0] < fog_end and hit[0] < best_t:
            best_t, best_normal = hit
            best_albedo = [float(c) for c in scene.prim_colour[k]]
    if o[2] > 0.0 and d[2] < -PARALLEL_EPS:
        t = -o[2] / d[2]
        if t < best_t:
            best_t, best_normal = t, (0.0, 0.0, 1.0)
            best_albedo = _ground_albedo(scene, o[0] + t * d[0], o[1] + t * d[1])
    if best_normal is None:
        s = min(max(d[2], 0.0), 1.0)
        return tuple(float(h) + (float(zn) - float(h)) * s
                     for h, zn in zip(scene.sky_horizon, scene.sky_zenith))
    light = [float(v) for v in scene.light_dir]
    lam = max(0.0, sum(n * li for n, li in zip(best_normal, light)))
    shade = float(scene.ambient) + (1.0 - float(scene.ambient)) * lam
    fog = min(max((best_t - fog_start) / (fog_end - fog_start), 0.0), 1.0)
    return tuple(a * shade + (float(f) - a * shade) * fog for a, f in zip(best_albedo, scene.fog_colour))


def _ground_albedo(scene: Scene, gx: float, gy: float) -> list[float]:
    for x0, y0, x1, y1 in scene.roads.tolist():
        if x0 <= gx <= x1 and y0 <= gy <= y1:
            return [float(c) for c in scene.road_colour]
    tile = float(scene.ground_tile)
    parity = (math.floor(gx / tile) + math.floor(gy / tile)) % 2
    factor = 1.0 + float(scene.ground_contrast) if parity == 0 else 1.0 - float(scene.ground_contrast)
    return [float(c) * factor for c in scene.ground_colour]


def _intersect_python(kind: int, q: list[float], o, d):
    """Nearest hit ``(t, normal)`` with t > T_MIN, the normal facing the ray; ``None`` on a miss."""
    if kind == PRIM_BOX:
        t_near, t_far, ax_near, ax_far = -FAR, FAR, -1, -1
        for a in range(3):
            lo, hi = q[a] - q[3 + a], q[a] + q[3 + a]
            if abs(d[a]) < PARALLEL_EPS:
                if o[a] < lo or o[a] > hi:
                    return None
                continue
            t1, t2 = (lo - o[a]) / d[a], (hi - o[a]) / d[a]
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > t_near:
                t_near, ax_near = t1, a
            if t2 < t_far:
                t_far, ax_far = t2, a
        if t_far < t_near:
            return None
        if t_near > T_MIN:
            t, axis = t_near, ax_near
        elif t_far > T_MIN:
            t, axis = t_far, ax_far
        else:
            return None
        normal = [0.0, 0.0, 0.0]
        normal[axis] = -1.0 if d[axis] > 0 else 1.0  # the hit face, seen from the ray's side
        return t, tuple(normal)
    if kind == PRIM_CYLINDER:
        cx, cy, z0, z1, r = q[:5]
        ox, oy = o[0] - cx, o[1] - cy
        best = None
        a = d[0] * d[0] + d[1] * d[1]
        if a > PARALLEL_EPS:
            b = ox * d[0] + oy * d[1]
            c = ox * ox + oy * oy - r * r
            disc = b * b - a * c
            if disc >= 0.0:
                s = math.sqrt(disc)
                for t in ((-b - s) / a, (-b + s) / a):
                    zt = o[2] + t * d[2]
                    if t > T_MIN and z0 <= zt <= z1:
                        nx, ny = (ox + t * d[0]) / r, (oy + t * d[1]) / r
                        if nx * d[0] + ny * d[1] > 0.0:
                            nx, ny = -nx, -ny
                        best = (t, (nx, ny, 0.0))
                        break
        if abs(d[2]) > PARALLEL_EPS:
            for zc in (z0, z1):
                t = (zc - o[2]) / d[2]
                if t > T_MIN and (best is None or t < best[0]):
                    hx, hy = ox + t * d[0], oy + t * d[1]
                    if hx * hx + hy * hy <= r * r:
                        best = (t, (0.0, 0.0, -1.0 if d[2] > 0 else 1.0))
        return best
    if kind == PRIM_SPHERE:
        ocx, ocy, ocz = o[0] - q[0], o[1] - q[1], o[2] - q[2]
        r = q[3]
        b = ocx * d[0] + ocy * d[1] + ocz * d[2]
        c = ocx * ocx + ocy * ocy + ocz * ocz - r * r
        disc = b * b - c
        if disc < 0.0:
            return None
        s = math.sqrt(disc)
        t = -b - s
        if t <= T_MIN:
            t = -b + s
            if t <= T_MIN:
                return None
        n = [(ocx + t * d[0]) / r, (ocy + t * d[1]) / r, (ocz + t * d[2]) / r]
        if n[0] * d[0] + n[1] * d[1] + n[2] * d[2] > 0.0:
            n = [-v for v in n]
        return t, tuple(n)
    if kind == PRIM_DISC:
        if d[2] >= -PARALLEL_EPS:
            return None  # single-sided: seen from above only
        t = (q[2] + DISC_LIFT - o[2]) / d[2]
        if t <= T_MIN:
            return None
        hx, hy = o[0] + t * d[0] - q[0], o[1] + t * d[1] - q[1]
        if hx * hx + hy * hy > q[3] * q[3]:
            return None
        return t, (0.0, 0.0, 1.0)
    raise ValueError(f"unknown primitive kind {kind}")


# ---------------------------------------------------------------------------------------------
# Vectorised numpy renderer.


def render_numpy(
    batch: SceneBatch, scene_index: np.ndarray, cams: np.ndarray, height: int, width: int, focal: float
) -> np.ndarray:
    """Render with whole-image numpy array operations, one primitive at a time, no culling.

    :param scene_index: (B,) int scene of each camera.
    :param cams: (B, 12) float64 camera frames from :func:`camera_frames`.
    :return: (B, H, W, 3) uint8.
    """
    n_cams = cams.shape[0]
    out = np.empty((n_cams, height, width, 3), np.uint8)
    px = np.arange(width) + 0.5 - 0.5 * width
    py = np.arange(height) + 0.5 - 0.5 * height
    for s in np.unique(scene_index):
        sel = np.nonzero(scene_index == s)[0]
        c = cams[sel]
        # (n, H, W, 3) ray directions
        d = (focal * c[:, None, None, 3:6] + px[None, None, :, None] * c[:, None, None, 6:9]
             - py[None, :, None, None] * c[:, None, None, 9:12])
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        d = d.reshape(-1, 3)
        o = np.repeat(c[:, :3], height * width, axis=0)
        rgb = _shade_numpy(batch, int(s), o, d)
        out[sel] = (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8).reshape(len(sel), height, width, 3)
    return out


def _shade_numpy(batch: SceneBatch, s: int, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    n_rays = d.shape[0]
    ground_tile, contrast, fog_start, fog_end, ambient = (float(v) for v in batch.scalars[s])
    best_t = np.full(n_rays, FAR)
    normal = np.zeros((n_rays, 3))
    albedo = np.zeros((n_rays, 3))
    hit = np.zeros(n_rays, bool)
    for k in range(int(batch.offsets[s]), int(batch.offsets[s + 1])):
        t, nrm = _intersect_numpy(int(batch.prim_kind[k]), batch.prim_params[k].astype(np.float64), o, d)
        better = (t < best_t) & (t < fog_end)
        best_t = np.where(better, t, best_t)
        normal[better] = nrm[better]
        albedo[better] = batch.prim_colour[k]
        hit |= better
    # ground plane
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where((o[:, 2] > 0.0) & (d[:, 2] < -PARALLEL_EPS), -o[:, 2] / d[:, 2], FAR)
    ground = tg < best_t
    gx, gy = o[:, 0] + tg * d[:, 0], o[:, 1] + tg * d[:, 1]
    parity = (np.floor(gx[ground] / ground_tile) + np.floor(gy[ground] / ground_tile)) % 2
    factor = np.where(parity == 0, 1.0 + contrast, 1.0 - contrast)
    g_albedo = factor[:, None] * batch.ground_colour[s].astype(np.float64)
    on_road = np.zeros(int(ground.sum()), bool)
    for x0, y0, x1, y1 in batch.roads[batch.road_offsets[s]:batch.road_offsets[s + 1]].astype(np.float64):
        on_road |= (gx[ground] >= x0) & (gx[ground] <= x1) & (gy[ground] >= y0) & (gy[ground] <= y1)
    g_albedo[on_road] = batch.road_colour[s]
    albedo[ground] = g_albedo
    normal[ground] = (0.0, 0.0, 1.0)
    best_t = np.where(ground, tg, best_t)
    hit |= ground
    # shading, fog, sky
    # an explicit sum, not a matmul: BLAS threads would compete with the renderer's own threads
    lam = np.maximum((normal * batch.light_dir[s].astype(np.float64)).sum(axis=1), 0.0)
    colour = albedo * (ambient + (1.0 - ambient) * lam)[:, None]
    fog = np.clip((best_t - fog_start) / (fog_end - fog_start), 0.0, 1.0)[:, None]
    colour = colour + (batch.fog_colour[s].astype(np.float64) - colour) * fog
    sky_s = np.clip(d[:, 2], 0.0, 1.0)[:, None]
    horizon = batch.sky_horizon[s].astype(np.float64)
    sky = horizon + (batch.sky_zenith[s].astype(np.float64) - horizon) * sky_s
    return np.where(hit[:, None], colour, sky)


def _intersect_numpy(kind: int, q: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hit distance (FAR on a miss) and the ray-facing normal of one primitive for all rays."""
    n_rays = d.shape[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        if kind == PRIM_BOX:
            t_near = np.full(n_rays, -FAR)
            t_far = np.full(n_rays, FAR)
            ax_near = np.zeros(n_rays, np.int64)
            ax_far = np.zeros(n_rays, np.int64)
            miss = np.zeros(n_rays, bool)
            for a in range(3):
                lo, hi = q[a] - q[3 + a], q[a] + q[3 + a]
                parallel = np.abs(d[:, a]) < PARALLEL_EPS
                miss |= parallel & ((o[:, a] < lo) | (o[:, a] > hi))
                t1, t2 = (lo - o[:, a]) / d[:, a], (hi - o[:, a]) / d[:, a]
                t1, t2 = np.minimum(t1, t2), np.maximum(t1, t2)
                upd = ~parallel & (t1 > t_near)
                t_near, ax_near = np.where(upd, t1, t_near), np.where(upd, a, ax_near)
                upd = ~parallel & (t2 < t_far)
                t_far, ax_far = np.where(upd, t2, t_far), np.where(upd, a, ax_far)
            miss |= t_far < t_near
            use_near = t_near > T_MIN
            t = np.where(use_near, t_near, t_far)
            axis = np.where(use_near, ax_near, ax_far)
            t = np.where(miss | (t <= T_MIN), FAR, t)
            normal = np.zeros((n_rays, 3))
            rows = np.arange(n_rays)
            normal[rows, axis] = np.where(d[rows, axis] > 0, -1.0, 1.0)
            return t, normal
        if kind == PRIM_CYLINDER:
            cx, cy, z0, z1, r = q[:5]
            ox, oy = o[:, 0] - cx, o[:, 1] - cy
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = ox * d[:, 0] + oy * d[:, 1]
            c = ox * ox + oy * oy - r * r
            disc = b * b - a * c
            ok = (a > PARALLEL_EPS) & (disc >= 0.0)
            s = np.sqrt(np.where(ok, disc, 0.0))
            t = np.full(n_rays, FAR)
            for root in ((-b + s) / a, (-b - s) / a):  # far root first so the near one overrides
                zt = o[:, 2] + root * d[:, 2]
                t = np.where(ok & (root > T_MIN) & (zt >= z0) & (zt <= z1), root, t)
            nx, ny = (ox + t * d[:, 0]) / r, (oy + t * d[:, 1]) / r
            flip = np.where(nx * d[:, 0] + ny * d[:, 1] > 0.0, -1.0, 1.0)
            normal = np.stack([nx * flip, ny * flip, np.zeros(n_rays)], axis=1)
            cap_ok = np.abs(d[:, 2]) > PARALLEL_EPS
            for zc in (z0, z1):
                tc = (zc - o[:, 2]) / d[:, 2]
                hx, hy = ox + tc * d[:, 0], oy + tc * d[:, 1]
                cap = cap_ok & (tc > T_MIN) & (tc < t) & (hx * hx + hy * hy <= r * r)
                t = np.where(cap, tc, t)
                normal[cap] = 0.0
                normal[cap, 2] = np.where(d[cap, 2] > 0, -1.0, 1.0)
            return t, normal
        if kind == PRIM_SPHERE:
            oc = o - q[:3]
            r = q[3]
            b = np.einsum("ij,ij->i", oc, d)
            c = np.einsum("ij,ij->i", oc, oc) - r * r
            disc = b * b - c
            ok = disc >= 0.0
            s = np.sqrt(np.where(ok, disc, 0.0))
            t = np.where(-b - s > T_MIN, -b - s, -b + s)
            t = np.where(ok & (t > T_MIN), t, FAR)
            normal = (oc + t[:, None] * d) / r
            flip = np.where(np.einsum("ij,ij->i", normal, d) > 0.0, -1.0, 1.0)
            return t, normal * flip[:, None]
        if kind == PRIM_DISC:
            t = (q[2] + DISC_LIFT - o[:, 2]) / d[:, 2]
            hx, hy = o[:, 0] + t * d[:, 0] - q[0], o[:, 1] + t * d[:, 1] - q[1]
            ok = (d[:, 2] < -PARALLEL_EPS) & (t > T_MIN) & (hx * hx + hy * hy <= q[3] * q[3])
            normal = np.zeros((n_rays, 3))
            normal[:, 2] = 1.0
            return np.where(ok, t, FAR), normal
    raise ValueError(f"unknown primitive kind {kind}")
