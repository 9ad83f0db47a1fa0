"""The capture-dataset reader: a valid dataset, and every validation error naming file, line and
field (DESIGN.md §5, docs/capture-format.md)."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest

from silkjax.io.capture import SCHEMA, read_capture
from silkjax.io.errors import DataError
from silkjax.io.synthetic import SimulationOptions, read_truth, write_synthetic_capture


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("cap") / "ds"
    write_synthetic_capture(d, SimulationOptions(32, 40, views=4, ps_lights=4))
    return d


@pytest.fixture
def ds(small, tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(small, d)
    return d


def rows(d):
    with open(d / "frames.csv", newline="") as f:
        return list(csv.reader(f))


def write_rows(d, r):
    with open(d / "frames.csv", "w", newline="") as f:
        csv.writer(f).writerows(r)


def edit_toml(d, old, new):
    p = d / "capture.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new))


def test_reads_a_valid_dataset(small):
    cap = read_capture(small)
    assert (cap.height, cap.width) == (32, 40)
    assert cap.bands == ("open.R", "open.G", "open.B", "comb.R", "comb.G", "comb.B")
    assert len(cap.sample_geometries()) == 4 and all(
        set(g) == {"open", "comb"} for g in cap.sample_geometries()
    )
    assert len(cap.of("ps")) == 4 and len(cap.of("ball")) == 4
    assert cap.chart.source == "frames" and cap.chart.corners.shape == (4, 2)
    assert cap.illuminant == "D65" and cap.illuminant_spectrum.shape == (61,)
    f = cap.of("sample", "comb")[0]
    assert len(cap.dark_for(f)) == 2
    assert cap.read_rows(f, 3, 9).shape == (6, 40, 3)
    assert read_capture(small).fingerprint == cap.fingerprint
    t = read_truth(small)
    assert t["diffuse"].shape == (32, 40, 61) and np.all(np.isfinite(t["diffuse"]))


def _line_of(r, kind):
    return next(i for i, x in enumerate(r) if x[1] == kind)


@pytest.mark.parametrize(
    "case, needles",
    [
        ("schema", ["capture.toml", "schema = 'silkjax.capture/0'", SCHEMA]),
        ("band", ["[camera] bands: unknown band 'comb.X'"]),
        ("typo", ["[camera] saturaton: unknown key"]),
        ("theta", ["frames.csv:{line}", "column 'theta_l' = 97.5, must be within [0, 90] degrees"]),
        ("twice", ["frames.csv:{line}", "is listed twice"]),
        ("duplicate", ["frames.csv:{line}", "duplicate sample frame"]),
        ("exposure", ["frames.csv:{line}", "no 'dark' frame for the open shot at exposure 0.5 s"]),
        ("white", ["no 'white' frame for the comb shot"]),
        ("column", ["frames.csv:1", "unknown column(s) ['tilt']"]),
        ("ps_view", ["frames.csv:{line}", "theta_v = 30", "camera on the sample's normal"]),
        ("ball_mask", ["[ball] mask: missing"]),
        ("toml", ["capture.toml", "not valid TOML"]),
        ("kind", ["frames.csv:{line}", "column 'kind' = 'samples'"]),
    ],
)
def test_validation_errors_name_file_line_and_field(ds, case, needles):
    r = rows(ds)
    line = None
    if case == "schema":
        edit_toml(ds, f'schema = "{SCHEMA}"', 'schema = "silkjax.capture/0"')
    elif case == "band":
        edit_toml(ds, '"comb.B"]', '"comb.X"]')
    elif case == "typo":
        edit_toml(ds, "saturation = 0.98", "saturaton = 0.98")
    elif case == "toml":
        edit_toml(ds, "[white]", "[white")
    elif case == "column":
        r = [x + ["tilt" if k == 0 else "0"] for k, x in enumerate(r)]
        write_rows(ds, r)
    elif case == "ball_mask":
        edit_toml(ds, 'mask = "ball_mask.png"', "")
    else:
        i = {
            "theta": "sample",
            "twice": "sample",
            "duplicate": "sample",
            "exposure": "sample",
            "ps_view": "ps",
            "kind": "sample",
            "white": "white",
        }[case]
        i = _line_of(r, i)
        line = i + 1
        if case == "theta":
            r[i][3] = "97.5"
        elif case == "twice":
            r.append(list(r[i]))
            line = len(r)
        elif case == "duplicate":
            j = i + 2  # the next view's open shot takes this view's angles
            r[j][3:7] = r[i][3:7]
            line = j + 1
        elif case == "exposure":
            r[i][7] = "0.5"
        elif case == "ps_view":
            r[i][5] = "30"
        elif case == "kind":
            r[i][1] = "samples"
        elif case == "white":
            r = [x for x in r if not (x[1] == "white" and x[2] == "comb")]
        write_rows(ds, r)
    with pytest.raises(DataError) as e:
        read_capture(ds)
    for n in needles:
        assert n.format(line=line) in str(e.value), str(e.value)


def test_missing_folder_and_manifest(tmp_path):
    with pytest.raises(DataError, match="not a folder"):
        read_capture(tmp_path / "nope")
    with pytest.raises(DataError, match="no capture.toml"):
        read_capture(tmp_path)
