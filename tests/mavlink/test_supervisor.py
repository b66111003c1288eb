"""Supervisor responses over a real loopback link: link loss, emergency stop, take-over, battery."""

import os
import signal
import time

import numpy as np

from sb3_worldvln.envs.mavlink.safety import SafetyConfig
from sb3_worldvln.envs.mavlink.supervisor import Level, SafetySupervisor


def _flying(make_sim, make_link, **safety):
    sim = make_sim()
    link = make_link(sim)
    sup = SafetySupervisor(link, SafetyConfig(**safety))
    link.enter_offboard(1.2)
    link.arm()
    link.set_goal(np.array([0.0, 0.0, -2.0, 0.0]))
    link.wait_for(lambda s: s.position[2] < -1.8, 4.0, "climb")
    sup.engage("OFFBOARD")  # as the env does: only once airborne inside the altitude band
    time.sleep(0.05)
    assert not sup.active
    return sim, link, sup


def test_link_loss_holds_within_half_a_second(make_sim, make_link):
    sim, link, sup = _flying(make_sim, make_link)
    link.set_goal(np.array([5.0, 0.0, -2.0, 0.0]))
    time.sleep(0.3)
    t_drop = time.monotonic()
    sim.drop_link(1.0)
    link.wait_for(lambda s: sup.active, 1.0, "link loss detected")
    reaction = sup.last_response_time - t_drop
    assert 0.2 < reaction < 0.5, reaction
    # Position messages and the rest stop together; whichever timed out first names the first response.
    assert sup.reasons & {"link_lost", "stale_position"} and sup.level == Level.HOLD_POSITION
    assert link.last_hold_time - t_drop < 0.5
    link.wait_for(lambda s: "link_lost" in sup.reasons, 0.5, "link loss named")
    goal = link.goal
    link.set_goal(np.array([9.0, 0.0, -2.0, 0.0]))  # locked: ignored
    np.testing.assert_array_equal(link.goal, goal)


def test_emergency_stop_holds_within_0_2_s(make_sim, make_link):
    sim, link, sup = _flying(make_sim, make_link)
    link.set_goal(np.array([5.0, 0.0, -2.0, 0.0]))
    time.sleep(0.5)
    t0 = time.monotonic()
    sup.emergency_stop()
    link.wait_for(lambda s: link.last_hold_time > t0, 0.5, "hold setpoint")
    assert link.last_hold_time - t0 < 0.2
    link.wait_for(lambda s: s.mode == "HOLD", 2.0, "autopilot Hold")
    assert sup.level == Level.AUTOPILOT_HOLD and not sup.override
    assert sim.snapshot()["mode"] == "HOLD" and not sup.clear()


def test_stop_file_and_signal(make_sim, make_link, tmp_path):
    stop = tmp_path / "STOP"
    sim, link, sup = _flying(make_sim, make_link, stop_file=str(stop))
    stop.write_text("")
    link.wait_for(lambda s: sup.active, 0.5, "file trigger")
    assert "emergency_stop" in sup.reasons
    sim2, link2, sup2 = _flying(make_sim, make_link)
    previous = signal.getsignal(signal.SIGUSR1)
    try:
        sup2.install_signal_handler()
        os.kill(os.getpid(), signal.SIGUSR1)
        link2.wait_for(lambda s: sup2.active, 0.5, "signal trigger")
    finally:
        signal.signal(signal.SIGUSR1, previous)


def test_pilot_mode_change_stops_commanding_forever(make_sim, make_link):
    sim, link, sup = _flying(make_sim, make_link)
    sim.pilot_set_mode("POSCTL")
    link.wait_for(lambda s: sup.override, 2.0, "take-over detected")
    assert not link.streaming
    n = sim.stats.setpoints
    time.sleep(0.3)
    assert sim.stats.setpoints == n  # nothing more sent
    assert sim.snapshot()["mode"] == "POSCTL"
    try:
        sup.engage("OFFBOARD")
        raise AssertionError("re-engaging after a take-over must fail")
    except RuntimeError:
        pass


def test_battery_floor_lands(make_sim, make_link):
    sim, link, sup = _flying(make_sim, make_link, battery_floor_pct=40.0)
    sim.set_battery(35.0)
    link.wait_for(lambda s: s.mode == "LAND", 2.0, "land on battery floor")
    assert sup.level == Level.FINAL and "battery_low" in sup.reasons


def test_escalation_hold_then_autopilot_hold(make_sim, make_link):
    sim, link, sup = _flying(make_sim, make_link, escalate_after_s=0.4, max_position_age_s=0.1)
    sim.drop_link(0.6)  # lost for 0.6 s: level 1 at 0.1 s, then 2 at 0.5 s while still lost
    # the Hold request is repeated each second until a (1 Hz) HEARTBEAT shows it
    link.wait_for(lambda s: s.mode == "HOLD", 4.0, "escalated to autopilot Hold")
    assert sup.level >= Level.AUTOPILOT_HOLD
