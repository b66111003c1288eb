import json
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from sb3_worldvln import GRPO
from sb3_worldvln.commands.eval import load_model
from sb3_worldvln.envs.config import EnvConfig
from sb3_worldvln.envs.core import SimulatorCore
from sb3_worldvln.envs.geometry import to_local
from sb3_worldvln.envs.tasks import make_episode
from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
from sb3_worldvln.sft import DemoData, SFTConfig, Trainer, collect_demonstrations, observation_frames
from sb3_worldvln.sft.data import GOAL_SCALE_M, demo_goals, goal_in_body_frame
from sb3_worldvln.sft.hooks import PlanLine
from sb3_worldvln.sft.state import BestTokenizer, PhaseStats
from sb3_worldvln.sft.train import CHECKPOINT, MODEL_ZIP, TOKENIZER_ZIP, raw_path, snapshot_path

ENV = dict(height=32, width=32)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos")
    collect_demonstrations("uavflow", path, 12, n_envs=4, shard_episodes=5, progress=False, **ENV)
    return path


def _config(**kw):
    steps = kw.pop("max_steps", dict(tokenizer=2, teacher=2, align=2, main=3))
    kw.setdefault("teacher", False)
    return SFTConfig(preset="tiny", minutes=30, batch_size=8, max_steps=steps, **kw)


def test_demonstrations_shards_and_manifest(demos):
    manifest = json.loads((demos / "manifest.json").read_text())
    assert [s["episodes"] for s in manifest["shards"]] == [5, 5, 2]
    assert manifest["episodes"] == 12 and manifest["complete"]
    data = DemoData(demos)
    assert list(data.episode_ids) == list(range(12))
    assert len(data) == manifest["samples"] == sum(s["samples"] for s in manifest["shards"])
    # Every episode's video is its first frame plus K frames per recorded segment, segments 0, 1, ...
    for e in range(12):
        segments = data.segment[data.sample_episode == e]
        assert list(segments) == list(range(len(segments)))
        assert data.video_len[e] == 1 + 8 * len(segments)
    # The oracle ends every episode with a stop segment (all zero), recorded as a label.
    last = [np.flatnonzero(data.sample_episode == e)[-1] for e in range(12)]
    assert np.allclose(data.expert_action[last], 0)


def test_observation_frames_and_labels_replay_the_env(demos):
    data = DemoData(demos)
    core = SimulatorCore(EnvConfig.from_kwargs(suite="uavflow", **ENV), 1)
    e = 7
    infos = core.reset_slots([0], [np.random.default_rng(0)], [{"episode_id": int(data.episode_ids[e])}])
    video = data.frames[data.video_start[e] : data.video_start[e] + data.video_len[e]]
    for j, i in enumerate(np.flatnonzero(data.sample_episode == e)):
        obs = core.observations()
        np.testing.assert_array_equal(observation_frames(video, j, 8, 8), obs["frames"][0])
        np.testing.assert_array_equal(data.observation_frames(np.array([i]))[0], obs["frames"][0])
        np.testing.assert_array_equal(data.instruction[i], obs["instruction"][0])
        np.testing.assert_allclose(data.state[i], obs["state"][0])
        np.testing.assert_allclose(data.expert_action[i], infos[0]["expert_action"])
        _, _, _, infos = core.step(core.check_actions(data.action[i][None]))


def test_resume_skips_finished_shards_and_rejects_other_arguments(demos, tmp_path):
    mtimes = {f: os.stat(demos / f).st_mtime_ns for f in os.listdir(demos)}
    collect_demonstrations("uavflow", demos, 12, n_envs=4, shard_episodes=5, progress=False, **ENV)
    assert {f: os.stat(demos / f).st_mtime_ns for f in os.listdir(demos)} == mtimes
    with pytest.raises(ValueError, match="different collection"):
        collect_demonstrations("uavflow", demos, 13, n_envs=4, shard_episodes=5, progress=False, **ENV)
    with pytest.raises(ValueError, match="different collection"):
        collect_demonstrations("uavflow", demos, 12, n_envs=4, shard_episodes=5, progress=False, height=48, width=32)
    # A default spelled out is the same collection as the default left implicit.
    collect_demonstrations("uavflow", demos, 12, n_envs=4, shard_episodes=5, progress=False, segment_len=8, **ENV)
    assert {f: os.stat(demos / f).st_mtime_ns for f in os.listdir(demos)} == mtimes
    # An interrupted collection: a copy holding only the first shard completes the other two, identically.
    copy = tmp_path / "partial"
    copy.mkdir()
    manifest = json.loads((demos / "manifest.json").read_text())
    manifest["shards"] = manifest["shards"][:1]
    (copy / "manifest.json").write_text(json.dumps(manifest))
    (copy / "shard_00000.npz").write_bytes((demos / "shard_00000.npz").read_bytes())
    collect_demonstrations("uavflow", copy, 12, n_envs=4, shard_episodes=5, progress=False, **ENV)
    for name in ("shard_00001.npz", "shard_00002.npz"):
        with np.load(demos / name) as a, np.load(copy / name) as b:
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key])


