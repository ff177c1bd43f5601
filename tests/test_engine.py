"""The retrieval engine: round trip, incremental updates, removal, vocabulary, edge cases.

The engine's behaviour is tested on OpenCV's SIFT, made by name and a few milliseconds an
image (the views of the sample collection are rotated and scaled: SIFT finds them). The
tests at the end run DALF, the product's method: one index end to end, and what only a DALF
index has (its weights and precision recorded and checked, a loaded extractor given)."""

from __future__ import annotations

import shutil
import sqlite3
from dataclasses import replace

import cv2
import numpy as np
import pytest
import sqlite_utils

from dalf_retrieval.samples import make_sample_collection as make_collection
from dalf_retrieval.index.bovw import inverse_document_frequency
from dalf_retrieval.index.directory import CREATING_FILE
from dalf_retrieval import engine as engine_module
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.index.migrations import NAMES as MIGRATION_NAMES
from dalf_retrieval.index.store import decode_words, encode_words
from dalf_retrieval.index.vocabulary import SAMPLES_PER_WORD, VOCABULARY_GROWTH
from dalf_retrieval.errors import (
    DamagedIndexError,
    IncompatibleIndexError,
    IndexNotFoundError,
    NoFeaturesError,
    RetrievalError,
    VocabularyError,
)


CONFIG = IndexConfig(method="sift", vocab_size=40, sample=2000)
DALF_CONFIG = replace(CONFIG, method="dalf")


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    root = tmp_path_factory.mktemp("db")
    make_collection(root)
    return root


@pytest.fixture(scope="module")
def built(collection, tmp_path_factory):
    """A SIFT index of the whole collection, built once; tests get a copy."""
    directory = tmp_path_factory.mktemp("index") / "idx"
    engine = RetrievalEngine.create(directory, CONFIG)
    engine.index_folder(collection)
    engine.close()
    return directory


@pytest.fixture
def engine(built, tmp_path):
    directory = tmp_path / "idx"
    shutil.copytree(built, directory)
    engine = RetrievalEngine.open(directory, read_only=False)  # SIFT is made by name
    yield engine
    engine.close()


def test_one_writer_at_a_time(engine):
    with pytest.raises(RetrievalError, match="another process is writing"):
        RetrievalEngine.open(engine.directory, read_only=False)
    RetrievalEngine.open(engine.directory).close()  # readers are welcome
    engine.close()
    RetrievalEngine.open(engine.directory, read_only=False).close()


def test_lost_vector_checkpoint_is_rebuilt(engine, collection):
    """Histograms committed but the vector checkpoint lost: queries still see every image,
    and the next indexing run writes a checkpoint again."""
    for checkpoint in engine.directory.glob("vectors-*"):
        checkpoint.unlink()
    reader = RetrievalEngine.open(engine.directory, feature_method=engine.method)
    assert len(reader.query(collection / "china_0" / "view1.png", k=100)) == 18
    engine.parts().first_stage.forget_vectors()
    engine.index_folder(collection)
    assert engine.parts().first_stage.checkpoint_current() and len(list(engine.directory.glob("vectors-*"))) == 2


def test_public_names():
    import dalf_retrieval

    assert dalf_retrieval.RetrievalEngine is RetrievalEngine and dalf_retrieval.IndexConfig is IndexConfig


def test_own_view_ranks_first(engine, collection):
    for path in sorted(collection.rglob("*.png")):
        plain = engine.query(path, k=3, rerank=0)
        assert plain[0].path == path.relative_to(collection).as_posix() and plain[0].verified is None
        assert plain[0].score == pytest.approx(1.0, abs=1e-3)  # stored descriptors are float16: a few change word
        hits = engine.query(path, k=3)
        assert hits[0].path == plain[0].path and [h.rank for h in hits] == [1, 2, 3]
        assert hits[0].verified > hits[1].verified >= 0
        assert hits[0].score == pytest.approx(hits[0].verified + 1.0, abs=1e-3)


def test_other_views_of_the_object_rank_high(engine, collection):
    correct = 0
    for path in sorted(collection.rglob("view0.png")):
        hits = engine.query(path, k=3)
        correct += all(h.label == path.parent.name for h in hits)
    assert correct >= 5  # of 6 objects: the two other views follow the query itself


def test_k_larger_than_index(engine):
    hits = engine.query(_any_image(engine), k=500)
    assert len(hits) == 18 and all(h.id > 0 for h in hits)
    assert len({h.id for h in hits}) == 18


