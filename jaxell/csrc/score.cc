// The exact-IoU scoring of the localisation RANSAC (jaxell/pose/ransac.py::_similarity_iou and
// ::_greedy) as native XLA:CPU kernels, called through XLA's FFI.
//
// jaxell_pair_iou: the exact IoU of jaxell.geometry.ellipse_iou (jaxell/geometry/overlap.py,
// the same steps: whitening by the mean shape matrix; crossings on the smaller ellipse as the
// roots of a degree-2 trigonometric polynomial, bracketed on a 64-point grid by sign changes
// and by extrema heading towards zero, six segments kept, safeguarded Newton; the area by
// Green's theorem on the arcs inside the other ellipse), for every candidate pair of every
// pose: iou[p, d, m] = IoU(proj[p, cand[d, m]], E[d, m]) where pair_ok[d, m] and vis[p, cand]
// and the tight boxes overlap, else 0 (exactly what the Python path computes, which skips the
// pairs whose boxes are disjoint, their IoU being 0).
//
// jaxell_greedy: _greedy's one-to-one matching, the globally best remaining pair first. A NaN
// similarity is never chosen (jnp.argmax would choose it and match nothing that round); the
// IoUs it receives are never NaN.
//
// jaxell_prescore: _prescore's Bhattacharyya pre-score of every pose (see PrescoreImpl). A NaN
// coefficient counts as 0 here (jnp.maximum would make the pose's cost NaN, dropped as not
// finite); the visibility masks keep NaN out of both.
//
// At the RANSAC's sizes (16 poses, ≤ 20 detections) XLA:CPU spends its time launching and
// synchronising small fused loops (the IoU's chunks, the greedy's D argmax rounds); here each
// is one loop in registers.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <limits>
#include <vector>

#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kSamples = 64;   // grid of 2π/64 (overlap.py: _N_SAMPLES)
constexpr int kSegments = 6;   // segments kept (overlap.py: _N_SEGMENTS)
constexpr double kTwoPi = 6.283185307179586476925286766559;

template <typename T>
struct Grid {
  T c[kSamples], s[kSamples];
  Grid() {
    for (int i = 0; i < kSamples; ++i) {
      const double t = i * (kTwoPi / kSamples);
      c[i] = static_cast<T>(std::cos(t));
      s[i] = static_cast<T>(std::sin(t));
    }
  }
};

template <typename T>
const Grid<T>& grid() {
  static const Grid<T> g;
  return g;
}

template <typename T>
struct M2 {  // row-major 2x2
  T a, b, c, d;
};

template <typename T>
inline M2<T> mul(const M2<T>& x, const M2<T>& y) {
  return {x.a * y.a + x.b * y.c, x.a * y.b + x.b * y.d, x.c * y.a + x.d * y.c,
          x.c * y.b + x.d * y.d};
}

template <typename T>
inline M2<T> inv2(const M2<T>& L, T* det) {
  *det = L.a * L.d - L.b * L.c;
  return {L.d / *det, -L.b / *det, -L.c / *det, L.a / *det};
}

// jnp.mod: the remainder with the divisor's sign.
template <typename T>
inline T pymod(T x, T y) {
  T r = std::fmod(x, y);
  if (r != T(0) && ((r < T(0)) != (y < T(0)))) r += y;
  return r;
}

// f, f', f'' of k · (1, cos t, sin t, cos 2t, sin 2t) at cos t = c, sin t = s.
template <typename T>
inline void trig_eval(const T* k, T c, T s, T* f, T* df, T* ddf) {
  const T c2 = T(2) * c * c - T(1), s2 = T(2) * s * c;
  *f = k[0] + k[1] * c + k[2] * s + k[3] * c2 + k[4] * s2;
  if (df) *df = -k[1] * s + k[2] * c - T(2) * k[3] * s2 + T(2) * k[4] * c2;
  if (ddf) *ddf = -k[1] * c - k[2] * s - T(4) * k[3] * c2 - T(4) * k[4] * s2;
}

// f(t) = |Lo⁻¹(c + L u(t) − co)|² − 1 as 5 coefficients (overlap.py: _trig_coeffs).
template <typename T>
inline void trig_coeffs(const T* c, const M2<T>& L, const T* co, const M2<T>& Loi, T* k) {
  const T dx = c[0] - co[0], dy = c[1] - co[1];
  const T d0 = Loi.a * dx + Loi.b * dy, d1 = Loi.c * dx + Loi.d * dy;
  const M2<T> N = mul(Loi, L);
  const T S00 = N.a * N.a + N.c * N.c, S11 = N.b * N.b + N.d * N.d, S01 = N.a * N.b + N.c * N.d;
  const T Ntd0 = N.a * d0 + N.c * d1, Ntd1 = N.b * d0 + N.d * d1;
  k[0] = d0 * d0 + d1 * d1 - T(1) + T(0.5) * (S00 + S11);
  k[1] = T(2) * Ntd0;
  k[2] = T(2) * Ntd1;
  k[3] = T(0.5) * (S00 - S11);
  k[4] = S01;
}

