// The element-wise parts of a primal step on the CPU (OpenMP), compiled on first use by udon_mesh/optim/kernel.py;
// each follows the PyTorch path it replaces (the reference):
//   - the uncertainty counters of Eq. 4: u += (dL/dtheta != 0), in place (NaN counts, -0 does not, as in torch);
//   - the sample depths of R rays (rays.sample_depths): per ray the stratified and the surface depths merged in
//     order (what torch.sort gives), then each moved to lower + (upper - lower) u within the midpoints to its
//     neighbours, u drawn by torch; the same float operations, so the same bits;
//   - the rendering losses of R rays with S samples each (render.integrate, then losses.reconstruction_losses),
//     forward and backward in closed form. Per ray, with a = sdf / tr:
//       w_s = sigmoid(a) sigmoid(-a) [z_s < z_first + tr],   wn = w / (sum w + 1e-8),
//       rgb = sum wn_s rgb_s,  depth = sum wn_s z_s,
//     then the weighted rgb, depth, sdf-band and free-space terms. The backward takes the four terms' gradients:
//       q_s = G_rgb . rgb_s + G_depth z_s,  dL/dw_s = q_s / (sum w + 1e-8) - sum_t q_t wn_t / (sum w + 1e-8)
//       (in torch's order of operations: where the two cancel, as on a ray with one sample inside the cut, torch
//       rounds to an exact zero or a residue ~1e-8 of the largest gradient, and so does this, mostly alike),
//       dL/dsdf_s = [mask] dL/dw_s sigmoid(a) sigmoid(-a) (sigmoid(-a) - sigmoid(a)) / tr + the band and
//       free-space terms' own parts;  dL/drgb_s = wn_s G_rgb.
//     A sample every term ignores (behind the cut, outside band and free space) gets an exactly zero gradient,
//     as in torch (so the counters of Eq. 4 see the same zeros there).
//   - total variation of a feature cube f [n, n, n, C] (Co-SLAM's smoothness term, before its weight):
//       tv = sum over the three axes of sum (f[.., i + 1, ..] - f[.., i, ..])^2
//     and its gradient g * dtv/df: per axis 2 (f_i - f_{i-1}) - 2 (f_{i+1} - f_i), a missing neighbour adding 0.
// Sums are per ray (or x-slab) in float, then over rays in double in order: they do not depend on the thread count.

#include <torch/extension.h>

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

void check_cube(const torch::Tensor& f) {
  TORCH_CHECK(f.device().is_cpu() && f.dtype() == torch::kFloat32 && f.is_contiguous() && f.dim() == 4 &&
                  f.size(0) == f.size(1) && f.size(1) == f.size(2) && f.size(0) >= 1,
              "feats must be a contiguous float32 CPU tensor [n, n, n, C]");
}

// Sum over x-slab x of its squared differences to the next slab (x + 1 < n) and inside the slab along y and z.
// A missing neighbour is the point itself (difference 0), so the channel loops have no branches; each channel
// sums in float over the slab (vectorised across channels), the channels then in double.
double slab_tv(const float* f, int64_t n, int64_t c, int64_t x, float* acc) {
  const int64_t row = c, plane = n * c, slab = n * n * c;
  for (int64_t k = 0; k < c; ++k) acc[k] = 0.0f;
  for (int64_t y = 0; y < n; ++y)
    for (int64_t z = 0; z < n; ++z) {
      const float* __restrict p = f + x * slab + y * plane + z * row;
      const float* __restrict px = x + 1 < n ? p + slab : p;
      const float* __restrict py = y + 1 < n ? p + plane : p;
      const float* __restrict pz = z + 1 < n ? p + row : p;
      for (int64_t k = 0; k < c; ++k) {
        const float dx = px[k] - p[k], dy = py[k] - p[k], dz = pz[k] - p[k];
        acc[k] += dx * dx + dy * dy + dz * dz;
      }
    }
  double total = 0.0;
  for (int64_t k = 0; k < c; ++k) total += acc[k];
  return total;
}

