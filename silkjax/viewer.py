"""The GPU renderer (moderngl): the fitted maps as textures, eq. 1 in a fragment shader.

The spectral integral is collapsed to a 3×(k+1) matrix per illuminant
(:func:`silkjax.render.basis_xyz`), so the renderer is spectrally exact in real time: per pixel
``XYZ = cosθi · M [1, c] + β F D G / cosθr · XYZ(white)``, then the display matrix (adaptation
and primaries) and the sRGB transfer function. It runs headless through EGL (Mesa's llvmpipe on
machines without a GPU) or on a window's context.

This is the only module that imports moderngl; nothing else imports this module.
"""

from __future__ import annotations

import numpy as np

__all__ = ["GPURenderer", "MAX_BASIS"]

MAX_BASIS = 12
"""Basis vectors the shader takes (three RGBA textures)."""

_VERTEX = """
#version 330
in vec2 pos;
out vec2 uv;
void main() {
    uv = pos * 0.5 + 0.5;
    gl_Position = vec4(pos, 0.0, 1.0);
}
"""

_SHADING = """
uniform sampler2D coef0;
uniform sampler2D coef1;
uniform sampler2D coef2;
uniform sampler2D params;   // beta, mu, n
uniform sampler2D normals;  // x right, y up, z out
uniform vec3 L;
uniform vec3 V;
uniform vec3 M[13];         // XYZ of the mean and of each basis vector
uniform int nbasis;
uniform vec3 white;         // XYZ of the illuminant, Y = 1
uniform mat3 to_rgb;        // scene XYZ -> linear display RGB
uniform int dist;           // 0 gaussian, 1 beckmann, 2 ggx
uniform int encode;

const float PI = 3.14159265358979;

float fresnel(float c, float n) {
    c = clamp(c, 0.0, 1.0);
    float g = sqrt(n * n - 1.0 + c * c);
    float a = (g - c) / (g + c);
    float b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0);
    return 0.5 * a * a * (1.0 + b * b);
}

float facets(float cnh, float mu) {
    float c = clamp(cnh, 1e-6, 1.0);
    float m2 = mu * mu;
    float D;
    if (dist == 0) {
        float phi = acos(c);
        D = exp(-phi * phi / m2);
    } else if (dist == 1) {
        float t = (1.0 - c * c) / (c * c);
        D = exp(-t / m2) / (PI * m2) / (c * c * c * c);
    } else {
        float q = c * c * (m2 - 1.0) + 1.0;
        D = m2 / (PI * q * q);
    }
    return cnh > 0.0 ? D : 0.0;
}

float srgb(float x) {
    x = clamp(x, 0.0, 1.0);
    return x <= 0.0031308 ? 12.92 * x : 1.055 * pow(max(x, 1e-12), 1.0 / 2.4) - 0.055;
}

vec3 shade(vec2 t, vec3 N, vec3 Lv, vec3 Vv) {
    vec3 p = texture(params, t).xyz;
    vec3 s = Lv + Vv;
    float ls = length(s);
    vec3 H = ls > 1e-12 ? s / ls : vec3(0.0, 0.0, 1.0);
    float ci = dot(N, Lv), cr = dot(N, Vv), cnh = dot(N, H), clh = clamp(dot(Lv, H), 0.0, 1.0);
    bool lit = ci > 0.0 && cr > 0.0;
    float spec = 0.0;
    if (lit) {
        float k = 2.0 * max(cnh, 0.0) / max(clh, 1e-6);
        float g_over_cr = min(min(1.0 / cr, k), k * ci / cr);
        spec = p.x * fresnel(clh, p.z) * g_over_cr * facets(cnh, p.y);
    }
    vec4 c0 = texture(coef0, t), c1 = texture(coef1, t), c2 = texture(coef2, t);
    float c[12] = float[12](c0.x, c0.y, c0.z, c0.w, c1.x, c1.y, c1.z, c1.w, c2.x, c2.y, c2.z, c2.w);
    vec3 diffuse = M[0];
    for (int i = 0; i < nbasis; ++i) diffuse += c[i] * M[i + 1];
    vec3 xyz = (lit ? ci : 0.0) * diffuse + spec * white;
    vec3 rgb = to_rgb * xyz;
    if (encode == 1) rgb = vec3(srgb(rgb.r), srgb(rgb.g), srgb(rgb.b));
    return rgb;
}
"""

