"""Weight averaging of snapshots of one run (``sb3-worldvln average``: :mod:`sb3_worldvln.commands.average`).

The uniform mean of the policy weights of several snapshots of one training run (stochastic weight
averaging after the fact, Izmailov et al. 2018). Stage 1's test SR swings by several points between
snapshots minutes apart; their average sits between them in weight space and scored at or above every
one of them on both UAVFlow val and test in the runs measured (docs/training.md, "Averaging the snapshots").

Only snapshots that share a basin average to a working model: two runs of the same config from the
same seed that differ in one loss weight averaged to 13% SR. So this is for one run's snapshots
(``model_<M>min.zip`` and ``model.zip`` of ``sb3-worldvln sft --snapshot-minutes``), not a model soup.
:class:`WeightAverage` is the same mean kept online, during the run (``sft --average-from-minutes``).
"""

from __future__ import annotations

import torch

from sb3_worldvln.checkpoints import load_model


def average_state_dicts(states: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Uniform mean of floating-point tensors (accumulated in float64); other tensors (integer
    counters, code ids) are taken from the last state, the newest snapshot by convention.

    :raises ValueError: for fewer than two states, or states whose keys or shapes differ (naming the
        first differing entry): they are not snapshots of one architecture.
    """
    if len(states) < 2:
        raise ValueError(f"need at least 2 snapshots to average, got {len(states)}")
    reference = states[-1]
    for index, state in enumerate(states[:-1]):
        if state.keys() != reference.keys():
            differing = sorted(state.keys() ^ reference.keys())
            raise ValueError(f"snapshot {index} has different parameters than the last one "
                             f"(first differing: {differing[0]!r}); not snapshots of one architecture")
        for name, value in state.items():
            if value.shape != reference[name].shape:
                raise ValueError(f"snapshot {index}: {name!r} has shape {tuple(value.shape)}, the last "
                                 f"snapshot {tuple(reference[name].shape)}; not snapshots of one architecture")
    running = WeightAverage()
    for state in states:
        running.add(state)
    return running.mean(reference)


class WeightAverage:
    """Uniform running mean of state dicts of one architecture (stage 1's online weight average).

    Floating-point tensors are summed in float64, so a mean over thousands of samples loses nothing
    to float32 rounding; other tensors (integer counters, code ids) are not averaged and come from the
    state :meth:`mean` is given. It does not check keys or shapes: :func:`average_state_dicts` does, for
    zips from disk; the trainer adds states of its own policy.
    """

    def __init__(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.count = 0

    def add(self, state: dict[str, torch.Tensor]) -> None:
        """Add one state (its tensors are read, not kept)."""
        for name, value in state.items():
            if value.is_floating_point():
                value = value.detach().to(torch.float64)
                if name in self.sums:
                    self.sums[name] += value
                else:
                    self.sums[name] = value.clone()
        self.count += 1

    def mean(self, like: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The mean as a state dict with the keys and dtypes of ``like``, whose non-floating tensors
        it copies.

        :raises ValueError: before the first :meth:`add`.
        """
        if not self.count:
            raise ValueError("the weight average holds no state yet")
        return {name: (self.sums[name] / self.count).to(value.dtype) if value.is_floating_point()
                else value.clone() for name, value in like.items()}

    def state_dict(self) -> dict:
        """For checkpoints: ``{"sums", "count"}``."""
        return {"sums": self.sums, "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.sums, self.count = dict(state["sums"]), int(state["count"])


def average_models(paths: list[str], device: str = "cpu"):
    """Load the SB3 zips at ``paths`` and return the last one with its policy weights replaced by the
    mean of all of them (its optimizer state and hyperparameters are the last snapshot's).

    :raises ValueError: for fewer than two paths, or models of different algorithms or policies.
    """
    if len(paths) < 2:
        raise ValueError(f"need at least 2 snapshots to average, got {len(paths)}: {paths}")
    models = [load_model(path, device=device) for path in paths]
    last = models[-1]
    for path, model in zip(paths, models):
        if type(model) is not type(last) or type(model.policy) is not type(last.policy):
            raise ValueError(f"{path!r} is a {type(model).__name__} with {type(model.policy).__name__}, "
                             f"{paths[-1]!r} a {type(last).__name__} with {type(last.policy).__name__}")
    last.policy.load_state_dict(average_state_dicts([model.policy.state_dict() for model in models]))
    return last

