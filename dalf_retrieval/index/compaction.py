"""``Compaction``: when and how an index's stored features become compact re-ranking data
(``codec``).

An index set to store compact features keeps them in full until its vocabulary has reached
its full size and it holds ``CODEC_AFTER`` descriptors: the vocabulary is then trained and
every histogram made from full-precision descriptors (a vocabulary that still grows would be
retrained from the compact ones), and the codec gets a sample of the collection's own
descriptors. The codec is then trained once, written beside the database and named in
``index_info`` (``codec_file``), every stored image is rewritten with it, and
``features_compacted`` records that the rewrite is complete; from then on each new image is
stored compact when it is committed. A crash at any point leaves features that read (both
layouts do) and a rewrite that the next update finishes.
"""

from __future__ import annotations

import logging
from pathlib import Path

from ..config import IndexConfig
from ..errors import RetrievalError
from ..results import Progress
from .codec import TRAINING_SAMPLE, Codec, CodecSpec, codec_ident, train_codec
from .features_store import FeatureStore
from .first_stage import FirstStage
from .store import Store
from .vocabulary import sample_evenly

logger = logging.getLogger(__name__)

CODEC_AFTER = 50_000  # stored descriptors before the codec is trained (about 50 images)


class Compaction:
    """The codec of one index and the rewrite of its stored features."""

    def __init__(
        self, directory: Path, store: Store, features: FeatureStore, first_stage: FirstStage, config: IndexConfig, read_only: bool,
    ):
        self.directory, self.store, self.features, self.first_stage = directory, store, features, first_stage
        self.spec = CodecSpec.parse(config.stored_features)
        name = store.info().get("codec_file")
        if name and self.spec is not None and not read_only:  # a writer stores new features with it
            features.use_codec(features.codec_for(codec_ident(name)))

    def due(self) -> bool:
        """Whether an update should train the codec now, or finish a rewrite cut short."""
        if self.spec is None:
            return False
        info = self.store.info()
        if info.get("codec_file"):
            return info.get("features_compacted") != "1"
        quantiser = self.first_stage.quantiser
        full_vocabulary = quantiser is not None and quantiser.size >= self.first_stage.config.vocab_size
        return full_vocabulary and self.store.totals()[1] >= CODEC_AFTER

    def run(self, progress: Progress | None = None) -> int:
        """Train the codec where there is none, then rewrite every full-layout image with
        it; returns the images rewritten."""
        if self.features.codec is None:
            codec = self._train()  # the file first, then its name: a crash between leaves an unused file
            self.store.set_info(codec_file=codec.save(self.directory), features_compacted=0)
            self.features.use_codec(codec)
        sizes = {r["sha256"]: (r["height"], r["width"]) for r in self.store.iter_images()}
        rewritten = self.features.compact_all(sizes, progress)
        self.store.set_info(features_compacted=1)
        return rewritten

    def convert(self, stored_features: str, progress: Progress | None = None) -> int:
        """Switch an index to storing ``stored_features`` ("compact" or a codec spec; an
        index stored in full, or one whose threshold was not reached yet, is converted now);
        returns the images rewritten."""
        spec = CodecSpec.parse(stored_features)
        if spec is None:
            raise RetrievalError(f"{self.directory}: compact features cannot be made full again; re-index into a new index")
        current = self.store.info().get("codec_file")
        if current and spec != self.spec:
            raise RetrievalError(f"{self.directory}: its features are compact already ({self.store.info().get('stored_features')})")
        self.spec = spec
        self.store.set_info(stored_features=stored_features)
        return self.run(progress)

    def _train(self) -> Codec:
        rows = self.store.images()
        with_keypoints = sum(1 for r in rows if r["n_keypoints"])
        stored = (self.features.descriptors(r["sha256"]) for r in rows)
        samples = sample_evenly(stored, TRAINING_SAMPLE, self.first_stage.config.seed, non_empty=with_keypoints)
        logger.info("%s: training the codec of the stored features on %d descriptors", self.directory, len(samples))
        try:
            return train_codec(samples, self.spec, self.first_stage.config.seed)
        except ValueError as err:  # too few descriptors, or a spec that does not fit them
            raise RetrievalError(f"{self.directory}: cannot train the codec of the stored features: {err}") from None
