"""Deformable-object image retrieval built on DALF local features."""

__version__ = "0.1.0"

from .engine import Hit, IndexConfig, RetrievalEngine  # noqa: E402  (needs __version__)
from .errors import IncompatibleIndexError, IndexNotFoundError, NoFeaturesError, RetrievalError, VocabularyError  # noqa: E402

__all__ = [
    "Hit",
    "IncompatibleIndexError",
    "IndexConfig",
    "IndexNotFoundError",
    "NoFeaturesError",
    "RetrievalEngine",
    "RetrievalError",
    "VocabularyError",
    "__version__",
]
