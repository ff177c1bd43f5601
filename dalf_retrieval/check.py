"""``dalf-retrieve check``: verify an index, and with ``repair`` rebuild what is derived.

One finding per check: the databases' integrity (SQLite's own check of ``index.sqlite`` and
``features.sqlite``), every row's stored features (present, readable, as many as recorded),
the vocabulary (present, readable, of the descriptors' size), the histograms (one per row
once a vocabulary exists), the vectors file (current, one vector per histogram), the links
between views (made for every image; in a snapshot taken during an update, pending ones are
noted, not faults) and orphans
(stored features no row uses, old vocabularies, temporary files of writes cut short).

Repair rebuilds derived data only: histograms and vectors from the stored features, the
vocabulary from them when it is lost, the links not made yet, and deletes orphans. A row whose features are lost is
re-extracted from its file when the file is unchanged (same sha256); otherwise the row is
removed, and the finding names it. SQLite damage is reported, never "repaired".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dalf_model.image_io import load_image
from dalf_model.weights import file_sha256

from .index import vectors
from .errors import IndexLockedError
from .index.directory import DB_FILE, FEATURES_DB, LOCK_FILE, UNREADABLE_ERRORS, writer_active
from .index.rows import ImageRow
from .index.snapshot import SNAPSHOT_KEY
from .index.parts import IndexParts
from .index.store import decode_words

if TYPE_CHECKING:
    from .engine import RetrievalEngine

SHOWN = 3  # names quoted per finding


@dataclass
class Finding:
    check: str
    ok: bool
    detail: str
    repaired: list[str] = field(default_factory=list)  # what repair did, one line per action


def _names(items: list[str]) -> str:
    more = f" and {len(items) - SHOWN} more" if len(items) > SHOWN else ""
    return ", ".join(items[:SHOWN]) + more


def _broken_features(engine: RetrievalEngine, parts: IndexParts, rows: list[ImageRow]) -> dict[int, str]:
    """Row id -> what is wrong with its stored features."""
    broken = {}
    for row in rows:
        try:
            features, extracted = parts.features.load_counted(row["sha256"], (row["height"], row["width"]))
        except FileNotFoundError:
            broken[row["id"]] = "missing"
        except (OSError, ValueError, KeyError) as err:
            broken[row["id"]] = f"unreadable ({type(err).__name__})"
        else:
            if extracted != row["n_keypoints"] or len(features.descriptors) != len(features):
                broken[row["id"]] = f"{extracted} keypoints stored, {row['n_keypoints']} recorded"
    return broken


def _vocabulary_problem(engine: RetrievalEngine, parts: IndexParts, rows: list[ImageRow]) -> str | None:
    """What is wrong with the recorded vocabulary file, or None."""
    name = parts.store.info().get("vocabulary_file")
    if not name:
        return "none trained yet" if rows else None
    path = engine.directory / name
    try:
        centroids = np.load(path)
    except FileNotFoundError:
        return f"{name} is missing"
    except UNREADABLE_ERRORS as err:
        return f"{name} is unreadable ({type(err).__name__})"
    if centroids.ndim != 2 or len(centroids) < 2:
        return f"{name} has shape {centroids.shape}"
    for row in rows:  # the first row with keypoints tells the descriptors' size
        if row["n_keypoints"]:
            try:
                size = parts.features.descriptors(row["sha256"]).shape[1]
            except (OSError, ValueError, KeyError):
                continue
            if size != centroids.shape[1]:
                return f"{name} has {centroids.shape[1]}-d words, the features are {size}-d"
            break
    return None


def _bad_histograms(engine: RetrievalEngine, parts: IndexParts, rows: list[ImageRow], words: int) -> list[ImageRow]:
    """Rows without a histogram, or with one that does not fit the vocabulary."""
    raw = parts.store.encoded_words()
    bad = []
    for row in rows:
        blob = raw.get(row["id"])
        try:
            if blob is None or len(decode_words(blob, words)) != words:
                bad.append(row)
        except (ValueError, IndexError):
            bad.append(row)
    return bad


def _orphans(engine: RetrievalEngine, parts: IndexParts, rows: list[ImageRow]) -> tuple[list[str], list[Path]]:
    """The sha256s of stored features no row uses, and the files nothing uses."""
    unused, files = parts.features.unused({r["sha256"] for r in rows}), []
    current = parts.store.info().get("vocabulary_file")
    files += [p for p in engine.directory.glob("vocabulary-*.npy") if p.name != current]
    files += [p for p in engine.directory.glob(".*.tmp*") if p.is_file()]
    info = parts.store.info()
    checkpoint = vectors.files(engine.directory, int(info["vectors_checkpoint"])) if "vectors_checkpoint" in info else ()
    files += [p for p in engine.directory.glob("vectors-*") if p.is_file() and p not in checkpoint]
    return unused, sorted(files)


def check_index(engine: RetrievalEngine, parts: IndexParts, repair: bool = False) -> list[Finding]:
    """The findings on ``engine``'s index (whose ``parts`` it repairs), in the order of the
    module docstring; with ``repair`` (``engine`` open for writing) each also says what was
    rebuilt. ``RetrievalEngine.check`` is the way in."""
    if engine.read_only and writer_active(engine.directory):
        raise IndexLockedError(f"{engine.directory}: an update is running in another process (it holds {LOCK_FILE}); what it "
                               "has not finished yet would look cut short, so check when it has finished")
    findings = []
    lost = parts.features.lost()  # deleted: re-extracted below, as features that are missing
    integrity = {DB_FILE: parts.store.integrity(), FEATURES_DB: ["ok"] if lost else parts.features.integrity()}
    damaged = {name: lines for name, lines in integrity.items() if lines != ["ok"]}
    findings.append(Finding("database", not damaged, "; ".join(f"{name}: {'; '.join(lines[:SHOWN])}" for name, lines in damaged.items())
                            or f"{DB_FILE} and {FEATURES_DB} intact"))
    if damaged:
        return findings  # nothing else can be trusted; SQLite damage is not ours to rewrite
    rows = parts.store.images()

    broken = {r["id"]: f"{FEATURES_DB} is missing" for r in rows} if lost else _broken_features(engine, parts, rows)
    finding = Finding("features", not broken, f"{len(rows)} images, all readable" if not broken else
                      f"{len(broken)} of {len(rows)} images: " + _names([f"{r['path']} ({broken[r['id']]})" for r in rows if r["id"] in broken]))
    if lost and not repair:
        findings.append(finding)
        return findings  # nothing else can be checked without them
    if lost:
        parts.features.recreate()
    if repair and broken:
        lost = []
        for row in [r for r in rows if r["id"] in broken]:
            path = Path(row["root"], row["path"])
            try:
                unchanged = file_sha256(path) == row["sha256"]
            except OSError:
                unchanged = False
            if unchanged:
                mask = Path(row["root"], row["mask_path"]) if row["mask_path"] else None
                parts.features.save(row["sha256"], engine.extract(load_image(path), mask))
                finding.repaired.append(f"re-extracted {row['path']}")
            else:
                lost.append(row)
        for name in engine.forget(lost):
            finding.repaired.append(f"removed {name}: its features were lost and its file is gone or changed")
        rows = parts.store.images()
    findings.append(finding)

    problem = _vocabulary_problem(engine, parts, rows)
    finding = Finding("vocabulary", problem is None, problem or (f"{engine.quantiser.size} words" if engine.quantiser else "none (no images)"))
    if repair and problem and rows:
        engine.rebuild_vocabulary()
        finding.repaired.append(f"retrained from the stored features: {engine.quantiser.size} words")
    findings.append(finding)

    if finding.repaired:
        problem = _vocabulary_problem(engine, parts, rows)
    quantiser = engine.quantiser if problem is None else None
    unusable = problem is not None and bool(rows)  # histograms and vectors cannot be checked against it
    bad = _bad_histograms(engine, parts, rows, quantiser.size) if quantiser else []
    finding = Finding("histograms", not bad and not unusable, f"{len(rows) - len(bad)} of {len(rows)} current" if quantiser else
                      "not checked: the vocabulary is unusable (repair retrains it, then recomputes them)" if unusable else "none (no images)")
    if repair and bad:
        parts.store.set_words({r["id"]: quantiser.counts(parts.features.descriptors(r["sha256"])) for r in bad})
        finding.repaired.append(f"recomputed {len(bad)} from the stored features")
    findings.append(finding)

    if quantiser is not None:
        vectors_problem = _vectors_problem(engine, parts)
    elif unusable:  # only the files can be looked at; repair rebuilds them with the vocabulary
        vectors_problem = _checkpoint_files_problem(engine, parts) or "not checked: the vocabulary is unusable (repair rebuilds them with it)"
    else:
        vectors_problem = None
    finding = Finding("vectors", vectors_problem is None, vectors_problem or ("current" if rows else "none (no images)"))
    derived_changed = any(f.repaired for f in findings)
    if repair and (vectors_problem or derived_changed) and quantiser is not None:
        parts.first_stage.rebuild()
        finding.repaired.append("rebuilt from the histograms")
    findings.append(finding)

    findings.append(_links(engine, parts, len(rows), repair and quantiser is not None))

    unused, files = _orphans(engine, parts, parts.store.images())
    names = [f"{FEATURES_DB} row {sha}" for sha in unused] + [p.relative_to(engine.directory).as_posix() for p in files]
    finding = Finding("orphans", not names, "none" if not names else
                      f"{len(unused)} feature rows, {len(files)} files: " + _names(names))
    if repair and names:
        for sha in unused:
            parts.features.remove(sha)
        for path in files:
            path.unlink(missing_ok=True)
        finding.repaired.append(f"deleted {len(unused)} feature rows and {len(files)} files")
    findings.append(finding)
    return findings


def _links(engine: RetrievalEngine, parts: IndexParts, images: int, repair: bool) -> Finding:
    """The links between views (``rerank.links``): made for every image, unless the index has none."""
    if not engine.config.links:
        return Finding("links", True, "none (the index was built without links)")
    pending, snapshot = len(parts.store.unlinked_ids()), parts.store.info().get(SNAPSHOT_KEY)
    why = "the snapshot was taken during an update; updating this copy links them" if snapshot else "an update was cut short"
    finding = Finding("links", not pending or bool(snapshot), f"{parts.store.link_count()} between views" if not pending else
                      f"{pending} of {images} images not linked yet ({why})")
    if repair and pending:
        parts.linker.link_pending()
        finding.repaired.append(f"linked {pending} images to their views")
    return finding


def _checkpoint_files_problem(engine: RetrievalEngine, parts: IndexParts) -> str | None:
    """Whether the recorded vector checkpoint's files are there (their contents unchecked)."""
    info = parts.store.info()
    if "vectors_checkpoint" not in info:
        return "no vector checkpoint (an update was cut short)" if parts.store.histogrammed() else None
    missing = [p.name for p in vectors.files(engine.directory, int(info["vectors_checkpoint"])) if not p.is_file()]
    return f"the vector checkpoint {info['vectors_checkpoint']} is missing ({', '.join(missing)})" if missing else None


def _vectors_problem(engine: RetrievalEngine, parts: IndexParts) -> str | None:
    with_words = parts.store.histogrammed()
    if not parts.first_stage.checkpoint_current():
        return "no vector checkpoint for the current vocabulary (an update was cut short)" if with_words else None
    info = parts.store.info()
    try:
        loaded = vectors.load(engine.directory, parts.store, engine.quantiser.size, engine.config.encoding, info["vocabulary_file"])
    except UNREADABLE_ERRORS as err:
        return f"the vector checkpoint {info['vectors_checkpoint']} is unreadable ({str(err).splitlines()[0][:80]})"
    if loaded is None:
        return f"the vector checkpoint {info['vectors_checkpoint']} is missing or cannot be caught up"
    stored = len(loaded.index)
    return None if stored == with_words else f"the vectors hold {stored} images for {with_words} histograms"


__all__ = ["Finding", "check_index"]
