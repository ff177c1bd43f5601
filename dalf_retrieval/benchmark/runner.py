"""The retrieval benchmark of the DALF paper, for several feature methods side by side.

Queries are left out of the database; every method gets the same images and masks. The
benchmark is a client of the engine: per method and encoding it builds a real engine index of
the database images (the engine trains the vocabulary, encodes, stores and searches) and
queries it through the engine's query path, so its figures are those of the code users run.
Extracted features are cached per dataset and method, so reruns with other vocabulary
settings skip extraction.
"""

from __future__ import annotations

import hashlib
import json
import logging
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dalf_model import Features
from dalf_model.image_io import load_image
from dalf_model.precisions import resolve_precision
from dalf_model.weights import cache_dir

from ..atomic import write_atomically
from ..config import TRACE_DEPTH
from ..engine import IndexConfig, RetrievalEngine
from ..errors import NoFeaturesError, RetrievalError
from .. import grouping
from ..identify import IDENTIFY_HITS, ObjectMatch, objects
from ..index.vocabulary import SAMPLES_PER_WORD
from ..methods import DEFAULT_MAX_SIDE, FeatureMethod, bounded_features
from ..rerank import DEFAULT_SHORTLIST
from ..scan import ImageEntry, is_mask
from . import feature_cache
from . import losses as stage_losses
from . import properties
from .config import BenchmarkConfig
from .dataset import Dataset
from .distractors import PREFIX, dataset_kind, distractor_folder, make_distractors, with_distractors
from .metrics import K_MAX, accuracy_at_k, auc, mean_average_precision
from .properties import missed_by_property
from .remembered import trainings
from .shared_extractions import SharedExtractions, replayed_seconds

logger = logging.getLogger(__name__)
Progress = Callable[[int, int, str], None]
REPORTED_K = (1, 5, 10, 20)


@dataclass
class EncodingResult:
    accuracy_at_k: list[float]  # percent, K = 1..K_MAX
    auc: float  # percent
    rankings: dict[str, list[str]]  # query -> top K_MAX database keys
    map_at_k: float = 0.0  # mAP@K_MAX, percent
    query_ms: list[float] = field(default_factory=list)  # engine time per query, extraction included
    vocabulary: int = 0  # visual words the engine trained
    confident: dict[str, int] = field(default_factory=dict)  # counts of confident hits (``confidence_counts``)
    stored_bytes_per_image: int = 0  # what the index stores per image for re-ranking (``features.sqlite``'s blobs)
    losses: list[stage_losses.Loss] = field(default_factory=list)  # each relevant view missing from a top K_MAX, and where it was lost
    shortlisted: int = 0  # relevant views the first pass's first stage ranked within the shortlist re-ranked
    objects: dict[str, int] = field(default_factory=dict)  # identify's first objects: right, confident right / wrong (``object_counts``)
    groups: dict[str, float | int] = field(default_factory=dict)  # the database's groups against its labels (``grouping.agreement``)


