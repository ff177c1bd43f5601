"""``BenchmarkConfig``: how the benchmark indexes and queries, and the named protocols it
reports (``engine``: the engine's defaults and query path; ``paper``: the DALF paper's 300
words and 10,000 samples without re-ranking)."""

from __future__ import annotations

from dataclasses import dataclass, replace

from dalf_model.precisions import check_precision

from ..config import DEFAULT_BORDER_MARGIN, DEFAULT_LINK_CANDIDATES, DEFAULT_MAX_SIDE, DEFAULT_SHORTLIST, ENCODINGS, IndexConfig
from ..errors import RetrievalError

PAPER_VOCABULARY, PAPER_SAMPLE = 300, 10_000  # the DALF paper's retrieval protocol


@dataclass(frozen=True)
class BenchmarkConfig:
    """The settings of one benchmark run; each is the index's or the query's of the same name."""

    vocab_size: int | None = None  # None: the engine's, sized to the database as the engine sizes it; else exactly this
    sample: int | None = None  # descriptors sampled to train the vocabulary (None: the engine's)
    top_k: int = IndexConfig.top_k  # keypoints per image
    precision: str = "float32"  # DALF's (``dalf_model.precisions``; "auto": the fastest here); the other methods have none
    seed: int = 0  # sampling and K-Means seed
    mask_margin: int = 0  # keypoints this many pixels inside the masks (0: the paper's protocol)
    max_side: int = DEFAULT_MAX_SIDE
    border_margin: int = DEFAULT_BORDER_MARGIN
    rerank: int = DEFAULT_SHORTLIST  # first-stage candidates re-scored per query (0: none)
    query_masks: bool = True  # False: whole query photos against the masked database
    expand: bool = False  # query expansion from verified results
    refine: bool = True  # the second pass of each query (``rerank.region``)
    regions: bool = True  # whole-photo queries shortlisted by their regions too (``index.regions``)
    query_keypoints: int | None = None  # keypoints per query (None: top_k, as ``query``)
    links: int = DEFAULT_LINK_CANDIDATES  # candidates verified per database image to link it to its views
    encodings: tuple[str, ...] = ENCODINGS  # the rows reported per method
    stored_features: tuple[str, ...] = (IndexConfig.stored_features,)  # how the index stores re-ranking data: a row set per method each
    distractors: tuple[int, ...] = (0,)  # generated distractors added to the database (``distractors``): a row set per count

    def checked(self) -> BenchmarkConfig:
        """This configuration, refused when it cannot run."""
        unknown = [e for e in self.encodings if e not in ENCODINGS]
        if unknown or not self.encodings:
            raise RetrievalError(f"unknown encoding {unknown[0] if unknown else ''!r}; choose from {', '.join(ENCODINGS)}")
        from ..index.codec import CodecSpec

        for stored in self.stored_features or ("",):
            try:
                CodecSpec.parse(stored)
            except ValueError as err:
                raise RetrievalError(str(err)) from None
        check_precision(self.precision)
        if not self.distractors or any(n < 0 for n in self.distractors) or len(set(self.distractors)) < len(self.distractors):
            raise RetrievalError(f"distractor counts must be distinct and >= 0, got {', '.join(map(str, self.distractors)) or 'none'}")
        if self.expand and not self.rerank:
            raise RetrievalError("query expansion uses verified results: it needs re-ranking (rerank > 0)")
        return self


PROTOCOLS = {  # what each named protocol fixes, whatever else is asked
    "engine": {},
    "paper": {"vocab_size": PAPER_VOCABULARY, "sample": PAPER_SAMPLE, "rerank": 0},
}


def protocol(name: str, config: BenchmarkConfig = BenchmarkConfig()) -> BenchmarkConfig:
    """``config`` under the named protocol (``PROTOCOLS``)."""
    if name not in PROTOCOLS:
        raise RetrievalError(f"unknown protocol {name!r}; choose one of {', '.join(PROTOCOLS)}")
    if name == "paper" and config.expand:
        raise RetrievalError("query expansion needs re-ranking, which the paper's protocol does not have")
    return replace(config, **PROTOCOLS[name]).checked()
