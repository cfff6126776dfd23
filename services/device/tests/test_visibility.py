"""The surfaces record: patches, the id render against a ray caster, rooms, first overlaps, records of old renders."""

from __future__ import annotations

import itertools
import shutil
import time

import cv2
import numpy as np
import pytest
import yaml

from arcoord.cli.__main__ import main as arcoord_main
from arcoord.common.errors import SynthesisError
from arcoord.common.geometry import make_transform
from arcoord.device.synth.camera import PinholeCamera
from arcoord.device.synth.imu import DEFAULT_BASE_STAMP_NS, ImuNoise
from arcoord.device.synth.photometric import Photometry
from arcoord.device.synth.scene import Light, Quad, Scene
from arcoord.device.synth.sequence import DeviceSpec, SynthConfig, build_world, read_scene, synthesize
from arcoord.device.synth.visibility import (
    SURFACES_FILE,
    RoomPatches,
    SurfaceObserver,
    SurfaceRecord,
    ensure_surfaces,
    first_overlap,
    id_camera,
    patch_layout,
    read_surfaces,
    split_room,
)

SMALL_CAMERA = PinholeCamera.from_fov(160, 120, 70.0)
# Camera looking along world +x, level: camera x = -world y, camera y = -world z.
R_WORLD_CAM_FORWARD_X = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def box_room(lo_m=(-4.0, -4.0, 0.0), hi_m=(4.0, 4.0, 6.0)) -> Scene:
    """Floor, ceiling and four walls of an axis-aligned room; quad 2 is the wall x = hi, facing -x."""
    lo, hi = np.asarray(lo_m, float), np.asarray(hi_m, float)
    ex, ey, ez = np.diag(hi - lo)
    quads = [
        Quad(lo, ey, ex, "paint"),  # floor
        Quad(lo + ez, ex, ey, "paint"),  # ceiling
        Quad(lo + ex, ez, ey, "paint"),  # x = hi
        Quad(lo, ez, ex, "paint"),  # y = lo
        Quad(lo + ex + ey, ez, -ex, "paint"),  # y = hi
        Quad(lo + ey, ez, -ey, "paint"),  # x = lo
    ]
    return Scene(quads, [Light(np.array([0.0, 0.0, 5.0]))], lo, hi)


def pixel_rays_cam(camera: PinholeCamera) -> np.ndarray:
    """Camera-frame rays (H*W, 3), z = 1, through every pixel centre of ``camera`` (its distortion undone)."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    uv = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    xy = cv2.undistortPoints(uv, camera.K, np.asarray(camera.distortion, float), criteria=criteria).reshape(-1, 2)
    return np.c_[xy, np.ones(len(xy))]


def ray_cast_ids(scene: Scene, patches: RoomPatches, camera: PinholeCamera, T_world_cam: np.ndarray) -> np.ndarray:
    """Patch ids (H, W) by intersecting each pixel's ray with every quad on the CPU: the reference for the GL render."""
    rays_w = pixel_rays_cam(camera) @ T_world_cam[:3, :3].T
    centre = T_world_cam[:3, 3]
    depth = np.full(len(rays_w), np.inf)
    ids = np.zeros(len(rays_w), np.int64)
    for k, q in enumerate(scene.quads):
        normal = np.cross(q.edge_u_m, q.edge_v_m)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = ((q.origin_m - centre) @ normal) / (rays_w @ normal)  # camera depth: the rays have z = 1
        local = centre + z[:, None] * rays_w - q.origin_m
        s = local @ q.edge_u_m / (q.edge_u_m @ q.edge_u_m)  # the quads are rectangles: edges orthogonal
        t = local @ q.edge_v_m / (q.edge_v_m @ q.edge_v_m)
        hit = (z > 0.05) & (z < depth) & (s >= 0) & (s < 1) & (t >= 0) & (t < 1)
        n_u, n_v = patches.quad_cells[k]
        cell = np.floor(s * n_u).astype(np.int64) + np.floor(t * n_v).astype(np.int64) * n_u
        ids[hit] = patches.quad_first_ids[k] + cell[hit]
        depth[hit] = z[hit]
    return ids.reshape(camera.height, camera.width)


def patch_counts(ids: np.ndarray) -> dict[int, int]:
    found, counts = np.unique(ids[ids > 0], return_counts=True)
    return {int(i): int(c) for i, c in zip(found, counts)}


def kept_patches(ids: np.ndarray, min_fraction: float = 0.002) -> dict[int, int]:
    return {i: c for i, c in patch_counts(ids).items() if c >= min_fraction * ids.size}