def test_dagger_noise_executes_perturbed_actions_with_expert_labels(tmp_path):
    collect_demonstrations("uavflow", tmp_path, 2, n_envs=2, progress=False, noise_prob=1.0, **ENV)
    with pytest.raises(ValueError, match="every segment executed a perturbed action"):
        DemoData(tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    with np.load(tmp_path / manifest["shards"][0]["file"]) as shard:
        action, expert_action = shard["action"], shard["expert_action"]
        episode = shard["sample_episode"]
    assert not np.allclose(action, expert_action)
    core = SimulatorCore(EnvConfig.from_kwargs(suite="uavflow", **ENV), 1)
    infos = core.reset_slots([0], [np.random.default_rng(0)], [{"episode_id": 0}])
    for i in np.flatnonzero(episode == 0):
        np.testing.assert_allclose(expert_action[i], infos[0]["expert_action"])
        _, _, _, infos = core.step(core.check_actions(action[i][None]))


def test_perturbed_segments_are_history_only(tmp_path):
    collect_demonstrations("uavflow", tmp_path / "d", 12, n_envs=4, progress=False, noise_prob=0.4, **ENV)
    data = DemoData(tmp_path / "d")
    assert 0 < data.perturbed.sum() < len(data)
    np.testing.assert_array_equal(data.perturbed, np.any(data.action != data.expert_action, axis=(1, 2)))
    trainer = Trainer(data, tmp_path / "run", _config(max_steps=dict(tokenizer=1, main=0)), progress=False)
    trainer.run()
    trainer.cache = None  # what a resumed run does: the flags come back with the loaded cache
    trainer._ensure_cache()
    drawn = np.concatenate([trainer._sample() for _ in range(50)])
    assert not data.perturbed[drawn].any()
    assert set(drawn) == set(data.labelled)  # 400 draws of fewer than 100 labelled samples
    # K = 8 frames of context: one history clip (the previous segment's frames), then the target clip.
    index = data.labelled
    scored = trainer._scored_clips(index).numpy()
    previous = np.where(data.segment[index] > 0, data.perturbed[np.maximum(index - 1, 0)], False)
    np.testing.assert_array_equal(scored, np.stack([~previous, np.ones(len(index), bool)], 1))
    assert not scored[:, 0].all()
    losses = trainer.main_losses(index[:8])
    assert torch.isfinite(losses["wm"]) and losses["wm"] > 0


def test_mixed_instructions_phrase_each_episode_fixed_or_open_as_its_env_reset_does(tmp_path):
    collect_demonstrations("uavflow", tmp_path, 16, n_envs=4, progress=False, instructions="mixed", **ENV)
    data = DemoData(tmp_path)
    assert data.manifest["spec"]["instructions"] == "mixed"
    styles = []
    core = SimulatorCore(EnvConfig.from_kwargs(suite="uavflow", **ENV), 1)
    for e, episode_id in enumerate(data.episode_ids):
        first = np.flatnonzero(data.sample_episode == e)[0]
        texts = {}
        for style in ("fixed", "open"):
            core.reset_slots([0], [np.random.default_rng(0)], [{"episode_id": int(episode_id), "instructions": style}])
            texts[style] = core.observations()["instruction"][0]
        assert not np.array_equal(texts["fixed"], texts["open"])
        matches = [s for s, ids in texts.items() if np.array_equal(ids, data.instruction[first])]
        assert len(matches) == 1
        styles.append(matches[0])
    assert 4 <= styles.count("open") <= 12  # about half of 16, drawn per episode


def test_demo_instructions_must_be_a_style_or_a_file(tmp_path):
    with pytest.raises(ValueError, match="instructions='paraphrased' is neither one of"):
        collect_demonstrations("uavflow", tmp_path / "d", 2, progress=False, instructions="paraphrased", **ENV)
    assert not (tmp_path / "d").exists()


def test_token_cache_equals_the_extractors_clip_tokens(demos, tmp_path):
    trainer = Trainer(DemoData(demos), tmp_path, _config(max_steps=dict(tokenizer=1, main=0)), progress=False)
    trainer.run()
    data, extractor = trainer.data, trainer.policy.extractor
    for i in range(len(data)):
        e = data.sample_episode[i]
        video = data.frames[data.video_start[e] : data.video_start[e] + data.video_len[e]]
        seg = data.segment[i]
        frames = np.concatenate([observation_frames(video, seg, 8, 8), video[1 + seg * 8 : 1 + (seg + 1) * 8]])
        expected = extractor.clip_tokens(torch.from_numpy(frames)[None])
        got = [list(c) for c in zip(*(extractor.split_clips(t) for t in trainer.cache.batch(np.array([i]))))]
        assert len(got) == len(expected) == 3  # first frame, context clip, target clip
        for clip_expected, clip_got in zip(expected, got):
            for a, b in zip(clip_expected, clip_got):
                torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("decoder_latents, overrides", [("gt", {}), ("predicted", {}),
                                                        ("predicted", {"frame_stem_downsample": 8})])
def test_main_steps_reduce_the_loss_on_a_fixed_batch(demos, tmp_path, decoder_latents, overrides):
    torch.manual_seed(0)
    trainer = Trainer(DemoData(demos), tmp_path, _config(decoder_latents=decoder_latents, lr=3e-3,
                                                        max_steps=dict(tokenizer=2, main=0),
                                                        model_overrides=overrides), progress=False)
    trainer.run()
    index = np.arange(8)
    with torch.no_grad():
        before = {k: float(v) for k, v in trainer.main_losses(index).items()}
    stem = trainer.world_model.frame_stem
    stem_before = None if stem is None else [p.detach().clone() for p in stem.parameters()]
    for _ in range(20):
        trainer.main_step(index)
    with torch.no_grad():
        after = {k: float(v) for k, v in trainer.main_losses(index).items()}
    assert after["wm"] < 0.8 * before["wm"]
    assert after["act"] < 0.8 * before["act"]
    if stem is not None:  # the frame stem trains with the world model
        assert all(not torch.equal(a, b) for a, b in zip(stem_before, stem.parameters()))


def test_goal_in_body_frame_by_hand():
    # A drone at (0, 10, 3) facing +y (yaw 90 degrees); the goal 10 m along +x (its right), 2 m up,
    # facing -x (a quarter turn more to the left).
    got = goal_in_body_frame(np.array([[10.0, 10.0, 5.0, np.pi]]), np.array([[0.0, 10.0, 3.0, np.pi / 2]]))
    np.testing.assert_allclose(got, [[0.0, -1.0, 0.2, 1.0, 0.0]], atol=1e-6)


def test_demo_goals_point_at_each_episodes_last_reference_pose(demos):
    data = DemoData(demos)
    goals = demo_goals(data)
    assert goals.shape == (len(data), 5) and goals.dtype == np.float32
    # The last sample of an expert episode starts where the oracle has (almost) arrived.
    last = [np.flatnonzero(data.sample_episode == e)[-1] for e in range(len(data.episode_ids))]
    first = [np.flatnonzero(data.sample_episode == e)[0] for e in range(len(data.episode_ids))]
    distance = np.linalg.norm(goals[:, :3], axis=1) * GOAL_SCALE_M
    assert distance[last].mean() < 0.5 * distance[first].mean()
    spec = data.manifest["spec"]
    episode = make_episode(spec["suite"], spec["split"], int(data.episode_ids[0]))
    expected = goal_in_body_frame(to_local(episode.goal, episode.start)[None], np.zeros((1, 4)))
    np.testing.assert_allclose(goals[first[0]], expected[0], atol=1e-5)  # the start pose is the origin


def _losses_before_and_after(trainer: Trainer, index: np.ndarray, steps: int) -> tuple[dict, dict]:
    """Main-phase losses on one batch before and after ``steps`` main steps on it."""
    with torch.no_grad():
        before = {k: float(v) for k, v in trainer.main_losses(index).items()}
    for _ in range(steps):
        trainer.main_step(index)
    with torch.no_grad():
        after = {k: float(v) for k, v in trainer.main_losses(index).items()}
    return before, after


def test_goal_loss_trains_its_head_and_stays_out_of_the_policy(demos, tmp_path):
    torch.manual_seed(0)
    trainer = Trainer(DemoData(demos), tmp_path, _config(lr=3e-3, goal_weight=1.0, max_steps=dict(tokenizer=2, main=0)),
                      progress=False)
    trainer.run()
    index = np.arange(8)
    before, after = _losses_before_and_after(trainer, index, 20)
    assert after["goal"] < 0.5 * before["goal"]
    assert before["loss"] == pytest.approx(before["wm"] + before["act"] + before["goal"], rel=1e-5)
    assert not any("goal" in name for name in trainer.policy.state_dict())
    trainer.save_checkpoint()
    again = Trainer(DemoData(demos), tmp_path, _config(lr=3e-3, goal_weight=1.0), progress=False)
    assert again.load_checkpoint()
    for a, b in zip(again.goal_head.parameters(), trainer.goal_head.parameters()):
        torch.testing.assert_close(a, b)
    plain = Trainer(DemoData(demos), tmp_path / "plain", _config(max_steps=dict(tokenizer=2, main=0)), progress=False)
    plain.run()
    assert plain.goal_head is None and "goal" not in plain.main_losses(index)


def test_language_loss_trains_its_head_and_the_text_encoder_and_stays_out_of_the_policy(demos, tmp_path):
    config = dict(lr=3e-3, language_weight=1.0)
    torch.manual_seed(0)
    trainer = Trainer(DemoData(demos), tmp_path, _config(max_steps=dict(tokenizer=2, main=0), **config), progress=False)
    trainer.run()
    encoder_before = [p.detach().clone() for p in trainer.text_encoder.parameters()]
    before, after = _losses_before_and_after(trainer, np.arange(8), 25)
    assert after["language"] < 0.5 * before["language"]
    assert before["loss"] == pytest.approx(before["wm"] + before["act"] + before["language"], rel=1e-5)
    assert any(not torch.equal(a, b) for a, b in zip(encoder_before, trainer.text_encoder.parameters()))
    assert not any("language" in name for name in trainer.policy.state_dict())
    trainer.save_checkpoint()
    again = Trainer(DemoData(demos), tmp_path, _config(**config), progress=False)
    assert again.load_checkpoint()
    for a, b in zip(again.language_head.parameters(), trainer.language_head.parameters()):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("frame_stem_downsample", [0, 8])
def test_direct_mapping_trains_the_action_loss_only(demos, tmp_path, frame_stem_downsample):
    torch.manual_seed(0)
    config = _config(lr=3e-3, max_steps=dict(tokenizer=2, main=0),
                     model_overrides={"direct_mapping": True, "frame_stem_downsample": frame_stem_downsample})
    trainer = Trainer(DemoData(demos), tmp_path, config, progress=False)
    trainer.run()
    index = np.arange(8)
    with torch.no_grad():
        before = {k: float(v) for k, v in trainer.main_losses(index).items()}
    head = trainer.world_model.head.weight.detach().clone()
    for _ in range(20):
        trainer.main_step(index)
    with torch.no_grad():
        after = {k: float(v) for k, v in trainer.main_losses(index).items()}
    assert before["wm"] == after["wm"] == 0.0 and "act_gt" not in after
    assert after["act"] < 0.8 * before["act"]
    torch.testing.assert_close(trainer.world_model.head.weight, head)  # no token prediction is trained


def test_tokenizer_phase_reduces_reconstruction_error_and_freezes_the_tokenizer(demos, tmp_path):
    torch.manual_seed(0)
    trainer = Trainer(DemoData(demos), tmp_path, _config(lr=3e-3, max_steps=dict(tokenizer=0, main=0)),
                      progress=False)
    index = np.arange(8)
    trainer.tokenizer.requires_grad_(True)
    first = trainer.tokenizer_step(index)["reconstruction"]
    for _ in range(20):
        last = trainer.tokenizer_step(index)["reconstruction"]
    assert last < 0.75 * first
    trainer.run()
    assert not any(p.requires_grad for p in trainer.tokenizer.parameters())


@pytest.mark.parametrize("keep_best", [True, False])
def test_tokenizer_is_frozen_at_its_best_smoothed_reconstruction(demos, tmp_path, keep_best):
    trainer = Trainer(DemoData(demos), tmp_path, _config(tokenizer_keep_best=keep_best,
                                                         max_steps=dict(tokenizer=200, main=0)), progress=False)
    weight = next(trainer.tokenizer.parameters())
    start = weight.detach().clone()

    def scripted_step(index):  # the weight counts the steps; the loss dips over steps 101-150, then spikes
        with torch.no_grad():
            weight.add_(1.0)
        step = trainer.state.step + 1
        return {"reconstruction": 1.0 if step <= 100 else 0.1 if step <= 150 else 5.0}

    trainer.tokenizer_step = scripted_step
    trainer.run()
    # Looks every 25 steps from step 50: the smoothed loss is lowest at the look at step 150.
    kept = 150 if keep_best else 200
    torch.testing.assert_close(next(trainer.tokenizer.parameters()), start + kept)
    if keep_best:
        record = trainer.report["tokenizer_kept"]
        assert (record["step"], record["last_step"]) == (150, 200)
        assert record["reconstruction"] < 0.5 < record["last_reconstruction"]
    else:
        assert trainer.report["tokenizer_kept"] is None


def test_checkpoint_carries_the_tokenizer_phases_best_weights(demos, tmp_path):
    trainer = Trainer(DemoData(demos), tmp_path, _config(), progress=False)
    weights = {k: torch.full_like(v, 0.5) for k, v in trainer.tokenizer.state_dict().items()}
    trainer.state.best_tokenizer = BestTokenizer(75, 0.02, weights)
    trainer.save_checkpoint()
    resumed = Trainer(DemoData(demos), tmp_path, _config(), progress=False)
    assert resumed.load_checkpoint()
    assert (resumed.state.best_tokenizer.step, resumed.state.best_tokenizer.reconstruction) == (75, 0.02)
    for key, value in resumed.state.best_tokenizer.weights.items():
        torch.testing.assert_close(value, weights[key])


@pytest.mark.parametrize("source_zip", [MODEL_ZIP, TOKENIZER_ZIP])
def test_tokenizer_from_freezes_another_runs_tokenizer_and_reads_its_tokens(demos, tmp_path, source_zip):
    source = Trainer(DemoData(demos), tmp_path / "source", _config(max_steps=dict(tokenizer=3, main=2)),
                     progress=False)
    source.run()
    expected = source.tokenizer.state_dict()
    # tokenizer.zip is the model as the tokenizer phase left it: the main phase trained on after it.
    early = PPO.load(tmp_path / "source" / TOKENIZER_ZIP, device="cpu").policy.state_dict()
    final = source.policy.state_dict()
    assert all(torch.equal(early[f"features_extractor.tokenizer.{k}"], v) for k, v in expected.items())
    assert not all(torch.equal(early[k], final[k]) for k in early if k.startswith("features_extractor.world_model."))
    borrower = Trainer(DemoData(demos), tmp_path / "borrower",
                       _config(seed=1, tokenizer_from=tmp_path / "source" / source_zip,
                               max_steps=dict(tokenizer=3, main=1)), progress=False)
    assert not torch.equal(next(iter(borrower.tokenizer.state_dict().values())), next(iter(expected.values())))
    borrower.run()
    for key, value in borrower.tokenizer.state_dict().items():
        torch.testing.assert_close(value, expected[key], rtol=0, atol=0)
    assert borrower.state.phase_stats["tokenizer"] == PhaseStats(0, 0.0)
    assert not (tmp_path / "borrower" / TOKENIZER_ZIP).exists()  # nothing of its own to lend
    assert not any(p.requires_grad for p in borrower.tokenizer.parameters())
    with np.load(tmp_path / "source" / "tokens.npz") as a, np.load(tmp_path / "borrower" / "tokens.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])


def test_tokenizer_from_refuses_a_tokenizer_built_otherwise(demos, tmp_path):
    from sb3_worldvln.cli import main

    Trainer(DemoData(demos), tmp_path / "source", _config(model_overrides={"codebook_size": 16},
                                                          max_steps=dict(tokenizer=1, main=0)), progress=False).run()
    borrower = Trainer(DemoData(demos), tmp_path / "borrower",
                       _config(tokenizer_from=tmp_path / "source" / MODEL_ZIP), progress=False)
    with pytest.raises(ValueError, match=r"codebook_size=16 \(this run: 32\)"):
        borrower.run()
    # The command refuses it (and a missing zip) before it collects any demonstration.
    common = ["sft", "--episodes", "2", "--n-envs", "2", "--height", "32", "--width", "32", "--preset", "tiny",
              "--minutes", "0.01", "--final-eval", "0"]
    for source in (tmp_path / "source" / MODEL_ZIP, tmp_path / "missing.zip"):
        assert main([*common, "--out", str(tmp_path / "refused"), "--tokenizer-from", str(source)]) == 2
        assert not (tmp_path / "refused").exists()


def _start_main(trainer, cache_seconds: float) -> None:
    """The trainer at the start of its main phase, the token cache having taken ``cache_seconds``."""
    trainer.state.phase_stats["cache"] = PhaseStats(0, cache_seconds)
    trainer.state.start_phase("main")
    trainer.hooks = [PlanLine()]  # the plan line alone: no log or checkpoint is written


def _counting_step(seconds: float = 0.0):
    def step():
        time.sleep(seconds)
        return {"loss": 1.0}
    return step


def test_main_phase_runs_its_floor_when_the_token_cache_ate_its_budget(demos, tmp_path, capsys):
    trainer = Trainer(DemoData(demos), tmp_path, _config(max_steps={}, min_main_steps=3), progress=False)
    budget = trainer.config.phase_seconds("main")
    _start_main(trainer, budget + 5)
    trainer._loop("main", _counting_step(), 8)
    assert trainer.state.step == 3  # the floor: the saved policy has trained
    line, = capsys.readouterr().out.splitlines()
    assert line.startswith(f"[sft] main phase: 0 s of its planned {budget:.0f} s left after caching the tokens "
                           f"({budget + 5:.0f} s): this machine is too slow for the planned 30-minute budget")
    assert "runs its floor of 3 steps" in line
    trainer.state.start_phase("main")
    trainer.config.min_main_steps = 0  # the clock alone: no time, no step
    trainer._loop("main", lambda: pytest.fail("no main step fits the budget"), 8)
    assert trainer.state.step == 0


def test_main_phase_prints_its_step_estimate_and_overrun(demos, tmp_path, capsys):
    trainer = Trainer(DemoData(demos), tmp_path, _config(max_steps=dict(main=4)), progress=False)
    _start_main(trainer, 1.0)
    trainer._loop("main", _counting_step(), 8)
    line, = capsys.readouterr().out.splitlines()
    assert trainer.state.step == 4 and "steps at" in line and "too slow" not in line
    planned = trainer.config.phase_seconds("main")
    _start_main(trainer, planned - 0.02)  # 20 ms left
    trainer.config.min_main_steps = 5
    trainer.config.max_steps = {}
    trainer._loop("main", _counting_step(0.01), 8)
    assert trainer.state.step == 5
    line, = capsys.readouterr().out.splitlines()
    assert re.search(r"about [0-2] steps at 0\.0\d s/step: this machine is too slow .* "
                     r"floor of 5 steps, about \d+ s over", line)


def test_checkpoint_resume_continues_the_step_count(demos, tmp_path):
    cfg = _config(teacher=True)
    first = Trainer(DemoData(demos), tmp_path, cfg, progress=False)
    first.run()
    assert first.state.phase_stats["main"].steps == 3
    assert first.state.total_steps == 2 + 2 + 2 + 3
    saved = {k: v.clone() for k, v in first.policy.state_dict().items()}

    more = _config(teacher=True, max_steps=dict(tokenizer=2, teacher=2, align=2, main=5))
    second = Trainer(DemoData(demos), tmp_path, more, progress=False)
    assert second.load_checkpoint()
    for key, value in second.policy.state_dict().items():
        torch.testing.assert_close(value, saved[key])
    assert second.state.optimizers["main"].state_dict()["state"]  # Adam moments came back
    # A finished run resumed with a larger main budget trains on from main step 3, nothing else again.
    third = Trainer(DemoData(demos), tmp_path, more, progress=False)
    third.run(resume=True)
    assert third.state.phase_stats["main"].steps == 5
    assert third.state.phase_stats["tokenizer"].steps == 2
    assert third.state.total_steps == 2 + 2 + 2 + 5


def test_resume_mid_run_restarts_where_it_stopped(demos, tmp_path):
    # Stop after the tokenizer phase (main budget 0 steps), then resume with 3 main steps.
    Trainer(DemoData(demos), tmp_path, _config(max_steps=dict(tokenizer=2, main=0)), progress=False).run()
    trainer = Trainer(DemoData(demos), tmp_path, _config(), progress=False)
    trainer.load_checkpoint()
    trainer.state.start_phase("main")
    trainer.save_checkpoint()
    resumed = Trainer(DemoData(demos), tmp_path, _config(), progress=False)
    resumed.run(resume=True)
    assert resumed.state.phase_stats["main"].steps == 3
    assert resumed.state.phase_stats["tokenizer"].steps == 2  # not trained again
    assert os.path.exists(tmp_path / CHECKPOINT)


def test_snapshots_save_the_policy_at_their_training_minutes(demos, tmp_path):
    # Marks far below one step's time: the first falls before the main phase (saved at its first
    # step), and every mark is saved once, in order, even when one step crosses several.
    marks = (1e-4, 2e-4, 1e3)
    trainer = Trainer(DemoData(demos), tmp_path, _config(snapshot_minutes=marks), progress=False)
    model = trainer.run()
    snapshots = trainer.report["snapshots"]
    assert [s["minutes"] for s in snapshots] == [1e-4, 2e-4]  # 1000 minutes never reached
    assert [s["main_steps"] for s in snapshots] == [1, 1]
    assert not os.path.exists(snapshot_path(tmp_path, 1e3))
    env = AerialVLNVecEnv(2, **ENV)
    obs = env.reset()
    after_one = PPO.load(snapshot_path(tmp_path, 1e-4), env=env, device="cpu").predict(obs, deterministic=True)[0]
    final = model.predict(obs, deterministic=True)[0]
    assert not np.allclose(after_one, final)  # taken after main step 1 of 3, not at the end
    # A resumed run does not take the same snapshots again.
    stamp = os.stat(snapshot_path(tmp_path, 1e-4)).st_mtime_ns
    Trainer(DemoData(demos), tmp_path, _config(snapshot_minutes=marks), progress=False).run(resume=True)
    assert os.stat(snapshot_path(tmp_path, 1e-4)).st_mtime_ns == stamp


def test_weight_average_is_the_saved_model_and_resumes(demos, tmp_path):
    # Samples at main steps 2 and 4 of 5: model.zip holds their mean, model_raw.zip the step-5 weights.
    config = _config(max_steps=dict(tokenizer=2, main=5), average_from_minutes=0, average_every=2)
    trainer = Trainer(DemoData(demos), tmp_path, config, progress=False)
    samples = []
    average = trainer.state.weight_average
    add = average.add
    average.add = lambda state: (samples.append({k: v.clone() for k, v in state.items()}), add(state))
    model = trainer.run()
    assert len(samples) == trainer.report["weight_average_samples"] == 2
    raw = PPO.load(raw_path(tmp_path / MODEL_ZIP), device="cpu").policy.state_dict()
    saved = PPO.load(tmp_path / MODEL_ZIP, device="cpu").policy.state_dict()
    moved = [name for name, value in samples[0].items()
             if value.is_floating_point() and not torch.equal(value, samples[1][name])]
    assert moved  # the main phase trained between the samples, so the mean differs from each
    for name in moved:
        expected = (samples[0][name].double() + samples[1][name].double()) / 2
        torch.testing.assert_close(saved[name], expected.to(saved[name].dtype))
        torch.testing.assert_close(model.policy.state_dict()[name], saved[name])  # returned = saved
        assert not torch.equal(raw[name], saved[name])
    # The checkpoint holds the run's own weights and the average: two more steps add one sample.
    resumed = Trainer(DemoData(demos), tmp_path, _config(max_steps=dict(tokenizer=2, main=7),
                                                         average_from_minutes=0, average_every=2), progress=False)
    resumed.run(resume=True)
    assert resumed.state.weight_average.count == 3
    assert resumed.report["weight_average_samples"] == 3


def test_weight_average_off_or_not_reached_saves_the_run_weights(demos, tmp_path):
    trainer = Trainer(DemoData(demos), tmp_path, _config(average_from_minutes=1e3), progress=False)
    trainer.run()
    assert trainer.report["weight_average_samples"] == 0
    assert not os.path.exists(raw_path(tmp_path / MODEL_ZIP))
    with pytest.raises(ValueError, match="average_from_minutes=-1"):
        _config(average_from_minutes=-1)
    with pytest.raises(ValueError, match="average_every=0"):
        _config(average_every=0)


def test_snapshot_curve_benchmark_evaluates_every_snapshot(demos, tmp_path):
    Trainer(DemoData(demos), tmp_path, _config(snapshot_minutes=(1e-4,)), progress=False).run()
    script = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "sft_snapshot_curve.py")
    out = tmp_path / "curve.json"
    subprocess.run([sys.executable, script, "--run", str(tmp_path), "--episodes", "3", "--n-envs", "3",
                    "--deterministic-mode", "local", "--json", str(out), "--markdown", str(tmp_path / "curve.md")],
                   check=True, capture_output=True)
    records = json.loads(out.read_text())
    assert [(r["minutes"], r["instructions"]) for r in records][0] == (1e-4, "fixed")
    assert {r["deterministic_mode"] for r in records} == {"local"}
    assert [r["model"] for r in records] == ["model_0.0001min.zip"] * 2 + [MODEL_ZIP] * 2
    assert [r["main_steps"] for r in records] == [1, 1, 3, 3]
    assert all(r["episodes"] == 3 and 0 <= r["sr"] <= 100 for r in records)
    assert "| 0.0001 min | fixed |" in (tmp_path / "curve.md").read_text()


def test_codebook_benchmark_reports_every_variant_and_scale(demos, tmp_path):
    script = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "tokenizer_codebook.py")
    out = tmp_path / "codebook.json"
    subprocess.run([sys.executable, script, "--demos", str(demos), "--preset", "tiny", "--steps", "2",
                    "--eval-clips", "8", "--variant", "dead_code_threshold=0", "--variant",
                    "dead_code_threshold=0.1,codebook='per_scale'", "--json", str(out)],
                   check=True, capture_output=True)
    records = json.loads(out.read_text())
    assert [r["overrides"] for r in records] == [
        {"dead_code_threshold": 0}, {"dead_code_threshold": 0.1, "codebook": "per_scale"}]
    for r in records:
        *scales, continuous = r["scales"]
        assert [s["grid"] for s in scales] == [[1, 1], [2, 2], [4, 4]]  # 32x32 frames, 8x tokenizer
        # 8 clips x 3 latent frames x cells: the counts are bounded by both the codebook and the cells.
        assert all(1 <= s["codes_used"] <= min(32, 24 * s["grid"][0] ** 2) for s in scales)
        assert all(1 <= s["perplexity"] <= s["codes_used"] + 1e-6 for s in scales)
        assert continuous["scale"] == "continuous" and continuous["pixel_mse"] > 0
    # --model reports a trained model's own tokenizer on the same clips.
    Trainer(DemoData(demos), tmp_path / "run", _config(), progress=False).run()
    subprocess.run([sys.executable, script, "--demos", str(demos), "--eval-clips", "8", "--model",
                    str(tmp_path / "run" / MODEL_ZIP), "--json", str(out)], check=True, capture_output=True)
    (record,) = json.loads(out.read_text())
    assert record["model"].endswith(MODEL_ZIP) and record["codebook_size"] == 32 and len(record["scales"]) == 4


