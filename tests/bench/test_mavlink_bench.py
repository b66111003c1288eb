"""``sb3-worldvln bench mavlink``: the smallest loopback run (one vehicle per case) writes the report."""

import json

import pytest

pytest.importorskip("pymavlink")

from sb3_worldvln.cli import main  # noqa: E402


@pytest.mark.slow  # about 20 s of the simulated vehicle's real-time takeoff and holds; tests/mavlink covers each
@pytest.mark.timeout(120)
def test_mavlink_bench_one_trial_reports_every_reaction_and_the_fence(tmp_path):
    out = tmp_path / "mavlink.json"
    assert main(["bench", "mavlink", "--trials", "1", "--segments", "5", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["trials"] == 1 and report["first_reset_succeeded"] == "1 of 1"
    results = report["results"]
    assert set(results) == {"reset", "link_loss", "estop"}
    assert set(results["estop"]) == {"response_s", "hold_setpoint_s", "hold_mode_confirmed_s"}
    for measures in results.values():
        for value in measures.values():
            assert 0 < value["median"] <= value["max"] < 30
    # The e-stop answers within the supervisor's loop, far faster than the 1.5 s link-loss timeout.
    assert results["estop"]["response_s"]["max"] < results["link_loss"]["response_s"]["median"] + 1.5
    fence = report["fence"]
    assert fence["segments"] == 5 and fence["worst_margin_m"] > 0
