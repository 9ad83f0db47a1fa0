"""The sample's own colours: the fitted diffuse spectra grouped into threads, with CIELAB values
under several illuminants and each colour's inconstancy when the light changes.

What a conservator asks first of a digitised textile is *what colours are its threads*, and how
they shift between daylight and the gallery's lamps. The fit gives a diffuse spectrum α·S(λ) per
pixel; this module clusters those spectra by colour (k-means in CIELAB under D65, the number of
clusters chosen by the silhouette criterion), and reports per cluster:

- the mean spectrum and its spread (10th and 90th percentile per wavelength);
- CIELAB under each illuminant, relative to that illuminant's white;
- the colour inconstancy against the reference illuminant: ΔE00 between the colour under the
  reference and the colour under the other illuminant after CAT02 adaptation to the reference
  white (CIE 224:2017's colour-inconstancy definition with a von Kries transform). A dye with a
  large value looks a different colour under a museum LED than in daylight even after the eye has
  adapted: the metamerism a conservator must know about before choosing the lighting.

Pure NumPy/JAX arithmetic on arrays; no files are read or written here (the report stage writes
``colours.csv`` and the figure).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import numpy as np

from silkjax import datasets
from silkjax.colorimetry import (
    chromatic_adaptation_matrix,
    delta_e00,
    spectra_to_xyz,
    white_xyz,
    xyz_to_lab,
)
from silkjax.render import to_display

REFERENCE = "D65"
ILLUMINANTS = ("D65", "A", "TL84", "LED-B2", "LED-B3")
"""Illuminants reported by default: daylight, tungsten, the TL84 shop/office fluorescent (CIE F11)
and the two CIE phosphor-LED illuminants closest to museum lighting (LED-B2 ≈ 3000 K, LED-B3 ≈
4100 K)."""
SILHOUETTE_MIN = 0.5
"""A clustering is accepted only with a mean silhouette of at least this: the lower end of
Kaufman and Rousseeuw's (1990) "a reasonable structure has been found" (0.51–0.70; 0.26–0.50 is
"weak and could be artificial" — one Gaussian blob split in two scores about 0.35). Otherwise the
sample is reported as one colour. A value from the literature, not tuned on silkjax's data."""
MAX_CLUSTERS = 6
SAMPLE_PIXELS = 20_000
"""Pixels drawn (uniformly, fixed seed) for the clustering; every pixel is then labelled."""


@dataclass(frozen=True)
class Cluster:
    """One colour of the sample.

    **Fields:** `fraction` of the valid pixels; `mean`, `p10`, `p90` diffuse reflectance spectra
    ``(61,)`` (400–700 nm, 5 nm); `lab` CIELAB ``(3,)`` per illuminant name, relative to that
    illuminant's white; `inconstancy` ΔE00 per illuminant name against :data:`REFERENCE` after
    CAT02 adaptation (0 for the reference itself); `srgb` display colours ``(3,)`` in [0, 1] per
    illuminant, adapted to the display white (what the swatch shows).
    """

    fraction: float
    mean: np.ndarray
    p10: np.ndarray
    p90: np.ndarray
    lab: dict[str, np.ndarray]
    inconstancy: dict[str, float]
    srgb: dict[str, np.ndarray]


@dataclass(frozen=True)
class SampleColours:
    """The clusters (largest first), the per-pixel `labels` (same shape as the input mask, -1 where
    not valid), the `silhouette` score per tried number of clusters, and the `illuminants`."""

    clusters: tuple[Cluster, ...]
    labels: np.ndarray
    silhouette: dict[int, float]
    illuminants: tuple[str, ...]


