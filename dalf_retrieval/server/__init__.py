"""The HTTP retrieval service and its web page (``dalf-retrieve serve``).

``settings`` (configuration and the exposure rule), ``limits`` (upload size, type and pixel
checks, the bounded query queue), ``security`` (token, origin, host and path checks), ``service`` (queries and writes
on the engine, threads), ``collection`` (queries on a collection of shards, read-only), ``thumbnails`` (the bounded cache), ``schemas`` (the API's JSON),
``app`` (the FastAPI routes), ``run`` (uvicorn), ``static/`` (the page: HTML, CSS and plain
JavaScript, no build step, nothing from a CDN).
"""

from .settings import TOKEN_ENV, ServerSettings

_LAZY = {"create_app": "app", "service_for": "app", "CollectionService": "collection", "RetrievalService": "service"}


def __getattr__(name: str):
    """The service and its app, imported on first use: FastAPI and the engine are not needed
    for the settings (the command line's options take their defaults from them)."""
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)

__all__ = ["CollectionService", "RetrievalService", "ServerSettings", "TOKEN_ENV", "create_app", "service_for"]
