"""``sb3-worldvln sft``: collect oracle demonstrations (resumable), then run stage-1 training.

Example (the CPU default preset, 10 minutes of training, a final 100-episode validation)::

    sb3-worldvln sft --suite uavflow --out runs/sft --episodes 2000 --minutes 10 --preset small

Under torchrun it runs data-parallel (``docs/scaling.md``, "Stage 1 under torchrun")::

    torchrun --standalone --nproc_per_node 2 -m sb3_worldvln.cli sft --suite uavflow --out runs/sft ...

Rank 0 collects the demonstrations while the others wait, then each rank trains on its own part of them;
rank 0 alone writes ``--out`` and prints.
"""

from __future__ import annotations

import argparse
import os

from sb3_worldvln import pretrained
from sb3_worldvln.errors import UsageError
from sb3_worldvln.evaluation import SUITE_ALIASES

# The SFTConfig fields the command sets, in the order of its help; the others keep their defaults.
SFT_FIELDS = (
    "minutes", "preset", "model_overrides", "batch_size", "lr", "lr_schedule", "lr_final_ratio", "wm_weight",
    "act_weight", "goal_weight", "language_weight", "min_main_steps", "decoder_latents", "predicted_grad",
    "teacher", "tokenizer_keep_best", "tokenizer_from", "eval_every_minutes", "eval_episodes",
    "final_eval_episodes", "checkpoint_minutes", "snapshot_minutes", "average_from_minutes", "average_every",
    "tokenizer_share", "teacher_share", "align_share", "seed", "device",
)


def _sft_args():
    """The options of :class:`SFTConfig`'s fields (the command's training settings)."""
    from sb3_worldvln.config_args import ConfigArgs, Flag
    from sb3_worldvln.model.config import model_override
    from sb3_worldvln.sft.config import SFTConfig

    share = "share of --minutes for the {} phase (default: %(default)s)"
    flags = {
        "minutes": Flag(help="training wall-clock budget (all phases)"),
        "preset": Flag(help="model preset"),
        "model_overrides": Flag(option="--model", action="append", default=[], metavar="NAME=VALUE",
                                type=model_override, convert=dict,
                                help="model config override on top of the preset, e.g. dead_code_threshold=0 "
                                     "(repeatable)"),
        "lr": Flag(help="AdamW learning rate of the teacher, alignment and main phases"),
        "lr_schedule": Flag(help="main-phase learning rate over its budget (cosine: down to --lr-final-ratio x --lr)"),
        "wm_weight": Flag(help="weight of L_wm (next-latent cross-entropy) in the main phase's loss"),
        "act_weight": Flag(help="weight of L_act (action cross-entropy) in the main phase's loss"),
        "goal_weight": Flag(help="weight of the auxiliary loss that predicts the episode's goal from the current "
                                 "pose (privileged, stage 1 only; 0: off)"),
        "language_weight": Flag(help="weight of the auxiliary loss that reads each instruction step's class and "
                                     "slots off the text encoder (privileged, stage 1 only; 0: off)"),
        "min_main_steps": Flag(help="main-phase steps taken even past the clock, so a slow machine still trains a "
                                    "model (default: %(default)s)"),
        "decoder_latents": Flag(help="what the action decoder trains on: ground-truth or the world model's "
                                     "predicted latents"),
        "predicted_grad": Flag(help="L_act on predicted latents does not train the world model"),
        "teacher": Flag(help="skip the teacher + alignment phases (paper appendix; on by default)"),
        "tokenizer_keep_best": Flag(option="--tokenizer-last", invert=True,
                                    help="freeze the tokenizer where its phase ends, not at its best smoothed "
                                         "reconstruction (the behaviour of runs before tokenizer_keep_best)"),
        "tokenizer_from": Flag(metavar="ZIP",
                               convert=lambda spec: spec and pretrained.resolve(spec, "--tokenizer-from"),
                               help="freeze this model zip's (or pretrained:NAME's) tokenizer instead of training "
                                    "one (the tokenizer phase is skipped; for A/B runs that should read the same "
                                    "tokens; another run's OUT/tokenizer.zip exists once its tokenizer phase ends)"),
        "eval_every_minutes": Flag(option="--eval-every", help="validation SR every N minutes of the main phase "
                                                               "(no policy exists before it; 0: never)"),
        "eval_episodes": Flag(help="episodes per periodic validation"),
        "final_eval_episodes": Flag(option="--final-eval", default=100,
                                    help="validation episodes at the end (0: none)"),
        "snapshot_minutes": Flag(metavar="M", help="also save OUT/model_{M}min.zip after M minutes of training "
                                                   "(a learning curve from one run; pair a long run with small "
                                                   "--*-share values)"),
        "average_from_minutes": Flag(metavar="M", help="from M minutes of training on, keep a running mean of the "
                                                       "policy weights and save it as every model (the run's own "
                                                       "weights as <name>_raw.zip)"),
        "average_every": Flag(metavar="N", help="main steps between samples of the weight average "
                                                "(default: %(default)s)"),
        **{f"{phase}_share": Flag(help=share.format(phase)) for phase in ("tokenizer", "teacher", "align")},
        "seed": Flag(help="seed of training (and of the demonstrations, unless --demo-seed)"),
        "device": Flag(help="where training runs: auto (CUDA when available), cpu, cuda or cuda:N; under torchrun "
                            "cuda is GPU LOCAL_RANK (default: %(default)s)"),
    }
    return ConfigArgs(SFTConfig, SFT_FIELDS, flags)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sb3_worldvln.sft.demos import DemoSpec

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
    _sft_args().add_to(parser)
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--demo-seed", type=int, default=None,
                        help="seed of the demonstration collection (default: --seed); set it to train "
                             "several seeds on one --demos folder")


