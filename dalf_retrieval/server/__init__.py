"""The HTTP retrieval service and its web page (``dalf-retrieve serve``).

``settings`` (configuration and the exposure rule), ``limits`` (upload size, type and pixel
checks, the bounded query queue), ``security`` (token, origin, host and path checks), ``service`` (queries and writes
on the engine, threads), ``collection`` (queries on a collection of shards, read-only), ``thumbnails`` (the bounded cache), ``schemas`` (the API's JSON),
``app`` (the FastAPI routes), ``run`` (uvicorn), ``static/`` (the page: HTML, CSS and plain
JavaScript, no build step, nothing from a CDN).
"""

from .app import create_app, service_for
from .collection import CollectionService
from .service import RetrievalService
from .settings import TOKEN_ENV, ServerSettings

__all__ = ["CollectionService", "RetrievalService", "ServerSettings", "TOKEN_ENV", "create_app", "service_for"]
