// Fused bias + GELU (tanh approximation) for CPU, forward and backward, fp32 or bf16 activations.
//
//   y  = gelu(x + b),       gelu(u) = 0.5 u (1 + tanh(k (u + c u^3))),  k = sqrt(2/pi), c = 0.044715
//   gx = gy * gelu'(x + b), gb = sum_rows gx   (bias and its gradient always fp32)
//
// One pass over memory each way instead of ATen's separate add / gelu / gelu_backward / sum
// kernels (ATen's tanh-GELU is also ~10x slower than its plain tanh on this CPU in bf16).
// The maths is computed in fp32 with ATen's vectorised tanh (Sleef); bf16 rows are widened into
// a per-thread fp32 buffer and narrowed on the way out.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <ATen/cpu/vec/vec.h>
#include <ATen/cpu/vec/functional.h>
#include <cmath>
#include <vector>

namespace {

using fVec = at::vec::Vectorized<float>;
constexpr float kK = 0.7978845608028654f;  // sqrt(2/pi)
constexpr float kC = 0.044715f;

// p / q with a 14-bit reciprocal estimate and one Newton step (~1e-8 relative): a full-precision
// 512-bit division costs ~16 cycles per vector and was the kernel's bottleneck.
inline fVec fast_div(fVec p, fVec q) {
#if defined(CPU_CAPABILITY_AVX512)
  __m512 r = _mm512_rcp14_ps(q);
  r = _mm512_mul_ps(r, _mm512_fnmadd_ps(q, r, _mm512_set1_ps(2.f)));
  return fVec(_mm512_mul_ps(p, r));
#else
  return p / q;
#endif
}

// tanh by Eigen's rational approximation (generic_fast_tanh_float: odd degree-13 numerator over
// even degree-6 denominator on [-7.9053, 7.9053], where tanh rounds to +-1 in fp32): max abs error
// 3.6e-7 against fp64 tanh, all FMAs and one division. ATen's vectorised (Sleef u10) tanh is
// ~7x slower on this CPU than this, and the GELU spends nearly all its time in tanh.
inline fVec fast_tanh(fVec x) {
  const fVec lim(7.90531110763549805f);
  x = at::vec::minimum(at::vec::maximum(x, -lim), lim);
  const fVec x2 = x * x;
  fVec p = at::vec::fmadd(x2, fVec(-2.76076847742355e-16f), fVec(2.00018790482477e-13f));
  p = at::vec::fmadd(p, x2, fVec(-8.60467152213735e-11f));
  p = at::vec::fmadd(p, x2, fVec(5.12229709037114e-08f));
  p = at::vec::fmadd(p, x2, fVec(1.48572235717979e-05f));
  p = at::vec::fmadd(p, x2, fVec(6.37261928875436e-04f));
  p = at::vec::fmadd(p, x2, fVec(4.89352455891786e-03f));
  p = p * x;
  fVec q = at::vec::fmadd(x2, fVec(1.19825839466702e-06f), fVec(1.18534705686654e-04f));
  q = at::vec::fmadd(q, x2, fVec(2.26843463243900e-03f));
  q = at::vec::fmadd(q, x2, fVec(4.89352518554385e-03f));
  return fast_div(p, q);
}

inline void gelu_row(const float* u, float* y, int64_t n) {
  int64_t j = 0;
  for (; j + fVec::size() <= n; j += fVec::size()) {
    fVec x = fVec::loadu(u + j);
    fVec t = fast_tanh(fVec(kK) * (x + fVec(kC) * x * x * x));
    (fVec(0.5f) * x * (fVec(1.f) + t)).store(y + j);
  }
  for (; j < n; ++j) {
    float x = u[j];
    y[j] = 0.5f * x * (1.f + std::tanh(kK * (x + kC * x * x * x)));
  }
}

// g <- g * gelu'(u)
inline void gelu_grad_row(const float* u, float* g, int64_t n) {
  int64_t j = 0;
  for (; j + fVec::size() <= n; j += fVec::size()) {
    fVec x = fVec::loadu(u + j);
    fVec x2 = x * x;
    fVec t = fast_tanh(fVec(kK) * (x + fVec(kC) * x2 * x));
    fVec d = fVec(0.5f) * (fVec(1.f) + t) +
             fVec(0.5f * kK) * x * (fVec(1.f) - t * t) * (fVec(1.f) + fVec(3.f * kC) * x2);
    (fVec::loadu(g + j) * d).store(g + j);
  }
  for (; j < n; ++j) {
    float x = u[j];
    float t = std::tanh(kK * (x + kC * x * x * x));
    g[j] *= 0.5f * (1.f + t) + 0.5f * kK * x * (1.f - t * t) * (1.f + 3.f * kC * x * x);
  }
}

template <typename T>
inline void load_row(const T* src, float* dst, int64_t n) {
  if constexpr (std::is_same_v<T, float>) { std::copy(src, src + n, dst); }
  else { at::vec::convert(src, dst, n); }
}
template <typename T>
inline void store_row(const float* src, T* dst, int64_t n) {
  if constexpr (std::is_same_v<T, float>) { std::copy(src, src + n, dst); }
  else { at::vec::convert(src, dst, n); }
}

inline void add_bias(float* u, const float* b, int64_t n) {
  at::vec::map2<float>([](fVec a, fVec c) { return a + c; }, u, u, b, n);
}

void check(const torch::Tensor& x, const torch::Tensor& b) {
  TORCH_CHECK(x.device().is_cpu() && b.device().is_cpu(), "bias_gelu: CPU tensors only");
  TORCH_CHECK(x.is_contiguous(), "bias_gelu: x must be contiguous");
  TORCH_CHECK(b.scalar_type() == at::kFloat && (b.dim() == 1 || b.dim() == 2) && b.is_contiguous(),
              "bias_gelu: b must be a contiguous fp32 (n,) or (groups, n) tensor");
  TORCH_CHECK(x.size(-1) == b.size(-1), "bias_gelu: last dim of x must equal b's");
  const int64_t groups = b.dim() == 2 ? b.size(0) : 1;
  TORCH_CHECK((x.numel() / x.size(-1)) % groups == 0, "bias_gelu: rows of x must split evenly into bias groups");
  TORCH_CHECK(x.scalar_type() == at::kFloat || x.scalar_type() == at::kBFloat16, "bias_gelu: x must be fp32 or bf16");
}

}  // namespace