@dataclass
class MethodResult:
    name: str
    seconds_per_image: float
    cached: bool
    encodings: dict[str, EncodingResult]
    distractors: int = 0  # generated distractors added to the database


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
    keys: list[str] | None = None,
    use_masks: bool = True,
    max_side: int = DEFAULT_MAX_SIDE,
    border_margin: int = 0,
) -> tuple[dict[str, Features], float, bool]:
    """Features of the images ``keys`` (default: all) as an index keeps them
    (``bounded_features``): inside their masks shrunk by ``mask_margin`` unless
    ``use_masks`` is off, none within ``border_margin`` of the border, at most ``max_side``;
    seconds per image, and whether they came from the cache. Cached in chunks as they are
    extracted (``feature_cache``): a run cut short goes on from its last chunk."""
    masks = f"m{mask_margin}" if use_masks else "unmasked"
    name = f"{method.name}-{method.config}-{masks}-s{max_side}-b{border_margin}-features.npz"
    cache_file = None if cache is None else cache / dataset_fingerprint(dataset) / name
    keys = sorted(dataset.entries) if keys is None else sorted(keys)
    stored = None if cache_file is None else feature_cache.complete(cache_file, keys)
    if stored is not None:
        return stored[0], stored[1], True
    features, seconds = ({}, 0.0) if cache_file is None else feature_cache.resumed(cache_file, keys)
    chunk, chunk_seconds = [], 0.0  # extracted since the last chunk was saved
    for done, key in enumerate(keys, 1):
        if key not in features:
            entry = dataset.entries[key]
            rgb = load_image(entry.path)
            start = time.perf_counter()
            features[key] = bounded_features(method, rgb, entry.mask if use_masks else None, mask_margin, max_side, border_margin)
            spent = time.perf_counter() - start
            seconds, chunk_seconds = seconds + spent, chunk_seconds + spent
            chunk.append(key)
        if cache_file is not None and (len(chunk) == feature_cache.CHUNK_IMAGES or (chunk and done == len(keys))):
            feature_cache.save_chunk(cache_file, features, chunk, chunk_seconds)
            chunk, chunk_seconds = [], 0.0
        if progress:
            progress(done, len(keys), key)
    per_image = seconds / max(len(keys), 1)
    if cache_file is not None:
        feature_cache.save_complete(cache_file, features, keys, per_image)
    return features, per_image, False


def evaluate(
    dataset: Dataset, method: FeatureMethod, features: dict[str, Features], config: IndexConfig,
    rerank: int = DEFAULT_SHORTLIST, exact_vocabulary: bool = False, expand: bool = False,
    query_masks: bool = True, refine: bool = True, query_keypoints: int | None = None,
    extra: tuple[Path, list[ImageEntry]] | None = None, regions: bool = True,
) -> EncodingResult:
    """Index the database images' features in a real engine index built with ``config``,
    query it with every query image through the engine's query path, as ``query`` does
    (extraction inside the mask unless ``query_masks`` is off, re-ranking the first
    ``rerank`` candidates, the second pass of each query with ``refine``, the engine's
    ``query_keypoints`` unless given, the regions of whole photos with ``regions``), traced,
    and score it. ``extra``: distractors in the database, indexed under their own folder
    (their keys are in ``dataset.database`` too). With ``exact_vocabulary`` a database too
    small for ``config.vocab_size`` words is an error; otherwise the vocabulary is as large as
    the engine makes it for this database."""
    with tempfile.TemporaryDirectory(prefix="dalf-benchmark-") as workdir:
        engine = RetrievalEngine.create(Path(workdir) / "index", config, method)
        try:
            extra_keys = set() if extra is None else {e.key for e in extra[1]}
            engine.add_features([dataset.entries[k] for k in dataset.database if k not in extra_keys], features, dataset.root,
                                finish=extra is None)
            if extra is not None:
                engine.add_features(extra[1], features, extra[0])
            words = engine.quantiser.size if engine.quantiser else 0
            stored_per_image = engine.summary()["stored_bytes_per_image"]
            images, links = list(engine.images()), list(engine.links())  # read once: the groups and identify's use them
            labels = {image.id: dataset.labels.get(image.path, image.path) for image in images}
            groups = grouping.agreement(grouping.groups(labels, links), labels)
            if exact_vocabulary and words != config.vocab_size:  # the engine sizes it by the descriptors it has
                available = sum(len(features[k]) for k in dataset.database)
                raise RetrievalError(
                    f"{dataset.root}: too few descriptors for a vocabulary of {config.vocab_size} words"
                    f" ({SAMPLES_PER_WORD} per word; the database images have {available})"
                )
            rankings, query_ms, confident, lost, shortlisted, first_objects = {}, [], {}, [], 0, {}
            unlabelled = grouping.unlabelled_objects({image.id: image.path for image in images}, links)
            for query in dataset.queries:
                entry = dataset.entries[query]
                pixels = load_image(entry.path)  # decoding is not timed: the file may come from anywhere
                mask = entry.mask if query_masks else None
                start, replayed = time.perf_counter(), replayed_seconds(method)
                try:
                    hits = engine.query(pixels, mask=mask, k=max(K_MAX, IDENTIFY_HITS), rerank=rerank, expand=expand, refine=refine,
                                        keypoints=query_keypoints, regions=regions, trace=True)  # identify's hits; the top K_MAX ranked
                except NoFeaturesError:
                    hits = None  # no features: no ranking
                # an extraction shared with an earlier row counts as long as it took there
                query_ms.append(1000 * (time.perf_counter() - start + replayed_seconds(method) - replayed))
                rankings[query] = [hit.path for hit in hits or []][:K_MAX]
                confident[query] = [bool(hit.confident) for hit in hits or []][:K_MAX]
                first_objects[query] = next(iter(objects(hits or [], lambda: unlabelled)), None)  # as identify groups them
                views = set(dataset.relevant(query))
                if hits is None:
                    lost += [stage_losses.Loss(query, view, "first stage", None, None, None) for view in sorted(views)]
                else:
                    lost += stage_losses.losses(query, hits.trace, views, K_MAX)
                    shortlisted += stage_losses.shortlisted(hits.trace, views, rerank or K_MAX)
        finally:
            engine.close()
    hits = [[dataset.labels[k] == dataset.labels[q] for k in rankings[q]] + [False] * (K_MAX - len(rankings[q])) for q in dataset.queries]
    hits = np.array(hits, bool).reshape(len(hits), K_MAX)
    relevant = [len(dataset.relevant(q)) for q in dataset.queries]
    accuracies = accuracy_at_k(hits, relevant)
    return EncodingResult(
        [round(100 * a, 4) for a in accuracies], round(auc(accuracies), 4), rankings,
        round(mean_average_precision(hits, relevant), 4), query_ms, words, confidence_counts(dataset, rankings, confident),
        stored_per_image, lost, shortlisted, object_counts(dataset, first_objects), groups,
    )


