// jaxell's P3P solver (jaxell/pose/p3p.py) as a native XLA:CPU kernel, called through XLA's FFI.
//
// The same algorithm, step for step (Lambda Twist's structure, Persson & Nordberg, ECCV 2018):
// the two conics D1, D2 of the λ-plane; a real root γ of det(D1 + γ D2) by Newton's method from
// Cardano's root (one real root) or Lambda Twist's start next to an outer root (three); the
// degenerate member D0 split into two lines through its adjugate; each line meets a second
// conic of the pencil in two rays; each ray scaled and refined by Gauss-Newton into depths;
// the pose in closed form, R = B A^-1, t = λ1 y1 − R x1. Validity is the Python solver's:
// real lines and rays, a non-degenerate triangle, positive depths and z, a small residual,
// finite pose. Invalid slots hold the identity and zero.
//
// Why native: at the batch the RANSAC solves (≤ 1024 minimal sets per frame) XLA:CPU runs the
// Python solver as 262 fused loops, each launched and synchronised across threads; here one
// loop over problems does everything in registers (docs/benchmarks.md, P3P section).
//
// Buffers (row-major, any leading batch shape, flattened to n problems):
//   bearings (n, 3, 3), points (n, 3, 3)  ->  R (n, 4, 3, 3), t (n, 4, 3), valid (n, 4) (PRED)
// Attributes: n_cubic, n_refine (int64), as in jaxell.pose.p3p.

#include <cmath>
#include <cstdint>
#include <limits>

#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <typename T>
struct Vec {
  T v[3];
  T operator[](int i) const { return v[i]; }
};

template <typename T>
inline T dot(const Vec<T>& a, const Vec<T>& b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

template <typename T>
inline Vec<T> cross(const Vec<T>& a, const Vec<T>& b) {
  return {{a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]}};
}

template <typename T>
inline Vec<T> sub(const Vec<T>& a, const Vec<T>& b) {
  return {{a[0] - b[0], a[1] - b[1], a[2] - b[2]}};
}

template <typename T>
inline Vec<T> scale(const Vec<T>& a, T s) {
  return {{a[0] * s, a[1] * s, a[2] * s}};
}

// Symmetric 3x3 matrices as (m00, m01, m02, m11, m12, m22).
template <typename T>
struct Sym {
  T m[6];
};

template <typename T>
inline Vec<T> sym_mul(const Sym<T>& S, const Vec<T>& v) {
  const T* m = S.m;
  return {{m[0] * v[0] + m[1] * v[1] + m[2] * v[2], m[1] * v[0] + m[3] * v[1] + m[4] * v[2],
           m[2] * v[0] + m[4] * v[1] + m[5] * v[2]}};
}

// Adjugate (symmetric) and determinant.
template <typename T>
inline Sym<T> sym_adj(const Sym<T>& S, T* det) {
  const T a = S.m[0], b = S.m[1], c = S.m[2], d = S.m[3], e = S.m[4], f = S.m[5];
  Sym<T> A{{d * f - e * e, c * e - b * f, b * e - c * d, a * f - c * c, b * c - a * e,
            a * d - b * b}};
  *det = a * A.m[0] + b * A.m[1] + c * A.m[2];
  return A;
}

template <typename T>
inline T sym_trace_prod(const Sym<T>& S, const Sym<T>& U) {
  return S.m[0] * U.m[0] + S.m[3] * U.m[3] + S.m[5] * U.m[5] +
         T(2) * (S.m[1] * U.m[1] + S.m[2] * U.m[2] + S.m[4] * U.m[4]);
}

template <typename T>
inline T sgn_pos(T x) {  // 1 for x >= 0, else -1 (jnp.where(x >= 0, 1, -1))
  return x >= T(0) ? T(1) : T(-1);
}

// A real root of c3 γ³ + c2 γ² + c1 γ + c0, polished by Newton (see p3p.py::_cubic_root).
template <typename T>
inline T cubic_root(T c3, T c2, T c1, T c0, int n_iter) {
  const T c3s = c3 != T(0) ? c3 : T(1);
  const T b = c2 / c3s, c = c1 / c3s, d = c0 / c3s;
  auto h = [&](T r) { return ((r + b) * r + c) * r + d; };
  const T p = c - b * b / T(3);
  const T q = (T(2) * b * b / T(27) - c / T(3)) * b + d;
  const T disc = T(0.25) * q * q + p * p * p / T(27);
  T r;
  if (disc > T(0)) {
    const T w = T(-0.5) * q - sgn_pos(q) * std::sqrt(disc);
    const T u = std::cbrt(w);
    r = (u != T(0) ? u - p / (T(3) * u) : T(0)) - b / T(3);
  } else {
    const T v = std::sqrt(std::fmax(T(-3) * p, T(0)));
    const T t1 = (-b - v) / T(3), t2 = (-b + v) / T(3);
    const T k1 = h(t1);
    const bool left = k1 > T(0);
    const T k = left ? k1 : h(t2);
    const T step = std::sqrt(std::fabs(k) / (v > T(0) ? v : T(1)));
    r = left ? t1 - step : t2 + step;
  }
  for (int i = 0; i < n_iter; ++i) {
    const T f = h(r);
    const T df = (T(3) * r + T(2) * b) * r + c;
    if (df != T(0)) r -= f / df;
  }
  return r;
}