def _benchmark(name: str) -> str:
    return os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", name)


def _benchmark_module(name: str):
    """The script ``benchmarks/{name}.py`` imported as a module, its folder on sys.path as when it runs."""
    import importlib

    sys.path.insert(0, os.path.dirname(_benchmark(f"{name}.py")))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.pop(0)


def test_tokenizer_stability_finds_the_collapse_step_by_hand():
    find_collapse = _benchmark_module("tokenizer_stability").find_collapse
    # Smoothed: 0.5 for 10 steps, then 0.69, 0.8762, 1.0587 (> 2 x 0.5 at step 13), 1.2375.
    series = [0.5] * 10 + [10.0] * 5
    step, smoothed = find_collapse(series, warmup=0, factor=2.0)
    assert step == 13 and smoothed[-1] == pytest.approx(1.058676)
    assert find_collapse(series, warmup=13, factor=2.0)[0] == 14
    assert find_collapse(series, warmup=0, factor=3.0)[0] is None


def test_tokenizer_stability_replays_the_sft_tokenizer_phase(demos, tmp_path):
    trainer = Trainer(DemoData(demos), tmp_path / "run", _config(max_steps=dict(tokenizer=30, main=0),
                                                                 tokenizer_keep_best=False), progress=False)
    trainer.run()
    out = tmp_path / "stability.json"
    subprocess.run([sys.executable, _benchmark("tokenizer_stability.py"), "--demos", str(demos), "--preset", "tiny",
                    "--steps", "30", "--trace-every", "10", "--variant", "dead_code_pool='all'", "--variant", "",
                    "--json", str(out), "--save-dir", str(tmp_path / "zips")], check=True, capture_output=True,
                   env={**os.environ, "OMP_NUM_THREADS": "1"})
    records = json.loads(out.read_text())
    assert [r["overrides"] for r in records] == [{"dead_code_pool": "all"}, {}]
    # The second variant's zip holds the run's tokenizer weights (same steps, no keep-best).
    assert records[1]["zip"] == str(tmp_path / "zips" / "variant_1.zip")
    saved = PPO.load(records[1]["zip"], device="cpu").policy.extractor.tokenizer.state_dict()
    for key, value in trainer.tokenizer.state_dict().items():
        torch.testing.assert_close(saved[key], value, rtol=0, atol=0)
    # The same batches and updates as the run's tokenizer phase: its smoothed loss to the last digit.
    assert records[1]["final_reconstruction"] == trainer.state.loss_ema["tokenizer"]["reconstruction"]
    for record in records:
        assert record["steps"] == 30 and record["collapse_step"] is None  # warmup 100: no call yet
        assert [t["step"] for t in record["trace"]] == [10, 20, 30]
        assert all(t["latent_rms"] > 0 for t in record["trace"])
        assert [r["step"] for r in record["restarts"]] == [25]  # the first look for dead codes
        assert record["best_reconstruction"] <= record["final_reconstruction"]


