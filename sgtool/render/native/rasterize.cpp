// Native CPU rasterizer for isotropic Gaussians (sgtool backend "native").
//
// Plain C++17 with a C ABI (loaded from Python with ctypes), so building needs only a C++
// compiler: no Python headers, no torch headers, no ABI coupling to the torch version.
// Threads: OpenMP when compiled with -fopenmp (libgomp's pool, shared with torch), else
// std::thread; AVX2 row loops when compiled with -mavx2 (the same alphas, transmittances and
// images as the scalar path, bit for bit; gradient sums are only reordered). AVX2 builds on
// x86-64 also carry AVX-512 versions of the float forward and backward that work by tile rows
// (composite_tile_rows, replay_tile_rows), picked at run time where the CPU has AVX-512F:
// bitwise the AVX2 results, with no data-dependent inner loops.
//
// Input: the Gaussians' camera-frame centres (torch computes w2c @ means, one matrix product,
// so the values are bitwise those of sgtool/render/projection.py), radii, colours, opacities
// and features. One forward call projects them (the formulas of projection.py, operation for
// operation), culls the invisible ones, sorts the rest front to back (ascending depth, ties by
// index: a stable radix sort) and packs them with their channels chan = [rgb, features, depth]
// (C = 3 + F + 1, rows zero-padded to CP, a multiple of 8, 64-byte aligned).
// The math contract is sgtool/render/types.py (same as render/dense.py):
//   power = 0.5 * (((x - u) / su)^2 + ((y - v) / sv)^2), skipped when power > POWER_MAX;
//   alpha = min(ALPHA_MAX, opacity * exp(-power)), skipped when alpha < ALPHA_MIN;
//   a pixel stops before the Gaussian that would bring its transmittance below T_MIN;
//   out = sum_i alpha_i T_i chan_i, silhouette = sum_i alpha_i T_i, background 0.
// exp(-power) is evaluated as exp(-dx^2 / 2) * exp(-dy^2 / 2) (about 2 ulp from exp(-power)).
//
// Forward: Gaussians are binned into 16x16 tiles by their 3-sigma pixel boxes (a counting sort
// that keeps depth order inside every tile, counted and filled in parallel); tiles are
// composited in parallel, each tile Gaussian-major (for every Gaussian of the tile list only
// the still-live pixels of its box are visited, tracked with one bit mask per tile row), which
// gives every pixel exactly the front-to-back order of the contract.
// When gradients are wanted the forward returns a Frame handle that keeps what the backward
// needs: the packed Gaussians, the tile bins, and every pixel's final transmittance and last
// contributing list position (the backward neither re-projects, re-sorts nor re-bins).
// Backward: every tile replays its list back to front from the saved final transmittance
// (T_i = T_{i+1} / (1 - alpha_i), suffix sums accumulated exactly). Each (tile, Gaussian) pair
// writes its own gradient row, and the rows are summed per Gaussian in a fixed order, so the
// result is bitwise reproducible for any thread count and schedule. The projection's chain
// rule then gives gradients for the camera-frame centres and radii (torch carries them on to
// the means and the pose).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <new>
#include <vector>

#include <atomic>
#include <system_error>
#include <thread>
#include <utility>
#if defined(__AVX2__)
#include <immintrin.h>
#endif
#include <type_traits>

#include "exp_neg.h"

// AVX2 builds on x86-64 with GCC or Clang also carry an AVX-512 forward path (functions
// compiled for AVX-512 by attribute), used only when the CPU reports AVX-512F at run time.
#if defined(__AVX2__) && defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define SG_X86_DISPATCH 1
#define SG_AVX512 __attribute__((target("avx512f")))
#include <cpuid.h>
#endif

namespace {

constexpr int TILE = 16;
constexpr int TILE_PIX = TILE * TILE;
constexpr double POWER_MAX = 4.5;
constexpr double ALPHA_MIN = 1.0 / 255.0;
constexpr double ALPHA_MAX = 0.99;
constexpr double T_MIN = 1e-4;
constexpr double EXT = 3.0;       // sqrt(2 * POWER_MAX): the 3-sigma box
constexpr double BOX_EPS = 1e-3;  // pixels of slack so rounding never drops a covered pixel
constexpr int NGEO = 5;           // per-Gaussian geometric grads: u, v, su, sv, opacity

// 64-byte aligned storage: channel rows (CP floats, a multiple of 8) then never straddle a
// cache line with one 32-byte load or store.
constexpr std::align_val_t ALIGN{64};

template <typename T>
struct Aligned {
  using value_type = T;
  Aligned() = default;
  template <typename U>
  Aligned(const Aligned<U>&) {}
  T* allocate(size_t n) { return static_cast<T*>(::operator new(n * sizeof(T), ALIGN)); }
  void deallocate(T* p, size_t) { ::operator delete(p, ALIGN); }
  // resize() default-initialises (no zero fill: every user writes before it reads)
  template <typename U>
  void construct(U* p) noexcept {
    ::new (static_cast<void*>(p)) U;
  }
  template <typename U, typename... Args>
  void construct(U* p, Args&&... args) {
    ::new (static_cast<void*>(p)) U(std::forward<Args>(args)...);
  }
  template <typename U>
  bool operator==(const Aligned<U>&) const { return true; }
  template <typename U>
  bool operator!=(const Aligned<U>&) const { return false; }
};

template <typename T>
using avector = std::vector<T, Aligned<T>>;

struct AlignedDelete {
  template <typename T>
  void operator()(T* p) const { ::operator delete[](p, ALIGN); }
};

// n uninitialised Ts, 64-byte aligned; null when out of memory
template <typename T>
std::unique_ptr<T[], AlignedDelete> aligned_buffer(size_t n) {
  return std::unique_ptr<T[], AlignedDelete>(
      static_cast<T*>(::operator new[](std::max<size_t>(n, 1) * sizeof(T), ALIGN, std::nothrow)));
}

struct Box {
  int x0, x1, y0, y1;  // inclusive pixel range, empty when x0 > x1
};

template <typename T>
Box pixel_box(const T* uv, const T* sigma, int64_t i, int W, int H) {
  const double u = uv[2 * i], v = uv[2 * i + 1];
  const double eu = EXT * double(sigma[2 * i]) + BOX_EPS;
  const double ev = EXT * double(sigma[2 * i + 1]) + BOX_EPS;
  double x0 = std::ceil(u - eu), x1 = std::floor(u + eu);
  double y0 = std::ceil(v - ev), y1 = std::floor(v + ev);
  // NaN fails every comparison below and yields an empty box
  if (!(x0 <= x1) || !(y0 <= y1)) return {1, 0, 1, 0};
  x0 = std::max(x0, 0.0);
  y0 = std::max(y0, 0.0);
  x1 = std::min(x1, double(W - 1));
  y1 = std::min(y1, double(H - 1));
  if (!(x0 <= x1) || !(y0 <= y1)) return {1, 0, 1, 0};
  return {int(x0), int(x1), int(y0), int(y1)};
}

int clamp_threads(int64_t n) { return int(std::max<int64_t>(1, std::min<int64_t>(n, 256))); }

// Run region() on nt threads (this one included) and wait for all of them; work is shared
// through atomic counters (dynamic scheduling), so the results never depend on which thread
// did what. With OpenMP the threads are libgomp's pool, the same one torch uses (no second set
// of threads competing with torch's spinning workers); without it, std::thread (if a thread
// cannot be started, fewer run).
template <typename Region>
void parallel_region(int nt, Region&& region) {
#ifdef _OPENMP
#pragma omp parallel num_threads(nt)
  region();
#else
  std::vector<std::thread> pool;
  for (int t = 1; t < nt; ++t) {
    try {
      pool.emplace_back([&region] { region(); });
    } catch (const std::system_error&) {
      break;
    }
  }
  region();
  for (auto& th : pool) th.join();
#endif
}

// Arguments of the float exp are clamped here: exp(-20) is about 2e-9, so products of two
// factors with an opacity and a transmittance stay far from the subnormal range (subnormal
// arithmetic is 100x slower, and the masked-off lanes of a footprint compute such products).
// No value that is used changes: a factor below exp(-20) means power > 20 > POWER_MAX.
constexpr float EXP_NEG_MIN = -20.0f;

// exp(x) for x <= 0: float is Cephes' branch-free expf (exp_neg.h) so that the loops over a
// footprint's columns and rows vectorise; double uses the C library.
inline float exp_neg(float x) { return cephes_exp_neg(x, EXP_NEG_MIN); }

inline double exp_neg(double x) { return std::exp(x); }

// The part of a Gaussian's pixel box inside one tile: tile rows ra..rb, columns as a bit mask.
struct TileSpan {
  int ra, rb;      // tile rows of the box, inclusive
  uint32_t cols;   // bit b set for the box's columns

  // false when the box misses the tile [tx0, tx1] x [ty0, ty1]
  bool clip(const Box& bx, int tx0, int tx1, int ty0, int ty1) {
    const int xa = std::max(bx.x0, tx0), xb = std::min(bx.x1, tx1);
    const int ya = std::max(bx.y0, ty0), yb = std::min(bx.y1, ty1);
    if (xa > xb || ya > yb) return false;
    cols = ((uint32_t(1) << (xb - xa + 1)) - 1) << (xa - tx0);
    ra = ya - ty0;
    rb = yb - ty0;
    return true;
  }

  // bit r set for the box's rows
  uint32_t rows() const { return ((uint32_t(2) << rb) - 1) & ~((uint32_t(1) << ra) - 1); }
};

// One Gaussian over the part of its box inside one tile. Arrays are indexed by tile column b
// (pixel x = tx0 + b) and tile row r (pixel y = ty0 + r).
template <typename T>
struct Footprint : TileSpan {
  T dx[TILE], ax[TILE], ex[TILE];  // (x - u) / su, its square and exp(-square / 2)
  T dy[TILE], ay[TILE], ey[TILE];  // the same per row, so exp(-power) = ex * ey

  // some row of the box has one of its columns set in rowbits
  bool any(const uint32_t* rowbits) const {
    uint32_t acc = 0;
    for (int r = ra; r <= rb; ++r) acc |= rowbits[r];
    return (acc & cols) != 0;
  }

  // all 16 columns and rows (fixed trip counts vectorise); entries outside the box are unused
  void offsets(int tx0, int ty0, T u, T v, T su, T sv) {
    for (int b = 0; b < TILE; ++b) {
      const T d = (T(tx0 + b) - u) / su;
      dx[b] = d;
      ax[b] = d * d;
    }
    for (int b = 0; b < TILE; ++b) ex[b] = exp_neg(T(-0.5) * ax[b]);
    for (int r = 0; r < TILE; ++r) {
      const T d = (T(ty0 + r) - v) / sv;
      dy[r] = d;
      ay[r] = d * d;
    }
    for (int r = 0; r < TILE; ++r) ey[r] = exp_neg(T(-0.5) * ay[r]);
  }
};

#if defined(__AVX2__)
// exp_neg on 8 lanes: the same operations as the scalar float version, lane by lane
inline __m256 exp_neg8(__m256 x) { return cephes_exp_neg8(x, EXP_NEG_MIN); }

template <>
inline void Footprint<float>::offsets(int tx0, int ty0, float u, float v, float su, float sv) {
  const __m256 lane = _mm256_setr_ps(0, 1, 2, 3, 4, 5, 6, 7), mhalf = _mm256_set1_ps(-0.5f);
  const __m256 vu = _mm256_set1_ps(u), vsu = _mm256_set1_ps(su);
  const __m256 vv = _mm256_set1_ps(v), vsv = _mm256_set1_ps(sv);
  // only the half rows / half columns the box touches (set by clip): every reader loads whole
  // halves of 8 lanes, and only halves that hold some of the box's columns or rows
  for (int q = 0; q < TILE; q += 8) {
    if (!((cols >> q) & 0xffu)) continue;
    const __m256 x = _mm256_add_ps(_mm256_set1_ps(float(tx0 + q)), lane);
    const __m256 d = _mm256_div_ps(_mm256_sub_ps(x, vu), vsu);
    const __m256 d2 = _mm256_mul_ps(d, d);
    _mm256_storeu_ps(dx + q, d);
    _mm256_storeu_ps(ax + q, d2);
    _mm256_storeu_ps(ex + q, exp_neg8(_mm256_mul_ps(mhalf, d2)));
  }
  for (int q = 0; q < TILE; q += 8) {
    if (rb < q || ra > q + 7) continue;
    const __m256 y = _mm256_add_ps(_mm256_set1_ps(float(ty0 + q)), lane);
    const __m256 e = _mm256_div_ps(_mm256_sub_ps(y, vv), vsv);
    const __m256 e2 = _mm256_mul_ps(e, e);
    _mm256_storeu_ps(dy + q, e);
    _mm256_storeu_ps(ay + q, e2);
    _mm256_storeu_ps(ey + q, exp_neg8(_mm256_mul_ps(mhalf, e2)));
  }
}
#endif

inline int lowest_bit(uint32_t bits) { return __builtin_ctz(bits); }

// Bits b (of 16) with lk[b] >= jl: the pixels of a tile row (lk = their last contributing
// list positions) that list position jl still reaches in the backward.
inline uint32_t active_bits(const int32_t* lk, int32_t jl) {
#if defined(__AVX2__)
  const __m256i t = _mm256_set1_epi32(jl - 1);
  const __m256i a = _mm256_cmpgt_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(lk)), t);
  const __m256i b = _mm256_cmpgt_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(lk + 8)), t);
  return uint32_t(_mm256_movemask_ps(_mm256_castsi256_ps(a))) |
         (uint32_t(_mm256_movemask_ps(_mm256_castsi256_ps(b))) << 8);
#else
  uint32_t bits = 0;
  for (int b = 0; b < TILE; ++b) bits |= uint32_t(lk[b] >= jl) << b;
  return bits;
#endif
}

// The per-row step shared by forward and backward, for the pixels b with bit b of `live`:
//   power = 0.5 * (ax + ay), alpha = min(ALPHA_MAX, o * (ey * ex)),
//   ok = power <= POWER_MAX and alpha >= ALPHA_MIN.
// Forward (row_forward): t_next = T (1 - alpha); a pixel whose t_next < T_MIN stops (bit in
// *stop); otherwise it contributes w = alpha T (bit in *hit) and T becomes t_next.
// Backward (row_backward): T becomes T / (1 - alpha) on the ok pixels (bits in the return
// value); om = 1 - alpha, w = alpha T_new, ex = exp(-power), raw = o exp(-power) are stored.
// The generic versions and the AVX2 float versions do the same IEEE operations in the same
// order (no FMA), so they give bitwise identical alphas and transmittances. The AVX2 versions
// also set w = 0 on the lanes that are not hit / ok, for the fixed-trip channel loops below.
template <typename T>
inline void row_forward(const Footprint<T>& fp, int r, T o, uint32_t live, T* tr, T* w,
                        int32_t* last, int32_t jl, uint32_t* hit, uint32_t* stop) {
  const T pmax = T(POWER_MAX), amin = T(ALPHA_MIN), amax = T(ALPHA_MAX), tmin = T(T_MIN);
  const T ay = fp.ay[r], ey = fp.ey[r];
  uint32_t h = 0, s = 0;
  while (live) {
    const int b = lowest_bit(live);
    live &= live - 1;
    const T power = T(0.5) * (fp.ax[b] + ay);
    T alpha = o * (ey * fp.ex[b]);
    alpha = alpha > amax ? amax : alpha;
    if (!(power <= pmax) || !(alpha >= amin)) continue;
    const T t_next = tr[b] * (T(1) - alpha);
    if (t_next < tmin) {
      s |= uint32_t(1) << b;
      continue;
    }
    w[b] = alpha * tr[b];
    tr[b] = t_next;
    last[b] = jl;
    h |= uint32_t(1) << b;
  }
  *hit = h;
  *stop = s;
}

