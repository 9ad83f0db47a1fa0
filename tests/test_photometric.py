"""Photometric stereo on real measured data (DiLiGenT, UW chrome ball) and synthetic scenes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import photometric as ps
from silkjax.io import DataError
from silkjax.io.images import read_image, write_image
from silkjax.io.ps import read_lights, read_ps_folder
from silkjax_cli.main import main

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


def _errors(Y, L, gt):
    out = {}
    for m in ps.METHODS:
        r = ps.normals(jnp.asarray(Y), jnp.asarray(L), method=m)
        assert bool(jnp.all(jnp.isfinite(r.normals))) and bool(jnp.all(jnp.isfinite(r.confidence)))
        out[m] = float(jnp.mean(ps.angular_error(r.normals, gt)))
    return out


def test_diligent_ball_methods(data_dir):
    """lstsq matches DiLiGenT's published baseline (4.10 deg); the robust method (IRLS whose
    solves fit the normal and the shading curve jointly, hyper-parameters chosen on synthetic
    data only) beats lstsq, the trimmed method and the curve-dividing IRLS it replaced (issue
    17). Measured: lstsq 4.17, trimmed 2.34, irls 2.00, irls_curve 1.96, robust 1.94."""
    Y, L, gt = _diligent(data_dir, "DiLiGenT_ballPNG_16bit")
    e = _errors(Y, L, gt)
    assert abs(e["lstsq"] - 4.10) <= 0.2, e
    assert e["robust"] < e["trimmed"] < e["lstsq"], e
    assert e["irls"] < e["trimmed"], e
    assert e["robust"] <= 2.2, e
    assert e["robust"] < e["irls_curve"] < e["trimmed"], e


def test_diligent_cat_methods(data_dir):
    """The robust method beats lstsq and the trimmed method on the cat too (issue 17); the plain
    IRLS did not (it lost on the front-facing pixels, where the cat's broad gloss makes the
    shading depart smoothly from Lambert's cosine: the shading curve models that). Not tuned on
    this object. Measured: lstsq 8.76, trimmed 7.02, irls 7.65, irls_curve (the robust method
    before the joint solve) 6.71, robust 5.39."""
    Y, L, gt = _diligent(data_dir, "DiLiGenT_crop8bit_catPNG")
    e = _errors(Y, L, gt)
    assert e["lstsq"] <= 9.0, e
    assert e["robust"] < e["trimmed"] < e["lstsq"], e
    assert e["irls"] < e["lstsq"], e
    assert e["robust"] < e["irls_curve"] - 0.5 and e["irls_curve"] < e["trimmed"], e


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
        dict(weights=lit.astype(float), method="trimmed", drop_dark=0, drop_bright=0),
        dict(weights=lit.astype(float), method="robust"),
        dict(method="robust"),  # no weights: the attached-shadow model finds the shadows itself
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


def test_robust_invalid_pixels_get_the_default_normal():
    """The single-band robust path without weights (light-major blocks) returns the
    documented normal (0, 0, 1) for pixels invalid only by `min_observations` (it returned
    their unnormalised solve's direction before)."""
    rng = np.random.default_rng(3)
    L = _lights(12, rng)
    n = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    Y = np.tile(0.8 * np.maximum(L @ n, 0), (4, 1)).astype(np.float32)
    Y[0, 5:] = np.nan  # 5 usable readings, valid with min_observations 5 only
    r = ps.normals(jnp.asarray(Y), jnp.asarray(L), method="robust", min_observations=6)
    assert list(np.asarray(r.valid)) == [False, True, True, True]
    np.testing.assert_allclose(np.asarray(r.normals)[0], [0, 0, 1])
    assert float(np.asarray(r.albedo)[0]) == 0.0


def test_robust_fits_the_curve_only_with_enough_readings():
    """With 5 readings per pixel (12 lights, 1 % noise, the others missing) the joint solve's
    4 unknowns would absorb the noise: measured before :data:`ps.ROBUST_CURVE_MIN`, the 95th
    percentile error was 7.4 deg against plain IRLS's 1.9, and some valid albedos far above
    the true ones. Such pixels now take the Lambertian solve: robust within 10 % of IRLS there,
    and the same as before where every pixel has all 12 readings."""
    rng = np.random.default_rng(0)
    K, P = 12, 2000
    L = _lights(K, rng)
    n = rng.normal(size=(P, 3))
    n[:, 2] = np.abs(n[:, 2]) + 1
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    rho = rng.uniform(0.3, 1, P)
    Y = rho[:, None] * np.maximum(n @ L.T, 0) * (1 + 0.01 * rng.normal(size=(P, K)))
    sparse = Y.copy()
    for p in range(P):
        sparse[p, rng.permutation(K)[5:]] = np.nan
    args = (jnp.asarray(sparse, jnp.float32), jnp.asarray(L, jnp.float32))
    rob, irls = (ps.normals(*args, method=m) for m in ("robust", "irls"))
    p95 = [
        float(np.percentile(np.asarray(ps.angular_error(r.normals, n))[np.asarray(r.valid)], 95))
        for r in (rob, irls)
    ]
    assert p95[0] <= 1.1 * p95[1], p95
    ok = np.asarray(rob.valid)
    assert np.percentile(np.asarray(rob.albedo)[ok] / rho[ok], 99.9) < 1.5
    full = (jnp.asarray(Y, jnp.float32), args[1])
    a = ps.normals(*full, method="robust")
    b = ps.normals(*full, method="robust", curve_min=0)
    used = np.asarray(a.num_used)
    same = used >= ps.ROBUST_CURVE_MIN + 1  # (a reading may tip at the biweight's cut)
    assert same.mean() > 0.5
    diff = np.abs(np.asarray(a.normals) - np.asarray(b.normals))[same]
    assert diff.max() < 2e-5  # radians, ~1e-3 deg


def test_multiband_albedo():
    rng = np.random.default_rng(3)
    L, N = _lights(10, rng, np.radians(40)), _normals(100, rng)
    N[:, 2] += 2
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    rho = rng.uniform(0.1, 0.9, (100, 3))
    Y = np.maximum(N @ L.T, 0)[:, :, None] * rho[:, None, :]
    for m in ("lstsq", "robust"):  # robust: the per-band albedo with the curve as a gain
        r = ps.normals(jnp.asarray(Y), jnp.asarray(L), method=m)
        assert r.albedo.shape == (100, 3)
        np.testing.assert_allclose(np.asarray(r.albedo), rho, rtol=1e-3)
        assert float(jnp.max(ps.angular_error(r.normals, N))) < 0.05, m
    # a shading curve per pixel, the same in every band: robust divides it out of each band
    # (measured: albedo within 0.5 %, normals within 1.3 deg; lstsq 2.6 % and 9.7 deg)
    a = rng.uniform(-0.6, 0.6, (100, 1, 1))
    s = np.maximum(N @ L.T, 0)[:, :, None]
    r = ps.normals(jnp.asarray(Y * (1 + a * (s - 1))), jnp.asarray(L), method="robust")
    np.testing.assert_allclose(np.asarray(r.albedo), rho, rtol=1e-2)
    assert float(jnp.max(ps.angular_error(r.normals, N))) < 2.0


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"normals: `lights` must have shape \(4, 3\)"):
        ps.normals(jnp.ones((10, 4)), jnp.ones((5, 3)))
    with pytest.raises(ValueError, match="`method` must be one of"):
        ps.normals(jnp.ones((10, 4)), jnp.ones((4, 3)), method="magic")


def test_bad_lights_and_empty_mask():
    rng = np.random.default_rng(7)
    L = _lights(6, rng)
    Y = jnp.ones((10, 6))
    with pytest.raises(ValueError, match="needs at least 3 lights, got K = 2"):
        ps.normals(jnp.ones((10, 2)), jnp.asarray(L[:2]))
    flat = L.copy()
    flat[:, 2] = 0.0  # all in the image plane: coplanar
    flat /= np.linalg.norm(flat, axis=1, keepdims=True)
    for m in ps.METHODS:
        with pytest.raises(ValueError, match="light directions are coplanar"):
            ps.normals(Y, jnp.asarray(flat), method=m)
    with pytest.raises(ValueError, match="no pixels"):
        ps.normals(jnp.ones((0, 6)), jnp.asarray(L))
    bad = L.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match=r"`lights` rows \[3\] are not finite"):
        ps.normals(Y, jnp.asarray(bad))
    # per pixel: lights left usable by the weights all in one plane -> not valid, finite
    w = np.zeros((10, 6))
    w[:, :2] = 1
    r = ps.normals(Y, jnp.asarray(L), weights=jnp.asarray(w), method="robust")
    assert not np.any(np.asarray(r.valid))
    for f in (r.normals, r.albedo, r.confidence, r.std_error, r.outlier_fraction):
        assert np.all(np.isfinite(np.asarray(f)))


