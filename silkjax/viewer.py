"""The GPU renderer (moderngl): the fitted maps as textures, eq. 1 in a fragment shader.

The spectral integral is collapsed to a 3×(k+1) matrix per illuminant
(:func:`silkjax.render.basis_xyz`), so the renderer is spectrally exact in real time: per pixel
``XYZ = cosθi · M [1, c] + β F D G / cosθr · XYZ(white)``, then the display matrix (adaptation
and primaries) and the sRGB transfer function. A coloured highlight (per-band weights, see
:func:`silkjax.render.spectral_tints`) replaces ``β · XYZ(white)`` by ``Mt [t_0, t]``: its
spectral weight's basis coefficients through the same matrix built with ``E / Ŝ(1)``. It runs headless through EGL (Mesa's llvmpipe on
machines without a GPU) or on a window's context.

This is the only module that imports moderngl; nothing else imports this module.
"""

from __future__ import annotations

import numpy as np

__all__ = ["GPURenderer", "MAX_BASIS"]

MAX_BASIS = 12
"""Basis vectors the shader takes (three RGBA textures)."""

_TINT_TEXTURES = 7
"""RGBA textures of the spectral weights of coloured highlights: 2 terms × (MAX_BASIS + 1)."""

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
uniform int family;         // 1: the model family's maps (fam0, fam1), 0: beta, mu, n
uniform sampler2D fam0;     // model id (FAMILY_IDS), theta (3)
uniform sampler2D fam1;     // band-mean weights of the non-diffuse terms (2), coloured (1/0)
uniform sampler2D tint0;    // coloured highlights: each non-diffuse term's spectral weight as
uniform sampler2D tint1;    // basis coefficients (silkjax.render.spectral_tints), term-major,
uniform sampler2D tint2;    // nbasis + 1 per term, 4 a texture
uniform sampler2D tint3;
uniform sampler2D tint4;
uniform sampler2D tint5;
uniform sampler2D tint6;
uniform vec3 Mt[13];        // XYZ of the mean and basis vectors under E / (estimate of the white)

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

// ---- the model family (silkjax.models): one function per model, each returning its terms
// (T0 the diffuse cos(theta_i), T1, T2) for the frame (n, t, b) and directions l, v, as the
// model's evaluate does in JAX (same clamps and guards)

float safe_sqrt(float a) { return a > 1e-30 ? sqrt(a) : 0.0; }

float ggx_d(float cnh, float a) {
    float a2 = a * a, c = clamp(cnh, 0.0, 1.0);
    float q = c * c * (a2 - 1.0) + 1.0;
    return cnh > 0.0 ? a2 / (PI * q * q) : 0.0;
}

float gtr_d(float cnh, float a, float g) {
    float a2 = a * a, c = clamp(cnh, 0.0, 1.0);
    float t = 1.0 + (a2 - 1.0) * c * c;
    float norm = (g - 1.0) * (a2 - 1.0) / (PI * (1.0 - pow(a2, 1.0 - g)));
    return cnh > 0.0 ? norm / pow(t, g) : 0.0;
}

float beckmann_d(float cnh, float a) {
    float c = clamp(cnh, 1e-6, 1.0), c2 = c * c, a2 = a * a;
    return cnh > 0.0 ? exp(-(1.0 - c2) / (c2 * a2)) / (PI * a2 * c2 * c2) : 0.0;
}

float smith_ggx_g1(float cv, float a) {
    float c = clamp(cv, 1e-6, 1.0);
    float t2 = (1.0 - c * c) / (c * c);
    return cv > 0.0 ? 2.0 / (1.0 + sqrt(1.0 + a * a * t2)) : 0.0;
}

float smith_beckmann_g1(float cv, float a) {
    float c = clamp(cv, 1e-6, 1.0);
    float tn = safe_sqrt(1.0 - c * c) / c;
    float x = 1.0 / max(a * tn, 1e-6);
    float g = x >= 1.6 ? 1.0 : (3.535 * x + 2.181 * x * x) / (1.0 + 2.276 * x + 2.577 * x * x);
    return cv > 0.0 ? g : 0.0;
}

float smith_aniso_g1(vec3 w, float ax, float ay) {  // w in (t, b, n) components
    float c = clamp(w.z, 1e-6, 1.0);
    float a2t2 = (ax * ax * w.x * w.x + ay * ay * w.y * w.y) / (c * c);
    return w.z > 0.0 ? 2.0 / (1.0 + sqrt(1.0 + a2t2)) : 0.0;
}

