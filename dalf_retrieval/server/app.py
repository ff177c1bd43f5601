"""The HTTP API and the web page (FastAPI): routes, the guards in front of them, and one
JSON error line for every failure, never a traceback.

The schema is at ``/openapi.json``; FastAPI's ``/docs`` pages are off because they load
their scripts from a CDN (the page's "API" tab lists the endpoints from the schema instead).
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from dataclasses import asdict
from pathlib import Path

from fastapi import Depends, FastAPI, File, Form, Query, Request, UploadFile
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from dalf_model import DALFError, ImageError, MaskError

from .. import __version__
from ..errors import (DamagedIndexError, IncompatibleIndexError, IndexLockedError, IndexNotFoundError, NoFeaturesError,
                      VocabularyError)
from ..config import QueryConfig
from ..identify import IDENTIFY_HITS, objects, unlabelled
from ..results import Hit
from . import schemas
from .collection import CollectionService, about_page
from .errors import ServiceError
from .limits import BodyLimit, check_declared_type, decode_image, decode_mask, image_header
from .security import HostGuard, safe_filename, write_refusal
from .service import MAX_PAGE, RetrievalService, Upload
from .settings import ServerSettings
from .thumbnails import SIZES

logger = logging.getLogger(__name__)
STATIC = Path(__file__).parent / "static"
MAX_K, MAX_RERANK = 1000, 1000
MAX_LABELS = 100  # labels one query may be restricted to
MAX_ID = 2**63 - 1  # SQLite's largest integer: any id or page mark above it is refused by the schema
ERRORS = {status: {"model": schemas.Error} for status in (400, 401, 403, 404, 409, 413, 415, 422, 503)}
# library errors -> HTTP status (the first match in order wins; anything else of DALFError's: 400)
STATUSES = [(IndexLockedError, 409), (IncompatibleIndexError, 409), (IndexNotFoundError, 503), (DamagedIndexError, 503),
            (VocabularyError, 503), (NoFeaturesError, 422), (ImageError, 400), (MaskError, 400)]


def _error(status: int, message: str) -> JSONResponse:
    line = " ".join(str(message).split()) or "error"
    return JSONResponse({"error": line}, status_code=status)


def _allowed_methods(app: FastAPI, path: str) -> list[str]:
    """The methods the schema documents for ``path`` (Starlette's 405 names only the first
    route that matched): those of its literal route when it has one (``/api/images/paths``
    before ``/api/images/{image_id}``), else of the first pattern that matches."""
    routes = [r for r in app.routes if getattr(r, "methods", None) and r.path_regex.match(path)]
    if not routes:
        return []
    chosen = min((r.path_format for r in routes), key=lambda form: form.count("{"))
    methods = {m for r in routes if r.path_format == chosen for m in r.methods}
    return sorted(methods | ({"HEAD"} if "GET" in methods else set()))  # HEAD: answered as GET (``HeadAsGet``)


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def refused(request: Request, err: ServiceError) -> JSONResponse:
        response = _error(err.status, str(err))
        if err.retry_after is not None:
            response.headers["Retry-After"] = str(err.retry_after)
        return response

    @app.exception_handler(DALFError)
    async def library(request: Request, err: DALFError) -> JSONResponse:
        status = next((code for kind, code in STATUSES if isinstance(err, kind)), 400)
        if isinstance(err, DamagedIndexError):
            request.app.state.service.note_damage(str(err))
        return _error(status, str(err))

    @app.exception_handler(StarletteHTTPException)
    async def http(request: Request, err: StarletteHTTPException) -> JSONResponse:
        response = _error(err.status_code, str(err.detail))
        response.headers.update(err.headers or {})
        if err.status_code == 405:
            response.headers["Allow"] = ", ".join(_allowed_methods(request.app, request.url.path))
        return response

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, err: RequestValidationError) -> JSONResponse:
        first = err.errors()[0] if err.errors() else {}
        where = ".".join(str(part) for part in first.get("loc", ()) if part not in ("body", "query", "path"))
        return _error(422, f"{where}: {first.get('msg', 'invalid request')}" if where else first.get("msg", "invalid request"))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, err: Exception) -> JSONResponse:
        logger.exception("%s %s failed", request.method, request.url.path)
        return _error(500, f"internal error ({type(err).__name__}); the server's log has the details")


def service_for(settings: ServerSettings) -> RetrievalService | CollectionService:
    """The service ``settings`` describe: on one index, or read-only on a collection of shards."""
    return CollectionService(settings) if settings.shards else RetrievalService(settings)


def query_facts(query_id: str | None, result) -> dict:
    """What every answer to an uploaded photo says of the query itself."""
    height, width = result.features.image_size
    return {"query_id": query_id, "keypoints": len(result.features), "width": width, "height": height,
            "seconds": {"extract": round(result.extract_seconds, 4), "search": round(result.search_seconds, 4),
                        "total": round(result.extract_seconds + result.search_seconds, 4)}}


def hit_out(hit: Hit) -> dict:
    """A hit as the API shows it (``Hit.as_json``) with its thumbnail; a collection's hit
    names its shard instead (its ids are the shard's)."""
    return {**hit.as_json(), "thumbnail": None if hit.shard is not None else f"/api/images/{hit.id}/thumbnail"}


class HeadAsGet:
    """ASGI middleware: a HEAD request answered as its GET without the body, as HTTP asks
    (the routes declare GET only; HEAD was 405)."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "HEAD":
            return await self.app(scope, receive, send)

        async def without_body(message):
            await send({**message, "body": b""} if message["type"] == "http.response.body" else message)

        await self.app({**scope, "method": "GET"}, receive, without_body)


def create_app(settings: ServerSettings, service: RetrievalService | CollectionService | None = None) -> FastAPI:
    """The ASGI application for ``settings`` (``service``: one already made, e.g. by a test).
    On a collection of shards: health, info and queries only."""
    service = service or service_for(settings)
    settings = service.settings

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        service.close()

    app = FastAPI(
        title="dalf-retrieval", version=__version__, docs_url=None, redoc_url=None, lifespan=lifespan,
        description="Search an index of deformable-object photographs by photo (DALF local features).",
    )
    app.state.service = service
    _install_error_handlers(app)
    app.add_middleware(BodyLimit, limit=settings.max_upload_bytes)
    app.add_middleware(HeadAsGet)
    app.add_middleware(HostGuard, settings=settings)  # added last: runs first

    def writer(request: Request) -> None:
        """Refuse a write the settings, the token or the request's origin do not allow."""
        headers = request.headers
        refusal = write_refusal(settings, headers.get("authorization"), headers.get("origin"), headers.get("host"))
        if refusal:
            raise ServiceError(*refusal)

    async def read_upload(upload: UploadFile, what: str) -> tuple[str, bytes]:
        name = upload.filename or what
        check_declared_type(name, upload.content_type)
        return name, await upload.read()

    @app.get("/healthz", response_model=schemas.Health, summary="Liveness, and whether the index is there")
    async def healthz() -> dict:
        return {"status": "ok", "index": service.index_state(), "version": __version__}

    @app.get("/api/info", summary="The index's summary and the server's limits")
    async def info() -> dict:
        return {
            **await service.summary(),
            "server": {
                "version": __version__, "writes": settings.writes, "collection": str(settings.collection or "") or None,
                "workers": settings.workers, "max_upload_bytes": settings.max_upload_bytes, "max_pixels": settings.max_pixels,
                "thumbnail_sizes": list(SIZES), "max_k": MAX_K, "default_rerank": QueryConfig.rerank,
            },
        }

    @app.post("/api/query", response_model=schemas.QueryOut, response_model_exclude_unset=True, responses=ERRORS,
              summary="Search by photo")  # exclude_unset: no "shard"/"shards" keys for a single index
    async def query(
        image: UploadFile = File(..., description="The query photo (PNG, JPEG, WebP, BMP or TIFF)."),
        mask: UploadFile = File(None, description="Optional mask of the query's object, same size; non-zero = object."),
        k: int = Query(QueryConfig.k, ge=1, le=MAX_K, description="How many hits."),
        rerank: int = Query(QueryConfig.rerank, ge=0, le=MAX_RERANK, description="First-stage candidates re-scored by verified matches (0: none)."),
        expand: bool = Query(QueryConfig.expand, description="Query expansion from verified hits (needs rerank > 0)."),
        exclude_self: bool = Query(QueryConfig.exclude_self, description="Leave out indexed images byte-identical to the uploaded file."),
        refine: bool = Query(QueryConfig.refine, description="A second pass: with a mask, on its box enlarged; without, on the region the confident best hit's matches cover, else on the photo enlarged."),
        confident_only: bool = Query(QueryConfig.confident_only, description="Only confident hits (needs rerank > 0)."),
        regions: bool = Query(QueryConfig.regions, description="Without a mask: shortlist by the vectors of the photo's regions too."),
        label: list[str] = Query([], max_length=MAX_LABELS, description="Only images of this label; repeated: of any of them."),
        under: str = Query(QueryConfig.under, max_length=1000, description="Only images whose key is under this folder of the collection."),
        since: str = Query(QueryConfig.since, max_length=64, description="Only images indexed at or after this time (ISO 8601; UTC unless it names a zone)."),
    ) -> dict:
        config = QueryConfig(k=k, rerank=rerank, expand=expand, refine=refine, exclude_self=exclude_self,
                             confident_only=confident_only, regions=regions, labels=tuple(label), under=under, since=since).validate()
        query_id, result = await answer(image, mask, config)
        return {**query_facts(query_id, result), "confident": result.confident, "hits": [hit_out(h) for h in result],
                **({"shards": [asdict(s) for s in result.shards]} if result.shards is not None else {})}

    @app.post("/api/identify", response_model=schemas.IdentifyOut, responses=ERRORS, summary="Which object a photo shows")
    async def identify(
        image: UploadFile = File(..., description="The photo (PNG, JPEG, WebP, BMP or TIFF)."),
        mask: UploadFile = File(None, description="Optional mask of its object, same size; non-zero = object."),
        k: int = Query(5, ge=1, le=MAX_K, description="How many objects."),
        label: list[str] = Query([], max_length=MAX_LABELS, description="Only objects of this label; repeated: of any of them."),
        under: str = Query(QueryConfig.under, max_length=1000, description="Only images whose key is under this folder of the collection."),
        since: str = Query(QueryConfig.since, max_length=64, description="Only images indexed at or after this time (ISO 8601; UTC unless it names a zone)."),
    ) -> dict:
        config = QueryConfig(k=max(IDENTIFY_HITS, k), labels=tuple(label), under=under, since=since).validate()
        query_id, result = await answer(image, mask, config)
        # images without a folder take their group's object (a shard's ids are its own: not across shards)
        names = await service.unlabelled_objects() if not settings.shards and unlabelled(result.hits) else {}
        found = objects(result.hits, lambda: names)[:k]
        return {**query_facts(query_id, result), "confident": any(o.confident for o in found),
                "objects": [{**o.as_json(), "views": [hit_out(h) for h in o.views]} for o in found]}

    async def answer(image: UploadFile, mask: UploadFile | None, config: QueryConfig) -> tuple:
        """An uploaded photo (and mask) searched as ``config`` asks: (query id, ``QueryResult``)."""
        name, data = await read_upload(image, "image")
        image_header(data, name, settings.max_pixels)  # refused now, from the header; decoded when a worker takes it
        mask_name, mask_data = (None, b"")
        if mask is not None:
            mask_name, mask_data = await read_upload(mask, "mask")
            image_header(mask_data, mask_name, settings.max_pixels)

        def decode() -> tuple:
            pixels = decode_image(data, name, settings.max_pixels)
            return pixels, (decode_mask(mask_data, mask_name, settings.max_pixels) if mask_name else None)

        return await service.query(decode, config, data if config.exclude_self else None, len(data) + len(mask_data))

    if settings.shards:  # a collection: no search page (it lists and matches one index), no listings, no writes
        app.mount("/static", StaticFiles(directory=STATIC), name="static")

        @app.get("/", include_in_schema=False)
        async def about() -> HTMLResponse:  # a person opening the address sees what is served, not JSON
            return HTMLResponse(about_page(await service.summary(), __version__), headers={"Cache-Control": "no-cache"})

        return app

    @app.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/api/match", response_model=schemas.MatchOut, responses=ERRORS,
             summary="The verified correspondences between a recent query and an indexed image")
    async def match(query_id: str = Query(..., min_length=32, max_length=32, pattern="^[0-9a-f]+$"),
                    image_id: int = Query(..., ge=1, le=MAX_ID)) -> dict:
        return await service.matches(query_id, image_id)

    @app.get("/api/images", response_model=schemas.ImagesPage, responses=ERRORS, summary="Indexed images, a page at a time")
    async def images(
        after: int = Query(0, ge=0, le=MAX_ID, description="The `next` of the previous page (0: the first page)."),
        limit: int = Query(50, ge=1, le=MAX_PAGE),
        label: str | None = Query(None, max_length=1000, description="Only this label."),
        search: str | None = Query(None, max_length=200, description="Only paths containing this text."),
    ) -> dict:
        return await service.images(after, limit, label, search)

    @app.get("/api/groups", response_model=schemas.GroupsOut, responses=ERRORS, summary="The collection's objects, found from the links between views")
    async def groups(min_size: int = Query(2, ge=2, le=1000, description="Views a group has at least.")) -> dict:
        return await service.groups(min_size)

    @app.get("/api/images/{image_id:int}", response_model=schemas.ImageOut, responses=ERRORS, summary="One indexed image")
    async def image(image_id: int = PathParam(..., ge=1, le=MAX_ID)) -> dict:
        return await service.image(image_id)

    @app.get("/api/images/{image_id:int}/thumbnail", responses={**ERRORS, 200: {"content": {"image/jpeg": {}}}},
             response_class=Response, summary="A JPEG of an indexed image (cached)")
    async def thumbnail(image_id: int = PathParam(..., ge=1, le=MAX_ID),
                        size: int = Query(256, description="Longer side in pixels.", json_schema_extra={"enum": list(SIZES)})) -> Response:
        if size not in SIZES:  # the schema lists them; a query string's "128" is checked here
            raise ServiceError(422, f"size: one of {', '.join(map(str, SIZES))}, not {size}")
        data = await service.thumbnail(image_id, size)
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=300"})

    @app.post("/api/images", response_model=schemas.AddOut, responses=ERRORS, dependencies=[Depends(writer)],
              summary="Upload images into the collection folder and index them")
    async def upload(
        files: list[UploadFile] = File(..., min_length=1, description="Images, and masks named <stem>.mask.png beside their image."),
        folder: str = Form("", max_length=500, description="Sub-folder of the collection (the images' label); '' for its top."),
    ) -> dict:
        uploads = []
        for item in files:
            name, data = await read_upload(item, "file")
            name = safe_filename(name)
            checker = decode_mask if name.lower().endswith(".mask.png") else decode_image
            await run_in_threadpool(checker, data, name, settings.max_pixels)
            uploads.append(Upload(name, data))
        return await service.add_uploads(uploads, folder)

    @app.post("/api/images/paths", response_model=schemas.AddOut, responses=ERRORS, dependencies=[Depends(writer)],
              summary="Index files or folders that are in the collection folder already")
    async def add_paths(body: schemas.PathsIn) -> dict:
        return await service.add_paths(body.paths)

    @app.delete("/api/images/{image_id:int}", response_model=schemas.RemoveOut, responses=ERRORS, dependencies=[Depends(writer)],
                summary="Forget an indexed image (its file is left alone)")
    async def remove(image_id: int = PathParam(..., ge=1, le=MAX_ID)) -> dict:
        return await service.remove(image_id)

    return app
