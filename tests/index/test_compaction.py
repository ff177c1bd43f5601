"""An index turning compact (``index.compaction``): when it happens, what it keeps, a rewrite
cut short, the conversion of a full index, and readers beside it. On the fake method, with
the thresholds lowered to fit its few keypoints, and "compact" meaning 4-byte codes (the
default's 32 sub-quantisers take ten times as long to train, on the same steps)."""

from __future__ import annotations

from dataclasses import replace

import pytest
from typer.testing import CliRunner

from dalf_retrieval.cli import app
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.index import codec, compaction, features_store
from dalf_retrieval.index.features_store import blob_codec
from dalf_retrieval.samples import make_sample_collection
from fake_method import FakeMethod

CONFIG = IndexConfig(method="fake", vocab_size=20, sample=2000, links=0)


@pytest.fixture
def collection(tmp_path, monkeypatch):
    monkeypatch.setenv("DALF_WEIGHTS", str(tmp_path / "no-weights-here.pth"))
    monkeypatch.setattr(compaction, "CODEC_AFTER", 1000)
    monkeypatch.setattr(codec, "MIN_TRAINING", 1000)
    monkeypatch.setattr(codec, "COMPACT_SPEC", "opq4x384")
    root = tmp_path / "db"
    make_sample_collection(root, objects_per_photo=2, views=2)
    return root


def layouts(engine: RetrievalEngine) -> list[int | None]:
    """Per stored image: the codec ident of its compact blob, None for a full one."""
    return [blob_codec(engine.parts().features.blob(r["sha256"])) for r in engine.parts().store.images()]


def top(engine: RetrievalEngine, query) -> list[str]:
    return [h.path for h in engine.query(query, k=3)]


def test_an_index_turns_compact_once_it_holds_enough_keypoints(tmp_path, collection):
    query = collection / "china_0" / "view1.png"
    engine = RetrievalEngine.create(tmp_path / "idx", CONFIG, FakeMethod())
    engine.add([collection / "china_0" / "view0.png"])  # a few hundred keypoints: stored in full
    assert layouts(engine) == [None] and "codec_file" not in engine.parts().store.info()
    engine.index_folder(collection)
    info = engine.parts().store.info()
    assert info["codec_file"] == engine.parts().features.codec.file_name and info["features_compacted"] == "1"
    assert layouts(engine) == [engine.parts().features.codec.ident] * 8
    for row in engine.parts().store.images():  # the best keypoints stored, as many recorded as extracted
        stored, extracted = engine.parts().features.load_counted(row["sha256"], (row["height"], row["width"]))
        assert extracted == row["n_keypoints"] and len(stored) == min(extracted, engine.parts().features.codec.keypoints)
    assert all(finding.ok for finding in engine.check())

    full = RetrievalEngine.create(tmp_path / "full", replace(CONFIG, stored_features="full"), FakeMethod())
    full.index_folder(collection)
    assert layouts(full) == [None] * 8 and top(engine, query)[0] == top(full, query)[0] == "china_0/view1.png"
    rows, compact_bytes = engine.parts().features.stored_bytes()
    assert compact_bytes < 0.5 * full.parts().features.stored_bytes()[1] and engine.summary()["stored_bytes_per_image"] == compact_bytes // rows
    full.close()

    (collection / "more").mkdir()  # an image added later is stored compact when committed
    (collection / "more" / "copy.png").write_bytes(query.read_bytes()[:-1] + b"\0")
    engine.index_folder(collection)
    assert layouts(engine) == [engine.parts().features.codec.ident] * 9
    reader = RetrievalEngine.open(tmp_path / "idx", FakeMethod())  # a reader decodes with the codec file
    assert top(reader, query) == top(engine, query)
    reader.close()
    engine.close()


def test_a_rewrite_cut_short_reads_and_is_finished_by_the_next_update(tmp_path, collection, monkeypatch):
    monkeypatch.setattr(features_store, "COMPACT_CHUNK", 3)
    query = collection / "china_0" / "view1.png"

    def interrupt(done, total, message):
        if message == "compacting the stored features":
            raise KeyboardInterrupt

    with RetrievalEngine.create(tmp_path / "idx", CONFIG, FakeMethod()) as engine:
        with pytest.raises(KeyboardInterrupt):
            engine.index_folder(collection, progress=interrupt)
    with RetrievalEngine.open(tmp_path / "idx", FakeMethod()) as reader:  # both layouts read
        assert reader.parts().store.info()["features_compacted"] == "0"
        assert sum(layout is None for layout in layouts(reader)) == 5
        assert top(reader, query)[0] == "china_0/view1.png"
    with RetrievalEngine.open(tmp_path / "idx", FakeMethod(), read_only=False) as engine:
        assert engine.index_folder(collection).unchanged  # nothing new: the update finishes the rewrite
        assert engine.parts().store.info()["features_compacted"] == "1" and None not in layouts(engine)
        assert all(finding.ok for finding in engine.check())


def test_a_full_index_is_converted_and_stays_compact(tmp_path, collection):
    full = replace(CONFIG, stored_features="full")
    with RetrievalEngine.create(tmp_path / "idx", full, FakeMethod()) as engine:
        engine.index_folder(collection)
        assert layouts(engine) == [None] * 8
        before = top(engine, collection / "china_0" / "view1.png")
    result = CliRunner().invoke(app, ["compact", "--index-dir", str(tmp_path / "idx"), "-q"])
    assert result.exit_code == 0 and result.output.startswith("8 images rewritten, stored features")
    with RetrievalEngine.open(tmp_path / "idx", FakeMethod(), read_only=False) as engine:
        assert engine.config.stored_features == "compact" and None not in layouts(engine)
        assert top(engine, collection / "china_0" / "view1.png")[0] == before[0]
        assert engine.compact() == 0  # nothing left to rewrite
        with pytest.raises(Exception, match="cannot be made full again"):
            engine.compact("full")
    result = CliRunner().invoke(app, ["compact", "--index-dir", str(tmp_path / "idx"), "--stored-features", "opq8x10"])
    assert result.exit_code == 1 and "compact already" in result.output


def test_stored_features_are_checked_before_an_index_is_made(tmp_path, collection):
    result = CliRunner().invoke(app, ["index", str(collection), "--index-dir", str(tmp_path / "idx"), "--method", "sift",
                                      "--stored-features", "opq3x10x"])
    assert result.exit_code == 1 and "unknown stored_features 'opq3x10x'" in result.output
    assert not (tmp_path / "idx").exists()
