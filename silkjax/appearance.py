"""Colour appearance: CAM16 and CIECAM02, to reproduce a scene seen under one set of viewing
conditions (adapting luminance, background, surround) on a display seen under another.

:func:`forward` gives the appearance correlates J (lightness), C (chroma), h (hue angle, degrees)
of XYZ under a white and viewing conditions; :func:`inverse` turns correlates back into XYZ under
other conditions; :func:`match` chains them (what the renderer's ``viewing`` option does). XYZ
here are relative, with the white's Y = 1 (the renderer's convention); the models' 0–100 scale is
applied inside.

References: C. Li et al., "Comprehensive color solutions: CAM16, CAT16, and CAM16-UCS", Color Res.
Appl. 42 (2017); CIE 159:2004 (CIECAM02); N. Moroney et al., "The CIECAM02 color appearance
model" (2002).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

__all__ = ["SURROUNDS", "Viewing", "forward", "inverse", "match"]

SURROUNDS = {"average": (1.0, 0.69, 1.0), "dim": (0.9, 0.59, 0.9), "dark": (0.8, 0.525, 0.8)}
"""Surround parameters ``(F, c, N_c)``."""

_M16 = np.array(
    [
        [0.401288, 0.650173, -0.051461],
        [-0.250268, 1.204414, 0.045854],
        [-0.002079, 0.048952, 0.953127],
    ]
)
_CAT02 = np.array([[0.7328, 0.4296, -0.1624], [-0.7036, 1.6975, 0.0061], [0.0030, 0.0136, 0.9834]])
_HPE = np.array(
    [[0.38971, 0.68898, -0.07868], [-0.22981, 1.18340, 0.04641], [0.00000, 0.00000, 1.00000]]
)


@dataclass(frozen=True)
class Viewing:
    """Viewing conditions: `adapting_luminance` L_A in cd/m² (often 20 % of the white's
    luminance), `background` Y_b relative to the white (0–100, default 20), `surround`
    (``"average"``, ``"dim"``, ``"dark"``), and `discounting` (full adaptation, D = 1)."""

    adapting_luminance: float = 64.0
    background: float = 20.0
    surround: str = "average"
    discounting: bool = False


def _setup(white, v: Viewing, model: str, dt):
    if v.surround not in SURROUNDS:
        raise ValueError(
            f"Viewing: `surround` must be one of {tuple(SURROUNDS)}, got {v.surround!r}"
        )
    if model not in ("cam16", "ciecam02"):
        raise ValueError(f"appearance: `model` must be 'cam16' or 'ciecam02', got {model!r}")
    for name, val in (("adapting_luminance", v.adapting_luminance), ("background", v.background)):
        if isinstance(val, (int, float)) and not 0.0 < val < float("inf"):  # NaN output
            raise ValueError(f"Viewing: `{name}` must be finite and > 0, got {val!r}")
    F, c, Nc = SURROUNDS[v.surround]
    w = jnp.asarray(white, dt) * 100.0
    M = jnp.asarray(_M16 if model == "cam16" else _CAT02, dt)
    LA = jnp.asarray(v.adapting_luminance, dt)
    D = (
        1.0
        if v.discounting
        else jnp.clip(F * (1.0 - (1.0 / 3.6) * jnp.exp((-LA - 42.0) / 92.0)), 0.0, 1.0)
    )
    rgb_w = M @ w
    D_rgb = D * w[1] / rgb_w + 1.0 - D
    k = 1.0 / (5.0 * LA + 1.0)
    FL = 0.2 * k**4 * (5.0 * LA) + 0.1 * (1.0 - k**4) ** 2 * (5.0 * LA) ** (1.0 / 3.0)
    n = v.background / w[1]
    z = 1.48 + jnp.sqrt(n)
    Nbb = 0.725 * (1.0 / n) ** 0.2
    to_cone = (
        (lambda x: x)
        if model == "cam16"
        else (lambda x: x @ (jnp.asarray(_HPE, dt) @ jnp.linalg.inv(M)).T)
    )
    rgb_aw = _compress(to_cone(D_rgb * rgb_w), FL)
    Aw = (2.0 * rgb_aw[0] + rgb_aw[1] + rgb_aw[2] / 20.0 - 0.305) * Nbb
    return dict(
        M=M, D_rgb=D_rgb, FL=FL, n=n, z=z, Nbb=Nbb, c=c, Nc=Nc, Aw=Aw, to_cone=to_cone, model=model
    )


def _compress(x, FL):
    p = (FL * jnp.abs(x) / 100.0) ** 0.42
    return 400.0 * jnp.sign(x) * p / (p + 27.13) + 0.1


def _expand(x, FL):
    y = x - 0.1
    a = jnp.abs(y)
    return jnp.sign(y) * (100.0 / FL) * (27.13 * a / jnp.maximum(400.0 - a, 1e-9)) ** (1.0 / 0.42)


def forward(
    xyz: ArrayLike, white: ArrayLike, viewing: Viewing = Viewing(), *, model: str = "cam16"
) -> tuple[Array, Array, Array]:
    """Appearance correlates ``(J, C, h)`` (``...`` each) of XYZ ``(..., 3)`` (white Y = 1)."""
    x = jnp.asarray(xyz)
    p = _setup(white, viewing, model, x.dtype)
    rgb = (x * 100.0) @ p["M"].T
    ra = _compress(p["to_cone"](p["D_rgb"] * rgb), p["FL"])
    R, G, B = ra[..., 0], ra[..., 1], ra[..., 2]
    a = R - 12.0 * G / 11.0 + B / 11.0
    b = (R + G - 2.0 * B) / 9.0
    h = jnp.degrees(jnp.arctan2(b, a)) % 360.0
    et = 0.25 * (jnp.cos(jnp.radians(h) + 2.0) + 3.8)
    A = (2.0 * R + G + B / 20.0 - 0.305) * p["Nbb"]
    J = 100.0 * jnp.maximum(A / p["Aw"], 0.0) ** (p["c"] * p["z"])
    t = (50000.0 / 13.0 * p["Nc"] * p["Nbb"] * et * jnp.sqrt(a * a + b * b)) / (
        R + G + 21.0 / 20.0 * B
    )
    C = jnp.maximum(t, 0.0) ** 0.9 * jnp.sqrt(J / 100.0) * (1.64 - 0.29 ** p["n"]) ** 0.73
    return J, C, h


def inverse(
    J: ArrayLike,
    C: ArrayLike,
    h: ArrayLike,
    white: ArrayLike,
    viewing: Viewing = Viewing(),
    *,
    model: str = "cam16",
) -> Array:
    """XYZ ``(..., 3)`` (white Y = 1) with appearance ``(J, C, h)`` under `white` and `viewing`."""
    J = jnp.asarray(J)
    dt = J.dtype
    C, h = jnp.asarray(C, dt), jnp.asarray(h, dt)
    p = _setup(white, viewing, model, dt)
    Js = jnp.maximum(J, 1e-9)
    t = (C / (jnp.sqrt(Js / 100.0) * (1.64 - 0.29 ** p["n"]) ** 0.73)) ** (1.0 / 0.9)
    hr = jnp.radians(h)
    et = 0.25 * (jnp.cos(hr + 2.0) + 3.8)
    A = p["Aw"] * (Js / 100.0) ** (1.0 / (p["c"] * p["z"]))
    p2 = A / p["Nbb"] + 0.305
    p3 = 21.0 / 20.0
    sh, ch = jnp.sin(hr), jnp.cos(hr)
    safe_t = jnp.where(t > 0, t, 1.0)
    p1 = (50000.0 / 13.0 * p["Nc"] * p["Nbb"]) * et / safe_t
    use_sin = jnp.abs(sh) >= jnp.abs(ch)
    sh_s = jnp.where(use_sin, sh, 1.0)
    ch_s = jnp.where(use_sin, 1.0, ch)
    b_s = (
        p2
        * (2 + p3)
        * (460 / 1403)
        / (p1 / sh_s + (2 + p3) * (220 / 1403) * (ch / sh_s) - 27 / 1403 + p3 * (6300 / 1403))
    )
    a_c = (
        p2
        * (2 + p3)
        * (460 / 1403)
        / (p1 / ch_s + (2 + p3) * (220 / 1403) - (27 / 1403 - p3 * (6300 / 1403)) * (sh / ch_s))
    )
    a = jnp.where(use_sin, b_s * ch / sh_s, a_c)
    b = jnp.where(use_sin, b_s, a_c * sh / ch_s)
    a = jnp.where(t > 0, a, 0.0)
    b = jnp.where(t > 0, b, 0.0)
    R = (460 * p2 + 451 * a + 288 * b) / 1403
    G = (460 * p2 - 891 * a - 261 * b) / 1403
    B = (460 * p2 - 220 * a - 6300 * b) / 1403
    cone = _expand(jnp.stack([R, G, B], axis=-1), p["FL"])
    if p["model"] == "ciecam02":
        cone = cone @ (p["M"] @ jnp.linalg.inv(jnp.asarray(_HPE, dt))).T
    rgb = cone / p["D_rgb"]
    return (rgb @ jnp.linalg.inv(p["M"]).T) / 100.0


def match(
    xyz: ArrayLike,
    scene_white: ArrayLike,
    scene: Viewing,
    display_white: ArrayLike,
    display: Viewing,
    *,
    model: str = "cam16",
) -> Array:
    """XYZ for the display that look, under `display` conditions, as `xyz` looks under the
    scene's (corresponding colours through the appearance model)."""
    J, C, h = forward(xyz, scene_white, scene, model=model)
    return inverse(J, C, h, display_white, display, model=model)