def _specular_scene(P, K, seed, beta=0.6, mu=0.15):
    """Lambertian + a Torrance-Sparrow-like Gaussian lobe (view +z), attached shadows, 0.5 %
    noise; returns Y, L, N, and the specular part relative to the albedo ``(P, K)``."""
    rng = np.random.default_rng(seed)
    L, N = _lights(K, rng, np.radians(60)), _normals(P, rng)
    rho = rng.uniform(0.3, 0.9, P)
    H = L + np.array([0, 0, 1.0])
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    phi = np.arccos(np.clip(N @ H.T, -1, 1))
    nl = N @ L.T
    spec = beta * np.exp(-((phi / mu) ** 2)) / np.maximum(N[:, 2:], 0.1) * (nl > 0)
    Y = rho[:, None] * np.maximum(nl, 0) + spec
    Y *= 1 + 0.005 * rng.standard_normal(Y.shape)
    return Y.astype(np.float32), L.astype(np.float32), N, spec / rho[:, None]


def test_robust_rejects_highlights_and_reports_them():
    """Highlights are cut and flagged. The number flagged is close to the number of detectable
    highlight readings (above 3x the noise): measured 0.81 of them for irls_curve (8 steps) and
    0.50 for robust (4 steps: its noise scale is still shrinking, so it keeps more of the
    weakest highlight readings, those within ~5x the noise, in the fit and flags fewer; its
    normals are nevertheless the more accurate, 0.50 against 0.53 deg, and its flags the more
    specific, clean pixels 0.036 against 0.077)."""
    Y, L, N, spec = _specular_scene(3000, 24, 8)
    res = {m: ps.normals(jnp.asarray(Y), jnp.asarray(L), method=m) for m in ps.METHODS}
    err = {m: float(jnp.mean(ps.angular_error(r.normals, N))) for m, r in res.items()}
    assert err["robust"] < 0.5 * err["trimmed"] and err["trimmed"] < err["lstsq"], err
    assert err["robust"] < err["irls_curve"] < 0.5 * err["trimmed"], err
    # clean: no reading raised by 0.2 % (below the noise); shiny: two or more by > 5 %
    clean, shiny = np.all(spec < 0.002, axis=1), np.sum(spec > 0.05, axis=1) >= 2
    detectable = spec > 0.015  # three times the noise
    for m, low in (("irls_curve", 0.7), ("robust", 0.45)):
        r = res[m]
        f, conf = np.asarray(r.outlier_fraction), np.asarray(r.confidence)
        assert np.all((f >= 0) & (f <= 1)) and np.all((conf >= 0) & (conf <= 1))
        # highlights are flagged where they are, and lower the confidence
        assert f[shiny].mean() > 2 * f[clean].mean(), (m, f[shiny].mean(), f[clean].mean())
        assert conf[clean].mean() > conf[shiny].mean() + 0.1, m
        # the number flagged is close to the number of detectable highlight readings
        flagged = f * np.sum((N @ L.T) > 0.05, axis=1)
        ratio = flagged[shiny].mean() / detectable[shiny].sum(axis=1).mean()
        assert low < ratio < 1.4, (m, ratio)
        # the standard error reflects the noise (0.5 %): a fraction of a degree where clean
        std = np.degrees(np.asarray(r.std_error)[clean])
        assert 0.01 < np.median(std) < 1.0, np.median(std)


