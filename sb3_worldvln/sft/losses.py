"""The main phase's losses as a function of (model, batch): :class:`MainObjective` and its
:class:`MainBatch`.

The objective is an ``nn.Module`` whose ``forward`` computes every loss; it holds the policy's modules
and the auxiliary heads, no state of its own. Data-parallel runs wrap nothing: the trainer averages the
gradients after ``backward`` (:func:`~sb3_worldvln.distributed.all_reduce_gradients`). It reads the
batch through :meth:`~sb3_worldvln.features.WorldVLNExtractor.world_model_inputs`, the code path of the
policy's own forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from sb3_worldvln.model.world_model import token_loss
from sb3_worldvln.sft.config import SFTConfig
from sb3_worldvln.sft.language import LanguageHead


@dataclass
class MainBatch:
    """One main-phase batch of B samples.

    :param tokens: per scale (B, T_lat, rows, cols) int64 token ids: the observation's clips, then the
        next segment's clip (a :class:`~sb3_worldvln.sft.data.TokenCache` batch).
    :param instruction: (B, L) int64 instruction ids.
    :param expert_action: (B, K, A) float32 oracle actions of the next segment, normalised.
    :param state: (B, S) float32, or None when the model reads no state.
    :param frames: (B, 1 + n * r, H, W, 3) uint8 observation frames, with a frame stem only (else None).
    :param scored: (B, n_clips - 1) bool, the predicted clips L_wm scores (None: all).
    :param goals: (B, GOAL_VALUES) float32 goal targets, with a goal head only.
    :param language: the instruction-step labels of :meth:`LanguageHead.loss`, with a language head only.
    """

    tokens: list[torch.Tensor]
    instruction: torch.Tensor
    expert_action: torch.Tensor
    state: torch.Tensor | None = None
    frames: torch.Tensor | None = None
    scored: torch.Tensor | None = None
    goals: torch.Tensor | None = None
    language: tuple[torch.Tensor, ...] | None = None


class MainObjective(nn.Module):
    """L_wm + L_act (and the optional goal and language losses) of a batch; ``forward`` returns them
    by name, ``"loss"`` their weighted sum.

    :param policy: the :class:`~sb3_worldvln.policy.WorldVLNPolicy` trained (its extractor and action
        decoder become this module's children; the frozen tokenizer stays frozen).
    :param config: the loss weights and ``decoder_latents`` / ``predicted_grad``.
    :param goal_head: (B, wm_width) world state -> goal, or None (goal loss off).
    :param language_head: or None (language loss off).
    """

    def __init__(self, policy: nn.Module, config: SFTConfig, goal_head: nn.Module | None = None,
                 language_head: LanguageHead | None = None) -> None:
        super().__init__()
        self.extractor, self.decoder = policy.extractor, policy.action_decoder
        self.goal_head, self.language_head = goal_head, language_head
        self.config = config

    def forward(self, batch: MainBatch) -> dict[str, torch.Tensor]:
        cfg, world_model, decoder = self.config, self.extractor.world_model, self.decoder
        inputs = self.extractor.world_model_inputs(batch.instruction, batch.state, batch.frames, batch.tokens)
        *observed, target = inputs.latents  # the ground-truth quantised latents of the clips
        last = observed[-1][:, -1:]
        quantizer = self.extractor.tokenizer.quantizer
        direct = self.extractor.config.direct_mapping
        act_terms = []
        if direct:
            out = {"wm": torch.zeros((), device=batch.instruction.device)}
        else:
            # One pass gives L_wm and the world state the decoder reads beside the ground-truth latent.
            forced = world_model.teacher_forced(inputs.text, inputs.text_mask, inputs.state, inputs.tokens,
                                                quantizer, inputs.end_frames)
            out = {"wm": token_loss(forced.logits, inputs.tokens, batch.scored)}
            if cfg.decoder_latents in ("gt", "both"):
                out["act_gt"] = decoder.action_loss(decoder(last, target, forced.world_state), batch.expert_action)
                act_terms.append(out["act_gt"])
        if cfg.decoder_latents in ("predicted", "both") or direct:
            with torch.set_grad_enabled(cfg.predicted_grad or direct):
                if direct:
                    context = world_model.context(inputs.text, inputs.text_mask, inputs.state, observed,
                                                  inputs.end_frames)
                    pred = world_model.hold_clip(context, last)
                else:  # what the policy decodes at inference, from the context cache of the same pass
                    pred = world_model.predict_clip(forced.context, quantizer, "expected")
            out["act_pred"] = decoder.action_loss(decoder(last, pred.latent, pred.world_state), batch.expert_action)
            act_terms.append(out["act_pred"])
        out["act"] = sum(act_terms) / len(act_terms)
        out["loss"] = cfg.wm_weight * out["wm"] + cfg.act_weight * out["act"]
        if self.goal_head is not None:  # from the world state the decoder reads at inference
            world_state = pred.world_state if "act_pred" in out else forced.world_state
            out["goal"] = F.smooth_l1_loss(self.goal_head(world_state), batch.goals)
            out["loss"] = out["loss"] + cfg.goal_weight * out["goal"]
        if self.language_head is not None:
            out["language"] = self.language_head.loss(inputs.text, inputs.text_mask, *batch.language)
            out["loss"] = out["loss"] + cfg.language_weight * out["language"]
        return out
