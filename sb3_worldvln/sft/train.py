"""Stage 1 of WorldVLN: supervised pretraining from oracle demonstrations.

Phases, each with a wall-clock budget (a share of ``minutes``) and optionally a step limit:

1. ``tokenizer``: the video tokenizer on demonstration clips (reconstruction + commitment +
   codebook losses), then frozen at its best smoothed reconstruction (``tokenizer_keep_best``) and
   saved as ``tokenizer.zip`` (a model zip whose only trained part is that tokenizer, so a second run
   can borrow it while this one goes on); or another model's tokenizer, loaded and frozen
   (``tokenizer_from``).
2. ``cache``: every demonstration video encoded once (:class:`~sb3_worldvln.sft.data.TokenCache`), so
   the later phases never run the image encoder.
3. ``teacher`` (on by default, the paper's appendix): a :class:`VideoActionTeacher` on raw frames ->
   expert actions; then ``align``: the action decoder's embedding regressed onto the teacher's tokens, and
   the teacher's blocks and head copied into the decoder.
4. ``main``: L_wm (teacher-forced next-clip token cross-entropy) + L_act (action decoder,
   HL-Gauss cross-entropy over bins) on the cached tokens. ``decoder_latents`` chooses what the
   decoder reads: the ground-truth latent of the segment (``"gt"``, the paper), the world model's own
   prediction as the policy computes it at inference (``"predicted"``: ``predict_clip`` in
   ``"expected"`` mode from the cached context), or both losses averaged (``"both"``).
   ``predicted_grad`` lets L_act on the predicted latent train the world model and text encoder too.

Demonstrations collected with DAgger-style noise hold perturbed segments: phases 3 and 4 draw only the
labelled samples, and L_wm skips the clips a perturbed segment rendered (they stay in the context).

The trained modules live in an SB3 ``PPO(WorldVLNPolicy, ...)`` model from the start, so the result
is a zip that ``PPO.load``, ``GRPO.load`` and ``GRPO(...).set_parameters`` read. Checkpoints
(``checkpoint.pt``: the :class:`~sb3_worldvln.sft.state.TrainState` and the weights) are written
atomically every ``checkpoint_minutes`` and at the end of every phase; ``resume=True`` continues from it.

Data-parallel (launched by torchrun, see ``docs/scaling.md``): each rank trains on its own consecutive part
of the demonstrations (``DemoData(path, part=(rank, world_size))``) and encodes only that part's videos in
the cache phase; every step's gradients are averaged over the ranks before the clip, weighted by their
batches, so the weights stay identical on every rank. The ranks draw their batches from one shared
generator (each keeps its own draw), run on rank 0's clock (its step seconds, so every rank takes the same
steps and reads the same learning rate and averaging points), average the logged losses, and evaluate a
share of the episodes each. Rank 0 alone runs the hooks that write (``output_only``) and alone reads the
run folder: a checkpoint and the token cache it loads reach the others over the process group. The run's
files are those of one process (``tokens.npz`` holds every rank's tokens), so ``resume`` works at any world
size. At world size 1 nothing of this runs: the run is the single-process one, bit for bit.

Devices: the model, the teacher and the auxiliary heads train on ``config.device`` (:func:`stage1_device`;
under torchrun a CUDA rank drives GPU ``LOCAL_RANK`` and the ranks join with nccl). The demonstrations and
the token cache stay in host memory, each batch copied to the device from pinned memory without blocking;
a checkpoint is read onto the CPU and its weights and optimizer states moved to the run's device, so a run
resumes on another device than the one that wrote it.

The pieces: :mod:`~sb3_worldvln.sft.config` (settings), :mod:`~sb3_worldvln.sft.state` (the typed state
and the checkpoint file), :mod:`~sb3_worldvln.sft.losses` (the main phase's losses of a batch),
:mod:`~sb3_worldvln.sft.budget` (how long a phase's loop runs), :mod:`~sb3_worldvln.sft.hooks` (logs,
checkpoints, snapshots, averaging, evaluation: the only code that writes files) and this module's
:class:`Trainer`, which runs the phases.
"""

