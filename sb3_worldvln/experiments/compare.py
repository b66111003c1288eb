"""``sb3-worldvln compare``: WorldVLN against direct mapping and PPO at equal environment-step budgets.

Methods (:data:`METHOD_TABLE`, one :class:`Method` row each), each run once per seed on the same
oracle demonstrations:

* ``sft``: WorldVLN stage 1 only (autoregressive world-action model).
* ``sft_grpo``: the same, then Action-aware GRPO.
* ``fullseq_sft`` / ``fullseq_grpo``: the full-sequence ablation (``full_sequence=True``).
* ``direct_sft`` / ``direct_grpo``: the direct-mapping (VLA) variant: same tokenizer, text encoder and
  action head, deciding from the current latents without predicting the future (``direct_mapping``).
* ``ppo_mlp``: PPO with ``MultiInputPolicy`` from scratch (frames scaled to [0, 1] like SB3 images:
  :mod:`sb3_worldvln.mlp_baseline`).
* ``ppo_mlp_bc``: the same policy behaviour-cloned on the demonstrations first (:mod:`sb3_worldvln.bc`).
* ``ppo_worldvln``: PPO with ``WorldVLNPolicy`` from the stage-1 checkpoint (same start as ``sft_grpo``).

Budget: every method gets the same number of environment segments, ``demo segments + rl_timesteps``.
Methods that learn from the demonstrations spend ``demo segments`` there (the oracle's rollouts are
environment interaction too) and ``rl_timesteps`` in RL; ``ppo_mlp`` spends all of it in RL; SFT-only
methods spend only the demonstrations (their point sits left of the others on the curves). Wall-clock
time per method is reported beside it. Stage-1 time budgets are in minutes (``sft_minutes``).

Everything is written under ``out``: ``demos/``, ``runs/<method>/seed<k>/`` (``model.zip``,
``result.json``; a finished run is never repeated, so an interrupted comparison resumes),
``results.json``, ``report.md`` and ``curves.png`` (validation SR against environment segments;
the report itself is :mod:`sb3_worldvln.experiments.compare_report`).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass, field

from sb3_worldvln.config_args import ConfigArgs, Flag
from sb3_worldvln.errors import UsageError
from sb3_worldvln.experiments.compare_report import curves_png, format_report, summarise
from sb3_worldvln.io import atomic_save_model, atomic_write_bytes, atomic_write_text

# Stage-1 world-model variants: the model overrides that make each.
STAGE1 = {"wam": {}, "fullseq": {"full_sequence": True}, "direct": {"direct_mapping": True}}
LEARNERS = ("grpo", "ppo")
# Budget rules: how a method spends demo segments + rl_timesteps, as (demo segments, rl_timesteps) ->
# (environment segments spent before RL, segments of RL): the demonstrations only (no RL), the
# demonstrations then rl_timesteps of RL, or all of it in RL (from scratch).
BUDGETS = {"demos": lambda demo, rl: (demo, 0), "demos_then_rl": lambda demo, rl: (demo, rl),
           "all_rl": lambda demo, rl: (0, demo + rl)}


@dataclass(frozen=True)
class Method:
    """One method of the comparison: what it starts from, what continues it, and its budget.

    :param name: its key in ``--methods``, ``runs/<name>/`` and the result files.
    :param label: its row in the report and its line on the curves.
    :param stage1: what it starts from: a world-model variant of :data:`STAGE1` (stage 1 on the
        demonstrations; the learner then runs ``WorldVLNPolicy`` from that checkpoint), ``"bc"`` (the
        learner's ``MultiInputPolicy`` behaviour-cloned on the demonstrations) or ``None``
        (``MultiInputPolicy`` from scratch).
    :param learner: the RL algorithm that continues it, ``"grpo"`` or ``"ppo"``; ``None`` evaluates the
        stage-1 model itself.
    :param budget: a rule of :data:`BUDGETS`: the one its stage 1 and learner spend (checked), so that
        every method's environment segments are counted alike.
    """

    name: str
    label: str
    stage1: str | None
    learner: str | None
    budget: str

    def __post_init__(self) -> None:
        if self.stage1 not in (*STAGE1, "bc", None):
            raise ValueError(f"Method {self.name!r}: stage1={self.stage1!r} is not valid; choose from "
                             f"{(*STAGE1, 'bc', None)}")
        if self.learner not in (*LEARNERS, None):
            raise ValueError(f"Method {self.name!r}: learner={self.learner!r} is not valid; choose from "
                             f"{(*LEARNERS, None)}")
        if self.learner is None and not self.world_model:
            raise ValueError(f"Method {self.name!r}: learner=None evaluates a stage-1 world model, so stage1 "
                             f"must be one of {tuple(STAGE1)}, not {self.stage1!r}")
        spent = "demos" if self.learner is None else "all_rl" if self.stage1 is None else "demos_then_rl"
        if self.budget != spent:
            raise ValueError(f"Method {self.name!r}: budget={self.budget!r} is not what stage1={self.stage1!r} "
                             f"and learner={self.learner!r} spend; use budget={spent!r}")

    @property
    def world_model(self) -> bool:
        """Whether it starts from a stage-1 world-model checkpoint (and runs ``WorldVLNPolicy``)."""
        return self.stage1 in STAGE1

    def segments(self, demo_segments: int, rl_timesteps: int) -> tuple[int, int]:
        """(environment segments spent before RL, segments of RL) under :attr:`budget`."""
        return BUDGETS[self.budget](demo_segments, rl_timesteps)


# The methods compare runs, in the report's order. Adding a method is adding a row.
METHOD_TABLE = (
    Method("sft", "WorldVLN SFT", stage1="wam", learner=None, budget="demos"),
    Method("sft_grpo", "WorldVLN SFT + GRPO", stage1="wam", learner="grpo", budget="demos_then_rl"),
    Method("fullseq_sft", "Full-sequence SFT", stage1="fullseq", learner=None, budget="demos"),
    Method("fullseq_grpo", "Full-sequence SFT + GRPO", stage1="fullseq", learner="grpo", budget="demos_then_rl"),
    Method("direct_sft", "Direct mapping SFT", stage1="direct", learner=None, budget="demos"),
    Method("direct_grpo", "Direct mapping SFT + GRPO", stage1="direct", learner="grpo", budget="demos_then_rl"),
    Method("ppo_mlp", "PPO MultiInputPolicy", stage1=None, learner="ppo", budget="all_rl"),
    Method("ppo_mlp_bc", "PPO MultiInputPolicy (BC init)", stage1="bc", learner="ppo", budget="demos_then_rl"),
    Method("ppo_worldvln", "PPO WorldVLNPolicy (SFT init)", stage1="wam", learner="ppo", budget="demos_then_rl"),
)
METHODS_BY_NAME = {m.name: m for m in METHOD_TABLE}
METHODS = tuple(METHODS_BY_NAME)  # the names: --methods' choices and CompareConfig.methods' default
LABELS = {m.name: m.label for m in METHOD_TABLE}


@dataclass
class CompareConfig:
    """What a comparison runs.

    :param suite: ``"uavflow"`` or ``"indoor"``.
    :param methods: a subset of :data:`METHODS`.
    :param seeds: one run of every method per seed (model initialisation, sampling, RL episodes).
    :param demo_episodes: oracle demonstration episodes (train split), shared by every seed.
    :param sft_minutes: stage-1 wall-clock budget per WorldVLN variant and seed.
    :param preset: WorldVLN model preset; ``model_overrides`` any config field.
    :param sft_overrides: :class:`~sb3_worldvln.sft.SFTConfig` fields.
    :param rl_timesteps: environment segments of every RL stage (GRPO counts masked group slots too).
    :param n_envs: sub-envs of the RL stages (GRPO: ``n_envs / group_size`` groups).
    :param grpo_kwargs, ppo_kwargs: constructor arguments of the RL algorithms.
    :param bc_seconds: behaviour-cloning budget of ``ppo_mlp_bc``.
    :param eval_split, eval_episodes: the final table's episodes (class-balanced prefix of the split).
    :param curve_points: validation evaluations during each RL stage (plus one at its start).
    :param curve_episodes: validation episodes per curve point.
    :param height, width: frame size of every env and model.
    :param instructions: phrasing of the demonstrations and of the RL envs' episodes: ``"fixed"``,
        ``"open"`` (the train phrasings), ``"mixed"`` or a user file; never the held-out phrasings
        (:mod:`sb3_worldvln.envs.instructions`).
    :param eval_instructions: phrasing of the validation curves and the final table (any style,
        ``"heldout"`` included, or a user file).
    :param tokenizer: instruction tokenizer of every env, ``"hashed"``, ``"glove"`` or ``"minilm"``
        (whose pretrained vectors or encoder the WorldVLN models then read; :mod:`sb3_worldvln.envs.text`).
    """

    suite: str = "uavflow"
    methods: tuple[str, ...] = METHODS
    seeds: tuple[int, ...] = (0, 1, 2)
    demo_episodes: int = 1000
    sft_minutes: float = 4.0
    preset: str = "tiny"
    model_overrides: dict = field(default_factory=dict)
    sft_overrides: dict = field(default_factory=dict)
    rl_timesteps: int = 4096
    n_envs: int = 16
    grpo_kwargs: dict = field(default_factory=lambda: dict(learning_rate=1e-4, n_steps=8, batch_size=64,
                                                           n_epochs=2, kl_coef=0.04, success_bonus=1.0))
    ppo_kwargs: dict = field(default_factory=lambda: dict(learning_rate=3e-4, n_steps=16, batch_size=64,
                                                          n_epochs=4))
    bc_seconds: float = 60.0
    eval_split: str = "test"
    eval_episodes: int = 273
    curve_points: int = 4
    curve_episodes: int = 60
    height: int = 32
    width: int = 32
    instructions: str = "fixed"
    eval_instructions: str = "fixed"
    tokenizer: str = "hashed"

    def __post_init__(self) -> None:
        self.methods, self.seeds = tuple(self.methods), tuple(int(s) for s in self.seeds)
        unknown = sorted(set(self.methods) - set(METHODS))
        if unknown or not self.methods:
            raise ValueError(f"methods {unknown or '(none)'} are not valid; choose from {METHODS}")
        if self.suite not in ("uavflow", "indoor"):
            raise ValueError(f"suite={self.suite!r} is not valid; choose 'uavflow' or 'indoor'")
        if not self.seeds:
            raise ValueError("seeds is empty; give at least one seed")
        for name in ("demo_episodes", "rl_timesteps", "n_envs", "eval_episodes", "curve_episodes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.curve_points < 0:
            raise ValueError(f"curve_points={self.curve_points} must be >= 0")
        for name in ("sft_minutes", "bc_seconds"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)} must be > 0")
        from sb3_worldvln.envs.instructions import InstructionGrammar, check_training_source
        from sb3_worldvln.envs.text import canonical_tokenizer_name

        check_training_source(self.instructions, "instructions")
        canonical_tokenizer_name(self.tokenizer)
        for source in (self.instructions, self.eval_instructions):
            InstructionGrammar(source)  # a bad style or template file fails before hours of training

    @property
    def env_config(self) -> dict:
        return {"height": self.height, "width": self.width, "tokenizer": self.tokenizer}


class Comparison:
    """Runs (or resumes) a comparison in ``out`` (see the module docstring)."""

    def __init__(self, config: CompareConfig, out: str | os.PathLike, progress: bool = True) -> None:
        self.config, self.out, self.progress = config, os.fspath(out), progress
        os.makedirs(self.out, exist_ok=True)
        self.demo_dir = os.path.join(self.out, "demos")
        self.eval_seconds = 0.0

    # ----------------------------------------------------------------------------------- pieces
    def _log(self, text: str) -> None:
        if self.progress:
            print(f"[compare] {text}", flush=True)

    def demonstrations(self) -> int:
        """Collect (or finish collecting) the oracle demonstrations; returns their segment count."""
        from sb3_worldvln.sft import collect_demonstrations

        manifest = collect_demonstrations(self.config.suite, self.demo_dir, self.config.demo_episodes,
                                          instructions=self.config.instructions, progress=self.progress,
                                          **self.config.env_config)
        return int(manifest["samples"])

    def _env(self, seed: int):
        from sb3_worldvln.envs.vec_env import AerialVLNVecEnv

        env = AerialVLNVecEnv(self.config.n_envs, suite=self.config.suite, instructions=self.config.instructions,
                              **self.config.env_config)
        env.seed(seed)
        return env

    def _evaluate(self, model, split: str, episodes: int) -> dict:
        from sb3_worldvln.evaluation import SB3Policy, evaluate

        start = time.perf_counter()
        summary = evaluate(SB3Policy(model), self.config.suite, split, self.config.eval_instructions,
                           episodes=episodes, progress=False, **self.config.env_config).summary()
        self.eval_seconds += time.perf_counter() - start  # kept out of the methods' wall time
        return summary

    def _stage1(self, variant: str, seed: int) -> tuple[str, float, int]:
        """Path of the stage-1 zip of ``variant`` for ``seed`` (trained if missing), its train seconds and
        its main-phase steps (what the clock bought: a loaded machine buys fewer)."""
        from sb3_worldvln.sft import DemoData, SFTConfig, Trainer

        run_dir = os.path.join(self.out, "runs", f"stage1_{variant}", f"seed{seed}")
        zip_path, info_path = os.path.join(run_dir, "model.zip"), os.path.join(run_dir, "history.json")
        if not os.path.exists(info_path):
            self._log(f"stage 1 ({variant}), seed {seed}: {self.config.sft_minutes:g} min")
            overrides = {**self.config.model_overrides, **STAGE1[variant]}
            sft = SFTConfig(**{"preset": self.config.preset, "minutes": self.config.sft_minutes, "seed": seed,
                               "model_overrides": overrides, **self.config.sft_overrides})
            Trainer(DemoData(self.demo_dir), run_dir, sft, progress=self.progress).run(resume=True)
        with open(info_path) as f:
            phases = json.load(f)["phases"]
        return zip_path, sum(p["seconds"] for p in phases.values()), int(phases["main"]["steps"])

    def _policy_kwargs(self, variant: str) -> dict:
        return {"preset": self.config.preset, **self.config.model_overrides, **STAGE1[variant]}

    def _rl(self, model, timesteps: int, offset: int) -> list[list[float]]:
        """Train ``model`` for ``timesteps`` segments, evaluating on val at ``curve_points`` even
        intervals; returns the curve [[env segments, SR], ...] with ``offset`` segments spent before."""
        from stable_baselines3.common.callbacks import BaseCallback

        config, comparison = self.config, self
        every = timesteps / max(config.curve_points, 1)
        curve = [[offset, self._evaluate(model, "val", config.curve_episodes)["sr"]]]

        class Curve(BaseCallback):
            def __init__(self) -> None:
                super().__init__()
                self.next = every

            def _on_step(self) -> bool:
                return True

            def _on_rollout_end(self) -> None:
                if config.curve_points and self.num_timesteps >= self.next:
                    self.next += every
                    sr = comparison._evaluate(self.model, "val", config.curve_episodes)["sr"]
                    curve.append([offset + self.num_timesteps, sr])

        model.learn(timesteps, callback=Curve(), progress_bar=self.progress)
        if curve[-1][0] < offset + model.num_timesteps:
            curve.append([offset + model.num_timesteps, self._evaluate(model, "val", config.curve_episodes)["sr"]])
        return curve

    def _learner(self, method: Method, seed: int, init: str | None):
        """The RL model of ``method`` on a fresh env of ``seed``, started as its stage 1 says: the
        stage-1 weights of ``init``, behaviour cloning, or nothing."""
        from stable_baselines3 import PPO

        from sb3_worldvln.grpo import GRPO

        config = self.config
        algorithm, kwargs = {"grpo": (GRPO, config.grpo_kwargs), "ppo": (PPO, config.ppo_kwargs)}[method.learner]
        env = self._env(seed)
        if method.world_model:
            from sb3_worldvln.policy import WorldVLNPolicy

            model = algorithm(WorldVLNPolicy, env, seed=seed, device="cpu",
                              policy_kwargs=self._policy_kwargs(method.stage1), **kwargs)
            model.set_parameters(init, exact_match=False)
            return model
        from sb3_worldvln.mlp_baseline import MLP_POLICY_KWARGS

        model = algorithm("MultiInputPolicy", env, seed=seed, device="cpu", policy_kwargs=MLP_POLICY_KWARGS, **kwargs)
        if method.stage1 == "bc":
            from sb3_worldvln.bc import behaviour_clone
            from sb3_worldvln.sft import DemoData

            behaviour_clone(model, DemoData(self.demo_dir), config.bc_seconds, seed=seed, progress=self.progress)
        return model

    # ------------------------------------------------------------------------------------ runs
    def run_method(self, name: str, seed: int, demo_segments: int) -> dict:
        """Train and evaluate the method ``name`` (of :data:`METHODS`) for one seed (or read its finished
        result)."""
        import torch

        run_dir = os.path.join(self.out, "runs", name, f"seed{seed}")
        result_path = os.path.join(run_dir, "result.json")
        if os.path.exists(result_path):
            with open(result_path) as f:
                return json.load(f)
        os.makedirs(run_dir, exist_ok=True)
        config, method = self.config, METHODS_BY_NAME[name]
        # Stage 1 is shared by the methods of a variant; its training time is added to each of them.
        init, stage1_seconds, stage1_steps = (self._stage1(method.stage1, seed) if method.world_model
                                              else (None, 0.0, 0))
        torch.manual_seed(seed)
        start, self.eval_seconds = time.perf_counter(), 0.0
        offset, timesteps = method.segments(demo_segments, config.rl_timesteps)
        if method.learner is None:
            from sb3_worldvln.checkpoints import load_model

            model = load_model(init)
            curve = [[offset, self._evaluate(model, "val", config.curve_episodes)["sr"]]]
            env_segments = offset
        else:
            model = self._learner(method, seed, init)
            self._log(f"{name}, seed {seed}: RL for {timesteps} segments")
            curve = self._rl(model, timesteps, offset)
            env_segments = offset + model.num_timesteps
        final = self._evaluate(model, config.eval_split, config.eval_episodes)
        atomic_save_model(model, os.path.join(run_dir, "model.zip"))
        wall = time.perf_counter() - start - self.eval_seconds + stage1_seconds
        result = {"method": name, "seed": seed, "env_segments": int(env_segments), "curve": curve,
                  "wall_s": wall, "stage1_main_steps": stage1_steps, **final}
        atomic_write_text(result_path, json.dumps(result, indent=1))
        self._log(f"{name}, seed {seed}: {config.eval_split} SR {final['sr']:.1f}%")
        return result

    def baselines(self) -> list[dict]:
        from sb3_worldvln.evaluation import BASELINES, evaluate

        return [evaluate(cls(), self.config.suite, self.config.eval_split, self.config.eval_instructions,
                         episodes=self.config.eval_episodes, progress=False, **self.config.env_config).summary()
                for cls in BASELINES.values()]

    def run(self) -> dict:
        """Everything: demonstrations, every method and seed, baselines; writes the report files."""
        demo_segments = self.demonstrations()
        results = [self.run_method(m, s, demo_segments) for s in self.config.seeds for m in self.config.methods]
        report = {"config": asdict(self.config), "demo_segments": demo_segments,
                  "budget_segments": demo_segments + self.config.rl_timesteps,
                  "results": results, "baselines": self.baselines()}
        report["summary"] = summarise(results)
        atomic_write_text(os.path.join(self.out, "results.json"), json.dumps(report, indent=1))
        atomic_write_text(os.path.join(self.out, "report.md"), format_report(report, LABELS))
        atomic_write_bytes(os.path.join(self.out, "curves.png"), curves_png(results, LABELS))
        return report


# ------------------------------------------------------------------------------------------ CLI
# The CompareConfig fields the command sets, in the order of its help; the others keep their defaults.
COMPARE_ARGS = ConfigArgs(CompareConfig, (
    "suite", "methods", "seeds", "demo_episodes", "sft_minutes", "preset", "rl_timesteps", "eval_episodes",
    "curve_points", "instructions", "eval_instructions", "tokenizer",
), {
    "suite": Flag(choices=("uavflow", "indoor")),
    "methods": Flag(choices=METHODS, help="the methods to run (default: all, in the report's order)"),
    "preset": Flag(choices=("tiny", "small", "base"), help="WorldVLN model preset (default: %(default)s)"),
    "tokenizer": Flag(choices=("hashed", "glove", "minilm")),
})


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="compare_out", help="output folder (resumes a finished part)")
    COMPARE_ARGS.add_to(parser)
    parser.add_argument("--resolution", type=int, default=CompareConfig.height, help="frame height and width")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's choice; 1 on a machine shared with other jobs, "
                             "where 2 threads on a busy core ran stage 1 up to 20x slower)")


def run(args: argparse.Namespace) -> int:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        config = COMPARE_ARGS.build(args, height=args.resolution, width=args.resolution)
    except ValueError as err:
        raise UsageError(str(err).splitlines()[0]) from None
    report = Comparison(config, args.out).run()
    print("\n" + format_report(report, LABELS))
    print(f"\nwrote {args.out}/report.md, results.json, curves.png")
    return 0