def test_robust_recovers_normals_under_a_shading_curve():
    """Noise-free ``y = ρ s (1 + a (s − 1))``, ``s = max(n·l, 0)``, ``a`` uniform in [−0.8, 0.8]
    per pixel (the robust method's own model): the joint solve of the normal and the curve
    finds the normals where least squares and the curve-dividing IRLS stay biased. Measured
    (12 / 48 lights): lstsq 5.4 / 5.0, irls_curve 3.6 / 3.3, robust 0.52 / 0.35 deg mean."""
    rng = np.random.default_rng(21)
    for K in (12, 48):
        L, N = _lights(K, rng), _normals(1000, rng)
        rho, a = rng.uniform(0.2, 0.9, 1000), rng.uniform(-0.8, 0.8, 1000)
        s = np.maximum(N @ L.T, 0)
        Y = (rho[:, None] * s * (1 + a[:, None] * (s - 1))).astype(np.float32)
        e = {}
        for m in ("lstsq", "irls_curve", "robust"):
            r = ps.normals(jnp.asarray(Y), jnp.asarray(L, jnp.float32), method=m)
            assert bool(jnp.all(r.valid)), m
            e[m] = float(jnp.mean(ps.angular_error(r.normals, N)))
        assert e["robust"] < 1.0 and e["robust"] < 0.25 * e["irls_curve"], (K, e)
        assert e["irls_curve"] < e["lstsq"], (K, e)
        np.testing.assert_allclose(np.median(np.asarray(r.albedo) / rho), 1.0, atol=2e-3)