def test_main_throughput_benchmark_runs_each_variants_main_phase(demos, tmp_path):
    out = tmp_path / "throughput.json"
    subprocess.run([sys.executable, _benchmark("sft_main_throughput.py"), "--demos", str(demos), "--preset", "tiny",
                    "--steps", "2", "--variant", "", "--variant", "spatial_downsample=4", "--json", str(out)],
                   check=True, capture_output=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    records = json.loads(out.read_text())
    # tiny at 32x32: 8x gives a 4x4 latent (scales 1, 2, 4), 4x an 8x8 one (1, 2, 4, 8).
    assert [r["tokens_per_frame"] for r in records] == [21, 85]
    assert all(r["main_steps"] == 2 and r["main_samples_per_s"] > 0 and r["cache_seconds"] > 0 for r in records)


def test_number_reading_subset_keeps_the_classes_episodes_exactly(demos, tmp_path):
    bench = _benchmark_module("number_reading")
    source = DemoData(demos)
    classes = sorted(set(source.categories))[:2]
    manifest = bench.subset_demos(str(demos), str(tmp_path / "sub"), classes)
    subset = DemoData(tmp_path / "sub")
    kept = [e for e in range(len(source.episode_ids)) if source.categories[e] in classes]
    assert list(subset.episode_ids) == [source.episode_ids[e] for e in kept]
    assert manifest["episodes"] == len(kept) and manifest["samples"] == len(subset)
    assert manifest["subset"]["classes"] == classes and manifest["spec"] == json.loads(
        (demos / "manifest.json").read_text())["spec"]
    # Each kept sample: same label, instruction and observation frames as in the source.
    rows = np.flatnonzero(np.isin(source.sample_episode, kept))
    np.testing.assert_array_equal(subset.expert_action, source.expert_action[rows])
    np.testing.assert_array_equal(subset.instruction, source.instruction[rows])
    np.testing.assert_array_equal(subset.segment_frames(np.arange(len(subset))), source.segment_frames(rows))
    with pytest.raises(ValueError, match="no episode of the classes"):
        bench.subset_demos(str(demos), str(tmp_path / "none"), ["no_such_class"])


def test_number_reading_rotation_fit_by_hand():
    rotation_fit = _benchmark_module("number_reading").rotation_fit
    fit = rotation_fit(np.array([60.0, -90.0]), np.array([75.0, -75.0]))
    # slope = (60 * 75 + 90 * 75) / (60^2 + 90^2) = 11250 / 11700; errors 15 and 15 degrees.
    assert fit["slope"] == pytest.approx(11250 / 11700)
    assert fit["mean_abs_error_deg"] == pytest.approx(15.0)
    # A policy that turns the same angle whatever it is told has slope far below 1 on spread angles.
    assert rotation_fit(np.array([30.0, 180.0]), np.array([77.0, 77.0]))["slope"] < 0.6


def test_number_reading_eval_reports_classes_and_rotate_fit(demos, tmp_path):
    Trainer(DemoData(demos), tmp_path, _config(), progress=False).run()
    out = tmp_path / "numbers.json"
    script = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "number_reading.py")
    subprocess.run([sys.executable, script, "eval", "--models", str(tmp_path / MODEL_ZIP), "--classes", "rotate",
                    "--json", str(out), "--markdown", str(tmp_path / "numbers.md")], check=True, capture_output=True)
    (record,) = json.loads(out.read_text())
    assert record["classes"]["rotate"]["episodes"] == 15
    assert set(record["classes"]["rotate"]) == {"episodes", "success", "position_ok", "yaw_ok"}
    assert np.isfinite(record["rotate_fit"]["slope"]) and record["rotate_fit"]["mean_abs_error_deg"] >= 0
    assert "| rotate SR / pos / yaw |" in (tmp_path / "numbers.md").read_text()