template <typename T>
inline uint32_t row_backward(const Footprint<T>& fp, int r, T o, uint32_t live, T* tr, T* om,
                             T* w, T* ex, T* raw) {
  const T pmax = T(POWER_MAX), amin = T(ALPHA_MIN), amax = T(ALPHA_MAX);
  const T ay = fp.ay[r], ey = fp.ey[r];
  uint32_t ok = 0;
  while (live) {
    const int b = lowest_bit(live);
    live &= live - 1;
    const T power = T(0.5) * (fp.ax[b] + ay);
    const T e = ey * fp.ex[b];
    const T rw = o * e;
    const T alpha = rw > amax ? amax : rw;
    if (!(power <= pmax) || !(alpha >= amin)) continue;
    const T m = T(1) - alpha;
    const T t_i = tr[b] / m;
    tr[b] = t_i;
    om[b] = m;
    w[b] = alpha * t_i;
    ex[b] = e;
    raw[b] = rw;
    ok |= uint32_t(1) << b;
  }
  return ok;
}

#if defined(__AVX2__)
// lanes of `bits >> shift` as all-ones / all-zeros float masks
inline __m256 lane_mask(uint32_t bits, int shift) {
  const __m256i pat = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
  const __m256i v = _mm256_and_si256(_mm256_set1_epi32(int(bits >> shift)), pat);
  return _mm256_castsi256_ps(_mm256_cmpeq_epi32(v, pat));
}

template <>
inline void row_forward<float>(const Footprint<float>& fp, int r, float o, uint32_t live,
                               float* tr, float* w, int32_t* last, int32_t jl, uint32_t* hit,
                               uint32_t* stop) {
  const __m256 vjl = _mm256_castsi256_ps(_mm256_set1_epi32(jl));
  const __m256 half = _mm256_set1_ps(0.5f), one = _mm256_set1_ps(1.0f);
  const __m256 pmax = _mm256_set1_ps(float(POWER_MAX)), amin = _mm256_set1_ps(float(ALPHA_MIN));
  const __m256 amax = _mm256_set1_ps(float(ALPHA_MAX)), tmin = _mm256_set1_ps(float(T_MIN));
  const __m256 ay = _mm256_set1_ps(fp.ay[r]), ey = _mm256_set1_ps(fp.ey[r]);
  const __m256 vo = _mm256_set1_ps(o);
  uint32_t h = 0, s = 0;
  for (int q = 0; q < TILE; q += 8) {
    if (((live >> q) & 0xffu) == 0) continue;
    const __m256 power = _mm256_mul_ps(half, _mm256_add_ps(_mm256_loadu_ps(fp.ax + q), ay));
    const __m256 alpha =
        _mm256_min_ps(_mm256_mul_ps(vo, _mm256_mul_ps(ey, _mm256_loadu_ps(fp.ex + q))), amax);
    const __m256 ok = _mm256_and_ps(
        lane_mask(live, q), _mm256_and_ps(_mm256_cmp_ps(power, pmax, _CMP_LE_OQ),
                                          _mm256_cmp_ps(alpha, amin, _CMP_GE_OQ)));
    const __m256 t = _mm256_loadu_ps(tr + q);
    const __m256 t_next = _mm256_mul_ps(t, _mm256_sub_ps(one, alpha));
    const __m256 low = _mm256_and_ps(ok, _mm256_cmp_ps(t_next, tmin, _CMP_LT_OQ));
    const __m256 go = _mm256_andnot_ps(low, ok);
    _mm256_storeu_ps(w + q, _mm256_and_ps(go, _mm256_mul_ps(alpha, t)));
    _mm256_storeu_ps(tr + q, _mm256_blendv_ps(t, t_next, go));
    float* lq = reinterpret_cast<float*>(last + q);  // int32 lanes moved as raw bits
    _mm256_storeu_ps(lq, _mm256_blendv_ps(_mm256_loadu_ps(lq), vjl, go));
    h |= uint32_t(_mm256_movemask_ps(go)) << q;
    s |= uint32_t(_mm256_movemask_ps(low)) << q;
  }
  *hit = h;
  *stop = s;
}

template <>
inline uint32_t row_backward<float>(const Footprint<float>& fp, int r, float o, uint32_t live,
                                    float* tr, float* om, float* w, float* ex, float* raw) {
  const __m256 half = _mm256_set1_ps(0.5f), one = _mm256_set1_ps(1.0f);
  const __m256 pmax = _mm256_set1_ps(float(POWER_MAX)), amin = _mm256_set1_ps(float(ALPHA_MIN));
  const __m256 amax = _mm256_set1_ps(float(ALPHA_MAX));
  const __m256 ay = _mm256_set1_ps(fp.ay[r]), ey = _mm256_set1_ps(fp.ey[r]);
  const __m256 vo = _mm256_set1_ps(o);
  uint32_t okbits = 0;
  for (int q = 0; q < TILE; q += 8) {
    if (((live >> q) & 0xffu) == 0) continue;
    const __m256 power = _mm256_mul_ps(half, _mm256_add_ps(_mm256_loadu_ps(fp.ax + q), ay));
    const __m256 e = _mm256_mul_ps(ey, _mm256_loadu_ps(fp.ex + q));
    const __m256 rw = _mm256_mul_ps(vo, e);
    const __m256 alpha = _mm256_min_ps(rw, amax);
    const __m256 ok = _mm256_and_ps(
        lane_mask(live, q), _mm256_and_ps(_mm256_cmp_ps(power, pmax, _CMP_LE_OQ),
                                          _mm256_cmp_ps(alpha, amin, _CMP_GE_OQ)));
    const __m256 m = _mm256_sub_ps(one, alpha);
    const __m256 t = _mm256_loadu_ps(tr + q);
    const __m256 t_i = _mm256_div_ps(t, m);
    _mm256_storeu_ps(tr + q, _mm256_blendv_ps(t, t_i, ok));
    _mm256_storeu_ps(om + q, m);
    _mm256_storeu_ps(w + q, _mm256_and_ps(ok, _mm256_mul_ps(alpha, t_i)));
    _mm256_storeu_ps(ex + q, e);
    _mm256_storeu_ps(raw + q, rw);
    okbits |= uint32_t(_mm256_movemask_ps(ok)) << q;
  }
  return okbits;
}
#endif

// Geometric gradients of one Gaussian in one tile, row by row (bits `ok` of a row):
//   d_alpha = T_i cdot - S / (1 - alpha) with S the suffix sum behind it, S += w cdot;
//   unclamped alphas add d_alpha exp(-power) to d_opacity and -dL/dpower = d_alpha alpha times
//   (dx, dy, dx^2, dy^2) to (u, v, su, sv) (divided by su, sv once in store()).
template <typename T>
struct GeoGrad {
  T o = 0, u = 0, v = 0, su = 0, sv = 0;

  void add_row(uint32_t ok, const T* dx, T dy, const T* t_i, T* suffix, const T* cd, const T* om,
               const T* w, const T* ex, const T* raw) {
    const T amax = T(ALPHA_MAX);
    for (; ok; ok &= ok - 1) {
      const int b = lowest_bit(ok);
      const T d_alpha = t_i[b] * cd[b] - suffix[b] / om[b];
      suffix[b] += w[b] * cd[b];
      if (raw[b] <= amax) {  // a clamped alpha carries no gradient (as torch.clamp)
        o += d_alpha * ex[b];
        const T dpa = d_alpha * raw[b];
        u += dpa * dx[b];
        v += dpa * dy;
        su += dpa * dx[b] * dx[b];
        sv += dpa * dy * dy;
      }
    }
  }

  void store(T* row, T sig_u, T sig_v) const {
    row[0] = u / sig_u;
    row[1] = v / sig_v;
    row[2] = su / sig_u;
    row[3] = sv / sig_v;
    row[4] = o;
  }
};

#if defined(__AVX2__)
inline float hsum8(__m256 x) {  // fixed order, so deterministic
  const __m128 s = _mm_add_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
  const __m128 t = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(t, _mm_shuffle_ps(t, t, 1)));
}

template <>
struct GeoGrad<float> {
  __m256 o = _mm256_setzero_ps(), u = _mm256_setzero_ps(), v = _mm256_setzero_ps();
  __m256 su = _mm256_setzero_ps(), sv = _mm256_setzero_ps();

  void add_row(uint32_t ok, const float* dx, float dy, const float* t_i, float* suffix,
               const float* cd, const float* om, const float* w, const float* ex,
               const float* raw) {
    const __m256 amax = _mm256_set1_ps(float(ALPHA_MAX)), vdy = _mm256_set1_ps(dy);
    for (int q = 0; q < TILE; q += 8) {
      if (((ok >> q) & 0xffu) == 0) continue;
      const __m256 on = lane_mask(ok, q);
      const __m256 c = _mm256_and_ps(on, _mm256_loadu_ps(cd + q));  // cd is unset off `ok`
      const __m256 s = _mm256_loadu_ps(suffix + q);
      const __m256 m = _mm256_loadu_ps(om + q);
      const __m256 d_alpha = _mm256_and_ps(
          on, _mm256_sub_ps(_mm256_mul_ps(_mm256_loadu_ps(t_i + q), c), _mm256_div_ps(s, m)));
      _mm256_storeu_ps(suffix + q,
                       _mm256_blendv_ps(s, _mm256_add_ps(s, _mm256_mul_ps(_mm256_loadu_ps(w + q), c)), on));
      const __m256 rw = _mm256_loadu_ps(raw + q);
      const __m256 g = _mm256_and_ps(d_alpha, _mm256_cmp_ps(rw, amax, _CMP_LE_OQ));
      o = _mm256_add_ps(o, _mm256_mul_ps(g, _mm256_loadu_ps(ex + q)));
      const __m256 dpa = _mm256_mul_ps(g, rw);
      const __m256 x = _mm256_loadu_ps(dx + q);
      const __m256 dpx = _mm256_mul_ps(dpa, x);
      u = _mm256_add_ps(u, dpx);
      su = _mm256_add_ps(su, _mm256_mul_ps(dpx, x));
      const __m256 dpy = _mm256_mul_ps(dpa, vdy);
      v = _mm256_add_ps(v, dpy);
      sv = _mm256_add_ps(sv, _mm256_mul_ps(dpy, vdy));
    }
  }

  void store(float* row, float sig_u, float sig_v) const {
    row[0] = hsum8(u) / sig_u;
    row[1] = hsum8(v) / sig_v;
    row[2] = hsum8(su) / sig_u;
    row[3] = hsum8(sv) / sig_v;
    row[4] = hsum8(o);
  }
};
#endif

// Channel rows are padded with zeros to CP = a multiple of 8 floats, so these loops have no
// scalar tail and vectorise completely.
inline int64_t padded(int64_t C) { return (C + 7) / 8 * 8; }

