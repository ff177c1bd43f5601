"""FAISS inner-product search over encoded histograms; FAISS ids are SQLite image ids.

Two structures:
- ``exact``: brute force over float32 vectors (``IndexFlatIP``): 8 KB per image at 2,000
  words, memory-bound (~60 ms a query at 100,000 images on 2 cores).
- ``compressed``: for large collections (``auto`` picks it from ``COMPRESSED_MIN_IMAGES``
  images on). ``PCA512,IVF<lists>,PQ128x4fs,Refine(SQ8)`` from ``index_factory``: a PCA to
  512 dimensions, an inverted file of 4-bit fast-scan product codes (64 bytes an image),
  some of whose lists (``probed_lists``) are scanned for ``REFINE_FACTOR`` x k candidates,
  re-scored with 8-bit scalar-quantised vectors (2,000 bytes an image at 2,000 words). The
  engine then re-scores the hits exactly from their histograms. BoW vectors of unrelated
  images are all about equally similar, so a small inverted file must scan many of its
  lists to find the exact top 100. Trained once, on a sample; vectors are appended after.
  It cannot delete: removed ids are left in place and filtered (``search``'s
  ``excluded``) until the next full rebuild.

Measured recall against exact search and memory per image are in docs/scale.md
(``dalf-retrieve bench-retrieval --images``).
"""

from __future__ import annotations

from pathlib import Path

import faiss
import numpy as np

from ..atomic import write_atomically

SEARCH_KINDS = ("auto", "exact", "compressed")
COMPRESSED_MIN_IMAGES = 50_000
PCA_DIMENSIONS, PQ_BYTES = 512, 64
REFINE_FACTOR = 25  # shortlist of the product codes, in multiples of k
MIN_SCANNED, MIN_PROBED_SHARE = 50_000, 16  # a search scans this many vectors, and this share of the lists, at least (probed_lists)
TRAINING_IMAGES = 100_000  # at most this many vectors train the compressed index
COMPRESSED_MIN_TRAINING = 2 * PCA_DIMENSIONS  # fewer images than this are searched exactly, whatever the kind
FEW_ALLOWED = 20_000  # a filter keeping at most this many of a compressed index's images scores each (VectorIndex._search_among)


def resolve_kind(kind: str, size: int) -> str:
    """``auto`` -> ``exact`` or ``compressed`` by collection size; a collection too small
    to train a compressed index is searched exactly."""
    if kind not in SEARCH_KINDS:
        raise ValueError(f"unknown search kind {kind!r}")
    if kind == "auto":
        return "compressed" if size >= COMPRESSED_MIN_IMAGES else "exact"
    return "exact" if kind == "compressed" and size < COMPRESSED_MIN_TRAINING else kind


def inverted_lists(size: int) -> int:
    """Lists of the inverted file for ``size`` images: a power of two near 2 sqrt(size),
    with at least 39 training vectors each, as FAISS's k-means wants."""
    lists = 2 ** int(np.round(np.log2(max(2.0, 2 * np.sqrt(size)))))
    while lists > 16 and lists * 39 > min(size, TRAINING_IMAGES):
        lists //= 2
    return lists


