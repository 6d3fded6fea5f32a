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
// Points go in batches of kBatch: `locate` computes the corners of a batch structure-of-arrays, which the
// compiler vectorises (built for AVX-512, AVX2 and baseline x86-64, picked at load time by target_clones, so
// one build runs on any x86-64 CPU); `gather` / `scatter` then run scalar per point (vectorised gathers are
// emulated and slower). No FMA contraction (-ffp-contract=off): positions and weights round exactly as in
// the PyTorch path.
//
// Forward splits points over threads. Backward splits levels over threads: levels own disjoint table rows, so
// there are no races, atomics or per-thread buffers, and every row is summed in point order -> the gradient is
// bit-identical for any number of threads. Each call is one OpenMP parallel region (normalisation and the
// zeroing of the gradient happen inside it): on a busy machine every extra region costs a thread wake-up.

#include <torch/extension.h>

#include <omp.h>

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

// Fills cells for world points x[0..m) (m <= kBatch) in one level. NaN coordinates read row 0 with NaN weights.
UDON_CLONES void locate(const float* __restrict x, int m, const Box& box, const Level lv, uint32_t hash_mask,
                        int n_feat, Cells& cells) {
  const float res = static_cast<float>(lv.res);
  const float top = static_cast<float>(lv.res - 1);
  const int32_t s = lv.stride;
  for (int i = 0; i < m; ++i) {
    int32_t c[3];
    float wlo[3], whi[3];
    for (int d = 0; d < 3; ++d) {
      float xn = (x[3 * i + d] - box.lo[d]) / box.extent[d];
      xn = xn < 0.0f ? 0.0f : xn;  // clamp to [0, 1], NaN stays NaN (like torch.clamp)
      xn = xn > 1.0f ? 1.0f : xn;
      const float p = xn * res;
      float q = p > 0.0f ? p : 0.0f;  // p >= 0 for clamped input; this also maps NaN to 0
      q = q < top ? q : top;
      c[d] = static_cast<int32_t>(q);  // = min(floor(p), res - 1) since q >= 0
      const float f = p - static_cast<float>(c[d]);
      wlo[d] = 1.0f - f;
      whi[d] = f;
    }
    const float wzy[4] = {wlo[2] * wlo[1], wlo[2] * whi[1], whi[2] * wlo[1], whi[2] * whi[1]};
    for (int k = 0; k < 8; ++k) cells.w[k][i] = wzy[k >> 1] * ((k & 1) ? whi[0] : wlo[0]);
    if (s > 0) {
      const int32_t base = lv.offset + c[0] + c[1] * s + c[2] * s * s;
      for (int k = 0; k < 8; ++k)
        cells.elem[k][i] = (base + (k & 1) + ((k >> 1) & 1) * s + (k >> 2) * s * s) * n_feat;
    } else {
      const uint32_t hx = static_cast<uint32_t>(c[0]);
      const uint32_t hy0 = static_cast<uint32_t>(c[1]) * kPrimeY, hy1 = hy0 + kPrimeY;
      const uint32_t hz0 = static_cast<uint32_t>(c[2]) * kPrimeZ, hz1 = hz0 + kPrimeZ;
      for (int k = 0; k < 8; ++k) {
        const uint32_t h = (hx + (k & 1)) ^ ((k & 2) ? hy1 : hy0) ^ ((k & 4) ? hz1 : hz0);
        cells.elem[k][i] = (lv.offset + static_cast<int32_t>(h & hash_mask)) * n_feat;
      }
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

// grad_table[corner k] += w_k * grad_out[i, l*F + f] for the m points of a batch, in point order.
template <int kF>
UDON_SCALAR void scatter(const Cells& cells, int m, const float* __restrict grad_out, int n_feat_rt,
                         int64_t row_len, float* __restrict grad_table) {
  const int n_feat = kF > 0 ? kF : n_feat_rt;
  for (int i = 0; i < m; ++i) {
    const float* g = grad_out + i * row_len;
    for (int k = 0; k < 8; ++k) {
      float* t = grad_table + cells.elem[k][i];
      const float w = cells.w[k][i];
      for (int f = 0; f < n_feat; ++f) t[f] += w * g[f];
    }
  }
}

// Forward over all points and levels: points split over threads in chunks, levels inside a chunk.
template <int kF>
void forward_all(const float* x, int64_t n, const Box& box, const std::vector<Level>& levels, uint32_t hash_mask,
                 const float* table, int n_feat, float* out) {
  const int64_t n_levels = static_cast<int64_t>(levels.size()), row_len = n_levels * n_feat;
  const int threads = at::get_num_threads();
  // at least two work items per thread (load balance), whole batches, at most kMaxChunk points
  const int64_t chunk = std::min(kMaxChunk, ((n + 2 * threads - 1) / (2 * threads) + kBatch - 1) / kBatch * kBatch);
  const int64_t n_chunks = (n + chunk - 1) / chunk;
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
  for (int64_t c = 0; c < n_chunks; ++c) {
    Cells cells;
    const int64_t end = std::min(n, (c + 1) * chunk);
    for (int64_t l = 0; l < n_levels; ++l)
      for (int64_t i = c * chunk; i < end; i += kBatch) {
        const int m = static_cast<int>(std::min<int64_t>(kBatch, end - i));
        locate(x + 3 * i, m, box, levels[l], hash_mask, n_feat, cells);
        gather<kF>(cells, m, table, n_feat, out + i * row_len + l * n_feat, row_len);
      }
  }
}

// Backward: levels split over threads (disjoint table rows), points in order inside a level.
template <int kF>
void backward_all(const float* x, int64_t n, const Box& box, const std::vector<Level>& levels, uint32_t hash_mask,
                  const float* grad_out, int n_feat, float* grad_table) {
  const int64_t n_levels = static_cast<int64_t>(levels.size()), row_len = n_levels * n_feat;
#pragma omp parallel for schedule(dynamic, 1) num_threads(at::get_num_threads())
  for (int64_t l = 0; l < n_levels; ++l) {
    const Level lv = levels[l];
    std::fill(grad_table + int64_t{lv.offset} * n_feat, grad_table + int64_t{lv.end} * n_feat, 0.0f);
    Cells cells;
    for (int64_t i = 0; i < n; i += kBatch) {
      const int m = static_cast<int>(std::min<int64_t>(kBatch, n - i));
      locate(x + 3 * i, m, box, lv, hash_mask, n_feat, cells);
      scatter<kF>(cells, m, grad_out + i * row_len + l * n_feat, n_feat, row_len, grad_table);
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
                             int64_t hash_mask) {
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
                     table.data_ptr<float>(), n_feat, out.data_ptr<float>())
  return out;
}

// grad_out [N, L * F] float32 -> grad_table [n_rows, n_feat], exactly zero in every row no point touched.
torch::Tensor encode_backward(torch::Tensor x, torch::Tensor box, torch::Tensor grad_out, torch::Tensor levels,
                              int64_t hash_mask, int64_t n_rows, int64_t n_feat) {
  check_f32(x, "x");
  check_f32(grad_out, "grad_out");
  const Box b = read_box(box);
  const auto lv = read_levels(levels, n_rows, n_feat);
  const int64_t n = x.size(0), row_len = static_cast<int64_t>(lv.size()) * n_feat;
  TORCH_CHECK(x.size(1) == 3 && grad_out.size(0) == n && grad_out.size(1) == row_len,
              "x must be [N, 3] and grad_out [N, L * F]");
  auto grad_table = torch::empty({n_rows, n_feat}, grad_out.options());  // zeroed level by level below
  UDON_BY_FEATURES(backward_all, x.data_ptr<float>(), n, b, lv, static_cast<uint32_t>(hash_mask),
                   grad_out.data_ptr<float>(), static_cast<int>(n_feat), grad_table.data_ptr<float>())
  return grad_table;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "udon-mesh hash-grid encoding, CPU kernel";
  m.def("forward", &encode_forward, "hash-grid features [N, L*F]", py::arg("x"), py::arg("box"), py::arg("table"),
        py::arg("levels"), py::arg("hash_mask"), py::call_guard<py::gil_scoped_release>());
  m.def("backward", &encode_backward, "gradient of the table [P, F]", py::arg("x"), py::arg("box"),
        py::arg("grad_out"), py::arg("levels"), py::arg("hash_mask"), py::arg("n_rows"), py::arg("n_feat"),
        py::call_guard<py::gil_scoped_release>());
}