// sum_c a[c] * b[c] (eight fixed partial sums: vectorised and deterministic) while adding
// w * b[c] to acc[c]; CP is a multiple of 8
template <typename T>
inline T dot_and_axpy(const T* a, const T* b, T* acc, T w, int64_t CP) {
  T part[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  for (int64_t c = 0; c < CP; c += 8) {
    for (int q = 0; q < 8; ++q) {
      part[q] += a[c + q] * b[c + q];
      acc[c + q] += w * b[c + q];
    }
  }
  return ((part[0] + part[1]) + (part[2] + part[3])) + ((part[4] + part[5]) + (part[6] + part[7]));
}

// acc[c] += w * b[c], CP a multiple of 8
template <typename T>
inline void axpy(const T* b, T* acc, T w, int64_t CP) {
  for (int64_t c = 0; c < CP; c += 8)
    for (int q = 0; q < 8; ++q) acc[c + q] += w * b[c + q];
}

// The channel work of one Gaussian on one tile row, for the pixels b with bit b of `hit`
// (pixel-major buffers with stride CP; buf points at the row's pixel 0):
// forward: buf[b] += w[b] * cg.
template <typename T>
inline void row_accumulate(const T* cg, uint32_t hit, const T* w, T* buf, int64_t CP) {
  for (; hit; hit &= hit - 1) {
    const int b = lowest_bit(hit);
    axpy(cg, buf + b * CP, w[b], CP);
  }
}

// backward: dots[b] = cg . g[b] and gacc += w[b] * g[b] for the pixels of `ok`.
template <typename T>
inline void row_dots(const T* cg, uint32_t ok, const T* w, const T* g, T* gacc, int64_t CP,
                     T* dots) {
  for (; ok; ok &= ok - 1) {
    const int b = lowest_bit(ok);
    dots[b] = dot_and_axpy(cg, g + b * CP, gacc, w[b], CP);
  }
}

#if defined(__AVX2__)
// the 8 horizontal sums of v[0..7], each as ((x0 + x1) + (x2 + x3)) + ((x4 + x5) + (x6 + x7)),
// the order of dot_and_axpy's final sum
inline __m256 hsum8x8(const __m256* v) {
  const __m256 b0 = _mm256_hadd_ps(_mm256_hadd_ps(v[0], v[1]), _mm256_hadd_ps(v[2], v[3]));
  const __m256 b1 = _mm256_hadd_ps(_mm256_hadd_ps(v[4], v[5]), _mm256_hadd_ps(v[6], v[7]));
  return _mm256_add_ps(_mm256_permute2f128_ps(b0, b1, 0x20), _mm256_permute2f128_ps(b0, b1, 0x31));
}

// a * b + c, fused when the CPU has FMA (the channel sums: images and gradients then differ
// from the scalar path by rounding; alphas and transmittances never use it)
inline __m256 madd(__m256 a, __m256 b, __m256 c) {
#if defined(__FMA__)
  return _mm256_fmadd_ps(a, b, c);
#else
  return _mm256_add_ps(c, _mm256_mul_ps(a, b));
#endif
}

// NCH = CP / 8 chunks held in registers. Both loops visit all 8 pixels of every half row that
// has a hit (w = 0 on the others adds exactly nothing) instead of only the hit pixels: the
// trip count is then fixed, and the mispredicted exits of a data-dependent bit loop cost more
// than the extra lanes (about 8 % of forward + backward on the default bench scene).
template <int NCH>
inline void row_accumulate_avx(const float* cg, uint32_t hit, const float* w, float* buf) {
  __m256 a[NCH];
  for (int c = 0; c < NCH; ++c) a[c] = _mm256_loadu_ps(cg + 8 * c);
  for (int h = 0; h < TILE; h += 8) {
    if (!((hit >> h) & 0xffu)) continue;
    for (int b = h; b < h + 8; ++b) {
      const __m256 vw = _mm256_set1_ps(w[b]);
      float* pk = buf + b * (8 * NCH);
      for (int c = 0; c < NCH; ++c)
        _mm256_storeu_ps(pk + 8 * c,
                         madd(vw, a[c], _mm256_loadu_ps(pk + 8 * c)));
    }
  }
}

template <int NCH>
inline void row_dots_avx(const float* cg, uint32_t ok, const float* w, const float* g,
                         float* gacc, float* dots) {
  __m256 a[NCH], acc[NCH], part[TILE];
  for (int c = 0; c < NCH; ++c) {
    a[c] = _mm256_loadu_ps(cg + 8 * c);
    acc[c] = _mm256_loadu_ps(gacc + 8 * c);
  }
  for (int h = 0; h < TILE; h += 8)
    if ((ok >> h) & 0xffu)
      for (int q = 0; q < 8; ++q) part[h + q] = _mm256_setzero_ps();
  for (int h = 0; h < TILE; h += 8) {
    if (!((ok >> h) & 0xffu)) continue;
    for (int b = h; b < h + 8; ++b) {
      const __m256 vw = _mm256_set1_ps(w[b]);
      const float* gk = g + b * (8 * NCH);
      __m256 p = _mm256_setzero_ps();
      for (int c = 0; c < NCH; ++c) {
        const __m256 gv = _mm256_loadu_ps(gk + 8 * c);
        p = madd(a[c], gv, p);
        acc[c] = madd(vw, gv, acc[c]);
      }
      part[b] = p;
    }
  }
  for (int c = 0; c < NCH; ++c) _mm256_storeu_ps(gacc + 8 * c, acc[c]);
  for (int h = 0; h < TILE; h += 8)
    if ((ok >> h) & 0xffu) _mm256_storeu_ps(dots + h, hsum8x8(part + h));
}

template <>
inline void row_accumulate<float>(const float* cg, uint32_t hit, const float* w, float* buf,
                                  int64_t CP) {
  switch (CP) {
    case 8: return row_accumulate_avx<1>(cg, hit, w, buf);
    case 16: return row_accumulate_avx<2>(cg, hit, w, buf);
    case 24: return row_accumulate_avx<3>(cg, hit, w, buf);
    case 32: return row_accumulate_avx<4>(cg, hit, w, buf);
    case 40: return row_accumulate_avx<5>(cg, hit, w, buf);
    default:
      for (; hit; hit &= hit - 1) {
        const int b = lowest_bit(hit);
        axpy(cg, buf + b * CP, w[b], CP);
      }
  }
}

template <>
inline void row_dots<float>(const float* cg, uint32_t ok, const float* w, const float* g,
                            float* gacc, int64_t CP, float* dots) {
  switch (CP) {
    case 8: return row_dots_avx<1>(cg, ok, w, g, gacc, dots);
    case 16: return row_dots_avx<2>(cg, ok, w, g, gacc, dots);
    case 24: return row_dots_avx<3>(cg, ok, w, g, gacc, dots);
    case 32: return row_dots_avx<4>(cg, ok, w, g, gacc, dots);
    case 40: return row_dots_avx<5>(cg, ok, w, g, gacc, dots);
    default:
      for (; ok; ok &= ok - 1) {
        const int b = lowest_bit(ok);
        dots[b] = dot_and_axpy(cg, g + b * CP, gacc, w[b], CP);
      }
  }
}
#endif

struct TileRect {
  int tx0, ty0, tx1, ty1, tw, th;
  TileRect(int64_t tile, int ntx, int W, int H) {
    tx0 = int(tile % ntx) * TILE;
    ty0 = int(tile / ntx) * TILE;
    tx1 = std::min(tx0 + TILE, W) - 1;
    ty1 = std::min(ty0 + TILE, H) - 1;
    tw = tx1 - tx0 + 1;
    th = ty1 - ty0 + 1;
  }
};


// ---------------------------------------------------------------------------------------------
// One parallel region per call
//
// A forward is several dependent steps (project, sort, pack, bin, composite). Each step is a
// Phase: its chunks are handed to whichever thread asks, and a thread that runs out of chunks
// waits until every chunk of the phase is *done* (not until every thread arrives), then goes
// on to the next phase. So the threads are woken once per call, and a thread that the OS has
// not scheduled yet (a busy machine) holds up no phase: the others do its share (only the end
// of the call waits for it, once).

struct Phase {
  std::atomic<int64_t> next{0}, done{0};

  // body(k) for the chunks k in [0, n) this thread gets, then wait for all of them
  template <typename Body>
  void run(int64_t n, Body&& body) {
    for (int64_t k; (k = next.fetch_add(1, std::memory_order_relaxed)) < n;) {
      body(k);
      done.fetch_add(1, std::memory_order_release);
    }
    while (done.load(std::memory_order_acquire) < n) std::this_thread::yield();
  }
};

// chunks of `size` items covering [0, n)
inline int64_t n_chunks(int64_t n, int64_t size) { return (n + size - 1) / size; }

// ---------------------------------------------------------------------------------------------
// Tile bins

struct Bins {
  int ntx = 0, nty = 0;
  std::vector<Box> box;        // [M] pixel box of every Gaussian
  std::vector<int64_t> start;  // [tiles + 1] offsets of every tile's list in gauss
  std::vector<int32_t> gauss;  // [pairs] Gaussian index; depth order inside each tile
  // (with_pairs) Gaussian-major pair numbering: Gaussian i's pairs are first[i] ..
  // first[i + 1] - 1 (in tile order), and row_of[q] is the number of tile-list entry q
  std::vector<int64_t> first, row_of;
};

inline int64_t tiles_of(const Box& bx) {
  return bx.x0 > bx.x1 ? 0
                       : int64_t(bx.y1 / TILE - bx.y0 / TILE + 1) * (bx.x1 / TILE - bx.x0 / TILE + 1);
}

// A counting sort of (tile, Gaussian) pairs by tile that keeps ascending Gaussian order inside
// every tile, in three phases: count per chunk of Gaussians, prefix sums (one thread), fill per
// chunk. Chunk k's entries of a tile go after those of chunks < k, so the result does not
// depend on the chunking or on which thread ran what.
struct Binner {
  static constexpr int64_t CHUNK = 2048;
  int64_t M = 0, n_tiles = 0, chunks = 0;
  bool with_pairs = false;
  std::vector<int64_t> count;   // [chunks, tiles] counts, then write offsets
  std::vector<int64_t> npairs;  // [chunks]
  Phase counted, summed, filled;

  void init(Bins& b, int64_t m, int W, int H, bool pairs) {
    M = m;
    with_pairs = pairs;
    b.ntx = (W + TILE - 1) / TILE;
    b.nty = (H + TILE - 1) / TILE;
    n_tiles = int64_t(b.ntx) * b.nty;
    chunks = std::max<int64_t>(1, n_chunks(M, CHUNK));
    b.box.resize(M);
    count.assign(size_t(chunks * n_tiles), 0);
    npairs.assign(size_t(chunks), 0);
    b.start.assign(n_tiles + 1, 0);
    if (with_pairs) b.first.resize(M + 1);
  }

  // every thread of the region calls this; false when an allocation failed
  template <typename T>
  void run(Bins& b, const T* uv, const T* sigma, int W, int H, std::atomic<bool>& failed) {
    counted.run(chunks, [&](int64_t k) {
      int64_t* cnt = count.data() + k * n_tiles;
      int64_t pairs = 0;
      for (int64_t i = k * CHUNK; i < std::min(M, (k + 1) * CHUNK); ++i) {
        const Box bx = pixel_box(uv, sigma, i, W, H);
        b.box[i] = bx;
        if (bx.x0 > bx.x1) continue;
        for (int ty = bx.y0 / TILE; ty <= bx.y1 / TILE; ++ty)
          for (int tx = bx.x0 / TILE; tx <= bx.x1 / TILE; ++tx) ++cnt[int64_t(ty) * b.ntx + tx];
        pairs += tiles_of(bx);
      }
      npairs[k] = pairs;
    });
    summed.run(1, [&](int64_t) {
      for (int64_t t = 0; t < n_tiles; ++t) {
        int64_t pos = b.start[t];
        for (int64_t k = 0; k < chunks; ++k) {
          const int64_t c = count[k * n_tiles + t];
          count[k * n_tiles + t] = pos;
          pos += c;
        }
        b.start[t + 1] = pos;
      }
      int64_t pair = 0;  // npairs becomes every chunk's first pair number
      for (int64_t k = 0; k < chunks; ++k) {
        const int64_t c = npairs[k];
        npairs[k] = pair;
        pair += c;
      }
      if (with_pairs) b.first[M] = b.start[n_tiles];
      try {
        b.gauss.resize(b.start[n_tiles]);
        if (with_pairs) b.row_of.resize(b.start[n_tiles]);
      } catch (...) {
        failed = true;
      }
    });
    if (failed) return;
    filled.run(chunks, [&](int64_t k) {
      int64_t* fill = count.data() + k * n_tiles;
      int64_t pair = npairs[k];
      for (int64_t i = k * CHUNK; i < std::min(M, (k + 1) * CHUNK); ++i) {
        const Box& bx = b.box[i];
        if (with_pairs) b.first[i] = pair;
        if (bx.x0 > bx.x1) continue;
        for (int ty = bx.y0 / TILE; ty <= bx.y1 / TILE; ++ty) {
          for (int tx = bx.x0 / TILE; tx <= bx.x1 / TILE; ++tx) {
            const int64_t q = fill[int64_t(ty) * b.ntx + tx]++;
            b.gauss[q] = int32_t(i);
            if (with_pairs) b.row_of[q] = pair++;
          }
        }
      }
    });
  }
};

// A tile list visits its Gaussians in depth order, scattered over the packed arrays (every
// Gaussian is in a few tiles only), so their data is fetched this many entries ahead.
constexpr int64_t PREFETCH = 6;

template <typename T>
inline void prefetch_gaussian(const Bins& bins, const T* uv, const T* sigma, const T* opac,
                              const T* chan, int64_t CP, int64_t j) {
  const int64_t g = bins.gauss[j];
  __builtin_prefetch(&bins.box[g]);
  __builtin_prefetch(uv + 2 * g);
  __builtin_prefetch(sigma + 2 * g);
  __builtin_prefetch(opac + g);
  const T* c = chan + g * CP;
  for (int64_t q = 0; q < CP; q += 64 / int64_t(sizeof(T))) __builtin_prefetch(c + q);
  __builtin_prefetch(c + CP - 1);
}

// ---------------------------------------------------------------------------------------------
// Projection, depth sort and packing

// Order-preserving unsigned keys: a < b (as numbers, -0 == +0) iff key(a) < key(b). NaN never
// reaches here (a NaN depth is not visible).
inline uint64_t depth_key(float d) {
  if (d == 0.0f) d = 0.0f;
  uint32_t u;
  std::memcpy(&u, &d, sizeof(u));
  return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}
inline uint64_t depth_key(double d) {
  if (d == 0.0) d = 0.0;
  uint64_t u;
  std::memcpy(&u, &d, sizeof(u));
  return (u >> 63) ? ~u : (u | (uint64_t(1) << 63));
}

// Visible Gaussians in ascending depth, ties by index (= a stable argsort of depth): an LSD
// radix sort on 11-bit digits, which is stable, so equal depths keep ascending index order.
template <typename T>
void sort_visible(int64_t N, const T* depth, const uint8_t* visible, std::vector<int32_t>& order) {
  constexpr int BITS = 11, RADIX = 1 << BITS;
  constexpr int KEY_BITS = sizeof(T) == 4 ? 32 : 64;
  std::vector<int32_t> idx;
  std::vector<uint64_t> key;
  for (int64_t i = 0; i < N; ++i) {
    if (visible[i]) {
      idx.push_back(int32_t(i));
      key.push_back(depth_key(depth[i]));
    }
  }
  const size_t M = idx.size();
  std::vector<int32_t> idx2(M);
  std::vector<uint64_t> key2(M);
  std::vector<int64_t> hist(RADIX);
  for (int shift = 0; shift < KEY_BITS; shift += BITS) {
    std::fill(hist.begin(), hist.end(), 0);
    for (size_t m = 0; m < M; ++m) ++hist[(key[m] >> shift) & (RADIX - 1)];
    if (M == 0 || hist[(key[0] >> shift) & (RADIX - 1)] == int64_t(M)) continue;  // one digit
    int64_t pos = 0;
    for (int d = 0; d < RADIX; ++d) {
      const int64_t c = hist[d];
      hist[d] = pos;
      pos += c;
    }
    for (size_t m = 0; m < M; ++m) {
      const int64_t q = hist[(key[m] >> shift) & (RADIX - 1)]++;
      key2[q] = key[m];
      idx2[q] = idx[m];
    }
    key.swap(key2);
    idx.swap(idx2);
  }
  order.swap(idx);
}

// The render's inputs: N Gaussians (world means [N, 3] metres, radii [N] metres, rgb [N, 3],
// opacity [N], features [N, F]) and the camera (w2c rotation R row-major and translation t,
// pinhole intrinsics, near plane).
template <typename T>
struct Scene {
  int64_t N, F, C;  // C = 3 + F + 1 channels: rgb, features, depth
  const T *means, *radii, *rgb, *opac, *feat;
  T R[9], t[3];
  T fx, fy, cx, cy, near;
};

// camera-frame point of mean m, as projection.camera_points: ((R0 m0 + R1 m1) + R2 m2) + t
template <typename T>
inline void camera_point(const Scene<T>& sc, const T* m, T* p) {
  for (int k = 0; k < 3; ++k)
    p[k] = ((sc.R[3 * k] * m[0] + sc.R[3 * k + 1] * m[1]) + sc.R[3 * k + 2] * m[2]) + sc.t[k];
}

// Per-Gaussian projection, unsorted (as sgtool/render/projection.py, operation for operation).
template <typename T>
struct Projection {
  std::vector<T> uv, sigma, depth;  // [N, 2] pixels, [N, 2] pixels, [N] metres
  std::vector<T> xy;                // [N, 2] camera-frame x, y (z is depth), metres
};

// Gaussians [i0, i1): p = camera_point(mean); z_safe = z if z >= near else 1;
// u = fx x / z_safe + cx, v likewise; su = fx r / z_safe, sv = fy r / z_safe;
// visible = z >= near, r > 0 and the 3-sigma box overlaps the image;
// radii_px = 3 max(su, sv) where visible, else 0. The camera-frame point is kept in pr (xy,
// depth) for the backward's packed copy.
template <typename T>
void project(const Scene<T>& sc, int H, int W, int64_t i0, int64_t i1, Projection<T>& pr,
             T* radii_px, uint8_t* visible) {
  const T ext = T(EXT), lo = T(-0.5), wmax = T(W - 0.5), hmax = T(H - 0.5);
  for (int64_t i = i0; i < i1; ++i) {
    T pc[3];
    camera_point(sc, sc.means + 3 * i, pc);
    const T x = pc[0], y = pc[1], z = pc[2];
    const bool in_front = z >= sc.near;
    const T zs = in_front ? z : T(1);
    const T r = sc.radii[i];
    const T u = sc.fx * x / zs + sc.cx, v = sc.fy * y / zs + sc.cy;
    const T su = sc.fx * r / zs, sv = sc.fy * r / zs;
    const bool overlaps = (u + ext * su >= lo) && (u - ext * su <= wmax) &&
                          (v + ext * sv >= lo) && (v - ext * sv <= hmax);
    const bool vis = in_front && overlaps && r > T(0);
    pr.uv[2 * i] = u;
    pr.uv[2 * i + 1] = v;
    pr.sigma[2 * i] = su;
    pr.sigma[2 * i + 1] = sv;
    pr.depth[i] = z;
    pr.xy[2 * i] = x;
    pr.xy[2 * i + 1] = y;
    visible[i] = vis ? 1 : 0;
    radii_px[i] = vis ? ext * std::max(su, sv) : T(0);
  }
}

// Everything one render keeps for its backward. M visible Gaussians in depth order.
template <typename T>
struct Frame {
  int64_t N = 0, F = 0, C = 0, CP = 0, M = 0;
  int H = 0, W = 0;
  std::vector<int32_t> order;            // [M] packed position -> input index
  std::vector<int32_t> rank;             // [N] input index -> packed position, -1 if culled
  std::vector<T> uv, sigma, opac;        // [M, 2], [M, 2], [M] packed
  avector<T> chan;                       // [M, CP] packed channels
  // (backward only) camera-frame centres [M, 3], world means [M, 3] and radii [M], packed
  std::vector<T> pcam, mean, radius;
  T R[9], fx, fy;
  Bins bins;
  std::vector<T> tfinal;       // [H, W] final transmittance
  std::vector<int32_t> last;   // [H, W] list position of the last contribution, -1 if none
};

// Gaussians [i0, i1) written at their packed positions (a scatter: the reads are sequential,
// and stores do not stall on cache misses as gathered loads would).
template <typename T>
void pack(const Scene<T>& sc, const Projection<T>& pr, Frame<T>& fr, bool keep, int64_t i0,
          int64_t i1) {
  const int64_t CP = fr.CP, F = sc.F;
  for (int64_t i = i0; i < i1; ++i) {
    const int64_t m = fr.rank[i];
    if (m < 0) continue;
    fr.uv[2 * m] = pr.uv[2 * i];
    fr.uv[2 * m + 1] = pr.uv[2 * i + 1];
    fr.sigma[2 * m] = pr.sigma[2 * i];
    fr.sigma[2 * m + 1] = pr.sigma[2 * i + 1];
    fr.opac[m] = sc.opac[i];
    T* c = fr.chan.data() + m * CP;
    c[0] = sc.rgb[3 * i];
    c[1] = sc.rgb[3 * i + 1];
    c[2] = sc.rgb[3 * i + 2];
    for (int64_t f = 0; f < F; ++f) c[3 + f] = sc.feat[i * F + f];
    c[3 + F] = pr.depth[i];
    c[4 + F] = T(1);  // the silhouette: sum_i alpha_i T_i * 1
    for (int64_t q = 5 + F; q < CP; ++q) c[q] = T(0);
    if (keep) {
      fr.pcam[3 * m] = pr.xy[2 * i];
      fr.pcam[3 * m + 1] = pr.xy[2 * i + 1];
      fr.pcam[3 * m + 2] = pr.depth[i];
      std::copy(sc.means + 3 * i, sc.means + 3 * i + 3, fr.mean.data() + 3 * m);
      fr.radius[m] = sc.radii[i];
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Forward

// Output images, all [H, W] row-major; rgb [H, W, 3], feat [H, W, F].
template <typename T>
struct Images {
  T *rgb, *feat, *depth, *sil;
};

// Pixel p's outputs from its channel sums a[c * step] (c = rgb, features, depth, silhouette):
// step 1 for the pixel-major sums of composite_tile, 16 for the channel-major rows of
// composite_tile_rows.
template <typename T>
inline void store_pixel(const Images<T>& img, int64_t p, int64_t F, const T* a, int64_t step) {
  for (int k = 0; k < 3; ++k) img.rgb[3 * p + k] = a[k * step];
  for (int64_t f = 0; f < F; ++f) img.feat[p * F + f] = a[(3 + f) * step];
  img.depth[p] = a[(3 + F) * step];
  img.sil[p] = a[(4 + F) * step];
}

// Per-thread pixel state of the tile being composited, local index k = row * TILE + column.
template <typename T>
struct ForwardScratch {
  avector<T> acc;  // [256, CP] accumulated channels
  std::vector<T> tr;
  std::vector<int32_t> last;
  explicit ForwardScratch(int64_t CP) : acc(TILE_PIX * CP), tr(TILE_PIX), last(TILE_PIX) {}
};

template <typename T>
void composite_tile(const Frame<T>& fr, int64_t tile, ForwardScratch<T>& ws, const Images<T>& img,
                    T* tfinal, int32_t* last_out) {
  const int64_t CP = fr.CP, F = fr.F;
  const int W = fr.W;
  const Bins& bins = fr.bins;
  const T* uv = fr.uv.data();
  const T* sigma = fr.sigma.data();
  const T* opac = fr.opac.data();
  const T* chan = fr.chan.data();
  const TileRect rect(tile, bins.ntx, W, fr.H);
  T* acc = ws.acc.data();
  T* tr = ws.tr.data();
  int32_t* last = ws.last.data();
  std::fill(ws.acc.begin(), ws.acc.end(), T(0));
  std::fill(ws.tr.begin(), ws.tr.end(), T(1));
  std::fill(ws.last.begin(), ws.last.end(), -1);
  Footprint<T> fp{};
  T w[TILE];
  uint32_t live_row[TILE];  // bit b of row r: pixel still compositing
  for (int r = 0; r < TILE; ++r) live_row[r] = r < rect.th ? (uint32_t(1) << rect.tw) - 1 : 0;
  int nlive = rect.tw * rect.th;
  const int64_t s = bins.start[tile], e = bins.start[tile + 1];
  for (int64_t j = s; j < e && nlive > 0; ++j) {
    if (j + PREFETCH < e) prefetch_gaussian(bins, uv, sigma, opac, chan, CP, j + PREFETCH);
    const int64_t g = bins.gauss[j];
    if (!fp.clip(bins.box[g], rect.tx0, rect.tx1, rect.ty0, rect.ty1) || !fp.any(live_row))
      continue;
    fp.offsets(rect.tx0, rect.ty0, uv[2 * g], uv[2 * g + 1], sigma[2 * g], sigma[2 * g + 1]);
    const T o = opac[g];
    const T* cg = chan + g * CP;
    const int32_t jl = int32_t(j - s);
    for (int r = fp.ra; r <= fp.rb; ++r) {
      const uint32_t live = fp.cols & live_row[r];
      if (!live || !(T(0.5) * fp.ay[r] <= T(POWER_MAX))) continue;  // power >= ay / 2
      uint32_t hit, stop;
      row_forward<T>(fp, r, o, live, tr + r * TILE, w, last + r * TILE, jl, &hit, &stop);
      if (stop) {
        live_row[r] &= ~stop;
        nlive -= __builtin_popcount(stop);
      }
      row_accumulate(cg, hit, w, acc + int64_t(r) * TILE * CP, CP);
    }
  }
  for (int r = 0; r < rect.th; ++r) {
    for (int b = 0; b < rect.tw; ++b) {
      const int k = r * TILE + b;
      const int64_t p = int64_t(rect.ty0 + r) * W + rect.tx0 + b;
      store_pixel(img, p, F, acc + int64_t(k) * CP, 1);
      if (tfinal) {
        tfinal[p] = tr[k];
        last_out[p] = last[k];
      }
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Forward compositing by half tile rows, AVX2 (float; CPUs without AVX-512)
//
// composite_tile_rows' organisation with 8 lanes: a tile row is two half rows of 8 pixels. The
// tile list is taken ROW_CHUNK entries at a time (footprint factors computed once per entry,
// only for the half rows and half columns its box touches), every half row gets the list of
// the chunk's entries that reach it, and runs it in two passes: the first does row_forward's
// operations (alphas, transmittances, stops, last positions) and writes each entry's weights
// w = alpha T (0 off the hit lanes) for the entries that hit a lane; the second adds w * chan
// channel by channel, a group of channels held in registers over the whole list (16 registers
// cannot hold all of them, as the AVX-512 path's 32 do). Per pixel and channel these are the
// same FMAs in the same depth order as row_accumulate_avx, so the images, transmittances and
// last positions are bitwise those of composite_tile and of the AVX-512 path.

#if defined(__AVX2__)
constexpr int HALF_MAX_CH = 24;  // channels (3 + F + 2) of this path: F <= 19
constexpr int HALF_CHUNK = 128;
constexpr int HALF_GROUP = 12;  // channel sums held in registers at once

struct HalfScratch {
  avector<float> ax, ex, ay, ey;   // [HALF_CHUNK, 16] Footprint's factors per column / row
  std::vector<float> opac;         // [HALF_CHUNK]
  std::vector<const float*> chan;  // [HALF_CHUNK] packed channel rows
  std::vector<int32_t> jl;         // [HALF_CHUNK] tile-list positions
  std::vector<uint32_t> cols;      // [HALF_CHUNK] box columns
  std::vector<uint32_t> rowmask;   // [2, HALF_CHUNK] bit r: entry reaches half h of tile row r
  std::vector<int32_t> list;       // [HALF_CHUNK + 8] the entries of one half row
  avector<float> w;                // [HALF_CHUNK, 8] weights of the contributing entries
  std::vector<const float*> wchan; // [HALF_CHUNK] their channel rows
  avector<float> acc;              // [TILE, 2, NC, 8] channel sums, channel-major per half row
  avector<float> tr;               // [TILE, 16] transmittance
  avector<int32_t> last;           // [TILE, 16] last contributing list position
  // zero-filled: a factor array is only written for the halves a box touches, and the other
  // halves (never used) must not hold subnormals or NaNs
  explicit HalfScratch(int nc)
      : ax(HALF_CHUNK * 16, 0.0f), ex(HALF_CHUNK * 16, 0.0f), ay(HALF_CHUNK * 16, 0.0f),
        ey(HALF_CHUNK * 16, 0.0f), opac(HALF_CHUNK), chan(HALF_CHUNK), jl(HALF_CHUNK),
        cols(HALF_CHUNK), rowmask(2 * HALF_CHUNK), list(HALF_CHUNK + 8), w(HALF_CHUNK * 8),
        wchan(HALF_CHUNK), acc(size_t(TILE) * 2 * nc * 8), tr(TILE_PIX), last(TILE_PIX) {}
};

// acc[C0..C1) (channel-major, 8 lanes each) += w_q * chan_q[c] over the k contributing entries
template <int C0, int C1>
inline void accumulate_group(const float* w, const float* const* wchan, int k, float* acc) {
  __m256 a[C1 - C0];
#pragma GCC unroll 16
  for (int c = 0; c < C1 - C0; ++c) a[c] = _mm256_load_ps(acc + 8 * (C0 + c));
  for (int q = 0; q < k; ++q) {
    const __m256 vw = _mm256_load_ps(w + 8 * q);
    const float* cg = wchan[q];
#pragma GCC unroll 16
    for (int c = 0; c < C1 - C0; ++c) a[c] = madd(vw, _mm256_broadcast_ss(cg + C0 + c), a[c]);
  }
#pragma GCC unroll 16
  for (int c = 0; c < C1 - C0; ++c) _mm256_store_ps(acc + 8 * (C0 + c), a[c]);
}

// Half h of tile row r over the n chunk entries of `list` (depth order); returns the half
// row's still-live pixels (8 bits). acc [NC, 8], tr [8], last [8] are the half row's state.
template <int NC>
uint32_t composite_half(HalfScratch& rs, int n, int r, int h, float* acc, float* tr,
                        int32_t* last, uint32_t live) {
  const __m256 half = _mm256_set1_ps(0.5f), one = _mm256_set1_ps(1.0f);
  const __m256 pmax = _mm256_set1_ps(float(POWER_MAX)), amin = _mm256_set1_ps(float(ALPHA_MIN));
  const __m256 amax = _mm256_set1_ps(float(ALPHA_MAX)), tmin = _mm256_set1_ps(float(T_MIN));
  const int q8 = 8 * h;
  __m256 t = _mm256_load_ps(tr);
  __m256 lastv = _mm256_load_ps(reinterpret_cast<const float*>(last));  // int32 lanes as bits
  __m256 lv = lane_mask(live, 0);
  int k = 0;
  for (int i = 0; i < n; ++i) {
    const int p = rs.list[i];
    const __m256 power = _mm256_mul_ps(
        half, _mm256_add_ps(_mm256_load_ps(&rs.ax[p * 16 + q8]), _mm256_set1_ps(rs.ay[p * 16 + r])));
    const __m256 alpha = _mm256_min_ps(
        _mm256_mul_ps(_mm256_set1_ps(rs.opac[p]),
                      _mm256_mul_ps(_mm256_set1_ps(rs.ey[p * 16 + r]), _mm256_load_ps(&rs.ex[p * 16 + q8]))),
        amax);
    const __m256 ok = _mm256_and_ps(
        _mm256_and_ps(lv, lane_mask(rs.cols[p], q8)),
        _mm256_and_ps(_mm256_cmp_ps(power, pmax, _CMP_LE_OQ), _mm256_cmp_ps(alpha, amin, _CMP_GE_OQ)));
    const __m256 t_next = _mm256_mul_ps(t, _mm256_sub_ps(one, alpha));
    const __m256 low = _mm256_and_ps(ok, _mm256_cmp_ps(t_next, tmin, _CMP_LT_OQ));
    const __m256 go = _mm256_andnot_ps(low, ok);
    _mm256_store_ps(&rs.w[8 * k], _mm256_and_ps(go, _mm256_mul_ps(alpha, t)));
    rs.wchan[k] = rs.chan[p];
    t = _mm256_blendv_ps(t, t_next, go);
    lastv = _mm256_blendv_ps(lastv, _mm256_castsi256_ps(_mm256_set1_epi32(rs.jl[p])), go);
    lv = _mm256_andnot_ps(low, lv);  // the stopped pixels leave
    k += _mm256_movemask_ps(go) != 0;
    if (_mm256_testz_ps(lv, lv)) break;
  }
  _mm256_store_ps(tr, t);
  _mm256_store_ps(reinterpret_cast<float*>(last), lastv);
  if constexpr (NC <= HALF_GROUP) {
    accumulate_group<0, NC>(rs.w.data(), rs.wchan.data(), k, acc);
  } else {
    accumulate_group<0, HALF_GROUP>(rs.w.data(), rs.wchan.data(), k, acc);
    accumulate_group<HALF_GROUP, NC>(rs.w.data(), rs.wchan.data(), k, acc);
  }
  return uint32_t(_mm256_movemask_ps(lv));
}

using HalfFn = uint32_t (*)(HalfScratch&, int, int, int, float*, float*, int32_t*, uint32_t);

template <int... K>
HalfFn half_fn_for(int nc, std::integer_sequence<int, K...>) {
  HalfFn fn = nullptr;
  ((nc == K + 1 ? (fn = &composite_half<K + 1>, 0) : 0), ...);
  return fn;
}

// composite_half for nc channels, null when nc > HALF_MAX_CH
inline HalfFn half_fn(int nc) {
  return half_fn_for(nc, std::make_integer_sequence<int, HALF_MAX_CH>{});
}

// For every 8-bit mask m, the positions of its set bits in ascending order, 3 bits each.
struct CompressTable {
  uint32_t packed[256];
  constexpr CompressTable() : packed() {
    for (int m = 0; m < 256; ++m) {
      uint32_t v = 0;
      int k = 0;
      for (int b = 0; b < 8; ++b)
        if (m & (1 << b)) v |= uint32_t(b) << (3 * k++);
      packed[m] = v;
    }
  }
};
constexpr CompressTable COMPRESS{};

// The entries p < n whose rowmask[p] has bit r, in order, written to list (room for n + 8);
// returns how many. 8 entries per step, compressed by table lookup (AVX2 has no compress).
inline int entries_of_half_row(const uint32_t* rowmask, int n, int r, int32_t* list) {
  const __m256i bit = _mm256_set1_epi32(int(uint32_t(1) << r)), zero = _mm256_setzero_si256();
  const __m256i shifts = _mm256_setr_epi32(0, 3, 6, 9, 12, 15, 18, 21), seven = _mm256_set1_epi32(7);
  int count = 0;
  for (int p0 = 0; p0 < n; p0 += 8) {  // rowmask has room for whole groups of 8
    const __m256i has = _mm256_cmpeq_epi32(
        _mm256_and_si256(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(rowmask + p0)), bit),
        zero);
    const uint32_t valid = n - p0 >= 8 ? 0xffu : (uint32_t(1) << (n - p0)) - 1;
    const uint32_t m = ~uint32_t(_mm256_movemask_ps(_mm256_castsi256_ps(has))) & valid;
    const __m256i idx = _mm256_and_si256(
        _mm256_srlv_epi32(_mm256_set1_epi32(int(COMPRESS.packed[m])), shifts), seven);
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(list + count),
                        _mm256_add_epi32(idx, _mm256_set1_epi32(p0)));
    count += __builtin_popcount(m);
  }
  return count;
}

// bits r (of 16) where v[r] (16 int32) and `bits` share a bit
inline uint32_t rows_sharing(const uint32_t* v, uint32_t bits) {
  const __m256i b = _mm256_set1_epi32(int(bits)), zero = _mm256_setzero_si256();
  const __m256i lo = _mm256_cmpeq_epi32(
      _mm256_and_si256(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(v)), b), zero);
  const __m256i hi = _mm256_cmpeq_epi32(
      _mm256_and_si256(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(v + 8)), b), zero);
  return ~(uint32_t(_mm256_movemask_ps(_mm256_castsi256_ps(lo))) |
           (uint32_t(_mm256_movemask_ps(_mm256_castsi256_ps(hi))) << 8)) & 0xffffu;
}

void composite_tile_halves(const Frame<float>& fr, int64_t tile, HalfScratch& rs, HalfFn fn,
                           int nc, const Images<float>& img, float* tfinal, int32_t* last_out) {
  const int64_t CP = fr.CP, F = fr.F;
  const int W = fr.W;
  const Bins& bins = fr.bins;
  const float* uv = fr.uv.data();
  const float* sigma = fr.sigma.data();
  const float* opac = fr.opac.data();
  const float* chan = fr.chan.data();
  const TileRect rect(tile, bins.ntx, W, fr.H);
  std::fill(rs.acc.begin(), rs.acc.end(), 0.0f);
  std::fill(rs.tr.begin(), rs.tr.end(), 1.0f);
  std::fill(rs.last.begin(), rs.last.end(), -1);
  alignas(32) uint32_t live_row[TILE];
  for (int r = 0; r < TILE; ++r) live_row[r] = r < rect.th ? (uint32_t(1) << rect.tw) - 1 : 0;
  const __m256 half = _mm256_set1_ps(0.5f), pmax = _mm256_set1_ps(float(POWER_MAX));
  Footprint<float> fp{};
  const int64_t s = bins.start[tile], e = bins.start[tile + 1];
  for (int64_t j = s; j < e;) {
    uint32_t any_live = 0;
    for (int r = 0; r < TILE; ++r) any_live |= live_row[r];
    if (!any_live) break;  // every pixel of the tile has stopped
    int n = 0;
    for (; j < e && n < HALF_CHUNK; ++j) {
      if (j + PREFETCH < e) prefetch_gaussian(bins, uv, sigma, opac, chan, CP, j + PREFETCH);
      const int64_t g = bins.gauss[j];
      if (!fp.clip(bins.box[g], rect.tx0, rect.tx1, rect.ty0, rect.ty1)) continue;
      // rows of the box with a live pixel in its columns
      uint32_t rows = fp.rows() & rows_sharing(live_row, fp.cols);
      if (!rows) continue;
      fp.offsets(rect.tx0, rect.ty0, uv[2 * g], uv[2 * g + 1], sigma[2 * g], sigma[2 * g + 1]);
      // ... and power >= ay / 2 not too large (rows outside the box hold stale finite values)
      const __m256 ay0 = _mm256_loadu_ps(fp.ay), ay1 = _mm256_loadu_ps(fp.ay + 8);
      rows &= uint32_t(_mm256_movemask_ps(_mm256_cmp_ps(_mm256_mul_ps(half, ay0), pmax, _CMP_LE_OQ))) |
              (uint32_t(_mm256_movemask_ps(_mm256_cmp_ps(_mm256_mul_ps(half, ay1), pmax, _CMP_LE_OQ)))
               << 8);
      if (!rows) continue;
      float* ax = &rs.ax[n * 16];
      float* ex = &rs.ex[n * 16];
      float* ay = &rs.ay[n * 16];
      float* ey = &rs.ey[n * 16];
      for (int q = 0; q < TILE; q += 8) {
        _mm256_store_ps(ax + q, _mm256_loadu_ps(fp.ax + q));
        _mm256_store_ps(ex + q, _mm256_loadu_ps(fp.ex + q));
        _mm256_store_ps(ay + q, _mm256_loadu_ps(fp.ay + q));
        _mm256_store_ps(ey + q, _mm256_loadu_ps(fp.ey + q));
      }
      rs.rowmask[n] = fp.cols & 0xffu ? rows : 0;
      rs.rowmask[HALF_CHUNK + n] = fp.cols & 0xff00u ? rows : 0;
      rs.opac[n] = opac[g];
      rs.chan[n] = chan + g * CP;
      rs.cols[n] = fp.cols;
      rs.jl[n] = int32_t(j - s);
      ++n;
    }
    for (int r = 0; r < rect.th; ++r) {
      for (int h = 0; h < 2; ++h) {
        const uint32_t live = (live_row[r] >> (8 * h)) & 0xffu;
        if (!live) continue;
        const int count = entries_of_half_row(&rs.rowmask[h * HALF_CHUNK], n, r, rs.list.data());
        if (!count) continue;
        const uint32_t left = fn(rs, count, r, h, rs.acc.data() + size_t(2 * r + h) * nc * 8,
                                 rs.tr.data() + r * TILE + 8 * h,
                                 rs.last.data() + r * TILE + 8 * h, live);
        live_row[r] = (live_row[r] & ~(uint32_t(0xff) << (8 * h))) | (left << (8 * h));
      }
    }
  }
  for (int r = 0; r < rect.th; ++r) {
    for (int b = 0; b < rect.tw; ++b) {
      const int k = r * TILE + b;
      const int64_t p = int64_t(rect.ty0 + r) * W + rect.tx0 + b;
      store_pixel(img, p, F, rs.acc.data() + (size_t(2 * r + b / 8) * nc) * 8 + (b % 8), 8);
      if (tfinal) {
        tfinal[p] = rs.tr[k];
        last_out[p] = rs.last[k];
      }
    }
  }
}
#endif  // __AVX2__


// ---------------------------------------------------------------------------------------------
// Forward compositing by tile rows, AVX-512 (float; chosen at run time on CPUs that have it)
//
// The per-pixel arithmetic of composite_tile, operation for operation (so the same images,
// transmittances and last positions, bit for bit), organised differently: a tile row's 16
// pixels are the 16 lanes of one register, and the row's channel sums stay in NC registers
// while its Gaussians are visited in depth order. There are no per-hit loads and stores of
// accumulators and no loops whose trip count depends on the data (their mispredicted exits
// dominated composite_tile). The tile list is taken ROW_CHUNK entries at a time: their
// footprint factors are computed once into per-thread scratch, a bit mask of rows per entry
// is turned into per-row entry lists (vector compress), then every row runs its list.
// Memory is bounded for any list length.

#if defined(SG_X86_DISPATCH)
constexpr int ROWS_MAX_CH = 24;  // channels (3 + F + 2) held in registers: F <= 19
constexpr int ROW_CHUNK = 128;

struct RowScratch {
  avector<float> ax, ex, ay, ey;   // [ROW_CHUNK, 16] Footprint's factors per column / row
  std::vector<float> opac;         // [ROW_CHUNK]
  std::vector<const float*> chan;  // [ROW_CHUNK] packed channel rows
  std::vector<int32_t> jl;         // [ROW_CHUNK] tile-list positions
  std::vector<uint32_t> cols;      // [ROW_CHUNK] box columns
  std::vector<uint32_t> rowmask;   // [ROW_CHUNK] bit r: the entry is composited in tile row r
  std::vector<int32_t> rows;       // [TILE, ROW_CHUNK + 16] the entries of every tile row
  avector<float> acc;              // [TILE, NC, 16] channel sums, channel-major per row
  avector<float> tr;               // [TILE, 16] transmittance
  avector<int32_t> last;           // [TILE, 16] last contributing list position
  explicit RowScratch(int nc)
      : ax(ROW_CHUNK * 16), ex(ROW_CHUNK * 16), ay(ROW_CHUNK * 16), ey(ROW_CHUNK * 16),
        opac(ROW_CHUNK), chan(ROW_CHUNK), jl(ROW_CHUNK), cols(ROW_CHUNK), rowmask(ROW_CHUNK),
        rows(TILE * (ROW_CHUNK + 16)), acc(size_t(TILE) * nc * 16), tr(TILE_PIX),
        last(TILE_PIX) {}
};

// exp_neg8's operations on 16 lanes
SG_AVX512 inline __m512 exp_neg16(__m512 x) {
  const __m512 round = _mm512_set1_ps(EXP_ROUND);
  x = _mm512_max_ps(x, _mm512_set1_ps(EXP_NEG_MIN));
  const __m512 n = _mm512_sub_ps(
      _mm512_add_ps(_mm512_mul_ps(x, _mm512_set1_ps(EXP_LOG2E)), round), round);
  __m512 r = _mm512_sub_ps(x, _mm512_mul_ps(n, _mm512_set1_ps(EXP_LN2_HI)));
  r = _mm512_sub_ps(r, _mm512_mul_ps(n, _mm512_set1_ps(EXP_LN2_LO)));
  const __m512 z = _mm512_mul_ps(r, r);
  __m512 y = _mm512_set1_ps(EXP_P[0]);
  for (int k = 1; k < 6; ++k) y = _mm512_add_ps(_mm512_mul_ps(y, r), _mm512_set1_ps(EXP_P[k]));
  y = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(y, z), r), _mm512_set1_ps(1.0f));
  const __m512i bits =
      _mm512_slli_epi32(_mm512_add_epi32(_mm512_cvttps_epi32(n), _mm512_set1_epi32(127)), 23);
  return _mm512_mul_ps(y, _mm512_castsi512_ps(bits));
}

// Footprint::offsets (the same operations, 16 lanes at once) into entry n of [ROW_CHUNK, 16]
// arrays; dx and dy (the backward's) only when given
SG_AVX512 inline void offsets16(int n, int tx0, int ty0, float u, float v, float su, float sv,
                                float* ax, float* ex, float* ay, float* ey, float* dx = nullptr,
                                float* dy = nullptr) {
  const __m512 lane = _mm512_setr_ps(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  const __m512 mhalf = _mm512_set1_ps(-0.5f);
  const __m512 d = _mm512_div_ps(
      _mm512_sub_ps(_mm512_add_ps(_mm512_set1_ps(float(tx0)), lane), _mm512_set1_ps(u)),
      _mm512_set1_ps(su));
  const __m512 d2 = _mm512_mul_ps(d, d);
  if (dx) _mm512_store_ps(dx + n * 16, d);
  _mm512_store_ps(ax + n * 16, d2);
  _mm512_store_ps(ex + n * 16, exp_neg16(_mm512_mul_ps(mhalf, d2)));
  const __m512 e = _mm512_div_ps(
      _mm512_sub_ps(_mm512_add_ps(_mm512_set1_ps(float(ty0)), lane), _mm512_set1_ps(v)),
      _mm512_set1_ps(sv));
  const __m512 e2 = _mm512_mul_ps(e, e);
  if (dy) _mm512_store_ps(dy + n * 16, e);
  _mm512_store_ps(ay + n * 16, e2);
  _mm512_store_ps(ey + n * 16, exp_neg16(_mm512_mul_ps(mhalf, e2)));
}

// The chunk entries (of n) whose row mask has bit r, in order, written to list (room for
// n + 16); returns how many. A vector compress per 16 entries: no data-dependent branches.
SG_AVX512 inline int entries_of_row(const uint32_t* rowmask, int n, int r, int32_t* list) {
  const __m512i lanes = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  const __m512i bit = _mm512_set1_epi32(int(uint32_t(1) << r));
  int count = 0;
  for (int p0 = 0; p0 < n; p0 += 16) {
    const __mmask16 valid =
        _cvtu32_mask16(n - p0 >= 16 ? 0xffffu : (uint32_t(1) << (n - p0)) - 1);
    const __mmask16 m = _mm512_mask_test_epi32_mask(valid, _mm512_loadu_si512(rowmask + p0), bit);
    _mm512_storeu_si512(list + count, _mm512_maskz_compress_epi32(
                                          m, _mm512_add_epi32(lanes, _mm512_set1_epi32(p0))));
    count += __builtin_popcount(_cvtmask16_u32(m));
  }
  return count;
}

// Tile row r over the n chunk entries of `list` (depth order), with the row's state
// (acc [NC, 16], tr [16], last [16]) loaded into registers and stored back; returns the row's
// still-live pixels. row_forward's operations per lane, row_accumulate's fused sums.
template <int NC>
SG_AVX512 uint32_t composite_row(const RowScratch& rs, const int32_t* list, int n, int r,
                                 float* acc_row, float* tr_row, int32_t* last_row,
                                 uint32_t live) {
  const __m512 half = _mm512_set1_ps(0.5f), one = _mm512_set1_ps(1.0f);
  const __m512 pmax = _mm512_set1_ps(float(POWER_MAX)), amin = _mm512_set1_ps(float(ALPHA_MIN));
  const __m512 amax = _mm512_set1_ps(float(ALPHA_MAX)), tmin = _mm512_set1_ps(float(T_MIN));
  __m512 acc[NC];
#pragma GCC unroll 32
  for (int c = 0; c < NC; ++c) acc[c] = _mm512_load_ps(acc_row + 16 * c);
  __m512 t = _mm512_load_ps(tr_row);
  __m512i last = _mm512_load_si512(last_row);
  __mmask16 lv = _cvtu32_mask16(live);
  for (int q = 0; q < n && lv; ++q) {
    const int p = list[q];
    const __m512 power = _mm512_mul_ps(
        half, _mm512_add_ps(_mm512_load_ps(&rs.ax[p * 16]), _mm512_set1_ps(rs.ay[p * 16 + r])));
    const __m512 alpha = _mm512_min_ps(
        _mm512_mul_ps(_mm512_set1_ps(rs.opac[p]), _mm512_mul_ps(_mm512_set1_ps(rs.ey[p * 16 + r]),
                                                                _mm512_load_ps(&rs.ex[p * 16]))),
        amax);
    const __mmask16 in_box = _kand_mask16(lv, _cvtu32_mask16(rs.cols[p]));
    const __mmask16 ok = _mm512_mask_cmp_ps_mask(
        _mm512_mask_cmp_ps_mask(in_box, power, pmax, _CMP_LE_OQ), alpha, amin, _CMP_GE_OQ);
    const __m512 t_next = _mm512_mul_ps(t, _mm512_sub_ps(one, alpha));
    const __mmask16 go = _mm512_mask_cmp_ps_mask(ok, t_next, tmin, _CMP_GE_OQ);
    const __m512 w = _mm512_mul_ps(alpha, t);
    t = _mm512_mask_mov_ps(t, go, t_next);
    last = _mm512_mask_mov_epi32(last, go, _mm512_set1_epi32(rs.jl[p]));
    lv = _kandn_mask16(_kandn_mask16(go, ok), lv);  // the stopped pixels leave
    const float* cg = rs.chan[p];
#pragma GCC unroll 32
    for (int c = 0; c < NC; ++c)
      acc[c] = _mm512_mask3_fmadd_ps(w, _mm512_set1_ps(cg[c]), acc[c], go);
  }
#pragma GCC unroll 32
  for (int c = 0; c < NC; ++c) _mm512_store_ps(acc_row + 16 * c, acc[c]);
  _mm512_store_ps(tr_row, t);
  _mm512_store_si512(last_row, last);
  return _cvtmask16_u32(lv);
}

using RowFn = uint32_t (*)(const RowScratch&, const int32_t*, int, int, float*, float*, int32_t*,
                           uint32_t);

template <int... K>
RowFn row_fn_for(int nc, std::integer_sequence<int, K...>) {
  RowFn fn = nullptr;
  ((nc == K + 1 ? (fn = &composite_row<K + 1>, 0) : 0), ...);
  return fn;
}

// composite_row for nc channels, null when nc > ROWS_MAX_CH
inline RowFn row_fn(int nc) {
  return row_fn_for(nc, std::make_integer_sequence<int, ROWS_MAX_CH>{});
}

SG_AVX512 void composite_tile_rows(const Frame<float>& fr, int64_t tile, RowScratch& rs,
                                   RowFn fn, int nc, const Images<float>& img, float* tfinal,
                                   int32_t* last_out) {
  const int64_t CP = fr.CP, F = fr.F;
  const int W = fr.W;
  const Bins& bins = fr.bins;
  const float* uv = fr.uv.data();
  const float* sigma = fr.sigma.data();
  const float* opac = fr.opac.data();
  const float* chan = fr.chan.data();
  const TileRect rect(tile, bins.ntx, W, fr.H);
  std::fill(rs.acc.begin(), rs.acc.end(), 0.0f);
  std::fill(rs.tr.begin(), rs.tr.end(), 1.0f);
  std::fill(rs.last.begin(), rs.last.end(), -1);
  alignas(64) uint32_t live_row[TILE];
  for (int r = 0; r < TILE; ++r) live_row[r] = r < rect.th ? (uint32_t(1) << rect.tw) - 1 : 0;
  const __m512 half = _mm512_set1_ps(0.5f), pmax = _mm512_set1_ps(float(POWER_MAX));
  const int64_t s = bins.start[tile], e = bins.start[tile + 1];
  for (int64_t j = s; j < e;) {
    const __m512i live = _mm512_load_si512(live_row);
    if (!_mm512_test_epi32_mask(live, live)) break;  // every pixel of the tile has stopped
    int n = 0;
    for (; j < e && n < ROW_CHUNK; ++j) {
      if (j + PREFETCH < e) prefetch_gaussian(bins, uv, sigma, opac, chan, CP, j + PREFETCH);
      const int64_t g = bins.gauss[j];
      TileSpan span;
      if (!span.clip(bins.box[g], rect.tx0, rect.tx1, rect.ty0, rect.ty1)) continue;
      offsets16(n, rect.tx0, rect.ty0, uv[2 * g], uv[2 * g + 1], sigma[2 * g], sigma[2 * g + 1],
                rs.ax.data(), rs.ex.data(), rs.ay.data(), rs.ey.data());
      // rows of the box with a live pixel in its columns and power >= ay / 2 not too large
      const uint32_t rows =
          span.rows() & _mm512_test_epi32_mask(live, _mm512_set1_epi32(int(span.cols))) &
          _mm512_cmp_ps_mask(_mm512_mul_ps(half, _mm512_load_ps(&rs.ay[n * 16])), pmax,
                             _CMP_LE_OQ);
      if (!rows) continue;
      rs.rowmask[n] = rows;
      rs.opac[n] = opac[g];
      rs.chan[n] = chan + g * CP;
      rs.cols[n] = span.cols;
      rs.jl[n] = int32_t(j - s);
      ++n;
    }
    for (int r = 0; r < rect.th; ++r) {
      if (!live_row[r]) continue;
      int32_t* list = rs.rows.data() + r * (ROW_CHUNK + 16);
      const int count = entries_of_row(rs.rowmask.data(), n, r, list);
      if (!count) continue;
      live_row[r] = fn(rs, list, count, r, rs.acc.data() + size_t(r) * nc * 16,
                       rs.tr.data() + r * TILE, rs.last.data() + r * TILE, live_row[r]);
    }
  }
  for (int r = 0; r < rect.th; ++r) {
    const float* a = rs.acc.data() + size_t(r) * nc * 16;
    for (int b = 0; b < rect.tw; ++b) {
      const int k = r * TILE + b;
      const int64_t p = int64_t(rect.ty0 + r) * W + rect.tx0 + b;
      store_pixel(img, p, F, a + b, 16);
      if (tfinal) {
        tfinal[p] = rs.tr[k];
        last_out[p] = rs.last[k];
      }
    }
  }
}
#endif  // SG_X86_DISPATCH


// Whether float renders use composite_tile_rows / replay_tile_rows: -1 not decided, 0, 1.
std::atomic<int> g_rows{-1};

// AVX-512F in the CPU (CPUID leaf 7) and its registers enabled by the OS (XCR0: SSE, AVX,
// opmask and both ZMM halves). Read directly, not via the compiler runtime's CPU model.
inline bool cpu_has_avx512() {
#if defined(SG_X86_DISPATCH)
  unsigned a, b, c, d;
  if (!__get_cpuid(1, &a, &b, &c, &d) || !(c & (1u << 27))) return false;  // OSXSAVE
  unsigned lo, hi;
  __asm__("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
  if ((lo & 0xe6u) != 0xe6u) return false;
  if (!__get_cpuid_count(7, 0, &a, &b, &c, &d)) return false;
  return (b & (1u << 16)) != 0;  // AVX512F
#else
  return false;
#endif
}

inline bool use_rows() {
  int v = g_rows.load(std::memory_order_relaxed);
  if (v < 0) {
    v = cpu_has_avx512() ? 1 : 0;
    g_rows.store(v, std::memory_order_relaxed);
  }
  return v == 1;
}

template <typename T>
int render_forward(const Scene<T>& sc, int H, int W, const Images<T>& img, T* radii_px,
                   uint8_t* visible, Frame<T>* keep, int nthreads) {
  const int64_t N = sc.N;
  Frame<T> local;
  Frame<T>& fr = keep ? *keep : local;
  fr.N = N;
  fr.F = sc.F;
  fr.C = sc.C;
  fr.CP = padded(sc.C + 1);  // + the ones channel
  fr.H = H;
  fr.W = W;
  fr.fx = sc.fx;
  fr.fy = sc.fy;
  std::copy(sc.R, sc.R + 9, fr.R);
  // everything sized by N (an upper bound of M) is allocated before the threads start
  Projection<T> pr;
  pr.uv.resize(2 * N);
  pr.sigma.resize(2 * N);
  pr.depth.resize(N);
  pr.xy.resize(2 * N);
  fr.rank.assign(size_t(N), -1);
  fr.uv.resize(2 * N);
  fr.sigma.resize(2 * N);
  fr.opac.resize(N);
  fr.chan.resize(N * fr.CP);
  if (keep) {
    fr.pcam.resize(3 * N);
    fr.mean.resize(3 * N);
    fr.radius.resize(N);
    fr.tfinal.resize(size_t(H) * W);
    fr.last.resize(size_t(H) * W);
  }
  const int64_t n_tiles = int64_t((W + TILE - 1) / TILE) * ((H + TILE - 1) / TILE);
  constexpr int64_t CHUNK = 4096;
  const int nt = clamp_threads(
      std::min<int64_t>(nthreads, std::max<int64_t>(n_tiles, n_chunks(N, CHUNK))));
  std::atomic<bool> failed{false};
  Phase projected, sorted, packed, composited;
  Binner binner;

  parallel_region(nt, [&] {
    projected.run(n_chunks(N, CHUNK), [&](int64_t k) {
      project(sc, H, W, k * CHUNK, std::min(N, (k + 1) * CHUNK), pr, radii_px, visible);
    });
    sorted.run(1, [&](int64_t) {
      try {
        sort_visible(N, pr.depth.data(), visible, fr.order);
        fr.M = int64_t(fr.order.size());
        for (int64_t m = 0; m < fr.M; ++m) fr.rank[fr.order[m]] = int32_t(m);
        binner.init(fr.bins, fr.M, W, H, keep != nullptr);
      } catch (...) {
        failed = true;
      }
    });
    if (failed) return;
    packed.run(n_chunks(N, CHUNK), [&](int64_t k) {
      pack(sc, pr, fr, keep != nullptr, k * CHUNK, std::min(N, (k + 1) * CHUNK));
    });
    binner.run(fr.bins, fr.uv.data(), fr.sigma.data(), W, H, failed);
    if (failed) return;
#if defined(SG_X86_DISPATCH)
    if constexpr (std::is_same_v<T, float>) {
      const int nc = int(sc.C + 1);
      if (RowFn fn = use_rows() ? row_fn(nc) : nullptr) {
        std::unique_ptr<RowScratch> rs;
        try {
          rs.reset(new RowScratch(nc));
        } catch (...) {
          failed = true;
          return;
        }
        composited.run(n_tiles, [&](int64_t tile) {
          composite_tile_rows(fr, tile, *rs, fn, nc, img, keep ? fr.tfinal.data() : nullptr,
                              keep ? fr.last.data() : nullptr);
        });
        return;
      }
    }
#endif
#if defined(__AVX2__)
    if constexpr (std::is_same_v<T, float>) {
      const int nc = int(sc.C + 1);
      if (HalfFn fn = half_fn(nc)) {
        std::unique_ptr<HalfScratch> hs;
        try {
          hs.reset(new HalfScratch(nc));
        } catch (...) {
          failed = true;
          return;
        }
        composited.run(n_tiles, [&](int64_t tile) {
          composite_tile_halves(fr, tile, *hs, fn, nc, img, keep ? fr.tfinal.data() : nullptr,
                                keep ? fr.last.data() : nullptr);
        });
        return;
      }
    }
#endif
    std::unique_ptr<ForwardScratch<T>> ws;
    try {
      ws.reset(new ForwardScratch<T>(fr.CP));
    } catch (...) {
      failed = true;  // this thread composites nothing; the others (if any) still finish
      return;
    }
    composited.run(n_tiles, [&](int64_t tile) {
      composite_tile(fr, tile, *ws, img, keep ? fr.tfinal.data() : nullptr,
                     keep ? fr.last.data() : nullptr);
    });
  });
  return failed ? 2 : 0;
}

// ---------------------------------------------------------------------------------------------
// Backward

// Gradients with respect to the inputs, unsorted like them: means [N, 3], radii [N], rgb [N, 3],
// opacity [N], feat [N, F]; and w2c [4, 4] (last row zero).
template <typename T>
struct InputGrads {
  T *means, *radii, *rgb, *opac, *feat, *w2c;
};

// Pixel p's output gradients into gk = [rgb, features, depth, silhouette, 0...] (CP floats).
template <typename T>
inline void load_pixel_grads(const Images<const T>& g_img, int64_t p, int64_t F, T* gk) {
  for (int k = 0; k < 3; ++k) gk[k] = g_img.rgb[3 * p + k];
  for (int64_t f = 0; f < F; ++f) gk[3 + f] = g_img.feat[p * F + f];
  gk[3 + F] = g_img.depth[p];
  gk[4 + F] = g_img.sil[p];
}

// Tile-list entries [j0, j1) reach no pixel: their gradient rows are zero.
template <typename T>
inline void zero_rows(const Bins& bins, int64_t j0, int64_t j1, T* rows, int64_t stride) {
  for (int64_t j = j0; j < j1; ++j) {
    T* row = rows + bins.row_of[j] * stride;
    std::fill(row, row + stride, T(0));
  }
}

// Per-thread state of the tile being replayed.
template <typename T>
struct BackwardScratch {
  std::vector<T> tr, suffix;
  avector<T> gl;     // the tile's output gradients, [256, CP] zero-padded
  avector<T> local;  // the current pair's gradient row
  std::vector<int32_t> lastk;  // [256] last contributing list position per pixel, -1 if none
  BackwardScratch(int64_t CP, int64_t stride)
      : tr(TILE_PIX), suffix(TILE_PIX), gl(TILE_PIX * CP, 0), local(stride, 0), lastk(TILE_PIX) {}
};

// One tile back to front: every (tile, Gaussian) pair's gradient row [chan (CP) | u, v, su,
// sv, opacity, pad] goes to rows at the pair's Gaussian-major number.
template <typename T>
void replay_tile(const Frame<T>& fr, int64_t tile, BackwardScratch<T>& ws,
                 const Images<const T>& g_img, T* rows, int64_t stride) {
  const int64_t F = fr.F, CP = fr.CP;
  const int W = fr.W;
  const Bins& bins = fr.bins;
  const T* uv = fr.uv.data();
  const T* sigma = fr.sigma.data();
  const T* opac = fr.opac.data();
  const T* chan = fr.chan.data();
  const TileRect rect(tile, bins.ntx, W, fr.H);
  const int64_t s = bins.start[tile], e = bins.start[tile + 1];
  T* tr = ws.tr.data();
  T* gl = ws.gl.data();
  int32_t* lastk = ws.lastk.data();
  std::fill(lastk, lastk + TILE_PIX, -1);
  int32_t lmax = -1;
  for (int r = 0; r < rect.th; ++r) {
    for (int b = 0; b < rect.tw; ++b) {
      const int k = r * TILE + b;
      const int64_t p = int64_t(rect.ty0 + r) * W + rect.tx0 + b;
      tr[k] = fr.tfinal[p];
      ws.suffix[k] = T(0);
      lastk[k] = fr.last[p];
      lmax = std::max(lmax, lastk[k]);
      load_pixel_grads(g_img, p, F, gl + int64_t(k) * CP);
    }
  }
  const int64_t jmax = s + lmax;
  zero_rows(bins, jmax + 1, e, rows, stride);  // behind every pixel's last contribution
  Footprint<T> fp{};
  T om[TILE], w[TILE], ex[TILE], raw[TILE];
  std::fill(om, om + TILE, T(1));
  std::fill(w, w + TILE, T(0));
  std::fill(ex, ex + TILE, T(0));
  std::fill(raw, raw + TILE, T(0));
  // bit b of row r: the current list position <= that pixel's last (set for the pair's rows)
  uint32_t act_row[TILE] = {};
  for (int64_t j = jmax; j >= s; --j) {
    if (j - PREFETCH >= s) prefetch_gaussian(bins, uv, sigma, opac, chan, CP, j - PREFETCH);
    const int32_t jl = int32_t(j - s);
    // accumulate in a local (cache-resident) row, then store it once at its Gaussian-major
    // place: a row read-modified-written in place would miss the cache on every pair
    T* const dst = rows + bins.row_of[j] * stride;
    const int64_t gi = bins.gauss[j];
    bool any = fp.clip(bins.box[gi], rect.tx0, rect.tx1, rect.ty0, rect.ty1);
    if (any) {
      uint32_t bits = 0;
      for (int r = fp.ra; r <= fp.rb; ++r) bits |= act_row[r] = active_bits(lastk + r * TILE, jl);
      any = (bits & fp.cols) != 0;
    }
    if (!any) {
      std::fill(dst, dst + stride, T(0));
      continue;
    }
    T* const row = ws.local.data();
    std::fill(row, row + stride, T(0));
    const T su = sigma[2 * gi], sv = sigma[2 * gi + 1], o = opac[gi];
    fp.offsets(rect.tx0, rect.ty0, uv[2 * gi], uv[2 * gi + 1], su, sv);
    const T* cg = chan + gi * CP;
    GeoGrad<T> geo;
    T cd[TILE] = {};
    for (int r = fp.ra; r <= fp.rb; ++r) {
      const uint32_t live = fp.cols & act_row[r];
      if (!live || !(T(0.5) * fp.ay[r] <= T(POWER_MAX))) continue;
      T* trow = tr + r * TILE;
      const uint32_t ok = row_backward<T>(fp, r, o, live, trow, om, w, ex, raw);
      row_dots(cg, ok, w, gl + int64_t(r) * TILE * CP, row, CP, cd);
      geo.add_row(ok, fp.dx, fp.dy[r], trow, ws.suffix.data() + r * TILE, cd, om, w, ex, raw);
    }
    geo.store(row + CP, su, sv);
    std::copy(row, row + stride, dst);
  }
}

#if defined(SG_X86_DISPATCH)
// ---------------------------------------------------------------------------------------------
// Backward replay by tile rows, AVX-512 (float; with the AVX-512 forward)
//
// replay_tile's arithmetic, operation for operation and in the same order for every pixel
// and every pair (so bitwise the same gradients), organised by tile row as the forward: a
// row's transmittances, suffix sums and output gradients (channel-major, for the dot
// products) stay in registers while its Gaussians are visited back to front. Per pair, the
// channel-gradient sums (pixel-major FMAs, as row_dots) and GeoGrad's 8-lane accumulators
// live in chunk scratch, and the pair's gradient row is written when its chunk is done.

struct ReplayScratch {
  avector<float> ax, ex, ay, ey, dx, dy;  // [ROW_CHUNK, 16] Footprint's arrays
  std::vector<float> opac, su, sv;        // [ROW_CHUNK]
  std::vector<const float*> chan;         // [ROW_CHUNK]
  std::vector<int32_t> jl;                // [ROW_CHUNK]
  std::vector<int64_t> dst;               // [ROW_CHUNK] gradient row numbers
  std::vector<uint32_t> cols, rowmask;    // [ROW_CHUNK]
  std::vector<int32_t> rows;              // [TILE, ROW_CHUNK + 16]
  avector<float> gacc;                    // [ROW_CHUNK, CP] channel-gradient sums
  avector<float> geo;                     // [ROW_CHUNK, NGEO, 8] GeoGrad's accumulators
  avector<float> gch;                     // [TILE, NC, 16] output gradients, channel-major
  avector<float> gpx;                     // [256, CP] output gradients, pixel-major
  avector<float> tr, suffix;              // [256]
  avector<int32_t> lastk;                 // [256]
  ReplayScratch(int nc, int64_t CP)
      : ax(ROW_CHUNK * 16), ex(ROW_CHUNK * 16), ay(ROW_CHUNK * 16), ey(ROW_CHUNK * 16),
        dx(ROW_CHUNK * 16), dy(ROW_CHUNK * 16), opac(ROW_CHUNK), su(ROW_CHUNK), sv(ROW_CHUNK),
        chan(ROW_CHUNK), jl(ROW_CHUNK), dst(ROW_CHUNK), cols(ROW_CHUNK), rowmask(ROW_CHUNK),
        rows(TILE * (ROW_CHUNK + 16)), gacc(ROW_CHUNK * CP), geo(ROW_CHUNK * NGEO * 8),
        gch(size_t(TILE) * nc * 16), gpx(TILE_PIX * CP, 0.0f), tr(TILE_PIX), suffix(TILE_PIX),
        lastk(TILE_PIX) {}
};

SG_AVX512 inline __m256 lo8(__m512 x) { return _mm512_castps512_ps256(x); }
SG_AVX512 inline __m256 hi8(__m512 x) {
  return _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(x), 1));
}

// acc8 += the half rows of x that have bits in `ok`, low half first (GeoGrad's order)
SG_AVX512 inline void add_halves(float* acc8, __m512 x, uint32_t ok) {
  __m256 a = _mm256_load_ps(acc8);
  if (ok & 0xffu) a = _mm256_add_ps(a, lo8(x));
  if (ok & 0xff00u) a = _mm256_add_ps(a, hi8(x));
  _mm256_store_ps(acc8, a);
}

// Tile row r over the n entries of `list` (back to front). NC channels, CP = 8 NCH.
template <int NC, int NCH>
SG_AVX512 void replay_row(ReplayScratch& rs, const int32_t* list, int n, int r) {
  const __m512 half = _mm512_set1_ps(0.5f), one = _mm512_set1_ps(1.0f);
  const __m512 pmax = _mm512_set1_ps(float(POWER_MAX)), amin = _mm512_set1_ps(float(ALPHA_MIN));
  const __m512 amax = _mm512_set1_ps(float(ALPHA_MAX));
  constexpr int CP = 8 * NCH;
  __m512 G[NC];
#pragma GCC unroll 32
  for (int c = 0; c < NC; ++c) G[c] = _mm512_load_ps(&rs.gch[(size_t(r) * NC + c) * 16]);
  __m512 t = _mm512_load_ps(&rs.tr[r * TILE]);
  __m512 sfx = _mm512_load_ps(&rs.suffix[r * TILE]);
  const __m512i lk = _mm512_load_si512(&rs.lastk[r * TILE]);
  const float* gp = &rs.gpx[size_t(r) * TILE * CP];
  alignas(64) float wv[TILE];
  for (int q = 0; q < n; ++q) {
    const int p = list[q];
    const __mmask16 act = _kand_mask16(
        _mm512_cmp_epi32_mask(lk, _mm512_set1_epi32(rs.jl[p]), _MM_CMPINT_NLT),
        _cvtu32_mask16(rs.cols[p]));
    const __m512 power = _mm512_mul_ps(
        half, _mm512_add_ps(_mm512_load_ps(&rs.ax[p * 16]), _mm512_set1_ps(rs.ay[p * 16 + r])));
    const __m512 e =
        _mm512_mul_ps(_mm512_set1_ps(rs.ey[p * 16 + r]), _mm512_load_ps(&rs.ex[p * 16]));
    const __m512 rw = _mm512_mul_ps(_mm512_set1_ps(rs.opac[p]), e);
    const __m512 alpha = _mm512_min_ps(rw, amax);
    const __mmask16 ok = _mm512_mask_cmp_ps_mask(
        _mm512_mask_cmp_ps_mask(act, power, pmax, _CMP_LE_OQ), alpha, amin, _CMP_GE_OQ);
    const uint32_t okb = _cvtmask16_u32(ok);
    if (!okb) continue;
    // row_backward
    const __m512 m = _mm512_sub_ps(one, alpha);
    const __m512 t_i = _mm512_div_ps(t, m);
    t = _mm512_mask_mov_ps(t, ok, t_i);
    const __m512 w = _mm512_maskz_mul_ps(ok, alpha, t_i);
    // row_dots: per pixel, eight FMA chains over the channel chunks, summed as hsum8x8
    const float* cg = rs.chan[p];
    __m512 part[8];
#pragma GCC unroll 8
    for (int l = 0; l < 8; ++l) {
      part[l] = _mm512_setzero_ps();
#pragma GCC unroll 8
      for (int k = 0; k < NCH; ++k)
        if (8 * k + l < NC)
          part[l] = _mm512_fmadd_ps(_mm512_set1_ps(cg[8 * k + l]), G[8 * k + l], part[l]);
    }
    const __m512 cd = _mm512_add_ps(
        _mm512_add_ps(_mm512_add_ps(part[0], part[1]), _mm512_add_ps(part[2], part[3])),
        _mm512_add_ps(_mm512_add_ps(part[4], part[5]), _mm512_add_ps(part[6], part[7])));
    _mm512_store_ps(wv, w);
    // row_dots' channel sums (the same FMAs, pixel by pixel)
    float* ga = &rs.gacc[size_t(p) * CP];
    __m256 acc[NCH];
#pragma GCC unroll 8
    for (int k = 0; k < NCH; ++k) acc[k] = _mm256_load_ps(ga + 8 * k);
    for (int h = 0; h < TILE; h += 8) {
      if (!((okb >> h) & 0xffu)) continue;
#pragma GCC unroll 8
      for (int b = h; b < h + 8; ++b) {
        const __m256 vw = _mm256_set1_ps(wv[b]);
#pragma GCC unroll 8
        for (int k = 0; k < NCH; ++k)
          acc[k] = _mm256_fmadd_ps(vw, _mm256_load_ps(gp + b * CP + 8 * k), acc[k]);
      }
    }
#pragma GCC unroll 8
    for (int k = 0; k < NCH; ++k) _mm256_store_ps(ga + 8 * k, acc[k]);
    // GeoGrad::add_row
    const __m512 c = _mm512_maskz_mov_ps(ok, cd);
    const __m512 d_alpha =
        _mm512_maskz_sub_ps(ok, _mm512_mul_ps(t_i, c), _mm512_div_ps(sfx, m));
    sfx = _mm512_mask_add_ps(sfx, ok, sfx, _mm512_mul_ps(w, c));
    const __m512 g = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(rw, amax, _CMP_LE_OQ), d_alpha);
    const __m512 x = _mm512_load_ps(&rs.dx[p * 16]);
    const __m512 vdy = _mm512_set1_ps(rs.dy[p * 16 + r]);
    const __m512 dpa = _mm512_mul_ps(g, rw);
    const __m512 dpx = _mm512_mul_ps(dpa, x);
    const __m512 dpy = _mm512_mul_ps(dpa, vdy);
    float* geo = &rs.geo[size_t(p) * NGEO * 8];  // o, u, v, su, sv
    add_halves(geo, _mm512_mul_ps(g, e), okb);
    add_halves(geo + 8, dpx, okb);
    add_halves(geo + 16, dpy, okb);
    add_halves(geo + 24, _mm512_mul_ps(dpx, x), okb);
    add_halves(geo + 32, _mm512_mul_ps(dpy, vdy), okb);
  }
  _mm512_store_ps(&rs.tr[r * TILE], t);
  _mm512_store_ps(&rs.suffix[r * TILE], sfx);
}

