"""Pretrained policies shipped in the package: the registry and its errors, ``pretrained:NAME`` on the command
line, the release tool's round trip on a tiny model, the size guard, and (slow) every registered model's
recorded slice scores reproduced."""

import configparser
import fnmatch
import importlib.util
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from sb3_worldvln import pretrained
from sb3_worldvln.cli import main

ROOT = Path(__file__).resolve().parents[1]
SR_TOLERANCE = 3.0
"""Points of SR a registered model's slice may differ from its record by: deterministic evaluation
reproduces it exactly on the torch build that measured it, other CPUs round differently."""

pytestmark = pytest.mark.usefixtures("one_thread")


def _tool():
    spec = importlib.util.spec_from_file_location("release_pretrained", ROOT / "tools" / "release_pretrained.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _fake_registry(folder: Path) -> Path:
    """A registry of one entry, ``fake``, whose file holds a few bytes."""
    file = folder / "fake.zip"
    file.write_bytes(b"not really a model")
    pretrained.register("fake", {"file": "fake.zip", "suite": "uavflow", "sha256": pretrained.sha256_of(file),
                                 "size": file.stat().st_size, "scores": {}}, folder)
    return file


def test_an_empty_or_absent_registry_lists_no_models(tmp_path):
    assert pretrained.names(tmp_path) == []
    (tmp_path / pretrained.REGISTRY).write_text('{"format": 1, "models": {}}')
    assert pretrained.names(tmp_path) == []
    with pytest.raises(ValueError, match="no pretrained model 'uavflow-small'; valid: none are registered"):
        pretrained.path("uavflow-small", tmp_path)
    (tmp_path / pretrained.REGISTRY).write_text('{"models": []}')
    with pytest.raises(ValueError, match="is not a format-1 registry"):
        pretrained.names(tmp_path)


def test_unknown_missing_and_altered_models_are_one_line_errors(tmp_path):
    file = _fake_registry(tmp_path)
    assert pretrained.names(tmp_path) == ["fake"] and pretrained.path("fake", tmp_path) == str(file)
    info = pretrained.info("fake", tmp_path)
    info["suite"] = "changed"
    assert pretrained.info("fake", tmp_path)["suite"] == "uavflow", "info must hand out a copy"
    errors = []
    for mutate, match in [(lambda: None, "no pretrained model 'nope'; valid: fake"),
                          (lambda: file.write_bytes(b"not really a model, changed"), "SHA-256 differs"),
                          (file.unlink, "its file .*fake.zip is missing")]:
        mutate()
        name = "nope" if "nope" in match else "fake"
        with pytest.raises(ValueError, match=match) as err:
            pretrained.path(name, tmp_path)
        errors.append(str(err.value))
    assert all("\n" not in e for e in errors)
    for bad in ("Bad Name", "small.v2"):
        with pytest.raises(ValueError, match="must be lowercase letters"):
            pretrained.register(bad, {}, tmp_path)


def test_resolve_passes_paths_through_and_names_the_flag(tmp_path):
    file = _fake_registry(tmp_path)
    assert pretrained.resolve("runs/model.zip", folder=tmp_path) == "runs/model.zip"
    assert pretrained.resolve("hover", folder=tmp_path) == "hover"
    assert pretrained.resolve("pretrained:fake", folder=tmp_path) == str(file)
    with pytest.raises(ValueError, match=r"^init 'pretrained:nope': no pretrained model 'nope'; valid: fake$"):
        pretrained.resolve("pretrained:nope", "init", tmp_path)


def test_the_registry_module_imports_neither_torch_nor_sb3():
    code = ("import sys\nimport sb3_worldvln.pretrained\n"
            "print(sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("argv", [
    ["eval", "--model", "pretrained:nope", "--no-progress"],
    ["fly", "--model", "pretrained:nope", "--dry-run", "--instruction", "go up 2 meters"],
    ["imagine", "--model", "pretrained:nope", "--out", "{tmp}/probe"],
    ["train", "--init", "pretrained:nope", "--save-path", "{tmp}/run"],
    ["sft", "--tokenizer-from", "pretrained:nope", "--out", "{tmp}/sft", "--episodes", "1"],
])
def test_an_unknown_pretrained_name_on_the_cli_is_one_error_line(argv, tmp_path, monkeypatch, capsys):
    _fake_registry(tmp_path)
    monkeypatch.setattr(pretrained, "FOLDER", tmp_path)
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    captured = capsys.readouterr()
    lines = [line for line in (captured.err + captured.out).splitlines() if "error:" in line]
    assert len(lines) == 1 and "Traceback" not in captured.err
    assert "'pretrained:nope': no pretrained model 'nope'; valid: fake" in lines[0]
    assert not (tmp_path / "sft" / "demos").exists(), "a bad name must fail before the demonstrations"


