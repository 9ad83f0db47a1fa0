"""The fit report speaks to people: the sample's own colours against the synthetic truth, every
figure present, the paper cited by name."""

import numpy as np

from silkjax.colorimetry import delta_e00
from silkjax.io.synthetic import read_truth
from silkjax.pipeline import colours


def test_report_recovers_the_threads_colours(synthetic_capture, synthetic_fit):
    out, _summary, _lines = synthetic_fit
    truth = read_truth(synthetic_capture)
    rows = (out / "colours.csv").read_text().splitlines()
    head = rows[0].split(",")
    table = [dict(zip(head, r.split(","))) for r in rows[1:]]
    # a satin of two dyes: two colours, each the colour of one thread within a small ΔE00
    assert len(table) == 2
    want = []
    for t in (0, 1):
        on = truth["thread"] == t
        mean = truth["diffuse"][on].mean(axis=0)
        lab, incon, _ = colours._lab_tables(mean[None].astype(np.float32), colours.ILLUMINANTS)
        want.append((on.mean(), lab, incon))
    for row in table:
        got = np.array([float(row[f"{c}_D65"]) for c in "Lab"])
        dE = [float(delta_e00(got, w[1]["D65"][0])) for w in want]
        t = int(np.argmin(dE))
        assert dE[t] < 3.0, (row["cluster"], dE)  # the fit's own dE00 budget is about 1.5
        frac, _lab, incon = want[t]
        assert abs(float(row["pixel_fraction"]) - frac) < 0.03
        # the colour inconstancy under tungsten light: the truth dye's, within 0.5 dE00
        assert abs(float(row["dE00_A_vs_D65"]) - float(incon["A"][0])) < 0.5
    html = (out / "report.html").read_text()
    assert "Estimation of Reflection Properties of Silk Textile with Multi-band Camera" in html
    assert "The sample's colours" in html and "colours.csv" in html
    for name in (
        "parameter_maps.png",
        "colours.png",
        "clusters.png",
        "illuminants.png",
        "fit_curves.png",
        "chart_spectra.png",
        "needle_map.png",
    ):
        assert (out / "previews" / name).stat().st_size > 5000, name
        assert f'src="previews/{name}"' in html, name
