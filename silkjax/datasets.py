"""Reference data tables (CMFs, illuminants, camera curves, reflectance sets) on silkjax's grid.

Every table comes from colour-science and is resampled once to the 400–700 nm / 5 nm grid of
:data:`silkjax.colorimetry.WAVELENGTHS` with colour-science's own interpolation (``align``), never
by hand. Tables are returned as read-only NumPy arrays (float64) and cached: they are constants,
so the cache holds no state a caller could observe.

Names accepted by :func:`camera_sensitivities`:

- ``"nikon5100"`` — Nikon D5100, measured by NPL (colour-science ``"Nikon 5100 (NPL)"``).
- ``"sigma_sdmerill"`` — Sigma SD Merrill, NPL (measured 400–680 nm at 10 nm; 685–700 nm are
  extrapolated by colour-science with a constant).
- ``"canon5dmk2"`` — Canon EOS 5D Mark II, from the rawtoaces data shipped with colour-science.
"""

from __future__ import annotations

import functools
import os

import numpy as np

__all__ = [
    "CAMERAS",
    "camera_sensitivities",
    "cie2017_samples",
    "cmfs",
    "colorchecker",
    "illuminant",
    "illuminant_names",
    "rawtoaces_training",
]

_START, _END, _STEP = 400.0, 700.0, 5.0

CAMERAS = {
    "nikon5100": "Nikon 5100 (NPL)",
    "sigma_sdmerill": "Sigma SDMerill (NPL)",
    "canon5dmk2": "CANON_EOS_5DMark_II_RGB_Sensitivities.csv",
}


def _shape():
    import colour

    return colour.SpectralShape(_START, _END, _STEP)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _msds_to_array(msds) -> np.ndarray:
    msds = msds.copy().align(_shape())
    return _frozen(msds.values)


def _sds_to_array(sds) -> tuple[tuple[str, ...], np.ndarray]:
    names, rows = [], []
    for name, sd in sds.items():
        sd = sd.copy().align(_shape())
        names.append(str(name))
        rows.append(sd.values)
    return tuple(names), _frozen(np.stack(rows))


@functools.cache
def cmfs() -> np.ndarray:
    """CIE 1931 2° colour-matching functions, shape ``(61, 3)`` (x̄, ȳ, z̄)."""
    import colour

    return _msds_to_array(colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"])


ILLUMINANT_ALIASES = {
    "TL84": "FL11",
    "LED-2700K": "LED-B1",
    "LED-3000K": "LED-B2",
    "LED-4000K": "LED-B3",
    "LED-5000K": "LED-B4",
    "LED-6500K": "LED-B5",
}
"""Common lamp names for CIE illuminants: TL84 (the Philips triphosphor fluorescent of shops and
viewing booths) is CIE F11; museum LEDs by nominal colour temperature are the CIE 015:2018
phosphor-converted LED illuminants LED-B1 … B5 (2733, 2998, 4103, 5109 and 6598 K)."""


def illuminant_names() -> tuple[str, ...]:
    """Names accepted by :func:`illuminant` (colour-science's ``SDS_ILLUMINANTS`` keys, then the
    aliases of :data:`ILLUMINANT_ALIASES`)."""
    import colour

    return tuple(colour.SDS_ILLUMINANTS.keys()) + tuple(ILLUMINANT_ALIASES)


@functools.cache
def illuminant(name: str) -> np.ndarray:
    """Relative spectral power of a CIE illuminant by name (``"D65"``, ``"A"``, ``"FL2"``, ``"F11"``,
    ``"LED-B1"``…), shape ``(61,)``, scaled so its maximum is 1.

    ``"F2"``-style names are accepted for colour-science's ``"FL2"``, and the aliases of
    :data:`ILLUMINANT_ALIASES` (``"TL84"`` and the LED colour temperatures) for their CIE names.
    """
    import colour

    key = ILLUMINANT_ALIASES.get(name, name)
    if key not in colour.SDS_ILLUMINANTS and key.upper().startswith("F") and key[1:].isdigit():
        key = "FL" + key[1:]
    if key not in colour.SDS_ILLUMINANTS:
        raise ValueError(
            f"illuminant: unknown name {name!r}; expected one of {', '.join(illuminant_names())}"
        )
    values = colour.SDS_ILLUMINANTS[key].copy().align(_shape()).values
    return _frozen(values / values.max())


@functools.cache
def camera_sensitivities(name: str = "nikon5100") -> np.ndarray:
    """Measured RGB spectral sensitivities of a real camera, shape ``(61, 3)`` (R, G, B), each
    curve scaled to a peak of 1. See the module docstring for the names."""
    import colour

    if name not in CAMERAS:
        raise ValueError(
            f"camera_sensitivities: unknown camera {name!r}; expected one of {', '.join(CAMERAS)}"
        )
    source = CAMERAS[name]
    if source.endswith(".csv"):
        from colour.characterisation.aces_it import ROOT_RESOURCES_RAWTOACES

        sds = colour.read_sds_from_csv_file(os.path.join(ROOT_RESOURCES_RAWTOACES, source))
        curves = np.stack([sds[c].copy().align(_shape()).values for c in ("R", "G", "B")], axis=1)
    else:
        curves = colour.MSDS_CAMERA_SENSITIVITIES[source].copy().align(_shape()).values
    curves = np.clip(curves, 0.0, None)
    return _frozen(curves / curves.max(axis=0))


@functools.cache
def colorchecker(name: str = "ColorChecker N Ohta") -> tuple[tuple[str, ...], np.ndarray]:
    """The 24 ColorChecker patch reflectances: ``(names, spectra (24, 61))``."""
    import colour

    return _sds_to_array(colour.SDS_COLOURCHECKERS[name])


@functools.cache
def rawtoaces_training() -> tuple[tuple[str, ...], np.ndarray]:
    """The 190 training reflectances of rawtoaces (AMPAS): ``(names, spectra (190, 61))``."""
    from colour.characterisation import read_training_data_rawtoaces_v1

    msds = read_training_data_rawtoaces_v1()
    return tuple(str(x) for x in msds.labels), _frozen(_msds_to_array(msds).T)


@functools.cache
def cie2017_samples() -> tuple[tuple[str, ...], np.ndarray]:
    """The 99 colour evaluation samples of CIE 224:2017: ``(names, spectra (99, 61))``."""
    from colour.quality.cfi2017 import load_TCS_CIE2017

    msds = load_TCS_CIE2017(_shape())
    return tuple(str(x) for x in msds.labels), _frozen(_msds_to_array(msds).T)