@pytest.fixture(scope="module")
def stage1_zip(tmp_path_factory):
    """A tiny untrained stage-1 zip whose optimizer holds a state, as a trained model's does."""
    from sb3_worldvln.sft import build_model

    model = build_model({"suite": "uavflow", "height": 32, "width": 32}, "tiny")
    sum(p.square().sum() for p in model.policy.parameters() if p.requires_grad).backward()
    model.policy.optimizer.step()
    path = tmp_path_factory.mktemp("src") / "model.zip"
    model.save(path)
    return str(path)


@pytest.fixture(scope="module")
def released(stage1_zip, tmp_path_factory):
    """The registry folder after releasing :func:`stage1_zip` as ``tiny`` on a 2-episode slice."""
    folder = tmp_path_factory.mktemp("registry")
    rc = _tool().main([stage1_zip, "--name", "tiny", "--suite", "uavflow", "--episodes", "2", "--n-envs", "2",
                       "--registry", str(folder), "--command", "sb3-worldvln sft --preset tiny"])
    assert rc == 0
    return folder


def test_the_release_loads_with_ppo_and_predicts_as_the_source(stage1_zip, released):
    from stable_baselines3 import PPO

    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv

    info = pretrained.info("tiny", released)
    path = pretrained.path("tiny", released)
    assert (info["algo"], info["preset"], info["tokenizer"], info["height"]) == ("PPO", "tiny", "hashed-v1", 32)
    assert info["trained_with"] == "sb3-worldvln sft --preset tiny" and info["size"] == Path(path).stat().st_size
    assert info["size"] < Path(stage1_zip).stat().st_size, "the optimizer's moments must not ship"
    source, copy = PPO.load(stage1_zip), PPO.load(path)
    assert source.policy.optimizer.state_dict()["state"] and not copy.policy.optimizer.state_dict()["state"]
    venv = AerialVLNVecEnv(2, height=32, width=32)
    venv.seed(3)
    obs = venv.reset()
    actions = [model.predict(obs, deterministic=True)[0] for model in (source, copy)]
    assert np.array_equal(*actions)
    slice_scores = info["scores"]["slice"]
    assert (slice_scores["split"], slice_scores["episodes"]) == ("test", 2)
    assert set(slice_scores["rows"]) == {"fixed", "open", "heldout"}
    assert all(set(row) == {"sr", "sr_1m", "ne", "ndtw", "classes"} for row in slice_scores["rows"].values())


def _measured_slice(name: str) -> dict[str, dict]:
    """The rows (style -> ``sr``, ``ne`` ...) of ``name``'s recorded slice, measured now through
    ``sb3-worldvln eval --model pretrained:NAME``."""
    recorded = pretrained.info(name)
    rows = recorded["scores"]["slice"]["rows"]
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "slice.json"
        argv = pretrained.slice_eval_argv(f"pretrained:{name}", recorded["suite"], list(rows),
                                          recorded["scores"]["slice"]["episodes"])
        assert main([*argv, "--json", str(report), "--no-progress"]) == 0
        measured = json.loads(report.read_text())["rows"]
    return {style: measured[style] for style in rows}


def test_eval_of_pretrained_name_reproduces_the_recorded_slice(released, monkeypatch):
    monkeypatch.setattr(pretrained, "FOLDER", released)
    rows = pretrained.info("tiny")["scores"]["slice"]["rows"]
    measured = _measured_slice("tiny")
    for key in ("sr", "ne", "ndtw"):  # an untrained policy stops at once: its final errors still tell models apart
        assert {style: row[key] for style, row in measured.items()} == {style: row[key] for style, row in rows.items()}


def test_grpo_starts_from_a_pretrained_name(released, monkeypatch):
    from sb3_worldvln.distributed import DistContext
    from sb3_worldvln.grpo.callbacks import InitFromCheckpoint
    from sb3_worldvln.grpo.distributed_train import DistributedTrainConfig, callbacks_of

    monkeypatch.setattr(pretrained, "FOLDER", released)
    config = DistributedTrainConfig(init="pretrained:tiny", preset="tiny")
    (init,) = [c for c in callbacks_of(config, DistContext()) if isinstance(c, InitFromCheckpoint)]
    assert init.path == pretrained.path("tiny")
    with pytest.raises(ValueError, match="init 'pretrained:nope'"):
        DistributedTrainConfig(init="pretrained:nope")


