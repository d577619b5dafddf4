// The P3P minimal sets of a frame, enumerated on the host (ransac.py::_set_index and ::_decode):
// plain C functions called through ctypes (they run before the jitted program, on NumPy
// arrays). The Python functions stay the reference; these give the same sets in the same order.
//
// A set is a detection triplet (i < j < k, lexicographic, only detections with candidates) and
// one candidate per detection, in product order (the first detection's choice slowest); set
// indices number them 0 … total − 1 in that order. Sets that repeat an object are dropped.

#include <algorithm>
#include <cstdint>
#include <vector>

namespace {

// Calls f(i, j, k, start, count) for every triplet with count = n[i] n[j] n[k] > 0.
template <typename F>
inline void for_triplets(const int64_t* n, int64_t D, F&& f) {
  int64_t start = 0;
  for (int64_t i = 0; i < D; ++i) {
    if (n[i] <= 0) continue;
    for (int64_t j = i + 1; j < D; ++j) {
      if (n[j] <= 0) continue;
      for (int64_t k = j + 1; k < D; ++k) {
        if (n[k] <= 0) continue;
        const int64_t count = n[i] * n[j] * n[k];
        if (!f(i, j, k, start, count)) return;
        start += count;
      }
    }
  }
}

inline bool emit(int64_t i, int64_t j, int64_t k, int64_t local, const int64_t* n,
                 const int32_t* cand, int64_t M, int32_t* dets, int32_t* choices, int32_t* objs,
                 int64_t* out) {
  const int64_t nb = n[j], nc = n[k];
  const int64_t a = local / (nb * nc), b = (local / nc) % nb, c = local % nc;
  const int32_t o0 = cand[i * M + a], o1 = cand[j * M + b], o2 = cand[k * M + c];
  if (o0 == o1 || o0 == o2 || o1 == o2) return false;
  const int64_t r = 3 * (*out)++;
  dets[r] = static_cast<int32_t>(i);
  dets[r + 1] = static_cast<int32_t>(j);
  dets[r + 2] = static_cast<int32_t>(k);
  choices[r] = static_cast<int32_t>(a);
  choices[r + 1] = static_cast<int32_t>(b);
  choices[r + 2] = static_cast<int32_t>(c);
  objs[r] = o0;
  objs[r + 1] = o1;
  objs[r + 2] = o2;
  return true;
}

}  // namespace

extern "C" {

// Number of set indices (repeats of an object included) for candidate counts n (D,).
int64_t jaxell_sets_total(const int64_t* n, int64_t D) {
  int64_t total = 0;
  for_triplets(n, D, [&](int64_t, int64_t, int64_t, int64_t, int64_t count) {
    total += count;
    return true;
  });
  return total;
}

// The sets of indices idx (n_idx, in any order) — every index, ascending, when idx is null —
// with three distinct objects, written in that order to out as three (rows, 3) int32 blocks:
// detections, choices, objects. rows: the room in each block; with idx null and more than
// rows indices, nothing is decoded. Returns the number of rows written, −1 if an index is out
// of range, and the number of set indices in *total.
int64_t jaxell_sets_decode(const int64_t* n, int64_t D, const int32_t* cand, int64_t M,
                           const int64_t* idx, int64_t n_idx, int64_t rows, int32_t* out,
                           int64_t* total) {
  int32_t* dets = out;
  int32_t* choices = out + 3 * rows;
  int32_t* objs = out + 6 * rows;
  int64_t count_out = 0;
  *total = jaxell_sets_total(n, D);
  if (idx == nullptr) {
    if (*total > rows) return 0;
    for_triplets(n, D, [&](int64_t i, int64_t j, int64_t k, int64_t, int64_t count) {
      for (int64_t local = 0; local < count; ++local)
        emit(i, j, k, local, n, cand, M, dets, choices, objs, &count_out);
      return true;
    });
    return count_out;
  }
  std::vector<int64_t> tri, start;  // (i, j, k) triples and where each one's sets start
  for_triplets(n, D, [&](int64_t i, int64_t j, int64_t k, int64_t s, int64_t) {
    tri.insert(tri.end(), {i, j, k});
    start.push_back(s);
    return true;
  });
  for (int64_t q = 0; q < n_idx && count_out < rows; ++q) {
    const int64_t x = idx[q];
    if (x < 0 || x >= *total) return -1;
    // The last triplet starting at or before x (np.searchsorted(start, x, "right") − 1).
    const int64_t w = std::upper_bound(start.begin(), start.end(), x) - start.begin() - 1;
    emit(tri[3 * w], tri[3 * w + 1], tri[3 * w + 2], x - start[w], n, cand, M, dets, choices,
         objs, &count_out);
  }
  return count_out;
}

}  // extern "C"
