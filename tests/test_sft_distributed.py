"""Stage 1 data-parallel on 2 spawned CPU processes (gloo, loopback): the ranks' weights identical after
every step of every phase (the tokenizer's dead-code restart at step 25 included), each rank on its own
part of the demonstrations, rank 0 the only writer, resumes at world sizes 2 and 1, the command under
torchrun, the ranks waiting for rank 0 released when it fails; and world size 1 the single-process run,
bit for bit."""

import copy
import json
import os

import numpy as np
import pytest
import torch
from distributed_util import enter_rank_folder, files_under
from test_sft_state import RECORDED, VARIANTS, _config, _recording

from sb3_worldvln.distributed import module_digest, spawn_loopback_ranks
from sb3_worldvln.model.tokenizer import MultiScaleQuantizer
from sb3_worldvln.sft import DemoData, Trainer, collect_demonstrations
from sb3_worldvln.sft.data import TokenCache, episode_range
from sb3_worldvln.sft.hooks import CHECKPOINT, TOKENS, Hook, default_hooks

pytestmark = pytest.mark.usefixtures("one_thread")

# The tokenizer phase runs past its first dead-code restart; every periodic evaluation (after each main
# step) is split between the ranks; the weight average takes every main step.
STEPS = dict(tokenizer=MultiScaleQuantizer.RESTART_EVERY + 1, teacher=2, align=2, main=3)
SETTINGS = dict(teacher=True, tokenizer_batch_size=4, eval_every_minutes=1e-6, eval_episodes=3,
                final_eval_episodes=2, average_from_minutes=0, average_every=1, checkpoint_minutes=1e-6,
                snapshot_minutes=(1e-6,))
RESUMED = {**SETTINGS, "eval_every_minutes": 0, "final_eval_episodes": 0, "snapshot_minutes": ()}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos")
    collect_demonstrations("uavflow", path, 6, n_envs=3, progress=False, noise_prob=0.3, height=32, width=32)
    return path


class StepDigests(Hook):
    """After every step: the phase, the step, the digest of every trained module and the step's loss."""

    def __init__(self) -> None:
        self.steps: list[tuple] = []

    def on_step(self, trainer, scalars, seconds) -> None:
        modules = (trainer.policy, trainer.teacher)
        self.steps.append((trainer.state.phase, trainer.state.step, *map(module_digest, modules), scalars["loss"],
                           seconds))


def _worker(rank: int, world_size: int, demos: str, root: str) -> dict:
    enter_rank_folder(rank, root)
    from sb3_worldvln.distributed import init_distributed, shutdown

    try:
        ctx = init_distributed("cpu", timeout_s=120)
        data = DemoData(demos, part=(ctx.rank, ctx.world_size))
        recorder = StepDigests()
        trainer = Trainer(data, "run", _config(max_steps=STEPS, **SETTINGS), progress=False,
                          hooks=[*default_hooks(progress=False), recorder], ctx=ctx)
        trainer.run()
        state = trainer.state
        result = {"steps": recorder.steps, "episodes": data.episode_ids.tolist(), "history": state.history,
                  "samples": state.samples, "rng": state.rng.bit_generator.state,
                  "torch_rng": torch.get_rng_state().numpy().tobytes(), "final": module_digest(trainer.policy),
                  "average": state.weight_average.count, "kept": state.tokenizer_kept}
        # Resumed at world size 2, one more main step: only rank 0 has the run folder, the others get its
        # checkpoint and token cache over the process group.
        resumed = StepDigests()
        trainer = Trainer(data, "run", _config(max_steps={**STEPS, "main": STEPS["main"] + 1}, **RESUMED),
                          progress=False, hooks=[*default_hooks(progress=False), resumed], ctx=ctx)
        trainer.run(resume=True)
        result.update(resumed=resumed.steps, resumed_rng=trainer.state.rng.bit_generator.state,
                      resumed_samples=trainer.state.samples)
        return result
    finally:
        shutdown()


def test_two_ranks_stay_identical_on_their_own_parts_and_only_rank_0_writes_then_one_resumes(demos, tmp_path):
    results = spawn_loopback_ranks(_worker, 2, str(demos), str(tmp_path))
    first, second = results[0], results[1]
    # Identical weights and one clock: the same steps, digests, averaged losses and step seconds.
    assert [s[:2] for s in first["steps"]] == [(p, i) for p in ("tokenizer", "teacher", "align", "main")
                                               for i in range(1, STEPS[p] + 1)]
    assert first["steps"] == second["steps"]
    assert len({s[2:4] for s in first["steps"]}) == len(first["steps"]), "a step left the weights unchanged"
    for key in ("history", "samples", "rng", "final", "average", "kept"):
        assert first[key] == second[key], key
    assert first["torch_rng"] == second["torch_rng"]
    # Each rank its own part of the episodes; samples count both ranks' batches.
    assert first["episodes"] == [0, 1, 2] and second["episodes"] == [3, 4, 5]
    assert first["samples"] == 2 * (4 * STEPS["tokenizer"] + 8 * (STEPS["teacher"] + STEPS["align"] + STEPS["main"]))
    # An evaluation after every main step and a final one, each of all episodes, split between the ranks.
    assert [r["episodes"] for r in first["history"]] == [3] * STEPS["main"] + [2]
    assert first["average"] == STEPS["main"]

    assert files_under(tmp_path / "rank1") == []
    written = files_under(tmp_path / "rank0" / "run")
    assert {CHECKPOINT, TOKENS, "model.zip", "model_raw.zip", "tokenizer.zip", "history.json"} <= set(written)
    assert any(name.startswith("model_") and name.endswith("min.zip") for name in written), written
    assert any(name.startswith("tb/events") for name in written), written

    # Resumed at world size 2: one more step, still identical.
    assert [s[:2] for s in first["resumed"]] == [("main", STEPS["main"] + 1)]
    assert first["resumed"] == second["resumed"] and first["resumed_rng"] == second["resumed_rng"]
    assert files_under(tmp_path / "rank1") == []

    _resume_at_world_size_one(demos, tmp_path / "rank0" / "run", first)