def test_a_grpo_model_round_trips_with_an_empty_optimizer(tmp_path):
    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.grpo import GRPO

    env = AerialVLNVecEnv(4, height=32, width=32, context_frames=4, segment_len=4, max_segments=2)
    model = GRPO("WorldVLNPolicy", env, n_steps=2, batch_size=8, n_epochs=1, policy_kwargs={"preset": "tiny"}, seed=0)
    model.learn(8)
    model.save(tmp_path / "grpo.zip")
    tool = _tool()
    source = GRPO.load(tmp_path / "grpo.zip")
    data = tool.release_bytes(source)
    (tmp_path / "release.zip").write_bytes(data)
    tool.check_round_trip(source, str(tmp_path / "release.zip"), "uavflow")  # raises if anything differs
    copy = GRPO.load(tmp_path / "release.zip")
    assert not copy.policy.optimizer.state_dict()["state"] and copy._last_obs is None
    assert len(data) < (tmp_path / "grpo.zip").stat().st_size
    for a, b in zip(source.ref_policy.state_dict().values(), copy.ref_policy.state_dict().values()):
        assert torch.equal(a, b)


def _report(episodes: int, styles: tuple[str, ...]) -> dict:
    row = {"sr": 50.0, "sr_1m": 60.0, "ne": 2.5, "ndtw": 0.5, "classes": {"turn": {"n": 3, "sr": 33.3}}}
    return {"suite": "uavflow", "split": "test", "episodes": episodes, "stochastic": False, "model": "x.zip",
            "rows": {style: row for style in styles}}


def test_full_test_figures_are_recorded_from_eval_json(released, tmp_path, capsys):
    from sb3_worldvln.envs.tasks import num_episodes

    whole = num_episodes("uavflow", "test")
    files = []
    for i, styles in enumerate([("fixed", "open"), ("heldout",)]):
        files.append(tmp_path / f"{i}.json")
        files[-1].write_text(json.dumps(_report(whole, styles)))
    tool = _tool()
    assert tool.main(["--name", "tiny", "--suite", "uavflow", "--registry", str(released),
                      "--full-test-json", *map(str, files)]) == 0
    test = pretrained.info("tiny", released)["scores"]["test"]
    assert (test["episodes"], list(test["rows"])) == (whole, ["fixed", "open", "heldout"])
    assert test["rows"]["heldout"]["classes"] == {"turn": 33.3}
    table = pretrained.format_table(released).splitlines()
    assert table[2].startswith("| tiny | uavflow | tiny | hashed-v1 |") and "| test, 2 episodes |" in table[2]
    assert table[3].endswith(f"| test, {whole} episodes | 50.0 | 50.0 | 50.0 |")
    pretrained.path("tiny", released)  # the zip is untouched

    files[0].write_text(json.dumps(_report(60, ("fixed",))))
    assert tool.main(["--name", "tiny", "--suite", "uavflow", "--registry", str(released),
                      "--full-test-json", str(files[0])]) == 2
    assert "episodes, stochastic) is ('uavflow', 'test', 60, False)" in capsys.readouterr().err
    assert tool.main(["--name", "tiny", "--suite", "indoor", "--registry", str(released),
                      "--full-test-json", str(files[1])]) == 2


def _shipped_patterns() -> list[str]:
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    return [p.strip() for p in cfg["options.package_data"]["sb3_worldvln.pretrained"].split(",")]


def test_every_shipped_model_is_registered_intact_small_and_in_the_wheel():
    patterns = _shipped_patterns()
    assert any(fnmatch.fnmatch(pretrained.REGISTRY, p) for p in patterns)
    files = [f for f in pretrained.FOLDER.iterdir() if f.is_file() and f.suffix != ".py"]
    for file in files:
        assert file.stat().st_size <= pretrained.MAX_BYTES, f"{file.name} is over 10 MB: the wheel ships it"
        assert file.name == pretrained.REGISTRY or any(fnmatch.fnmatch(file.name, p) for p in patterns), file.name
    if (ROOT / ".git").exists():  # the repository ignores *.zip, but not these
        ignored = subprocess.run(["git", "check-ignore", "-q", "sb3_worldvln/pretrained/any.zip"], cwd=ROOT, timeout=60)
        assert ignored.returncode == 1, "git ignores sb3_worldvln/pretrained/*.zip: a release would not be committed"
    registered = {pretrained.info(name)["file"] for name in pretrained.names()}
    assert {f.name for f in files if f.suffix == ".zip"} == registered, "every shipped zip is a registered model"
    for name in pretrained.names():
        assert Path(pretrained.path(name)).stat().st_size == pretrained.info(name)["size"]


@pytest.mark.slow
@pytest.mark.parametrize("name", pretrained.names())
def test_each_registered_model_reproduces_its_recorded_slice(name):
    rows = pretrained.info(name)["scores"]["slice"]["rows"]
    measured = _measured_slice(name)
    for style, row in rows.items():
        assert abs(measured[style]["sr"] - row["sr"]) <= SR_TOLERANCE, (name, style, measured[style]["sr"], row["sr"])