float ggx_aniso_d(vec3 h, float ax, float ay) {
    float q = (h.x / ax) * (h.x / ax) + (h.y / ay) * (h.y / ay) + h.z * h.z;
    return h.z > 0.0 ? 1.0 / (PI * ax * ay * q * q) : 0.0;
}

float charlie_d(float cnh, float r) {
    float c = clamp(cnh, 0.0, 1.0);
    float s2 = max(1.0 - c * c, 1e-12);
    return cnh > 0.0 ? (2.0 + 1.0 / r) * pow(s2, 0.5 / r) / (2.0 * PI) : 0.0;
}

float schlick_weight(float clh, float p) {
    return pow(clamp(1.0 - clamp(clh, 0.0, 1.0), 1e-12, 1.0), p);
}

struct Obs { float ci, cr, ch, cd; bool lit; vec3 h; };

Obs observe(vec3 n, vec3 l, vec3 v) {
    Obs o;
    vec3 s = l + v;
    float q = dot(s, s);
    o.h = q > 1e-24 ? s / sqrt(q) : n;
    o.ci = dot(l, n);
    o.cr = dot(v, n);
    o.ch = dot(o.h, n);
    o.cd = clamp(dot(l, o.h), 0.0, 1.0);
    o.lit = o.ci > 0.0 && o.cr > 0.0;
    return o;
}

float rfactor(float x, Obs o) { return o.lit ? PI * x / (4.0 * o.cr) : 0.0; }
float lambert(Obs o) { return o.lit ? o.ci : 0.0; }

float ggx_lobe(Obs o, float a, float n) {
    float g = smith_ggx_g1(o.ci, a) * smith_ggx_g1(o.cr, a);
    return rfactor(fresnel(o.cd, n) * ggx_d(o.ch, a) * g, o);
}

vec3 m_paper(Obs o, vec4 th) {  // paper, paper_per_band: Gaussian D, V-cavity G, n = 1.55
    float spec = 0.0;
    if (o.lit) {
        float k = 2.0 * max(o.ch, 0.0) / max(o.cd, 1e-6);
        float g_over_cr = min(min(1.0 / o.cr, k), k * o.ci / o.cr);
        float ch = clamp(o.ch, -1.0, 1.0);
        float phi = atan(safe_sqrt(1.0 - ch * ch), o.ch);
        spec = fresnel(o.cd, 1.55) * g_over_cr * exp(-(phi / th.x) * (phi / th.x));
    }
    return vec3(lambert(o), spec, 0.0);
}

vec3 m_beckmann(Obs o, vec4 th) {
    float a = th.x;
    float g = smith_beckmann_g1(o.ci, a) * smith_beckmann_g1(o.cr, a);
    return vec3(lambert(o), rfactor(fresnel(o.cd, 1.55) * beckmann_d(o.ch, a) * g, o), 0.0);
}

vec3 m_ggx(Obs o, vec4 th) { return vec3(lambert(o), ggx_lobe(o, th.x, 1.55), 0.0); }

vec3 m_ggx_ior(Obs o, vec4 th) { return vec3(lambert(o), ggx_lobe(o, th.x, th.y), 0.0); }

vec3 m_gtr(Obs o, vec4 th) {
    float a = th.x;
    float g = smith_ggx_g1(o.ci, a) * smith_ggx_g1(o.cr, a);
    return vec3(lambert(o), rfactor(fresnel(o.cd, 1.55) * gtr_d(o.ch, a, th.y) * g, o), 0.0);
}

vec3 m_ggx_fresnel(Obs o, vec4 th) {
    float a = th.x;
    float lobe = rfactor(ggx_d(o.ch, a) * smith_ggx_g1(o.ci, a) * smith_ggx_g1(o.cr, a), o);
    float s = schlick_weight(o.cd, th.y);
    return vec3(lambert(o), (1.0 - s) * lobe, s * lobe);
}

vec3 m_ggx2(Obs o, vec4 th) {
    return vec3(lambert(o), ggx_lobe(o, th.x, 1.55), ggx_lobe(o, th.x * th.y, 1.55));
}

vec3 m_sheen(Obs o, vec4 th) {
    float ci = o.lit ? o.ci : 1.0, cr = o.lit ? o.cr : 1.0;
    float vis = 1.0 / (4.0 * (ci + cr - ci * cr));
    float sheen = o.lit ? PI * charlie_d(o.ch, th.y) * vis * ci : 0.0;
    return vec3(lambert(o), ggx_lobe(o, th.x, 1.55), sheen);
}

