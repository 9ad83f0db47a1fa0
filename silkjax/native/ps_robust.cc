// silkjax native kernel: photometric.normals(method="robust") for one band (or the grey signal
// of several), lights shared by all pixels, per pixel in C++.
//
// Same algorithm as silkjax/photometric.py (_joint_t, _solve_joint, _finish_t, _tail):
//   - start: least squares over the usable readings (u = finite reading, times the given weight
//     clipped at 0 and 0 where that is not finite); noise scale from its residuals (3 dof);
//   - `iterations` steps of the joint biweight IRLS: the noise scale sigma (RMS of the current
//     residuals over the readings the previous weights kept, dof 3 or 4, floor 1e-3 rho + tiny,
//     divided by the truncated-RMS consistency factor kappa), Tukey weights
//     (1 - (r / (threshold sigma))^2)^2 cut at the attached shadow (n.l <= shadow), and the 4x4
//     weighted least squares [G v; v' beta] (rho n, c) = (r, q) by its Schur complement with
//     the clip |c| <= curve rho (from step `curve_from`; before it, and in pixels whose new
//     weights keep fewer than `curve_min` readings, the 3x3 Lambertian solve, dof 3);
//   - the diagnostics of _finish_t and the outputs of _tail (albedo, residual, valid, num_used,
//     outlier_fraction, std_error, confidence, normals), and for several bands the per-band
//     albedo from the shading with the fitted curve as a gain (photometric._normals).
// The sums are taken directly per pixel (no moment expansion). Pixels go SIMD_W at a time, one
// pixel per vector lane (structure of arrays: a block's readings are transposed into a
// thread-local (K, W) scratch that stays in L1), so the per-reading work and the per-pixel
// solves are both vector code; the threads take blocks of pixels from a shared counter.
// Subnormals are flushed to zero as in XLA's threads. Built with -O3 -ffp-contract=fast and no
// -ffast-math (NaN/inf tests keep their meaning).

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <thread>
#include <vector>

#if defined(__SSE__)
#include <xmmintrin.h>
#endif


