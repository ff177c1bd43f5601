"""What a collection does without Ray (``distributed.merge``, ``distributed.shards``,
``distributed.shard``): the merge of the shards' hits by fused score, a whole photo's two
passes merged as the engine merges them, collection files, and the feature settings shards
must share."""

from __future__ import annotations

import pytest

from dalf_retrieval.config import IndexConfig
from dalf_retrieval.distributed import ShardSpec, read_collection_file
from dalf_retrieval.distributed.merge import better_of_passes, merged
from dalf_retrieval.distributed.shard import FeatureSettings
from dalf_retrieval.errors import RetrievalError
from dalf_retrieval.results import Hit


def hit(image_id: int, score: float, verified: int | None, confident: bool = False) -> Hit:
    return Hit(image_id, f"img{image_id}.png", "obj", score, 0, verified, f"/root/img{image_id}.png",
               None if verified is None else float(verified), None if verified is None else confident)


def test_hits_merge_by_fused_score_and_keep_their_shard():
    a = [hit(1, 40.3, 40, True), hit(2, 12.9, 12), hit(3, 0.4, 0)]
    b = [hit(1, 55.1, 55, True), hit(7, 12.9, 12), hit(8, 3.2, 3)]
    top = merged([("/a", a), ("/b", b), ("/c", None)], 4)
    assert [(h.shard, h.id, h.rank) for h in top] == [("/b", 1, 1), ("/a", 1, 2), ("/a", 2, 3), ("/b", 7, 4)]  # equal scores: shard order
    assert top[0].verified == 55 and top[0].confident and top[0].significance == 55.0 and top[0].path == "img1.png"
    assert merged([("/a", a)], 10) == merged([("/a", a)], 3) and len(merged([("/a", a)], 10)) == 3


def test_two_passes_keep_the_better_score_and_the_evidence_that_verified_more():
    first = [hit(1, 30.2, 30, True), hit(2, 8.7, 8), hit(3, 0.5, None)]
    second = [hit(2, 14.1, 14, True), hit(1, 30.9, 30), hit(4, 2.0, 2), hit(3, 1.2, 1)]
    by_id = {h.id: h for h in better_of_passes(first, second)}
    assert [h.id for h in better_of_passes(first, second)] == [1, 2, 4, 3]
    assert by_id[1].score == 30.9 and by_id[1].verified == 30 and by_id[1].confident  # a tie of counts: the first pass's evidence
    assert by_id[2].score == 14.1 and by_id[2].verified == 14 and by_id[2].confident
    assert by_id[3].score == 1.2 and by_id[3].verified == 1  # not re-ranked in the first pass
    assert by_id[4].verified == 2


def test_a_collection_file_lists_shards_relative_to_itself(tmp_path):
    listing = tmp_path / "conf" / "shards.txt"
    listing.parent.mkdir()
    listing.write_text("# the collection\n\nshard_a\n/data/shard b  10.0.0.7  # on that node\n'/data/with space' \n")
    with pytest.raises(RetrievalError, match="line 4: expected a shard directory"):
        read_collection_file(listing)
    listing.write_text("# the collection\n\nshard_a\n'/data/shard b'  10.0.0.7  # on that node\n")
    assert read_collection_file(listing) == [ShardSpec(str(tmp_path / "conf" / "shard_a")), ShardSpec("/data/shard b", "10.0.0.7")]
    for text, message in [("# nothing\n", "lists no shard"), ("'open\n", "line 1: No closing quotation")]:
        listing.write_text(text)
        with pytest.raises(RetrievalError, match=message):
            read_collection_file(listing)
    with pytest.raises(RetrievalError, match="cannot read the collection file"):
        read_collection_file(tmp_path / "missing.txt")


def test_feature_settings_say_what_differs():
    dalf = FeatureSettings.of(IndexConfig(precision="float32"), "a" * 64)
    assert dalf.differences(dalf) == []
    sift = FeatureSettings.of(IndexConfig(method="sift", precision="float32", max_side=800), "opencv4.10.0")
    assert sift.differences(dalf) == ["method sift vs dalf", "identity opencv4.10.0 vs aaaaaaaaaaaa...", "max_side 800 vs 1600"]
    other = FeatureSettings.of(IndexConfig(precision="float32", vocab_size=50, links=0, encoding="tfidf"), "a" * 64)
    assert other.differences(dalf) == []  # the first stage's own settings: each shard has its own
    full = FeatureSettings.of(IndexConfig(precision="float32", stored_features="full"), "a" * 64)
    assert full.differences(dalf) == ["stored_features full vs compact"]  # the verified counts merged depend on it


def test_shards_of_an_openvino_precision_take_float32s_method_and_refuse_other_precisions():
    from types import SimpleNamespace

    from dalf_retrieval.errors import IncompatibleIndexError

    def method(precision):
        return SimpleNamespace(engine_name="dalf", identity="a" * 64, precision=precision)

    for built in ("float32-openvino", "int8-hardnet", "int8"):  # auto's picks, queried in float32 without OpenVINO
        settings = FeatureSettings.of(IndexConfig(precision=built), "a" * 64)
        assert settings.checked(method("float32")).precision == "float32"
    with pytest.raises(IncompatibleIndexError, match="in int8, not bfloat16"):
        FeatureSettings.of(IndexConfig(precision="int8"), "a" * 64).checked(method("bfloat16"))
