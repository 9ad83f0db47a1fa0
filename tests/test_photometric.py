"""Photometric stereo on real measured data (DiLiGenT, UW chrome ball) and synthetic scenes."""

import jax.numpy as jnp
import numpy as np
import pytest

from cli.main import main
from silkjax import photometric as ps
from silkjax.io import DataError
from silkjax.io.images import read_image, write_image
from silkjax.io.ps import read_lights, read_ps_folder

GREY = np.array([0.2989, 0.5870, 0.1140])  # MATLAB rgb2gray, as the DiLiGenT benchmark


def _gt(folder):
    scipy_io = pytest.importorskip("scipy.io")
    gt = scipy_io.loadmat(folder / "Normal_gt.mat")["Normal_gt"]
    return gt


def _diligent(data_dir, name):
    folder = data_dir / "ps" / name
    d = read_ps_folder(folder)  # divides by light_intensities.txt
    gt = _gt(folder)
    m = d.mask & (np.linalg.norm(gt, axis=-1) > 0.5)
    Y = (d.images @ GREY)[:, m].T
    return Y, d.lights, gt[m]


def test_diligent_ball_lstsq_matches_published_baseline(data_dir):
    Y, L, gt = _diligent(data_dir, "DiLiGenT_ballPNG_16bit")
    r = ps.normals(jnp.asarray(Y), jnp.asarray(L))
    err = float(jnp.mean(ps.angular_error(r.normals, gt)))
    assert abs(err - 4.10) <= 0.2, err
    assert bool(jnp.all(r.valid))


def test_diligent_cat_lstsq_and_robust(data_dir):
    Y, L, gt = _diligent(data_dir, "DiLiGenT_crop8bit_catPNG")
    lst = float(jnp.mean(ps.angular_error(ps.normals(jnp.asarray(Y), jnp.asarray(L)).normals, gt)))
    rob = float(
        jnp.mean(
            ps.angular_error(
                ps.normals(jnp.asarray(Y), jnp.asarray(L), method="robust").normals, gt
            )
        )
    )
    assert lst <= 9.0, lst
    assert rob < lst, (rob, lst)


def test_uw_chrome_ball_lights(data_dir):
    folder = data_dir / "ps" / "uw_psmImages_chrome"
    d = read_ps_folder(folder)  # chrome.txt lists the images, chrome.mask.tga is the mask
    assert d.images.shape[0] == 12 and d.lights is None
    L = ps.lights_from_ball(d.images.mean(axis=3), d.mask)
    ref = read_lights(folder / "lights.txt", 12)
    err = np.degrees(np.arccos(np.clip(np.sum(L * ref, axis=1), -1, 1)))
    # measured 3.07 deg mean, 8.52 max (light 1 of 12): limits ~4 % above, for float noise only
    assert err.mean() <= 3.2 and err.max() <= 8.8, err


def test_16bit_png_stays_16bit(data_dir):
    img = read_image(data_dir / "ps" / "DiLiGenT_ballPNG_16bit" / "001.png", colorspace="linear")
    levels = np.unique(np.round(img[..., 1] * 65535))
    assert levels.size > 256 and np.allclose(levels, np.round(levels))


# ---- synthetic ------------------------------------------------------------------------------


def _lights(K, rng, max_theta=1.0472):  # 60°
    th = rng.uniform(0.1, max_theta, K)
    ph = rng.uniform(0, 2 * np.pi, K)
    return np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


def _normals(P, rng):
    n = rng.normal(size=(P, 3))
    n[:, 2] = np.abs(n[:, 2]) + 0.5
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_noise_free_lambertian_recovery():
    rng = np.random.default_rng(0)
    L, N = _lights(12, rng), _normals(2000, rng)
    rho = rng.uniform(0.1, 0.9, 2000)
    Y = rho[:, None] * np.maximum(N @ L.T, 0)
    lit = (N @ L.T) > 0
    for kw in (
        dict(weights=lit.astype(float)),
        dict(weights=lit.astype(float), method="robust", drop_dark=0, drop_bright=0),
    ):
        r = ps.normals(jnp.asarray(Y), jnp.asarray(L), **kw)
        ok = np.asarray(r.valid)
        assert ok.mean() > 0.95
        assert float(jnp.max(ps.angular_error(r.normals[ok], N[ok]))) < 0.1
        np.testing.assert_allclose(np.asarray(r.albedo)[ok], rho[ok], rtol=1e-3)
    # all lit: the shared pseudo-inverse path
    allit = np.all(lit, axis=1)
    r = ps.normals(jnp.asarray(Y[allit]), jnp.asarray(L))
    assert float(jnp.max(ps.angular_error(r.normals, N[allit]))) < 0.1


