"""A family of reflection models behind one interface, one fit for all of them, and a per-pixel
choice judged on held-out views (issue 13).

Every model (one module each) is *band weights × parameter-dependent terms* (see
:mod:`silkjax.models._base`): per-band weights are the band-local parameters, everything else
is shared by the pixel's bands, so the one batched Levenberg–Marquardt of
:mod:`silkjax.models._solver` (arrow-shaped normal equations, Schur solves, compaction) fits
them all; adding a model means adding a module and registering it here.

============== ============================================================================
name           model
============== ============================================================================
paper          the paper's Torrance–Sparrow (Gaussian D, V-cavity G, neutral β): the default
paper_per_band the same with one β per band (coloured highlight)
beckmann       Beckmann D + Smith G, per-band specular weight
ggx            GGX / Trowbridge–Reitz D + Smith G, per-band specular weight
ggx_ior        GGX with a fitted refractive index
gtr            generalised Trowbridge–Reitz D (fitted tail exponent) + Smith G
ggx_fresnel    GGX with per-band Schlick Fresnel (F0 per band, fitted grazing exponent)
ggx2           two GGX lobes (sharp + wide), per-band weights
ggx_plane      GGX elongated across the plane of incidence (fitted ratio), fitted n
sheen          GGX + Estevez–Kulla "Charlie" cloth sheen, per-band weights
anisotropic    anisotropic GGX along a fitted per-pixel fibre direction
============== ============================================================================

Options of the one fit: ``loss="linear"`` (least squares in ρ, the paper's) or ``"log"`` (in
``log(1 + ρ)``); ``refine_normals=True`` makes the normal's two angles shared nonlinear parameters
of every model, started from the given normals and regularised towards them by
``normal_weight`` (issue 17); ``model="auto"`` or a tuple of names chooses per pixel by
cross-validation over held-out configurations (:mod:`silkjax.models._fit`).
:mod:`silkjax.models.simulate` renders synthetic pixels of any model with known truth.

Public API: :func:`fit_reflectance`, :func:`predict` (also re-exported by :mod:`silkjax.fit`),
:data:`MODELS`, :class:`Model`.
"""

from __future__ import annotations

from silkjax.models._base import Frame, Model, Param, Term, make_frame
from silkjax.models._fit import (
    AUTO_CANDIDATES,
    RESULTS,
    ReflectanceFit,
    fit_reflectance,
    predict,
)
from silkjax.models.anisotropic import ANISOTROPIC
from silkjax.models.fresnel import GGX_FRESNEL
from silkjax.models.microfacet import BECKMANN, GGX, GGX_IOR, GTR
from silkjax.models.paper import PAPER, PAPER_PER_BAND
from silkjax.models.plane import GGX_PLANE
from silkjax.models.sheen import SHEEN
from silkjax.models.two_lobe import GGX2

MODELS: dict[str, Model] = {
    m.name: m
    for m in (
        PAPER,
        PAPER_PER_BAND,
        BECKMANN,
        GGX,
        GGX_IOR,
        GTR,
        GGX_FRESNEL,
        GGX2,
        SHEEN,
        ANISOTROPIC,
        GGX_PLANE,
    )
}
"""Registered models by name."""

__all__ = [
    "MODELS",
    "AUTO_CANDIDATES",
    "RESULTS",
    "Model",
    "Param",
    "Term",
    "Frame",
    "make_frame",
    "ReflectanceFit",
    "fit_reflectance",
    "predict",
]
