// Multi-resolution hash-grid encoding V_Theta on the CPU: forward and backward (OpenMP).
//
// Compiled on first use by udon_mesh/map/hashgrid.py (torch.utils.cpp_extension.load); that module documents
// the conventions, which this file follows exactly:
//   - x [N, 3] float32 world points, box [2, 3] float32 = (lo, extent): xn = clamp((x - lo) / extent, 0, 1)
//     (float32, sub then div, as HashGrid.normalize); in level l the position is p = xn * res_l, the cell corner
//     c = min(floor(p), res_l - 1), the fraction f = p - c (so corners lie in [0, res_l]).
//   - corner k of a cell (k = 0..7): bit 0 -> x + 1, bit 1 -> y + 1, bit 2 -> z + 1;
//     weight w_k = (w_z * w_y) * w_x with w_d = f_d for the +1 corner and 1 - f_d otherwise.
//   - level table row: dense levels (stride s = res + 1) row = x + y * s + z * s^2; hashed levels (stride 0)
//     row = (x * 1 ^ y * 2654435761 ^ z * 805459861) & hash_mask in uint32 arithmetic (Instant-NGP);
//     plus the level's offset into the concatenated table [P, F].
//   - levels [L, 3] int64 = (res, offset, stride) per level.
//
// Points go in batches of kBatch: `normalise` writes the normalised coordinates structure-of-arrays (once per
// point for all levels) and `locate` computes the corners of a batch from them, both in loops the compiler
// vectorises (built for AVX-512, AVX2 and baseline x86-64, picked at load time by target_clones, so one build
// runs on any x86-64 CPU); `gather` / `scatter` then run per point (vectorised gathers are emulated and slower;
// for F = 2 one SSE2 pair per corner), the forward prefetching the next batch's corners. No FMA contraction (-ffp-contract=off): positions
// and weights round exactly as in the PyTorch path.
//
// Forward splits points over threads. Backward first drops the points that add nothing (an all-zero gradient
// row, e.g. samples behind the surface), then splits levels over threads: levels own disjoint table rows, so
// there are no races, atomics or per-thread buffers, and every row is summed in point order -> the gradient is
// bit-identical for any number of threads. Each call is one OpenMP parallel region (normalisation and the
// zeroing of the gradient happen inside it): on a busy machine every extra region costs a thread wake-up.

#include <torch/extension.h>

#include <omp.h>

#include <emmintrin.h>

#include <algorithm>
#include <cstdint>
#include <vector>

#if defined(__x86_64__) && defined(__has_attribute)
#if __has_attribute(target_clones)
#define UDON_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#endif
#endif
#ifndef UDON_CLONES
#define UDON_CLONES
#endif
#if defined(__GNUC__) && !defined(__clang__)
#define UDON_SCALAR __attribute__((optimize("no-tree-loop-vectorize")))
#else
#define UDON_SCALAR
#endif

