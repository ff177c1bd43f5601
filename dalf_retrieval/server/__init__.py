"""The HTTP retrieval service and its web page (``dalf-retrieve serve``).

``settings`` (configuration and the exposure rule), ``limits`` (upload size, type and pixel
checks), ``security`` (token, origin, host and path checks), ``service`` (queries and writes
on the engine, threads), ``thumbnails`` (the bounded cache), ``schemas`` (the API's JSON),
``app`` (the FastAPI routes), ``run`` (uvicorn), ``static/`` (the page: HTML, CSS and plain
JavaScript, no build step, nothing from a CDN).
"""

from .app import create_app
from .service import RetrievalService
from .settings import TOKEN_ENV, ServerSettings

__all__ = ["RetrievalService", "ServerSettings", "TOKEN_ENV", "create_app"]
