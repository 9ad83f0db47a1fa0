"""The report stage: PNG previews, a rendered sRGB preview, figures and ``report.html``.

Figures are drawn with matplotlib (Agg backend), imported lazily.
"""

from __future__ import annotations

import functools
import html
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from silkjax.io.images import write_image
from silkjax.pipeline import colours, figures
from silkjax.pipeline.maps import RESULT_NAMES, result_message


@functools.partial(jax.jit, compiler_options=colours.QUICK_COMPILE)
def _diffuse_srgb(coefficients, mean, basis, illuminant, cmfs):
    """Display sRGB of the diffuse spectra ``mean + coefficients @ basis.T`` under `illuminant`,
    adapted to its white, as one compiled program (eager JAX would compile each small operation
    once per run)."""
    from silkjax.colorimetry import spectra_to_xyz, white_xyz
    from silkjax.render import to_display

    S = mean + coefficients @ basis.T
    return to_display(spectra_to_xyz(S, illuminant, cmfs), white_xyz(illuminant, cmfs))


@functools.partial(jax.jit, static_argnames="distribution", compiler_options=colours.QUICK_COMPILE)
def _model_curve(N, L, V, diffuse, beta, mu, n, distribution):
    """Facet angle φ (deg) ``(V,)`` and the fitted model's band values ``(V, B)`` of one pixel
    with normal `N` under lights `L` and views `V`: one compiled program, the same for every
    sample pixel."""
    from silkjax.geometry import geometry
    from silkjax.reflectance import band_reflectance

    g = geometry(N[None], L, V)
    model = band_reflectance(g, diffuse[None], beta[None], mu, n, distribution=distribution)
    return jnp.degrees(g.phi), model


@functools.partial(jax.jit, static_argnames="adaptation", compiler_options=colours.QUICK_COMPILE)
def _render(maps, light_deg, view_deg, illuminant, cmfs, adaptation):
    """:func:`silkjax.render.render` with the light and view given as (θ, φ) degrees ``(2,)``,
    compiled with :data:`colours.QUICK_COMPILE`."""
    from silkjax import render
    from silkjax.geometry import direction

    light, view = (direction(*jnp.radians(a)) for a in (light_deg, view_deg))
    return render.render(maps, light, view, illuminant, cmfs, adaptation=adaptation)


def render_preview(
    P: dict,
    cal,
    cap,
    settings,
    light=(30.0, 0.0),
    view=(0.0, 0.0),
    *,
    illuminant: np.ndarray | None = None,
    adaptation: str = "cat02",
) -> np.ndarray:
    """sRGB render of the fitted maps with :func:`silkjax.render.render` (eq. 1 under
    `illuminant`, default the dataset's, then `adaptation` to the display white); a per-band β
    renders as its band mean."""
    from silkjax import datasets, render

    beta = P["beta"].mean(axis=-1) if P["beta"].ndim == 3 else P["beta"]
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    maps = render.RenderMaps(
        f(P["coefficients"]),
        f(beta),
        f(P["mu"]),
        f(P["n"]),
        f(P["normals"]),
        f(cal.mean),
        f(cal.basis),
        distribution=settings.distribution,
    )
    E = f(cap.illuminant_spectrum if illuminant is None else illuminant)
    return np.asarray(
        _render(maps, f(light), f(view), E, f(datasets.cmfs()), adaptation=adaptation)
    )


def _cmap(a, name="viridis", lo=None, hi=None):
    import matplotlib

    lo = np.nanpercentile(a, 1) if lo is None else lo
    hi = np.nanpercentile(a, 99) if hi is None else hi
    x = np.clip((a - lo) / max(hi - lo, 1e-12), 0, 1)
    return matplotlib.colormaps[name](x)[..., :3]


def _alpha_top(P) -> float:
    """α's 99.5th percentile over the valid pixels: the white of alpha.png, so a dark silk is
    seen (α is a reflectance factor; dyed silk is often below 0.1)."""
    a = P["alpha"][P["valid"].astype(bool)]
    return max(float(np.percentile(a, 99.5)) if a.size else 1.0, 1e-6)