// Lines l, m with D ∝ l mᵀ + m lᵀ for a rank-2 symmetric D; *real says whether they are real.
template <typename T>
inline void split_lines(Sym<T> D, Vec<T>* l, Vec<T>* m, bool* real) {
  T s = std::fabs(D.m[0]);
  for (int i = 1; i < 6; ++i) s = std::fmax(s, std::fabs(D.m[i]));
  const T inv = T(1) / (s > T(0) ? s : T(1));
  for (int i = 0; i < 6; ++i) D.m[i] *= inv;
  T unused;
  const Sym<T> B = sym_adj(D, &unused);  // = −p pᵀ
  const T b00 = B.m[0], b01 = B.m[1], b02 = B.m[2], b11 = B.m[3], b12 = B.m[4], b22 = B.m[5];
  const bool use1 = std::fabs(b11) > std::fabs(b00);
  const T best01 = use1 ? b11 : b00;
  const bool use2 = std::fabs(b22) > std::fabs(best01);
  const T bii = use2 ? b22 : best01;
  const Vec<T> col = use2 ? Vec<T>{{b02, b12, b22}}
                          : (use1 ? Vec<T>{{b01, b11, b12}} : Vec<T>{{b00, b01, b02}});
  *real = bii <= T(0);
  Vec<T> p{{T(0), T(0), T(0)}};
  if (bii < T(0)) p = scale(col, T(1) / std::sqrt(-bii));
  const T d00 = D.m[0], d01 = D.m[1], d02 = D.m[2], d11 = D.m[3], d12 = D.m[4], d22 = D.m[5];
  const T C[3][3] = {{d00, d01 - p[2], d02 + p[1]},
                     {d01 + p[2], d11, d12 - p[0]},
                     {d02 - p[1], d12 + p[0], d22}};
  T best = std::fabs(C[0][0]);
  int bi = 0, bj = 0;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) {
      if (i == 0 && j == 0) continue;
      if (std::fabs(C[i][j]) > best) {
        best = std::fabs(C[i][j]);
        bi = i;
        bj = j;
      }
    }
  }
  *l = {{C[bi][0], C[bi][1], C[bi][2]}};
  *m = {{C[0][bj], C[1][bj], C[2][bj]}};
}

// The two rays λ with n · λ = 0 and λᵀ Q λ = 0; returns whether they are real.
template <typename T>
inline bool line_rays(const Vec<T>& n, const Sym<T>& Q, Vec<T>* ray1, Vec<T>* ray2) {
  const T a0 = std::fabs(n[0]), a1 = std::fabs(n[1]), a2 = std::fabs(n[2]);
  const bool e0 = (a0 <= a1) && (a0 <= a2);
  const bool e1 = !e0 && (a1 <= a2);
  const Vec<T> e = e0 ? Vec<T>{{T(1), T(0), T(0)}}
                      : (e1 ? Vec<T>{{T(0), T(1), T(0)}} : Vec<T>{{T(0), T(0), T(1)}});
  const Vec<T> p = cross(n, e);
  const Vec<T> q = cross(n, p);
  const Vec<T> Qp = sym_mul(Q, p), Qq = sym_mul(Q, q);
  const T A = dot(p, Qp), B = dot(p, Qq), C = dot(q, Qq);
  const T disc = B * B - A * C;
  const bool ok = disc >= T(0);
  const T r1 = -B - sgn_pos(B) * std::sqrt(ok ? disc : T(0));
  for (int i = 0; i < 3; ++i) {
    ray1->v[i] = r1 * p[i] + A * q[i];
    ray2->v[i] = C * p[i] + r1 * q[i];
  }
  return ok;
}

