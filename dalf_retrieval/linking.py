"""``Linker``: the verified links between indexed images (``rerank.links``), made at the end
of each update for the images that have none yet, batch by batch, so that a run cut short
goes on where it stopped (and ``check --repair`` finishes it)."""

from __future__ import annotations

from collections.abc import Callable

from dalf_model import Features

from .index.first_stage import FirstStage
from .index.rows import ImageRow
from .index.store import Store
from .rerank import links as view_links
from .results import Progress, Stage

LINK_BATCH = 100  # images linked per commit


class Linker:
    """Links of one index: each image verified against its ``candidates`` best first-stage
    candidates (0: no links)."""

    def __init__(
        self, store: Store, first_stage: FirstStage, stored: Callable[[ImageRow], Features], loaded: Callable[[ImageRow], Features],
        candidates: int,
    ):
        self.store, self.first_stage, self.candidates = store, first_stage, candidates
        self.stored = stored  # an image's stored features; OSError when they are lost
        self.loaded = loaded  # the same, or none when they are gone

    def link_pending(self, progress: Progress | None = None) -> int:
        """Make the links of the images that have none yet; returns the images linked."""
        pending = self.store.unlinked_ids() if self.candidates and self.first_stage.quantiser is not None else []
        for start in range(0, len(pending), LINK_BATCH):
            found, rows = {}, self.store.images_by_id(pending[start : start + LINK_BATCH])
            for image_id in list(rows):  # rows gains the candidates' rows
                found[image_id] = self.links_of(image_id, rows)
                if progress:
                    progress(start + len(found), len(pending), Stage("linking the views of each object"))
            self.store.add_links(found)
        return len(pending)

    def links_of(self, image_id: int, rows: dict[int, ImageRow]) -> list[view_links.Link]:
        """An indexed image's confident links among its first-stage candidates."""
        try:
            features = self.stored(rows[image_id])
        except OSError:  # lost features: no links ('check' reports the image)
            return []
        if len(features) == 0:
            return []
        vector = self.first_stage.exact_vectors([image_id], rows)
        candidates = [i for i, _ in self.first_stage.search(vector, self.candidates, rows, frozenset({image_id}))]
        return view_links.confident_links(features, candidates, lambda i: self.loaded(rows[i]))
