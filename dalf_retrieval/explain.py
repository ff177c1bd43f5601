"""Match pictures of a query's hits (``dalf-retrieve query --explain``): the query beside
each hit with the correspondences its query verified, drawn from the ``QueryResult`` itself,
so the picture shows what ranked the hit, without extracting or matching again."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dalf_model import Features
from dalf_model.image_io import load_image

from .rerank.draw import draw_matches
from .search import QueryResult


def explain_hits(
    result: QueryResult, query_pixels: np.ndarray, query_name: str,
    stored: Callable[[int], tuple[Path, Features]], folder: str | os.PathLike,
) -> list[Path]:
    """For each hit of ``result``, ``<rank>_<name>.png`` in ``folder``; ``stored`` gives a
    hit's file and stored features. Returns the files written."""
    written = []
    for hit in result:
        path, features = stored(hit.id)
        in_query, in_hit = result.matches_for(hit.id, features)
        target = Path(folder) / f"{hit.rank:02d}_{Path(hit.path).with_suffix('').as_posix().replace('/', '_')}.png"
        draw_matches(query_pixels, load_image(path), in_query, in_hit, target, (query_name, f"#{hit.rank} {hit.path}"))
        written.append(target)
    return written
