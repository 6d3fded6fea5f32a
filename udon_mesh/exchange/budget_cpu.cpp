// The budget's whole-map passes in one pass each: the owed entries' priority, and the top k of them.
//
// Compiled on first use by udon_mesh/exchange/budget.py (udon_common/jit.py), which keeps the numpy/torch path as
// the reference and documents the formulas; this file follows its float32 arithmetic step for step (no FMA
// contraction), so both give the same bits:
//   - span: the smallest and largest u_sum_e = float32(u_i,e) + float32(u_j,e) over the map (Eq. 5's extremes), in
//     int32 where every counter is below 2^23 (the float sums are then exact);
//   - priority_of: p_k = |s_new (theta_e - theta_j,e) - s_old (held_k - theta_j,e)| * v_e (v: the level volumes,
//     when given; without weights p_k = dist_k * v_e), e = idx[k], s = W_ij / (W_ij + W_ji) with W =
//     clamp(float32(u) * eps + zeta, beta_l, beta_u) for our counters now (s_new) and as the peer holds them
//     (s_old), each pair with its own eps, zeta;
//   - row_priorities: the owed entries (entries_cpu.cpp's `owed`), their priority_of and rows_of's per-row sums
//     in one pass over the map (lattice values), without a list of the owed entries;
//   - kth_largest: the k-th largest priority, exactly, and how many lie above it (budget.py's _kth_and_above);
//   - at_least: the entries whose priority reaches a value, with it (a kept ranking's rows);
//   - top: the k entries of the highest priority (above the k-th largest, then the first equal to it), in index
//     order.
// The GIL is released while the loops run.

#include "pybind_kernel.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace {

// span's pass in int32 (vectorised), exact where every counter lies in [0, 2^23): the sums are then below 2^24, so
// their float32 values are the ints' and so is their range. *exact: whether they all did.
UDON_CLONES std::pair<int32_t, int32_t> int_range(const int32_t* __restrict ours, const int32_t* __restrict theirs,
                                                  int64_t n, bool* exact) {
  int32_t lo = std::numeric_limits<int32_t>::max(), hi = std::numeric_limits<int32_t>::min();
  uint32_t bits = 0;  // any counter outside [0, 2^23) sets a bit from 2^23 up (a negative one, the sign)
  for (int64_t e = 0; e < n; ++e) {
    const uint32_t a = static_cast<uint32_t>(ours[e]), b = theirs ? static_cast<uint32_t>(theirs[e]) : 0u;
    bits |= a | b;
    const int32_t s = static_cast<int32_t>(a + b);
    lo = std::min(lo, s);
    hi = std::max(hi, s);
  }
  *exact = bits < (1u << 23);
  return {lo, hi};
}

std::pair<float, float> span(Array<int32_t> ours_a, Array<int32_t> theirs_a) {
  const int64_t n = ours_a.size();
  const bool heard = theirs_a.size() > 0;  // empty: the peer observed nothing we know of (u_j = 0)
  if (heard) check(theirs_a, n, "their counters");
  if (n == 0) throw std::invalid_argument("no counters");
  const int32_t* ours = ours_a.data();
  const int32_t* theirs = heard ? theirs_a.data() : nullptr;
  py::gil_scoped_release nogil;
  bool exact = false;
  const auto [lo_i, hi_i] = int_range(ours, theirs, n, &exact);
  if (exact) return {static_cast<float>(lo_i), static_cast<float>(hi_i)};
  float lo = static_cast<float>(ours[0]) + (heard ? static_cast<float>(theirs[0]) : 0.0f), hi = lo;
  for (int64_t e = 0; e < n; ++e) {
    const float s = static_cast<float>(ours[e]) + (heard ? static_cast<float>(theirs[e]) : 0.0f);
    lo = std::min(lo, s);
    hi = std::max(hi, s);
  }
  return {lo, hi};
}

inline float share(float u_i, float u_j, float eps, float zeta, float beta_l, float beta_u) {
  const float w_ij = std::min(std::max(u_i * eps + zeta, beta_l), beta_u);
  const float w_ji = std::min(std::max(u_j * eps + zeta, beta_l), beta_u);
  return w_ij / (w_ij + w_ji);
}

