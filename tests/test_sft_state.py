"""The stage-1 trainer's typed state, its checkpoint formats, its hooks, and its loss trajectory, which
must stay the one the trainer had before it was split into state, losses and hooks."""

import os

import numpy as np
import pytest
import torch

from sb3_worldvln.sft import DemoData, SFTConfig, Trainer, collect_demonstrations
from sb3_worldvln.sft.hooks import Hook, default_hooks
from sb3_worldvln.sft.state import CheckpointError, PhaseStats, load_checkpoint, upgrade_checkpoint
from sb3_worldvln.sft.train import CHECKPOINT

pytestmark = pytest.mark.usefixtures("one_thread")

STEPS = dict(tokenizer=2, teacher=2, align=2, main=4)
VARIANTS = {
    "teacher": dict(teacher=True),
    "both_goal_lang": dict(decoder_latents="both", goal_weight=0.5, language_weight=0.5, lr_schedule="cosine"),
    "stem": dict(model_overrides={"frame_stem_downsample": 8}),
    "direct": dict(model_overrides={"direct_mapping": True}),
}
# Per step of tokenizer, (teacher, align,) main, its "loss": recorded with the trainer before its split
# (one class whose state was a dict, its main losses driving the extractor's clip split by hand).
RECORDED = {
    "teacher": [0.2204403281211853, 0.1491081714630127, 3.0145645141601562, 2.884840726852417, 0.771916389465332,
                0.5903445482254028, 6.3933424949646, 6.222502708435059, 6.053177833557129, 5.888868808746338],
    "both_goal_lang": [0.2204403281211853, 0.1491081714630127, 7.821599960327148, 7.512478351593018,
                       7.32637882232666, 7.215360164642334],
    "stem": [0.2204403281211853, 0.1491081714630127, 6.56832218170166, 6.41737174987793, 6.270560264587402,
             6.110079765319824],
    "direct": [0.2204403281211853, 0.1491081714630127, 3.0668938159942627, 2.9518837928771973, 2.9061079025268555,
               2.84334397315979],
}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos")
    collect_demonstrations("uavflow", path, 6, n_envs=3, progress=False, noise_prob=0.3, height=32, width=32)
    return path


def _config(**kw):
    kw.setdefault("teacher", False)
    return SFTConfig(preset="tiny", minutes=30, batch_size=8, max_steps=kw.pop("max_steps", STEPS), **kw)


def _recording(trainer: Trainer) -> list[float]:
    """The "loss" of every step the trainer takes, in order."""
    losses = []
    for phase in ("tokenizer", "teacher", "align", "main"):
        step = getattr(trainer, f"{phase}_step")

        def recorded(index, step=step):
            scalars = step(index)
            losses.append(scalars["loss"])
            return scalars

        setattr(trainer, f"{phase}_step", recorded)
    return losses


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_the_loss_trajectory_is_the_one_recorded_before_the_split_and_hooks_that_write_change_nothing(
        demos, tmp_path, variant):
    # Only the hooks that change the run: the trainer itself writes nothing (what a data-parallel rank
    # other than 0 will do), and trains exactly as a run with every hook did before the split.
    hooks = [hook for hook in default_hooks(progress=False) if not hook.output_only]
    trainer = Trainer(DemoData(demos), tmp_path / "run", _config(**VARIANTS[variant]), progress=False, hooks=hooks)
    losses = _recording(trainer)
    trainer.run()
    assert losses == pytest.approx(RECORDED[variant], rel=1e-5)
    assert os.listdir(tmp_path / "run") == []
    assert trainer.state.phase_stats["main"].steps == 4 and trainer.state.total_steps == len(RECORDED[variant])


def test_train_state_round_trips_through_its_checkpoint(demos, tmp_path):
    trainer = Trainer(DemoData(demos), tmp_path, _config(teacher=True, average_from_minutes=0, average_every=2),
                      progress=False)
    trainer.run()
    state = trainer.state
    assert state.phase == "done" and state.weight_average.count == 2
    payload = load_checkpoint(tmp_path / CHECKPOINT)
    assert payload["format"] == 2 and set(payload["modules"]) == {"policy", "teacher", "goal_head", "language_head"}
    resumed = Trainer(DemoData(demos), tmp_path, _config(teacher=True), progress=False)
    assert resumed.load_checkpoint()
    again = resumed.state
    for name in ("phase", "step", "elapsed", "total_steps", "samples", "train_seconds", "phase_stats", "loss_ema",
                 "history", "snapshots", "next_eval", "tokenizer_kept"):
        assert getattr(again, name) == getattr(state, name), name
    assert isinstance(again.phase_stats["main"], PhaseStats)
    assert again.rng.bit_generator.state == state.rng.bit_generator.state
    assert sorted(again.optimizers) == ["align", "main", "teacher", "tokenizer"]
    assert again.weight_average.count == 2
    ours, theirs = state.optimizers["main"].state_dict(), again.optimizers["main"].state_dict()
    for key, value in ours["state"][0].items():
        torch.testing.assert_close(theirs["state"][0][key], value)