def write_previews(out, P, cal, cap, settings) -> dict[str, str]:
    from silkjax import datasets

    d = os.path.join(out, "previews")
    os.makedirs(d, exist_ok=True)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    E, cm = f32(cap.illuminant_spectrum), f32(datasets.cmfs())
    codes = np.array(
        [[0.2, 0.7, 0.3], [0.95, 0.6, 0.1], [0.8, 0.1, 0.1], [0.3, 0.5, 0.9], [0.6, 0.2, 0.7]]
    )
    beta = P["beta"] if P["beta"].ndim == 2 else P["beta"]
    beta = beta.mean(axis=-1) if beta.ndim == 3 else beta
    imgs = {
        "render.png": render_preview(P, cal, cap, settings),
        "diffuse_srgb.png": np.asarray(
            _diffuse_srgb(f32(P["coefficients"]), f32(cal.mean), f32(cal.basis), E, cm)
        ),
        "alpha.png": np.repeat(np.clip(P["alpha"] / _alpha_top(P), 0, 1)[..., None], 3, axis=2),
        "beta.png": _cmap(beta),
        "mu.png": _cmap(P["mu"]),
        "normals.png": (P["normals"] + 1) / 2,
        "rms.png": _cmap(P["rms"], "magma"),
        # valid pixels pale grey, every failed pixel in its code's colour
        "valid.png": np.where(
            (P["valid"].astype(bool) & (P["result"].astype(int) == 0))[..., None],
            0.87,
            codes[np.clip(P["result"].astype(int), 0, len(codes) - 1)],
        ),
    }
    paths = {}
    for name, img in imgs.items():
        p = os.path.join(d, name)
        write_image(p, np.clip(img, 0, 1), bits=8, force=True)
        paths[name] = p
    return paths


