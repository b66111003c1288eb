"""Callbacks for GRPO runs."""

from __future__ import annotations

from stable_baselines3.common.callbacks import BaseCallback


class InitFromCheckpoint(BaseCallback):
    """Load a saved SB3 zip (stage-1 SFT, PPO or GRPO) into the model when training starts.

    Loaded with ``exact_match=False``, so a checkpoint without GRPO's reference policy sets the
    reference to the loaded policy too. The checkpoint's policy must have the same architecture
    (``policy_kwargs``) as the config's.

    :param path: the zip's path.
    """

    def __init__(self, path: str, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.path = path

    def _on_training_start(self) -> None:
        self.model.set_parameters(self.path, exact_match=False, device=self.model.device)
        if self.verbose:
            print(f"Initialised {type(self.model).__name__} from {self.path}")

    def _on_step(self) -> bool:
        return True
