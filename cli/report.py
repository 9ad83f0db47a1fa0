"""Plain-text tables for the CLI."""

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
