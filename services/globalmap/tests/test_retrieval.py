"""Place recognition's retrieval: the bag of words and the faiss index find the keyframe of the same place."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.vocabulary import score_l1
from arcoord.globalmap.retrieval import BowRetrieval, FaissRetrieval, RetrievalError, build_retrieval


def noisy(descriptors: np.ndarray, rng, flips: int = 10) -> np.ndarray:
    bits = np.unpackbits(descriptors, axis=1)
    for row in bits:
        row[rng.choice(256, flips, replace=False)] ^= 1
    return np.packbits(bits, axis=1)


@pytest.fixture
def places(world):
    """20 places: 200 landmarks' descriptors each (disjoint sets of the room's)."""
    return [world.descriptors[i * 200 : (i + 1) * 200] for i in range(20)]


@pytest.mark.parametrize("kind", ["bow", "faiss"])
def test_the_same_place_comes_first_and_removal_and_filters_hold(kind, places, world_vocabulary):
    rng = np.random.default_rng(1)
    retrieval = BowRetrieval(world_vocabulary) if kind == "bow" else FaissRetrieval()
    for i, d in enumerate(places):
        retrieval.add(("map", i), d)
    assert len(retrieval) == 20 and ("map", 4) in retrieval
    hits = 0
    for i, d in enumerate(places):
        view = noisy(d[rng.permutation(200)[:120]], rng)  # part of the place, seen again with bit noise
        best = retrieval.query(view, 3)
        hits += best[0].ref == ("map", i)
        assert [c.score for c in best] == sorted((c.score for c in best), reverse=True)
    assert hits >= 19
    view = noisy(places[7], rng)
    assert retrieval.query(view, 1)[0].ref == ("map", 7)
    assert all(c.ref != ("map", 7) for c in retrieval.query(view, 3, allow=lambda ref: ref != ("map", 7)))
    retrieval.remove(("map", 7))
    assert ("map", 7) not in retrieval and all(c.ref != ("map", 7) for c in retrieval.query(view, 5))
    retrieval.add(("map", 7), places[7])  # added again: found again
    assert retrieval.query(view, 1)[0].ref == ("map", 7)
    assert retrieval.query(np.zeros((0, 32), np.uint8), 3) == []
    with pytest.raises(RetrievalError):
        retrieval.add("bad", np.zeros((3, 16), np.uint8))


def test_bow_scores_are_dbow2_l1_scores_after_many_removals(places, world_vocabulary):
    rng = np.random.default_rng(2)
    retrieval = BowRetrieval(world_vocabulary)
    for i, d in enumerate(places):
        retrieval.add(i, d)
    fillers = [1000 + j for j in range(600)]
    for ref in fillers:  # other keyframes: random parts of the room
        retrieval.add(ref, places[int(rng.integers(20))][rng.permutation(200)[:80]])
    for ref in fillers + list(range(0, 20, 2)):
        retrieval.remove(ref)
    for i in range(0, 10, 2):
        retrieval.add(100 + i, places[i])
    # merged, the index holds what its live refs hold and no more: removed refs left it, slots renumbered
    retrieval._merge()
    assert retrieval._refs == list(retrieval._vectors) and len(retrieval._words) == sum(
        len(v) for v in retrieval._vectors.values())
    assert np.all(np.diff(retrieval._words) >= 0)
    for i in range(20, 26):  # added after the merge: scored on their own until the next
        retrieval.add(200 + i, places[i - 9][rng.permutation(200)[:120]])
    query = places[4][:150]
    got = {c.ref: c.score for c in retrieval.query(query, 50)}
    v = world_vocabulary.transform(query)
    expected = {ref: score_l1(v, retrieval._vectors[ref]) for ref in retrieval.refs()}
    assert set(got) == {ref for ref, score in expected.items() if score > 0}
    for ref, score in got.items():
        assert score == pytest.approx(expected[ref], abs=1e-12)
    best = max(expected, key=expected.get)
    assert best == 104 and next(iter(got)) == 104
    code = retrieval.encode(query)  # encoded once, added and queried: the same as from descriptors
    retrieval.add_code("again", code)
    assert retrieval.query_code(code, 1)[0].ref in ("again", 104)
    for ref in retrieval.refs():
        retrieval.remove(ref)
    retrieval._merge()
    assert len(retrieval._words) == 0 and retrieval._refs == [] and retrieval.query(query, 3) == []


def test_building_by_name(world_vocabulary_path):
    assert build_retrieval("bow", world_vocabulary_path).name == "bow"
    assert build_retrieval("faiss").name == "faiss"
    with pytest.raises(RetrievalError, match="vocabulary"):
        build_retrieval("bow", None)
    with pytest.raises(RetrievalError, match="unknown"):
        build_retrieval("nope")