template <typename T>
void solve_one(const T* yin, const T* xin, T* R_out, T* t_out, bool* ok_out, int n_cubic,
               int n_refine) {
  const T eps = std::numeric_limits<T>::epsilon();
  const T tiny = std::numeric_limits<T>::min();
  Vec<T> y[3], x[3];
  for (int i = 0; i < 3; ++i) {
    Vec<T> v{{yin[3 * i], yin[3 * i + 1], yin[3 * i + 2]}};
    y[i] = scale(v, T(1) / std::sqrt(std::fmax(dot(v, v), tiny)));
    x[i] = {{xin[3 * i], xin[3 * i + 1], xin[3 * i + 2]}};
  }
  const T b12 = dot(y[0], y[1]), b13 = dot(y[0], y[2]), b23 = dot(y[1], y[2]);
  const Vec<T> d12 = sub(x[1], x[0]), d13 = sub(x[2], x[0]), d23 = sub(x[2], x[1]);
  const T a12 = dot(d12, d12), a13 = dot(d13, d13), a23 = dot(d23, d23);

  // Stage 1: candidate rays.
  const Sym<T> M12{{T(1), -b12, T(0), T(1), T(0), T(0)}};
  const Sym<T> M13{{T(1), T(0), -b13, T(0), T(0), T(1)}};
  const Sym<T> M23{{T(0), T(0), T(0), T(1), -b23, T(1)}};
  Sym<T> D1, D2;
  for (int i = 0; i < 6; ++i) {
    D1.m[i] = a23 * M12.m[i] - a12 * M23.m[i];
    D2.m[i] = a23 * M13.m[i] - a13 * M23.m[i];
  }
  T det1, det2;
  const Sym<T> adj1 = sym_adj(D1, &det1);
  const Sym<T> adj2 = sym_adj(D2, &det2);
  const T gamma =
      cubic_root(det2, sym_trace_prod(D1, adj2), sym_trace_prod(adj1, D2), det1, n_cubic);
  Sym<T> D0;
  for (int i = 0; i < 6; ++i) D0.m[i] = D1.m[i] + gamma * D2.m[i];
  const Sym<T>& Q = std::fabs(gamma) > T(1) ? D1 : D2;
  Vec<T> lines[2];
  bool real;
  split_lines(D0, &lines[0], &lines[1], &real);
  Vec<T> rays[4];
  bool ok_ray[4];
  for (int k = 0; k < 2; ++k) {
    const bool ok_line = line_rays(lines[k], Q, &rays[2 * k], &rays[2 * k + 1]);
    ok_ray[2 * k] = ok_ray[2 * k + 1] = ok_line && real;
  }

  // Shared by stages 2 and 3.
  const T size2 = a12 + a13 + a23;
  const Vec<T> nx = cross(d12, d13);
  const bool shape_ok = dot(nx, nx) > (T(1e3) * eps) * size2 * size2;
  const bool z_ok = (y[0][2] > T(0)) && (y[1][2] > T(0)) && (y[2][2] > T(0));
  const Sym<T> Ms{{T(2), -b12, -b13, T(2), -b23, T(2)}};
  // A⁻¹ rows for A = [d12, d13, d12 × d13] (columns).
  const Vec<T> r1 = cross(d13, nx), r2 = cross(nx, d12), r3 = cross(d12, d13);
  const T detA = dot(d12, r1);
  const T invA = T(1) / (detA != T(0) ? detA : T(1));
  const Vec<T> Ai[3] = {scale(r1, invA), scale(r2, invA), scale(r3, invA)};

  for (int s = 0; s < 4; ++s) {
    T* Ro = R_out + 9 * s;
    T* to = t_out + 3 * s;
    if (!(ok_ray[s] && shape_ok && z_ok)) {  // invalid whatever the depths: skip them
      for (int i = 0; i < 9; ++i) Ro[i] = (i % 4 == 0) ? T(1) : T(0);
      to[0] = to[1] = to[2] = T(0);
      ok_out[s] = false;
      continue;
    }
    // Stage 2: depths.
    const Vec<T>& ray = rays[s];
    const T k2 = size2 / std::fmax(dot(ray, sym_mul(Ms, ray)), tiny);
    const T sg = sgn_pos(ray[0] + ray[1] + ray[2]);
    T l1 = ray[0] * (std::sqrt(k2) * sg), l2 = ray[1] * (std::sqrt(k2) * sg),
      l3 = ray[2] * (std::sqrt(k2) * sg);
    auto residual = [&](T* r) {
      r[0] = l1 * l1 + l2 * l2 - T(2) * b12 * l1 * l2 - a12;
      r[1] = l1 * l1 + l3 * l3 - T(2) * b13 * l1 * l3 - a13;
      r[2] = l2 * l2 + l3 * l3 - T(2) * b23 * l2 * l3 - a23;
    };
    for (int it = 0; it < n_refine; ++it) {
      const Vec<T> J0{{T(2) * (l1 - b12 * l2), T(2) * (l2 - b12 * l1), T(0)}};
      const Vec<T> J1{{T(2) * (l1 - b13 * l3), T(0), T(2) * (l3 - b13 * l1)}};
      const Vec<T> J2{{T(0), T(2) * (l2 - b23 * l3), T(2) * (l3 - b23 * l2)}};
      T r[3];
      residual(r);
      const Vec<T> c0 = cross(J1, J2), c1 = cross(J2, J0), c2 = cross(J0, J1);
      const T det = dot(J0, c0);
      const T inv = T(1) / (det != T(0) ? det : T(1));
      l1 -= (c0[0] * r[0] + c1[0] * r[1] + c2[0] * r[2]) * inv;
      l2 -= (c0[1] * r[0] + c1[1] * r[1] + c2[1] * r[2]) * inv;
      l3 -= (c0[2] * r[0] + c1[2] * r[1] + c2[2] * r[2]) * inv;
    }
    T r[3];
    residual(r);
    const T res = std::fabs(r[0]) + std::fabs(r[1]) + std::fabs(r[2]);
    bool ok = ok_ray[s] && shape_ok && z_ok && (l1 > T(0)) && (l2 > T(0)) && (l3 > T(0)) &&
              (res <= std::sqrt(eps) * size2);

    // Stage 3: pose.
    const Vec<T> c1v = scale(y[0], l1), c2v = scale(y[1], l2), c3v = scale(y[2], l3);
    const Vec<T> e12 = sub(c2v, c1v), e13 = sub(c3v, c1v);
    const Vec<T> Bc[3] = {e12, e13, cross(e12, e13)};
    T Rm[3][3], tv[3];
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) {
        Rm[i][j] = Bc[0][i] * Ai[0][j] + Bc[1][i] * Ai[1][j] + Bc[2][i] * Ai[2][j];
      }
    }
    for (int i = 0; i < 3; ++i) {
      tv[i] = c1v[i] - (Rm[i][0] * x[0][0] + Rm[i][1] * x[0][1] + Rm[i][2] * x[0][2]);
    }
    ok = ok && std::isfinite(Rm[0][0] + Rm[1][1] + Rm[2][2] + tv[0] + tv[1] + tv[2]);
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) Ro[3 * i + j] = ok ? Rm[i][j] : (i == j ? T(1) : T(0));
      to[i] = ok ? tv[i] : T(0);
    }
    ok_out[s] = ok;
  }
}