namespace {

#if defined(SILKJAX_PS_VEC_BYTES)
constexpr int kVecBytes = SILKJAX_PS_VEC_BYTES;
#elif defined(__AVX512F__)
constexpr int kVecBytes = 64;
#elif defined(__AVX__)
constexpr int kVecBytes = 32;
#else
constexpr int kVecBytes = 16;
#endif

typedef float vf __attribute__((vector_size(kVecBytes)));
typedef double vd __attribute__((vector_size(kVecBytes)));
typedef int32_t vfi __attribute__((vector_size(kVecBytes)));
typedef int64_t vdi __attribute__((vector_size(kVecBytes)));

template <typename T>
struct Vec;
template <>
struct Vec<float> {
  typedef vf V;
  typedef vfi M;
};
template <>
struct Vec<double> {
  typedef vd V;
  typedef vdi M;
};

template <typename T>
using V_t = typename Vec<T>::V;
template <typename T>
using M_t = typename Vec<T>::M;

template <typename T>
constexpr int lanes() {
  return kVecBytes / int(sizeof(T));
}

// mask ? a : b (mask lanes all ones or all zeros)
template <typename T>
inline V_t<T> sel(M_t<T> m, V_t<T> a, V_t<T> b) {
  typedef M_t<T> M;
  M ia, ib;
  std::memcpy(&ia, &a, sizeof a);
  std::memcpy(&ib, &b, sizeof b);
  M r = (m & ia) | (~m & ib);
  V_t<T> out;
  std::memcpy(&out, &r, sizeof out);
  return out;
}

template <typename T>
inline V_t<T> splat(T x) {
  V_t<T> v;
  for (int j = 0; j < lanes<T>(); ++j) v[j] = x;
  return v;
}

// jnp.maximum / jnp.minimum for non-NaN operands
template <typename T>
inline V_t<T> vmax(V_t<T> a, V_t<T> b) {
  return sel<T>(a > b, a, b);
}
template <typename T>
inline V_t<T> vmin(V_t<T> a, V_t<T> b) {
  return sel<T>(a < b, a, b);
}
template <typename T>
inline V_t<T> vabs(V_t<T> a) {
  return sel<T>(a < V_t<T>{}, -a, a);
}
template <typename T>
inline V_t<T> vsqrt(V_t<T> a) {
  V_t<T> r;
  for (int j = 0; j < lanes<T>(); ++j) r[j] = std::sqrt(a[j]);
  return r;
}
template <typename T>
inline M_t<T> vfinite(V_t<T> a) {
  // finite: |a| <= max (false for NaN and inf)
  return vabs<T>(a) <= splat<T>(std::numeric_limits<T>::max());
}

template <typename T>
struct Opts {
  int K, B, iterations, curve_from, min_obs;
  bool has_w;
  T threshold, shadow, curve, kappa, outlier_cut, conf_scale, curve_min;
};

// Closed-form symmetric 3x3: adjugate (upper triangle) and determinant (_linalg.adjugate_sym3)
template <typename T>
struct Adj {
  V_t<T> A, B, C, E, F, I, det;
};
template <typename T>
inline Adj<T> adjugate(const V_t<T>* g) {
  typedef V_t<T> V;
  const V a = g[0], b = g[1], c = g[2], d = g[3], e = g[4], f = g[5];
  Adj<T> r;
  r.A = d * f - e * e;
  r.B = c * e - b * f;
  r.C = b * e - c * d;
  r.E = a * f - c * c;
  r.F = b * c - a * e;
  r.I = a * d - b * b;
  r.det = a * r.A + b * r.B + c * r.C;
  return r;
}

// _solve_joint: returns x (3), c; det of the Gram
template <typename T>
inline void solve_joint(const V_t<T>* g, const V_t<T>* r, const V_t<T>* v, V_t<T> beta, V_t<T> q,
                        T curve, bool joint, M_t<T> allow, V_t<T>* x, V_t<T>* c,
                        V_t<T>* det) {
  typedef V_t<T> V;
  const V zero{}, one = splat<T>(1);
  Adj<T> a = adjugate<T>(g);
  // one division per pixel, then products (the JAX path divides each component: the same to
  // an ulp)
  const V rsafe = one / sel<T>(vabs<T>(a.det) > zero, a.det, one);
  auto inv = [&](const V* t, V* o) {
    o[0] = (a.A * t[0] + a.B * t[1] + a.C * t[2]) * rsafe;
    o[1] = (a.B * t[0] + a.E * t[1] + a.F * t[2]) * rsafe;
    o[2] = (a.C * t[0] + a.F * t[1] + a.I * t[2]) * rsafe;
  };
  *det = a.det;
  V u[3];
  inv(r, u);
  if (!joint) {
    x[0] = u[0];
    x[1] = u[1];
    x[2] = u[2];
    *c = zero;
    return;
  }
  V z[3];
  inv(v, z);
  const V den = beta - (v[0] * z[0] + v[1] * z[1] + v[2] * z[2]);
  const M_t<T> good = (den > splat<T>(T(1e-6)) * beta) & allow;
  V cc = (q - (v[0] * u[0] + v[1] * u[1] + v[2] * u[2])) / sel<T>(good, den, one);
  cc = sel<T>(good, cc, zero);
  V xx[3] = {u[0] - cc * z[0], u[1] - cc * z[1], u[2] - cc * z[2]};
  const V rho = vsqrt<T>(xx[0] * xx[0] + xx[1] * xx[1] + xx[2] * xx[2]);
  const V lim = splat<T>(curve) * rho;
  const V cl = vmin<T>(vmax<T>(cc, -lim), lim);
  for (int m = 0; m < 3; ++m) x[m] = xx[m] + (cc - cl) * z[m];
  *c = cl;
}

// Thread-local scratch for one block of W pixels: (K, W) readings, usable weights, weights.
template <typename T>
struct Scratch {
  std::vector<V_t<T>> y, u, w, r;
  explicit Scratch(int K) : y(K), u(K), w(K), r(K) {}
};

// Outputs (T unless noted), each (P, ...) in pixel order.
struct Outs {
  void *normals, *albedo, *residual, *outlier_fraction, *std_error, *confidence;
  uint8_t* valid;
  int32_t* num_used;
};

// One block of W pixels starting at p0 (n <= W of them real).
template <typename T>
void block(const Opts<T>& o, const T* Y, const T* Wt, const T* Bands, const T* lx, const T* ly,
           const T* lz, const T* const* ll, int64_t p0, int n, Scratch<T>& s, const Outs& out) {
  typedef V_t<T> V;
  typedef M_t<T> M;
  constexpr int W = lanes<T>();
  const int K = o.K;
  const V zero{}, one = splat<T>(1);
  const V tiny = splat<T>(std::numeric_limits<T>::min());
  // transpose in: y (0 where not finite), u (usable weight); lanes past the end read pixel
  // p0 again (their outputs are not written)
  // (scalar copies into the lanes, then the tests on whole vectors; lanes past the block's n
  // pixels repeat pixel p0, their outputs are not written)
  for (int j = 0; j < W; ++j) {
    const int64_t row = (p0 + (j < n ? j : 0)) * int64_t(K);
    const T* yp = Y + row;
    for (int k = 0; k < K; ++k) s.y[k][j] = yp[k];
    if (o.has_w) {
      const T* wp = Wt + row;
      for (int k = 0; k < K; ++k) s.u[k][j] = wp[k];
    }
  }
  for (int k = 0; k < K; ++k) {
    const V v = s.y[k];
    const M fin = vfinite<T>(v);
    s.y[k] = sel<T>(fin, v, zero);
    if (o.has_w) {
      const V wv = s.u[k];
      s.u[k] = sel<T>(fin & vfinite<T>(wv), vmax<T>(wv, zero), zero);
    } else {
      s.u[k] = sel<T>(fin, one, zero);
    }
  }
  V* __restrict yy = s.y.data();
  V* __restrict uu = s.u.data();
  V* __restrict ww = s.w.data();
  // start: least squares over the usable readings
  V g[6] = {}, r[3] = {};
  for (int k = 0; k < K; ++k) {
    const T a = lx[k], b = ly[k], c = lz[k];
    const V u = uu[k], uy = u * yy[k];
    g[0] += u * ll[0][k];
    g[1] += u * ll[1][k];
    g[2] += u * ll[2][k];
    g[3] += u * ll[3][k];
    g[4] += u * ll[4][k];
    g[5] += u * ll[5][k];
    r[0] += uy * a;
    r[1] += uy * b;
    r[2] += uy * c;
  }
  V x[3], cv = zero, det;
  solve_joint<T>(g, r, nullptr, zero, zero, o.curve, false, zero == zero, x, &cv, &det);
  V num = zero;
  for (int k = 0; k < K; ++k) {
    const V res = yy[k] - (lx[k] * x[0] + ly[k] * x[1] + lz[k] * x[2]);
    num += uu[k] * res * res;
    ww[k] = uu[k];
  }
  V den = g[0] + g[3] + g[5];
  V dof = splat<T>(3);
  V nb[3] = {x[0], x[1], x[2]};
  const V kappa = splat<T>(o.kappa), thr = splat<T>(o.threshold), shd = splat<T>(o.shadow);
  for (int it = 0; it < o.iterations; ++it) {
    const V rho = vsqrt<T>(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]);
    const V inv_rho = one / sel<T>(rho > zero, rho, one);
    if (it > 0) {  // this solution's residuals over the readings the previous weights kept
      num = zero;
      for (int k = 0; k < K; ++k) {
        const V pred = lx[k] * x[0] + ly[k] * x[1] + lz[k] * x[2];
        const V sk = pred * inv_rho;
        const V curv = cv * sk * (sk - one);
        const V m = sel<T>(ww[k] > zero, uu[k], zero);
        const V r1 = (yy[k] - curv) - pred;
        num += m * r1 * r1;
      }
    }
    V sigma = vmax<T>(vsqrt<T>(num / vmax<T>(den - dof, one)),
                      splat<T>(T(1e-3)) * rho + tiny);
    sigma = sigma / kappa;
    const V inv_ts = one / (thr * sigma);
    const V cut = shd * rho;
    const bool fitted = o.curve > 0 && it >= o.curve_from;
    V G[6] = {}, R[3] = {}, Vv[3] = {}, beta = zero, q = zero;
    den = zero;
    if (fitted) {
      for (int k = 0; k < K; ++k) {
        const T a = lx[k], b = ly[k], c = lz[k];
        const V pred = a * x[0] + b * x[1] + c * x[2];
        const V sk = pred * inv_rho;
        const V s1 = sk - one;
        const V res = yy[k] - pred - cv * sk * s1;
        const V t = res * inv_ts;
        const V tk = vmax<T>(one - t * t, zero);
        const V w = sel<T>(pred > cut, uu[k] * (tk * tk), zero);
        ww[k] = w;
        den += sel<T>(w > zero, uu[k], zero);
        const V wy = w * yy[k], bb = sk * s1, wb = w * bb;
        G[0] += w * ll[0][k];
        G[1] += w * ll[1][k];
        G[2] += w * ll[2][k];
        G[3] += w * ll[3][k];
        G[4] += w * ll[4][k];
        G[5] += w * ll[5][k];
        R[0] += wy * a;
        R[1] += wy * b;
        R[2] += wy * c;
        Vv[0] += wb * a;
        Vv[1] += wb * b;
        Vv[2] += wb * c;
        beta += wb * bb;
        q += wb * yy[k];
      }
    } else {
      for (int k = 0; k < K; ++k) {
        const T a = lx[k], b = ly[k], c = lz[k];
        const V pred = a * x[0] + b * x[1] + c * x[2];
        const V sk = pred * inv_rho;
        const V res = yy[k] - pred - cv * sk * (sk - one);
        const V t = res * inv_ts;
        const V tk = vmax<T>(one - t * t, zero);
        const V w = sel<T>(pred > cut, uu[k] * (tk * tk), zero);
        ww[k] = w;
        den += sel<T>(w > zero, uu[k], zero);
        const V wy = w * yy[k];
        G[0] += w * ll[0][k];
        G[1] += w * ll[1][k];
        G[2] += w * ll[2][k];
        G[3] += w * ll[3][k];
        G[4] += w * ll[4][k];
        G[5] += w * ll[5][k];
        R[0] += wy * a;
        R[1] += wy * b;
        R[2] += wy * c;
      }
    }
    // the curve only where the new weights keep curve_min readings (photometric.ROBUST_CURVE_MIN)
    const M allow = den >= splat<T>(o.curve_min);
    dof = fitted ? sel<T>(allow, splat<T>(4), splat<T>(3)) : splat<T>(3);
    for (int m = 0; m < 3; ++m) nb[m] = x[m] * inv_rho;
    solve_joint<T>(G, R, Vv, beta, q, o.curve, fitted, allow, x, &cv, &det);
    for (int m = 0; m < 6; ++m) g[m] = G[m];
  }
  // _finish_t: diagnostics with the curve term taken out of the observations
  const V rho = vsqrt<T>(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]);
  const M good = (rho > zero) & vfinite<T>(x[0]) & vfinite<T>(x[1]) & vfinite<T>(x[2]);
  const V inv = one / sel<T>(rho > zero, rho, one);
  V nn[3] = {sel<T>(good, x[0] * inv, zero), sel<T>(good, x[1] * inv, zero),
             sel<T>(good, x[2] * inv, one)};
  V n_used = zero, n_lit = zero, swr2 = zero, spr2 = zero;
  for (int k = 0; k < K; ++k) {
    const T a = lx[k], b = ly[k], c = lz[k];
    const V sh = a * nn[0] + b * nn[1] + c * nn[2];
    const V sb = vmin<T>(vmax<T>(a * nb[0] + b * nb[1] + c * nb[2], zero), one);
    const V rr = yy[k] - cv * sb * (sb - one) - rho * sh;
    s.r[k] = rr;
    const V r2 = rr * rr;
    const M pos = ww[k] > zero;
    const M lit = (uu[k] > zero) & (sh > shd);
    n_used += sel<T>(pos, one, zero);
    n_lit += sel<T>(lit, one, zero);
    swr2 += ww[k] * r2;
    spr2 += sel<T>(pos, r2, zero);
  }
  const V trace = g[0] + g[3] + g[5];
  const V scale = trace * trace * trace / splat<T>(27);
  const M ok = (n_used >= splat<T>(T(o.min_obs))) &
               (vabs<T>(det) > splat<T>(T(1e-6)) * vmax<T>(scale, tiny)) & good;
  const V res = vsqrt<T>(swr2 / vmax<T>(trace, one));
  V sigma = vmax<T>(vsqrt<T>(spr2 / vmax<T>(n_used - splat<T>(3), one)),
                    splat<T>(T(1e-3)) * rho + tiny);
  sigma = sigma / kappa;
  const V lim = splat<T>(o.outlier_cut) * sigma;
  V n_out = zero;
  for (int k = 0; k < K; ++k) {
    const T a = lx[k], b = ly[k], c = lz[k];
    const V sh = a * nn[0] + b * nn[1] + c * nn[2];
    const M lit = (uu[k] > zero) & (sh > shd);
    n_out += sel<T>(lit & (vabs<T>(s.r[k]) > lim), one, zero);
  }
  const V frac = n_out / vmax<T>(n_lit, one);
  // _tail
  Adj<T> ad = adjugate<T>(g);
  const V quad = ad.A * nn[0] * nn[0] + ad.E * nn[1] * nn[1] + ad.I * nn[2] * nn[2] +
                 splat<T>(2) * (ad.B * nn[0] * nn[1] + ad.C * nn[0] * nn[2] +
                                ad.F * nn[1] * nn[2]);
  const V safe = sel<T>(vabs<T>(det) > zero, det, one);
  const V var_dir = vmax<T>((ad.A + ad.E + ad.I - quad) / safe, zero);
  const V std_e = sel<T>(ok, vsqrt<T>(var_dir) * res / sel<T>(rho > zero, rho, one), zero);
  const V q2 = std_e / splat<T>(o.conf_scale);
  const V conf = sel<T>(ok, (one - frac) / (one + q2 * q2), zero);
  // invalid pixels: normal (0, 0, 1)
  const V N0 = sel<T>(ok, nn[0], zero), N1 = sel<T>(ok, nn[1], zero), N2 = sel<T>(ok, nn[2], one);
  T* on = static_cast<T*>(out.normals);
  T* oa = static_cast<T*>(out.albedo);
  T* ores = static_cast<T*>(out.residual);
  T* ofr = static_cast<T*>(out.outlier_fraction);
  T* ose = static_cast<T*>(out.std_error);
  T* oc = static_cast<T*>(out.confidence);
  for (int j = 0; j < n; ++j) {
    const int64_t p = p0 + j;
    on[3 * p] = N0[j];
    on[3 * p + 1] = N1[j];
    on[3 * p + 2] = N2[j];
    const bool okj = ok[j] != 0;
    if (o.B == 0) oa[p] = okj ? rho[j] : T(0);
    ores[p] = okj ? res[j] : T(0);
    ofr[p] = okj ? frac[j] : T(0);
    ose[p] = std_e[j];
    oc[p] = conf[j];
    out.valid[p] = okj ? 1 : 0;
    out.num_used[p] = int32_t(n_used[j]);
  }
  if (o.B > 0) {
    // per-band albedo (photometric._normals): sum_k w s y_b gain / sum_k w s^2, s the shading
    // of the (valid) normal, the fitted curve as a gain 1 / max(1 + a (sb - 1), 0.05)
    const V aa = cv / sel<T>(rho > zero, rho, one);
    const int B = o.B;
    V dsum = zero;
    for (int k = 0; k < K; ++k) {
      const V sh = lx[k] * N0 + ly[k] * N1 + lz[k] * N2;
      dsum += ww[k] * sh * sh;
    }
    const V dsafe = sel<T>(dsum > zero, dsum, one);
    for (int b = 0; b < B; ++b) {
      V acc = zero;
      for (int k = 0; k < K; ++k) {
        const T a = lx[k], bq = ly[k], c = lz[k];
        const V sh = a * N0 + bq * N1 + c * N2;
        const V sb = vmin<T>(vmax<T>(a * nb[0] + bq * nb[1] + c * nb[2], zero), one);
        const V gain = one / vmax<T>(one + aa * (sb - one), splat<T>(T(0.05)));
        V yb = zero;
        for (int j = 0; j < n; ++j) {
          const T v = Bands[((p0 + j) * int64_t(K) + k) * B + b];
          yb[j] = std::isfinite(v) ? v : T(0);
        }
        acc += ww[k] * sh * (yb * gain);
      }
      const V alb = sel<T>(ok, acc / dsafe, zero);
      for (int j = 0; j < n; ++j) oa[(p0 + j) * B + b] = alb[j];
    }
  }
}

