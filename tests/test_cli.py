"""The real `silkjax` commands on files in tmp_path: exit codes, messages, outputs."""

import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import camera, datasets
from silkjax.io.images import read_image, write_exr
from silkjax.io.spectra import read_spectra_csv, write_responses_csv, write_spectra_csv
from silkjax_cli.main import main

BANDS = camera.band_names()


def silk(*args) -> int:
    """Run the real `silkjax` command in-process on string-able arguments."""
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def chart_files(tmp_path_factory):
    """Simulated two-shot responses of the 190 rawtoaces patches and their spectra."""
    d = tmp_path_factory.mktemp("chart")
    names, train = datasets.rawtoaces_training()
    A = camera.system_matrix(
        datasets.camera_sensitivities("nikon5100"),
        datasets.illuminant("D65"),
        jnp.stack([jnp.ones(61), camera.comb_filter()]),
    )
    write_responses_csv(d / "responses.csv", names, np.asarray(camera.responses(train, A)), BANDS)
    write_spectra_csv(d / "reference.csv", names, train)
    return d, A


@pytest.fixture(scope="module")
def calibration(chart_files):
    d, _ = chart_files
    out = d / "cal.json"
    rc = silk(
        "calibrate",
        "--responses",
        d / "responses.csv",
        "--reference",
        d / "reference.csv",
        "--bands",
        ",".join(BANDS),
        "--noise-std",
        "0.003",
        "--out",
        out,
    )
    assert rc == 0
    return out


def test_calibrate_writes_versioned_json_and_prints_table(calibration, capsys, chart_files):
    doc = json.loads(calibration.read_text())
    assert doc["schema"] == "silkjax.calibration/1" and doc["bands"] == list(BANDS)
    assert 0 < doc["loo"]["rmse"] < 0.04
    d, _ = chart_files
    rc = silk(
        "calibrate",
        "--responses",
        d / "responses.csv",
        "--reference",
        d / "reference.csv",
        "--out",
        calibration,
    )
    assert rc == 1
    assert "already exists; pass --force" in capsys.readouterr().err


def test_spectra_from_patch_csv(calibration, chart_files, tmp_path):
    _, A = chart_files
    names, cc = datasets.colorchecker()
    write_responses_csv(tmp_path / "cc.csv", names, np.asarray(camera.responses(cc, A)), BANDS)
    assert (
        silk(
            "spectra",
            "--calibration",
            calibration,
            "--responses",
            tmp_path / "cc.csv",
            "--out",
            tmp_path / "est.csv",
        )
        == 0
    )
    est = read_spectra_csv(tmp_path / "est.csv")
    assert est.names == names
    assert np.mean(np.sqrt(np.mean((est.values - cc) ** 2, axis=1))) < 0.03


def test_spectra_from_open_and_comb_images(calibration, chart_files, tmp_path):
    _, A = chart_files
    _, cc = datasets.colorchecker()
    img = np.asarray(camera.responses(cc, A)).reshape(4, 6, 6).repeat(3, axis=0).repeat(3, axis=1)
    write_exr(tmp_path / "open.exr", img[..., :3], ["R", "G", "B"])
    write_exr(tmp_path / "comb.exr", img[..., 3:], ["R", "G", "B"])
    out = tmp_path / "spectra.exr"
    assert (
        silk(
            "spectra",
            "--calibration",
            calibration,
            "--open",
            tmp_path / "open.exr",
            "--comb",
            tmp_path / "comb.exr",
            "--out",
            out,
        )
        == 0
    )
    S = read_image(out, channels=[f"S{w}" for w in range(400, 701, 5)])
    assert S.shape == (12, 18, 61)
    from silkjax import spectral
    from silkjax.io.calibration import load_calibration

    direct = spectral.estimate(load_calibration(calibration), jnp.asarray(img[::3, ::3]))
    np.testing.assert_allclose(S[::3, ::3], direct, atol=1e-5)  # images go through the same kernel
    assert np.mean(np.abs(S[::3, ::3].reshape(24, 61) - cc)) < 0.03


