"""``sb3-worldvln bench render``: renderer frames/s beside the numpy reference, same scene, same process.

Records (one per resolution and batch size): ``resolution`` [H, W], ``batch``, ``backend``,
``frames_per_s``, ``reference_frames_per_s`` (the vectorised numpy renderer), ``speedup``,
``primitives``, ``scene`` (which scene was drawn), ``threads``, ``threading_layer`` (numba's: "tbb"
copes far better than "omp" with a machine whose cores are busy with other work) and ``first_call_s``
(the first call in this process: JIT compilation, or loading numba's on-disk cache).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sb3_worldvln.bench.common import best_rate, print_table, write_json

COLUMNS = ("resolution", "batch", "backend", "primitives", "frames_per_s", "reference_frames_per_s",
           "speedup")


def resolution_list(text: str) -> list[tuple[int, int]]:
    """``"64x64,96x48"`` -> [(64, 64), (96, 48)] (H, W); argparse's error names the bad entry."""
    resolutions = []
    for entry in text.split(","):
        parts = entry.lower().split("x")
        if len(parts) != 2 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
            raise argparse.ArgumentTypeError(f"{entry!r} is not HxW with positive integers (e.g. 64x64,96x96)")
        resolutions.append((int(parts[0]), int(parts[1])))
    return resolutions


def batch_list(text: str) -> list[int]:
    """``"1,16,64"`` -> [1, 16, 64]; argparse's error names the bad entry."""
    if not all(entry.strip().isdigit() and int(entry) > 0 for entry in text.split(",")):
        raise argparse.ArgumentTypeError(f"{text!r} is not comma-separated positive integers (e.g. 1,16,64)")
    return [int(entry) for entry in text.split(",")]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--resolutions", type=resolution_list, default="64x64,96x96",
                        help="comma-separated HxW (%(default)s)")
    parser.add_argument("--batches", type=batch_list, default="1,16,64",
                        help="comma-separated batch sizes (%(default)s)")
    parser.add_argument("--backend", default="numba", choices=("numba", "cuda"), help="renderer under test")
    parser.add_argument("--seed", type=int, default=0, help="scene and pose seed (%(default)s)")
    parser.add_argument("--min-time", type=float, default=0.3, help="seconds per timed repeat (%(default)s)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats, best kept (%(default)s)")
    parser.add_argument("--no-reference", action="store_true", help="skip the (slow) numpy reference")


def benchmark_scene(seed: int):
    """The default outdoor scene and a name for the record; a built-in city block if procgen is absent."""
    try:
        from sb3_worldvln.envs.procgen import make_outdoor_scene
    except ImportError:
        return _builtin_scene(seed), f"builtin city block (seed {seed}; envs.procgen unavailable)"
    return make_outdoor_scene(seed), f"procgen.make_outdoor_scene({seed})"


def benchmark_poses(scene, n: int, seed: int) -> np.ndarray:
    """(n, 4) camera poses inside the scene's flyable bounds at 1.5 to 8 m, any heading."""
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = (float(v) for v in scene.bounds)
    return np.c_[rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(1.5, 8.0, n),
                 rng.uniform(-np.pi, np.pi, n)]


def run(args: argparse.Namespace) -> int:
    import numba

    from sb3_worldvln.envs.render import Renderer, numba_threads

    resolutions, batches = args.resolutions, args.batches
    scene, scene_name = benchmark_scene(args.seed)
    poses = benchmark_poses(scene, max(batches), args.seed + 1)
    records = []
    for height, width in resolutions:
        fast = Renderer(height, width, backend=args.backend)
        start = time.perf_counter()
        fast.render_scene(scene, poses[:1])
        first_call_s = time.perf_counter() - start
        reference = Renderer(height, width, backend="numpy")
        for batch in batches:
            rate, ref_rate = _measure(fast, None if args.no_reference else reference, scene, poses[:batch],
                                      args.min_time, args.repeats)
            records.append({
                "resolution": [height, width],
                "batch": batch,
                "backend": args.backend,
                "frames_per_s": rate,
                "reference_frames_per_s": ref_rate,
                "speedup": rate / ref_rate if ref_rate else None,
                "primitives": scene.num_primitives,
                "scene": scene_name,
                "threads": numba_threads(),
                "threading_layer": numba.threading_layer(),
                "first_call_s": first_call_s,
            })
            ref_text = f"{ref_rate:,.0f}" if ref_rate else "-"
            print(f"{height}x{width} B={batch}: {rate:,.0f} frames/s (numpy {ref_text})", flush=True)
    print_table(records, COLUMNS)
    write_json(args.json, records)
    return 0


def _measure(fast, reference, scene, poses: np.ndarray, min_time: float, repeats: int):
    """(frames/s of ``fast``, frames/s of ``reference`` or None), after checking they agree."""
    if reference is not None:
        # the fast renderer must draw what the reference draws before its speed means anything
        expected = reference.render_scene(scene, poses).astype(int)
        diff = np.abs(fast.render_scene(scene, poses) - expected).max()
        if diff > 1:
            raise RuntimeError(f"{fast.backend} differs from the numpy reference by {diff} "
                               f"({fast.height}x{fast.width}, B={len(poses)})")
    rate = best_rate(lambda: fast.render_scene(scene, poses).shape[0], min_time, repeats)
    if reference is None:
        return rate, None
    # the reference is ~50x slower: two short repeats time it well enough
    return rate, best_rate(lambda: reference.render_scene(scene, poses).shape[0], 0.2, 2)


def _builtin_scene(seed: int):
    """About 45 primitives on a road crossing: buildings, cars, trees, people and landing pads."""
    from sb3_worldvln.envs.scene import COLOURS, SceneBuilder

    rng = np.random.default_rng(seed)
    colours = list(COLOURS.values())
    b = SceneBuilder()
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):  # a building block in each quadrant
        for _ in range(4):
            half = rng.uniform(2.0, 5.0, 3)
            half[2] = rng.uniform(3.0, 12.0)
            centre = (sx * rng.uniform(12, 28), sy * rng.uniform(12, 28), half[2])
            b.box(centre, half, colours[rng.integers(8)])
    for _ in range(8):  # cars on the roads
        along_x = rng.random() < 0.5
        along, across = rng.uniform(-25, 25), rng.uniform(-2, 2)
        x, y = (along, across) if along_x else (across, along)
        b.box((x, y, 0.75), (2.0, 0.9, 0.75) if along_x else (0.9, 2.0, 0.75), colours[rng.integers(8)])
    for _ in range(8):  # trees: trunk and crown
        x, y = rng.uniform(-10, 10, 2) + np.sign(rng.uniform(-1, 1, 2)) * 5.0
        b.cylinder(x, y, 0.0, 2.0, 0.25, (0.40, 0.26, 0.13))
        b.sphere((x, y, 3.0), 1.4, COLOURS["green"])
    for _ in range(3):
        x, y = rng.uniform(-9, 9, 2)
        b.disc(x, y, 0.0, 1.5, colours[rng.integers(8)])
    roads = np.array([[-120, -3, 120, 3], [-3, -120, 3, 120]], np.float32)
    return b.build(ground_colour=(0.58, 0.57, 0.54), roads=roads, road_colour=(0.24, 0.24, 0.26),
                   fog_start=30.0, fog_end=110.0, bounds=(-28, 28, -28, 28))