template <typename T>
inline T newton_bracketed(const T* k, T a, T b, T fa, T fb, T dda, T ddb, int n_iter) {
  T t = fa * dda > T(0) ? a : (fb * ddb > T(0) ? b : T(0.5) * (a + b));
  for (int i = 0; i < n_iter; ++i) {
    T f, df;
    trig_eval(k, std::cos(t), std::sin(t), &f, &df, static_cast<T*>(nullptr));
    const bool same = (f < T(0)) == (fa < T(0));
    if (same) {
      a = t;
      fa = f;
    } else {
      b = t;
    }
    const T tn = t - f / (df != T(0) ? df : T(1));
    const bool inside = (df != T(0)) && (tn >= std::min(a, b)) && (tn <= std::max(a, b));
    t = inside ? tn : T(0.5) * (a + b);
  }
  return t;
}

// The roots of f in [0, 2π) (overlap.py: _roots): up to 4, in t[0 .. n-1]; returns n.
template <typename T>
inline int roots(const T* k, int n_iter, T* t) {
  const Grid<T>& g = grid<T>();
  const T h = static_cast<T>(kTwoPi / kSamples);
  T f[kSamples], df[kSamples], ddf[kSamples];
  for (int i = 0; i < kSamples; ++i) trig_eval(k, g.c[i], g.s[i], &f[i], &df[i], &ddf[i]);
  bool change[kSamples], extremum[kSamples], toward[kSamples];
  for (int i = 0; i < kSamples; ++i) {
    const int j = (i + 1) % kSamples;
    change[i] = (f[i] < T(0)) != (f[j] < T(0));
    extremum[i] = (df[i] < T(0)) != (df[j] < T(0));
    toward[i] = extremum[i] && !change[i] &&
                ((f[i] >= T(0) && df[i] < T(0)) || (f[i] < T(0) && df[i] > T(0)));
  }
  // The six segments of highest priority: sign changes, then dips, each in grid order (only
  // those matter: the others are unused and give no root).
  int seg[kSegments], n_seg = 0;
  for (int i = 0; i < kSamples && n_seg < kSegments; ++i)
    if (change[i]) seg[n_seg++] = i;
  for (int i = 0; i < kSamples && n_seg < kSegments; ++i)
    if (toward[i]) seg[n_seg++] = i;
  // Slots: the first roots (ra) of every segment, then the second ones (rb); the first four
  // valid slots in that order are kept.
  T ra[kSegments], rb[kSegments];
  bool oka[kSegments], okb[kSegments];
  for (int q = 0; q < n_seg; ++q) {
    const int i = seg[q], j = (i + 1) % kSamples;
    const T lo = static_cast<T>(i) * h, hi = lo + h;
    const T f_lo = f[i], f_hi = f[j], d_lo = df[i], d_hi = df[j], dd_lo = ddf[i],
            dd_hi = ddf[j];
    T ts = hi, f_ts = f_hi, dd_ts = dd_hi;
    if (extremum[i]) {
      const T frac = d_lo / (d_lo != d_hi ? d_lo - d_hi : T(1));
      ts = lo + h * std::clamp(frac, T(0), T(1));
      for (int it = 0; it < 3; ++it) {
        T unused, d, dd;
        trig_eval(k, std::cos(ts), std::sin(ts), &unused, &d, &dd);
        ts = std::clamp(ts - d / (dd != T(0) ? dd : T(1)), lo, hi);
      }
      trig_eval(k, std::cos(ts), std::sin(ts), &f_ts, static_cast<T*>(nullptr), &dd_ts);
    }
    oka[q] = (f_lo < T(0)) != (f_ts < T(0));
    okb[q] = extremum[i] && ((f_ts < T(0)) != (f_hi < T(0)));
    if (oka[q]) ra[q] = newton_bracketed(k, lo, ts, f_lo, f_ts, dd_lo, dd_ts, n_iter);
    if (okb[q]) rb[q] = newton_bracketed(k, ts, hi, f_ts, f_hi, dd_ts, dd_hi, n_iter);
  }
  int n = 0;
  for (int q = 0; q < n_seg && n < 4; ++q)
    if (oka[q]) t[n++] = ra[q];
  for (int q = 0; q < n_seg && n < 4; ++q)
    if (okb[q]) t[n++] = rb[q];
  return n;
}