_FRAGMENT = (
    "#version 330\n"
    + _SHADING
    + """
in vec2 uv;
out vec4 color;
void main() {
    // textures hold the image bottom row first, as the framebuffer does
    color = vec4(shade(uv, texture(normals, uv).xyz, L, V), 1.0);
}
"""
)

_MESH_VERTEX = """
#version 330
in vec2 grid;                  // 0..1 over the maps, y up
uniform sampler2D heightmap;   // height in units of the maps' height (rows)
uniform float height_scale;
uniform float aspect;          // width / height of the maps
uniform float drape_amp;       // fold amplitude and folds across the width
uniform float drape_folds;
uniform mat4 mvp;
out vec2 uv;
out vec3 world;
out vec3 T;
out vec3 Ns;
void main() {
    uv = grid;
    float w = 6.2831853 * drape_folds;
    float z = drape_amp * sin(w * grid.x);
    float dzdx = drape_amp * w * cos(w * grid.x) / aspect;
    T = normalize(vec3(1.0, 0.0, dzdx));
    Ns = normalize(cross(T, vec3(0.0, 1.0, 0.0)));
    float h = texture(heightmap, grid).r * height_scale;
    world = vec3((grid.x - 0.5) * aspect, grid.y - 0.5, z) + Ns * h;
    gl_Position = mvp * vec4(world, 1.0);
}
"""

_MESH_FRAGMENT = (
    "#version 330\n"
    + _SHADING
    + """
uniform vec3 eye;
in vec2 uv;
in vec3 world;
in vec3 T;
in vec3 Ns;
out vec4 color;
void main() {
    vec3 n = texture(normals, uv).xyz;        // in the cloth's tangent frame
    vec3 B = cross(Ns, T);
    vec3 N = normalize(n.x * T + n.y * B + n.z * Ns);
    color = vec4(shade(uv, N, L, normalize(eye - world)), 1.0);
}
"""
)

_DISTRIBUTIONS = {"gaussian": 0, "beckmann": 1, "ggx": 2}


