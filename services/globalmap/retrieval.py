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
from arcoord.common.vocabulary import BowVector, Vocabulary, score_l1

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
    """Keyframes' descriptors under refs; ``query`` gives the best candidates for new descriptors.

    ``encode`` turns descriptors into what the retrieval indexes (a bag of words, say); a caller that both adds and
    queries one keyframe encodes it once and uses ``add_code`` and ``query_code``."""

    name: str

    @abc.abstractmethod
    def encode(self, descriptors: np.ndarray) -> object:
        """What ``add_code`` and ``query_code`` take for ``descriptors`` (N, 32) uint8 (``RetrievalError`` if not)."""

    @abc.abstractmethod
    def add_code(self, ref: Hashable, code: object) -> None:
        """Hold an encoded keyframe under ``ref`` (a ref added again replaces what it held)."""

    @abc.abstractmethod
    def query_code(self, code: object, k: int, allow: Callable[[Hashable], bool] | None = None) -> list[Candidate]:
        """The ``k`` best refs for an encoded keyframe among those ``allow`` accepts (all when None), best first."""

    @abc.abstractmethod
    def remove(self, ref: Hashable) -> None:
        """Forget ``ref`` (nothing if it is not held)."""

    @abc.abstractmethod
    def __len__(self) -> int:
        """Refs held."""

    @abc.abstractmethod
    def refs(self) -> set:
        """Every ref held."""

    def add(self, ref: Hashable, descriptors: np.ndarray) -> None:
        """Hold ``descriptors`` (N, 32) uint8 under ``ref``."""
        self.add_code(ref, self.encode(descriptors))

    def query(
        self, descriptors: np.ndarray, k: int, allow: Callable[[Hashable], bool] | None = None
    ) -> list[Candidate]:
        """The ``k`` best refs for ``descriptors`` among those ``allow`` accepts (all when None), best first."""
        return self.query_code(self.encode(descriptors), k, allow)

    def __contains__(self, ref: Hashable) -> bool:
        return ref in self.refs()


class BowRetrieval(Retrieval):
    """DBoW2 bags of words over ``vocabulary`` with an inverted index (see the module docstring).

    The index is three flat arrays sorted by word (word, slot, value): no object per word, so a space's hundreds of
    thousands of words cost a few bytes an entry and churn leaves no scattered small blocks behind. Keyframes
    added since the last merge are scored one by one and merged in batches; removed ones leave the arrays at the
    next merge (``_merge``)."""

    name = "bow"
    merge_every = 32  # keyframes added between merges (each merge copies the index once)

    def __init__(self, vocabulary: Vocabulary):
        self.vocabulary = vocabulary
        self._vectors: dict[Hashable, BowVector] = {}
        self._slots: dict[Hashable, int] = {}  # ref -> its slot
        self._refs: list[Hashable | None] = []  # slot -> ref, None once removed (until the next merge renumbers)
        self._words = np.empty(0, np.int32)
        self._entry_slots = np.empty(0, np.int32)
        self._values = np.empty(0, np.float64)
        self._recent: list[int] = []  # slots added since the last merge, not in the arrays yet
        self._dead = 0  # removed slots the arrays still hold

    def __len__(self) -> int:
        return len(self._vectors)

    def refs(self) -> set:
        return set(self._vectors)

    def encode(self, descriptors: np.ndarray) -> BowVector:
        return self.vocabulary.transform(_check(descriptors))

    def add_code(self, ref: Hashable, code: object) -> None:
        bow: BowVector = code  # type: ignore[assignment]
        self.remove(ref)
        slot = len(self._refs)
        self._refs.append(ref)
        self._slots[ref] = slot
        self._vectors[ref] = bow
        self._recent.append(slot)
        if len(self._recent) >= self.merge_every:
            self._merge()

    def remove(self, ref) -> None:
        if self._vectors.pop(ref, None) is None:
            return
        slot = self._slots.pop(ref)
        self._refs[slot] = None
        if slot in self._recent:
            self._recent.remove(slot)
        else:
            self._dead += 1
            if self._dead > max(self.merge_every, len(self._vectors) // 4):
                self._merge()

    def _merge(self) -> None:
        """The arrays without the removed slots and with the recent ones; slots renumbered in order."""
        alive = np.array([ref is not None for ref in self._refs], bool)
        renumbered = (np.cumsum(alive) - 1).astype(np.int32)
        words, slots, values = self._words, self._entry_slots, self._values
        if self._dead:  # else the arrays' slots all precede the recent ones, so the renumbering leaves them be
            keep = alive[slots]
            words, slots, values = words[keep], renumbered[slots[keep]], values[keep]
        if self._recent:
            vectors = [self._vectors[self._refs[slot]] for slot in self._recent]  # type: ignore[index]
            new_words = np.concatenate([v.word_ids for v in vectors]).astype(np.int32)
            new_slots = np.repeat(renumbered[self._recent], [len(v) for v in vectors])
            new_values = np.concatenate([v.values for v in vectors])
            order = np.argsort(new_words, kind="stable")
            at = np.searchsorted(words, new_words[order], side="right")
            words, slots = np.insert(words, at, new_words[order]), np.insert(slots, at, new_slots[order])
            values = np.insert(values, at, new_values[order])
        self._words, self._entry_slots, self._values = words, slots, values
        self._refs = [ref for ref in self._refs if ref is not None]
        self._slots = {ref: slot for slot, ref in enumerate(self._refs)}
        self._recent, self._dead = [], 0

    def query_code(self, code: object, k: int, allow=None) -> list[Candidate]:
        bow: BowVector = code  # type: ignore[assignment]
        if not len(bow) or not self._vectors:
            return []
        query_words = bow.word_ids.astype(np.int32)
        lo = np.searchsorted(self._words, query_words, side="left")
        lengths = np.searchsorted(self._words, query_words, side="right") - lo
        ends = np.cumsum(lengths)
        rows = np.arange(int(ends[-1])) + np.repeat(lo - ends + lengths, lengths)
        # DBoW2's L1 score of L1-normalised vectors: sum over shared words of |a| + |b| - |a - b|, halved (a word
        # is once in a vector, so each slot's entries are distinct words)
        a = np.repeat(bow.values, lengths)
        b = self._values[rows]
        scores = 0.5 * np.bincount(self._entry_slots[rows], weights=np.abs(a) + np.abs(b) - np.abs(a - b),
                                   minlength=len(self._refs))  # fmt: skip
        for slot in self._recent:
            scores[slot] = score_l1(bow, self._vectors[self._refs[slot]])  # type: ignore[index]
        live = np.flatnonzero(scores > 0)
        out: list[Candidate] = []
        for slot in live[np.argsort(-scores[live], kind="stable")].tolist():
            ref = self._refs[slot]
            if ref is None or (allow is not None and not allow(ref)):
                continue
            out.append(Candidate(ref, float(scores[slot])))
            if len(out) >= k:
                break
        return out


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

    def encode(self, descriptors: np.ndarray) -> np.ndarray:
        return _check(descriptors)

    def add_code(self, ref, code) -> None:
        d = code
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

    def query_code(self, code, k, allow=None) -> list[Candidate]:
        d = code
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