namespace {

constexpr uint32_t kPrimeY = 2654435761u;  // Instant-NGP spatial hash primes (x uses 1)
constexpr uint32_t kPrimeZ = 805459861u;
constexpr int kBatch = 64;           // points per SIMD batch
constexpr int64_t kMaxChunk = 8192;  // points per forward work item (levels loop inside: tables stay in cache)
constexpr int64_t kBlock = 4096;     // points per work item of the backward's search for non-zero gradient rows

struct Level {
  int32_t res;     // grid resolution of the level (cells per axis)
  int32_t offset;  // first row of the level in the concatenated table
  int32_t stride;  // res + 1 for a dense level, 0 for a hashed level
  int32_t end;     // one past the last row of the level
};

struct Box {
  float lo[3];      // world coordinates of the box corner
  float extent[3];  // side lengths
};

// The 8 corners of the cells of one batch of points in one level: element offsets row * F and weights.
struct Cells {
  int32_t elem[8][kBatch];
  float w[8][kBatch];
};

// Normalised coordinates of points x[0..m) as structure of arrays: xs[d * stride + i] = clamp((x - lo) / extent,
// 0, 1) (float32, sub then div, as HashGrid.normalize; NaN stays NaN like torch.clamp). Vectorised by the compiler.
UDON_CLONES void normalise(const float* __restrict x, int64_t m, const Box& box, float* __restrict xs,
                           int64_t stride) {
  for (int d = 0; d < 3; ++d) {
    const float lo = box.lo[d], extent = box.extent[d];
    float* __restrict out = xs + d * stride;
    for (int64_t i = 0; i < m; ++i) {
      float xn = (x[3 * i + d] - lo) / extent;
      xn = xn < 0.0f ? 0.0f : xn;
      out[i] = xn > 1.0f ? 1.0f : xn;
    }
  }
}

// Fills cells for m <= kBatch points in one level from their normalised coordinates (xs[d * stride + i]).
// NaN coordinates read the level's first corner cell with NaN weights. Every loop runs over the points of the
// batch (structure of arrays), so the compiler vectorises them.
UDON_CLONES void locate(const float* __restrict xs, int64_t stride, int m, const Level lv, uint32_t hash_mask,
                        int n_feat, Cells& cells) {
  const float res = static_cast<float>(lv.res);
  const float top = static_cast<float>(lv.res - 1);
  int32_t c[3][kBatch];
  float wlo[3][kBatch], whi[3][kBatch];
  for (int d = 0; d < 3; ++d)
    for (int i = 0; i < m; ++i) {
      const float p = xs[d * stride + i] * res;
      float q = p > 0.0f ? p : 0.0f;  // p >= 0 for clamped input; this also maps NaN to 0
      q = q < top ? q : top;
      const int32_t ci = static_cast<int32_t>(q);  // = min(floor(p), res - 1) since q >= 0
      const float f = p - static_cast<float>(ci);
      c[d][i] = ci;
      wlo[d][i] = 1.0f - f;
      whi[d][i] = f;
    }
  for (int k = 0; k < 8; ++k) {
    const float* __restrict wz = (k & 4) ? whi[2] : wlo[2];
    const float* __restrict wy = (k & 2) ? whi[1] : wlo[1];
    const float* __restrict wx = (k & 1) ? whi[0] : wlo[0];
    for (int i = 0; i < m; ++i) cells.w[k][i] = (wz[i] * wy[i]) * wx[i];
  }
  if (lv.stride > 0) {
    const int32_t s = lv.stride;
    for (int k = 0; k < 8; ++k) {
      const int32_t corner = lv.offset + (k & 1) + ((k >> 1) & 1) * s + (k >> 2) * s * s;
      for (int i = 0; i < m; ++i) cells.elem[k][i] = (corner + c[0][i] + c[1][i] * s + c[2][i] * s * s) * n_feat;
    }
  } else {
    for (int k = 0; k < 8; ++k)
      for (int i = 0; i < m; ++i) {
        const uint32_t hx = static_cast<uint32_t>(c[0][i]) + (k & 1);
        const uint32_t hy = (static_cast<uint32_t>(c[1][i]) + ((k >> 1) & 1)) * kPrimeY;
        const uint32_t hz = (static_cast<uint32_t>(c[2][i]) + (k >> 2)) * kPrimeZ;
        cells.elem[k][i] = (lv.offset + static_cast<int32_t>((hx ^ hy ^ hz) & hash_mask)) * n_feat;
      }
  }
}

// out[i, l*F + f] = sum_k w_k * table[corner k] for the m points of a batch (row_len = L * F).
// kF > 0: F fixed at compile time. Scalar on purpose: vectorised gathers are slower here (emulated).
template <int kF>
UDON_SCALAR void gather(const Cells& cells, int m, const float* __restrict table, int n_feat_rt,
                        float* __restrict out, int64_t row_len) {
  const int n_feat = kF > 0 ? kF : n_feat_rt;
  for (int i = 0; i < m; ++i) {
    float* __restrict o = out + i * row_len;
    for (int f = 0; f < n_feat; ++f) o[f] = 0.0f;
    for (int k = 0; k < 8; ++k) {
      const float* t = table + cells.elem[k][i];
      const float w = cells.w[k][i];
      for (int f = 0; f < n_feat; ++f) o[f] += w * t[f];
    }
  }
}

// F = 2: both features of a corner in one 64-bit load, multiplied and summed as a pair (SSE2, which every x86-64
// CPU has); the same operations in the same order as the scalar loop, so the same bits (so for scatter<2>).
#if defined(__SSE2__)
template <>
UDON_SCALAR void gather<2>(const Cells& cells, int m, const float* __restrict table, int, float* __restrict out,
                           int64_t row_len) {
  for (int i = 0; i < m; ++i) {
    __m128 acc = _mm_setzero_ps();
    for (int k = 0; k < 8; ++k) {
      const __m128 t = _mm_castpd_ps(_mm_load_sd(reinterpret_cast<const double*>(table + cells.elem[k][i])));
      acc = _mm_add_ps(acc, _mm_mul_ps(_mm_set1_ps(cells.w[k][i]), t));
    }
    _mm_store_sd(reinterpret_cast<double*>(out + i * row_len), _mm_castps_pd(acc));
  }
}
#endif

// grad_table[corner k] += w_k * grad_out[idx[i], l*F + f] for the m points of a batch, in point order
// (grad_out already points at level l's columns).
template <int kF>
UDON_SCALAR void scatter(const Cells& cells, int m, const int32_t* __restrict idx, const float* __restrict grad_out,
                         int n_feat_rt, int64_t row_len, float* __restrict grad_table) {
  const int n_feat = kF > 0 ? kF : n_feat_rt;
  for (int i = 0; i < m; ++i) {
    const float* g = grad_out + idx[i] * row_len;
    for (int k = 0; k < 8; ++k) {
      float* t = grad_table + cells.elem[k][i];
      const float w = cells.w[k][i];
      for (int f = 0; f < n_feat; ++f) t[f] += w * g[f];
    }
  }
}

#if defined(__SSE2__)
template <>
UDON_SCALAR void scatter<2>(const Cells& cells, int m, const int32_t* __restrict idx, const float* __restrict grad_out,
                            int, int64_t row_len, float* __restrict grad_table) {
  for (int i = 0; i < m; ++i) {
    const __m128 g = _mm_castpd_ps(_mm_load_sd(reinterpret_cast<const double*>(grad_out + idx[i] * row_len)));
    for (int k = 0; k < 8; ++k) {
      double* t = reinterpret_cast<double*>(grad_table + cells.elem[k][i]);
      const __m128 v = _mm_add_ps(_mm_castpd_ps(_mm_load_sd(t)), _mm_mul_ps(_mm_set1_ps(cells.w[k][i]), g));
      _mm_store_sd(t, _mm_castps_pd(v));
    }
  }
}
#endif

// Asks the cache for the corner rows of a batch (measured: forward 10 % faster; the backward is not faster). Even
// corners only: corner x + 1 mostly shares the cache line of corner x (hash prime 1 on x), and 4 prefetches per
// point cost less than the misses they leave (measured: forward 6 % faster than with all 8).
void prefetch(const Cells& cells, int m, const float* table) {
  for (int k = 0; k < 8; k += 2)
    for (int i = 0; i < m; ++i) __builtin_prefetch(table + cells.elem[k][i]);
}

// Forward over all points and levels: points split over threads in chunks, levels inside a chunk.
template <int kF>
void forward_all(const float* x, int64_t n, const Box& box, const std::vector<Level>& levels, uint32_t hash_mask,
                 const float* table, int n_feat, float* out, int threads) {
  const int64_t n_levels = static_cast<int64_t>(levels.size()), row_len = n_levels * n_feat;
  // at least two work items per thread (load balance), whole batches, at most kMaxChunk points
  const int64_t chunk = std::min(kMaxChunk, ((n + 2 * threads - 1) / (2 * threads) + kBatch - 1) / kBatch * kBatch);
  const int64_t n_chunks = (n + chunk - 1) / chunk;
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
  for (int64_t c = 0; c < n_chunks; ++c) {
    Cells cells[2];
    const int64_t begin = c * chunk, len = std::min(n, begin + chunk) - begin;
    std::vector<float> xs(3 * len);  // normalised once for all levels, [3][len]
    normalise(x + 3 * begin, len, box, xs.data(), len);
    for (int64_t l = 0; l < n_levels; ++l) {
      locate(xs.data(), len, static_cast<int>(std::min<int64_t>(kBatch, len)), levels[l], hash_mask, n_feat, cells[0]);
      for (int64_t i = 0, t = 0; i < len; i += kBatch, t ^= 1) {
        if (i + kBatch < len) {  // the next batch's corners load while this batch is summed
          const int next = static_cast<int>(std::min<int64_t>(kBatch, len - i - kBatch));
          locate(xs.data() + i + kBatch, len, next, levels[l], hash_mask, n_feat, cells[t ^ 1]);
          prefetch(cells[t ^ 1], next, table);
        }
        const int m = static_cast<int>(std::min<int64_t>(kBatch, len - i));
        gather<kF>(cells[t], m, table, n_feat, out + (begin + i) * row_len + l * n_feat, row_len);
      }
    }
  }
}

// The points of block b (kBlock points from b * kBlock) that add to the gradient, into idx; their count. A point
// adds nothing when its gradient row is all zero, unless a coordinate is NaN (NaN weights * 0 = NaN, as in torch).
// The row test ORs the bits below the sign of every value (non-zero for any value but +-0, NaN included), a loop
// the compiler vectorises.
UDON_CLONES int64_t active_points(const float* x, const float* grad_out, int64_t n, int64_t row_len, int64_t b,
                                  int32_t* idx) {
  typedef uint32_t __attribute__((may_alias)) Bits;  // a float's bits, read in place
  int64_t count = 0;
  for (int64_t i = b * kBlock; i < std::min(n, (b + 1) * kBlock); ++i) {
    const Bits* g = reinterpret_cast<const Bits*>(grad_out + i * row_len);
    uint32_t bits = 0;
    for (int64_t f = 0; f < row_len; ++f) bits |= g[f] << 1;
    const bool nan = x[3 * i] != x[3 * i] || x[3 * i + 1] != x[3 * i + 1] || x[3 * i + 2] != x[3 * i + 2];
    if (bits != 0 || nan) idx[count++] = static_cast<int32_t>(i);
  }
  return count;
}

// Backward: levels split over threads (disjoint table rows), points in order inside a level. Points that add
// nothing (an all-zero gradient row: samples behind the surface) are dropped first, so the sums are unchanged.
template <int kF>
void backward_all(const float* x, int64_t n, const Box& box, const std::vector<Level>& levels, uint32_t hash_mask,
                  const float* grad_out, int n_feat, float* grad_table, int threads) {
  const int64_t n_levels = static_cast<int64_t>(levels.size()), row_len = n_levels * n_feat;
  const int64_t n_blocks = (n + kBlock - 1) / kBlock;
  std::vector<int64_t> start(n_blocks + 1, 0);  // block b's active points go to [start[b], start[b + 1])
  std::vector<int32_t> scratch(n), active(n);  // per-block, then compacted indices of the active points
  std::vector<float> xs(3 * n);  // normalised coordinates of the active points, [3][n]
#pragma omp parallel num_threads(threads)
  {
#pragma omp for schedule(static)
    for (int64_t b = 0; b < n_blocks; ++b)
      start[b + 1] = active_points(x, grad_out, n, row_len, b, scratch.data() + b * kBlock);
#pragma omp single
    for (int64_t b = 0; b < n_blocks; ++b) start[b + 1] += start[b];
#pragma omp for schedule(static)
    for (int64_t b = 0; b < n_blocks; ++b) {
      const int64_t m = start[b + 1] - start[b];
      int32_t* dst = active.data() + start[b];
      std::copy(scratch.data() + b * kBlock, scratch.data() + b * kBlock + m, dst);
      std::vector<float> picked(3 * m);  // [m, 3] world points of the block's active points
      for (int64_t j = 0; j < m; ++j) std::copy(x + 3 * int64_t{dst[j]}, x + 3 * int64_t{dst[j]} + 3, &picked[3 * j]);
      normalise(picked.data(), m, box, xs.data() + start[b], n);
    }
    const int64_t n_active = start[n_blocks];
#pragma omp for schedule(dynamic, 1)
    for (int64_t l = 0; l < n_levels; ++l) {
      const Level lv = levels[l];
      std::fill(grad_table + int64_t{lv.offset} * n_feat, grad_table + int64_t{lv.end} * n_feat, 0.0f);
      Cells cells;
      for (int64_t j = 0; j < n_active; j += kBatch) {
        const int m = static_cast<int>(std::min<int64_t>(kBatch, n_active - j));
        locate(xs.data() + j, n, m, lv, hash_mask, n_feat, cells);
        scatter<kF>(cells, m, active.data() + j, grad_out + l * n_feat, n_feat, row_len, grad_table);
      }
    }
  }
}

// F = 1, 2, 4 get their own unrolled code.
#define UDON_BY_FEATURES(FN, ...)       \
  switch (n_feat) {                     \
    case 1: FN<1>(__VA_ARGS__); break;  \
    case 2: FN<2>(__VA_ARGS__); break;  \
    case 4: FN<4>(__VA_ARGS__); break;  \
    default: FN<0>(__VA_ARGS__); break; \
  }

void check_f32(const torch::Tensor& t, const char* what) {
  TORCH_CHECK(t.device().is_cpu() && t.dtype() == torch::kFloat32 && t.dim() == 2 && t.is_contiguous(), what,
              " must be a contiguous 2-D float32 CPU tensor");
}

Box read_box(const torch::Tensor& box) {
  check_f32(box, "box");
  TORCH_CHECK(box.size(0) == 2 && box.size(1) == 3, "box must be [2, 3] (lo, extent)");
  const float* p = box.data_ptr<float>();
  return Box{{p[0], p[1], p[2]}, {p[3], p[4], p[5]}};
}

// levels [L, 3] int64 (res, offset, stride), offsets increasing from 0, the last level ending at n_rows.
std::vector<Level> read_levels(const torch::Tensor& levels, int64_t n_rows, int64_t n_feat) {
  TORCH_CHECK(levels.device().is_cpu() && levels.dtype() == torch::kInt64 && levels.dim() == 2 &&
                  levels.size(1) == 3 && levels.size(0) > 0,
              "levels must be an int64 CPU tensor [L, 3] (res, offset, stride)");
  TORCH_CHECK(n_rows * n_feat < (int64_t{1} << 31), "table too large for 32-bit offsets");
  const auto lv = levels.contiguous();
  const int64_t* p = lv.data_ptr<int64_t>();
  const int64_t n_levels = lv.size(0);
  std::vector<Level> out(n_levels);
  for (int64_t l = 0; l < n_levels; ++l) {
    const int64_t end = l + 1 < n_levels ? p[3 * (l + 1) + 1] : n_rows;
    TORCH_CHECK(p[3 * l] >= 1 && (l > 0 || p[1] == 0) && p[3 * l + 1] <= end && end <= n_rows,
                "levels: resolutions must be >= 1 and offsets increase from 0 to the table size");
    out[l] = Level{static_cast<int32_t>(p[3 * l]), static_cast<int32_t>(p[3 * l + 1]),
                   static_cast<int32_t>(p[3 * l + 2]), static_cast<int32_t>(end)};
  }
  return out;
}

// x [N, 3] float32 world points, box [2, 3], table [P, F] float32 -> features [N, L * F] (level-major).
torch::Tensor encode_forward(torch::Tensor x, torch::Tensor box, torch::Tensor table, torch::Tensor levels,
                             int64_t hash_mask, int64_t threads) {
  TORCH_CHECK(threads >= 1, "threads must be >= 1");
  check_f32(x, "x");
  check_f32(table, "table");
  TORCH_CHECK(x.size(1) == 3, "x must be [N, 3]");
  const Box b = read_box(box);
  const int n_feat = static_cast<int>(table.size(1));
  const auto lv = read_levels(levels, table.size(0), n_feat);
  const int64_t n = x.size(0), row_len = static_cast<int64_t>(lv.size()) * n_feat;
  auto out = torch::empty({n, row_len}, table.options());
  if (n > 0)
    UDON_BY_FEATURES(forward_all, x.data_ptr<float>(), n, b, lv, static_cast<uint32_t>(hash_mask),
                     table.data_ptr<float>(), n_feat, out.data_ptr<float>(), static_cast<int>(threads))
  return out;
}

// grad_out [N, L * F] float32 -> grad_table [n_rows, n_feat], exactly zero in every row no point touched.
torch::Tensor encode_backward(torch::Tensor x, torch::Tensor box, torch::Tensor grad_out, torch::Tensor levels,
                              int64_t hash_mask, int64_t n_rows, int64_t n_feat, int64_t threads) {
  TORCH_CHECK(threads >= 1, "threads must be >= 1");
  check_f32(x, "x");
  check_f32(grad_out, "grad_out");
  const Box b = read_box(box);
  const auto lv = read_levels(levels, n_rows, n_feat);
  const int64_t n = x.size(0), row_len = static_cast<int64_t>(lv.size()) * n_feat;
  TORCH_CHECK(x.size(1) == 3 && grad_out.size(0) == n && grad_out.size(1) == row_len,
              "x must be [N, 3] and grad_out [N, L * F]");
  TORCH_CHECK(n < (int64_t{1} << 31), "backward takes fewer than 2^31 points");
  auto grad_table = torch::empty({n_rows, n_feat}, grad_out.options());  // zeroed level by level below
  UDON_BY_FEATURES(backward_all, x.data_ptr<float>(), n, b, lv, static_cast<uint32_t>(hash_mask),
                   grad_out.data_ptr<float>(), static_cast<int>(n_feat), grad_table.data_ptr<float>(),
                   static_cast<int>(threads))
  return grad_table;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "udon-mesh hash-grid encoding, CPU kernel";
  m.def("forward", &encode_forward, "hash-grid features [N, L*F]", py::arg("x"), py::arg("box"), py::arg("table"),
        py::arg("levels"), py::arg("hash_mask"), py::arg("threads"), py::call_guard<py::gil_scoped_release>());
  m.def("backward", &encode_backward, "gradient of the table [P, F]", py::arg("x"), py::arg("box"),
        py::arg("grad_out"), py::arg("levels"), py::arg("hash_mask"), py::arg("n_rows"), py::arg("n_feat"),
        py::arg("threads"), py::call_guard<py::gil_scoped_release>());
}