// How far the peer's Eq. (7) target c = s theta + (1 - s) t_j moves when it takes our theta and counter u_i in place
// of the q and u_h it holds of ours (u_j, t_j: its own counter and theta); the shares' scales of u_i and u_h apart.
inline float target_move(float theta, float q, float u_i, float u_h, float u_j, float t_j, float eps_new,
                         float zeta_new, float eps_old, float zeta_old, float beta_l, float beta_u) {
  const float s_new = share(u_i, u_j, eps_new, zeta_new, beta_l, beta_u);
  const float s_old = share(u_h, u_j, eps_old, zeta_old, beta_l, beta_u);
  return std::fabs(s_new * (theta - t_j) - s_old * (q - t_j));
}

void priority_of(Array<int64_t> idx_a, Array<float> dist_a, Array<float> held_theta_a, Array<float> volume_a,
                 bool weighs, Array<int32_t> ours_a, Array<float> theta_a, Array<int32_t> held_a,
                 Array<int32_t> theirs_a, Array<float> peer_theta_a, float eps_new, float zeta_new, float eps_old,
                 float zeta_old, float beta_l, float beta_u, Array<float> out_a) {
  const int64_t k = idx_a.size(), n = weighs ? ours_a.size() : volume_a.size();
  check(dist_a, k, "distances");
  check(held_theta_a, k, "held values");
  check(out_a, k, "the output");
  const bool scaled = volume_a.size() > 0, heard = theirs_a.size() > 0;
  if (scaled) check(volume_a, n, "volumes");
  if (weighs) {
    check(theta_a, n, "theta");
    check(held_a, n, "held counters");
    check(peer_theta_a, n, "the peer's theta");
    if (heard) check(theirs_a, n, "their counters");
  }
  const int64_t* idx = idx_a.data();
  const float* dist = dist_a.data();
  const float* held_theta = held_theta_a.data();
  const float* volume = volume_a.data();
  const int32_t* ours = ours_a.data();
  const float* theta = theta_a.data();
  const int32_t* held = held_a.data();
  const int32_t* theirs = theirs_a.data();
  const float* peer_theta = peer_theta_a.data();
  float* out = out_a.mutable_data();
  if (scaled || weighs)
    for (int64_t j = 0; j < k; ++j)
      if (idx[j] < 0 || idx[j] >= n) throw std::out_of_range("an owed entry beyond the map");
  py::gil_scoped_release nogil;
  for (int64_t j = 0; j < k; ++j) {
    const int64_t e = idx[j];
    float p = dist[j];
    if (weighs)
      p = target_move(theta[e], held_theta[j], static_cast<float>(ours[e]), static_cast<float>(held[e]),
                      heard ? static_cast<float>(theirs[e]) : 0.0f, peer_theta[e], eps_new, zeta_new, eps_old,
                      zeta_old, beta_l, beta_u);
    out[j] = scaled ? p * volume[e] : p;
  }
}

struct Priorities {  // row_priorities' inputs (see there)
  const uint32_t* codes;
  const int32_t* ccodes;
  const uint32_t* shadow;
  const int32_t* shadow_c;
  const bool* unsure;
  const float* theta0;
  const float* volume;
  const int32_t* ours;
  const int32_t* theirs;
  const float* peer_theta;
  float step;
  int64_t counter_step;
  float eps_new, zeta_new, eps_old, zeta_old, beta_l, beta_u;
};

struct Ranked {  // row_priorities' outputs
  int64_t* rows;
  float* sums;
  int64_t r, k;
};

