"""The JSON the API answers with, as pydantic models: they make the OpenAPI schema."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, Field

PATH_MAX = 4096  # Linux's longest path, in bytes: a longer one names no file


class Error(BaseModel):
    error: str = Field(description="What went wrong, in one line.")


class Health(BaseModel):
    status: str = Field(description='"ok" while the process serves requests.')
    index: str = Field(description='"ready", "absent", "creating" or why the index directory is unusable.')
    version: str


class HitOut(BaseModel):
    rank: int
    id: int = Field(description="The image's id in the index (stable; never reused).")
    score: float = Field(description="First-stage cosine; when re-ranked, plus the verified matches.")
    verified: int | None = Field(description="Verified local matches with the query (null: not re-ranked).")
    significance: float | None = Field(description="-log10 of the chance that unrelated images leave this many verified matches (null: not re-ranked).")
    confident: bool | None = Field(description="The verified matches are beyond what unrelated images reach (null: not re-ranked).")
    path: str = Field(description="The file relative to its collection folder.")
    absolute_path: str
    label: str = Field(description="The folder the file is in, relative to the collection.")
    thumbnail: str | None = Field(description="URL of the image's thumbnail (null on a collection of shards).")
    shard: str | None = Field(None, description="On a collection of shards: the index directory of the shard holding the image (ids are unique within a shard only).")


class ShardOut(BaseModel):
    directory: str = Field(description="The shard's index directory.")
    node: str | None = Field(description="The address of the Ray node its actor runs on (null: it never started).")
    answered: bool = Field(description="Whether its hits are in the answer.")
    error: str | None = Field(description="Why it did not answer (null: it answered).")
    seconds: float | None = Field(description="Its search time (null: it did not answer).")


class PhotoAnswer(BaseModel):
    """What every answer to an uploaded photo says of the query itself."""

    query_id: str | None = Field(description="Names the query's features for /api/match while they are kept (the last few queries); null on a collection of shards.")
    confident: bool = Field(description="Whether any hit (object) is confident: false means the object is probably not in the collection.")
    keypoints: int = Field(description="Keypoints found in the query (inside its mask).")
    width: int
    height: int
    seconds: dict[str, float] = Field(description="extract, search and total time on the server.")


class QueryOut(PhotoAnswer):
    hits: list[HitOut]
    shards: list[ShardOut] | None = Field(None, description="On a collection of shards: each shard, and whether it answered (a partial answer names those that did not).")


class ObjectOut(BaseModel):
    label: str = Field(description="The object: the folder its views are indexed under (an image at the collection's top is its own).")
    score: float = Field(description="The significances of its best 3 views added up: the evidence of its views together.")
    confident: bool | None = Field(description="Its best view is among the photo's leading confident hits (null: not re-ranked).")
    views: list[HitOut] = Field(description="Its views among the photo's hits, best first.")


class IdentifyOut(PhotoAnswer):
    objects: list[ObjectOut]


class GroupOut(BaseModel):
    ids: list[int] = Field(description="Its images' ids, ascending.")
    paths: list[str] = Field(description="Its images, relative to their collection folder, in the order of ids.")
    labels: dict[str, int] = Field(description="The labels (folders) of its images, and how many each, most first.")


class GroupsOut(BaseModel):
    images: int = Field(description="Images in the index.")
    alone: int = Field(description="Images in no group: linked to no other view.")
    groups: list[GroupOut] = Field(description="Groups of linked views (a view joins a group on one link, two groups merge on four), largest first.")


class MatchOut(BaseModel):
    query_id: str
    image_id: int
    path: str
    verified: int
    query_size: list[int] = Field(description="[width, height] of the query image.")
    image_size: list[int] = Field(description="[width, height] of the indexed image.")
    query_keypoints: int
    image_keypoints: int
    matches: list[list[float]] = Field(description="[x_query, y_query, x_image, y_image] per verified match, in each image's pixels.")


class ImageOut(BaseModel):
    id: int
    path: str
    absolute_path: str
    label: str
    width: int
    height: int
    keypoints: int
    indexed_at: str


class ImagesPage(BaseModel):
    images: list[ImageOut]
    next: int | None = Field(description="Pass as `after` for the next page; null on the last.")
    total: int = Field(description="Images matching the filters.")


class AddOut(BaseModel):
    added: list[ImageOut]
    unchanged: list[str]
    skipped: dict[str, str] = Field(description="Path -> why it was not indexed (an uploaded file skipped is deleted again).")


class PathsIn(BaseModel):
    paths: list[Annotated[str, Field(min_length=1, max_length=PATH_MAX)]] = Field(
        min_length=1, max_length=10_000, description="Files or folders in the collection folder, relative to it or absolute.")


class RemoveOut(BaseModel):
    removed: list[str]
