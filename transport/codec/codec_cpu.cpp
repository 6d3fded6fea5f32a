// Per-element passes of the map codec on the CPU: byte planes, row residuals, lattice codes, diffs of full maps.
//
// Compiled on first use by transport/codec/kernels.py (udon_mesh/jit.py: torch.utils.cpp_extension). The numpy
// methods of kernels.NumpyKernels are the reference: every function here returns bit for bit what its numpy
// twin returns (tests/test_codec_kernels.py), so a message does not depend on which backend wrote it. Layouts and
// rounding rules are those of docs/wire-format.md:
//   - a section of K values of s bytes is stored as s byte planes (byte b of value k at b * K + k, little endian);
//   - zigzag(r) = (r << 1) ^ (r >> 31) on int32, wrapping; index gaps gap_0 = e_0 + 1, gap_k = e_k - e_(k-1);
//   - row residuals: first the differences of feature-0 elements, then the others minus their row's feature-0
//     difference (0 when that element is not listed);
//   - lattice L(c) = float32(theta0 + float32(float32(c) * step)) (theta0 where c == 0), codes
//     rint(float32(theta - theta0) * float32(1 / step)) in float32, R(x) = clip(rint((double(x) - double(theta0))
//     / double(step)), -2^21, 2^21); counter codes floor((u + S / 2) / S) clipped to +-(2^31 - 1) / S.
// No FMA contraction and no fast-math (-ffp-contract=off), round-to-nearest-even as numpy's rint. Single-threaded:
// the codec runs next to the mapper on the same cores. Every function releases the GIL while it loops.

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

namespace py = pybind11;

// The element-wise lattice loops are built for AVX-512, AVX2 and baseline x86-64, picked at load time (as in
// udon_mesh/map/hashgrid_cpu.cpp), so one build vectorises them on any x86-64 CPU.
#if defined(__x86_64__) && defined(__has_attribute)
#if __has_attribute(target_clones)
#define UDON_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#endif
#endif
#ifndef UDON_CLONES
#define UDON_CLONES
#endif

namespace {

constexpr int64_t kMaxCode = int64_t(1) << 21;  // MAX_LATTICE_CODE (transport/codec/config.py)
constexpr int64_t kInt32Max = 2147483647;

// ---- argument checks: 1-D, C-contiguous, expected item size and length (no silent conversions) --------------

const void* data_of(const py::array& a, int64_t n, int itemsize, const char* name) {
  if (a.ndim() != 1 || (n >= 0 && a.shape(0) != n) || a.itemsize() != itemsize ||
      !(a.flags() & py::array::c_style)) {
    throw std::invalid_argument(std::string(name) + ": expected a contiguous 1-D array of " +
                                std::to_string(n) + " items of " + std::to_string(itemsize) + " bytes");
  }
  return a.data();
}

template <typename T>
const T* in(const py::array& a, int64_t n, const char* name) {
  return static_cast<const T*>(data_of(a, n, sizeof(T), name));
}

template <typename T>
T* inout(py::array& a, int64_t n, const char* name) {
  data_of(a, n, sizeof(T), name);
  if (!a.writeable()) throw std::invalid_argument(std::string(name) + ": must be writeable");
  return static_cast<T*>(a.mutable_data());
}

template <typename T>
py::array_t<T> out(int64_t n) {
  return py::array_t<T>(static_cast<py::ssize_t>(n));
}

// Outputs are allocated at their largest size and filled in one pass; then cut to the k items written (realloc:
// no copy, and pages never written were never touched).
template <typename T>
void shrink(py::array_t<T>& a, int64_t k) {
  a.resize(std::vector<py::ssize_t>{static_cast<py::ssize_t>(k)}, false);
}

// What a version changed, as commit / commit_onto / advance_* return it: indices, old and new theta and counters,
// allocated for `cap` elements and cut to the k kept. put() writes slot k; the caller advances k when it keeps it.
struct Changes {
  py::array_t<int64_t> idx;
  py::array_t<float> old_t;
  py::array_t<int32_t> old_c;
  py::array_t<float> new_t;
  py::array_t<int32_t> new_c;
  int64_t* pi;
  float *pot, *pnt;
  int32_t *poc, *pnc;

  explicit Changes(int64_t cap)
      : idx(out<int64_t>(cap)), old_t(out<float>(cap)), old_c(out<int32_t>(cap)), new_t(out<float>(cap)),
        new_c(out<int32_t>(cap)), pi(idx.mutable_data()), pot(old_t.mutable_data()), pnt(new_t.mutable_data()),
        poc(old_c.mutable_data()), pnc(new_c.mutable_data()) {}

  void put(int64_t k, int64_t e, float ot, int32_t oc, float nt, int32_t nc) {
    pi[k] = e, pot[k] = ot, poc[k] = oc, pnt[k] = nt, pnc[k] = nc;
  }

