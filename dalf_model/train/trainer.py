"""The training loop: stages, optimiser, checkpoints, resumption and the validation figure.

A run of ``steps`` steps trains stage 1 (the backbone), stage 2 (heat-map decoder, warper,
polar HardNet, fusion layer) or both, stage 1 for the first half of the steps (the released
"ts-fl" recipe). Modules a stage does not train are frozen: no gradient, and their
BatchNorms keep their running statistics. The difficulty of the pairs and the matching gate
follow the progress over all steps.

Every step's randomness (its pairs, the keypoint draws, dropout) is seeded by (seed, step),
and a checkpoint holds the optimiser's state, so a resumed run takes the steps the
interrupted one would have taken.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import statistics
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader

from ..errors import DALFError
from ..extractor import DALFExtractor
from ..network import DALF
from ..weights import load_state, resolve_weights
from .checkpoint import TrainingState, load_checkpoint, save_checkpoint
from .objective import CORRESPONDENCES, BatchLosses, batch_losses
from .pairs import PairBatch, SyntheticPairs
from .validation import MatchingFigures, evaluate, validation_pairs

logger = logging.getLogger(__name__)

STAGE_CHOICES = ("both", "1", "2")
INITS = ("released", "scratch")
LEARNING_RATES = {"released": 1e-5, "scratch": 1e-4}  # Adam; ours: fine-tuning moves gently
GRADIENT_CLIP = 10.0  # global norm; REINFORCE gradients can spike on an unlucky draw


class TrainingError(DALFError):
    """Training cannot start or cannot go on."""


@dataclass(frozen=True)
class TrainingConfig:
    """How a run trains; stored in its checkpoints, so a resumed run keeps it."""

    steps: int = 1000
    batch: int = 4  # pairs per step
    size: int = 256  # side of the square crops
    stages: str = "both"  # "1", "2", or "both" (stage 1 for the first half of the steps)
    init: str = "released"  # start from the released (or given) weights, or from scratch
    learning_rate: float | None = None  # None: LEARNING_RATES[init]
    freeze_batchnorm: bool | None = None  # keep BatchNorm statistics as loaded; None: when fine-tuning
    seed: int = 0
    correspondences: int = CORRESPONDENCES  # per pair, for the descriptor loss
    checkpoint_every: int = 100  # steps; 0: only at the end (and when stopped)
    validate_every: int = 100  # steps; 0: only before and after
    validation_pairs: int = 16

    def __post_init__(self) -> None:
        if self.stages not in STAGE_CHOICES:
            raise TrainingError(f"stages must be one of {', '.join(STAGE_CHOICES)}, got {self.stages!r}")
        if self.init not in INITS:
            raise TrainingError(f"init must be one of {', '.join(INITS)}, got {self.init!r}")
        if self.steps < 1 or self.batch < 1 or self.validation_pairs < 1 or self.correspondences < 2:
            raise TrainingError("steps, batch and validation pairs must be at least 1, correspondences at least 2")
        if self.size < 64:
            raise TrainingError(f"training crops must be at least 64 pixels, got {self.size}")
        if self.learning_rate is not None and not self.learning_rate > 0:
            raise TrainingError(f"the learning rate must be positive, got {self.learning_rate}")

    @property
    def lr(self) -> float:
        return self.learning_rate if self.learning_rate is not None else LEARNING_RATES[self.init]

    @property
    def frozen_batchnorm(self) -> bool:
        """Whether BatchNorms normalise with their loaded running statistics, which then
        stay as they are. By default when fine-tuning: updating the released statistics
        from a few hundred small batches costs more than the training gains (docs/training.md)."""
        return self.freeze_batchnorm if self.freeze_batchnorm is not None else self.init == "released"

    def stage_at(self, step: int) -> int:
        """The stage step ``step`` (0-based) trains."""
        if self.stages == "both":
            return 1 if step < self.steps // 2 else 2
        return int(self.stages)


@dataclass
class StepReport:
    """What one step did, for a progress display."""

    step: int  # 1-based: steps completed
    total: int
    stage: int
    losses: BatchLosses
    seconds: float


@dataclass
class TrainingResult:
    """How a run (or the part of it this call did) went."""

    checkpoint: Path
    steps_done: int  # over the whole run, resumed parts included
    total_steps: int
    stopped: bool  # stopped early on request; the checkpoint resumes it
    step_seconds: dict[int, list[float]] = field(default_factory=dict)  # by stage, this call's steps
    history: list[dict] = field(default_factory=list)  # validation figures by step

    def median_step_seconds(self, stage: int) -> float:
        """Median time of this call's steps of ``stage`` (NaN when it took none)."""
        times = self.step_seconds.get(stage)
        return statistics.median(times) if times else math.nan