def object_counts(dataset: Dataset, first: dict[str, ObjectMatch | None]) -> dict[str, int]:
    """How identify's first object of each query agrees with the truth: right (its views are
    the query's object), and confident right or wrong."""
    counts = dict.fromkeys(("queries", "right", "confident_right", "confident_wrong"), 0)
    for query, found in first.items():
        right = found is not None and dataset.labels[found.views[0].path] == dataset.labels[query]
        counts["queries"] += 1
        counts["right"] += right
        if found is not None and found.confident:
            counts["confident_right" if right else "confident_wrong"] += 1
    return counts


def confidence_counts(dataset: Dataset, rankings: dict[str, list[str]], confident: dict[str, list[bool]]) -> dict[str, int]:
    """How the hits' ``confident`` flags agree with the truth over every query's top K_MAX:
    unrelated hits (and how many of them were confident), relevant ones, and the queries
    whose first hit is confident (right or wrong); ``unrelated_pairs`` counts every (query,
    unrelated database image) pair, the hits beyond the top K_MAX never shown as confident."""
    counts = dict.fromkeys(("unrelated", "unrelated_confident", "relevant", "relevant_confident",
                            "first_confident_right", "first_confident_wrong", "queries", "unrelated_pairs"), 0)
    for query, ranking in rankings.items():
        counts["queries"] += 1
        counts["unrelated_pairs"] += len(dataset.database) - len(dataset.relevant(query))
        for rank, (key, sure) in enumerate(zip(ranking, confident[query])):
            right = dataset.labels[key] == dataset.labels[query]
            kind = "relevant" if right else "unrelated"
            counts[kind] += 1
            counts[f"{kind}_confident"] += sure
            if rank == 0 and sure:
                counts["first_confident_right" if right else "first_confident_wrong"] += 1
    return counts


def latency(encoding: EncodingResult) -> dict[str, float]:
    """Warm query latency in ms, extraction included (as ``query`` runs: extraction, first
    stage, re-ranking, the second pass), median and p95."""
    per_query = np.asarray(encoding.query_ms or [0.0])
    return {"median": round(float(np.median(per_query)), 2), "p95": round(float(np.percentile(per_query, 95)), 2)}