template <typename T>
inline T green(const T* c, const M2<T>& L, T detL, T t) {
  const T u0 = std::cos(t), u1 = std::sin(t);
  const T lx = L.a * u0 + L.b * u1, ly = L.c * u0 + L.d * u1;
  return T(0.5) * detL * t + T(0.5) * (c[0] * ly - c[1] * lx);
}

template <typename T>
inline M2<T> shape_factor(T a, T b, T angle) {
  const T c = std::cos(angle), s = std::sin(angle);
  return {c * a, -s * b, s * a, c * b};
}

// Exact IoU of two ellipses (centre, axes, angle): overlap.py's ellipse_iou.
template <typename T>
T ellipse_iou(const T* c1o, const T* ax1, T an1, const T* c2o, const T* ax2, T an2) {
  const T dxo = c1o[0] - c2o[0], dyo = c1o[1] - c2o[1];
  const T reach = std::max(ax1[0], ax1[1]) + std::max(ax2[0], ax2[1]);
  if (dxo * dxo + dyo * dyo > reach * reach) return T(0);
  const M2<T> F1 = shape_factor(ax1[0], ax1[1], an1), F2 = shape_factor(ax2[0], ax2[1], an2);
  // Whitening of the mean shape matrix S = ½ (F1 F1ᵀ + F2 F2ᵀ): W = chol(S)⁻¹.
  const T S00 = T(0.5) * (F1.a * F1.a + F1.b * F1.b + F2.a * F2.a + F2.b * F2.b);
  const T S10 = T(0.5) * (F1.c * F1.a + F1.d * F1.b + F2.c * F2.a + F2.d * F2.b);
  const T S11 = T(0.5) * (F1.c * F1.c + F1.d * F1.d + F2.c * F2.c + F2.d * F2.d);
  const T l11 = std::sqrt(S00), l21 = S10 / l11;
  const T l22 = std::sqrt(std::max(S11 - l21 * l21, std::numeric_limits<T>::min()));
  const M2<T> W{T(1) / l11, T(0), -l21 / (l11 * l22), T(1) / l22};
  const T mx = T(0.5) * (c1o[0] + c2o[0]), my = T(0.5) * (c1o[1] + c2o[1]);
  const T c1[2] = {W.a * (c1o[0] - mx) + W.b * (c1o[1] - my),
                   W.c * (c1o[0] - mx) + W.d * (c1o[1] - my)};
  const T c2[2] = {W.a * (c2o[0] - mx) + W.b * (c2o[1] - my),
                   W.c * (c2o[0] - mx) + W.d * (c2o[1] - my)};
  const M2<T> L1 = mul(W, F1), L2 = mul(W, F2);
  T det1, det2;
  const M2<T> L1i = inv2(L1, &det1), L2i = inv2(L2, &det2);
  const bool small1 = det1 <= det2;
  const T* cs = small1 ? c1 : c2;
  const T* cb = small1 ? c2 : c1;
  const M2<T>& Ls = small1 ? L1 : L2;
  const M2<T>& Lb = small1 ? L2 : L1;
  const M2<T>& Lsi = small1 ? L1i : L2i;
  const M2<T>& Lbi = small1 ? L2i : L1i;
  const T dets = small1 ? det1 : det2, detb = small1 ? det2 : det1;
  T ks[5], kb[5];
  trig_coeffs(cs, Ls, cb, Lbi, ks);
  trig_coeffs(cb, Lb, cs, Lsi, kb);
  const int n_iter = sizeof(T) == 4 ? 5 : 8;
  T ts[4];
  const int n = roots(ks, n_iter, ts);
  const T a1 = T(M_PI) * det1, a2 = T(M_PI) * det2, amin = std::min(a1, a2);
  T area = T(0);
  if (n == 0) {
    const T dx = cs[0] - cb[0], dy = cs[1] - cb[1];
    const T d0 = Lbi.a * dx + Lbi.b * dy, d1 = Lbi.c * dx + Lbi.d * dy;
    area = d0 * d0 + d1 * d1 < T(1) ? amin : T(0);
  } else {
    const T two_pi = static_cast<T>(kTwoPi);
    T s[4], tb[4];
    for (int i = 0; i < n; ++i) {
      const T u0 = std::cos(ts[i]), u1 = std::sin(ts[i]);
      const T px = cs[0] + Ls.a * u0 + Ls.b * u1 - cb[0];
      const T py = cs[1] + Ls.c * u0 + Ls.d * u1 - cb[1];
      const T q0 = Lbi.a * px + Lbi.b * py, q1 = Lbi.c * px + Lbi.d * py;
      s[i] = pymod(ts[i], two_pi);
      tb[i] = std::atan2(q1, q0);
    }
    // Sort by s (insertion sort of ≤ 4; the order of equal keys does not change the area).
    for (int i = 1; i < n; ++i) {
      for (int j = i; j > 0 && s[j] < s[j - 1]; --j) {
        std::swap(s[j], s[j - 1]);
        std::swap(tb[j], tb[j - 1]);
      }
    }
    const T slack = T(64) * std::numeric_limits<T>::epsilon() * two_pi;
    for (int i = 0; i < n; ++i) {
      const T s_end = i + 1 < n ? s[i + 1] : s[0] + two_pi;
      const T tb_next = i + 1 < n ? tb[i + 1] : tb[0];
      T db = n == 1 ? two_pi : pymod(tb_next - tb[i] + slack, two_pi) - slack;
      const T mid_s = T(0.5) * (s[i] + s_end), mid_b = tb[i] + T(0.5) * db;
      T fs, fb;
      trig_eval(ks, std::cos(mid_s), std::sin(mid_s), &fs, static_cast<T*>(nullptr),
                static_cast<T*>(nullptr));
      trig_eval(kb, std::cos(mid_b), std::sin(mid_b), &fb, static_cast<T*>(nullptr),
                static_cast<T*>(nullptr));
      const bool use_small = std::fabs(fs) >= std::fabs(fb) ? fs < T(0) : fb > T(0);
      area += use_small ? green(cs, Ls, dets, s_end) - green(cs, Ls, dets, s[i])
                        : green(cb, Lb, detb, tb[i] + db) - green(cb, Lb, detb, tb[i]);
    }
  }
  area = std::clamp(area, T(0), amin);
  const T iou = area / (a1 + a2 - area);
  return std::clamp(iou, T(0), T(1));
}