vec3 m_anisotropic(vec3 n, vec3 t, vec3 b, vec3 l, vec3 v, Obs o, vec4 th) {
    float c = cos(th.z), s = sin(th.z);
    vec3 tf = c * t + s * b, bf = c * b - s * t;
    float ax = th.x, ay = th.x * th.y;
    vec3 hc = vec3(dot(o.h, tf), dot(o.h, bf), dot(o.h, n));
    float D = ggx_aniso_d(hc, ax, ay);
    float g = smith_aniso_g1(vec3(dot(l, tf), dot(l, bf), dot(l, n)), ax, ay)
            * smith_aniso_g1(vec3(dot(v, tf), dot(v, bf), dot(v, n)), ax, ay);
    return vec3(lambert(o), rfactor(fresnel(o.cd, 1.55) * D * g, o), 0.0);
}

vec3 m_ggx_plane(vec3 n, vec3 t, vec3 l, vec3 v, Obs o, vec4 th) {
    // GGX elongated across the plane of incidence (silkjax.models.plane): widths along the
    // tangential part of l - v and across it, blended to isotropic where it vanishes
    vec3 d = l - v;
    d = d - dot(d, n) * n;
    float q = dot(d, d);
    vec3 dt = q > 1e-24 ? d / sqrt(q) : t;
    vec3 db = cross(n, dt);
    float s = q / (q + 1e-4);
    float a2 = th.x * th.x, e = th.y, iso = 1.0 / (a2 * e);
    float A = s / a2 + (1.0 - s) * iso;
    float B = s / (a2 * e * e) + (1.0 - s) * iso;
    float hd = dot(o.h, dt), he = dot(o.h, db);
    float qq = A * hd * hd + B * he * he + o.ch * o.ch;
    float D = o.ch > 0.0 ? sqrt(A * B) / (PI * qq * qq) : 0.0;
    float cl = clamp(o.ci, 1e-6, 1.0), cv = clamp(o.cr, 1e-6, 1.0);
    float ld = dot(l, dt), le = dot(l, db), vd = dot(v, dt), ve = dot(v, db);
    float gl = o.ci > 0.0 ? 2.0 / (1.0 + sqrt(1.0 + (ld * ld / A + le * le / B) / (cl * cl))) : 0.0;
    float gv = o.cr > 0.0 ? 2.0 / (1.0 + sqrt(1.0 + (vd * vd / A + ve * ve / B) / (cv * cv))) : 0.0;
    return vec3(lambert(o), rfactor(fresnel(o.cd, th.z) * D * gl * gv, o), 0.0);
}

// ids as in silkjax.viewer.FAMILY_IDS
vec3 family_terms(int id, vec3 n, vec3 l, vec3 v, vec4 th) {
    vec3 ex = vec3(1.0, 0.0, 0.0), ey = vec3(0.0, 1.0, 0.0);
    vec3 ref = abs(n.x) < 0.9 ? ex : ey;
    vec3 t = ref - dot(ref, n) * n;
    t = t / sqrt(max(dot(t, t), 1e-30));
    vec3 b = cross(n, t);
    Obs o = observe(n, l, v);
    if (id == 0 || id == 1) return m_paper(o, th);
    if (id == 2) return m_beckmann(o, th);
    if (id == 3) return m_ggx(o, th);
    if (id == 4) return m_ggx_ior(o, th);
    if (id == 5) return m_gtr(o, th);
    if (id == 6) return m_ggx_fresnel(o, th);
    if (id == 7) return m_ggx2(o, th);
    if (id == 8) return m_sheen(o, th);
    if (id == 9) return m_anisotropic(n, t, b, l, v, o, th);
    if (id == 10) return m_ggx_plane(n, t, l, v, o, th);
    return vec3(0.0);
}

// the spectral weight of non-diffuse term k (0, 1) at t, as XYZ: sum_j tint_j Mt[j]
vec3 tinted(vec2 t, int k) {
    vec4 q[7] = vec4[7](textureLod(tint0, t, 0.0), textureLod(tint1, t, 0.0),
                        textureLod(tint2, t, 0.0), textureLod(tint3, t, 0.0),
                        textureLod(tint4, t, 0.0), textureLod(tint5, t, 0.0),
                        textureLod(tint6, t, 0.0));
    vec3 acc = vec3(0.0);
    for (int j = 0; j <= nbasis; ++j) {
        int i = k * (nbasis + 1) + j;
        acc += q[i / 4][i % 4] * Mt[j];
    }
    return acc;
}