using ReplayFn = void (*)(ReplayScratch&, const int32_t*, int, int);

template <int... K>
ReplayFn replay_fn_for(int nc, std::integer_sequence<int, K...>) {
  ReplayFn fn = nullptr;
  ((nc == K + 1 ? (fn = &replay_row<K + 1, (K + 1 + 7) / 8>, 0) : 0), ...);
  return fn;
}

// replay_row for nc channels (CP = padded(nc)), null when nc > ROWS_MAX_CH
inline ReplayFn replay_fn(int nc) {
  return replay_fn_for(nc, std::make_integer_sequence<int, ROWS_MAX_CH>{});
}

SG_AVX512 void replay_tile_rows(const Frame<float>& fr, int64_t tile, ReplayScratch& rs,
                                ReplayFn fn, int nc, const Images<const float>& g_img,
                                float* rows_out, int64_t stride) {
  const int64_t F = fr.F, CP = fr.CP;
  const int W = fr.W;
  const Bins& bins = fr.bins;
  const float* uv = fr.uv.data();
  const float* sigma = fr.sigma.data();
  const float* opac = fr.opac.data();
  const float* chan = fr.chan.data();
  const TileRect rect(tile, bins.ntx, W, fr.H);
  const int64_t s = bins.start[tile], e = bins.start[tile + 1];
  std::fill(rs.tr.begin(), rs.tr.end(), 1.0f);
  std::fill(rs.suffix.begin(), rs.suffix.end(), 0.0f);
  std::fill(rs.lastk.begin(), rs.lastk.end(), -1);
  std::fill(rs.gch.begin(), rs.gch.end(), 0.0f);
  alignas(64) int32_t row_last[TILE];  // the largest last position of every tile row
  std::fill(row_last, row_last + TILE, -1);
  int32_t lmax = -1;
  for (int r = 0; r < rect.th; ++r) {
    float* gr = &rs.gch[size_t(r) * nc * 16];
    for (int b = 0; b < rect.tw; ++b) {
      const int k = r * TILE + b;
      const int64_t p = int64_t(rect.ty0 + r) * W + rect.tx0 + b;
      rs.tr[k] = fr.tfinal[p];
      rs.lastk[k] = fr.last[p];
      row_last[r] = std::max(row_last[r], rs.lastk[k]);
      float* gk = &rs.gpx[size_t(k) * CP];
      load_pixel_grads(g_img, p, F, gk);
      for (int c = 0; c < nc; ++c) gr[c * 16 + b] = gk[c];  // channel-major copy
    }
    lmax = std::max(lmax, row_last[r]);
  }
  const int64_t jmax = s + lmax;
  zero_rows(bins, jmax + 1, e, rows_out, stride);  // behind every pixel's last contribution
  const __m512 half = _mm512_set1_ps(0.5f), pmax = _mm512_set1_ps(float(POWER_MAX));
  const __m512i rlast = _mm512_load_si512(row_last);
  for (int64_t j = jmax; j >= s;) {
    int n = 0;
    for (; j >= s && n < ROW_CHUNK; --j) {
      if (j - PREFETCH >= s) prefetch_gaussian(bins, uv, sigma, opac, chan, CP, j - PREFETCH);
      const int64_t g = bins.gauss[j];
      float* const dst = rows_out + bins.row_of[j] * stride;
      const int32_t jl = int32_t(j - s);
      // rows of the box that some pixel still reaches (any column: the row loop masks the
      // exact pixels) and where power >= ay / 2 can be small
      TileSpan span;
      uint32_t rows_mask = 0;
      if (span.clip(bins.box[g], rect.tx0, rect.tx1, rect.ty0, rect.ty1))
        rows_mask = span.rows() & _cvtmask16_u32(_mm512_cmp_epi32_mask(
                                      rlast, _mm512_set1_epi32(jl), _MM_CMPINT_NLT));
      if (!rows_mask) {
        std::fill(dst, dst + stride, 0.0f);
        continue;
      }
      const float su = sigma[2 * g], sv = sigma[2 * g + 1];
      offsets16(n, rect.tx0, rect.ty0, uv[2 * g], uv[2 * g + 1], su, sv, rs.ax.data(),
                rs.ex.data(), rs.ay.data(), rs.ey.data(), rs.dx.data(), rs.dy.data());
      rows_mask &= _cvtmask16_u32(_mm512_cmp_ps_mask(
          _mm512_mul_ps(half, _mm512_load_ps(&rs.ay[n * 16])), pmax, _CMP_LE_OQ));
      rs.rowmask[n] = rows_mask;
      rs.cols[n] = span.cols;
      rs.opac[n] = opac[g];
      rs.su[n] = su;
      rs.sv[n] = sv;
      rs.chan[n] = chan + g * CP;
      rs.jl[n] = jl;
      rs.dst[n] = bins.row_of[j];
      std::fill(&rs.gacc[size_t(n) * CP], &rs.gacc[size_t(n + 1) * CP], 0.0f);
      std::fill(&rs.geo[size_t(n) * NGEO * 8], &rs.geo[size_t(n + 1) * NGEO * 8], 0.0f);
      ++n;
    }
    for (int r = 0; r < rect.th; ++r) {
      int32_t* list = rs.rows.data() + r * (ROW_CHUNK + 16);
      const int count = entries_of_row(rs.rowmask.data(), n, r, list);
      if (count) fn(rs, list, count, r);
    }
    for (int p = 0; p < n; ++p) {  // GeoGrad::store and the channel sums
      float* dst = rows_out + rs.dst[p] * stride;
      const float* ga = &rs.gacc[size_t(p) * CP];
      std::copy(ga, ga + CP, dst);
      const float* geo = &rs.geo[size_t(p) * NGEO * 8];
      dst[CP + 0] = hsum8(_mm256_load_ps(geo + 8)) / rs.su[p];
      dst[CP + 1] = hsum8(_mm256_load_ps(geo + 16)) / rs.sv[p];
      dst[CP + 2] = hsum8(_mm256_load_ps(geo + 24)) / rs.su[p];
      dst[CP + 3] = hsum8(_mm256_load_ps(geo + 32)) / rs.sv[p];
      dst[CP + 4] = hsum8(_mm256_load_ps(geo));
      std::fill(dst + CP + NGEO, dst + stride, 0.0f);
    }
  }
}
#endif  // SG_X86_DISPATCH