// feats [n, n, n, C] -> tv [] float32 (see the file comment).
torch::Tensor tv_forward(torch::Tensor feats, int64_t threads) {
  check_cube(feats);
  TORCH_CHECK(threads >= 1, "threads must be >= 1");
  const int64_t n = feats.size(0), c = feats.size(3);
  const float* f = feats.data_ptr<float>();
  std::vector<double> part(n, 0.0);
  std::vector<float> acc(n * c);  // per-slab channel sums
#pragma omp parallel for schedule(static) num_threads(static_cast<int>(threads))
  for (int64_t x = 0; x < n; ++x) part[x] = slab_tv(f, n, c, x, acc.data() + x * c);
  double total = 0.0;
  for (double p : part) total += p;
  return torch::full({}, static_cast<float>(total), feats.options());
}

// feats [n, n, n, C], g (the gradient of the loss with respect to tv) -> g * dtv/dfeats [n, n, n, C].
torch::Tensor tv_backward(torch::Tensor feats, double g, int64_t threads) {
  check_cube(feats);
  TORCH_CHECK(threads >= 1, "threads must be >= 1");
  const int64_t n = feats.size(0), c = feats.size(3);
  const int64_t row = c, plane = n * c, slab = n * n * c;
  const float two_g = static_cast<float>(2.0 * g);
  auto grad = torch::empty_like(feats);
  const float* f = feats.data_ptr<float>();
  float* out = grad.data_ptr<float>();
#pragma omp parallel for schedule(static) num_threads(static_cast<int>(threads))
  for (int64_t x = 0; x < n; ++x)
    for (int64_t y = 0; y < n; ++y)
      for (int64_t z = 0; z < n; ++z) {
        const int64_t at = x * slab + y * plane + z * row;
        const float* __restrict p = f + at;
        const float* __restrict lx = x > 0 ? p - slab : p;  // a missing neighbour: the point itself (adds 0)
        const float* __restrict hx = x + 1 < n ? p + slab : p;
        const float* __restrict ly = y > 0 ? p - plane : p;
        const float* __restrict hy = y + 1 < n ? p + plane : p;
        const float* __restrict lz = z > 0 ? p - row : p;
        const float* __restrict hz = z + 1 < n ? p + row : p;
        float* __restrict o = out + at;
        for (int64_t k = 0; k < c; ++k) {
          const float v = p[k];
          const float acc = ((v - lx[k]) - (hx[k] - v)) + ((v - ly[k]) - (hy[k] - v)) + ((v - lz[k]) - (hz[k] - v));
          o[k] = two_g * acc;
        }
      }
  return grad;
}

// ---------------------------------------------------------------------------------------- rendering losses

struct RayInputs {
  const float* sdf;      // [R, S] truncation units
  const float* rgb;      // [R, S, 3]
  const float* z;        // [R, S] sample depths
  const float* ray_rgb;  // [R, 3] measured colour
  const float* depth;    // [R] measured depth, 0 = missing
  int64_t rays, samples;
  float tr;             // truncation, metres
  float rgb_missing;    // colour weight of a ray without depth (inside the square)
};

inline float sigmoid(float x) { return 1.0f / (1.0f + std::exp(-x)); }

// The two SDF terms' masks of a sample at z on a ray with depth d > 0 (losses.reconstruction_losses), and the band
// term's residual (metres): free space in front of the band, the band within one truncation of the depth.
inline bool in_free_space(float z, float d, float tr) { return z < d - tr; }
inline bool in_band(float z, float d, float tr) { return std::fabs(z - d) <= tr; }
inline float band_residual(float z, float s, float d, float tr) { return (z + s * tr) - d; }

// One ray rendered: normalised weights wn [S] (into w), the cut mask [S] (into mask), colour and depth; with
// slope != nullptr also d w_s / d sdf_s before the normalisation, sigmoid(a) sigmoid(-a) (sigmoid(-a) - sigmoid(a))
// / tr, for the samples inside the cut (the backward's; it needs the same two exponentials).
struct RayRender {
  float rgb[3];
  float depth;
  float inv;  // sum w + 1e-8
};