def trainable_modules(model: DALF, stage: int) -> list[nn.Module]:
    """The modules a stage trains (architecture doc sec. 7)."""
    if stage == 1:
        return [model.net]
    return [model.net.decoder, model.tps_net, model.hardnet, model.fusion_layer]


def prepare_stage(model: DALF, stage: int, frozen_batchnorm: bool = False) -> list[nn.Parameter]:
    """Unfreeze the stage's modules and freeze the rest (also their BatchNorm statistics,
    and every BatchNorm's with ``frozen_batchnorm``); the parameters to optimise."""
    model.requires_grad_(False).eval()
    for module in trainable_modules(model, stage):
        module.requires_grad_(True).train()
    if frozen_batchnorm:
        for module in model.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.eval()
    return [p for p in model.parameters() if p.requires_grad]


def resolve_device(device: str) -> torch.device:
    """"auto" -> the GPU when there is one, else the CPU; "cuda" must exist."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise TrainingError("no CUDA device is available here; train on the CPU")
    if device != "cpu" and not device.startswith("cuda"):
        raise TrainingError(f"unknown device {device!r}; choose auto, cpu or cuda")
    return torch.device(device)


def step_seed(seed: int, step: int) -> int:
    """The seed of one step's keypoint draws and dropout."""
    return (seed * 1_000_003 + step) % (2**63)


