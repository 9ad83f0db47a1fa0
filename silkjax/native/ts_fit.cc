// silkjax native kernel: the per-pixel Torrance–Sparrow fit of silkjax/fit.py (method="batched")
// as one XLA FFI custom call, per pixel and in one pass over the configurations per model
// evaluation.
//
// Same algorithm as fit.py for specular="shared" and a fixed refractive index, any number of
// bands B: the variable-projection start (roughness grid, closed-form (d, beta) per grid point,
// parabola in log mu), Levenberg-Marquardt on the log-parameters with the arrow-shaped normal
// equations solved by a Schur complement, Marquardt damping, accept/reject, the same stopping
// rule (next step < xtol, or predicted decrease < ftol * sigma^2 with lambda <= 1e-2, or an
// accepted step lowering the cost by less than that, or lambda > 1e10), and the diagonal of
// (J^T J)^-1 for the standard errors. Parameter order: log d_1..log d_B, log beta, log mu.
//
// One handler per dtype (SilkjaxTsFitRawF32/F64). Inputs (leading batch axes count as pixels):
//   y (P, J, B) observations; w (P, J) or (P, J, B) weights, or a dummy (wmode 0: none);
//   L, V (J, 3) or (P, J, 3) unit directions; N (P, 3) normals; n, saturation, grazing (P,);
//   grid (..., G) sorted roughness grid (only the first G values are read).
// fit.py's `prepare` (weights: 0 where saturated, non-finite, back-facing or grazing; cos
// theta_i, D's argument t, F*G/cos theta_r * D factor) runs per pixel in the same pass.
// Outputs: x (P, B+2), var (P, B+2) diagonal of (J^T J)^-1 in log-parameters (finfo.max where
// singular), cost (P,), steps (P,) int32, conv (P,) int32 (1: converged or not fitted), used
// (P,) int32 usable observations, sumw (P,) sum of the weights.
// Attributes: wmode, distribution (0 gaussian, 1 beckmann, 2 ggx), max_steps, xtol, ftol,
// threads.
//
// Built by silkjax/native/__init__.py with -O3 -fno-math-errno -fopenmp-simd (no -ffast-math:
// the NaN/inf checks of accept/reject and of the step must keep their meaning).

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <thread>
#include <type_traits>
#include <vector>

#if defined(__SSE__)
#include <xmmintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// exp(x) for x <= 0 mostly (D's argument), vectorisable (no libm call): Cody-Waite reduction
// x = n ln2 + r, |r| <= ln2/2, a minimax/Taylor polynomial of r, 2^n through the exponent bits.
// Below the smallest normal result it returns 0; NaN propagates.
// Quick: for finite x <= 0 only (the start's D, whose argument is -t/mu^2 with t, mu finite).
template <bool Quick = false>
inline float exp_poly(float x) {
  const float lo = -87.33654f, hi = 88.3762626647949f;
  float xc = Quick ? (x < lo ? lo : x) : (x < lo ? lo : (x > hi ? hi : x));
  const float magic = 12582912.0f;  // 1.5 * 2^23: round to nearest integer
  float n = (xc * 1.44269504088896341f + magic) - magic;
  float r = xc - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  int32_t e = (static_cast<int32_t>(n) + 127) << 23;
  float s;
  std::memcpy(&s, &e, sizeof s);
  float v = p * s;
  v = x < lo ? 0.0f : v;
  return Quick ? v : (x != x ? x : v);
}

template <bool Quick = false>
inline double exp_poly(double x) {
  const double lo = -708.39641853226408, hi = 709.78271289338397;
  double xc = Quick ? (x < lo ? lo : x) : (x < lo ? lo : (x > hi ? hi : x));
  const double magic = 6755399441055744.0;  // 1.5 * 2^52
  double n = (xc * 1.4426950408889634074 + magic) - magic;
  double r = xc - n * 6.93147180369123816490e-01;
  r = r - n * 1.90821492927058770002e-10;
  // Taylor series of exp(r) - 1 - r to r^13 / 13! (|r| <= 0.347: relative error < 1e-17)
  double p = 1.0 / 6227020800.0;
  p = p * r + 1.0 / 479001600.0;
  p = p * r + 1.0 / 39916800.0;
  p = p * r + 1.0 / 3628800.0;
  p = p * r + 1.0 / 362880.0;
  p = p * r + 1.0 / 40320.0;
  p = p * r + 1.0 / 5040.0;
  p = p * r + 1.0 / 720.0;
  p = p * r + 1.0 / 120.0;
  p = p * r + 1.0 / 24.0;
  p = p * r + 1.0 / 6.0;
  p = p * r + 0.5;
  p = p * r * r + r + 1.0;
  int64_t e = (static_cast<int64_t>(n) + 1023) << 52;
  double s;
  std::memcpy(&s, &e, sizeof s);
  double v = p * s;
  v = x < lo ? 0.0 : v;
  return Quick ? v : (x != x ? x : v);
}

constexpr double kPi = 3.14159265358979323846;

// D's mu-dependent part and its derivative with respect to log mu (reflectance._dist_eval),
// given im2 = 1 / mu^2 and m2 = mu^2.
template <typename T>
struct DD {
  T D, dD;
};

// Returned by value: a local passed by reference inside an `omp simd` loop becomes a per-lane
// array (gathers and scatters).
template <typename T, int Dist, bool Quick = false>
inline DD<T> dist_eval(T t, T m2, T im2) {
  if constexpr (Dist == 0) {
    T a = t * im2;
    T D = exp_poly<Quick>(-a);
    return {D, D * (T(2) * a)};
  } else if constexpr (Dist == 1) {
    T a = t * im2;
    T D = exp_poly<Quick>(-a) * (im2 * T(1.0 / kPi));
    return {D, D * (T(2) * a - T(2))};
  } else {
    T q = t * (m2 - T(1)) + T(1);
    T D = m2 / (T(kPi) * q * q);
    return {D, D * (T(2) - T(4) * t * m2 / q)};
  }
}

constexpr int GB = 16;  // grid points evaluated together by the start (one SIMD lane each)

template <typename T>
struct Pixel {
  int J, B;
  const T* y;   // (B, J)
  const T* w;   // (B, J)
  const T* ci;  // (J,)
  const T* t;   // (J,)
  const T* s;   // (J,)
};

// Per-thread scratch: per-pixel constants and the normal equations.
template <typename T>
struct Work {
  int J = 0, B = 0;
  std::vector<T> W, wy, wc, q, u1;  // (J,), (J,), (B, J), (J,), (J,)
  std::vector<T> cc, cy, cq;        // (B,)
  std::vector<T> gcq, gd;           // (B, GB): the start's per-grid-point sums and d values
  void resize(int J_, int B_) {
    J = J_;
    B = B_;
    W.assign(J, T(0));
    wy.assign(J, T(0));
    wc.assign(size_t(B) * J, T(0));
    q.assign(J, T(0));
    u1.assign(J, T(0));
    cc.assign(B, T(0));
    cy.assign(B, T(0));
    cq.assign(B, T(0));
    gcq.assign(size_t(B) * GB, T(0));
    gd.assign(size_t(B) * GB, T(0));
  }
};