// Packed Gaussians [m0, m1): sum their pair rows (contiguous, in tile order: deterministic for
// any schedule), apply the projection's chain rule and write at the input index; the pose
// gradient of the chunk, sum of g_p [m, 1]^T, is accumulated in double into pose[12].
template <typename T>
void gather_gradients(const Frame<T>& fr, const T* rows, int64_t stride, int64_t m0, int64_t m1,
                      T* gc, const InputGrads<T>& g, double* pose) {
  const int64_t F = fr.F, CP = fr.CP;
  const T fx = fr.fx, fy = fr.fy;
  for (int64_t m = m0; m < m1; ++m) {
    const int64_t i = fr.order[m];
    T geo[NGEO] = {0, 0, 0, 0, 0};
    std::fill(gc, gc + CP, T(0));
    for (int64_t q = fr.bins.first[m]; q < fr.bins.first[m + 1]; ++q) {
      const T* r = rows + q * stride;
      for (int k = 0; k < NGEO; ++k) geo[k] += r[CP + k];
      for (int64_t c = 0; c < CP; ++c) gc[c] += r[c];
    }
    g.rgb[3 * i] = gc[0];
    g.rgb[3 * i + 1] = gc[1];
    g.rgb[3 * i + 2] = gc[2];
    for (int64_t f = 0; f < F; ++f) g.feat[i * F + f] = gc[3 + f];
    g.opac[i] = geo[4];
    // u = fx x / z + cx, v = fy y / z + cy, su = fx r / z, sv = fy r / z, depth = z
    const T x = fr.pcam[3 * m], y = fr.pcam[3 * m + 1], z = fr.pcam[3 * m + 2];
    const T r = fr.radius[m];
    const T gu = geo[0], gv = geo[1], gsu = geo[2], gsv = geo[3];
    const T gs = gsu * fx + gsv * fy;
    const T gx = gu * fx / z, gy = gv * fy / z;
    const T gz = gc[3 + F] - (gu * fx * x + gv * fy * y + gs * r) / (z * z);
    g.radii[i] = gs / z;
    const T gp[3] = {gx, gy, gz};
    const T* R = fr.R;
    for (int k = 0; k < 3; ++k) g.means[3 * i + k] = (R[k] * gx + R[3 + k] * gy) + R[6 + k] * gz;
    const T* mean = fr.mean.data() + 3 * m;
    for (int a = 0; a < 3; ++a) {
      for (int b = 0; b < 3; ++b) pose[4 * a + b] += double(gp[a]) * double(mean[b]);
      pose[4 * a + 3] += double(gp[a]);
    }
  }
}

