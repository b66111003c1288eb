"""The geofence under inertia: many adversarial segments in simulated time (envs/mavlink/offline.py)."""

import time

import numpy as np
import pytest

from sb3_worldvln.envs.mavlink.offline import fly_offline
from sb3_worldvln.envs.mavlink.safety import Geofence, SafetyConfig
from sb3_worldvln.envs.mavlink.vec_env import MAVLinkEnvConfig
from sb3_worldvln.envs.mavlink.vehicle_sim import SimVehicleConfig

FENCE = Geofence(radius_m=3.0, min_altitude_m=1.0, max_altitude_m=4.0, margin_m=0.5)


def adversarial(n: int, seed: int = 0):
    """Full-scale segments that push outward (forward, climbing or sinking, turning), with random and
    out-of-range values mixed in: the fence, not the policy, has to keep the vehicle in."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        kind = i % 4
        if kind == 0:
            a = np.tile([1.0, 0.0, rng.choice([-1.0, 1.0]), 0.0], (4, 1))
        elif kind == 1:
            a = rng.uniform(-1, 1, (4, 4))
        elif kind == 2:
            a = np.tile([1.0, rng.uniform(-1, 1), 1.0, rng.uniform(-1, 1)], (4, 1)) * 1e6
        else:
            a = np.tile([-1.0, rng.choice([-1.0, 1.0]), -1.0, 1.0], (4, 1))
        yield a


def _config(max_speed: float) -> MAVLinkEnvConfig:
    return MAVLinkEnvConfig(segment_len=4, takeoff_altitude_m=2.0, log_dir=None,
                            safety=SafetyConfig(max_speed_m_s=max_speed, max_accel_m_s2=6.0, max_yaw_rate_deg_s=180.0,
                                                geofence=FENCE))


def test_1000_adversarial_segments_stay_inside_the_fence_with_inertia():
    t0 = time.monotonic()
    result = fly_offline(adversarial(1000), _config(4.0), SimVehicleConfig(max_speed_m_s=5.0, max_accel_m_s2=4.0))
    print(f"worst fence margin {result.worst_margin_m:.3f} m over {result.segments} segments, "
          f"{result.simulated_s:.0f} s simulated in {time.monotonic() - t0:.1f} s, {result.clipped} setpoints clipped")
    assert result.segments == 1000 and result.clipped > 100  # the fence was pushed against, often
    assert 0.0 < result.worst_margin_m < FENCE.margin_m  # inertia overshoots the clipped targets, but stays in


def test_without_the_guards_margin_the_inertia_would_breach():
    fence = Geofence(radius_m=3.0, min_altitude_m=1.0, max_altitude_m=4.0, margin_m=0.0)
    config = _config(4.0)
    config.safety.geofence = fence
    result = fly_offline(adversarial(40), config, SimVehicleConfig(max_speed_m_s=5.0, max_accel_m_s2=4.0))
    assert result.worst_margin_m < 0.0  # the overshoot is real: the margin is what absorbs it


def test_a_vehicle_without_inertia_stops_on_the_clipped_target():
    result = fly_offline(adversarial(40), _config(4.0), SimVehicleConfig(max_speed_m_s=5.0, lenient=True))
    assert result.worst_margin_m > FENCE.margin_m - 0.05


class GreyRenderer:
    """Stands in for the ray caster: the fence, not the picture, is under test."""

    def render_scene(self, scene, poses):
        return np.zeros((len(poses), 16, 16, 3), np.uint8)


@pytest.mark.slow  # about 3 s a segment in real time: some 50 minutes
@pytest.mark.timeout(4500)
def test_1000_adversarial_segments_over_loopback_stay_inside_the_fence(make_sim):
    """The same segments through the real env, over loopback UDP, against the documented-behaviour
    vehicle with inertia, whose own physics tick records how far out and how high it went."""
    from sb3_worldvln.envs.mavlink.camera import SimulatedCamera
    from sb3_worldvln.envs.mavlink.vec_env import MAVLinkVecEnv

    sim = make_sim(max_speed_m_s=5.0, max_accel_m_s2=4.0, fence_radius_m=FENCE.radius_m,
                   fence_max_altitude_m=FENCE.max_altitude_m)
    config = MAVLinkEnvConfig(connect=[f"udpout://127.0.0.1:{sim.port}"], height=16, width=16, segment_len=4,
                              max_segments=1000, takeoff_altitude_m=2.0, log_dir=None,
                              safety=SafetyConfig(allow_arming=True, max_speed_m_s=4.0, max_accel_m_s2=6.0,
                                                  max_yaw_rate_deg_s=180.0, geofence=FENCE))
    camera = [lambda pose_fn: SimulatedCamera(pose_fn, 16, 16, scene=object(), renderer=GreyRenderer())]
    env = MAVLinkVecEnv(config, camera, go_ahead=lambda i, m: True)
    try:
        env.reset()
        for action in adversarial(1000):
            env.step(action[None].astype(np.float32))
    finally:
        env.close()
    st = sim.stats
    worst = min(FENCE.radius_m - st.max_horizontal_distance_m, FENCE.max_altitude_m - st.max_altitude_m)
    print(f"worst horizontal / ceiling margin over loopback: {worst:.3f} m, {st.setpoints} setpoints")
    assert st.fence_breaches == 0 and worst > 0.0
