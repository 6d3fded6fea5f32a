// One-blob encoding and the frozen decoders F_tau, F_phi on the CPU, fused: forward and backward (OpenMP).
//
// Compiled on first use by udon_mesh/map/decoders.py, whose torch path this kernel follows operation by
// operation (shapes per point; B bins, H hidden units, G geometry features, D = L * F grid features):
//   blob[d * B + b] = exp(-0.5 * ((xn_d - (b + 0.5) / B) / sigma)^2)                          [3B]
//   hid_g = relu(Wg1 @ [blob, feats]),   [sdf, h] = Wg2 @ hid_g                              [H], [1 + G]
//   hid_c = relu(Wc1 @ [blob, h]),       rgb = sigmoid(Wc2 @ hid_c) = 1 / (1 + exp(-z))       [H], [3]
// Two things differ in rounding only: the matrix products sum in another order (with FMA where the CPU has it),
// and exp is a Cephes-style polynomial (within 2 ulp of torch's; results below 2^-126 flush to zero).
//
// The forward keeps one bit per hidden unit and point (relu passed the value: not v <= 0, as torch's
// threshold_backward) for the backward, which returns d feats only: the decoders are frozen (the "torch"
// backend trains them). A point whose output gradients are all zero (a sample behind the surface) gets a zero
// row without arithmetic, unless its colour is NaN (torch's 0 * NaN = NaN propagates, and so does this kernel).
//
// Points go in batches of kLanes, structure of arrays (one row of kLanes floats per feature), so every inner
// loop is SIMD (GCC vector extensions; target_clones builds x86-64-v4, x86-64-v3 = AVX2 + FMA, and baseline
// x86-64, picked at load time). Each call is one OpenMP parallel region over items of kItem points; every point
// is computed alone, so results do not depend on the number of threads.

#include <torch/extension.h>

#include <omp.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define UDON_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define UDON_CLONES
#endif

