"""Mode numbers against PX4's px4_custom_mode.h and ArduCopter's mode table."""

import pytest

from sb3_worldvln.envs.mavlink import modes


def test_px4_numbers():
    assert modes.encode_mode("px4", "OFFBOARD") == 6 << 16
    assert modes.encode_mode("px4", "HOLD") == (4 << 16) | (3 << 24)  # AUTO.LOITER
    assert modes.encode_mode("px4", "LAND") == (4 << 16) | (6 << 24)
    assert modes.set_mode_params("px4", "RTL") == (1.0, 4.0, 5.0)


def test_ardupilot_numbers():
    assert modes.encode_mode("ardupilot", "OFFBOARD") == 4  # GUIDED
    assert modes.encode_mode("ardupilot", "HOLD") == 5  # LOITER
    assert modes.set_mode_params("ardupilot", "LAND") == (1.0, 9.0, 0.0)


@pytest.mark.parametrize("flavour", modes.FLAVOURS)
def test_round_trip(flavour):
    for name in modes.mode_names(flavour):
        assert modes.decode_mode(flavour, modes.encode_mode(flavour, name)) == name
        _, p2, p3 = modes.set_mode_params(flavour, name)
        assert modes.decode_set_mode_params(flavour, p2, p3) == name


def test_errors_name_valid_values():
    with pytest.raises(ValueError, match="valid"):
        modes.encode_mode("px4", "GUIDED")
    with pytest.raises(ValueError, match="px4"):
        modes.encode_mode("inav", "HOLD")
    assert modes.decode_mode("px4", 99 << 16).startswith("UNKNOWN")
