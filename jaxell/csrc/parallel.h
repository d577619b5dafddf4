// parallel_for over XLA:CPU's intra-op thread pool (the FFI's ThreadPool context), for the
// native kernels of jaxell/csrc.
//
// The range [0, n) is cut into chunks of `grain`; the calling thread and up to
// num_threads − 1 pool tasks claim chunks from a shared atomic counter, and the caller returns
// once every chunk is done. The caller never waits for a task to start: if the pool is busy
// (another program's kernel, two host devices sharing it) the caller processes every chunk
// itself and tasks that start late find nothing left to claim. They hold the counter through
// a shared_ptr and touch nothing else before claiming, so a task that starts after the
// caller returned is harmless.

#ifndef JAXELL_POSE_CSRC_PARALLEL_H_
#define JAXELL_POSE_CSRC_PARALLEL_H_

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>

#include "xla/ffi/api/ffi.h"

namespace jaxell {

template <typename F>
void parallel_for(xla::ffi::ThreadPool& pool, int64_t n, int64_t grain, const F& body) {
  const int64_t chunks = (n + grain - 1) / grain;
  const int64_t workers = std::min<int64_t>(std::max<int64_t>(pool.num_threads(), 1), chunks);
  if (workers <= 1) {
    if (n > 0) body(0, n);
    return;
  }
  struct State {
    std::atomic<int64_t> next{0};
    std::atomic<int64_t> done{0};
  };
  auto state = std::make_shared<State>();
  const F* fn = &body;
  auto work = [state, fn, n, grain, chunks]() {
    for (int64_t c = state->next.fetch_add(1); c < chunks; c = state->next.fetch_add(1)) {
      (*fn)(c * grain, std::min(n, (c + 1) * grain));
      state->done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t w = 1; w < workers; ++w) pool.Schedule(decltype(work)(work));
  work();
  while (state->done.load(std::memory_order_acquire) < chunks) std::this_thread::yield();
}

}  // namespace jaxell

#endif  // JAXELL_POSE_CSRC_PARALLEL_H_