def _format_1(payload: dict) -> dict:
    """A format-2 checkpoint as the trainer wrote it before the format had a number: its state an untyped
    dict, its weights, optimizers, best tokenizer, weight average and RNG states beside it."""
    state = dict(payload["state"])
    old = {name: state.pop(name) for name in ("best_tokenizer", "optimizers", "weight_average", "rng", "torch_rng")}
    state = {key: value for key, value in state.items() if value is not None}  # keys setdefault had not added
    return {"state": state, "config": payload["config"], **payload["modules"], **old}


def test_a_checkpoint_of_the_trainer_before_the_split_resumes_as_its_own(demos, tmp_path):
    Trainer(DemoData(demos), tmp_path / "new", _config(max_steps=dict(tokenizer=2, main=2)), progress=False).run()
    payload = load_checkpoint(tmp_path / "new" / CHECKPOINT)
    (tmp_path / "old").mkdir()
    torch.save(_format_1(payload), tmp_path / "old" / CHECKPOINT)
    (tmp_path / "old" / "tokens.npz").write_bytes((tmp_path / "new" / "tokens.npz").read_bytes())
    assert upgrade_checkpoint(_format_1(payload))["state"].keys() == payload["state"].keys()
    runs = {}
    for name in ("new", "old"):
        trainer = Trainer(DemoData(demos), tmp_path / name, _config(max_steps=dict(tokenizer=2, main=4)),
                          progress=False)
        losses = _recording(trainer)
        trainer.run(resume=True)
        runs[name] = losses, trainer.policy.state_dict()
        assert trainer.state.phase_stats["main"].steps == 4 and trainer.state.phase_stats["tokenizer"].steps == 2
    assert len(runs["old"][0]) == 2 and runs["old"][0] == runs["new"][0]  # main steps 3 and 4 only, the same
    for key, value in runs["new"][1].items():
        torch.testing.assert_close(runs["old"][1][key], value, rtol=0, atol=0)


@pytest.mark.parametrize("content, message", [
    ({"format": 3, "state": {}}, r"is not a stage-1 checkpoint this version reads \(format 3; valid: 1 or 2\)"),
    ({"weights": np.zeros(2)}, r"is not a stage-1 checkpoint this version reads \(format 1;"),
    (b"not a torch file", r"is not readable \(UnpicklingError"),
])
def test_an_unreadable_checkpoint_is_one_line_naming_the_fix(demos, tmp_path, content, message):
    path = tmp_path / CHECKPOINT
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        torch.save(content, path)
    trainer = Trainer(DemoData(demos), tmp_path, _config(), progress=False)
    with pytest.raises(CheckpointError, match=message) as error:
        trainer.run(resume=True)
    assert "\n" not in str(error.value) and "without --resume" in str(error.value)


class _Recorder(Hook):
    """Every point the trainer calls, with the phase and step it stands at."""

    def __init__(self):
        self.calls = []
        for point in ("on_run_start", "on_loop_start", "on_step", "on_loop_end", "on_evaluation", "on_phase_end",
                      "on_run_end", "close"):
            setattr(self, point, lambda trainer, *args, point=point: self.calls.append(
                (point, trainer.state.phase, trainer.state.step)))


def test_hooks_are_called_at_the_defined_points_in_order(demos, tmp_path):
    recorder = _Recorder()
    trainer = Trainer(DemoData(demos), tmp_path, _config(max_steps=dict(tokenizer=1, main=2)), progress=False,
                      hooks=[recorder])
    trainer.run()
    loop = [("on_loop_start", "main", 0), ("on_step", "main", 1), ("on_step", "main", 2), ("on_loop_end", "main", 2)]
    assert recorder.calls == [
        ("on_run_start", "tokenizer", 0),
        ("on_loop_start", "tokenizer", 0), ("on_step", "tokenizer", 1), ("on_loop_end", "tokenizer", 1),
        ("on_phase_end", "tokenizer", 1),
        ("on_phase_end", "cache", 0),
        ("on_phase_end", "teacher", 0),  # no step: teacher=False gives it no time
        ("on_phase_end", "align", 0),
        *loop, ("on_phase_end", "main", 2),
        ("on_run_end", "done", 2), ("close", "done", 2),
    ]