def _any_image(engine):
    row = engine.parts().store.images()[0]
    return f"{row['root']}/{row['path']}"


def test_sqlite_contents(engine, collection):
    db = sqlite3.connect(engine.directory / "index.sqlite")
    db.row_factory = sqlite3.Row
    rows = db.execute("select * from images order by id").fetchall()
    assert len(rows) == 18
    first = rows[0]
    assert first["path"] == "china_0/view0.png" and first["label"] == "china_0"
    assert first["root"] == str(collection.resolve())
    assert (first["width"], first["height"]) == (256, 192)
    assert 0 < first["n_keypoints"] <= 1024
    import hashlib

    assert first["sha256"] == hashlib.sha256((collection / first["path"]).read_bytes()).hexdigest()
    assert first["mask_path"] is None and first["indexed_at"]
    info = dict(db.execute("select key, value from index_info").fetchall())
    assert info["vocab_size"] == "40" and info["encoding"] == "sqrt-tfidf" and "format_version" not in info
    assert info["method"] == "sift" and info["precision"] == "float32"  # SIFT has one precision
    assert info["method_identity"] == f"opencv{cv2.__version__}" and "weights_sha256" not in info and info["package_version"]


def test_images_are_committed_in_batches(engine, collection, tmp_path, monkeypatch):
    from dalf_retrieval import ingest
    from dalf_retrieval.index.features_store import FeatureStore

    extra = tmp_path / "extra" / "shifted"
    extra.mkdir(parents=True)
    image = cv2.imread(str(collection / "flower_0" / "view1.png"))
    for n in range(5):
        cv2.imwrite(str(extra / f"{n}.png"), np.roll(image, 9 * (n + 1), axis=1))
    shutil.copy(extra / "0.png", extra / "0b.png")  # the same content, in the same batch as its original
    save_many, batches = FeatureStore.save_many, []

    def recorded(self, items):
        batches.append([sha for sha, _ in items])
        return save_many(self, items)

    monkeypatch.setattr(ingest, "COMMIT_IMAGES", 2)
    monkeypatch.setattr(FeatureStore, "save_many", recorded)
    report = engine.add(sorted(extra.iterdir()), root=tmp_path / "extra")
    assert report.added == [f"shifted/{n}.png" for n in range(5)]
    assert report.skipped == {"shifted/0b.png": "duplicate of shifted/0.png"}
    assert [len(b) for b in batches] == [2, 2, 1]  # one features transaction a batch
    rows = {r["path"]: r for r in engine.parts().store.images()}
    assert [rows[f"shifted/{n}.png"]["sha256"] for n in range(5)] == [sha for b in batches for sha in b]
    assert engine.query(extra / "3.png", k=1)[0].path == "shifted/3.png"


def test_a_touched_file_is_hashed_once(engine, collection, monkeypatch):
    import os

    from dalf_retrieval import ingest
    from dalf_retrieval.scan import entry_for

    path = collection / "flower_0" / "view1.png"
    before = path.stat()
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns + 10**9))  # the same content, a newer time
    try:
        real, hashed = ingest.file_sha256, []
        monkeypatch.setattr(ingest, "file_sha256", lambda p: hashed.append(p) or real(p))
        entry = entry_for(path, collection.resolve())
        assert engine.pending([entry], collection) == [] and len(hashed) == 1  # unchanged: hashed, stat recorded
        assert engine.pending([entry], collection) == [] and len(hashed) == 1  # then the stat alone tells
        assert engine.add([path], root=collection).unchanged == ["flower_0/view1.png"] and len(hashed) == 1
    finally:
        os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))


def test_incremental_add_and_change(engine, collection, tmp_path):
    extra = tmp_path / "extra" / "flower_9"
    extra.mkdir(parents=True)
    shutil.copy(collection / "flower_0" / "view1.png", extra / "a.png")
    # the copy is the same photo: reported as a duplicate, not indexed twice
    report = engine.add([extra / "a.png"], root=tmp_path / "extra")
    assert report.skipped == {"flower_9/a.png": "duplicate of flower_0/view1.png"}
    image = cv2.imread(str(collection / "flower_0" / "view1.png"))
    cv2.imwrite(str(extra / "a.png"), cv2.flip(image, 1))
    report = engine.add([extra / "a.png"], root=tmp_path / "extra")
    assert report.added == ["flower_9/a.png"]
    before = {r["path"]: r["id"] for r in engine.parts().store.images()}
    again = engine.index_folder(collection)
    assert again.added == [] and len(again.unchanged) == 18
    assert engine.query(extra / "a.png", k=1)[0].path == "flower_9/a.png"
    # a changed file is re-indexed under a new id, the others keep theirs
    changed = collection / "china_2" / "view2.png"
    original = changed.read_bytes()
    try:
        cv2.imwrite(str(changed), cv2.GaussianBlur(cv2.imread(str(changed)), (3, 3), 0))
        report = engine.index_folder(collection)
        assert report.added == ["china_2/view2.png"]
        after = {r["path"]: r["id"] for r in engine.parts().store.images()}
        assert after["china_2/view2.png"] != before["china_2/view2.png"]
        assert {k: v for k, v in after.items() if k != "china_2/view2.png"} == {
            k: v for k, v in before.items() if k != "china_2/view2.png"
        }
    finally:
        changed.write_bytes(original)