torch::Tensor bias_gelu_forward(torch::Tensor x, torch::Tensor b) {
  check(x, b);
  auto y = torch::empty_like(x);
  const int64_t n = b.size(-1), rows = x.numel() / n, per_group = rows / (b.dim() == 2 ? b.size(0) : 1);
  const float* bp = b.data_ptr<float>();
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, x.scalar_type(), "bias_gelu_forward", [&] {
    const scalar_t* xp = x.data_ptr<scalar_t>();
    scalar_t* yp = y.data_ptr<scalar_t>();
    at::parallel_for(0, rows, 16, [&](int64_t r0, int64_t r1) {
      std::vector<float> u(n), out(n);
      for (int64_t r = r0; r < r1; ++r) {
        load_row(xp + r * n, u.data(), n);
        add_bias(u.data(), bp + (r / per_group) * n, n);
        gelu_row(u.data(), out.data(), n);
        store_row(out.data(), yp + r * n, n);
      }
    });
  });
  return y;
}

// returns (gx, gb); gb is empty when need_bias_grad is false
std::vector<torch::Tensor> bias_gelu_backward(torch::Tensor gy, torch::Tensor x, torch::Tensor b, bool need_bias_grad) {
  check(x, b);
  gy = gy.to(x.scalar_type()).contiguous();
  TORCH_CHECK(gy.sizes() == x.sizes(), "bias_gelu_backward: gy and x differ in shape");
  auto gx = torch::empty_like(x);
  const int64_t n = b.size(-1), rows = x.numel() / n, groups = b.dim() == 2 ? b.size(0) : 1;
  const int64_t per_group = rows / groups;
  const float* bp = b.data_ptr<float>();
  const int64_t nt = at::get_num_threads();
  // per-thread partial bias sums (fixed partition -> deterministic for a given thread count)
  std::vector<float> partial(need_bias_grad ? nt * groups * n : 0, 0.f);
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, x.scalar_type(), "bias_gelu_backward", [&] {
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const scalar_t* gp = gy.data_ptr<scalar_t>();
    scalar_t* op = gx.data_ptr<scalar_t>();
    at::parallel_for(0, rows, 16, [&](int64_t r0, int64_t r1) {
      std::vector<float> u(n), g(n);
      float* acc0 = need_bias_grad ? partial.data() + at::get_thread_num() * groups * n : nullptr;
      for (int64_t r = r0; r < r1; ++r) {
        const int64_t grp = r / per_group;
        float* acc = acc0 ? acc0 + grp * n : nullptr;
        load_row(xp + r * n, u.data(), n);
        add_bias(u.data(), bp + grp * n, n);
        load_row(gp + r * n, g.data(), n);
        gelu_grad_row(u.data(), g.data(), n);
        store_row(g.data(), op + r * n, n);
        if (acc) at::vec::map2<float>([](fVec a, fVec c) { return a + c; }, acc, acc, g.data(), n);
      }
    });
  });
  torch::Tensor gb;
  if (need_bias_grad) {
    gb = torch::zeros_like(b);
    float* gbp = gb.data_ptr<float>();
    for (int64_t t = 0; t < nt; ++t)
      for (int64_t j = 0; j < groups * n; ++j) gbp[j] += partial[t * groups * n + j];
  }
  return {gx, gb};
}


