"""Train, read and write DBoW2 vocabularies of ORB descriptors in the text format ORB-SLAM3 loads (and the
global map's place recognition reads).

Text format (DBoW2 ``TemplatedVocabulary::saveToTextFile`` / ``loadFromTextFile`` as modified for
ORB-SLAM2/3)::

    k L  scoring weighting              e.g. "10 6  0 0": L1 scoring, TF-IDF weighting
    parent is_leaf d0 ... d31 weight    one line per node except the root, node id = line number

The root is node 0 and is not written; a node's parent must come before it, and children keep
file order. ``d0..d31`` are the descriptor bytes in decimal. Leaves (words) carry their IDF weight
ln(N_images / N_images_containing_word); inner nodes weigh 0. The loader reads lines until EOF,
so the file must not end with a newline: a trailing empty line would become a node with an
uninitialised parent id. ORB-SLAM3 checks ``0 <= k <= 20``, ``1 <= L <= 10``, scoring in 0..5 and
weighting in 0..3.

Training follows DBoW2's ``create``: hierarchical k-medians (Hamming distance, majority-bit
centroids, k-means++ seeding weighted by the distance itself), a node with at most k descriptors
getting one leaf per descriptor, down to depth L; then each training descriptor is sent down the
tree to count, per word, the images it appears in. Here every level is clustered for all its
nodes at once with numpy, so the cost is a few passes over the data per level rather than one
Python call per node.

With fewer training descriptors than k^L leaves (250k against 10^6), DBoW2's rule leaves most
words with a single training descriptor, so views of a scene that was in the training set land
in different words. ``min_split_size`` (not in DBoW2; 2 reproduces it) stops splitting smaller
nodes, giving larger words; the file format does not change.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

from arcoord.common.errors import VocabularyError

log = logging.getLogger(__name__)

DESCRIPTOR_BYTES = 32
SCORING_L1 = 0  # DBoW2 ScoringType L1_NORM
WEIGHTING_TF_IDF = 0  # DBoW2 WeightingType TF_IDF
MAX_K, MAX_DEPTH = 20, 10  # the limits loadFromTextFile accepts
# ORB-SLAM3's Frame::ComputeBoW groups features by their node 4 levels above the words
# (transform(..., levelsup=4)); a word shallower than that level leaves the node id unset.
FEATURE_VECTOR_LEVELS_UP = 4

# ORB-SLAM3's extractor settings (Examples/*/EuRoC.yaml): 1000 features, 8 levels of scale 1.2,
# FAST threshold 20; patch 31 and the same BRIEF pattern as OpenCV's ORB.
ORB_N_FEATURES = 1000
ORB_SCALE_FACTOR = 1.2
ORB_N_LEVELS = 8
ORB_FAST_THRESHOLD = 20

_CHUNK_ROWS = 32768  # rows per block in distance computations (bounds memory to ~10 MB a block)
_FAR = np.uint16(1 << 10)  # distance given to padding slots, above any Hamming distance (<= 256)


def _as_descriptors(descriptors: np.ndarray) -> np.ndarray:
    d = np.ascontiguousarray(descriptors)
    if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != DESCRIPTOR_BYTES:
        raise VocabularyError(f"ORB descriptors must be uint8 of shape (N, 32), got {d.dtype} {d.shape}")
    return d


def _words64(descriptors: np.ndarray) -> np.ndarray:
    """(N, 32) uint8 descriptors viewed as (N, 4) uint64 words for fast XOR + popcount."""
    return np.ascontiguousarray(descriptors).view(np.uint64)


def _hamming_to_candidates(x64: np.ndarray, cand64: np.ndarray) -> np.ndarray:
    """Distances (n, C) uint16 from each row of x64 (n, 4) to its own candidates cand64 (n, C, 4)."""
    counts = np.bitwise_count(x64[:, None, :] ^ cand64)  # (n, C, 4) uint8
    # two sums of two words each (each fits uint8): about twice as fast as a reduce over the last axis
    return (counts[..., 0] + counts[..., 1]).astype(np.uint16) + (counts[..., 2] + counts[..., 3])


def _nearest(
    x64: np.ndarray, rows: np.ndarray, candidates: np.ndarray, valid: np.ndarray, vectors64: np.ndarray
) -> np.ndarray:
    """For each x64[i], the slot (0..C-1) of its nearest valid candidate; ties go to the first slot.

    Row i's candidates are ``vectors64[candidates[rows[i]]]``, ``valid[rows[i]]`` masking padding.
    """
    out = np.empty(x64.shape[0], dtype=np.int64)
    for s in range(0, x64.shape[0], _CHUNK_ROWS):
        r = rows[s : s + _CHUNK_ROWS]
        d = _hamming_to_candidates(x64[s : s + _CHUNK_ROWS], vectors64[candidates[r]])
        d[~valid[r]] = _FAR
        out[s : s + _CHUNK_ROWS] = np.argmin(d, axis=1)
    return out


def _hamming_rows(x64: np.ndarray, y64: np.ndarray) -> np.ndarray:
    """Row-wise distances between two (n, 4) uint64 arrays, as int64."""
    return np.bitwise_count(x64 ^ y64).sum(axis=1, dtype=np.int64)


def _majority(descriptors: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per distinct key: (keys sorted, majority-bit descriptor) as DBoW2's FORB::meanValue.

    A bit is set when at least ceil(n / 2) members have it, so even ties set the bit.
    """
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    counts = np.diff(np.r_[starts, sorted_keys.size])
    bits = np.unpackbits(descriptors[order], axis=1)
    ends = np.r_[starts[1:], sorted_keys.size]
    # a Python loop of contiguous sums beats np.add.reduceat here by 10-50x (even for 20k groups)
    sums = np.array([bits[a:b].sum(axis=0, dtype=np.int32) for a, b in zip(starts.tolist(), ends.tolist())])
    majority = sums >= (counts // 2 + counts % 2)[:, None]
    return sorted_keys[starts], np.packbits(majority.astype(np.uint8), axis=1)


def _group_starts(groups_sorted: np.ndarray, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    counts = np.bincount(groups_sorted, minlength=n_groups)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    return starts, counts


def _kmedians_groups(
    descriptors: np.ndarray,
    groups: np.ndarray,
    n_groups: int,
    k: int,
    rng: np.random.Generator,
    max_iterations: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Binary k-medians of every group at once; ``groups`` must be sorted (members contiguous).

    Returns labels (n,) in [0, k), centres (n_groups, k, 32) uint8 and the iterations run.
    Seeding is DBoW2's k-means++: first centre uniform, then each next one drawn with probability
    proportional to the Hamming distance to the nearest centre chosen so far (a group whose
    members all coincide with chosen centres stops early and has fewer than k clusters).
    """
    x64 = _words64(descriptors)
    starts, counts = _group_starts(groups, n_groups)

    centres = np.zeros((n_groups, k, DESCRIPTOR_BYTES), dtype=np.uint8)
    valid = np.zeros((n_groups, k), dtype=bool)
    first = starts + (rng.random(n_groups) * counts).astype(np.int64)
    centres[:, 0] = descriptors[first]
    valid[:, 0] = True
    min_dist = _hamming_rows(x64, _words64(centres[:, 0])[groups])
    growing = np.ones(n_groups, dtype=bool)
    for j in range(1, k):
        cumulative = np.cumsum(min_dist)
        base = np.where(starts > 0, cumulative[np.maximum(starts - 1, 0)], 0)
        totals = cumulative[starts + counts - 1] - base
        growing &= totals > 0
        if not growing.any():
            break
        g_idx = np.flatnonzero(growing)
        cut = base[g_idx] + rng.integers(1, totals[g_idx] + 1)
        chosen = np.searchsorted(cumulative, cut, side="left")
        centres[g_idx, j] = descriptors[chosen]
        valid[g_idx, j] = True
        member = growing[groups]
        new = _hamming_rows(x64[member], _words64(centres[:, j])[groups[member]])
        min_dist[member] = np.minimum(min_dist[member], new)

    slots = np.arange(n_groups * k).reshape(n_groups, k)  # centre (g, j) is row g * k + j
    labels = _nearest(x64, groups, slots, valid, _words64(centres.reshape(-1, DESCRIPTOR_BYTES)))
    live = np.ones(n_groups, dtype=bool)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        rows = np.flatnonzero(live[groups])
        keys = groups[rows] * k + labels[rows]
        unique_keys, means = _majority(descriptors[rows], keys)
        live_groups = np.flatnonzero(live)
        valid[live_groups] = False  # an emptied cluster disappears (DBoW2 would keep an empty Mat)
        g_of, c_of = np.divmod(unique_keys, k)
        centres[g_of, c_of] = means
        valid[g_of, c_of] = True
        new_labels = _nearest(x64[rows], groups[rows], slots, valid, _words64(centres.reshape(-1, DESCRIPTOR_BYTES)))
        changed = new_labels != labels[rows]
        labels[rows] = new_labels
        still = np.bincount(groups[rows][changed], minlength=n_groups) > 0
        live &= still
        if not live.any():
            break
    if live.any():
        log.debug("k-medians: %d of %d groups not converged after %d iterations", live.sum(), n_groups, iterations)
    return labels, centres, iterations


@dataclass(frozen=True)
class BowVector:
    """Sparse bag-of-words vector: sorted word ids and their L1-normalised TF-IDF values."""

    word_ids: np.ndarray
    values: np.ndarray

    def __len__(self) -> int:
        return int(self.word_ids.size)


def score_l1(a: BowVector, b: BowVector) -> float:
    """DBoW2's L1 score 1 - |a - b|_1 / 2 of two L1-normalised vectors: 1 identical, 0 disjoint."""
    _, ia, ib = np.intersect1d(a.word_ids, b.word_ids, assume_unique=True, return_indices=True)
    va, vb = a.values[ia], b.values[ib]
    return float(-0.5 * np.sum(np.abs(va - vb) - np.abs(va) - np.abs(vb)))


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """A DBoW2 vocabulary tree; node 0 is the root, leaves are words numbered in node order."""

    k: int
    depth: int
    parents: np.ndarray  # (M,) int64, parents[0] = -1
    is_leaf: np.ndarray  # (M,) bool, False for the root
    descriptors: np.ndarray  # (M, 32) uint8, zeros for the root
    weights: np.ndarray  # (M,) float64, IDF for words and 0 for inner nodes
    scoring: int = SCORING_L1
    weighting: int = WEIGHTING_TF_IDF

    def __post_init__(self):
        m = self.parents.shape[0]
        if not (0 < self.k <= MAX_K and 1 <= self.depth <= MAX_DEPTH):
            raise VocabularyError(f"k must be in 1..{MAX_K} and depth in 1..{MAX_DEPTH}, got {self.k}, {self.depth}")
        if m < 2 or self.parents[0] != -1 or np.any(self.parents[1:] < 0):
            raise VocabularyError("a vocabulary needs a root (parent -1) and at least one word")
        if np.any(self.parents[1:] >= np.arange(1, m)):
            raise VocabularyError("every node must come after its parent")
        has_children = np.zeros(m, dtype=bool)
        has_children[self.parents[1:]] = True
        if np.any(has_children[1:] == self.is_leaf[1:]):
            bad = 1 + int(np.argmax(has_children[1:] == self.is_leaf[1:]))
            raise VocabularyError(f"node {bad}: its leaf flag contradicts its children")
        if self.is_leaf[0] or self.descriptors.shape != (m, DESCRIPTOR_BYTES) or self.weights.shape != (m,):
            raise VocabularyError("inconsistent vocabulary arrays")

    # ------------------------------------------------------------------ structure

    @property
    def n_nodes(self) -> int:
        """Nodes including the root."""
        return int(self.parents.shape[0])

    @property
    def n_words(self) -> int:
        return int(self.is_leaf.sum())

    @cached_property
    def _children(self) -> tuple[np.ndarray, np.ndarray]:
        """(children (M, C) int64 padded with 0, valid (M, C) bool), children in node order."""
        child_ids = np.arange(1, self.n_nodes)
        par = self.parents[1:]
        order = np.argsort(par, kind="stable")
        par_sorted, child_sorted = par[order], child_ids[order]
        counts = np.bincount(par_sorted, minlength=self.n_nodes)
        width = int(counts.max())
        starts = np.r_[0, np.cumsum(counts)[:-1]]
        slot = np.arange(par_sorted.size) - starts[par_sorted]
        children = np.zeros((self.n_nodes, width), dtype=np.int64)
        valid = np.zeros((self.n_nodes, width), dtype=bool)
        children[par_sorted, slot] = child_sorted
        valid[par_sorted, slot] = True
        return children, valid

    @cached_property
    def word_of_node(self) -> np.ndarray:
        """(M,) word id of each leaf (leaves numbered in node order, as loadFromTextFile does), -1 else."""
        out = np.full(self.n_nodes, -1, dtype=np.int64)
        out[self.is_leaf] = np.arange(self.n_words)
        return out

    def level_of_nodes(self) -> np.ndarray:
        """(M,) depth of each node, root 0."""
        level = np.zeros(self.n_nodes, dtype=np.int64)
        for i in range(1, self.n_nodes):  # parents come first
            level[i] = level[self.parents[i]] + 1
        return level

    # ------------------------------------------------------------------ lookup

    def leaf_nodes(self, descriptors: np.ndarray) -> np.ndarray:
        """Leaf node reached by each descriptor descending the tree to the nearest child (ties: first)."""
        d = _as_descriptors(descriptors)
        x64 = _words64(d)
        children, valid = self._children
        node64 = _words64(self.descriptors)
        current = np.zeros(d.shape[0], dtype=np.int64)
        active = np.arange(d.shape[0])
        while active.size:
            pick = _nearest(x64[active], current[active], children, valid, node64)
            current[active] = children[current[active], pick]
            active = active[~self.is_leaf[current[active]]]
        return current

    def words(self, descriptors: np.ndarray) -> np.ndarray:
        """Word id of each descriptor."""
        return self.word_of_node[self.leaf_nodes(descriptors)]

    def transform(self, descriptors: np.ndarray) -> BowVector:
        """TF-IDF bag of words of one image's descriptors, L1-normalised (DBoW2 ``transform``)."""
        if self.weighting != WEIGHTING_TF_IDF or self.scoring != SCORING_L1:
            raise VocabularyError("transform supports TF-IDF weighting with L1 scoring only")
        if len(descriptors) == 0:
            return BowVector(np.empty(0, np.int64), np.empty(0))
        leaves = self.leaf_nodes(descriptors)
        idf = self.weights[leaves]
        keep = idf > 0  # stopped words (weight 0) are left out
        word_ids, inverse = np.unique(self.word_of_node[leaves[keep]], return_inverse=True)
        values = np.bincount(inverse, weights=idf[keep], minlength=word_ids.size)
        total = values.sum()
        return BowVector(word_ids, values / total if total > 0 else values)

    # ------------------------------------------------------------------ text format

    def write_text(self, path: str | Path) -> Path:
        """Write the vocabulary in ORB-SLAM3's text format (see the module docstring)."""
        path = Path(path)
        if path.suffix != ".txt":
            log.warning("%s: some ORB-SLAM3 builds pick the binary loader unless the name ends in .txt", path)
        ints = np.column_stack(
            [self.parents[1:], self.is_leaf[1:].astype(np.int64), self.descriptors[1:].astype(np.int64)]
        )
        weights = self.weights[1:]
        lines = [
            " ".join(map(str, row)) + " " + ("0" if w == 0 else repr(w))
            for row, w in zip(ints.tolist(), weights.tolist())
        ]
        header = f"{self.k} {self.depth}  {self.scoring} {self.weighting}"
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w") as f:
            f.write(header + "\n" + "\n".join(lines))  # no newline at the end: see module docstring
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Vocabulary":
        """``read_text``, through a binary copy beside the file (``<name>.npz``, made on the first load where the
        folder is writable): parsing the text of a 10^6-word vocabulary takes seconds, the copy a tenth of one."""
        path = Path(path)
        cache = path.with_name(path.name + ".npz")
        try:
            if cache.is_file() and cache.stat().st_mtime >= path.stat().st_mtime:
                with np.load(cache, allow_pickle=False) as z:
                    return cls(int(z["k"]), int(z["depth"]), z["parents"], z["is_leaf"], z["descriptors"],
                               z["weights"], int(z["scoring"]), int(z["weighting"]))  # fmt: skip
        except (OSError, ValueError, KeyError) as exc:  # a broken copy: the text is the truth
            log.warning("%s: ignoring its binary copy (%s)", path, exc)
        vocabulary = cls.read_text(path)
        try:
            partial = cache.with_name(f"{cache.name}.{os.getpid()}.partial")
            with partial.open("wb") as f:
                np.savez(f, k=vocabulary.k, depth=vocabulary.depth, parents=vocabulary.parents,
                         is_leaf=vocabulary.is_leaf, descriptors=vocabulary.descriptors, weights=vocabulary.weights,
                         scoring=vocabulary.scoring, weighting=vocabulary.weighting)  # fmt: skip
            partial.replace(cache)  # atomic: a concurrent reader sees the old copy or the whole new one
        except OSError:  # a read-only folder (an image's): parse the text every time
            pass
        return vocabulary

    @classmethod
    def read_text(cls, path: str | Path) -> "Vocabulary":
        """Read a DBoW2 text vocabulary (ours or ORB-SLAM's ORBvoc.txt)."""
        path = Path(path)
        if not path.is_file():
            raise VocabularyError(f"vocabulary file {path} does not exist")
        text = path.read_text()
        header, _, body = text.partition("\n")
        try:
            k, depth, scoring, weighting = (int(v) for v in header.split())
        except ValueError:
            raise VocabularyError(f"{path}:1: header must be 'k L scoring weighting', got {header!r}") from None
        rows = [line for line in body.split("\n") if line.strip()]
        tokens = " ".join(rows).split()
        n_fields = 3 + DESCRIPTOR_BYTES
        if len(tokens) != n_fields * len(rows):
            bad = next(i for i, line in enumerate(rows) if len(line.split()) != n_fields)
            raise VocabularyError(f"{path}: node line {bad + 1} must hold {n_fields} values")
        try:
            table = np.array(tokens, dtype=np.float64).reshape(len(rows), n_fields)
        except ValueError:
            raise VocabularyError(f"{path}: node lines must hold numbers only") from None
        ints = table[:, : 2 + DESCRIPTOR_BYTES]
        if np.any(ints != np.round(ints)) or np.any(ints[:, 2:] < 0) or np.any(ints[:, 2:] > 255):
            raise VocabularyError(f"{path}: parent, leaf flag and descriptor bytes must be integers (bytes 0-255)")
        parents = np.r_[-1, ints[:, 0].astype(np.int64)]
        is_leaf = np.r_[False, ints[:, 1] > 0]
        descriptors = np.vstack([np.zeros((1, DESCRIPTOR_BYTES)), ints[:, 2:]]).astype(np.uint8)
        weights = np.r_[0.0, table[:, -1]]
        return cls(k, depth, parents, is_leaf, descriptors, weights, scoring, weighting)


# ---------------------------------------------------------------------------------------- training

# scikit-image's bundled photographs (no download needed). ``stereo_motorcycle`` is left out on
# purpose: tests use its two views as an unseen scene.
BUNDLED_PHOTOS = (
    "astronaut", "brick", "camera", "cat", "coffee", "coins", "grass", "gravel", "horse",
    "hubble_deep_field", "immunohistochemistry", "moon", "page", "text", "rocket", "clock",
    "retina", "cell",
)  # fmt: skip


def augmented_views(
    image: np.ndarray, scales: Iterable[float] = (1.0,), angles_deg: Iterable[float] = (0.0,)
) -> Iterator[np.ndarray]:
    """The image rotated about its centre and scaled, same size, borders mirrored."""
    h, w = image.shape[:2]
    for scale in scales:
        for angle in angles_deg:
            if scale == 1.0 and angle == 0.0:
                yield image
                continue
            M = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), float(angle), float(scale))
            yield cv2.warpAffine(image, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)


def bundled_training_images(
    names: Iterable[str] = BUNDLED_PHOTOS,
    scales: Iterable[float] = (0.6, 1.0, 1.6),
    angles_deg: Iterable[float] = (0.0, 25.0, 50.0, 75.0),
) -> Iterator[np.ndarray]:
    """scikit-image's bundled photos as 8-bit grayscale, each at several scales and rotations."""
    import skimage.data

    scales, angles_deg = tuple(scales), tuple(angles_deg)
    for name in names:
        image = np.asarray(getattr(skimage.data, name)())
        if image.ndim == 3:
            image = cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY)
        if image.dtype != np.uint8:
            image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        yield from augmented_views(image, scales, angles_deg)