class GPURenderer:
    """Renders fitted maps on the GPU (see the module docstring).

    **Arguments:** `coefficients` ``(H, W, N)`` (N ≤ :data:`MAX_BASIS`) with `mean` ``(61,)``
    and `basis` ``(61, N)``; `specular` β, `roughness` μ, `refractive_index` n ``(H, W)``;
    `normals` ``(H, W, 3)``; `distribution`; `ctx` an existing moderngl context (default: a
    headless one through EGL).
    """

    def __init__(
        self,
        coefficients: np.ndarray,
        mean: np.ndarray,
        basis: np.ndarray,
        specular: np.ndarray,
        roughness: np.ndarray,
        refractive_index: np.ndarray,
        normals: np.ndarray,
        *,
        distribution: str = "gaussian",
        height: np.ndarray | None = None,
        ctx=None,
    ):
        import moderngl

        c = np.asarray(coefficients, np.float32)
        H, W, Nb = c.shape
        if Nb > MAX_BASIS:
            raise ValueError(f"GPURenderer: at most {MAX_BASIS} basis vectors, got {Nb}")
        if distribution not in _DISTRIBUTIONS:
            raise ValueError(f"GPURenderer: `distribution` must be one of {tuple(_DISTRIBUTIONS)}")
        self.height, self.width, self.n_basis = H, W, Nb
        self.mean = np.asarray(mean, np.float64)
        self.basis = np.asarray(basis, np.float64)
        if ctx == "window":
            ctx = moderngl.create_context()
        elif ctx is None:
            try:
                ctx = moderngl.create_standalone_context(backend="egl")
            except Exception:
                ctx = moderngl.create_standalone_context()
        self.ctx = ctx
        pad = np.zeros((H, W, 3 * 4), np.float32)
        pad[..., :Nb] = c
        self._tex = []
        for i in range(3):
            self._tex.append(self._texture(pad[..., 4 * i : 4 * i + 4]))
        par = np.stack(
            [np.asarray(specular), np.asarray(roughness), np.asarray(refractive_index)], axis=-1
        ).astype(np.float32)
        self._tex.append(self._texture(par))
        self._tex.append(self._texture(np.asarray(normals, np.float32)))
        hmap = np.zeros((H, W), np.float32) if height is None else np.asarray(height, np.float32)
        self._tex.append(self._texture(hmap[..., None], linear=True))
        self.prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self.mesh_prog = ctx.program(vertex_shader=_MESH_VERTEX, fragment_shader=_MESH_FRAGMENT)
        for prog in (self.prog, self.mesh_prog):
            for i, name in enumerate(("coef0", "coef1", "coef2", "params", "normals", "heightmap")):
                if name in prog:
                    prog[name].value = i
            prog["nbasis"].value = Nb
            prog["dist"].value = _DISTRIBUTIONS[distribution]
        quad = np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32)
        self._vbo = ctx.buffer(quad.tobytes())
        self._vao = ctx.vertex_array(self.prog, [(self._vbo, "2f", "pos")])
        # the cloth: a grid of 2 x 2 to 512 x 512 vertices over the maps (at least one quad, so
        # maps one pixel high or wide render too)
        gw, gh = max(2, min(W, 512)), max(2, min(H, 512))
        gx, gy = np.meshgrid(np.linspace(0, 1, gw), np.linspace(0, 1, gh))
        verts = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)
        i = np.arange(gw * gh).reshape(gh, gw)
        quads = np.stack(
            [i[:-1, :-1], i[:-1, 1:], i[1:, :-1], i[1:, :-1], i[:-1, 1:], i[1:, 1:]], -1
        )
        self._mesh_vbo = ctx.buffer(verts.tobytes())
        self._mesh_ibo = ctx.buffer(quads.astype(np.int32).ravel().tobytes())
        self._mesh_vao = ctx.vertex_array(
            self.mesh_prog,
            [(self._mesh_vbo, "2f", "grid")],
            index_buffer=self._mesh_ibo,
            index_element_size=4,
        )
        self._fbo = ctx.framebuffer(color_attachments=[ctx.texture((W, H), 4, dtype="f4")])

    @classmethod
    def from_maps(cls, maps: dict, **kw) -> GPURenderer:
        """A renderer for the dict of :func:`silkjax.io.maps.read_maps` (keyword arguments such
        as `height` and `ctx` pass through)."""
        return cls(
            maps["coefficients"],
            maps["mean"],
            maps["basis"],
            maps["beta"],
            maps["mu"],
            maps["n"],
            maps["normals"],
            distribution=maps["distribution"],
            **kw,
        )

    def _texture(self, a: np.ndarray, *, linear: bool = False):
        import moderngl

        H, W, C = a.shape
        t = self.ctx.texture((W, H), C, np.ascontiguousarray(a[::-1]).tobytes(), dtype="f4")
        f = moderngl.LINEAR if linear else moderngl.NEAREST
        t.filter = (f, f)
        t.repeat_x = t.repeat_y = False
        return t

    @property
    def screen(self):
        """The window's default framebuffer (with ``ctx="window"``)."""
        return self.ctx.screen

    def set_view(
        self,
        light: np.ndarray,
        view: np.ndarray,
        illuminant: np.ndarray,
        cmfs: np.ndarray,
        *,
        space: str = "srgb",
        adaptation: str = "cat02",
        encode: bool = True,
    ) -> None:
        """Set the light and view directions, the illuminant (its 3×(k+1) matrix and white)
        and the display transform."""
        from silkjax.render import basis_xyz, display_matrix

        E = np.asarray(illuminant, np.float64)
        cm = np.asarray(cmfs, np.float64)
        M = np.asarray(basis_xyz(E, cm, self.mean, self.basis), np.float64)  # (3, N+1)
        white = E @ cm / np.sum(E * cm[:, 1])
        to_rgb = np.asarray(display_matrix(white, space=space, adaptation=adaptation), np.float64)
        cols = [tuple(float(x) for x in M[:, i]) for i in range(M.shape[1])]
        cols += [(0.0, 0.0, 0.0)] * (MAX_BASIS + 1 - len(cols))
        values = {
            "M": cols,
            "white": tuple(float(x) for x in white),
            "to_rgb": tuple(float(x) for x in to_rgb.T.ravel()),  # column-major
            "L": tuple(float(x) for x in light),
            "V": tuple(float(x) for x in view),
            "encode": int(encode),
        }
        self._view = np.asarray(view, float)
        for prog in (self.prog, self.mesh_prog):
            for k, v in values.items():
                if k in prog:  # the compiler drops unused uniforms
                    prog[k].value = v

    def draw(self, fbo=None, *, size: tuple[int, int] | None = None) -> None:
        """Draw into `fbo` (default: the renderer's own float framebuffer) at `size` pixels
        (default: the maps' size)."""
        target = fbo or self._fbo
        target.use()
        for i, t in enumerate(self._tex):
            t.use(location=i)
        self.ctx.viewport = (0, 0, *(size or (self.width, self.height)))
        self._vao.render(mode=self.ctx.TRIANGLE_STRIP)

    def draw_mesh(
        self,
        fbo=None,
        *,
        size: tuple[int, int] | None = None,
        distance: float = 2.0,
        fov_deg: float = 35.0,
        height_scale: float = 1.0,
        drape: float = 0.0,
        folds: float = 2.0,
    ) -> None:
        """Draw the maps on a cloth: a plane displaced by the height map (`height_scale` × the
        map's values, in units of the maps' height) and optionally draped in `folds` sinusoidal
        folds of amplitude `drape`, seen in perspective from `distance` along the view
        direction given to :meth:`set_view`. The normal map shades in the cloth's tangent frame."""
        W, H = size or (self.width, self.height)
        target = fbo or self._fbo
        target.use()
        self.ctx.enable(self.ctx.DEPTH_TEST)
        target.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        V = self._view
        eye = V / np.linalg.norm(V) * distance
        up = (
            np.array([0.0, 1.0, 0.0])
            if abs(V[1]) < 0.99 * np.linalg.norm(V)
            else np.array([0.0, 0.0, 1.0])
        )
        mvp = _perspective(fov_deg, W / H, 0.05, 50.0) @ _look_at(eye, np.zeros(3), up)
        m = self.mesh_prog
        m["mvp"].value = tuple(float(x) for x in mvp.T.ravel())
        m["eye"].value = tuple(float(x) for x in eye)
        m["aspect"].value = self.width / self.height
        m["height_scale"].value = float(height_scale)
        m["drape_amp"].value = float(drape)
        m["drape_folds"].value = float(folds)
        for i, t in enumerate(self._tex):
            t.use(location=i)
        self.ctx.viewport = (0, 0, W, H)
        self._mesh_vao.render()
        self.ctx.disable(self.ctx.DEPTH_TEST)

    def render_mesh(
        self,
        light,
        view,
        illuminant,
        cmfs,
        *,
        space="srgb",
        adaptation="cat02",
        encode=True,
        **mesh,
    ) -> np.ndarray:
        """:meth:`set_view`, :meth:`draw_mesh` into an offscreen framebuffer and read it back
        ``(H, W, 3)`` at the maps' size."""
        self.set_view(
            light, view, illuminant, cmfs, space=space, adaptation=adaptation, encode=encode
        )
        self._view = np.asarray(view, float)
        if not hasattr(self, "_mesh_fbo"):
            self._mesh_fbo = self.ctx.framebuffer(
                color_attachments=[self.ctx.texture((self.width, self.height), 4, dtype="f4")],
                depth_attachment=self.ctx.depth_renderbuffer((self.width, self.height)),
            )
        self.draw_mesh(self._mesh_fbo, **mesh)
        self.ctx.finish()
        data = self._mesh_fbo.read(components=4, dtype="f4")
        img = np.frombuffer(data, np.float32).reshape(self.height, self.width, 4)
        return img[::-1, :, :3].copy()

    def read(self) -> np.ndarray:
        """The last frame as float32 ``(H, W, 3)``, top row first."""
        self.ctx.finish()
        data = self._fbo.read(components=4, dtype="f4")
        img = np.frombuffer(data, np.float32).reshape(self.height, self.width, 4)
        return img[::-1, :, :3].copy()

    def render(self, light, view, illuminant, cmfs, **kw) -> np.ndarray:
        """:meth:`set_view`, :meth:`draw` and :meth:`read` in one call."""
        self.set_view(light, view, illuminant, cmfs, **kw)
        self.draw()
        return self.read()

    def release(self) -> None:
        for t in self._tex:
            t.release()
        self._mesh_vao.release()
        self._mesh_vbo.release()
        self._mesh_ibo.release()
        self._vao.release()
        self._vbo.release()
        self._fbo.release()
        self.prog.release()


def _look_at(eye, target, up) -> np.ndarray:
    f = target - eye
    f = f / np.linalg.norm(f)
    s = np.cross(f, up)
    s = s / np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def _perspective(fov_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / np.tan(np.radians(fov_deg) / 2)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2], m[2, 3] = (far + near) / (near - far), 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m