// Normal equations in arrow form for a shared beta (fit.py: _normal_equations/_shared_blocks).
template <typename T>
struct NE {
  T cost;
  std::vector<T> A, C0, C1, gl;  // (B,): local block, coupling to (beta, mu), local gradient
  T D00, D01, D11, gs0, gs1;      // shared block and gradient
  void resize(int B) {
    A.assign(B, T(0));
    C0.assign(B, T(0));
    C1.assign(B, T(0));
    gl.assign(B, T(0));
  }
};

template <typename T>
inline T sdiv(T a, T b) {
  return b > T(0) ? a / b : T(0);
}

// Per-pixel constants: W = sum_b w_b, wy = sum_b w_b y_b, wc_b = w_b ci, cc_b, cy_b.
template <typename T>
void setup(const Pixel<T>& px, Work<T>& wk) {
  const int J = px.J, B = px.B;
  const T* __restrict ci = px.ci;
  const T* __restrict tt = px.t;
  const T* __restrict ss = px.s;
  T* W = wk.W.data();
  T* wy = wk.wy.data();
  for (int j = 0; j < J; ++j) W[j] = wy[j] = T(0);
  for (int b = 0; b < B; ++b) {
    const T* wb = px.w + size_t(b) * J;
    const T* yb = px.y + size_t(b) * J;
    T* wcb = wk.wc.data() + size_t(b) * J;
    T cc = 0, cy = 0;
#pragma omp simd reduction(+ : cc, cy)
    for (int j = 0; j < J; ++j) {
      T wc = wb[j] * ci[j];
      wcb[j] = wc;
      cc += wc * ci[j];
      cy += wc * yb[j];
      W[j] += wb[j];
      wy[j] += wb[j] * yb[j];
    }
    wk.cc[b] = cc;
    wk.cy[b] = cy;
  }
}

// The start's closed-form projected solve at one mu (fit.py: _start.one, shared beta).
template <typename T, int Dist>
T start_one(const Pixel<T>& px, Work<T>& wk, T mu, T* d, T& be) {
  const int J = px.J, B = px.B;
  const T* __restrict ci = px.ci;
  const T* __restrict tt = px.t;
  const T* __restrict ss = px.s;
  const T m2 = mu * mu, im2 = T(1) / m2;
  T* q = wk.q.data();
  const T* W = wk.W.data();
  const T* wy = wk.wy.data();
  T qq = 0, qy = 0;
#pragma omp simd reduction(+ : qq, qy)
  for (int j = 0; j < J; ++j) {
    const T qj = ss[j] * dist_eval<T, Dist>(tt[j], m2, im2).D;
    q[j] = qj;
    qq += W[j] * qj * qj;
    qy += wy[j] * qj;
  }
  T* cq = wk.cq.data();
  for (int b = 0; b < B; ++b) {
    const T* wcb = wk.wc.data() + size_t(b) * J;
    T acc = 0;
#pragma omp simd reduction(+ : acc)
    for (int j = 0; j < J; ++j) acc += wcb[j] * q[j];
    cq[b] = acc;
  }
  const T* cc = wk.cc.data();
  const T* cy = wk.cy.data();
  T num = qy, den = qq;
  for (int b = 0; b < B; ++b) {
    num -= sdiv(cq[b] * cy[b], cc[b]);
    den -= sdiv(cq[b] * cq[b], cc[b]);
  }
  be = std::max(sdiv(num, den), T(0));
  for (int b = 0; b < B; ++b) d[b] = sdiv(std::max(cy[b] - be * cq[b], T(0)), cc[b]);
  T r = qy;
  for (int b = 0; b < B; ++b) r -= d[b] * cq[b];
  be = std::max(sdiv(r, qq), T(0));
  T cost = 0;
  for (int b = 0; b < B; ++b) {
    d[b] = sdiv(std::max(cy[b] - be * cq[b], T(0)), cc[b]);
    cost += d[b] * (d[b] * cc[b] - T(2) * cy[b] + T(2) * be * cq[b]);
  }
  return cost + be * (be * qq - T(2) * qy);
}

// start_one at up to GB grid points at once, vectorised across the grid points (one pass
// over J; the closed-form solves of all points together). Writes cost[g], be[g] and
// wk.gd[b * GB + g].
template <typename T, int Dist>
void start_block(const Pixel<T>& px, Work<T>& wk, const T* mus, int gn, T* cost, T* be) {
  const int J = px.J, B = px.B;
  const T* __restrict tt = px.t;
  const T* __restrict ss = px.s;
  const T* __restrict W = wk.W.data();
  const T* __restrict wy = wk.wy.data();
  const T* __restrict wc = wk.wc.data();
  T* __restrict cq = wk.gcq.data();
  T* __restrict d = wk.gd.data();
  alignas(64) T m2[GB], im2[GB], qq[GB], qy[GB], q[GB], r[GB], cs[GB];
  for (int g = 0; g < GB; ++g) {
    const T mu = mus[g < gn ? g : 0];
    m2[g] = mu * mu;
    im2[g] = T(1) / m2[g];
    qq[g] = qy[g] = cs[g] = T(0);
  }
  for (int i = 0; i < B * GB; ++i) cq[i] = T(0);
  for (int j = 0; j < J; ++j) {
    const T tj = tt[j], sj = ss[j], Wj = W[j], wyj = wy[j];
#pragma omp simd
    for (int g = 0; g < GB; ++g) {
      const T qg = sj * dist_eval<T, Dist, true>(tj, m2[g], im2[g]).D;
      q[g] = qg;
      qq[g] += Wj * qg * qg;
      qy[g] += wyj * qg;
    }
    for (int b = 0; b < B; ++b) {
      const T wcj = wc[size_t(b) * J + j];
      T* __restrict cqb = cq + b * GB;
#pragma omp simd
      for (int g = 0; g < GB; ++g) cqb[g] += wcj * q[g];
    }
  }
  // closed-form projected solve (start_one), all grid points together
#pragma omp simd
  for (int g = 0; g < GB; ++g) {
    r[g] = qy[g];  // num
    q[g] = qq[g];  // den
  }
  for (int b = 0; b < B; ++b) {
    const T ccb = wk.cc[b], cyb = wk.cy[b];
    const T* __restrict cqb = cq + b * GB;
#pragma omp simd
    for (int g = 0; g < GB; ++g) {
      r[g] -= sdiv(cqb[g] * cyb, ccb);
      q[g] -= sdiv(cqb[g] * cqb[g], ccb);
    }
  }
#pragma omp simd
  for (int g = 0; g < GB; ++g) {
    be[g] = std::max(sdiv(r[g], q[g]), T(0));
    r[g] = qy[g];
  }
  for (int b = 0; b < B; ++b) {
    const T ccb = wk.cc[b], cyb = wk.cy[b];
    const T* __restrict cqb = cq + b * GB;
#pragma omp simd
    for (int g = 0; g < GB; ++g) r[g] -= sdiv(std::max(cyb - be[g] * cqb[g], T(0)), ccb) * cqb[g];
  }
#pragma omp simd
  for (int g = 0; g < GB; ++g) be[g] = std::max(sdiv(r[g], qq[g]), T(0));
  for (int b = 0; b < B; ++b) {
    const T ccb = wk.cc[b], cyb = wk.cy[b];
    const T* __restrict cqb = cq + b * GB;
    T* __restrict db = d + b * GB;
#pragma omp simd
    for (int g = 0; g < GB; ++g) {
      const T v = sdiv(std::max(cyb - be[g] * cqb[g], T(0)), ccb);
      db[g] = v;
      cs[g] += v * (v * ccb - T(2) * cyb + T(2) * be[g] * cqb[g]);
    }
  }
#pragma omp simd
  for (int g = 0; g < GB; ++g) cost[g] = cs[g] + be[g] * (be[g] * qq[g] - T(2) * qy[g]);
}

