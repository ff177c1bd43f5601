"""A corpus of bad files: each one is indexed or recorded as skipped with its reason, and the
run goes on to index every good image."""

from __future__ import annotations

import os
import struct
import zlib

import cv2
import numpy as np
import pytest

from typer.testing import CliRunner

from dalf_retrieval.cli import app
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.samples import make_sample_collection

runner = CliRunner()


def header_only_png(path, width: int, height: int) -> None:
    """A PNG whose header claims ``width`` x ``height`` pixels, with no image data behind it."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b""))


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus")
    good = make_sample_collection(root / "good", 1, 2, (256, 192))
    photo = cv2.imread(str(good[0]))
    bad = root / "bad"
    bad.mkdir()
    (bad / "zero.png").write_bytes(b"")
    encoded = good[0].read_bytes()
    (bad / "truncated.png").write_bytes(encoded[: len(encoded) // 3])
    (bad / "text.jpg").write_text("this is not a JPEG")
    cv2.imwrite(str(bad / "one_pixel.png"), photo[:1, :1])
    header_only_png(bad / "huge.png", 12000, 9000)  # over our limit, under Pillow's
    header_only_png(bad / "bomb.png", 60000, 60000)
    cv2.imwrite(str(bad / "deep16.png"), (photo.astype(np.uint16) * 257))
    cv2.imwrite(str(bad / "alpha.png"), cv2.cvtColor(photo, cv2.COLOR_BGR2BGRA))
    cv2.imwrite(str(bad / "wrong_mask.png"), photo)
    cv2.imwrite(str(bad / "wrong_mask.mask.png"), np.full((10, 10), 255, np.uint8))
    with open(bad / "ünïcödé_猫.png", "wb") as out:  # OpenCV's imwrite does not take every name
        out.write(cv2.imencode(".png", cv2.flip(photo, 1))[1].tobytes())
    with open(os.fsencode(bad) + b"/caf\xe9.png", "wb") as out:  # Latin-1, not UTF-8: SQLite cannot store the name
        out.write(cv2.imencode(".png", cv2.flip(photo, 0))[1].tobytes())
    (bad / "loop").mkdir()
    os.symlink("..", bad / "loop" / "up")  # a folder link back up: must not recurse forever
    return root


def test_every_bad_file_ends_indexed_or_skipped_with_a_reason(corpus, extractor, tmp_path):
    engine = RetrievalEngine.create(tmp_path / "idx", IndexConfig(vocab_size=20, sample=1000), extractor)
    report = engine.index_folder(corpus)
    skipped = report.skipped
    good = {p.relative_to(corpus).as_posix() for p in (corpus / "good").rglob("*.png")}
    assert set(report.added) == good | {"bad/deep16.png", "bad/alpha.png", "bad/ünïcödé_猫.png"}
    assert skipped["bad/zero.png"] == "not a readable image"
    assert skipped["bad/text.jpg"] == "not a readable image"
    assert skipped["bad/truncated.png"] == "not a readable image"
    assert "too small" in skipped["bad/one_pixel.png"]
    assert "12000 x 9000 pixels is more than the 100,000,000" in skipped["bad/huge.png"]
    assert "decompression bomb" in skipped["bad/bomb.png"]
    assert "mask" in skipped["bad/wrong_mask.png"] and "10 x 10" in skipped["bad/wrong_mask.png"]
    assert skipped["bad/caf\\xe9.png"] == "its name is not valid UTF-8; rename the file to index it"  # shown escaped
    assert len(skipped) == 8 and len(report.added) == len(good) + 3  # the link loop added nothing twice, nor hung
    assert {r["path"] for r in engine.parts().store.skipped()} == set(skipped)
    hits = engine.query(corpus / "good" / "flower_0" / "view0.png", k=3)
    assert hits[0].path == "good/flower_0/view0.png"
    engine.close()


def test_a_name_that_is_not_utf8_is_skipped_by_the_command_line_and_named_escaped(tmp_path):
    folder = tmp_path / "photos"
    good = make_sample_collection(folder, 1, 1, (256, 192))[0]  # one view of each of two photos
    misnamed = os.fsencode(good.parent) + b"/caf\xe9.png"
    with open(misnamed, "wb") as out:
        out.write(cv2.imencode(".png", cv2.flip(cv2.imread(str(good)), 1))[1].tobytes())
    index = ["--index-dir", str(tmp_path / "idx")]
    result = runner.invoke(app, ["index", str(folder), *index, "--method", "sift", "--vocab-size", "10", "--sample", "100", "-q"])
    assert result.exit_code == 0, result.output
    assert "caf\\xe9.png: its name is not valid UTF-8" in result.output and "2 indexed, 0 unchanged, 1 skipped" in result.output
    again = runner.invoke(app, ["index", str(folder), *index, "-q"])
    assert again.exit_code == 0 and "0 indexed, 2 unchanged, 1 skipped" in again.output
    for command in ("remove", "restore"):
        refused = runner.invoke(app, [command, os.fsdecode(misnamed), *index])
        assert refused.exit_code == 1 and "caf\\xe9.png" in refused.output and len(refused.output.strip().splitlines()) == 1