def test_remove_keeps_ids_and_idf(engine):
    before = {r["path"]: r["id"] for r in engine.parts().store.images()}
    removed = engine.remove(["china_0/view0.png", "flower_1/view2.png"])
    assert sorted(removed) == ["china_0/view0.png", "flower_1/view2.png"]
    after = {r["path"]: r["id"] for r in engine.parts().store.images()}
    assert after == {k: v for k, v in before.items() if k not in removed}
    vectors = engine.parts().first_stage.vectors()
    ids, counts = engine.parts().store.histograms_of(list(after.values()), 40)
    np.testing.assert_allclose(vectors.idf, inverse_document_frequency(counts))  # 2 of 18: past the 10% refresh
    assert len(vectors.index) == 16 and set(ids.tolist()) == set(after.values())
    reopened = RetrievalEngine.open(engine.directory, feature_method=engine.method)
    hits = reopened.query(_any_image(engine), k=100)
    assert {h.id for h in hits} == set(after.values())
    with pytest.raises(RetrievalError, match="not in the index: nope.png"):
        engine.remove(["nope.png"])


def test_rebuild_vocabulary_needs_no_extraction(engine, collection):
    class NoExtraction:
        def extract(self, *args, **kwargs):
            raise AssertionError("rebuild_vocabulary must not re-extract")

    old_file = engine.parts().store.info()["vocabulary_file"]
    old = np.load(engine.directory / old_file)
    engine.parts().first_stage.config = replace(engine.parts().first_stage.config, seed=1)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(engine_module, "bounded_features", NoExtraction().extract)  # the engine's one way to extract
        engine.rebuild_vocabulary()
    new_file = engine.parts().store.info()["vocabulary_file"]
    assert new_file != old_file and not (engine.directory / old_file).exists()
    assert not np.allclose(np.load(engine.directory / new_file), old)
    assert engine.query(collection / "china_1" / "view1.png", k=1)[0].path == "china_1/view1.png"


def test_zero_keypoint_image_and_featureless_query(engine, tmp_path):
    flat = tmp_path / "flat" / "blank"
    flat.mkdir(parents=True)
    cv2.imwrite(str(flat / "gray.png"), np.full((96, 128, 3), 128, np.uint8))
    mask = np.zeros((96, 128), np.uint8)
    cv2.imwrite(str(flat / "gray.mask.png"), mask)
    report = engine.add([flat / "gray.png"], root=tmp_path / "flat")
    assert report.added == ["blank/gray.png"]
    row = engine.parts().store.image(str((tmp_path / "flat").resolve()), "blank/gray.png")
    assert row["n_keypoints"] == 0 and row["mask_path"] == "blank/gray.mask.png"
    assert not decode_words(row["words"], engine.quantiser.size).any()
    index = engine.parts().first_stage.vectors().index
    vectors = np.stack([index.index.reconstruct(r["id"]) for r in engine.parts().store.images()])
    assert np.isfinite(vectors).all() and not index.index.reconstruct(row["id"]).any()
    with pytest.raises(NoFeaturesError, match="gray.png: no SIFT keypoints"):
        engine.query(flat / "gray.png", mask=flat / "gray.mask.png")


def test_query_uses_the_mask_beside_the_file(engine, collection, tmp_path):
    """A query file's <stem>.mask.png applies as it does when indexing."""
    image = cv2.imread(str(collection / "china_1" / "view1.png"))
    cv2.imwrite(str(tmp_path / "q.png"), image)
    full = engine.query(tmp_path / "q.png", k=1)[0]
    mask = np.zeros(image.shape[:2], np.uint8)
    mask[40:150, 190:240] = 255  # a part: fewer keypoints, a different histogram
    cv2.imwrite(str(tmp_path / "q.mask.png"), mask)
    beside = engine.query(tmp_path / "q.png", k=1)[0]
    explicit = engine.query(tmp_path / "q.png", k=1, mask=mask)[0]
    assert beside == explicit and beside.score < full.score


