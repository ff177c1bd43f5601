"""Dataset convention parsing and the deformable-object generator."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pytest

from conftest import SHARED
from dalf_retrieval.benchmark.dataset import DatasetError, load_dataset
from dalf_retrieval.benchmark.hard import VIEWS_FILE, render_hard_view
from dalf_retrieval.benchmark.synth import DatasetSpec, make_dataset, render_view


def write(path, shape=(60, 80)):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.random.default_rng(len(str(path))).integers(0, 255, (*shape, 3), dtype=np.uint8))


def test_default_queries_distractors_and_relevance(tmp_path):
    for key in ["bag/b.png", "bag/a.png", "bag/c.jpg", "shirt/1.png", "shirt/2.png", "lonely/x.png"]:
        write(tmp_path / key)
    cv2.imwrite(str(tmp_path / "bag" / "a.mask.png"), np.full((60, 80), 255, np.uint8))
    dataset = load_dataset(tmp_path)
    assert dataset.queries == ["bag/a.png", "shirt/1.png"]
    assert "lonely/x.png" in dataset.database and "bag/a.png" not in dataset.database
    assert dataset.relevant("bag/a.png") == ["bag/b.png", "bag/c.jpg"]
    assert dataset.entries["bag/a.png"].mask.name == "a.mask.png"
    assert dataset.counts() == {"images": 6, "objects": 2, "distractors": 1, "queries": 2, "database": 4, "masks": 1}


def test_queries_file(tmp_path):
    for key in ["bag/a.png", "bag/b.png", "bag/c.png"]:
        write(tmp_path / key)
    (tmp_path / "queries.txt").write_text("# chosen views\nbag/c.png\n")
    dataset = load_dataset(tmp_path)
    assert dataset.queries == ["bag/c.png"] and dataset.relevant("bag/c.png") == ["bag/a.png", "bag/b.png"]


@pytest.mark.parametrize(
    "layout, message",
    [
        ({"a/1.png": None, "b/1.png": None}, "no object folder with at least two views"),
        ({"a/1.png": None, "a/2.png": None, "queries.txt": "a/9.png"}, "query 'a/9.png' is not an image"),
        ({"a/1.png": None, "a/2.png": None, "b/1.png": None, "queries.txt": "b/1.png"}, "no other view"),
        ({"a/1.png": None, "a/2.png": None, "a/1.mask.png": (10, 10)}, "mask is 10 x 10 but its image is 80 x 60"),
    ],
)
def test_bad_layouts(tmp_path, layout, message):
    for key, value in layout.items():
        if key == "queries.txt":
            (tmp_path / key).write_text(value)
        elif value is None:
            write(tmp_path / key)
        else:
            cv2.imwrite(str(tmp_path / key), np.zeros(value, np.uint8))
    with pytest.raises(DatasetError, match=message):
        load_dataset(tmp_path)


def test_not_a_directory(tmp_path):
    with pytest.raises(DatasetError, match="not a directory"):
        load_dataset(tmp_path / "missing")


def digest(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*.png"))}


def test_generator_is_deterministic_and_writes_masks(tmp_path):
    spec = DatasetSpec(objects=2, views=3, distractors=1, size=(160, 120), seed=3)
    counts = make_dataset(tmp_path / "a", spec)
    make_dataset(tmp_path / "b", spec)
    make_dataset(tmp_path / "c", DatasetSpec(objects=2, views=3, distractors=1, size=(160, 120), seed=4))
    assert counts == {"objects": 2, "distractors": 1, "images": 7, "real_objects": 0}
    assert digest(tmp_path / "a") == digest(tmp_path / "b") != digest(tmp_path / "c")
    dataset = load_dataset(tmp_path / "a")
    assert dataset.counts()["objects"] == 2 and dataset.counts()["distractors"] == 1
    for entry in dataset.entries.values():
        mask = cv2.imread(str(entry.mask), cv2.IMREAD_GRAYSCALE)
        assert mask.shape == (120, 160) and set(np.unique(mask)) <= {0, 255}
        assert 0.05 < (mask > 0).mean() < 0.95


def test_masks_are_exact():
    """A red sheet over a blue background: the mask is where the red is."""
    rng = np.random.default_rng(0)
    texture = np.zeros((150, 200, 3), np.uint8)
    texture[..., 0] = 230
    background = np.zeros((120, 160, 3), np.uint8)
    background[..., 2] = 230
    for difficulty in (0.0, 0.5, 1.0):
        image, mask = render_view(texture, background, difficulty, rng, (160, 120))
        reddish = image[..., 0].astype(int) > image[..., 2].astype(int)
        assert (reddish == mask).mean() > 0.98


def test_real_sequences_are_added(tmp_path):
    real = SHARED / "data" / "real"
    if not (real / "deform_bag.mp4").is_file():
        pytest.skip(f"{real} is not there")
    counts = make_dataset(tmp_path, DatasetSpec(objects=1, views=3, distractors=0, size=(160, 120)), real)
    assert counts["real_objects"] == 2
    assert len(list((tmp_path / "real_bag").glob("view*.png"))) == 3
    assert len(list((tmp_path / "real_kanagawa").glob("view*.png"))) == 2


def test_too_many_objects():
    with pytest.raises(ValueError, match="at most"):
        make_dataset(None, DatasetSpec(objects=500, views=2, distractors=0))


@pytest.mark.parametrize("listing, message", [("# nothing\n", "lists no queries"), ("a/1.png\na/2.png\n", "every view of 'a'")])
def test_queries_file_errors(tmp_path, listing, message):
    for key in ["a/1.png", "a/2.png", "b/1.png", "b/2.png"]:
        write(tmp_path / key)
    (tmp_path / "queries.txt").write_text(listing)
    with pytest.raises(DatasetError, match=message):
        load_dataset(tmp_path)


def test_hard_preset_draws_small_tilted_folded_occluded_views(tmp_path):
    spec = DatasetSpec(objects=4, views=6, distractors=1, size=(320, 240), seed=5, preset="hard")
    counts = make_dataset(tmp_path / "a", spec)
    make_dataset(tmp_path / "b", spec)
    assert counts == {"objects": 4, "distractors": 1, "images": 25, "real_objects": 0}
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    drawn = json.loads((tmp_path / "a" / VIEWS_FILE).read_text())
    assert len(drawn) == 25
    for key, view in drawn.items():
        mask = cv2.imread(str(tmp_path / "a" / key.replace(".png", ".mask.png")), cv2.IMREAD_GRAYSCALE) > 0
        assert view["coverage"] == pytest.approx(mask.mean())
        assert view["coverage"] <= 0.3 and 0 <= view["tilt_degrees"] <= 60
    coverages = [v["coverage"] for v in drawn.values()]
    assert max(coverages) / min(coverages) > 2  # scale changes of 2x and more between views
    assert any(v["folded"] for v in drawn.values()) and any(v["occluded"] > 0 for v in drawn.values())
    assert any(v["dim"] for v in drawn.values()) and any(v["motion_blur"] > 0 for v in drawn.values())
    assert max(v["tilt_degrees"] for v in drawn.values()) > 40


def test_hard_preset_shows_the_back_face_of_a_fold():
    """A red print folded over: where the mask says sheet but the pixels are not red, the
    pale back face shows."""
    texture = np.zeros((160, 160, 3), np.uint8)
    texture[..., 0] = 230
    scene = np.full((300, 400, 3), 40, np.uint8)
    for seed in range(40):
        rng = np.random.default_rng(seed)
        image, mask, view = render_hard_view(texture, scene, [scene[:50, :50]], rng, (320, 240))
        if view.folded and not view.dim and view.occluded == 0:
            sheet = image[mask].astype(int)
            pale = (sheet[:, 1] > 120) & (sheet[:, 2] > 120)
            assert 0.02 < pale.mean() < 0.9
            return
    pytest.fail("no folded view in 40 draws")


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown preset"):
        make_dataset(None, DatasetSpec(preset="easy"))


def test_missed_views_are_counted_by_property(tmp_path):
    from dalf_retrieval.benchmark.properties import PROPERTIES, markdown, missed_by_property

    make_dataset(tmp_path, DatasetSpec(objects=2, views=3, distractors=0, size=(160, 120), seed=1, preset="hard"))
    dataset = load_dataset(tmp_path)
    perfect = {q: dataset.relevant(q) for q in dataset.queries}
    rows = missed_by_property(dataset, perfect)
    assert [name for name, _, _ in rows] == [name for name, _ in PROPERTIES]
    assert all(missed == 0 for _, missed, _ in rows)
    coverage_rows = rows[:3]  # the coverage buckets split the relevant views between them
    assert sum(total for _, _, total in coverage_rows) == sum(len(v) for v in perfect.values()) == 4
    nothing = missed_by_property(dataset, {q: [] for q in dataset.queries})
    assert [(m, t) for _, m, t in nothing] == [(t, t) for _, _, t in rows]
    assert "| covers under 10% of the frame |" in markdown({"dalf": nothing}, "sqrt-tfidf")
    assert missed_by_property(load_dataset(tmp_path), perfect) is not None
    (tmp_path / VIEWS_FILE).unlink()
    assert missed_by_property(load_dataset(tmp_path), perfect) is None
