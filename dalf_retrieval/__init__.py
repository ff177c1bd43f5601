"""Deformable-object image retrieval built on DALF local features."""

__version__ = "0.1.0"

from .config import IndexConfig, QueryConfig  # noqa: E402  (needs __version__)
from .errors import IncompatibleIndexError, IndexNotFoundError, NoFeaturesError, RetrievalError, VocabularyError  # noqa: E402
from .results import Hit  # noqa: E402


def __getattr__(name: str):
    """The engine, imported on first use: it imports the network and FAISS, which a command's
    ``--help`` never needs."""
    if name in ("RetrievalEngine", "QueryResult"):
        from . import engine

        return getattr(engine, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "Hit",
    "IncompatibleIndexError",
    "IndexConfig",
    "IndexNotFoundError",
    "NoFeaturesError",
    "QueryConfig",
    "QueryResult",
    "RetrievalEngine",
    "RetrievalError",
    "VocabularyError",
    "__version__",
]