template <typename T>
inline void bbox(const T* c, const T* ax, T angle, T* box) {
  const T co = std::cos(angle), si = std::sin(angle);
  const T hx = std::sqrt((ax[0] * co) * (ax[0] * co) + (ax[1] * si) * (ax[1] * si));
  const T hy = std::sqrt((ax[0] * si) * (ax[0] * si) + (ax[1] * co) * (ax[1] * co));
  box[0] = c[0] - hx;
  box[1] = c[1] - hy;
  box[2] = c[0] + hx;
  box[3] = c[1] + hy;
}

template <ffi::DataType DT>
ffi::Error PairIouImpl(ffi::ThreadPool pool, ffi::Buffer<DT> p_center, ffi::Buffer<DT> p_axes, ffi::Buffer<DT> p_angle,
                       ffi::Buffer<ffi::PRED> p_ok, ffi::Buffer<DT> e_center,
                       ffi::Buffer<DT> e_axes, ffi::Buffer<DT> e_angle,
                       ffi::Buffer<ffi::S32> cand, ffi::Buffer<ffi::PRED> pair_ok,
                       ffi::ResultBuffer<DT> iou) {
  using T = ffi::NativeType<DT>;
  const auto pd = p_angle.dimensions();  // (P, O)
  const auto ed = e_angle.dimensions();  // (D, M)
  if (pd.size() != 2 || ed.size() != 2) {
    return ffi::Error::InvalidArgument("jaxell pair_iou: expects (P, O) poses, (D, M) pairs");
  }
  const int64_t P = pd[0], O = pd[1], D = ed[0], M = ed[1];
  const T* pc = p_center.typed_data();
  const T* pa = p_axes.typed_data();
  const T* pn = p_angle.typed_data();
  const bool* pk = p_ok.typed_data();
  const T* ec = e_center.typed_data();
  const T* ea = e_axes.typed_data();
  const T* en = e_angle.typed_data();
  const int32_t* cd = cand.typed_data();
  const bool* ok = pair_ok.typed_data();
  T* out = iou->typed_data();
  // Poses spread over the intra-op pool, 4 at a time.
  jaxell::parallel_for(pool, P, 4, [&](int64_t p_begin, int64_t p_end) {
    T ebox[4], pbox[4];
    for (int64_t dm = 0; dm < D * M; ++dm) {
      bbox(ec + 2 * dm, ea + 2 * dm, en[dm], ebox);
      const int64_t o = cd[dm];
      for (int64_t p = p_begin; p < p_end; ++p) {
        T value = T(0);
        const int64_t po = p * O + o;
        if (ok[dm] && o >= 0 && o < O && pk[po]) {
          bbox(pc + 2 * po, pa + 2 * po, pn[po], pbox);
          const bool overlap = pbox[0] < ebox[2] && ebox[0] < pbox[2] && pbox[1] < ebox[3] &&
                               ebox[1] < pbox[3];
          if (overlap) {
            value =
                ellipse_iou(pc + 2 * po, pa + 2 * po, pn[po], ec + 2 * dm, ea + 2 * dm, en[dm]);
          }
        }
        out[p * D * M + dm] = value;
      }
    }
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error GreedyImpl(ffi::Buffer<DT> sim, ffi::Buffer<ffi::S32> cand,
                      ffi::Buffer<ffi::PRED> valid, ffi::ResultBuffer<ffi::S32> assign,
                      ffi::ResultBuffer<DT> matched) {
  using T = ffi::NativeType<DT>;
  const auto sd = sim.dimensions();  // (P, D, M)
  if (sd.size() != 3) return ffi::Error::InvalidArgument("jaxell greedy: sim must be (P, D, M)");
  const int64_t P = sd[0], D = sd[1], M = sd[2];
  if (D * M == 0) {
    for (int64_t i = 0; i < P * D; ++i) {
      assign->typed_data()[i] = -1;
      matched->typed_data()[i] = T(0);
    }
    return ffi::Error::Success();
  }
  const T* s_in = sim.typed_data();
  const int32_t* cd = cand.typed_data();
  const bool* va = valid.typed_data();
  int32_t* as = assign->typed_data();
  T* mt = matched->typed_data();
  std::vector<T> s(D * M);
  for (int64_t p = 0; p < P; ++p) {
    for (int64_t i = 0; i < D * M; ++i) s[i] = va[i] ? s_in[p * D * M + i] : T(0);
    for (int64_t d = 0; d < D; ++d) {
      as[p * D + d] = -1;
      mt[p * D + d] = T(0);
    }
    for (int64_t round = 0; round < D; ++round) {
      int64_t k = 0;  // first index of the maximum (jnp.argmax)
      for (int64_t i = 1; i < D * M; ++i)
        if (s[i] > s[k]) k = i;
      const T val = s[k];
      if (!(val > T(0))) break;  // nothing left: later rounds would find nothing either
      const int64_t d = k / M;
      const int32_t o = cd[k];
      as[p * D + d] = o;
      mt[p * D + d] = val;
      for (int64_t i = 0; i < D * M; ++i)
        if (i / M == d || cd[i] == o) s[i] = T(0);
    }
  }
  return ffi::Error::Success();
}

// exp(x) for x ≤ 0 (x = −⅛ Mahalanobis², clamped to ≤ 0 by the caller), branch-free so that
// loops over it vectorise: x = k ln2 + r with |r| ≤ ½ ln2 (Cody–Waite, two-part ln2; k rounded
// by the 1.5·2^mant shift, which needs IEEE arithmetic: the library is built with
// -fno-fast-math), e^r by its Taylor polynomial (degree 7 in float32: relative error < 1e-7;
// degree 12 in float64: < 4e-16), 2^k by the exponent bits. x below ln(smallest normal), or
// NaN, gives 0: the pre-score's masked lanes hold any value. (An integer conversion to round
// k, or std::fmax/fmin for the clamps, keep GCC from vectorising the pre-score's loop.)
template <typename T>
inline T exp_neg(T x) {
  using I = std::conditional_t<sizeof(T) == 4, int32_t, int64_t>;
  using U = std::conditional_t<sizeof(T) == 4, uint32_t, uint64_t>;
  constexpr int kMant = sizeof(T) == 4 ? 23 : 52;
  constexpr int kBias = sizeof(T) == 4 ? 127 : 1023;
  const T lo = sizeof(T) == 4 ? T(-87.0) : T(-708.0);
  const bool under = !(x >= lo);  // NaN too
  x = x >= lo ? x : lo;
  const T shift = sizeof(T) == 4 ? T(12582912.0) : T(6755399441055744.0);
  const T kf = (x * T(1.4426950408889634074) + shift) - shift;
  const T r = (x - kf * T(0.693145751953125)) - kf * T(1.42860682030941723212e-6);
  T p;
  if constexpr (sizeof(T) == 4) {
    p = T(1.0 / 5040);
    p = p * r + T(1.0 / 720);
    p = p * r + T(1.0 / 120);
    p = p * r + T(1.0 / 24);
    p = p * r + T(1.0 / 6);
    p = p * r + T(0.5);
    p = p * r + T(1);
    p = p * r + T(1);
  } else {
    p = T(1.0 / 479001600);
    p = p * r + T(1.0 / 39916800);
    p = p * r + T(1.0 / 3628800);
    p = p * r + T(1.0 / 362880);
    p = p * r + T(1.0 / 40320);
    p = p * r + T(1.0 / 5040);
    p = p * r + T(1.0 / 720);
    p = p * r + T(1.0 / 120);
    p = p * r + T(1.0 / 24);
    p = p * r + T(1.0 / 6);
    p = p * r + T(0.5);
    p = p * r + T(1);
    p = p * r + T(1);
  }
  // kf is an integer in [−126, 0] (float32) or [−1021, 0] (float64): k + bias ≥ 1, normal.
  const U bits = static_cast<U>(static_cast<I>(kf) + kBias) << kMant;
  T scale;
  std::memcpy(&scale, &bits, sizeof(T));
  return under ? T(0) : p * scale;
}

// The Bhattacharyya pre-score of ransac.py::_prescore for every pose: the projection of every
// ellipsoid as a Gaussian (_projected_gaussians: S = (K R) R_e diag(axes), g = (K R) c + K t,
// the dual conic centred on the image of the centre), then cost = Σ_d (1 − max_m BC) over
// usable detections (bhattacharyya_coefficient_components), +inf for invalid poses and poses
// whose minimal objects do not project in front.
template <ffi::DataType DT>
ffi::Error PrescoreImpl(ffi::ThreadPool pool, ffi::Buffer<DT> R, ffi::Buffer<DT> t, ffi::Buffer<ffi::PRED> pose_ok,
                        ffi::Buffer<ffi::S32> minimal, ffi::Buffer<DT> q_center,
                        ffi::Buffer<DT> q_axes, ffi::Buffer<DT> q_rotation, ffi::Buffer<DT> K,
                        ffi::Buffer<DT> e_center, ffi::Buffer<DT> e_axes, ffi::Buffer<DT> e_angle,
                        ffi::Buffer<ffi::PRED> det_ok, ffi::Buffer<ffi::S32> cand,
                        ffi::Buffer<ffi::PRED> cand_ok, ffi::ResultBuffer<DT> cost) {
  using T = ffi::NativeType<DT>;
  const auto md = minimal.dimensions();  // (N, k)
  const auto ed = e_angle.dimensions();  // (D, M)
  if (md.size() != 2 || ed.size() != 2) {
    return ffi::Error::InvalidArgument("jaxell prescore: expects (N, k) minimal, (D, M) pairs");
  }
  const int64_t N = md[0], nk = md[1], D = ed[0], M = ed[1];
  const int64_t O = q_axes.element_count() / 3;
  const T* Rp = R.typed_data();
  const T* tp = t.typed_data();
  const bool* okp = pose_ok.typed_data();
  const int32_t* mn = minimal.typed_data();
  const T* qc = q_center.typed_data();
  const T* qa = q_axes.typed_data();
  const T* qr = q_rotation.typed_data();
  const T* Kp = K.typed_data();
  const int32_t* cd = cand.typed_data();
  const bool* dok = det_ok.typed_data();
  const bool* cok = cand_ok.typed_data();
  T* out = cost->typed_data();
  const T tiny = std::numeric_limits<T>::min();
  // The ellipses as Gaussians (Σ = L Lᵀ, L = R(angle) diag(axes)) and which pairs count.
  std::vector<T> ex(D * M), ey(D * M), exx(D * M), exy(D * M), eyy(D * M), edet(D * M);
  std::vector<char> use(D * M);
  T n_det = T(0);
  for (int64_t d = 0; d < D; ++d) n_det += dok[d] ? T(1) : T(0);
  for (int64_t i = 0; i < D * M; ++i) {
    const T* ec = e_center.typed_data() + 2 * i;
    const T a = e_axes.typed_data()[2 * i], b = e_axes.typed_data()[2 * i + 1];
    const T c = std::cos(e_angle.typed_data()[i]), s = std::sin(e_angle.typed_data()[i]);
    ex[i] = ec[0];
    ey[i] = ec[1];
    exx[i] = c * a * c * a + s * b * s * b;
    exy[i] = c * a * s * a - s * b * c * b;
    eyy[i] = s * a * s * a + c * b * c * b;
    edet[i] = exx[i] * eyy[i] - exy[i] * exy[i];
    use[i] = dok[i / M] && cok[i] && cd[i] >= 0 && cd[i] < O;
  }
  // L_o = rotation_o diag(axes_o).
  std::vector<T> Lq(O * 9);
  for (int64_t o = 0; o < O; ++o)
    for (int k = 0; k < 3; ++k)
      for (int j = 0; j < 3; ++j) Lq[9 * o + 3 * k + j] = qr[9 * o + 3 * k + j] * qa[3 * o + j];
  // Blocks of B poses, laid out pose-minor so that every inner loop is branch-free over the
  // block and vectorises (AVX2: 8 float32 lanes); the exponential is exp_neg's polynomial.
  constexpr int B = 64;
  const int64_t n_blocks = (N + B - 1) / B;
  // Blocks spread over the intra-op pool, 4 at a time; each worker has its own scratch.
  jaxell::parallel_for(pool, n_blocks, 4, [&](int64_t block_begin, int64_t block_end) {
  std::vector<T> gx(O * B), gy(O * B), gxx(O * B), gxy(O * B), gyy(O * B), gdet(O * B);
  std::vector<T> vis(O * B);  // 1 or 0
  alignas(64) T m[9][B], Kt[3][B], sgn[B], total[B], best[B], front[B];
  for (int64_t n0 = block_begin * B; n0 < std::min(N, block_end * B); n0 += B) {
    const int nb = static_cast<int>(std::min<int64_t>(B, N - n0));
    for (int l = 0; l < B; ++l) {
      const int64_t n = n0 + std::min(l, nb - 1);
      const T* Rn = Rp + 9 * n;
      const T* tn = tp + 3 * n;
      for (int i = 0; i < 3; ++i) {
        for (int k = 0; k < 3; ++k)
          m[3 * i + k][l] =
              Kp[3 * i] * Rn[k] + Kp[3 * i + 1] * Rn[3 + k] + Kp[3 * i + 2] * Rn[6 + k];
        Kt[i][l] = Kp[3 * i] * tn[0] + Kp[3 * i + 1] * tn[1] + Kp[3 * i + 2] * tn[2];
      }
    }
#pragma GCC ivdep
    for (int l = 0; l < B; ++l) {
      const T det_m = m[0][l] * (m[4][l] * m[8][l] - m[5][l] * m[7][l]) -
                      m[1][l] * (m[3][l] * m[8][l] - m[5][l] * m[6][l]) +
                      m[2][l] * (m[3][l] * m[7][l] - m[4][l] * m[6][l]);
      sgn[l] = det_m > T(0) ? T(1) : (det_m < T(0) ? T(-1) : T(0));
    }
    for (int64_t o = 0; o < O; ++o) {
      const T* L = &Lq[9 * o];
      const T* c = qc + 3 * o;
      T* ogx = &gx[o * B];
      T* ogy = &gy[o * B];
      T* ogxx = &gxx[o * B];
      T* ogxy = &gxy[o * B];
      T* ogyy = &gyy[o * B];
      T* ogdet = &gdet[o * B];
      T* ovis = &vis[o * B];
#pragma GCC ivdep
      for (int l = 0; l < B; ++l) {
        T S[3][3], g[3];
        for (int i = 0; i < 3; ++i) {
          for (int j = 0; j < 3; ++j)
            S[i][j] = m[3 * i][l] * L[j] + m[3 * i + 1][l] * L[3 + j] + m[3 * i + 2][l] * L[6 + j];
          g[i] = m[3 * i][l] * c[0] + m[3 * i + 1][l] * c[1] + m[3 * i + 2][l] * c[2] + Kt[i][l];
        }
        const T gz = g[2];
        const bool in_front = gz * sgn[l] > T(0);
        const T gzs = gz != T(0) ? gz : T(1);
        const T mx = g[0] / gzs, my = g[1] / gzs;
        T u0[3], u1[3];
        for (int j = 0; j < 3; ++j) {
          u0[j] = S[0][j] - mx * S[2][j];
          u1[j] = S[1][j] - my * S[2][j];
        }
        const T s = gz * gz - (S[2][0] * S[2][0] + S[2][1] * S[2][1] + S[2][2] * S[2][2]);
        const bool ok = in_front && s > T(0);
        const T inv_s = T(1) / (ok ? s : T(1));
        const T ox = -(u0[0] * S[2][0] + u0[1] * S[2][1] + u0[2] * S[2][2]) * inv_s;
        const T oy = -(u1[0] * S[2][0] + u1[1] * S[2][1] + u1[2] * S[2][2]) * inv_s;
        const T xx = (u0[0] * u0[0] + u0[1] * u0[1] + u0[2] * u0[2]) * inv_s + ox * ox;
        const T xy = (u0[0] * u1[0] + u0[1] * u1[1] + u0[2] * u1[2]) * inv_s + ox * oy;
        const T yy = (u1[0] * u1[0] + u1[1] * u1[1] + u1[2] * u1[2]) * inv_s + oy * oy;
        const T det = xx * yy - xy * xy;
        ogxx[l] = xx;
        ogxy[l] = xy;
        ogyy[l] = yy;
        ogdet[l] = det;
        ovis[l] = ok && det > T(0) ? T(1) : T(0);
        ogx[l] = mx + ox;
        ogy[l] = my + oy;
      }
    }
    for (int l = 0; l < B; ++l) {
      const int64_t n = n0 + std::min(l, nb - 1);
      T f = okp[n] ? T(1) : T(0);
      for (int64_t k = 0; k < nk; ++k) {
        const int32_t o = mn[n * nk + k];
        f = (o >= 0 && o < O) ? f * vis[o * B + l] : T(0);
      }
      front[l] = f;
      total[l] = T(0);
    }
    for (int64_t d = 0; d < D; ++d) {
      for (int l = 0; l < B; ++l) best[l] = T(0);
      for (int64_t mm = 0; mm < M; ++mm) {
        const int64_t i = d * M + mm;
        if (!use[i]) continue;
        const int32_t o = cd[i];
        const T* ogx = &gx[o * B];
        const T* ogy = &gy[o * B];
        const T* ogxx = &gxx[o * B];
        const T* ogxy = &gxy[o * B];
        const T* ogyy = &gyy[o * B];
        const T* ogdet = &gdet[o * B];
        const T* ovis = &vis[o * B];
        const T cx = ex[i], cy = ey[i], cxx = exx[i], cxy = exy[i], cyy = eyy[i],
                cdet = edet[i];
#pragma GCC ivdep
        for (int l = 0; l < B; ++l) {
          const T dx = ogx[l] - cx, dy = ogy[l] - cy;
          const T sxx = T(0.5) * (ogxx[l] + cxx), sxy = T(0.5) * (ogxy[l] + cxy),
                  syy = T(0.5) * (ogyy[l] + cyy);
          const T det_s = std::max(sxx * syy - sxy * sxy, tiny);
          const T maha = (syy * dx * dx - T(2) * sxy * dx * dy + sxx * dy * dy) / det_s;
          // x ≤ 0 for exp_neg (clamping here, not inside it, keeps the loop vectorised).
          const T bc = exp_neg(std::min(T(-0.125) * maha, T(0))) *
                       std::sqrt(std::sqrt(std::max(ogdet[l] * cdet, T(0))) / det_s);
          const T v = ovis[l] > T(0) ? bc : T(0);
          best[l] = std::max(best[l], v);
        }
      }
      for (int l = 0; l < B; ++l) total[l] += best[l];
    }
    for (int l = 0; l < nb; ++l) {
      out[n0 + l] = front[l] > T(0) ? n_det - total[l] : std::numeric_limits<T>::infinity();
    }
  }
  });
  return ffi::Error::Success();
}

}  // namespace

#define JAXELL_PRESCORE(name, DT)                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, PrescoreImpl<DT>,           \
                                ffi::Ffi::Bind()                  \
                                    .Ctx<ffi::ThreadPool>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<ffi::PRED>>() \
                                    .Arg<ffi::Buffer<ffi::S32>>() \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<ffi::PRED>>() \
                                    .Arg<ffi::Buffer<ffi::S32>>() \
                                    .Arg<ffi::Buffer<ffi::PRED>>() \
                                    .Ret<ffi::Buffer<DT>>());

JAXELL_PRESCORE(JaxellPrescoreF32, ffi::F32)
JAXELL_PRESCORE(JaxellPrescoreF64, ffi::F64)

#define JAXELL_PAIR_IOU(name, DT)                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, PairIouImpl<DT>,            \
                                ffi::Ffi::Bind()                  \
                                    .Ctx<ffi::ThreadPool>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<ffi::PRED>>() \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<ffi::S32>>() \
                                    .Arg<ffi::Buffer<ffi::PRED>>() \
                                    .Ret<ffi::Buffer<DT>>());

#define JAXELL_GREEDY(name, DT)                                   \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, GreedyImpl<DT>,             \
                                ffi::Ffi::Bind()                  \
                                    .Arg<ffi::Buffer<DT>>()       \
                                    .Arg<ffi::Buffer<ffi::S32>>() \
                                    .Arg<ffi::Buffer<ffi::PRED>>() \
                                    .Ret<ffi::Buffer<ffi::S32>>() \
                                    .Ret<ffi::Buffer<DT>>());

JAXELL_PAIR_IOU(JaxellPairIouF32, ffi::F32)
JAXELL_PAIR_IOU(JaxellPairIouF64, ffi::F64)
JAXELL_GREEDY(JaxellGreedyF32, ffi::F32)
JAXELL_GREEDY(JaxellGreedyF64, ffi::F64)
