import numpy as np
import pytest

from silkjax.chart import extract_patches, homography
from silkjax.io import DataError
from silkjax.io.images import image_info, read_image, write_exr, write_image


def _render_chart(means, rows, cols, corners, shape, noise, rng):
    """A chart seen in perspective: each pixel takes its patch's colour (black gaps between)."""
    H, W = shape
    Hinv = homography(corners, np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float))
    ys, xs = np.mgrid[0:H, 0:W]
    q = Hinv @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    u, v = q[0] / q[2] * cols, q[1] / q[2] * rows
    col, row = np.floor(u).astype(int), np.floor(v).astype(int)
    inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    gap = (np.abs(u - col - 0.5) > 0.42) | (np.abs(v - row - 0.5) > 0.42)
    img = np.zeros((H * W, means.shape[1]))
    ok = inside & ~gap
    img[ok] = means[(row * cols + col)[ok]]
    img += rng.normal(0, noise, img.shape)
    return img.reshape(H, W, -1)


def test_extract_patches_perspective_noise_and_specks():
    rng = np.random.default_rng(0)
    rows, cols = 4, 6
    means = rng.uniform(0.05, 0.9, (rows * cols, 3))
    corners = np.array([[40.0, 30.0], [560.0, 55.0], [540.0, 400.0], [60.0, 380.0]])
    img = _render_chart(means, rows, cols, corners, (440, 600), 0.01, rng)
    # dust: saturated specks in patch 7's centre
    img[150:153, 240:243] = 1.0
    st = extract_patches(img, corners, rows, cols)
    np.testing.assert_allclose(st.means, means, atol=0.003)
    np.testing.assert_allclose(st.noise_std, 0.01, rtol=0.1)
    assert st.counts.min() > 100 and st.rejected.sum() >= 9


def test_extract_patches_errors():
    img = np.zeros((100, 100, 3))
    with pytest.raises(
        ValueError, match=r"corners \[\[150.0, 0.0\]\] lie outside the 100×100 image"
    ):
        extract_patches(img, np.array([[0, 0], [150, 0], [99, 99], [0, 99]], float), 4, 6)
    with pytest.raises(ValueError, match="patch 0 .* covers 0 pixels"):
        extract_patches(img, np.array([[0, 0], [3, 0], [3, 3], [0, 3]], float), 4, 6)


def test_exr_round_trip_and_no_overwrite(tmp_path):
    a = np.random.default_rng(1).uniform(0, 2, (13, 17, 6)).astype(np.float32)
    p = tmp_path / "x.exr"
    bands = ["open.R", "open.G", "open.B", "comb.R", "comb.G", "comb.B"]
    write_exr(p, a, bands, metadata={"silkjax:note": "t"})
    np.testing.assert_array_equal(read_image(p, channels=bands), a)
    assert sorted(image_info(p).channels) == sorted(bands)  # EXR stores channels sorted by name
    with pytest.raises(DataError, match=r"x\.exr: channels \['open.A'\] not in the image"):
        read_image(p, channels=["open.A"])
    with pytest.raises(FileExistsError, match="x.exr: exists"):
        write_exr(p, a)


def test_exr_compressions_are_lossless_and_lossy_ones_refused(tmp_path):
    """Every compression write_exr and RowWriter accept reads back bit for bit (noisy floats,
    a constant, extremes) and is what the file's header says; lossy or unknown ones and bad
    zip levels are refused naming the file (issue 14 item 3: the maps' per-map choice)."""
    import OpenImageIO as oiio

    from silkjax.io.images import EXR_COMPRESSIONS, RowWriter

    rng = np.random.default_rng(2)
    a = rng.normal(0, 1, (37, 19, 4)).astype(np.float32)
    a[:, :, 1] = 1.55
    a[0, :3, 2] = [np.finfo(np.float32).max, np.finfo(np.float32).tiny, -0.0]
    for comp in (*EXR_COMPRESSIONS, "zip:1", "zip:9", "zips:3", None):
        tag = str(comp).replace(":", "_")
        p, q = tmp_path / f"w_{tag}.exr", tmp_path / f"r_{tag}.exr"
        write_exr(p, a, ["a", "b", "c", "d"], compression=comp)
        with RowWriter(q, 19, 37, ["a", "b", "c", "d"], compression=comp) as wr:
            for y in range(0, 37, 16):  # bands that do not match OpenEXR's 16-row blocks
                wr.write_rows(a[y : y + 16])
        for f in (p, q):
            back = read_image(f, channels=["a", "b", "c", "d"])
            assert back.tobytes() == a.tobytes(), (comp, f)
            inp = oiio.ImageInput.open(str(f))
            stored = inp.spec().get_string_attribute("compression")
            inp.close()
            assert stored == (comp or "zip").split(":")[0], (comp, stored)
    for bad in ("pxr24", "b44", "dwaa", "zip:0", "zip:12", "none:1", "lzw"):
        with pytest.raises(ValueError, match=r"bad\.exr: EXR compression .* lossless"):
            write_exr(tmp_path / "bad.exr", a, compression=bad)
        with pytest.raises(ValueError, match=r"bad\.exr: EXR compression"):
            RowWriter(tmp_path / "bad.exr", 19, 37, ["a"], compression=bad)
        assert not (tmp_path / "bad.exr").exists()


def test_png_16bit_stays_16bit_and_8bit_is_linearised(tmp_path):
    ramp = (np.arange(65536, dtype=np.float64).reshape(256, 256, 1) / 65535.0).repeat(3, axis=2)
    write_image(tmp_path / "r16.png", ramp, bits=16)
    back = read_image(tmp_path / "r16.png")
    np.testing.assert_allclose(back, ramp, atol=1e-7)  # every 16-bit level survives
    assert len(np.unique(back[:, :, 0])) == 65536
    write_image(tmp_path / "r8.png", np.full((2, 2, 3), 0.5), bits=8)
    v = read_image(tmp_path / "r8.png")[0, 0, 0]
    assert v == pytest.approx(((128 / 255 + 0.055) / 1.055) ** 2.4, abs=1e-6)
    assert read_image(tmp_path / "r8.png", colorspace="linear")[0, 0, 0] == pytest.approx(128 / 255)


def test_missing_and_corrupt_images(tmp_path):
    with pytest.raises(DataError, match=r"nope\.exr: image file not found"):
        read_image(tmp_path / "nope.exr")
    (tmp_path / "bad.png").write_bytes(b"not a png at all")
    with pytest.raises(DataError, match=r"bad\.png: cannot open image"):
        read_image(tmp_path / "bad.png")
