"""DALF deformation-aware local features (Potje et al., CVPR 2023) in PyTorch."""

from .openmp import let_idle_threads_sleep

let_idle_threads_sleep()  # before torch is imported below (openmp.py says why)

from .errors import DALFError, ImageError, MaskError, WeightsError

# the network's names import PyTorch: loaded on first use, so that importing the errors (a
# command's --help, an index's summary) does not
_LAZY = {"DALFExtractor": "extractor", "Features": "features", "load_dalf": "extractor", "DALF": "network",
         "resolve_weights": "weights"}


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    globals()[name] = value
    return value


__all__ = [
    "DALF",
    "DALFError",
    "DALFExtractor",
    "Features",
    "ImageError",
    "MaskError",
    "WeightsError",
    "load_dalf",
    "resolve_weights",
]
