"""Rasterises a ``Scene`` with OpenGL (moderngl on a headless EGL context, Mesa's llvmpipe on CPU).

Textures are mipmapped with anisotropic filtering, so fine texture does not alias into
false corners; multisampling (off by default: it costs 2-3x on llvmpipe, and the
camera's lens blur already softens edges) smooths geometric edges. A render returns scene radiance
(texture x albedo x lighting, linear, about 0..1.5) and, on request, metric depth along the
camera's z axis. Photometry (exposure, noise, blur integration) is not done here.

``IdRenderer`` draws flat ids instead (no texture, lighting or filtering), on its own context or on
a ``Renderer``'s, for what a camera sees rather than how it looks.
"""

from __future__ import annotations

import logging

import numpy as np

from arcoord.common.errors import SynthesisError

from .camera import PinholeCamera
from .scene import Scene, load_texture

log = logging.getLogger(__name__)

MAX_LIGHTS = 4

_VERTEX_SHADER = """
#version 330
uniform mat4 proj_cam;      // camera frame (x right, y down, z forward) -> clip
uniform mat4 T_cam_world;
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in float in_albedo;
out vec3 v_pos;
out vec3 v_normal;
out vec2 v_uv;
out float v_albedo;
out float v_depth;
void main() {
    vec4 p_cam = T_cam_world * vec4(in_pos, 1.0);
    gl_Position = proj_cam * p_cam;
    v_pos = in_pos;
    v_normal = in_normal;
    v_uv = in_uv;
    v_albedo = in_albedo;
    v_depth = p_cam.z;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform sampler2D tex;
uniform vec3 light_pos[4];
uniform float light_gain[4];
uniform float light_range[4];
uniform float ambient;
in vec3 v_pos;
in vec3 v_normal;
in vec2 v_uv;
in float v_albedo;
in float v_depth;
layout(location = 0) out float out_radiance;
layout(location = 1) out float out_depth;
void main() {
    float shade = ambient;
    for (int i = 0; i < 4; ++i) {
        vec3 d = light_pos[i] - v_pos;
        float r = length(d);
        float lambert = abs(dot(normalize(v_normal), d / r));
        shade += light_gain[i] * 0.45 * lambert / (1.0 + (r * r) / (light_range[i] * light_range[i]));
    }
    out_radiance = texture(tex, v_uv).r * v_albedo * shade;
    out_depth = v_depth;
}
"""


_ID_VERTEX_SHADER = """
#version 330
uniform mat4 proj_cam;
uniform mat4 T_cam_world;
in vec3 in_pos;
in float in_id;
flat out float v_id;
void main() {
    gl_Position = proj_cam * (T_cam_world * vec4(in_pos, 1.0));
    v_id = in_id;
}
"""

_ID_FRAGMENT_SHADER = """
#version 330
flat in float v_id;
layout(location = 0) out float out_id;
void main() {
    out_id = v_id;
}
"""

# Ids travel as float32, exact for integers up to 2^24.
MAX_ID = 1 << 24


def open_context():
    """A headless moderngl context on EGL (Mesa's llvmpipe when there is no GPU)."""
    import moderngl

    try:
        return moderngl.create_standalone_context(backend="egl")
    except Exception as exc:  # moderngl raises plain Exceptions for a missing EGL
        raise SynthesisError(
            f"cannot open a headless OpenGL context (EGL): {exc}; install libegl1 libegl-mesa0 libgl1-mesa-dri"
        ) from exc


def projection_matrix(camera: PinholeCamera, near_m: float, far_m: float) -> np.ndarray:
    """Clip-space projection of camera-frame points (x right, y down, z forward).

    Window x equals u + 0.5 so that OpenCV's pixel centre u = i lands on GL's pixel centre
    i + 0.5; the image is read back top row first without a flip.
    """
    w, h = camera.width, camera.height
    return np.array(
        [
            [2 * camera.fx / w, 0, 2 * (camera.cx + 0.5) / w - 1, 0],
            [0, 2 * camera.fy / h, 2 * (camera.cy + 0.5) / h - 1, 0],
            [0, 0, (far_m + near_m) / (far_m - near_m), -2 * far_m * near_m / (far_m - near_m)],
            [0, 0, 1, 0],
        ]
    )


