"""The validation figure of training: matching score (MS) and mean matching accuracy (MMA)
at 3 px on a fixed set of synthetic pairs, the two numbers the DALF paper reports, so that a
user sees whether training helps.

For a pair (A, B) and the features an extractor finds in each, the matches are the mutual
nearest neighbours by descriptor; a match is correct when A's keypoint, moved by the
ground-truth flow, lies within ``threshold`` pixels of its B keypoint. Per pair, MMA is the
correct share of the matches and MS the correct matches over A's keypoints that land inside
B (the ones that could be matched at all); both are averaged over the pairs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from dalf_model import Features

from .losses import warp_keypoints
from .pairs import Pair, SyntheticPairs, TrainingDataError

THRESHOLD = 3.0  # pixels, the paper's MMA@3
VALIDATION_SEED = 20_230_618  # the fixed pairs differ from the training ones (seed 0 by default)


@dataclass(frozen=True)
class MatchingFigures:
    """MS and MMA of an extractor on validation pairs, with what they were computed from."""

    matching_score: float
    mean_matching_accuracy: float
    pairs: int
    matches: int  # mutual nearest neighbours, over all pairs
    scores: tuple[float, ...] = ()  # MS of each pair
    accuracies: tuple[float, ...] = ()  # MMA of each pair

    def __str__(self) -> str:
        return f"MS {self.matching_score:.3f}  MMA@{THRESHOLD:g}px {self.mean_matching_accuracy:.3f}"

    def as_dict(self) -> dict:
        """Plain values (for JSON and checkpoints); the per-pair lists as ``scores`` and ``accuracies``."""
        return {"matching_score": self.matching_score, "mean_matching_accuracy": self.mean_matching_accuracy,
                "pairs": self.pairs, "matches": self.matches, "scores": list(self.scores), "accuracies": list(self.accuracies)}


def paired_change(before: list[float], after: list[float]) -> tuple[float, float]:
    """Mean change of a per-pair figure between two checkpoints on the same pairs, and its
    standard error: the noise against which a change of MS or MMA is judged (pairs vary far
    more among themselves than one pair does between two close checkpoints)."""
    change = np.asarray(after, np.float64) - np.asarray(before, np.float64)
    if len(change) == 0 or len(change) != len(before):
        raise ValueError("the two figures must come from the same pairs")
    error = change.std(ddof=1) / np.sqrt(len(change)) if len(change) > 1 else float("nan")
    return float(change.mean()), float(error)


def validation_pairs(folder: str | os.PathLike, count: int = 16, size: tuple[int, int] = (256, 256)) -> list[Pair]:
    """``count`` pairs from the photos of ``folder`` at the hardest difficulty, the same on
    every call (a fixed seed), so that figures of different checkpoints compare."""
    if count < 1 or min(size) < 32:
        raise TrainingDataError(f"validation needs at least one pair of at least 32 x 32 pixels, got {count} of {size[1]} x {size[0]}")
    source = SyntheticPairs(folder, total_steps=1, size=size, batch_size=count, seed=VALIDATION_SEED, start_difficulty=1.0)
    return source.pairs(0)


def mutual_nearest(descriptors_a: np.ndarray, descriptors_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into A, into B) of the pairs of descriptors that are each other's nearest."""
    if len(descriptors_a) == 0 or len(descriptors_b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    similarity = torch.from_numpy(descriptors_a).float() @ torch.from_numpy(descriptors_b).float().T
    forward, backward = similarity.argmax(dim=1), similarity.argmax(dim=0)
    kept = backward[forward] == torch.arange(len(descriptors_a))
    return torch.nonzero(kept)[:, 0].numpy(), forward[kept].numpy()


def pair_counts(features_a: Features, features_b: Features, pair: Pair, threshold: float = THRESHOLD) -> tuple[int, int, int]:
    """(correct matches, matches, A keypoints that land inside B) of one pair."""
    truth, inside = (t.numpy() for t in warp_keypoints(
        torch.from_numpy(features_a.keypoints), torch.from_numpy(pair.flow), torch.from_numpy(pair.valid)))
    index_a, index_b = mutual_nearest(features_a.descriptors, features_b.descriptors)
    error = np.linalg.norm(truth[index_a] - features_b.keypoints[index_b], axis=1)
    correct = int(np.count_nonzero(inside[index_a] & (error <= threshold)))
    return correct, len(index_a), int(np.count_nonzero(inside))


def evaluate(extract, pairs: list[Pair], threshold: float = THRESHOLD) -> MatchingFigures:
    """MS and MMA of ``extract`` (an image -> ``Features`` callable, e.g. a loaded
    extractor's ``extract``) on ``pairs``."""
    scores, accuracies, matches = [], [], 0
    for pair in pairs:
        correct, found, visible = pair_counts(extract(pair.a), extract(pair.b), pair, threshold)
        scores.append(correct / visible if visible else 0.0)
        accuracies.append(correct / found if found else 0.0)
        matches += found
    return MatchingFigures(float(np.mean(scores)), float(np.mean(accuracies)), len(pairs), matches, tuple(scores), tuple(accuracies))
