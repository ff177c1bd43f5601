"""How much a verified match count says: its chance level for the pair, and the line between
confident hits and the rest.

A raw count does not compare across pairs: two photos with many keypoints each get more
mutual matches, and so more that pass the verifier by chance, than two with few. The
verifier keeps a match when its ``k`` nearest matches in the two images share at least
``min_shared + k^2 / (M - 1)``; were the M matches at random positions, the shared count of
one match would be hypergeometric (``k`` of the ``M - 1`` others drawn twice), so each
passes with a probability ``p`` that depends on M alone, and the verified count V of a pair
would be binomial (M, p). The significance of a pair is ``-log10 P(V' >= V)`` under that
model: how unlikely its count is for a chance pair of its size, in powers of ten,
comparable across queries, collections and shards. Real unrelated pairs are not random
(repeated textures and print regions cluster their matches), so the line for ``confident``
is set on measured unrelated pairs: ``CONFIDENT_SIGNIFICANCE`` keeps at most 1% of them
confident on the hard benchmark (docs/how-it-works.md). A query extracted with more keypoints
than its budget (the whole photo's second pass, in tiles) crowds its keypoints: more of them
lie close together, chance matches cluster more, and the verifier passes more of them than
the model says (on the hard preset's tuning seed, unrelated pairs of that pass reached 17 at
3.4 times the budget). Its line is ``CONFIDENT_SIGNIFICANCE`` times the square root of its
``crowding`` (``confidence_line``).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from .verify import MIN_SHARED, NEIGHBOURS

CONFIDENT_SIGNIFICANCE = 10.0  # with the locally affine test, no more unrelated re-ranked hits reach it on the hard benchmark's tuning seed than reached 20 before (docs/how-it-works.md)
MIN_CONFIDENT_VERIFIED = 10  # and never fewer verified matches than this, whatever their count's odds
MAX_SIGNIFICANCE = 300.0  # a pair beyond float precision
BORDER = 12  # pixels: verified matches this close to an image's border are not counted as evidence


@lru_cache(maxsize=4096)
def chance_pass_probability(matches: int, neighbours: int = NEIGHBOURS, min_shared: int = MIN_SHARED) -> float:
    """Probability that one of ``matches`` matches at random positions passes the verifier."""
    if matches <= neighbours:
        return 0.0
    needed = math.ceil(min_shared + neighbours * neighbours / (matches - 1) - 1e-9)
    from scipy.stats import hypergeom  # here: scipy.stats takes a second to import

    return float(hypergeom.sf(needed - 1, matches - 1, neighbours, neighbours))


def significance(verified: int, matches: int) -> float:
    """``-log10`` of the chance that ``matches`` random matches leave ``verified`` or more
    verified (0 for none verified)."""
    if verified <= 0 or matches <= 0:
        return 0.0
    p = chance_pass_probability(int(matches))
    if p <= 0.0:
        return MAX_SIGNIFICANCE
    from scipy.stats import binom

    log_tail = binom.logsf(verified - 1, matches, p)
    return float(min(MAX_SIGNIFICANCE, max(0.0, -log_tail / math.log(10))))


def away_from_border(points: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Bool mask of the points (N x 2, pixels) at least ``BORDER`` pixels inside an image of
    ``image_size`` (height, width). DALF's border responses look alike in every image and
    line up along the edges, where neighbourhoods agree whatever the images show, so matches
    there are no evidence (an index built with ``border_margin=0`` keeps such keypoints)."""
    height, width = image_size
    x, y = points[:, 0], points[:, 1]
    return (x >= BORDER) & (y >= BORDER) & (x <= width - 1 - BORDER) & (y <= height - 1 - BORDER)


def crowding(keypoints: int, budget: int) -> float:
    """How crowded a query's keypoints are: their number over the query's keypoint budget, at least 1."""
    return max(1.0, keypoints / budget) if budget > 0 else 1.0


def confidence_line(crowding: float = 1.0) -> float:
    """The significance a confident pair needs, for a query of this ``crowding``: the square
    root, the mildest of the forms tried (a power of 0.5, 0.75 or 1, or a logarithm) that left
    no unrelated pair of the tiled pass confident on the tuning seed (docs/how-it-works.md)."""
    return CONFIDENT_SIGNIFICANCE * math.sqrt(max(crowding, 1.0))


def is_confident(verified: int, matches: int, crowding: float = 1.0) -> bool:
    """Whether a pair's verified matches (away from the border) are beyond what unrelated
    images reach: enough of them, and unlikely by chance for a query of this ``crowding``."""
    return verified >= MIN_CONFIDENT_VERIFIED and significance(verified, matches) >= confidence_line(crowding)