def test_spectra_images_streamed_in_bands_of_rows(
    calibration, chart_files, tmp_path, monkeypatch, capsys
):
    """Bands of rows estimated and written one at a time (the last one padded) give the
    whole-image estimate; --compression keeps the values bit for bit; bad names are refused
    before anything is read or written."""
    from silkjax import spectral
    from silkjax.io.calibration import load_calibration
    from silkjax_cli import cmd_spectra

    _, A = chart_files
    _, cc = datasets.colorchecker()
    img = np.asarray(camera.responses(cc, A)).reshape(4, 6, 6).repeat(3, axis=0).repeat(3, axis=1)
    write_exr(tmp_path / "open.exr", img[..., :3], ["R", "G", "B"])
    write_exr(tmp_path / "comb.exr", img[..., 3:], ["R", "G", "B"])
    monkeypatch.setattr(cmd_spectra, "SPECTRA_CHUNK_PX", 5 * 18)  # bands of 5, 5 and 2 rows
    calls = []
    estimate = spectral.estimate
    monkeypatch.setattr(spectral, "estimate", lambda c, r: calls.append(r.shape) or estimate(c, r))
    base = ("spectra", "--calibration", calibration, "--open", tmp_path / "open.exr")
    base += ("--comb", tmp_path / "comb.exr")
    names = [f"S{w}" for w in range(400, 701, 5)]
    for comp, out in ((None, "none.exr"), ("piz", "piz.exr")):
        extra = ("--compression", comp) if comp else ()
        assert silk(*base, "--out", tmp_path / out, *extra) == 0
    assert calls == [(5, 18, 6)] * 6  # one compiled shape
    S = read_image(tmp_path / "none.exr", channels=names)
    direct = np.asarray(estimate(load_calibration(calibration), jnp.asarray(img)))
    np.testing.assert_allclose(S, direct, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(read_image(tmp_path / "piz.exr", channels=names), S)
    from silkjax.io.images import image_info

    assert image_info(tmp_path / "piz.exr").channels == tuple(names)
    capsys.readouterr()
    assert silk(*base, "--out", tmp_path / "lzw.exr", "--compression", "lzw") == 1
    err = capsys.readouterr().err
    assert "--compression: " in err and "'lzw' is not one of" in err
    assert silk(*base, "--out", tmp_path / "s.png") == 1
    assert "give a name ending in .exr" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "comb.exr",
        "none.exr",
        "open.exr",
        "piz.exr",
    ]


def test_spectra_errors(calibration, tmp_path, capsys):
    write_exr(tmp_path / "open.exr", np.full((4, 4, 3), 0.5, np.float32), ["R", "G", "B"])
    assert (
        silk(
            "spectra",
            "--calibration",
            calibration,
            "--open",
            tmp_path / "open.exr",
            "--out",
            tmp_path / "s.exr",
        )
        == 1
    )
    err = capsys.readouterr().err
    assert "calibrated for bands" in err and "add --comb" in err
    nan = np.full((4, 4, 3), 0.5, np.float32)
    nan[2, 1, 0] = np.nan
    write_exr(tmp_path / "comb.exr", nan, ["R", "G", "B"])
    assert (
        silk(
            "spectra",
            "--calibration",
            calibration,
            "--open",
            tmp_path / "open.exr",
            "--comb",
            tmp_path / "comb.exr",
            "--out",
            tmp_path / "s.exr",
        )
        == 1
    )
    err = capsys.readouterr().err
    assert "comb.exr: 1 non-finite pixel(s), the first at (row, col) (2, 1)" in err
    assert "np.int64" not in err
    assert not (tmp_path / "s.exr").exists()
    (tmp_path / "cal.json").write_text('{"schema": "silkjax.calibration/0"}')
    assert (
        silk(
            "spectra",
            "--calibration",
            tmp_path / "cal.json",
            "--open",
            tmp_path / "open.exr",
            "--out",
            tmp_path / "s.exr",
        )
        == 1
    )
    assert (
        "cal.json: schema is 'silkjax.calibration/0', expected 'silkjax.calibration/1'"
        in capsys.readouterr().err
    )


def test_calibrate_reader_error_exit_code(tmp_path):
    (tmp_path / "r.csv").write_text("patch,open.R,open.G,open.B\na,0.1,0.2\n")
    (tmp_path / "s.csv").write_text("wavelength_nm,a\n400,0.1\n700,0.2\n")
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "silkjax_cli.main",
            "calibrate",
            "--responses",
            str(tmp_path / "r.csv"),
            "--reference",
            str(tmp_path / "s.csv"),
            "--out",
            str(tmp_path / "c.json"),
        ],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 1
    assert "r.csv:2: expected 4 columns, got 3" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "c.json").exists()


def test_calibration_json_round_trip(calibration):
    from silkjax import spectral
    from silkjax.io.calibration import load_calibration, save_calibration

    cal = load_calibration(calibration)
    x = jnp.linspace(0.05, 0.9, 6 * 5).reshape(5, 6)
    out = calibration.parent / "again.json"
    save_calibration(out, cal)
    np.testing.assert_allclose(
        spectral.estimate(load_calibration(out), x), spectral.estimate(cal, x), rtol=1e-6
    )
