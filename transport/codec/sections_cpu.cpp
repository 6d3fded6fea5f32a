// The sections of a map payload in one pass each: pack (sender) and unpack (receiver, checked).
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

#include "pybind_kernel.h"

#include <pybind11/stl.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <string>
#include <stdexcept>
#include <utility>
#include <vector>

namespace {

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

// Items v[0..m) of `W` bits (W < 8) packed 8 / W a byte from o[0], the first in the lowest bits.
template <int W>
UDON_CLONES void put_small(const uint32_t* __restrict v, int64_t m, uint8_t* __restrict o) {
  constexpr int per = 8 / W;
  const int64_t full = m / per;
  for (int64_t j = 0; j < full; ++j) {
    uint32_t b = 0;
    for (int q = 0; q < per; ++q) b |= v[j * per + q] << (q * W);
    o[j] = static_cast<uint8_t>(b);
  }
  if (m % per) {
    uint32_t b = 0;
    for (int q = 0; q < m % per; ++q) b |= v[full * per + q] << (q * W);
    o[full] = static_cast<uint8_t>(b);
  }
}

// The inverse of put_small.
template <int W>
UDON_CLONES void get_small(const uint8_t* __restrict in, int64_t m, uint32_t* __restrict v) {
  constexpr int per = 8 / W;
  constexpr uint32_t mask = (1u << W) - 1u;
  const int64_t full = m / per;
  for (int64_t j = 0; j < full; ++j)
    for (int q = 0; q < per; ++q) v[j * per + q] = (in[j] >> (q * W)) & mask;
  for (int q = 0; q < m % per; ++q) v[full * per + q] = (in[full] >> (q * W)) & mask;
}

// Items v[0..m) at item i0 of a section of k items in `width` bits (i0 a multiple of 8 / width when width < 8).
void put_items(const uint32_t* v, int64_t m, uint8_t* out, int64_t k, int64_t i0, int width) {
  switch (width) {
    case 0: return;
    case 1: return put_small<1>(v, m, out + i0 / 8);
    case 2: return put_small<2>(v, m, out + i0 / 4);
    case 4: return put_small<4>(v, m, out + i0 / 2);
    default: return put_planes(v, m, out, k, i0, width / 8);
  }
}

// v[i] = item i0 + i of a section written by put_items (the inverse).
void get_items(const uint8_t* in, int64_t k, int64_t i0, int64_t m, int width, uint32_t* v) {
  switch (width) {
    case 0: return std::fill(v, v + m, 0u);
    case 1: return get_small<1>(in + i0 / 8, m, v);
    case 2: return get_small<2>(in + i0 / 4, m, v);
    case 4: return get_small<4>(in + i0 / 2, m, v);
    default: return get_planes(in, k, i0, m, width / 8, v);
  }
}

// The smallest section width holding `top` (the OR of its items).
int width_of(uint32_t top) {
  for (int w : {0, 1, 2, 4, 8, 16, 24}) if (top < (uint32_t{1} << w)) return w;
  return 32;
}

bool known_width(int w) { return w == 0 || w == 1 || w == 2 || w == 4 || w == 8 || w == 16 || w == 24 || w == 32; }

int64_t width_bytes(int64_t items, int w) { return (items * w + 7) / 8; }

void check_widths(uint32_t features, const std::vector<int>& widths) {
  if (features < 1) throw std::invalid_argument("features must be >= 1");
  if (widths.size() != 4) throw std::invalid_argument("four section widths");
  for (int w : widths)
    if (!known_width(w)) throw std::invalid_argument("a section width must be 0, 1, 2, 4, 8, 16, 24 or 32");
}

// The four sections of R rows of `features` hold exactly ceil(N w / 8) bytes each (N: R, K, R, K - R items).
void check_sections(const std::vector<int>& w, int64_t r, int64_t features, std::vector<const py::array*> sections) {
  const int64_t k = r * features, items[4] = {r, k, r, k - r};
  const char* names[4] = {"the gaps section", "the values section", "the heads section", "the residuals section"};
  for (int i = 0; i < 4; ++i) check(*sections[i], width_bytes(items[i], w[i]), names[i]);
}

// The OR of each section's items (widths): loops the compiler vectorises.
UDON_CLONES void section_tops(const uint32_t* __restrict rows, const uint32_t* __restrict values,
                              const uint32_t* __restrict counts, int64_t r, int64_t f, bool zig, uint32_t* top) {
  uint32_t gaps = r ? rows[0] + 1u : 0u, vals = 0, heads = 0, rest = 0;
  for (int64_t i = 1; i < r; ++i) gaps |= rows[i] - rows[i - 1];
  const int64_t k = r * f;
  if (zig)
    for (int64_t e = 0; e < k; ++e) vals |= zigzag(values[e]);
  else
    for (int64_t e = 0; e < k; ++e) vals |= values[e];
  if (f == 2) {
    for (int64_t i = 0; i < r; ++i) {
      heads |= zigzag(counts[2 * i]);
      rest |= zigzag(counts[2 * i + 1] - counts[2 * i]);
    }
  } else {
    for (int64_t i = 0; i < r; ++i) {
      const uint32_t head = counts[i * f];
      heads |= zigzag(head);
      for (int64_t j = 1; j < f; ++j) rest |= zigzag(counts[i * f + j] - head);
    }
  }
  top[0] = gaps, top[1] = vals, top[2] = heads, top[3] = rest;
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
  uint32_t top[4];
  {
    py::gil_scoped_release nogil;
    section_tops(rows, values, counts, r, f, zig, top);
  }
  return {width_of(top[0]), width_of(top[1]), width_of(top[2]), width_of(top[3])};
}

// pack's row sections: the row gaps, the feature-0 counter codes and (when given a width) the other features'
// residuals, a block of rows at a time.
UDON_CLONES void pack_rows(const uint32_t* __restrict rows, const uint32_t* __restrict counts, int64_t r, int64_t f,
                           const std::vector<int>& w, uint8_t* gaps, uint8_t* heads, uint8_t* rest) {
  uint32_t g[kBlock], h[kBlock], v[kBlock];
  const int64_t n_rest = r * (f - 1);
  for (int64_t b = 0; b < r; b += kBlock) {
    const int64_t m = std::min(kBlock, r - b);
    g[0] = rows[b] - (b ? rows[b - 1] : 0xFFFFFFFFu);
    for (int64_t i = 1; i < m; ++i) g[i] = rows[b + i] - rows[b + i - 1];
    put_items(g, m, gaps, r, b, w[0]);
    const uint32_t* c = counts + b * f;
    for (int64_t i = 0; i < m; ++i) h[i] = zigzag(c[i * f]);
    put_items(h, m, heads, r, b, w[2]);
    if (w[3] == 0) continue;  // every residual 0 (or no other feature): nothing to write
    if (f == 2) {  // the map's rows: one residual each
      for (int64_t i = 0; i < m; ++i) v[i] = zigzag(c[2 * i + 1] - c[2 * i]);
      put_items(v, m, rest, n_rest, b, w[3]);
      continue;
    }
    const int64_t per = f - 1, items = m * per;  // this block's residuals, in entry order
    for (int64_t i0 = 0; i0 < items; i0 += kBlock) {
      const int64_t q = std::min(kBlock, items - i0);
      for (int64_t i = 0; i < q; ++i) {
        const int64_t row = (i0 + i) / per, col = (i0 + i) % per + 1;
        v[i] = zigzag(c[row * f + col] - c[row * f]);
      }
      put_items(v, q, rest, n_rest, b * per + i0, w[3]);
    }
  }
}

// pack's values section, a block at a time (zigzag-coded first for the lattice).
template <bool kZig>
UDON_CLONES void pack_values(const uint32_t* __restrict values, int64_t k, int width, uint8_t* vals) {
  uint32_t v[kBlock];
  for (int64_t b = 0; b < k; b += kBlock) {
    const int64_t m = std::min(kBlock, k - b);
    for (int64_t i = 0; i < m; ++i) v[i] = kZig ? zigzag(values[b + i]) : values[b + i];
    put_items(v, m, vals, k, b, width);
  }
}

// Writes the four sections of R rows (K = R * features entries) in `widths` into their buffers (uint8 [ceil(N w /
// 8)] each); rows sorted, unique; values and counts in entry order; every item must fit its section's width.
void pack(Array<uint32_t> rows_a, Array<uint32_t> values_a, Array<int32_t> counts_a, uint32_t features, bool zig,
          std::vector<int> w, Array<uint8_t> gaps_a, Array<uint8_t> vals_a, Array<uint8_t> heads_a,
          Array<uint8_t> rest_a) {
  check_widths(features, w);
  const int64_t r = rows_a.size(), f = features, k = r * f;
  check(values_a, k, "values");
  check(counts_a, k, "counters");
  check_sections(w, r, f, {&gaps_a, &vals_a, &heads_a, &rest_a});
  const uint32_t* rows = rows_a.data();
  const uint32_t* values = values_a.data();
  const uint32_t* counts = reinterpret_cast<const uint32_t*>(counts_a.data());  // int32 wrapping arithmetic
  uint8_t* gaps = gaps_a.mutable_data();
  uint8_t* vals = vals_a.mutable_data();
  uint8_t* heads = heads_a.mutable_data();
  uint8_t* rest = rest_a.mutable_data();
  py::gil_scoped_release nogil;
  pack_rows(rows, counts, r, f, w, gaps, heads, rest);
  if (zig)
    pack_values<true>(values, k, w[1], vals);
  else
    pack_values<false>(values, k, w[1], vals);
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
  check_sections(w, r, f, {&gaps_a, &vals_a, &heads_a, &rest_a});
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

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "map payload sections (transport/codec/maps.py)";
  m.def("widths", &widths, "the four section widths of R rows");
  m.def("pack", &pack, "write R rows' four sections into their buffers");
  m.def("unpack", &unpack, "read R rows' sections; 0 or the number of the failed check");
}