def results_json(dataset: Dataset, results: list[MethodResult], settings: dict) -> dict:
    views = _relevant_views(dataset)
    return {
        "dataset": {"root": str(dataset.root), **dataset.counts()},
        "settings": settings,
        "methods": {
            r.name: {
                **{e: {"auc": v.auc, "map": v.map_at_k, "accuracy_at_k": v.accuracy_at_k,
                       "query_ms": latency(v), "vocabulary": v.vocabulary, "confident": v.confident,
                       "stored_bytes_per_image": v.stored_bytes_per_image,
                       "missed_by_stage": stage_losses.summary(v.losses, views),
                       "first_stage_recall": round(100 * v.shortlisted / max(views, 1), 2), "objects": v.objects, "groups": v.groups}
                   for e, v in r.encodings.items()},
                "seconds_per_image": round(r.seconds_per_image, 4),
                "features_from_cache": r.cached,
                "distractors": r.distractors,
            }
            for r in results
        },
    }


def _relevant_views(dataset: Dataset) -> int:
    """(query, relevant view) pairs in all: the views each query should find."""
    return sum(len(dataset.relevant(q)) for q in dataset.queries)


ACCURACY_NOTE = ("Acc@K (the paper's Accuracy@K): the share of min(K, the query's relevant views) found in its top K. "
                 "While K is at most the views an object has, a larger K asks for more of them, so it can fall from "
                 "K = 1 to K = 3 before it rises.")