def test_vocabulary_grows_with_the_collection(collection, tmp_path):
    engine = RetrievalEngine.create(tmp_path / "idx", replace(CONFIG, vocab_size=200))
    with pytest.raises(VocabularyError, match="no vocabulary yet"):
        engine.query(collection / "china_0" / "view0.png")
    engine.add([collection / "china_0" / "view0.png"], root=collection)
    first = engine.quantiser.size
    assert first == engine.parts().first_stage.vocabulary_size() == engine.parts().store.images()[0]["n_keypoints"] // SAMPLES_PER_WORD
    for path in sorted(collection.rglob("view*.png"))[1:]:
        before = engine.quantiser.size
        engine.add([path], root=collection)
        supported = engine.parts().first_stage.vocabulary_size()  # retrained once twice as large or full: O(log) retrains
        grown = supported >= VOCABULARY_GROWTH * before or supported == 200
        assert engine.quantiser.size == (supported if grown else before)
    assert engine.quantiser.size == 200  # the collection supports the full size
    assert engine.query(collection / "china_0" / "view0.png", k=1)[0].path == "china_0/view0.png"


def test_validation_names_the_setting(tmp_path):
    with pytest.raises(RetrievalError, match="need at least 50000 sampled descriptors .* got sample=5000"):
        RetrievalEngine.create(tmp_path / "idx", IndexConfig(vocab_size=5000, sample=5000))


def test_sparse_histograms():
    counts = np.zeros(2000, np.uint32)
    counts[[3, 77, 1999]] = [5, 1, 2]
    blob = encode_words(counts)
    assert len(blob) == 4 + 3 * 8 and np.array_equal(decode_words(blob, 2000), counts)
    with pytest.raises(ValueError, match="not a histogram blob"):
        decode_words(counts.astype("<u4").tobytes(), 2000)  # a dense blob (before the first release): refused
    assert not decode_words(encode_words(np.zeros(10, np.uint32)), 10).any()


def test_open_errors(built, tmp_path):
    with pytest.raises(IndexNotFoundError, match="no index here"):
        RetrievalEngine.open(tmp_path / "none")
    copy = tmp_path / "idx"
    shutil.copytree(built, copy)

    class OtherBuild:  # SIFT of another OpenCV: the same name, other features
        name = engine_name = "sift"
        identity, top_k = "opencv0.0.0-other", CONFIG.top_k

    with pytest.raises(IncompatibleIndexError, match=r"built with sift from opencv.*, not opencv0\.0\.0"):
        RetrievalEngine.open(copy, feature_method=OtherBuild())
    with pytest.raises(IncompatibleIndexError, match="vocab_size=40"):
        RetrievalEngine.open_or_create(copy, vocab_size=300)
    with pytest.raises(IncompatibleIndexError, match="precision=float32"):
        RetrievalEngine.open_or_create(copy, precision="bfloat16")
    reopened = RetrievalEngine.open_or_create(copy, precision="float32")
    assert reopened.config == replace(CONFIG, precision="float32")
    reopened.close()
    db = sqlite3.connect(copy / "index.sqlite")
    db.execute("insert into migrations (name) values ('m099_from_the_future')")
    db.commit()
    db.close()
    for read_only in (True, False):
        with pytest.raises(IncompatibleIndexError, match="m099_from_the_future.*a newer version made it"):
            RetrievalEngine.open(copy, read_only=read_only)


def _data_files(directory):
    """Every file's bytes, except SQLite's WAL side files, which any WAL reader creates."""
    return {
        p.relative_to(directory): p.read_bytes()
        for p in directory.rglob("*")
        if p.is_file() and not p.name.endswith(("-shm", "-wal"))
    }


def test_query_never_writes(built, collection, tmp_path):
    copy = tmp_path / "idx"
    shutil.copytree(built, copy)
    before = _data_files(copy)
    engine = RetrievalEngine.open(copy)
    assert engine.query(collection / "china_0" / "view1.png", k=5)[0].path == "china_0/view1.png"
    engine.close()
    assert _data_files(copy) == before
    with pytest.raises(RetrievalError, match="read-only"):
        RetrievalEngine.open(copy).remove(["china_0/view0.png"])