  // (0, indices, old theta, old counters, new theta, new counters, extra...), each cut to k (needs the GIL).
  template <typename... Extra>
  py::tuple result(int64_t k, Extra&&... extra) {
    shrink(idx, k), shrink(old_t, k), shrink(old_c, k), shrink(new_t, k), shrink(new_c, k);
    return py::make_tuple(0, idx, old_t, old_c, new_t, new_c, std::forward<Extra>(extra)...);
  }
};

// ---- element rules -------------------------------------------------------------------------------------------

inline uint32_t zigzag(int32_t r) { return (uint32_t(r) << 1) ^ uint32_t(r >> 31); }
inline int32_t unzigzag(uint32_t z) { return int32_t(z >> 1) ^ -int32_t(z & 1u); }
inline int32_t wrap_sub(int32_t a, int32_t b) { return int32_t(uint32_t(a) - uint32_t(b)); }
inline int32_t wrap_add(int32_t a, int32_t b) { return int32_t(uint32_t(a) + uint32_t(b)); }

inline uint32_t bits(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  return u;
}

// Round half to even, as numpy's rint, without a libm call (nearbyint saves and restores the FP environment):
// adding and subtracting 1.5 * 2^23 (2^52) rounds |x| < 2^22 (2^51) in the default rounding mode; larger values
// are integers already or beyond every lattice bound (the callers clip or refuse them), NaN stays NaN.
// (Both sides are computed before the choice, so the compiler may vectorise the select.)
inline float rint_f(float x) {
  const float y = (x + 12582912.0f) - 12582912.0f;
  return std::fabs(x) < 4194304.0f ? y : x;
}
inline double rint_d(double x) {
  const double y = (x + 6755399441055744.0) - 6755399441055744.0;
  return std::fabs(x) < 2251799813685248.0 ? y : x;
}

// R(q) = clip(rint((double(q) - double(t0)) / double(step)), +-2^21), as an int32. q and t0 are finite on every
// path (replicas and sender copies hold checked values); NaN would give 0. Written to vectorise: no branch.
inline int32_t recover32(float t0, float q, double step) {
  double r = rint_d((double(q) - double(t0)) / step);
  r = r == r ? r : 0.0;
  r = r < -double(kMaxCode) ? -double(kMaxCode) : r;
  r = r > double(kMaxCode) ? double(kMaxCode) : r;
  return int32_t(r);
}

inline float lattice_value32(float t0, int32_t code, float step) {
  const float v = t0 + float(code) * step;
  return code == 0 ? t0 : v;
}

// Counter-lattice codes floor((u + S / 2) / S), clipped to +-(2^31 - 1) / S, for one step S in [1, 2^20]. Integer
// division costs ~40 cycles, so: a shift when S is a power of two (the default 32), else a float64 division, which
// is exact here (|u + S / 2| < 2^32, so the rounding error of the quotient, <= 2^-21, stays below 1 / S, the
// distance of a non-integer quotient from the integers).
struct CounterLattice {
  int64_t step, half, lim;
  int shift = -1;  // log2(step) when step is a power of two
  explicit CounterLattice(int64_t s) : step(s), half(s / 2), lim(kInt32Max / s) {
    if ((s & (s - 1)) == 0) {
      shift = 0;
      while ((int64_t(1) << shift) < s) ++shift;
    }
  }
  int64_t code(int32_t u) const {
    const int64_t a = int64_t(u) + half;
    int64_t c = a >> (shift >= 0 ? shift : 0);
    if (shift < 0) {  // floor of the float64 quotient, without a libm call
      const double q = double(a) / double(step);
      c = int64_t(q);
      c -= double(c) > q;
    }
    return c < -lim ? -lim : c > lim ? lim : c;
  }
  // code() for a power-of-two step in int32 arithmetic: u = (u >> s) * S + (u & (S - 1)), so
  // floor((u + S / 2) / S) = (u >> s) + (((u & (S - 1)) + S / 2) >> s), with no overflow (it vectorises)
  int32_t code_pow2(int32_t u) const {
    const int32_t mask = int32_t(step - 1), h = int32_t(half), l = int32_t(lim);
    const int32_t c = (u >> shift) + (((u & mask) + h) >> shift);
    return c < -l ? -l : c > l ? l : c;
  }
};

// How a loop reads counters: as they are, on a power-of-two counter lattice, or on another counter lattice.
enum CounterMode { kPlain, kPow2, kOther };

template <int CM>
inline int32_t counter_code_of(const CounterLattice& cl, int32_t u) {
  if constexpr (CM == kPow2) return cl.code_pow2(u);
  return int32_t(cl.code(u));
}

inline int counter_mode(bool lattice, const CounterLattice& cl) {
  return !lattice ? kPlain : cl.shift >= 0 ? kPow2 : kOther;
}

// Byte planes, a block at a time: n values x go to (come from) items at..at+n of a section of k values. Each
// plane is one sequential stream (simple loops the compiler vectorises); element-at-a-time writes to all planes at
// once would keep a dozen streams open.
constexpr int64_t kBlock = 1024;  // elements per block: the block buffers stay in L1

inline void planes_put(uint8_t* sec, int64_t k, int64_t at, const uint32_t* x, int64_t n) {
  for (int b = 0; b < 4; ++b) {
    uint8_t* p = sec + b * k + at;
    const int shift = 8 * b;
    for (int64_t i = 0; i < n; ++i) p[i] = uint8_t(x[i] >> shift);
  }
}
inline void planes_put(uint8_t* sec, int64_t k, int64_t at, const uint16_t* x, int64_t n) {
  uint8_t *p0 = sec + at, *p1 = sec + k + at;
  for (int64_t i = 0; i < n; ++i) p0[i] = uint8_t(x[i]);
  for (int64_t i = 0; i < n; ++i) p1[i] = uint8_t(x[i] >> 8);
}
inline void planes_get(const uint8_t* sec, int64_t k, int64_t at, uint32_t* x, int64_t n) {
  const uint8_t *p0 = sec + at, *p1 = p0 + k, *p2 = p1 + k, *p3 = p2 + k;
  for (int64_t i = 0; i < n; ++i) {
    x[i] = uint32_t(p0[i]) | uint32_t(p1[i]) << 8 | uint32_t(p2[i]) << 16 | uint32_t(p3[i]) << 24;
  }
}
inline void planes_get(const uint8_t* sec, int64_t k, int64_t at, uint16_t* x, int64_t n) {
  const uint8_t *p0 = sec + at, *p1 = p0 + k;
  for (int64_t i = 0; i < n; ++i) x[i] = uint16_t(p0[i] | p1[i] << 8);
}

// Elements of feature 0 among idx[0..k).
inline int64_t count_first(const int64_t* idx, int64_t k, int64_t features) {
  int64_t n = 0;
  if ((features & (features - 1)) == 0) {
    const int64_t mask = features - 1;
    for (int64_t i = 0; i < k; ++i) n += (idx[i] & mask) == 0;
  } else {
    for (int64_t i = 0; i < k; ++i) n += idx[i] % features == 0;
  }
  return n;
}

// The row head of sorted elements: the feature-0 element of a row, if listed, is the latest feature-0 element
// seen before the row's others (the next multiple of F lies beyond the row), so one (index, d) pair is enough.
struct RowHead {
  int64_t e = -1;
  int32_t d = 0;
  int32_t of(int64_t row_start) const { return e == row_start ? d : 0; }
};

// ---- full maps -----------------------------------------------------------------------------------------------

// Sorted indices (int64) where a != b bit for bit (4-byte values) or ca != cb.
py::array_t<int64_t> changed(const py::array& a, const py::array& ca, const py::array& b, const py::array& cb) {
  const int64_t n = a.ndim() == 1 ? a.shape(0) : -1;
  const uint32_t* pa = in<uint32_t>(a, n, "a");
  const uint32_t* pb = in<uint32_t>(b, n, "b");
  const int32_t* pca = in<int32_t>(ca, n, "ca");
  const int32_t* pcb = in<int32_t>(cb, n, "cb");
  auto idx = out<int64_t>(n);
  int64_t* o = idx.mutable_data();
  int64_t k = 0;
  {
    py::gil_scoped_release release;
    for (int64_t e = 0; e < n; ++e) {
      o[k] = e;  // kept only where something differs
      k += (pa[e] != pb[e]) | (pca[e] != pcb[e]);
    }
  }
  shrink(idx, k);
  return idx;
}

// The elements of `idx` (all N when idx is None) where new_t / new_c differ from rep_t / rep_c (bits, counters):
// (status, indices, old theta, old counters, new theta, new counters), and rep_t / rep_c take the new values
// there. status 1: check_finite and a new value there is NaN/Inf; nothing is returned or changed then.
py::tuple commit(py::array rep_t, py::array rep_c, const py::object& idx_obj, const py::array& new_t,
                 const py::array& new_c, bool check_finite) {
  const int64_t n = rep_t.ndim() == 1 ? rep_t.shape(0) : -1;
  float* rt = inout<float>(rep_t, n, "rep_t");
  int32_t* rc = inout<int32_t>(rep_c, n, "rep_c");
  const bool all = idx_obj.is_none();
  const py::array idx_a = all ? py::array(out<int64_t>(0)) : idx_obj.cast<py::array>();
  const int64_t m = all ? n : (idx_a.ndim() == 1 ? idx_a.shape(0) : -1);
  const int64_t* idx = all ? nullptr : in<int64_t>(idx_a, m, "idx");
  const float* nt = in<float>(new_t, m, "new_t");
  const int32_t* nc = in<int32_t>(new_c, m, "new_c");
  Changes ch(m);
  int64_t k = 0;
  bool bad = false;
  {
    py::gil_scoped_release release;
    if (!all) {
      for (int64_t i = 0; i < m; ++i) {
        if (idx[i] < 0 || idx[i] >= n) throw std::out_of_range("idx beyond the map");
      }
    }
    for (int64_t i = 0; i < m; ++i) {  // every element is written at k, and kept when it moved (no branch)
      const int64_t e = all ? i : idx[i];
      const bool moved = (bits(rt[e]) != bits(nt[i])) | (rc[e] != nc[i]);
      bad |= moved & check_finite & !std::isfinite(nt[i]);
      ch.put(k, e, rt[e], rc[e], nt[i], nc[i]);
      k += moved;
    }
    if (!bad) {
      for (int64_t j = 0; j < k; ++j) rt[ch.pi[j]] = ch.pnt[j], rc[ch.pi[j]] = ch.pnc[j];
    }
  }
  if (bad) return py::make_tuple(1, py::none(), py::none(), py::none(), py::none(), py::none());
  return ch.result(k);
}

// commit for the version that is base_t / base_c (full maps) everywhere but idx (sorted), where it is new_t /
// new_c: one pass over the map, no union of indices built. Returns what commit returns (status always 0).
py::tuple commit_onto(py::array rep_t, py::array rep_c, const py::array& base_t, const py::array& base_c,
                      const py::array& idx_a, const py::array& new_t, const py::array& new_c) {
  const int64_t n = rep_t.ndim() == 1 ? rep_t.shape(0) : -1;
  float* rt = inout<float>(rep_t, n, "rep_t");
  int32_t* rc = inout<int32_t>(rep_c, n, "rep_c");
  const float* bt = in<float>(base_t, n, "base_t");
  const int32_t* bc = in<int32_t>(base_c, n, "base_c");
  const int64_t m = idx_a.ndim() == 1 ? idx_a.shape(0) : -1;
  const int64_t* idx = in<int64_t>(idx_a, m, "idx");
  const float* nt = in<float>(new_t, m, "new_t");
  const int32_t* nc = in<int32_t>(new_c, m, "new_c");
  Changes ch(n);
  int64_t k = 0;
  {
    py::gil_scoped_release release;
    for (int64_t i = 0; i < m; ++i) {
      if (idx[i] < 0 || idx[i] >= n || (i > 0 && idx[i] <= idx[i - 1])) throw std::invalid_argument("idx unsorted");
    }
    int64_t p = 0;
    for (int64_t e = 0; e < n; ++e) {
      float vt = bt[e];
      int32_t vc = bc[e];
      if (p < m && idx[p] == e) vt = nt[p], vc = nc[p], ++p;
      ch.put(k, e, rt[e], rc[e], vt, vc);
      k += (bits(rt[e]) != bits(vt)) | (rc[e] != vc);
    }
    for (int64_t j = 0; j < k; ++j) rt[ch.pi[j]] = ch.pnt[j], rc[ch.pi[j]] = ch.pnc[j];
  }
  return ch.result(k);
}

// One block of advance_lattice: codes, counters and values of the new version and whether each moved; false if
// a code is beyond 2^21 or NaN.
struct AdvanceBlock {
  int32_t code[kBlock], count[kBlock];
  float value[kBlock];
  int32_t moved[kBlock];
};

template <int CM>
inline bool advance_block_t(const float* t, const float* t0, const int32_t* c_in, const int32_t* ck, const int32_t* cc,
                            float inv_step, float step, const CounterLattice& cl, AdvanceBlock& b, int64_t n) {
  const float lim = float(kMaxCode);
  const int32_t s = int32_t(cl.step);
  int32_t bad = 0;  // (int32 masks throughout, no bools: the loop vectorises)
  for (int64_t j = 0; j < n; ++j) {
    const float r = rint_f((t[j] - t0[j]) * inv_step);
    const int32_t in_range = std::fabs(r) <= lim ? -1 : 0;  // 0 for NaN too
    bad |= ~in_range;
    const int32_t code = int32_t(in_range ? r : 0.0f);
    int32_t count = c_in[j];
    if constexpr (CM != kPlain) count = counter_code_of<CM>(cl, count) * s;
    b.code[j] = code, b.count[j] = count, b.value[j] = lattice_value32(t0[j], code, step);
    b.moved[j] = (code ^ ck[j]) | (count ^ cc[j]);  // nonzero: moved
  }
  return bad == 0;
}
UDON_CLONES bool advance_block_plain(const float* t, const float* t0, const int32_t* c_in, const int32_t* ck,
                                     const int32_t* cc, float inv_step, float step, const CounterLattice& cl,
                                     AdvanceBlock& b, int64_t n) {
  return advance_block_t<kPlain>(t, t0, c_in, ck, cc, inv_step, step, cl, b, n);
}
UDON_CLONES bool advance_block_pow2(const float* t, const float* t0, const int32_t* c_in, const int32_t* ck,
                                    const int32_t* cc, float inv_step, float step, const CounterLattice& cl,
                                    AdvanceBlock& b, int64_t n) {
  return advance_block_t<kPow2>(t, t0, c_in, ck, cc, inv_step, step, cl, b, n);
}
bool advance_block(const float* t, const float* t0, const int32_t* c_in, const int32_t* ck, const int32_t* cc,
                   float inv_step, float step, const CounterLattice& cl, int cm, AdvanceBlock& b, int64_t n) {
  if (cm == kPlain) return advance_block_plain(t, t0, c_in, ck, cc, inv_step, step, cl, b, n);
  if (cm == kPow2) return advance_block_pow2(t, t0, c_in, ck, cc, inv_step, step, cl, b, n);
  return advance_block_t<kOther>(t, t0, c_in, ck, cc, inv_step, step, cl, b, n);
}

// A sender's new version on the lattice: codes of t, counters of c on the counter lattice (counter_step > 1),
// compared with the current codes / counters. (status, indices, old theta, old counters, new theta, new counters,
// step codes = old code - new code or None) for the elements that moved; cur_* take the new version there.
// status 1: some |code| > 2^21 or NaN (the version cannot go on the lattice); nothing is changed then.
py::tuple advance_lattice(py::array cur_t, py::array cur_c, py::array cur_codes, const py::array& t,
                          const py::array& c_in, const py::array& t0, float inv_step, float step,
                          int64_t counter_step, bool step_codes) {
  const int64_t n = cur_t.ndim() == 1 ? cur_t.shape(0) : -1;
  float* ct = inout<float>(cur_t, n, "cur_t");
  int32_t* cc = inout<int32_t>(cur_c, n, "cur_c");
  int32_t* ck = inout<int32_t>(cur_codes, n, "cur_codes");
  const float* pt = in<float>(t, n, "t");
  const int32_t* pc = in<int32_t>(c_in, n, "c");
  const float* p0 = in<float>(t0, n, "t0");
  const CounterLattice cl(counter_step > 1 ? counter_step : 1);
  Changes ch(n);
  auto o_sc = out<int32_t>(step_codes ? n : 0);
  std::unique_ptr<int32_t[]> new_codes(new int32_t[n > 0 ? n : 1]);  // for the update after the last check
  int32_t* psc = o_sc.mutable_data();
  int32_t* pk = new_codes.get();
  int64_t k = 0;
  bool ok = true;
  {
    py::gil_scoped_release release;
    AdvanceBlock b;
    const int cm = counter_mode(counter_step > 1, cl);
    for (int64_t s0 = 0; s0 < n && ok; s0 += kBlock) {
      const int64_t nb = std::min(kBlock, n - s0);
      ok = advance_block(pt + s0, p0 + s0, pc + s0, ck + s0, cc + s0, inv_step, step, cl, cm, b, nb);
      for (int64_t j = 0; j < nb; ++j) {  // every element is written at k, and kept when it moved (no branch)
        const int64_t e = s0 + j;
        ch.put(k, e, ct[e], cc[e], b.value[j], b.count[j]);
        if (step_codes) psc[k] = ck[e] - b.code[j];
        pk[k] = b.code[j];
        k += b.moved[j] != 0;
      }
    }
    if (ok) {
      for (int64_t j = 0; j < k; ++j) ck[ch.pi[j]] = pk[j], ct[ch.pi[j]] = ch.pnt[j], cc[ch.pi[j]] = ch.pnc[j];
    }
  }
  if (!ok) return py::make_tuple(1, py::none(), py::none(), py::none(), py::none(), py::none(), py::none());
  if (step_codes) shrink(o_sc, k);
  return ch.result(k, step_codes ? py::object(o_sc) : py::none());
}

// float32 -> float16 bits as numpy's astype (IEEE round to nearest even, subnormals, overflow to Inf); NaN gives a
// quiet NaN (its payload is not numpy's, but every caller refuses non-finite codes).
inline uint16_t half_of(float f) {
  const uint32_t x = bits(f), sign = (x >> 16) & 0x8000u, ax = x & 0x7fffffffu;
  if (ax >= 0x7f800000u) return uint16_t(sign | (ax > 0x7f800000u ? 0x7e00u : 0x7c00u));
  if (ax >= 0x477ff000u) return uint16_t(sign | 0x7c00u);  // >= 65520 rounds to Inf
  if (ax < 0x38800000u) {  // below 2^-14: a subnormal half, m * 2^-24 (scaling by 2^24 is exact)
    float v;
    std::memcpy(&v, &ax, 4);
    return uint16_t(sign | uint32_t(rint_f(v * 16777216.0f)));  // 1024 is the smallest normal, as it should be
  }
  const uint32_t m = ax & 0x7fffffu;
  uint32_t h = (((ax >> 23) - 112u) << 10) | (m >> 13);
  const uint32_t rest = m & 0x1fffu;
  h += (rest > 0x1000u) | ((rest == 0x1000u) & (h & 1u));  // a carry into the exponent is right, up to Inf
  return uint16_t(sign | h);
}

inline float float_of_half(uint16_t h) {  // exact
  const uint32_t sign = uint32_t(h & 0x8000u) << 16, e = (h >> 10) & 0x1fu, m = h & 0x3ffu;
  if (e == 0) {
    const float v = float(m) * 5.9604644775390625e-08f;  // m * 2^-24
    return sign ? -v : v;
  }
  const uint32_t x = sign | (e == 31 ? 0x7f800000u | (m << 13) : ((e + 112u) << 23) | (m << 13));
  float v;
  std::memcpy(&v, &x, 4);
  return v;
}

// A sender's new version in fp16 mode, where its input moved (bits or counter) against the last input tin:
// h = float16(t - t0), theta = t0 + float32(h) (t0 where h is 0). (status, indices, old theta, old counters, new
// theta, new counters, h) for those elements; cur_t / cur_c / cur_h / tin take the new version there. status 1:
// some h is not finite there (that version goes another way); nothing is changed then.
py::tuple advance_fp16(py::array cur_t, py::array cur_c, py::array cur_h, py::array tin, const py::array& t,
                       const py::array& c, const py::array& t0) {
  const int64_t n = cur_t.ndim() == 1 ? cur_t.shape(0) : -1;
  float* ct = inout<float>(cur_t, n, "cur_t");
  int32_t* cc = inout<int32_t>(cur_c, n, "cur_c");
  uint16_t* ch = inout<uint16_t>(cur_h, n, "cur_h");
  float* ti = inout<float>(tin, n, "tin");
  const float* pt = in<float>(t, n, "t");
  const int32_t* pc = in<int32_t>(c, n, "c");
  const float* p0 = in<float>(t0, n, "t0");
  Changes changes(n);
  auto o_h = out<uint16_t>(n);
  uint16_t* ph = o_h.mutable_data();
  int64_t k = 0;
  bool ok = true;
  {
    py::gil_scoped_release release;
    for (int64_t e = 0; e < n; ++e) {
      if ((bits(pt[e]) == bits(ti[e])) & (pc[e] == cc[e])) continue;
      const uint16_t h = half_of(pt[e] - p0[e]);
      if ((h & 0x7c00u) == 0x7c00u) {  // Inf or NaN
        ok = false;
        break;
      }
      const float q = (h & 0x7fffu) == 0 ? p0[e] : p0[e] + float_of_half(h);
      changes.put(k, e, ct[e], cc[e], q, pc[e]);
      ph[k] = h;
      ++k;
    }
    if (ok) {
      for (int64_t j = 0; j < k; ++j) {
        const int64_t e = changes.pi[j];
        ct[e] = changes.pnt[j], cc[e] = changes.pnc[j], ch[e] = ph[j], ti[e] = pt[e];
      }
    }
  }
  if (!ok) return py::make_tuple(1, py::none(), py::none(), py::none(), py::none(), py::none(), py::none());
  shrink(o_h, k);
  return changes.result(k, o_h);
}

// ---- payload sections ------------------------------------------------------------------------------------------

// gaps ‖ values ‖ zigzag(counter residuals), each as byte planes (uint8 [K * (8 + s)]). Element i is idx[i]; the
// value and counter arrays hold it at position i, or at idx[i] when `gather` (then they are full maps).
//   values: s = its item size (2 or 4); with values_base (int32): zigzag(values - values_base) (lattice-code
//   differences, wrapping); else zigzag(values) when zigzag_values (int32), else the raw bits.
//   counters: d = code(c_new) - code(c_base) when counter_step > 1, else c_new - c_base (int32, wrapping); row
//   residuals of d when `rows`, else d.
enum ValueMode { kRaw2, kRaw4, kZigzag, kZigzagDiff };

struct PackArgs {
  const int64_t* idx;  // element indices [K]
  int64_t k, src, features, counter_step;
  const void* values;
  const int32_t *values_base, *c_new, *c_base;
  bool rows;
  uint8_t* out;
  const int64_t* pos = nullptr;  // Source == kAt: where element i's values are
};

// Where element i's values are: at i, at its index (full maps), or at pos[i].
enum Source { kOwn, kGather, kAt };

template <int Src, int VM>
bool pack_impl(const PackArgs& a) {  // false: an index beyond the full maps
  using V = typename std::conditional<VM == kRaw2, uint16_t, uint32_t>::type;
  constexpr int64_t vb = sizeof(V);
  const int64_t k = a.k, F = a.features;
  const int64_t* idx = a.idx;
  const V* pv = static_cast<const V*>(a.values);
  const int32_t *cn = a.c_new, *cb = a.c_base, *pvb = a.values_base;
  const CounterLattice cl(a.counter_step > 1 ? a.counter_step : 1);
  const bool lat = a.counter_step > 1;
  uint8_t *gs = a.out, *vs = a.out + 4 * k, *cs = a.out + (4 + vb) * k;
  const bool pow2 = (F & (F - 1)) == 0;
  uint32_t gaps[kBlock], res0[kBlock], res1[kBlock];
  V vals[kBlock];
  int64_t prev = -1, p0 = 0, p1 = a.rows ? count_first(idx, k, F) : 0;
  RowHead head;
  for (int64_t s0 = 0; s0 < k; s0 += kBlock) {
    const int64_t nb = std::min(kBlock, k - s0);
    int64_t n0 = 0, n1 = 0;
    for (int64_t j = 0; j < nb; ++j) {
      const int64_t i = s0 + j, e = idx[i];
      const int64_t s = Src == kGather ? e : Src == kAt ? a.pos[i] : i;
      if (Src != kOwn && uint64_t(s) >= uint64_t(a.src)) return false;
      gaps[j] = uint32_t(e - prev);
      prev = e;
      if constexpr (VM == kZigzagDiff) {
        vals[j] = zigzag(wrap_sub(int32_t(pv[s]), pvb[s]));
      } else if constexpr (VM == kZigzag) {
        vals[j] = zigzag(int32_t(pv[s]));
      } else {
        vals[j] = pv[s];
      }
      const int32_t d = lat ? int32_t(cl.code(cn[s]) - cl.code(cb[s])) : wrap_sub(cn[s], cb[s]);
      if (!a.rows) {
        res0[n0++] = zigzag(d);
        continue;
      }
      const int64_t f = pow2 ? (e & (F - 1)) : e % F;
      if (f == 0) {
        res0[n0++] = zigzag(d);
        head.e = e, head.d = d;
      } else {
        res1[n1++] = zigzag(wrap_sub(d, head.of(e - f)));
      }
    }
    planes_put(gs, k, s0, gaps, nb);
    planes_put(vs, k, s0, vals, nb);
    if (a.rows) {
      planes_put(cs, k, p0, res0, n0);
      planes_put(cs, k, p1, res1, n1);
      p0 += n0, p1 += n1;
    } else {
      planes_put(cs, k, s0, res0, nb);
    }
  }
  return true;
}

py::array_t<uint8_t> pack(const py::array& idx_a, const py::array& values, const py::object& values_base,
                          bool zigzag_values, const py::array& c_new, const py::array& c_base, int64_t counter_step,
                          int64_t features, bool rows, bool gather, const py::object& positions) {
  const bool at = !positions.is_none();
  if (at && gather) throw std::invalid_argument("positions or gather, not both");
  const py::array pos_a = at ? positions.cast<py::array>() : py::array(out<int64_t>(0));
  const int64_t n_idx = idx_a.ndim() == 1 ? idx_a.shape(0) : -1;
  const int64_t k = at ? (pos_a.ndim() == 1 ? pos_a.shape(0) : -1) : n_idx;
  if (values.ndim() != 1 || c_new.ndim() != 1 || c_base.ndim() != 1) throw std::invalid_argument("1-D arrays");
  const int64_t src = gather ? values.shape(0) : n_idx;
  const int64_t* pos = at ? in<int64_t>(pos_a, k, "positions") : nullptr;
  std::vector<int64_t> selected;  // the listed elements' indices, with positions
  const int64_t* idx = in<int64_t>(idx_a, n_idx, "idx");
  if (at) {
    selected.resize(k);
    for (int64_t i = 0; i < k; ++i) {
      if (uint64_t(pos[i]) >= uint64_t(n_idx)) throw std::out_of_range("positions beyond idx");
      selected[i] = idx[pos[i]];
    }
    idx = selected.data();
  }
  const int vb = int(values.itemsize());
  if (vb != 2 && vb != 4) throw std::invalid_argument("values: 2- or 4-byte items");
  const bool with_base = !values_base.is_none();
  if ((with_base || zigzag_values) && vb != 4) throw std::invalid_argument("zigzag values need 4-byte items");
  if (features < 1 || counter_step < 1) throw std::invalid_argument("features and counter_step >= 1");
  const py::array base_a = with_base ? values_base.cast<py::array>() : py::array(out<int32_t>(0));
  PackArgs a{idx, k, src, features, counter_step, data_of(values, src, vb, "values"),
             with_base ? in<int32_t>(base_a, src, "values_base") : nullptr, in<int32_t>(c_new, src, "c_new"),
             in<int32_t>(c_base, src, "c_base"), rows, nullptr, pos};
  auto result = out<uint8_t>(k * (8 + vb));
  a.out = result.mutable_data();
  const int vm = vb == 2 ? kRaw2 : with_base ? kZigzagDiff : zigzag_values ? kZigzag : kRaw4;
  bool ok;
  {
    py::gil_scoped_release release;
    switch (vm + 4 * (gather ? kGather : at ? kAt : kOwn)) {
      case kRaw2: ok = pack_impl<kOwn, kRaw2>(a); break;
      case kRaw4: ok = pack_impl<kOwn, kRaw4>(a); break;
      case kZigzag: ok = pack_impl<kOwn, kZigzag>(a); break;
      case kZigzagDiff: ok = pack_impl<kOwn, kZigzagDiff>(a); break;
      case 4 + kRaw2: ok = pack_impl<kGather, kRaw2>(a); break;
      case 4 + kRaw4: ok = pack_impl<kGather, kRaw4>(a); break;
      case 4 + kZigzag: ok = pack_impl<kGather, kZigzag>(a); break;
      case 4 + kZigzagDiff: ok = pack_impl<kGather, kZigzagDiff>(a); break;
      case 8 + kRaw2: ok = pack_impl<kAt, kRaw2>(a); break;
      case 8 + kRaw4: ok = pack_impl<kAt, kRaw4>(a); break;
      case 8 + kZigzag: ok = pack_impl<kAt, kZigzag>(a); break;
      default: ok = pack_impl<kAt, kZigzagDiff>(a); break;
    }
  }
  if (!ok) throw std::out_of_range("idx beyond the full maps");
  return result;
}

// Inverse of pack: (status, idx int64 [K], values (uint32 or uint16 bits) [K], d int32 [K]) from raw sections.
// status 1: a gap of 0 (index_order); 2: the last index >= n (index_range); then only idx (status 2) is given.
template <typename V>
void unpack_rest(const uint8_t* r, const int64_t* idx, int64_t k, int64_t F, bool rows, V* values, int32_t* d) {
  constexpr int64_t vb = sizeof(V);
  const uint8_t *vs = r + 4 * k, *cs = r + (4 + vb) * k;
  const bool pow2 = (F & (F - 1)) == 0;
  uint32_t res0[kBlock], res1[kBlock];
  int64_t p0 = 0, p1 = rows ? count_first(idx, k, F) : 0;
  RowHead head;
  for (int64_t s0 = 0; s0 < k; s0 += kBlock) {
    const int64_t nb = std::min(kBlock, k - s0);
    planes_get(vs, k, s0, values + s0, nb);
    if (!rows) {
      planes_get(cs, k, s0, res0, nb);
      for (int64_t j = 0; j < nb; ++j) d[s0 + j] = unzigzag(res0[j]);
      continue;
    }
    const int64_t n0 = count_first(idx + s0, nb, F);
    planes_get(cs, k, p0, res0, n0);
    planes_get(cs, k, p1, res1, nb - n0);
    p0 += n0, p1 += nb - n0;
    int64_t a = 0, b = 0;
    for (int64_t j = 0; j < nb; ++j) {
      const int64_t e = idx[s0 + j], f = pow2 ? (e & (F - 1)) : e % F;
      if (f == 0) {
        d[s0 + j] = unzigzag(res0[a++]);
        head.e = e, head.d = d[s0 + j];
      } else {
        d[s0 + j] = wrap_add(unzigzag(res1[b++]), head.of(e - f));
      }
    }
  }
}

py::tuple unpack(const py::array& raw, int64_t k, int64_t vb, int64_t features, bool rows, int64_t n) {
  if (vb != 2 && vb != 4) throw std::invalid_argument("values: 2- or 4-byte items");
  if (features < 1 || k < 0) throw std::invalid_argument("features >= 1, k >= 0");
  const uint8_t* r = in<uint8_t>(raw, k * (8 + vb), "raw");
  auto o_idx = out<int64_t>(k);
  int64_t* idx = o_idx.mutable_data();
  int status = 0;
  {
    py::gil_scoped_release release;
    uint32_t gaps[kBlock];
    int64_t sum = -1;
    bool zero = false;
    for (int64_t s0 = 0; s0 < k; s0 += kBlock) {
      const int64_t nb = std::min(kBlock, k - s0);
      planes_get(r, k, s0, gaps, nb);
      for (int64_t j = 0; j < nb; ++j) {
        zero |= gaps[j] == 0;
        sum += gaps[j];
        idx[s0 + j] = sum;
      }
    }
    status = zero ? 1 : (k > 0 && idx[k - 1] >= n) ? 2 : 0;
  }
  if (status) return py::make_tuple(status, status == 2 ? py::object(o_idx) : py::none(), py::none(), py::none());
  py::array values = vb == 4 ? py::array(out<uint32_t>(k)) : py::array(out<uint16_t>(k));
  auto o_d = out<int32_t>(k);
  void* pv = values.mutable_data();
  int32_t* d = o_d.mutable_data();
  {
    py::gil_scoped_release release;
    if (vb == 4) {
      unpack_rest(r, idx, k, features, rows, static_cast<uint32_t*>(pv), d);
    } else {
      unpack_rest(r, idx, k, features, rows, static_cast<uint16_t*>(pv), d);
    }
  }
  return py::make_tuple(0, o_idx, values, o_d);
}

// A receiver's new values at idx [K] from the base (base_t / base_c at base_idx[i]) and the decoded sections:
// theta = L(R(base) + unzigzag(coded)) with `lattice`, else the float32 bits of coded; counters
// S * (code(base) + d) with `counter_lattice` (S = counter_step), else base + d (int32, wrapping).
// (status, theta float32 [K], counters int32 [K]); status 1: a lattice code beyond 2^21, 2: a counter code beyond
// (2^31 - 1) / S (in that order, as the numpy path checks them); the arrays are None then.
// reconstruct's loop on one block, its inputs gathered (theta0, base theta and counters at each element): bit 0
// of the result: a lattice code beyond 2^21, bit 1: a counter code beyond the range.
template <bool Lattice, int CM>
inline int reconstruct_t(const float* z, const float* bt, const int32_t* bc, const uint32_t* pc, const int32_t* pd,
                         float step, const CounterLattice& cl, float* ot, int32_t* oc, int64_t n) {
  const double ds = step;
  const int32_t lim = int32_t(cl.lim), s = int32_t(cl.step);
  int32_t bad_value = 0, bad_counter = 0;
  for (int64_t i = 0; i < n; ++i) {
    if constexpr (Lattice) {  // |difference| > 2^23 is beyond the range whatever the base: clamped, no overflow
      int32_t d = unzigzag(pc[i]);
      d = d < -(1 << 23) ? -(1 << 23) : d > (1 << 23) ? (1 << 23) : d;
      const int32_t code = recover32(z[i], bt[i], ds) + d;
      bad_value |= (code > kMaxCode ? 1 : 0) | (code < -kMaxCode ? 1 : 0);
      ot[i] = lattice_value32(z[i], code, step);
    } else {
      std::memcpy(ot + i, pc + i, 4);
    }
    if constexpr (CM == kPlain) {
      oc[i] = wrap_add(bc[i], pd[i]);
    } else {  // codes within the range times S are int32s (wrapping only where the message is refused)
      const int64_t code = int64_t(counter_code_of<CM>(cl, bc[i])) + pd[i];
      bad_counter |= (code > lim ? 1 : 0) | (code < -lim ? 1 : 0);
      oc[i] = int32_t(uint32_t(code) * uint32_t(s));
    }
  }
  return (bad_value != 0) | (bad_counter != 0) << 1;
}

#define UDON_RECONSTRUCT(NAME, LAT, CM)                                                                        \
  UDON_CLONES int NAME(const float* z, const float* bt, const int32_t* bc, const uint32_t* pc, const int32_t* pd, \
                       float step, const CounterLattice& cl, float* ot, int32_t* oc, int64_t n) {                \
    return reconstruct_t<LAT, CM>(z, bt, bc, pc, pd, step, cl, ot, oc, n);                                     \
  }
UDON_RECONSTRUCT(reconstruct_lat_plain, true, kPlain)
UDON_RECONSTRUCT(reconstruct_lat_pow2, true, kPow2)
UDON_RECONSTRUCT(reconstruct_f32_plain, false, kPlain)
UDON_RECONSTRUCT(reconstruct_f32_pow2, false, kPow2)
#undef UDON_RECONSTRUCT

int reconstruct_loop(const float* p0, const int64_t* idx, const float* bt, const int32_t* bc, const int64_t* bi,
                     const uint32_t* pc, const int32_t* pd, bool lattice, float step, int cm, const CounterLattice& cl,
                     float* ot, int32_t* oc, int64_t k) {
  float z[kBlock], t[kBlock];
  int32_t c[kBlock];
  int bad = 0;
  for (int64_t s0 = 0; s0 < k; s0 += kBlock) {
    const int64_t nb = std::min(kBlock, k - s0);
    if (lattice) {
      for (int64_t j = 0; j < nb; ++j) z[j] = p0[idx[s0 + j]], t[j] = bt[bi[s0 + j]];
    }
    for (int64_t j = 0; j < nb; ++j) c[j] = bc[bi[s0 + j]];
    const uint32_t* x = pc + s0;
    const int32_t* d = pd + s0;
    float* o = ot + s0;
    int32_t* q = oc + s0;
    if (lattice) {
      bad |= cm == kPlain  ? reconstruct_lat_plain(z, t, c, x, d, step, cl, o, q, nb)
             : cm == kPow2 ? reconstruct_lat_pow2(z, t, c, x, d, step, cl, o, q, nb)
                           : reconstruct_t<true, kOther>(z, t, c, x, d, step, cl, o, q, nb);
    } else {
      bad |= cm == kPlain  ? reconstruct_f32_plain(z, t, c, x, d, step, cl, o, q, nb)
             : cm == kPow2 ? reconstruct_f32_pow2(z, t, c, x, d, step, cl, o, q, nb)
                           : reconstruct_t<false, kOther>(z, t, c, x, d, step, cl, o, q, nb);
    }
  }
  return bad;
}

py::tuple reconstruct(const py::array& t0, const py::array& idx_a, const py::array& base_t, const py::array& base_c,
                      const py::array& base_idx_a, const py::array& coded, const py::array& d_a, bool lattice,
                      float step, bool counter_lattice, int64_t counter_step) {
  const int64_t k = idx_a.ndim() == 1 ? idx_a.shape(0) : -1;
  const int64_t n = t0.shape(0), m = base_t.shape(0);
  const float* p0 = in<float>(t0, n, "t0");
  const int64_t* idx = in<int64_t>(idx_a, k, "idx");
  const float* bt = in<float>(base_t, m, "base_t");
  const int32_t* bc = in<int32_t>(base_c, m, "base_c");
  const int64_t* bi = in<int64_t>(base_idx_a, k, "base_idx");
  const uint32_t* pc = in<uint32_t>(coded, k, "coded");
  const int32_t* pd = in<int32_t>(d_a, k, "d");
  if (counter_step < 1) throw std::invalid_argument("counter_step >= 1");
  auto o_t = out<float>(k);
  auto o_c = out<int32_t>(k);
  float* ot = o_t.mutable_data();
  int32_t* oc = o_c.mutable_data();
  bool bad_value = false, bad_counter = false;
  {
    py::gil_scoped_release release;
    for (int64_t i = 0; i < k; ++i) {
      if (idx[i] < 0 || idx[i] >= n || bi[i] < 0 || bi[i] >= m) throw std::out_of_range("index beyond the maps");
    }
    const CounterLattice cl(counter_step);
    const int bad = reconstruct_loop(p0, idx, bt, bc, bi, pc, pd, lattice, step, counter_mode(counter_lattice, cl),
                                     cl, ot, oc, k);
    bad_value = bad & 1, bad_counter = bad & 2;
  }
  const int status = bad_value ? 1 : bad_counter ? 2 : 0;
  if (status) return py::make_tuple(status, py::none(), py::none());
  return py::make_tuple(0, o_t, o_c);
}

UDON_CLONES int step_codes_block(const float* z, const float* po, const float* pn, float step, int32_t* o,
                                 int64_t n) {
  const double ds = step;
  uint32_t off = 0;  // nonzero: some value is off the lattice
  for (int64_t i = 0; i < n; ++i) {
    const int32_t a = recover32(z[i], po[i], ds), b = recover32(z[i], pn[i], ds);
    off |= (bits(lattice_value32(z[i], a, step)) ^ bits(po[i])) | (bits(lattice_value32(z[i], b, step)) ^ bits(pn[i]));
    o[i] = a - b;
  }
  return off != 0;
}

bool step_codes_loop(const float* p0, const int64_t* idx, const float* po, const float* pn, float step, int32_t* o,
                     int64_t k) {
  float z[kBlock];  // theta0 at the block's elements: the gather apart, the arithmetic vectorises
  int off = 0;
  for (int64_t s0 = 0; s0 < k && !off; s0 += kBlock) {
    const int64_t nb = std::min(kBlock, k - s0);
    for (int64_t j = 0; j < nb; ++j) z[j] = p0[idx[s0 + j]];
    off |= step_codes_block(z, po + s0, pn + s0, step, o + s0, nb);
  }
  return !off;
}

// Lattice codes of an undo step (old minus new, int32 [K]) when both versions' values at idx are on the lattice
// (L(R(x)) == x bit for bit), else None.
py::object step_codes(const py::array& t0, const py::array& idx_a, const py::array& old_t, const py::array& new_t,
                      float step) {
  const int64_t k = idx_a.ndim() == 1 ? idx_a.shape(0) : -1;
  const int64_t n = t0.shape(0);
  const float* p0 = in<float>(t0, n, "t0");
  const int64_t* idx = in<int64_t>(idx_a, k, "idx");
  const float* po = in<float>(old_t, k, "old_t");
  const float* pn = in<float>(new_t, k, "new_t");
  auto codes = out<int32_t>(k);
  int32_t* o = codes.mutable_data();
  bool on = true;
  {
    py::gil_scoped_release release;
    for (int64_t i = 0; i < k; ++i) {
      if (idx[i] < 0 || idx[i] >= n) throw std::out_of_range("idx beyond the map");
    }
    on = step_codes_loop(p0, idx, po, pn, step, o, k);
  }
  return on ? py::object(codes) : py::object(py::none());
}

UDON_CLONES void recover_loop(const float* p0, const float* pq, float step, int64_t* o, int64_t n) {
  const double ds = step;
  for (int64_t e = 0; e < n; ++e) o[e] = recover32(p0[e], pq[e], ds);
}

// R(q) of every element: int64 [N] (clipped to +-2^21).
py::array_t<int64_t> recover_all(const py::array& t0, const py::array& q, float step) {
  const int64_t n = t0.ndim() == 1 ? t0.shape(0) : -1;
  const float* p0 = in<float>(t0, n, "t0");
  const float* pq = in<float>(q, n, "q");
  auto codes = out<int64_t>(n);
  int64_t* o = codes.mutable_data();
  {
    py::gil_scoped_release release;
    recover_loop(p0, pq, step, o, n);
  }
  return codes;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "udon-mesh map codec, CPU kernels (the reference is transport/codec/kernels.py: NumpyKernels)";
  m.def("changed", &changed, py::arg("a").noconvert(), py::arg("ca").noconvert(), py::arg("b").noconvert(),
        py::arg("cb").noconvert());
  m.def("commit", &commit, py::arg("rep_t").noconvert(), py::arg("rep_c").noconvert(), py::arg("idx"),
        py::arg("new_t").noconvert(), py::arg("new_c").noconvert(), py::arg("check_finite"));
  m.def("commit_onto", &commit_onto, py::arg("rep_t").noconvert(), py::arg("rep_c").noconvert(),
        py::arg("base_t").noconvert(), py::arg("base_c").noconvert(), py::arg("idx").noconvert(),
        py::arg("new_t").noconvert(), py::arg("new_c").noconvert());
  m.def("advance_lattice", &advance_lattice, py::arg("cur_t").noconvert(), py::arg("cur_c").noconvert(),
        py::arg("cur_codes").noconvert(), py::arg("t").noconvert(), py::arg("c").noconvert(),
        py::arg("t0").noconvert(), py::arg("inv_step"), py::arg("step"), py::arg("counter_step"),
        py::arg("step_codes"));
  m.def("advance_fp16", &advance_fp16, py::arg("cur_t").noconvert(), py::arg("cur_c").noconvert(),
        py::arg("cur_h").noconvert(), py::arg("tin").noconvert(), py::arg("t").noconvert(), py::arg("c").noconvert(),
        py::arg("t0").noconvert());
  m.def("pack", &pack, py::arg("idx").noconvert(), py::arg("values").noconvert(), py::arg("values_base"),
        py::arg("zigzag_values"), py::arg("c_new").noconvert(), py::arg("c_base").noconvert(),
        py::arg("counter_step"), py::arg("features"), py::arg("rows"), py::arg("gather"), py::arg("positions"));
  m.def("unpack", &unpack, py::arg("raw").noconvert(), py::arg("k"), py::arg("value_bytes"), py::arg("features"),
        py::arg("rows"), py::arg("n"));
  m.def("reconstruct", &reconstruct, py::arg("t0").noconvert(), py::arg("idx").noconvert(),
        py::arg("base_t").noconvert(), py::arg("base_c").noconvert(), py::arg("base_idx").noconvert(),
        py::arg("coded").noconvert(), py::arg("d").noconvert(), py::arg("lattice"), py::arg("step"),
        py::arg("counter_lattice"), py::arg("counter_step"));
  m.def("step_codes", &step_codes, py::arg("t0").noconvert(), py::arg("idx").noconvert(),
        py::arg("old_t").noconvert(), py::arg("new_t").noconvert(), py::arg("step"));
  m.def("recover", &recover_all, py::arg("t0").noconvert(), py::arg("q").noconvert(), py::arg("step"));
}