def results_markdown(dataset: Dataset, results: list[MethodResult], settings: dict) -> str:
    counts = dataset.counts()
    shortlist = f"re-ranking a shortlist of {settings['rerank']}" if settings["rerank"] else "no re-ranking"
    if settings.get("expand"):
        shortlist += ", query expansion from verified results"
    lines = [
        f"Dataset `{dataset.root.name}`: {counts['objects']} objects, {counts['distractors']} distractors, "
        f"{counts['queries']} queries ({settings['query_masks']} masks), {counts['database']} database images; "
        f"{shortlist}.",
        "",
        "| method | encoding | words | " + " | ".join(f"Acc@{k}" for k in REPORTED_K)
        + " | AUC | mAP@20 | query ms (median / p95) | s / image | stored B / image |",
        "|---|---|---:|" + "---:|" * (len(REPORTED_K) + 5),
    ]
    for r in results:
        for encoding, v in r.encodings.items():
            accs = " | ".join(f"{v.accuracy_at_k[k - 1]:.2f}" for k in REPORTED_K)
            ms = latency(v)
            lines.append(
                f"| {r.name} | {encoding} | {v.vocabulary} | {accs} | **{v.auc:.2f}** | {v.map_at_k:.2f} | "
                f"{ms['median']:.0f} / {ms['p95']:.0f} | {r.seconds_per_image:.3f} | {v.stored_bytes_per_image:,} |"
            )
    if any(r.distractors for r in results):
        lines += ["", f"Among distractors (generated images of the dataset's kind showing no query object; first-stage "
                  f"recall: the relevant views ranked within the first {settings['rerank'] or K_MAX} by the first stage):", "",
                  "| method | encoding | distractors | database images | AUC | first-stage recall |", "|---|---|---:|---:|---:|---:|"]
        relevant = max(_relevant_views(dataset), 1)
        for r in results:
            for encoding, v in r.encodings.items():
                lines.append(f"| {r.name} | {encoding} | {r.distractors:,} | {counts['database'] + r.distractors:,} | "
                             f"**{v.auc:.2f}** | {100 * v.shortlisted / relevant:.2f} |")
    lines += ["", ACCURACY_NOTE, "", "The rows of one method query with the same extracted features (extracted once; each row's "
              "query times include the extraction as long as it took)."]
    if settings["rerank"]:
        lines += ["", f"Confident hits among each query's top {K_MAX}:", "",
                  "| method | encoding | unrelated hits confident | of all unrelated pairs | relevant hits confident | first hit confident: right / wrong |",
                  "|---|---|---:|---:|---:|---:|"]
        for r in results:
            for encoding, v in r.encodings.items():
                c = v.confident
                lines.append(
                    f"| {r.name} | {encoding} | {c['unrelated_confident']} / {c['unrelated']} "
                    f"({100 * c['unrelated_confident'] / max(c['unrelated'], 1):.2f}%) | "
                    f"{100 * c['unrelated_confident'] / max(c['unrelated_pairs'], 1):.2f}% of {c['unrelated_pairs']} | "
                    f"{c['relevant_confident']} / {c['relevant']} | {c['first_confident_right']} / {c['first_confident_wrong']}"
                    f" of {c['queries']} |"
                )
        lines += ["", "Objects (`identify`: the hits grouped by object, each scored by its best views together; "
                  "Acc@1 of its first object against the image ranking's):", "",
                  "| method | encoding | object Acc@1 | image Acc@1 | first object confident: right / wrong |", "|---|---|---:|---:|---:|"]
        for r in results:
            for encoding, v in r.encodings.items():
                o = v.objects
                lines.append(f"| {r.name} | {encoding} | {100 * o['right'] / max(o['queries'], 1):.2f} | {v.accuracy_at_k[0]:.2f} | "
                             f"{o['confident_right']} / {o['confident_wrong']} of {o['queries']} |")
        if any(v.groups for r in results for v in r.encodings.values()):
            lines += ["", "The database's groups (`groups`: the links made at indexing, groups merging on several) against its labels:", "",
                      "| method | encoding | pairwise precision | pairwise recall | groups | objects (labels of 2+ images) |", "|---|---|---:|---:|---:|---:|"]
            for r in results:
                for encoding, v in r.encodings.items():
                    g = v.groups
                    lines.append(f"| {r.name} | {encoding} | {g['precision']:.3f} | {g['recall']:.3f} | {g['groups']} | {g['objects']} |")
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, dataset: Dataset, results: list[MethodResult], settings: dict,
                  with_extra: Dataset | None = None) -> dict[str, Path]:
    """results.json, results.md, accuracy_at_k.png and retrievals.png in ``out``;
    ``with_extra``: the dataset with the distractors the rankings may show."""
    from .plots import plot_accuracy_curves, plot_retrievals

    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in ("results.json", "results.md", "accuracy_at_k.png", "retrievals.png")}
    shown_encoding = settings["encoding_shown"]
    by_property = {r.name: missed_by_property(dataset, r.encodings[shown_encoding].rankings) for r in results}
    by_property = {name: rows for name, rows in by_property.items() if rows is not None}
    summary = results_json(dataset, results, settings)
    if by_property:
        summary["missed_by_property"] = {name: {p: [missed, total] for p, missed, total in rows} for name, rows in by_property.items()}
    payload = json.dumps(summary, indent=2)
    write_atomically(paths["results.json"], lambda tmp: tmp.write_text(payload))
    table = results_markdown(dataset, results, settings)
    views = _relevant_views(dataset)
    table += "\n" + stage_losses.markdown(
        {r.name: stage_losses.summary(r.encodings[shown_encoding].losses, views) for r in results},
        shown_encoding, K_MAX, TRACE_DEPTH)
    if by_property:
        table += "\n" + properties.markdown(by_property, shown_encoding)
    write_atomically(paths["results.md"], lambda tmp: tmp.write_text(table))
    plot_accuracy_curves(results, paths["accuracy_at_k.png"])
    shown = next((r for r in results if r.name == "dalf"), results[0])
    plot_retrievals(with_extra or dataset, shown, shown_encoding, paths["retrievals.png"])
    return paths


def distractor_set(dataset: Dataset, count: int, seed: int, progress_for: Callable[[str], Progress | None] | None = None,
                   ) -> tuple[Dataset | None, list[Path]]:
    """The first ``count`` distractors of the dataset's kind (drawn once into the user cache),
    and every distractor drawn so far as a dataset of its own, which their features are
    cached under (so that a smaller count later reads them)."""
    if not count:
        return None, []
    kind, size = dataset_kind(dataset)
    folder = distractor_folder(kind, size, seed)
    paths = make_distractors(folder, count, kind, size, seed, progress_for("distractors") if progress_for else None)
    entries = with_distractors(dataset, sorted(p for p in folder.glob(f"{PREFIX}_*.png") if not is_mask(p)))[1]
    return Dataset(folder, {e.key: e for e in entries}, [], [e.key for e in entries], {e.key: e.key for e in entries}), paths