def make_orb(n_features: int = ORB_N_FEATURES) -> cv2.ORB:
    """An OpenCV ORB detector with ORB-SLAM3's pyramid and FAST settings."""
    return cv2.ORB_create(
        nfeatures=n_features,
        scaleFactor=ORB_SCALE_FACTOR,
        nlevels=ORB_N_LEVELS,
        edgeThreshold=19,  # ORB-SLAM3's EDGE_THRESHOLD; the 31 px patch still fits (OpenCV pads)
        patchSize=31,
        fastThreshold=ORB_FAST_THRESHOLD,
    )


def extract_descriptors(
    images: Iterable[np.ndarray], max_per_image: int = ORB_N_FEATURES
) -> tuple[np.ndarray, np.ndarray]:
    """ORB descriptors of each image: (descriptors (N, 32) uint8, image_index (N,) int64).

    Images are uint8, grayscale or BGR(A); at most ``max_per_image`` strongest keypoints each.
    """
    orb = make_orb(max(max_per_image, 1))
    all_descriptors, all_index = [], []
    n_images = 0
    for i, image in enumerate(images):
        n_images = i + 1
        image = np.asarray(image)
        if image.dtype != np.uint8:
            raise VocabularyError(f"image {i}: expected uint8, got {image.dtype}")
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        keypoints, descriptors = orb.detectAndCompute(image, None)
        if descriptors is None or len(keypoints) == 0:
            continue
        if len(keypoints) > max_per_image:
            strongest = np.argsort([-kp.response for kp in keypoints], kind="stable")[:max_per_image]
            descriptors = descriptors[strongest]
        all_descriptors.append(descriptors)
        all_index.append(np.full(len(descriptors), i, dtype=np.int64))
    if not all_descriptors:
        raise VocabularyError(f"no ORB features found in {n_images} image(s)")
    return np.vstack(all_descriptors), np.concatenate(all_index)


