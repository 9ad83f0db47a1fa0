"""Readers: good files read right, every bad file names the file, line and column."""

import colour
import numpy as np
import pytest

from silkjax import datasets
from silkjax.colorimetry import WAVELENGTHS
from silkjax.io import DataError
from silkjax.io.spectra import (
    match_patches,
    read_cgats,
    read_responses_csv,
    read_spectra,
    read_spectra_csv,
    write_responses_csv,
    write_spectra_csv,
)


def _write(path, text):
    path.write_text(text)
    return path


def test_csv_round_trip(tmp_path):
    names, cc = datasets.colorchecker()
    p = tmp_path / "cc.csv"
    write_spectra_csv(p, names, cc)
    t = read_spectra_csv(p)
    assert t.names == names and t.scale == 1.0
    np.testing.assert_allclose(t.values, cc, atol=1e-6)
    with pytest.raises(FileExistsError, match="cc.csv: exists"):
        write_spectra_csv(p, names, cc)


def test_csv_on_another_grid_is_resampled_by_colour(tmp_path):
    """colour-science's own CSV writer, 10 nm from 380 to 780 nm, in percent."""
    names, cc = datasets.colorchecker()
    shape = colour.SpectralShape(380, 780, 10)
    sds = {
        n: colour.SDS_COLOURCHECKERS["ColorChecker N Ohta"][n].copy().align(shape) * 100
        for n in names[:5]
    }
    p = tmp_path / "ten.csv"
    colour.write_sds_to_csv_file(sds, str(p))
    t = read_spectra(p)
    assert sorted(t.names) == sorted(names[:5]) and t.scale == 0.01 and t.values.shape == (5, 61)
    for n, v in zip(t.names, t.values):
        np.testing.assert_allclose(v, cc[names.index(n)], atol=0.01)


BAD_CSV = [
    (
        "wavelength_nm,a,b\n420,0.1,0.2\n700,0.1,0.2\n",
        r"bad\.csv: wavelength range 420–700 nm does not cover 400–700 nm",
    ),
    ("wavelength_nm,a,a\n400,0.1,0.2\n700,0.1,0.2\n", r"bad\.csv:1: duplicate sample name 'a'"),
    (
        "wavelength_nm,a,b\n400,0.1,nan\n700,0.1,0.2\n",
        r"bad\.csv:2: column 'b' = 'nan' is not finite",
    ),
    (
        "wavelength_nm,a,b\n400,0.1,x\n700,0.1,0.2\n",
        r"bad\.csv:2: column 'b' = 'x' is not a number",
    ),
    ("wavelength_nm,a,b\n400,0.1\n700,0.1,0.2\n", r"bad\.csv:2: expected 3 columns, got 2"),
    ("lambda,a\n400,0.1\n700,0.1\n", r"bad\.csv:1: first column must be 'wavelength_nm'"),
    ("wavelength_nm,a\n700,0.1\n400,0.1\n", r"bad\.csv: wavelengths must be strictly increasing"),
    ("", r"bad\.csv: file is empty"),
]


@pytest.mark.parametrize("text,message", BAD_CSV)
def test_bad_spectra_csv(tmp_path, text, message):
    with pytest.raises(DataError, match=message):
        read_spectra_csv(_write(tmp_path / "bad.csv", text))


CGATS = """CGATS.17
ORIGINATOR "i1Profiler"
NUMBER_OF_FIELDS {nf}
BEGIN_DATA_FORMAT
SAMPLE_ID SAMPLE_NAME {fields}
END_DATA_FORMAT
NUMBER_OF_SETS {ns}
BEGIN_DATA
{rows}
END_DATA
"""


def _cgats(names, spectra, wl=None, percent=False, sets=None):
    wl = np.arange(380, 731, 10) if wl is None else wl
    fields = " ".join(f"SPECTRAL_NM{int(w)}" for w in wl)
    rows = []
    for i, (n, s) in enumerate(zip(names, spectra)):
        vals = np.interp(wl, WAVELENGTHS, s) * (100 if percent else 1)
        rows.append(f'{i + 1} "{n}" ' + " ".join(f"{v:.5f}" for v in vals))
    return CGATS.format(nf=2 + len(wl), fields=fields, ns=sets or len(rows), rows="\n".join(rows))


def test_cgats_reads_i1_export(tmp_path):
    names, cc = datasets.colorchecker()
    p = _write(tmp_path / "chart.txt", _cgats(names, cc, wl=np.arange(400, 701, 5), percent=True))
    t = read_spectra(p)
    assert t.names == names and t.scale == 0.01
    np.testing.assert_allclose(t.values, cc, atol=1e-6)
    t2 = read_cgats(_write(tmp_path / "c2.txt", _cgats(names[:3], cc[:3])))  # 10 nm, 380–730
    assert t2.scale == 1.0
    np.testing.assert_allclose(t2.values, cc[:3], atol=0.02)  # linear 10 nm sampling, resampled