vec3 shade(vec2 t, vec3 N, vec3 Lv, vec3 Vv) {
    vec4 c0 = texture(coef0, t), c1 = texture(coef1, t), c2 = texture(coef2, t);
    float c[12] = float[12](c0.x, c0.y, c0.z, c0.w, c1.x, c1.y, c1.z, c1.w, c2.x, c2.y, c2.z, c2.w);
    vec3 diffuse = M[0];
    for (int i = 0; i < nbasis; ++i) diffuse += c[i] * M[i + 1];
    vec3 xyz;
    if (family == 1) {
        vec4 f0 = texture(fam0, t);   // model id, theta 0..2
        vec4 f1 = texture(fam1, t);   // non-diffuse weights
        vec3 T = family_terms(int(f0.x + 0.5), N, Lv, Vv, vec4(f0.yzw, 0.0));
        if (f1.z > 0.5) {
            xyz = T.x * diffuse + T.y * tinted(t, 0) + T.z * tinted(t, 1);
        } else {
            xyz = T.x * diffuse + (T.y * f1.x + T.z * f1.y) * white;
        }
    } else {
        vec4 p = texture(params, t);  // beta, mu, n, coloured (1/0)
        vec3 s = Lv + Vv;
        float ls = length(s);
        vec3 H = ls > 1e-12 ? s / ls : vec3(0.0, 0.0, 1.0);
        float ci = dot(N, Lv), cr = dot(N, Vv), cnh = dot(N, H), clh = clamp(dot(Lv, H), 0.0, 1.0);
        bool lit = ci > 0.0 && cr > 0.0;
        float spec = 0.0, lobe = 0.0;
        if (lit) {
            float k = 2.0 * max(cnh, 0.0) / max(clh, 1e-6);
            float g_over_cr = min(min(1.0 / cr, k), k * ci / cr);
            lobe = fresnel(clh, p.z) * g_over_cr * facets(cnh, p.y);
            spec = p.x * lobe;
        }
        if (p.w > 0.5) {
            xyz = (lit ? ci : 0.0) * diffuse + lobe * tinted(t, 0);
        } else {
            xyz = (lit ? ci : 0.0) * diffuse + spec * white;
        }
    }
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
    // shade in the cloth's tangent frame (T along the map's x axis, Ns its normal): the map's
    // normal as it is, light and view turned into that frame, so the fibre directions of the
    // anisotropic model (measured from the map's x axis) follow the drape
    vec3 Nc = normalize(Ns);
    vec3 Tc = normalize(T - dot(T, Nc) * Nc);
    vec3 Bc = cross(Nc, Tc);
    mat3 to_local = transpose(mat3(Tc, Bc, Nc));
    vec3 Vw = normalize(eye - world);
    color = vec4(shade(uv, texture(normals, uv).xyz, to_local * L, to_local * Vw), 1.0);
}
"""
)

_DISTRIBUTIONS = {"gaussian": 0, "beckmann": 1, "ggx": 2}

FAMILY_IDS = {
    "paper": 0,
    "paper_per_band": 1,
    "beckmann": 2,
    "ggx": 3,
    "ggx_ior": 4,
    "gtr": 5,
    "ggx_fresnel": 6,
    "ggx2": 7,
    "sheen": 8,
    "anisotropic": 9,
    "ggx_plane": 10,
}
"""The shader's id of each model of :mod:`silkjax.models` (its branch in ``family_terms``)."""