def kmeans(
    x: np.ndarray, k: int, *, seed: int = 0, iters: int = 100
) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's k-means with k-means++ seeding on points ``x (P, D)``; returns centres ``(k, D)``
    and labels ``(P,)``. Deterministic for a given `seed`."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x, np.float64)
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min(((x[:, None, :] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        total = d2.sum()
        p = d2 / total if total > 0 else np.full(len(x), 1.0 / len(x))
        centres.append(x[rng.choice(len(x), p=p)])
    c = np.array(centres)
    labels = np.zeros(len(x), int)
    for _ in range(iters):
        labels_new = np.argmin(((x[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
        for j in range(k):
            if np.any(labels_new == j):
                c[j] = x[labels_new == j].mean(axis=0)
        if np.array_equal(labels_new, labels):
            break
        labels = labels_new
    return c, labels


def silhouette(x: np.ndarray, labels: np.ndarray) -> float:
    """Mean silhouette coefficient (Rousseeuw 1987) of a labelling of ``x (P, D)``; 0 for a
    single cluster."""
    if len(np.unique(labels)) < 2:
        return 0.0
    return _silhouette_of_distances(_distances(x), labels)


def _distances(x: np.ndarray) -> np.ndarray:
    """Euclidean distances ``(P, P)`` between the points ``x (P, D)``."""
    return np.sqrt(((x[:, None, :] - x[None]) ** 2).sum(-1))


def _silhouette_of_distances(d: np.ndarray, labels: np.ndarray) -> float:
    """:func:`silhouette` from the points' distance matrix `d` ``(P, P)`` (computed once for
    all the tried numbers of clusters)."""
    ks = np.unique(labels)
    if len(ks) < 2:
        return 0.0
    onehot = labels[:, None] == ks[None]  # (P, k)
    n = onehot.sum(axis=0)
    sums = d @ onehot  # (P, k): summed distance to each cluster's members
    own = np.searchsorted(ks, labels)
    n_own = n[own] - 1
    a = np.where(n_own > 0, sums[np.arange(len(d)), own] / np.maximum(n_own, 1), 0.0)
    other = np.where(onehot, np.inf, sums / n[None])
    b = other.min(axis=1)
    # a singleton's silhouette is 0
    s = np.where(n_own > 0, (b - a) / np.maximum(np.maximum(a, b), 1e-12), 0.0)
    return float(s.mean())


QUICK_COMPILE = {"xla_backend_optimization_level": 0}
"""XLA options for the report's one-off, straight-line programs (the clusters' tables, a sample
pixel's fit curve, the colour conversions and renders of the preview maps): their time is mostly
LLVM's optimisation at compile time. Measured: a render of a 1024^2 preview runs as fast at this
level (its matrix products are library calls) and compiles 0.5 s sooner. Not for iterative
solvers (the L1 height integration runs ~3x slower at this level)."""


@functools.partial(jax.jit, compiler_options=QUICK_COMPILE)
def _lab(S, E, cm):
    """CIELAB of spectra ``S (P, 61)`` under `E`, relative to its white: one compiled program."""
    return xyz_to_lab(spectra_to_xyz(S, E, cm), white_xyz(E, cm))


@functools.partial(jax.jit, compiler_options=QUICK_COMPILE)
def _tables(S, Es, cm):
    """For spectra ``S (k, 61)`` under illuminants ``Es (I, 61)`` (the reference first): CIELAB
    ``(I, k, 3)``, the inconstancy ΔE00 ``(I, k)`` against ``Es[0]`` after CAT02, and display
    sRGB ``(I, k, 3)`` adapted to the display white. One compiled program for all of it (eager
    JAX would compile each small operation)."""
    w_ref = white_xyz(Es[0], cm)

    def per(E):
        w = white_xyz(E, cm)
        xyz = spectra_to_xyz(S, E, cm)
        adapted = xyz @ chromatic_adaptation_matrix(w, w_ref, transform="cat02").T
        return xyz_to_lab(xyz, w), xyz_to_lab(adapted, w_ref), to_display(xyz, w)

    lab, adapted_lab, rgb = jax.vmap(per)(Es)
    return lab, delta_e00(adapted_lab, lab[0][None]), rgb


def _lab_tables(spectra: np.ndarray, illuminants: tuple[str, ...]):
    """Per illuminant name: CIELAB, inconstancy against the reference, display sRGB."""
    Es = np.stack([datasets.illuminant(n) for n in illuminants]).astype(np.float32)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    lab, incon, rgb = (np.asarray(a) for a in _tables(f32(spectra), Es, f32(datasets.cmfs())))
    return (
        {n: lab[i] for i, n in enumerate(illuminants)},
        {n: incon[i] for i, n in enumerate(illuminants)},
        {n: rgb[i] for i, n in enumerate(illuminants)},
    )


def sample_colours(
    spectra: np.ndarray,
    valid: np.ndarray,
    *,
    illuminants: tuple[str, ...] = ILLUMINANTS,
    max_clusters: int = MAX_CLUSTERS,
    seed: int = 0,
) -> SampleColours:
    """Cluster the valid pixels' diffuse spectra by colour and describe each cluster.

    **Arguments:**

    - `spectra`: diffuse reflectance α·S per pixel, shape ``(..., 61)`` (400–700 nm, 5 nm).
    - `valid`: boolean mask of the pixels to use, shape ``spectra.shape[:-1]``.
    - `illuminants`: names for :func:`silkjax.datasets.illuminant`; :data:`REFERENCE` is always
      included first.
    - `max_clusters`: the most clusters tried (2 … `max_clusters`; one cluster when no labelling
      reaches :data:`SILHOUETTE_MIN`).

    **Returns:** a :class:`SampleColours`. Raises ``ValueError`` when no pixel is valid.
    """
    S = np.asarray(spectra, np.float32)
    mask = np.asarray(valid, bool)
    if mask.shape != S.shape[:-1] or S.shape[-1] != 61:
        raise ValueError(
            f"sample_colours: `spectra` must be (..., 61) and `valid` its leading shape, got "
            f"{S.shape} and {mask.shape}"
        )
    flat = S[mask]
    if flat.shape[0] == 0:
        raise ValueError("sample_colours: no valid pixel to take the colours from")
    illuminants = (REFERENCE,) + tuple(i for i in illuminants if i != REFERENCE)
    E = np.asarray(datasets.illuminant(REFERENCE), np.float32)
    lab_all = np.asarray(_lab(flat, E, np.asarray(datasets.cmfs(), np.float32)), np.float64)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(flat), min(len(flat), SAMPLE_PIXELS), replace=False)
    x = lab_all[pick]
    sil_pick = pick[: min(len(pick), 1500)]  # the silhouette is O(n^2): a fixed sub-sample
    scores: dict[int, float] = {}
    best_k, best_c = 1, lab_all[pick].mean(axis=0, keepdims=True)
    lab_s = lab_all[sil_pick]
    d_s = _distances(lab_s) if len(x) > 2 else None
    for k in range(2, max(2, max_clusters) + 1):
        if len(x) <= k:
            break
        c, _ = kmeans(x, k, seed=seed)
        lbl = np.argmin(((lab_s[:, None] - c[None]) ** 2).sum(-1), axis=1)
        scores[k] = _silhouette_of_distances(d_s, lbl)
        if scores[k] >= SILHOUETTE_MIN and scores[k] > scores.get(best_k, -1.0):
            best_k, best_c = k, c
    labels_flat = np.argmin(((lab_all[:, None] - best_c[None]) ** 2).sum(-1), axis=1)
    sizes = np.bincount(labels_flat, minlength=best_k)
    order = np.argsort(-sizes)
    remap = np.empty(best_k, int)
    remap[order] = np.arange(best_k)
    labels_flat = remap[labels_flat]
    means, p10, p90, fractions = [], [], [], []
    for j in range(best_k):
        member = flat[labels_flat == j]
        means.append(member.mean(axis=0))
        # one partition for both, along contiguous rows (the same values as along axis 0)
        lo, hi = np.percentile(np.ascontiguousarray(member.T), [10, 90], axis=1)
        p10.append(lo)
        p90.append(hi)
        fractions.append(len(member) / len(flat))
    lab, incon, srgb = _lab_tables(np.array(means, np.float32), illuminants)
    clusters = tuple(
        Cluster(
            fraction=float(fractions[j]),
            mean=np.asarray(means[j]),
            p10=np.asarray(p10[j]),
            p90=np.asarray(p90[j]),
            lab={n: lab[n][j] for n in illuminants},
            inconstancy={n: float(incon[n][j]) for n in illuminants},
            srgb={n: srgb[n][j] for n in illuminants},
        )
        for j in range(best_k)
    )
    labels = np.full(mask.shape, -1, int)
    labels[mask] = labels_flat
    return SampleColours(clusters, labels, scores, illuminants)


def colours_csv(colours: SampleColours) -> str:
    """The clusters as CSV text: one row per cluster, CIELAB per illuminant, ΔE00 inconstancy per
    illuminant, then the mean spectrum at 400–700 nm."""
    from silkjax.colorimetry import WAVELENGTHS

    names = colours.illuminants
    head = ["cluster", "pixel_fraction"]
    for n in names:
        head += [f"L_{n}", f"a_{n}", f"b_{n}"]
    head += [f"dE00_{n}_vs_{REFERENCE}" for n in names if n != REFERENCE]
    head += [f"S{int(w)}" for w in WAVELENGTHS]
    rows = [",".join(head)]
    for j, c in enumerate(colours.clusters):
        v = [str(j + 1), f"{c.fraction:.4f}"]
        for n in names:
            v += [f"{x:.2f}" for x in c.lab[n]]
        v += [f"{c.inconstancy[n]:.2f}" for n in names if n != REFERENCE]
        v += [f"{x:.4f}" for x in c.mean]
        rows.append(",".join(v))
    return "\n".join(rows) + "\n"