// Variable-projection start (fit.py: _start): grid scan, parabola in log mu, refit there.
template <typename T, int Dist>
void start(const Pixel<T>& px, Work<T>& wk, const T* grid, int G, T* x, T* dbuf, T* dbuf2) {
  const int B = px.B;
  const T inf = std::numeric_limits<T>::infinity();
  const T mid = grid[G / 2];
  T best = inf, bb = 0, bm = mid, c_lo = inf, m_lo = mid, c_hi = inf, m_hi = mid;
  T prev_c = inf, prev_m = mid;
  bool was_best = false;
  for (int b = 0; b < B; ++b) dbuf[b] = 0;
  alignas(64) T gcost[GB], gbe[GB];
  for (int g = 0; g < G; ++g) {
    const int gi = g % GB;
    if (gi == 0) start_block<T, Dist>(px, wk, grid + g, std::min(GB, G - g), gcost, gbe);
    T mu = grid[g], be = gbe[gi];
    T c = gcost[gi];
    for (int b = 0; b < B; ++b) dbuf2[b] = wk.gd[size_t(b) * GB + gi];
    bool better = c < best;
    bool after = was_best && !better;
    if (better) {
      best = c;
      for (int b = 0; b < B; ++b) dbuf[b] = dbuf2[b];
      bb = be;
      bm = mu;
      c_lo = prev_c;
      m_lo = prev_m;
      c_hi = inf;
    } else if (after) {
      c_hi = c;
    }
    if (after) m_hi = mu;
    prev_c = c;
    prev_m = mu;
    was_best = better;
  }
  T mu = bm;
  const T x0 = std::log(m_lo), x1 = std::log(mu), x2 = std::log(m_hi);
  const bool inner = std::isfinite(c_lo) && std::isfinite(c_hi);
  const T f0 = inner ? c_lo - best : T(0), f2 = inner ? c_hi - best : T(0);
  const T h0 = x1 - x0, h2 = x2 - x1;
  const T den = h0 * f2 + h2 * f0;
  const T num = h0 * h0 * f2 - h2 * h2 * f0;
  const bool ok = inner && den > T(0);
  if (ok) {
    T xr = x1 + T(0.5) * num / den;
    xr = std::min(std::max(xr, x0), x2);
    T mu_r = std::exp(xr), be;
    T c = start_one<T, Dist>(px, wk, mu_r, dbuf2, be);
    if (c < best) {
      for (int b = 0; b < B; ++b) dbuf[b] = dbuf2[b];
      bb = be;
      mu = mu_r;
    }
  }
  const T floor = T(1e-6);
  for (int b = 0; b < B; ++b) x[b] = std::log(std::max(dbuf[b], floor));
  x[B] = std::log(std::max(bb, floor));
  x[B + 1] = std::log(mu);
}

// Cost and arrow normal equations at x (fit.py: _normal_equations with _shared_blocks).
template <typename T, int Dist>
void normal_equations(const Pixel<T>& px, Work<T>& wk, const T* x, NE<T>& ne) {
  const int J = px.J, B = px.B;
  const T* __restrict ci = px.ci;
  const T* __restrict tt = px.t;
  const T* __restrict ss = px.s;
  const T beta = std::exp(x[B]), mu = std::exp(x[B + 1]);
  const T m2 = mu * mu, im2 = T(1) / m2;
  const T* W = wk.W.data();
  const T* wy = wk.wy.data();
  T* q = wk.q.data();
  T* u1 = wk.u1.data();
  T qq = 0, qu = 0, uu = 0, yu0 = 0, yu1 = 0;
  if (B == 1) {  // everything in one pass
    const T d = std::exp(x[0]);
    const T* y = px.y;
    const T* w = px.w;
    T cost = 0, cu0 = 0, cu1 = 0;
#pragma omp simd reduction(+ : qq, qu, uu, yu0, yu1, cost, cu0, cu1)
    for (int j = 0; j < J; ++j) {
      const DD<T> e = dist_eval<T, Dist>(tt[j], m2, im2);
      T qj = ss[j] * e.D, uj = ss[j] * e.dD;
      T r = d * ci[j] + beta * qj - y[j];
      T wr = w[j] * r;
      cost += wr * r;
      T wq = w[j] * qj;
      qq += wq * qj;
      qu += wq * uj;
      uu += w[j] * uj * uj;
      T wyj = w[j] * y[j];
      yu0 += wyj * qj;
      yu1 += wyj * uj;
      T wcj = w[j] * ci[j];
      cu0 += wcj * qj;
      cu1 += wcj * uj;
    }
    ne.cost = cost;
    const T b2 = beta * beta;
    ne.D00 = b2 * qq;
    ne.D01 = b2 * qu;
    ne.D11 = b2 * uu;
    ne.A[0] = d * d * wk.cc[0];
    ne.C0[0] = d * beta * cu0;
    ne.C1[0] = d * beta * cu1;
    ne.gl[0] = d * (d * wk.cc[0] + beta * cu0 - wk.cy[0]);
    ne.gs0 = beta * (d * cu0) + ne.D00 - beta * yu0;
    ne.gs1 = beta * (d * cu1) + ne.D01 - beta * yu1;
    return;
  }
#pragma omp simd reduction(+ : qq, qu, uu, yu0, yu1)
  for (int j = 0; j < J; ++j) {
    const DD<T> e = dist_eval<T, Dist>(tt[j], m2, im2);
    T qj = ss[j] * e.D, uj = ss[j] * e.dD;
    q[j] = qj;
    u1[j] = uj;
    T Wq = W[j] * qj;
    qq += Wq * qj;
    qu += Wq * uj;
    uu += W[j] * uj * uj;
    yu0 += wy[j] * qj;
    yu1 += wy[j] * uj;
  }
  T cost = 0, sc0 = 0, sc1 = 0;
  for (int b = 0; b < B; ++b) {
    const T d = std::exp(x[b]);
    const T* y = px.y + size_t(b) * J;
    const T* w = px.w + size_t(b) * J;
    const T* wc = wk.wc.data() + size_t(b) * J;
    T cb = 0, cu0 = 0, cu1 = 0;
#pragma omp simd reduction(+ : cb, cu0, cu1)
    for (int j = 0; j < J; ++j) {
      T r = d * ci[j] + beta * q[j] - y[j];
      cb += w[j] * r * r;
      cu0 += wc[j] * q[j];
      cu1 += wc[j] * u1[j];
    }
    cost += cb;
    ne.A[b] = d * d * wk.cc[b];
    ne.C0[b] = d * beta * cu0;
    ne.C1[b] = d * beta * cu1;
    ne.gl[b] = d * (d * wk.cc[b] + beta * cu0 - wk.cy[b]);
    sc0 += d * cu0;
    sc1 += d * cu1;
  }
  ne.cost = cost;
  const T b2 = beta * beta;
  ne.D00 = b2 * qq;
  ne.D01 = b2 * qu;
  ne.D11 = b2 * uu;
  ne.gs0 = beta * sc0 + ne.D00 - beta * yu0;
  ne.gs1 = beta * sc1 + ne.D01 - beta * yu1;
}