def test_visual_grounding_within_group_fit_by_hand():
    fit = _benchmark_module("visual_grounding").within_group_fit
    # Group means removed: references (-1, 1) and (-2, 0, 2); executed (-0.5, 0.5) and (-1, 0, 1).
    following = fit([(np.array([1.0, 3.0]), np.array([5.5, 6.5])),
                     (np.array([8.0, 10.0, 12.0]), np.array([0.0, 1, 2]))])
    # slope = (0.5 + 0.5 + 2 + 2) / (1 + 1 + 4 + 4) = 0.5; spreads sqrt(10 / 5) and sqrt(2.5 / 5).
    assert following["slope"] == pytest.approx(0.5)
    assert following["reference_spread"] == pytest.approx(np.sqrt(2.0))
    assert following["executed_spread"] == pytest.approx(np.sqrt(0.5))
    canned = fit([(np.array([1.0, 3.0]), np.array([7.0, 7.0])), (np.array([8.0, 10.0]), np.array([-2.0, -2.0]))])
    assert canned["slope"] == 0.0 and canned["executed_spread"] == 0.0
    # Positions: (n, 2) arrays pool both coordinates.
    xy = fit([(np.array([[0.0, 0.0], [2.0, 4.0]]), np.array([[1.0, 1.0], [3.0, 5.0]]))])
    assert xy["slope"] == pytest.approx(1.0)
    assert np.isnan(fit([(np.array([1.0, 1.0]), np.array([0.0, 2.0]))])["slope"])


