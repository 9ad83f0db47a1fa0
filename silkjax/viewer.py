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

_FRAGMENT = """
#version 330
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
in vec2 uv;
out vec4 color;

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

void main() {
    // textures hold the image bottom row first, as the framebuffer does
    vec2 t = uv;
    vec3 N = texture(normals, t).xyz;
    vec3 p = texture(params, t).xyz;
    vec3 s = L + V;
    float ls = length(s);
    vec3 H = ls > 1e-12 ? s / ls : vec3(0.0, 0.0, 1.0);
    float ci = dot(N, L), cr = dot(N, V), cnh = dot(N, H), clh = clamp(dot(L, H), 0.0, 1.0);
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
    color = vec4(rgb, 1.0);
}
"""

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
        if ctx is None:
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
        self.prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        for i, name in enumerate(("coef0", "coef1", "coef2", "params", "normals")):
            self.prog[name].value = i
        self.prog["nbasis"].value = Nb
        self.prog["dist"].value = _DISTRIBUTIONS[distribution]
        quad = np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32)
        self._vbo = ctx.buffer(quad.tobytes())
        self._vao = ctx.vertex_array(self.prog, [(self._vbo, "2f", "pos")])
        self._fbo = ctx.framebuffer(color_attachments=[ctx.texture((W, H), 4, dtype="f4")])

    def _texture(self, a: np.ndarray):
        H, W, C = a.shape
        t = self.ctx.texture((W, H), C, np.ascontiguousarray(a[::-1]).tobytes(), dtype="f4")
        import moderngl

        t.filter = (moderngl.NEAREST, moderngl.NEAREST)
        t.repeat_x = t.repeat_y = False
        return t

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
        self.prog["M"].value = cols
        self.prog["white"].value = tuple(float(x) for x in white)
        self.prog["to_rgb"].value = tuple(float(x) for x in to_rgb.T.ravel())  # column-major
        self.prog["L"].value = tuple(float(x) for x in light)
        self.prog["V"].value = tuple(float(x) for x in view)
        self.prog["encode"].value = int(encode)

    def draw(self, fbo=None) -> None:
        """Draw into `fbo` (default: the renderer's own float framebuffer)."""
        target = fbo or self._fbo
        target.use()
        for i, t in enumerate(self._tex):
            t.use(location=i)
        self.ctx.viewport = (0, 0, self.width, self.height)
        self._vao.render(mode=self.ctx.TRIANGLE_STRIP)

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
        self._vao.release()
        self._vbo.release()
        self._fbo.release()
        self.prog.release()