// Culled Gaussians among inputs [i0, i1) get zero gradients.
template <typename T>
void zero_culled(const Frame<T>& fr, int64_t i0, int64_t i1, const InputGrads<T>& g) {
  const int64_t F = fr.F;
  for (int64_t i = i0; i < i1; ++i) {
    if (fr.rank[i] >= 0) continue;
    for (int k = 0; k < 3; ++k) g.means[3 * i + k] = g.rgb[3 * i + k] = T(0);
    g.radii[i] = g.opac[i] = T(0);
    for (int64_t f = 0; f < F; ++f) g.feat[i * F + f] = T(0);
  }
}

template <typename T>
int render_backward(const Frame<T>& fr, const Images<const T>& g_img, const InputGrads<T>& g,
                    int nthreads) {
  const int64_t M = fr.M, N = fr.N;
  const int64_t n_tiles = int64_t(fr.bins.ntx) * fr.bins.nty;
  const int64_t stride = fr.CP + 8;  // pair row: [chan grads (CP) | u, v, su, sv, opacity, pad]
  constexpr int64_t CHUNK = 2048;
  const int nt = clamp_threads(std::min<int64_t>(nthreads, std::max<int64_t>(n_tiles, 1)));
  // one gradient row per (tile, Gaussian) pair: the tiles can be scheduled dynamically and the
  // rows are summed per Gaussian in a fixed order afterwards
  auto rows = aligned_buffer<T>(fr.bins.gauss.size() * stride);
  if (!rows) return 2;
  std::atomic<bool> failed{false};
  Phase replayed, gathered;
  const int64_t n_gather = n_chunks(M, CHUNK), n_zero = n_chunks(N, CHUNK);
  std::vector<double> pose(size_t(std::max<int64_t>(n_gather, 1)) * 12, 0.0);  // per chunk

  parallel_region(nt, [&] {
    std::vector<T> gc;
    std::unique_ptr<BackwardScratch<T>> ws;
#if defined(SG_X86_DISPATCH)
    std::unique_ptr<ReplayScratch> rs;
    ReplayFn fn = nullptr;
    const int nc = int(fr.C + 1);
    if constexpr (std::is_same_v<T, float>) fn = use_rows() ? replay_fn(nc) : nullptr;
#endif
    try {  // this thread's scratch for the path it takes
      gc.resize(fr.CP);
#if defined(SG_X86_DISPATCH)
      if (fn)
        rs.reset(new ReplayScratch(nc, fr.CP));
      else
#endif
        ws.reset(new BackwardScratch<T>(fr.CP, stride));
    } catch (...) {
      failed = true;  // this thread takes no chunks; the others (if any) still finish
      return;
    }
#if defined(SG_X86_DISPATCH)
    if constexpr (std::is_same_v<T, float>) {
      if (fn)
        replayed.run(n_tiles, [&](int64_t tile) {
          replay_tile_rows(fr, tile, *rs, fn, nc, g_img, rows.get(), stride);
        });
    }
#endif
    if (ws)
      replayed.run(n_tiles,
                   [&](int64_t tile) { replay_tile(fr, tile, *ws, g_img, rows.get(), stride); });
    gathered.run(n_gather + n_zero, [&](int64_t k) {
      if (k < n_gather)
        gather_gradients(fr, rows.get(), stride, k * CHUNK, std::min(M, (k + 1) * CHUNK),
                         gc.data(), g, pose.data() + k * 12);
      else
        zero_culled(fr, (k - n_gather) * CHUNK, std::min(N, (k - n_gather + 1) * CHUNK), g);
    });
  });
  if (failed) return 2;
  double total[12] = {0};  // chunks added in order: deterministic
  for (int64_t k = 0; k < n_gather; ++k)
    for (int q = 0; q < 12; ++q) total[q] += pose[k * 12 + q];
  for (int q = 0; q < 12; ++q) g.w2c[q] = T(total[q]);
  for (int q = 12; q < 16; ++q) g.w2c[q] = T(0);
  return 0;
}

