"""The retrieval benchmark of the DALF paper, for several feature methods side by side.

Queries are left out of the database; every method gets the same images and masks, its
own vocabulary (K-Means over descriptors sampled evenly from the database images), BoVW
histograms in both encodings, and cosine nearest neighbours. Extracted features are cached
per dataset and method, so reruns with other vocabulary settings skip extraction.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dalf_model.image_io import load_image, load_mask, shrink_mask
from dalf_model.weights import cache_dir

from ..atomic import save_npz, write_atomically
from ..bovw import ENCODINGS, encode, inverse_document_frequency
from .dataset import Dataset
from ..errors import RetrievalError
from ..methods import FeatureMethod
from .metrics import K_MAX, accuracy_at_k, auc
from ..vocabulary import Quantiser, sample_evenly, train_vocabulary

logger = logging.getLogger(__name__)
Progress = Callable[[int, int, str], None]
REPORTED_K = (1, 5, 10, 20)


@dataclass
class EncodingResult:
    accuracy_at_k: list[float]  # percent, K = 1..K_MAX
    auc: float  # percent
    rankings: dict[str, list[str]]  # query -> top K_MAX database keys


@dataclass
class MethodResult:
    name: str
    seconds_per_image: float
    cached: bool
    encodings: dict[str, EncodingResult]


def dataset_fingerprint(dataset: Dataset) -> str:
    """Identifies the dataset's files (names, sizes, modification times) for the cache."""
    digest = hashlib.sha256(str(dataset.root).encode())
    for key, entry in sorted(dataset.entries.items()):
        for path in (entry.path, entry.mask):
            if path is not None:
                stat = path.stat()
                digest.update(f"{path.name}:{stat.st_size}:{stat.st_mtime_ns};".encode())
        digest.update(key.encode())
    return digest.hexdigest()[:16]


def features_cache_dir() -> Path:
    return cache_dir() / "benchmark_features"


def extract_all(
    dataset: Dataset,
    method: FeatureMethod,
    cache: Path | None,
    progress: Progress | None = None,
    mask_margin: int = 0,
) -> tuple[dict[str, np.ndarray], float, bool]:
    """Descriptors of every image (inside its mask shrunk by ``mask_margin``), seconds per
    image, and whether they came from the cache."""
    name = f"{method.name}-{method.config}-m{mask_margin}.npz"
    cache_file = None if cache is None else cache / dataset_fingerprint(dataset) / name
    keys = sorted(dataset.entries)
    if cache_file is not None and cache_file.is_file():
        with np.load(cache_file) as stored:
            if list(stored["keys"]) == keys:
                return {k: stored[f"d{i}"] for i, k in enumerate(keys)}, float(stored["seconds_per_image"]), True
    descriptors, seconds = {}, 0.0
    for done, key in enumerate(keys, 1):
        entry = dataset.entries[key]
        rgb = load_image(entry.path)
        mask = None if entry.mask is None else shrink_mask(load_mask(entry.mask, rgb.shape[:2]), mask_margin)
        start = time.perf_counter()
        descriptors[key] = method.extract(rgb, mask).descriptors
        seconds += time.perf_counter() - start
        if progress:
            progress(done, len(keys), key)
    per_image = seconds / max(len(keys), 1)
    if cache_file is not None:
        arrays = {f"d{i}": descriptors[k] for i, k in enumerate(keys)}
        save_npz(cache_file, keys=np.array(keys), seconds_per_image=per_image, **arrays)
    return descriptors, per_image, False


def evaluate(
    dataset: Dataset, descriptors: dict[str, np.ndarray], vocab_size: int, sample: int, seed: int
) -> dict[str, EncodingResult]:
    """Vocabulary from the database images, then Accuracy@K for every encoding."""
    database = dataset.database
    samples = sample_evenly([descriptors[k] for k in database], sample, seed)
    quantiser = Quantiser(train_vocabulary(samples, vocab_size, seed))
    db_counts = np.stack([quantiser.counts(descriptors[k]) for k in database])
    query_counts = np.stack([quantiser.counts(descriptors[q]) for q in dataset.queries])
    idf = inverse_document_frequency(db_counts)
    relevant = [len(dataset.relevant(q)) for q in dataset.queries]
    results = {}
    for encoding in ENCODINGS:
        scores = encode(query_counts, encoding, idf) @ encode(db_counts, encoding, idf).T
        order = np.argsort(-scores, axis=1, kind="stable")[:, :K_MAX]
        rankings = {q: [database[j] for j in row] for q, row in zip(dataset.queries, order)}
        hits = np.array([[dataset.labels[k] == dataset.labels[q] for k in rankings[q]] for q in dataset.queries])
        hits[query_counts.sum(axis=1) == 0] = False  # no features: no ranking, not name order
        accuracies = accuracy_at_k(hits, relevant)
        results[encoding] = EncodingResult([round(100 * a, 4) for a in accuracies], round(auc(accuracies), 4), rankings)
    return results


