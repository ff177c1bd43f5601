"""The HTTP service in-process (FastAPI's TestClient): every endpoint, and every way a
request can be refused: bad images, oversized bodies, decompression bombs, tokens,
origins, host names, a missing index, another writer holding the lock, paths escaping the
collection, bad parameters. Also: another writer's changes show up, queries overlap.

The service runs on SIFT indexes (OpenCV, milliseconds an image): what it does with HTTP does
not depend on the feature method. DALF is run only where the behaviour is DALF's: the end-to-end
second pass. Where the service must see a DALF index (one recording an OpenVINO precision, a
new index's default settings), a stand-in DALF method spares loading the network."""

from __future__ import annotations

import io
import json
import shutil
import struct
import threading
import time
import zlib
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from dalf_retrieval.cli import app as cli
from dalf_retrieval.engine import IndexConfig, QueryConfig, RetrievalEngine
from dalf_retrieval.methods import DALFMethod, make_method
from dalf_retrieval.samples import make_sample_collection
from dalf_retrieval.server import RetrievalService, ServerSettings, create_app
from dalf_retrieval.server.thumbnails import ThumbnailCache

from damage import damage_a_data_page
from fake_method import FakeMethod

CONFIG = IndexConfig(method="sift", vocab_size=30, sample=1500)
DALF_CONFIG = IndexConfig(vocab_size=30, sample=1500)
LOCAL = "http://127.0.0.1"
TOKEN = "s3cret-token-for-tests"


def build(root: Path, method, objects: int = 2, views: int = 2, config: IndexConfig = CONFIG) -> tuple[Path, Path]:
    """A collection of sample photos and its index: (collection, index directory)."""
    photos = root / "photos"
    make_sample_collection(photos, objects_per_photo=objects, views=views)
    engine = RetrievalEngine.create(root / "index", config, method)
    engine.index_folder(photos)
    engine.close()
    return photos, root / "index"


