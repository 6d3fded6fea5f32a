// The entry sections of a map payload in one pass each: pack (sender) and unpack (receiver, checked).
//
// Compiled on first use by transport/codec/maps.py (udon_common/jit.py), which keeps the numpy path as the
// reference: both write and read exactly the bytes of docs/wire-format.md, "Map payload", for R whole rows of F
// entries (K = R * F, entry e = row * F + feature), four sections of uint32 items:
//   - gaps: row gaps g_i = row_i - row_{i-1} (row_{-1} = 0xFFFFFFFF so g_0 = row_0 + 1), R items;
//   - values: the K value codes in entry order, zigzag-coded first when `zig` (the lattice coding);
//   - heads: the R feature-0 counter codes, zigzag;
//   - residuals: the other K - R counter codes in entry order minus their row's feature-0 code (int32 wrapping),
//     zigzag.
// A section of N items in width w (0, 1, 2, 4, 8, 16, 24 or 32 bits, the smallest holding its largest item:
// `widths`) takes ceil(N w / 8) bytes: w < 8 packs 8 / w items a byte, item i at bits (i mod 8/w) w of byte
// i / (8/w); w >= 8 writes w / 8 byte planes, out[p * N + i] = (v_i >> 8p) & 0xFF.
// The GIL is released while the loops run (a daemon's mapping thread keeps going meanwhile).

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <string>
#include <stdexcept>
#include <vector>

namespace py = pybind11;

#if defined(__x86_64__) && defined(__has_attribute)
#if __has_attribute(target_clones)
#define UDON_CLONES __attribute__((target_clones("avx2", "default")))
#endif
#endif
#ifndef UDON_CLONES
#define UDON_CLONES
#endif