template <ffi::DataType DT>
ffi::Error P3PImpl(ffi::ThreadPool pool, ffi::Buffer<DT> bearings, ffi::Buffer<DT> points, ffi::ResultBuffer<DT> R,
                   ffi::ResultBuffer<DT> t, ffi::ResultBuffer<ffi::PRED> valid,
                   int64_t n_cubic, int64_t n_refine) {
  using T = ffi::NativeType<DT>;
  const size_t n = bearings.element_count() / 9;
  if (points.element_count() != 9 * n || R->element_count() != 36 * n ||
      t->element_count() != 12 * n || valid->element_count() != 4 * n) {
    return ffi::Error::InvalidArgument("jaxell p3p: inconsistent buffer sizes");
  }
  const T* y = bearings.typed_data();
  const T* x = points.typed_data();
  T* Ro = R->typed_data();
  T* to = t->typed_data();
  bool* vo = valid->typed_data();
  const int nc = static_cast<int>(n_cubic), nr = static_cast<int>(n_refine);
  jaxell::parallel_for(pool, static_cast<int64_t>(n), 256, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i)
      solve_one<T>(y + 9 * i, x + 9 * i, Ro + 36 * i, to + 12 * i, vo + 4 * i, nc, nr);
  });
  return ffi::Error::Success();
}

}  // namespace

#define JAXELL_P3P_HANDLER(name, DT)                          \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, P3PImpl<DT>,            \
                                ffi::Ffi::Bind()              \
                                    .Ctx<ffi::ThreadPool>()   \
                                    .Arg<ffi::Buffer<DT>>()   \
                                    .Arg<ffi::Buffer<DT>>()   \
                                    .Ret<ffi::Buffer<DT>>()   \
                                    .Ret<ffi::Buffer<DT>>()   \
                                    .Ret<ffi::Buffer<ffi::PRED>>() \
                                    .Attr<int64_t>("n_cubic") \
                                    .Attr<int64_t>("n_refine"));

JAXELL_P3P_HANDLER(JaxellP3PF32, ffi::F32)
JAXELL_P3P_HANDLER(JaxellP3PF64, ffi::F64)
