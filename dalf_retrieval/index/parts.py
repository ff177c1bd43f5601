"""``IndexParts``: an open index's parts, handed out by ``RetrievalEngine.parts`` to the
code that keeps their invariants itself (``check``'s repairs, the scale benchmark's bulk
loading); everything else goes through the engine's methods."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..linking import Linker
    from .features_store import FeatureStore
    from .first_stage import FirstStage
    from .store import Store


@dataclass(frozen=True)
class IndexParts:
    store: Store  # metadata, histograms, links, the change log
    features: FeatureStore  # what re-ranking reads per image
    first_stage: FirstStage  # the vocabulary and the vectors
    linker: Linker  # the links between views