namespace {

template <typename T>
using Array = py::array_t<T, py::array::c_style>;  // exact dtype and layout: the caller converts

constexpr int64_t kBlock = 256;  // entries per block: its values go through small arrays in loops that vectorise

inline uint32_t zigzag(uint32_t u) { return (u << 1) ^ (0u - (u >> 31)); }
inline uint32_t unzigzag(uint32_t z) { return (z >> 1) ^ (0u - (z & 1u)); }

// Byte planes of v[0..m) at out[p * k + i0 + i], p < n_bytes.
UDON_CLONES void put_planes(const uint32_t* __restrict v, int64_t m, uint8_t* __restrict out, int64_t k, int64_t i0,
                            int n_bytes) {
  for (int p = 0; p < n_bytes; ++p) {
    uint8_t* __restrict plane = out + p * k + i0;
    const int shift = 8 * p;
    for (int64_t i = 0; i < m; ++i) plane[i] = static_cast<uint8_t>(v[i] >> shift);
  }
}

// v[i] = value i0 + i from its byte planes in `in` (the inverse of put_planes).
UDON_CLONES void get_planes(const uint8_t* __restrict in, int64_t k, int64_t i0, int64_t m, int n_bytes,
                            uint32_t* __restrict v) {
  for (int64_t i = 0; i < m; ++i) v[i] = in[i0 + i];
  for (int p = 1; p < n_bytes; ++p) {
    const uint8_t* __restrict plane = in + p * k + i0;
    const int shift = 8 * p;
    for (int64_t i = 0; i < m; ++i) v[i] |= static_cast<uint32_t>(plane[i]) << shift;
  }
}

// Items v[0..m) at item i0 of a section of k items in `width` bits (i0 a multiple of 8 / width when width < 8).
void put_items(const uint32_t* __restrict v, int64_t m, uint8_t* __restrict out, int64_t k, int64_t i0, int width) {
  if (width >= 8) return put_planes(v, m, out, k, i0, width / 8);
  if (width == 0) return;
  const int per = 8 / width;
  uint8_t* __restrict o = out + i0 / per;
  for (int64_t j = 0; j * per < m; ++j) {
    uint32_t b = 0;
    for (int q = 0; q < per && j * per + q < m; ++q) b |= v[j * per + q] << (q * width);
    o[j] = static_cast<uint8_t>(b);
  }
}

// v[i] = item i0 + i of a section written by put_items (the inverse).
void get_items(const uint8_t* __restrict in, int64_t k, int64_t i0, int64_t m, int width, uint32_t* __restrict v) {
  if (width >= 8) return get_planes(in, k, i0, m, width / 8, v);
  if (width == 0) return std::fill(v, v + m, 0u);
  const int per = 8 / width;
  const uint32_t mask = (1u << width) - 1u;
  const uint8_t* __restrict b = in + i0 / per;
  for (int64_t i = 0; i < m; ++i) v[i] = (b[i / per] >> ((i % per) * width)) & mask;
}

// The smallest section width holding `top` (the OR of its items).
int width_of(uint32_t top) {
  for (int w : {0, 1, 2, 4, 8, 16, 24}) if (top < (uint32_t{1} << w)) return w;
  return 32;
}

bool known_width(int w) { return w == 0 || w == 1 || w == 2 || w == 4 || w == 8 || w == 16 || w == 24 || w == 32; }

int64_t width_bytes(int64_t items, int w) { return (items * w + 7) / 8; }

// The value lattice of n entries (code_version); 0, 1 (NaN / Inf in theta) or 2 (a code beyond max_code).
UDON_CLONES int lattice(const float* __restrict theta, const float* __restrict theta0, int64_t n, float step,
                        float inv_step, float max_code, int32_t* __restrict codes, float* __restrict theta_q) {
  uint32_t bad = 0, far = 0;
  for (int64_t i = 0; i < n; ++i) {  // selects, no branches: the compiler vectorises it
    const float r = std::nearbyint((theta[i] - theta0[i]) * inv_step);
    const bool in_range = r >= -max_code && r <= max_code;  // false for NaN
    bad |= !(std::fabs(theta[i]) <= std::numeric_limits<float>::max());
    far |= !in_range;
    const int32_t c = static_cast<int32_t>(in_range ? r : 0.0f);
    codes[i] = c;
    theta_q[i] = c == 0 ? theta0[i] : theta0[i] + static_cast<float>(c) * step;
  }
  return bad ? 1 : far ? 2 : 0;
}

// Counter-lattice codes of n counters (code_version; a power-of-two step shifts, as quantize.counter_codes).
UDON_CLONES void counter_lattice(const int32_t* __restrict u, int64_t n, int64_t step, int32_t* __restrict out) {
  if (step == 1) {  // counters as they are (no lattice: no clipping either)
    std::copy(u, u + n, out);
    return;
  }
  const int32_t lim = static_cast<int32_t>((int64_t{2147483647}) / step);
  if ((step & (step - 1)) == 0) {
    int k = 0;
    while ((int64_t{1} << k) < step) ++k;
    const int32_t low = static_cast<int32_t>(step - 1), half = static_cast<int32_t>(step / 2);
    for (int64_t i = 0; i < n; ++i) {
      const int32_t c = (u[i] >> k) + (((u[i] & low) + half) >> k);
      out[i] = std::max(-lim, std::min(lim, c));
    }
    return;
  }
  for (int64_t i = 0; i < n; ++i) {
    const int64_t a = int64_t{u[i]} + step / 2;
    const int64_t q = a / step - ((a % step != 0) && (a < 0));  // floor division
    out[i] = static_cast<int32_t>(std::max<int64_t>(-lim, std::min<int64_t>(lim, q)));
  }
}

void check(const py::array& a, int64_t k, const char* what) {
  if (a.size() != k) throw std::invalid_argument(std::string(what) + " has the wrong length");
}

void check_widths(uint32_t features, const std::vector<int>& widths) {
  if (features < 1) throw std::invalid_argument("features must be >= 1");
  if (widths.size() != 4) throw std::invalid_argument("four section widths");
  for (int w : widths)
    if (!known_width(w)) throw std::invalid_argument("a section width must be 0, 1, 2, 4, 8, 16, 24 or 32");
}

// The widths of the four sections of R rows (K = R * features entries): the smallest holding each one's items.
std::vector<int> widths(Array<uint32_t> rows_a, Array<uint32_t> values_a, Array<int32_t> counts_a, uint32_t features,
                        bool zig) {
  const int64_t r = rows_a.size(), f = features, k = r * f;
  if (features < 1) throw std::invalid_argument("features must be >= 1");
  check(values_a, k, "values");
  check(counts_a, k, "counters");
  const uint32_t* rows = rows_a.data();
  const uint32_t* values = values_a.data();
  const uint32_t* counts = reinterpret_cast<const uint32_t*>(counts_a.data());  // int32 wrapping arithmetic
  uint32_t gaps = 0, vals = 0, heads = 0, rest = 0;
  {
    py::gil_scoped_release nogil;
    for (int64_t i = 0; i < r; ++i) gaps |= rows[i] - (i ? rows[i - 1] : 0xFFFFFFFFu);
    for (int64_t e = 0; e < k; ++e) vals |= zig ? zigzag(values[e]) : values[e];
    for (int64_t i = 0; i < r; ++i) {
      const uint32_t head = counts[i * f];
      heads |= zigzag(head);
      for (int64_t j = 1; j < f; ++j) rest |= zigzag(counts[i * f + j] - head);
    }
  }
  return {width_of(gaps), width_of(vals), width_of(heads), width_of(rest)};
}

// Writes the four sections of R rows (K = R * features entries) in `widths` into their buffers (uint8 [ceil(N w /
// 8)] each); rows sorted, unique; values and counts in entry order; every item must fit its section's width.
void pack(Array<uint32_t> rows_a, Array<uint32_t> values_a, Array<int32_t> counts_a, uint32_t features, bool zig,
          std::vector<int> w, Array<uint8_t> gaps_a, Array<uint8_t> vals_a, Array<uint8_t> heads_a,
          Array<uint8_t> rest_a) {
  check_widths(features, w);
  const int64_t r = rows_a.size(), f = features, k = r * f, n_rest = k - r;
  check(values_a, k, "values");
  check(counts_a, k, "counters");
  check(gaps_a, width_bytes(r, w[0]), "the gaps buffer");
  check(vals_a, width_bytes(k, w[1]), "the values buffer");
  check(heads_a, width_bytes(r, w[2]), "the heads buffer");
  check(rest_a, width_bytes(n_rest, w[3]), "the residuals buffer");
  const uint32_t* rows = rows_a.data();
  const uint32_t* values = values_a.data();
  const uint32_t* counts = reinterpret_cast<const uint32_t*>(counts_a.data());  // int32 wrapping arithmetic
  uint8_t* gaps = gaps_a.mutable_data();
  uint8_t* vals = vals_a.mutable_data();
  uint8_t* heads = heads_a.mutable_data();
  uint8_t* rest = rest_a.mutable_data();
  py::gil_scoped_release nogil;
  uint32_t g[kBlock], v[kBlock];
  for (int64_t b = 0; b < r; b += kBlock) {  // row gaps and the feature-0 counter codes
    const int64_t m = std::min(kBlock, r - b);
    g[0] = rows[b] - (b ? rows[b - 1] : 0xFFFFFFFFu);
    for (int64_t i = 1; i < m; ++i) g[i] = rows[b + i] - rows[b + i - 1];
    put_items(g, m, gaps, r, b, w[0]);
    for (int64_t i = 0; i < m; ++i) v[i] = zigzag(counts[(b + i) * f]);
    put_items(v, m, heads, r, b, w[2]);
  }
  for (int64_t b = 0; b < k; b += kBlock) {
    const int64_t m = std::min(kBlock, k - b);
    for (int64_t i = 0; i < m; ++i) v[i] = zig ? zigzag(values[b + i]) : values[b + i];
    put_items(v, m, vals, k, b, w[1]);
  }
  int64_t m = 0, at = 0;  // the other features, minus their row's feature 0, in entry order
  for (int64_t row = 0; row < r && f > 1; ++row) {
    const uint32_t head = counts[row * f];
    for (int64_t j = 1; j < f; ++j) {
      v[m++] = zigzag(counts[row * f + j] - head);
      if (m == kBlock) {
        put_items(v, m, rest, n_rest, at, w[3]);
        at += m, m = 0;
      }
    }
  }
  if (m) put_items(v, m, rest, n_rest, at, w[3]);
}

// Reads R = K / features rows from the four sections in `widths` into idx (int64 [K], the entries of the rows),
// codes (uint32: the value codes, zigzag undone when `zig`) and ccodes (int32 counter codes). Returns 0, or the
// first check that fails, in the numpy path's order: 1 a row gap of 0, 2 a row >= n_rows, 3 a lattice code beyond
// max_code.
int unpack(Array<uint8_t> gaps_a, Array<uint8_t> vals_a, Array<uint8_t> heads_a, Array<uint8_t> rest_a,
           std::vector<int> w, uint32_t features, bool zig, int64_t n_rows, int64_t max_code, Array<int64_t> idx_a,
           Array<uint32_t> codes_a, Array<int32_t> ccodes_a) {
  check_widths(features, w);
  const int64_t k = idx_a.size(), f = features, r = k / f, rest = k - r;
  if (k % f) throw std::invalid_argument("idx must hold whole rows");
  check(codes_a, k, "codes");
  check(ccodes_a, k, "counter codes");
  check(gaps_a, width_bytes(r, w[0]), "the gaps section");
  check(vals_a, width_bytes(k, w[1]), "the values section");
  check(heads_a, width_bytes(r, w[2]), "the heads section");
  check(rest_a, width_bytes(rest, w[3]), "the residuals section");
  const uint8_t* gaps = gaps_a.data();
  const uint8_t* vals = vals_a.data();
  const uint8_t* heads = heads_a.data();
  const uint8_t* res = rest_a.data();
  int64_t* idx = idx_a.mutable_data();
  uint32_t* codes = codes_a.mutable_data();
  uint32_t* ccodes = reinterpret_cast<uint32_t*>(ccodes_a.mutable_data());
  py::gil_scoped_release nogil;
  uint32_t g[kBlock];
  int64_t at = -1;
  uint32_t zero_gap = 0;
  for (int64_t b = 0; b < r; b += kBlock) {
    const int64_t m = std::min(kBlock, r - b);
    get_items(gaps, r, b, m, w[0], g);
    for (int64_t i = 0; i < m; ++i) {
      zero_gap |= g[i] == 0;
      at += g[i];
      for (int64_t j = 0; j < f; ++j) idx[(b + i) * f + j] = at * f + j;
    }
  }
  if (zero_gap) return 1;
  if (r > 0 && at >= n_rows) return 2;
  uint32_t widest = 0;  // largest |code| of the lattice codes
  for (int64_t b = 0; b < k; b += kBlock) {
    const int64_t m = std::min(kBlock, k - b);
    uint32_t* c = codes + b;
    get_items(vals, k, b, m, w[1], c);
    if (zig)
      for (int64_t i = 0; i < m; ++i) {
        widest = std::max(widest, (c[i] >> 1) + (c[i] & 1u));  // |code| of zigzag z
        c[i] = unzigzag(c[i]);
      }
  }
  if (zig && widest > max_code) return 3;
  for (int64_t b = 0; b < r; b += kBlock) {  // feature 0 first: the heads the other residuals are taken from
    const int64_t m = std::min(kBlock, r - b);
    get_items(heads, r, b, m, w[2], g);
    for (int64_t i = 0; i < m; ++i) ccodes[(b + i) * f] = unzigzag(g[i]);
  }
  int64_t row = 0, j = 1;  // entry row * f + j takes the next residual
  for (int64_t b = 0; b < rest; b += kBlock) {
    const int64_t m = std::min(kBlock, rest - b);
    get_items(res, rest, b, m, w[3], g);
    for (int64_t i = 0; i < m; ++i) {
      ccodes[row * f + j] = unzigzag(g[i]) + ccodes[row * f];
      if (++j == f) ++row, j = 1;
    }
  }
  return 0;
}

// One map version on the lattices (maps.py EntryCoding, lattice values and counters), the numpy path's float32
// arithmetic step for step (no FMA contraction): code = rint(float32(theta - theta0) * inv_step) (half to even),
// theta_q = theta0 + float32(code) * step (exactly theta0 for code 0), counter code = floor((u + cstep / 2) /
// cstep) clipped to +-(2**31 - 1) / cstep (cstep 1: the counter itself). Returns 0, 1 when theta holds NaN or Inf, 2 when a code would pass
// max_code (outputs then undefined).
int code_version(Array<float> theta_a, Array<float> theta0_a, float step, float inv_step, int64_t max_code,
                 Array<int32_t> counts_a, int64_t cstep, Array<int32_t> codes_a, Array<float> theta_q_a,
                 Array<int32_t> ccodes_a) {
  const int64_t n = theta_a.size();
  check(theta0_a, n, "theta0");
  check(counts_a, n, "counters");
  check(codes_a, n, "codes");
  check(theta_q_a, n, "theta_q");
  check(ccodes_a, n, "counter codes");
  if (cstep < 1 || cstep > (1 << 20)) throw std::invalid_argument("counter step must be in [1, 2**20]");
  const float* theta = theta_a.data();
  const float* theta0 = theta0_a.data();
  const int32_t* counts = counts_a.data();
  int32_t* codes = codes_a.mutable_data();
  float* theta_q = theta_q_a.mutable_data();
  int32_t* ccodes = ccodes_a.mutable_data();
  py::gil_scoped_release nogil;
  const int failed = lattice(theta, theta0, n, step, inv_step, static_cast<float>(max_code), codes, theta_q);
  if (failed == 0) counter_lattice(counts, n, cstep, ccodes);
  return failed;
}

// The entries a peer is owed (sender.py): e where codes[e] != shadow_codes[e], ccodes[e] != shadow_ccodes[e] or
// unsure[e], in order, into idx (int64); with `distance`, also what the peer holds there, held[k] =
// theta_q(shadow_codes[e]) (the lattice's theta_q of code_version, from theta0 and step), and dist[k] =
// |theta[e] - held[k]|. Returns how many.
int64_t owed(Array<uint32_t> codes_a, Array<int32_t> ccodes_a, Array<uint32_t> shadow_codes_a,
             Array<int32_t> shadow_ccodes_a, Array<bool> unsure_a, bool distance, Array<float> theta_a,
             Array<float> theta0_a, float step, Array<int64_t> idx_a, Array<float> dist_a, Array<float> held_a) {
  const int64_t n = codes_a.size();
  check(ccodes_a, n, "counter codes");
  check(shadow_codes_a, n, "the shadow's codes");
  check(shadow_ccodes_a, n, "the shadow's counter codes");
  check(unsure_a, n, "unsure");
  check(idx_a, n, "idx");
  if (distance) {
    check(theta_a, n, "theta");
    check(theta0_a, n, "theta0");
    check(dist_a, n, "dist");
    check(held_a, n, "held");
  }
  const uint32_t* codes = codes_a.data();
  const int32_t* ccodes = ccodes_a.data();
  const uint32_t* shadow = shadow_codes_a.data();
  const int32_t* shadow_c = shadow_ccodes_a.data();
  const bool* unsure = unsure_a.data();
  int64_t* idx = idx_a.mutable_data();
  py::gil_scoped_release nogil;
  int64_t k = 0;
  for (int64_t e = 0; e < n; ++e) {  // branch-free: most entries are owed at low success, few at high
    idx[k] = e;
    k += (codes[e] != shadow[e]) | (ccodes[e] != shadow_c[e]) | unsure[e];
  }
  if (distance) {
    const float* theta = theta_a.data();
    const float* theta0 = theta0_a.data();
    float* dist = dist_a.mutable_data();
    float* held = held_a.mutable_data();
    for (int64_t j = 0; j < k; ++j) {
      const int64_t e = idx[j];
      const int32_t c = static_cast<int32_t>(shadow[e]);
      const float q = c == 0 ? theta0[e] : theta0[e] + static_cast<float>(c) * step;
      held[j] = q;
      dist[j] = std::fabs(theta[e] - q);
    }
  }
  return k;
}

// The rows of sorted entries idx (int64 [K]) of a map of `features` entries per row, into rows (int64, room for
// K); with weights (float32 [K]; empty: none) also each row's sum of its entries' weights, added in index order,
// into sums. Returns R. One division per row (a shift for a power of two).
int64_t rows_of(Array<int64_t> idx_a, int64_t features, Array<float> w_a, Array<int64_t> rows_a, Array<float> sums_a) {
  const int64_t k = idx_a.size();
  const bool weighted = w_a.size() > 0;
  if (features < 1) throw std::invalid_argument("features must be >= 1");
  check(rows_a, k, "rows");
  if (weighted) {
    check(w_a, k, "weights");
    check(sums_a, k, "sums");
  }
  const int64_t* idx = idx_a.data();
  const float* w = w_a.data();
  int64_t* rows = rows_a.mutable_data();
  float* sums = sums_a.mutable_data();
  py::gil_scoped_release nogil;
  int shift = -1;
  if ((features & (features - 1)) == 0)
    for (shift = 0; (int64_t{1} << shift) < features;) ++shift;
  int64_t n = 0, next = std::numeric_limits<int64_t>::min();  // next: the first entry of the row after the last
  for (int64_t i = 0; i < k; ++i) {
    const int64_t e = idx[i];
    if (e >= next) {
      const int64_t row = shift >= 0 ? e >> shift : e / features;
      rows[n] = row;
      next = (row + 1) * features;
      if (weighted) sums[n] = w[i];
      ++n;
    } else if (weighted) {
      sums[n - 1] += w[i];
    }
  }
  return n;
}

// The entries of sorted rows (int64 [R]) of a map of n_rows rows: their flat indices (uint32 [R * features]),
// value codes and counter codes gathered from the map's (uint32 / int32 [n_rows * features]). out_of_range for a
// row outside the map.
void gather_rows(Array<int64_t> rows_a, int64_t features, Array<uint32_t> values_a, Array<int32_t> counts_a,
                 Array<uint32_t> idx_a, Array<uint32_t> v_a, Array<int32_t> c_a) {
  const int64_t r = rows_a.size(), n = values_a.size();
  if (features < 1 || n % features) throw std::invalid_argument("the map must hold whole rows");
  check(counts_a, n, "counters");
  check(idx_a, r * features, "idx");
  check(v_a, r * features, "values out");
  check(c_a, r * features, "counters out");
  const int64_t* rows = rows_a.data();
  const uint32_t* values = values_a.data();
  const int32_t* counts = counts_a.data();
  uint32_t* idx = idx_a.mutable_data();
  uint32_t* v = v_a.mutable_data();
  int32_t* c = c_a.mutable_data();
  const int64_t n_rows = n / features;
  for (int64_t i = 0; i < r; ++i)
    if (rows[i] < 0 || rows[i] >= n_rows) throw std::out_of_range("a row beyond the map");
  py::gil_scoped_release nogil;
  for (int64_t i = 0, k = 0; i < r; ++i)
    for (int64_t j = 0; j < features; ++j, ++k) {
      const int64_t e = rows[i] * features + j;
      idx[k] = static_cast<uint32_t>(e);
      v[k] = values[e];
      c[k] = counts[e];
    }
}

// a[idx] = b[idx] = true (the sender's bookkeeping of a message it forgets).
void mark(Array<uint32_t> idx_a, Array<bool> a_a, Array<bool> b_a) {
  const int64_t k = idx_a.size(), n = a_a.size();
  check(b_a, n, "the second mask");
  const uint32_t* idx = idx_a.data();
  bool* a = a_a.mutable_data();
  bool* b = b_a.mutable_data();
  py::gil_scoped_release nogil;
  for (int64_t j = 0; j < k; ++j)
    if (idx[j] >= n) throw std::out_of_range("an index beyond the masks");
  for (int64_t j = 0; j < k; ++j) a[idx[j]] = b[idx[j]] = true;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "map payload entry sections (transport/codec/maps.py)";
  m.def("widths", &widths, "the four section widths of R rows");
  m.def("pack", &pack, "write R rows' four sections into their buffers");
  m.def("unpack", &unpack, "read R rows' sections; 0 or the number of the failed check");
  m.def("code_version", &code_version, "a map version on the value and counter lattices; 0 or what failed");
  m.def("owed", &owed, "the entries a peer is owed (and how far its copy is there); how many");
  m.def("mark", &mark, "set two masks at the indices");
  m.def("rows_of", &rows_of, "the rows of sorted entries (and each row's sum of their weights); how many");
  m.def("gather_rows", &gather_rows, "the entries of rows and their codes");
}