def test_outlier_fraction_is_small_on_clean_gaussian_noise():
    rng = np.random.default_rng(11)
    L, N = _lights(24, rng), _normals(2000, rng)
    Y = 0.6 * np.maximum(N @ L.T, 0) + rng.normal(0, 0.003, (2000, 24))
    r = ps.normals(jnp.asarray(Y, jnp.float32), jnp.asarray(L, jnp.float32), method="robust")
    f = np.asarray(r.outlier_fraction)[np.asarray(r.valid)]
    assert f.mean() < 0.05, f.mean()  # measured 0.034
    assert np.asarray(r.confidence)[np.asarray(r.valid)].mean() > 0.9


def test_batch_equals_single_and_block_boundaries():
    """A pixel's result does not depend on the batch or block it is solved in (up to float32
    rounding, which the reweighting amplifies: one pixel alone against the same pixel in a
    16 421-pixel batch differs by up to 2.4e-5 in a normal component with the code before
    issue 14 item 4's robust restructuring, 4.8e-5 = 0.003 deg after, measured over 35
    pixels of this scene; the number of readings used is the same)."""
    P = ps.CHUNK + 37  # several blocks, the last one shorter or overlapping
    Y, L, N, _ = _specular_scene(P, 12, 9)
    full = ps.normals(jnp.asarray(Y), jnp.asarray(L), method="robust")
    b = ps.ROBUST_BLOCK * 96 // 12  # the robust method's blocks at 12 lights
    idx = [0, 1, b - 1, b, ps.CHUNK - 1, ps.CHUNK, P - b, P - 1]  # P - b: the last, moved block
    for i in idx:
        one = ps.normals(jnp.asarray(Y[i : i + 1]), jnp.asarray(L), method="robust")
        np.testing.assert_allclose(one.normals[0], full.normals[i], atol=6e-5)
        np.testing.assert_allclose(one.confidence[0], full.confidence[i], atol=2e-5)
        assert int(one.num_used[0]) == int(full.num_used[i])


def test_float64():
    from jax import config

    rng = np.random.default_rng(10)
    L, N = _lights(10, rng), _normals(200, rng)
    Y = 0.5 * np.maximum(N @ L.T, 0)
    prev = config.read("jax_enable_x64")
    config.update("jax_enable_x64", True)
    try:
        for m in ps.METHODS:
            w = (N @ L.T > 0).astype(float) if m != "robust" else None
            r = ps.normals(
                jnp.asarray(Y), jnp.asarray(L), method=m, weights=w, drop_dark=0.0, drop_bright=0.0
            )
            assert r.normals.dtype == jnp.float64 and r.confidence.dtype == jnp.float64
            ok = np.asarray(r.valid)
            assert ok.mean() > 0.9
            e = np.asarray(ps.angular_error(r.normals[ok], N[ok]))
            assert e.max() < 1e-5, (m, e.max())
    finally:
        config.update("jax_enable_x64", prev)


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


