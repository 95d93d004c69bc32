// Fused SLAM loss kernels and Adam step (sgtool.slam.fused), compiled into the renderer's
// library (same flags: no FMA contraction, no fast-math).
//
// Losses (float32, HWC images, masks as one byte per pixel) return their value and the
// gradient of the value w.r.t. the prediction in one call:
//   sg_l1_f32       masked mean over pixels of the mean over C of |pred - target|;
//   sg_ssim_l1_f32  the same L1 (C = 3) plus the mean SSIM (Gaussian 11x11 window, sigma 1.5,
//                   valid windows, C1 = 0.01^2, C2 = 0.03^2) of where(mask, pred, target)
//                   against target, and the gradient of l1_w * L1 + ssim_w * (1 - SSIM);
//   sg_semantic_f32 the feature L1 and the cross-entropy of the classifier head (linear) on
//                   the rendered features, with the gradients of features and head;
//   sg_adam_f32     torch.optim.Adam's update over any number of tensors in one call.
// Semantics are those of sgtool/slam/losses.py (the torch oracle), including NaN propagation
// from pixels outside the mask (they enter the sums multiplied by 0, as in torch).
//
// Determinism: work is split into chunks whose boundaries depend only on the sizes (never on
// the thread count); each chunk writes its own outputs and its own partial sum (double; L1
// sums float lanes over blocks of 64 pixels first), and partial sums are added in chunk order. So the same inputs give bitwise the same outputs for
// any number of threads. Threads: OpenMP when compiled with -fopenmp (libgomp's pool, shared
// with torch, as rasterize.cpp), else std::thread with an atomic chunk counter.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <new>
#include <system_error>
#include <thread>
#include <vector>
#if defined(__AVX2__)
#include <immintrin.h>
#endif

#include "exp_neg.h"

