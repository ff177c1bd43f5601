"""The objects of a collection without its labels: the views grouped by the verified links
between them (``linking``: made at indexing, for every image, against its best candidates),
as connected components. Groups are computed from the links as they are, so adding or
removing images changes them with no rebuild: an update links its new images, a removal
deletes its images' links. ``agreement`` measures groups against labels where a collection
has them; ``unlabelled_objects`` names the object of an image that has no label (``identify``)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping

from .scan import label_for

MIN_GROUP = 2  # views a group has at least: an image linked to nothing is an object of its own, not a group


def groups(ids: Iterable[int], links: Iterable[tuple[int, int, int]], min_size: int = MIN_GROUP) -> list[list[int]]:
    """The connected components of ``links`` ((id, other id, verified) among ``ids``) with at
    least ``min_size`` images, largest first (ties: by their first id), each sorted by id."""
    parent = {i: i for i in ids}

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]  # path halving
            i = parent[i]
        return i

    for a, b, _ in links:
        if a in parent and b in parent:
            ra, rb = root(a), root(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    members: dict[int, list[int]] = {}
    for i in parent:
        members.setdefault(root(i), []).append(i)
    found = [sorted(m) for m in members.values() if len(m) >= min_size]
    return sorted(found, key=lambda g: (-len(g), g[0]))


def agreement(found: list[list[int]], labels: dict[int, str]) -> dict[str, float | int]:
    """Pairwise agreement of ``found`` with ``labels`` (id -> label of every image): precision,
    the share of pairs put in one group that have one label; recall, the share of pairs of one
    label put in one group; and the groups against the labels with two images or more."""
    def pairs(n: int) -> int:
        return n * (n - 1) // 2

    grouped = sum(pairs(len(group)) for group in found)
    same = sum(pairs(n) for group in found for n in Counter(labels[i] for i in group).values())
    sizes = Counter(labels.values())
    pairs_of_a_label = sum(pairs(n) for n in sizes.values())
    return {"precision": same / grouped if grouped else 1.0, "recall": same / pairs_of_a_label if pairs_of_a_label else 1.0,
            "groups": len(found), "objects": sum(1 for n in sizes.values() if n >= MIN_GROUP)}


def unlabelled_objects(paths: Mapping[int, str], links: Iterable[tuple[int, int, int]]) -> dict[int, str]:
    """The object of each image directly under its collection's root (``paths``: id -> key of
    every image; such an image has no folder, so no label but its file name) that a group
    joins to others: the most common label among the group's views in folders, else the
    label of the group's first view. An image in no group stays an object of its own."""
    names = {}
    for group in groups(paths, links):
        unlabelled = [i for i in group if "/" not in paths[i]]
        if unlabelled:
            labelled = Counter(label_for(paths[i]) for i in group if "/" in paths[i])
            name = labelled.most_common(1)[0][0] if labelled else label_for(paths[group[0]])
            names.update((i, name) for i in unlabelled)
    return names
