"""A room-scale textured world built around a camera path: floor, walls, ceiling, furniture, posters.

The scene is a list of textured rectangles (``Quad``). Every texture is a real photograph
bundled with scikit-image whose licence allows it (CC0 or public domain, listed in
``TEXTURE_LICENCES``) or a plain paint patch (low texture on purpose). The room is sized
from the path (the path is never shrunk into a room): walls stand ``wall_margin_m`` beyond the
path's extent, and a furniture box is only placed where no camera position comes within
``clearance_m`` of it, so no camera can pass through a surface.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from arcoord.common.errors import SynthesisError

# Licences of the scikit-image photographs used as textures (from skimage.data's docstrings).
TEXTURE_LICENCES = {
    "brick": "CC0 (cc0textures Bricks25)",
    "grass": "CC0 (cc0textures Grass)",
    "gravel": "CC0 (cc0textures Gravel04)",
    "astronaut": "public domain (NASA)",
    "camera": "CC0 (Lav Varshney)",
    "coins": "no known copyright restrictions (Brooklyn Museum)",
    "hubble_deep_field": "public domain (NASA)",
    "rocket": "public domain (SpaceX)",
    "coffee": "CC0 (Rachel Michetti)",
    "chelsea": "CC0 (Stefan van der Walt)",
    "text": "public domain",
}
TILE_TEXTURES = ("brick", "grass", "gravel")
PHOTO_TEXTURES = ("astronaut", "camera", "coins", "hubble_deep_field", "rocket", "coffee", "chelsea", "text")
PAINT = "paint"  # a plain, nearly textureless patch
CONCRETE = "concrete"  # smooth, low-contrast mottling: gradients for direct methods, few corners
SCENE_STYLES = ("textured", "plain")

# The largest room extent accepted, metres: beyond it a render would mostly see blurred far walls.
MAX_ROOM_EXTENT_M = 80.0


@dataclass(frozen=True)
class Quad:
    """A textured rectangle: corner ``origin_m``, edges ``edge_u_m`` and ``edge_v_m`` (world frame).

    Texture coordinates run 0..``repeats_u`` along ``edge_u_m`` and 0..``repeats_v`` along
    ``edge_v_m``; ``albedo`` scales the texture's grey level.
    """

    origin_m: np.ndarray
    edge_u_m: np.ndarray
    edge_v_m: np.ndarray
    texture: str
    repeats_u: float = 1.0
    repeats_v: float = 1.0
    albedo: float = 1.0

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.edge_u_m, self.edge_v_m)
        return n / np.linalg.norm(n)

    @property
    def corners_m(self) -> np.ndarray:
        o, u, v = self.origin_m, self.edge_u_m, self.edge_v_m
        return np.array([o, o + u, o + u + v, o + v])


@dataclass(frozen=True)
class Light:
    """A point light in the world; ``intensity`` is relative (1 = nominal)."""

    position_m: np.ndarray
    intensity: float = 1.0
    range_m: float = 4.0


@dataclass
class Scene:
    """Everything the renderer draws: quads, lights and the room's bounds."""

    quads: list[Quad]
    lights: list[Light]
    bounds_min_m: np.ndarray
    bounds_max_m: np.ndarray
    boxes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (min corner, max corner)
    ambient: float = 0.35

    def distance_to_surfaces_m(self, points_m: np.ndarray) -> np.ndarray:
        """Distance from each point to the nearest surface (walls, floor, ceiling, box faces)."""
        p = np.atleast_2d(points_m)
        to_walls = np.minimum(p - self.bounds_min_m, self.bounds_max_m - p).min(axis=1)
        d = to_walls
        for lo, hi in self.boxes:
            outside = np.maximum(np.maximum(lo - p, p - hi), 0.0)
            d = np.minimum(d, np.linalg.norm(outside, axis=1))
        return d