def test_visual_grounding_yaw_groups_facing_back_stay_whole():
    reference = np.deg2rad([175.0, -175.0, 180.0])
    executed = np.deg2rad([-170.0, 170.0, 179.0])
    ref, exe = _benchmark_module("visual_grounding").yaw_deviations(reference, executed)
    np.testing.assert_allclose(ref, [-5.0, 5.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(exe, [10.0, -10.0, -1.0], atol=1e-9)


def test_visual_grounding_reports_fits_per_class_over_its_side_groups(demos, tmp_path):
    Trainer(DemoData(demos), tmp_path, _config(), progress=False).run()
    out = tmp_path / "grounding.json"
    subprocess.run([sys.executable, _benchmark("visual_grounding.py"), "--models", str(tmp_path / MODEL_ZIP),
                    "--classes", "turn", "pass", "--json", str(out), "--markdown", str(tmp_path / "grounding.md")],
                   check=True, capture_output=True)
    (record,) = json.loads(out.read_text())
    turn, passing = record["classes"]["turn"], record["classes"]["pass"]
    assert (turn["episodes"], turn["groups"], passing["episodes"]) == (15, 1, 40)
    assert 2 <= passing["groups"] <= 4  # by the side it passes on
    # Turn starts 30 to 75 degrees off the object, either way, and ends where it started.
    assert 30 < turn["yaw_deg"]["reference_spread"] < 75 and turn["position_m"]["reference_spread"] < 0.01
    assert np.isfinite(passing["position_m"]["slope"]) and passing["position_m"]["reference_spread"] > 0
    assert "| turn |" in (tmp_path / "grounding.md").read_text()


def test_frame_stem_ablation_blinds_only_the_stem_and_reports_both(demos, tmp_path):
    ablation = _benchmark_module("frame_stem_ablation")
    config = _config(model_overrides={"frame_stem_downsample": 8})
    Trainer(DemoData(demos), tmp_path, config, progress=False).run()
    path = str(tmp_path / MODEL_ZIP)
    model = load_model(path)
    frames = [torch.randint(0, 256, (2, 32, 32, 3)).float() for _ in range(2)]
    stem = model.policy.world_model.frame_stem
    assert not torch.allclose(stem(frames[0]), stem(frames[1]))
    ablation.blind_stem(model)
    torch.testing.assert_close(stem(frames[0]), stem(frames[1]))  # every frame it gets is grey
    records = ablation.ablation_records(path, episodes=10)
    assert [(r["stem_input"], r["episodes"]) for r in records] == [("frames", 10), ("grey", 10)]
    assert all(0 <= r["sr"] <= 100 and set(r["classes"]) for r in records)
    assert "| frames |" in ablation.format_markdown(records) and "| grey |" in ablation.format_markdown(records)
    Trainer(DemoData(demos), tmp_path / "plain", _config(), progress=False).run()
    with pytest.raises(ValueError, match="no frame stem"):
        ablation.ablation_records(str(tmp_path / "plain" / MODEL_ZIP), episodes=2)


def test_tokenizer_objects_recovery_by_hand():
    recovery = _benchmark_module("tokenizer_objects").object_recovery
    real = np.zeros((2, 2, 2, 3), np.uint8)
    erased = real.copy()
    real[0, 0, 0] = 255  # episode 0: one object pixel, erased to black
    real[1, :, 0] = 102  # episode 1: two object pixels at 0.4, erased to black
    exact, dropped = recovery(real, erased, real / 255.0), recovery(real, erased, erased / 255.0)
    assert (exact["recovery"], dropped["recovery"]) == (1.0, 0.0)
    assert (exact["object_in_view"], exact["median_object_pixels"]) == (2, 1.5)
    halfway = real / 255.0 / 2  # every object pixel halfway to black: a quarter of the squared error
    assert recovery(real, erased, halfway)["recovery"] == pytest.approx(0.75)
    assert recovery(real, erased, halfway)["median_episode_recovery"] == pytest.approx(0.75)
    # Pooled, episode 0 (squared error 3 against 6 x 0.16) dominates; the median weighs both alike.
    only_first = real / 255.0
    only_first[1] = 0.0
    assert recovery(real, erased, only_first)["recovery"] == pytest.approx(1 - 0.96 / 3.96)
    assert recovery(real, erased, only_first)["median_episode_recovery"] == pytest.approx(0.5)


def test_tokenizer_objects_erases_only_the_named_object_and_reports_each_model(demos, tmp_path):
    from sb3_worldvln.envs.tasks import get_scene, make_episode

    bench = _benchmark_module("tokenizer_objects")
    episode = make_episode("uavflow", "test", 0)
    scene = get_scene("uavflow", episode.scene_seed)
    landmark = scene.landmarks[episode.landmark]
    erased = bench.erase_landmark(scene, episode.landmark)
    assert erased.num_primitives == scene.num_primitives - len(landmark.primitives)
    kept = np.setdiff1d(np.arange(scene.num_primitives), landmark.primitives)
    np.testing.assert_array_equal(erased.prim_params, scene.prim_params[kept])
    views = bench.start_views(["turn"], 32, 32)
    assert len(views["episode_id"]) == 15 and views["real"].shape == views["erased"].shape == (15, 32, 32, 3)
    assert np.any(views["real"] != views["erased"])  # some named objects are in view
    Trainer(DemoData(demos), tmp_path, _config(), progress=False).run()
    out = tmp_path / "objects.json"
    subprocess.run([sys.executable, _benchmark("tokenizer_objects.py"), "--models", str(tmp_path / TOKENIZER_ZIP),
                    str(tmp_path / MODEL_ZIP), "--classes", "turn", "--json", str(out), "--strip",
                    str(tmp_path / "strip.png")], check=True, capture_output=True)
    records = json.loads(out.read_text())
    assert [r["tokens_per_frame"] for r in records] == [1 + 4 + 16] * 2  # tiny at 32x32: scales 1, 2, 4
    assert records[0]["object_in_view"] == int(np.any(views["real"] != views["erased"], axis=(1, 2, 3)).sum())
    # The main phase never trains the tokenizer: both zips reconstruct alike.
    assert records[0]["recovery"] == pytest.approx(records[1]["recovery"]) and records[0]["recovery"] < 1
    assert (tmp_path / "strip.png").read_bytes()[:4] == b"\x89PNG"


def test_saved_zip_loads_in_ppo_and_starts_grpo_and_predicts_the_same(demos, tmp_path):
    trainer = Trainer(DemoData(demos), tmp_path, _config(final_eval_episodes=2), progress=False)
    model = trainer.run()
    assert trainer.report["history"][-1]["episodes"] == 2
    path = tmp_path / MODEL_ZIP
    env = AerialVLNVecEnv(4, **ENV)
    obs = env.reset()
    expected, _ = model.predict(obs, deterministic=True)
    loaded = PPO.load(path, env=env, device="cpu")
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], expected, atol=1e-6)
    assert loaded.policy_kwargs["wm_width"] == model.policy.config.wm_width  # sizes spelled out, not only "tiny"
    fresh = GRPO("WorldVLNPolicy", env, device="cpu", policy_kwargs=dict(preset="tiny"))
    fresh.set_parameters(str(path), exact_match=False)
    np.testing.assert_allclose(fresh.predict(obs, deterministic=True)[0], expected, atol=1e-6)
    # GRPO regularises towards the loaded stage-1 policy, not the random initialisation.
    ref = fresh.ref_policy.state_dict()
    for key, value in fresh.policy.state_dict().items():
        torch.testing.assert_close(ref[key], value)