def run_benchmark(
    root: str | Path,
    method_names: list[str],
    out: str | Path,
    config: BenchmarkConfig = BenchmarkConfig(),
    use_cache: bool = True,
    progress_for: Callable[[str], Progress | None] | None = None,
    weights: str | Path | None = None,
) -> tuple[list[MethodResult], dict[str, Path]]:
    """Extract (or load cached) features per method, evaluate each of ``config.encodings``
    through the engine, write the outputs (``write_outputs``). ``weights``: the DALF
    checkpoint (default: resolved as ``load_dalf`` does)."""
    from .dataset import load_dataset
    from ..methods import make_method

    config = config.checked()
    dataset = load_dataset(root)
    exact_vocabulary = config.vocab_size is not None
    vocab_size = IndexConfig.vocab_size if config.vocab_size is None else config.vocab_size
    sample = IndexConfig.sample if config.sample is None else config.sample
    if not method_names:
        raise RetrievalError("no methods given")
    methods = [make_method(name, config.top_k, resolve_precision(config.precision), weights) for name in method_names]  # fail early on a bad name
    links = config.links if config.rerank else 0  # only re-ranking follows links
    extra_set, extra_paths = distractor_set(dataset, max(config.distractors), config.seed, progress_for)
    results = []
    with trainings():  # one vocabulary (and codec) per method's features, whatever the rows built from them
        for method in methods:
            progress = progress_for(method.name) if progress_for else None
            cache = features_cache_dir() if use_cache else None
            features, per_image, cached = extract_all(
                dataset, method, cache, progress, config.mask_margin, dataset.database, max_side=config.max_side,
                border_margin=config.border_margin,
            )
            several = len(config.stored_features) > 1
            querying = SharedExtractions(method)  # every row of one method queries with the same features, extracted once
            extra_features = {} if extra_set is None else extract_all(
                extra_set, method, cache, progress, config.mask_margin, [p.name for p in extra_paths], max_side=config.max_side,
                border_margin=config.border_margin)[0]  # the distractors', as the database's, for the largest count
            for count in config.distractors:
                among, extra, features_among = dataset, None, features
                if count:
                    among, entries = with_distractors(dataset, extra_paths[:count])
                    features_among = {**features, **{e.key: extra_features[e.key] for e in entries}}
                    extra = (extra_set.root, entries)
                for stored in config.stored_features:
                    rows = {}
                    for encoding in config.encodings:
                        index_config = IndexConfig(
                            method=method.engine_name, precision=method.precision, vocab_size=vocab_size, sample=sample,
                            encoding=encoding, top_k=config.top_k, seed=config.seed, search="exact", mask_margin=config.mask_margin,
                            max_side=config.max_side, border_margin=config.border_margin, links=links, stored_features=stored,
                        )
                        rows[encoding] = evaluate(
                            among, querying, features_among, index_config, config.rerank, exact_vocabulary, config.expand,
                            config.query_masks, config.refine, config.query_keypoints, extra, config.regions,
                        )
                    label = method.name if method.precision == "float32" or method.engine_name != "dalf" else f"{method.name} {method.precision}"
                    label = f"{label}, {stored}" if several else label
                    label = f"{label} +{count:,} distractors" if count else label
                    results.append(MethodResult(label, per_image, cached, rows, count))
    settings = {
        "vocab_size": vocab_size, "sample": sample, "top_k": config.top_k, "precision": config.precision, "seed": config.seed,
        "mask_margin": config.mask_margin, "max_side": config.max_side, "border_margin": config.border_margin,
        "rerank": config.rerank, "expand": config.expand, "refine": config.refine, "regions": config.regions,
        "query_keypoints": config.query_keypoints or config.top_k, "links": links, "stored_features": list(config.stored_features),
        "query_masks": "use" if config.query_masks else "none", "distractors": list(config.distractors),
        "k_max": K_MAX, "encoding_shown": IndexConfig.encoding if IndexConfig.encoding in config.encodings else config.encodings[0],
    }
    shown = with_distractors(dataset, extra_paths)[0] if extra_paths else None
    return results, write_outputs(Path(out), dataset, results, settings, shown)