def test_lights_from_ball_with_the_brightest_blob_at_the_box_edge():
    """The pipeline crops ball frames to the mask's bounding box, so the rim touches the image
    edge. A bright reflection there (a chrome ball mirrors the room, most strongly at grazing)
    put the highlight window across the edge: an IndexError (its row and column ranges were
    clipped separately). Now the window is clipped on all sides: every frame gives a unit
    direction, the reflection's frame a wrong one that calibrate_lights' check against the
    nominal angles then names."""
    rng = np.random.default_rng(5)
    L = _lights(4, rng, np.radians(50))
    imgs, mask = _chrome_ball(L)
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    box = np.s_[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
    imgs, mask = imgs[:, box[0], box[1]], mask[box]
    for k, (y, x) in enumerate(((-2, mask.shape[1] // 2), (mask.shape[0] // 2, -2))):
        x, y = x % mask.shape[1], y % mask.shape[0]
        imgs[k, max(0, y - 3) : y + 4, max(0, x - 3) : x + 4] = (
            5.0 * mask[max(0, y - 3) : y + 4, max(0, x - 3) : x + 4]
        )
    est = ps.lights_from_ball(imgs, mask)
    np.testing.assert_allclose(np.linalg.norm(est, axis=1), 1.0, atol=1e-9)
    err = np.degrees(np.arccos(np.clip(np.sum(est * L, axis=1), -1, 1)))
    assert err[2:].max() < 1.0 and err[:2].min() > 20, err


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


def test_cli_normals_with_ball_calibration(tmp_path, capsys):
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
    # the object's own (matte) sphere given as the ball: refused naming its first image, not
    # lights wrong by their own angle (the brightest point of a matte sphere is where n = l)
    capsys.readouterr()
    bad = ["normals", "--images", str(obj), "--ball", str(obj), "--out", str(tmp_path / "o2")]
    assert main(bad) == 1
    err = capsys.readouterr().err
    assert f"{obj / '000.png'}: " in err and "a matte sphere" in err, err
    assert not (tmp_path / "o2").exists()
    # the check itself: every light of a matte sphere refused, a mirror's highlight taken
    shade = np.stack([np.maximum(N @ l, 0) * inside for l in L]) + 0.02 * inside
    with pytest.raises(ps.NotAMirrorBall) as e:
        ps.lights_from_ball(shade[3:], inside)
    assert e.value.index == 0 and "% of the ball is above half" in e.value.reason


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
    # a missing lights file is named before any image is decoded (here b.png would fail)
    with pytest.raises(DataError, match=r"nope\.txt: cannot read"):
        read_ps_folder(d, lights=tmp_path / "nope.txt")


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


def _grad_normals(z):
    n = np.stack([-np.gradient(z, axis=1), np.gradient(z, axis=0), np.ones_like(z)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_height_integration_across_a_discontinuity_and_outliers():
    H = W = 48
    y, x = np.mgrid[0:H, 0:W].astype(float)
    # a tilted plane cut by a gap in the mask: the two sides integrate independently
    n = _grad_normals(0.3 * x + 0.1 * y)
    mask = np.ones((H, W), bool)
    mask[:, 23:26] = False
    left = mask & (x < 23)
    for m, limit in (("poisson", 0.01), ("l1", 0.01), ("fc", None)):
        z = np.asarray(ps.height_from_normals(jnp.asarray(n), jnp.asarray(mask), method=m))
        e = z[left] - (0.3 * x + 0.1 * y)[left]
        rms = np.sqrt(np.mean((e - e.mean()) ** 2))
        if limit is None:
            assert rms > 1.0  # the periodic FFT solution bends the planes
        else:
            assert rms < limit, (m, rms)
    # 5 % random normals: L1 is robust by itself; weighted Poisson needs their confidence 0
    z0 = 3 * np.sin(2 * np.pi * x / W) * np.cos(2 * np.pi * y / H)
    rng = np.random.default_rng(12)
    nb = _grad_normals(z0)
    bad = rng.uniform(size=(H, W)) < 0.05
    rnd = rng.normal(size=(H, W, 3))
    rnd[..., 2] = np.abs(rnd[..., 2]) + 0.3
    nb[bad] = (rnd / np.linalg.norm(rnd, axis=-1, keepdims=True))[bad]
    conf = jnp.asarray(np.where(bad, 0.0, 1.0))

    def rms(z):
        e = np.asarray(z) - (z0 - z0.mean())
        return np.sqrt(np.mean((e - e.mean()) ** 2))

    fc = rms(ps.height_from_normals(jnp.asarray(nb)))
    l1 = rms(ps.height_from_normals(jnp.asarray(nb), method="l1"))
    wp = rms(ps.height_from_normals(jnp.asarray(nb), method="poisson", confidence=conf))
    assert l1 < 0.3 * fc and wp < 0.1 * fc, (fc, l1, wp)
    with pytest.raises(ValueError, match="the mask selects no pixel"):
        ps.height_from_normals(jnp.asarray(nb), jnp.zeros((H, W), bool), method="poisson")
    with pytest.raises(ValueError, match="`method` must be one of"):
        ps.height_from_normals(jnp.asarray(nb), method="magic")


def test_grey_silk_has_no_chroma_and_robust_beats_trimmed():
    """The synthetic woven silk's neutral variants (issue 17): no chroma, so the SUV projection
    has no signal, and grey photometric stereo keeps part of the sheen's bias (the reflection
    fit's --normals refine removes the rest). The shading curve of the robust method takes out
    most of it. Measured (32², the simulator's 12 PS lights, noise-free): lstsq 12.6, trimmed
    12.6, irls 9.09, irls_curve 4.53, robust 2.91 deg."""
    from silkjax import synthetic
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene, _direction

    K = 12
    L = np.array([_direction(35.0 if i % 2 == 0 else 55.0, -180.0 + 30.0 * i) for i in range(K)])
    sc = SyntheticScene(SimulationOptions(32, 32, dye="grey"))
    v = np.array([0.0, 0.0, 1.0])
    Y = np.stack([synthetic.render_bands(sc.sample, sc.diffuse[..., :3], l, v) for l in L])
    Y = Y.reshape(K, -1, 3).transpose(1, 0, 2).astype(np.float32)
    _, chroma = ps.specular_free(jnp.asarray(Y))
    assert float(jnp.max(chroma)) < 1e-4
    gt = sc.sample.normals.reshape(-1, 3)
    e = {
        m: float(
            jnp.mean(
                ps.angular_error(
                    ps.normals(
                        jnp.asarray(Y.mean(2)), jnp.asarray(L, jnp.float32), method=m
                    ).normals,
                    gt,
                )
            )
        )
        for m in ps.METHODS
    }
    assert e["robust"] < e["irls_curve"] < e["irls"] < e["trimmed"], e
    assert e["robust"] > 2.0, e  # still biased: what --normals refine is for


# ---- per-pixel lights, confidence into the refine prior (issue 17) ---------------------------


def _near_lamp_scene(P=600, K=12, seed=21):
    """Points of a 2x2 patch (z = 0) under K point lamps at 1.5-2.5 patch half-widths: each
    point sees each lamp from its own direction. Lambertian, noise-free, light fall-off already
    divided out (the caller's job)."""
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-1, 1, (P, 2)), np.zeros(P)])
    lamps = _lights(K, rng, np.radians(50)) * rng.uniform(1.5, 2.5, (K, 1))
    Lp = lamps[None] - X[:, None]
    Lp /= np.linalg.norm(Lp, axis=-1, keepdims=True)
    N = _normals(P, rng)
    N = N + np.array([0, 0, 2.0])  # within ~30 deg of the view: few attached shadows
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    Y = rng.uniform(0.2, 0.9, (P, 1)) * np.maximum(np.einsum("pc,pkc->pk", N, Lp), 0)
    return Y.astype(np.float32), Lp.astype(np.float32), N


@pytest.mark.parametrize("K", [12, 48])
def test_per_pixel_lights_equal_shared_lights_when_all_the_same(K):
    """Shared and per-pixel lights give the same results, to float rounding. The two paths
    group their sums differently (light-major matmuls, from ps.MOMENT_LIGHTS lights on
    moments, against per-pixel sums), and a rounding difference can tip a reading at the
    biweight or shadow cut: a few normals then move by up to ~0.03 deg (measured: 3 of 1800
    components by up to 4.4e-4 at 12 lights), and a pixel left with 5 usable readings for the
    joint solve's 4 unknowns amplifies plain rounding (after issue 14 item 4's restructuring
    of the shared-light sums: 2.4e-3 on one such pixel of 600, the same readings used), so
    the bound is 3e-3 with at most 1 % of the components beyond 2e-4; a confidence moves by
    ~1/K where a reading tips at the outlier cut."""
    assert 12 < ps.MOMENT_LIGHTS <= 48  # both sum paths of the shared-light IRLS are covered
    Y, L, N, _ = _specular_scene(600, K, 17)
    Lp = np.broadcast_to(L, (600, K, 3)).copy()
    for m in ("lstsq", "robust"):  # trimmed and irls share these per-pixel solves
        a = ps.normals(jnp.asarray(Y), jnp.asarray(L), method=m)
        b = ps.normals(jnp.asarray(Y), jnp.asarray(Lp), method=m)
        np.testing.assert_allclose(np.asarray(b.normals), np.asarray(a.normals), atol=3e-3)
        assert np.mean(np.abs(np.asarray(b.normals) - np.asarray(a.normals)) > 2e-4) < 0.01
        # one reading tipping at the outlier cut moves a confidence by about 1/K
        dc = np.abs(np.asarray(b.confidence) - np.asarray(a.confidence))
        assert np.all(dc < 1.0 / K + 2e-3) and np.mean(dc > 2e-3) < 0.01, dc.max()
        np.testing.assert_array_equal(np.asarray(b.valid), np.asarray(a.valid))


def test_near_lamp_needs_per_pixel_lights():
    """A near lamp: per-pixel directions recover the normals exactly with every method, the
    mean directions shared by all pixels do not (measured: 3-5 deg mean)."""
    Y, Lp, N = _near_lamp_scene()
    shared = Lp.mean(axis=0)
    shared /= np.linalg.norm(shared, axis=1, keepdims=True)
    for m in ("lstsq", "robust"):
        r = ps.normals(jnp.asarray(Y), jnp.asarray(Lp), method=m)
        e = np.asarray(ps.angular_error(r.normals, N))
        assert np.all(np.asarray(r.valid)) and e.max() < 0.1, (m, e.max())
        s = ps.normals(jnp.asarray(Y), jnp.asarray(shared), method=m)
        assert float(jnp.mean(ps.angular_error(s.normals, N))) > 2.0, m
    # the pipeline's entry point takes them too, and returns the confidence
    from silkjax.pipeline import ps_normals

    Y3 = np.repeat(Y[:, :, None], 3, axis=2)
    Wt = np.ones(Y.shape, np.float32)
    # grey observations: SUV has no chroma, the trimmed grey fallback gives the normals
    n, valid, albedo, conf = ps_normals(Y3, Wt, Lp, "suv", return_confidence=True)
    assert np.asarray(ps.angular_error(jnp.asarray(n), N)).max() < 0.1
    assert conf.shape == (Y.shape[0],) and np.all((conf > 0.5) & (conf <= 1))
    assert len(ps_normals(Y3, Wt, Lp, "suv")) == 3  # the three-entry form is kept


def test_per_pixel_lights_bad_input():
    Y, Lp, _ = _near_lamp_scene(P=20)
    with pytest.raises(ValueError, match=r"`lights` must have shape \(12, 3\) \(shared\) or"):
        ps.normals(jnp.asarray(Y), jnp.asarray(Lp[:5]))
    flat = Lp.copy()
    flat[3, :, 2] = 0.0  # pixel 3's lights all in the image plane
    with pytest.raises(ValueError, match=r"per-pixel light directions of 1 pixels \(first \[3\]\)"):
        ps.normals(jnp.asarray(Y), jnp.asarray(flat), method="robust")
    bad = Lp.copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError, match=r"pixels \[7\] are not finite"):
        ps.normals(jnp.asarray(Y), jnp.asarray(bad))
    with pytest.raises(ValueError, match="`curve` must be in"):
        ps.normals(jnp.asarray(Y), jnp.asarray(Lp), method="robust", curve=2.0)


def test_tile_passes_the_ps_confidence_to_the_refine_prior(monkeypatch):
    """solve_tile hands photometric stereo's confidence to the reflection fit, which scales the
    normal prior by it: a pixel of low confidence is pulled less towards its PS normal."""
    from types import SimpleNamespace

    from silkjax import fit
    from silkjax.pipeline import FitSettings, reflection, tiles

    Y, L, N, _ = _specular_scene(64, 12, 23)
    Y[:8] += np.where(np.arange(12) < 4, 0.5, 0.0).astype(np.float32)  # 8 pixels: bad readings
    P, J = Y.shape[0], 5
    seen = {}

    class Stop(Exception):
        pass

    def fake_models(y, w, Lf, V, N0, settings, n, confidence=None):
        seen["confidence"] = confidence
        raise Stop

    monkeypatch.setattr(tiles, "fit_tile_models", fake_models)
    inp = SimpleNamespace(
        y0=0, y1=1, y=np.ones((P, J, 3), np.float32), w=np.ones((P, J, 3), np.float32),
        Y=np.repeat(Y[:, :, None], 3, axis=2), Wt=np.ones((P, 12), np.float32), normals=None,
    )  # fmt: skip
    cap = SimpleNamespace(width=P, fit_refractive_index=False, refractive_index=1.5)
    ctx = SimpleNamespace(tile_pixels=P, lights=L, L=np.zeros((J, 3)), V=np.zeros((J, 3)))
    settings = FitSettings(normals="refine", ps_method="robust")
    with pytest.raises(Stop):
        tiles.solve_tile(cap, ctx, inp, settings)
    conf = seen["confidence"]
    expect = ps.normals(jnp.asarray(Y), jnp.asarray(L), weights=jnp.ones((P, 12)), method="robust")
    np.testing.assert_allclose(conf, np.asarray(expect.confidence), atol=1e-4)
    assert conf[:8].mean() < conf[8:].mean() - 0.1
    # ... and the reflection fit's normal prior is proportional to it
    captured = {}

    def fake_fit(*a, **kw):
        captured["normal_weight"] = np.asarray(kw["normal_weight"])
        raise Stop

    monkeypatch.setattr(fit, "fit_reflectance", fake_fit)
    with pytest.raises(Stop):
        reflection.fit_tile_models(inp.y, inp.w, ctx.L, ctx.V, N, settings, 1.5, conf)
    wt = captured["normal_weight"]
    np.testing.assert_allclose(wt, reflection.NORMAL_PRIOR * np.clip(conf, 1e-3, 1), rtol=1e-6)
    assert wt[:8].mean() < wt[8:].mean()


@pytest.mark.parametrize("method", ps.METHODS)
def test_non_finite_observations_are_left_out_like_weight_zero(method):
    """Every method finds the usable observations inside its blocks (issue 14): a NaN or an
    infinite reading without weights must give the same fit as a 0 reading with weight 0
    (the weighted path prepares its inputs for the whole image first)."""
    rng = np.random.default_rng(14)
    Y, L, _, _ = _specular_scene(700, 12, 14)
    bad = rng.random(Y.shape) < 0.03
    Yn = np.where(bad, np.nan, Y)
    Yn[0, 0], Yn[1, 1] = np.inf, -np.inf
    bad[0, 0] = bad[1, 1] = True
    a = ps.normals(jnp.asarray(Yn), jnp.asarray(L), method=method)
    b = ps.normals(
        jnp.asarray(np.where(bad, 0.0, Y)),
        jnp.asarray(L),
        weights=jnp.asarray((~bad).astype(np.float32)),
        method=method,
    )
    for r in (a, b):
        assert np.all(np.isfinite(np.asarray(r.normals))) and np.all(np.isfinite(r.confidence))
    np.testing.assert_array_equal(a.valid, b.valid)
    d = np.max(np.abs(np.asarray(a.normals) - np.asarray(b.normals)), axis=1)
    # the two paths round differently; a reading at a reweighting cut may tip in a few pixels
    assert np.mean(d < 1e-4) >= 0.99, np.sort(d)[-10:]
    assert np.mean(np.asarray(a.num_used) == np.asarray(b.num_used)) >= 0.99
    assert int(np.asarray(a.num_used)[0]) <= 11 and int(np.asarray(a.num_used)[1]) <= 11


def _same(a, b):
    return all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_pixel_groups_in_threads_are_bitwise_one_call(dtype, monkeypatch):
    """Concrete input split into pixel groups computed in threads gives bitwise the results
    of one call, for the robust method and least squares, with NaN readings, a pixel count
    that is not a multiple of the block, float32 and float64; ``SILKJAX_PS_THREADS`` sets the
    number of groups like the keyword."""
    from jax import config

    monkeypatch.setattr(ps, "MIN_GROUP_BLOCKS", 1)
    monkeypatch.setattr(ps, "MIN_GROUP_BLOCKS_LSTSQ", 1)  # small input, still split
    P, K = 2 * 2048 + 37, 96  # robust: 5 blocks of 1024 px, lstsq: 3 of 2048
    Y, L, _, _ = _specular_scene(P, K, 21)
    rng = np.random.default_rng(3)
    Y[rng.random(Y.shape) < 0.02] = np.nan
    Y[7, :] = np.nan  # a pixel with no readings at all
    prev = config.read("jax_enable_x64")
    config.update("jax_enable_x64", dtype == "float64")
    try:
        Yj, Lj = jnp.asarray(Y.astype(dtype)), jnp.asarray(L.astype(dtype))
        for m in ("robust", "lstsq"):
            assert len(ps._groups(Yj.shape, m, False, False, 2)) == 2
            one = ps.normals(Yj, Lj, method=m, threads=1)
            assert one.normals.dtype == jnp.dtype(dtype)
            two = ps.normals(Yj, Lj, method=m, threads=2)
            assert _same(one, two), m
            monkeypatch.setenv("SILKJAX_PS_THREADS", "3")
            assert _same(one, ps.normals(Yj, Lj, method=m)), m
            monkeypatch.delenv("SILKJAX_PS_THREADS")
            assert bool(jnp.all(jnp.isfinite(two.normals))) and not bool(two.valid[7])
    finally:
        config.update("jax_enable_x64", prev)


def test_pixel_groups_only_for_concrete_large_input(monkeypatch):
    """Under a trace (jit) the call stays one program; small input is not split; a bad
    thread count is a clear error."""
    monkeypatch.setattr(ps, "MIN_GROUP_BLOCKS", 1)
    monkeypatch.setattr(ps, "MIN_GROUP_BLOCKS_LSTSQ", 1)
    Y, L, _, _ = _specular_scene(2 * 2048 + 37, 96, 22)
    calls = []
    inner = ps._normals

    def counting(*a, **k):
        calls.append(a[0].shape)
        return inner(*a, **k)

    monkeypatch.setattr(ps, "_normals", counting)
    eager = ps.normals(jnp.asarray(Y), jnp.asarray(L), method="robust", threads=2)
    assert len(calls) == 2
    calls.clear()
    traced = jax.jit(lambda y: ps.normals(y, jnp.asarray(L), method="robust", threads=2))(Y)
    assert calls == [Y.shape]
    # one program inside the caller's jit: the same blocks, XLA's fusion and so its rounding
    # may differ (float32, the reweighting amplifies it)
    np.testing.assert_allclose(traced.normals, eager.normals, atol=1e-4)
    calls.clear()
    ps.normals(jnp.asarray(Y[:1000]), jnp.asarray(L), method="robust", threads=2)
    assert calls == [(1000, 96)]
    with pytest.raises(ValueError, match="threads"):
        ps.normals(jnp.asarray(Y), jnp.asarray(L), threads=0)
    monkeypatch.setenv("SILKJAX_PS_THREADS", "two")
    with pytest.raises(ValueError, match="SILKJAX_PS_THREADS"):
        ps.normals(jnp.asarray(Y), jnp.asarray(L))
