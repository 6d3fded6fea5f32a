// The budget's whole-map passes in one pass each: the owed entries' priority, and the top k of them.
//
// Compiled on first use by udon_mesh/exchange/budget.py (udon_common/jit.py), which keeps the numpy/torch path as
// the reference and documents the formulas; this file follows its float32 arithmetic step for step (no FMA
// contraction), so both give the same bits:
//   - span: the smallest and largest u_sum_e = float32(u_i,e) + float32(u_j,e) over the map (Eq. 5's extremes);
//   - priority_of: p_k = |s_new (theta_e - theta_j,e) - s_old (held_k - theta_j,e)| * v_e (v: the level volumes,
//     when given; without weights p_k = dist_k * v_e), e = idx[k], s = W_ij / (W_ij + W_ji) with W =
//     clamp(float32(u) * eps + zeta, beta_l, beta_u) for our counters now (s_new) and as the peer holds them
//     (s_old), each pair with its own eps, zeta;
//   - count_around: how many priorities lie above a value and how many equal it (kth_largest's check);
//   - choose: the entries above the k-th largest priority, then the first `ties` equal to it, in index order.
// The GIL is released while the loops run.

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <utility>

namespace py = pybind11;

namespace {

template <typename T>
using Array = py::array_t<T, py::array::c_style>;  // exact dtype and layout: the caller converts

void check(const py::array& a, int64_t n, const char* what) {
  if (a.size() != n) throw std::invalid_argument(std::string(what) + " has the wrong length");
}

std::pair<float, float> span(Array<int32_t> ours_a, Array<int32_t> theirs_a) {
  const int64_t n = ours_a.size();
  const bool heard = theirs_a.size() > 0;  // empty: the peer observed nothing we know of (u_j = 0)
  if (heard) check(theirs_a, n, "their counters");
  if (n == 0) throw std::invalid_argument("no counters");
  const int32_t* ours = ours_a.data();
  const int32_t* theirs = theirs_a.data();
  py::gil_scoped_release nogil;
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
    if (weighs) {
      const float u_j = heard ? static_cast<float>(theirs[e]) : 0.0f;
      const float s_new = share(static_cast<float>(ours[e]), u_j, eps_new, zeta_new, beta_l, beta_u);
      const float s_old = share(static_cast<float>(held[e]), u_j, eps_old, zeta_old, beta_l, beta_u);
      const float t_j = peer_theta[e];
      p = std::fabs(s_new * (theta[e] - t_j) - s_old * (held_theta[j] - t_j));
    }
    out[j] = scaled ? p * volume[e] : p;
  }
}

std::pair<int64_t, int64_t> count_around(Array<float> prio_a, float value) {
  const int64_t k = prio_a.size();
  const float* prio = prio_a.data();
  py::gil_scoped_release nogil;
  int64_t above = 0, equal = 0;
  for (int64_t j = 0; j < k; ++j) {
    above += prio[j] > value;
    equal += prio[j] == value;
  }
  return {above, equal};
}

int64_t choose(Array<int64_t> idx_a, Array<float> prio_a, float kth, int64_t ties, Array<int64_t> out_a) {
  const int64_t k = idx_a.size(), room = out_a.size();
  check(prio_a, k, "priorities");
  const int64_t* idx = idx_a.data();
  const float* prio = prio_a.data();
  int64_t* out = out_a.mutable_data();
  py::gil_scoped_release nogil;
  int64_t m = 0, j = 0;
  for (; j < k && m < room && ties > 0; ++j) {  // while ties are still taken
    const bool tie = prio[j] == kth;
    ties -= tie;
    out[m] = idx[j];
    m += (prio[j] > kth) | tie;
  }
  for (; j < k && m < room; ++j) {  // then only the entries above
    out[m] = idx[j];
    m += prio[j] > kth;
  }
  return m;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "the byte budget's priority and selection (udon_mesh/exchange/budget.py)";
  m.def("span", &span, "smallest and largest summed counter");
  m.def("priority_of", &priority_of, "the owed entries' priorities");
  m.def("count_around", &count_around, "priorities above and equal to a value");
  m.def("choose", &choose, "the entries above the k-th largest priority and the first ties equal to it");
}
