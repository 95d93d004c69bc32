// Native CPU rasterizer for isotropic Gaussians (sgtool backend "native").
//
// Plain C++17 with a C ABI (loaded from Python with ctypes), so building needs only a C++
// compiler: no Python headers, no torch headers, no ABI coupling to the torch version.
// Threads: OpenMP when compiled with -fopenmp (libgomp's pool, shared with torch), else
// std::thread; AVX2 row loops when compiled with -mavx2 (the same alphas, transmittances and
// images as the scalar path, bit for bit; gradient sums are only reordered).
//
// Inputs are the projected Gaussians as sgtool/render/projection.py returns them (unsorted):
// centres uv and sigmas in pixels, camera depths, opacities, rgb, features and a visibility
// mask. One call culls the invisible ones, sorts the rest front to back (ascending depth, ties
// by index) and packs them with their channels chan = [rgb, features, depth] (C = 3 + F + 1).
// The math contract is sgtool/render/types.py (same as render/dense.py):
//   power = 0.5 * (((x - u) / su)^2 + ((y - v) / sv)^2), skipped when power > POWER_MAX;
//   alpha = min(ALPHA_MAX, opacity * exp(-power)), skipped when alpha < ALPHA_MIN;
//   a pixel stops before the Gaussian that would bring its transmittance below T_MIN;
//   out = sum_i alpha_i T_i chan_i, silhouette = sum_i alpha_i T_i, background 0.
// exp(-power) is evaluated as exp(-dx^2 / 2) * exp(-dy^2 / 2) (about 2 ulp from exp(-power)).
//
// Forward: Gaussians are binned into 16x16 tiles by their 3-sigma pixel boxes (a counting sort
// that keeps depth order inside every tile); tiles are composited in parallel, each tile
// Gaussian-major (for every Gaussian of the tile list only the still-live pixels of its box are
// visited, tracked with one bit mask per tile row), which gives every pixel exactly the
// front-to-back order of the contract. It saves the final transmittance and the last
// contributing list position of every pixel.
// Backward: every tile replays its list back to front from the saved final transmittance
// (T_i = T_{i+1} / (1 - alpha_i), suffix sums accumulated exactly). Each (tile, Gaussian) pair
// writes its own gradient row, and the rows are summed per Gaussian in a fixed order, so the
// result is bitwise reproducible for any thread count and schedule.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <new>
#include <vector>

#include <atomic>
#include <system_error>
#include <thread>
#if defined(__AVX2__)
#include <immintrin.h>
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

struct Bins {
  int ntx = 0, nty = 0;
  std::vector<Box> box;        // [M] pixel box of every Gaussian
  std::vector<int64_t> start;  // [tiles + 1] offsets of every tile's list in gauss
  std::vector<int32_t> gauss;  // [pairs] Gaussian index; depth order inside each tile
  // (backward only) the pairs of Gaussian i are pair_of[first[i] .. first[i + 1])
  std::vector<int64_t> first, pair_of;
};

