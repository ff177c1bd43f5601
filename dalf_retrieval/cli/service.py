"""The HTTP service's commands: serve, bench-serve."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from dalf_retrieval.config import QueryConfig
from dalf_retrieval.server.settings import ServerSettings

from .app import INDEX_DIR, VERBOSE, app, cli_errors, console
from .shards import RAY_ADDRESS_HELP, SHARDS_HELP, START_TIMEOUT_HELP, shard_specs


@app.command()
@cli_errors
def serve(
    index_dir: Path = INDEX_DIR,
    collection: Optional[Path] = typer.Option(None, metavar="DIR", help="Folder uploads are written into and server-side paths must be in (default: the index's folder, when it has one)."),
    host: str = typer.Option(ServerSettings.host, metavar="ADDRESS", help="Address to listen on; beyond loopback, writes need --token (or use --read-only)."),
    port: int = typer.Option(ServerSettings.port, metavar="PORT", help="Port to listen on (0: any free one)."),
    token: Optional[str] = typer.Option(None, envvar="DALF_SERVE_TOKEN", show_envvar=True, metavar="TOKEN", help="Token that write requests must send as 'Authorization: Bearer TOKEN' (at least 8 characters)."),
    read_only: bool = typer.Option(False, "--read-only", help="Serve queries only: no uploads, adds or removals."),
    workers: Optional[int] = typer.Option(None, metavar="N", help="Queries extracted and searched at the same time (default: 1 for an index extracted on OpenVINO, whose networks take every core; else 2)."),
    weights: Optional[Path] = typer.Option(None, metavar="PATH", help="DALF checkpoint (default: $DALF_WEIGHTS, cache, download)."),
    max_upload_mb: float = typer.Option(ServerSettings.max_upload_bytes / (1 << 20), metavar="MB", help="Largest request body accepted."),
    max_pixels: int = typer.Option(ServerSettings.max_pixels, metavar="PIXELS", help="Largest uploaded image (width x height), read from its header before it is decoded."),
    thumbnail_dir: Optional[Path] = typer.Option(None, metavar="DIR", help="Thumbnail cache (default: thumbnails/ in the user cache)."),
    thumbnail_cache_mb: int = typer.Option(ServerSettings.thumbnail_cache_bytes >> 20, metavar="MB", help="Most disk space the thumbnails take; the least recently used go first."),
    allowed_host: Optional[list[str]] = typer.Option(None, metavar="NAME", help="A host name the page may be reached by besides localhost, when listening on loopback (repeatable)."),
    shards: Optional[list[Path]] = typer.Option(None, "--shards", metavar="PATH", help=SHARDS_HELP + " Served read-only, the API without the page: health, info and queries, whose answers say which shards answered."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", metavar="ADDRESS", help=RAY_ADDRESS_HELP),
    start_timeout: float = typer.Option(ServerSettings.shard_start_seconds, "--start-timeout", metavar="SECONDS", min=0.001, help=START_TIMEOUT_HELP),
) -> None:
    """Serve the search page and the HTTP API (OpenAPI schema at /openapi.json) on an index, or the query API on a collection of shards (--shards)."""
    from dalf_retrieval.server.run import serve as run_server

    specs = tuple(shard_specs(shards))
    settings = ServerSettings(
        index_dir, collection=collection, host=host, port=port, token=token or None, read_only=read_only, workers=workers,
        weights=weights, max_upload_bytes=int(max_upload_mb * (1 << 20)), max_pixels=max_pixels, thumbnail_dir=thumbnail_dir,
        thumbnail_cache_bytes=thumbnail_cache_mb << 20, allowed_hosts=tuple(allowed_host or ()), shards=specs, ray_address=ray_address,
        shard_start_seconds=start_timeout,
    )
    served = f"a collection of {len(specs)} shard{'s' if len(specs) > 1 else ''}" if specs else escape(str(index_dir))

    def announce(url: str, service) -> None:
        writes = {"off": "read-only", "token": "writes need the token", "open": "writes open to this machine"}[service.settings.writes]
        console.print(f"serving {served} at {url} ({writes}); Ctrl-C stops", highlight=False, soft_wrap=True)

    console.print("starting Ray, the shards' actors and the model..." if specs else "loading the model...", highlight=False)
    run_server(settings, log_level="info" if VERBOSE["on"] else "warning", announce=announce)


@app.command("bench-serve")
@cli_errors
def bench_serve(
    index_dir: Optional[Path] = typer.Option(None, "--index-dir", metavar="DIR", help="Index to query (default: a temporary index of the built-in 640x480 sample photos)."),
    clients: int = typer.Option(8, metavar="N", help="Concurrent clients, each on its own connection."),
    queries: int = typer.Option(200, metavar="N", help="Queries in all."),
    workers: Optional[int] = typer.Option(None, metavar="N", help="The server's query workers (default: the server's own choice for the index)."),
    k: int = typer.Option(QueryConfig.k, "-k", metavar="K", help="Hits per query."),
    rerank: int = typer.Option(QueryConfig.rerank, metavar="N", help="First-stage candidates re-scored per query (0: none)."),
    timeout: float = typer.Option(600.0, metavar="SECONDS", help="Stop sending after this long, whatever is left."),
    weights: Optional[Path] = typer.Option(None, metavar="PATH", help="DALF checkpoint (default: $DALF_WEIGHTS, cache, download)."),
) -> None:
    """Load-test the HTTP service on 127.0.0.1: errors, p50/p95 latency and throughput."""
    from dalf_retrieval.benchmark import serve_load

    with console.status("load test...") as status:
        report = serve_load.bench_serve(index_dir, clients, queries, workers, k, rerank, timeout, weights, status.update)
    typer.echo(serve_load.format_report(report, k, rerank))
    if report.errors:
        raise typer.Exit(1)