@functools.lru_cache(maxsize=None)
def load_texture(name: str) -> np.ndarray:
    """Grey texture in [0, 1] (float32, H x W) by name, contrast-normalised."""
    if name == PAINT:
        yy, xx = np.mgrid[0:64, 0:64] / 63.0
        tex = 0.72 + 0.03 * xx - 0.02 * yy  # a faint gradient: low texture, not perfectly flat
        return tex.astype(np.float32)
    if name == CONCRETE:
        return _concrete()
    import skimage.data

    if name not in TEXTURE_LICENCES:
        raise SynthesisError(f"unknown texture {name!r}; known: {', '.join(sorted(TEXTURE_LICENCES))}")
    img = np.asarray(getattr(skimage.data, name)(), dtype=np.float32)
    if img.ndim == 3:
        img = img[..., :3] @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    img /= 255.0
    lo, hi = np.percentile(img, [1, 99])
    img = np.clip((img - lo) / max(hi - lo, 1e-3), 0.0, 1.0)
    return (0.12 + 0.76 * img).astype(np.float32)


def _concrete(size: int = 256, seed: int = 7) -> np.ndarray:
    """Polished-concrete mottling: low-pass noise (features of 1/8 of the tile and up), +-8 % grey.

    Smooth on purpose: a corner detector finds little in it, an intensity gradient is everywhere.
    """
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(size)
    radius = np.hypot(f[:, None], f[None, :])
    spectrum = np.fft.fft2(rng.standard_normal((size, size)))
    # Two octaves of low-pass noise, periodic so the tiles meet without a seam.
    smooth = np.fft.ifft2(spectrum * (np.exp(-((radius * 24.0) ** 2)) + 0.5 * np.exp(-((radius * 10.0) ** 2)))).real
    smooth /= max(float(np.abs(smooth).max()), 1e-9)
    return (0.62 + 0.08 * smooth).astype(np.float32)


def _rect(origin, u, v, texture, tile_m=None, albedo=1.0) -> Quad:
    """A quad with texture repeats from a tile size (tiled textures) or one copy (photos, paint)."""
    u, v = np.asarray(u, float), np.asarray(v, float)
    if tile_m:
        ru, rv = np.linalg.norm(u) / tile_m, np.linalg.norm(v) / tile_m
    else:
        ru = rv = 1.0
    return Quad(np.asarray(origin, float), u, v, texture, ru, rv, albedo)


