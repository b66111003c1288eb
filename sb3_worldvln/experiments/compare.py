"""``sb3-worldvln compare``: WorldVLN against direct mapping and PPO at equal environment-step budgets.

Methods (:data:`METHODS`), each run once per seed on the same oracle demonstrations:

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
``results.json``, ``report.md`` and ``curves.png`` (validation SR against environment segments).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from sb3_worldvln.io import atomic_save_model, atomic_write_text

METHODS = ("sft", "sft_grpo", "fullseq_sft", "fullseq_grpo", "direct_sft", "direct_grpo", "ppo_mlp",
           "ppo_mlp_bc", "ppo_worldvln")
# Stage-1 variant of each WorldVLN method: the model overrides that make it.
STAGE1 = {"wam": {}, "fullseq": {"full_sequence": True}, "direct": {"direct_mapping": True}}
_METHOD_STAGE1 = {"sft": "wam", "sft_grpo": "wam", "ppo_worldvln": "wam", "fullseq_sft": "fullseq",
                  "fullseq_grpo": "fullseq", "direct_sft": "direct", "direct_grpo": "direct"}
LABELS = {
    "sft": "WorldVLN SFT", "sft_grpo": "WorldVLN SFT + GRPO", "fullseq_sft": "Full-sequence SFT",
    "fullseq_grpo": "Full-sequence SFT + GRPO", "direct_sft": "Direct mapping SFT",
    "direct_grpo": "Direct mapping SFT + GRPO", "ppo_mlp": "PPO MultiInputPolicy",
    "ppo_mlp_bc": "PPO MultiInputPolicy (BC init)", "ppo_worldvln": "PPO WorldVLNPolicy (SFT init)",
}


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

    def _stage1(self, variant: str, seed: int) -> tuple[str, float]:
        """Path of the stage-1 zip of ``variant`` for ``seed`` (trained if missing) and its train seconds."""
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
        return zip_path, sum(p["seconds"] for p in phases.values())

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

    # ------------------------------------------------------------------------------------ runs
    def run_method(self, method: str, seed: int, demo_segments: int) -> dict:
        """Train and evaluate one method for one seed (or read its finished result)."""
        import torch
        from stable_baselines3 import PPO

        from sb3_worldvln.grpo import GRPO
        from sb3_worldvln.policy import WorldVLNPolicy

        run_dir = os.path.join(self.out, "runs", method, f"seed{seed}")
        result_path = os.path.join(run_dir, "result.json")
        if os.path.exists(result_path):
            with open(result_path) as f:
                return json.load(f)
        os.makedirs(run_dir, exist_ok=True)
        config = self.config
        variant = _METHOD_STAGE1.get(method)
        # Stage 1 is shared by the methods of a variant; its training time is added to each of them.
        init, stage1_seconds = self._stage1(variant, seed) if variant is not None else (None, 0.0)
        torch.manual_seed(seed)
        start, self.eval_seconds = time.perf_counter(), 0.0
        if method.endswith("_sft") or method == "sft":
            from sb3_worldvln.checkpoints import load_model

            model = load_model(init)
            curve = [[demo_segments, self._evaluate(model, "val", config.curve_episodes)["sr"]]]
            env_segments = demo_segments
        else:
            env = self._env(seed)
            if method.endswith("_grpo"):
                model = GRPO(WorldVLNPolicy, env, seed=seed, device="cpu", policy_kwargs=self._policy_kwargs(variant),
                             **config.grpo_kwargs)
                model.set_parameters(init, exact_match=False)
            elif method == "ppo_worldvln":
                model = PPO(WorldVLNPolicy, env, seed=seed, device="cpu", policy_kwargs=self._policy_kwargs(variant),
                            **config.ppo_kwargs)
                model.set_parameters(init, exact_match=False)
            else:
                from sb3_worldvln.mlp_baseline import MLP_POLICY_KWARGS

                model = PPO("MultiInputPolicy", env, seed=seed, device="cpu", policy_kwargs=MLP_POLICY_KWARGS,
                            **config.ppo_kwargs)
            # From scratch, the demonstrations' share of the budget goes to RL as well.
            offset, timesteps = (0, demo_segments + config.rl_timesteps) if method == "ppo_mlp" else (
                demo_segments, config.rl_timesteps)
            if method == "ppo_mlp_bc":
                from sb3_worldvln.bc import behaviour_clone
                from sb3_worldvln.sft import DemoData

                behaviour_clone(model, DemoData(self.demo_dir), config.bc_seconds, seed=seed, progress=self.progress)
            self._log(f"{method}, seed {seed}: RL for {timesteps} segments")
            curve = self._rl(model, timesteps, offset)
            env_segments = offset + model.num_timesteps
        final = self._evaluate(model, config.eval_split, config.eval_episodes)
        atomic_save_model(model, os.path.join(run_dir, "model.zip"))
        wall = time.perf_counter() - start - self.eval_seconds + stage1_seconds
        result = {"method": method, "seed": seed, "env_segments": int(env_segments), "curve": curve,
                  "wall_s": wall, **final}
        atomic_write_text(result_path, json.dumps(result, indent=1))
        self._log(f"{method}, seed {seed}: {config.eval_split} SR {final['sr']:.1f}%")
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
        atomic_write_text(os.path.join(self.out, "report.md"), format_report(report))
        plot_curves(results, os.path.join(self.out, "curves.png"))
        return report


# --------------------------------------------------------------------------------------- report
def summarise(results: list[dict]) -> dict:
    """Per method: mean and standard deviation over seeds of SR, NE, nDTW and wall time, per-class SR,
    and SR per seed (what :func:`claims` pairs)."""
    by_method: dict[str, list[dict]] = {}
    for r in results:
        by_method.setdefault(r["method"], []).append(r)
    summary = {}
    for method, runs in by_method.items():
        entry: dict[str, Any] = {"seeds": len(runs), "env_segments": runs[0]["env_segments"],
                                 "sr_by_seed": {int(r["seed"]): float(r["sr"]) for r in runs}}
        for key in ("sr", "ne", "ndtw", "wall_s"):
            values = np.array([r[key] for r in runs], float)
            entry[key] = float(values.mean())
            entry[f"{key}_std"] = float(values.std())
        classes = sorted({c for r in runs for c in r["classes"]})
        entry["classes"] = {c: float(np.mean([r["classes"][c]["sr"] for r in runs if c in r["classes"]]))
                            for c in classes}
        summary[method] = entry
    return summary


def format_report(report: dict) -> str:
    """Markdown tables: per method mean +- std over seeds, per-class SR, and the baselines."""
    config, summary = report["config"], report["summary"]
    lines = [
        f"# Comparison on {config['suite']} ({config['eval_split']} split, {config['eval_episodes']} episodes)",
        "",
        f"Budget per method: {report['budget_segments']} environment segments ({report['demo_segments']} in "
        f"{config['demo_episodes']} oracle demonstrations + {config['rl_timesteps']} RL); stage 1 "
        f"{config['sft_minutes']:g} min per variant; preset `{config['preset']}`, {config['height']}x"
        f"{config['width']} frames; seeds {list(config['seeds'])}; instructions: trained on "
        f"{config.get('instructions', 'fixed')}, evaluated on {config.get('eval_instructions', 'fixed')}. "
        "Mean +- std over seeds.",
        "",
        "| method | SR % | NE m | nDTW | env segments | wall time s |",
        "|---|---|---|---|---|---|",
    ]
    for method in config["methods"]:
        s = summary.get(method)
        if s is None:
            continue
        lines.append(f"| {LABELS[method]} | {s['sr']:.1f} +- {s['sr_std']:.1f} | {s['ne']:.2f} +- {s['ne_std']:.2f} "
                     f"| {s['ndtw']:.3f} | {s['env_segments']} | {s['wall_s']:.0f} |")
    for b in report["baselines"]:
        lines.append(f"| {b['policy']} (baseline) | {b['sr']:.1f} | {b['ne']:.2f} | {b['ndtw']:.3f} | - | - |")
    classes = sorted({c for s in summary.values() for c in s["classes"]})
    lines += ["", "SR % per class (mean over seeds):", "",
              "| method | " + " | ".join(classes) + " |", "|---" * (len(classes) + 1) + "|"]
    for method in config["methods"]:
        if method in summary:
            cells = [f"{summary[method]['classes'].get(c, float('nan')):.0f}" for c in classes]
            lines.append(f"| {LABELS[method]} | " + " | ".join(cells) + " |")
    lines += ["", *claims(summary), ""]
    return "\n".join(lines)


def claims(summary: dict) -> list[str]:
    """The paper's three claims, judged on this run from the SR gaps paired by seed.

    The methods of one seed share its demonstrations and, for GRPO against SFT, the stage-1 model
    itself, while stage 1 alone varies by tens of points between seeds: unpaired spreads would hide
    any gain. A claim is confirmed when the gap has the claimed sign in every seed and its mean exceeds
    its standard deviation over seeds, not confirmed when the same holds the other way, mixed
    otherwise; with fewer than two common seeds it is not judged.
    """
    checks = [("WAM beats direct mapping (SFT + GRPO)", "sft_grpo", "direct_grpo"),
              ("WAM beats direct mapping (SFT)", "sft", "direct_sft"),
              ("autoregressive beats full-sequence (SFT + GRPO)", "sft_grpo", "fullseq_grpo"),
              ("GRPO adds over SFT", "sft_grpo", "sft")]
    lines = ["Paper claims on this benchmark (SR gap paired by seed):", ""]
    for text, a, b in checks:
        if a not in summary or b not in summary:
            continue
        by_seed_a, by_seed_b = summary[a]["sr_by_seed"], summary[b]["sr_by_seed"]
        gaps = np.array([by_seed_a[s] - by_seed_b[s] for s in sorted(set(by_seed_a) & set(by_seed_b))])
        if len(gaps) < 2:
            verdict = f"{len(gaps)} common seed{'s' * (len(gaps) != 1)}: not judged"
            detail = f"gap {gaps[0]:+.1f}" if len(gaps) else "no common seed"
        else:
            detail = (f"gap {gaps.mean():+.1f} +- {gaps.std():.1f} over {len(gaps)} seeds, "
                      f"positive in {(gaps > 0).sum()}")
            if (gaps > 0).all() and gaps.mean() > gaps.std():
                verdict = "confirmed"
            elif (gaps < 0).all() and -gaps.mean() > gaps.std():
                verdict = "not confirmed"
            else:
                verdict = "mixed"
        lines.append(f"* {text}: **{verdict}** ({summary[a]['sr']:.1f} vs {summary[b]['sr']:.1f} SR; {detail})")
    return lines


def plot_curves(results: list[dict], path: str) -> None:
    """Validation SR against environment segments, mean over seeds per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sb3_worldvln.io import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(7, 4.5))
    by_method: dict[str, list[list[list[float]]]] = {}
    for r in results:
        by_method.setdefault(r["method"], []).append(r["curve"])
    for method, curves in by_method.items():
        n = min(len(c) for c in curves)
        steps = np.mean([[p[0] for p in c[:n]] for c in curves], 0)
        sr = np.mean([[p[1] for p in c[:n]] for c in curves], 0)
        sft_only = method == "sft" or method.endswith("_sft")
        ax.plot(steps, sr, marker="*" if sft_only else "o", markersize=12 if sft_only else 5, label=LABELS[method])
    ax.set_xlabel("environment segments")
    ax.set_ylabel("validation SR %")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())


