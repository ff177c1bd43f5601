"""What an upload must satisfy before the engine sees it: a bounded request body, an image
type named by its own bytes, a pixel count read from its header before anything is decoded
(a decompression bomb is refused without allocating it), and a clean decode."""

from __future__ import annotations

import contextlib
import io
import json
import threading
import warnings
from collections.abc import Iterator

import cv2
import numpy as np
from PIL import Image
from starlette.exceptions import HTTPException

from dalf_model.image_io import MIN_SIDE

from .errors import ServiceError

RETRY_AFTER = 2  # seconds a client refused for a full queue is told to wait

# what Pillow calls the formats both it (header) and OpenCV (pixels) read
IMAGE_FORMATS = {"PNG": "image/png", "JPEG": "image/jpeg", "WEBP": "image/webp", "BMP": "image/bmp", "TIFF": "image/tiff"}
# declared types a browser or client may send for such files (the bytes decide, not the name)
ACCEPTED_TYPES = {*IMAGE_FORMATS.values(), "image/jpg", "image/pjpeg", "image/x-png", "image/x-ms-bmp", "application/octet-stream", ""}


class BodyLimit:
    """ASGI middleware: a request body over ``limit`` bytes is answered 413 without being
    read further, whether its Content-Length says so or it streams past the limit."""

    def __init__(self, app, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            return await self._refuse(send)
        seen, started = 0, False

        async def counting_receive():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise TooLarge(self.limit)
            return message

        async def tracking_send(message):
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except TooLarge:
            if not started:
                await self._refuse(send)

    async def _refuse(self, send) -> None:
        body = json.dumps({"error": TooLarge(self.limit).detail}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


class TooLarge(HTTPException):
    """A body that grew past the limit while it was read; an HTTP error, so that the
    framework's body parsing passes it on as a 413 instead of a parse error."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"the request is larger than the {limit:,} bytes accepted")


def check_declared_type(name: str, content_type: str | None) -> None:
    """Refuse an upload whose declared type is not an image (415); the bytes are checked after."""
    declared = (content_type or "").split(";")[0].strip().lower()
    if declared not in ACCEPTED_TYPES:
        raise ServiceError(415, f"{name}: {declared} is not an image type; send PNG, JPEG, WebP, BMP or TIFF")


def image_header(data: bytes, name: str, max_pixels: int) -> tuple[str, int, int]:
    """(format, width, height) of an image file's bytes, from its header alone; refuses
    what is not one of ``IMAGE_FORMATS`` (415) and more than ``max_pixels`` (413)."""
    if not data:
        raise ServiceError(400, f"{name}: the file is empty")
    try:
        with warnings.catch_warnings():  # Pillow's own bomb warning: our limit decides
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as image:
                kind, (width, height) = image.format, image.size
    except Image.DecompressionBombError:
        raise ServiceError(413, f"{name}: more than the {max_pixels:,} pixels accepted (a decompression bomb?)") from None
    except (OSError, ValueError, SyntaxError):
        raise ServiceError(415, f"{name}: not a PNG, JPEG, WebP, BMP or TIFF image") from None
    if kind not in IMAGE_FORMATS:
        raise ServiceError(415, f"{name}: {kind} images are not accepted; send PNG, JPEG, WebP, BMP or TIFF")
    if width * height > max_pixels:
        raise ServiceError(413, f"{name}: {width} x {height} pixels is more than the {max_pixels:,} accepted")
    return kind, width, height


def decode_image(data: bytes, name: str, max_pixels: int) -> np.ndarray:
    """An uploaded image as H x W x 3 RGB (uint8, or uint16 for 16-bit files), EXIF
    orientation applied, as ``dalf_model.image_io.read_image`` reads files."""
    image_header(data, name, max_pixels)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if bgr is None:
        raise ServiceError(400, f"{name}: the image could not be decoded (damaged or truncated?)")
    if min(bgr.shape[:2]) < MIN_SIDE:
        raise ServiceError(400, f"{name}: {bgr.shape[1]} x {bgr.shape[0]} pixels is too small (at least {MIN_SIDE} a side)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_mask(data: bytes, name: str, max_pixels: int) -> np.ndarray:
    """An uploaded mask as H x W bool (non-zero = object); its size is checked by the engine."""
    image_header(data, name, max_pixels)
    mask = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH)
    if mask is None:
        raise ServiceError(400, f"{name}: the mask could not be decoded (damaged or truncated?)")
    return mask > 0


class QueryQueue:
    """The queries queued or running and the bytes of their uploads, bounded: one more past
    ``max_pending`` queries, or past ``max_bytes`` of uploads while others wait, is refused
    with 503 and Retry-After. The lock is taken on the event loop: never held for long."""

    def __init__(self, max_pending: int, max_bytes: int) -> None:
        self.max_pending, self.max_bytes = max_pending, max_bytes
        self.pending, self.held = 0, 0
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def admitted(self, held_bytes: int) -> Iterator[None]:
        """A query holding ``held_bytes`` of upload, counted while the block runs, or refused."""
        with self._lock:
            if self.pending >= self.max_pending:
                raise ServiceError(503, f"busy: {self.pending} queries are waiting; try again shortly", retry_after=RETRY_AFTER)
            if self.pending and self.held + held_bytes > self.max_bytes:
                raise ServiceError(503, f"busy: the waiting queries hold {self.held:,} bytes of uploads; try again shortly",
                                   retry_after=RETRY_AFTER)
            self.pending += 1
            self.held += held_bytes
        try:
            yield
        finally:
            with self._lock:
                self.pending -= 1
                self.held -= held_bytes