def test_sft_command_collects_trains_and_reports_val_sr(tmp_path, capsys):
    from sb3_worldvln.cli import main

    argv = ["sft", "--out", str(tmp_path), "--episodes", "4", "--n-envs", "4", "--height", "32", "--width", "32",
            "--preset", "tiny", "--minutes", "0.05", "--batch-size", "4", "--final-eval", "2"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "demonstrations: 4 episodes" in out and "final val SR" in out
    assert PPO.load(tmp_path / MODEL_ZIP, device="cpu").policy.config.height == 32
    assert main([*argv, "--resume"]) == 0  # a finished run resumes to the same end


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(minutes=0), "minutes=0 must be > 0"),
        (dict(decoder_latents="both_ways"), "decoder_latents='both_ways' is not valid"),
        (dict(tokenizer_share=0.6, teacher=True, teacher_share=0.3, align_share=0.2), "phase shares sum to 1.10"),
        (dict(max_steps={"warmup": 3}), "unknown phases \\['warmup'\\]"),
        (dict(tokenizer_lr=0.0), "tokenizer_lr=0.0 must be > 0"),
        (dict(snapshot_minutes=(30, 10)), "snapshot_minutes=\\(30.0, 10.0\\) must be positive and strictly"),
        (dict(snapshot_minutes=(0,)), "snapshot_minutes=\\(0.0,\\) must be positive"),
        (dict(lr_schedule="linear"), "lr_schedule='linear' is not valid; choose one of"),
        (dict(lr_final_ratio=1.5), "lr_final_ratio=1.5 is out of range"),
        (dict(tokenizer_from="no/such.zip"), "tokenizer_from='no/such.zip' is not a file"),
    ],
)
def test_config_errors_name_the_bad_value(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SFTConfig(**kwargs)


def test_cosine_lr_decays_from_lr_to_the_final_ratio_over_the_main_budget(demos, tmp_path):
    cfg = SFTConfig(lr=1e-3, lr_schedule="cosine", lr_final_ratio=0.1)
    assert cfg.main_lr(0.0) == pytest.approx(1e-3)
    assert cfg.main_lr(0.5) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))  # cos(pi / 2) = 0
    assert cfg.main_lr(1.0) == pytest.approx(1e-4)
    assert cfg.main_lr(2.0) == pytest.approx(1e-4)  # clamped past the budget
    assert SFTConfig(lr=1e-3).main_lr(0.7) == 1e-3  # constant by default
    # In a run the step budget sets the progress: main step s (from 0) of 4 trains at main_lr(s / 4).
    trainer = Trainer(DemoData(demos), tmp_path, _config(lr=1e-3, lr_schedule="cosine",
                                                        max_steps=dict(tokenizer=1, main=4)), progress=False)
    seen, main_step = [], trainer.main_step

    def recording_step(index):
        seen.append(trainer.optimizer("main").param_groups[0]["lr"])
        return main_step(index)

    trainer.main_step = recording_step
    trainer.run()
    assert seen == pytest.approx([cfg.main_lr(s / 4) for s in range(4)])