namespace {

constexpr int64_t L1_CHUNK = 8192;  // pixels per chunk of the L1 kernels
constexpr int ROWS = 8;             // image rows per chunk of the SSIM kernel
constexpr int WIN = 11;             // SSIM window
constexpr int HALF = WIN - 1;       // pixels a valid window loses per axis
constexpr double SSIM_SIGMA = 1.5;
constexpr double SSIM_C1 = 0.01 * 0.01;
constexpr double SSIM_C2 = 0.03 * 0.03;
constexpr int64_t ADAM_CHUNK = 16384;  // elements per chunk of the Adam step
constexpr int64_t SEM_CHUNK = 1024;    // pixels per chunk of the semantic kernel

// body(k) for k in [0, n) on up to nt threads; results never depend on who ran which k.
template <typename Body>
void parallel_chunks(int64_t n, int nt, Body&& body) {
  nt = int(std::max<int64_t>(1, std::min<int64_t>({int64_t(nt), n, 256})));
  if (nt <= 1) {
    for (int64_t k = 0; k < n; ++k) body(k);
    return;
  }
#ifdef _OPENMP
  std::atomic<bool> failed{false};  // no exception may leave an OpenMP region
#pragma omp parallel for num_threads(nt) schedule(dynamic, 1)
  for (int64_t k = 0; k < n; ++k) {
    try {
      body(k);
    } catch (const std::bad_alloc&) {
      failed = true;
    }
  }
  if (failed) throw std::bad_alloc();
#else
  std::atomic<int64_t> next{0};
  std::atomic<bool> failed{false};
  auto worker = [&] {
    try {
      for (int64_t k = next.fetch_add(1); k < n; k = next.fetch_add(1)) body(k);
    } catch (const std::bad_alloc&) {
      failed = true;
      next = n;
    }
  };
  std::vector<std::thread> pool;
  for (int t = 1; t < nt; ++t) {
    try {
      pool.emplace_back(worker);
    } catch (const std::system_error&) {
      break;
    }
  }
  worker();
  for (auto& th : pool) th.join();
  if (failed) throw std::bad_alloc();
#endif
}

int64_t n_chunks(int64_t n, int64_t chunk) { return (n + chunk - 1) / chunk; }

// torch's sgn: +1, -1, 0 for 0, NaN for NaN; branch-free (selects), so loops vectorise
inline float sgn(float d) {
  const float s = float(d > 0.0f) - float(d < 0.0f);
  return d == d ? s : d;
}

int64_t count_mask(const uint8_t* mask, int64_t npix) {
  if (!mask) return npix;
  int64_t count = 0;
  for (int64_t p = 0; p < npix; ++p) count += mask[p] != 0;
  return count;
}

// Gradient scale of a masked L1 as torch's autograd forms it: (1 / max(count, 1)) / C.
inline float l1_scale(int64_t count, int64_t C) {
  const float denom = float(std::max<int64_t>(count, 1));
  return (1.0f / denom) / float(C);
}

constexpr int LANES = 8;   // independent float partial sums of the L1 kernels
constexpr int BLOCK = 64;  // pixels summed in float (LANES lanes) before the double sum

// Sum over pixels [p0, p1) of mask * sum_c |pred - target| (float partial sums over blocks of
// BLOCK pixels in LANES lanes, added to a double in a fixed order), and the gradient
// scale * mask * sgn(pred - target) into grad (when not null). A pixel outside the mask enters
// the sum as |d| * 0 (NaN stays NaN, as in torch).
template <int CC, bool GRAD, bool MASK>
double l1_chunk_t(const float* pred, const float* target, const uint8_t* mask, int64_t Cdyn,
                  int64_t p0, int64_t p1, float scale, float* grad) {
  const int64_t C = CC > 0 ? CC : Cdyn;
  double acc = 0.0;
  float tmp[BLOCK], mfs[BLOCK];
  for (int64_t b0 = p0; b0 < p1; b0 += BLOCK) {
    const int64_t nb = std::min<int64_t>(p1 - b0, BLOCK);
    const float* pp = pred + b0 * C;
    const float* tt = target + b0 * C;
    float* gg = GRAD ? grad + b0 * C : nullptr;
    // the mask as floats first: byte loads inside the loop below would alias its stores
    for (int64_t q = 0; q < nb; ++q) mfs[q] = MASK ? float(mask[b0 + q] != 0) : 1.0f;
    for (int64_t q = 0; q < nb; ++q) {
      const float mf = mfs[q];
      const float gs = scale * mf;
      float row = 0.0f;
      for (int64_t c = 0; c < C; ++c) {
        const float d = pp[q * C + c] - tt[q * C + c];
        row += std::fabs(d);
        if (GRAD) gg[q * C + c] = gs * sgn(d);
      }
      tmp[q] = row * mf;
    }
    for (int64_t q = nb; q < BLOCK; ++q) tmp[q] = 0.0f;
    float lanes[LANES] = {0, 0, 0, 0, 0, 0, 0, 0};
    for (int q = 0; q < BLOCK; q += LANES)
      for (int j = 0; j < LANES; ++j) lanes[j] += tmp[q + j];
    const float block = ((lanes[0] + lanes[1]) + (lanes[2] + lanes[3])) +
                        ((lanes[4] + lanes[5]) + (lanes[6] + lanes[7]));
    acc += double(block);
  }
  return acc;
}

template <bool GRAD, bool MASK>
double l1_chunk_c(const float* pred, const float* target, const uint8_t* mask, int64_t C,
                  int64_t p0, int64_t p1, float scale, float* grad) {
  if (C == 1) return l1_chunk_t<1, GRAD, MASK>(pred, target, mask, C, p0, p1, scale, grad);
  if (C == 3) return l1_chunk_t<3, GRAD, MASK>(pred, target, mask, C, p0, p1, scale, grad);
  if (C == 16) return l1_chunk_t<16, GRAD, MASK>(pred, target, mask, C, p0, p1, scale, grad);
  return l1_chunk_t<0, GRAD, MASK>(pred, target, mask, C, p0, p1, scale, grad);
}

double l1_chunk(const float* pred, const float* target, const uint8_t* mask, int64_t C,
                int64_t p0, int64_t p1, float scale, float* grad) {
  if (grad) {
    return mask ? l1_chunk_c<true, true>(pred, target, mask, C, p0, p1, scale, grad)
                : l1_chunk_c<true, false>(pred, target, mask, C, p0, p1, scale, grad);
  }
  return mask ? l1_chunk_c<false, true>(pred, target, mask, C, p0, p1, scale, grad)
              : l1_chunk_c<false, false>(pred, target, mask, C, p0, p1, scale, grad);
}

// Threads worth using for `elements` of light per-element work: 1 below MIN_PARALLEL (as
// torch's grain size: waking a second thread costs more than it saves). Never changes results.
constexpr int64_t MIN_PARALLEL = 65536;
inline int threads_for(int64_t elements, int nthreads) {
  return elements < MIN_PARALLEL ? 1 : nthreads;
}

// The normalised 1-D Gaussian of the SSIM window (torch builds the 2-D window as its outer
// product; the separable filter here differs from it by rounding only).
void ssim_taps(float* g) {
  double w[WIN], sum = 0.0;
  for (int k = 0; k < WIN; ++k) {
    const double x = k - (WIN - 1) / 2.0;
    w[k] = std::exp(-(x * x) / (2.0 * SSIM_SIGMA * SSIM_SIGMA));
    sum += w[k];
  }
  for (int k = 0; k < WIN; ++k) g[k] = float(w[k] / sum);
}

// exp(x) for x <= 0 (exp_neg.h); arguments below -80 give exp(-80) (~1.8e-35: never
// subnormal, a softmax weight that changes nothing).
constexpr float SEM_EXP_MIN = -80.0f;
inline float expf_neg(float x) { return cephes_exp_neg(x, SEM_EXP_MIN); }

struct SemanticArgs {
  int64_t F, C;
  const float *E, *T;
  const int64_t* labels;
  const uint8_t* mask;
  const float *W, *b;
  float s_feat, s_ce;  // gradient scales: w_feature / count / F and w_ce / count
  float* gE;
};

// One chunk [p0, p1) of sg_semantic_f32: sums = {sum_p sum_f |d|, sum_p ce_p} over counted
// pixels; gE rows and the chunk's classifier gradient gcls ([C, F] then [C]) when a.gE is set.
void semantic_chunk(const SemanticArgs& a, int64_t p0, int64_t p1, double* sums, float* gcls) {
  const int64_t F = a.F, C = a.C;
  const bool grad = a.gE != nullptr;
  std::vector<float> wt(size_t(F * C));  // W transposed, [F][C]
  for (int64_t c = 0; c < C; ++c)
    for (int64_t f = 0; f < F; ++f) wt[size_t(f * C + c)] = a.W[c * F + f];
  std::vector<float> z(static_cast<size_t>(C)), ez(static_cast<size_t>(C));
  std::vector<float> ge(static_cast<size_t>(F));
  double feat = 0.0, ce = 0.0;
  for (int64_t p = p0; p < p1; ++p) {
    const int64_t lab = a.labels[p];
    float* out_g = grad ? a.gE + p * F : nullptr;
    if (!(a.mask[p] && lab >= 0)) {
      if (grad)
        for (int64_t f = 0; f < F; ++f) out_g[f] = 0.0f;
      continue;
    }
    const float* e = a.E + p * F;
    const float* t = a.T + p * F;
    float row = 0.0f;
    for (int64_t f = 0; f < F; ++f) {
      const float d = e[f] - t[f];
      row += std::fabs(d);
      ge[size_t(f)] = a.s_feat * sgn(d);
    }
    feat += double(row);
    for (int64_t c = 0; c < C; ++c) z[size_t(c)] = 0.0f;
    for (int64_t f = 0; f < F; ++f)
      for (int64_t c = 0; c < C; ++c) z[size_t(c)] += wt[size_t(f * C + c)] * e[f];
    float zmax = -INFINITY;
    for (int64_t c = 0; c < C; ++c) {
      if (a.b) z[size_t(c)] += a.b[c];
      zmax = std::max(zmax, z[size_t(c)]);
    }
    float sum = 0.0f;
    for (int64_t c = 0; c < C; ++c) {
      ez[size_t(c)] = expf_neg(z[size_t(c)] - zmax);
      sum += ez[size_t(c)];
    }
    ce += double(zmax) + std::log(double(sum)) - double(z[size_t(lab)]);
    if (!grad) continue;
    const float inv = 1.0f / sum;
    for (int64_t c = 0; c < C; ++c) {
      // d ce_p / d z_c = softmax_c - [c == label], times w_ce / count
      const float dz = a.s_ce * (ez[size_t(c)] * inv - (c == lab ? 1.0f : 0.0f));
      const float* w = a.W + c * F;
      float* gw = gcls + c * F;
      for (int64_t f = 0; f < F; ++f) {
        ge[size_t(f)] += dz * w[f];
        gw[f] += dz * e[f];
      }
      gcls[C * F + c] += dz;
    }
    for (int64_t f = 0; f < F; ++f) out_g[f] = ge[size_t(f)];
  }
  sums[0] = feat;
  sums[1] = ce;
}

#if defined(__AVX2__)
// exp of 8 lanes <= 0: expf_neg's operations lane by lane
inline __m256 expf_neg8(__m256 x) { return cephes_exp_neg8(x, SEM_EXP_MIN); }

// sum of 8 lanes in a fixed order
inline float hsum8f(__m256 x) {
  alignas(32) float v[8];
  _mm256_store_ps(v, x);
  return ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7]));
}

