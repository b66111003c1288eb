"""The wheel installs every sub-package, with envs/ under sb3_worldvln.envs (not a top-level envs)."""

import configparser
import pathlib
import subprocess
import sys
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(out), str(ROOT)],
                   check=True, capture_output=True, timeout=300)
    (path,) = out.glob("*.whl")
    return zipfile.ZipFile(path)


def test_every_listed_package_is_in_the_wheel(wheel):
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    packages = [p.strip() for p in cfg["options"]["packages"].split() if p.strip()]
    names = set(wheel.namelist())
    for package in packages:
        assert package.replace(".", "/") + "/__init__.py" in names, package
    assert not any(n.startswith("envs/") for n in names), "a top-level envs package would shadow users' code"


def test_every_source_folder_is_listed(wheel):
    """A new sub-folder with an __init__.py that nobody added to setup.cfg would silently not install."""
    names = set(wheel.namelist())
    for init in list((ROOT / "sb3_worldvln").rglob("__init__.py")) + list((ROOT / "envs").rglob("__init__.py")):
        rel = init.relative_to(ROOT)
        installed = ("sb3_worldvln/envs" / rel.relative_to("envs")) if rel.parts[0] == "envs" else rel
        assert str(installed) in names, f"{rel} is not in the wheel: list its package in setup.cfg"
    assert "sb3_worldvln/envs/core.py" in names and "sb3_worldvln/py.typed" in names


def test_the_pretrained_text_data_ships_in_the_wheel(wheel):
    """The glove tokenizer's word list and the model's GloVe table are read from the installed package."""
    names = set(wheel.namelist())
    assert "sb3_worldvln/envs/data/glove_vocabulary.txt" in names
    assert "sb3_worldvln/model/data/glove_6b_50d.npy" in names
    assert wheel.getinfo("sb3_worldvln/model/data/glove_6b_50d.npy").file_size == 5_005_128
