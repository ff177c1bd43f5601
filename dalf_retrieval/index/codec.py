"""Compact re-ranking data: what re-ranking reads of a database image, in about 13 KB
instead of the 270 KB of its full features (1,024 keypoints, float16 descriptors).

Re-ranking needs, per database image, keypoint positions and descriptors to match the
query's against; it needs neither the detector's scores nor all 1,024 keypoints (the best
384 verify as well on the benchmarks, docs/how-it-works.md). A ``Codec`` keeps the
``keypoints`` best-scoring ones, their positions in 16 bits each (relative to the image's
size: under 0.1 pixel at 6,000 pixels), and their descriptors as optimised product
quantisation codes (OPQ: a learnt rotation, then ``code_bytes`` sub-vectors each replaced
by the nearest of 256 centroids, one byte each), trained once per index on a sample of its
own descriptors. Re-ranking decodes a candidate's codes to their reconstructions and matches
the query's float descriptors against them: the asymmetric distance of product
quantisation, through the same matching code. Binary descriptors (ORB, AKAZE) are already
bits; a codec keeps them as they are and caps their keypoints.

OPQ rather than plain PQ: DALF's dimensions are correlated and of unequal variance, and on
the hard preset plain PQ with 8 bytes lost a third of re-ranking's mAP where OPQ lost 6%.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from ..atomic import write_atomically
from ..threads import one_blas_thread
from .training import trained

FULL, COMPACT = "full", "compact"
COMPACT_SPEC = "opq32x384"  # what "compact" means: measured on the benchmarks (docs/how-it-works.md)
SPEC_PATTERN = re.compile(r"opq(\d+)x(\d+)")
CENTROIDS = 256  # per sub-quantiser: one byte a code
MIN_TRAINING = 10_000  # descriptors: FAISS wants about 39 per centroid
TRAINING_SAMPLE = 32_768  # descriptors the codec is trained on (128 per centroid)
OPQ_ITERATIONS = 10  # of the rotation's training (FAISS's default of 50 takes minutes on 2 cores for the same codes)


@dataclass(frozen=True)
class CodecSpec:
    """A codec's shape: ``code_bytes`` per descriptor, ``keypoints`` kept per image."""

    code_bytes: int
    keypoints: int

    @classmethod
    def parse(cls, stored_features: str) -> CodecSpec | None:
        """The spec of an index's ``stored_features`` setting: None for "full", the measured
        default for "compact", else "opq<bytes>x<keypoints>"; ValueError for anything else."""
        if stored_features == FULL:
            return None
        match = SPEC_PATTERN.fullmatch(COMPACT_SPEC if stored_features == COMPACT else stored_features)
        if match is None:
            raise ValueError(f"unknown stored_features {stored_features!r}; choose full, compact or opq<bytes>x<keypoints>")
        code_bytes, keypoints = int(match[1]), int(match[2])
        if code_bytes < 1 or keypoints < 1:
            raise ValueError(f"stored_features {stored_features!r}: bytes and keypoints must be positive")
        return cls(code_bytes, keypoints)

    def bytes_per_image(self) -> int:
        """Stored bytes of an image with at least ``keypoints`` keypoints, header aside."""
        return self.keypoints * (4 + self.code_bytes)