def train_vocabulary(
    descriptors: np.ndarray,
    image_index: np.ndarray,
    k: int = 10,
    depth: int = 6,
    seed: int = 0,
    n_images: int | None = None,
    max_iterations: int = 100,
    min_split_size: int = 2,
) -> Vocabulary:
    """Build a DBoW2 vocabulary (TF-IDF weights, L1 scoring) from training descriptors.

    ``image_index[i]`` is the training image descriptor ``i`` came from; the IDF of a word is
    ln(n_images / number of images with the word), ``n_images`` defaulting to max(image_index)+1.
    DBoW2 runs each k-medians to convergence (here within ~35 iterations on ORB descriptors);
    ``max_iterations`` is only a safety cap. Nodes with fewer than ``min_split_size``
    descriptors become words (DBoW2: 2), except above level depth - 4, where ORB-SLAM3 reads
    the node each feature passes through. Deterministic for a given seed.
    """
    d = _as_descriptors(descriptors)
    image_index = np.asarray(image_index, dtype=np.int64)
    if d.shape[0] == 0 or image_index.shape != (d.shape[0],) or image_index.min() < 0:
        raise VocabularyError("need a non-empty descriptor set and one image index >= 0 per descriptor")
    if not (2 <= k <= MAX_K and 1 <= depth <= MAX_DEPTH):
        raise VocabularyError(f"k must be in 2..{MAX_K} and depth in 1..{MAX_DEPTH}, got k={k}, depth={depth}")
    n_images = int(image_index.max()) + 1 if n_images is None else int(n_images)
    rng = np.random.default_rng(seed)
    started = time.perf_counter()
    split_from = max(2, int(min_split_size))
    min_leaf_level = max(1, depth - FEATURE_VECTOR_LEVELS_UP)

    parents = [np.array([-1], dtype=np.int64)]
    leaf_flags = [np.array([False])]
    node_descriptors = [np.zeros((1, DESCRIPTOR_BYTES), dtype=np.uint8)]
    n_nodes = 1
    node_of = np.zeros(d.shape[0], dtype=np.int64)  # node each descriptor sits in
    active = np.arange(d.shape[0])  # descriptors whose node is split at this level
    for level in range(1, depth + 1):
        if active.size == 0:
            break
        order = np.argsort(node_of[active], kind="stable")
        active = active[order]
        split_nodes, group = np.unique(node_of[active], return_inverse=True)
        counts = np.bincount(group)
        # a node of at most k descriptors gets one child per descriptor (DBoW2's trivial case)
        small = counts[group] <= k
        rank_in_group = np.arange(active.size) - np.r_[0, np.cumsum(counts)[:-1]][group]
        sub = np.where(small, rank_in_group, 0)
        child_desc = d[active].copy()
        iterations = 0
        big = np.flatnonzero(~small)
        if big.size:
            big_groups, big_group = np.unique(group[big], return_inverse=True)
            labels, centres, iterations = _kmedians_groups(
                d[active[big]], big_group, big_groups.size, k, rng, max_iterations
            )
            sub[big] = labels
            child_desc[big] = centres[big_group, labels]
        keys = split_nodes[group] * k + sub
        child_keys, first, child_of = np.unique(keys, return_index=True, return_inverse=True)
        child_ids = n_nodes + np.arange(child_keys.size)
        child_counts = np.bincount(child_of)
        is_leaf = (child_counts < split_from) | (level == depth)
        if min_split_size > 2:
            is_leaf &= (level >= min_leaf_level) | (level == depth)
        parents.append(child_keys // k)
        leaf_flags.append(is_leaf)
        node_descriptors.append(child_desc[first])
        n_nodes += child_keys.size
        node_of[active] = child_ids[child_of]
        active = active[~is_leaf[child_of]]
        log.info(
            "vocabulary level %d/%d: %d nodes split into %d (%d words so far), %d k-medians iterations, %.1f s",
            level,
            depth,
            split_nodes.size,
            child_keys.size,
            int(sum(f.sum() for f in leaf_flags)),
            iterations,
            time.perf_counter() - started,
        )

    parents_all = np.concatenate(parents)
    leaf_all = np.concatenate(leaf_flags)
    descriptors_all = np.vstack(node_descriptors)
    vocabulary = Vocabulary(k, depth, parents_all, leaf_all, descriptors_all, np.zeros(n_nodes))

    # IDF from the training images, re-transforming every descriptor as DBoW2's setNodeWeights does
    leaves = vocabulary.leaf_nodes(d)
    pairs = np.unique(leaves * np.int64(n_images) + image_index)
    images_with = np.bincount(pairs // n_images, minlength=n_nodes)
    weights = np.zeros(n_nodes)
    seen = leaf_all & (images_with > 0)
    weights[seen] = np.log(n_images / images_with[seen])
    log.info(
        "vocabulary: %d words, %d nodes from %d descriptors of %d images in %.1f s",
        int(leaf_all.sum()),
        n_nodes,
        d.shape[0],
        n_images,
        time.perf_counter() - started,
    )
    return Vocabulary(k, depth, parents_all, leaf_all, descriptors_all, weights)

