"""Language A/B: stage-1 arms that differ in how they read instructions, trained side by side on the
same budget, each scored on Fixed, Open-train and held-out phrasings of the UAVFlow test split.

    python benchmarks/language_ab.py --out runs/language_ab --minutes 16 \\
        --arms hashed:mixed glove:mixed hashed:mixed:lang glove:mixed:lang

An arm is ``tokenizer:instructions[:lang][:tune]``: the env's tokenizer (``hashed`` ids, ``glove``
vectors or ``minilm``, the frozen MiniLM encoder's token outputs), the demonstrations' phrasing
(``fixed`` or ``mixed`` = Fixed + train paraphrases; never the held-out ones), ``lang`` adds stage 1's
auxiliary language loss (weight 1) and ``tune`` fine-tunes the GloVe vectors at 0.1x the learning rate.
All arms run at once, one torch thread each, so they share the machine's load equally: compare them
within one invocation, and read the step counts beside the minutes (a busy machine trains fewer steps).
Arms with the same tokenizer and phrasing share one demonstration folder. Each arm's folder gets
``test.json`` / ``test.md`` (``sb3-worldvln eval``), and ``--out`` gets ``results.json`` and
``results.md`` (SR per arm and style, per class, main-phase steps and samples/s). Rerunning skips what
is done.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

STYLES = ("fixed", "open", "heldout")
CLASSES = ("approach", "retreat", "pass", "land", "turn", "move", "shift", "rotate", "surround", "ascend_descend")


def parse_arm(spec: str) -> dict:
    """``tokenizer:instructions[:lang][:tune]`` -> its settings; ValueError naming what is valid."""
    parts = spec.split(":")
    flags = set(parts[2:])
    if len(parts) < 2 or parts[0] not in ("hashed", "glove", "minilm") or parts[1] not in ("fixed", "mixed") \
            or not flags <= {"lang", "tune"} or ("tune" in flags and parts[0] != "glove"):
        raise ValueError(f"arm {spec!r} must be (hashed|glove|minilm):(fixed|mixed)[:lang][:tune], "
                         "tune with glove only")
    return {"name": spec.replace(":", "_"), "tokenizer": parts[0], "instructions": parts[1],
            "lang": "lang" in flags, "tune": "tune" in flags}


def _sft_command(arm: dict, args: argparse.Namespace) -> list[str]:
    demos = os.path.join(args.out, f"demos_{arm['tokenizer']}_{arm['instructions']}")
    command = [sys.executable, "-m", "sb3_worldvln.cli", "sft", "--out", os.path.join(args.out, arm["name"]),
               "--demos", demos, "--episodes", str(args.episodes), "--preset", args.preset,
               "--height", str(args.resolution), "--width", str(args.resolution), "--minutes", str(args.minutes),
               "--tokenizer", arm["tokenizer"], "--instructions", arm["instructions"], "--final-eval", "0",
               "--seed", str(args.seed)]
    if arm["lang"]:
        command += ["--language-weight", "1"]
    if arm["tune"]:
        command += ["--model", "text_finetune_scale=0.1"]
    return command


def _run_all(commands: list[list[str]], logs: list[str]) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    processes = []
    for command, log in zip(commands, logs):
        with open(log, "w") as out:
            processes.append(subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env))
    failed = [log for p, log in zip(processes, logs) if p.wait() != 0]
    if failed:
        raise SystemExit(f"language_ab: {len(failed)} run(s) failed; see {', '.join(failed)}")


def _collect_demos(arms: list[dict], args: argparse.Namespace) -> None:
    """One collection per (tokenizer, phrasing), before the arms start, so no two write one folder."""
    script = ("import sys; from sb3_worldvln.sft import collect_demonstrations as c; "
              "c('uavflow', sys.argv[1], int(sys.argv[2]), seed=int(sys.argv[3]), n_envs=32, instructions=sys.argv[4], "
              "height=int(sys.argv[5]), width=int(sys.argv[5]), tokenizer=sys.argv[6], progress=False)")
    pairs = sorted({(a["tokenizer"], a["instructions"]) for a in arms})
    commands = [[sys.executable, "-c", script, os.path.join(args.out, f"demos_{t}_{i}"), str(args.episodes),
                 str(args.seed), i, str(args.resolution), t] for t, i in pairs]
    _run_all(commands, [os.path.join(args.out, f"demos_{t}_{i}.log") for t, i in pairs])


def _summary(arm: dict, args: argparse.Namespace) -> dict:
    folder = os.path.join(args.out, arm["name"])
    with open(os.path.join(folder, "test.json")) as f:
        report = json.load(f)
    with open(os.path.join(folder, "history.json")) as f:
        history = json.load(f)
    main = history.get("phases", {}).get("main", {})
    return {**arm, "main_steps": main.get("steps"), "main_samples_per_s": history.get("main_samples_per_s"),
            "sr": {s: report["rows"][s]["sr"] for s in STYLES},
            "classes": {s: {c: v["sr"] for c, v in report["rows"][s]["classes"].items()} for s in STYLES}}


def _markdown(rows: list[dict], args: argparse.Namespace) -> str:
    lines = [f"Stage 1 `{args.preset}`, {args.resolution}x{args.resolution}, {args.minutes:g} min per arm (all arms "
             f"side by side, one thread each), {args.episodes} demonstration episodes, seed {args.seed}; UAVFlow test "
             "split (273 episodes), SR %.", "",
             "| arm | main steps | samples/s | Fixed | Open-train | held-out | held-out / Fixed |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        sr = r["sr"]
        ratio = sr["heldout"] / sr["fixed"] if sr["fixed"] else float("nan")
        lines.append(f"| {r['name']} | {r['main_steps']} | {r['main_samples_per_s']:.0f} | {sr['fixed']:.1f} | "
                     f"{sr['open']:.1f} | {sr['heldout']:.1f} | {ratio:.2f} |")
    lines += ["", "Held-out SR per class:", "", "| arm | " + " | ".join(CLASSES) + " |",
              "|---|" + "---|" * len(CLASSES)]
    for r in rows:
        per_class = (f"{r['classes']['heldout'].get(c, 0):.0f}" for c in CLASSES)
        lines.append(f"| {r['name']} | " + " | ".join(per_class) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--arms", nargs="+", required=True, metavar="ARM")
    parser.add_argument("--minutes", type=float, default=16.0)
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--preset", default="tiny", choices=("tiny", "small", "base"))
    parser.add_argument("--resolution", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        arms = [parse_arm(spec) for spec in args.arms]
    except ValueError as err:
        parser.error(str(err))
    os.makedirs(args.out, exist_ok=True)
    _collect_demos(arms, args)
    todo = [a for a in arms if not os.path.exists(os.path.join(args.out, a["name"], "model.zip"))]
    _run_all([_sft_command(a, args) for a in todo], [os.path.join(args.out, f"{a['name']}.log") for a in todo])
    todo = [a for a in arms if not os.path.exists(os.path.join(args.out, a["name"], "test.json"))]
    _run_all([[sys.executable, "-m", "sb3_worldvln.cli", "eval", "--model",
               os.path.join(args.out, a["name"], "model.zip"), "--split", "test", "--instructions", *STYLES,
               "--json", os.path.join(args.out, a["name"], "test.json"),
               "--markdown", os.path.join(args.out, a["name"], "test.md"), "--no-progress"] for a in todo],
             [os.path.join(args.out, f"{a['name']}_eval.log") for a in todo])
    rows = [_summary(a, args) for a in arms]
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump({"config": vars(args), "arms": rows}, f, indent=2)
    text = _markdown(rows, args)
    with open(os.path.join(args.out, "results.md"), "w") as f:
        f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
