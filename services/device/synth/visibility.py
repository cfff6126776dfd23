"""Which surface patches each frame of a render sees, from the exact geometry, and when two devices first overlap.

Every quad of a room is split into patches of about ``PATCH_M`` x ``PATCH_M`` (cells along its two
edges), numbered from 1 across all rooms of a scene in ascending room id (0 is nothing), so devices
in different rooms never share an id. For each frame an id buffer is rendered (``IdRenderer``: flat
ids, no texture, blur or lighting) at ``ID_WIDTH_PX`` wide with the camera's field of view, from the
camera pose at mid-exposure; the patches covering at least ``MIN_PIXEL_FRACTION`` of its pixels are
kept with their pixel counts. A device folder holds them as ``mav0/cam0/surfaces.npz``: ``stamps_ns``
(as ``cam0/data.csv``) and CSR arrays ``indptr``, ``patch_ids``, ``pixel_counts``.

``first_overlap`` compares two devices' records on the shared clock with sparse products, and
``ensure_surfaces`` writes the record of a render made before it existed, rebuilding its rooms
from its ``arcoord.yaml`` exactly as they were rendered.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse
import yaml

from arcoord.common.datasets.euroc import read_euroc
from arcoord.common.errors import SynthesisError

from .camera import DistortionResampler, PinholeCamera
from .render import IdRenderer
from .scene import Scene
from .world import (
    SynthConfig,
    World,
    build_world,
    config_from_dict,
    device_base_stamp_ns,
    frame_stamps_ns,
    frame_times_s,
)

log = logging.getLogger(__name__)

PATCH_M = 0.5
ID_WIDTH_PX = 160
MIN_PIXEL_FRACTION = 0.002
SURFACES_FILE = Path("mav0") / "cam0" / "surfaces.npz"


@dataclass(frozen=True)
class RoomPatches:
    """A room's quads cut into patches: patch ``first_id + k`` is the cell with corners ``corners_m[k]``."""

    room: int
    first_id: int
    quad_first_ids: np.ndarray  # (Q,) the id of each quad's first cell; a quad's cells run u fastest
    quad_cells: np.ndarray  # (Q, 2) cells along each quad's edge_u and edge_v
    corners_m: np.ndarray  # (P, 4, 3) world-frame corners of each patch, in the quad's corner order

    @property
    def count(self) -> int:
        return len(self.corners_m)

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.first_id, self.first_id + self.count)

    def ids_of_quad(self, quad: int) -> np.ndarray:
        """Ids of one quad's cells, ``cell_v * cells_u + cell_u`` after its first."""
        n_u, n_v = self.quad_cells[quad]
        return self.quad_first_ids[quad] + np.arange(n_u * n_v)

    def triangles_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Two triangles per patch (2P, 3, 3) and their ids (2P,)."""
        c = self.corners_m
        triangles = np.stack([c[:, [0, 1, 2]], c[:, [0, 2, 3]]], axis=1).reshape(-1, 3, 3)
        return triangles, np.repeat(self.ids, 2)


def split_room(scene: Scene, room: int = 0, first_id: int = 1, patch_m: float = PATCH_M) -> RoomPatches:
    """The patches of every quad of ``scene``: round(edge / patch_m) cells along each edge, at least one."""
    quad_first_ids, quad_cells, corners = [], [], []
    next_id = first_id
    for q in scene.quads:
        n_u = max(1, int(round(np.linalg.norm(q.edge_u_m) / patch_m)))
        n_v = max(1, int(round(np.linalg.norm(q.edge_v_m) / patch_m)))
        a, b = np.meshgrid(np.arange(n_u), np.arange(n_v))  # row-major over v: u runs fastest
        du, dv = q.edge_u_m / n_u, q.edge_v_m / n_v
        origins = q.origin_m + a.reshape(-1, 1) * du + b.reshape(-1, 1) * dv
        corners.append(np.stack([origins, origins + du, origins + du + dv, origins + dv], axis=1))
        quad_first_ids.append(next_id)
        quad_cells.append((n_u, n_v))
        next_id += n_u * n_v
    return RoomPatches(
        room,
        first_id,
        np.asarray(quad_first_ids, np.int64),
        np.asarray(quad_cells, np.int64).reshape(-1, 2),
        np.concatenate(corners) if corners else np.zeros((0, 4, 3)),
    )


def patch_layout(rooms: Mapping[int, Scene], patch_m: float = PATCH_M) -> dict[int, RoomPatches]:
    """Each room's patches, numbered from 1 across the rooms in ascending room id (unique in the scene)."""
    layout: dict[int, RoomPatches] = {}
    next_id = 1
    for room in sorted(rooms):
        layout[room] = split_room(rooms[room], room, next_id, patch_m)
        next_id += layout[room].count
    return layout