// 2x2 symmetric inverse as fit.py's _inv_sym (n = 2): returns ok.
template <typename T>
inline bool inv2(T a, T b, T d, T& ia, T& ib, T& id) {
  const T tiny = std::numeric_limits<T>::min();
  const T det = a * d - b * b;
  const bool ok = det > T(1e-12) * std::max(a * d, tiny);
  const T s = ok ? T(1) / det : T(0);
  ia = d * s;
  ib = -b * s;
  id = a * s;
  return ok;
}

// Damped step (fit.py: _step/_solve_arrow), clipped to [-5, 5] and finite, and the predicted
// decrease. Returns max |step|.
template <typename T>
T step_of(const NE<T>& ne, T lam, int B, T* step, T& pred) {
  const T tiny = std::numeric_limits<T>::min();
  const T f = T(1) + lam;
  T S00 = ne.D00 * f, S01 = ne.D01, S11 = ne.D11 * f;
  T r0 = ne.gs0, r1 = ne.gs1;
  for (int b = 0; b < B; ++b) {
    const T a = ne.A[b] * f;
    const bool ok = a > tiny;
    const T ia = ok ? T(1) / a : T(0);
    const T ac0 = ia * ne.C0[b], ac1 = ia * ne.C1[b];
    S00 -= ne.C0[b] * ac0;
    S01 -= ne.C0[b] * ac1;
    S11 -= ne.C1[b] * ac1;
    const T aig = ia * ne.gl[b];
    r0 -= ne.C0[b] * aig;
    r1 -= ne.C1[b] * aig;
  }
  T i00, i01, i11;
  inv2(S00, S01, S11, i00, i01, i11);
  const T ds0 = i00 * r0 + i01 * r1, ds1 = i01 * r0 + i11 * r1;
  T gd = ne.gs0 * -ds0 + ne.gs1 * -ds1;
  T dd = ne.D00 * ds0 * ds0 + ne.D11 * ds1 * ds1;
  T mx = 0;
  auto clip = [](T v) {
    v = std::isfinite(v) ? v : T(0);
    return std::min(std::max(v, T(-5)), T(5));
  };
  for (int b = 0; b < B; ++b) {
    const T a = ne.A[b] * f;
    const bool ok = a > tiny;
    const T ia = ok ? T(1) / a : T(0);
    const T dl = -(ia * ne.gl[b] - (ia * ne.C0[b]) * ds0 - (ia * ne.C1[b]) * ds1);
    gd += ne.gl[b] * dl;
    dd += ne.A[b] * dl * dl;
    step[b] = clip(dl);
    mx = std::max(mx, std::abs(step[b]));
  }
  step[B] = clip(-ds0);
  step[B + 1] = clip(-ds1);
  mx = std::max(mx, std::max(std::abs(step[B]), std::abs(step[B + 1])));
  pred = lam * dd - gd;
  return mx;
}

// Diagonal of (J^T J)^-1 (fit.py: _covariance_diag).
template <typename T>
void covariance(const NE<T>& ne, int B, T* var) {
  const T tiny = std::numeric_limits<T>::min();
  const T big = std::numeric_limits<T>::max();
  T S00 = ne.D00, S01 = ne.D01, S11 = ne.D11;
  for (int b = 0; b < B; ++b) {
    const T a = ne.A[b];
    const T ia = a > tiny ? T(1) / a : T(0);
    S00 -= ne.C0[b] * (ia * ne.C0[b]);
    S01 -= ne.C0[b] * (ia * ne.C1[b]);
    S11 -= ne.C1[b] * (ia * ne.C1[b]);
  }
  T i00, i01, i11;
  const bool ok_s = inv2(S00, S01, S11, i00, i01, i11);
  for (int b = 0; b < B; ++b) {
    const T a = ne.A[b];
    const bool ok = a > tiny;
    const T ia = ok ? T(1) / a : T(0);
    const T k0 = ia * ne.C0[b], k1 = ia * ne.C1[b];
    T v = ia;
    v = v + k0 * i00 * k0;
    v = v + k0 * i01 * k1;
    v = v + k1 * i01 * k0;
    v = v + k1 * i11 * k1;
    var[b] = (ok && ok_s) ? v : big;
  }
  var[B] = ok_s ? i00 : big;
  var[B + 1] = ok_s ? i11 : big;
}

struct Options {
  int64_t max_steps;
  double xtol, ftol;
};