// Subnormals flushed to zero while the kernel runs, as in XLA's CPU threads (ts_fit.cc).
struct FlushDenormals {
#if defined(__SSE__)
  unsigned saved = _mm_getcsr();
  FlushDenormals() { _mm_setcsr(saved | 0x8040u); }  // FTZ | DAZ
  ~FlushDenormals() { _mm_setcsr(saved); }
#elif defined(__aarch64__)
  uint64_t saved = read();
  static uint64_t read() {
    uint64_t v;
    asm volatile("mrs %0, fpcr" : "=r"(v));
    return v;
  }
  static void write(uint64_t v) { asm volatile("msr fpcr, %0" : : "r"(v)); }
  FlushDenormals() { write(saved | (uint64_t(1) << 24)); }  // FZ
  ~FlushDenormals() { write(saved); }
#endif
};

}  // namespace

// Every field 8 bytes (silkjax/native/__init__.py mirrors this layout with ctypes).
struct PsCall {
  int64_t P, K, B;  // B: bands of `bands` for the per-band albedo (0: one band)
  int64_t f64, threads, iterations, curve_from, min_obs, has_w, block;
  double threshold, shadow, curve, kappa, outlier_cut, conf_scale, curve_min;
  const void *y, *w, *L, *bands;  // y, w (P, K); L (K, 3) unit; bands (P, K, B)
  void *normals, *albedo, *residual, *outlier_fraction, *std_error, *confidence;
  uint8_t* valid;
  int32_t* num_used;
};

