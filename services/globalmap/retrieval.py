"""Place recognition's first step: which stored keyframes may show what a new keyframe shows.

Pure (numpy, faiss): no bus, no threads. A ``Retrieval`` holds the binary (ORB) descriptors of the
keyframes added to it, each under an opaque ``ref``, and answers a query (another keyframe's descriptors)
with the best-scoring refs. Two implementations share the interface, chosen by name (``RETRIEVALS``):

* ``bow``: DBoW2's bag of words over the project's ORB vocabulary (the one ORB-SLAM3 loads): each keyframe
  becomes an L1-normalised TF-IDF vector of vocabulary words; an inverted index (word -> keyframes holding
  it) scores only the keyframes sharing a word with the query, with DBoW2's L1 score.
* ``faiss``: every descriptor of every keyframe in a faiss binary index (exact Hamming search); each query
  descriptor votes for the keyframes of its nearest neighbours that pass Lowe's ratio test.

Both are measured against each other in ``arcoord.globalmap`` tests and the coordination benchmark; the
default is the one that measured better (``DEFAULT_RETRIEVAL``).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arcoord.common.errors import ArcoordError
from arcoord.common.vocabulary import BowVector, Vocabulary

DESCRIPTOR_BYTES = 32


class RetrievalError(ArcoordError):
    """A retrieval that cannot be built (no vocabulary, say) or descriptors it cannot take."""


@dataclass(frozen=True)
class Candidate:
    ref: Hashable
    score: float


def _check(descriptors: np.ndarray) -> np.ndarray:
    d = np.ascontiguousarray(descriptors)
    if d.ndim != 2 or d.shape[1] != DESCRIPTOR_BYTES or d.dtype != np.uint8:
        raise RetrievalError(f"descriptors must be (N, {DESCRIPTOR_BYTES}) uint8, not {d.dtype} {d.shape}")
    return d


class Retrieval(abc.ABC):
    """Keyframes' descriptors under refs; ``query`` gives the best candidates for new descriptors."""

    name: str

    @abc.abstractmethod
    def add(self, ref: Hashable, descriptors: np.ndarray) -> None:
        """Hold ``descriptors`` (N, 32) uint8 under ``ref`` (a ref added again replaces its descriptors)."""

    @abc.abstractmethod
    def remove(self, ref: Hashable) -> None:
        """Forget ``ref`` (nothing if it is not held)."""

    @abc.abstractmethod
    def query(
        self, descriptors: np.ndarray, k: int, allow: Callable[[Hashable], bool] | None = None
    ) -> list[Candidate]:
        """The ``k`` best refs for ``descriptors`` among those ``allow`` accepts (all when None), best first."""

    @abc.abstractmethod
    def __len__(self) -> int:
        """Refs held."""

    def __contains__(self, ref: Hashable) -> bool:
        return ref in self.refs()

    @abc.abstractmethod
    def refs(self) -> set:
        """Every ref held."""


class _Posting:
    """One word's keyframes (slots) and values, in arrays that grow by doubling (queries read them as slices)."""

    __slots__ = ("slots", "values", "n")

    def __init__(self) -> None:
        self.slots = np.empty(8, np.int64)
        self.values = np.empty(8)
        self.n = 0

    def append(self, slot: int, value: float) -> None:
        if self.n == len(self.slots):
            self.slots = np.concatenate([self.slots, np.empty_like(self.slots)])
            self.values = np.concatenate([self.values, np.empty_like(self.values)])
        self.slots[self.n], self.values[self.n] = slot, value
        self.n += 1