def run(args: argparse.Namespace) -> int:
    from sb3_worldvln.distributed import init_distributed, shutdown, torchrun_placement
    from sb3_worldvln.model.config import make_config
    from sb3_worldvln.sft.train import stage1_device

    try:  # a held-out style or a bad template file must fail before the demonstrations too
        _check_instructions(args.instructions)
    except ValueError as error:
        raise UsageError(str(error)) from None
    try:  # the demonstrations take minutes: a bad setting must fail before them, not after
        config = _sft_args().build(args)
    except ValueError as error:
        raise UsageError(str(error)) from None
    try:
        model_config = make_config(config.preset, **{"height": args.height, "width": args.width,
                                                   **config.model_overrides})
    except (ValueError, TypeError) as error:
        raise UsageError(f"--model: {error}") from None
    if config.tokenizer_from is not None:  # a zip that does not fit fails before the demonstrations too
        from sb3_worldvln.sft.train import tokenizer_weights

        try:
            tokenizer_weights(config.tokenizer_from, model_config)
        except (OSError, ValueError) as error:
            raise UsageError(f"--tokenizer-from: {error}") from None
    # One line, before the demonstrations, for CUDA (or a GPU per rank) that this machine lacks.
    device = stage1_device(config.device, torchrun_placement()[2], "--device")
    ctx = init_distributed(device)
    try:
        trainer = _train(args, config, ctx)
    finally:
        shutdown()
    if not ctx.is_main:
        return 0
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


def _train(args: argparse.Namespace, config, ctx):
    """Collect the demonstrations (rank 0 first: the others then find them complete and only read them)
    and run the trainer on this rank's part of them."""
    from sb3_worldvln.distributed import main_process_first
    from sb3_worldvln.sft import Trainer, collect_demonstrations
    from sb3_worldvln.sft.data import DemoData
    from sb3_worldvln.sft.state import CheckpointError

    demos = args.demos or os.path.join(args.out, "demos")
    demo_seed = config.seed if args.demo_seed is None else args.demo_seed
    with main_process_first(ctx):
        manifest = collect_demonstrations(args.suite, demos, args.episodes, seed=demo_seed, n_envs=args.n_envs,
                                          noise_prob=args.noise_prob, noise_scale=args.noise_scale,
                                          instructions=args.instructions, height=args.height, width=args.width,
                                          tokenizer=args.tokenizer, progress=ctx.is_main)
    if ctx.is_main:
        print(f"[sft] demonstrations: {manifest['episodes']} episodes, {manifest['samples']} segments in {demos}"
              + (f"; {ctx.world_size} ranks, a part each" if ctx.active else ""))
    try:
        data = DemoData(demos, part=(ctx.rank, ctx.world_size))
    except ValueError as error:
        raise UsageError(str(error)) from None
    trainer = Trainer(data, args.out, config, ctx=ctx)
    try:
        trainer.run(resume=args.resume)
    except CheckpointError as error:
        raise UsageError(f"--resume: {error}") from None
    return trainer


def _check_instructions(source: str) -> None:
    """``--instructions`` must be a training style or a valid template file (ValueError, one line)."""
    from sb3_worldvln.envs.instructions import InstructionGrammar, check_training_source
    from sb3_worldvln.sft.demos import INSTRUCTION_STYLES

    check_training_source(source, "--instructions")
    if source not in INSTRUCTION_STYLES:
        InstructionGrammar(source)
