"""The objects of a collection without its labels: the views grouped by the verified links
between them (``linking``: made at indexing, for every image, against its best candidates).
A view joins a group on one link; two groups of several views merge only when
``JOIN_LINKS`` links join them, so that one wrong link between two objects (a chance match
that passed verification) no longer merges them, as it did when groups were the links'
connected components. Groups are computed from the links as they are, so adding or removing
images changes them with no rebuild: an update links its new images, a removal deletes its
images' links. ``agreement`` measures groups against labels where a collection has them;
``unlabelled_objects`` names the object of an image that has no label (``identify``)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping

from .results import IndexedImage
from .scan import label_for

MIN_GROUP = 2  # views a group has at least: an image linked to nothing is an object of its own, not a group
JOIN_LINKS = 4  # links that must join two groups of several views before they merge (chosen on the hard preset's seed 0)


def groups(ids: Iterable[int], links: Iterable[tuple[int, int, int]], min_size: int = MIN_GROUP,
           join: int = JOIN_LINKS) -> list[list[int]]:
    """The groups of ``ids`` that ``links`` ((id, other id, verified) among ``ids``) make,
    with at least ``min_size`` images, largest first (ties: by their first id), each sorted by
    id. Links are taken strongest first: a link with a lone view on one side joins it; two
    groups of several views merge once ``join`` links between them are seen (``join=1``:
    the connected components). Passes repeat until one merges nothing, so links counted
    between groups that merged later are counted again."""
    parent = {i: i for i in ids}
    size = dict.fromkeys(parent, 1)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]  # path halving
            i = parent[i]
        return i

    strongest_first = sorted((link for link in links if link[0] in parent and link[1] in parent), key=lambda link: -link[2])
    merged = True
    while merged:
        merged, between = False, Counter()
        for a, b, _ in strongest_first:
            ra, rb = root(a), root(b)
            if ra == rb:
                continue
            pair = (min(ra, rb), max(ra, rb))
            between[pair] += 1
            if min(size[ra], size[rb]) == 1 or between[pair] >= join:
                parent[pair[1]] = pair[0]
                size[pair[0]] += size[pair[1]]
                merged = True
    members: dict[int, list[int]] = {}
    for i in parent:
        members.setdefault(root(i), []).append(i)
    found = [sorted(m) for m in members.values() if len(m) >= min_size]
    return sorted(found, key=lambda g: (-len(g), g[0]))


def described(images: Mapping[int, IndexedImage], found: list[list[int]]) -> dict:
    """``found`` (groups of ``images``' ids) as every interface shows them (``groups --json``,
    ``GET /api/groups``): the images, those alone, and each group's ids, paths and labels
    (how many images each, most first)."""
    return {"images": len(images), "alone": len(images) - sum(len(g) for g in found), "groups": [
        {"ids": group, "paths": [images[i].path for i in group], "labels": dict(Counter(images[i].label for i in group).most_common())}
        for group in found]}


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
