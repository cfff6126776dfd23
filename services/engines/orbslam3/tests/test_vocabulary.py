"""DBoW2 vocabulary: training rules, text format, bag-of-words scores (no ORB-SLAM3 needed)."""

from __future__ import annotations

import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from arcoord.common.errors import VocabularyError
from arcoord.common.vocabulary import (
    Vocabulary,
    _majority,
    extract_descriptors,
    make_orb,
    score_l1,
    train_vocabulary,
)


def random_descriptors(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(n, 32), dtype=np.uint8)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.unpackbits(np.bitwise_xor(a, b), axis=-1).sum(axis=-1)


def test_module_does_not_need_pyorbslam3():
    code = "import sys, arcoord.common.vocabulary; assert 'pyorbslam3' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_text_format_is_what_orbslam3_loads(small_vocabulary, small_vocabulary_path):
    text = small_vocabulary_path.read_text()
    assert not text.endswith("\n"), "a trailing newline makes loadFromTextFile add a garbage node"
    lines = text.split("\n")
    assert lines[0] == "10 6  0 0"  # k L  scoring(L1) weighting(TF-IDF), as saveToTextFile writes
    nodes = lines[1:]
    assert len(nodes) == small_vocabulary.n_nodes - 1
    fields = [line.split() for line in nodes]
    assert all(len(f) == 35 for f in fields)
    table = np.array([[float(x) for x in f] for f in fields])
    node_ids = np.arange(1, len(nodes) + 1)
    parents, leaf, desc, weight = table[:, 0], table[:, 1], table[:, 2:34], table[:, 34]
    assert np.all(parents < node_ids) and np.all(parents >= 0)
    assert set(np.unique(leaf)) == {0.0, 1.0}
    assert desc.min() >= 0 and desc.max() <= 255 and np.all(desc == np.round(desc))
    assert np.all(weight[leaf == 0] == 0) and np.all(weight[leaf == 1] >= 0)
    has_children = np.isin(node_ids, parents)
    np.testing.assert_array_equal(has_children, leaf == 0)


def test_text_round_trip_is_exact(small_vocabulary, small_vocabulary_path):
    read = Vocabulary.read_text(small_vocabulary_path)
    for name in ("parents", "is_leaf", "descriptors", "weights"):
        np.testing.assert_array_equal(getattr(read, name), getattr(small_vocabulary, name), err_msg=name)
    assert (read.k, read.depth, read.scoring, read.weighting) == (10, 6, 0, 0)


def test_tree_shape(small_vocabulary, training_descriptors):
    voc = small_vocabulary
    children_per_node = np.bincount(voc.parents[1:], minlength=voc.n_nodes)
    assert children_per_node.max() <= voc.k
    levels = voc.level_of_nodes()
    assert levels.max() == 6 and np.all(levels[voc.is_leaf] >= 1)
    assert np.all(np.diff(levels) >= 0), "nodes are numbered level by level"
    # the root is split by k-medians into exactly k clusters, descriptors leave no empty word
    assert children_per_node[0] == 10
    assert voc.n_words > 0.5 * len(training_descriptors[0])


def test_descent_takes_the_nearest_child_at_every_level(small_vocabulary, training_descriptors):
    voc = small_vocabulary
    queries = np.vstack([training_descriptors[0][::97], random_descriptors(50, seed=3)])
    leaves = voc.leaf_nodes(queries)
    for q, leaf in zip(queries, leaves):
        node = 0
        while not voc.is_leaf[node]:
            children = np.flatnonzero(voc.parents == node)
            node = children[np.argmin(hamming(voc.descriptors[children], q))]  # ties: first child
        assert node == leaf


def test_idf_weights_count_training_images(small_vocabulary, training_descriptors):
    descriptors, image_index = training_descriptors
    voc = small_vocabulary
    n_images = int(image_index.max()) + 1
    words = voc.words(descriptors)
    images_per_word = [set() for _ in range(voc.n_words)]
    for word, image in zip(words.tolist(), image_index.tolist()):
        images_per_word[word].add(image)
    leaf_weights = voc.weights[voc.is_leaf]
    for word in range(0, voc.n_words, 101):
        count = len(images_per_word[word])
        expected = math.log(n_images / count) if count else 0.0
        assert leaf_weights[word] == pytest.approx(expected, rel=1e-12)
    assert np.all(voc.weights[~voc.is_leaf] == 0)


