"""Ray: indexing with the extraction on Ray workers (``extraction``), and collections of
index shards queried together, one Ray actor per shard (``shards``; the actor's side in
``shard``, the merging of the shards' hits in ``merge``); ``session`` starts or joins Ray
for both."""

from .extraction import BATCH_SIZE, Extractor, index_folder_on_ray
from .session import INSTALL_HINT, import_ray
from ..results import ShardStatus
from .shards import Collection, ShardError, ShardsDownError, ShardSpec, read_collection_file

__all__ = [
    "BATCH_SIZE", "INSTALL_HINT", "Collection", "Extractor", "ShardError",
    "ShardSpec", "ShardStatus", "ShardsDownError", "import_ray", "index_folder_on_ray", "read_collection_file",
]
