"""The benchmark tables print what the JSON holds."""

from sb3_worldvln.bench.common import print_table


def test_table_keeps_small_settings_and_rounds_rates(capsys):
    print_table([{"mode": "segment", "kl_coef": 0.04, "sr": 41.025, "rate": 3603.5, "off": 0.0}],
                ["mode", "kl_coef", "sr", "rate", "off"])
    row = capsys.readouterr().out.splitlines()[1].split()
    assert row == ["segment", "0.04", "41.0", "3,603.5", "0.0"]
