"""``arcoord vocab build``: train a DBoW2 ORB vocabulary that ORB-SLAM3 loads (text format)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from arcoord.common.datasets.euroc import read_euroc
from arcoord.common.errors import VocabularyError
from arcoord.common.vocabulary import (
    ORB_N_FEATURES,
    bundled_training_images,
    extract_descriptors,
    train_vocabulary,
)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}

ImageLoader = Callable[[], np.ndarray]


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "vocab",
        help="ORB vocabularies for ORB-SLAM3",
        description="Build DBoW2 ORB vocabularies in the text format ORB-SLAM3 loads.",
    )
    commands = parser.add_subparsers(dest="vocab_command", required=True)
    build = commands.add_parser(
        "build",
        help="train a vocabulary from images",
        description="Extract ORB descriptors (ORB-SLAM3 settings) from training images and train a "
        "k-ary vocabulary tree of depth L with TF-IDF weights and L1 scoring.",
    )
    build.add_argument(
        "--images",
        type=Path,
        action="append",
        default=[],
        metavar="DIR_OR_EUROC",
        help="folder of images (searched recursively) or EuRoC sequence; repeatable",
    )
    build.add_argument(
        "--skimage",
        action="store_true",
        help="also train on scikit-image's bundled photos at 3 scales and 4 rotations (216 images)",
    )
    build.add_argument(
        "--rendered",
        type=int,
        default=0,
        metavar="N",
        help="also train on N views of random synthetic rooms, rendered here (arcoord demo uses 240)",
    )
    build.add_argument("--out", type=Path, required=True, help="vocabulary file to write (*.txt)")
    build.add_argument("--k", type=int, default=10, help="branching factor (default 10)")
    build.add_argument("--depth", type=int, default=6, help="depth levels L (default 6)")
    build.add_argument("--max-images", type=int, metavar="N", help="use at most N images, evenly spaced")
    build.add_argument(
        "--max-per-image",
        type=int,
        default=ORB_N_FEATURES,
        metavar="M",
        help=f"ORB features per image (default {ORB_N_FEATURES})",
    )
    build.add_argument(
        "--min-split",
        type=int,
        default=2,
        metavar="S",
        help="do not split nodes of fewer than S descriptors: larger words when training images overlap "
        "the scenes to track (default 2, DBoW2's rule)",
    )
    build.add_argument("--seed", type=int, default=0, help="random seed of the k-medians seeding (default 0)")
    build.set_defaults(func=run_build)


def _read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise VocabularyError(f"cannot decode image {path}")
    return image


def image_loaders(sources: list[Path], with_skimage: bool, rendered: int = 0) -> list[ImageLoader]:
    """One loader per training image, in a stable order: each source in turn, then the bundled photos."""
    loaders: list[ImageLoader] = []
    for source in sources:
        if (source / "mav0").is_dir() or (source / "cam0").is_dir():
            sequence = read_euroc(source)
            loaders += [lambda i=i, s=sequence: s.image(i) for i in range(len(sequence))]
        elif source.is_dir():
            paths = sorted(p for p in source.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
            if not paths:
                raise VocabularyError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) under {source}")
            loaders += [lambda p=p: _read_image(p) for p in paths]
        else:
            raise VocabularyError(f"--images {source}: not a folder")
    if with_skimage:
        loaders += [lambda image=image: image for image in bundled_training_images()]
    if rendered > 0:
        from arcoord.device.synth.views import random_views

        views = random_views(rendered, seed=1000)  # rendered lazily, in order, as the loaders are called
        loaders += [lambda: next(views) for _ in range(rendered)]
    return loaders


def build_vocabulary(
    loaders: list[ImageLoader],
    out: Path,
    console: Console,
    k: int = 10,
    depth: int = 6,
    seed: int = 0,
    max_per_image: int = ORB_N_FEATURES,
    min_split: int = 2,
):
    """Extract ORB features from every loader's image (with a progress bar), train, write ``out``.

    Returns the vocabulary and the perf-counter time at which extraction ended.
    """
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    started = time.perf_counter()
    with Progress(*columns, console=console) as progress:
        task = progress.add_task("ORB features", total=len(loaders))

        def images():
            for load in loaders:
                yield load()
                progress.advance(task)

        descriptors, image_index = extract_descriptors(images(), max_per_image=max_per_image)
    extracted = time.perf_counter()
    console.print(f"{len(descriptors)} descriptors from {len(loaders)} images in {extracted - started:.1f} s")
    with console.status(f"training k={k} L={depth} vocabulary on {len(descriptors)} descriptors"):
        vocabulary = train_vocabulary(
            descriptors, image_index, k=k, depth=depth, seed=seed, n_images=len(loaders), min_split_size=min_split
        )
    vocabulary.write_text(out)
    return vocabulary, extracted


def run_build(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if not args.images and not args.skimage and args.rendered <= 0:
        raise VocabularyError("give training images: --images DIR_OR_EUROC (repeatable), --skimage, --rendered N")
    if args.out.suffix != ".txt":
        raise VocabularyError(f"--out {args.out}: ORB-SLAM3 loads text vocabularies from *.txt files")
    loaders = image_loaders(args.images, args.skimage, args.rendered)
    if args.max_images is not None and args.max_images < len(loaders):
        keep = np.linspace(0, len(loaders) - 1, max(args.max_images, 1)).round().astype(int)
        loaders = [loaders[i] for i in np.unique(keep)]

    started = time.perf_counter()
    vocabulary, extracted = build_vocabulary(
        loaders,
        args.out,
        console,
        k=args.k,
        depth=args.depth,
        seed=args.seed,
        max_per_image=args.max_per_image,
        min_split=args.min_split,
    )
    trained = time.perf_counter()
    size_mb = args.out.stat().st_size / 1e6
    print(
        f"{args.out}: {vocabulary.n_words} words, {vocabulary.n_nodes} nodes, {size_mb:.1f} MB; "
        f"extraction {extracted - started:.1f} s, training {trained - extracted:.1f} s"
    )
    return 0


VOCAB_TRAINING_VIEWS = 240


def ensure_vocabulary(path: Path, console) -> float:
    """Build the ORB vocabulary at ``path`` from rendered views unless it exists; returns seconds spent."""
    if path.is_file():
        return 0.0
    t0 = time.perf_counter()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.txt")
    build_vocabulary(image_loaders([], with_skimage=False, rendered=VOCAB_TRAINING_VIEWS), tmp, console)
    tmp.rename(path)
    return time.perf_counter() - t0