RayRender render_ray(const RayInputs& in, int64_t r, float* w, uint8_t* mask, float* slope = nullptr) {
  const int64_t n = in.samples;
  const float* s = in.sdf + r * n;
  const float* z = in.z + r * n;
  int64_t first = 0;  // first sign change (torch.argmax of the changes: 0 when there is none)
  for (int64_t i = 0; i + 1 < n; ++i)
    if (s[i + 1] * s[i] < 0.0f) {
      first = i;
      break;
    }
  const float cut = z[first] + in.tr;
  float total = 0.0f;
  for (int64_t i = 0; i < n; ++i) {
    mask[i] = z[i] < cut;
    w[i] = 0.0f;
    if (mask[i]) {
      const float a = s[i] / in.tr, hi = sigmoid(a), lo = sigmoid(-a);
      w[i] = hi * lo;
      if (slope != nullptr) slope[i] = w[i] * (lo - hi) / in.tr;
    }
    total += w[i];
  }
  RayRender out{{0.0f, 0.0f, 0.0f}, 0.0f, total + 1e-8f};
  const float* c = in.rgb + r * n * 3;
  for (int64_t i = 0; i < n; ++i) {
    w[i] = w[i] / out.inv;
    for (int k = 0; k < 3; ++k) out.rgb[k] += w[i] * c[3 * i + k];
    out.depth += w[i] * z[i];
  }
  return out;
}

RayInputs read_rays(const torch::Tensor& sdf, const torch::Tensor& rgb, const torch::Tensor& z,
                    const torch::Tensor& ray_rgb, const torch::Tensor& depth, double tr, double rgb_missing) {
  for (const auto* t : {&sdf, &rgb, &z, &ray_rgb, &depth})
    TORCH_CHECK(t->device().is_cpu() && t->dtype() == torch::kFloat32 && t->is_contiguous(),
                "rendering losses take contiguous float32 CPU tensors");
  const int64_t r = sdf.size(0);
  TORCH_CHECK(sdf.dim() == 2 && sdf.size(1) >= 1 && z.sizes() == sdf.sizes() && rgb.dim() == 3 &&
                  rgb.size(0) == r && rgb.size(1) == sdf.size(1) && rgb.size(2) == 3 && ray_rgb.dim() == 2 &&
                  ray_rgb.size(0) == r && ray_rgb.size(1) == 3 && depth.dim() == 1 && depth.size(0) == r && r >= 1,
              "shapes: sdf and z [R, S], rgb [R, S, 3], ray_rgb [R, 3], depth [R]");
  return RayInputs{sdf.data_ptr<float>(),     rgb.data_ptr<float>(), z.data_ptr<float>(),
                   ray_rgb.data_ptr<float>(), depth.data_ptr<float>(), r, sdf.size(1), static_cast<float>(tr),
                   static_cast<float>(rgb_missing)};
}

// Per-ray sums of the forward: rgb squares, depth square, free-space and band squares; counts of the masks.
struct RaySums {
  float rgb, depth, free, band;
  int32_t valid, n_free, n_band;
};