// semantic_chunk for F == 16 and C <= 16 in AVX2 registers (classes in two 8-lane halves,
// padded lanes masked out of the softmax): the same sums up to float rounding order.
void semantic_chunk16(const SemanticArgs& a, int64_t p0, int64_t p1, double* sums, float* gcls) {
  const int64_t C = a.C;
  alignas(32) float wt[16][16] = {}, wc[16][16] = {}, bias[16] = {}, on[16] = {}, iota[16];
  for (int64_t c = 0; c < C; ++c) {
    on[c] = 1.0f;
    bias[c] = a.b ? a.b[c] : 0.0f;
    for (int f = 0; f < 16; ++f) wt[f][c] = wc[c][f] = a.W[c * 16 + f];
  }
  for (int c = 0; c < 16; ++c) iota[c] = float(c);
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
  const __m256 sign = _mm256_set1_ps(-0.0f);
  const __m256 on0 = _mm256_load_ps(on), on1 = _mm256_load_ps(on + 8);
  const __m256 b0 = _mm256_load_ps(bias), b1 = _mm256_load_ps(bias + 8);
  const __m256 sf = _mm256_set1_ps(a.s_feat), sc = _mm256_set1_ps(a.s_ce);
  const bool grad = a.gE != nullptr;
  alignas(32) float gw[16][16] = {}, zs[16], dzs[16];
  __m256 gb0 = zero, gb1 = zero;
  double feat = 0.0, ce = 0.0;
  for (int64_t p = p0; p < p1; ++p) {
    const int64_t lab = a.labels[p];
    float* out_g = grad ? a.gE + p * 16 : nullptr;
    if (!(a.mask[p] && lab >= 0)) {
      if (grad) {
        _mm256_storeu_ps(out_g, zero);
        _mm256_storeu_ps(out_g + 8, zero);
      }
      continue;
    }
    const float* e = a.E + p * 16;
    const __m256 e0 = _mm256_loadu_ps(e), e1 = _mm256_loadu_ps(e + 8);
    const __m256 d0 = _mm256_sub_ps(e0, _mm256_loadu_ps(a.T + p * 16));
    const __m256 d1 = _mm256_sub_ps(e1, _mm256_loadu_ps(a.T + p * 16 + 8));
    feat += double(hsum8f(_mm256_add_ps(_mm256_andnot_ps(sign, d0), _mm256_andnot_ps(sign, d1))));
    __m256 z0 = zero, z1 = zero;
    for (int f = 0; f < 16; ++f) {
      const __m256 ef = _mm256_set1_ps(e[f]);
      z0 = _mm256_add_ps(z0, _mm256_mul_ps(_mm256_load_ps(wt[f]), ef));
      z1 = _mm256_add_ps(z1, _mm256_mul_ps(_mm256_load_ps(wt[f] + 8), ef));
    }
    z0 = _mm256_add_ps(z0, b0);
    z1 = _mm256_add_ps(z1, b1);
    _mm256_store_ps(zs, z0);
    _mm256_store_ps(zs + 8, z1);
    float zmax = -INFINITY;
    for (int64_t c = 0; c < C; ++c) zmax = std::max(zmax, zs[c]);
    const __m256 zm = _mm256_set1_ps(zmax);
    const __m256 x0 = _mm256_and_ps(expf_neg8(_mm256_sub_ps(z0, zm)), _mm256_cmp_ps(on0, zero, _CMP_NEQ_OQ));
    const __m256 x1 = _mm256_and_ps(expf_neg8(_mm256_sub_ps(z1, zm)), _mm256_cmp_ps(on1, zero, _CMP_NEQ_OQ));
    const float sum = hsum8f(_mm256_add_ps(x0, x1));
    ce += double(zmax) + std::log(double(sum)) - double(zs[lab]);
    if (!grad) continue;
    const __m256 inv = _mm256_set1_ps(1.0f / sum), lb = _mm256_set1_ps(float(lab));
    const __m256 y0 = _mm256_and_ps(one, _mm256_cmp_ps(_mm256_load_ps(iota), lb, _CMP_EQ_OQ));
    const __m256 y1 = _mm256_and_ps(one, _mm256_cmp_ps(_mm256_load_ps(iota + 8), lb, _CMP_EQ_OQ));
    const __m256 dz0 = _mm256_mul_ps(sc, _mm256_sub_ps(_mm256_mul_ps(x0, inv), y0));
    const __m256 dz1 = _mm256_mul_ps(sc, _mm256_sub_ps(_mm256_mul_ps(x1, inv), y1));
    gb0 = _mm256_add_ps(gb0, dz0);
    gb1 = _mm256_add_ps(gb1, dz1);
    _mm256_store_ps(dzs, dz0);
    _mm256_store_ps(dzs + 8, dz1);
    // feature L1 gradient s_feat * sgn(d) (NaN stays NaN), then + sum_c dz_c W[c]
    auto sgn8 = [&](__m256 d) {
      const __m256 s = _mm256_sub_ps(_mm256_and_ps(one, _mm256_cmp_ps(d, zero, _CMP_GT_OQ)),
                                     _mm256_and_ps(one, _mm256_cmp_ps(d, zero, _CMP_LT_OQ)));
      return _mm256_blendv_ps(s, d, _mm256_cmp_ps(d, d, _CMP_UNORD_Q));
    };
    __m256 g0 = _mm256_mul_ps(sf, sgn8(d0)), g1 = _mm256_mul_ps(sf, sgn8(d1));
    for (int64_t c = 0; c < C; ++c) {
      const __m256 dz = _mm256_set1_ps(dzs[c]);
      g0 = _mm256_add_ps(g0, _mm256_mul_ps(dz, _mm256_load_ps(wc[c])));
      g1 = _mm256_add_ps(g1, _mm256_mul_ps(dz, _mm256_load_ps(wc[c] + 8)));
      _mm256_store_ps(gw[c], _mm256_add_ps(_mm256_load_ps(gw[c]), _mm256_mul_ps(dz, e0)));
      _mm256_store_ps(gw[c] + 8, _mm256_add_ps(_mm256_load_ps(gw[c] + 8), _mm256_mul_ps(dz, e1)));
    }
    _mm256_storeu_ps(out_g, g0);
    _mm256_storeu_ps(out_g + 8, g1);
  }
  sums[0] = feat;
  sums[1] = ce;
  if (grad) {
    alignas(32) float gbs[16];
    _mm256_store_ps(gbs, gb0);
    _mm256_store_ps(gbs + 8, gb1);
    for (int64_t c = 0; c < C; ++c) {
      for (int f = 0; f < 16; ++f) gcls[c * 16 + f] = gw[c][f];
      gcls[C * 16 + c] = gbs[c];
    }
  }
}
#endif