// One pixel: start, LM, covariance (fit.py: _start, _lm_loop, _covariance_diag). Returns the
// number of usable observations. Not inlined: one compiled body per (T, Dist) whichever loop
// calls it (the XLA handler or the direct entry, any input type), so that both give the same
// bits (inlined, the compiler may vectorise the reductions of each caller differently).
template <typename T, int Dist>
__attribute__((noinline)) int fit_pixel(const Pixel<T>& px, Work<T>& wk, NE<T>& cur, NE<T>& trial, const T* grid, int G,
               const Options& o, std::vector<T>& buf, T* x, T* var, T* cost_out,
               int32_t* steps_out, int32_t* conv_out) {
  const int B = px.B, k = B + 2;
  setup(px, wk);
  int used = 0;
  for (int i = 0; i < B * px.J; ++i) used += px.w[i] > T(0);
  T* step = buf.data();
  T* xn = step + k;
  T* d1 = xn + k;
  T* d2 = d1 + B;
  start<T, Dist>(px, wk, grid, G, x, d1, d2);
  const bool active = used >= k + 1;
  const T dof = T(std::max(used - k, 1));
  const T xtol = T(o.xtol), ftol = T(o.ftol);
  T lam = T(1e-3);
  int32_t steps = 0;
  bool stop = !active, conv = false;
  normal_equations<T, Dist>(px, wk, x, cur);
  T pred;
  T mx = step_of(cur, lam, B, step, pred);
  auto done = [&](T c, T mx_, T pr, T lm) {
    const bool small = mx_ <= xtol;
    const bool near = (pr <= ftol * c / dof) && (lm <= T(1e-2));
    return small || near;
  };
  if (!stop) {
    conv = done(cur.cost, mx, pred, lam);
    stop = conv;
  }
  while (!stop) {
    for (int i = 0; i < k; ++i) xn[i] = x[i] + step[i];
    normal_equations<T, Dist>(px, wk, xn, trial);
    const T cn = trial.cost;
    const bool accept = (cn <= cur.cost) && std::isfinite(cn);
    const bool flat = accept && (cur.cost - cn <= ftol * cur.cost / dof);
    if (accept) {
      std::copy(xn, xn + k, x);
      std::swap(cur, trial);
      lam = std::max(lam * T(0.3), T(1e-7));
    } else {
      lam = lam * T(10);
    }
    steps += 1;
    mx = step_of(cur, lam, B, step, pred);
    conv = flat || done(cur.cost, mx, pred, lam) || (lam > T(1e10));
    stop = conv || steps >= o.max_steps;
  }
  covariance(cur, B, var);
  *cost_out = cur.cost;
  *steps_out = steps;
  *conv_out = (conv || !active) ? 1 : 0;
  return used;
}

// ---------------------------------------------------------------------------------------------
// The whole chunk from the raw inputs: fit.py's `prepare` (weights, masks, geometry) per pixel
// into thread-local arrays, then fit_pixel.

// acos(c) for c in [0, 1] (Cephes asinf polynomial, ~1 ulp), vectorisable; std::acos for double.
inline float acos01(float c) {
  const bool big = c > 0.5f;
  const float z = big ? 0.5f * (1.0f - c) : c * c;
  const float x = big ? std::sqrt(z) : c;
  float p = 4.2163199048e-2f;
  p = p * z + 2.4181311049e-2f;
  p = p * z + 4.5470025998e-2f;
  p = p * z + 7.4953002686e-2f;
  p = p * z + 1.6666752422e-1f;
  const float as = x + x * z * p;
  return big ? 2.0f * as : 1.5707963267948966f - as;
}
inline double acos01(double c) { return std::acos(c); }

struct RawInputs {
  int64_t P;
  int J, B;
  int wmode;           // 0: no weights, 1: (P, J), 2: (P, J, B)
  bool per_pixel_dirs_l, per_pixel_dirs_v;
  int64_t s_n = 1, s_sat = 1, s_graz = 1;  // per-pixel stride of nidx, sat, graz (0 or 1)
};

// The exponent k with |m| 2^k in [1, 2) where m > 0 lies outside [2^-20, 2^20]; 0 otherwise
// (fit.py's _SCALE_LO, _SCALE_HI and _pixel_exponent).
template <typename T>
inline int pow2_exponent(T m) {
  if (!(m > T(0)) || (m >= std::ldexp(T(1), -20) && m <= std::ldexp(T(1), 20))) return 0;
  int e;
  std::frexp(m, &e);  // m = f 2^e, f in [0.5, 1)
  return 1 - e;
}

template <typename T, int Dist>
struct RawWork {
  std::vector<T> y, w, ci, t, s;  // (B, J), (B, J), (J,), (J,), (J,)
  std::vector<T> wt;              // (J,) user weights (B = 1 of wmode 1)
  int scale = 0;                  // the pixel's intensities were fitted times 2^scale
  void resize(int J, int B) {
    y.assign(size_t(B) * J, T(0));
    w.assign(size_t(B) * J, T(0));
    ci.assign(J, T(0));
    t.assign(J, T(0));
    s.assign(J, T(0));
    wt.assign(J, T(0));
  }
};