def _fig_fit_curves(path, maps, ctx, cap, settings) -> bool:
    """Observed band values of sample pixels against the facet angle, with the fitted model
    (the source paper's Fig. 6b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    P, step = maps.preview, maps.step
    picks = sorted(maps.obs)
    if not picks:
        return False
    fig, axes = plt.subplots(2, 3, figsize=(12, 7.2), sharey=False)
    colors = ["tab:red", "tab:green", "tab:blue", "salmon", "lightgreen", "lightblue"]
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    for ax, i in zip(axes.ravel(), picks):
        yy, xx = ctx.sample_pixels[i]
        py, px = yy // step, xx // step
        # parameters at the preview pixel nearest to the picked one
        py, px = min(py, P["alpha"].shape[0] - 1), min(px, P["alpha"].shape[1] - 1)
        o = maps.obs[i]
        phi, model = _model_curve(
            f32(P["normals"][py, px]),
            f32(ctx.L),
            f32(ctx.V),
            f32(P["diffuse"][py, px]),
            f32(np.atleast_1d(P["beta"][py, px])),
            f32(P["mu"][py, px]),
            f32(P["n"][py, px]),
            distribution=settings.distribution,
        )
        phi, model = np.asarray(phi), np.asarray(model)
        order = np.argsort(phi)
        for b, color in zip(range(o["y"].shape[1]), colors):
            used = o["w"][:, b] > 0
            ax.plot(phi[order], model[order, b], "_", color=color, ms=9, mew=1.5)
            ax.plot(phi[used], o["y"][used, b], "o", ms=3, color=color)
            ax.plot(phi[~used], o["y"][~used, b], "x", ms=4, color=color)
        ax.set_title(f"pixel (row {yy}, col {xx})", fontsize=9)
        ax.set_xlabel("facet angle φ (deg)")
        ax.set_ylabel("reflectance factor")
        ax.grid(alpha=0.3)
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color=c, marker="o", ls="", label=band) for band, c in zip(cap.bands, colors)
    ] + [
        Line2D([], [], color="k", marker="o", ls="", ms=3, label="observed"),
        Line2D([], [], color="k", marker="x", ls="", label="saturated / dropped"),
        Line2D([], [], color="k", marker="_", ls="", ms=9, label="fitted model"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8)
    fig.suptitle("Observed band values and the fitted model per view, for six sample pixels")
    # fixed margins (inches / figure size) instead of tight_layout: the same layout without
    # drawing the figure twice
    fig.subplots_adjust(
        left=0.07, right=0.99, bottom=0.05 + 0.55 / 7.2, top=1 - 0.75 / 7.2, wspace=0.3, hspace=0.35
    )
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def _fig_chart(path, chart_info, cal) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from silkjax.colorimetry import WAVELENGTHS

    if chart_info is None:
        return False
    n = len(chart_info.names)
    cols = 6
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(13, 2.0 * rows), sharex=True, sharey=True)
    for k, ax in enumerate(np.atleast_1d(axes).ravel()):
        if k >= n:
            ax.set_axis_off()
            continue
        ax.plot(WAVELENGTHS, chart_info.reference[k], "k-", lw=1.5)
        ax.plot(WAVELENGTHS, chart_info.estimated[k], "-", color="tab:blue", lw=1.2)
        ax.set_title(chart_info.names[k], fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.grid(alpha=0.3)
    fig.suptitle(
        "Chart patches: reference (black, spectrophotometer) and estimated from the camera (blue);"
        f" leave-one-out mean ΔE00 {float(cal.loo_delta_e):.2f}"
    )
    fig.supxlabel("wavelength (nm)")
    fig.supylabel("spectral reflectance factor")
    h = 2.0 * rows  # fixed margins in inches: the tight layout without a second drawing
    fig.subplots_adjust(
        left=0.06, right=0.99, bottom=0.7 / h, top=1 - 0.75 / h, wspace=0.08, hspace=0.3
    )
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _fig_hist(path, maps) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = maps.samples
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, k, label in zip(axes, ("rms", "beta", "mu"), ("RMS residual", "β", "μ")):
        a = s[k]
        if a.size:
            ax.hist(a, bins=60, color="tab:blue")
        ax.set_xlabel(label)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("valid pixels")
    fig.suptitle("Residuals and parameters over the valid pixels")
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.6 / 3.6, top=1 - 0.5 / 3.6, wspace=0.18)
    fig.savefig(path, dpi=100)
    plt.close(fig)


NEEDLES = 28
"""Needles along the longer side of the needle map: enough to read the weave, few enough to see
each one."""
PAPER = (
    "K. Mochizuki, N. Tanaka and H. Morikawa, \u201cEstimation of Reflection Properties of Silk "
    "Textile with Multi-band Camera\u201d (Shinshu University)"
)
"""The source paper whose model (eq. 1) and figures the report follows."""


def _illuminant_renders(P, cal, cap, settings) -> dict[str, np.ndarray]:
    """Thumbnails (at most 256 px a side) rendered under the museum illuminants, adapted to the
    display white, and tungsten without adaptation (the lamp's colour as a camera sees it):
    JAX only (no matplotlib), so it may run in a thread."""
    from silkjax import datasets

    s = max(1, -(-max(P["alpha"].shape) // 256))
    T = {k: v[::s, ::s] for k, v in P.items()}
    renders = {
        name: render_preview(T, cal, cap, settings, illuminant=datasets.illuminant(name))
        for name in colours.ILLUMINANTS
    }
    renders["A, not adapted"] = render_preview(
        T, cal, cap, settings, illuminant=datasets.illuminant("A"), adaptation="none"
    )
    return renders


def _fig_illuminants(path, renders: dict[str, np.ndarray]) -> None:
    """The :func:`_illuminant_renders` side by side."""
    figures.illuminant_strip(
        path,
        renders,
        "The fitted sample rendered under each illuminant (light at 30°, camera on the normal), "
        "adapted to the display white (CAT02); last: tungsten without adaptation",
    )


def _sample_colours(P, cal):
    """The sample's colour clusters (:func:`colours.sample_colours`) of the preview's diffuse
    spectra, or ``None`` without a valid pixel (NumPy and JAX: may run in a thread)."""
    if not P["valid"].any():
        return None
    S = np.asarray(cal.mean) + np.asarray(P["coefficients"]) @ np.asarray(cal.basis).T
    return colours.sample_colours(S, P["valid"].astype(bool))


REPORT_THREADS = 2
"""Threads that compute the report's data (previews, renders, heights, colour clusters: JAX,
NumPy and PNG encoding release the GIL) while this thread draws the matplotlib figures."""


def _draw_figures(out, figs, P, maps, cal, cap, ctx, chart_info, jobs, checkpoint):
    """The report's figures, in this thread; `jobs` hold the data computed in the pool.
    Returns the sample's colours (or ``None``) and whether the fit-curve and chart figures
    were drawn."""
    from silkjax.pipeline import plots

    H, W = P["alpha"].shape
    settings = ctx.settings
    plots.needle_map(
        os.path.join(figs, "needle_map.png"),
        P["normals"],
        np.ones(P["alpha"].shape, bool),
        step=max(2, round(max(H, W) / NEEDLES)),
        title=f"needle map: fitted normals projected on the sample plane (one in "
        f"{max(2, round(max(H, W) / NEEDLES)) * maps.step} px)",
    )
    figures.parameter_maps(
        os.path.join(figs, "parameter_maps.png"),
        P,
        distribution=settings.distribution,
        result_names=RESULT_NAMES,
        result_messages=tuple(result_message(i) for i in range(len(RESULT_NAMES))),
    )
    jobs["previews"].result()
    if checkpoint is not None:
        checkpoint("report:previews")
    sample = jobs["colours"].result()
    if sample is not None:
        with open(os.path.join(out, "colours.csv"), "w") as f:
            f.write(colours.colours_csv(sample))
        figures.colours_figure(
            os.path.join(figs, "colours.png"), sample, reference=colours.REFERENCE
        )
        figures.cluster_map(os.path.join(figs, "clusters.png"), sample, reference=colours.REFERENCE)
    _fig_illuminants(os.path.join(figs, "illuminants.png"), jobs["renders"].result())
    figures.heights(os.path.join(figs, "heights.png"), data=jobs["heights"].result())
    have_curves = _fig_fit_curves(os.path.join(figs, "fit_curves.png"), maps, ctx, cap, settings)
    have_chart = _fig_chart(os.path.join(figs, "chart_spectra.png"), chart_info, cal)
    _fig_hist(os.path.join(figs, "histograms.png"), maps)
    if checkpoint is not None:
        checkpoint("report:figures")
    return sample, have_curves, have_chart


def write_report(
    out, cap, cal, chart_info, maps, lights, reg, scan, summary, ctx, checkpoint=None, *, rect=None
) -> str:
    from concurrent.futures import ThreadPoolExecutor

    from silkjax.pipeline import reflection as _reflection
    from silkjax.pipeline.tables import calibration_table

    figs = os.path.join(out, "previews")
    os.makedirs(figs, exist_ok=True)
    P = maps.preview
    settings = ctx.settings
    with ThreadPoolExecutor(REPORT_THREADS) as pool:
        # the data of the figures computed beside them (each figure the same as computed in
        # turn); matplotlib only in this thread, the figures drawn in their old order
        jobs = {
            "previews": pool.submit(write_previews, out, P, cal, cap, settings),
            "colours": pool.submit(_sample_colours, P, cal),
            "heights": pool.submit(figures.heights_data, P["normals"], P["valid"], step=maps.step),
            "renders": pool.submit(_illuminant_renders, P, cal, cap, settings),
        }
        try:
            sample, have_curves, have_chart = _draw_figures(
                out, figs, P, maps, cal, cap, ctx, chart_info, jobs, checkpoint
            )
        except BaseException:
            for j in jobs.values():
                j.cancel()
            raise
    esc = html.escape
    rows = "".join(
        f"<tr><td>{esc(k)}</td><td>{esc(str(v))}</td></tr>"
        for k, v in [
            ("sample", summary["sample"]),
            ("size", f"{summary['size'][1]} x {summary['size'][0]} px"),
            ("views", summary["views"]),
            ("bands", ", ".join(summary["bands"])),
            (
                "valid pixels",
                f"{summary['valid_pixels']} of {summary['pixels']} ({100 * summary['valid_fraction']:.1f} %)",
            ),
            (
                "median alpha / beta / mu",
                " / ".join(f"{summary['median'][k]:.3f}" for k in ("alpha", "beta", "mu")),
            ),
            ("median RMS residual", f"{summary['median']['rms']:.4f}"),
            ("lights", summary["lights"]["source"]),
            ("registration", summary.get("registration_note", "")),
        ]
    )
    res = "".join(
        f"<tr><td>{esc(n)}</td><td>{summary['results'][n]}</td><td>{esc(result_message(i))}</td></tr>"
        for i, n in enumerate(RESULT_NAMES)
    )
    light_rows = "".join(
        f"<tr><td>{k}</td><td>{d:.2f}</td><td>{p}</td></tr>"
        for k, (d, p) in enumerate(
            zip(
                lights.deviation_deg,
                [f"{p:.1f}" for p in lights.precision_deg] or ["–"] * len(lights.deviation_deg),
            )
        )
    )
    sat = sorted(scan.frames.values(), key=lambda r: -r["saturated_fraction"])[:8]
    sat_rows = "".join(
        f"<tr><td>{esc(r['file'])}</td><td>{r['kind']}</td><td>{100 * r['saturated_fraction']:.2f} %</td></tr>"
        for r in sat
    )
    img = lambda name, w=420: f'<img src="previews/{name}" width="{w}">'  # noqa: E731
    if sample is not None:
        head = "".join(f"<th>L*a*b* {esc(n)}</th>" for n in sample.illuminants) + "".join(
            f"<th>ΔE00 {esc(n)}</th>" for n in sample.illuminants if n != colours.REFERENCE
        )
        crow = "".join(
            f"<tr><td>{j + 1}</td><td>{100 * c.fraction:.1f} %</td>"
            + "".join(
                f"<td>{' '.join(f'{x:.1f}' for x in c.lab[n])}</td>" for n in sample.illuminants
            )
            + "".join(
                f"<td>{c.inconstancy[n]:.2f}</td>"
                for n in sample.illuminants
                if n != colours.REFERENCE
            )
            + "</tr>"
            for j, c in enumerate(sample.clusters)
        )
        colour_html = f"""<p>The fitted diffuse spectra α·S(λ) grouped by colour
