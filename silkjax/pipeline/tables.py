"""Plain-text tables: the fit summary, a spectral calibration's metrics (the command line prints
them; the report embeds them)."""

from __future__ import annotations


def table(header: list[str], rows: list[list[str]]) -> str:
    """A fixed-width text table."""
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    line = lambda r: "  ".join(str(x).rjust(w) for x, w in zip(r, widths))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def calibration_table(cal) -> str:
    """The leave-one-out metrics of a spectral calibration."""
    rows = [
        ["bands", str(cal.n_bands)],
        ["feature order", str(cal.degree)],
        ["basis vectors", str(cal.n_basis)],
        ["ridge", f"{float(cal.ridge):.3g}"],
        ["LOO RMSE", f"{float(cal.loo_rmse):.4f}"],
        ["LOO RMSE with noise", f"{float(cal.loo_rmse_noisy):.4f}"],
        ["LOO GFC", f"{float(cal.loo_gfc):.4f}"],
        ["LOO mean dE00 (D65)", f"{float(cal.loo_delta_e):.3f}"],
    ]
    return table(["leave-one-out", "value"], rows)


def summary_table(summary: dict) -> str:
    """The summary of :func:`silkjax.pipeline.fit_capture` as a text table."""
    rows = [
        ["pixels", f"{summary['pixels']}"],
        ["valid", f"{summary['valid_pixels']} ({100 * summary['valid_fraction']:.1f} %)"],
    ]
    for k, v in summary["results"].items():
        rows.append([f"result: {k}", str(v)])
    m = summary["median"]
    rows += [
        ["median alpha", f"{m['alpha']:.3f}"],
        ["median beta", f"{m['beta']:.3f}"],
        ["median mu", f"{m['mu']:.3f}"],
        ["median RMS residual", f"{m['rms']:.4f}"],
        ["lights", summary["lights"]["source"]],
    ]
    for k, v in summary.get("timings_s", {}).items():
        rows.append([f"time: {k}", f"{v:.1f} s"])
    return table(["fit", "value"], rows)