// fit.py: prepare, for one pixel. Returns sum of the weights. `Y` and `Wt` may be of another
// floating type `In` than the fit's `T` (float64 data fitted in float32): each value is rounded
// to T as it is read, as NumPy's astype(T) would. `nidx`, `sat`, `graz` step by in.s_n, in.s_sat,
// in.s_graz per pixel (0: one value for all pixels).
template <typename T, int Dist, typename In>
T prepare_pixel(int64_t p, const RawInputs& in, const In* Y, const In* Wt, const T* L,
                const T* V, const T* N, const T* nidx, const T* sat, const T* graz,
                RawWork<T, Dist>& rw) {
  const int J = in.J, B = in.B;
  const T* l = in.per_pixel_dirs_l ? L + p * J * 3 : L;
  const T* v = in.per_pixel_dirs_v ? V + p * J * 3 : V;
  const T nx = N[p * 3], ny = N[p * 3 + 1], nz = N[p * 3 + 2];
  const T n = nidx[p * in.s_n], sa = sat[p * in.s_sat], gr = graz[p * in.s_graz];
  const T n2m1 = n * n - T(1);
  T* __restrict ci = rw.ci.data();
  T* __restrict tt = rw.t.data();
  T* __restrict ss = rw.s.data();
  T* __restrict us = rw.wt.data();  // usable (1/0) per configuration
#pragma omp simd
  for (int j = 0; j < J; ++j) {
    const T lx = l[3 * j], ly = l[3 * j + 1], lz = l[3 * j + 2];
    const T vx = v[3 * j], vy = v[3 * j + 1], vz = v[3 * j + 2];
    T hx = lx + vx, hy = ly + vy, hz = lz + vz;
    const T hn = std::sqrt(hx * hx + hy * hy + hz * hz);
    const bool okh = hn > T(1e-12);
    const T ih = T(1) / (okh ? hn : T(1));
    hx = okh ? hx * ih : T(0);
    hy = okh ? hy * ih : T(0);
    hz = okh ? hz * ih : T(1);
    const T cos_i = nx * lx + ny * ly + nz * lz;
    const T cos_r = nx * vx + ny * vy + nz * vz;
    const T cos_nh = nx * hx + ny * hy + nz * hz;
    T cos_lh = lx * hx + ly * hy + lz * hz;
    cos_lh = std::min(std::max(cos_lh, T(0)), T(1));
    const bool lit = (cos_i > T(0)) && (cos_r > T(0));
    us[j] = (lit && cos_i >= gr && cos_r >= gr) ? T(1) : T(0);
    ci[j] = lit ? cos_i : T(0);
    const T c = std::min(std::max(cos_nh, T(1e-6)), T(1));
    if constexpr (Dist == 0) {
      const T a = acos01(c);
      tt[j] = a * a;
    } else if constexpr (Dist == 1) {
      tt[j] = (T(1) - c * c) / (c * c);
    } else {
      tt[j] = c * c;
    }
    // specular_geometry: F * G / cos_r * (D factor), 0 where not lit
    const T cr = lit ? cos_r : T(1), cil = lit ? cos_i : T(1);
    const T k = T(2) * std::max(cos_nh, T(0)) / std::max(cos_lh, T(1e-6));
    const T gcr = std::min(std::min(T(1) / cr, k), k * cil / cr);
    const T g = std::sqrt(n2m1 + cos_lh * cos_lh);
    const T fa = (g - cos_lh) / (g + cos_lh);
    const T fb = (cos_lh * (g + cos_lh) - T(1)) / (cos_lh * (g - cos_lh) + T(1));
    const T F = T(0.5) * fa * fa * (T(1) + fb * fb);
    T f = T(1);
    if constexpr (Dist == 1) f = T(1) / (c * c * c * c);
    f = cos_nh > T(0) ? f : T(0);
    ss[j] = lit ? F * gcr * f : T(0);
  }
  T sumw = 0, ymax = 0, wmax = 0;
  for (int b = 0; b < B; ++b) {
    T* __restrict yb = rw.y.data() + size_t(b) * J;
    T* __restrict wb = rw.w.data() + size_t(b) * J;
    const In* yp = Y + p * J * B + b;
    const In* wp = in.wmode == 2 ? Wt + p * J * B + b : (in.wmode == 1 ? Wt + p * J : nullptr);
    const int64_t ws = in.wmode == 2 ? B : 1;
    T acc = 0;
    for (int j = 0; j < J; ++j) {
      const T yv = T(yp[j * B]);
      const bool finite = std::isfinite(yv);
      T wv = T(1);
      if (wp) {
        const T u = T(wp[j * ws]);
        wv = std::isfinite(u) ? std::max(u, T(0)) : T(0);
        wmax = std::max(wmax, std::isfinite(u) ? std::fabs(u) : T(0));
      }
      ymax = std::max(ymax, finite ? std::fabs(yv) : T(0));
      wv = (finite && us[j] > T(0) && yv < sa) ? wv : T(0);
      wb[j] = wv;
      yb[j] = finite ? yv : T(0);
      acc += wv;
    }
    sumw += acc;
  }
  // fit.py's power-of-two scaling of a pixel far from 1 (_pixel_exponent): its intensities,
  // and separately its weights, brought to a largest |value| in [1, 2) where that lies outside
  // [2^-20, 2^20]. Exact (the model is linear in d and beta, the weights enter relatively);
  // without it float32 sums overflow (1e30) or underflow (1e-30). Saturation was tested above
  // on the values as given; emit scales d, beta, rms and their errors back.
  rw.scale = pow2_exponent(ymax);
  const int kw = pow2_exponent(wmax);
  if (rw.scale != 0 || kw != 0) {
    sumw = 0;
    for (int b = 0; b < B; ++b) {  // the same summation order as above
      T acc = 0;
      for (int j = 0; j < J; ++j) {
        const size_t i = size_t(b) * J + j;
        rw.y[i] = std::ldexp(rw.y[i], rw.scale);
        rw.w[i] = std::ldexp(rw.w[i], kw);
        acc += rw.w[i];
      }
      sumw += acc;
    }
  }
  return sumw;
}

// Pixels [0, in.P) in blocks of `block` taken from `next` (dynamic scheduling: a thread that is
// slowed down by other load takes fewer blocks). Per pixel: prepare, fit_pixel into thread-local
// x, var, then emit(p, x, var, cost, steps, conv, used, sumw) writes the outputs.
template <typename T, int Dist, typename In, typename Emit>
void fit_range(const RawInputs& in, const In* Y, const In* Wt, const T* L, const T* V,
               const T* N, const T* nidx, const T* sat, const T* graz, const T* grid, int G,
               const Options& o, Emit&& emit, std::atomic<int64_t>* next, int64_t block) {
  const int J = in.J, B = in.B, k = B + 2;
  Work<T> wk;
  wk.resize(J, B);
  RawWork<T, Dist> rw;
  rw.resize(J, B);
  NE<T> a, b;
  a.resize(B);
  b.resize(B);
  std::vector<T> buf(size_t(4 * (B + 2) + 2 * B)), xv(size_t(2 * k));
  for (;;) {
    const int64_t p0 = next->fetch_add(block);
    if (p0 >= in.P) break;
    const int64_t p1 = std::min(p0 + block, in.P);
    for (int64_t p = p0; p < p1; ++p) {
      const T sumw = prepare_pixel<T, Dist, In>(p, in, Y, Wt, L, V, N, nidx, sat, graz, rw);
      Pixel<T> px{J, B, rw.y.data(), rw.w.data(), rw.ci.data(), rw.t.data(), rw.s.data()};
      T cost;
      int32_t steps, conv;
      const int used = fit_pixel<T, Dist>(px, wk, a, b, grid, G, o, buf, xv.data(),
                                          xv.data() + k, &cost, &steps, &conv);
      emit(p, xv.data(), xv.data() + k, cost, steps, conv, used, sumw, rw.scale);
    }
  }
}

constexpr int64_t kBlock = 64;  // pixels per scheduling block

// Subnormal results flushed to zero and subnormal inputs read as zero while the kernel runs, as
// in XLA's CPU threads (tsl::port::ScopedFlushDenormal), so that the direct entry, called from
// a Python thread, computes what the XLA handler and the JAX path compute (pixels with no
// signal drive their cost into the subnormal range). Restores the caller's mode.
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

// Runs `body` on up to `threads` threads (the calling one included) taking blocks of pixels from
// a shared counter. No exception leaves a thread or this library (it would abort the Python
// process): a thread the system will not start (address space, process limits) is not there,
// and a thread whose work memory cannot be allocated (fit_range allocates before its first
// block) takes no block, the others take them all. Returns whether every block was taken.
template <typename F>
bool run_threads(int64_t P, int64_t threads, int64_t block, F&& body) {
  std::atomic<int64_t> next{0};
  const int64_t nt = std::max<int64_t>(1, std::min<int64_t>(threads, (P + block - 1) / block));
  auto guarded = [&]() noexcept {
    FlushDenormals ftz;
    try {
      body(&next);
    } catch (...) {
    }
  };
  std::vector<std::thread> pool;
  try {
    pool.reserve(nt - 1);
    for (int64_t i = 1; i < nt; ++i) pool.emplace_back(guarded);
  } catch (...) {
  }
  guarded();
  for (auto& th : pool) th.join();
  return next.load() >= P;
}