def test_weighted_path_equals_shared_factorisation():
    rng = np.random.default_rng(1)
    L = _lights(8, rng)
    Y = rng.uniform(0.1, 1, (300, 8))
    a = ps.normals(jnp.asarray(Y), jnp.asarray(L))
    b = ps.normals(jnp.asarray(Y), jnp.asarray(L), weights=jnp.ones((300, 8)))
    np.testing.assert_allclose(a.normals, b.normals, atol=1e-4)
    np.testing.assert_allclose(a.albedo, b.albedo, rtol=1e-4)


def test_too_few_lit_observations_are_flagged_and_finite():
    rng = np.random.default_rng(2)
    L = _lights(6, rng)
    Y = rng.uniform(0.1, 1, (5, 6))
    w = np.ones((5, 6))
    w[0, 2:] = 0  # 2 usable
    w[1] = 0  # none
    Y[2] = 0.0  # zero signal
    Y[3, 1] = np.nan
    w[3, 1] = 0
    r = ps.normals(jnp.asarray(Y), jnp.asarray(L), weights=jnp.asarray(w))
    assert list(np.asarray(r.valid)) == [False, False, False, True, True]
    for f in (r.normals, r.albedo, r.residual):
        assert np.all(np.isfinite(np.asarray(f)))
    np.testing.assert_allclose(np.asarray(r.normals)[:3], [[0, 0, 1]] * 3)
    assert list(np.asarray(r.num_used)) == [2, 0, 6, 5, 6]


def test_multiband_albedo():
    rng = np.random.default_rng(3)
    L, N = _lights(10, rng, np.radians(40)), _normals(100, rng)
    N[:, 2] += 2
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    rho = rng.uniform(0.1, 0.9, (100, 3))
    Y = np.maximum(N @ L.T, 0)[:, :, None] * rho[:, None, :]
    r = ps.normals(jnp.asarray(Y), jnp.asarray(L))
    assert r.albedo.shape == (100, 3)
    np.testing.assert_allclose(np.asarray(r.albedo), rho, rtol=1e-3)


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"normals: `lights` must have shape \(4, 3\)"):
        ps.normals(jnp.ones((10, 4)), jnp.ones((5, 3)))
    with pytest.raises(ValueError, match="`method` must be 'lstsq' or 'robust'"):
        ps.normals(jnp.ones((10, 4)), jnp.ones((4, 3)), method="magic")


def _chrome_ball(L, H=200, W=240, cx=118.3, cy=97.6, r=80.0, spot=1.5):
    ys, xs = np.mgrid[0:H, 0:W].astype(float)
    mask = (xs - cx) ** 2 + (ys - cy) ** 2 <= r * r
    imgs = []
    for l in L:
        h = l + np.array([0, 0, 1.0])
        h /= np.linalg.norm(h)  # the mirror normal for this light
        px, py = cx + r * h[0], cy - r * h[1]
        img = 0.05 + np.exp(-((xs - px) ** 2 + (ys - py) ** 2) / (2 * spot**2))
        imgs.append(np.where(mask, img, 0.0))
    return np.stack(imgs), mask


def test_lights_from_synthetic_chrome_ball_with_stray_pixels():
    rng = np.random.default_rng(4)
    L = _lights(10, rng, np.radians(70))
    imgs, mask = _chrome_ball(L)
    imgs[:, 60, 100] = 3.0  # a hot pixel brighter than every highlight
    est = ps.lights_from_ball(imgs, mask)
    err = np.degrees(np.arccos(np.clip(np.sum(est * L, axis=1), -1, 1)))
    assert err.max() < 1.0, err


def test_height_from_normals_recovers_a_smooth_surface():
    H = W = 64
    y, x = np.mgrid[0:H, 0:W]
    z = 3 * np.sin(2 * np.pi * x / W) * np.cos(2 * np.pi * y / H)
    dzdx = np.gradient(z, axis=1)
    dzdrow = np.gradient(z, axis=0)
    n = np.stack([-dzdx, dzdrow, np.ones_like(z)], axis=-1)  # y up: dz/dy = -dz/drow
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    zr = np.asarray(ps.height_from_normals(jnp.asarray(n)))
    zr = zr - zr.mean()
    assert np.corrcoef(zr.ravel(), z.ravel())[0, 1] > 0.99
    assert np.abs(zr - z).max() < 0.1 * np.abs(z).max()