// -> (terms [4] float32 = unweighted rgb, depth, sdf-band and free-space losses; counts [3] int64 = rays with
// depth, free-space samples, band samples).
std::vector<torch::Tensor> render_losses_forward(torch::Tensor sdf, torch::Tensor rgb, torch::Tensor z,
                                                 torch::Tensor ray_rgb, torch::Tensor depth, double tr,
                                                 double rgb_missing, int64_t threads) {
  TORCH_CHECK(threads >= 1, "threads must be >= 1");
  const RayInputs in = read_rays(sdf, rgb, z, ray_rgb, depth, tr, rgb_missing);
  const int64_t n = in.samples;
  std::vector<RaySums> sums(in.rays);
#pragma omp parallel num_threads(static_cast<int>(threads))
  {
    std::vector<float> w(n);
    std::vector<uint8_t> mask(n);
#pragma omp for schedule(static)
    for (int64_t r = 0; r < in.rays; ++r) {
      const RayRender out = render_ray(in, r, w.data(), mask.data());
      const float d = in.depth[r];
      const bool valid = d > 0.0f;
      const float rw = valid ? 1.0f : in.rgb_missing;
      RaySums acc{0.0f, 0.0f, 0.0f, 0.0f, valid, 0, 0};
      for (int k = 0; k < 3; ++k) {
        const float e = rw * (out.rgb[k] - in.ray_rgb[3 * r + k]);
        acc.rgb += e * e;
      }
      if (valid) {
        acc.depth = (out.depth - d) * (out.depth - d);
        const float* s = in.sdf + r * n;
        const float* zz = in.z + r * n;
        for (int64_t i = 0; i < n; ++i) {
          if (in_free_space(zz[i], d, in.tr)) {
            acc.free += (s[i] - 1.0f) * (s[i] - 1.0f);
            ++acc.n_free;
          }
          if (in_band(zz[i], d, in.tr)) {
            const float e = band_residual(zz[i], s[i], d, in.tr);
            acc.band += e * e;
            ++acc.n_band;
          }
        }
      }
      sums[r] = acc;
    }
  }
  double rgb_sum = 0.0, depth_sum = 0.0, free_sum = 0.0, band_sum = 0.0;
  int64_t valid = 0, n_free = 0, n_band = 0;
  for (const RaySums& a : sums) {
    rgb_sum += a.rgb, depth_sum += a.depth, free_sum += a.free, band_sum += a.band;
    valid += a.valid, n_free += a.n_free, n_band += a.n_band;
  }
  const double n_all = static_cast<double>(in.rays * n);
  const double masked = static_cast<double>(std::max<int64_t>(n_free + n_band, 1));
  auto terms = torch::empty({4}, sdf.options());
  float* t = terms.data_ptr<float>();
  t[0] = static_cast<float>(rgb_sum / (3.0 * static_cast<double>(in.rays)));
  t[1] = static_cast<float>(depth_sum / static_cast<double>(std::max<int64_t>(valid, 1)));
  t[2] = static_cast<float>(band_sum / n_all * (1.0 - static_cast<double>(n_band) / masked));
  t[3] = static_cast<float>(free_sum / n_all * (1.0 - static_cast<double>(n_free) / masked));
  auto counts = torch::tensor({valid, n_free, n_band}, torch::kInt64);
  return {terms, counts};
}