template <typename T>
void bin_gaussians(Bins& b, int64_t M, const T* uv, const T* sigma, int W, int H,
                   bool with_pairs) {
  b.ntx = (W + TILE - 1) / TILE;
  b.nty = (H + TILE - 1) / TILE;
  const int64_t n_tiles = int64_t(b.ntx) * b.nty;
  b.box.resize(M);
  b.start.assign(n_tiles + 1, 0);
  if (with_pairs) b.first.assign(M + 1, 0);
  for (int64_t i = 0; i < M; ++i) {
    const Box bx = pixel_box(uv, sigma, i, W, H);
    b.box[i] = bx;
    if (bx.x0 > bx.x1) continue;
    for (int ty = bx.y0 / TILE; ty <= bx.y1 / TILE; ++ty)
      for (int tx = bx.x0 / TILE; tx <= bx.x1 / TILE; ++tx) ++b.start[int64_t(ty) * b.ntx + tx + 1];
    if (with_pairs)
      b.first[i + 1] = int64_t(bx.y1 / TILE - bx.y0 / TILE + 1) * (bx.x1 / TILE - bx.x0 / TILE + 1);
  }
  for (int64_t t = 0; t < n_tiles; ++t) b.start[t + 1] += b.start[t];
  b.gauss.resize(b.start[n_tiles]);
  if (with_pairs) {
    for (int64_t i = 0; i < M; ++i) b.first[i + 1] += b.first[i];
    b.pair_of.resize(b.start[n_tiles]);
  }
  std::vector<int64_t> fill(b.start.begin(), b.start.end() - 1);
  for (int64_t i = 0; i < M; ++i) {  // ascending i keeps every tile list in depth order
    const Box& bx = b.box[i];
    if (bx.x0 > bx.x1) continue;
    int64_t n = 0;
    for (int ty = bx.y0 / TILE; ty <= bx.y1 / TILE; ++ty) {
      for (int tx = bx.x0 / TILE; tx <= bx.x1 / TILE; ++tx) {
        const int64_t q = fill[int64_t(ty) * b.ntx + tx]++;
        b.gauss[q] = int32_t(i);
        if (with_pairs) b.pair_of[b.first[i] + n++] = q;
      }
    }
  }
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

struct Counter {  // hands out 0, 1, 2, ... to whichever thread asks first
  std::atomic<int64_t> next{0};
  int64_t take() { return next.fetch_add(1, std::memory_order_relaxed); }
};

// exp(x) for x <= 0: float is branch-free (Cephes' polynomial, about 1 ulp) so that the loops
// over a footprint's columns and rows vectorise; double uses the C library.
inline float exp_neg(float x) {
  x = x < -87.0f ? -87.0f : x;
  const float n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;  // round(x / ln 2)
  float r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  const float z = r * r;
  float y = 1.9875691500e-4f;
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * z + r + 1.0f;
  const int32_t bits = (int32_t(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return y * scale;
}

inline double exp_neg(double x) { return std::exp(x); }

// One Gaussian over the part of its box inside one tile. Arrays are indexed by tile column b
// (pixel x = tx0 + b) and tile row r (pixel y = ty0 + r); cols masks the box's columns.
template <typename T>
struct Footprint {
  int ra, rb;                      // tile rows of the box, inclusive
  uint32_t cols;                   // bit b set for the box's columns
  T dx[TILE], ax[TILE], ex[TILE];  // (x - u) / su, its square and exp(-square / 2)
  T dy[TILE], ay[TILE], ey[TILE];  // the same per row, so exp(-power) = ex * ey

  bool clip(const Box& bx, int tx0, int tx1, int ty0, int ty1) {
    const int xa = std::max(bx.x0, tx0), xb = std::min(bx.x1, tx1);
    const int ya = std::max(bx.y0, ty0), yb = std::min(bx.y1, ty1);
    if (xa > xb || ya > yb) return false;
    cols = ((uint32_t(1) << (xb - xa + 1)) - 1) << (xa - tx0);
    ra = ya - ty0;
    rb = yb - ty0;
    return true;
  }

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
inline __m256 exp_neg8(__m256 x) {
  const __m256 magic = _mm256_set1_ps(12582912.0f);
  x = _mm256_max_ps(x, _mm256_set1_ps(-87.0f));
  const __m256 n = _mm256_sub_ps(
      _mm256_add_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)), magic), magic);
  __m256 r = _mm256_sub_ps(x, _mm256_mul_ps(n, _mm256_set1_ps(0.693359375f)));
  r = _mm256_sub_ps(r, _mm256_mul_ps(n, _mm256_set1_ps(-2.12194440e-4f)));
  const __m256 z = _mm256_mul_ps(r, r);
  __m256 y = _mm256_set1_ps(1.9875691500e-4f);
  y = _mm256_add_ps(_mm256_mul_ps(y, r), _mm256_set1_ps(1.3981999507e-3f));
  y = _mm256_add_ps(_mm256_mul_ps(y, r), _mm256_set1_ps(8.3334519073e-3f));
  y = _mm256_add_ps(_mm256_mul_ps(y, r), _mm256_set1_ps(4.1665795894e-2f));
  y = _mm256_add_ps(_mm256_mul_ps(y, r), _mm256_set1_ps(1.6666665459e-1f));
  y = _mm256_add_ps(_mm256_mul_ps(y, r), _mm256_set1_ps(5.0000001201e-1f));
  y = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(y, z), r), _mm256_set1_ps(1.0f));
  const __m256i bits =
      _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvttps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(y, _mm256_castsi256_ps(bits));
}