def probed_lists(lists: int, size: int) -> int:
    """Inverted lists one search scans in a collection of ``size`` images: enough for
    ``MIN_SCANNED`` vectors, and at least one in ``MIN_PROBED_SHARE``. Measured against exact
    search (top 100): at 10^5 images, half of the 512 lists found 0.946 and all of them 0.957
    (the PCA, not the lists, limits it there); at 10^6, a sixteenth of the 2,048 found 0.998,
    as many as half did, in a third of the time."""
    per_list = max(1.0, size / lists)
    return int(min(lists, max(lists // MIN_PROBED_SHARE, np.ceil(MIN_SCANNED / per_list))))


class VectorIndex:
    """An ``IndexIDMap2`` over an exact or a compressed inner-product index of unit vectors,
    and the ids removed from it that a compressed index still holds (``removed``)."""

    def __init__(self, index: faiss.Index, removed: np.ndarray | None = None) -> None:
        self.index = index
        self.removed = np.zeros(0, np.int64)
        self._params: faiss.SearchParameters | None = None
        self._ids: np.ndarray | None = None
        self._ids_sorted = False
        self._appended: VectorIndex | None = None  # see keep_appends_apart
        self._tune()
        if removed is not None:
            self.remove(removed)

    @classmethod
    def exact(cls, dim: int) -> VectorIndex:
        return cls(faiss.IndexIDMap2(faiss.IndexFlatIP(dim)))

    @classmethod
    def compressed(cls, training: np.ndarray, size: int) -> VectorIndex:
        """An empty compressed index trained on ``training`` (unit vectors) for a
        collection of about ``size`` images."""
        dim = training.shape[1]
        pca = min(PCA_DIMENSIONS, dim - dim % 2)  # 4-bit fast-scan codes want an even dimension
        subquantisers = min(2 * PQ_BYTES, pca)
        while pca % subquantisers:
            subquantisers -= 1
        spec = f"PCA{pca},IVF{inverted_lists(size)},PQ{subquantisers}x4fs,Refine(SQ8)"
        inner = faiss.index_factory(dim, spec, faiss.METRIC_INNER_PRODUCT)
        inner.train(np.ascontiguousarray(training, np.float32))
        return cls(faiss.IndexIDMap2(inner))

    @classmethod
    def load(cls, path: Path, removed: np.ndarray | None = None) -> VectorIndex:
        return cls(faiss.read_index(str(path)), removed)

    def save(self, path: Path) -> None:
        if self._appended is not None:
            raise RuntimeError("an index that keeps its appends apart cannot be saved")
        write_atomically(path, lambda tmp: faiss.write_index(self.index, str(tmp)))

    def _tune(self) -> None:
        """Set the lists a search scans for the vectors held now (``probed_lists``)."""
        if self.kind == "compressed":
            ivf = faiss.extract_index_ivf(faiss.downcast_index(self.index.index))
            ivf.nprobe = probed_lists(ivf.nlist, self.index.ntotal)
            if self._params is not None:
                self._params.base_index_params.nprobe = ivf.nprobe

    @property
    def kind(self) -> str:
        return "exact" if isinstance(faiss.downcast_index(self.index.index), faiss.IndexFlat) else "compressed"

    def __len__(self) -> int:
        """Vectors searched (removed ones not counted)."""
        return self.index.ntotal - len(self.removed) + (len(self._appended) if self._appended else 0)

    def keep_appends_apart(self) -> None:
        """Append to a second, small index from now on (compressed only). FAISS grows a code
        array by copying it: appending one image to a loaded 10^6-image index would hold its
        2 GB of codes twice for a moment. For readers, which never save."""
        if self.kind == "compressed" and self._appended is None:
            self._appended = self.emptied()

    def emptied(self) -> VectorIndex:
        """The same structure and training, with no vectors, made without copying the
        vectors first (a clone of a 10^6-image index would copy its 2 GB of SQ8 codes)."""
        if self.kind == "exact":
            return VectorIndex.exact(self.index.d)
        refine = faiss.downcast_index(self.index.index)
        base = faiss.clone_index(refine.base_index)  # the fast-scan codes: 64 bytes an image
        base.reset()
        codes = faiss.downcast_index(refine.refine_index)
        rescoring = faiss.IndexScalarQuantizer(codes.d, codes.sq.qtype, codes.metric_type)
        rescoring.sq.trained = codes.sq.trained
        rescoring.is_trained = True
        return VectorIndex(faiss.IndexIDMap2(faiss.IndexRefine(base, rescoring)))

    def add(self, ids: np.ndarray, vectors: np.ndarray) -> None:
        if self._appended is not None:
            self._appended.add(ids, vectors)
        elif len(ids):
            self.index.add_with_ids(np.ascontiguousarray(vectors, np.float32), np.asarray(ids, np.int64))
            self._tune()

    def remove(self, ids: np.ndarray) -> None:
        """Delete ``ids`` (exact), or leave them out of every search from now on (compressed:
        the structure cannot delete; a rebuild drops them). Ids must not come back."""
        ids = np.asarray(ids, np.int64)
        if not len(ids):
            return
        if self._appended is not None:
            self._appended.remove(ids)
        if self.kind == "exact":
            self.index.remove_ids(ids)
            return
        self.removed = np.union1d(self.removed, ids[np.isin(ids, self._id_map())])  # those held here: __len__ counts them
        positions = np.flatnonzero(np.isin(self._id_map(), self.removed)).astype(np.int64)
        batch = faiss.IDSelectorBatch(positions)
        ivf = faiss.SearchParametersIVF()
        ivf.nprobe = faiss.extract_index_ivf(faiss.downcast_index(self.index.index)).nprobe
        ivf.sel = faiss.IDSelectorNot(batch)
        params = faiss.IndexRefineSearchParameters()
        params.base_index_params, params.k_factor, params.sel = ivf, REFINE_FACTOR, ivf.sel
        self._params = params
        self._kept = (batch, ivf)  # FAISS holds raw pointers to these: they must stay alive

    def _id_map(self) -> np.ndarray:
        """FAISS's position -> id table, read once per change."""
        if self._ids is None or len(self._ids) != self.index.ntotal:
            self._ids = faiss.vector_to_array(self.index.id_map)
            self._ids_sorted = bool(np.all(self._ids[1:] > self._ids[:-1]))
        return self._ids

    def _positions(self, ids: np.ndarray) -> np.ndarray:
        """The positions of the sorted ``ids`` held here: a binary search where ids were added
        in order, as the engine adds them (a pass over every position otherwise)."""
        held = self._id_map()
        if not self._ids_sorted:
            return np.flatnonzero(np.isin(held, ids)).astype(np.int64)
        at = np.searchsorted(held, ids)
        inside = at < len(held)
        at, wanted = at[inside], ids[inside]
        return at[held[at] == wanted].astype(np.int64)

    def search(self, vector: np.ndarray, k: int, allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top-k (scores, ids); never more than exist, never removed ids or FAISS's -1 padding;
        with ``allowed`` (sorted ids), only those (``_search_among``)."""
        k = min(k, len(self) if allowed is None else len(allowed))
        if k <= 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int64)
        query = np.ascontiguousarray(vector.reshape(1, -1), np.float32)
        if allowed is not None:
            scores, ids = self._search_among(query, k, allowed)
        elif self.kind == "exact":
            scores, ids = self.index.search(query, k)
        else:
            scores, ids = self._search_compressed(query, k, self._params)
        keep = ids[0] >= 0
        scores, ids = scores[0][keep], ids[0][keep]
        if self._appended is not None and len(self._appended):
            more_scores, more_ids = self._appended.search(vector, k, allowed)
            order = np.argsort(-np.concatenate([scores, more_scores]), kind="stable")[:k]
            scores, ids = np.concatenate([scores, more_scores])[order], np.concatenate([ids, more_ids])[order]
        return scores, ids

    def _search_among(self, query: np.ndarray, k: int, allowed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The top-k of the ``allowed`` ids (a filter's) only, inside FAISS (an id selector).
        Exact: the flat scan skips the others. Compressed: when they are few (``FEW_ALLOWED``),
        every one is scored with its 8-bit re-scoring vector, a scan of those alone; else the
        inverted file scans proportionally more lists, so as many allowed vectors are met as
        an unfiltered search meets vectors."""
        params = faiss.SearchParameters()
        if self.kind == "exact":
            selector = faiss.IDSelectorBatch(allowed)
            params.sel = selector
            return self.index.search(query, k, params=params)
        positions = self._positions(allowed)
        if len(self.removed):  # ids removed but still held: a filter read from the database names none, a caller's might
            positions = positions[~np.isin(self._id_map()[positions], self.removed)]
        if not len(positions):
            return np.zeros((1, 0), np.float32), np.zeros((1, 0), np.int64)
        selector = faiss.IDSelectorBatch(positions)
        inner = faiss.downcast_index(self.index.index)
        if len(positions) <= FEW_ALLOWED:
            params.sel = selector
            scores, found = faiss.downcast_index(inner.refine_index).search(query, min(k, len(positions)), params=params)
            ids = self._id_map()[np.maximum(found, 0)]
            return scores, np.where(found >= 0, ids, -1)
        ivf = faiss.SearchParametersIVF()
        lists = faiss.extract_index_ivf(inner)
        ivf.nprobe = int(min(lists.nlist, np.ceil(lists.nprobe * self.index.ntotal / len(positions))))
        ivf.sel = selector
        params = faiss.IndexRefineSearchParameters()
        params.base_index_params, params.k_factor, params.sel = ivf, REFINE_FACTOR, selector
        return self._search_compressed(query, k, params)

    def _search_compressed(self, query: np.ndarray, k: int, params: faiss.SearchParameters | None) -> tuple[np.ndarray, np.ndarray]:
        """One query scans a few lists: OpenMP's start-up would cost more than a second
        thread saves (7 ms against 0.3 ms measured at 200,000 images), so it runs on one."""
        inner = faiss.downcast_index(self.index.index)
        if params is None:
            inner.k_factor = REFINE_FACTOR
        threads = faiss.omp_get_max_threads()
        faiss.omp_set_num_threads(1)
        try:
            scores, positions = inner.search(query, k, params=params)
        finally:
            faiss.omp_set_num_threads(threads)
        ids = self._id_map()[np.maximum(positions, 0)]
        return scores, np.where(positions >= 0, ids, -1)
