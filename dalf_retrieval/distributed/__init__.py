"""Ray: indexing with the extraction on Ray workers (``extraction``); ``session`` starts or
joins Ray."""

from .extraction import BATCH_SIZE, Extractor, index_folder_on_ray
from .session import INSTALL_HINT, import_ray

__all__ = ["BATCH_SIZE", "INSTALL_HINT", "Extractor", "import_ray", "index_folder_on_ray"]
