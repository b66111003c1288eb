"""Camera sources for :class:`MAVLinkVecEnv`: OpenCV capture and a simulated camera.

Both return ``(H, W, 3) uint8`` RGB frames at the model's resolution through :meth:`read`, which
raises :class:`CameraError` rather than hand the policy a stale picture.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import cv2
import numpy as np


class CameraError(RuntimeError):
    """No fresh frame: the camera is missing, closed, or stalled."""


class OpenCVCamera:
    """A V4L2 device index, a video file or an RTSP/HTTP URL, read in a thread that keeps only the
    newest frame and its ``time.monotonic()`` timestamp (so a slow policy never sees a backlog).

    :param source: device index (``0`` or ``"0"``), file path, or URL.
    :param height, width: output size, pixels (frames are resized with INTER_AREA).
    :param max_age_s: :meth:`read` rejects frames older than this, seconds.
    :param open_timeout_s: :meth:`start` waits this long for the first frame.
    :param loop: rewind a video file at its end (for dry runs); otherwise the end is a stall.
    """

    def __init__(self, source: int | str, height: int, width: int, max_age_s: float = 0.5,
                 open_timeout_s: float = 5.0, loop: bool = False) -> None:
        if not (16 <= height <= 4096 and 16 <= width <= 4096):
            raise ValueError(f"camera size {height}x{width} is out of range; valid: 16 to 4096")
        if not max_age_s > 0:
            raise ValueError(f"max_age_s={max_age_s} must be > 0")
        self.source = int(source) if isinstance(source, str) and source.isdigit() else source
        self.size = (int(height), int(width))
        self.max_age_s = max_age_s
        self.open_timeout_s = open_timeout_s
        self.loop = loop
        self._lock = threading.Lock()
        self._frame: np.ndarray | None = None
        self._stamp = -np.inf
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cap: cv2.VideoCapture | None = None
        self._period = 0.0

    def start(self) -> OpenCVCamera:
        """Open the source and wait for its first frame.

        :raises CameraError: cannot open, or no frame within ``open_timeout_s``.
        """
        self._cap = cv2.VideoCapture(self.source)
        if not self._cap.isOpened():
            raise CameraError(f"cannot open camera source {self.source!r} (no such device, file or stream)")
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        is_file = isinstance(self.source, str) and "://" not in self.source
        self._period = 1.0 / fps if is_file and fps and fps > 0 else 0.0  # play files in real time
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.source}", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.open_timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self._frame is not None:
                    return self
            time.sleep(0.005)
        self.close()
        raise CameraError(f"camera {self.source!r} opened but gave no frame within {self.open_timeout_s} s")

    def _run(self) -> None:
        while not self._stop.is_set():
            ok, bgr = self._cap.read()
            if not ok:
                if self.loop and self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0):
                    continue
                self._stop.wait(0.05)  # a stall: frames age until read() rejects them
                continue
            rgb = cv2.cvtColor(cv2.resize(bgr, self.size[::-1], interpolation=cv2.INTER_AREA),
                               cv2.COLOR_BGR2RGB)
            with self._lock:
                self._frame, self._stamp = rgb, time.monotonic()
            if self._period:
                self._stop.wait(self._period)

    def read(self) -> tuple[np.ndarray, float]:
        """The newest frame ``(H, W, 3) uint8`` RGB and its timestamp.

        :raises CameraError: the newest frame is older than ``max_age_s``, or none came yet.
        """
        with self._lock:
            frame, stamp = self._frame, self._stamp
        age = time.monotonic() - stamp
        if frame is None or age > self.max_age_s:
            raise CameraError(f"camera {self.source!r}: newest frame is {age:.2f} s old "
                              f"(limit {self.max_age_s} s)")
        return frame.copy(), stamp

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._cap is not None:
            self._cap.release()


class SimulatedCamera:
    """Renders a simulator scene at the vehicle's reported pose.

    :param pose_fn: returns the vehicle's world pose ``(4,)`` x east, y north, z up, yaw ccw from east
        (the env converts LOCAL_NED telemetry with :func:`~.geometry.ned_to_enu`), or None when unknown.
    :param scene: a :class:`~sb3_worldvln.envs.scene.Scene`; default
        ``procgen.make_outdoor_scene(seed)``.
    :param renderer: an object with ``render_scene(scene, poses (B, 4)) -> (B, H, W, 3) uint8``;
        default :class:`~sb3_worldvln.envs.render.Renderer` of the given size.
    """

    def __init__(self, pose_fn: Callable[[], np.ndarray | None], height: int = 64, width: int = 64,
                 scene=None, renderer=None, seed: int = 0, fov_deg: float = 90.0,
                 pitch_deg: float = -15.0) -> None:
        if renderer is None:
            from sb3_worldvln.envs.render import Renderer

            renderer = Renderer(height=height, width=width, fov_deg=fov_deg, pitch_deg=pitch_deg)
        if scene is None:
            from sb3_worldvln.envs.procgen import make_outdoor_scene

            scene = make_outdoor_scene(seed)
        self.pose_fn = pose_fn
        self.scene = scene
        self.renderer = renderer
        # render once now: a JIT compile later would hold the GIL for seconds and starve the link's
        # I/O thread (the supervisor would rightly call that a link loss)
        renderer.render_scene(scene, np.array([[0.0, 0.0, 2.0, 0.0]]))

    def start(self) -> SimulatedCamera:
        return self

    def read(self) -> tuple[np.ndarray, float]:
        pose = self.pose_fn()
        if pose is None or not np.isfinite(pose).all():
            raise CameraError("simulated camera: the vehicle pose is unknown")
        frame = self.renderer.render_scene(self.scene, np.asarray(pose, dtype=np.float64)[None])[0]
        return np.ascontiguousarray(frame, dtype=np.uint8), time.monotonic()

    def close(self) -> None:
        pass


def open_camera(source: int | str, height: int, width: int, **kwargs) -> OpenCVCamera:
    """An :class:`OpenCVCamera` started on ``source``."""
    return OpenCVCamera(source, height, width, **kwargs).start()