def png(pixels: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", pixels)
    assert ok
    return data.tobytes()


@pytest.fixture(scope="session")
def method():
    """The method of the indexes the tests serve (the service makes its own by name)."""
    return make_method(CONFIG.method, CONFIG.top_k)


@pytest.fixture(scope="session")
def dalf_method(extractor):
    return DALFMethod(extractor, top_k=DALF_CONFIG.top_k)


class DALFStandIn(FakeMethod):
    """A DALF method as the service sees one (its name and precision), without the network:
    the service uses a given DALF method for an index of its (precision, top_k) instead of
    loading one, so tests of what the service does around DALF indexes need no weights."""

    name = engine_name = "dalf"

    def __init__(self, precision: str, top_k: int = IndexConfig().top_k) -> None:
        super().__init__(top_k)
        self.precision = precision


@pytest.fixture
def auto_dalf(tuning_file):
    """A stand-in for the DALF method of a new index's default settings (precision "auto",
    resolved by this machine's tuning): where there is no index yet, the service loads that."""
    from dalf_model.precisions import resolve_precision

    return DALFStandIn(resolve_precision(IndexConfig().precision))


@pytest.fixture(scope="module")
def dalf_index(tmp_path_factory, dalf_method):
    """The shared index's 8 photos indexed with DALF, for the tests of DALF's own behaviour."""
    return build(tmp_path_factory.mktemp("served-dalf"), dalf_method, config=DALF_CONFIG)


@pytest.fixture(scope="module")
def shared_index(tmp_path_factory, method):
    """An index of 8 photos that tests only read."""
    return build(tmp_path_factory.mktemp("served"), method)


@pytest.fixture
def fresh_index(tmp_path, method):
    """An index of 4 photos of its own, for tests that write."""
    return build(tmp_path, method, objects=2, views=1)


@pytest.fixture
def serve(tmp_path):
    """serve(index_dir, **settings) -> a TestClient on a new service; all closed after.
    ``method``: a loaded DALF method for it to use (else it makes the index's own)."""
    clients = []

    def start(index_dir: Path, raise_errors: bool = True, method=None, **options) -> TestClient:
        options.setdefault("thumbnail_dir", tmp_path / "thumbnails")
        settings = ServerSettings(index_dir, **options)
        client = TestClient(create_app(settings, RetrievalService(settings, method)), base_url=LOCAL,
                            raise_server_exceptions=raise_errors)
        client.__enter__()
        clients.append(client)
        return client

    yield start
    for client in clients:
        client.__exit__(None, None, None)


def query(client: TestClient, path: Path, mask: bytes | None = None, **params) -> dict:
    files = {"image": (path.name, path.read_bytes(), "image/png")}
    if mask is not None:
        files["mask"] = ("mask.png", mask, "image/png")
    response = client.post("/api/query", files=files, params=params)
    assert response.status_code == 200, response.text
    return response.json()


def refused(response, status: int, words: str) -> None:
    """The response is ``status`` with a one-line JSON error containing ``words``."""
    assert response.status_code == status, response.text
    message = response.json()["error"]
    assert words in message and "\n" not in message and "Traceback" not in message


# reading ---------------------------------------------------------------------------------
def test_health_info_page_and_schema(shared_index, serve):
    photos, index_dir = shared_index
    client = serve(index_dir)
    assert client.get("/healthz").json() == {"status": "ok", "index": "ready", "version": "0.1.0"}
    info = client.get("/api/info").json()
    assert info["images"] == 8 and info["labels"] == 4 and info["method"] == "sift"
    assert info["server"]["writes"] == "open" and info["roots"] == [str(photos)]
    page = client.get("/")
    assert page.status_code == 200 and '<script src="/static/app.js"' in page.text
    assert "https://" not in page.text and "http://" not in page.text  # nothing from elsewhere
    for asset, kind in (("app.js", "javascript"), ("style.css", "css")):
        response = client.get(f"/static/{asset}")
        assert response.status_code == 200 and kind in response.headers["content-type"]
        assert "//cdn" not in response.text and "https://" not in response.text
    assert "default-src 'self'" in page.headers["content-security-policy"]
    schema = client.get("/openapi.json").json()
    assert {"/api/query", "/api/match", "/api/images", "/api/images/{image_id}", "/api/images/{image_id}/thumbnail",
            "/api/images/paths", "/api/info", "/healthz"} <= set(schema["paths"])
    assert client.get("/docs").status_code == 404  # FastAPI's docs pages load a CDN: off
    refused(client.get("/api/nothing"), 404, "Not Found")


def test_query_hits_thumbnails_and_match_view(shared_index, serve):
    photos, index_dir = shared_index
    client = serve(index_dir)
    result = query(client, photos / "flower_1" / "view1.png", k=3)
    top = result["hits"][0]
    assert [h["rank"] for h in result["hits"]] == [1, 2, 3] and len(result["query_id"]) == 32
    assert (top["path"], top["label"]) == ("flower_1/view1.png", "flower_1")
    assert top["absolute_path"] == str(photos / "flower_1" / "view1.png") and top["verified"] > 20
    assert top["score"] == pytest.approx(top["verified"] + 1.0, abs=1e-3)
    assert result["hits"][1]["label"] == "flower_1" and result["hits"][1]["verified"] > 10  # the object's other view
    assert (result["width"], result["height"]) == (256, 192) and top["verified"] <= result["keypoints"]
    assert set(result["seconds"]) == {"extract", "search", "total"}

    thumb = client.get(top["thumbnail"])
    assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/jpeg"
    assert max(cv2.imdecode(np.frombuffer(thumb.content, np.uint8), cv2.IMREAD_COLOR).shape[:2]) == 256
    small = client.get(top["thumbnail"], params={"size": 128})
    assert max(cv2.imdecode(np.frombuffer(small.content, np.uint8), cv2.IMREAD_COLOR).shape[:2]) == 128
    refused(client.get(top["thumbnail"], params={"size": 300}), 422, "size: one of 128")
    refused(client.get("/api/images/999/thumbnail"), 404, "no indexed image with id 999")

    match = client.get("/api/match", params={"query_id": result["query_id"], "image_id": top["id"]}).json()
    assert match["verified"] == top["verified"] == len(match["matches"])
    assert match["image_size"] == match["query_size"] == [256, 192]
    points = np.array(match["matches"])
    assert points.shape[1] == 4 and (points >= -1).all() and (points[:, [0, 2]] <= 256).all()
    other = result["hits"][2]
    assert client.get("/api/match", params={"query_id": result["query_id"], "image_id": other["id"]}).json()["verified"] == other["verified"]
    refused(client.get("/api/match", params={"query_id": "0" * 32, "image_id": top["id"]}), 404, "no longer kept")
    refused(client.get("/api/match", params={"query_id": result["query_id"], "image_id": 999}), 404, "no indexed image")
    refused(client.get("/api/match", params={"query_id": "../../etc", "image_id": 1}), 422, "query_id")

    plain = query(client, photos / "flower_1" / "view1.png", k=8, rerank=0)
    assert len(plain["hits"]) == 8 and all(h["verified"] is None for h in plain["hits"])
    expanded = query(client, photos / "flower_1" / "view1.png", k=2, expand="true")
    assert expanded["hits"][0]["path"] == "flower_1/view1.png"
    others = query(client, photos / "flower_1" / "view1.png", k=3, exclude_self="true")  # the upload's own bytes left out
    assert [h["path"] for h in others["hits"]] == [h["path"] for h in result["hits"][1:]] + [others["hits"][2]["path"]]
    assert "flower_1/view1.png" not in {h["path"] for h in others["hits"]} and len(others["hits"]) == 3


def test_every_view_of_a_second_pass_hit_shows_its_verified_count(dalf_index, serve, dalf_method, tmp_path):
    """A whole photo (no mask) whose hits come from the second pass (the photo enlarged, or
    its best hit's region): the engine's result, the API's hits, the match view and the CLI's
    JSON give each hit the same verified count, that of the pass that ranked it. On DALF: the
    service's one end-to-end test of the real network."""
    photos, index_dir = dalf_index
    photo = tmp_path / "small.png"  # a view shrunk onto a plain background: the enlarged pass finds more
    view = cv2.imread(str(photos / "flower_1" / "view1.png"))
    canvas = np.full((300, 400, 3), 120, np.uint8)
    canvas[60:156, 100:228] = cv2.resize(view, (128, 96), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(photo), canvas)
    with RetrievalEngine.open(index_dir, feature_method=dalf_method) as engine:
        result = engine.query(photo, k=5)
        second = [h for h in result if h.verified and result.query_side[h.id] is not result.features]
        assert second, "no hit took the second pass: the test no longer looks at what it is about"
        for hit in result:
            assert len(result.matches_for(hit.id, engine.stored(hit.id)[1])[0]) == hit.verified  # what --explain draws
    client = serve(index_dir, method=dalf_method)
    answer = query(client, photo, k=5)
    assert [(h["id"], h["verified"]) for h in answer["hits"]] == [(h.id, h.verified) for h in result]
    for hit in answer["hits"]:
        match = client.get("/api/match", params={"query_id": answer["query_id"], "image_id": hit["id"]}).json()
        assert match["verified"] == hit["verified"] == len(match["matches"])
    printed = CliRunner().invoke(cli, ["query", str(photo), "-k", "5", "--json", "--index-dir", str(index_dir)])
    assert [(h["id"], h["verified"]) for h in json.loads(printed.stdout)["hits"]] == [(h.id, h.verified) for h in result]


def test_query_mask(shared_index, serve):
    photos, index_dir = shared_index
    client = serve(index_dir)
    image = photos / "china_0" / "view0.png"
    whole = query(client, image)["keypoints"]
    left = np.zeros((192, 256), np.uint8)
    left[:, :128] = 255
    masked = query(client, image, mask=png(left))
    assert 0 < masked["keypoints"] < whole and masked["hits"][0]["path"] == "china_0/view0.png"
    response = client.post("/api/query", files={"image": (image.name, image.read_bytes(), "image/png"),
                                                 "mask": ("m.png", png(np.full((50, 60), 255, np.uint8)), "image/png")})
    refused(response, 400, "mask is 60 x 50 pixels but the image is 256 x 192")
    response = client.post("/api/query", files={"image": (image.name, image.read_bytes(), "image/png"),
                                                 "mask": ("m.png", b"not a mask", "image/png")})
    refused(response, 415, "m.png: not a PNG")


def test_listing_pages(shared_index, serve):
    _, index_dir = shared_index
    client = serve(index_dir)
    seen, after = [], 0
    while after is not None:
        page = client.get("/api/images", params={"after": after, "limit": 3}).json()
        assert page["total"] == 8 and len(page["images"]) <= 3
        seen += [image["id"] for image in page["images"]]
        after = page["next"]
    assert seen == sorted(seen) and len(seen) == 8
    flowers = client.get("/api/images", params={"label": "flower_0"}).json()
    assert flowers["total"] == 2 and {i["label"] for i in flowers["images"]} == {"flower_0"}
    found = client.get("/api/images", params={"search": "china_1/view1"}).json()
    assert [i["path"] for i in found["images"]] == ["china_1/view1.png"]
    assert client.get("/api/images", params={"search": "%"}).json()["total"] == 0  # a literal %, not a wildcard
    one = client.get(f"/api/images/{seen[0]}").json()
    assert one["id"] == seen[0] and one["keypoints"] > 0 and one["width"] == 256
    refused(client.get("/api/images", params={"limit": 0}), 422, "limit")
    refused(client.get("/api/images", params={"limit": 100_000}), 422, "limit")
    refused(client.get("/api/images/12345"), 404, "no indexed image with id 12345")
    refused(client.get("/api/images/abc"), 404, "Not Found")  # not an id: no such resource


# bad input ---------------------------------------------------------------------------------
def test_a_filtered_query_returns_only_what_its_filter_keeps(shared_index, serve):
    photos, index_dir = shared_index
    client = serve(index_dir)
    query_photo = photos / "flower_1" / "view1.png"
    by_label = query(client, query_photo, k=10, label=["china_0", "flower_0"])
    assert by_label["hits"] and {h["label"] for h in by_label["hits"]} == {"china_0", "flower_0"}
    under = query(client, query_photo, k=10, under="china_1/")
    assert under["hits"] and {h["path"].split("/")[0] for h in under["hits"]} == {"china_1"}
    assert query(client, query_photo, k=10, since="2999-01-01")["hits"] == []
    assert len(query(client, query_photo, k=10, since="2000-01-01T00:00+02:00")["hits"]) == 8
    refused(client.post("/api/query", files={"image": ("q.png", query_photo.read_bytes(), "image/png")}, params={"since": "soon"}),
            400, "since must be a date or time in ISO 8601")


def test_identify_answers_with_objects(shared_index, serve):
    photos, index_dir = shared_index
    client = serve(index_dir)
    files = {"image": ("q.png", (photos / "china_1" / "view0.png").read_bytes(), "image/png")}
    response = client.post("/api/identify", files=files, params={"k": 2})
    assert response.status_code == 200, response.text
    answer = response.json()
    first = answer["objects"][0]
    assert answer["confident"] and first["label"] == "china_1" and first["confident"] and len(answer["objects"]) == 2
    assert [v["label"] for v in first["views"]] == ["china_1", "china_1"] and first["views"][0]["thumbnail"].startswith("/api/images/")
    assert answer["query_id"] and set(answer["seconds"]) == {"extract", "search", "total"}
    filtered = client.post("/api/identify", files=files, params={"label": "flower_0"}).json()
    assert [o["label"] for o in filtered["objects"]] == ["flower_0"]
    refused(client.post("/api/identify", files=files, params={"k": 0}), 422, "k: Input should be greater than or equal to 1")


def test_identify_on_loose_files_answers_with_their_groups(tmp_path, method, serve):
    make_sample_collection(tmp_path / "sorted", objects_per_photo=2, views=2)
    loose = tmp_path / "loose"
    loose.mkdir()
    for view in sorted((tmp_path / "sorted").glob("*/view*.png")):
        (loose / f"{view.parent.name}-{view.name}").write_bytes(view.read_bytes())
    with RetrievalEngine.create(tmp_path / "index", CONFIG, method) as engine:
        engine.index_folder(loose)
    client = serve(tmp_path / "index")
    files = {"image": ("q.png", (loose / "china_1-view1.png").read_bytes(), "image/png")}
    first = client.post("/api/identify", files=files).json()["objects"][0]
    assert first["label"] == "china_1-view0.png" and {v["path"] for v in first["views"]} == {"china_1-view0.png", "china_1-view1.png"}


def test_groups_are_the_objects_of_the_collection(shared_index, serve):
    _, index_dir = shared_index
    client = serve(index_dir)
    answer = client.get("/api/groups").json()
    assert answer["images"] == 8 and answer["alone"] == 0
    assert sorted(tuple(g["labels"]) for g in answer["groups"]) == [("china_0",), ("china_1",), ("flower_0",), ("flower_1",)]
    assert all(len(g["ids"]) == len(g["paths"]) == 2 for g in answer["groups"])
    assert client.get("/api/groups", params={"min_size": 3}).json()["groups"] == []
    refused(client.get("/api/groups", params={"min_size": 1}), 422, "min_size")


def test_bad_queries_get_one_line_errors(shared_index, serve):
    photos, index_dir = shared_index
    client = serve(index_dir)
    good = (photos / "china_0" / "view0.png").read_bytes()

    def post(data: bytes, content_type: str = "image/png", **params):
        return client.post("/api/query", files={"image": ("q.png", data, content_type)}, params=params)

    refused(post(b"\x89PNG\r\n\x1a\n garbage"), 415, "q.png: not a PNG, JPEG")
    refused(post(b"GIF89a" + bytes(100), "image/gif"), 415, "image/gif is not an image type")
    refused(post(b"<svg xmlns='http://www.w3.org/2000/svg'/>", "image/svg+xml"), 415, "not an image type")
    refused(post(good[: len(good) // 3]), 400, "could not be decoded")
    refused(post(b""), 400, "the file is empty")
    refused(post(png(np.zeros((10, 10, 3), np.uint8))), 400, "too small")
    nothing = client.post("/api/query", files={"image": ("q.png", good, "image/png"),
                                               "mask": ("m.png", png(np.zeros((192, 256), np.uint8)), "image/png")})
    refused(nothing, 422, "no SIFT keypoints found (inside the mask)")
    refused(post(good, k=0), 422, "k: Input should be greater than or equal to 1")
    refused(post(good, k="ten"), 422, "k: Input should be a valid integer")
    refused(post(good, k=5000), 422, "k: Input should be less than or equal to 1000")
    refused(post(good, rerank=-1), 422, "rerank")
    refused(post(good, rerank=0, expand="true"), 400, "needs rerank > 0")
    refused(client.post("/api/query"), 422, "image: Field required")
    refused(client.post("/api/query", content=b"{}", headers={"content-type": "application/json"}), 422, "image")
    gif = io.BytesIO()
    from PIL import Image

    Image.new("RGB", (64, 64)).save(gif, "GIF")
    refused(post(gif.getvalue(), "application/octet-stream"), 415, "GIF images are not accepted")
    assert query(client, photos / "china_0" / "view0.png")["hits"]  # still serving


def test_the_schema_states_what_the_server_enforces(shared_index, serve):
    _, index_dir = shared_index
    client = serve(index_dir)
    refused(client.get("/api/images", params={"after": 9659097686526090280960}), 422, "after: Input should be less than or equal to")
    refused(client.get(f"/api/images/{2**64}"), 422, "image_id")
    refused(client.get("/api/match", params={"query_id": "0" * 32, "image_id": 2**70}), 422, "image_id")
    spec = client.get("/openapi.json").json()
    thumbnail = next(p for p in spec["paths"]["/api/images/{image_id}/thumbnail"]["get"]["parameters"] if p["name"] == "size")
    assert thumbnail["schema"]["enum"] == [128, 256, 512, 1024]
    bodies = spec["components"]["schemas"]
    assert bodies["Body_upload_api_images_post"]["required"] == ["files"]
    assert bodies["Body_query_api_query_post"]["properties"]["mask"]["format"] == "binary"  # a file, never a plain string
    wrong = client.put("/api/info")
    refused(wrong, 405, "Method Not Allowed")
    assert wrong.headers["allow"] == "GET, HEAD"
    head = client.head("/api/info")  # answered as GET, without the body
    assert head.status_code == 200 and head.content == b"" and int(head.headers["content-length"]) > 0
    assert client.head("/healthz").status_code == 200 and client.head("/").status_code == 200


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` (its pixel data is a few bytes)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def test_size_and_pixel_limits(shared_index, serve):
    photos, index_dir = shared_index
    client = serve(index_dir, max_upload_bytes=200_000, max_pixels=5_000_000)
    refused(client.post("/api/query", files={"image": ("bomb.png", _png_header(3000, 3000), "image/png")}),
            413, "3000 x 3000 pixels is more than the 5,000,000 accepted")
    refused(client.post("/api/query", files={"image": ("huge.png", _png_header(200_000, 200_000), "image/png")}),
            413, "decompression bomb")  # past Pillow's own limit too
    big = np.random.default_rng(0).integers(0, 255, (300, 300, 3), np.uint8)  # ~270 kB of noise as PNG
    refused(client.post("/api/query", files={"image": ("big.png", png(big), "image/png")}), 413, "larger than the 200,000 bytes")

    def streamed():  # no Content-Length: the limit applies as the body arrives
        for _ in range(30):
            yield b"x" * 10_000

    refused(client.post("/api/query", content=streamed(), headers={"content-type": "multipart/form-data; boundary=b"}),
            413, "larger than the 200,000 bytes")
    strict = serve(index_dir, max_pixels=10_000)
    refused(strict.post("/api/query", files={"image": ("q.png", (photos / "china_0" / "view0.png").read_bytes(), "image/png")}),
            413, "256 x 192 pixels is more than the 10,000 accepted")
    assert query(client, photos / "china_0" / "view0.png")["hits"]


def test_missing_index(tmp_path, serve, auto_dalf):
    client = serve(tmp_path / "nowhere", method=auto_dalf)  # a query loads a new index's method before it finds no index
    assert client.get("/healthz").json()["index"] == "absent"
    assert client.get("/api/info").json()["state"] == "absent"
    image = png(np.random.default_rng(1).integers(0, 255, (96, 128, 3), np.uint8))
    refused(client.post("/api/query", files={"image": ("q.png", image, "image/png")}), 503, "no index here")
    refused(client.get("/api/images"), 503, "no index here")
    refused(client.delete("/api/images/1"), 503, "no index here yet")
    refused(client.post("/api/images", files={"files": ("a.png", image, "image/png")}), 503, "no index here yet")


def test_a_damaged_data_page_is_503_and_health_says_so(fresh_index, serve):
    photos, index_dir = fresh_index
    damage_a_data_page(index_dir)
    client = serve(index_dir)
    assert client.get("/healthz").json()["index"] == "ready"  # SQLite finds the damage only where a statement reads
    refused(client.get("/api/info"), 503, "index.sqlite is damaged (database disk image is malformed)")
    assert "database disk image is malformed" in client.get("/healthz").json()["index"]
    response = client.post("/api/query", files={"image": ("q.png", (photos / "flower_0" / "view0.png").read_bytes(), "image/png")})
    refused(response, 503, "is damaged")


def test_a_deleted_features_database_is_503_and_health_says_so_until_repaired(fresh_index, serve):
    photos, index_dir = fresh_index
    client = serve(index_dir)
    (index_dir / "features.sqlite").unlink()
    photo = {"image": ("q.png", (photos / "flower_0" / "view0.png").read_bytes(), "image/png")}
    refused(client.post("/api/query", files=photo), 503, "features.sqlite: missing")
    assert "features.sqlite: missing" in client.get("/healthz").json()["index"]
    engine = RetrievalEngine.open(index_dir, read_only=False)
    engine.check(repair=True)  # re-extracts them: the damage noted is of files that are no longer there
    engine.close()
    assert client.get("/healthz").json()["index"] == "ready"
    assert client.post("/api/query", files=photo).json()["hits"][0]["path"] == "flower_0/view0.png"


def test_uploads_create_a_missing_index(tmp_path, serve, auto_dalf):
    """With a collection folder, the first upload creates the index (default settings: DALF,
    its precision "auto" resolved here)."""
    make_sample_collection(tmp_path / "photos", objects_per_photo=1, views=2)
    (tmp_path / "collection").mkdir()
    client = serve(tmp_path / "new_index", collection=tmp_path / "collection", method=auto_dalf)
    files = [("files", (f"view{i}.png", (tmp_path / "photos" / "china_0" / f"view{i}.png").read_bytes(), "image/png")) for i in (0, 1)]
    response = client.post("/api/images", files=files, data={"folder": "china"})
    assert response.status_code == 200, response.text
    assert len(response.json()["added"]) == 2 and client.get("/healthz").json()["index"] == "ready"
    assert query(client, tmp_path / "collection" / "china" / "view1.png", k=1)["hits"][0]["path"] == "china/view1.png"
    with RetrievalEngine.open(tmp_path / "new_index") as engine:
        assert (engine.config.method, engine.config.precision, engine.config.vocab_size) == ("dalf", auto_dalf.precision, IndexConfig().vocab_size)


def test_unexpected_failure_is_one_line(shared_index, serve, monkeypatch):
    _, index_dir = shared_index
    client = serve(index_dir, raise_errors=False)

    async def broken():
        raise RuntimeError("disk on fire\nline two")

    monkeypatch.setattr(client.app.state.service, "summary", broken)
    refused(client.get("/api/info"), 500, "internal error (RuntimeError)")
    assert "disk on fire" not in client.get("/api/info").text
    assert client.get("/healthz").status_code == 200


# security ---------------------------------------------------------------------------------
def test_exposure_rules(tmp_path):
    with pytest.raises(Exception, match="give a write token, or serve read-only"):
        ServerSettings(tmp_path, host="0.0.0.0").validate()
    ServerSettings(tmp_path, host="0.0.0.0", token=TOKEN).validate()
    ServerSettings(tmp_path, host="::", read_only=True).validate()
    with pytest.raises(Exception, match="at least 8 characters"):
        ServerSettings(tmp_path, token="short").validate()
    with pytest.raises(Exception, match="the write token is blank"):
        ServerSettings(tmp_path, token=" " * 8).validate()
    with pytest.raises(Exception, match="must not begin or end with spaces"):
        ServerSettings(tmp_path, token=f" {TOKEN} ").validate()
    blank = CliRunner().invoke(cli, ["serve", "--index-dir", str(tmp_path), "--token", " " * 8])
    assert blank.exit_code == 1 and "the write token is blank" in blank.output and "Traceback" not in blank.output
    result = CliRunner().invoke(cli, ["serve", "--index-dir", str(tmp_path), "--host", "0.0.0.0"], env={"DALF_SERVE_TOKEN": ""})
    assert result.exit_code == 1 and "give a write token" in result.output and "Traceback" not in result.output


def test_host_names_and_origins(shared_index, serve):
    _, index_dir = shared_index
    client = serve(index_dir)
    refused(client.get("/api/info", headers={"host": "attacker.example:8000"}), 421, "host name")
    assert client.get("/healthz", headers={"host": "localhost:8000"}).status_code == 200
    assert client.get("/healthz", headers={"host": "[::1]:8000"}).status_code == 200
    refused(client.delete("/api/images/1", headers={"origin": "http://attacker.example"}), 403, "cross-site write")
    refused(client.delete("/api/images/1", headers={"origin": "null"}), 403, "opaque origin")
    named = serve(index_dir, allowed_hosts=("photos.lan",))
    assert named.get("/healthz", headers={"host": "photos.lan"}).status_code == 200


def test_tokens_and_read_only(fresh_index, serve):
    photos, index_dir = fresh_index
    client = serve(index_dir, token=TOKEN)
    assert client.get("/api/info").json()["server"]["writes"] == "token"
    refused(client.delete("/api/images/1"), 401, "needs the server's token")
    refused(client.delete("/api/images/1", headers={"authorization": "Bearer wrong-token-value"}), 401, "wrong token")
    refused(client.delete("/api/images/1", headers={"authorization": f"Basic {TOKEN}"}), 401, "needs the server's token")
    refused(client.post("/api/images/paths", json={"paths": ["x"]}), 401, "token")
    assert query(client, photos / "china_0" / "view0.png")["hits"]  # reads need no token
    ok = client.delete("/api/images/1", headers={"authorization": f"Bearer {TOKEN}", "origin": LOCAL})
    assert ok.status_code == 200 and ok.json()["removed"] == ["china_0/view0.png"]
    read_only = serve(index_dir, read_only=True)
    refused(read_only.delete("/api/images/2"), 403, "read-only")
    assert read_only.get("/api/info").json()["server"]["writes"] == "off"


# writing ---------------------------------------------------------------------------------
def test_upload_adds_and_finds(fresh_index, serve):
    photos, index_dir = fresh_index
    client = serve(index_dir)
    new = photos.parent / "elsewhere"
    make_sample_collection(new, objects_per_photo=3, views=2)  # china_2 and flower_2 are new objects
    view = (new / "flower_2" / "view0.png").read_bytes()
    mask = np.zeros((192, 256), np.uint8)
    mask[:, :200] = 255
    files = [("files", ("view0.png", view, "image/png")), ("files", ("view0.mask.png", png(mask), "image/png")),
             ("files", ("view1.png", (new / "flower_2" / "view1.png").read_bytes(), "image/png"))]
    response = client.post("/api/images", files=files, data={"folder": "flower_2"})
    assert response.status_code == 200, response.text
    added = response.json()["added"]
    assert [(a["path"], a["label"]) for a in added] == [("flower_2/view0.png", "flower_2"), ("flower_2/view1.png", "flower_2")]
    assert (photos / "flower_2" / "view0.mask.png").is_file()
    hits = query(client, new / "flower_2" / "view1.png", k=2)["hits"]
    assert [h["id"] for h in hits] == [added[1]["id"], added[0]["id"]]
    assert client.get("/api/info").json()["images"] == 6

    other = ("files", ("view0.png", (new / "china_2" / "view1.png").read_bytes(), "image/png"))
    refused(client.post("/api/images", files=[other], data={"folder": "flower_2"}), 409, "flower_2/view0.png: a file of that name")
    again = client.post("/api/images", files=[files[0]], data={"folder": "flower_2"}).json()  # a retry: the same bytes
    assert again["added"] == [] and again["unchanged"] == ["flower_2/view0.png"]
    (photos / "china_2").mkdir()
    (photos / "china_2" / "cut.png").write_bytes((new / "china_1" / "view1.png").read_bytes())  # an upload cut short: written, not indexed
    retried = client.post("/api/images", files=[("files", ("cut.png", (new / "china_1" / "view1.png").read_bytes(), "image/png"))],
                          data={"folder": "china_2"})
    assert retried.status_code == 200 and [a["path"] for a in retried.json()["added"]] == ["china_2/cut.png"]
    assert not [p for p in photos.rglob("*.uploading")]  # no temporary file left behind
    twin = client.post("/api/images", files=[("files", ("twin.png", view, "image/png"))]).json()
    assert twin["added"] == [] and "duplicate of flower_2/view0.png" in twin["skipped"]["twin.png"]
    assert not (photos / "twin.png").exists()  # a skipped upload is not left behind
    refused(client.post("/api/images", files=[("files", (".hidden.png", view, "image/png"))]), 400, "not an acceptable file name")
    refused(client.post("/api/images", files=[("files", ("a.png", view, "image/png"))], data={"folder": "../out"}), 400, "not an acceptable folder")
    refused(client.post("/api/images", files=[("files", ("notes.txt", view, "image/png"))]), 415, "not an image file name")
    refused(client.post("/api/images", files=[("files", ("b.png", b"nope", "image/png"))]), 415, "b.png: not a PNG")
    refused(client.post("/api/images", files=[("files", ("lonely.mask.png", png(mask), "image/png"))]), 400, "needs its image")
    refused(client.post("/api/images", files=[files[2], ("files", ("view1.png", view, "image/png"))]), 400, "same name")
    outside = photos.parent / "outside"
    outside.mkdir()
    (photos / "link").symlink_to(outside)
    refused(client.post("/api/images", files=[("files", ("c.png", view, "image/png"))], data={"folder": "link"}), 403, "outside the collection")
    assert not list(outside.iterdir())
    upload_only = client.post("/api/images", files=[("files", ("basename.png", (new / "china_2" / "view0.png").read_bytes(), "image/png"))])
    assert upload_only.json()["added"][0]["path"] == "basename.png"  # directly under the collection
    assert client.get("/api/info").json()["images"] == 8
    blank = client.post("/api/images", files=[("files", ("blank.png", png(np.full((600, 800), 128, np.uint8)), "image/png"))]).json()
    assert blank["added"] == [] and blank["skipped"] == {"blank.png": "no keypoints: nothing in it to match"}
    assert not (photos / "blank.png").exists() and client.get("/api/info").json()["images"] == 8  # refused, as docs/service.md says
    refused(client.post("/api/images", data={"folder": "x"}), 422, "files")
    schema = client.get("/openapi.json").json()["components"]["schemas"]
    upload = next(v for k, v in schema.items() if k.startswith("Body_upload"))
    assert upload["properties"]["files"]["minItems"] == 1  # the schema says an upload needs a file


def test_add_server_paths(fresh_index, serve, tmp_path):
    photos, index_dir = fresh_index
    client = serve(index_dir)
    make_sample_collection(tmp_path / "more", objects_per_photo=3, views=2)
    shutil.copytree(tmp_path / "more" / "china_2", photos / "batch" / "china_2")
    response = client.post("/api/images/paths", json={"paths": ["batch"]})
    assert response.status_code == 200, response.text
    assert [a["path"] for a in response.json()["added"]] == ["batch/china_2/view0.png", "batch/china_2/view1.png"]
    again = client.post("/api/images/paths", json={"paths": [str(photos / "batch" / "china_2" / "view0.png")]}).json()
    assert again["unchanged"] == ["batch/china_2/view0.png"]
    (tmp_path / "secret.png").write_bytes((tmp_path / "more" / "flower_2" / "view0.png").read_bytes())
    (photos / "sneaky.png").symlink_to(tmp_path / "secret.png")
    refused(client.post("/api/images/paths", json={"paths": ["../secret.png"]}), 403, "outside the collection")
    refused(client.post("/api/images/paths", json={"paths": [str(tmp_path / "secret.png")]}), 403, "outside the collection")
    refused(client.post("/api/images/paths", json={"paths": ["sneaky.png"]}), 403, "outside the collection")
    refused(client.post("/api/images/paths", json={"paths": ["nothing/here.png"]}), 404, "no such file")
    (photos / "notes.txt").write_text("hello")
    refused(client.post("/api/images/paths", json={"paths": ["notes.txt"]}), 415, "not an image file")
    refused(client.post("/api/images/paths", json={"paths": []}), 422, "paths")
    refused(client.post("/api/images/paths", json={"paths": ["a\x00b"]}), 400, "NUL")
    refused(client.post("/api/images/paths", json={"paths": ["a" * 300 + ".png"]}), 400, "not a usable path (File name too long)")
    refused(client.post("/api/images/paths", json={"paths": ["a/" * 2500]}), 422, "paths")  # longer than any path
    assert client.get("/api/info").json()["images"] == 6


def test_remove(fresh_index, serve):
    photos, index_dir = fresh_index
    client = serve(index_dir)
    target = client.get("/api/images", params={"search": "flower_0"}).json()["images"][0]
    removed = client.delete(f"/api/images/{target['id']}")
    assert removed.status_code == 200 and removed.json() == {"removed": ["flower_0/view0.png"]}
    assert (photos / "flower_0" / "view0.png").is_file()  # the file stays
    refused(client.get(f"/api/images/{target['id']}"), 404, "no indexed image")
    refused(client.delete(f"/api/images/{target['id']}"), 404, "no indexed image")
    assert target["id"] not in [h["id"] for h in query(client, photos / "flower_0" / "view0.png")["hits"]]


def test_writes_refused_while_another_writer_holds_the_index(fresh_index, serve, method):
    photos, index_dir = fresh_index
    client = serve(index_dir)
    writer = RetrievalEngine.open(index_dir, method, read_only=False)
    try:
        refused(client.delete("/api/images/1"), 409, "another process is writing to this index")
        view = (photos / "china_0" / "view0.png").read_bytes()
        refused(client.post("/api/images", files=[("files", ("x.png", view, "image/png"))]), 409, "another process is writing")
        assert not (photos / "x.png").exists()
        assert query(client, photos / "china_0" / "view0.png")["hits"]  # reads go on
    finally:
        writer.close()
    assert client.delete("/api/images/1").status_code == 200


def test_changes_by_another_writer_show_up(fresh_index, serve, method, tmp_path):
    photos, index_dir = fresh_index
    client = serve(index_dir, workers=2)
    probe = photos.parent / "probe"
    make_sample_collection(probe, objects_per_photo=3, views=1)
    shutil.copy(probe / "flower_2" / "view0.png", photos / "new.png")
    assert "new.png" not in [h["path"] for h in query(client, photos / "new.png")["hits"]]
    writer = RetrievalEngine.open(index_dir, method, read_only=False)
    writer.add([photos / "new.png"], root=photos)
    writer.close()
    for _ in range(3):  # whichever worker thread answers, it sees the new image
        assert query(client, photos / "new.png")["hits"][0]["path"] == "new.png"

    shutil.rmtree(index_dir)  # the index rebuilt from scratch, from other photos
    engine = RetrievalEngine.create(index_dir, CONFIG, method)
    engine.index_folder(probe)
    engine.close()
    for _ in range(3):
        assert query(client, probe / "china_2" / "view0.png")["hits"][0]["path"] == "china_2/view0.png"
    assert client.get("/api/info").json()["images"] == 6


def test_concurrent_queries_overlap(shared_index, serve, monkeypatch):
    """The first of two simultaneous queries waits (up to 2 s) inside the engine for the
    second to come in: with two workers it does, and the two overlap; with one it cannot,
    and they run one after the other. (On timing alone the test was flaky: a quick query
    could end before the other's thread had started.)"""
    photos, index_dir = shared_index
    spans, intervals, arrivals = {}, [], []
    both_in, lock = threading.Event(), threading.Lock()
    original = RetrievalEngine.query

    def timed(*args, **kwargs):
        start = time.perf_counter()
        with lock:
            arrivals.append(start)
            if len(arrivals) == 2:
                both_in.set()
        both_in.wait(timeout=2.0)
        result = original(*args, **kwargs)
        intervals.append((start, time.perf_counter()))
        return result

    for workers in (1, 2):
        client = serve(index_dir, workers=workers)
        query(client, photos / "china_0" / "view0.png")  # both threads' engines are opened below, this warms one
        monkeypatch.setattr(RetrievalEngine, "query", timed)
        threads = [threading.Thread(target=query, args=(client, photos / f"{name}" / "view1.png")) for name in ("china_0", "flower_1")]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        monkeypatch.setattr(RetrievalEngine, "query", original)
        (a0, a1), (b0, b1) = sorted(intervals)
        spans[workers] = min(a1, b1) - max(a0, b0)
        intervals.clear()
        arrivals.clear()
        both_in.clear()
    assert spans[1] <= 0 < spans[2]  # one worker serialises; two run at once


def test_thumbnails_are_bounded_and_outside_the_index(shared_index, serve, tmp_path):
    photos, index_dir = shared_index
    client = serve(index_dir, thumbnail_dir=tmp_path / "thumbs")
    for image_id in range(1, 9):
        assert client.get(f"/api/images/{image_id}/thumbnail", params={"size": 512}).status_code == 200
    stored = list((tmp_path / "thumbs").glob("*/*.jpg"))
    assert len(stored) == 8 and not list(index_dir.rglob("*.jpg"))
    engine = RetrievalEngine.open(index_dir)
    assert all(f.ok for f in engine.check())  # nothing for 'dalf-retrieve check' to call an orphan
    engine.close()

    budget = sum(p.stat().st_size for p in stored) // 3
    cache = ThumbnailCache(tmp_path / "thumbs", budget)
    sources = sorted(photos.rglob("view*.png"))
    for source in sources:
        assert cache.get(source, 128)[:2] == b"\xff\xd8"
        assert cache.total_bytes <= budget
    assert sum(p.stat().st_size for p in (tmp_path / "thumbs").glob("*/*.jpg")) <= budget
    assert cache.get(sources[-1], 128) == cache.get(sources[-1], 128)  # the newest is kept


def test_bench_serve_runs_the_real_server(shared_index):
    from dalf_retrieval.benchmark import serve_load

    _, index_dir = shared_index
    report = serve_load.bench_serve(index_dir, clients=2, queries=6, workers=2, k=5, timeout=120)
    assert not report.errors and len(report.latencies) == 6 and report.sent == 6 and report.images == 8
    text = serve_load.format_report(report, 5, 100)
    assert "6 sent by 2 clients, 6 answered, errors: none" in text and "p95" in text and "queries/s" in text


def test_a_waiting_query_holds_only_its_upload_and_a_full_queue_is_503(shared_index, serve, method, tmp_path):
    import asyncio

    from dalf_model.image_io import load_image
    from dalf_retrieval.server.errors import ServiceError

    photos, index_dir = shared_index
    settings = ServerSettings(index_dir, workers=1, max_queued_bytes=1000, thumbnail_dir=tmp_path / "thumbnails")
    service = RetrievalService(settings, method)
    pixels, release, decoded = load_image(photos / "china_0" / "view0.png"), threading.Event(), []

    def held_in_decoding():
        release.wait(60)
        decoded.append("first")
        return pixels, None

    async def scenario():
        config = QueryConfig(k=3, rerank=10)
        first = asyncio.ensure_future(service.query(held_in_decoding, config, held_bytes=800))
        await asyncio.sleep(0.5)
        with pytest.raises(ServiceError) as full:
            await service.query(lambda: decoded.append("second") or (pixels, None), config, held_bytes=800)
        assert full.value.status == 503 and full.value.retry_after == 2 and "800 bytes of uploads" in str(full.value)
        release.set()
        return await first

    try:
        assert asyncio.run(scenario())[1].hits and decoded == ["first"]  # the refused query was never decoded
    finally:
        service.close()
    client = serve(index_dir, max_pending=1)
    client.app.state.service.queue.pending = 1  # as if one query were running
    busy = client.post("/api/query", files={"image": ("q.png", (photos / "china_0" / "view0.png").read_bytes(), "image/png")})
    refused(busy, 503, "busy")
    assert busy.headers["retry-after"] == "2"
    client.app.state.service.queue.pending = 0


def test_query_workers_default_to_one_on_openvino_and_two_otherwise(shared_index, tmp_path):
    from dalf_retrieval.server.settings import query_workers

    assert query_workers("int8") == query_workers("int8-hardnet") == query_workers("float32-openvino") == 1
    assert query_workers("float32") == query_workers("bfloat16") == query_workers("") == 2
    _, index_dir = shared_index  # recorded precision float32
    stand_in = DALFStandIn("int8", DALF_CONFIG.top_k)  # what a DALF int8 index records, without the network
    RetrievalEngine.create(tmp_path / "int8", replace(DALF_CONFIG, precision="int8"), stand_in).close()
    chosen = RetrievalService(ServerSettings(index_dir, thumbnail_dir=tmp_path / "thumbnails"))
    given = RetrievalService(ServerSettings(index_dir, workers=3, thumbnail_dir=tmp_path / "thumbnails"))
    openvino = RetrievalService(ServerSettings(tmp_path / "int8", thumbnail_dir=tmp_path / "thumbnails"), stand_in)
    try:
        assert chosen.index_config().precision == "float32" and chosen.settings.workers == 2
        assert given.settings.workers == 3
        assert openvino.index_config().precision == "int8" and openvino.settings.workers == 1
    finally:
        chosen.close()
        given.close()
        openvino.close()


def test_keep_alive_responses_do_not_wait_for_the_clients_acknowledgement(shared_index, method):
    """Nagle's algorithm off on the server's connections: with it on, each response after the
    first on a keep-alive connection held its body back until the client's delayed
    acknowledgement of its headers, 40 ms or more (20 requests: at least 0.76 s); off, a
    health check takes about a millisecond."""
    import http.client
    import time

    from dalf_retrieval.server.run import ServerThread

    settings = ServerSettings(shared_index[1], read_only=True)
    with ServerThread(settings, RetrievalService(settings, method)) as server:
        connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
        started = time.monotonic()
        for _ in range(20):
            connection.request("GET", "/healthz")
            assert connection.getresponse().read()
        elapsed = time.monotonic() - started
        connection.close()
    assert elapsed < 0.5


def test_a_request_that_does_not_arrive_in_time_has_its_connection_closed(shared_index, method):
    """Slowloris: a client that sends nothing, or its headers a little at a time, is let go
    after ``request_seconds``; a request that arrives whole is answered."""
    import socket
    import time

    from dalf_retrieval.server.run import ServerThread

    settings = ServerSettings(shared_index[1], read_only=True, request_seconds=1.0)
    with ServerThread(settings, RetrievalService(settings, method)) as server:
        def connected() -> socket.socket:
            sock = socket.create_connection(("127.0.0.1", server.port), timeout=10)
            sock.settimeout(10)
            return sock

        def closed(sock: socket.socket) -> bool:  # by the server: an end of file, or a reset where data was unread
            try:
                return sock.recv(100) == b""
            except ConnectionResetError:
                return True

        silent, slow = connected(), connected()
        slow.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # the blank line that ends the headers never comes
        started = time.monotonic()
        assert closed(silent) and closed(slow)
        assert 0.9 < time.monotonic() - started < 8
        whole = connected()
        whole.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert whole.recv(100).startswith(b"HTTP/1.1 200")
        for sock in (silent, slow, whole):
            sock.close()
