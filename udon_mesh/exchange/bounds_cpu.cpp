// The plausibility screen's checks in one pass over a map message's K entries (bounds.py's `Bounds.screen`).
//
// Compiled on first use by udon_mesh/exchange/bounds.py (udon_common/jit.py), which keeps the numpy path as the
// reference (and as the path that clips, which an honest map never needs); this file follows its float64
// arithmetic step for step (no FMA contraction), so both reach the same verdicts:
//   - the largest |theta_k| (float32; NaN once any is NaN, as numpy's max, and NaN is not above theta_limit);
//   - below: a counter below zero or below the one we hold (a rejection);
//   - exact_t: every |theta_k - old_k| <= r_k * step + error + 1e-6 (r_k = max(version - written_k, 1), float64),
//     plus 2^-10 (|theta_k| + |old_k|) in float32 for float16 values; always true without a finite step;
//   - exact_c: every counter <= min(old_k + r_k * counts + counter_step, 2^31 - 1) (int64).
// The GIL is released while the loop runs.

#include "pybind_kernel.h"

#include <pybind11/stl.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <tuple>

namespace {

struct Limits {
  int64_t version, counts, cstep;
  double step, error;
  float fp16_error;
  bool clip_theta, f16;
};

struct Verdict {
  float top = 0.0f;
  bool below = false, exact_t = true, exact_c = true;
};

UDON_CLONES Verdict scan(const float* __restrict theta, const float* __restrict old_theta,
                         const int32_t* __restrict counters, const int32_t* __restrict old_counters,
                         const int64_t* __restrict written, int64_t k, const Limits& lim) {
  Verdict v;
  constexpr int64_t kMaxCounter = 2147483647;
  for (int64_t i = 0; i < k; ++i) {
    const float t = theta[i], o = old_theta[i], a = std::fabs(t);
    v.top = (a > v.top || std::isnan(a)) ? a : v.top;  // a NaN stays the maximum, as numpy's max
    const int32_t c = counters[i], oc = old_counters[i];
    v.below |= (c < 0) | (c < oc);
    const int64_t r = std::max<int64_t>(lim.version - written[i], 1);
    if (lim.clip_theta) {
      double allowed = static_cast<double>(r) * lim.step + lim.error + 1e-6;
      if (lim.f16) allowed += static_cast<double>(lim.fp16_error * (std::fabs(t) + std::fabs(o)));
      v.exact_t &= std::fabs(static_cast<double>(t) - static_cast<double>(o)) <= allowed;
    }
    v.exact_c &= c <= std::min(static_cast<int64_t>(oc) + r * lim.counts + lim.cstep, kMaxCounter);
  }
  return v;
}

// verdict: (largest |theta|, below, exact_t, exact_c) of K proposed entries against what the replica holds.
std::tuple<float, bool, bool, bool> verdict(Array<float> theta_a, Array<float> old_theta_a, Array<int32_t> counters_a,
                                          Array<int32_t> old_counters_a, Array<int64_t> written_a, int64_t version,
                                          double step, double error, bool f16, float fp16_error, int64_t counts,
                                          int64_t cstep) {
  const int64_t k = theta_a.size();
  check(old_theta_a, k, "old theta");
  check(counters_a, k, "counters");
  check(old_counters_a, k, "old counters");
  check(written_a, k, "old written");
  const Limits lim{version, counts, cstep, step, error, fp16_error, std::isfinite(step), f16};
  const float* theta = theta_a.data();
  const float* old_theta = old_theta_a.data();
  const int32_t* counters = counters_a.data();
  const int32_t* old_counters = old_counters_a.data();
  const int64_t* written = written_a.data();
  Verdict v;
  {
    py::gil_scoped_release nogil;
    v = scan(theta, old_theta, counters, old_counters, written, k, lim);
  }
  return {v.top, v.below, v.exact_t, v.exact_c};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "the plausibility screen's checks (udon_mesh/exchange/bounds.py)";
  m.def("verdict", &verdict, "largest |theta|, a counter below, theta and counters within their bounds");
}
