"""What the engine's operations return: small frozen records, no behaviour."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .scan import ImageEntry

Progress = Callable[[int, int, str], None]  # (done, total, what): long operations report through it


class Stage(str):
    """A ``Progress`` report's ``what`` when it names a stage of the work rather than an
    image ("training the vocabulary"): a front end shows it as what is being done. A total
    of 0: a stage whose steps are not counted."""


@dataclass
class AddReport:
    """What one ``add`` / ``index_folder`` call did."""

    added: list[str]
    unchanged: list[str]
    skipped: dict[str, str]  # key -> reason
    removed: list[str]
    excluded: list[str] = field(default_factory=list)  # left out: removed earlier (``remove``), or matching a pattern
    moved: list[str] = field(default_factory=list)  # indexed before under another key, a file now gone: re-keyed, not re-extracted

    @classmethod
    def empty(cls) -> AddReport:
        return cls([], [], {}, [])

    def extend(self, other: AddReport) -> None:
        """Add what another part of the same update did (added, unchanged, skipped)."""
        self.added += other.added
        self.unchanged += other.unchanged
        self.moved += other.moved
        self.skipped.update(other.skipped)


@dataclass(frozen=True)
class FolderScan:
    """What an update of a folder looks at (``RetrievalEngine.scan_folder``)."""

    root: Path  # absolute
    entries: list[ImageEntry]  # the images to index
    present: set[str]  # the keys of every image there, left out or not: pruning keeps their rows
    excluded: list[str]  # the keys left out


@dataclass(frozen=True)
class IndexedImage:
    """One indexed image, as ``dalf-retrieve list`` shows it."""

    id: int
    path: str  # the key: relative to its collection root
    absolute_path: str
    label: str
    keypoints: int
    width: int
    height: int
    indexed_at: str | None  # ISO 8601, UTC


@dataclass(frozen=True)
class RemovedImage:
    """A file removed on purpose, which indexing its folder leaves out."""

    path: str
    absolute_path: str
    removed_at: str


@dataclass(frozen=True)
class Hit:
    """One query result."""

    id: int
    path: str
    label: str
    score: float  # first-stage cosine; when re-ranked, plus the verified matches
    rank: int = 0
    verified: int | None = None  # verified local matches with the query (None: not re-ranked)
    absolute_path: str = ""  # the indexed file: its collection root joined with ``path``
    significance: float | None = None  # -log10 of the verified count's chance level (``rerank.confidence``)
    confident: bool | None = None  # beyond what unrelated images reach (None: not re-ranked)
    shard: str | None = None  # a collection's hit: its shard's index directory (``id`` is unique within it)

    def as_json(self) -> dict:
        """The hit as every interface shows it (the CLI's ``--json``, the HTTP API)."""
        out = {"rank": self.rank, "id": self.id, "score": round(self.score, 6), "verified": self.verified,
               "significance": self.significance, "confident": self.confident,
               "path": self.path, "absolute_path": self.absolute_path, "label": self.label}
        if self.shard is not None:
            out["shard"] = self.shard
        return out


@dataclass(frozen=True)
class ShardStatus:
    """How a shard of a collection fared on one query: whether it answered, and if not, why."""

    directory: str
    node: str | None  # the address of the Ray node its actor runs on (None: it never started)
    answered: bool
    error: str | None = None
    seconds: float | None = None  # its search time (both passes of a whole photo)


@dataclass
class QueryTrace:
    """The ranking after each stage of one query's search, recorded when the query asks
    (``QueryConfig.trace``), so that for an image missing from the hits one can tell which
    stage lost it (the benchmark's ``losses``). Ids are the index's; ``paths`` names them."""

    depth: int  # first-stage ranks recorded per pass
    first_stage: list[list[int]] = field(default_factory=list)  # per pass (the second pass is the second): ids by cosine
    stages: list[tuple[str, list[int]]] = field(default_factory=list)  # (stage, ids best first) in order: "first stage",
    # "verification", "expansion", "links" (those that ran), "second pass" (the merged ranking); the last is the answer's
    verified: dict[int, int] = field(default_factory=dict)  # the verified matches of every re-ranked image (its better pass)
    paths: dict[int, str] = field(default_factory=dict)  # the path of every id above
