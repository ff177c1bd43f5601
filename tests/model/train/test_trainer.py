"""The training loop (issue #12): stages freeze what they should, short stage-1 and stage-2
runs reduce the loss, checkpoints load with ``load_dalf`` and extract, a stopped run resumes
to the very weights of an uninterrupted one, and a failed save keeps the last checkpoint.
Tiny crops; each run takes seconds on a CPU."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dalf_model import DALF, WeightsError, load_dalf
from dalf_model.train import checkpoint as checkpoint_module
from dalf_model.train.checkpoint import load_checkpoint
from dalf_model.train.objective import batch_losses, describe
from dalf_model.train.pairs import SyntheticPairs
from dalf_model.train.trainer import Trainer, TrainingConfig, TrainingError, prepare_stage, resolve_device
from dalf_model.weights import file_sha256, resolve_weights

TINY = dict(batch=2, size=64, validation_pairs=1, validate_every=0, checkpoint_every=0)
# a run validates before and after, on the network: a test of one asks for ``tuning_file``
# (or ``weights_path``), so that the validation reads the session's tuning, not measures it


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> Path:
    """Two real photographs (scikit-learn's), downscaled: training needs no labels."""
    from sklearn.datasets import load_sample_image

    folder = tmp_path_factory.mktemp("photos")
    for name in ("china.jpg", "flower.jpg"):
        small = cv2.resize(load_sample_image(name), (160, 107), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / name.replace(".jpg", ".png")), small[:, :, ::-1])
    return folder


def held_out_loss(model: DALF, photos: Path, stage: int, size: int) -> tuple[float, float]:
    """(total, descriptor) loss on fixed pairs of moderate difficulty that the run never saw,
    with fixed keypoint draws and BatchNorm on its running statistics."""
    batch = SyntheticPairs(photos, total_steps=1, size=(size, size), batch_size=8, seed=99, start_difficulty=0.5).batch(0)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        prepare_stage(model, stage, frozen_batchnorm=True)
        losses = batch_losses(model, batch, stage, 0.5, torch.Generator().manual_seed(0))
    return float(losses.total.detach()), losses.descriptor


def test_stages_train_what_the_recipe_says():
    model = DALF()
    prepare_stage(model, 1)
    trained = {name.split(".")[0] for name, p in model.named_parameters() if p.requires_grad}
    assert trained == {"net"}
    prepare_stage(model, 2)
    trained = {name for name, p in model.named_parameters() if p.requires_grad}
    assert trained and all(not n.startswith(("net.encoder", "net.features")) for n in trained)
    assert {n.split(".")[0] for n in trained} == {"net", "tps_net", "hardnet", "fusion_layer"}
    assert not model.net.encoder.training and not model.net.features.training  # frozen statistics
    assert model.hardnet.training and model.net.decoder.training


def test_stage_one_computes_only_the_backbone_descriptor(photos):
    model = DALF().train()
    batch = SyntheticPairs(photos, total_steps=1, size=(64, 64), batch_size=1).batch(0)
    images = torch.cat([batch.a, batch.b])
    dense = model.dense(images)
    keypoints = [torch.tensor([[20.0, 20.0], [30.0, 40.0]]), torch.tensor([[21.5, 19.25], [33.0, 41.0]])]
    first = describe(model, images, dense, keypoints, stage=1)
    assert first.invariant is None and first.fused is None and first.distinct.shape == (4, 64)
    second = describe(model, images, dense, keypoints, stage=2)
    assert second.fused.shape == (4, 128) and torch.allclose(second.fused.norm(dim=1), torch.ones(4))
    assert [len(d.distinct) for d in second.split([2, 2])] == [2, 2]


@pytest.mark.parametrize("stage, init, steps, size, rate", [
    ("1", "scratch", 30, 64, 1e-3),  # the backbone learns from nothing
    ("2", "released", 15, 96, 1e-4),  # stage 2 follows a trained backbone, as in the recipe
])
def test_a_short_run_of_each_stage_reduces_the_loss(photos, tmp_path, weights_path, stage, init, steps, size, rate):
    config = TrainingConfig(steps=steps, stages=stage, init=init, learning_rate=rate, **{**TINY, "size": size})
    trainer = Trainer.start(photos, tmp_path / "run.pth", config, weights=weights_path, device="cpu")
    before = held_out_loss(trainer.model, photos, int(stage), size)
    result = trainer.run()
    after = held_out_loss(trainer.model, photos, int(stage), size)
    assert result.steps_done == steps and not result.stopped and len(result.step_seconds[int(stage)]) == steps
    assert after[1] < 0.9 * before[1], (before, after)  # the descriptor term
    assert after[0] < before[0], (before, after)  # and the whole loss