class BowRetrieval(Retrieval):
    """DBoW2 bags of words over ``vocabulary`` with an inverted index (see the module docstring)."""

    name = "bow"

    def __init__(self, vocabulary: Vocabulary):
        self.vocabulary = vocabulary
        self._vectors: dict[Hashable, BowVector] = {}
        self._slots: dict[Hashable, int] = {}  # ref -> its row in the index
        self._refs: list[Hashable | None] = []
        self._free: list[int] = []
        # word -> its posting: appended to, compacted once removed refs' entries outnumber half the live ones
        self._postings: dict[int, _Posting] = {}
        self._dead_postings = 0
        self._live_postings = 0

    def __len__(self) -> int:
        return len(self._vectors)

    def refs(self) -> set:
        return set(self._vectors)

    def vector(self, descriptors: np.ndarray) -> BowVector:
        return self.vocabulary.transform(_check(descriptors))

    def add(self, ref, descriptors) -> None:
        self.add_vector(ref, self.vector(descriptors))

    def add_vector(self, ref: Hashable, bow: BowVector) -> None:
        """Hold an already computed bag of words (what ``vector`` gives) under ``ref``."""
        self.remove(ref)
        slot = self._free.pop() if self._free else len(self._refs)
        if slot == len(self._refs):
            self._refs.append(ref)
        else:
            self._refs[slot] = ref
        self._slots[ref] = slot
        self._vectors[ref] = bow
        for word, value in zip(bow.word_ids.tolist(), bow.values.tolist()):
            posting = self._postings.get(word)
            if posting is None:
                posting = self._postings[word] = _Posting()
            posting.append(slot, value)
        self._live_postings += len(bow)

    def remove(self, ref) -> None:
        bow = self._vectors.pop(ref, None)
        if bow is None:
            return
        slot = self._slots.pop(ref)
        self._refs[slot] = None
        self._free.append(slot)
        self._live_postings -= len(bow)
        self._dead_postings += len(bow)
        if self._dead_postings > self._live_postings // 2 + 1024:
            self._compact()

    def _compact(self) -> None:
        """Drop the postings of removed refs (a slot reused since then is told apart by its vector's words)."""
        self._postings = {}
        for ref, bow in self._vectors.items():
            slot = self._slots[ref]
            for word, value in zip(bow.word_ids.tolist(), bow.values.tolist()):
                posting = self._postings.get(word)
                if posting is None:
                    posting = self._postings[word] = _Posting()
                posting.append(slot, value)
        self._dead_postings = 0

    def query(self, descriptors, k, allow=None) -> list[Candidate]:
        return self.query_vector(self.vector(descriptors), k, allow)

    def query_vector(self, bow: BowVector, k: int, allow=None) -> list[Candidate]:
        """``query`` with the query's bag of words already computed."""
        if not len(bow) or not self._vectors:
            return []
        # DBoW2's L1 score of L1-normalised vectors: sum over shared words of |a| + |b| - |a - b|, halved
        scores = np.zeros(len(self._refs))
        for word, value in zip(bow.word_ids.tolist(), bow.values.tolist()):
            posting = self._postings.get(word)
            if posting is None:
                continue
            slots, values = posting.slots[: posting.n], posting.values[: posting.n]
            scores[slots] += value + values - np.abs(value - values)  # a word is once in a vector: slots unique
        scores *= 0.5
        live = np.flatnonzero(scores > 0)
        order = live[np.argsort(-scores[live], kind="stable")]
        out: list[Candidate] = []
        for slot in order.tolist():
            ref = self._refs[slot]
            # a slot reused after a removal may hold postings of its old ref until the next compaction
            if ref is None or not self._shares_word(ref, bow):
                continue
            if allow is not None and not allow(ref):
                continue
            out.append(Candidate(ref, float(self._exact_score(ref, bow))))
            if len(out) >= k:
                break
        out.sort(key=lambda c: -c.score)
        return out

    def _shares_word(self, ref: Hashable, bow: BowVector) -> bool:
        return bool(np.intersect1d(self._vectors[ref].word_ids, bow.word_ids, assume_unique=True).size)

    def _exact_score(self, ref: Hashable, bow: BowVector) -> float:
        a = self._vectors[ref]
        _, ia, ib = np.intersect1d(a.word_ids, bow.word_ids, assume_unique=True, return_indices=True)
        va, vb = a.values[ia], bow.values[ib]
        return float(0.5 * np.sum(np.abs(va) + np.abs(vb) - np.abs(va - vb)))