def test_bad_query_arguments(engine):
    with pytest.raises(RetrievalError, match="k must be positive"):
        engine.query(_any_image(engine), k=0)
    with pytest.raises(RetrievalError, match="encoding"):
        RetrievalEngine.create(engine.directory.parent / "x", IndexConfig(encoding="bm25"))


def test_mask_margin_keeps_keypoints_off_the_mask_border(collection, tmp_path):
    from dalf_retrieval.methods import make_method

    folder = tmp_path / "masked" / "obj"
    folder.mkdir(parents=True)
    image = cv2.imread(str(collection / "china_0" / "view0.png"))
    cv2.imwrite(str(folder / "a.png"), image)
    mask = np.zeros(image.shape[:2], np.uint8)
    mask[40:150, 60:200] = 255
    cv2.imwrite(str(folder / "a.mask.png"), mask)
    counts = {}
    for margin in (0, 20):
        engine = RetrievalEngine.create(tmp_path / f"idx{margin}", replace(CONFIG, vocab_size=5, sample=50, mask_margin=margin))
        engine.index_folder(tmp_path / "masked")
        counts[margin] = engine.parts().store.images()[0]["n_keypoints"]
        engine.close()
    inner = np.zeros_like(mask)
    inner[60:130, 80:180] = 255
    expected = len(make_method("sift", top_k=CONFIG.top_k).extract(image[:, :, ::-1], inner > 0))
    assert counts[20] == expected < counts[0]


def test_links_and_files_outside_the_root(engine, collection, tmp_path):
    linked = tmp_path / "linked" / "obj"
    linked.mkdir(parents=True)
    target = tmp_path / "elsewhere.png"
    image = cv2.flip(cv2.imread(str(collection / "china_2" / "view0.png")), 0)
    cv2.imwrite(str(target), image)
    (linked / "view.png").symlink_to(target)
    report = engine.index_folder(tmp_path / "linked")
    assert report.added == ["obj/view.png"]  # keyed where the link is
    with pytest.raises(RetrievalError, match="elsewhere.png: not inside"):
        engine.add([target], root=tmp_path / "linked")


def test_a_reader_sees_changes_made_by_a_writer(engine, collection):
    reader = RetrievalEngine.open(engine.directory, feature_method=engine.method)
    query = collection / "china_0" / "view1.png"
    assert len(reader.query(query, k=100)) == 18
    engine.remove(["china_0/view1.png"])
    hits = reader.query(query, k=100)
    assert len(hits) == 17 and "china_0/view1.png" not in [h.path for h in hits]
    reader.close()


def test_interrupted_creation_is_not_an_index(tmp_path):
    from dalf_retrieval.index.store import Store

    (tmp_path / "idx").mkdir()
    Store(tmp_path / "idx" / "index.sqlite").close()  # tables made, the description never written
    with pytest.raises(DamagedIndexError, match="not a dalf-retrieval index"):  # no marker: not ours to remove
        RetrievalEngine.open(tmp_path / "idx")
    (tmp_path / "idx" / CREATING_FILE).touch()  # as create leaves it when cut short
    with pytest.raises(IndexNotFoundError, match="cut short"):
        RetrievalEngine.open(tmp_path / "idx")
    RetrievalEngine.create(tmp_path / "idx", CONFIG).close()
    RetrievalEngine.open(tmp_path / "idx").close()


@pytest.mark.parametrize("name", ["sift", "orb"])
def test_other_methods_index_and_query(name, collection, tmp_path):
    engine = RetrievalEngine.create(tmp_path / "idx", replace(CONFIG, method=name))
    engine.index_folder(collection)
    assert engine.summary()["method"] == name and engine.summary()["precision"] == "float32"
    hits = engine.query(collection / "china_1" / "view1.png", k=3)
    assert hits[0].path == "china_1/view1.png"
    engine.close()
    reopened = RetrievalEngine.open(tmp_path / "idx")
    assert reopened.method.engine_name == name and reopened.query(collection / "china_1" / "view1.png", k=1)[0].path == "china_1/view1.png"


def test_an_index_refuses_another_method(built, tmp_path):
    from dalf_retrieval.methods import make_method

    copy = tmp_path / "idx"
    shutil.copytree(built, copy)
    with pytest.raises(IncompatibleIndexError, match="built with sift features, not orb"):
        RetrievalEngine.open(copy, feature_method=make_method("orb", top_k=CONFIG.top_k))
    with pytest.raises(IncompatibleIndexError, match="method=sift"):
        RetrievalEngine.open_or_create(copy, method="orb")