def test_majority_centroid_sets_ties(training_descriptors):
    a = np.zeros((1, 32), np.uint8)
    b = np.full((1, 32), 255, np.uint8)
    c = np.zeros((1, 32), np.uint8)
    c[0, 0] = 0b10000001
    keys, means = _majority(np.vstack([a, b, a, c, b]), np.array([0, 0, 1, 1, 1]))
    np.testing.assert_array_equal(keys, [0, 1])
    np.testing.assert_array_equal(means[0], b[0])  # 1 of 2 members has the bit: DBoW2 sets it
    expected = np.zeros(32, np.uint8)
    expected[0] = 0b10000001  # 2 of 3 members (c and b) have bits 7 and 0 of byte 0
    expected[1:] = 0  # only b has them
    np.testing.assert_array_equal(means[1], expected)


def test_few_descriptors_give_one_word_each():
    descriptors = random_descriptors(7)
    voc = train_vocabulary(descriptors, np.array([0, 0, 1, 1, 2, 2, 3]), k=10, depth=6)
    assert voc.n_nodes == 8 and voc.n_words == 7
    np.testing.assert_array_equal(voc.descriptors[1:], descriptors)
    np.testing.assert_array_equal(voc.words(descriptors), np.arange(7))
    np.testing.assert_allclose(voc.weights[1:], np.log(4 / 1))


def test_training_is_deterministic_per_seed(training_descriptors):
    descriptors, image_index = training_descriptors
    subset = slice(0, 6000)
    a = train_vocabulary(descriptors[subset], image_index[subset], seed=5)
    b = train_vocabulary(descriptors[subset], image_index[subset], seed=5)
    c = train_vocabulary(descriptors[subset], image_index[subset], seed=6)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    np.testing.assert_array_equal(a.weights, b.weights)
    assert a.n_nodes != c.n_nodes or not np.array_equal(a.descriptors, c.descriptors)


def test_min_split_size_makes_larger_words(training_descriptors):
    descriptors, image_index = training_descriptors
    voc = train_vocabulary(descriptors, image_index, min_split_size=50)
    levels = voc.level_of_nodes()
    assert levels[voc.is_leaf].min() >= 2, "no word above the level ORB-SLAM3 groups features at"
    counts = np.bincount(voc.words(descriptors), minlength=voc.n_words)
    assert np.median(counts) >= 5
    # every node split below the forced levels held at least 50 training descriptors
    through = np.zeros(voc.n_nodes, np.int64)
    node = voc.leaf_nodes(descriptors)
    while np.any(node > 0):
        np.add.at(through, node[node > 0], 1)
        node = np.where(node > 0, voc.parents[np.maximum(node, 0)], 0)
    split = ~voc.is_leaf & (levels >= 2)
    assert through[split].min() >= 50


def test_same_scene_scores_higher_than_other_scenes(small_vocabulary):
    import skimage.data

    orb = make_orb()

    def bow(image):
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        return small_vocabulary.transform(orb.detectAndCompute(image, None)[1])

    left, right, _ = skimage.data.stereo_motorcycle()  # not among the training photos
    v_left, v_right = bow(left), bow(right)
    assert score_l1(v_left, v_left) == pytest.approx(1.0)
    assert v_left.values.sum() == pytest.approx(1.0) and np.all(np.diff(v_left.word_ids) > 0)
    same = score_l1(v_left, v_right)
    others = [
        score_l1(v_left, bow(getattr(skimage.data, name)()))
        for name in ("astronaut", "brick", "coffee", "grass", "page", "moon", "chelsea")
    ]
    assert same > 1.5 * max(others), (same, others)


def test_extract_descriptors_shapes_and_limits():
    import skimage.data

    images = [skimage.data.camera(), skimage.data.coffee(), np.zeros((100, 100), np.uint8)]
    descriptors, index = extract_descriptors(images, max_per_image=300)
    assert descriptors.dtype == np.uint8 and descriptors.shape[1] == 32
    counts = np.bincount(index, minlength=3)
    assert 250 <= counts[0] <= 300 and 250 <= counts[1] <= 300 and counts[2] == 0
    with pytest.raises(VocabularyError, match="no ORB features"):
        extract_descriptors([np.zeros((64, 64), np.uint8)])