def jaccard(a, b) -> float:
    a, b = set(a), set(b)
    return len(a & b) / len(a | b)


def test_patches_cut_each_quad_into_half_metre_cells_numbered_across_rooms():
    room = box_room()
    patches = split_room(room, room=0, first_id=1)
    # 8 x 8 m floor and ceiling: 16 x 16 cells; 6 m high, 8 m wide walls: 12 x 16.
    assert patches.quad_cells.tolist() == [[16, 16], [16, 16]] + [[12, 16]] * 4
    assert patches.count == 2 * 256 + 4 * 192 and patches.ids[0] == 1
    wall = patches.ids_of_quad(2)
    np.testing.assert_allclose(patches.corners_m[wall[0] - 1], [[4, -4, 0], [4, -4, 0.5], [4, -3.5, 0.5], [4, -3.5, 0]])
    layout = patch_layout({3: box_room(), 1: box_room((20, 0, 0), (23, 2, 3))})
    assert layout[1].first_id == 1 and layout[3].first_id == layout[1].count + 1, "ids run in ascending room id"


def test_a_camera_facing_one_wall_sees_that_walls_cells_where_the_geometry_puts_them():
    room = box_room()
    patches = split_room(room)
    # 5 m from the x = 4 wall at mid-height: the view (+-3.5 m by +-2.6 m) lies inside the wall.
    T_world_cam = make_transform(R_WORLD_CAM_FORWARD_X, np.array([-1.0, 0.13, 3.07]))
    with SurfaceObserver(patches, SMALL_CAMERA) as observer:
        ids = observer.id_image(T_world_cam)
        seen, counts = observer.observe(T_world_cam)
    assert observer.camera.width == 160 and observer.camera.height == 120
    assert set(np.unique(ids)) <= set(patches.ids_of_quad(2)), "only the faced wall is seen"
    expected = ray_cast_ids(room, patches, observer.camera, T_world_cam)
    assert np.mean(ids == expected) > 0.995, "pixels differ from the ray cast only on cell edges"
    # The centre pixel sees the wall point straight ahead: (y, z) = (0.13, 3.07), cell (row 6, column 8).
    n_u = patches.quad_cells[2][0]
    assert ids[60, 80] == patches.ids_of_quad(2)[8 * n_u + 6]
    want = kept_patches(expected)
    borderline = {i for i, c in patch_counts(expected).items() if abs(c - 0.002 * expected.size) < 4}
    assert set(seen.tolist()) ^ set(want) <= borderline
    got = dict(zip(seen.tolist(), counts.tolist()))
    assert all(abs(got[i] - want[i]) <= 12 for i in set(got) & set(want))  # at most one pixel row of a cell edge


def test_a_distorted_camera_sees_what_its_distorted_rays_hit():
    room = box_room()
    patches = split_room(room)
    camera = PinholeCamera.from_fov(640, 480, 75.0, distortion=(-0.28, 0.07, 2e-4, -1e-4))
    T_world_cam = make_transform(R_WORLD_CAM_FORWARD_X, np.array([-1.0, 0.13, 3.07]))
    with SurfaceObserver(patches, camera) as observer:
        ids = observer.id_image(T_world_cam)
    assert ids.shape == (120, 160) and observer.camera.is_distorted
    expected = ray_cast_ids(room, patches, observer.camera, T_world_cam)
    assert np.mean(ids == expected) > 0.9
    # Nearest resampling moves a pixel by up to half a render pixel, more than one image pixel where the
    # distortion stretches most: a mismatch shows a patch at most two pixels away.
    padded = np.pad(expected, 2, mode="edge")
    shifts = range(-2, 3)
    neighbours = np.stack([padded[2 + dy : 122 + dy, 2 + dx : 162 + dx] for dy in shifts for dx in shifts])
    assert np.all((neighbours == ids).any(axis=0))


def facing_x_tum(path, position_m, seconds: float = 2.0) -> str:
    """A TUM file of a body with R_world_body = I swaying on a 2 cm arc about ``position_m``, once a second.

    The arc's centre lies ahead along +x, so the levelled camera (``level_camera_rotation``: towards the
    path's centroid) looks along world +x; the sway is symmetric, so on average it looks straight along it.
    """
    t = np.arange(0.0, seconds + 0.005, 0.005)
    angle = 0.3 * np.cos(2 * np.pi * t)
    p = np.asarray(position_m) + 0.02 * np.stack([1 - np.cos(angle), np.sin(angle), 0 * t], axis=1)
    rows = [f"{s:.3f} {x:.6f} {y:.6f} {z:.6f} 0 0 0 1" for s, (x, y, z) in zip(t, p)]
    path.write_text("\n".join(rows) + "\n")
    return str(path)