def test_cli_normals_with_ball_calibration(tmp_path):
    rng = np.random.default_rng(5)
    L = _lights(8, rng, np.radians(55))
    obj, ball = tmp_path / "obj", tmp_path / "ball"
    obj.mkdir()
    ball.mkdir()
    bimgs, bmask = _chrome_ball(L)
    H, W = bmask.shape
    ys, xs = np.mgrid[0:H, 0:W].astype(float)
    # a Lambertian sphere as the object
    sx, sy = (xs - 120) / 90, -(ys - 100) / 90
    inside = sx**2 + sy**2 < 0.95
    N = np.stack([sx, sy, np.sqrt(np.clip(1 - sx**2 - sy**2, 0, 1))], axis=-1)
    for k in range(8):
        shade = 0.6 * np.maximum(N @ L[k], 0) * inside
        write_image(obj / f"{k:03d}.png", np.repeat(shade[..., None], 3, axis=2), bits=16)
        write_image(
            ball / f"{k:03d}.png", np.repeat(np.clip(bimgs[k], 0, 1)[..., None], 3, axis=2), bits=16
        )
    write_image(obj / "mask.png", np.repeat(inside[..., None], 3, axis=2).astype(float), bits=8)
    write_image(ball / "mask.png", np.repeat(bmask[..., None], 3, axis=2).astype(float), bits=8)
    out = tmp_path / "out"
    assert (
        main(
            [
                "normals",
                "--images",
                str(obj),
                "--ball",
                str(ball),
                "--method",
                "lstsq",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    nmap = read_image(out / "normals.exr", channels=["N.x", "N.y", "N.z"])
    # pixels lit by all 8 lights: plain least squares is exact there
    lit = inside & np.all((N @ L.T) > 0.05, axis=-1)
    err = np.asarray(ps.angular_error(jnp.asarray(nmap[lit]), jnp.asarray(N[lit])))
    assert err.mean() < 1.0, err.mean()
    for f in (
        "normals.png",
        "albedo.exr",
        "valid.exr",
        "height.exr",
        "needle_map.png",
        "lights.txt",
    ):
        assert (out / f).exists(), f
    assert (
        main(["normals", "--images", str(obj), "--ball", str(ball), "--out", str(out)]) == 1
    )  # no overwrite


def test_ps_folder_errors(tmp_path):
    (tmp_path / "l.txt").write_text("3\n0 0 1\n0 0.6 0.8\n")
    with pytest.raises(DataError, match=r"l\.txt: first line says 3 lights, the file lists 2"):
        read_lights(tmp_path / "l.txt")
    (tmp_path / "l2.txt").write_text("0 0 1\n0 0.5 0.5\n")
    with pytest.raises(DataError, match=r"l2\.txt:2: light direction .* is not a unit vector"):
        read_lights(tmp_path / "l2.txt")
    d = tmp_path / "imgs"
    d.mkdir()
    write_image(d / "a.png", np.zeros((4, 4, 3)), bits=8)
    write_image(d / "b.png", np.zeros((5, 4, 3)), bits=8)
    with pytest.raises(DataError, match=r"b\.png: image is 4x5x3, the first image a\.png is 4x4x3"):
        read_ps_folder(d)


def test_relative_intensities_from_matte_reference():
    rng = np.random.default_rng(6)
    L = _lights(6, rng)
    e = rng.uniform(0.5, 2.0, 6)
    mask = np.zeros((20, 20), bool)
    mask[5:15, 5:15] = True
    imgs = 0.4 * e[:, None, None] * L[:, 2][:, None, None] * np.ones((6, 20, 20))
    imgs += rng.normal(0, 1e-4, imgs.shape)
    est = ps.relative_intensities(imgs, mask, L)
    np.testing.assert_allclose(est, e / e.mean(), rtol=1e-3)
    with pytest.raises(ValueError, match=r"lights \[0\] graze or miss"):
        ps.relative_intensities(imgs, mask, np.vstack([[1.0, 0, 0], L[1:]]))


@pytest.mark.parametrize(
    "folder, limit", [("DiLiGenT_ballPNG_16bit", 3.2), ("DiLiGenT_crop8bit_catPNG", 7.5)]
)
def test_fit_pipeline_normals_on_real_non_lambertian_objects(data_dir, folder, limit):
    """`silkjax fit`'s default photometric stereo (SUV specular-free shading for coloured pixels,
    robust grey elsewhere) on real objects it was not designed on (CHROMA_MIN is chosen on
    synthetic spheres, see silkjax/pipeline/normals.py): it must stay close to robust grey PS
    (ball 2.3, cat 7.0 deg) where the colours are weak. Measured: ball 2.90, cat 7.22."""
    from silkjax.pipeline import ps_normals

    d = read_ps_folder(data_dir / "ps" / folder)
    gt = _gt(data_dir / "ps" / folder)
    m = d.mask & (np.linalg.norm(gt, axis=-1) > 0.5)
    Y = d.images[:, m].transpose(1, 0, 2).astype(np.float32)
    N, valid, _ = ps_normals(Y, np.ones(Y.shape[:2], np.float32), d.lights, "suv")
    err = float(jnp.mean(ps.angular_error(jnp.asarray(N), gt[m])))
    assert err <= limit, err