from __future__ import annotations

import contextlib
import os
import resource
import time
from collections.abc import Callable
from dataclasses import asdict, replace

import numpy as np
import torch
from torch import nn

from sb3_worldvln.devices import resolve_device, to_device
from sb3_worldvln.distributed import (
    DistContext,
    TensorSync,
    all_gather_objects,
    all_reduce_gradients,
    all_reduce_values,
    broadcast_module,
    broadcast_object,
    current_context,
    rank_device,
    sync_buffers,
)
from sb3_worldvln.errors import UsageError
from sb3_worldvln.io import atomic_save_model
from sb3_worldvln.model.action_decoder import VideoActionTeacher, alignment_loss
from sb3_worldvln.model.config import WorldVLNConfig
from sb3_worldvln.model.tokenizer import tokenizer_differences
from sb3_worldvln.sft.budget import PhaseBudget
from sb3_worldvln.sft.config import LR_SCHEDULES, PHASES, SFTConfig
from sb3_worldvln.sft.data import GOAL_VALUES, DemoData, TokenCache, demo_goals
from sb3_worldvln.sft.hooks import CHECKPOINT, MODEL_ZIP, TOKENIZER_ZIP, TOKENS, Hook, default_hooks, snapshot_path
from sb3_worldvln.sft.language import LanguageHead, demo_language_labels
from sb3_worldvln.sft.losses import MainBatch, MainObjective
from sb3_worldvln.sft.state import (
    CheckpointError,
    PhaseStats,
    TrainState,
    load_checkpoint,
    save_checkpoint,
    smoothed_loss,
)

# Re-exported: the names scripts import from this module.
__all__ = ["CHECKPOINT", "LR_SCHEDULES", "MODEL_ZIP", "TOKENIZER_ZIP", "SFTConfig", "Trainer", "build_model",
           "raw_path", "smoothed_loss", "snapshot_path", "stage1_device", "supervised_pretrain", "tokenizer_weights"]


def build_model(env_config: dict, preset: str, model_overrides: dict | None = None, seed: int = 0,
                device: torch.device | str = "cpu"):
    """An SB3 ``PPO(WorldVLNPolicy, ...)`` sized by the demonstrations' env (one batched sub-env), its
    policy on ``device``."""
    from stable_baselines3 import PPO

    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.policy import WorldVLNPolicy

    env = AerialVLNVecEnv(1, **env_config)
    model = PPO(WorldVLNPolicy, env, n_steps=16, batch_size=16, seed=seed, device=device,
                policy_kwargs=dict(preset=preset, **(model_overrides or {})))
    model.policy_kwargs = {**model.policy_kwargs, **model.policy.resolved_kwargs()}  # a self-contained zip
    return model


def stage1_device(name: str, local_rank: int = 0, flag: str = "SFTConfig.device") -> torch.device:
    """The device a stage-1 process trains on: ``name`` (:func:`~sb3_worldvln.devices.resolve_device`), a
    CUDA device without an index being GPU ``local_rank`` (torchrun's one GPU per process).

    :param flag: what the user set, for the message.
    :raises UsageError: for a name that is no device of this machine, or a ``local_rank`` past its GPUs
        (one line).
    """
    device = resolve_device(name, flag)  # its errors name the flag already
    try:
        return rank_device(device, local_rank)
    except UsageError as err:
        raise UsageError(f"{flag} {name!r}: {err}") from None


def host_scalars(losses: dict[str, torch.Tensor]) -> dict[str, float]:
    """``losses`` (scalar tensors of one dtype) as floats, copied to the host at once: one wait for the
    device per step rather than one per loss."""
    return dict(zip(losses, torch.stack([v.detach() for v in losses.values()]).tolist()))