// ---- bias + GELU + LayerNorm (+ per-group affine): the critic ensemble's hidden layer ----------
//   u = x + b[g], h = gelu(u), y = (h - mean(h)) * rstd * gamma[g] + beta[g], rstd = 1/sqrt(var(h) + eps)
// per row of n; the group g = row / (rows / G) is the ensemble member.

namespace {
inline float row_sum(const float* v, int64_t n) {
  return at::vec::reduce_all<float>([](fVec a, fVec c) { return a + c; }, v, n);
}
// h <- gelu(x + b), returns (mean, rstd) of h
template <typename T>
inline std::pair<float, float> gelu_ln_stats(const T* x, const float* b, float* u, float* h, int64_t n, float eps) {
  load_row(x, u, n);
  add_bias(u, b, n);
  gelu_row(u, h, n);
  const float mean = row_sum(h, n) / n;
  float var = at::vec::map_reduce_all<float>(
      [mean](fVec a) { return (a - fVec(mean)) * (a - fVec(mean)); }, [](fVec a, fVec c) { return a + c; }, h, n) / n;
  return {mean, 1.f / std::sqrt(var + eps)};
}
}  // namespace

torch::Tensor bias_gelu_ln_forward(torch::Tensor x, torch::Tensor b, torch::Tensor gamma, torch::Tensor beta, double eps) {
  check(x, b);
  TORCH_CHECK(gamma.sizes() == b.sizes() && beta.sizes() == b.sizes() && gamma.scalar_type() == at::kFloat &&
              beta.scalar_type() == at::kFloat && gamma.is_contiguous() && beta.is_contiguous(),
              "bias_gelu_ln: gamma and beta must be contiguous fp32 like b");
  auto y = torch::empty_like(x);
  const int64_t n = b.size(-1), rows = x.numel() / n, per_group = rows / (b.dim() == 2 ? b.size(0) : 1);
  const float *bp = b.data_ptr<float>(), *gp = gamma.data_ptr<float>(), *btp = beta.data_ptr<float>();
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, x.scalar_type(), "bias_gelu_ln_forward", [&] {
    const scalar_t* xp = x.data_ptr<scalar_t>();
    scalar_t* yp = y.data_ptr<scalar_t>();
    at::parallel_for(0, rows, 16, [&](int64_t r0, int64_t r1) {
      std::vector<float> u(n), h(n);
      for (int64_t r = r0; r < r1; ++r) {
        const int64_t off = (r / per_group) * n;
        auto [mean, rstd] = gelu_ln_stats(xp + r * n, bp + off, u.data(), h.data(), n, (float)eps);
        at::vec::map3<float>([mean, rstd](fVec a, fVec g, fVec c) { return (a - fVec(mean)) * fVec(rstd) * g + c; },
                             h.data(), h.data(), gp + off, btp + off, n);
        store_row(h.data(), yp + r * n, n);
      }
    });
  });
  return y;
}