def test_two_devices_facing_one_wall_overlap_by_the_share_the_geometry_gives(tmp_path):
    devices = (
        DeviceSpec(name="a", trajectory=facing_x_tum(tmp_path / "a.txt", (0.0, 0.0, 1.4)), seconds=1.0),
        DeviceSpec(name="b", trajectory=facing_x_tum(tmp_path / "b.txt", (0.3, 0.6, 1.5)), seconds=1.0, delay_s=0.25),
    )
    config = SynthConfig(devices=devices, fps=4.0, camera=SMALL_CAMERA, photometry=Photometry.ideal())
    synthesize(config, tmp_path / "scene")
    a, b = read_surfaces(tmp_path / "scene" / "a"), read_surfaces(tmp_path / "scene" / "b")
    assert len(a) == len(b) == 4
    # The same world as the render: ray-cast both first views in it.
    world = build_world(config)
    layout = patch_layout(world.rooms)
    views = []
    for i in range(2):
        T_world_cam = world.motions[i].transforms(np.array([0.05]))[0] @ world.T_body_cams[i]
        assert T_world_cam[:3, 2] @ [1.0, 0.0, 0.0] > 0.999, "the camera faces the +x wall"
        views.append(kept_patches(ray_cast_ids(world.rooms[0], layout[0], id_camera(SMALL_CAMERA), T_world_cam)))
    expected_share = jaccard(views[0], views[1])
    assert 0.3 < expected_share < 0.9, "the two views overlap partly"
    assert jaccard(a.frame(0)[0], b.frame(0)[0]) == pytest.approx(expected_share, abs=0.03)
    overlap = first_overlap(a, b)
    # Both nearly at rest: the first pair is the two first frames, complete when b's first frame is taken.
    assert (overlap.index_a, overlap.index_b) == (0, 0)
    assert overlap.stamp_ns == b.stamps_ns[0] == DEFAULT_BASE_STAMP_NS + 300_000_000
    assert overlap.share == pytest.approx(jaccard(a.frame(0)[0], b.frame(0)[0]))
    assert first_overlap(a, b, threshold=min(1.0, expected_share + 0.1)) is None


@pytest.fixture(scope="module")
def two_room_scene(tmp_path_factory):
    """A rendered scene of three short walks: a and b in room 0, c in room 1 placed 12 m along x."""
    devices = (
        DeviceSpec(name="a", trajectory="walk", seconds=3.0, seed=1),
        DeviceSpec(name="b", trajectory="walk", seconds=3.0, seed=2, delay_s=0.5),
        DeviceSpec(name="c", trajectory="walk", seconds=3.0, seed=3, delay_s=1.0, room=1, offset_m=(12.0, 0.0, 0.0)),
    )
    config = SynthConfig(
        devices=devices, fps=3.0, camera=PinholeCamera.from_fov(80, 60, 70.0), photometry=Photometry.ideal(),
        imu_noise=ImuNoise.none(),
    )  # fmt: skip
    root = tmp_path_factory.mktemp("two-rooms") / "scene"
    synthesize(config, root)
    return root


def test_devices_in_different_rooms_never_share_a_patch_id(two_room_scene):
    scene = read_scene(two_room_scene)
    assert [d["room"] for d in scene["devices"]] == [0, 0, 1]
    assert [r["devices"] for r in scene["rooms"]] == [["a", "b"], ["c"]]
    lo_0, hi_0 = np.asarray(scene["rooms"][0]["bounds_m"])
    lo_1, _ = np.asarray(scene["rooms"][1]["bounds_m"])
    assert lo_1[0] > hi_0[0], "room 1 lies beyond room 0 along x"
    records = {name: read_surfaces(two_room_scene / name) for name in "abc"}
    ranges = {}
    for name in "abc":
        meta = yaml.safe_load((two_room_scene / name / "arcoord.yaml").read_text())
        ranges[name] = meta["surfaces"]["patch_ids"]
        ids = records[name].patch_ids
        assert ranges[name][0] <= ids.min() and ids.max() <= ranges[name][1]
        rows = (two_room_scene / name / "mav0" / "cam0" / "data.csv").read_text().splitlines()[1:]
        np.testing.assert_array_equal(records[name].stamps_ns, [int(r.split(",")[0]) for r in rows])
    assert ranges["a"] == ranges["b"] and ranges["c"][0] == ranges["a"][1] + 1
    assert not set(records["c"].patch_ids) & (set(records["a"].patch_ids) | set(records["b"].patch_ids))
    assert first_overlap(records["a"], records["c"]) is None and first_overlap(records["b"], records["c"]) is None
    assert first_overlap(records["a"], records["b"]) is not None


