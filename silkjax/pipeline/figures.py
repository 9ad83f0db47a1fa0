"""The report's figures for people: parameter maps with colour bars and units, the validity map
with every failed pixel visible and its code named, the sample's colours, and renders under
several illuminants side by side. Matplotlib (Agg backend), imported lazily."""

from __future__ import annotations

import functools
import math

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _roughness_unit(distribution: str) -> str:
    return "rad" if distribution == "gaussian" else "slope roughness, unitless"


def parameter_maps(
    path: str,
    P: dict[str, np.ndarray],
    *,
    distribution: str,
    result_names: tuple[str, ...],
    result_messages: tuple[str, ...],
) -> None:
    """One figure of the fitted maps, each with a colour bar, its values and units.

    α is shown on its own range (0 to its 99.5th percentile over valid pixels) so a dark silk is
    still seen; β, μ and the RMS residual span their 1st to 99th percentiles over the valid
    pixels (values outside are clipped to the ends of the bar, which says so). The validity map
    colours each result code; valid pixels are pale grey so every failed pixel stands out.
    """
    plt = _plt()
    import matplotlib.colors as mcolors

    valid = P["valid"].astype(bool)
    beta = P["beta"].mean(axis=-1) if P["beta"].ndim == 3 else P["beta"]
    panels = [
        ("α: diffuse weight (CIE Y of α·S)", P["alpha"], "gray", (0.0, None), "reflectance factor"),
        ("β: specular weight", beta, "viridis", None, "unitless"),
        (f"μ: roughness ({distribution})", P["mu"], "viridis", None, _roughness_unit(distribution)),
        ("RMS residual of the fit", P["rms"], "magma", None, "reflectance factor"),
    ]
    H, W = valid.shape
    fig, axes = plt.subplots(2, 3, figsize=(15, 9.6 * H / W + 1.2))
    for ax, (title, a, cmap, rng, unit) in zip(axes.ravel(), panels):
        good = a[valid & np.isfinite(a)]
        if rng is None:
            lo, hi = np.percentile(good, [1, 99]) if good.size else (0.0, 1.0)
        else:
            lo = rng[0]
            hi = np.percentile(good, 99.5) if good.size else 1.0
        hi = max(float(hi), float(lo) + 1e-9)
        im = ax.imshow(
            np.where(valid, a, np.nan), cmap=cmap, vmin=lo, vmax=hi, interpolation="nearest"
        )
        cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03, extend="both")
        cb.set_label(unit)
        ax.set_title(title, fontsize=10)
        ax.set_axis_off()
    # the validity map: one colour per result code, valid-and-successful pale grey
    codes = P["result"].astype(int)
    palette = ["#dddddd", "#ff8c00", "#d62728", "#1f77b4", "#9467bd", "#17becf", "#8c564b"]
    n = len(result_names)
    shown = np.where(valid & (codes == 0), 0, np.clip(codes, 0, n - 1))
    cmap = mcolors.ListedColormap(palette[:n])
    ax = axes[1, 1]
    ax.imshow(shown, cmap=cmap, vmin=-0.5, vmax=n - 0.5, interpolation="nearest")
    ax.set_title("validity: result code per pixel", fontsize=10)
    ax.set_axis_off()
    from matplotlib.patches import Patch

    counts = np.bincount(np.clip(codes, 0, n - 1).ravel(), minlength=n)
    handles = [
        Patch(color=palette[i], label=f"{i} {result_names[i]}: {counts[i]} px")
        for i in range(n)
        if counts[i] or i == 0
    ]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.02), fontsize=8, ncol=1)
    ax = axes[1, 2]
    ax.imshow(np.clip((P["normals"] + 1) / 2, 0, 1), interpolation="nearest")
    ax.set_title("normals as colour: (N+1)/2 → RGB (x right, y up, z out)", fontsize=10)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def colours_figure(path: str, colours, *, reference: str) -> None:
    """Per colour cluster of the sample: its mean diffuse spectrum with the 10–90 % spread, the
    swatch under each illuminant (adapted to the display white), CIELAB and the inconstancy."""
    plt = _plt()
    from silkjax.colorimetry import WAVELENGTHS

    cl = colours.clusters
    names = colours.illuminants
    fig, axes = plt.subplots(
        len(cl), 2, figsize=(13, 2.9 * len(cl) + 0.6), squeeze=False, width_ratios=(1.25, 1)
    )
    for j, c in enumerate(cl):
        ax = axes[j, 0]
        ax.fill_between(WAVELENGTHS, c.p10, c.p90, color="0.8", label="10–90 % of its pixels")
        ax.plot(
            WAVELENGTHS, c.mean, color=np.clip(c.srgb[reference], 0, 1) * 0.85, lw=2.2, label="mean"
        )
        ax.set_xlabel("wavelength (nm)")
        ax.set_ylabel("diffuse reflectance α·S")
        ax.set_xlim(400, 700)
        ax.set_ylim(0, max(0.05, float(c.p90.max()) * 1.15))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
        ax.set_title(f"colour {j + 1}: {100 * c.fraction:.1f} % of the valid pixels", fontsize=10)
        ax = axes[j, 1]
        for i, n in enumerate(names):
            ax.add_patch(plt.Rectangle((i, 0.45), 0.9, 0.55, color=np.clip(c.srgb[n], 0, 1)))
            L, a, b = c.lab[n]
            txt = f"{n}\nL* {L:.1f}\na* {a:.1f}\nb* {b:.1f}"
            if n != reference:
                txt += f"\nΔE00 {c.inconstancy[n]:.2f}"
            ax.text(i + 0.45, 0.4, txt, ha="center", va="top", fontsize=8)
        ax.set_xlim(-0.05, len(names))
        ax.set_ylim(-0.25, 1.02)
        ax.set_axis_off()
    fig.suptitle(
        f"The sample's colours (k-means in CIELAB under {reference}). Swatches: each illuminant, "
        f"adapted to the display white; ΔE00: colour inconstancy against {reference} after CAT02",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def cluster_map(path: str, colours, *, reference: str) -> None:
    """The cluster of each pixel, painted in the cluster's colour (failed pixels white)."""
    plt = _plt()

    lbl = colours.labels
    pal = np.array([np.clip(c.srgb[reference], 0, 1) for c in colours.clusters])
    img = np.ones(lbl.shape + (3,))
    img[lbl >= 0] = pal[lbl[lbl >= 0]]
    H, W = lbl.shape
    fig, ax = plt.subplots(figsize=(6, 6 * H / W + 0.5))
    ax.imshow(img, interpolation="nearest")
    ax.set_title("pixels by colour cluster (white: not valid)", fontsize=10)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def illuminant_strip(path: str, renders: dict[str, np.ndarray], caption: str) -> None:
    """Renders of the sample side by side, one per illuminant (display-encoded RGB in [0, 1])."""
    plt = _plt()

    n = len(renders)
    H, W = next(iter(renders.values())).shape[:2]
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.2 * H / W + 0.8), squeeze=False)
    for ax, (name, img) in zip(axes[0], renders.items()):
        ax.imshow(np.clip(img, 0, 1), interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.set_axis_off()
    fig.suptitle(caption, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


HEIGHTS_MAX = 512
"""The heights figure integrates the normals decimated to at most this many pixels a side."""


@functools.cache
def _heights_program():
    import jax

    from silkjax.photometric import height_from_normals

    def both(n, conf):
        return height_from_normals(n), height_from_normals(n, method="l1", confidence=conf)

    return jax.jit(both)


def _heights_fc_l1(n: np.ndarray, conf: np.ndarray):
    """Frankot–Chellappa and L1 heights of normals `n` ``(H, W, 3)`` with `conf` ``(H, W)``:
    one compiled program (eager JAX would compile each small operation once per run)."""
    return _heights_program()(n, conf)


def heights_data(normal_map: np.ndarray, valid: np.ndarray, *, step: int) -> dict:
    """What :func:`heights` draws, without drawing (no matplotlib: it may run in a thread):
    Frankot–Chellappa and L1 heights of the normals decimated to at most :data:`HEIGHTS_MAX`
    px a side, the total decimation ``step`` and the decimated shape."""
    # integrated at most HEIGHTS_MAX px a side: the figure shows each panel ~450 px wide, and
    # the L1 integration costs ~3x more CPU at 1024^2 than at 512^2 (20 s against 6.4 s)
    k = max(1, math.ceil(max(valid.shape) / HEIGHTS_MAX))
    n = np.ascontiguousarray(np.asarray(normal_map, np.float32)[::k, ::k])
    # failed pixels are filled from their neighbours
    conf = np.ascontiguousarray(np.asarray(valid, np.float32)[::k, ::k])
    fc, l1 = _heights_fc_l1(n, conf)
    return {
        "maps": {
            "Frankot–Chellappa": np.asarray(fc),
            "L1 (robust to outliers and steps)": np.asarray(l1),
        },
        "step": step * k,
        "shape": conf.shape,
    }


def heights(path: str, data: dict) -> None:
    """Height from the fitted normals by Frankot–Chellappa and by the outlier-robust L1
    integration (:func:`silkjax.photometric.height_from_normals`), side by side, with colour
    bars in pixels of the full-size map: `data` is :func:`heights_data` of the preview (its
    heights, the preview's decimation times their own, their shape)."""
    plt = _plt()
    H, W = data["shape"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5 * H / W + 0.8))
    for ax, (name, h) in zip(axes, data["maps"].items()):
        im = ax.imshow(np.asarray(h) * data["step"], cmap="cividis", interpolation="nearest")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03).set_label("height (px)")
        ax.set_title(f"height: {name}", fontsize=10)
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