class GPURenderer:
    """Renders fitted maps on the GPU (see the module docstring).

    **Arguments:** `coefficients` ``(H, W, N)`` (N ≤ :data:`MAX_BASIS`) with `mean` ``(61,)``
    and `basis` ``(61, N)``; `specular` β, `roughness` μ, `refractive_index` n ``(H, W)``;
    `normals` ``(H, W, 3)``; `distribution`; `ctx` an existing moderngl context (default: a
    headless one through EGL). For maps of the model family, `family` is ``(models, model,
    theta, weights)``: the candidates' names, each pixel's index into them ``(H, W)`` and
    :func:`silkjax.render.pack_family`'s ``theta`` and ``weights`` (then β, μ, n are not
    used). For coloured highlights `tint` is ``(tint, coloured, white)`` of
    :func:`silkjax.render.tint_maps` (``tint (H, W, K, N + 1)``, K = 2 with `family`, else 1);
    `note` what :func:`silkjax.render.tint_note` says of them.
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
        family: tuple | None = None,
        tint: tuple | None = None,
        note: str = "",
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
        self.note = note
        self.white_estimate = None if tint is None else np.asarray(tint[2], np.float64)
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
        # beta, mu, n and (w) whether the pixel's β is coloured: 0 unless `tint` says so (four
        # channels always: a three-channel texture reads w = 1)
        par = np.stack(
            [np.asarray(specular), np.asarray(roughness), np.asarray(refractive_index)]
            + [np.zeros((H, W))],
            axis=-1,
        ).astype(np.float32)
        if tint is not None and family is None:
            par[..., 3] = np.asarray(tint[1], bool)
        self._tex.append(self._texture(par))
        self._tex.append(self._texture(np.asarray(normals, np.float32)))
        hmap = np.zeros((H, W), np.float32) if height is None else np.asarray(height, np.float32)
        self._tex.append(self._texture(hmap[..., None], linear=True))
        fam0 = np.zeros((H, W, 4), np.float32)
        fam1 = np.zeros((H, W, 4), np.float32)
        if family is not None:
            models, index, theta, weights = family
            unknown = [m for m in models if m not in FAMILY_IDS]
            if unknown:
                raise ValueError(f"GPURenderer: no shader for model {unknown[0]!r}")
            ids = np.asarray([FAMILY_IDS[m] for m in models], np.float32)
            fam0[..., 0] = ids[np.asarray(index, np.int64)]
            fam0[..., 1:] = np.asarray(theta, np.float32)
            fam1[..., :2] = np.asarray(weights, np.float32)
        tints = [np.zeros((1, 1, 4), np.float32)] * _TINT_TEXTURES
        if tint is not None:
            tv, coloured = np.asarray(tint[0], np.float32), np.asarray(tint[1], bool)
            K = 2 if family is not None else 1
            if tv.shape != (H, W, K, Nb + 1):
                raise ValueError(
                    f"GPURenderer: `tint` must have shape {(H, W, K, Nb + 1)}, got {tv.shape}"
                )
            flat = np.zeros((H, W, 4 * _TINT_TEXTURES), np.float32)
            flat[..., : K * (Nb + 1)] = tv.reshape(H, W, -1)
            used = -(-K * (Nb + 1) // 4)
            tints[:used] = [flat[..., 4 * i : 4 * i + 4] for i in range(used)]
            if family is not None:
                fam1[..., 2] = coloured
        self._tex.append(self._texture(fam0))
        self._tex.append(self._texture(fam1))
        self._tex += [self._texture(a) for a in tints]
        self.prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self.mesh_prog = ctx.program(vertex_shader=_MESH_VERTEX, fragment_shader=_MESH_FRAGMENT)
        for prog in (self.prog, self.mesh_prog):
            names = ("coef0", "coef1", "coef2", "params", "normals", "heightmap", "fam0", "fam1")
            names += tuple(f"tint{i}" for i in range(_TINT_TEXTURES))
            for i, name in enumerate(names):
                if name in prog:
                    prog[name].value = i
            prog["nbasis"].value = Nb
            prog["dist"].value = _DISTRIBUTIONS[distribution]
            prog["family"].value = int(family is not None)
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
        """A renderer for the dict of :func:`silkjax.io.maps.read_maps` (its ``model_maps``
        when the fit went through the model family; coloured highlights from its
        ``calibration`` as :meth:`silkjax.render.RenderMaps.from_maps` reads them; keyword
        arguments such as `height` and `ctx` pass through)."""
        mm = maps.get("model_maps")
        if mm is not None and "family" not in kw:
            from silkjax.render import pack_family

            theta, weights = pack_family(mm["models"], mm["channels"], mm["params"], mm["model"])
            kw["family"] = (tuple(mm["models"]), mm["model"], theta, weights)
        if "tint" not in kw:
            from silkjax.render import tint_maps, tint_note

            tint, coloured, white = tint_maps(maps)
            kw.setdefault("note", tint_note(maps))
            kw["tint"] = None if tint is None else (tint, coloured, white)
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
        tcols = [(0.0, 0.0, 0.0)] * (MAX_BASIS + 1)
        if self.white_estimate is not None:  # the spectral weights: the basis / estimate of white
            ws = self.white_estimate
            Mt = np.asarray(basis_xyz(E, cm, self.mean / ws, self.basis / ws[:, None]), np.float64)
            tcols[: Mt.shape[1]] = [tuple(float(x) for x in Mt[:, i]) for i in range(Mt.shape[1])]
        values = {
            "M": cols,
            "Mt": tcols,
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
