"""The README's path, as a new user walks it: ``sb3-worldvln demo`` (here ``--smoke``), then
``sb3-worldvln fly --dry-run --model demo_out/model.zip``. The demo trains at 32x32, where the simulator's
default is 64x64, so ``fly`` must take the sizes from the model (``test_fly.py`` checks the same with a
model trained in-process, by default)."""

import pytest

from sb3_worldvln.cli import main

pytestmark = pytest.mark.filterwarnings("ignore:The `render_mode` attribute")


@pytest.mark.slow  # the demo's smoke run (~35 s on 2 cores) and a dry-run flight (~15 s)
@pytest.mark.timeout(300)
def test_fly_dry_run_flies_the_demos_model(tmp_path, capsys, one_thread):
    out = tmp_path / "demo_out"
    assert main(["demo", "--out", str(out), "--smoke"]) == 0
    capsys.readouterr()
    code = main(["fly", "--dry-run", "--model", str(out / "model.zip"), "--instruction", "fly forward 3 meters",
                 "--max-segments", "2", "--log-dir", str(tmp_path / "logs")])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "model: 32x32 frames, 8 context frames, K=8" in text
    assert "ep 0 seg   0" in text and "episode 0 ended" in text