// counts [3] from the forward, grad [4] = d loss / d (the four unweighted terms) -> (d sdf [R, S], d rgb [R, S, 3]).
std::vector<torch::Tensor> render_losses_backward(torch::Tensor sdf, torch::Tensor rgb, torch::Tensor z,
                                                  torch::Tensor ray_rgb, torch::Tensor depth, double tr,
                                                  double rgb_missing, torch::Tensor counts, std::vector<double> grad,
                                                  int64_t threads) {
  TORCH_CHECK(threads >= 1, "threads must be >= 1");
  TORCH_CHECK(grad.size() == 4 && counts.numel() == 3 && counts.dtype() == torch::kInt64, "grad [4], counts [3]");
  const RayInputs in = read_rays(sdf, rgb, z, ray_rgb, depth, tr, rgb_missing);
  const int64_t n = in.samples;
  const int64_t* cnt = counts.data_ptr<int64_t>();
  const double n_all = static_cast<double>(in.rays * n);
  const double masked = static_cast<double>(std::max<int64_t>(cnt[1] + cnt[2], 1));
  // d term / d (the per-element residual): the constant factors of each mean
  const float k_rgb = static_cast<float>(grad[0] * 2.0 / (3.0 * static_cast<double>(in.rays)));
  const float k_depth = static_cast<float>(grad[1] * 2.0 / static_cast<double>(std::max<int64_t>(cnt[0], 1)));
  const float k_band = static_cast<float>(grad[2] * 2.0 / n_all * (1.0 - static_cast<double>(cnt[2]) / masked));
  const float k_free = static_cast<float>(grad[3] * 2.0 / n_all * (1.0 - static_cast<double>(cnt[1]) / masked));
  auto d_sdf = torch::empty_like(sdf);
  auto d_rgb = torch::empty_like(rgb);
  float* ds_all = d_sdf.data_ptr<float>();
  float* dc_all = d_rgb.data_ptr<float>();
#pragma omp parallel num_threads(static_cast<int>(threads))
  {
    std::vector<float> w(n), slope(n);
    std::vector<uint8_t> mask(n);
#pragma omp for schedule(static)
    for (int64_t r = 0; r < in.rays; ++r) {
      const RayRender out = render_ray(in, r, w.data(), mask.data(), slope.data());
      const float d = in.depth[r];
      const bool valid = d > 0.0f;
      const float rw = valid ? 1.0f : in.rgb_missing;
      float g_rgb[3];
      for (int k = 0; k < 3; ++k) g_rgb[k] = k_rgb * (rw * (out.rgb[k] - in.ray_rgb[3 * r + k])) * rw;
      const float g_depth = valid ? k_depth * (out.depth - d) : 0.0f;
      const float* s = in.sdf + r * n;
      const float* zz = in.z + r * n;
      const float* c = in.rgb + r * n * 3;
      float* ds = ds_all + r * n;
      float* dc = dc_all + r * n * 3;
      float q_mean = 0.0f;  // sum_t -q_t (wn_t / inv), as torch's division backward forms it
      for (int64_t i = 0; i < n; ++i) {
        const float q = g_rgb[0] * c[3 * i] + g_rgb[1] * c[3 * i + 1] + g_rgb[2] * c[3 * i + 2] + g_depth * zz[i];
        ds[i] = q;  // q_s, for the next loop
        q_mean += -q * (w[i] / out.inv);
      }
      for (int64_t i = 0; i < n; ++i) {
        float g = mask[i] ? (ds[i] / out.inv + q_mean) * slope[i] : 0.0f;
        if (valid && in_free_space(zz[i], d, in.tr)) g += k_free * (s[i] - 1.0f);
        if (valid && in_band(zz[i], d, in.tr)) g += k_band * band_residual(zz[i], s[i], d, in.tr) * in.tr;
        ds[i] = g;
        for (int k = 0; k < 3; ++k) dc[3 * i + k] = w[i] * g_rgb[k];
      }
    }
  }
  return {d_sdf, d_rgb};
}

// ------------------------------------------------------------------------------------------- sample depths

