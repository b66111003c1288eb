"""The simulator core: N episode slots stepped together, with one render call per step.

Both the single :class:`~sb3_worldvln.envs.aerial_vln.AerialVLNEnv` (N = 1) and the batched
:class:`~sb3_worldvln.envs.vec_env.AerialVLNVecEnv` (N = n_envs) are thin API layers over this class,
so they cannot drift apart: the same seeds and actions give the same observations, rewards and infos.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sb3_worldvln.envs import metrics
from sb3_worldvln.envs.checks import check_action_values, check_reset_options
from sb3_worldvln.envs.config import SPLITS, EnvConfig
from sb3_worldvln.envs.geometry import apply_waypoints_batch, to_local, wrap_angle
from sb3_worldvln.envs.instructions import InstructionGrammar
from sb3_worldvln.envs.oracle import BatchOracle, expert_rollouts
from sb3_worldvln.envs.render import Renderer
from sb3_worldvln.envs.scene import SceneBatch
from sb3_worldvln.envs.spaces import ACTION_DIM
from sb3_worldvln.envs.tasks import Episode, get_scene, make_episode
from sb3_worldvln.envs.text import get_tokenizer

# Train episode ids drawn when a reset names none.
_TRAIN_ID_RANGE = 2**31 - 1


@dataclass
class _Slot:
    """Per-episode state of one slot."""

    episode: Episode
    pose: np.ndarray  # (4,) world frame, yaw unwrapped
    trajectory: list  # poses after every waypoint, world frame
    instruction: np.ndarray  # (L,) int64
    text: str
    expert_path: np.ndarray  # (M, 4) the oracle's own waypoints, world frame: the metrics' reference
    segment: int = 0
    position_error: float = 0.0
    yaw_error: float = 0.0


class SimulatorCore:
    """A batch of ``num_slots`` independent episodes.

    :param config: the env configuration shared by all slots.
    :param num_slots: N, how many episodes run side by side.
    :param split: default split for resets that do not name one.
    :param instructions: default instruction source: a style of
        :data:`~sb3_worldvln.envs.instructions.STYLES` (``"fixed"``, ``"open"`` = the train phrasings,
        ``"heldout"``, ``"mixed"``) or a user file path.
    """

    def __init__(self, config: EnvConfig, num_slots: int, split: str = "train",
                 instructions: str = "fixed") -> None:
        if split not in SPLITS:
            raise ValueError(f"split={split!r} is not valid; choose one of {SPLITS}")
        self.config = config
        self.num_slots = num_slots
        self.default_split = split
        self.default_instructions = instructions
        self._grammars: dict[str, InstructionGrammar] = {}
        self._grammar(instructions)  # fail early on a bad user file
        self.tokenizer = get_tokenizer(config.tokenizer, config.vocab_size)
        self.renderer = Renderer(config.height, config.width, config.fov_deg, config.camera_pitch_deg)
        self.step_scale = np.array([config.step_m] * 3 + [np.deg2rad(config.step_yaw_deg)])
        self.slots: list[_Slot | None] = [None] * num_slots
        self.oracle = BatchOracle(num_slots, config.segment_len, config.step_m, np.deg2rad(config.step_yaw_deg))
        # Flyable volume per slot: (x_min, x_max, y_min, y_max, z_min, z_max).
        self._volume = np.tile([-np.inf, np.inf, -np.inf, np.inf, 0.1, 100.0], (num_slots, 1))
        self.frames = np.zeros((num_slots, config.num_frames, config.height, config.width, 3), np.uint8)
        self._scene_batch: SceneBatch | None = None
        self._slot_scene = np.zeros(num_slots, np.int64)
        self._scene_seeds: list[int | None] = [None] * num_slots

    # ------------------------------------------------------------------------------------ reset

    def reset_slots(self, indices: list[int], rngs: list[np.random.Generator],
                    options: list[dict | None]) -> list[dict]:
        """Start new episodes in ``indices``; returns their reset infos.

        ``options`` per slot may hold ``episode_id``, ``split`` and ``instructions``; without an
        ``episode_id`` a train-split id is drawn from that slot's ``rng``.
        """
        for i, rng, opts in zip(indices, rngs, options, strict=True):
            opts = check_reset_options(opts, SPLITS)
            split = opts.get("split", self.default_split)
            if "episode_id" in opts:
                episode_id = opts["episode_id"]
            elif split == "train":
                episode_id = int(rng.integers(_TRAIN_ID_RANGE))
            else:
                raise ValueError(f"a reset on the {split!r} split needs options['episode_id']")
            episode = make_episode(self.config.suite, split, int(episode_id))
            grammar = self._grammar(opts.get("instructions", self.default_instructions))
            text = self._instruction_text(grammar, episode)
            self.oracle.set_reference(i, episode.reference)
            scene = get_scene(self.config.suite, episode.scene_seed)
            top = scene.ceiling - 0.1 if scene.ceiling is not None else 100.0
            self._volume[i] = (*scene.bounds, 0.1, top)
            self.slots[i] = _Slot(
                episode=episode,
                expert_path=np.zeros((0, 4)),  # filled below, for all slots in one batch
                pose=episode.start.copy(),
                trajectory=[episode.start.copy()],
                instruction=self.tokenizer.encode(text, self.config.instruction_len),
                text=text,
            )
            self._scene_seeds[i] = episode.scene_seed
        self._update_errors(indices)
        paths = expert_rollouts([self.slots[i].episode.reference for i in indices],
                                np.stack([self.slots[i].episode.start for i in indices]), self.config.segment_len,
                                self.oracle.limits, self.config.max_segments)
        for i, path in zip(indices, paths):
            self.slots[i].expert_path = path
        self._scene_batch = None
        first = self._render(indices, np.stack([self.slots[i].pose for i in indices])[:, None])
        self.frames[indices] = first[:, :1]  # first frame plus padding copies of it
        experts = self.oracle.segment(np.stack([self.slots[i].pose for i in indices]), indices)
        return [self._info(i, False, expert) for i, expert in zip(indices, experts)]

    def _grammar(self, source: str) -> InstructionGrammar:
        if source not in self._grammars:
            self._grammars[source] = InstructionGrammar(source)
        return self._grammars[source]

    @staticmethod
    def _instruction_text(grammar: InstructionGrammar, episode: Episode) -> str:
        rng = np.random.default_rng(episode.instruction_seed)
        if episode.suite == "indoor":
            return grammar.render_sequence(episode.steps, rng)
        class_id, slots = episode.steps[0]
        return grammar.render(class_id, slots, rng)

    # ------------------------------------------------------------------------------------- step

    def check_actions(self, actions: np.ndarray) -> np.ndarray:
        """Validate a (N, K, A) action batch: clear errors for the wrong shape or non-finite values."""
        expected = (self.num_slots, self.config.segment_len, ACTION_DIM)
        actions = np.asarray(actions)
        if actions.shape != expected and actions.size == int(np.prod(expected)) and actions.ndim == 2:
            actions = actions.reshape(expected)  # SB3 may hand over flattened Box actions
        return check_action_values(actions, expected, "n_envs, K waypoints, dx/dy/dz/dyaw")

    def step(self, actions: np.ndarray):
        """Execute one segment in every slot.

        :param actions: (N, K, 4) normalised waypoints, already validated by :meth:`check_actions`.
        :return: rewards (N,), terminated (N,), truncated (N,), infos (list of N dicts). The frame
            history in :attr:`frames` is updated; finished slots are left for the caller to reset.
        """
        cfg = self.config
        starts = np.stack([slot.pose for slot in self.slots])
        poses = apply_waypoints_batch(starts, actions * self.step_scale)
        # Keep the vehicle inside the flyable volume (above the ground, below a ceiling, in bounds).
        for axis in range(3):
            low, high = self._volume[:, 2 * axis, None], self._volume[:, 2 * axis + 1, None]
            poses[..., axis] = np.clip(poses[..., axis], low, high)
        experts = self.oracle.segment(poses[:, -1])
        new_frames = self._render(range(self.num_slots), poses)
        self._push_frames(new_frames)

        rewards = np.zeros(self.num_slots, np.float32)
        infos = []
        executed = np.diff(np.concatenate([starts[:, None], poses], axis=1), axis=1)  # (N, K, 4)
        terminated = (np.all(np.linalg.norm(executed[..., :3], axis=2) < cfg.stop_translation_m, axis=1)
                      & np.all(np.abs(executed[..., 3]) < np.deg2rad(cfg.stop_yaw_deg), axis=1))
        previous = [(slot.position_error, slot.yaw_error) for slot in self.slots]
        for i, slot in enumerate(self.slots):
            slot.pose = poses[i, -1].copy()
            slot.trajectory.extend(poses[i])
            slot.segment += 1
        self._update_errors(range(self.num_slots))
        truncated = ~terminated & (np.array([slot.segment for slot in self.slots]) >= cfg.max_segments)
        for i, slot in enumerate(self.slots):
            prev_pos, prev_yaw = previous[i]
            reward = (cfg.progress_weight * (prev_pos - slot.position_error)
                      + cfg.yaw_progress_weight * (prev_yaw - slot.yaw_error) - cfg.time_cost)
            info = self._info(i, bool(terminated[i] or truncated[i]), experts[i])
            if terminated[i] or truncated[i]:
                reward += cfg.success_bonus * float(info["success"])
            rewards[i] = reward
            infos.append(info)
        return rewards, terminated, truncated, infos

    def _push_frames(self, new_frames: np.ndarray) -> None:
        """Slide (N, K, H, W, 3) new frames into the history after the fixed first frame."""
        context, k = self.config.context_frames, new_frames.shape[1]
        if k < context:
            self.frames[:, 1 : 1 + context - k] = self.frames[:, 1 + k :]
        self.frames[:, 1 + max(context - k, 0) :] = new_frames[:, max(k - context, 0) :]

    def _render(self, indices, poses: np.ndarray) -> np.ndarray:
        """Render (n, k, 4) poses of slots ``indices`` -> (n, k, H, W, 3) uint8 in one call."""
        indices = list(indices)
        if self._scene_batch is None:
            # Slots of one GRPO group share a scene: pack each distinct scene once.
            seeds = sorted({s for s in self._scene_seeds if s is not None})
            self._scene_batch = SceneBatch.pack([get_scene(self.config.suite, s) for s in seeds])
            lookup = {s: j for j, s in enumerate(seeds)}
            self._slot_scene = np.array([lookup.get(s, 0) for s in self._scene_seeds], np.int64)
        n, k = poses.shape[:2]
        scene_index = np.repeat(self._slot_scene[indices], k)
        frames = self.renderer.render(self._scene_batch, scene_index, poses.reshape(n * k, 4))
        return frames.reshape(n, k, *frames.shape[1:])

    # ------------------------------------------------------------------------------ observations

    def _update_errors(self, indices) -> None:
        """Position (m) and yaw (rad) errors to the goal of slots ``indices``, from their current pose."""
        indices = list(indices)
        delta = (np.stack([self.slots[i].episode.goal for i in indices])
                 - np.stack([self.slots[i].pose for i in indices]))
        position = np.linalg.norm(delta[:, :3], axis=1)
        yaw = np.abs(wrap_angle(delta[:, 3]))
        for j, i in enumerate(indices):
            self.slots[i].position_error = float(position[j])
            self.slots[i].yaw_error = float(yaw[j])

    def observations(self, indices=None) -> dict[str, np.ndarray]:
        indices = range(self.num_slots) if indices is None else indices
        states = []
        for i in indices:
            slot = self.slots[i]
            local = to_local(slot.pose, slot.episode.start)
            states.append([local[0], local[1], local[2], np.sin(local[3]), np.cos(local[3]),
                           slot.segment / self.config.max_segments])
        idx = list(indices)
        return {
            "frames": self.frames[idx].copy(),
            "instruction": np.stack([self.slots[i].instruction for i in idx]),
            "state": np.asarray(states, np.float32),
        }

    def _info(self, i: int, done: bool, expert_action: np.ndarray) -> dict:
        slot = self.slots[i]
        episode = slot.episode
        info = {
            "episode_id": episode.episode_id,
            "split": episode.split,
            "category": episode.category,
            "instruction_text": slot.text,
            "expert_action": expert_action,
            "distance_to_goal": slot.position_error,
            "yaw_error": slot.yaw_error,
        }
        if episode.suite == "uavflow":
            info["class_id"] = episode.category
        else:
            info["difficulty"] = episode.category
        if done:
            trajectory = to_local(np.asarray(slot.trajectory), episode.start)
            reference = to_local(slot.expert_path, episode.start)
            goal = to_local(episode.goal, episode.start)
            m = metrics.episode_metrics(trajectory, reference, goal, episode.suite)
            info["metrics"] = m
            info["success"] = info["is_success"] = bool(m["success"])
            info["trajectory"] = trajectory.astype(np.float32)
            info["reference"] = reference.astype(np.float32)
        return info
