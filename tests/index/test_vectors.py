"""The first-stage vectors kept in step with the database: checkpoints, the change log
replayed at O(changes), and the refresh policy."""

from __future__ import annotations

import numpy as np
import pytest

from dalf_retrieval.index import vectors as first_stage
from dalf_retrieval.index.bovw import encode, inverse_document_frequency
from dalf_retrieval.index.store import Store, encode_words, now

WORDS = 30


def _add(store: Store, count: int, seed: int) -> list[int]:
    rng = np.random.default_rng(seed)
    ids = []
    for n in range(count):
        key = f"{seed}-{n}.png"
        words = rng.integers(0, 4, WORDS).astype(np.uint32)
        ids.append(store.add_image({"path": key, "root": "/r", "label": "x", "width": 4, "height": 4, "n_keypoints": 9,
                                    "sha256": key, "indexed_at": now(), "words": encode_words(words)}))
    return ids


@pytest.fixture
def store(tmp_path):
    store = Store(tmp_path / "index.sqlite")
    store.set_info(generation=0, vocabulary_file="vocabulary-a.npy")
    yield store
    store.close()


def _all(store: Store) -> tuple[np.ndarray, np.ndarray]:
    parts = list(store.histograms(WORDS, chunk=7))  # several chunks
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def test_build_matches_a_direct_encoding_and_checkpoints(store, tmp_path):
    _add(store, 50, 0)
    built = first_stage.build(store, WORDS, "sqrt-tfidf", "exact", "vocabulary-a.npy")
    ids, counts = _all(store)
    np.testing.assert_allclose(built.idf, inverse_document_frequency(counts), rtol=1e-6)
    expected = encode(counts, "sqrt-tfidf", built.idf)
    scores, found = built.index.search(expected[3], 1)
    assert found[0] == ids[3] and scores[0] == pytest.approx(1.0, abs=1e-5)
    first_stage.save(built, tmp_path, store)
    assert store.changes(0, store.last_change()) == []  # the checkpoint holds them now
    loaded = first_stage.load(tmp_path, store, WORDS, "sqrt-tfidf", "vocabulary-a.npy")
    assert len(loaded.index) == 50 and loaded.seq == built.seq
    assert first_stage.load(tmp_path, store, WORDS, "sqrt-tfidf", "vocabulary-b.npy") is None  # another vocabulary


def test_changes_are_replayed_with_the_checkpoint_idf(store, tmp_path):
    first = _add(store, 50, 0)
    built = first_stage.build(store, WORDS, "sqrt-tfidf", "exact", "vocabulary-a.npy")
    first_stage.save(built, tmp_path, store)
    checkpoint = sorted(p.name for p in tmp_path.glob("vectors-*"))
    new = _add(store, 3, 1)
    store.remove_images(first[:2])
    assert first_stage.catch_up(built, store, WORDS, "sqrt-tfidf")
    assert len(built.index) == 51 and not built.stale(51, "exact")  # 4 changes of 50: under 10%
    _, counts = store.histograms_of(new, WORDS)
    vector = encode(counts[:1], "sqrt-tfidf", built.idf)  # the idf of the checkpoint, not a new one
    assert built.index.search(vector, 1)[1][0] == new[0]
    assert sorted(p.name for p in tmp_path.glob("vectors-*")) == checkpoint  # nothing rewritten
    reader = first_stage.load(tmp_path, store, WORDS, "sqrt-tfidf", "vocabulary-a.npy")
    assert len(reader.index) == 51 and set(first[:2]).isdisjoint(reader.index.search(vector, 60)[1])


def test_policy_rebuilds_on_drift_and_checkpoints_on_a_long_log(store, tmp_path):
    _add(store, 50, 0)
    built = first_stage.build(store, WORDS, "sqrt-tfidf", "exact", "vocabulary-a.npy")
    first_stage.save(built, tmp_path, store)
    assert not built.due_checkpoint(50)
    _add(store, 3, 1)
    first_stage.catch_up(built, store, WORDS, "sqrt-tfidf")
    assert built.due_checkpoint(53) and not built.stale(53, "exact")  # 3 changes > 5% of 53; growth 6%
    _add(store, 3, 2)
    first_stage.catch_up(built, store, WORDS, "sqrt-tfidf")
    assert built.stale(56, "exact")  # grown 12% since the idf was computed
    assert built.stale(56, "compressed")  # another kind


def test_a_reader_behind_a_newer_checkpoint_reloads(store, tmp_path):
    _add(store, 50, 0)
    reader = first_stage.build(store, WORDS, "sqrt-tfidf", "exact", "vocabulary-a.npy")
    writer = first_stage.build(store, WORDS, "sqrt-tfidf", "exact", "vocabulary-a.npy")
    _add(store, 5, 1)
    first_stage.catch_up(writer, store, WORDS, "sqrt-tfidf")
    first_stage.save(writer, tmp_path, store)  # drops the log the reader would need
    assert not first_stage.catch_up(reader, store, WORDS, "sqrt-tfidf")
    assert len(first_stage.load(tmp_path, store, WORDS, "sqrt-tfidf", "vocabulary-a.npy").index) == 55


def test_ids_are_never_reused(store):
    first = _add(store, 3, 0)
    store.remove_images([first[-1]])
    assert _add(store, 1, 1) == [first[-1] + 1]  # a log entry always names one image


def test_an_engine_update_appends_and_open_readers_catch_up(tmp_path):
    """Adding images to an index appends their vectors with the idf in force (no rebuild),
    and a reader opened before finds them on its next query."""
    from dalf_retrieval.engine import IndexConfig, RetrievalEngine
    from dalf_retrieval.samples import make_sample_collection

    db = tmp_path / "db"
    make_sample_collection(db / "old", objects_per_photo=4, views=4, size=(256, 192))
    writer = RetrievalEngine.create(tmp_path / "idx", IndexConfig(method="sift", vocab_size=20, sample=2000))
    writer.index_folder(db)
    idf, seq = writer.parts().first_stage.vectors().idf.copy(), writer.parts().first_stage.vectors().seq
    reader = RetrievalEngine.open(tmp_path / "idx")
    assert len(reader.query(db / "old" / "china_0" / "view0.png", k=100)) == 32
    new = make_sample_collection(db / "new", objects_per_photo=1, views=1, size=(320, 240))  # 2 of 34: under 10%
    writer.index_folder(db)
    after = writer.parts().first_stage.vectors()
    np.testing.assert_array_equal(after.idf, idf)  # appended with the idf in force
    assert after.seq == seq + 2 and len(after.index) == 34
    hits = reader.query(new[0], k=100)  # caught up from the log
    assert len(hits) == 34 and hits[0].path == "new/" + new[0].relative_to(db / "new").as_posix()
    reader.close()
    writer.close()