def box_quads(lo, hi, textures: list[str], tile_m: float | None = None, albedo: float = 1.0) -> list[Quad]:
    """The five visible faces of an axis-aligned box resting on the floor (no bottom face)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    dx, dy, dz = hi - lo
    ex, ey, ez = np.array([dx, 0, 0]), np.array([0, dy, 0]), np.array([0, 0, dz])
    faces = [
        (lo, ex, ez),  # y = lo face
        (lo + ex, ey, ez),  # x = hi face
        (lo + ex + ey, -ex, ez),  # y = hi face
        (lo + ey, -ey, ez),  # x = lo face
        (lo + ez, ex, ey),  # top
    ]
    return [_rect(o, u, v, textures[i % len(textures)], tile_m, albedo) for i, (o, u, v) in enumerate(faces)]


def build_room(
    positions_m: np.ndarray,
    seed: int = 0,
    wall_margin_m: float = 1.6,
    clearance_m: float = 0.45,
    n_boxes: int = 8,
    n_posters: int = 10,
    low_texture_walls: int = 1,
    style: str = "textured",
) -> Scene:
    """A room around the camera positions (N, 3): walls beyond the path, furniture kept clear of it.

    ``low_texture_walls`` of the four walls are plain paint (with a poster or two), so some views
    hold few features; the floor is gravel with a grass rug, the ceiling plain. ``style="plain"``
    is the low-texture room: every wall painted (a rare photo panel), a concrete floor, painted
    furniture and two posters, so corners are few and edges and shading carry the views.
    """
    if style not in SCENE_STYLES:
        raise SynthesisError(f"unknown scene style {style!r}; known: {', '.join(SCENE_STYLES)}")
    plain_room = style == "plain"
    if plain_room:
        low_texture_walls, n_posters = 4, min(n_posters, 2)
    p = np.asarray(positions_m, float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2 or not np.all(np.isfinite(p)):
        raise SynthesisError("build_room needs at least two finite camera positions (N, 3)")
    rng = np.random.default_rng(seed)
    lo_xy = p[:, :2].min(axis=0) - wall_margin_m
    hi_xy = p[:, :2].max(axis=0) + wall_margin_m
    floor_z = min(0.0, p[:, 2].min() - 0.5)
    ceiling_z = max(p[:, 2].max() + 0.8, floor_z + 2.7)
    lo = np.array([lo_xy[0], lo_xy[1], floor_z])
    hi = np.array([hi_xy[0], hi_xy[1], ceiling_z])
    size = hi - lo
    if np.any(size > MAX_ROOM_EXTENT_M):
        raise SynthesisError(
            f"the path spans {size[0]:.1f} x {size[1]:.1f} x {size[2]:.1f} m: a room around it would exceed "
            f"{MAX_ROOM_EXTENT_M:.0f} m; cut a shorter window of the trajectory"
        )
    dx, dy, dz = size
    ex, ey, ez = np.array([dx, 0, 0]), np.array([0, dy, 0]), np.array([0, 0, dz])
    quads: list[Quad] = [
        _rect(lo, ey, ex, CONCRETE if plain_room else "gravel", tile_m=1.6, albedo=0.9),  # floor, normal +z
        _rect(lo + ez, ex, ey, PAINT, albedo=1.0),  # ceiling, normal -z
    ]
    # Walls with inward normals; which ones are plain paint is drawn at random.
    walls = [
        (lo, ez, ex),  # y = lo
        (lo + ex, ez, ey),  # x = hi
        (lo + ex + ey, ez, -ex),  # y = hi
        (lo + ey, ez, -ey),  # x = lo
    ]
    plain = set(rng.choice(4, size=min(low_texture_walls, 4), replace=False).tolist())
    for i, (o, up, along) in enumerate(walls):
        quads += _wall_panels(o, up, along, rng, low_texture=i in plain, plain_room=plain_room)
    if not plain_room:  # a grass rug on the floor, slightly above it
        rug_size = np.minimum(size[:2] * 0.4, 3.0)
        rug_lo = lo[:2] + rng.uniform(0.1, 0.9, 2) * (size[:2] - rug_size)
        rug = _rect([rug_lo[0], rug_lo[1], floor_z + 0.005], [0, rug_size[1], 0], [rug_size[0], 0, 0], "grass", 0.8)
        quads.append(rug)
    quads += _posters(walls, plain, rng, n_posters, floor_z)
    boxes = _place_boxes(p, lo, hi, rng, n_boxes, clearance_m)
    for b_lo, b_hi in boxes:
        if plain_room:
            tex = [PAINT, CONCRETE]
        else:
            tex = [str(rng.choice(PHOTO_TEXTURES)) for _ in range(2)] + [
                PAINT if rng.random() < 0.3 else str(rng.choice(PHOTO_TEXTURES))
            ]
        quads += box_quads(b_lo, b_hi, tex, albedo=float(rng.uniform(0.7, 1.0)))
    lights = [
        Light(np.array([lo[0] + fx * dx, lo[1] + fy * dy, ceiling_z - 0.2]), 1.0, range_m=max(dx, dy) * 0.6)
        for fx, fy in ((0.3, 0.3), (0.7, 0.7), (0.3, 0.7), (0.7, 0.3))
    ]
    scene = Scene(quads, lights, lo, hi, boxes)
    nearest = scene.distance_to_surfaces_m(p).min()
    if nearest < clearance_m * 0.5:
        raise SynthesisError(f"a camera position comes {nearest:.2f} m from a surface; the room cannot be built")
    return scene


# Texture of a wall panel: mostly photographs (distinctive, mid-frequency structure), some brick
# and gravel (repetitive), some plain paint (low texture). A low-texture wall is mostly paint.
_PANEL_CHOICES = ("photo", "brick", "gravel", "paint")
_PANEL_WEIGHTS = (0.55, 0.2, 0.1, 0.15)
_LOW_TEXTURE_PANEL_WEIGHTS = (0.15, 0.05, 0.0, 0.8)
_PLAIN_ROOM_PANEL_WEIGHTS = (0.05, 0.0, 0.0, 0.95)


def _wall_panels(o, up, along, rng, low_texture: bool, plain_room: bool = False) -> list[Quad]:
    """A wall as full-height vertical panels 0.8-1.8 m wide, each with its own texture."""
    length = float(np.linalg.norm(along))
    a = along / length
    height = float(np.linalg.norm(up))
    quads: list[Quad] = []
    s = 0.0
    weights = _PLAIN_ROOM_PANEL_WEIGHTS if plain_room else _LOW_TEXTURE_PANEL_WEIGHTS if low_texture else _PANEL_WEIGHTS
    while s < length - 1e-6:
        w = min(float(rng.uniform(0.8, 1.8)), length - s)
        if length - s - w < 0.4:  # no sliver at the end
            w = length - s
        kind = str(rng.choice(_PANEL_CHOICES, p=weights))
        origin = o + a * s
        if kind == "photo":
            # The photo upright across the panel, tiled upward; run against ``along`` so it is not mirrored.
            name = str(rng.choice(PHOTO_TEXTURES))
            img = load_texture(name)
            repeats_v = height / (w * img.shape[0] / img.shape[1])
            quads.append(Quad(origin + a * w, -a * w, up, name, 1.0, repeats_v, float(rng.uniform(0.8, 1.0))))
        elif kind == "paint" and plain_room:  # plastered: the concrete mottling, no corners
            tile_m = float(rng.uniform(0.9, 1.4))
            quads.append(_rect(origin, up, a * w, CONCRETE, tile_m=tile_m, albedo=float(rng.uniform(0.8, 1.0))))
        elif kind == "paint":
            quads.append(_rect(origin, up, a * w, PAINT, albedo=float(rng.uniform(0.85, 1.0))))
        else:
            # scikit-image's brick photo has its courses vertical: texture u runs up the wall, so they lie flat.
            quads.append(_rect(origin, up, a * w, kind, tile_m=float(rng.uniform(0.9, 1.6)), albedo=1.0))
        s += w
    return quads


def _posters(walls, plain, rng, n_posters, floor_z) -> list[Quad]:
    """Photographs hung on the walls, 1 cm in front of them; at least one on each plain wall."""
    quads = []
    order = sorted(plain) + list(rng.permutation(4))
    for k in range(n_posters):
        o, up, along = walls[order[k % len(order)]]
        length = np.linalg.norm(along)
        w = float(rng.uniform(0.6, 1.4))
        h = w * float(rng.uniform(0.6, 0.9))
        if length < w + 0.2:
            continue
        s = float(rng.uniform(0.1, length - w - 0.1))
        z = float(rng.uniform(0.8, 1.6))
        a, u_hat = along / length, up / np.linalg.norm(up)
        inward = np.cross(up, along)  # walls are built with (up, along) spanning an inward normal
        inward /= np.linalg.norm(inward)
        # Seen from inside the room ``along`` points to the viewer's left: run the picture against it.
        origin = o + a * (s + w) + inward * (0.01 + 0.001 * k)
        origin[2] = floor_z + z
        quads.append(Quad(origin, -a * w, u_hat * h, str(rng.choice(PHOTO_TEXTURES)), 1.0, 1.0, 1.0))
    return quads


def _place_boxes(p, lo, hi, rng, n_boxes, clearance_m) -> list[tuple[np.ndarray, np.ndarray]]:
    """Furniture-sized boxes at random free places: none within ``clearance_m`` of any camera position."""
    boxes: list[tuple[np.ndarray, np.ndarray]] = []
    tries = 0
    while len(boxes) < n_boxes and tries < 400:
        tries += 1
        sx, sy = rng.uniform(0.4, 1.2, 2)
        sz = rng.uniform(0.4, 1.8)
        cx = rng.uniform(lo[0] + sx / 2 + 0.05, hi[0] - sx / 2 - 0.05)
        cy = rng.uniform(lo[1] + sy / 2 + 0.05, hi[1] - sy / 2 - 0.05)
        b_lo = np.array([cx - sx / 2, cy - sy / 2, lo[2]])
        b_hi = np.array([cx + sx / 2, cy + sy / 2, lo[2] + sz])
        outside = np.maximum(np.maximum(b_lo - p, p - b_hi), 0.0)
        if np.linalg.norm(outside, axis=1).min() < clearance_m:
            continue
        if any(np.all(b_lo < o_hi + 0.1) and np.all(o_lo - 0.1 < b_hi) for o_lo, o_hi in boxes):
            continue
        boxes.append((b_lo, b_hi))
    return boxes
