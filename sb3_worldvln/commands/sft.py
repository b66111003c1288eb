"""``sb3-worldvln sft``: collect oracle demonstrations (resumable), then run stage-1 training.

Example (the CPU default preset, 10 minutes of training, a final 100-episode validation)::

    sb3-worldvln sft --suite uavflow --out runs/sft --episodes 2000 --minutes 10 --preset small
"""

from __future__ import annotations

import argparse
import os

from sb3_worldvln.errors import UsageError
from sb3_worldvln.evaluation import SUITE_ALIASES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sb3_worldvln.model.config import model_override
    from sb3_worldvln.sft.demos import DemoSpec
    from sb3_worldvln.sft.train import LR_SCHEDULES, SFTConfig

    parser.add_argument("--suite", default="uavflow", choices=sorted(SUITE_ALIASES))
    parser.add_argument("--out", required=True,
                        help="run folder: demos/, checkpoint.pt, tokenizer.zip, tokens.npz, tb/, model.zip")
    parser.add_argument("--demos", default=None, help="demonstration folder (default OUT/demos)")
    parser.add_argument("--episodes", type=int, default=2000, help="oracle demonstration episodes (train split)")
    parser.add_argument("--n-envs", type=int, default=32, help="episodes simulated side by side while collecting")
    parser.add_argument("--noise-prob", type=float, default=DemoSpec.noise_prob,
                        help="DAgger-style: share of segments executing a perturbed action; those are history "
                             "only, the oracle's way back after them is what the policy learns from")
    parser.add_argument("--noise-scale", type=float, default=DemoSpec.noise_scale,
                        help="standard deviation of the perturbation, normalised action units (default: %(default)s)")
    parser.add_argument("--instructions", default="fixed", metavar="{fixed,open,mixed,FILE}",
                        help="phrasing of the demonstrations' instructions: open = the train phrasings, mixed = "
                             "Fixed or Open per episode, or a file of user templates; the held-out phrasings are "
                             "for evaluation only (default: %(default)s)")
    parser.add_argument("--tokenizer", choices=("hashed", "glove", "minilm"), default="hashed",
                        help="instruction tokenizer of the demonstrations: hashed word ids, the GloVe "
                             "vocabulary, whose pretrained vectors the model then reads, or MiniLM word pieces, "
                             "read by its frozen encoder (extra minilm) (default: %(default)s)")
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--minutes", type=float, default=10.0, help="training wall-clock budget (all phases)")
    parser.add_argument("--preset", default="small", choices=("tiny", "small", "base"))
    parser.add_argument("--model", action="append", default=[], metavar="NAME=VALUE", type=model_override,
                        help="model config override on top of the preset, e.g. dead_code_threshold=0 (repeatable)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=SFTConfig.lr)
    parser.add_argument("--lr-schedule", default=SFTConfig.lr_schedule, choices=LR_SCHEDULES,
                        help="main-phase learning rate over its budget (cosine: down to --lr-final-ratio x --lr)")
    parser.add_argument("--lr-final-ratio", type=float, default=SFTConfig.lr_final_ratio)
    parser.add_argument("--wm-weight", type=float, default=SFTConfig.wm_weight,
                        help="weight of L_wm (next-latent cross-entropy) in the main phase's loss")
    parser.add_argument("--act-weight", type=float, default=SFTConfig.act_weight,
                        help="weight of L_act (action cross-entropy) in the main phase's loss")
    parser.add_argument("--goal-weight", type=float, default=SFTConfig.goal_weight,
                        help="weight of the auxiliary loss that predicts the episode's goal from the current "
                             "pose (privileged, stage 1 only; 0: off)")
    parser.add_argument("--language-weight", type=float, default=SFTConfig.language_weight,
                        help="weight of the auxiliary loss that reads each instruction step's class and slots "
                             "off the text encoder (privileged, stage 1 only; 0: off)")
    parser.add_argument("--min-main-steps", type=int, default=SFTConfig.min_main_steps,
                        help="main-phase steps taken even past the clock, so a slow machine still trains a "
                             "model (default: %(default)s)")
    parser.add_argument("--decoder-latents", default=SFTConfig.decoder_latents, choices=("gt", "predicted", "both"),
                        help="what the action decoder trains on: ground-truth or the world model's predicted latents")
    parser.add_argument("--no-predicted-grad", action="store_true",
                        help="L_act on predicted latents does not train the world model")
    parser.add_argument("--no-teacher", action="store_true",
                        help="skip the teacher + alignment phases (paper appendix; on by default)")
    parser.add_argument("--tokenizer-last", action="store_true",
                        help="freeze the tokenizer where its phase ends, not at its best smoothed "
                             "reconstruction (the behaviour of runs before tokenizer_keep_best)")
    parser.add_argument("--tokenizer-from", default=None, metavar="ZIP",
                        help="freeze this model zip's tokenizer instead of training one (the tokenizer "
                             "phase is skipped; for A/B runs that should read the same tokens; another "
                             "run's OUT/tokenizer.zip exists once its tokenizer phase ends)")
    parser.add_argument("--eval-every", type=float, default=0.0,
                        help="validation SR every N minutes of the main phase (no policy exists before it; 0: never)")
    parser.add_argument("--eval-episodes", type=int, default=40, help="episodes per periodic validation")
    parser.add_argument("--final-eval", type=int, default=100, help="validation episodes at the end (0: none)")
    parser.add_argument("--checkpoint-minutes", type=float, default=5.0)
    parser.add_argument("--snapshot-minutes", type=float, nargs="+", default=(), metavar="M",
                        help="also save OUT/model_{M}min.zip after M minutes of training (a learning curve "
                             "from one run; pair a long run with small --*-share values)")
    parser.add_argument("--average-from-minutes", type=float, default=None, metavar="M",
                        help="from M minutes of training on, keep a running mean of the policy weights and "
                             "save it as every model (the run's own weights as <name>_raw.zip)")
    parser.add_argument("--average-every", type=int, default=SFTConfig.average_every, metavar="N",
                        help="main steps between samples of the weight average (default: %(default)s)")
    for phase in ("tokenizer", "teacher", "align"):
        parser.add_argument(f"--{phase}-share", type=float, default=getattr(SFTConfig, f"{phase}_share"),
                            help=f"share of --minutes for the {phase} phase (default: %(default)s)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--seed", type=int, default=0, help="seed of training (and of the demonstrations, "
                        "unless --demo-seed)")
    parser.add_argument("--demo-seed", type=int, default=None,
                        help="seed of the demonstration collection (default: --seed); set it to train "
                             "several seeds on one --demos folder")


def run(args: argparse.Namespace) -> int:
    from sb3_worldvln.model.config import make_config
    from sb3_worldvln.sft import SFTConfig, Trainer, collect_demonstrations
    from sb3_worldvln.sft.data import DemoData

    try:  # a held-out style or a bad template file must fail before the demonstrations too
        _check_instructions(args.instructions)
    except ValueError as error:
        raise UsageError(str(error)) from None
    overrides = dict(args.model)
    try:  # the demonstrations take minutes: a bad override must fail before them, not after
        model_config = make_config(args.preset, **{"height": args.height, "width": args.width, **overrides})
    except (ValueError, TypeError) as error:
        raise UsageError(f"--model: {error}") from None
    if args.tokenizer_from is not None:  # a zip that does not fit fails before the demonstrations too
        from sb3_worldvln.sft.train import tokenizer_weights

        try:
            tokenizer_weights(args.tokenizer_from, model_config)
        except (OSError, ValueError) as error:
            raise UsageError(f"--tokenizer-from: {error}") from None
    demos = args.demos or os.path.join(args.out, "demos")
    demo_seed = args.seed if args.demo_seed is None else args.demo_seed
    manifest = collect_demonstrations(args.suite, demos, args.episodes, seed=demo_seed, n_envs=args.n_envs,
                                      noise_prob=args.noise_prob, noise_scale=args.noise_scale,
                                      instructions=args.instructions, height=args.height, width=args.width,
                                      tokenizer=args.tokenizer)
    print(f"[sft] demonstrations: {manifest['episodes']} episodes, {manifest['samples']} segments in {demos}")
    config = SFTConfig(
        preset=args.preset, model_overrides=overrides, minutes=args.minutes, batch_size=args.batch_size, lr=args.lr,
        lr_schedule=args.lr_schedule, lr_final_ratio=args.lr_final_ratio,
        wm_weight=args.wm_weight, act_weight=args.act_weight, goal_weight=args.goal_weight,
        language_weight=args.language_weight, min_main_steps=args.min_main_steps,
        decoder_latents=args.decoder_latents, predicted_grad=not args.no_predicted_grad, teacher=not args.no_teacher,
        tokenizer_keep_best=not args.tokenizer_last, tokenizer_from=args.tokenizer_from,
        eval_every_minutes=args.eval_every, eval_episodes=args.eval_episodes, final_eval_episodes=args.final_eval,
        checkpoint_minutes=args.checkpoint_minutes, snapshot_minutes=tuple(args.snapshot_minutes),
        average_from_minutes=args.average_from_minutes, average_every=args.average_every,
        tokenizer_share=args.tokenizer_share, teacher_share=args.teacher_share, align_share=args.align_share,
        seed=args.seed,
    )
    trainer = Trainer(DemoData(demos), args.out, config)
    trainer.run(resume=args.resume)
    report = trainer.report
    for phase, stats in report["phases"].items():
        print(f"[sft] {phase}: {stats['steps']} steps, {stats['seconds']:.0f} s")
    if report["main_samples_per_s"]:
        print(f"[sft] main phase: {report['main_samples_per_s']:.1f} samples/s; "
              f"peak RSS {report['peak_rss_mb']:.0f} MB")
    if report["history"]:
        last = report["history"][-1]
        print(f"[sft] final {last['split']} SR {last['sr']:.1f}% over {last['episodes']} episodes "
              f"(NE {last['ne']:.2f} m)")
    print(f"[sft] model: {os.path.join(args.out, 'model.zip')}")
    return 0


def _check_instructions(source: str) -> None:
    """``--instructions`` must be a training style or a valid template file (ValueError, one line)."""
    from sb3_worldvln.envs.instructions import InstructionGrammar, check_training_source
    from sb3_worldvln.sft.demos import INSTRUCTION_STYLES

    check_training_source(source, "--instructions")
    if source not in INSTRUCTION_STYLES:
        InstructionGrammar(source)