class FaissRetrieval(Retrieval):
    """Every descriptor in a faiss exact binary index; a query descriptor's accepted neighbours vote for their
    keyframes (see the module docstring). Removal rebuilds the index lazily (at the next query)."""

    name = "faiss"

    def __init__(self, neighbours: int = 4, ratio: float = 0.8, max_distance: int = 64):
        import faiss

        self._faiss = faiss
        self.neighbours = int(neighbours)
        self.ratio = float(ratio)
        self.max_distance = int(max_distance)
        self._descriptors: dict[Hashable, np.ndarray] = {}
        self._index = None
        self._owners = np.empty(0, np.int64)  # row -> slot of its keyframe
        self._slot_refs: list[Hashable] = []
        self._dirty = False

    def __len__(self) -> int:
        return len(self._descriptors)

    def refs(self) -> set:
        return set(self._descriptors)

    def add(self, ref, descriptors) -> None:
        d = _check(descriptors)
        if ref in self._descriptors:
            self.remove(ref)
        self._descriptors[ref] = d.copy()
        if self._dirty or self._index is None:
            self._dirty = True
            return
        self._append(ref, d)

    def _append(self, ref: Hashable, d: np.ndarray) -> None:
        slot = len(self._slot_refs)
        self._slot_refs.append(ref)
        if len(d):
            self._index.add(d)
            self._owners = np.concatenate([self._owners, np.full(len(d), slot, np.int64)])

    def remove(self, ref) -> None:
        if self._descriptors.pop(ref, None) is not None:
            self._dirty = True

    def _rebuild(self) -> None:
        self._index = self._faiss.IndexBinaryFlat(DESCRIPTOR_BYTES * 8)
        self._owners = np.empty(0, np.int64)
        self._slot_refs = []
        for ref, d in self._descriptors.items():
            self._append(ref, d)
        self._dirty = False

    def query(self, descriptors, k, allow=None) -> list[Candidate]:
        d = _check(descriptors)
        if self._dirty or self._index is None:
            self._rebuild()
        if not len(d) or self._index.ntotal == 0:
            return []
        allowed = np.array([allow is None or bool(allow(ref)) for ref in self._slot_refs])
        if not allowed.any():
            return []
        # neighbours in refs not allowed (the querying map's own keyframes, say) are skipped, so search deeper
        n = min(self.neighbours * 4, self._index.ntotal)
        distances, rows = self._index.search(d, n)
        owners = np.where(rows >= 0, self._owners[np.maximum(rows, 0)], -1)
        usable = (rows >= 0) & allowed[np.maximum(owners, 0)]
        votes = np.zeros(len(self._slot_refs))
        for dist_row, owner_row, ok in zip(distances, owners, usable):
            kept = np.flatnonzero(ok)
            if not kept.size or dist_row[kept[0]] > self.max_distance:
                continue
            best = dist_row[kept[0]]
            second = dist_row[kept[1]] if kept.size > 1 else 256
            first_owner = owner_row[kept[0]]
            # Lowe's ratio test, except that a tie within one keyframe (a repeated texture) still votes for it
            if best >= self.ratio * second and not np.all(owner_row[kept[dist_row[kept] <= second]] == first_owner):
                continue
            votes[first_owner] += 1.0
        ranked = np.argsort(-votes, kind="stable")[:k]
        return [Candidate(self._slot_refs[s], float(votes[s] / len(d))) for s in ranked.tolist() if votes[s] > 0]


RETRIEVALS: dict[str, str] = {
    "bow": "DBoW2 bag of words over the project's ORB vocabulary, inverted index",
    "faiss": "every descriptor in a faiss binary index, nearest-neighbour votes",
}
DEFAULT_RETRIEVAL = "bow"


def build_retrieval(name: str, vocabulary_path: str | Path | None = None, **options) -> Retrieval:
    """The retrieval ``name`` of ``RETRIEVALS`` (``bow`` needs the ORB vocabulary's path)."""
    if name == "bow":
        if vocabulary_path is None:
            raise RetrievalError("the bow retrieval needs an ORB vocabulary (ARCOORD_VOCABULARY)")
        return BowRetrieval(Vocabulary.load(vocabulary_path), **options)
    if name == "faiss":
        return FaissRetrieval(**options)
    raise RetrievalError(f"unknown retrieval {name!r}; known: {', '.join(RETRIEVALS)}")


def retrieval_names() -> Sequence[str]:
    return tuple(RETRIEVALS)