def test_phase_budgets_split_the_minutes():
    cfg = SFTConfig(minutes=10, tokenizer_share=0.2, teacher=True, teacher_share=0.1, align_share=0.05)
    assert cfg.phase_seconds("tokenizer") == pytest.approx(120)
    assert cfg.phase_seconds("teacher") == pytest.approx(60)
    assert cfg.phase_seconds("align") == pytest.approx(30)
    assert cfg.phase_seconds("main") == pytest.approx(390)
    assert SFTConfig(minutes=10, tokenizer_share=0.2, teacher=False).phase_seconds("teacher") == 0


def test_sft_cli_options_reach_the_run_and_bad_model_overrides_fail_before_demos(tmp_path):
    from sb3_worldvln.cli import main

    common = ["sft", "--suite", "uavflow", "--episodes", "2", "--n-envs", "2", "--height", "32", "--width", "32",
              "--preset", "tiny", "--minutes", "0.01", "--no-teacher", "--final-eval", "0"]
    for bad in ("foo=1", "dead_code_threshold=2", "codebook=per_scale"):
        try:  # argparse refuses a malformed override (SystemExit 2), the config an out-of-range one (2)
            code = main([*common, "--out", str(tmp_path / "bad"), "--model", bad])
        except SystemExit as exit_:
            code = exit_.code
        assert code == 2, bad
        assert not (tmp_path / "bad").exists()  # refused before any demonstration was collected
    out = tmp_path / "run"
    overrides = ["--model", "dead_code_threshold=0", "--model", "codebook='per_scale'"]
    assert main([*common, "--out", str(out), *overrides, "--lr-schedule", "cosine", "--instructions", "mixed",
                 "--wm-weight", "0.25", "--act-weight", "2", "--goal-weight", "0.5", "--noise-prob", "0.5",
                 "--noise-scale", "0.3", "--average-from-minutes", "0", "--average-every", "3", "--seed", "4",
                 "--demo-seed", "2", "--tokenizer-last", "--language-weight", "0.5", "--min-main-steps", "2"]) == 0
    config = json.loads((out / "history.json").read_text())["config"]
    assert (config["average_from_minutes"], config["average_every"], config["seed"]) == (0.0, 3, 4)
    assert config["model_overrides"] == {"dead_code_threshold": 0, "codebook": "per_scale"}
    assert config["lr_schedule"] == "cosine"
    assert (config["wm_weight"], config["act_weight"], config["goal_weight"]) == (0.25, 2.0, 0.5)
    assert config["tokenizer_keep_best"] is False
    assert (config["language_weight"], config["min_main_steps"]) == (0.5, 2)
    spec = json.loads((out / "demos" / "manifest.json").read_text())["spec"]
    assert (spec["instructions"], spec["noise_prob"], spec["noise_scale"], spec["seed"]) == ("mixed", 0.5, 0.3, 2)
    model = PPO.load(out / MODEL_ZIP, device="cpu")
    assert model.policy.config.codebook == "per_scale" and model.policy.config.dead_code_threshold == 0