def id_camera(camera: PinholeCamera, width_px: int = ID_WIDTH_PX) -> PinholeCamera:
    """``camera`` resampled to ``width_px`` wide: the same field of view and distortion, pixel edges kept."""
    sx = width_px / camera.width
    height_px = max(16, int(round(camera.height * sx)))
    sy = height_px / camera.height
    return PinholeCamera(
        width_px,
        height_px,
        camera.fx * sx,
        camera.fy * sy,
        (camera.cx + 0.5) * sx - 0.5,
        (camera.cy + 0.5) * sy - 0.5,
        camera.distortion,
    )


@dataclass(frozen=True, eq=False)
class SurfaceRecord:
    """Per frame of one device, the patches it sees with their pixel counts (CSR over frames)."""

    stamps_ns: np.ndarray  # (F,) int64, cam0 stamps (the shared clock: they include the device's delay)
    indptr: np.ndarray  # (F + 1,) frame i's patches are patch_ids[indptr[i]:indptr[i + 1]]
    patch_ids: np.ndarray  # (K,) int64, ascending within a frame
    pixel_counts: np.ndarray  # (K,) int64, pixels of the id buffer
    image_size_px: tuple[int, int] = (ID_WIDTH_PX, 120)  # (width, height) of the id buffer

    def __post_init__(self):
        if len(self.indptr) != len(self.stamps_ns) + 1 or self.indptr[-1] != len(self.patch_ids):
            raise SynthesisError(
                f"inconsistent surfaces record: {len(self.stamps_ns)} frames, {len(self.indptr)} indptr entries, "
                f"{len(self.patch_ids)} patch ids"
            )
        if len(self.pixel_counts) != len(self.patch_ids):
            raise SynthesisError(f"{len(self.patch_ids)} patch ids but {len(self.pixel_counts)} pixel counts")

    @classmethod
    def from_frames(
        cls, stamps_ns, frames: list[tuple[np.ndarray, np.ndarray]], image_size_px=(ID_WIDTH_PX, 120)
    ) -> SurfaceRecord:
        """From per-frame (patch_ids, pixel_counts) pairs."""
        sizes = [len(ids) for ids, _ in frames]
        return cls(
            np.asarray(stamps_ns, np.int64),
            np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
            np.concatenate([ids for ids, _ in frames] or [[]]).astype(np.int64),
            np.concatenate([counts for _, counts in frames] or [[]]).astype(np.int64),
            tuple(int(v) for v in image_size_px),
        )

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(patch_ids, pixel_counts) of frame ``i``."""
        s = slice(self.indptr[i], self.indptr[i + 1])
        return self.patch_ids[s], self.pixel_counts[s]

    def incidence(self, n_ids: int | None = None) -> scipy.sparse.csr_matrix:
        """Frames x patch ids, 1 where a frame sees a patch (``n_ids`` columns, default max id + 1)."""
        n_ids = int(self.patch_ids.max(initial=0)) + 1 if n_ids is None else n_ids
        ones = np.ones(len(self.patch_ids), np.int32)
        return scipy.sparse.csr_matrix((ones, self.patch_ids, self.indptr), shape=(len(self), n_ids))

    def same_as(self, other: SurfaceRecord) -> bool:
        """Equal frames, patches and counts."""
        return self.image_size_px == other.image_size_px and all(
            np.array_equal(getattr(self, k), getattr(other, k))
            for k in ("stamps_ns", "indptr", "patch_ids", "pixel_counts")
        )

    def write(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as f:  # a file object, so numpy does not append ".npz" to a temporary name
            np.savez_compressed(
                f,
                stamps_ns=self.stamps_ns,
                indptr=self.indptr,
                patch_ids=self.patch_ids,
                pixel_counts=self.pixel_counts,
                image_size_px=np.asarray(self.image_size_px, np.int64),
            )

    @classmethod
    def read(cls, path: Path) -> SurfaceRecord:
        path = Path(path)
        if not path.is_file():
            raise SynthesisError(f"no surfaces record {path}: write it with `arcoord dataset surfaces`")
        with np.load(path) as z:
            return cls(
                z["stamps_ns"].astype(np.int64),
                z["indptr"].astype(np.int64),
                z["patch_ids"].astype(np.int64),
                z["pixel_counts"].astype(np.int64),
                tuple(int(v) for v in z["image_size_px"]),
            )


def read_surfaces(device_dir: Path) -> SurfaceRecord:
    """The surfaces record of a device folder (the one holding ``mav0``)."""
    return SurfaceRecord.read(Path(device_dir) / SURFACES_FILE)


class SurfaceObserver:
    """Counts the patches of one room a camera sees, pose after pose, into a ``SurfaceRecord``.

    Renders on ``context`` when given (the image renderer's), so recording along a render costs no
    second OpenGL context.
    """

    def __init__(
        self,
        patches: RoomPatches,
        camera: PinholeCamera,
        context=None,
        width_px: int = ID_WIDTH_PX,
        min_pixel_fraction: float = MIN_PIXEL_FRACTION,
    ):
        self.patches = patches
        self.camera = id_camera(camera, width_px)
        self.min_pixel_fraction = min_pixel_fraction
        self._resampler = DistortionResampler(self.camera)
        triangles, ids = patches.triangles_m()
        self._renderer = IdRenderer(triangles, ids, self._resampler.render_camera, context=context)
        self._frames: list[tuple[np.ndarray, np.ndarray]] = []

    def id_image(self, T_world_cam: np.ndarray) -> np.ndarray:
        """Patch ids (H, W) int64 of the pixels of the (distorted) id camera; 0 where nothing is."""
        ids = self._renderer.render(T_world_cam)
        if self.camera.is_distorted:
            ids = np.rint(self._resampler.apply(ids.astype(np.float32), nearest=True)).astype(np.int64)
        return ids

    def observe(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Add one frame; returns its (patch_ids, pixel_counts) above the pixel share kept."""
        ids = self.id_image(T_world_cam).ravel()
        offset = self.patches.first_id - 1
        local = np.where(ids > 0, ids - offset, 0)
        counts = np.bincount(local, minlength=self.patches.count + 1)[1:]
        keep = np.flatnonzero(counts >= self.min_pixel_fraction * ids.size)
        frame = (keep + self.patches.first_id, counts[keep])
        self._frames.append(frame)
        return frame

    def record(self, stamps_ns: np.ndarray) -> SurfaceRecord:
        """The frames observed so far, stamped ``stamps_ns``."""
        if len(stamps_ns) != len(self._frames):
            raise SynthesisError(f"{len(self._frames)} frames observed but {len(stamps_ns)} stamps given")
        return SurfaceRecord.from_frames(stamps_ns, self._frames, (self.camera.width, self.camera.height))

    def describe(self) -> dict:
        """How the record is made, for ``arcoord.yaml``."""
        return {
            "file": SURFACES_FILE.as_posix(),
            "patch_m": PATCH_M,
            "patch_ids": [int(self.patches.first_id), int(self.patches.first_id + self.patches.count - 1)],
            "id_buffer_px": [self.camera.width, self.camera.height],
            "min_pixel_fraction": self.min_pixel_fraction,
        }

    def release(self) -> None:
        self._renderer.release()

    def __enter__(self) -> SurfaceObserver:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


@dataclass(frozen=True)
class Overlap:
    """Two devices' first pair of frames sharing enough patches."""

    stamp_ns: int  # shared clock: the later stamp of the pair, when both frames have been seen
    index_a: int  # frame of device a
    index_b: int  # frame of device b
    share: float  # |A ∩ B| / |A ∪ B| of the two frames' patch sets


def first_overlap(record_a: SurfaceRecord, record_b: SurfaceRecord, threshold: float = 0.2) -> Overlap | None:
    """The first shared-clock time at which frames seen so far include a pair sharing ``threshold`` of their patches.

    A pair (i, j) counts from max(stamp_a[i], stamp_b[j]); its share is the Jaccard index of the two
    patch sets. Of the pairs completing first, the one of the largest share is returned; None when no
    pair reaches ``threshold``.
    """
    if not 0.0 < threshold <= 1.0:
        raise SynthesisError(f"the overlap threshold is a share in (0, 1], got {threshold}")
    n_ids = int(max(record_a.patch_ids.max(initial=0), record_b.patch_ids.max(initial=0))) + 1
    A, B = record_a.incidence(n_ids), record_b.incidence(n_ids)
    shared = (A @ B.T).tocoo()  # nonzero only for pairs sharing a patch
    rows, cols, inter = shared.row, shared.col, shared.data.astype(float)
    union = np.diff(record_a.indptr)[rows] + np.diff(record_b.indptr)[cols] - inter
    share = inter / union
    ok = share >= threshold - 1e-12
    if not ok.any():
        return None
    rows, cols, share = rows[ok], cols[ok], share[ok]
    stamps_ns = np.maximum(record_a.stamps_ns[rows], record_b.stamps_ns[cols])
    best = np.lexsort((cols, rows, -share, stamps_ns))[0]
    return Overlap(int(stamps_ns[best]), int(rows[best]), int(cols[best]), float(share[best]))


def _device_dirs(path: Path) -> list[Path]:
    if (path / "scene.yaml").is_file():
        doc = yaml.safe_load((path / "scene.yaml").read_text())
        return [path / d["folder"] for d in doc["devices"]]
    if (path / "mav0").is_dir():
        return [path]
    raise SynthesisError(f"{path} is neither a scene (scene.yaml) nor a device folder (mav0/)")


def _device_of(device_dir: Path) -> tuple[SynthConfig, int]:
    """(config, index of the device in it) from a device folder's ``arcoord.yaml``."""
    meta_path = device_dir / "arcoord.yaml"
    if not meta_path.is_file():
        raise SynthesisError(f"{device_dir} holds no arcoord.yaml: it was not rendered by arcoord dataset synth")
    meta = yaml.safe_load(meta_path.read_text())
    config = config_from_dict(meta["config"])
    names = [d.name for d in config.devices]
    name = meta["device"]["name"]
    if name not in names:
        raise SynthesisError(f"{meta_path}: device {name!r} is not among the config's devices {names}")
    return config, names.index(name)


def surfaces_of_device(
    config: SynthConfig,
    world: World,
    layout: Mapping[int, RoomPatches],
    index: int,
    tick: Callable[[], None] | None = None,
) -> SurfaceRecord:
    """The record of device ``index`` of ``config`` in ``world`` (``build_world``), without rendering images."""
    spec = config.devices[index]
    times_s = frame_times_s(spec.seconds, config.fps)
    T_world_cams = world.motions[index].transforms(times_s) @ world.T_body_cams[index]
    with SurfaceObserver(layout[spec.room], config.camera) as observer:
        for T_world_cam in T_world_cams:
            observer.observe(T_world_cam)
            if tick:
                tick()
        return observer.record(frame_stamps_ns(spec, times_s))


def _check_render_matches(
    device_dir: Path, config: SynthConfig, world: World, index: int, record: SurfaceRecord
) -> None:
    """The rebuilt motion must be the rendered one: same frame stamps, same ground-truth path."""
    seq = read_euroc(device_dir)
    if not np.array_equal(seq.frame_stamps_ns, record.stamps_ns):
        raise SynthesisError(f"{device_dir}: the frames of cam0/data.csv are not those its arcoord.yaml describes")
    gt = seq.groundtruth
    t_s = (gt.stamps_ns - device_base_stamp_ns(config.devices[index])) / 1e9
    motion = world.motions[index]
    t_s = np.clip(t_s, motion.t_start_s, motion.t_end_s)
    error_m = np.abs(motion.positions_m(t_s) - gt.positions_m).max()
    if error_m > 1e-6:
        raise SynthesisError(
            f"{device_dir}: its trajectory {config.devices[index].trajectory} no longer gives the rendered ground "
            f"truth (off by {error_m:.3g} m): the rooms cannot be rebuilt as rendered"
        )


def ensure_surfaces(scene_or_device_dir: Path, progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """Write ``surfaces.npz`` for every device of a scene (or one device folder) that lacks it; returns them.

    The rooms are rebuilt from each device's ``arcoord.yaml`` (the config it was rendered from), and
    checked against the render's frame stamps and ground truth. ``progress(done, total)`` per frame.
    """
    path = Path(scene_or_device_dir)
    missing = [d for d in _device_dirs(path) if not (d / SURFACES_FILE).is_file()]
    devices = [(d, *_device_of(d)) for d in missing]
    total = sum(len(frame_times_s(c.devices[i].seconds, c.fps)) for _, c, i in devices)
    done = 0

    def tick():
        nonlocal done
        done += 1
        if progress:
            progress(done, total)

    worlds: dict[str, tuple] = {}  # devices of one scene share their config: build its rooms once
    written = []
    for device_dir, config, index in devices:
        key = yaml.safe_dump(config.to_dict())
        if key not in worlds:
            world = build_world(config)
            worlds[key] = (world, patch_layout(world.rooms))
        world, layout = worlds[key]
        record = surfaces_of_device(config, world, layout, index, tick)
        _check_render_matches(device_dir, config, world, index, record)
        record.write(device_dir / SURFACES_FILE)
        written.append(device_dir / SURFACES_FILE)
        log.debug("wrote %s (%d frames)", device_dir / SURFACES_FILE, len(record))
    return written