def test_precomputed_features_give_the_same_index(built, collection, tmp_path):
    """add_features / query of features (the benchmark's way in) against index_folder / query of a file."""
    from dalf_model.image_io import load_image
    from dalf_retrieval.scan import scan_images

    reference = RetrievalEngine.open(built)
    engine = RetrievalEngine.create(tmp_path / "idx", CONFIG)
    entries = scan_images(collection)
    features = {e.key: engine.extract(load_image(e.path), e.mask) for e in entries}
    with pytest.raises(RetrievalError, match="no features given for"):
        engine.add_features(entries, {}, collection)
    report = engine.add_features(entries, features, collection)
    assert len(report.added) == len(entries) == reference.summary()["images"]
    query = entries[3]
    expected = [(h.path, round(h.score, 5)) for h in reference.query(query.path, k=5, refine=False)]
    assert [(h.path, round(h.score, 5)) for h in engine.query(features[query.key], k=5)] == expected
    with pytest.raises(NoFeaturesError, match="no SIFT keypoints"):
        engine.query(features[query.key].empty(features[query.key].image_size), k=5)


# files removed on purpose, exclusion patterns, exclude-self, listing, labels, typed summary ---------------------------
ORB = IndexConfig(method="orb", vocab_size=20, sample=1000)


@pytest.fixture
def small(tmp_path):
    """A fresh ORB index (quick) of a small collection with one image directly at its root."""
    root = tmp_path / "db"
    make_collection(root, objects_per_photo=2, views=2)
    cv2.imwrite(str(root / "loose.png"), cv2.imread(str(root / "china_0" / "view0.png"))[:, ::-1])
    engine = RetrievalEngine.create(tmp_path / "idx", ORB)
    engine.index_folder(root)
    yield engine, root
    engine.close()


def test_a_removed_file_stays_out_until_asked_for(small):
    engine, root = small
    assert engine.remove([root / "china_0" / "view1.png", "loose.png"]) == ["china_0/view1.png", "loose.png"]
    assert [r.path for r in engine.removed()] == ["china_0/view1.png", "loose.png"]
    assert engine.removed()[1].absolute_path == str(root.resolve() / "loose.png") and engine.removed()[1].removed_at
    again = engine.index_folder(root)
    assert again.added == [] and again.excluded == ["china_0/view1.png", "loose.png"] and len(again.unchanged) == 7
    assert "loose.png" not in {r["path"] for r in engine.parts().store.images()}
    restored = engine.restore(["loose.png"])  # by key, or by path as below
    assert restored.added == ["loose.png"] and [r.path for r in engine.removed()] == ["china_0/view1.png"]
    with pytest.raises(RetrievalError, match="not removed from the index: loose.png"):
        engine.restore(["loose.png"])
    everything = engine.index_folder(root, include_removed=True)
    assert everything.added == ["china_0/view1.png"] and everything.excluded == [] and engine.removed() == []
    engine.remove([root / "china_1" / "view0.png"])
    assert engine.add([root / "china_1" / "view0.png"], root=root).added == ["china_1/view0.png"]  # added by name: welcome again
    assert engine.removed() == []


def test_a_removal_is_forgotten_once_the_file_is_gone(small):
    engine, root = small
    engine.remove([root / "flower_1" / "view0.png"])
    (root / "flower_1" / "view0.png").unlink()
    report = engine.index_folder(root)
    assert report.excluded == [] and report.removed == [] and engine.removed() == []
    engine.remove([root / "flower_1" / "view1.png"])
    engine.index_folder(root, prune=False)
    assert [r.path for r in engine.removed()] == ["flower_1/view1.png"]  # the file is there: still out
    engine.remove([root / "china_1" / "view1.png"], keep_out=False)  # forgotten only: the next run adds it again
    assert [r.path for r in engine.removed()] == ["flower_1/view1.png"] and engine.index_folder(root).added == ["china_1/view1.png"]


def test_exclusion_patterns():
    from dalf_retrieval.scan import check_patterns, matches_pattern

    assert matches_pattern("a/thumbs/x.png", ["thumbs"]) and matches_pattern("x.tif", ["*.tif"]) and matches_pattern("a/b/x.tif", ["*.tif"])
    assert not matches_pattern("a/thumbsup/x.png", ["thumbs"]) and not matches_pattern("x.TIF", ["*.tif"])
    assert matches_pattern("raw/2019-05/x.png", ["raw/2019-*"]) and matches_pattern("raw/2019-05/x.png", ["/raw/2019-05/"])
    assert not matches_pattern("old/raw/2019-05/x.png", ["raw/2019-*"]) and matches_pattern("raw/x.png", ["raw/x.png"])
    with pytest.raises(RetrievalError, match="pattern '/' matches no name"):
        check_patterns(["*.png", "/"])


