"""Render a grid of sample frames from procedural outdoor and indoor scenes into one PNG.

    python benchmarks/render_frames.py --out frames.png [--size 96] [--seed 0]

Rows: outdoor scenes (seeds seed, seed + 1) then indoor ones; columns: poses spread around the
scene's open area at several headings. A quick look shows the camera convention, shading, fog and
the scene kinds; docs/envs.md's frame picture comes from here.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from sb3_worldvln.envs.procgen import make_indoor_scene, make_outdoor_scene, sample_free_positions
from sb3_worldvln.envs.render import Renderer


def frame_grid(size: int, seed: int, columns: int = 6) -> np.ndarray:
    """(rows * size, columns * size, 3) uint8 RGB grid of frames."""
    renderer = Renderer(size, size)
    rows = []
    for make, z_range in ((make_outdoor_scene, (2.0, 6.0)), (make_indoor_scene, (1.0, 1.8))):
        for s in (seed, seed + 1):
            scene = make(s)
            rng = np.random.default_rng(s)
            xyz = sample_free_positions(scene, rng, columns, z_range)
            yaw = np.linspace(0.0, 2.0 * np.pi, columns, endpoint=False)
            poses = np.c_[xyz[:, :3], yaw]
            rows.append(np.concatenate(list(renderer.render_scene(scene, poses)), axis=1))
    return np.concatenate(rows, axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="frames.png", help="PNG file to write (%(default)s)")
    parser.add_argument("--size", type=int, default=96, help="frame side, pixels (%(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="first scene seed (%(default)s)")
    args = parser.parse_args()
    grid = frame_grid(args.size, args.seed)
    cv2.imwrite(args.out, cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]})")


if __name__ == "__main__":
    main()