#if defined(__FMA__)
inline float madd(float a, float b, float c) { return std::fma(a, b, c); }
#else
inline float madd(float a, float b, float c) { return a * b + c; }
#endif

// Per-thread scratch of sg_ssim_l1_f32, kept from call to call (a fresh ~2 MB a call cost
// page faults and a memset, ~15 % of the kernel at 156x116). Every call overwrites all of X,
// Y and Hf that it reads, and all of P's interior; P's zero padding is never written, so P
// is zeroed only when its shape changes. Results do not depend on what a buffer held.
struct SsimScratch {
  std::vector<float> X, Y, Hf, P;
  int64_t p_h = -1, p_w = -1;  // the shape P's zero padding was laid out for
  static std::vector<float>& at_least(std::vector<float>& v, size_t n) {
    if (v.size() < n) v.resize(n);
    return v;
  }
};

SsimScratch& ssim_scratch() {
  static thread_local SsimScratch scratch;
  return scratch;
}

}  // namespace

extern "C" {

int sg_losses_abi_version() { return 2; }

// Masked L1 of pred/target [npix, C] (C >= 1), mask [npix] bytes or null (all pixels).
// out[0] = sum of mask * mean_c |d| over pixels, out[1] = max(count, 1) (the loss is
// out[0] / out[1]); grad [npix, C] (or null) = d loss / d pred. Returns 0, or 2 when out of
// memory.
int sg_l1_f32(int64_t npix, int64_t C, const float* pred, const float* target,
              const uint8_t* mask, double* out, float* grad, int nthreads) {
  try {
    const int64_t count = count_mask(mask, npix);
    const float scale = l1_scale(count, C);
    const int64_t nk = n_chunks(npix, L1_CHUNK);
    std::vector<double> part(size_t(std::max<int64_t>(nk, 1)), 0.0);
    parallel_chunks(nk, threads_for(npix * C, nthreads), [&](int64_t k) {
      const int64_t p0 = k * L1_CHUNK, p1 = std::min(npix, p0 + L1_CHUNK);
      part[size_t(k)] = l1_chunk(pred, target, mask, C, p0, p1, scale, grad);
    });
    double sum = 0.0;
    for (int64_t k = 0; k < nk; ++k) sum += part[size_t(k)];
    out[0] = sum / double(C);
    out[1] = double(std::max<int64_t>(count, 1));
    return 0;
  } catch (const std::bad_alloc&) {
    return 2;
  }
}

// Tracking loss: rgb [npix, 3] and depth [npix] L1 over the same mask (not null).
// out = {sum rgb, sum depth, max(count, 1)}; grads scaled by w_rgb and w_depth (torch's
// order: weight / count / C), either may be null.
int sg_tracking_l1_f32(int64_t npix, const float* rgb, const float* depth, const float* t_rgb,
                       const float* t_depth, const uint8_t* mask, float w_rgb, float w_depth,
                       double* out, float* g_rgb, float* g_depth, int nthreads) {
  try {
    const int64_t count = count_mask(mask, npix);
    const float denom = float(std::max<int64_t>(count, 1));
    const float s_rgb = (w_rgb / denom) / 3.0f, s_depth = (w_depth / denom) / 1.0f;
    const int64_t nk = n_chunks(npix, L1_CHUNK);
    std::vector<double> part(size_t(2 * std::max<int64_t>(nk, 1)), 0.0);
    parallel_chunks(nk, threads_for(npix * 4, nthreads), [&](int64_t k) {
      const int64_t p0 = k * L1_CHUNK, p1 = std::min(npix, p0 + L1_CHUNK);
      part[size_t(2 * k)] = l1_chunk(rgb, t_rgb, mask, 3, p0, p1, s_rgb, g_rgb);
      part[size_t(2 * k + 1)] = l1_chunk(depth, t_depth, mask, 1, p0, p1, s_depth, g_depth);
    });
    double a = 0.0, b = 0.0;
    for (int64_t k = 0; k < nk; ++k) {
      a += part[size_t(2 * k)];
      b += part[size_t(2 * k + 1)];
    }
    out[0] = a / 3.0;
    out[1] = b;
    out[2] = double(std::max<int64_t>(count, 1));
    return 0;
  } catch (const std::bad_alloc&) {
    return 2;
  }
}

// rgb mapping term of pred/target [H, W, 3], mask [H, W] bytes or null; H, W >= 11.
// out = {L1 sum, max(count, 1), SSIM sum, number of SSIM terms (3 (H-10) (W-10))};
// grad [H, W, 3] (or null) = d/d pred of  l1_w * L1 + ssim_w * (1 - SSIM).
int sg_ssim_l1_f32(int64_t H, int64_t W, const float* pred, const float* target,
                   const uint8_t* mask, float l1_w, double ssim_w, double* out, float* grad,
                   int nthreads) {
  if (H < WIN || W < WIN) return 3;
  try {
    const int64_t npix = H * W, Ho = H - HALF, Wo = W - HALF;
    const int64_t Wp = Wo + 2 * HALF;  // width of the zero-padded gradient maps
    const int64_t Hp = Ho + 2 * HALF;  // their height
    float g[WIN];
    ssim_taps(g);
    const int64_t count = count_mask(mask, npix);
    const float denom = float(std::max<int64_t>(count, 1));
    const float s_l1 = (l1_w / denom) / 3.0f;
    // K = d(loss) / d(ssim of one window) = -ssim_w / (3 Ho Wo)
    const double K = -ssim_w / double(3 * Ho * Wo);

    SsimScratch& scratch = ssim_scratch();
    // planar x = where(mask, pred, target) and y = target, [3][H][W]
    std::vector<float>& X = scratch.at_least(scratch.X, size_t(3 * npix));
    std::vector<float>& Y = scratch.at_least(scratch.Y, size_t(3 * npix));
    // horizontally filtered x, y, xx, yy, xy: [5][3][H][Wo]
    std::vector<float>& Hf = scratch.at_least(scratch.Hf, size_t(5 * 3 * H * Wo));
    // gradient maps (dmu_x, dE_xx, dE_xy) zero-padded by HALF on every side: [3][3][Hp][Wp]
    const bool want_grad = grad != nullptr;
    std::vector<float>& P = scratch.P;
    if (want_grad && (scratch.p_h != Hp || scratch.p_w != Wp)) {
      scratch.p_h = scratch.p_w = -1;  // (if assign throws, the next call zeroes again)
      P.assign(size_t(3 * 3 * Hp * Wp), 0.0f);
      scratch.p_h = Hp;
      scratch.p_w = Wp;
    }

    const int64_t row_chunks = n_chunks(H, ROWS);
    std::vector<double> l1_part(size_t(row_chunks), 0.0);
    // phase 1: L1 (sum and gradient), planar copies, horizontal filtering (by chunks of rows)
    parallel_chunks(row_chunks, nthreads, [&](int64_t k) {
      const int64_t r0 = k * ROWS, r1 = std::min(H, r0 + ROWS);
      l1_part[size_t(k)] =
          l1_chunk(pred, target, mask, 3, r0 * W, r1 * W, s_l1, want_grad ? grad : nullptr);
      std::vector<float> prod(size_t(6 * W));
      float* keep = prod.data() + 5 * W;  // the mask row as floats (byte loads would alias)
      for (int64_t r = r0; r < r1; ++r) {
        for (int64_t j = 0; j < W; ++j) keep[j] = mask ? float(mask[r * W + j] != 0) : 1.0f;
        for (int c = 0; c < 3; ++c) {
          float* x = X.data() + (c * H + r) * W;
          float* y = Y.data() + (c * H + r) * W;
          const float* pr = pred + r * W * 3;
          const float* tr = target + r * W * 3;
          for (int64_t j = 0; j < W; ++j) {
            const float t = tr[j * 3 + c];
            x[j] = keep[j] != 0.0f ? pr[j * 3 + c] : t;
            y[j] = t;
          }
          float* px = prod.data();
          float *py = px + W, *pxx = py + W, *pyy = pxx + W, *pxy = pyy + W;
          for (int64_t j = 0; j < W; ++j) {
            px[j] = x[j];
            py[j] = y[j];
            pxx[j] = x[j] * x[j];
            pyy[j] = y[j] * y[j];
            pxy[j] = x[j] * y[j];
          }
          for (int m = 0; m < 5; ++m) {
            const float* in = prod.data() + m * W;
            float* o = Hf.data() + ((m * 3 + c) * H + r) * Wo;
            for (int64_t j = 0; j < Wo; ++j) o[j] = g[0] * in[j];
            for (int t = 1; t < WIN; ++t) {
              const float gt = g[t];
              const float* it = in + t;
              for (int64_t j = 0; j < Wo; ++j) o[j] = o[j] + gt * it[j];
            }
          }
        }
      }
    });

    // phase 2: vertical filtering, SSIM per window and its gradient maps (by output rows)
    const int64_t out_chunks = n_chunks(Ho, ROWS);
    std::vector<double> ssim_part(size_t(out_chunks), 0.0);
    parallel_chunks(out_chunks, nthreads, [&](int64_t k) {
      const int64_t i0 = k * ROWS, i1 = std::min(Ho, i0 + ROWS);
      std::vector<float> v(size_t(5 * Wo));
      double acc = 0.0;
      for (int64_t i = i0; i < i1; ++i) {
        for (int c = 0; c < 3; ++c) {
          for (int m = 0; m < 5; ++m) {
            float* o = v.data() + m * Wo;
            const float* base = Hf.data() + ((m * 3 + c) * H + i) * Wo;
            for (int64_t j = 0; j < Wo; ++j) o[j] = g[0] * base[j];
            for (int t = 1; t < WIN; ++t) {
              const float gt = g[t];
              const float* it = base + t * Wo;
              for (int64_t j = 0; j < Wo; ++j) o[j] = o[j] + gt * it[j];
            }
          }
          const float *mx = v.data(), *my = mx + Wo, *exx = my + Wo, *eyy = exx + Wo,
                      *exy = eyy + Wo;
          float* pa = want_grad ? P.data() + ((0 * 3 + c) * Hp + i + HALF) * Wp + HALF : nullptr;
          float* pb = want_grad ? P.data() + ((1 * 3 + c) * Hp + i + HALF) * Wp + HALF : nullptr;
          float* pc = want_grad ? P.data() + ((2 * 3 + c) * Hp + i + HALF) * Wp + HALF : nullptr;
          for (int64_t j = 0; j < Wo; ++j) {
            const double ux = mx[j], uy = my[j];
            const double sxx = double(exx[j]) - ux * ux, syy = double(eyy[j]) - uy * uy;
            const double sxy = double(exy[j]) - ux * uy;
            const double a1 = 2.0 * ux * uy + SSIM_C1, a2 = 2.0 * sxy + SSIM_C2;
            const double b1 = ux * ux + uy * uy + SSIM_C1, b2 = sxx + syy + SSIM_C2;
            const double den = b1 * b2;
            const double s = (a1 * a2) / den;
            acc += s;
            if (want_grad) {
              const double d_a1 = a2 / den, d_a2 = a1 / den;
              const double d_b1 = -s / b1, d_b2 = -s / b2;
              pa[j] = float(K * (2.0 * uy * (d_a1 - d_a2) + 2.0 * ux * (d_b1 - d_b2)));
              pb[j] = float(K * d_b2);
              pc[j] = float(K * 2.0 * d_a2);
            }
          }
        }
      }
      ssim_part[size_t(k)] = acc;
    });

    // phase 3: transposed filtering of the gradient maps, vertical then horizontal, and
    // grad += where(mask, Gt(a) + 2 x Gt(b) + y Gt(c), 0) (by chunks of image rows)
    if (want_grad) {
      parallel_chunks(row_chunks, nthreads, [&](int64_t k) {
        const int64_t r0 = k * ROWS, r1 = std::min(H, r0 + ROWS);
        std::vector<float> t(static_cast<size_t>(Wp)), u(static_cast<size_t>(4 * W));
        float* keep = u.data() + 3 * W;  // the mask row as floats
        for (int64_t r = r0; r < r1; ++r) {
          for (int64_t j = 0; j < W; ++j) keep[j] = mask ? float(mask[r * W + j] != 0) : 1.0f;
          for (int c = 0; c < 3; ++c) {
            for (int m = 0; m < 3; ++m) {
              // t[j] = sum_k g[k] P[r - k + HALF][j]  (padded rows: zero outside the image)
              const float* base = P.data() + (m * 3 + c) * Hp * Wp;
              for (int64_t j = 0; j < Wp; ++j) t[size_t(j)] = g[0] * base[(r + HALF) * Wp + j];
              for (int kk = 1; kk < WIN; ++kk) {
                const float gk = g[kk];
                const float* row = base + (r - kk + HALF) * Wp;
                for (int64_t j = 0; j < Wp; ++j) t[size_t(j)] = t[size_t(j)] + gk * row[j];
              }
              // u[col] = sum_k g[k] t[col - k + HALF]
              float* o = u.data() + m * W;
              for (int64_t j = 0; j < W; ++j) o[j] = g[0] * t[size_t(j + HALF)];
              for (int kk = 1; kk < WIN; ++kk) {
                const float gk = g[kk];
                const float* tk = t.data() + HALF - kk;
                for (int64_t j = 0; j < W; ++j) o[j] = o[j] + gk * tk[j];
              }
            }
            const float* x = X.data() + (c * H + r) * W;
            const float* y = Y.data() + (c * H + r) * W;
            const float *ua = u.data(), *ub = ua + W, *uc = ub + W;
            float* gr = grad + r * W * 3;
            for (int64_t j = 0; j < W; ++j) {
              const float gs = ua[j] + 2.0f * x[j] * ub[j] + y[j] * uc[j];
              gr[j * 3 + c] = keep[j] != 0.0f ? gr[j * 3 + c] + gs : gr[j * 3 + c];
            }
          }
        }
      });
    }
    double l1 = 0.0, ss = 0.0;
    for (int64_t k = 0; k < row_chunks; ++k) l1 += l1_part[size_t(k)];
    for (int64_t k = 0; k < out_chunks; ++k) ss += ssim_part[size_t(k)];
    out[0] = l1 / 3.0;
    out[1] = double(std::max<int64_t>(count, 1));
    out[2] = ss;
    out[3] = double(3 * Ho * Wo);
    return 0;
  } catch (const std::bad_alloc&) {
    return 2;
  }
}

// torch.optim.Adam's single-tensor update, in place, for n tensors in one call, with the
// roundings of torch's vectorised CPU kernels (lerp_ and addcmul_ are fused multiply-adds
// there, addcdiv_ is p + (value * m) / denom):
//   m = fma(w1, g - m, m);  v = fma(w2 * g, g, v * b2);
//   p = p + (neg_step * m) / (sqrt(v) / bias2_sqrt + eps)
// (an explicit fma, not a contraction; builds without -mfma use a multiply and an add).
// scalars [n][5] (float): w1 = 1 - beta1, b2 = beta2, w2 = 1 - beta2, bias2_sqrt =
// sqrt(1 - beta2^step), eps; neg_step [n] (float) = -lr / (1 - beta1^step).
int sg_adam_f32(int64_t n, const int64_t* sizes, float* const* params, const float* const* grads,
                float* const* exp_avg, float* const* exp_avg_sq, const float* scalars,
                const float* neg_step, int nthreads) {
  try {
    std::vector<int64_t> first(size_t(n) + 1, 0);  // first chunk of every tensor
    for (int64_t i = 0; i < n; ++i) first[size_t(i) + 1] = first[size_t(i)] + n_chunks(sizes[i], ADAM_CHUNK);
    const int64_t total = first[size_t(n)];
    parallel_chunks(total, nthreads, [&](int64_t k) {
      const int64_t i = std::upper_bound(first.begin(), first.end(), k) - first.begin() - 1;
      const int64_t e0 = (k - first[size_t(i)]) * ADAM_CHUNK;
      const int64_t e1 = std::min(sizes[i], e0 + ADAM_CHUNK);
      const float* sc = scalars + 5 * i;
      const float w1 = sc[0], b2 = sc[1], w2 = sc[2], bias2 = sc[3], eps = sc[4];
      const float step = neg_step[i];
      float* p = params[i];
      const float* gr = grads[i];
      float* m = exp_avg[i];
      float* v = exp_avg_sq[i];
      for (int64_t e = e0; e < e1; ++e) {
        const float ge = gr[e];
        const float me = madd(w1, ge - m[e], m[e]);
        const float ve = madd(w2 * ge, ge, v[e] * b2);
        m[e] = me;
        v[e] = ve;
        p[e] = p[e] + (step * me) / (std::sqrt(ve) / bias2 + eps);
      }
    });
    return 0;
  } catch (const std::bad_alloc&) {
    return 2;
  }
}

// Semantic terms of the mapping loss over the pixels p with mask[p] and labels[p] >= 0:
//   feature = mean_p mean_f |E[p, f] - T[p, f]|,
//   ce      = mean_p (logsumexp_c z[p, c] - z[p, labels[p]]),  z[p] = W E[p] + b,
// E, T [npix, F], W [C, F], b [C] (or null: no bias), labels [npix] int64, mask [npix] bytes.
// out = {feature sum, ce sum, max(count, 1)}; with gE not null, gE [npix, F] (0 off the mask),
// gW [C, F] and gb [C] (gb ignored without b) = the gradients of
// w_feature * feature + w_ce * ce. Chunks of SEM_CHUNK pixels keep their own loss sums and
// classifier gradients (float within a chunk, double across chunks, added in chunk order):
// bitwise the same for any thread count. AVX2 builds run F = 16, C <= 16 (the usual head) in
// registers (semantic_chunk16), other sizes on the generic loop; the two differ by the order
// of float sums only.
// Returns 0; 2 out of memory; 3 a label >= C on a counted pixel.
int sg_semantic_f32(int64_t npix, int64_t F, int64_t C, const float* E, const float* T,
                    const int64_t* labels, const uint8_t* mask, const float* Wt, const float* b,
                    float w_feature, float w_ce, double* out, float* gE, float* gW, float* gb,
                    int nthreads) {
  try {
    int64_t count = 0;
    for (int64_t p = 0; p < npix; ++p) {
      if (mask[p] && labels[p] >= 0) {
        if (labels[p] >= C) return 3;
        ++count;
      }
    }
    const float denom = float(std::max<int64_t>(count, 1));
    const SemanticArgs a{F, C, E, T, labels, mask, Wt, b,
                         (w_feature / denom) / float(F),  // torch: weight / count / F
                         w_ce / denom, gE};
    const bool want_grad = gE != nullptr;
    const int64_t nk = n_chunks(npix, SEM_CHUNK);
    const int64_t G = C * F + C;  // classifier gradient entries of one chunk
    std::vector<double> part(size_t(2 * std::max<int64_t>(nk, 1)), 0.0);
    std::vector<double> gpart(want_grad ? size_t(nk * G) : 0, 0.0);
    parallel_chunks(nk, threads_for(npix * C * F, nthreads), [&](int64_t k) {
      const int64_t p0 = k * SEM_CHUNK, p1 = std::min(npix, p0 + SEM_CHUNK);
      std::vector<float> gcls(want_grad ? size_t(G) : 0, 0.0f);
      double sums[2];
#if defined(__AVX2__)
      if (F == 16 && C <= 16)
        semantic_chunk16(a, p0, p1, sums, gcls.data());
      else
#endif
        semantic_chunk(a, p0, p1, sums, gcls.data());
      part[size_t(2 * k)] = sums[0];
      part[size_t(2 * k + 1)] = sums[1];
      if (want_grad)
        for (int64_t j = 0; j < G; ++j) gpart[size_t(k * G + j)] = double(gcls[size_t(j)]);
    });
    double feat = 0.0, ce = 0.0;
    for (int64_t k = 0; k < nk; ++k) {
      feat += part[size_t(2 * k)];
      ce += part[size_t(2 * k + 1)];
    }
    out[0] = feat / double(F);
    out[1] = ce;
    out[2] = double(std::max<int64_t>(count, 1));
    if (want_grad) {
      for (int64_t j = 0; j < G; ++j) {
        double acc = 0.0;
        for (int64_t k = 0; k < nk; ++k) acc += gpart[size_t(k * G + j)];
        if (j < C * F)
          gW[j] = float(acc);
        else if (gb)
          gb[j - C * F] = float(acc);
      }
    }
    return 0;
  } catch (const std::bad_alloc&) {
    return 2;
  }
}

}  // extern "C"