def test_patterns_leave_files_out_and_keep_indexed_ones(small, tmp_path):
    engine, root = small
    fresh = RetrievalEngine.create(tmp_path / "fresh", ORB)
    report = fresh.index_folder(root, exclude=["flower_*", "loose.png"])
    assert sorted(report.added) == ["china_0/view0.png", "china_0/view1.png", "china_1/view0.png", "china_1/view1.png"]
    assert report.excluded == ["flower_0/view0.png", "flower_0/view1.png", "flower_1/view0.png", "flower_1/view1.png", "loose.png"]
    assert fresh.removed() == []  # a pattern is for the run it is given to: nothing recorded
    fresh.close()
    kept = engine.index_folder(root, exclude=["flower_0"])
    assert kept.removed == [] and kept.excluded == ["flower_0/view0.png", "flower_0/view1.png"]
    assert engine.summary()["images"] == 9  # left out is not removed
    with pytest.raises(RetrievalError, match="matches no name"):
        engine.index_folder(root, exclude=[""])


def test_exclude_self_leaves_the_query_out_and_keeps_k(small, tmp_path):
    engine, root = small
    query = root / "china_0" / "view0.png"
    own = engine.identical(query)
    assert len(own) == 1 and engine.query(query, k=3)[0].id in own
    hits = engine.query(query, k=3, exclude=own)
    assert len(hits) == 3 and own.isdisjoint(h.id for h in hits) and [h.rank for h in hits] == [1, 2, 3]
    plain = engine.query(query, k=3, exclude=own, rerank=0, expand=False)
    assert len(plain) == 3 and own.isdisjoint(h.id for h in plain)
    assert len(engine.query(query, k=100, exclude=own)) == 8  # all the others
    copy = tmp_path / "elsewhere.png"
    shutil.copy(query, copy)
    assert engine.identical(copy) == own == engine.identical(query.read_bytes())  # byte-identical content
    link = tmp_path / "link"
    link.symlink_to(root)
    assert engine.identical(link / "china_0" / "view0.png") == own
    cv2.imwrite(str(tmp_path / "other.png"), cv2.imread(str(query))[:, :, ::-1])
    assert engine.identical(tmp_path / "other.png") == set() and engine.identical(tmp_path / "missing.png") == set()
    expanded = engine.query(query, k=3, exclude=own, expand=True)
    assert len(expanded) == 3 and own.isdisjoint(h.id for h in expanded)


def test_listing_reads_page_by_page(small, monkeypatch):
    engine, root = small
    pages = []
    rows_where = sqlite_utils.db.Table.rows_where

    def counted(table, *args, **kwargs):
        pages.append(kwargs.get("limit"))
        return rows_where(table, *args, **kwargs)

    monkeypatch.setattr(sqlite_utils.db.Table, "rows_where", counted)
    listed = list(engine.parts().store.iter_images(chunk=4))
    assert [r["id"] for r in listed] == list(range(1, 10)) and pages == [4, 4, 4] and "words" not in listed[0]
    images = list(engine.images())
    loose = next(i for i in images if i.path == "loose.png")
    assert loose.label == "loose.png" and loose.absolute_path == str(root.resolve() / "loose.png")
    assert loose.keypoints > 0 and (loose.width, loose.height) == (256, 192) and loose.indexed_at
    assert images[0].label == "china_0"


def test_images_at_the_root_are_labelled_by_name(small):
    from dalf_retrieval.scan import label_for

    assert label_for("loose.png") == "loose.png" and label_for("a/b/c.png") == "a/b" and label_for("a/c.png") == "a"
    engine, root = small
    assert engine.query(root / "loose.png", k=1)[0].label == "loose.png"
    assert engine.summary()["labels"] == 5 and {i.label for i in engine.images()} >= {"loose.png"}


def test_summary_numbers_are_numbers(small):
    engine, _ = small
    summary = engine.summary()
    for key in ("images", "labels", "keypoints", "removed", "skipped", "vocabulary", "disk_bytes",
                "vocab_size", "sample", "top_k", "seed", "mask_margin", "max_side", "last_image_id", "vectors_checkpoint"):
        assert type(summary[key]) is int, key
    assert summary["schema"] == MIGRATION_NAMES[-1] and summary["vocab_size"] == 20 and summary["images"] == 9
    assert isinstance(summary["method_identity"], str) and isinstance(summary["created_at"], str)