// depth [R] (0 = missing), strat [S1] and offsets, span [S2] (torch.linspace's), u [R, S1 + S2] uniform -> z [R, S].
torch::Tensor sample_depths(torch::Tensor depth, torch::Tensor strat, torch::Tensor offsets, torch::Tensor span,
                            torch::Tensor u, int64_t threads) {
  TORCH_CHECK(threads >= 1, "threads must be >= 1");
  for (const auto* t : {&depth, &strat, &offsets, &span, &u})
    TORCH_CHECK(t->device().is_cpu() && t->dtype() == torch::kFloat32 && t->is_contiguous(),
                "sample_depths takes contiguous float32 CPU tensors");
  const int64_t rays = depth.size(0), n1 = strat.size(0), n2 = offsets.size(0), n = n1 + n2;
  TORCH_CHECK(depth.dim() == 1 && span.size(0) == n2 && u.dim() == 2 && u.size(0) == rays && u.size(1) == n && n >= 1,
              "shapes: depth [R], strat [S1], offsets and span [S2], u [R, S1 + S2]");
  auto z = torch::empty_like(u);
  const float *d = depth.data_ptr<float>(), *st = strat.data_ptr<float>(), *off = offsets.data_ptr<float>();
  const float *sp = span.data_ptr<float>(), *uu = u.data_ptr<float>();
  float* out = z.data_ptr<float>();
#pragma omp parallel num_threads(static_cast<int>(threads))
  {
    std::vector<float> surf(n2), merged(n);
#pragma omp for schedule(static)
    for (int64_t r = 0; r < rays; ++r) {
      const bool has_depth = d[r] > 0.0f;
      for (int64_t j = 0; j < n2; ++j) surf[j] = has_depth ? d[r] + off[j] : sp[j];
      for (int64_t i = 0, j = 0, k = 0; k < n; ++k)  // both runs ascend: merge them
        merged[k] = j >= n2 || (i < n1 && st[i] <= surf[j]) ? st[i++] : surf[j++];
      const float* ur = uu + r * n;
      float* zr = out + r * n;
      for (int64_t k = 0; k < n; ++k) {
        const float lower = k > 0 ? 0.5f * (merged[k] + merged[k - 1]) : merged[0];
        const float upper = k + 1 < n ? 0.5f * (merged[k + 1] + merged[k]) : merged[n - 1];
        zr[k] = lower + (upper - lower) * ur[k];
      }
    }
  }
  return z;
}

// ------------------------------------------------------------------------------------------------ counters

// counters [P, F] int32 += (grad [P, F] float32 != 0), in place.
void count_nonzero(torch::Tensor counters, torch::Tensor grad, int64_t threads) {
  TORCH_CHECK(threads >= 1, "threads must be >= 1");
  TORCH_CHECK(counters.device().is_cpu() && counters.dtype() == torch::kInt32 && counters.is_contiguous() &&
                  grad.device().is_cpu() && grad.dtype() == torch::kFloat32 && grad.is_contiguous() &&
                  counters.sizes() == grad.sizes(),
              "counters must be contiguous int32 and grad contiguous float32 CPU tensors of one shape");
  int32_t* c = counters.data_ptr<int32_t>();
  const float* g = grad.data_ptr<float>();
  const int64_t n = grad.numel();
#pragma omp parallel for schedule(static) num_threads(static_cast<int>(threads))
  for (int64_t i = 0; i < n; ++i) c[i] += g[i] != 0.0f;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "udon-mesh element-wise parts of a primal step, CPU kernel";
  m.def("count_nonzero", &count_nonzero, "counters += grad != 0, in place", py::arg("counters"), py::arg("grad"),
        py::arg("threads"), py::call_guard<py::gil_scoped_release>());
  m.def("sample_depths", &sample_depths, "perturbed sample depths [R, S]", py::arg("depth"), py::arg("strat"),
        py::arg("offsets"), py::arg("span"), py::arg("u"), py::arg("threads"), py::call_guard<py::gil_scoped_release>());
  m.def("tv_forward", &tv_forward, "total variation of a feature cube", py::arg("feats"), py::arg("threads"),
        py::call_guard<py::gil_scoped_release>());
  m.def("tv_backward", &tv_backward, "gradient of the total variation times g", py::arg("feats"), py::arg("g"),
        py::arg("threads"), py::call_guard<py::gil_scoped_release>());
  m.def("render_losses_forward", &render_losses_forward, "four unweighted rendering losses and the mask counts",
        py::arg("sdf"), py::arg("rgb"), py::arg("z"), py::arg("ray_rgb"), py::arg("depth"), py::arg("tr"),
        py::arg("rgb_missing"), py::arg("threads"), py::call_guard<py::gil_scoped_release>());
  m.def("render_losses_backward", &render_losses_backward, "gradients of sdf and rgb", py::arg("sdf"),
        py::arg("rgb"), py::arg("z"), py::arg("ray_rgb"), py::arg("depth"), py::arg("tr"), py::arg("rgb_missing"),
        py::arg("counts"), py::arg("grad"), py::arg("threads"), py::call_guard<py::gil_scoped_release>());
}
