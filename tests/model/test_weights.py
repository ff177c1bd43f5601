"""Weights resolution: explicit path > $DALF_WEIGHTS > cache > checked download."""

from __future__ import annotations

import functools
import http.server
import threading
from pathlib import Path

import pytest

from dalf_model import WeightsError, load_dalf, resolve_weights
from dalf_model.weights import WEIGHTS_FILENAME, WEIGHTS_SHA256, cache_dir, file_sha256


@pytest.fixture
def no_env(monkeypatch):
    monkeypatch.delenv("DALF_WEIGHTS", raising=False)


@pytest.fixture
def fake_weights(tmp_path) -> Path:
    path = tmp_path / "fake.pth"
    path.write_bytes(b"not the DALF weights")
    return path


@pytest.fixture
def serve(tmp_path):
    """Serve a folder over HTTP on loopback; yields a function giving a file's URL."""
    root = tmp_path / "www"
    root.mkdir()
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(root))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield root, lambda name: f"http://127.0.0.1:{server.server_port}/{name}"
    server.shutdown()


def test_official_checksum(weights_path):
    assert file_sha256(weights_path) == WEIGHTS_SHA256


def test_explicit_path_wins(weights_path, fake_weights, monkeypatch):
    monkeypatch.setenv("DALF_WEIGHTS", str(fake_weights))
    assert resolve_weights(weights_path) == weights_path


def test_env_var_is_used(weights_path, monkeypatch):
    monkeypatch.setenv("DALF_WEIGHTS", str(weights_path))
    assert resolve_weights() == weights_path
    assert load_dalf().weights_sha256 == WEIGHTS_SHA256


@pytest.mark.parametrize("source", ["explicit", "env", "cache"])
def test_wrong_checksum_is_refused(fake_weights, monkeypatch, no_env, source):
    if source == "env":
        monkeypatch.setenv("DALF_WEIGHTS", str(fake_weights))
    elif source == "cache":
        cache_dir().mkdir(parents=True, exist_ok=True)
        (cache_dir() / WEIGHTS_FILENAME).write_bytes(fake_weights.read_bytes())
    with pytest.raises(WeightsError, match="does not match"):
        resolve_weights(fake_weights if source == "explicit" else None, allow_download=False)


def test_unchecked_load_of_a_non_checkpoint_is_a_clear_error(fake_weights):
    with pytest.raises(WeightsError, match="not a DALF checkpoint"):
        load_dalf(fake_weights, sha256=None)


def test_missing_explicit_path(tmp_path):
    with pytest.raises(WeightsError, match="nope.pth: weights file not found"):
        resolve_weights(tmp_path / "nope.pth")


def test_cache_is_used(weights_path, no_env):
    cache_dir().mkdir(parents=True, exist_ok=True)
    cached = cache_dir() / WEIGHTS_FILENAME
    cached.write_bytes(weights_path.read_bytes())
    assert resolve_weights(allow_download=False) == cached


def downloaded_files() -> list[str]:
    """What the cache holds besides the CPU tuning file and the int8 models the test fixtures put there."""
    return sorted(p.name for p in cache_dir().glob("*") if not p.name.startswith("tuning-") and p.name != "openvino")


def test_download_is_verified_then_cached(weights_path, serve, no_env):
    root, url = serve
    (root / "w.pth").write_bytes(weights_path.read_bytes())
    path = resolve_weights(url=url("w.pth"))
    assert path == cache_dir() / WEIGHTS_FILENAME and file_sha256(path) == WEIGHTS_SHA256
    assert downloaded_files() == [WEIGHTS_FILENAME]


def test_bad_download_is_refused_and_not_kept(fake_weights, serve, no_env):
    root, url = serve
    (root / "w.pth").write_bytes(fake_weights.read_bytes())
    with pytest.raises(WeightsError, match="downloaded file refused"):
        resolve_weights(url=url("w.pth"))
    assert downloaded_files() == []


def test_a_training_checkpoint_loads_from_a_path_but_is_no_download(serve, no_env, tmp_path):
    import torch

    from dalf_model import DALF
    from dalf_model.weights import TRAINING_CHECKPOINT_KEY

    trained = tmp_path / "trained.pth"
    torch.save({TRAINING_CHECKPOINT_KEY: 1, "model": DALF().state_dict()}, trained)
    assert resolve_weights(trained) == trained and load_dalf(trained).weights_sha256 == file_sha256(trained)
    root, url = serve
    (root / "w.pth").write_bytes(trained.read_bytes())
    with pytest.raises(WeightsError, match="downloaded file refused"):  # the official URL serves the released file only
        resolve_weights(url=url("w.pth"))
    assert downloaded_files() == []


def test_offline_error_says_where_to_put_the_file(no_env):
    with pytest.raises(WeightsError) as caught:
        resolve_weights(url="http://127.0.0.1:9/unreachable.pth")
    message = str(caught.value)
    assert str(cache_dir() / WEIGHTS_FILENAME) in message and "DALF_WEIGHTS" in message
    with pytest.raises(WeightsError, match="set DALF_WEIGHTS"):
        resolve_weights(allow_download=False)