def test_bad_cgats(tmp_path):
    names, cc = datasets.colorchecker()
    good = _cgats(names[:3], cc[:3])
    cases = [
        (
            good.replace("NUMBER_OF_SETS 3", "NUMBER_OF_SETS 4"),
            r"NUMBER_OF_SETS says 4 but there are 3 data rows",
        ),
        (good.replace("END_DATA\n", ""), r"missing END_DATA"),
        (good.replace(f'"{names[1]}"', f'"{names[0]}"'), r"duplicate sample name"),
        (good.replace(" 0.", " x", 1), r"c\.txt:9: column 'SPECTRAL_NM380' = 'x"),
        (_cgats(names[:2], cc[:2], wl=np.arange(420, 731, 10)), r"wavelength range 420–730 nm"),
        ("CGATS.17\nBEGIN_DATA\n1 2\nEND_DATA\n", r"no BEGIN_DATA_FORMAT"),
    ]
    for text, message in cases:
        with pytest.raises(DataError, match=message):
            read_cgats(_write(tmp_path / "c.txt", text))


def test_responses_csv(tmp_path):
    bands = ["open.R", "open.G", "open.B", "comb.R", "comb.G", "comb.B"]
    p = tmp_path / "r.csv"
    write_responses_csv(p, ["a", "b"], np.arange(12.0).reshape(2, 6) / 20, bands)
    t = read_responses_csv(p, bands[::-1])  # asks for another order: columns are reordered
    np.testing.assert_allclose(t.values[0], (np.arange(6.0) / 20)[::-1])
    assert t.bands == tuple(bands[::-1])


BAD_RESPONSES = [
    (
        "patch,open.R,open.G\na,0.1,0.2\n",
        r"r\.csv:1: band columns \['open.R', 'open.G'\] do not match the expected bands .*missing \['open.B'\]",
    ),
    (
        "patch,open.R,open.G,open.B,extra\na,0.1,0.2,0.3,0.4\n",
        r"r\.csv:1: .*unexpected \['extra'\]",
    ),
    (
        "patch,open.R,open.G,open.B\na,0.1,0.2,0.3\na,0.1,0.2,0.3\n",
        r"r\.csv:3: duplicate patch name 'a'",
    ),
    (
        "patch,open.R,open.G,open.B\na,0.1,inf,0.3\n",
        r"r\.csv:2: column 'open.G' = 'inf' is not finite",
    ),
    ("patch,open.R,open.G,open.B\n,0.1,0.2,0.3\n", r"r\.csv:2: empty patch name"),
    ("name,open.R,open.G,open.B\na,0.1,0.2,0.3\n", r"r\.csv:1: first column must be 'patch'"),
]


@pytest.mark.parametrize("text,message", BAD_RESPONSES)
def test_bad_responses(tmp_path, text, message):
    with pytest.raises(DataError, match=message):
        read_responses_csv(_write(tmp_path / "r.csv", text), ["open.R", "open.G", "open.B"])


RGB = ["open.R", "open.G", "open.B"]


def test_match_patches_names_missing_ones(tmp_path):
    names, cc = datasets.colorchecker()
    write_spectra_csv(tmp_path / "s.csv", names[:3], cc[:3])
    ref = read_spectra_csv(tmp_path / "s.csv")
    write_responses_csv(
        tmp_path / "r.csv", [names[2], names[0], names[1]], cc[[2, 0, 1]][:, [10, 30, 50]], RGB
    )
    n, C, R = match_patches(read_responses_csv(tmp_path / "r.csv"), ref)
    np.testing.assert_allclose(R[0], cc[2], atol=1e-6)
    write_responses_csv(tmp_path / "r2.csv", [names[0], "ghost"], np.ones((2, 3)), RGB)
    with pytest.raises(
        DataError, match=r"r2\.csv: patches \['ghost'\] have no reference spectrum in .*s\.csv"
    ):
        match_patches(read_responses_csv(tmp_path / "r2.csv"), ref)
    write_responses_csv(tmp_path / "r3.csv", names[:2], np.ones((2, 3)), RGB)
    with pytest.raises(
        DataError,
        match=r"s\.csv: reference spectra \['" + names[2] + r"'\] have no camera response",
    ):
        match_patches(read_responses_csv(tmp_path / "r3.csv"), ref)