def _resume_at_world_size_one(demos, run, result: dict) -> None:
    """Rank 0's run continued in this plain process on every episode: its state, its tokens (those of
    all episodes, as one process caches them), two more main steps."""
    recorder = StepDigests()
    main = STEPS["main"] + 1
    trainer = Trainer(DemoData(demos), run, _config(max_steps={**STEPS, "main": main + 2}, **RESUMED),
                      progress=False, hooks=[*default_hooks(progress=False), recorder])
    assert trainer.load_checkpoint()
    assert trainer.state.rng.bit_generator.state == result["resumed_rng"]
    assert module_digest(trainer.policy) == result["resumed"][-1][2]
    whole = TokenCache.load(run / TOKENS)
    single = TokenCache.build(copy.deepcopy(trainer.tokenizer).eval(), trainer.data)
    for ours, theirs in zip(whole.tokens, single.tokens):
        assert torch.equal(ours, theirs)
    assert torch.equal(whole.sample_latents, single.sample_latents)
    trainer.run(resume=True)
    assert [s[:2] for s in recorder.steps] == [("main", main + 1), ("main", main + 2)]
    assert trainer.state.samples == result["resumed_samples"] + 2 * 8
    assert trainer.state.weight_average.count == main + 2


def test_world_size_one_is_the_single_process_run(demos, tmp_path, monkeypatch):
    from sb3_worldvln.distributed import init_distributed

    for name, value in dict(RANK="0", WORLD_SIZE="1", LOCAL_RANK="0").items():
        monkeypatch.setenv(name, value)
    ctx = init_distributed("cpu")
    trainer = Trainer(DemoData(demos, part=(ctx.rank, ctx.world_size)), tmp_path, _config(**VARIANTS["teacher"]),
                      progress=False, ctx=ctx)
    losses = _recording(trainer)
    trainer.run()
    assert losses == pytest.approx(RECORDED["teacher"], rel=1e-5)


def test_parts_split_the_episodes_and_their_caches_join_to_the_whole(demos):
    whole = DemoData(demos)
    parts = [DemoData(demos, part=(rank, 4)) for rank in range(4)]
    assert [p.episode_ids.tolist() for p in parts] == [[0], [1, 2], [3], [4, 5]]
    for name in ("frames", "instruction", "expert_action", "segment"):
        assert np.array_equal(np.concatenate([getattr(p, name) for p in parts]), getattr(whole, name)), name
    assert [p.samples.stop for p in parts[:-1]] == [p.samples.start for p in parts[1:]]
    cache = TokenCache([np.arange(sum(whole.video_len))[:, None, None]], np.append(0, np.cumsum(whole.video_len)[:-1]),
                       np.arange(len(whole))[:, None])
    joined = TokenCache.concatenate([cache.part(p) for p in parts])
    assert torch.equal(joined.tokens[0], cache.tokens[0]) and torch.equal(joined.sample_latents, cache.sample_latents)
    assert np.array_equal(joined.latent_start, cache.latent_start)
    with pytest.raises(ValueError, match="6 demonstration episodes cannot be split over 7 ranks"):
        episode_range(6, 0, 7)
    with pytest.raises(ValueError, match=r"are part \(0, 4\) .*, but this process is rank 0 of 1"):
        Trainer(parts[0], os.devnull, _config(), progress=False)


def _command_worker(rank: int, world_size: int, demos: str, root: str) -> int:
    enter_rank_folder(rank, root)
    from sb3_worldvln.cli import main

    return main(["sft", "--out", "run", "--demos", demos, "--episodes", "4", "--n-envs", "2", "--height", "32",
                 "--width", "32", "--preset", "tiny", "--minutes", "0.02", "--min-main-steps", "2", "--final-eval",
                 "0", "--no-teacher"])


def test_the_sft_command_under_torchrun_collects_once_and_writes_on_rank_0(tmp_path):
    demos = tmp_path / "demos"  # not there yet: rank 0 collects it while rank 1 waits, then both read it
    assert spawn_loopback_ranks(_command_worker, 2, str(demos), str(tmp_path)) == {0: 0, 1: 0}
    assert files_under(tmp_path / "rank1") == []
    report = json.loads((tmp_path / "rank0" / "run" / "history.json").read_text())
    assert report["world_size"] == 2 and report["demonstrations"]["episodes"] == 4
    assert report["phases"]["main"]["steps"] >= 2
    assert json.loads((demos / "manifest.json").read_text())["complete"]


def _failing_first_worker(rank: int, world_size: int, root: str) -> str:
    enter_rank_folder(rank, root)
    from sb3_worldvln.distributed import init_distributed, main_process_first, shutdown

    ctx = init_distributed("cpu", timeout_s=60)
    try:
        with main_process_first(ctx):
            if ctx.is_main:
                raise ValueError("the collection failed")
        return "entered"
    except (ValueError, RuntimeError) as error:
        return str(error)
    finally:
        shutdown()


def test_the_ranks_waiting_for_rank_0_fail_at_once_when_it_fails(tmp_path):
    results = spawn_loopback_ranks(_failing_first_worker, 2, str(tmp_path))
    assert results == {0: "the collection failed",
                       1: "rank 1: rank 0 failed in the work this rank waits for (see its error)"}
