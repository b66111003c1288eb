"""Group-relative advantages of segment rewards.

The paper writes the reward of segment j as ``gamma^(j-1) r_j`` and then normalises per segment over
the group, ``A_j = (r_j - mu_j) / (sigma_j + eps)``. Both ``mu_j`` and ``sigma_j`` scale with the same
``gamma^(j-1)``, so the decay cancels exactly (up to eps) and does nothing. Here the decay is applied
to the *normalised* advantages: ``A_j = gamma^j (r_j - mu_j) / (sigma_j + eps)`` with j counted from 0
(the paper's j - 1), so later segments weigh less, as the paper intends.

Members of a group end at different segments. Segments after a member's end are masked (advantage 0,
no loss). For the per-segment statistics an ended member keeps its final reward: it stopped (or
timed out) there and its outcome stays what it was, so a member still flying at segment j is compared
with where its peers ended rather than with fewer peers (with no peers, a long member's late segments
would get no signal at all). Every statistic is therefore over all G members.

Modes (``mode``):

* ``"segment"`` (paper, default): mean and std per segment index over the G members.
* ``"group"``: mean and std over every executed segment of the group (no carry-over).
* ``"mean"``: per segment, ``r_j - mu_j`` (no std division).
* ``"loo"``: per segment, leave-one-out baseline ``r_j^(i) - mean_{k != i} r_j^(k)``.

The std is the sample std (ddof = 1), as in the common GRPO implementations. A statistic whose std
is below ``ZERO_STD`` (all members equal) yields advantage 0 and is counted as a zero-std cell.
"""

from __future__ import annotations

import numpy as np

ADVANTAGE_MODES = ("segment", "group", "mean", "loo")
ZERO_STD = 1e-8


def group_advantages(
    rewards: np.ndarray,
    valid: np.ndarray,
    mode: str = "segment",
    decay: float = 0.9,
    eps: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray]:
    """Advantages of every segment of a batch of groups.

    :param rewards: (..., G, J) segment rewards; entries where ``valid`` is False are ignored.
    :param valid: (..., G, J) bool; each member's executed segments, a prefix of length >= 1.
    :param mode: one of ``ADVANTAGE_MODES``.
    :param decay: gamma, the weight ``gamma^j`` of segment j (0-based) applied after normalisation,
        in (0, 1].
    :param eps: added to the std before dividing, > 0.
    :return: ``(advantages, zero_std)``: advantages (..., G, J) float64, 0 where not valid; zero_std a
        bool array over the statistics cells, (..., J) for the per-segment modes (only cells with at
        least one executed segment) or (...,) for ``"group"``, flattened to 1-D.
    """
    if mode not in ADVANTAGE_MODES:
        raise ValueError(f"mode={mode!r} is not valid; choose one of {ADVANTAGE_MODES}")
    if not (0.0 < decay <= 1.0):
        raise ValueError(f"decay={decay!r} is out of range; valid: 0 < decay <= 1")
    if not eps > 0:
        raise ValueError(f"eps={eps!r} must be > 0")
    rewards = np.asarray(rewards, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if rewards.shape != valid.shape or rewards.ndim < 2:
        raise ValueError(f"rewards {rewards.shape} and valid {valid.shape} must both be (..., G, J)")
    group_size = rewards.shape[-2]
    if group_size < 2:
        raise ValueError(f"group size {group_size} is too small; a group needs at least 2 members")
    if mode == "group":
        advantages, zero_std = _over_group(rewards, valid, eps)
    else:
        advantages, zero_std = _per_segment(rewards, valid, mode, eps)
    weights = decay ** np.arange(rewards.shape[-1], dtype=np.float64)
    return np.where(valid, advantages * weights, 0.0), zero_std


def _per_segment(
    rewards: np.ndarray, valid: np.ndarray, mode: str, eps: float
) -> tuple[np.ndarray, np.ndarray]:
    lengths = valid.sum(axis=-1)
    if (lengths < 1).any():
        raise ValueError("every group member must have executed at least one segment")
    final = np.take_along_axis(rewards, (lengths - 1)[..., None], axis=-1)
    filled = np.where(valid, rewards, final)
    group_size = rewards.shape[-2]
    mean = filled.mean(axis=-2, keepdims=True)
    std = filled.std(axis=-2, ddof=1, keepdims=True)
    flat = std < ZERO_STD
    if mode == "segment":
        advantages = (filled - mean) / (std + eps)
    elif mode == "mean":
        advantages = filled - mean
    else:
        advantages = (filled - mean) * group_size / (group_size - 1)
    advantages = np.where(flat, 0.0, advantages)
    exists = valid.any(axis=-2)
    return advantages, flat[..., 0, :][exists]


def _over_group(rewards: np.ndarray, valid: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    count = valid.sum(axis=(-2, -1), keepdims=True)
    if (count < 2).any():
        raise ValueError("every group needs at least two executed segments")
    masked = np.where(valid, rewards, 0.0)
    mean = masked.sum(axis=(-2, -1), keepdims=True) / count
    var = np.where(valid, (rewards - mean) ** 2, 0.0).sum(axis=(-2, -1), keepdims=True) / (count - 1)
    std = np.sqrt(var)
    flat = std < ZERO_STD
    advantages = np.where(flat, 0.0, (rewards - mean) / (std + eps))
    return advantages, flat.reshape(-1)