template <typename Fn>
int guarded(Fn&& f) {
  try {
    return f();
  } catch (const std::bad_alloc&) {
    return 2;
  } catch (...) {
    return 1;
  }
}

}  // namespace

extern "C" {

// Version of this C ABI; sgtool/render/native.py refuses a library with another one.
int sg_abi_version() { return 8; }

// The instruction set of the float kernels: 2 AVX-512 (by tile rows), 1 AVX2, 0 generic C++.
int sg_simd() {
#if defined(SG_X86_DISPATCH)
  return use_rows() ? 2 : 1;
#elif defined(__AVX2__)
  return 1;
#else
  return 0;
#endif
}

// Allow (1) or forbid (0) the AVX-512 kernels (only ever used where the CPU has AVX-512F);
// returns sg_simd() afterwards.
int sg_allow_avx512(int allow) {
  g_rows.store(allow && cpu_has_avx512() ? 1 : 0, std::memory_order_relaxed);
  return sg_simd();
}

// 1 when compiled with OpenMP (else std::thread is used).
int sg_has_openmp() {
#ifdef _OPENMP
  return 1;
#else
  return 0;
#endif
}

// Forward. Inputs, all row-major (N Gaussians, F features): means [N, 3] world metres,
//   radii [N] metres, rgb [N, 3], opacity [N], feat [N, F], w2c [4, 4], and intrinsics
//   [fx, fy, cx, cy, near].
// Writes out_rgb [H, W, 3], out_feat [H, W, F], out_depth [H, W], out_sil [H, W], and per
// Gaussian out_radii_px [N] (3-sigma pixel radius, 0 where culled) and out_visible [N] uint8.
// When `frame` is not null, *frame receives a handle for sg_backward_* (free it with
// sg_release_*); when it is null nothing is kept.
// Backward: the handle plus the output gradients g_rgb [H, W, 3], g_feat [H, W, F],
// g_depth [H, W], g_sil [H, W]; writes the input gradients for means, radii, rgb, opacity,
// feat (zero for culled Gaussians) and w2c [4, 4]. It does not free the handle (a graph kept
// with retain_graph may run it again).
// Return codes: 0 ok, 1 unexpected error, 2 out of memory.
#define SG_DEFINE(SUFFIX, T)                                                                     \
  int sg_forward_##SUFFIX(int64_t N, int64_t F, int64_t H, int64_t W, const T* means,           \
                          const T* radii, const T* rgb, const T* opac, const T* feat,           \
                          const T* w2c, const T* intrinsics, T* out_rgb, T* out_feat,           \
                          T* out_depth, T* out_sil, T* out_radii_px, uint8_t* out_visible,      \
                          void** frame, int64_t nthreads) {                                     \
    if (frame) *frame = nullptr;                                                                \
    return guarded([&] {                                                                        \
      Scene<T> sc{N, F, 3 + F + 1, means, radii, rgb, opac, feat, {}, {},                       \
                  intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3], intrinsics[4]};   \
      for (int a = 0; a < 3; ++a) {                                                             \
        for (int b = 0; b < 3; ++b) sc.R[3 * a + b] = w2c[4 * a + b];                           \
        sc.t[a] = w2c[4 * a + 3];                                                               \
      }                                                                                         \
      const Images<T> img{out_rgb, out_feat, out_depth, out_sil};                               \
      std::unique_ptr<Frame<T>> keep(frame ? new Frame<T>() : nullptr);                         \
      const int rc = render_forward<T>(sc, int(H), int(W), img, out_radii_px, out_visible,      \
                                       keep.get(), clamp_threads(nthreads));                    \
      if (rc == 0 && frame) *frame = keep.release();                                            \
      return rc;                                                                                \
    });                                                                                         \
  }                                                                                             \
  int sg_backward_##SUFFIX(void* frame, const T* g_rgb, const T* g_feat, const T* g_depth,      \
                           const T* g_sil, T* gi_means, T* gi_radii, T* gi_rgb, T* gi_opac,     \
                           T* gi_feat, T* gi_w2c, int64_t nthreads) {                           \
    if (!frame) return 1;                                                                       \
    return guarded([&] {                                                                        \
      const Images<const T> g_img{g_rgb, g_feat, g_depth, g_sil};                               \
      const InputGrads<T> g{gi_means, gi_radii, gi_rgb, gi_opac, gi_feat, gi_w2c};              \
      return render_backward<T>(*static_cast<const Frame<T>*>(frame), g_img, g,                 \
                                clamp_threads(nthreads));                                       \
    });                                                                                         \
  }                                                                                             \
  void sg_release_##SUFFIX(void* frame) { delete static_cast<Frame<T>*>(frame); }

SG_DEFINE(f32, float)
SG_DEFINE(f64, double)

}  // extern "C"