def test_checkpoint_loads_with_load_dalf_and_extracts(photos, tmp_path, weights_path, photo):
    out = tmp_path / "tuned.pth"
    trainer = Trainer.start(photos, out, TrainingConfig(steps=2, **TINY), weights=weights_path, device="cpu")
    result = trainer.run()
    assert [h["step"] for h in result.history] == [0, 2]  # the figure before and after
    assert resolve_weights(out) == out  # no sha256 refusal: a training checkpoint carries its own state
    extractor = load_dalf(out)
    features = extractor.extract(photo, top_k=200)
    assert len(features) == 200 and features.descriptors.shape == (200, 128)
    assert extractor.weights_sha256 == file_sha256(out) != file_sha256(weights_path)
    released = load_dalf(weights_path).network.state_dict()
    tuned = extractor.network.state_dict()
    assert any(not torch.equal(released[k], tuned[k]) for k in released)  # training changed the weights


def test_a_stopped_run_resumes_to_the_weights_of_an_uninterrupted_one(photos, tmp_path, tuning_file):
    """Stopped inside stage 2, a step after it began: the resumed step needs that stage's
    optimiser state, as well as the weights and the step's seeds."""
    config = TrainingConfig(steps=4, init="scratch", learning_rate=1e-3, **TINY)  # stage 1 for 2 steps, then 2
    straight = Trainer.start(photos, tmp_path / "straight.pth", config, device="cpu")
    straight.run()
    stopped = Trainer.start(photos, tmp_path / "stopped.pth", config, device="cpu")
    steps = []
    result = stopped.run(on_step=lambda report: steps.append(report.step), should_stop=lambda: len(steps) == 3)
    assert result.stopped and result.steps_done == 3 and load_checkpoint(tmp_path / "stopped.pth")[1].step == 3
    resumed = Trainer.resume(photos, tmp_path / "stopped.pth", device="cpu")
    assert resumed.run().steps_done == 4
    final_straight, _ = load_checkpoint(tmp_path / "straight.pth")
    final_resumed, state = load_checkpoint(tmp_path / "stopped.pth")
    assert state.step == 4 and state.optimizer_stage == 2
    for name, tensor in final_straight.items():
        assert torch.allclose(tensor.float(), final_resumed[name].float(), atol=1e-6), name


def test_a_failed_save_keeps_the_previous_checkpoint(photos, tmp_path, monkeypatch, tuning_file):
    out = tmp_path / "run.pth"
    trainer = Trainer.start(photos, out, TrainingConfig(steps=3, init="scratch", **{**TINY, "checkpoint_every": 1}), device="cpu")
    saves = []
    real_save = torch.save

    def failing_save(obj, handle):  # the third save dies half-way, as on a full disk
        saves.append(1)
        if len(saves) == 3:
            handle.write(b"partial")
            raise OSError(28, "No space left on device")
        real_save(obj, handle)

    monkeypatch.setattr(checkpoint_module.torch, "save", failing_save)
    with pytest.raises(OSError):
        trainer.run()
    assert load_checkpoint(out)[1].step == 2  # the last good one, whole
    assert [p.name for p in tmp_path.iterdir()] == ["run.pth"]  # no temporary file left
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # readable as any file the user writes


def test_clear_errors(photos, tmp_path, weights_path):
    with pytest.raises(TrainingError, match="stages must be one of"):
        TrainingConfig(stages="3")
    with pytest.raises(TrainingError, match="at least 64 pixels"):
        TrainingConfig(size=32)
    if not torch.cuda.is_available():
        with pytest.raises(TrainingError, match="no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(WeightsError, match="no checkpoint to resume"):
        Trainer.resume(photos, tmp_path / "absent.pth")
    with pytest.raises(WeightsError, match="not a training checkpoint"):
        load_checkpoint(weights_path)
    with pytest.raises(TrainingError, match="cannot write a checkpoint there"):
        Trainer.start(photos, tmp_path, TrainingConfig(init="scratch", **TINY), device="cpu")  # a folder, not a file


def test_fine_tuning_keeps_the_released_detector_working(photos, tmp_path, weights_path):
    """A few steps at the fine-tuning rate leave the heat map in the range the inference
    threshold expects: the tuned network still detects keypoints everywhere."""
    out = tmp_path / "tuned.pth"
    Trainer.start(photos, out, TrainingConfig(steps=4, **TINY), weights=weights_path, device="cpu").run()
    image = np.asarray(cv2.imread(str(photos / "china.png")))[:, :, ::-1]
    assert len(load_dalf(out).extract(image)) > 0.8 * len(load_dalf(weights_path).extract(image))


def test_pair_workers_feed_the_same_steps(photos, tmp_path, tuning_file):
    """Pairs made in worker processes are those of the same steps made in the loop, so the
    weights come out the same."""
    config = TrainingConfig(steps=3, stages="1", init="scratch", learning_rate=1e-3, **TINY)
    for workers in (0, 2):
        Trainer.start(photos, tmp_path / f"w{workers}.pth", config, device="cpu", workers=workers).run()
    in_loop, from_workers = (load_checkpoint(tmp_path / f"w{n}.pth")[0] for n in (0, 2))
    assert all(torch.allclose(in_loop[name].float(), from_workers[name].float(), atol=1e-6) for name in in_loop)
