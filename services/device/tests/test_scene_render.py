"""The room builder and the OpenGL renderer: geometry, depth, projection, distortion."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.errors import SynthesisError
from arcoord.common.geometry import invert_transform, make_transform
from arcoord.device.synth.camera import DistortionResampler, PinholeCamera
from arcoord.device.synth.render import Renderer
from arcoord.device.synth.scene import PAINT, TEXTURE_LICENCES, Light, Quad, Scene, build_room

# Camera looking along world +x, level: camera x = -world y, camera y = -world z.
R_WORLD_CAM_FORWARD_X = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def wall_scene(distance_m: float = 3.0, with_panel: bool = False) -> Scene:
    """A large brick wall facing the origin at x = distance_m, optionally a photo panel 1 m nearer."""
    quads = [
        Quad(np.array([distance_m, -5.0, -4.0]), np.array([0.0, 10.0, 0.0]), np.array([0.0, 0.0, 8.0]), "brick", 8, 6)
    ]
    if with_panel:
        quads.append(
            Quad(
                np.array([distance_m - 1.0, -0.4, -0.3]), np.array([0.0, 0.8, 0.0]), np.array([0.0, 0.0, 0.6]), "coffee"
            )
        )
    return Scene(quads, [Light(np.array([0.0, 0.0, 2.0]))], np.array([-10.0, -10, -10]), np.array([10.0, 10, 10]))


@pytest.fixture
def walk_positions() -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, 200)
    return np.stack([2.0 * np.cos(t), 1.5 * np.sin(t), 1.4 + 0.1 * np.sin(3 * t)], axis=1)


def test_room_encloses_path_with_clearance(walk_positions):
    scene = build_room(walk_positions, seed=3, clearance_m=0.45)
    assert np.all(walk_positions > scene.bounds_min_m) and np.all(walk_positions < scene.bounds_max_m)
    assert scene.distance_to_surfaces_m(walk_positions).min() >= 0.45
    assert len(scene.boxes) >= 4, "furniture should fit around a 4 x 3 m loop"
    for lo, hi in scene.boxes:
        outside_m = np.maximum(np.maximum(lo - walk_positions, walk_positions - hi), 0.0)
        assert np.linalg.norm(outside_m, axis=1).min() >= 0.45


def test_room_uses_only_licensed_textures_and_has_low_texture(walk_positions):
    scene = build_room(walk_positions, seed=1, low_texture_walls=1)
    names = {q.texture for q in scene.quads}
    assert names <= set(TEXTURE_LICENCES) | {PAINT}
    assert PAINT in names and "brick" in names


def test_room_is_grown_around_a_large_path_and_refuses_a_huge_one():
    path = np.array([[0.0, 0.0, 1.0], [30.0, 12.0, 3.0]])
    scene = build_room(path)
    assert scene.bounds_max_m[0] - scene.bounds_min_m[0] > 30.0
    with pytest.raises(SynthesisError, match="exceed"):
        build_room(np.array([[0.0, 0.0, 1.0], [200.0, 0.0, 1.0]]))


def test_depth_of_a_fronto_parallel_wall_is_exact():
    cam = PinholeCamera.from_fov(160, 120, 70.0)
    with Renderer(wall_scene(3.0), cam) as r:
        radiance, depth = r.render(make_transform(R_WORLD_CAM_FORWARD_X, np.zeros(3)), want_depth=True)
    assert depth.shape == (120, 160)
    np.testing.assert_allclose(depth, 3.0, rtol=1e-5)
    assert radiance.std() > 0.02, "the brick texture must be visible"


def test_rendered_panel_lands_where_the_pinhole_model_projects_it():
    cam = PinholeCamera.from_fov(320, 240, 70.0)
    T_world_cam = make_transform(R_WORLD_CAM_FORWARD_X, np.array([0.0, 0.1, -0.05]))
    scene = wall_scene(3.0, with_panel=True)
    with Renderer(scene, cam) as r:
        _, depth = r.render(T_world_cam, want_depth=True)
    panel = depth < 2.5
    rows, cols = np.nonzero(panel)
    corners_world = scene.quads[1].corners_m
    corners_cam = (invert_transform(T_world_cam) @ np.c_[corners_world, np.ones(4)].T).T[:, :3]
    uv = cam.project(corners_cam)
    # Pixels whose centres fall inside the projected rectangle are covered: compare the extents.
    assert abs(cols.min() - np.ceil(uv[:, 0].min())) <= 1 and abs(cols.max() - np.floor(uv[:, 0].max())) <= 1
    assert abs(rows.min() - np.ceil(uv[:, 1].min())) <= 1 and abs(rows.max() - np.floor(uv[:, 1].max())) <= 1
    np.testing.assert_allclose(depth[panel], 2.0, rtol=1e-4)


def test_distortion_resampler_maps_each_pixel_to_the_ray_it_sees():
    cam = PinholeCamera.from_fov(320, 240, 75.0, distortion=(-0.28, 0.07, 2e-4, -1e-4))
    res = DistortionResampler(cam)
    rc = res.render_camera
    assert rc.width > cam.width and rc.height > cam.height, "barrel distortion needs a wider render"
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1.0, 1.0, (200, 2)), np.ones(200)] * rng.uniform(1, 4, (200, 1))
    uv_d = cam.project(pts)
    inside = (uv_d[:, 0] > 2) & (uv_d[:, 0] < cam.width - 3) & (uv_d[:, 1] > 2) & (uv_d[:, 1] < cam.height - 3)
    uv_d, pts = uv_d[inside], pts[inside]
    # A render whose value is the pinhole column coordinate: after resampling, each distorted pixel
    # holds the pinhole column of its ray.
    cols = np.tile(np.arange(rc.width, dtype=np.float32), (rc.height, 1))
    rows = np.tile(np.arange(rc.height, dtype=np.float32)[:, None], (1, rc.width))
    out_c, out_r = res.apply(cols), res.apply(rows)
    ij = np.rint(uv_d).astype(int)
    expected = rc.project(pts)
    # Sampled at the rounded pixel: the remaining error is the sub-pixel rounding times the local scale.
    got = np.c_[out_c[ij[:, 1], ij[:, 0]], out_r[ij[:, 1], ij[:, 0]]]
    assert np.median(np.linalg.norm(got - expected, axis=1)) < 0.8


def test_plain_room_is_low_texture_everywhere(walk_positions):
    """The low-texture style: painted or plastered walls, a concrete floor, plain furniture, two posters."""
    from arcoord.device.synth.scene import CONCRETE, PHOTO_TEXTURES, load_texture

    scene = build_room(walk_positions, seed=1, style="plain")
    names = [q.texture for q in scene.quads]
    assert set(names) <= set(TEXTURE_LICENCES) | {PAINT, CONCRETE}
    assert not {"gravel", "grass", "brick"} & set(names)
    photos = sum(1 for n in names if n in PHOTO_TEXTURES)
    assert 2 <= photos <= 4 and photos < 0.1 * len(names)  # the two posters and a rare photo panel
    concrete = load_texture(CONCRETE)
    assert concrete.std() < 0.05 and np.abs(np.diff(concrete, axis=1)).mean() < 0.01  # smooth, low contrast
    assert np.allclose(concrete[:, 0], concrete[:, -1], atol=0.01)  # tiles meet without a seam
    with pytest.raises(SynthesisError, match="scene style"):
        build_room(walk_positions, style="marble")
