"""Exceptions of the retrieval engine; all are ``DALFError``s so the CLI reports them alike."""

from dalf_model.errors import DALFError


class RetrievalError(DALFError):
    """Base class of the engine's errors. ``remedy`` names the operation that fixes it, for a
    front end to name its own way (the CLI: its command): "repair" (``check_index`` with
    ``repair``) or "index" (indexing the collection's folder)."""

    def __init__(self, message: str, remedy: str | None = None):
        super().__init__(message)
        self.remedy = remedy


class IndexNotFoundError(RetrievalError):
    """No index exists in the given directory."""


class IndexLockedError(RetrievalError):
    """Another process holds the index's writer lock (the service answers 409 Conflict)."""


class IncompatibleIndexError(RetrievalError):
    """The index was built with another model, format or configuration."""


class NoFeaturesError(RetrievalError):
    """An image yielded no keypoints where some are required."""


class VocabularyError(RetrievalError):
    """The vocabulary cannot be trained or is missing."""


class DamagedIndexError(RetrievalError):
    """The directory holds a database that is not a readable index; it is never replaced."""