def tokenizer_weights(path: str, config: WorldVLNConfig) -> dict[str, torch.Tensor]:
    """The tokenizer state dict of the model zip at ``path`` (any zip :func:`load_model` reads).

    :param config: the model the tokenizer is for.
    :raises ValueError: if the zip's tokenizer was built with other :data:`TOKENIZER_FIELDS`.
    """
    from sb3_worldvln.checkpoints import load_model

    source = load_model(path).policy
    differences = tokenizer_differences(source.config, config)
    if differences:
        listed = ", ".join(f"{name}={theirs!r} (this run: {ours!r})" for name, (theirs, ours) in differences.items())
        raise ValueError(f"tokenizer_from={path!r}: its tokenizer was built with {listed}; "
                         "its tokenizer fits only a model built with the same values")
    return source.extractor.tokenizer.state_dict()


class Trainer:
    """Runs the stage-1 phases on one demonstration folder, writing everything under ``out_dir``.

    :param data: the demonstrations (:class:`DemoData`).
    :param out_dir: checkpoints, token cache, tensorboard logs (``tb/``), ``tokenizer.zip``, ``model.zip``,
        ``history.json``.
    :param hooks: what runs at the run's fixed points (:mod:`~sb3_worldvln.sft.hooks`); default
        :func:`~sb3_worldvln.sft.hooks.default_hooks`. Only hooks write files; on ranks other than 0 those
        with ``output_only`` are left out.
    :param ctx: this process's place in a data-parallel run (default: the process group joined, if any);
        ``data`` must be its part (:attr:`DemoData.part`). Its device becomes the one ``config.device`` names
        (a CUDA device without an index: GPU ``ctx.local_rank``), which the collectives' tensors use too.
    :raises ValueError: if ``data`` is not this rank's part, or ``config.device`` names no device of this
        machine (:class:`~sb3_worldvln.errors.UsageError`, one line).
    """

    def __init__(self, data: DemoData, out_dir: str | os.PathLike, config: SFTConfig, progress: bool = True,
                 hooks: list[Hook] | None = None, ctx: DistContext | None = None) -> None:
        ctx = current_context() if ctx is None else ctx
        if tuple(data.part) != (ctx.rank, ctx.world_size):
            raise ValueError(f"the demonstrations are part {tuple(data.part)} (rank, world size), but this process "
                             f"is rank {ctx.rank} of {ctx.world_size}; load DemoData(path, part=({ctx.rank}, "
                             f"{ctx.world_size}))")
        self.device = stage1_device(config.device, ctx.local_rank)
        self.ctx = ctx = replace(ctx, device=self.device)
        self.data, self.out_dir, self.config = data, os.fspath(out_dir), config
        self.progress = progress and ctx.is_main
        if ctx.is_main:
            os.makedirs(self.out_dir, exist_ok=True)
        torch.manual_seed(config.seed)
        self.model = build_model(dict(data.env_config), config.preset, config.model_overrides, config.seed,
                                 self.device)
        self.policy = self.model.policy
        self.policy.set_training_mode(True)
        extractor = self.policy.extractor
        self.tokenizer, self.text_encoder, self.world_model = (
            extractor.tokenizer, extractor.text_encoder, extractor.world_model)
        self.decoder = self.policy.action_decoder
        self.mconfig = self.policy.config
        self.teacher = VideoActionTeacher(self.mconfig).to(self.device)
        self.goal_head, self.goals = None, None
        if config.goal_weight:
            width = self.mconfig.wm_width
            self.goal_head = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(),
                                           nn.Linear(2 * width, GOAL_VALUES)).to(self.device)
            self.goals = to_device(demo_goals(data), self.device)
        self.language_head, self.language_labels = None, None
        if config.language_weight:
            self.language_head = LanguageHead(self.mconfig.text_width).to(self.device)
            spec = data.manifest["spec"]
            self.language_labels = demo_language_labels(spec["suite"], spec["split"], data.episode_ids, self.device)
        self.objective = MainObjective(self.policy, config, self.goal_head, self.language_head)
        self.state = TrainState(rng=np.random.default_rng(config.seed))
        hooks = default_hooks(self.progress) if hooks is None else hooks
        self.hooks = [hook for hook in hooks if ctx.is_main or not hook.output_only]
        # Every rank's (samples, labelled samples, episodes): each draws every rank's batch from the shared
        # generator.
        self.part_sizes = all_gather_objects((len(data), len(data.labelled), len(data.episode_ids)), ctx)
        self.cache: TokenCache | None = None  # of this rank's part
        self.run_cache: TokenCache | None = None  # of every rank's, on rank 0 as the cache phase ends
        self.scored: torch.Tensor | None = None  # (N, n_clips - 1) bool, set with the cache (_scored_clips)
        self.report: dict | None = None
        self.k_lat = self.mconfig.clip_latent_frames

    # ------------------------------------------------------------------------------ run
    def run(self, resume: bool = False):
        """Run (or continue) every phase; returns the SB3 model, also saved as ``model.zip``."""
        if resume:
            self.load_checkpoint()
        for module in self._modules().values():
            if module is not None:
                broadcast_module(module, self.ctx)
        if self.state.phase == "done":
            # A finished run continues its main phase: with a larger budget it trains on, else it only
            # evaluates and saves again. The main phase's step and elapsed time are still in the state.
            self.state.phase = "main"
        self._call("on_run_start")
        try:
            for phase in PHASES[PHASES.index(self.state.phase):]:
                if self.state.phase != phase:
                    self.state.start_phase(phase)
                getattr(self, f"_phase_{phase}")()
                self.state.phase_stats[phase] = PhaseStats(self.state.step, self.state.elapsed)
                self._call("on_phase_end", phase)
                self.run_cache = None  # saved by then; rank 0 need not hold every rank's tokens
            self.state.phase = "done"
            if self.config.final_eval_episodes:
                with self._averaged_weights():  # the final evaluation scores the model the run saves
                    self.evaluate(self.config.final_eval_episodes)
            self.report = self.build_report()
            self._call("on_run_end")
        finally:
            self._call("close")
        if self.state.weight_average.count:
            self.policy.load_state_dict(self.state.weight_average.mean(self.policy.state_dict()))
        return self.model

    def _loop(self, phase: str, step_fn: Callable[[], dict[str, float]], samples_per_step: int) -> None:
        """Run ``step_fn() -> dict of floats`` until the phase's time or step budget is spent;
        ``samples_per_step``: one rank's batch."""
        state = self.state
        samples_per_step *= self.ctx.world_size  # every rank's: the counters, logs and report are the run's
        cache_seconds = state.phase_stats["cache"].seconds if "cache" in state.phase_stats else 0.0
        budget = PhaseBudget.of(self.config, phase, state.step, cache_seconds, samples_per_step)
        if not budget.runs(state.step):
            return
        self._call("on_loop_start", budget)
        while budget.continues(state.step, state.elapsed):
            if phase == "main":
                for group in self.optimizer("main").param_groups:
                    group["lr"] = self.config.main_lr(budget.progress(state.step, state.elapsed))
            t0 = time.perf_counter()
            scalars = step_fn()
            seconds = time.perf_counter() - t0
            if self.ctx.active:
                scalars, seconds = self._agree(scalars, seconds)
            state.record_step(scalars, seconds, samples_per_step)
            self._call("on_step", scalars, seconds)
        self._call("on_loop_end")

    def _agree(self, scalars: dict[str, float], seconds: float) -> tuple[dict[str, float], float]:
        """The step's scalars averaged over ranks (equal batches) and rank 0's step seconds: one clock and
        one set of smoothed losses, so every rank takes the same steps and keeps the same tokenizer."""
        ctx = self.ctx
        summed = all_reduce_values([*scalars.values(), seconds if ctx.is_main else 0.0], ctx)
        return {key: value / ctx.world_size for key, value in zip(scalars, summed)}, summed[-1]

    def _call(self, point: str, *args) -> None:
        for hook in self.hooks:
            getattr(hook, point)(self, *args)

    # ---------------------------------------------------------------------------------- phases
    def _phase_tokenizer(self) -> None:
        if self.config.tokenizer_from is not None:
            self.tokenizer.load_state_dict(tokenizer_weights(self.config.tokenizer_from, self.mconfig))
            self.tokenizer.requires_grad_(False)
            return
        self.tokenizer.requires_grad_(True)
        if self.ctx.active:
            self.tokenizer.quantizer.rank_sync = TensorSync(self.ctx)
        try:
            batch = self.config.tokenizer_batch_size
            self._loop("tokenizer", lambda: self.tokenizer_step(self._sample(batch, labelled=False)), batch)
        finally:
            self.tokenizer.requires_grad_(False)  # frozen from here on, as the paper freezes its VAE
            self.tokenizer.quantizer.rank_sync = None

    def _phase_cache(self) -> None:
        t0 = time.perf_counter()
        self.tokenizer.eval()
        self._set_cache(TokenCache.build(self.tokenizer, self.data, progress=self.progress, device=self.device))
        self.run_cache = self.cache
        seconds = time.perf_counter() - t0
        if self.ctx.active:  # rank 0 saves every rank's tokens; the phase lasts as long as the slowest rank
            parts = all_gather_objects(self.cache, self.ctx)
            self.run_cache = TokenCache.concatenate(parts) if self.ctx.is_main else None
            seconds = all_reduce_values([seconds], self.ctx, "max")[0]
        self.state.elapsed = seconds
        self.state.train_seconds += self.state.elapsed

    def _phase_teacher(self) -> None:
        self._loop("teacher", lambda: self.teacher_step(self._sample()), self.config.batch_size)

    def _phase_align(self) -> None:
        if not self.config.teacher:
            return
        self._loop("align", lambda: self.align_step(self._sample()), self.config.batch_size)
        self.decoder.load_teacher_backbone(self.teacher)

    def _phase_main(self) -> None:
        self._loop("main", lambda: self.main_step(self._sample()), self.config.batch_size)

    # ------------------------------------------------------------------------------ one step each
    def tokenizer_step(self, index: np.ndarray) -> dict[str, float]:
        """One tokenizer update on the K + 1 frame clips of samples ``index`` (the tokenizer must
        require gradients, as in the tokenizer phase)."""
        return self._step("tokenizer", self.tokenizer.losses(self._frames(index)), len(index))

    def teacher_step(self, index: np.ndarray) -> dict[str, float]:
        """One teacher update: raw frames of samples ``index`` -> their expert actions."""
        loss = self.teacher.action_loss(self.teacher(self._frames(index)),
                                        to_device(self.data.expert_action[index], self.device))
        return self._step("teacher", {"loss": loss}, len(index))

    def align_step(self, index: np.ndarray) -> dict[str, float]:
        """One update of the decoder's embedding towards the teacher's tokens (ground-truth latents)."""
        with torch.no_grad():
            target = self.teacher.embed(self._frames(index))
            latents = self.tokenizer.embed(self._tokens(index))
        tokens = self.decoder.embed(latents[:, -self.k_lat - 1 : -self.k_lat], latents[:, -self.k_lat :])
        return self._step("align", {"loss": alignment_loss(tokens, target)}, len(index))

    def main_step(self, index: np.ndarray) -> dict[str, float]:
        """One update of text encoder, world model and decoder on L_wm + L_act of samples ``index``."""
        return self._step("main", self.main_losses(index), len(index))

    def main_losses(self, index: np.ndarray) -> dict[str, torch.Tensor]:
        """The main phase's losses of samples ``index`` (:class:`~sb3_worldvln.sft.losses.MainObjective`)."""
        return self.objective(self.main_batch(index))

    def main_batch(self, index: np.ndarray) -> MainBatch:
        """Samples ``index`` of the demonstrations on the trainer's device, their clips from the token cache."""
        data, device = self.data, self.device
        frames = None  # the observed clips' newest frames, which only a frame stem reads
        if self.mconfig.frame_stem_downsample:
            frames = to_device(data.observation_frames(index), device)
        language = None
        if self.language_head is not None:
            episodes = torch.as_tensor(data.sample_episode[index], device=device)
            language = tuple(t[episodes] for t in self.language_labels)
        scored = self._scored_clips(index)
        return MainBatch(
            tokens=self._tokens(index),
            instruction=to_device(data.instruction[index], device),
            expert_action=to_device(data.expert_action[index], device),
            state=to_device(data.state[index], device) if self.mconfig.state_dim else None,
            frames=frames,
            scored=None if scored is None else scored.to(device, non_blocking=True),
            goals=None if self.goals is None else self.goals[torch.as_tensor(index, device=device)],
            language=language,
        )

    def _frames(self, index: np.ndarray) -> torch.Tensor:
        """(B, K + 1, H, W, 3) uint8 segment clips of samples ``index`` on the trainer's device."""
        return to_device(self.data.segment_frames(index), self.device)

    def _tokens(self, index: np.ndarray) -> list[torch.Tensor]:
        """The cached tokens of samples ``index`` (:meth:`TokenCache.batch`, gathered on the host, where the
        cache lives) on the trainer's device."""
        return [to_device(t.numpy(), self.device) for t in self._ensure_cache().batch(index)]

    def _step(self, phase: str, losses: dict[str, torch.Tensor], samples: int) -> dict[str, float]:
        """One update of the parameters of ``phase``'s optimizer on ``losses["loss"]``, a mean over
        ``samples`` samples (the gradients' weight in the mean over ranks); returns ``losses`` as floats
        (:func:`host_scalars`: the step's one wait for the device)."""
        opt = self.optimizer(phase)
        params = opt.param_groups[0]["params"]
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        all_reduce_gradients(params, self.ctx, weight=samples)
        nn.utils.clip_grad_norm_(params, self.config.grad_clip)
        opt.step()
        sync_buffers(self.policy, self.ctx)  # the text encoder's mask of the words training has seen
        return host_scalars(losses)

    def _sample(self, n: int | None = None, labelled: bool = True) -> np.ndarray:
        """Random sample indices of this rank's part: of labelled samples (the default; see
        :class:`DemoData`), or of all (the tokenizer learns to encode every frame, perturbed ones included).
        Every rank draws every rank's indices in rank order and keeps its own, so the generator's state is
        the same on every rank and the one a checkpoint holds serves a resume at any world size."""
        n = n or self.config.batch_size
        draws = [self.state.rng.integers(0, sizes[1] if labelled else sizes[0], n) for sizes in self.part_sizes]
        index = draws[self.ctx.rank]
        return self.data.labelled[index] if labelled else index

    def _set_cache(self, cache: TokenCache) -> None:
        """Use ``cache`` (this rank's part) and flag, once for every sample, the clips L_wm scores."""
        self.cache, self.scored = cache, None
        if self.data.perturbed.any():
            flags = cache.perturbed_rows(self.data, self.k_lat)[cache.sample_latents]  # (N, T_lat)
            self.scored = torch.stack([~clip.any(1) for clip in self.policy.extractor.split_clips(flags)[1:]], 1)

    def _ensure_cache(self) -> TokenCache:
        """This rank's part of the token cache; read from ``OUT/tokens.npz`` (by rank 0) when resuming."""
        if self.cache is None:
            whole = TokenCache.load(os.path.join(self.out_dir, TOKENS)) if self.ctx.is_main else None
            self._set_cache(broadcast_object(whole, self.ctx).part(self.data))
        return self.cache

    def _scored_clips(self, index: np.ndarray) -> torch.Tensor | None:
        """(B, n_clips - 1) bool: the predicted clips of samples ``index`` that L_wm scores, those no
        perturbed segment rendered (None when the demonstrations hold no perturbed segment)."""
        return None if self.scored is None else self.scored[torch.as_tensor(index, device="cpu")]

    # ------------------------------------------------------------------------ optimizers, checkpoints
    def optimizer(self, phase: str) -> torch.optim.Optimizer:
        """The AdamW of ``phase``, made on first use."""
        if phase not in self.state.optimizers:
            self.state.optimizers[phase] = self._make_optimizer(phase)
        return self.state.optimizers[phase]

    def _make_optimizer(self, phase: str) -> torch.optim.Optimizer:
        params = {
            "tokenizer": lambda: self.tokenizer.parameters(),
            "teacher": lambda: self.teacher.parameters(),
            "align": lambda: [p for n in ("embed_conv", "upsample", "project")
                              for p in getattr(self.decoder, n).parameters()],
            "main": lambda: [p for m in (self.text_encoder, self.world_model, self.decoder, self.goal_head,
                                         self.language_head) if m is not None for p in m.parameters()],
        }[phase]()
        lr = self.config.tokenizer_lr if phase == "tokenizer" else self.config.lr
        return torch.optim.AdamW(params, lr=lr, weight_decay=self.config.weight_decay)

    def _modules(self) -> dict[str, nn.Module | None]:
        return {"policy": self.policy, "teacher": self.teacher, "goal_head": self.goal_head,
                "language_head": self.language_head}

    def save_checkpoint(self) -> None:
        """Write ``OUT/checkpoint.pt`` (:func:`~sb3_worldvln.sft.state.save_checkpoint`)."""
        modules = {name: None if m is None else m.state_dict() for name, m in self._modules().items()}
        save_checkpoint(os.path.join(self.out_dir, CHECKPOINT), asdict(self.config), self.state, modules)

    def load_checkpoint(self) -> bool:
        """Restore the last checkpoint of ``out_dir`` (of this or an older version); False if there is none.

        :raises ~sb3_worldvln.sft.state.CheckpointError: if the file is not a checkpoint this version reads.
        """
        path = os.path.join(self.out_dir, CHECKPOINT)
        payload = None
        if self.ctx.is_main:  # the others get rank 0's (or its error): only it reads the run folder
            try:
                payload = load_checkpoint(path) if os.path.exists(path) else None
            except CheckpointError as error:
                payload = error
        payload = broadcast_object(payload, self.ctx)
        if isinstance(payload, CheckpointError):
            raise payload
        if payload is None:
            return False
        for name, module in self._modules().items():
            if module is not None:
                module.load_state_dict(payload["modules"][name])
        self.state = TrainState.from_checkpoint(payload["state"], self._make_optimizer, self.device)
        return True

    # ---------------------------------------------------------------------------------- output
    def evaluate(self, episodes: int, split: str = "val") -> dict:
        """Success rate of the current policy on ``episodes`` episodes of ``split`` (kept in the state's
        history and handed to the hooks' ``on_evaluation``). Data-parallel, each rank runs every
        ``world_size``-th of the episodes and all get the record of all; their torch generators are left
        as they were, so they stay alike."""
        from sb3_worldvln.evaluation import SB3Policy, evaluate

        self.policy.set_training_mode(False)
        env_config = {k: v for k, v in self.data.env_config.items() if k != "suite"}
        suite = self.data.env_config["suite"]
        t0 = time.perf_counter()
        if self.ctx.active:
            result, seconds = self._evaluate_shared(episodes, split, env_config)
        else:
            result = evaluate(SB3Policy(self.model), suite, split, episodes=episodes, progress=False, **env_config)
            seconds = time.perf_counter() - t0
        self.policy.set_training_mode(True)
        summary = result.summary()
        record = {"total_steps": self.state.total_steps, "train_seconds": self.state.train_seconds,
                  "split": split, "episodes": episodes, "sr": summary["sr"], "ne": summary["ne"],
                  "classes": {c: v["sr"] for c, v in summary["classes"].items()},
                  "eval_seconds": seconds}
        self.state.history.append(record)
        self._call("on_evaluation", record)
        return record

    def _evaluate_shared(self, episodes: int, split: str, env_config: dict):
        """This rank's share of an evaluation, gathered: (the result of all episodes, the slowest rank's
        seconds)."""
        from sb3_worldvln.evaluation import SUITE_ALIASES, EvalResult, SB3Policy, balanced_order, evaluate

        ctx, suite = self.ctx, SUITE_ALIASES[self.data.env_config["suite"]]
        share = balanced_order(suite, split)[:episodes][ctx.rank :: ctx.world_size]
        rng, t0 = torch.get_rng_state(), time.perf_counter()
        records = []
        if share:
            records = evaluate(SB3Policy(self.model), suite, split, episodes=share, progress=False,
                               **env_config).episodes
        torch.set_rng_state(rng)
        gathered = all_gather_objects((records, time.perf_counter() - t0), ctx)
        merged = sorted((r for part, _ in gathered for r in part), key=lambda r: r["episode_id"])
        return EvalResult(suite, split, "fixed", "SB3Policy", merged), max(seconds for _, seconds in gathered)

    def save_model(self, path: str) -> None:
        """Write the SB3 model zip atomically (a crash never leaves a truncated zip). Once the weight
        average holds a sample, ``path`` gets the averaged weights and :func:`raw_path` the run's own."""
        self.policy.set_training_mode(False)
        if self.state.weight_average.count:
            atomic_save_model(self.model, raw_path(path))
        with self._averaged_weights():
            atomic_save_model(self.model, path)
        self.policy.set_training_mode(self.state.phase != "done")

    @contextlib.contextmanager
    def _averaged_weights(self):
        """The policy holds the weight average inside the block (if it has a sample), its own after."""
        average = self.state.weight_average
        if not average.count:
            yield
            return
        own = {name: value.clone() for name, value in self.policy.state_dict().items()}
        self.policy.load_state_dict(average.mean(own))
        try:
            yield
        finally:
            self.policy.load_state_dict(own)

    def build_report(self) -> dict:
        """The run's report (``history.json``): config, demonstrations, phases, throughput, losses,
        evaluations, snapshots."""
        state = self.state
        phases = {name: asdict(stats) for name, stats in state.phase_stats.items()}
        main = phases.get("main", {})
        samples, labelled, episodes = (int(sum(column)) for column in zip(*self.part_sizes))
        return {
            "config": asdict(self.config),
            "env_config": self.data.env_config,
            "demonstrations": {"episodes": episodes, "samples": samples, "labelled": labelled},  # every rank's
            "phases": phases,
            "world_size": self.ctx.world_size,
            "main_samples_per_s": (main.get("steps", 0) * self.config.batch_size * self.ctx.world_size
                                   / main["seconds"] if main.get("seconds") else None),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "final_losses": state.loss_ema,
            "tokenizer_kept": state.tokenizer_kept,
            "history": state.history,
            "snapshots": state.snapshots,
            "weight_average_samples": state.weight_average.count,
        }


def raw_path(path: str | os.PathLike) -> str:
    """Where :meth:`Trainer.save_model` puts the run's own weights when ``path`` gets the weight average:
    ``model.zip`` -> ``model_raw.zip``."""
    root, ext = os.path.splitext(os.fspath(path))
    return f"{root}_raw{ext}"


def supervised_pretrain(
    demos: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: SFTConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    **config_kwargs,
):
    """Stage 1 on the demonstrations in ``demos``; returns the trained SB3 model (``out_dir/model.zip``).

    :param config: an :class:`SFTConfig`, or its fields as keyword arguments.
    :param resume: continue from ``out_dir/checkpoint.pt`` (phase, step, weights, optimizers).

    In a process group (torchrun, :func:`~sb3_worldvln.distributed.init_distributed`), data-parallel on
    this rank's part of the demonstrations.
    """
    if config is None:
        config = SFTConfig(**config_kwargs)
    elif config_kwargs:
        raise ValueError("pass either config or its fields, not both")
    ctx = current_context()
    trainer = Trainer(DemoData(demos, part=(ctx.rank, ctx.world_size)), out_dir, config, progress, ctx=ctx)
    return trainer.run(resume=resume)