def results_json(dataset: Dataset, results: list[MethodResult], settings: dict) -> dict:
    return {
        "dataset": {"root": str(dataset.root), **dataset.counts()},
        "settings": settings,
        "methods": {
            r.name: {
                **{e: {"auc": v.auc, "accuracy_at_k": v.accuracy_at_k} for e, v in r.encodings.items()},
                "seconds_per_image": round(r.seconds_per_image, 4),
                "features_from_cache": r.cached,
            }
            for r in results
        },
    }


def results_markdown(dataset: Dataset, results: list[MethodResult]) -> str:
    counts = dataset.counts()
    lines = [
        f"Dataset `{dataset.root.name}`: {counts['objects']} objects, {counts['distractors']} distractors, "
        f"{counts['queries']} queries, {counts['database']} database images.",
        "",
        "| method | encoding | " + " | ".join(f"Acc@{k}" for k in REPORTED_K) + " | AUC | s / image |",
        "|---|---|" + "---:|" * (len(REPORTED_K) + 2),
    ]
    for r in results:
        for encoding, v in r.encodings.items():
            accs = " | ".join(f"{v.accuracy_at_k[k - 1]:.2f}" for k in REPORTED_K)
            lines.append(f"| {r.name} | {encoding} | {accs} | **{v.auc:.2f}** | {r.seconds_per_image:.3f} |")
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, dataset: Dataset, results: list[MethodResult], settings: dict) -> dict[str, Path]:
    """results.json, results.md, accuracy_at_k.png and retrievals.png in ``out``."""
    from .plots import plot_accuracy_curves, plot_retrievals

    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in ("results.json", "results.md", "accuracy_at_k.png", "retrievals.png")}
    payload = json.dumps(results_json(dataset, results, settings), indent=2)
    write_atomically(paths["results.json"], lambda tmp: tmp.write_text(payload))
    table = results_markdown(dataset, results)
    write_atomically(paths["results.md"], lambda tmp: tmp.write_text(table))
    plot_accuracy_curves(results, paths["accuracy_at_k.png"])
    shown = next((r for r in results if r.name == "dalf"), results[0])
    plot_retrievals(dataset, shown, settings["encoding_shown"], paths["retrievals.png"])
    return paths


def run_benchmark(
    root: str | Path,
    method_names: list[str],
    out: str | Path,
    vocab_size: int = 300,
    sample: int = 10_000,
    top_k: int = 1024,
    seed: int = 0,
    use_cache: bool = True,
    progress_for: Callable[[str], Progress | None] | None = None,
    mask_margin: int = 0,
) -> tuple[list[MethodResult], dict[str, Path]]:
    """Extract (or load cached) features per method, evaluate, write the outputs."""
    from .dataset import load_dataset
    from ..methods import make_method

    dataset = load_dataset(root)
    if not method_names:
        raise RetrievalError("no methods given")
    methods = [make_method(name, top_k) for name in method_names]  # fail early on a bad name
    results = []
    for method in methods:
        progress = progress_for(method.name) if progress_for else None
        cache = features_cache_dir() if use_cache else None
        descriptors, per_image, cached = extract_all(dataset, method, cache, progress, mask_margin)
        results.append(MethodResult(method.name, per_image, cached, evaluate(dataset, descriptors, vocab_size, sample, seed)))
    settings = {
        "vocab_size": vocab_size, "sample": sample, "top_k": top_k, "seed": seed,
        "mask_margin": mask_margin, "k_max": K_MAX, "encoding_shown": "paper",
    }
    return results, write_outputs(Path(out), dataset, results, settings)
