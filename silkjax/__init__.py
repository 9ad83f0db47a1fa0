"""silkjax: measure and reproduce the appearance of silk textiles.

Pure-functional JAX kernels and the data model. Submodules:

- :mod:`silkjax.colorimetry` — wavelength grid, spectra → XYZ → Lab, CIEDE2000, sRGB.
- :mod:`silkjax.camera` — the two-shot six-band camera model (comb filter, responses, noise).
- :mod:`silkjax.spectral` — sensitivity-free spectral calibration and estimation.
- :mod:`silkjax.photometric` — photometric-stereo normals, lights from a mirrored ball, height.
- :mod:`silkjax.geometry` — goniometer angles, unit vectors and the model's angles.
- :mod:`silkjax.reflectance` — the Torrance–Sparrow model (spectral and band forms).
- :mod:`silkjax.fit` — the per-pixel Levenberg–Marquardt fit of that model.
- :mod:`silkjax.synthetic` — synthetic observations with known ground truth.
- :mod:`silkjax.chart` — colour-chart patch extraction.
- :mod:`silkjax.datasets` — reference tables from colour-science on silkjax's grid.
- :mod:`silkjax.io` — the I/O edge (readers, writers); kernels never import it.
"""

from __future__ import annotations

__version__ = "0.1.0"

from silkjax import (  # noqa: E402
    camera,
    chart,
    colorimetry,
    datasets,
    fit,
    geometry,
    photometric,
    reflectance,
    spectral,
    synthetic,
)

__all__ = [
    "__version__",
    "camera",
    "chart",
    "colorimetry",
    "datasets",
    "fit",
    "geometry",
    "photometric",
    "reflectance",
    "spectral",
    "synthetic",
]