// returns (gx, gb, ggamma, gbeta); the last three only when need_param_grads
std::vector<torch::Tensor> bias_gelu_ln_backward(torch::Tensor gy, torch::Tensor x, torch::Tensor b, torch::Tensor gamma,
                                                 double eps, bool need_param_grads) {
  check(x, b);
  gy = gy.to(x.scalar_type()).contiguous();
  TORCH_CHECK(gy.sizes() == x.sizes(), "bias_gelu_ln_backward: gy and x differ in shape");
  auto gx = torch::empty_like(x);
  const int64_t n = b.size(-1), rows = x.numel() / n, groups = b.dim() == 2 ? b.size(0) : 1;
  const int64_t per_group = rows / groups, nt = at::get_num_threads();
  const float *bp = b.data_ptr<float>(), *gmp = gamma.data_ptr<float>();
  // per thread: [gb | ggamma | gbeta], each groups * n
  std::vector<float> partial(need_param_grads ? nt * 3 * groups * n : 0, 0.f);
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, x.scalar_type(), "bias_gelu_ln_backward", [&] {
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const scalar_t* gyp = gy.data_ptr<scalar_t>();
    scalar_t* op = gx.data_ptr<scalar_t>();
    at::parallel_for(0, rows, 16, [&](int64_t r0, int64_t r1) {
      std::vector<float> u(n), h(n), dy(n), dxh(n);
      float* acc = need_param_grads ? partial.data() + at::get_thread_num() * 3 * groups * n : nullptr;
      for (int64_t r = r0; r < r1; ++r) {
        const int64_t grp = r / per_group, off = grp * n;
        auto [mean, rstd] = gelu_ln_stats(xp + r * n, bp + off, u.data(), h.data(), n, (float)eps);
        // h <- xhat
        at::vec::map<float>([mean, rstd](fVec a) { return (a - fVec(mean)) * fVec(rstd); }, h.data(), h.data(), n);
        load_row(gyp + r * n, dy.data(), n);
        if (acc) {
          float* ggam = acc + groups * n + off;
          float* gbet = acc + 2 * groups * n + off;
          at::vec::map3<float>([](fVec g, fVec d, fVec xh) { return g + d * xh; }, ggam, ggam, dy.data(), h.data(), n);
          at::vec::map2<float>([](fVec g, fVec d) { return g + d; }, gbet, gbet, dy.data(), n);
        }
        at::vec::map2<float>([](fVec d, fVec g) { return d * g; }, dxh.data(), dy.data(), gmp + off, n);  // dxhat
        const float m1 = row_sum(dxh.data(), n) / n;
        const float m2 = at::vec::map2_reduce_all<float>([](fVec a, fVec c) { return a * c; },
                                                          [](fVec a, fVec c) { return a + c; }, dxh.data(), h.data(), n) / n;
        // dh = rstd (dxhat - m1 - xhat m2), then through the GELU
        at::vec::map2<float>([rstd, m1, m2](fVec d, fVec xh) { return fVec(rstd) * (d - fVec(m1) - xh * fVec(m2)); },
                             dxh.data(), dxh.data(), h.data(), n);
        gelu_grad_row(u.data(), dxh.data(), n);
        store_row(dxh.data(), op + r * n, n);
        if (acc) at::vec::map2<float>([](fVec a, fVec c) { return a + c; }, acc + off, acc + off, dxh.data(), n);
      }
    });
  });
  torch::Tensor gb, ggamma, gbeta;
  if (need_param_grads) {
    gb = torch::zeros_like(b); ggamma = torch::zeros_like(b); gbeta = torch::zeros_like(b);
    float* outs[3] = {gb.data_ptr<float>(), ggamma.data_ptr<float>(), gbeta.data_ptr<float>()};
    for (int64_t t = 0; t < nt; ++t)
      for (int k = 0; k < 3; ++k)
        for (int64_t j = 0; j < groups * n; ++j) outs[k][j] += partial[(t * 3 + k) * groups * n + j];
  }
  return {gx, gb, ggamma, gbeta};
}

// at::parallel_for splits rows across threads only when this file is compiled with OpenMP
#ifdef _OPENMP
constexpr bool kOpenMP = true;
#else
constexpr bool kOpenMP = false;
#endif

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("vec_size", []() { return (int)fVec::size(); });
  m.def("openmp", []() { return kOpenMP; });
  // the GIL is released inside the kernels, as ATen's own ops do, so that Python threads overlap
  using release = py::call_guard<py::gil_scoped_release>;
  m.def("forward", &bias_gelu_forward, "y = gelu_tanh(x + b)", release());
  m.def("backward", &bias_gelu_backward, "(gy * gelu_tanh'(x + b), sum_rows of it)", release());
  m.def("ln_forward", &bias_gelu_ln_forward, "layer_norm(gelu_tanh(x + b)) * gamma + beta", release());
  m.def("ln_backward", &bias_gelu_ln_backward, "gradients of ln_forward", release());
}
