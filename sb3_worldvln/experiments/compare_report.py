"""The report of ``sb3-worldvln compare``: results in, text and picture out.

Pure functions of the per-run results (:meth:`sb3_worldvln.experiments.compare.Comparison.run_method` writes
one dict per method and seed: ``method``, ``seed``, ``sr``, ``ne``, ``ndtw``, ``wall_s``,
``env_segments``, ``stage1_main_steps``, ``curve``, ``classes``) and of the report dict ``results.json``
holds; the method labels come from the caller (:data:`sb3_worldvln.experiments.compare.LABELS`), so this
module knows no method but the pairs its claims name.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from typing import Any

import numpy as np

# The paper's claims: (text, method, method it should beat).
CLAIMS = (("WAM beats direct mapping (SFT + GRPO)", "sft_grpo", "direct_grpo"),
          ("WAM beats direct mapping (SFT)", "sft", "direct_sft"),
          ("autoregressive beats full-sequence (SFT + GRPO)", "sft_grpo", "fullseq_grpo"),
          ("GRPO adds over SFT", "sft_grpo", "sft"))


def summarise(results: list[dict]) -> dict:
    """Per method: mean and standard deviation over seeds of SR, NE, nDTW and wall time, the mean of its
    stage-1 main steps (0 without stage 1; results written before it was recorded count 0), per-class
    SR, and SR per seed (what :func:`claims` pairs)."""
    summary = {}
    for method, runs in _by_method(results).items():
        entry: dict[str, Any] = {"seeds": len(runs), "env_segments": runs[0]["env_segments"],
                                 "sr_by_seed": {int(r["seed"]): float(r["sr"]) for r in runs},
                                 "stage1_main_steps": round(float(np.mean([r.get("stage1_main_steps", 0)
                                                                           for r in runs])))}
        for key in ("sr", "ne", "ndtw", "wall_s"):
            values = np.array([r[key] for r in runs], float)
            entry[key] = float(values.mean())
            entry[f"{key}_std"] = float(values.std())
        classes = sorted({c for r in runs for c in r["classes"]})
        entry["classes"] = {c: float(np.mean([r["classes"][c]["sr"] for r in runs if c in r["classes"]]))
                            for c in classes}
        summary[method] = entry
    return summary


def format_report(report: dict, labels: Mapping[str, str]) -> str:
    """Markdown tables: per method mean +- std over seeds, per-class SR, and the baselines.

    :param report: what ``results.json`` holds (``config``, ``demo_segments``, ``budget_segments``,
        ``summary``, ``baselines``).
    :param labels: the row name of every method in ``report["config"]["methods"]``.
    """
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
        "| method | SR % | NE m | nDTW | env segments | stage-1 main steps | wall time s |",
        "|---|---|---|---|---|---|---|",
    ]
    methods = [m for m in config["methods"] if m in summary]
    for method in methods:
        s = summary[method]
        lines.append(f"| {labels[method]} | {s['sr']:.1f} +- {s['sr_std']:.1f} | {s['ne']:.2f} +- {s['ne_std']:.2f} "
                     f"| {s['ndtw']:.3f} | {s['env_segments']} | {s['stage1_main_steps'] or '-'} | {s['wall_s']:.0f} |")
    for b in report["baselines"]:
        lines.append(f"| {b['policy']} (baseline) | {b['sr']:.1f} | {b['ne']:.2f} | {b['ndtw']:.3f} | - | - | - |")
    classes = sorted({c for s in summary.values() for c in s["classes"]})
    lines += ["", "SR % per class (mean over seeds):", "",
              "| method | " + " | ".join(classes) + " |", "|---" * (len(classes) + 1) + "|"]
    for method in methods:
        cells = [f"{summary[method]['classes'].get(c, float('nan')):.0f}" for c in classes]
        lines.append(f"| {labels[method]} | " + " | ".join(cells) + " |")
    lines += ["", *claims(summary), ""]
    return "\n".join(lines)


def claims(summary: dict) -> list[str]:
    """The paper's three claims (:data:`CLAIMS`), judged on this run from the SR gaps paired by seed.

    The methods of one seed share its demonstrations and, for GRPO against SFT, the stage-1 model
    itself, while stage 1 alone varies by tens of points between seeds: unpaired spreads would hide
    any gain. A claim is confirmed when the gap has the claimed sign in every seed and its mean exceeds
    its standard deviation over seeds, not confirmed when the same holds the other way, mixed
    otherwise; with fewer than two common seeds it is not judged.
    """
    lines = ["Paper claims on this benchmark (SR gap paired by seed):", ""]
    for text, a, b in CLAIMS:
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


def curves_png(results: list[dict], labels: Mapping[str, str]) -> bytes:
    """PNG bytes of validation SR against environment segments, mean over seeds per method.

    A method whose curve is one point (no RL stage: its model is the stage-1 model) is drawn as a star.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for method, runs in _by_method(results).items():
        curves = [r["curve"] for r in runs]
        n = min(len(c) for c in curves)
        steps = np.mean([[p[0] for p in c[:n]] for c in curves], 0)
        sr = np.mean([[p[1] for p in c[:n]] for c in curves], 0)
        point = n == 1
        ax.plot(steps, sr, marker="*" if point else "o", markersize=12 if point else 5, label=labels[method])
    ax.set_xlabel("environment segments")
    ax.set_ylabel("validation SR %")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    plt.close(fig)
    return buffer.getvalue()


def _by_method(results: list[dict]) -> dict[str, list[dict]]:
    """The runs of each method, in the order methods first appear."""
    by_method: dict[str, list[dict]] = {}
    for r in results:
        by_method.setdefault(r["method"], []).append(r)
    return by_method