// Entries [start, start + len)'s priority (priority_of) into p, 0 where not owed, and whether each is owed: one
// branch-free loop, so that the compiler can run it on vector lanes.
template <bool kWeighs, bool kHeard, bool kScaled>
inline void entry_priorities(const Priorities& in, int64_t start, int64_t len, float* __restrict p,
                             uint8_t* __restrict owed) {
  const uint32_t* __restrict codes = in.codes + start;
  const int32_t* __restrict ccodes = in.ccodes + start;
  const uint32_t* __restrict shadow = in.shadow + start;
  const int32_t* __restrict shadow_c = in.shadow_c + start;
  const uint8_t* __restrict unsure = reinterpret_cast<const uint8_t*>(in.unsure) + start;
  const float* __restrict theta0 = in.theta0 + start;
  const float* __restrict volume = kScaled ? in.volume + start : nullptr;  // arrays not given are empty
  const int32_t* __restrict ours = kWeighs ? in.ours + start : nullptr;
  const int32_t* __restrict theirs = kHeard ? in.theirs + start : nullptr;
  const float* __restrict peer_theta = kWeighs ? in.peer_theta + start : nullptr;
  const float step = in.step, eps_new = in.eps_new, zeta_new = in.zeta_new, eps_old = in.eps_old,
              zeta_old = in.zeta_old, beta_l = in.beta_l, beta_u = in.beta_u;
  const int64_t cstep = in.counter_step;
  for (int64_t j = 0; j < len; ++j) {
    const uint8_t o = (codes[j] != shadow[j]) | (ccodes[j] != shadow_c[j]) | (unsure[j] != 0);
    const int32_t ours_c = static_cast<int32_t>(codes[j]), held_c = static_cast<int32_t>(shadow[j]);
    const float ours_q = theta0[j] + static_cast<float>(ours_c) * step;
    const float held_q = theta0[j] + static_cast<float>(held_c) * step;
    const float theta = ours_c == 0 ? theta0[j] : ours_q;  // our value as receivers rebuild it (entries_cpu.cpp)
    const float q = held_c == 0 ? theta0[j] : held_q;      // what the peer holds
    float v = std::fabs(theta - q);
    if (kWeighs) {
      const float u_h = static_cast<float>(static_cast<int32_t>(shadow_c[j] * cstep));  // counters it holds
      v = target_move(theta, q, static_cast<float>(ours[j]), u_h, kHeard ? static_cast<float>(theirs[j]) : 0.0f,
                      peer_theta[j], eps_new, zeta_new, eps_old, zeta_old, beta_l, beta_u);
    }
    if (kScaled) v = v * volume[j];
    p[j] = o ? v : 0.0f;
    owed[j] = o;
  }
}

// Every row's summed priority from 0 (0 + p == p, so the sums are rows_of's), the rows with an owed entry kept; the
// entries' priorities a block of rows at a time.
template <bool kWeighs, bool kHeard, bool kScaled>
UDON_CLONES void rank_rows(const Priorities& in, int64_t n, int64_t features, Ranked& out) {
  const int64_t block = std::max<int64_t>(1, 2048 / features) * features;
  std::vector<float> p(block);
  std::vector<uint8_t> owed(block);
  int64_t r = 0, k = 0;
  for (int64_t start = 0; start < n; start += block) {
    const int64_t len = std::min(block, n - start);
    entry_priorities<kWeighs, kHeard, kScaled>(in, start, len, p.data(), owed.data());
    for (int64_t row = start / features, e = 0; e < len; ++row) {
      int64_t here = 0;
      float sum = 0.0f;
      for (int64_t j = 0; j < features; ++j, ++e) {
        sum += p[e];
        here += owed[e];
      }
      out.rows[r] = row;
      out.sums[r] = sum;
      r += here > 0;
      k += here;
    }
  }
  out.r = r, out.k = k;
}

// rows_of(owed, priority_of(...)) in one pass over the map, for the lattice coding: the entries a peer is owed
// (codes[e] != shadow[e], ccodes[e] != shadow_c[e] or unsure[e], as entries_cpu.cpp's `owed`), each one's
// priority as priority_of with theta and held rebuilt from the codes (theta0 + code x step, as the receivers do),
// the counters the peer holds from its counter codes (x counter_step) and dist = |theta[e] - held|, summed per row
// in index order into sums, the rows holding one into rows (room for n / features each). Returns (rows, owed
// entries).
std::pair<int64_t, int64_t> row_priorities(Array<uint32_t> codes_a, Array<int32_t> ccodes_a, Array<uint32_t> shadow_a,
                                           Array<int32_t> shadow_c_a, Array<bool> unsure_a, Array<float> theta0_a,
                                           float step, int64_t counter_step, int64_t features, Array<float> volume_a,
                                           bool weighs, Array<int32_t> ours_a, Array<int32_t> theirs_a,
                                           Array<float> peer_theta_a, float eps_new, float zeta_new, float eps_old,
                                           float zeta_old, float beta_l, float beta_u, Array<int64_t> rows_a,
                                           Array<float> sums_a) {
  const int64_t n = codes_a.size();
  if (features < 1 || n % features) throw std::invalid_argument("the map must hold whole rows");
  if (counter_step < 1) throw std::invalid_argument("the counter step must be >= 1");
  check(ccodes_a, n, "counter codes");
  check(shadow_a, n, "the shadow's codes");
  check(shadow_c_a, n, "the shadow's counter codes");
  check(unsure_a, n, "unsure");
  check(theta0_a, n, "theta0");
  check(rows_a, n / features, "rows");
  check(sums_a, n / features, "sums");
  const bool scaled = volume_a.size() > 0, heard = theirs_a.size() > 0;
  if (scaled) check(volume_a, n, "volumes");
  if (weighs) {
    check(ours_a, n, "our counters");
    check(peer_theta_a, n, "the peer's theta");
    if (heard) check(theirs_a, n, "their counters");
  }
  int64_t* rows = rows_a.mutable_data();
  float* sums = sums_a.mutable_data();
  const Priorities in{codes_a.data(),  ccodes_a.data(), shadow_a.data(), shadow_c_a.data(), unsure_a.data(),
                      theta0_a.data(), volume_a.data(), ours_a.data(),   theirs_a.data(),   peer_theta_a.data(),
                      step,            counter_step,    eps_new,         zeta_new,          eps_old,
                      zeta_old,        beta_l,          beta_u};
  py::gil_scoped_release nogil;
  Ranked out{rows, sums, 0, 0};
  if (weighs && heard && scaled)
    rank_rows<true, true, true>(in, n, features, out);
  else if (weighs && heard)
    rank_rows<true, true, false>(in, n, features, out);
  else if (weighs && scaled)
    rank_rows<true, false, true>(in, n, features, out);
  else if (weighs)
    rank_rows<true, false, false>(in, n, features, out);
  else if (scaled)
    rank_rows<false, false, true>(in, n, features, out);
  else
    rank_rows<false, false, false>(in, n, features, out);
  return {out.r, out.k};
}

