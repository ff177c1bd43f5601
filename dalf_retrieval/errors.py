"""Exceptions of the retrieval engine; all are ``DALFError``s so the CLI reports them alike."""

from dalf_model.errors import DALFError


class RetrievalError(DALFError):
    """Base class of the engine's errors."""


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