template <>
inline void Footprint<float>::offsets(int tx0, int ty0, float u, float v, float su, float sv) {
  const __m256 lane = _mm256_setr_ps(0, 1, 2, 3, 4, 5, 6, 7), mhalf = _mm256_set1_ps(-0.5f);
  const __m256 vu = _mm256_set1_ps(u), vsu = _mm256_set1_ps(su);
  const __m256 vv = _mm256_set1_ps(v), vsv = _mm256_set1_ps(sv);
  for (int q = 0; q < TILE; q += 8) {
    const __m256 x = _mm256_add_ps(_mm256_set1_ps(float(tx0 + q)), lane);
    const __m256 d = _mm256_div_ps(_mm256_sub_ps(x, vu), vsu);
    const __m256 d2 = _mm256_mul_ps(d, d);
    _mm256_storeu_ps(dx + q, d);
    _mm256_storeu_ps(ax + q, d2);
    _mm256_storeu_ps(ex + q, exp_neg8(_mm256_mul_ps(mhalf, d2)));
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

// The per-row step shared by forward and backward, for the pixels b with bit b of `live`:
//   power = 0.5 * (ax + ay), alpha = min(ALPHA_MAX, o * (ey * ex)),
//   ok = power <= POWER_MAX and alpha >= ALPHA_MIN.
// Forward (row_forward): t_next = T (1 - alpha); a pixel whose t_next < T_MIN stops (bit in
// *stop); otherwise it contributes w = alpha T (bit in *hit) and T becomes t_next.
// Backward (row_backward): T becomes T / (1 - alpha) on the ok pixels (bits in the return
// value); om = 1 - alpha, w = alpha T_new, ex = exp(-power), raw = o exp(-power) are stored.
// The generic versions and the AVX2 float versions do the same IEEE operations in the same
// order (no FMA), so they give bitwise identical alphas and transmittances.
template <typename T>
inline void row_forward(const Footprint<T>& fp, int r, T o, uint32_t live, T* tr, T* w,
                        uint32_t* hit, uint32_t* stop) {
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
                               float* tr, float* w, uint32_t* hit, uint32_t* stop) {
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
    _mm256_storeu_ps(w + q, _mm256_mul_ps(alpha, t));
    _mm256_storeu_ps(tr + q, _mm256_blendv_ps(t, t_next, go));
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
    _mm256_storeu_ps(w + q, _mm256_mul_ps(alpha, t_i));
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

template <typename T>
int forward_impl(int64_t M, int64_t C, int H, int W, const T* uv, const T* sigma, const T* opac,
                 const T* chan, T* out, T* out_sil, T* out_tfinal, int32_t* out_last,
                 int64_t nthreads) {
  const int64_t CP = padded(C);  // stride of chan and of the per-pixel accumulators
  Bins bins;
  bin_gaussians(bins, M, uv, sigma, W, H, false);
  const int64_t n_tiles = int64_t(bins.ntx) * bins.nty;
  const int nt = clamp_threads(std::min<int64_t>(nthreads, std::max<int64_t>(n_tiles, 1)));
  std::atomic<bool> failed{false};
  Counter tiles;

  parallel_region(nt, [&] {
    // per-tile pixel state, local index k = row * TILE + column
    std::vector<T> acc, tr, sil;
    std::vector<int32_t> last;
    try {
      acc.resize(TILE_PIX * CP);
      tr.resize(TILE_PIX);
      sil.resize(TILE_PIX);
      last.resize(TILE_PIX);
    } catch (...) {
      failed = true;
      return;
    }
    Footprint<T> fp;
    T w[TILE];
    uint32_t live_row[TILE];  // bit b of row r: pixel still compositing
    for (int64_t tile; (tile = tiles.take()) < n_tiles;) {
      const TileRect rect(tile, bins.ntx, W, H);
      std::fill(acc.begin(), acc.end(), T(0));
      std::fill(tr.begin(), tr.end(), T(1));
      std::fill(sil.begin(), sil.end(), T(0));
      std::fill(last.begin(), last.end(), -1);
      for (int r = 0; r < TILE; ++r) live_row[r] = r < rect.th ? (uint32_t(1) << rect.tw) - 1 : 0;
      int nlive = rect.tw * rect.th;
      const int64_t s = bins.start[tile], e = bins.start[tile + 1];
      for (int64_t j = s; j < e && nlive > 0; ++j) {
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
          row_forward<T>(fp, r, o, live, tr.data() + r * TILE, w, &hit, &stop);
          if (stop) {
            live_row[r] &= ~stop;
            nlive -= __builtin_popcount(stop);
          }
          while (hit) {
            const int b = lowest_bit(hit);
            hit &= hit - 1;
            const int k = r * TILE + b;
            const T wk = w[b];
            axpy(cg, acc.data() + int64_t(k) * CP, wk, CP);
            sil[k] += wk;
            last[k] = jl;
          }
        }
      }
      for (int r = 0; r < rect.th; ++r) {
        for (int b = 0; b < rect.tw; ++b) {
          const int k = r * TILE + b;
          const int64_t p = int64_t(rect.ty0 + r) * W + rect.tx0 + b;
          std::memcpy(out + p * C, acc.data() + int64_t(k) * CP, sizeof(T) * C);
          out_sil[p] = sil[k];
          out_tfinal[p] = tr[k];
          out_last[p] = last[k];
        }
      }
    }
  });
  return failed ? 2 : 0;
}

template <typename T>
int backward_impl(int64_t M, int64_t C, int H, int W, const T* uv, const T* sigma, const T* opac,
                  const T* chan, const T* tfinal, const int32_t* last, const T* g_out,
                  const T* g_sil, T* g_uv, T* g_sigma, T* g_opac, T* g_chan, int64_t nthreads) {
  const int64_t CP = padded(C);  // stride of chan, g_chan and the padded output gradient
  Bins bins;
  bin_gaussians(bins, M, uv, sigma, W, H, true);
  const int64_t n_tiles = int64_t(bins.ntx) * bins.nty;
  const T amax = T(ALPHA_MAX);
  const int64_t stride = CP + 8;  // pair row: [chan grads (CP) | u, v, su, sv, opacity, pad]
  const int nt = clamp_threads(std::min<int64_t>(nthreads, std::max<int64_t>(n_tiles, 1)));
  // one gradient row [u, v, su, sv, opacity, chan...] per (tile, Gaussian) pair: the tiles can
  // be scheduled dynamically and the rows are summed per Gaussian in a fixed order afterwards
  std::vector<T> rows, gpad;
  try {
    rows.resize(size_t(bins.gauss.size()) * size_t(stride));
    gpad.assign(size_t(H) * size_t(W) * size_t(CP), T(0));
  } catch (...) {
    return 2;
  }
  for (int64_t p = 0; p < int64_t(H) * W; ++p)
    std::memcpy(gpad.data() + p * CP, g_out + p * C, sizeof(T) * C);
  std::atomic<bool> failed{false};
  Counter tiles, chunks;

  parallel_region(nt, [&] {
    std::vector<T> tr, suffix;
    std::vector<std::pair<int32_t, int>> order;  // (last, k) of the pixels that got anything
    try {
      tr.resize(TILE_PIX);
      suffix.resize(TILE_PIX);
      order.reserve(TILE_PIX);
    } catch (...) {
      failed = true;
      return;
    }
    Footprint<T> fp;
    T om[TILE], w[TILE], ex[TILE], raw[TILE];
    std::fill(om, om + TILE, T(1));
    std::fill(w, w + TILE, T(0));
    std::fill(ex, ex + TILE, T(0));
    std::fill(raw, raw + TILE, T(0));
    uint32_t act_row[TILE];  // bit b of row r: the current list position is <= that pixel's last
    for (int64_t tile; (tile = tiles.take()) < n_tiles;) {
      const TileRect rect(tile, bins.ntx, W, H);
      const int64_t s = bins.start[tile], e = bins.start[tile + 1];
      order.clear();
      for (int r = 0; r < rect.th; ++r) {
        for (int b = 0; b < rect.tw; ++b) {
          const int k = r * TILE + b;
          const int64_t p = int64_t(rect.ty0 + r) * W + rect.tx0 + b;
          tr[k] = tfinal[p];
          suffix[k] = T(0);
          if (last[p] >= 0) order.emplace_back(last[p], k);
        }
      }
      std::sort(order.begin(), order.end(), [](const auto& a, const auto& b) {
        return a.first > b.first || (a.first == b.first && a.second < b.second);
      });
      const int64_t jmax = order.empty() ? s - 1 : s + order[0].first;
      if (e > jmax + 1)  // pairs behind every pixel's last contribution get nothing
        std::fill(rows.begin() + (jmax + 1) * stride, rows.begin() + e * stride, T(0));
      std::fill(act_row, act_row + TILE, 0u);
      size_t next = 0;
      for (int64_t j = jmax; j >= s; --j) {
        const int32_t jl = int32_t(j - s);
        for (; next < order.size() && order[next].first >= jl; ++next) {
          const int k = order[next].second;
          act_row[k / TILE] |= uint32_t(1) << (k % TILE);
        }
        T* row = rows.data() + j * stride;
        std::fill(row, row + stride, T(0));
        const int64_t g = bins.gauss[j];
        if (!fp.clip(bins.box[g], rect.tx0, rect.tx1, rect.ty0, rect.ty1) || !fp.any(act_row))
          continue;
        const T su = sigma[2 * g], sv = sigma[2 * g + 1], o = opac[g];
        fp.offsets(rect.tx0, rect.ty0, uv[2 * g], uv[2 * g + 1], su, sv);
        const T* cg = chan + g * CP;
        T* gacc = row;
        GeoGrad<T> geo;
        T cd[TILE] = {};
        for (int r = fp.ra; r <= fp.rb; ++r) {
          const uint32_t live = fp.cols & act_row[r];
          if (!live || !(T(0.5) * fp.ay[r] <= T(POWER_MAX))) continue;
          T* trow = tr.data() + r * TILE;
          const uint32_t ok = row_backward<T>(fp, r, o, live, trow, om, w, ex, raw);
          const int64_t prow = int64_t(rect.ty0 + r) * W + rect.tx0;
          for (uint32_t bits = ok; bits; bits &= bits - 1) {
            const int b = lowest_bit(bits);
            const int64_t p = prow + b;
            cd[b] = g_sil[p] + dot_and_axpy(cg, gpad.data() + p * CP, gacc, w[b], CP);
          }
          geo.add_row(ok, fp.dx, fp.dy[r], trow, suffix.data() + r * TILE, cd, om, w, ex, raw);
        }
        geo.store(row + CP, su, sv);
      }
    }
  });
  if (failed) return 2;

  // sum every Gaussian's pair rows in its fixed tile order (deterministic for any schedule)
  constexpr int64_t CHUNK = 2048;
  const int64_t n_chunks = (M + CHUNK - 1) / CHUNK;
  parallel_region(clamp_threads(std::min<int64_t>(nt, n_chunks)), [&] {
    for (int64_t ch; (ch = chunks.take()) < n_chunks;) {
      for (int64_t g = ch * CHUNK; g < std::min(M, (ch + 1) * CHUNK); ++g) {
      T geo[NGEO] = {0, 0, 0, 0, 0};
      T* gc = g_chan + g * CP;
      for (int64_t c = 0; c < CP; ++c) gc[c] = 0;
      for (int64_t q = bins.first[g]; q < bins.first[g + 1]; ++q) {
        const T* r = rows.data() + bins.pair_of[q] * stride;
        for (int i = 0; i < NGEO; ++i) geo[i] += r[CP + i];
        for (int64_t c = 0; c < CP; ++c) gc[c] += r[c];
      }
      g_uv[2 * g] = geo[0];
      g_uv[2 * g + 1] = geo[1];
      g_sigma[2 * g] = geo[2];
      g_sigma[2 * g + 1] = geo[3];
      g_opac[g] = geo[4];
      }
    }
  });
  return 0;
}

// Unsorted per-Gaussian inputs (N of them, as projected) and their depth-sorted packed copy.
template <typename T>
struct Scene {
  int64_t N, F, C;  // C = 3 + F + 1 channels: rgb, features, depth
  const T *uv, *sigma, *depth, *opac, *rgb, *feat;
};

template <typename T>
struct Packed {
  std::vector<T> uv, sigma, opac, chan;  // [M, 2], [M, 2], [M], [M, C]
};

// Visible Gaussians in ascending depth, ties by index (= a stable argsort of depth).
template <typename T>
void sort_visible(const Scene<T>& sc, const uint8_t* visible, std::vector<int32_t>& order) {
  order.clear();
  for (int64_t i = 0; i < sc.N; ++i)
    if (visible[i]) order.push_back(int32_t(i));
  const T* d = sc.depth;
  std::sort(order.begin(), order.end(),
            [d](int32_t a, int32_t b) { return d[a] < d[b] || (d[a] == d[b] && a < b); });
}

template <typename T>
void pack(const Scene<T>& sc, const int32_t* order, int64_t M, Packed<T>& pk) {
  const int64_t CP = padded(sc.C), F = sc.F;
  pk.uv.resize(2 * M);
  pk.sigma.resize(2 * M);
  pk.opac.resize(M);
  pk.chan.assign(M * CP, T(0));
  for (int64_t m = 0; m < M; ++m) {
    const int64_t i = order[m];
    pk.uv[2 * m] = sc.uv[2 * i];
    pk.uv[2 * m + 1] = sc.uv[2 * i + 1];
    pk.sigma[2 * m] = sc.sigma[2 * i];
    pk.sigma[2 * m + 1] = sc.sigma[2 * i + 1];
    pk.opac[m] = sc.opac[i];
    T* c = pk.chan.data() + m * CP;
    c[0] = sc.rgb[3 * i];
    c[1] = sc.rgb[3 * i + 1];
    c[2] = sc.rgb[3 * i + 2];
    for (int64_t f = 0; f < F; ++f) c[3 + f] = sc.feat[i * F + f];
    c[3 + F] = sc.depth[i];
  }
}

template <typename T>
int render_forward(const Scene<T>& sc, const uint8_t* visible, int H, int W, T* out, T* out_sil,
                   T* out_tfinal, int32_t* out_last, int32_t* out_order, int64_t* out_m,
                   int64_t nthreads) {
  std::vector<int32_t> order;
  sort_visible(sc, visible, order);
  const int64_t M = int64_t(order.size());
  std::copy(order.begin(), order.end(), out_order);
  *out_m = M;
  Packed<T> pk;
  pack(sc, order.data(), M, pk);
  return forward_impl<T>(M, sc.C, H, W, pk.uv.data(), pk.sigma.data(), pk.opac.data(),
                         pk.chan.data(), out, out_sil, out_tfinal, out_last, nthreads);
}

template <typename T>
int render_backward(const Scene<T>& sc, const int32_t* order, int64_t M, int H, int W,
                    const T* tfinal, const int32_t* last, const T* g_out, const T* g_sil, T* g_uv,
                    T* g_sigma, T* g_depth, T* g_opac, T* g_rgb, T* g_feat, int64_t nthreads) {
  const int64_t N = sc.N, F = sc.F, CP = padded(sc.C);
  Packed<T> pk, gr;
  pack(sc, order, M, pk);
  gr.uv.resize(2 * M);
  gr.sigma.resize(2 * M);
  gr.opac.resize(M);
  gr.chan.resize(M * CP);
  const int rc = backward_impl<T>(M, sc.C, H, W, pk.uv.data(), pk.sigma.data(), pk.opac.data(),
                                  pk.chan.data(), tfinal, last, g_out, g_sil, gr.uv.data(),
                                  gr.sigma.data(), gr.opac.data(), gr.chan.data(), nthreads);
  if (rc != 0) return rc;
  std::fill(g_uv, g_uv + 2 * N, T(0));
  std::fill(g_sigma, g_sigma + 2 * N, T(0));
  std::fill(g_depth, g_depth + N, T(0));
  std::fill(g_opac, g_opac + N, T(0));
  std::fill(g_rgb, g_rgb + 3 * N, T(0));
  std::fill(g_feat, g_feat + F * N, T(0));
  for (int64_t m = 0; m < M; ++m) {  // order is a set of distinct indices: no write conflicts
    const int64_t i = order[m];
    g_uv[2 * i] = gr.uv[2 * m];
    g_uv[2 * i + 1] = gr.uv[2 * m + 1];
    g_sigma[2 * i] = gr.sigma[2 * m];
    g_sigma[2 * i + 1] = gr.sigma[2 * m + 1];
    g_opac[i] = gr.opac[m];
    const T* c = gr.chan.data() + m * CP;
    g_rgb[3 * i] = c[0];
    g_rgb[3 * i + 1] = c[1];
    g_rgb[3 * i + 2] = c[2];
    for (int64_t f = 0; f < F; ++f) g_feat[i * F + f] = c[3 + f];
    g_depth[i] = c[3 + F];
  }
  return 0;
}

template <typename F>
int guarded(F&& f) {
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
int sg_abi_version() { return 4; }

// 1 when compiled with OpenMP (else std::thread is used).
int sg_has_openmp() {
#ifdef _OPENMP
  return 1;
#else
  return 0;
#endif
}

// Inputs, all row-major and unsorted (N Gaussians as projected, F features):
//   uv [N, 2], sigma [N, 2] pixels, depth [N] metres, opacity [N], rgb [N, 3], feat [N, F],
//   visible [N] uint8. The image has C = 3 + F + 1 channels (rgb, features, depth).
// Forward writes out [H, W, C], sil [H, W], tfinal [H, W], last [H, W] (list position of each
// pixel's last contribution, -1 if none), order [N] (first *m entries: the visible Gaussians
// front to back) and *m. Backward takes order / m / tfinal / last back plus the output grads
// g_out [H, W, C], g_sil [H, W] and writes the input grads (zero for invisible Gaussians).
// Return codes: 0 ok, 1 unexpected error, 2 out of memory.
#define SG_DEFINE(SUFFIX, T)                                                                     \
  int sg_forward_##SUFFIX(int64_t N, int64_t F, int64_t H, int64_t W, const T* uv,              \
                          const T* sigma, const T* depth, const T* opac, const T* rgb,          \
                          const T* feat, const uint8_t* visible, T* out, T* out_sil,            \
                          T* out_tfinal, int32_t* out_last, int32_t* out_order, int64_t* out_m, \
                          int64_t nthreads) {                                                   \
    return guarded([&] {                                                                        \
      const Scene<T> sc{N, F, 3 + F + 1, uv, sigma, depth, opac, rgb, feat};                    \
      return render_forward<T>(sc, visible, int(H), int(W), out, out_sil, out_tfinal, out_last, \
                               out_order, out_m, nthreads);                                     \
    });                                                                                         \
  }                                                                                             \
  int sg_backward_##SUFFIX(int64_t N, int64_t F, int64_t H, int64_t W, const T* uv,             \
                           const T* sigma, const T* depth, const T* opac, const T* rgb,         \
                           const T* feat, const int32_t* order, int64_t m, const T* tfinal,     \
                           const int32_t* last, const T* g_out, const T* g_sil, T* g_uv,        \
                           T* g_sigma, T* g_depth, T* g_opac, T* g_rgb, T* g_feat,              \
                           int64_t nthreads) {                                                  \
    return guarded([&] {                                                                        \
      const Scene<T> sc{N, F, 3 + F + 1, uv, sigma, depth, opac, rgb, feat};                    \
      return render_backward<T>(sc, order, m, int(H), int(W), tfinal, last, g_out, g_sil, g_uv, \
                                g_sigma, g_depth, g_opac, g_rgb, g_feat, nthreads);             \
    });                                                                                         \
  }

SG_DEFINE(f32, float)
SG_DEFINE(f64, double)

}  // extern "C"
