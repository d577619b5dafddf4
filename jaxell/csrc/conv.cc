// The regressor's 3×3 convolution (stride 1, zero padding 1) on the CPU, float32, NHWC with
// HWIO kernels: the forward product and the kernel gradient, for jaxell.nn.model's
// conv="native" (the input gradient is the forward product of the padded output gradient with
// the flipped, transposed kernel, built in JAX). The caller pads the input.
//
// Forward: y[b, h, w, o] = bias[o] + Σ_{i, j, c} xp[b, h + i, w + j, c] k[i, j, c, o]. For one kernel
// row i the (j, c) pairs are contiguous in both xp (a pixel row) and k, so the sum is over
// i and q = j·C + c ∈ [0, 3C). A block of PW pixels × NV vectors of outputs is accumulated in
// registers (NV·PW ≤ 16–24 vector registers with AVX-512, 8–12 with AVX2), each step one
// broadcast input value per pixel and NV kernel vectors; blocks of output channels are the
// outer loop so that their kernel slice stays in cache. Rows shorter than a block are blocked
// across images (same h, w) instead.
//
// Kernel gradient: dk[i, q, o] = Σ_{b, h, w} xp[b, h + i, w·C + q] g[b, h, w, o], a block of
// QB values of q × NV vectors of o in registers over a chunk of rows that stays in cache, added
// to dk chunk after chunk.
//
// Both spread over XLA's intra-op pool (parallel.h), unless `serial` (one device of several:
// each device's kernels stay on its own thread, the others' cores being busy with theirs). Output channels must be a multiple of the
// vector width (16 with AVX-512, 8 otherwise: conv3x3_lanes()); jaxell.nn.model checks.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <string>
#include <utility>

#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

#if defined(__AVX512F__)
constexpr int VL = 16;
constexpr int kFwdPW2 = 8, kFwdPW1 = 14, kWgtQB2 = 8, kWgtQB1 = 12;
#else
constexpr int VL = 8;
constexpr int kFwdPW2 = 4, kFwdPW1 = 6, kWgtQB2 = 4, kWgtQB1 = 6;
#endif
typedef float vf __attribute__((vector_size(VL * 4)));

inline vf ld(const float* p) {
  vf v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void st(float* p, vf v) { std::memcpy(p, &v, sizeof v); }

struct Dims {
  int64_t B, H, W, C, O;
  int64_t rs() const { return (W + 2) * C; }  // floats per padded input row
  int64_t is() const { return (H + 2) * rs(); }  // floats per padded image
};

// PW pixels (input stride ps, output stride ys) × NV·VL output channels.
template <int PW, int NV>
inline void fwd_block(const float* x, const Dims& d, const float* k, const float* bias, float* y,
                      int64_t ps, int64_t ys) {
  vf acc[PW][NV];
  for (int v = 0; v < NV; ++v) acc[0][v] = ld(bias + v * VL);
  for (int p = 1; p < PW; ++p)
    for (int v = 0; v < NV; ++v) acc[p][v] = acc[0][v];
  const int64_t Q = 3 * d.C, O = d.O, rs = d.rs();
  for (int i = 0; i < 3; ++i) {
    const float* xr = x + i * rs;
    const float* kk = k + i * Q * O;
    for (int64_t q = 0; q < Q; ++q) {
      vf w[NV];
      for (int v = 0; v < NV; ++v) w[v] = ld(kk + q * O + v * VL);
      for (int p = 0; p < PW; ++p) {
        const float s = xr[p * ps + q];
        for (int v = 0; v < NV; ++v) acc[p][v] += s * w[v];
      }
    }
  }
  for (int p = 0; p < PW; ++p)
    for (int v = 0; v < NV; ++v) st(y + p * ys + v * VL, acc[p][v]);
}

template <int NV, int... R>
inline void fwd_tail(int n, const float* x, const Dims& d, const float* k, const float* bias,
                     float* y, int64_t ps, int64_t ys, std::integer_sequence<int, R...>) {
  ((n == R + 1 ? fwd_block<R + 1, NV>(x, d, k, bias, y, ps, ys) : void()), ...);
}

// Output channels [ob, ob + NV·VL) of the "rows" [r0, r1): image rows (b, h) when a row holds
// at least PW pixels, else pixel positions (h, w) blocked across the batch.
template <int NV, int PW>
void fwd_rows(const float* xp, const float* k, const float* bias, float* y, const Dims& d,
              int64_t ob, int64_t r0, int64_t r1) {
  const auto seq = std::make_integer_sequence<int, PW - 1>{};
  const int64_t rs = d.rs(), C = d.C, O = d.O, W = d.W, H = d.H;
  if (W >= PW) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* xrow = xp + ((r / H) * (H + 2) + r % H) * rs;
      float* yrow = y + r * W * O + ob;
      int64_t w = 0;
      for (; w + PW <= W; w += PW)
        fwd_block<PW, NV>(xrow + w * C, d, k + ob, bias + ob, yrow + w * O, C, O);
      if (w < W)
        fwd_tail<NV>(int(W - w), xrow + w * C, d, k + ob, bias + ob, yrow + w * O, C, O, seq);
    }
  } else {
    const int64_t is = d.is(), ys = H * W * O;
    for (int64_t hw = r0; hw < r1; ++hw) {
      const int64_t h = hw / W, w = hw % W;
      int64_t b = 0;
      for (; b + PW <= d.B; b += PW)
        fwd_block<PW, NV>(xp + b * is + h * rs + w * C, d, k + ob, bias + ob,
                          y + b * ys + hw * O + ob, is, ys);
      if (b < d.B)
        fwd_tail<NV>(int(d.B - b), xp + b * is + h * rs + w * C, d, k + ob, bias + ob,
                     y + b * ys + hw * O + ob, is, ys, seq);
    }
  }
}

