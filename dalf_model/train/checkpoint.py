"""Training checkpoints: the weights, plus what a resumed run needs to go on exactly.

A checkpoint is one ``torch.save`` file of plain containers and tensors, so it loads with
``weights_only=True``; ``load_dalf(weights=path)`` takes it like the released weights
(``weights.TRAINING_CHECKPOINT_KEY`` tells them apart). It is written to a temporary file,
synced and renamed over the old one, so a crash or a kill while saving leaves the previous
checkpoint whole.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..atomic import write_atomically
from ..errors import WeightsError
from ..weights import TRAINING_CHECKPOINT_KEY, is_training_checkpoint, read_checkpoint

CHECKPOINT_FORMAT = 1


@dataclass
class TrainingState:
    """Everything a checkpoint holds besides the weights."""

    config: dict  # ``TrainingConfig`` as a dict
    step: int  # steps completed
    optimizer: dict | None = None  # the optimizer's state dict, for the stage it belongs to
    optimizer_stage: int | None = None
    history: list[dict] = field(default_factory=list)  # validation figures by step


def save_checkpoint(path: Path, model: torch.nn.Module, state: TrainingState) -> None:
    """Write the checkpoint atomically (temporary file, fsync, rename; the usual file mode)."""
    contents = {
        TRAINING_CHECKPOINT_KEY: CHECKPOINT_FORMAT,
        "model": {name: tensor.detach().cpu() for name, tensor in model.state_dict().items()},
        "config": state.config,
        "step": state.step,
        "optimizer": state.optimizer,
        "optimizer_stage": state.optimizer_stage,
        "history": state.history,
    }

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as out:
            torch.save(contents, out)

    write_atomically(path, write)


def load_checkpoint(path: Path) -> tuple[dict, TrainingState]:
    """The weights (a state dict) and the training state of a checkpoint ``save_checkpoint``
    wrote; WeightsError for any other file."""
    if not path.is_file():
        raise WeightsError(f"{path}: no checkpoint to resume")
    if not is_training_checkpoint(path):
        raise WeightsError(f"{path}: not a training checkpoint (only a file written by training can be resumed)")
    contents = read_checkpoint(path)
    if contents[TRAINING_CHECKPOINT_KEY] != CHECKPOINT_FORMAT:
        raise WeightsError(f"{path}: training checkpoint format {contents[TRAINING_CHECKPOINT_KEY]}, this version reads {CHECKPOINT_FORMAT}")
    state = TrainingState(
        config=contents["config"],
        step=contents["step"],
        optimizer=contents["optimizer"],
        optimizer_stage=contents["optimizer_stage"],
        history=contents["history"],
    )
    return contents["model"], state
