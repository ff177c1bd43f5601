"""``IndexConfig``: how an index is built, written once in ``index_info`` and checked when
the index is opened; ``QueryConfig``: what one query asks for. Both validated here (errors
name the setting, not a command's flag); the CLI and the HTTP API map their options onto
them and take their defaults from them."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING

from .errors import IncompatibleIndexError, RetrievalError

if TYPE_CHECKING:
    from .index.filters import ImageFilter

# the defaults, written once; the modules that use them import them from here (and this
# module imports nothing heavy, so that the command line's options take them without
# loading the network)
DEFAULT_SHORTLIST = 100  # candidates re-scored per query (0: the plain first stage)
DEFAULT_MAX_SIDE = 1600  # pixels; DALF takes about 2 s and under 1 GB at 1600 x 1200
DEFAULT_BORDER_MARGIN = 16  # pixels; DALF's training border, measured best of 0 / 8 / 16 / 32 (docs/how-it-works.md)
TRACE_DEPTH = 1000  # first-stage ranks a traced query records (``QueryConfig.trace``)
DEFAULT_LINK_CANDIDATES = 20  # first-stage candidates verified per new image (docs/how-it-works.md: linked views)
ENCODINGS = ("paper", "tfidf", "sqrt-tfidf")  # the histogram encodings (``index.bovw``)
SHARD_START_SECONDS = 120.0  # a collection's start waits this long for its shards; a later one joins when it answers
MATCH_LINES = 120  # lines a match picture draws by default, as the page's match view: more are a wall of colour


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
    stored_features: str = "compact"  # what re-ranking reads per image: "compact" (~13 KB, ``index.codec``) or "full" (~270 KB)


# index_info values are text; these are numbers (the configuration's, by its fields' types)
NUMERIC_INFO = {"last_image_id", "vectors_checkpoint"} | {f.name for f in fields(IndexConfig) if isinstance(f.default, int)}


def config_from_info(info: dict, directory: object = "") -> IndexConfig:
    """The configuration an index recorded (``directory`` names it in the error when a
    setting is missing: an index made before that setting, by no release)."""
    missing = [f.name for f in fields(IndexConfig) if f.name not in info]
    if missing:
        raise IncompatibleIndexError(f"{directory}: the index records no {', '.join(missing)}: it was made before the first "
                                     "release; build the index again")
    return IndexConfig(**{f.name: type(f.default)(info[f.name]) for f in fields(IndexConfig)})


def validate(config: IndexConfig, given_method: str | None = None) -> None:
    """Reject configurations that cannot work, naming the setting to change. ``method`` is
    one the engine makes, or the name of a feature method given as an object (``given_method``)."""
    from dalf_model.precisions import check_precision

    from .index.codec import CodecSpec
    from .index.vector_index import SEARCH_KINDS
    from .index.vocabulary import SAMPLES_PER_WORD
    from .methods import ENGINE_METHODS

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
    check_precision(config.precision)
    for name in ("mask_margin", "border_margin", "links"):
        if getattr(config, name) < 0:
            raise RetrievalError(f"{name} must be >= 0, got {getattr(config, name)}")
    if config.top_k < 1:
        raise RetrievalError(f"top_k must be positive, got {config.top_k}")
    try:
        CodecSpec.parse(config.stored_features)
    except ValueError as err:
        raise RetrievalError(str(err)) from None


@dataclass(frozen=True)
class QueryConfig:
    """What a query asks for, the same whichever interface asks (``RetrievalEngine.query``)."""

    k: int = 20  # hits returned (fewer if the index holds fewer)
    rerank: int = DEFAULT_SHORTLIST  # first-stage candidates re-scored by verified matches (0: the paper's plain BoVW ranking)
    expand: bool = False  # query expansion from the best verified hits (needs rerank)
    refine: bool = True  # a second pass: a masked query on its mask enlarged, a photo without one on its best hit's region or the photo enlarged
    exclude_self: bool = False  # leave out the indexed copies of the query's own file (same bytes)
    confident_only: bool = False  # only the hits verified beyond what unrelated images reach (needs rerank)
    keypoints: int | None = None  # keypoints extracted from the query (None: the index's top_k)
    regions: bool = True  # a photo without a mask: the first stage also ranks by its regions (``index.regions``)
    trace: bool = False  # record each stage's ranking in the result (``QueryTrace``: which stage lost an image)
    labels: tuple[str, ...] = ()  # only images of these labels (none: any label)
    under: str = ""  # only images whose key is under this folder of the collection ('': any)
    since: str = ""  # only images indexed at or after this time, ISO 8601, UTC unless it names a zone ('': any)

    def validate(self) -> QueryConfig:
        """This configuration, refused with the setting to change when it cannot be answered."""
        if self.k <= 0:
            raise RetrievalError(f"k must be positive, got {self.k}")
        if self.rerank < 0:
            raise RetrievalError(f"rerank must be >= 0, got {self.rerank}")
        if self.expand and self.rerank == 0:
            raise RetrievalError("query expansion uses verified hits: expand needs rerank > 0")
        if self.confident_only and self.rerank == 0:
            raise RetrievalError("confident hits are verified ones: confident_only needs rerank > 0")
        if self.keypoints is not None and self.keypoints < 1:
            raise RetrievalError(f"a query needs at least one keypoint, got keypoints={self.keypoints}")
        from .index.filters import normalised_since, normalised_under

        if isinstance(self.labels, str) or not all(isinstance(label, str) for label in self.labels):
            raise RetrievalError(f"labels must be a sequence of label names, got {self.labels!r}")
        try:
            since = normalised_since(self.since)
        except ValueError as err:
            raise RetrievalError(str(err)) from None
        return replace(self, labels=tuple(dict.fromkeys(self.labels)), under=normalised_under(self.under), since=since)

    @property
    def kept(self) -> ImageFilter:
        """The images this query may return (an empty filter: all)."""
        from .index.filters import ImageFilter

        return ImageFilter(self.labels, self.under, self.since)