def test_ensure_surfaces_on_an_existing_render_reproduces_the_rendered_record(two_room_scene, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(two_room_scene, scene)
    rendered = {name: read_surfaces(scene / name) for name in "abc"}
    for name in "bc":
        (scene / name / SURFACES_FILE).unlink()
    calls = []
    written = ensure_surfaces(scene, progress=lambda done, total: calls.append((done, total)))
    assert written == [scene / "b" / SURFACES_FILE, scene / "c" / SURFACES_FILE]
    assert calls[-1] == (2 * len(rendered["b"]), 2 * len(rendered["b"]))
    assert all(read_surfaces(scene / name).same_as(rendered[name]) for name in "abc")
    assert ensure_surfaces(scene) == [], "records present are kept"
    # One device folder on its own: its room is rebuilt with its scene's other devices from its arcoord.yaml.
    (scene / "a" / SURFACES_FILE).unlink()
    assert ensure_surfaces(scene / "a") == [scene / "a" / SURFACES_FILE]
    assert read_surfaces(scene / "a").same_as(rendered["a"])


def test_ensure_surfaces_refuses_a_render_its_config_no_longer_describes(two_room_scene, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(two_room_scene, scene)
    meta_path = scene / "c" / "arcoord.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    meta["config"]["devices"][2]["offset_m"] = [12.5, 0.0, 0.0]
    meta_path.write_text(yaml.safe_dump(meta, sort_keys=False))
    (scene / "c" / SURFACES_FILE).unlink()
    with pytest.raises(SynthesisError, match="no longer gives the rendered ground truth"):
        ensure_surfaces(scene / "c")
    with pytest.raises(SynthesisError, match="neither a scene"):
        ensure_surfaces(tmp_path)


def test_cli_surfaces_writes_the_missing_records(two_room_scene, tmp_path, capsys):
    scene = tmp_path / "scene"
    shutil.copytree(two_room_scene, scene)
    for name in "abc":
        (scene / name / SURFACES_FILE).unlink()
    assert arcoord_main(["dataset", "surfaces", str(scene)]) == 0
    assert "wrote 3 surfaces record(s)" in capsys.readouterr().out
    assert all((scene / name / SURFACES_FILE).is_file() for name in "abc")
    assert arcoord_main(["dataset", "surfaces", str(scene)]) == 0
    assert "already has its surfaces record" in capsys.readouterr().out
    assert arcoord_main(["dataset", "surfaces", str(tmp_path / "nothing")]) == 1


def record(stamps_ns, frames) -> SurfaceRecord:
    return SurfaceRecord.from_frames(stamps_ns, [(np.array(f, np.int64), np.full(len(f), 50)) for f in frames])


def test_first_overlap_is_the_first_shared_clock_time_a_pair_shares_enough():
    a = record([0, 10, 20, 30], [[1, 2, 3], [4, 5], [6], []])
    b = record([5, 15, 25], [[9], [4, 5, 6], [1, 2, 3]])
    # Pairs sharing patches: a1-b1 2/3 from t = 15, a2-b1 1/3 from t = 20, a0-b2 1 from t = 25.
    got = first_overlap(a, b)
    assert (got.stamp_ns, got.index_a, got.index_b) == (15, 1, 1) and got.share == pytest.approx(2 / 3)
    assert first_overlap(a, b, threshold=2 / 3).index_a == 1
    assert (first_overlap(a, b, threshold=0.7).stamp_ns, first_overlap(a, b, threshold=0.7).index_a) == (25, 0)
    swapped = first_overlap(b, a)
    assert (swapped.stamp_ns, swapped.index_a, swapped.index_b) == (15, 1, 1)
    assert first_overlap(a, record([0, 1], [[7, 8], [9]])) is None
    assert first_overlap(a, record([0, 1], [[], []])) is None
    # Two pairs completing at once: the one sharing more is returned.
    c = record([0, 40], [[1, 2, 3, 4], [4, 5]])
    d = record([40], [[1, 2, 3, 4, 5]])
    tie = first_overlap(c, d)
    assert (tie.stamp_ns, tie.index_a, tie.share) == (40, 0, pytest.approx(0.8))
    with pytest.raises(SynthesisError, match="threshold"):
        first_overlap(a, b, threshold=0.0)


def test_first_overlap_agrees_with_sets_and_takes_well_under_a_second_on_900_frames():
    rng = np.random.default_rng(0)

    def random_record(n_frames, offset_ns):
        # A walk over 1000 patches: each frame sees a window of ~50 neighbouring ids, drifting.
        centres = np.cumsum(rng.integers(-3, 4, n_frames)) % 950
        frames = [np.unique(c + rng.integers(0, 60, 50)) for c in centres]
        return record(offset_ns + 33_333_333 * np.arange(n_frames), frames)

    a, b = random_record(60, 0), random_record(70, 500_000_000)
    brute = [
        (max(a.stamps_ns[i], b.stamps_ns[j]), -jaccard(a.frame(i)[0], b.frame(j)[0]), i, j)
        for i, j in itertools.product(range(len(a)), range(len(b)))
        if jaccard(a.frame(i)[0], b.frame(j)[0]) >= 0.4
    ]
    want = min(brute)
    got = first_overlap(a, b, threshold=0.4)
    assert (got.stamp_ns, -got.share, got.index_a, got.index_b) == pytest.approx(want)
    big_a, big_b = random_record(900, 0), random_record(900, 2_000_000_000)
    t0 = time.perf_counter()
    first_overlap(big_a, big_b)
    assert time.perf_counter() - t0 < 1.0


def test_record_round_trips_through_its_file(tmp_path):
    a = SurfaceRecord.from_frames([3, 7], [(np.array([2, 5]), np.array([40, 99])), (np.array([], int), np.array([]))])
    a.write(tmp_path / "d" / SURFACES_FILE)
    b = read_surfaces(tmp_path / "d")
    assert b.same_as(a) and len(b) == 2 and b.frame(1)[0].size == 0
    assert b.incidence().shape == (2, 6)
    with pytest.raises(SynthesisError, match="arcoord dataset surfaces"):
        read_surfaces(tmp_path)


def test_rooms_whose_bounds_meet_are_refused_and_rooms_apart_are_built():
    def config(offset_x_m):
        return SynthConfig(
            devices=(
                DeviceSpec(name="a", trajectory="walk", seconds=3.0, seed=1),
                DeviceSpec(name="b", trajectory="walk", seconds=3.0, seed=2, room=1, offset_m=(offset_x_m, 0.0, 0.0)),
            )
        )

    with pytest.raises(SynthesisError, match=r"rooms 0 and 1 intersect.*move room 1's devices \['b'\].*offset_m"):
        build_world(config(3.0))
    world = build_world(config(12.0))
    assert sorted(world.rooms) == [0, 1]
    assert world.rooms[1].bounds_min_m[0] > world.rooms[0].bounds_max_m[0]
    with pytest.raises(SynthesisError, match="room ids must be >= 0"):
        build_world(SynthConfig(devices=(DeviceSpec(room=-1),)))


def test_shared_textures_paper_both_rooms_alike_around_other_geometry():
    def rooms(shared: bool):
        devices = (
            DeviceSpec(name="a", trajectory="walk", seconds=3.0, seed=1),
            DeviceSpec(name="b", trajectory="walk", seconds=3.0, seed=2, room=1, offset_m=(12.0, 0, 0), yaw_deg=45.0),
        )
        return build_world(SynthConfig(devices=devices, scene_seed=4, shared_textures=shared)).rooms

    same = rooms(True)
    assert [q.texture for q in same[0].quads] == [q.texture for q in same[1].quads]
    size_0, size_1 = (r.bounds_max_m - r.bounds_min_m for r in (same[0], same[1]))
    assert np.abs(size_0 - size_1).max() > 0.15, "the room around the turned walk has other proportions"
    boxes_0 = np.array([np.r_[lo, hi] for lo, hi in same[0].boxes]) - np.r_[same[0].bounds_min_m, same[0].bounds_min_m]
    boxes_1 = np.array([np.r_[lo, hi] for lo, hi in same[1].boxes]) - np.r_[same[1].bounds_min_m, same[1].bounds_min_m]
    assert boxes_0.shape != boxes_1.shape or np.abs(boxes_0 - boxes_1).max() > 0.1, "the furniture differs"
    apart = rooms(False)
    assert [q.texture for q in apart[0].quads] != [q.texture for q in apart[1].quads]