# DALF, the product's method: the only tests here that run the network ----------------------------------------------
@pytest.fixture(scope="module")
def dalf_built(tmp_path_factory, extractor):
    """A DALF index (the session's float32 extractor given, as a loaded extractor) of a small
    collection: 2 objects per photo, 2 views each; built once, never written to after."""
    root = tmp_path_factory.mktemp("dalf-db")
    make_collection(root, objects_per_photo=2, views=2)
    directory = tmp_path_factory.mktemp("dalf-index") / "idx"
    engine = RetrievalEngine.create(directory, DALF_CONFIG, extractor)
    report = engine.index_folder(root)
    engine.close()
    return directory, root, report


def test_dalf_end_to_end(dalf_built, extractor):
    """Index with DALF, query: the right hit first and confident, the object's other view
    next; the extractor's precision and weights recorded."""
    directory, root, report = dalf_built
    assert len(report.added) == 8 and not report.skipped
    engine = RetrievalEngine.open(directory, feature_method=extractor)
    info = engine.parts().store.info()
    assert info["method"] == "dalf" and info["precision"] == "float32"  # the fixture's exact extractor
    assert info["weights_sha256"] == info["method_identity"] == extractor.weights_sha256 and len(info["weights_sha256"]) == 64
    assert all(0 < r["n_keypoints"] <= 1024 for r in engine.parts().store.images())
    for query in (root / "china_0" / "view1.png", root / "flower_1" / "view0.png"):
        hits = engine.query(query, k=3)
        assert hits[0].path == query.relative_to(root).as_posix() and hits[0].confident
        assert hits[0].verified > hits[1].verified and hits[1].label == query.parent.name  # the other view follows
    engine.close()


def test_a_dalf_index_checks_the_weights_and_precision(dalf_built, extractor, tmp_path):
    from dalf_retrieval.methods import make_method

    directory, _, _ = dalf_built
    copy = tmp_path / "idx"
    shutil.copytree(directory, copy)

    class OtherModel:
        name = engine_name = "dalf"
        identity, top_k = "0" * 64, CONFIG.top_k

    with pytest.raises(IncompatibleIndexError, match="built with model weights"):
        RetrievalEngine.open(copy, feature_method=OtherModel())
    with pytest.raises(IncompatibleIndexError, match="precision=float32"):
        RetrievalEngine.open_or_create(copy, feature_method=extractor, precision="bfloat16")
    reopened = RetrievalEngine.open_or_create(copy, feature_method=extractor, precision="float32")
    assert reopened.config == replace(DALF_CONFIG, precision="float32")
    reopened.close()
    with pytest.raises(IncompatibleIndexError, match="built with dalf features, not sift"):
        RetrievalEngine.open(copy, feature_method=make_method("sift", top_k=CONFIG.top_k))


def test_weights_are_loaded_from_the_given_checkpoint(dalf_built, weights_path, tmp_path, monkeypatch):
    from dalf_model.errors import WeightsError

    built, collection, _ = dalf_built
    monkeypatch.delenv("DALF_WEIGHTS", raising=False)
    reader = RetrievalEngine.open(built, weights=tmp_path / "missing.pth")
    assert reader.summary()["images"] == 8  # no model needed
    with pytest.raises(WeightsError, match="missing.pth: weights file not found"):
        reader.query(collection / "china_0" / "view0.png")
    reader = RetrievalEngine.open(built, weights=weights_path)
    assert reader.query(collection / "china_0" / "view0.png", k=1)[0].path == "china_0/view0.png"


def test_unreadable_files_are_skipped_and_recorded(dalf_built, extractor, tmp_path):
    """DALF refuses images under 32 pixels a side (before running the network): the engine
    skips them and records why, as it does files that are no image at all."""
    directory, _, _ = dalf_built
    shutil.copytree(directory, tmp_path / "idx")
    engine = RetrievalEngine.open(tmp_path / "idx", feature_method=extractor, read_only=False)
    folder = tmp_path / "bad" / "x"
    folder.mkdir(parents=True)
    (folder / "broken.jpg").write_bytes(b"not a jpeg")
    cv2.imwrite(str(folder / "tiny.png"), np.zeros((10, 10, 3), np.uint8))
    report = engine.add(sorted(folder.iterdir()), root=tmp_path / "bad")
    assert report.skipped["x/broken.jpg"] == "not a readable image"
    assert "too small" in report.skipped["x/tiny.png"]
    assert {r["path"] for r in engine.parts().store.skipped()} == {"x/broken.jpg", "x/tiny.png"}
    engine.close()