class Codec:
    """A trained codec (``rotation`` and ``centroids`` None: binary descriptors, kept as bits)."""

    def __init__(self, rotation: np.ndarray | None, centroids: np.ndarray | None, keypoints: int):
        self.rotation, self.centroids, self.keypoints = rotation, centroids, keypoints
        digest = hashlib.sha256(np.int64(keypoints).tobytes())
        self._pq = None
        if centroids is not None:
            code_bytes, _, sub = centroids.shape
            self._pq = faiss.ProductQuantizer(code_bytes * sub, code_bytes, 8)
            faiss.copy_array_to_vector(np.ascontiguousarray(centroids, np.float32).ravel(), self._pq.centroids)
            digest.update(rotation.tobytes() + centroids.tobytes())
            self._flat = np.ascontiguousarray(centroids.reshape(-1, sub), np.float32)  # all sub-quantisers' centroids, one table
            self._offsets = np.arange(code_bytes, dtype=np.intp) * centroids.shape[1]  # where each sub-quantiser's rows start
        self.ident = int.from_bytes(digest.digest()[:4], "little") or 1  # 0 is no codec's

    @property
    def file_name(self) -> str:
        return codec_file_name(self.ident)

    @property
    def code_bytes(self) -> int:
        return 0 if self._pq is None else self._pq.M

    def encode(self, descriptors: np.ndarray) -> np.ndarray:
        """N x ``code_bytes`` uint8 codes of float descriptors."""
        if self._pq is None:
            raise ValueError("this codec keeps binary descriptors; these are not binary")
        if descriptors.shape[1] != self._pq.d:
            raise ValueError(f"{descriptors.shape[1]}-d descriptors, the codec was trained on {self._pq.d}-d ones")
        return self._pq.compute_codes(np.ascontiguousarray(descriptors @ self.rotation.T, np.float32))

    def decode(self, codes: np.ndarray) -> np.ndarray:
        """N x D float32 reconstructions of codes: each code's centroid, rotated back (on one
        BLAS thread: ``threads``; two contending with another busy process took 35 ms a
        candidate where one takes 1.4, 2-core EPYC). The centroids are gathered from one flat
        table: 0.03 ms a candidate, where numpy's two-axis indexing took 0.6."""
        if self._pq is None:
            raise ValueError("this codec keeps binary descriptors, not codes")
        parts = self._flat.take(np.asarray(codes, np.intp) + self._offsets, axis=0)
        with one_blas_thread():
            return parts.reshape(len(codes), -1) @ self.rotation

    def save(self, directory: Path) -> str:
        """Write the codec as ``codec-<ident>.npz`` in ``directory``; its file name."""
        arrays = {"keypoints": np.int64(self.keypoints)}
        if self._pq is not None:
            arrays.update(rotation=self.rotation, centroids=self.centroids)

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as out:
                np.savez(out, **arrays)

        write_atomically(directory / self.file_name, write)
        return self.file_name

    @classmethod
    def load(cls, path: Path) -> Codec:
        """The codec saved at ``path`` (OSError, ValueError or KeyError when it cannot be read)."""
        with np.load(path) as stored:
            if "centroids" in stored:
                return cls(stored["rotation"].astype(np.float32), stored["centroids"].astype(np.float32), int(stored["keypoints"]))
            return cls(None, None, int(stored["keypoints"]))


def codec_file_name(ident: int) -> str:
    return f"codec-{ident:08x}.npz"


def codec_ident(file_name: str) -> int:
    """The ident of the codec saved as ``file_name`` (``codec_file_name``'s inverse)."""
    return int(file_name.removeprefix("codec-").removesuffix(".npz"), 16)


def _quantiser(dims: int, code_bytes: int, seed: int) -> faiss.ProductQuantizer:
    """An untrained product quantiser; ``MIN_TRAINING`` is what sample sizes are checked against."""
    pq = faiss.ProductQuantizer(dims, code_bytes, 8)
    pq.cp.seed, pq.cp.min_points_per_centroid = seed, 1
    return pq


def train_codec(samples: np.ndarray, spec: CodecSpec, seed: int = 0) -> Codec:
    """A codec of ``spec`` for descriptors like ``samples`` (N x D): binary ones keep their
    bits; float ones get an OPQ rotation and product quantiser trained on them."""
    if len(samples) and np.isin(samples, (0, 1)).all():
        return Codec(None, None, spec.keypoints)
    dims = samples.shape[1]
    if dims % spec.code_bytes:
        raise ValueError(f"{spec.code_bytes} code bytes do not divide {dims}-d descriptors")
    if len(samples) < MIN_TRAINING:
        raise ValueError(f"{len(samples)} descriptors are too few to train a codec on (at least {MIN_TRAINING})")
    rng = np.random.default_rng(seed)
    samples = np.ascontiguousarray(samples[rng.permutation(len(samples))[:TRAINING_SAMPLE]], np.float32)
    rotation, centroids = trained("codec", samples, (spec.code_bytes, seed, OPQ_ITERATIONS),
                                  lambda: _train_float(samples, spec.code_bytes, seed))
    return Codec(rotation, centroids, spec.keypoints)


def _train_float(samples: np.ndarray, code_bytes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The OPQ rotation and the product quantiser's centroids trained on ``samples``."""
    dims = samples.shape[1]
    opq = faiss.OPQMatrix(dims, code_bytes)  # its random start is FAISS's fixed seed: the same samples give the same codec
    opq.niter = OPQ_ITERATIONS
    trainer = _quantiser(dims, code_bytes, seed)  # the one OPQ trains with (FAISS's own warns on small samples);
    opq.pq = trainer  # FAISS keeps only a pointer: ``trainer`` holds it alive while OPQ trains
    opq.train(samples)
    rotation = faiss.vector_to_array(opq.A).reshape(dims, dims).astype(np.float32)
    pq = _quantiser(dims, code_bytes, seed)
    pq.train(np.ascontiguousarray(samples @ rotation.T))
    return rotation, faiss.vector_to_array(pq.centroids).reshape(code_bytes, CENTROIDS, dims // code_bytes)
