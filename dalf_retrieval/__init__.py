"""Deformable-object image retrieval built on DALF local features."""

__version__ = "0.1.0"
