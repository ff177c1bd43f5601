"""``IndexConfig``: how an index is built, written once in ``index_info`` and checked when
the index is opened, with its validation (errors name the setting, not a command's flag)."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from dalf_model.extractor import resolve_precision

from .errors import RetrievalError
from .index.bovw import ENCODINGS
from .index.codec import COMPACT, FULL, CodecSpec
from .index.vector_index import SEARCH_KINDS
from .index.vocabulary import SAMPLES_PER_WORD
from .methods import DEFAULT_BORDER_MARGIN, DEFAULT_MAX_SIDE, ENGINE_METHODS
from .rerank.links import DEFAULT_LINK_CANDIDATES


@dataclass(frozen=True)
class IndexConfig:
    """How an index is built; stored in ``index_info`` and checked when it is opened."""

    method: str = "dalf"  # feature method: "dalf", "sift", "orb" or "akaze" (see ``methods``)
    vocab_size: int = 2000  # visual words (fewer while the collection is small; see FirstStage.vocabulary_size)
    sample: int = 100_000  # descriptors sampled evenly over the images to train them
    encoding: str = "sqrt-tfidf"  # "sqrt-tfidf" (measured best with 2000 words), "tfidf" or "paper"
    top_k: int = 1024  # keypoints per image
    seed: int = 0  # K-Means and sampling seed
    search: str = "auto"  # "exact", "compressed" (IVF-PQ, for millions) or "auto" (compressed from 50,000 images)
    precision: str = "auto"  # DALF: "float32", "bfloat16", "float32-openvino", "int8-hardnet", "int8" or "auto" (the fastest as accurate as float32 here)
    mask_margin: int = 0  # keep keypoints this many pixels inside their mask (0: the paper's protocol)
    max_side: int = DEFAULT_MAX_SIDE  # extract from images downscaled to this longer side (0: full size)
    border_margin: int = DEFAULT_BORDER_MARGIN  # drop keypoints this many pixels from the image border (0: keep them)
    links: int = DEFAULT_LINK_CANDIDATES  # candidates verified per new image to link it to its views (0: no links)
    stored_features: str = COMPACT  # what re-ranking reads per image: "compact" (~13 KB, ``index.codec``) or "full" (~270 KB)


# what an index made before a setting was recorded did: DALF at full size, border keypoints kept, no links, full features
LEGACY_DEFAULTS = IndexConfig(max_side=0, border_margin=0, links=0, stored_features=FULL)

# index_info values are text; these are numbers (the configuration's, by its fields' types)
NUMERIC_INFO = {"format_version", "last_image_id", "vectors_checkpoint"} | {
    f.name for f in fields(IndexConfig) if isinstance(f.default, int)
}


def config_from_info(info: dict) -> IndexConfig:
    """The configuration an index recorded; settings it predates take ``LEGACY_DEFAULTS``."""
    config = IndexConfig(**{
        f.name: type(getattr(LEGACY_DEFAULTS, f.name))(info.get(f.name, getattr(LEGACY_DEFAULTS, f.name)))
        for f in fields(IndexConfig)
    })
    if config.search == "hnsw":  # the former approximate kind; the compressed index replaces it
        return replace(config, search="compressed")
    return config


def validate(config: IndexConfig, given_method: str | None = None) -> None:
    """Reject configurations that cannot work, naming the setting to change. ``method`` is
    one the engine makes, or the name of a feature method given as an object (``given_method``)."""
    if config.method not in ENGINE_METHODS and config.method != given_method:
        raise RetrievalError(f"unknown method {config.method!r}; choose one of {', '.join(ENGINE_METHODS)}")
    if config.encoding not in ENCODINGS:
        raise RetrievalError(f"unknown encoding {config.encoding!r}; choose one of {', '.join(ENCODINGS)}")
    if config.vocab_size < 2:
        raise RetrievalError(f"the vocabulary needs at least 2 words, got vocab_size={config.vocab_size}")
    if config.sample < SAMPLES_PER_WORD * config.vocab_size:
        raise RetrievalError(
            f"{config.vocab_size} words need at least {SAMPLES_PER_WORD * config.vocab_size} sampled descriptors"
            f" ({SAMPLES_PER_WORD} per word), got sample={config.sample}"
        )
    if config.max_side and config.max_side < 64:
        raise RetrievalError(f"max_side must be 0 (no limit) or at least 64 pixels, got {config.max_side}")
    if config.search not in SEARCH_KINDS:
        raise RetrievalError(f"unknown search {config.search!r}; choose one of {', '.join(SEARCH_KINDS)}")
    resolve_precision(config.precision)  # raises on an unknown name
    for name in ("mask_margin", "border_margin", "links"):
        if getattr(config, name) < 0:
            raise RetrievalError(f"{name} must be >= 0, got {getattr(config, name)}")
    if config.top_k < 1:
        raise RetrievalError(f"top_k must be positive, got {config.top_k}")
    try:
        CodecSpec.parse(config.stored_features)
    except ValueError as err:
        raise RetrievalError(str(err)) from None
