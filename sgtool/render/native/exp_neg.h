// Cephes' expf for arguments <= 0, shared by the renderer (rasterize.cpp) and the losses
// (losses.cpp): x = n ln2 + r (ln2 split in two), exp(r) = 1 + r + r^2 P(r), about 1 ulp.
// Branch-free, so loops over it vectorise; the scalar and AVX2 versions do the same
// operations in the same order, lane by lane (rasterize.cpp's AVX-512 exp_neg16 too), so a
// kernel gives the same bits whichever path runs. Each caller clamps the argument from below
// at its own bound `lo` (>= -87, so 2^n stays a normal float).
#pragma once

#include <cstdint>
#include <cstring>
#if defined(__AVX2__)
#include <immintrin.h>
#endif

constexpr float EXP_LOG2E = 1.44269504088896341f, EXP_ROUND = 12582912.0f;  // 1.5 * 2^23
constexpr float EXP_LN2_HI = 0.693359375f, EXP_LN2_LO = -2.12194440e-4f;
constexpr float EXP_P[6] = {1.9875691500e-4f, 1.3981999507e-3f, 8.3334519073e-3f,
                            4.1665795894e-2f, 1.6666665459e-1f, 5.0000001201e-1f};

// exp(max(x, lo)) for x <= 0
inline float cephes_exp_neg(float x, float lo) {
  x = x < lo ? lo : x;
  const float n = (x * EXP_LOG2E + EXP_ROUND) - EXP_ROUND;  // round(x / ln 2)
  float r = x - n * EXP_LN2_HI;
  r = r - n * EXP_LN2_LO;
  const float z = r * r;
  float y = EXP_P[0];
  for (int k = 1; k < 6; ++k) y = y * r + EXP_P[k];
  y = y * z + r + 1.0f;
  const int32_t bits = (int32_t(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return y * scale;
}

#if defined(__AVX2__)
// cephes_exp_neg on 8 lanes
inline __m256 cephes_exp_neg8(__m256 x, float lo) {
  const __m256 round = _mm256_set1_ps(EXP_ROUND);
  x = _mm256_max_ps(x, _mm256_set1_ps(lo));
  const __m256 n = _mm256_sub_ps(
      _mm256_add_ps(_mm256_mul_ps(x, _mm256_set1_ps(EXP_LOG2E)), round), round);
  __m256 r = _mm256_sub_ps(x, _mm256_mul_ps(n, _mm256_set1_ps(EXP_LN2_HI)));
  r = _mm256_sub_ps(r, _mm256_mul_ps(n, _mm256_set1_ps(EXP_LN2_LO)));
  const __m256 z = _mm256_mul_ps(r, r);
  __m256 y = _mm256_set1_ps(EXP_P[0]);
  for (int k = 1; k < 6; ++k) y = _mm256_add_ps(_mm256_mul_ps(y, r), _mm256_set1_ps(EXP_P[k]));
  y = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(y, z), r), _mm256_set1_ps(1.0f));
  const __m256i bits =
      _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvttps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(y, _mm256_castsi256_ps(bits));
}
#endif
