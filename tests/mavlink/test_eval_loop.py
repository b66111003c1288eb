"""The evaluation loop on a MAVLinkVecEnv: episodes end by the vehicle's own rules, records carry them."""

import numpy as np

from sb3_worldvln.envs.mavlink.camera import SimulatedCamera
from sb3_worldvln.envs.mavlink.safety import SafetyConfig
from sb3_worldvln.envs.mavlink.vec_env import MAVLinkEnvConfig, MAVLinkVecEnv
from sb3_worldvln.episodes import HoverPolicy, run_episodes


class FlatRenderer:
    def render_scene(self, scene, poses):
        return np.full((len(poses), 32, 32, 3), 90, np.uint8)


def test_hover_episodes_end_by_the_stop_rule(make_sim, tmp_path):
    sim = make_sim()
    safety = SafetyConfig(allow_arming=True, max_speed_m_s=3.0, max_accel_m_s2=6.0, max_yaw_rate_deg_s=180.0)
    config = MAVLinkEnvConfig(connect=[f"udpout://127.0.0.1:{sim.port}"], height=32, width=32, segment_len=4,
                              context_frames=3, max_segments=3, log_dir=str(tmp_path / "logs"), safety=safety,
                              instruction="fly forward 2 meters")
    camera = [lambda pose_fn: SimulatedCamera(pose_fn, 32, 32, scene=object(), renderer=FlatRenderer())]
    env = MAVLinkVecEnv(config, camera, go_ahead=lambda i, m: True)
    try:
        records = run_episodes(HoverPolicy(env.action_space), env, 2, max_steps=5)
    finally:
        env.close()
    assert [(r["end_reason"], r["length"]) for r in records] == [("stop", 1), ("stop", 1)]
    assert all(r["success"] is None for r in records)
