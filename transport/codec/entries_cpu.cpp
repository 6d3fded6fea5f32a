// A map's whole-map passes in one pass each: a version's lattice codes, the entries and rows a peer is owed, the
// entries of rows, the bookkeeping of acknowledged and forgotten messages.
//
// Compiled on first use by transport/codec/maps.py (udon_common/jit.py), which keeps the numpy path as the
// reference (same results bit for bit); the payload's sections are sections_cpu.cpp's. The GIL is released while
// the loops run (a daemon's mapping thread keeps going meanwhile).

#include "pybind_kernel.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace {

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

// Whether every one of the k indices lies in [0, n): one unsigned compare each, in a loop that vectorises.
UDON_CLONES bool all_below(const int64_t* __restrict idx, int64_t k, int64_t n) {
  uint64_t beyond = 0;
  for (int64_t j = 0; j < k; ++j) beyond |= static_cast<uint64_t>(idx[j]) >= static_cast<uint64_t>(n);
  return beyond == 0;
}

// The lattice's theta_q (code_version's rule) of codes at entries idx: out[j] = theta0[idx[j]] for code 0, else
// theta0[idx[j]] + float32(code) * step (a receiver's values of a message). out_of_range for an entry beyond theta0.
void lattice_at(Array<uint32_t> codes_a, Array<int64_t> idx_a, Array<float> theta0_a, float step, Array<float> out_a) {
  const int64_t k = idx_a.size(), n = theta0_a.size();
  check(codes_a, k, "codes");
  check(out_a, k, "the output");
  const int32_t* codes = reinterpret_cast<const int32_t*>(codes_a.data());
  const int64_t* idx = idx_a.data();
  const float* theta0 = theta0_a.data();
  float* out = out_a.mutable_data();
  if (!all_below(idx, k, n)) throw std::out_of_range("an entry beyond the map");
  py::gil_scoped_release nogil;
  for (int64_t j = 0; j < k; ++j) {
    const float t0 = theta0[idx[j]];
    out[j] = codes[j] == 0 ? t0 : t0 + static_cast<float>(codes[j]) * step;
  }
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

// The rows holding an entry a peer is owed (as `owed`), in order, into rows (int64, room for n / features); returns
// (how many rows, how many owed entries). One pass over the map, no list of entries.
// Whether each of entries [0, len) is owed (owed_rows), in one branch-free loop the compiler vectorises.
inline void owed_flags(const uint32_t* __restrict codes, const int32_t* __restrict ccodes,
                       const uint32_t* __restrict shadow, const int32_t* __restrict shadow_c,
                       const uint8_t* __restrict unsure, int64_t len, uint8_t* __restrict owed) {
  for (int64_t j = 0; j < len; ++j)
    owed[j] = (codes[j] != shadow[j]) | (ccodes[j] != shadow_c[j]) | (unsure[j] != 0);
}

// owed_rows' loop: the entries' flags a block of rows at a time, then the rows holding one.
UDON_CLONES std::pair<int64_t, int64_t> owed_row_list(const uint32_t* codes, const int32_t* ccodes,
                                                      const uint32_t* shadow, const int32_t* shadow_c,
                                                      const uint8_t* unsure, int64_t n, int64_t features,
                                                      int64_t* rows) {
  const int64_t block = std::max<int64_t>(1, 4096 / features) * features;
  std::vector<uint8_t> owed(block);
  int64_t r = 0, k = 0;
  for (int64_t start = 0; start < n; start += block) {
    const int64_t len = std::min(block, n - start);
    owed_flags(codes + start, ccodes + start, shadow + start, shadow_c + start, unsure + start, len, owed.data());
    for (int64_t row = start / features, e = 0; e < len; ++row, e += features) {
      int64_t here = features == 2 ? owed[e] + owed[e + 1] : 0;  // the map's rows: no inner loop
      if (features != 2)
        for (int64_t j = 0; j < features; ++j) here += owed[e + j];
      rows[r] = row;
      r += here > 0;
      k += here;
    }
  }
  return {r, k};
}

std::pair<int64_t, int64_t> owed_rows(Array<uint32_t> codes_a, Array<int32_t> ccodes_a, Array<uint32_t> shadow_codes_a,
                                      Array<int32_t> shadow_ccodes_a, Array<bool> unsure_a, int64_t features,
                                      Array<int64_t> rows_a) {
  const int64_t n = codes_a.size();
  if (features < 1 || n % features) throw std::invalid_argument("the map must hold whole rows");
  check(ccodes_a, n, "counter codes");
  check(shadow_codes_a, n, "the shadow's codes");
  check(shadow_ccodes_a, n, "the shadow's counter codes");
  check(unsure_a, n, "unsure");
  check(rows_a, n / features, "rows");
  const uint32_t* codes = codes_a.data();
  const int32_t* ccodes = ccodes_a.data();
  const uint32_t* shadow = shadow_codes_a.data();
  const int32_t* shadow_c = shadow_ccodes_a.data();
  const bool* unsure = unsure_a.data();
  int64_t* rows = rows_a.mutable_data();
  py::gil_scoped_release nogil;
  return owed_row_list(codes, ccodes, shadow, shadow_c, reinterpret_cast<const uint8_t*>(unsure), n, features, rows);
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

UDON_CLONES void gather(const int64_t* __restrict rows, int64_t r, int64_t f, const uint32_t* __restrict values,
                        const int32_t* __restrict counts, uint32_t* __restrict idx, uint32_t* __restrict v,
                        int32_t* __restrict c) {
  if (f == 2) {  // the map's rows: one load of both entries
    for (int64_t i = 0; i < r; ++i) {
      const int64_t e = rows[i] * 2;
      idx[2 * i] = static_cast<uint32_t>(e), idx[2 * i + 1] = static_cast<uint32_t>(e + 1);
      v[2 * i] = values[e], v[2 * i + 1] = values[e + 1];
      c[2 * i] = counts[e], c[2 * i + 1] = counts[e + 1];
    }
    return;
  }
  for (int64_t i = 0, k = 0; i < r; ++i)
    for (int64_t j = 0; j < f; ++j, ++k) {
      const int64_t e = rows[i] * f + j;
      idx[k] = static_cast<uint32_t>(e);
      v[k] = values[e];
      c[k] = counts[e];
    }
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
  if (!all_below(rows, r, n_rows)) throw std::out_of_range("a row beyond the map");
  py::gil_scoped_release nogil;
  gather(rows, r, features, values, counts, idx, v, c);
}

// out_of_range(what) unless every one of the k indices is below n (mark's and settle's scatters).
void check_below(const uint32_t* idx, int64_t k, int64_t n, const char* what) {
  uint32_t top = 0;
  for (int64_t j = 0; j < k; ++j) top = std::max(top, idx[j]);
  if (k && int64_t{top} >= n) throw std::out_of_range(what);
}

// a[idx] = b[idx] = true, two neighbouring entries (a map row's two features) with one two-byte store each.
UDON_CLONES void mark_masks(const uint32_t* __restrict idx, int64_t k, bool* __restrict a, bool* __restrict b) {
  const uint8_t both[2] = {1, 1};
  int64_t j = 0;
  while (j + 1 < k) {
    const uint32_t e = idx[j];
    if (idx[j + 1] == e + 1) {
      std::memcpy(a + e, both, 2);
      std::memcpy(b + e, both, 2);
      j += 2;
    } else {
      a[e] = b[e] = true;
      j += 1;
    }
  }
  for (; j < k; ++j) a[idx[j]] = b[idx[j]] = true;
}

// a[idx] = b[idx] = true (the sender's bookkeeping of a message it forgets).
void mark(Array<uint32_t> idx_a, Array<bool> a_a, Array<bool> b_a) {
  const int64_t k = idx_a.size(), n = a_a.size();
  check(b_a, n, "the second mask");
  const uint32_t* idx = idx_a.data();
  bool* a = a_a.mutable_data();
  bool* b = b_a.mutable_data();
  check_below(idx, k, n, "an index beyond the masks");
  py::gil_scoped_release nogil;
  mark_masks(idx, k, a, b);
}

// What an ack takes of one pending message (sender.py's on_ack): settled[idx] = true and, when the peer applied it
// (`held`), its codes into the shadow and unsure[idx] = false.
void settle(Array<uint32_t> idx_a, Array<uint32_t> values_a, Array<int32_t> counts_a, bool held,
            Array<uint32_t> shadow_a, Array<int32_t> shadow_c_a, Array<bool> unsure_a, Array<bool> settled_a) {
  const int64_t k = idx_a.size(), n = shadow_a.size();
  check(values_a, k, "the message's codes");
  check(counts_a, k, "the message's counter codes");
  check(shadow_c_a, n, "the shadow's counter codes");
  check(unsure_a, n, "unsure");
  check(settled_a, n, "settled");
  const uint32_t* idx = idx_a.data();
  const uint32_t* values = values_a.data();
  const int32_t* counts = counts_a.data();
  uint32_t* shadow = shadow_a.mutable_data();
  int32_t* shadow_c = shadow_c_a.mutable_data();
  bool* unsure = unsure_a.mutable_data();
  bool* settled = settled_a.mutable_data();
  check_below(idx, k, n, "an index beyond the shadow");
  py::gil_scoped_release nogil;
  for (int64_t j = 0; j < k; ++j) {
    const uint32_t e = idx[j];
    settled[e] = true;
    if (held) {
      shadow[e] = values[j];
      shadow_c[e] = counts[j];
      unsure[e] = false;
    }
  }
}

// What a replica holds at a message's entries (receiver.py's screen): old_t[j] = theta[idx[j]], old_c[j] =
// counters[idx[j]] and old_w[j] = written[idx[j]] (0 without `written`), one pass. out_of_range for an entry beyond.
void held_at(Array<int64_t> idx_a, Array<float> theta_a, Array<int32_t> counters_a, Array<int64_t> written_a,
             Array<float> old_t_a, Array<int32_t> old_c_a, Array<int64_t> old_w_a) {
  const int64_t k = idx_a.size(), n = theta_a.size();
  const bool has_written = written_a.size() > 0;
  check(counters_a, n, "counters");
  if (has_written) check(written_a, n, "written");
  check(old_t_a, k, "old theta");
  check(old_c_a, k, "old counters");
  check(old_w_a, k, "old written");
  const int64_t* idx = idx_a.data();
  const float* theta = theta_a.data();
  const int32_t* counters = counters_a.data();
  const int64_t* written = has_written ? written_a.data() : nullptr;
  float* old_t = old_t_a.mutable_data();
  int32_t* old_c = old_c_a.mutable_data();
  int64_t* old_w = old_w_a.mutable_data();
  if (!all_below(idx, k, n)) throw std::out_of_range("an entry beyond the replica");
  py::gil_scoped_release nogil;
  for (int64_t j = 0; j < k; ++j) {
    const int64_t e = idx[j];
    old_t[j] = theta[e];
    old_c[j] = counters[e];
    old_w[j] = written ? written[e] : 0;
  }
}

// A message's entries into a replica (receiver.py's commit): theta[idx[j]] = t[j], counters[idx[j]] = c[j] and,
// with `written`, written[idx[j]] = version, one pass. out_of_range for an entry beyond.
void commit(Array<int64_t> idx_a, Array<float> t_a, Array<int32_t> c_a, int64_t version, Array<float> theta_a,
            Array<int32_t> counters_a, Array<int64_t> written_a) {
  const int64_t k = idx_a.size(), n = theta_a.size();
  const bool has_written = written_a.size() > 0;
  check(t_a, k, "theta");
  check(c_a, k, "counters");
  check(counters_a, n, "the replica's counters");
  if (has_written) check(written_a, n, "written");
  const int64_t* idx = idx_a.data();
  const float* t = t_a.data();
  const int32_t* c = c_a.data();
  float* theta = theta_a.mutable_data();
  int32_t* counters = counters_a.mutable_data();
  int64_t* written = has_written ? written_a.mutable_data() : nullptr;
  if (!all_below(idx, k, n)) throw std::out_of_range("an entry beyond the replica");
  py::gil_scoped_release nogil;
  for (int64_t j = 0; j < k; ++j) {
    const int64_t e = idx[j];
    theta[e] = t[j];
    counters[e] = c[j];
    if (written) written[e] = version;
  }
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "map whole-map passes (transport/codec/maps.py)";
  m.def("code_version", &code_version, "a map version on the value and counter lattices; 0 or what failed");
  m.def("lattice_at", &lattice_at, "a receiver's values of lattice codes at entries");
  m.def("owed", &owed, "the entries a peer is owed (and how far its copy is there); how many");
  m.def("owed_rows", &owed_rows, "the rows holding an owed entry; how many, and how many entries");
  m.def("mark", &mark, "set two masks at the indices");
  m.def("settle", &settle, "what an ack takes of one pending message into the shadow");
  m.def("rows_of", &rows_of, "the rows of sorted entries (and each row's sum of their weights); how many");
  m.def("gather_rows", &gather_rows, "the entries of rows and their codes");
  m.def("held_at", &held_at, "what a replica holds at entries");
  m.def("commit", &commit, "entries into a replica");
}