# ------------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = CompareConfig()
    parser.add_argument("--out", default="compare_out", help="output folder (resumes a finished part)")
    parser.add_argument("--suite", default=defaults.suite, choices=("uavflow", "indoor"))
    parser.add_argument("--methods", nargs="+", default=list(defaults.methods), choices=METHODS)
    parser.add_argument("--seeds", nargs="+", type=int, default=list(defaults.seeds))
    parser.add_argument("--demo-episodes", type=int, default=defaults.demo_episodes)
    parser.add_argument("--sft-minutes", type=float, default=defaults.sft_minutes)
    parser.add_argument("--preset", default=defaults.preset, choices=("tiny", "small", "base"))
    parser.add_argument("--rl-timesteps", type=int, default=defaults.rl_timesteps)
    parser.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes)
    parser.add_argument("--curve-points", type=int, default=defaults.curve_points)
    parser.add_argument("--resolution", type=int, default=defaults.height, help="frame height and width")
    parser.add_argument("--instructions", default=defaults.instructions,
                        help="phrasing trained on (demonstrations and RL): fixed, open (the train phrasings), mixed "
                             "or a template file; never heldout (default: %(default)s)")
    parser.add_argument("--eval-instructions", default=defaults.eval_instructions,
                        help="phrasing of the curves and the final table: fixed, open, heldout, mixed or a template "
                             "file (default: %(default)s)")
    parser.add_argument("--tokenizer", default=defaults.tokenizer, choices=("hashed", "glove", "minilm"),
                        help="instruction tokenizer of every env: hashed word ids, the GloVe vocabulary whose "
                             "pretrained vectors the WorldVLN models read, or MiniLM word pieces read by its "
                             "frozen encoder (extra minilm) (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's choice; 1 on a machine shared with other jobs, "
                             "where 2 threads on a busy core ran stage 1 up to 20x slower)")


def run(args: argparse.Namespace) -> int:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    config = CompareConfig(suite=args.suite, methods=tuple(args.methods), seeds=tuple(args.seeds),
                           demo_episodes=args.demo_episodes, sft_minutes=args.sft_minutes, preset=args.preset,
                           rl_timesteps=args.rl_timesteps, eval_episodes=args.eval_episodes,
                           curve_points=args.curve_points, height=args.resolution, width=args.resolution,
                           instructions=args.instructions, eval_instructions=args.eval_instructions,
                           tokenizer=args.tokenizer)
    report = Comparison(config, args.out).run()
    print("\n" + format_report(report))
    print(f"\nwrote {args.out}/report.md, results.json, curves.png")
    return 0