namespace {

template <typename T>
int64_t run(const PsCall* c) {
  constexpr int W = lanes<T>();
  Opts<T> o{int(c->K),         int(c->B),      int(c->iterations), int(c->curve_from),
            int(c->min_obs),   c->has_w != 0,  T(c->threshold),    T(c->shadow),
            T(c->curve),       T(c->kappa),    T(c->outlier_cut),  T(c->conf_scale),
            T(c->curve_min)};
  const T* L = static_cast<const T*>(c->L);
  std::vector<T> lx(c->K), ly(c->K), lz(c->K), prods(6 * c->K);
  for (int64_t k = 0; k < c->K; ++k) {
    lx[k] = L[3 * k];
    ly[k] = L[3 * k + 1];
    lz[k] = L[3 * k + 2];
  }
  // l_a l_b in the Gram's order (00, 01, 02, 11, 12, 22)
  const T* lv[3] = {lx.data(), ly.data(), lz.data()};
  const int ia[6] = {0, 0, 0, 1, 1, 2}, ib[6] = {0, 1, 2, 1, 2, 2};
  const T* ll[6];
  for (int m = 0; m < 6; ++m) {
    for (int64_t k = 0; k < c->K; ++k) prods[m * c->K + k] = lv[ia[m]][k] * lv[ib[m]][k];
    ll[m] = prods.data() + m * c->K;
  }
  Outs out{c->normals, c->albedo,     c->residual, c->outlier_fraction,
           c->std_error, c->confidence, c->valid,    c->num_used};
  const T* Y = static_cast<const T*>(c->y);
  const T* Wt = static_cast<const T*>(c->w);
  const T* Bn = static_cast<const T*>(c->bands);
  const int64_t P = c->P;
  const int64_t blk = std::max<int64_t>(W, (c->block / W) * W);
  std::atomic<int64_t> next{0};
  // a thread that cannot allocate its scratch takes no block (the others take them all); no
  // exception leaves a thread or this library (it would abort the Python process)
  auto body = [&]() noexcept {
    FlushDenormals ftz;
    std::unique_ptr<Scratch<T>> sp;
    try {
      sp.reset(new Scratch<T>(o.K));
    } catch (...) {
      return;
    }
    Scratch<T>& s = *sp;
    for (;;) {
      const int64_t b0 = next.fetch_add(blk);
      if (b0 >= P) break;
      const int64_t b1 = std::min(b0 + blk, P);
      for (int64_t p = b0; p < b1; p += W)
        block<T>(o, Y, Wt, Bn, lx.data(), ly.data(), lz.data(), ll, p, int(std::min<int64_t>(W, b1 - p)),
                 s, out);
    }
  };
  const int64_t nt = std::max<int64_t>(1, std::min<int64_t>(c->threads, (P + blk - 1) / blk));
  std::vector<std::thread> pool;
  try {  // threads the system will not start (address space, process limits): fewer threads
    pool.reserve(nt - 1);
    for (int64_t i = 1; i < nt; ++i) pool.emplace_back(body);
  } catch (...) {
  }
  body();
  for (auto& th : pool) th.join();
  // every block taken was computed; none left means no thread could allocate its scratch
  return next.load() >= P ? 0 : 2;
}

}  // namespace

// Returns 0, 1 for arguments it cannot take (the Python caller checks them first), or 2 where
// memory ran out (nothing is thrown across this C boundary).
extern "C" int64_t silkjax_ps_robust_np(const PsCall* c) {
  if (c->P < 0 || c->K < 3 || c->B < 0 || c->threads < 1 || c->iterations < 1 ||
      c->curve_from < 0 || c->block < 1)
    return 1;
  if (c->P == 0) return 0;
  try {
    return c->f64 ? run<double>(c) : run<float>(c);
  } catch (...) {  // std::bad_alloc of the light tables
    return 2;
  }
}

// Lanes per vector for float32 / float64 (for the Python side's information).
extern "C" int64_t silkjax_ps_robust_lanes(int64_t f64) {
  return f64 ? lanes<double>() : lanes<float>();
}