class Trainer:
    """Trains a DALF network on synthetic pairs of a folder of photos, saving to ``out``.

    Build one with ``Trainer.start`` (a new run) or ``Trainer.resume`` (a saved one).

    Args:
        images: folder of photos (searched recursively) to make training pairs from.
        out: the checkpoint file, rewritten every ``config.checkpoint_every`` steps.
        config: the run's settings.
        model: the network, with the weights to train from.
        state: where the run stands (a new run: step 0).
        device: "auto", "cpu" or "cuda".
        validation_images: folder for the validation pairs (None: ``images``).
        workers: processes making pairs ahead of the training loop (0: in the loop).
    """

    def __init__(
        self,
        images: str | os.PathLike,
        out: str | os.PathLike,
        config: TrainingConfig,
        model: DALF,
        state: TrainingState,
        *,
        device: str = "auto",
        validation_images: str | os.PathLike | None = None,
        workers: int = 0,
    ) -> None:
        self.out, self.config, self.state, self.workers = Path(out), config, state, workers
        self.device = resolve_device(device)
        self._check_writable()
        self.pairs = SyntheticPairs(images, config.steps, (config.size, config.size), config.batch, config.seed)
        self.validation = validation_pairs(validation_images or images, config.validation_pairs, (config.size, config.size))
        self.model = model.to(self.device)
        if self.device.type == "cpu":  # oneDNN's convolutions, backward too, are 13% faster so here
            for dense_part in (self.model.net, self.model.tps_net.fcn):
                dense_part.to(memory_format=torch.channels_last)
        self._optimizer: torch.optim.Optimizer | None = None
        self._stage: int | None = None

    @classmethod
    def start(
        cls,
        images: str | os.PathLike,
        out: str | os.PathLike,
        config: TrainingConfig = TrainingConfig(),
        *,
        weights: str | os.PathLike | None = None,
        **options,
    ) -> Trainer:
        """A new run; ``weights`` are what ``config.init == "released"`` starts from (None:
        the released ones, found as ``load_dalf`` finds them). ``options``: see the class."""
        with torch.random.fork_rng(devices=[]):  # a scratch network's initial weights follow the seed
            torch.manual_seed(config.seed)
            model = DALF()
        if config.init == "released":
            load_state(model, resolve_weights(weights))
        return cls(images, out, config, model, TrainingState(config=asdict(config), step=0), **options)

    @classmethod
    def resume(cls, images: str | os.PathLike, out: str | os.PathLike, **options) -> Trainer:
        """Continue the run saved in ``out`` with the settings it started with."""
        weights, state = load_checkpoint(Path(out))
        model = DALF()
        model.load_state_dict(weights)
        return cls(images, out, TrainingConfig(**state.config), model, state, **options)

    def _check_writable(self) -> None:
        """Fail now, not at the first checkpoint a hundred steps in, if ``out`` cannot be written."""
        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise TrainingError(f"{self.out}: cannot create its folder ({err.strerror or err})") from None
        if self.out.is_dir() or not os.access(self.out.parent, os.W_OK):
            raise TrainingError(f"{self.out}: cannot write a checkpoint there")

    @property
    def done(self) -> bool:
        return self.state.step >= self.config.steps

    def validate(self) -> MatchingFigures:
        """MS and MMA@3px of the current weights on the fixed validation pairs."""
        extractor = DALFExtractor(copy.deepcopy(self.model), device=self.device)
        return evaluate(extractor.extract, self.validation)

    def run(
        self,
        on_step: Callable[[StepReport], None] | None = None,
        on_validation: Callable[[int, MatchingFigures], None] | None = None,
        should_stop: Callable[[], bool] = lambda: False,
    ) -> TrainingResult:
        """Train until the last step or until ``should_stop()`` turns true between steps;
        either way the checkpoint is saved at the last completed step."""
        config, seconds = self.config, {}
        if not self.state.history and not self.done:
            self._record_validation(on_validation)  # the starting point, to compare against
        stopped = False
        for batch in self._batches():
            step = self.state.step
            stage = config.stage_at(step)
            started = time.perf_counter()
            losses = self._train_step(batch, step, stage)
            elapsed = time.perf_counter() - started
            seconds.setdefault(stage, []).append(elapsed)
            self.state.step = step + 1
            if on_step is not None:
                on_step(StepReport(step + 1, config.steps, stage, losses, elapsed))
            if self.done:
                break
            if config.validate_every and self.state.step % config.validate_every == 0:
                self._record_validation(on_validation)
            if config.checkpoint_every and self.state.step % config.checkpoint_every == 0:
                self.save()
            if should_stop():
                stopped = True
                break
        if self.done and (not self.state.history or self.state.history[-1]["step"] != self.state.step):
            self._record_validation(on_validation)
        self.save()
        return TrainingResult(self.out, self.state.step, config.steps, stopped, seconds, list(self.state.history))

    def save(self) -> None:
        """Write the checkpoint at the current step."""
        if self._optimizer is not None:
            self.state.optimizer, self.state.optimizer_stage = self._optimizer.state_dict(), self._stage
        save_checkpoint(self.out, self.model, self.state)

    def _batches(self) -> Iterator[PairBatch]:
        self.pairs.start_step = self.state.step
        if self.workers:
            yield from DataLoader(self.pairs, batch_size=None, num_workers=self.workers, pin_memory=self.device.type == "cuda")
        else:
            yield from self.pairs

    def _train_step(self, batch: PairBatch, step: int, stage: int) -> BatchLosses:
        optimizer = self._optimizer_for(stage)
        batch = PairBatch(*(t.to(self.device, non_blocking=True) for t in batch))
        generator = torch.Generator(device=self.device).manual_seed(step_seed(self.config.seed, step))
        devices = [self.device.index or 0] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):  # dropout draws from the seeded global stream
            torch.manual_seed(step_seed(self.config.seed, step))
            losses = batch_losses(self.model, batch, stage, step / self.config.steps, generator, self.config.correspondences)
            if not torch.isfinite(losses.total):
                raise TrainingError(f"the loss is not finite at step {step + 1}; lower the learning rate "
                                    f"(the checkpoint keeps the last good step)")
            optimizer.zero_grad(set_to_none=True)
            losses.total.backward()
            nn.utils.clip_grad_norm_([p for group in optimizer.param_groups for p in group["params"]], GRADIENT_CLIP)
            optimizer.step()
        return losses

    def _optimizer_for(self, stage: int) -> torch.optim.Optimizer:
        """The stage's Adam optimiser: new at a stage change, restored from the checkpoint
        when the run resumes inside the stage it was saved in."""
        if self._stage == stage:
            return self._optimizer
        parameters = prepare_stage(self.model, stage, self.config.frozen_batchnorm)
        self._optimizer = torch.optim.Adam(parameters, lr=self.config.lr)
        if self.state.optimizer is not None and self.state.optimizer_stage == stage:
            self._optimizer.load_state_dict(self.state.optimizer)
        self._stage = stage
        return self._optimizer

    def _record_validation(self, on_validation: Callable[[int, MatchingFigures], None] | None) -> None:
        figures = self.validate()
        self.state.history.append({"step": self.state.step, **figures.as_dict()})
        if on_validation is not None:
            on_validation(self.state.step, figures)