class Renderer:
    """One OpenGL context and the scene uploaded to it; ``render`` takes camera poses."""

    def __init__(
        self,
        scene: Scene,
        camera: PinholeCamera,
        near_m: float = 0.05,
        far_m: float = 300.0,
        msaa: int = 0,
        anisotropy: float = 4.0,
    ):
        self._ctx = open_context()
        ctx = self._ctx
        self.camera = camera
        self.scene = scene
        self._proj = projection_matrix(camera, near_m, far_m)
        self._program = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        size = (camera.width, camera.height)
        self._fbo = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer(size, 1, dtype="f4"), ctx.renderbuffer(size, 1, dtype="f4")],
            depth_attachment=None if msaa else ctx.depth_renderbuffer(size),
        )
        # With multisampling, draw into a multisampled target and resolve into ``_fbo``.
        self._fbo_ms = self._fbo
        if msaa:
            self._fbo_ms = ctx.framebuffer(
                color_attachments=[ctx.renderbuffer(size, 1, samples=msaa, dtype="f4") for _ in range(2)],
                depth_attachment=ctx.depth_renderbuffer(size, samples=msaa),
            )
        self._anisotropy = anisotropy
        self._groups = self._upload(scene)
        self._program["ambient"].value = float(scene.ambient)
        lights = list(scene.lights)[:MAX_LIGHTS]
        pos = np.zeros((MAX_LIGHTS, 3), np.float32)
        rng = np.ones(MAX_LIGHTS, np.float32)
        for i, light in enumerate(lights):
            pos[i], rng[i] = light.position_m, light.range_m
        self._program["light_pos"].write(pos.tobytes())
        self._program["light_range"].write(rng.tobytes())
        self._base_gain = np.zeros(MAX_LIGHTS, np.float32)
        self._base_gain[: len(lights)] = [light.intensity for light in lights]
        self._proj_bytes = self._proj.T.astype(np.float32).tobytes()  # GL wants column-major

    def _upload(self, scene: Scene):
        """One vertex buffer and texture per texture name: one draw call each."""
        ctx = self._ctx
        by_texture: dict[str, list] = {}
        for q in scene.quads:
            c = q.corners_m
            n = q.normal
            # Texture v is flipped so image row 0 (the top) lies along the far end of edge_v.
            uv = np.array([[0, q.repeats_v], [q.repeats_u, q.repeats_v], [q.repeats_u, 0], [0, 0]], float)
            verts = [np.concatenate([c[i], n, uv[i], [q.albedo]]) for i in (0, 1, 2, 0, 2, 3)]
            by_texture.setdefault(q.texture, []).extend(verts)
        groups = []
        for name, verts in by_texture.items():
            data = np.asarray(verts, np.float32)
            vbo = ctx.buffer(data.tobytes())
            vao = ctx.vertex_array(self._program, [(vbo, "3f 3f 2f 1f", "in_pos", "in_normal", "in_uv", "in_albedo")])
            img = load_texture(name)
            tex = ctx.texture((img.shape[1], img.shape[0]), 1, np.ascontiguousarray(img).tobytes(), dtype="f4")
            tex.build_mipmaps()
            tex.anisotropy = self._anisotropy
            tex.repeat_x = tex.repeat_y = True
            import moderngl

            tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            groups.append((vao, tex))
        return groups

    @property
    def context(self):
        """The moderngl context, for other renders of the same process to share."""
        return self._ctx

    @property
    def anisotropy(self) -> float:
        return self._anisotropy

    def set_anisotropy(self, anisotropy: float) -> None:
        """Texture filtering for the next renders: 1 is trilinear, higher keeps oblique surfaces sharp."""
        if anisotropy != self._anisotropy:
            self._anisotropy = anisotropy
            for _, tex in self._groups:
                tex.anisotropy = anisotropy

    def render(
        self, T_world_cam: np.ndarray, light_gains: np.ndarray | None = None, want_depth: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Radiance (H, W) float32 and optional depth (H, W, metres along z; 0 where nothing) for one pose."""
        import moderngl

        ctx = self._ctx
        T_cam_world = np.linalg.inv(np.asarray(T_world_cam, float))
        self._program["proj_cam"].write(self._proj_bytes)
        self._program["T_cam_world"].write(T_cam_world.T.astype(np.float32).tobytes())
        gains = self._base_gain if light_gains is None else self._base_gain * np.asarray(light_gains, np.float32)
        self._program["light_gain"].write(np.ascontiguousarray(gains, np.float32).tobytes())
        self._fbo_ms.use()
        self._fbo_ms.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        for vao, tex in self._groups:
            tex.use(0)
            vao.render(moderngl.TRIANGLES)
        w, h = self.camera.width, self.camera.height
        if self._fbo_ms is not self._fbo:
            ctx.copy_framebuffer(self._fbo, self._fbo_ms)
        radiance = np.frombuffer(self._fbo.read(components=1, attachment=0, dtype="f4"), np.float32).reshape(h, w)
        depth = None
        if want_depth:
            depth = np.frombuffer(self._fbo.read(components=1, attachment=1, dtype="f4"), np.float32).reshape(h, w)
        return radiance, depth

    def release(self) -> None:
        self._ctx.release()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class IdRenderer:
    """Flat ids of triangles as one camera sees them: an (H, W) integer image, 0 where nothing is.

    Nearest surface wins (depth test); no texture, lighting, blending or multisampling, so every pixel
    holds exactly the id of the triangle covering its centre. Shares ``context`` when one is given
    (it then leaves the context to its owner).
    """

    def __init__(
        self,
        triangles_m: np.ndarray,
        ids: np.ndarray,
        camera: PinholeCamera,
        context=None,
        near_m: float = 0.05,
        far_m: float = 300.0,
    ):
        triangles_m = np.asarray(triangles_m, float).reshape(-1, 3, 3)
        ids = np.asarray(ids, np.int64).reshape(-1)
        if len(ids) != len(triangles_m):
            raise SynthesisError(f"{len(triangles_m)} triangles but {len(ids)} ids")
        if len(ids) and (ids.min() < 1 or ids.max() >= MAX_ID):
            raise SynthesisError(f"triangle ids must lie in 1..{MAX_ID - 1}, got {ids.min()}..{ids.max()}")
        self._owns_context = context is None
        self._ctx = open_context() if context is None else context
        ctx = self._ctx
        self.camera = camera
        self._program = ctx.program(vertex_shader=_ID_VERTEX_SHADER, fragment_shader=_ID_FRAGMENT_SHADER)
        self._program["proj_cam"].write(projection_matrix(camera, near_m, far_m).T.astype(np.float32).tobytes())
        size = (camera.width, camera.height)
        self._fbo = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer(size, 1, dtype="f4")], depth_attachment=ctx.depth_renderbuffer(size)
        )
        vertices = np.concatenate([triangles_m, np.repeat(ids[:, None, None], 3, axis=1)], axis=2)
        self._vbo = ctx.buffer(vertices.astype(np.float32).tobytes()) if len(ids) else None
        self._vao = ctx.vertex_array(self._program, [(self._vbo, "3f 1f", "in_pos", "in_id")]) if self._vbo else None

    def render(self, T_world_cam: np.ndarray) -> np.ndarray:
        """The id image (H, W) int64 from one camera pose."""
        import moderngl

        T_cam_world = np.linalg.inv(np.asarray(T_world_cam, float))
        self._program["T_cam_world"].write(T_cam_world.T.astype(np.float32).tobytes())
        self._fbo.use()
        self._fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self._ctx.enable(moderngl.DEPTH_TEST)
        self._ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        if self._vao is not None:
            self._vao.render(moderngl.TRIANGLES)
        w, h = self.camera.width, self.camera.height
        buffer = np.frombuffer(self._fbo.read(components=1, attachment=0, dtype="f4"), np.float32).reshape(h, w)
        return np.rint(buffer).astype(np.int64)

    def release(self) -> None:
        for obj in (self._vao, self._vbo, self._fbo, self._program):
            if obj is not None:
                obj.release()
        if self._owns_context:
            self._ctx.release()

    def __enter__(self) -> "IdRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