def test_read_text_rejects_malformed_files(tmp_path, small_vocabulary_path):
    lines = small_vocabulary_path.read_text().split("\n")
    bad = tmp_path / "bad.txt"
    bad.write_text("10 six 0 0\n" + "\n".join(lines[1:]))
    with pytest.raises(VocabularyError, match="header"):
        Vocabulary.read_text(bad)
    bad.write_text("\n".join(lines[:5] + [lines[5] + " 7"] + lines[6:]))
    with pytest.raises(VocabularyError, match="node line 5 must hold 35 values"):
        Vocabulary.read_text(bad)
    first = lines[1].split()
    first[1] = "1"  # node 1 claims to be a word but has children
    bad.write_text("\n".join([lines[0], " ".join(first)] + lines[2:]))
    with pytest.raises(VocabularyError, match="node 1: its leaf flag"):
        Vocabulary.read_text(bad)
    with pytest.raises(VocabularyError, match="does not exist"):
        Vocabulary.read_text(tmp_path / "none.txt")


def test_train_rejects_bad_input():
    with pytest.raises(VocabularyError, match="uint8 of shape"):
        train_vocabulary(np.zeros((5, 16), np.uint8), np.zeros(5))
    with pytest.raises(VocabularyError, match="k must be"):
        train_vocabulary(random_descriptors(5), np.zeros(5), k=25)



def test_cli_builds_a_loadable_vocabulary(tmp_path, capsys):
    import argparse

    import skimage.data

    from arcoord.cli import vocab

    parser = argparse.ArgumentParser(prog="arcoord")
    vocab.add_parser(parser.add_subparsers(dest="command", required=True))

    def run(*argv):
        args = parser.parse_args(["vocab", "build", *argv])
        return args.func(args)

    images = tmp_path / "images" / "nested"
    images.mkdir(parents=True)
    for name in ("camera", "brick", "coins", "astronaut"):
        image = getattr(skimage.data, name)()
        cv2.imwrite(str(images / f"{name}.png"), image if image.ndim == 2 else image[..., ::-1])
    out = tmp_path / "voc.txt"
    assert run("--images", str(tmp_path / "images"), "--out", str(out), "--depth", "4", "--max-images", "3") == 0
    assert f"{out}: " in capsys.readouterr().out
    voc = Vocabulary.read_text(out)
    assert voc.depth == 4 and voc.k == 10 and voc.n_words > 1000
    assert np.log(3) == pytest.approx(voc.weights.max())  # IDF over the 3 images kept
    with pytest.raises(VocabularyError, match="--images"):
        run("--out", str(out))
    with pytest.raises(VocabularyError, match=r"\*.txt"):
        run("--images", str(tmp_path / "images"), "--out", str(tmp_path / "voc.bin"))
    with pytest.raises(VocabularyError, match="not a folder"):
        run("--images", str(tmp_path / "none"), "--out", str(out))
    (tmp_path / "empty").mkdir()
    with pytest.raises(VocabularyError, match="no images"):
        run("--images", str(tmp_path / "empty"), "--out", str(out))
    # Images the project renders itself: views of random synthetic rooms.
    rendered = tmp_path / "rendered.txt"
    assert run("--rendered", "6", "--out", str(rendered), "--depth", "3") == 0
    voc = Vocabulary.read_text(rendered)
    assert voc.depth == 3 and voc.n_words > 500
    assert np.log(6) == pytest.approx(voc.weights.max())


def test_load_keeps_a_binary_copy_beside_the_text_and_remakes_a_stale_one(small_vocabulary, tmp_path):
    import os

    path = small_vocabulary.write_text(tmp_path / "voc.txt")
    first = Vocabulary.load(path)
    copy = tmp_path / "voc.txt.npz"
    assert copy.is_file()
    again = Vocabulary.load(path)
    for field in ("parents", "is_leaf", "descriptors", "weights"):
        assert np.array_equal(getattr(again, field), getattr(first, field))
    # the text changed after the copy was made: the copy is stale and made again from the text
    other = train_vocabulary(np.random.default_rng(3).integers(0, 256, (300, 32), dtype=np.uint8),
                             np.arange(300) // 10, k=4, depth=2, seed=0)  # fmt: skip
    other.write_text(path)
    os.utime(copy, (1, 1))
    assert Vocabulary.load(path).n_nodes == other.n_nodes
    copy.write_bytes(b"broken")  # a broken copy is ignored, not trusted
    os.utime(copy, None)
    assert Vocabulary.load(path).n_nodes == other.n_nodes
