"""DALF deformation-aware local features (Potje et al., CVPR 2023) in PyTorch."""

from .openmp import let_idle_threads_sleep

let_idle_threads_sleep()  # before torch is imported below (openmp.py says why)

from .errors import DALFError, ImageError, MaskError, WeightsError
from .extractor import DALFExtractor, Features, load_dalf
from .network import DALF
from .weights import resolve_weights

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
