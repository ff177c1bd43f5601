"""Exceptions the feature extractor raises; the CLI turns each into a one-line error."""


class DALFError(Exception):
    """Base class of every error this package raises on purpose."""


class WeightsError(DALFError):
    """The model weights cannot be found, downloaded or trusted."""


class ImageError(DALFError):
    """An image cannot be read or is unsuitable for the network."""


class MaskError(DALFError):
    """A mask cannot be read or does not fit its image."""
