"""RAW input through rawpy/LibRaw (silkjax.io.raw) on synthetic DNGs written by write_dng."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rawpy")

from silkjax.io.errors import DataError  # noqa: E402
from silkjax.io.raw import read_raw, write_dng  # noqa: E402

BLACK, WHITE = 512, 16383


def _bayer(levels: tuple[float, float, float], H=32, W=48) -> np.ndarray:
    """RGGB raw counts of a flat patch whose R, G, B photosites see `levels` (fractions of
    the range between black and white)."""
    r, g, b = levels
    cfa = np.empty((H, W))
    cfa[0::2, 0::2] = r
    cfa[0::2, 1::2] = g
    cfa[1::2, 0::2] = g
    cfa[1::2, 1::2] = b
    return BLACK + cfa * (WHITE - BLACK)


@pytest.mark.parametrize("demosaic", ["linear", "half"])
def test_raw_is_linear_black_subtracted_and_not_white_balanced(tmp_path, demosaic):
    colour = np.array([0.5, 1.0, 0.3])  # unequal channels: a white balance would change them
    out = []
    scales = [0.0, 0.1, 0.25, 0.5, 0.8]
    for k, s in enumerate(scales):
        p = tmp_path / f"f{k}.dng"
        write_dng(p, _bayer(tuple(s * colour)), black_level=BLACK, white_level=WHITE)
        r = read_raw(p, demosaic=demosaic)
        assert r.demosaic == demosaic and r.pattern == "RGGB"
        assert r.black_level == (BLACK,) * 4 and r.white_level == WHITE
        h, w = r.rgb.shape[:2]
        assert (h, w) == ((32, 48) if demosaic == "linear" else (16, 24))
        out.append(r.rgb[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4].reshape(-1, 3).mean(0))
    out = np.asarray(out)
    # 0 at the black level, and exactly proportional to the light (16-bit steps: 2e-5)
    np.testing.assert_allclose(out, np.outer(scales, colour), atol=1e-4)


def test_raw_metadata_and_its_absence(tmp_path):
    p = tmp_path / "m.dng"
    write_dng(p, _bayer((0.2, 0.2, 0.2)), exposure_s=0.02, iso=200)
    r = read_raw(p)
    assert r.exposure_s == pytest.approx(0.02, rel=1e-6) and r.iso == 200
    q = tmp_path / "n.dng"
    write_dng(q, _bayer((0.2, 0.2, 0.2)))
    r = read_raw(q)
    assert r.exposure_s is None and r.iso is None
    with pytest.raises(FileExistsError):
        write_dng(q, _bayer((0.2, 0.2, 0.2)))


def test_raw_bad_input(tmp_path):
    with pytest.raises(DataError, match="RAW file not found"):
        read_raw(tmp_path / "missing.nef")
    bad = tmp_path / "bad.cr2"
    bad.write_bytes(b"this is not a raw file" * 10)
    with pytest.raises(DataError, match=r"bad\.cr2: not a RAW file LibRaw can read") as e:
        read_raw(bad)
    assert "\n" not in str(e.value)
    p = tmp_path / "ok.dng"
    write_dng(p, _bayer((0.2, 0.2, 0.2)))
    with pytest.raises(DataError, match="demosaic = 'ahd'"):
        read_raw(p, demosaic="ahd")
    with pytest.raises(ValueError, match="even height and width"):
        write_dng(tmp_path / "odd.dng", np.zeros((3, 4)))
