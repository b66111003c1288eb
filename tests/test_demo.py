"""The demo's fast mode writes its report, results and pictures."""

import json

import cv2

from sb3_worldvln.cli import main


def test_demo_smoke(tmp_path):
    assert main(["demo", "--out", str(tmp_path), "--episodes", "3", "--n-envs", "3"]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    oracle, hover, random = results["uavflow"]
    assert oracle["sr"] == 100.0 and hover["sr"] == 0.0 and random["policy"] == "random"
    assert "| oracle | fixed |" in (tmp_path / "report.md").read_text()
    for name in ("frames.png", "trajectories.png"):
        img = cv2.imread(str(tmp_path / name))
        assert img is not None and img.std() > 10