namespace {

constexpr int kLanes = 16;      // points per SIMD batch: two vectors of 8 floats
constexpr int64_t kItem = 512;  // points per work item of the parallel loop

typedef float vf __attribute__((vector_size(32)));    // 8 floats
typedef int32_t vi __attribute__((vector_size(32)));   // 8 int32 (also the result of comparing two vf)
typedef uint32_t vu __attribute__((vector_size(32)));  // 8 uint32: relu mask words

using Rows = float (*)[kLanes];  // rows of one batch: Rows r; r[feature][lane]

inline vf load(const float* p) {
  vf v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void store(float* p, vf v) { std::memcpy(p, &v, sizeof v); }
inline vf splat(float s) { return vf{} + s; }

// exp(x) on 8 lanes (Cephes expf): x = n ln2 + r, exp(r) by a degree-5 polynomial, 2^n from the exponent bits.
// NaN stays NaN, x > 88.37 gives inf, x < -87.6 gives 0.
inline vf vexp(vf x) {
  x = x > 88.3762626647949f ? splat(88.3762626647949f) : x;  // NaN passes both selects
  x = x < -88.3762626647949f ? splat(-88.3762626647949f) : x;
  const vf fx = x * 1.44269504088896341f + 0.5f;
  vi n = __builtin_convertvector(fx, vi);  // truncates; floor below
  n += __builtin_convertvector(n, vf) > fx;  // comparison is -1 where true
  const vf fn = __builtin_convertvector(n, vf);
  const vf r = (x - fn * 0.693359375f) - fn * -2.12194440e-4f;
  vf p = splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * (r * r) + r + 1.0f;
  const vi bits = (n + 127) << 23;  // 2^n; n = -127 gives +0
  vf scale;
  std::memcpy(&scale, &bits, sizeof scale);
  return p * scale;
}

// out[j] = sum_k w[j * ld + k] * in[k] for j < n_out, k < n_in, on one batch (kLanes points).
// Four outputs at a time: eight vector accumulators, each input row loaded once per four outputs.
UDON_CLONES void dense(const float* __restrict w, int64_t ld, int n_out, int n_in, const Rows in, Rows out) {
  int j = 0;
  for (; j + 4 <= n_out; j += 4) {
    vf a[4][2] = {};
    for (int k = 0; k < n_in; ++k) {
      const vf x0 = load(in[k]), x1 = load(in[k] + 8);
      for (int o = 0; o < 4; ++o) {
        const float wk = w[(j + o) * ld + k];
        a[o][0] += wk * x0;
        a[o][1] += wk * x1;
      }
    }
    for (int o = 0; o < 4; ++o) {
      store(out[j + o], a[o][0]);
      store(out[j + o] + 8, a[o][1]);
    }
  }
  for (; j < n_out; ++j) {
    vf a0 = {}, a1 = {};
    for (int k = 0; k < n_in; ++k) {
      a0 += w[j * ld + k] * load(in[k]);
      a1 += w[j * ld + k] * load(in[k] + 8);
    }
    store(out[j], a0);
    store(out[j] + 8, a1);
  }
}

// v = v <= 0 ? 0 : v on rows [0, n) (torch's relu: NaN stays NaN); bit j of mask[j / 32] = not (v <= 0).
UDON_CLONES void relu_and_mask(Rows v, int n, int32_t (*mask)[kLanes]) {
  for (int w = 0; w < (n + 31) / 32; ++w)
    for (int h = 0; h < kLanes; h += 8) {
      vu bits = {};
      for (int j = 32 * w; j < std::min(n, 32 * w + 32); ++j) {
        const vf x = load(v[j] + h);
        const vi off = x <= 0.0f;  // -1 where relu gives 0
        store(v[j] + h, off ? splat(0.0f) : x);
        bits |= (vu)(off + 1) << (j - 32 * w);  // off + 1: 1 where the value passed
      }
      std::memcpy(mask[w] + h, &bits, sizeof bits);
    }
}

// v[j] = mask bit j ? v[j] : 0 (torch's threshold_backward on the relu output).
UDON_CLONES void apply_mask(Rows v, int n, int32_t (*mask)[kLanes]) {
  for (int w = 0; w < (n + 31) / 32; ++w)
    for (int h = 0; h < kLanes; h += 8) {
      vu bits;
      std::memcpy(&bits, mask[w] + h, sizeof bits);
      for (int j = 32 * w; j < std::min(n, 32 * w + 32); ++j) {
        const vu pass = (bits >> (j - 32 * w)) & 1u;
        store(v[j] + h, pass != 0 ? load(v[j] + h) : splat(0.0f));
      }
    }
}

// blob rows [3B] of a batch from normalised coordinates xs[3] (as OneBlob.forward, exp aside).
UDON_CLONES void oneblob(const Rows xs, int n_bins, float sigma, Rows blob) {
  for (int d = 0; d < 3; ++d)
    for (int b = 0; b < n_bins; ++b) {
      const float centre = (static_cast<float>(b) + 0.5f) / static_cast<float>(n_bins);
      for (int h = 0; h < kLanes; h += 8) {
        const vf t = (load(xs[d] + h) - centre) / sigma;
        store(blob[d * n_bins + b] + h, vexp(-0.5f * (t * t)));
      }
    }
}

// 1 / (1 + exp(-v)) on rows [0, n).
UDON_CLONES void sigmoid(Rows v, int n) {
  for (int j = 0; j < n; ++j)
    for (int h = 0; h < kLanes; h += 8) store(v[j] + h, 1.0f / (1.0f + vexp(-load(v[j] + h))));
}

// Shapes and weights of one call. Forward weights keep torch's [out, in] layout; the backward's are transposed.
struct Net {
  int bins, hidden, geo, dim, words;  // B, H, G, D, 32-bit mask words per hidden layer
  float sigma;
  std::vector<float> wg1;   // [H, D + 3B]: Wg1 with its columns reordered to [feats, blob] (batch row order)
  const float* wg2;         // [1 + G, H]
  const float* wc1;         // [H, 3B + G]
  const float* wc2;         // [3, H]
  std::vector<float> wc2t;  // [H, 3]
  std::vector<float> wc1t;  // [G, H] = Wc1[:, 3B:]^T
  std::vector<float> wg2t;  // [H, 1 + G]
  std::vector<float> wg1t;  // [D, H] = Wg1[:, 3B:]^T
};

std::vector<float> transposed(const float* w, int64_t rows, int64_t cols, int64_t ld, int64_t col0) {
  std::vector<float> t(rows * cols);  // t[c, r] = w[r, col0 + c]
  for (int64_t r = 0; r < rows; ++r)
    for (int64_t c = 0; c < cols; ++c) t[c * rows + r] = w[r * ld + col0 + c];
  return t;
}

Net make_net(const torch::Tensor& wg1, const torch::Tensor& wg2, const torch::Tensor& wc1,
             const torch::Tensor& wc2, int64_t bins, int64_t dim) {
  for (const auto* t : {&wg1, &wg2, &wc1, &wc2})
    TORCH_CHECK(t->device().is_cpu() && t->dtype() == torch::kFloat32 && t->dim() == 2 && t->is_contiguous(),
                "decoder weights must be contiguous 2-D float32 CPU tensors");
  const int64_t h = wg1.size(0), g = wg2.size(0) - 1, blob = 3 * bins;
  TORCH_CHECK(wg1.size(1) == blob + dim && wg2.size(1) == h && wc1.size(0) == h && wc1.size(1) == blob + g &&
                  wc2.size(0) == 3 && wc2.size(1) == h && g >= 0 && bins > 0,
              "decoder weights do not match: Wg1 [H, 3B + D], Wg2 [1 + G, H], Wc1 [H, 3B + G], Wc2 [3, H]");
  Net net{static_cast<int>(bins), static_cast<int>(h), static_cast<int>(g), static_cast<int>(dim),
          static_cast<int>((h + 31) / 32), 1.0f / static_cast<float>(bins)};
  const float* p = wg1.data_ptr<float>();
  net.wg1.resize(h * (blob + dim));
  for (int64_t r = 0; r < h; ++r) {
    std::copy(p + r * (blob + dim) + blob, p + (r + 1) * (blob + dim), &net.wg1[r * (blob + dim)]);
    std::copy(p + r * (blob + dim), p + r * (blob + dim) + blob, &net.wg1[r * (blob + dim) + dim]);
  }
  net.wg2 = wg2.data_ptr<float>();
  net.wc1 = wc1.data_ptr<float>();
  net.wc2 = wc2.data_ptr<float>();
  net.wc2t = transposed(net.wc2, 3, h, h, 0);
  net.wc1t = transposed(net.wc1, h, g, blob + g, blob);
  net.wg2t = transposed(net.wg2, 1 + g, h, h, 0);
  net.wg1t = transposed(p, h, dim, blob + dim, blob);
  return net;
}

// The rows of one batch: a single buffer, carved into named row blocks (each [rows][kLanes]).
struct Batch {
  std::vector<float> buf;
  std::vector<int32_t> mask_buf;
  Rows xs, act, hid, out;  // forward: [3], [D + 3B + G] (feats, blob, h), [H], [max(1 + G, 3)]
  Rows dz, dhc, dog, dhg, df;  // backward: [3], [H], [1 + G], [H], [D]
  int32_t (*mask)[kLanes];     // [2W]: geometry words, then colour words

  explicit Batch(const Net& n) {
    const int sizes[] = {3, n.dim + 3 * n.bins + n.geo, n.hidden, std::max(1 + n.geo, 3),
                         3, n.hidden, 1 + n.geo, n.hidden, n.dim};
    Rows* blocks[] = {&xs, &act, &hid, &out, &dz, &dhc, &dog, &dhg, &df};
    int total = 0;
    for (int s : sizes) total += s;
    buf.assign(static_cast<size_t>(total) * kLanes, 0.0f);
    mask_buf.assign(static_cast<size_t>(2 * n.words) * kLanes, 0);
    float* p = buf.data();
    for (int b = 0; b < 9; ++b) {
      *blocks[b] = reinterpret_cast<Rows>(p);
      p += static_cast<size_t>(sizes[b]) * kLanes;
    }
    mask = reinterpret_cast<int32_t (*)[kLanes]>(mask_buf.data());
  }
};

// Outputs of the forward: sdf [N], rgb [N, 3] (nullptr without colour), masks [N, 2W].
struct Outputs {
  float* sdf;
  float* rgb;
  int32_t* masks;
};

// Forward of the m <= kLanes points from p0 (lanes >= m compute on zeros and are never stored).
void forward_batch(const Net& net, const float* xn, const float* feats, int64_t p0, int m, Batch& bt,
                   const Outputs& o) {
  const int d_in = net.dim, blob = 3 * net.bins, g = net.geo, h = net.hidden, w = net.words;
  for (int i = 0; i < kLanes; ++i) {
    for (int d = 0; d < 3; ++d) bt.xs[d][i] = i < m ? xn[3 * (p0 + i) + d] : 0.0f;
    for (int f = 0; f < d_in; ++f) bt.act[f][i] = i < m ? feats[(p0 + i) * d_in + f] : 0.0f;
  }
  oneblob(bt.xs, net.bins, net.sigma, bt.act + d_in);
  dense(net.wg1.data(), d_in + blob, h, d_in + blob, bt.act, bt.hid);
  relu_and_mask(bt.hid, h, bt.mask);
  dense(net.wg2, h, 1 + g, h, bt.hid, bt.out);
  std::copy(bt.out[1], bt.out[1 + g], bt.act[d_in + blob]);  // h: the colour decoder's second input
  for (int i = 0; i < m; ++i) o.sdf[p0 + i] = bt.out[0][i];
  if (o.rgb != nullptr) {
    dense(net.wc1, blob + g, h, blob + g, bt.act + d_in, bt.hid);
    relu_and_mask(bt.hid, h, bt.mask + w);
    dense(net.wc2, h, 3, h, bt.hid, bt.out);
    sigmoid(bt.out, 3);
    for (int i = 0; i < m; ++i)
      for (int c = 0; c < 3; ++c) o.rgb[3 * (p0 + i) + c] = bt.out[c][i];
  }
  for (int i = 0; i < m; ++i)
    for (int k = 0; k < 2 * w; ++k) o.masks[(p0 + i) * 2 * w + k] = o.rgb != nullptr || k < w ? bt.mask[k][i] : 0;
}

// Inputs of the backward: d sdf [N] (nullptr: zero), d rgb and rgb [N, 3] (nullptr: no colour), masks [N, 2W].
struct Grads {
  const float* sdf;
  const float* rgb_grad;
  const float* rgb;
  const int32_t* masks;
};

// Does point p add to d feats? Not when every output gradient is zero, unless its colour is NaN (0 * NaN).
bool active(const Grads& g, int64_t p) {
  bool any = g.sdf != nullptr && g.sdf[p] != 0.0f;
  if (g.rgb != nullptr)
    for (int c = 0; c < 3; ++c) any |= g.rgb_grad[3 * p + c] != 0.0f || g.rgb[3 * p + c] != g.rgb[3 * p + c];
  return any;
}

// Backward of the m <= kLanes points idx[0..m): d feats rows [D] of each (lanes >= m run on zeros).
void backward_batch(const Net& net, const Grads& g, const int64_t* idx, int m, Batch& bt, float* dfeats) {
  const int d_out = net.dim, geo = net.geo, h = net.hidden, w = net.words;
  for (int i = 0; i < kLanes; ++i) {
    const int64_t p = i < m ? idx[i] : -1;
    bt.dog[0][i] = p >= 0 && g.sdf != nullptr ? g.sdf[p] : 0.0f;
    for (int c = 0; c < 3; ++c) {  // torch's sigmoid_backward: grad * (1 - y) * y
      const float y = p >= 0 && g.rgb != nullptr ? g.rgb[3 * p + c] : 0.0f;
      bt.dz[c][i] = p >= 0 && g.rgb != nullptr ? g.rgb_grad[3 * p + c] * (1.0f - y) * y : 0.0f;
    }
    for (int k = 0; k < 2 * w; ++k) bt.mask[k][i] = p >= 0 ? g.masks[p * 2 * w + k] : 0;
  }
  if (g.rgb != nullptr) {
    dense(net.wc2t.data(), 3, h, 3, bt.dz, bt.dhc);
    apply_mask(bt.dhc, h, bt.mask + w);
    dense(net.wc1t.data(), h, geo, h, bt.dhc, bt.dog + 1);
  } else {
    std::fill(bt.dog[1], bt.dog[1 + geo], 0.0f);
  }
  dense(net.wg2t.data(), 1 + geo, h, 1 + geo, bt.dog, bt.dhg);
  apply_mask(bt.dhg, h, bt.mask);
  dense(net.wg1t.data(), h, d_out, h, bt.dhg, bt.df);
  for (int i = 0; i < m; ++i)
    for (int f = 0; f < d_out; ++f) dfeats[idx[i] * d_out + f] = bt.df[f][i];
}

void check_rows(const torch::Tensor& t, int64_t n, int64_t cols, const char* what) {
  TORCH_CHECK(t.device().is_cpu() && t.dtype() == torch::kFloat32 && t.is_contiguous() && t.numel() == n * cols,
              what, " must be a contiguous float32 CPU tensor with ", n * cols, " elements");
}

// xn [N, 3] normalised positions, feats [N, D] -> (sdf [N], rgb [N, 3] or [0, 3], masks [N, 2W] int32).
std::vector<torch::Tensor> decode_forward(torch::Tensor xn, torch::Tensor feats, torch::Tensor wg1, torch::Tensor wg2,
                                          torch::Tensor wc1, torch::Tensor wc2, int64_t bins, bool with_color,
                                          int64_t threads) {
  TORCH_CHECK(threads >= 1, "threads must be >= 1");
  const int64_t n = xn.size(0), dim = feats.dim() == 2 ? feats.size(1) : -1;
  check_rows(xn, n, 3, "xn");
  check_rows(feats, n, dim, "feats");
  const Net net = make_net(wg1, wg2, wc1, wc2, bins, dim);
  auto sdf = torch::empty({n}, xn.options());
  auto rgb = torch::empty({with_color ? n : 0, 3}, xn.options());
  auto masks = torch::empty({n, 2 * net.words}, xn.options().dtype(torch::kInt32));
  const Outputs out{sdf.data_ptr<float>(), with_color ? rgb.data_ptr<float>() : nullptr, masks.data_ptr<int32_t>()};
  const float* x = xn.data_ptr<float>();
  const float* f = feats.data_ptr<float>();
  const int64_t n_items = (n + kItem - 1) / kItem;
#pragma omp parallel for schedule(dynamic, 1) num_threads(static_cast<int>(threads))
  for (int64_t c = 0; c < n_items; ++c) {
    Batch bt(net);
    const int64_t end = std::min(n, (c + 1) * kItem);
    for (int64_t p = c * kItem; p < end; p += kLanes)
      forward_batch(net, x, f, p, static_cast<int>(std::min<int64_t>(kLanes, end - p)), bt, out);
  }
  return {sdf, rgb, masks};
}

// d sdf [N] (or empty: zero), d rgb [N, 3] and rgb [N, 3] (or both empty: no colour), masks -> d feats [N, D].
torch::Tensor decode_backward(torch::Tensor grad_sdf, torch::Tensor grad_rgb, torch::Tensor rgb, torch::Tensor masks,
                              torch::Tensor wg1, torch::Tensor wg2, torch::Tensor wc1, torch::Tensor wc2, int64_t bins,
                              int64_t dim, int64_t threads) {
  TORCH_CHECK(threads >= 1, "threads must be >= 1");
  const Net net = make_net(wg1, wg2, wc1, wc2, bins, dim);
  const int64_t n = masks.size(0);
  TORCH_CHECK(masks.dtype() == torch::kInt32 && masks.is_contiguous() && masks.dim() == 2 &&
                  masks.size(1) == 2 * net.words, "masks must be the forward's [N, 2W] int32 tensor");
  const bool has_sdf = grad_sdf.numel() > 0, has_rgb = grad_rgb.numel() > 0;
  if (has_sdf) check_rows(grad_sdf, n, 1, "grad_sdf");
  if (has_rgb) {
    check_rows(grad_rgb, n, 3, "grad_rgb");
    check_rows(rgb, n, 3, "rgb");
  }
  const Grads g{has_sdf ? grad_sdf.data_ptr<float>() : nullptr, has_rgb ? grad_rgb.data_ptr<float>() : nullptr,
                has_rgb ? rgb.data_ptr<float>() : nullptr, masks.data_ptr<int32_t>()};
  auto dfeats = torch::empty({n, dim}, masks.options().dtype(torch::kFloat32));
  float* out = dfeats.data_ptr<float>();
  const int64_t n_items = (n + kItem - 1) / kItem;
#pragma omp parallel for schedule(dynamic, 1) num_threads(static_cast<int>(threads))
  for (int64_t c = 0; c < n_items; ++c) {
    Batch bt(net);
    int64_t idx[kLanes];
    int m = 0;
    for (int64_t p = c * kItem; p < std::min(n, (c + 1) * kItem); ++p) {
      if (!active(g, p)) {
        std::fill(out + p * dim, out + (p + 1) * dim, 0.0f);
        continue;
      }
      idx[m++] = p;
      if (m == kLanes) {
        backward_batch(net, g, idx, m, bt, out);
        m = 0;
      }
    }
    if (m > 0) backward_batch(net, g, idx, m, bt, out);
  }
  return dfeats;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "udon-mesh one-blob + decoders, fused CPU kernel";
  m.def("forward", &decode_forward, "(sdf [N], rgb [N, 3] or [0, 3], masks [N, 2W] int32)", py::arg("xn"),
        py::arg("feats"), py::arg("wg1"), py::arg("wg2"), py::arg("wc1"), py::arg("wc2"), py::arg("bins"),
        py::arg("with_color"), py::arg("threads"), py::call_guard<py::gil_scoped_release>());
  m.def("backward", &decode_backward, "d feats [N, D]", py::arg("grad_sdf"), py::arg("grad_rgb"), py::arg("rgb"),
        py::arg("masks"), py::arg("wg1"), py::arg("wg2"), py::arg("wc1"), py::arg("wc2"), py::arg("bins"),
        py::arg("dim"), py::arg("threads"), py::call_guard<py::gil_scoped_release>());
}
