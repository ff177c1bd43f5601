"""Who may do what: the write token, cross-site requests, DNS rebinding, and paths that
must stay inside the collection folder.

- Writes need ``Authorization: Bearer <token>`` when the service has a token.
- A write whose ``Origin`` is another site is refused: a page elsewhere can make the user's
  browser post a form to 127.0.0.1, and the browser sends it (no CORS preflight for forms).
- On a loopback address only loopback ``Host`` names are served, so a hostile DNS name
  pointed at 127.0.0.1 cannot read the index through the user's browser.
- A path from a request is resolved, links included, and must stay inside the collection.
"""

from __future__ import annotations

import hmac
import os
import re
from pathlib import Path
from urllib.parse import urlsplit

from .errors import ServiceError
from .settings import LOOPBACK_NAMES, ServerSettings, is_loopback

SAFE_NAME = re.compile(r"^[\w][\w .()+,=@~-]*$")  # letters, digits, a few separators; no leading dot


def host_name(header: str) -> str:
    """The name of a ``Host`` header, without its port ("[::1]:8000" -> "::1")."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[1:].split("]", 1)[0]
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


def host_allowed(settings: ServerSettings, header: str | None) -> bool:
    """Whether a request's ``Host`` may be answered (any when listening beyond loopback)."""
    if not is_loopback(settings.host):
        return True
    name = host_name(header or "")
    return is_loopback(name) or name in LOOPBACK_NAMES or name in {h.lower() for h in settings.allowed_hosts}


def write_refusal(settings: ServerSettings, authorization: str | None, origin: str | None, host: str | None) -> tuple[int, str] | None:
    """(status, reason) when a write request must be refused, else None."""
    if settings.read_only:
        return 403, "this server is read-only"
    if origin and origin != "null" and urlsplit(origin).netloc.lower() != (host or "").lower():
        return 403, f"cross-site write from {origin} refused"
    if origin == "null":
        return 403, "cross-site write from an opaque origin refused"
    if settings.token:
        scheme, _, given = (authorization or "").partition(" ")
        if scheme.lower() != "bearer" or not given:
            return 401, "this write needs the server's token (Authorization: Bearer TOKEN)"
        if not hmac.compare_digest(given.strip().encode(), settings.token.encode()):
            return 401, "wrong token"
    return None


def inside(root: Path, requested: str | os.PathLike) -> Path:
    """``requested`` (relative to ``root``, or absolute) as an absolute path under ``root``
    as the index keys it (links not followed); refused (403) when it, or the file a link
    in it leads to, is outside ``root``."""
    text = os.fspath(requested)
    if "\x00" in text:
        raise ServiceError(400, "a path may not contain NUL characters")
    shown = text if len(text) <= 120 else f"{text[:120]}..."
    candidate = Path(os.path.abspath(root / text))
    try:
        real_root, real = root.resolve(), candidate.resolve()
        candidate.exists()  # a missing file is the caller's 404; a name too long raises here
    except OSError as err:  # a name or path longer than the file system takes, a link loop
        raise ServiceError(400, f"{shown}: not a usable path ({err.strerror or err})") from None
    if not (candidate.is_relative_to(root) and real.is_relative_to(real_root)):
        raise ServiceError(403, f"{shown}: outside the collection folder")
    return candidate


def safe_filename(name: str) -> str:
    """An uploaded file's name, as it will be written: its last component only, refused
    (400) when empty, hidden, or made of other characters than letters, digits and
    ``._-+,=@~()`` and spaces."""
    base = name.replace("\\", "/").rsplit("/", 1)[-1].strip()
    if not base or base in (".", "..") or len(base) > 200 or not SAFE_NAME.match(base):
        raise ServiceError(400, f"{name!r}: not an acceptable file name (letters, digits, spaces and ._-+,=@~() only)")
    return base


def safe_folder(root: Path, folder: str) -> Path:
    """The folder under ``root`` an upload goes to ("" for the root itself); each part a
    safe name, no ``..``, and inside ``root`` once links are resolved."""
    parts = [p for p in folder.replace("\\", "/").split("/") if p not in ("", ".")]
    for part in parts:
        if part == ".." or not SAFE_NAME.match(part):
            raise ServiceError(400, f"{folder!r}: not an acceptable folder (names of letters, digits and ._-+,=@~() only)")
    return inside(root, "/".join(parts)) if parts else root


SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"content-security-policy",
     b"default-src 'self'; img-src 'self' blob: data:; style-src 'self'; script-src 'self'; "
     b"connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'"),
]


class HostGuard:
    """ASGI middleware: answers 421 to a ``Host`` this server does not serve (DNS
    rebinding), and adds headers that keep the page from being framed or its responses
    sniffed, and its scripts to the server's own."""

    def __init__(self, app, settings: ServerSettings) -> None:
        self.app, self.settings = app, settings

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        host = dict(scope.get("headers") or []).get(b"host", b"").decode("latin-1")
        if not host_allowed(self.settings, host):
            body = b'{"error": "this server does not answer to that host name"}'
            await send({"type": "http.response.start", "status": 421,
                        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
            return await send({"type": "http.response.body", "body": body})

        async def with_headers(message):
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), *SECURITY_HEADERS]}
            await send(message)

        await self.app(scope, receive, with_headers)