(k-means in CIELAB under {colours.REFERENCE}; {len(sample.clusters)} colour(s) by the silhouette
criterion). CIELAB under each illuminant is relative to that illuminant's white. ΔE00 is the colour
inconstancy: how far the colour moves from its {colours.REFERENCE} appearance under the other lamp
after the eye has adapted (CAT02) — above about 1–2 a viewer sees the change. Also in
<code>colours.csv</code> (with the mean spectra).</p>
<table><tr><th>colour</th><th>pixels</th>{head}</tr>{crow}</table>
<p>{img("colours.png", 1100)}</p><p>{img("clusters.png", 360)}</p>"""
    else:
        colour_html = "<p>No valid pixel: no colours to report.</p>"
    perspective_html = ""
    if rect is not None:  # a perspective capture: registration and rectification
        from silkjax.pipeline.rectification import report_section

        perspective_html = report_section(out, rect)
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>silkjax fit: {esc(cap.name)}</title>
<style>body{{font-family:sans-serif;max-width:1300px;margin:auto}} td,th{{padding:2px 10px}}
table{{border-collapse:collapse}} tr:nth-child(even){{background:#f3f3f3}} img{{margin:4px}}</style></head><body>
<h1>silkjax fit: {esc(cap.name)}</h1>
<p>Dataset <code>{esc(cap.root)}</code>. Maps in this folder: {esc(", ".join(summary["outputs"]))}.
The reflection model is eq. 1 of {esc(PAPER)}: a diffuse term α·S(λ) and a Torrance–Sparrow
specular term (weight β, roughness μ, Fresnel with index n); figures marked “cf.” follow that
paper's.</p>
<h2>Summary</h2><table>{rows}</table>
<h3>Result codes</h3><table><tr><th>code</th><th>pixels</th><th>meaning / what to do</th></tr>{res}</table>
<h2>The sample's colours</h2>{colour_html}
<h2>Renders</h2><p>{img("render.png")}{img("diffuse_srgb.png")}<br>Left: eq. 1 rendered with the fitted maps,
light at 30°, camera on the normal, under {esc(cap.illuminant)} (sRGB). Right: the diffuse reflectance alone.</p>
<p>{img("illuminants.png", 1250)}</p>
<h2>Parameter maps and validity</h2><p>{img("parameter_maps.png", 1250)}</p>
<p>Not-valid pixels are blank in the parameter maps and coloured by their result code in the validity
map (the table above says what each code means and what to do).</p>
<h2>Fit curves of sample pixels (cf. the paper's Fig. 6b)</h2>
{img("fit_curves.png", 1100) if have_curves else "<p>no sample pixels</p>"}
<h2>Spectral calibration (cf. the paper's Fig. 6a)</h2>
<pre>{esc(calibration_table(cal))}</pre>
{img("chart_spectra.png", 1100) if have_chart else "<p>calibration loaded from a file</p>"}
<h2>Normals (cf. the paper's Fig. 7)</h2><p>{img("needle_map.png", 560)}{img("normals.png")}</p>
<p>{img("heights.png", 1000)}<br>Height integrated from the normals (relative: the surface's
relief, not its distance): Frankot–Chellappa, and an L1 integration that keeps outlier normals and
height steps (thread edges) local.</p>
<h2>Residual and parameter histograms</h2><p>{img("histograms.png", 1100)}</p>
{_reflection.report_section(out, cap, settings)}
{perspective_html}
<h2>Lights</h2><p>Source: {esc(lights.source)}.</p><table><tr><th>light</th><th>deviation from nominal (deg)</th><th>ball's precision (deg, 1 px)</th></tr>{light_rows}</table>
<h2>Most saturated frames</h2><table><tr><th>file</th><th>kind</th><th>saturated pixels</th></tr>{sat_rows}</table>
</body></html>"""
    path = os.path.join(out, "report.html")
    with open(path, "w") as f:
        f.write(doc)
    return path