constexpr const char* kOutOfMemory =
    "silkjax native fit: out of memory (no thread could allocate its work buffers)";

template <ffi::DataType DT>
ffi::Error FitRawImpl(ffi::Buffer<DT> y, ffi::Buffer<DT> w, ffi::Buffer<DT> L, ffi::Buffer<DT> V,
                      ffi::Buffer<DT> N, ffi::Buffer<DT> nidx, ffi::Buffer<DT> sat,
                      ffi::Buffer<DT> graz, ffi::Buffer<DT> grid, ffi::ResultBuffer<DT> x,
                      ffi::ResultBuffer<DT> var, ffi::ResultBuffer<DT> cost,
                      ffi::ResultBuffer<ffi::S32> steps, ffi::ResultBuffer<ffi::S32> conv,
                      ffi::ResultBuffer<ffi::S32> used, ffi::ResultBuffer<DT> sumw,
                      int64_t wmode, int64_t distribution, int64_t max_steps, double xtol,
                      double ftol, int64_t threads) {
  using T = ffi::NativeType<DT>;
  auto yd = y.dimensions();
  if (yd.size() < 3) return ffi::Error::InvalidArgument("silkjax_ts_fit_raw: y must be (P, J, B)");
  const int64_t J = yd[yd.size() - 2], B = yd[yd.size() - 1];
  const int64_t P = int64_t(N.element_count()) / 3;
  const int64_t G = grid.dimensions().back();
  if (P == 0) return ffi::Error::Success();
  if (J < 1 || B < 1 || G < 1 || int64_t(y.element_count()) != P * J * B ||
      int64_t(nidx.element_count()) != P || int64_t(sat.element_count()) != P ||
      int64_t(graz.element_count()) != P || int64_t(x->element_count()) != P * (B + 2))
    return ffi::Error::InvalidArgument("silkjax_ts_fit_raw: inconsistent shapes");
  if (wmode == 1 && int64_t(w.element_count()) != P * J)
    return ffi::Error::InvalidArgument("silkjax_ts_fit_raw: weights must be (P, J)");
  if (wmode == 2 && int64_t(w.element_count()) != P * J * B)
    return ffi::Error::InvalidArgument("silkjax_ts_fit_raw: weights must be (P, J, B)");
  if (distribution < 0 || distribution > 2)
    return ffi::Error::InvalidArgument("silkjax_ts_fit_raw: unknown distribution");
  const int64_t nl = L.element_count(), nv = V.element_count();
  if (nl % (J * 3) || nv % (J * 3))
    return ffi::Error::InvalidArgument("silkjax_ts_fit_raw: lights/views must be (J, 3) or (P, J, 3)");
  // (J, 3) shared, or (P, J, 3) per pixel; a (J, 3) broadcast by vmap repeats the same values
  RawInputs in{P, int(J), int(B), int(wmode), nl == P * J * 3, nv == P * J * 3};
  Options o{max_steps, xtol, ftol};
  const T *Y = y.typed_data(), *Wt = w.typed_data(), *Lp = L.typed_data(), *Vp = V.typed_data();
  const T *Np = N.typed_data(), *np_ = nidx.typed_data(), *sp = sat.typed_data();
  const T *gp = graz.typed_data(), *gr = grid.typed_data();
  T *xp = x->typed_data(), *vp = var->typed_data(), *cp = cost->typed_data();
  T* swp = sumw->typed_data();
  int32_t *stp = steps->typed_data(), *cvp = conv->typed_data(), *up = used->typed_data();
  const int64_t k = B + 2;
  const T big = std::numeric_limits<T>::max();
  auto emit = [&](int64_t p, const T* xs, const T* vs, T c, int32_t st, int32_t cv, int us,
                  T sw, int scale) {
    std::copy(xs, xs + k, xp + p * k);
    std::copy(vs, vs + k, vp + p * k);
    if (scale != 0) {  // fitted times 2^scale (prepare_pixel): log d, log beta, cost, var back
      const T shift = T(scale) * T(0.69314718055994530942);
      for (int i = 0; i <= B; ++i) {
        xp[p * k + i] -= shift;
        const T v = vp[p * k + i];
        vp[p * k + i] = v < big ? std::min(std::ldexp(v, 2 * scale), big) : big;
      }
      c = std::min(std::ldexp(c, -2 * scale), big);
    }
    cp[p] = c;
    stp[p] = st;
    cvp[p] = cv;
    up[p] = us;
    swp[p] = sw;
  };
  const bool complete = run_threads(P, threads, kBlock, [&](std::atomic<int64_t>* next) {
    if (distribution == 0)
      fit_range<T, 0, T>(in, Y, Wt, Lp, Vp, Np, np_, sp, gp, gr, int(G), o, emit, next, kBlock);
    else if (distribution == 1)
      fit_range<T, 1, T>(in, Y, Wt, Lp, Vp, Np, np_, sp, gp, gr, int(G), o, emit, next, kBlock);
    else
      fit_range<T, 2, T>(in, Y, Wt, Lp, Vp, Np, np_, sp, gp, gr, int(G), o, emit, next, kBlock);
  });
  if (!complete) return ffi::Error(ffi::ErrorCode::kResourceExhausted, kOutOfMemory);
  return ffi::Error::Success();
}
// ---------------------------------------------------------------------------------------------
// Direct entry for fit_torrance_sparrow(method="native") on host (NumPy) arrays, without XLA:
// one chunk of pixels, inputs read in place (y and w may be float64 for a float32 fit), and
// fit.py's result assembly (_fit: exp of the log-parameters, standard errors, rms, result
// codes) per pixel, written straight into the caller's final output arrays. Every field is
// 8 bytes (silkjax/native/__init__.py mirrors this layout with ctypes).
struct NpCall {
  int64_t P, J, B, G;
  int64_t t_f64, in_f64;  // the fit's dtype; the dtype of y and w
  int64_t wmode, distribution, max_steps, threads;
  int64_t l_per_pixel, v_per_pixel, s_n;  // s_n: 0 for one refractive index, 1 per pixel
  double xtol, ftol;
  const void *y, *w, *L, *V, *N, *n, *sat, *graz, *grid;  // sat, graz: one value (T)
  void *diffuse, *specular, *roughness, *refractive_index;  // (P, B), (P,), (P,), (P,)
  void *diffuse_std, *specular_std, *roughness_std, *rms;   // (P, B), (P,), (P,), (P,)
  uint8_t* converged;  // (P,) bool
  int32_t *num_steps, *num_used;
  int8_t* result;
  int64_t bad_normal;  // out: smallest pixel whose |N| is not 1 within 1e-3 (or NaN), else -1
};