template <int NV, int PW>
void fwd(ffi::ThreadPool& pool, bool serial, const float* xp, const float* k, const float* bias,
         float* y, const Dims& d) {
  const int64_t rows = d.W >= PW ? d.B * d.H : d.H * d.W;
  const int64_t nob = d.O / (NV * VL);
  // Chunks of rows: enough tasks to balance the pool, each still a few hundred blocks.
  const int64_t per = std::max<int64_t>(1, std::min<int64_t>(rows, (rows * nob + 15) / 16));
  const int64_t chunks = (rows + per - 1) / per;
  auto body = [&](int64_t t0, int64_t t1) {
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t ob = (t / chunks) * NV * VL, c = t % chunks;
      fwd_rows<NV, PW>(xp, k, bias, y, d, ob, c * per, std::min(rows, (c + 1) * per));
    }
  };
  if (serial)
    body(0, nob * chunks);
  else
    jaxell::parallel_for(pool, nob * chunks, 1, body);
}

// dk[q0 .. q0 + QB) × [ob, ob + NV·VL) of kernel row i, over image rows [r0, r1); added to dk
// unless first.
template <int QB, int NV>
inline void wgt_block(const float* xp, const float* g, float* dk, const Dims& d, int64_t r0,
                      int64_t r1, bool first) {
  vf acc[QB][NV];
  const int64_t O = d.O, C = d.C, W = d.W, H = d.H, rs = d.rs();
  for (int a = 0; a < QB; ++a)
    for (int v = 0; v < NV; ++v) acc[a][v] = first ? vf{} : ld(dk + a * O + v * VL);
  for (int64_t r = r0; r < r1; ++r) {
    const float* xr = xp + ((r / H) * (H + 2) + r % H) * rs;
    const float* gr = g + r * W * O;
    for (int64_t w = 0; w < W; ++w) {
      vf gv[NV];
      for (int v = 0; v < NV; ++v) gv[v] = ld(gr + w * O + v * VL);
      for (int a = 0; a < QB; ++a) {
        const float s = xr[w * C + a];
        for (int v = 0; v < NV; ++v) acc[a][v] += s * gv[v];
      }
    }
  }
  for (int a = 0; a < QB; ++a)
    for (int v = 0; v < NV; ++v) st(dk + a * O + v * VL, acc[a][v]);
}

template <int NV, int... R>
inline void wgt_tail(int n, const float* xp, const float* g, float* dk, const Dims& d, int64_t r0,
                     int64_t r1, bool first, std::integer_sequence<int, R...>) {
  ((n == R + 1 ? wgt_block<R + 1, NV>(xp, g, dk, d, r0, r1, first) : void()), ...);
}