// Appends to out the entries of prio[0, n) that `keep` holds: a chunk at a time into a small buffer without a branch
// per entry (priorities are scattered: a branch mispredicts), so only what is kept touches new memory.
template <class Keep>
void collect(const float* prio, int64_t n, Keep keep, std::vector<float>& out) {
  constexpr int64_t chunk = 4096;
  float buffer[chunk + 1];
  for (int64_t start = 0; start < n; start += chunk) {
    const int64_t end = std::min(n, start + chunk);
    int64_t kept = 0;
    for (int64_t j = start; j < end; ++j) {
      buffer[kept] = prio[j];
      kept += keep(prio[j]);
    }
    out.insert(out.end(), buffer, buffer + kept);
  }
}

// The k-th largest of prio[0, n) (1 <= k <= n) and how many lie above it, as budget.py's _kth_and_above, from two
// guesses taken from every (n / samples)-th priority: `lo` a little below the answer, `hi` a little above it. One
// count of both answers most calls (priorities take few values, so a guess is often the answer); else the answer is
// among the few entries between them (partitioned alone), above `hi`, or (a guess far off) below `lo`.
UDON_CLONES std::pair<float, int64_t> kth_above(const float* prio, int64_t n, int64_t k, int64_t samples) {
  const int64_t stride = std::max<int64_t>(1, n / std::max<int64_t>(samples, 1));
  const int64_t m = (n + stride - 1) / stride;
  std::vector<float> pool(static_cast<size_t>(m));
  for (int64_t i = 0; i < m; ++i) pool[i] = prio[i * stride];
  const double per = static_cast<double>(k) / static_cast<double>(stride);
  const int64_t rank_lo = std::min<int64_t>(m - 1, static_cast<int64_t>(1.05 * per + 3.0 * std::sqrt(per)));
  const int64_t rank_hi = std::clamp<int64_t>(static_cast<int64_t>(0.95 * per - 3.0 * std::sqrt(per)), 0, rank_lo);
  const auto at_lo = pool.begin() + (m - 1 - rank_lo), at_hi = pool.begin() + (m - 1 - rank_hi);
  std::nth_element(pool.begin(), at_lo, pool.end());
  const float lo = *at_lo;
  std::nth_element(at_lo, at_hi, pool.end());  // what follows at_lo is >= lo: hi's place among them is its place
  const float hi = *at_hi;
  int64_t above_lo = 0, equal_lo = 0, above_hi = 0, equal_hi = 0;
  for (int64_t start = 0; start < n; start += int64_t{1} << 24) {  // int32 counts a block: eight vector lanes
    const int64_t end = std::min(n, start + (int64_t{1} << 24));
    int32_t a_lo = 0, e_lo = 0, a_hi = 0, e_hi = 0;
    for (int64_t j = start; j < end; ++j) {
      a_lo += prio[j] > lo;
      e_lo += prio[j] == lo;
      a_hi += prio[j] > hi;
      e_hi += prio[j] == hi;
    }
    above_lo += a_lo, equal_lo += e_lo, above_hi += a_hi, equal_hi += e_hi;
  }
  if (above_hi < k && k <= above_hi + equal_hi) return {hi, above_hi};
  if (above_lo < k && k <= above_lo + equal_lo) return {lo, above_lo};
  int64_t base = 0;  // entries above the pool: the answer is the (k - base)-th largest in it
  pool.clear();
  if (k <= above_hi) {  // above hi
    pool.reserve(static_cast<size_t>(above_hi));
    collect(prio, n, [hi](float p) { return p > hi; }, pool);
  } else if (k <= above_lo) {  // strictly between lo and hi: usually a few entries
    base = above_hi + equal_hi;
    pool.reserve(static_cast<size_t>(above_lo - base));
    collect(prio, n, [lo, hi](float p) { return (p > lo) & (p < hi); }, pool);
  } else {  // below lo: the guess was far off; all of them
    pool.assign(prio, prio + n);
  }
  const int64_t at = static_cast<int64_t>(pool.size()) - (k - base);  // its place in ascending order
  std::nth_element(pool.begin(), pool.begin() + at, pool.end());
  const float kth = pool[at];
  int64_t over = base;  // the pool holds every entry above kth that base does not count
  for (const float p : pool) over += p > kth;
  return {kth, over};
}