// silkjax.fit.RESULTS
constexpr int8_t kSuccessful = 0, kMaxSteps = 1, kTooFew = 2, kNoHighlight = 3;

template <typename T, typename In>
int64_t fit_np(NpCall* c) {
  const int J = int(c->J), B = int(c->B);
  RawInputs in{c->P, J, B, int(c->wmode), c->l_per_pixel != 0, c->v_per_pixel != 0,
               c->s_n, 0, 0};
  Options o{c->max_steps, c->xtol, c->ftol};
  const In *Y = static_cast<const In*>(c->y), *Wt = static_cast<const In*>(c->w);
  const T *Lp = static_cast<const T*>(c->L), *Vp = static_cast<const T*>(c->V);
  const T *Np = static_cast<const T*>(c->N), *np_ = static_cast<const T*>(c->n);
  const T *sp = static_cast<const T*>(c->sat), *gp = static_cast<const T*>(c->graz);
  const T* gr = static_cast<const T*>(c->grid);
  T *dif = static_cast<T*>(c->diffuse), *spe = static_cast<T*>(c->specular);
  T *rou = static_cast<T*>(c->roughness), *ri = static_cast<T*>(c->refractive_index);
  T *dsd = static_cast<T*>(c->diffuse_std), *ssd = static_cast<T*>(c->specular_std);
  T *rsd = static_cast<T*>(c->roughness_std), *rms = static_cast<T*>(c->rms);
  std::atomic<int64_t> bad{c->P};
  const int k = B + 2;
  const T big = std::numeric_limits<T>::max(), tiny = std::numeric_limits<T>::min();
  auto emit = [&](int64_t p, const T* x, const T* var, T cost, int32_t steps, int32_t conv,
                  int used, T sumw, int scale) {
    const double nn = double(Np[3 * p]) * Np[3 * p] + double(Np[3 * p + 1]) * Np[3 * p + 1] +
                      double(Np[3 * p + 2]) * Np[3 * p + 2];
    if (!(std::fabs(std::sqrt(nn) - 1.0) <= 1e-3)) {
      int64_t cur = bad.load();
      while (p < cur && !bad.compare_exchange_weak(cur, p)) {
      }
    }
    const bool active = used >= k + 1;
    const T sigma2 = cost / T(std::max(used - k, 1));
    T pe[64], sd[64];  // k <= 64 (checked by the caller)
    for (int i = 0; i < k; ++i) {
      pe[i] = std::exp(x[i]);
      const T s = pe[i] * std::sqrt(var[i] * sigma2);
      sd[i] = (var[i] < big && std::isfinite(s)) ? s : big;
    }
    const T beta = pe[B];
    const int8_t code = !active ? kTooFew
                                : (!conv ? kMaxSteps : (beta <= T(1e-5) ? kNoHighlight : kSuccessful));
    // a pixel fitted times 2^scale (prepare_pixel): d, beta, rms and their errors scaled back
    // (fit.py's _times_pow2, clipped at the dtype's max; an error at max stays there)
    const auto back = [&](T v) { return scale ? std::min(std::ldexp(v, -scale), big) : v; };
    const auto back_sd = [&](T v) { return v < big ? back(v) : big; };
    for (int b = 0; b < B; ++b) {
      dif[p * B + b] = active ? back(pe[b]) : T(0);
      dsd[p * B + b] = back_sd(sd[b]);
    }
    spe[p] = active ? back(beta) : T(0);
    rou[p] = pe[B + 1];
    ri[p] = np_[p * c->s_n];
    ssd[p] = back_sd(sd[B]);
    rsd[p] = sd[B + 1];
    rms[p] = active ? back(std::sqrt(cost / std::max(sumw, tiny))) : T(0);
    c->converged[p] = (code == kSuccessful || code == kNoHighlight) ? 1 : 0;
    c->num_steps[p] = steps;
    c->num_used[p] = used;
    c->result[p] = code;
  };
  const int G = int(c->G);
  const bool complete = run_threads(c->P, c->threads, kBlock, [&](std::atomic<int64_t>* next) {
    if (c->distribution == 0)
      fit_range<T, 0, In>(in, Y, Wt, Lp, Vp, Np, np_, sp, gp, gr, G, o, emit, next, kBlock);
    else if (c->distribution == 1)
      fit_range<T, 1, In>(in, Y, Wt, Lp, Vp, Np, np_, sp, gp, gr, G, o, emit, next, kBlock);
    else
      fit_range<T, 2, In>(in, Y, Wt, Lp, Vp, Np, np_, sp, gp, gr, G, o, emit, next, kBlock);
  });
  c->bad_normal = bad.load() < c->P ? bad.load() : -1;
  return complete ? 0 : 2;
}
}  // namespace

// Returns 0, 1 for arguments it cannot take (the Python caller checks them first), or 2 where
// memory ran out (nothing is thrown across this C boundary).
extern "C" int64_t silkjax_ts_fit_np(NpCall* c) {
  if (c->P < 0 || c->J < 1 || c->B < 1 || c->B + 2 > 64 || c->G < 1 || c->distribution < 0 ||
      c->distribution > 2 || c->wmode < 0 || c->wmode > 2 || c->threads < 1)
    return 1;
  c->bad_normal = -1;
  if (c->P == 0) return 0;
  try {
    if (c->t_f64)
      return c->in_f64 ? fit_np<double, double>(c) : fit_np<double, float>(c);
    return c->in_f64 ? fit_np<float, double>(c) : fit_np<float, float>(c);
  } catch (...) {  // std::bad_alloc before the threads start
    return 2;
  }
}

#define SILKJAX_BIND_RAW(DT)               \
  ffi::Ffi::Bind()                         \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Arg<ffi::Buffer<DT>>()              \
      .Ret<ffi::Buffer<DT>>()              \
      .Ret<ffi::Buffer<DT>>()              \
      .Ret<ffi::Buffer<DT>>()              \
      .Ret<ffi::Buffer<ffi::S32>>()        \
      .Ret<ffi::Buffer<ffi::S32>>()        \
      .Ret<ffi::Buffer<ffi::S32>>()        \
      .Ret<ffi::Buffer<DT>>()              \
      .Attr<int64_t>("wmode")              \
      .Attr<int64_t>("distribution")       \
      .Attr<int64_t>("max_steps")          \
      .Attr<double>("xtol")                \
      .Attr<double>("ftol")                \
      .Attr<int64_t>("threads")

XLA_FFI_DEFINE_HANDLER_SYMBOL(SilkjaxTsFitRawF32, FitRawImpl<ffi::F32>, SILKJAX_BIND_RAW(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(SilkjaxTsFitRawF64, FitRawImpl<ffi::F64>, SILKJAX_BIND_RAW(ffi::F64));