template <int NV, int QB>
void wgt(ffi::ThreadPool& pool, bool serial, const float* xp, const float* g, float* dk,
         const Dims& d) {
  const int64_t Q = 3 * d.C, nq = (Q + QB - 1) / QB, nob = d.O / (NV * VL);
  const int64_t tasks = 3 * nob * nq, rows = d.B * d.H, rs = d.rs();
  // Rows per chunk: its input rows and gradient rows fit in ~256 KiB (a core's L2 holds them
  // while every block of this thread's tasks passes over them), unless the whole input and
  // gradient take at most 4 MiB (the wide layers at 4–16 px): then one chunk, each block kept
  // in registers over every row (a short chunk's blocks were loaded and stored every few
  // pixels: 33–39 against 64–69 GFLOP/s for 512 → 512 channels at 4 and 8 px, batch 8).
  const int64_t row_bytes = (3 * rs + d.W * d.O) * int64_t(sizeof(float));
  const int64_t all_bytes = (d.B * d.is() + rows * d.W * d.O) * int64_t(sizeof(float));
  const int64_t per = all_bytes <= (4 << 20)
                          ? rows
                          : std::max<int64_t>(1, std::min<int64_t>(rows, (256 << 10) / row_bytes));
  const int64_t threads = serial ? 1 : std::max<int64_t>(1, pool.num_threads());
  const int64_t grain = std::max<int64_t>(1, (tasks + threads - 1) / threads);
  const auto seq = std::make_integer_sequence<int, QB - 1>{};
  auto body = [&](int64_t t0, int64_t t1) {
    for (int64_t r0 = 0; r0 < rows; r0 += per) {
      const int64_t r1 = std::min(rows, r0 + per);
      for (int64_t t = t0; t < t1; ++t) {
        const int64_t i = t / (nob * nq), ob = ((t / nq) % nob) * NV * VL, q = (t % nq) * QB;
        const float* x = xp + i * rs + q;
        float* out = dk + (i * Q + q) * d.O + ob;
        if (q + QB <= Q)
          wgt_block<QB, NV>(x, g + ob, out, d, r0, r1, r0 == 0);
        else
          wgt_tail<NV>(int(Q - q), x, g + ob, out, d, r0, r1, r0 == 0, seq);
      }
    }
  };
  if (serial)
    body(0, tasks);
  else
    jaxell::parallel_for(pool, tasks, grain, body);
}

ffi::Error Check(const Dims& d, const char* what) {
  if (d.B < 1 || d.H < 1 || d.W < 1 || d.C < 1 || d.O < 1 || d.O % VL)
    return ffi::Error::InvalidArgument(std::string("jaxell ") + what +
                                       ": expects (B, H + 2, W + 2, C) and O a multiple of " +
                                       std::to_string(VL));
  return ffi::Error::Success();
}

ffi::Error ConvFwdImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> xp, ffi::Buffer<ffi::F32> k,
                       ffi::Buffer<ffi::F32> bias, ffi::ResultBuffer<ffi::F32> y,
                       bool serial) {
  auto xs = xp.dimensions(), ks = k.dimensions(), bs = bias.dimensions();
  if (xs.size() != 4 || ks.size() != 4 || ks[0] != 3 || ks[1] != 3 || ks[2] != xs[3] ||
      bs.size() != 1 || bs[0] != ks[3])
    return ffi::Error::InvalidArgument(
        "jaxell conv3x3_fwd: expects xp (B, H+2, W+2, C), k (3, 3, C, O), bias (O,)");
  const Dims d{xs[0], xs[1] - 2, xs[2] - 2, xs[3], ks[3]};
  if (auto e = Check(d, "conv3x3_fwd"); e.failure()) return e;
  if (d.O % (2 * VL) == 0)
    fwd<2, kFwdPW2>(pool, serial, xp.typed_data(), k.typed_data(), bias.typed_data(),
                    y->typed_data(), d);
  else
    fwd<1, kFwdPW1>(pool, serial, xp.typed_data(), k.typed_data(), bias.typed_data(),
                    y->typed_data(), d);
  return ffi::Error::Success();
}

ffi::Error ConvWgtImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> xp, ffi::Buffer<ffi::F32> g,
                       ffi::ResultBuffer<ffi::F32> dk, bool serial) {
  auto xs = xp.dimensions(), gs = g.dimensions();
  if (xs.size() != 4 || gs.size() != 4 || gs[0] != xs[0] || gs[1] != xs[1] - 2 ||
      gs[2] != xs[2] - 2)
    return ffi::Error::InvalidArgument("jaxell conv3x3_wgrad: expects xp (B, H+2, W+2, C), g (B, H, W, O)");
  const Dims d{xs[0], xs[1] - 2, xs[2] - 2, xs[3], gs[3]};
  if (auto e = Check(d, "conv3x3_wgrad"); e.failure()) return e;
  if (d.O % (2 * VL) == 0)
    wgt<2, kWgtQB2>(pool, serial, xp.typed_data(), g.typed_data(), dk->typed_data(), d);
  else
    wgt<1, kWgtQB1>(pool, serial, xp.typed_data(), g.typed_data(), dk->typed_data(), d);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxellConv3x3FwdF32, ConvFwdImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<bool>("serial"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxellConv3x3WgradF32, ConvWgtImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<bool>("serial"));

// The vector width the output channels must be a multiple of (C ABI, for ctypes).
extern "C" int64_t jaxell_conv3x3_lanes() { return VL; }