std::pair<float, int64_t> kth_largest(Array<float> prio_a, int64_t k, int64_t samples) {
  const int64_t n = prio_a.size();
  if (k < 1 || k > n) throw std::invalid_argument("k must be in [1, the number of priorities]");
  const float* prio = prio_a.data();
  py::gil_scoped_release nogil;
  return kth_above(prio, n, k, samples);
}

// The k entries of idx (sorted int64 [K], 1 <= k < K) with the highest prio, ties to the lower index, in index
// order, into out (int64 [k]): those above the k-th largest, then the first equal to it.
void top(Array<int64_t> idx_a, Array<float> prio_a, int64_t k, int64_t samples, Array<int64_t> out_a) {
  const int64_t n = idx_a.size();
  check(prio_a, n, "priorities");
  check(out_a, k, "the output");
  if (k < 1 || k >= n) throw std::invalid_argument("k must be in [1, the number of entries)");
  const int64_t* idx = idx_a.data();
  const float* prio = prio_a.data();
  int64_t* out = out_a.mutable_data();
  py::gil_scoped_release nogil;
  const auto [kth, above] = kth_above(prio, n, k, samples);
  int64_t ties = k - above, m = 0, j = 0;
  for (; j < n && m < k && ties > 0; ++j) {  // while ties are still taken (no branches)
    const bool tie = prio[j] == kth;
    ties -= tie;
    out[m] = idx[j];
    m += (prio[j] > kth) | tie;
  }
  for (; j < n && m < k; ++j) {  // then only the entries above
    out[m] = idx[j];
    m += prio[j] > kth;
  }
}

// The entries of idx (int64 [K]) whose prio (float32 [K]) is at least `value`, with their priorities, in order, into
// out_idx and out_prio (room for K); returns how many (best_rows' cut, ties included).
int64_t at_least(Array<int64_t> idx_a, Array<float> prio_a, float value, Array<int64_t> out_idx_a,
                 Array<float> out_prio_a) {
  const int64_t n = idx_a.size();
  check(prio_a, n, "priorities");
  check(out_idx_a, n, "the output's entries");
  check(out_prio_a, n, "the output's priorities");
  const int64_t* idx = idx_a.data();
  const float* prio = prio_a.data();
  int64_t* out_idx = out_idx_a.mutable_data();
  float* out_prio = out_prio_a.mutable_data();
  py::gil_scoped_release nogil;
  int64_t m = 0;
  for (int64_t j = 0; j < n; ++j) {  // no branches: each written, kept by advancing past it
    out_idx[m] = idx[j];
    out_prio[m] = prio[j];
    m += prio[j] >= value;
  }
  return m;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "the byte budget's priority and selection (udon_mesh/exchange/budget.py)";
  m.def("span", &span, "smallest and largest summed counter");
  m.def("priority_of", &priority_of, "the owed entries' priorities");
  m.def("row_priorities", &row_priorities, "the owed rows and their summed priorities; how many, and entries");
  m.def("kth_largest", &kth_largest, "the k-th largest priority and how many lie above it");
  m.def("at_least", &at_least, "the entries whose priority is at least a value, with their priorities");
  m.def("top", &top, "the k entries of the highest priority, ties to the lower index, in index order");
}
