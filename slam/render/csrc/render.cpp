// The compiled CPU twin of slam/render/reference.py: fused projection, 16×16 tiles with
// depth-ordered splat lists, splat-outer / pixel-inner raster with one 8×2 pixel block per 16-lane vector,
// and a hand-written backward that walks each tile back to front. Every reduction runs in a fixed
// order (per (splat, tile) partials, then per splat in tile order, then per fixed block of splats),
// with no atomics, so identical inputs give bit-identical outputs and gradients whatever the
// thread count. An AVX-512 or AVX2 path is chosen at compile time; a portable 16-float path builds anywhere.
// Unless GSLOG_FUSED is defined, all three evaluate the same IEEE operations in the same order (no FMA,
// true divisions, one exp and one ln of their own), so every -march gives the same bits (slam/repro.py).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <functional>
#include <memory>
#include <mutex>
#include <thread>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <numeric>
#include <vector>

#include <pthread.h>

#if defined(__AVX512F__) || (defined(__AVX2__) && defined(__FMA__))
#include <immintrin.h>
#endif
#if defined(__SSE__)
#include <xmmintrin.h>
#endif

namespace {

constexpr int TS = 16;        // tile side
constexpr int REC = 20;       // floats per projected splat
constexpr int GREC = 20;      // floats per (splat, tile) gradient partial
constexpr int BLOCK = 256;    // splats per fixed reduction block

// ---------------------------------------------------------------- 16-lane float vectors
#if defined(__AVX512F__)
constexpr const char* kSimd = "avx512";
struct VF { __m512 v; };
struct VI { __m512i v; };
using MK = __mmask16;
static inline VF vset(float a) { return {_mm512_set1_ps(a)}; }
static inline VF vload(const float* p) { return {_mm512_load_ps(p)}; }
static inline VF vloadu(const float* p) { return {_mm512_loadu_ps(p)}; }
static inline void vstoreu(float* p, VF a) { _mm512_storeu_ps(p, a.v); }
static inline void vstore_m(float* p, MK m, VF a) { _mm512_mask_store_ps(p, m, a.v); }
static inline VF operator+(VF a, VF b) { return {_mm512_add_ps(a.v, b.v)}; }
static inline VF operator-(VF a, VF b) { return {_mm512_sub_ps(a.v, b.v)}; }
static inline VF operator*(VF a, VF b) { return {_mm512_mul_ps(a.v, b.v)}; }
#if defined(GSLOG_FUSED)
static inline VF fma(VF a, VF b, VF c) { return {_mm512_fmadd_ps(a.v, b.v, c.v)}; }
static inline VF rcp(VF a) {
  __m512 r = _mm512_rcp14_ps(a.v);
  return {_mm512_mul_ps(r, _mm512_fnmadd_ps(a.v, r, _mm512_set1_ps(2.0f)))};
}
#else
static inline VF fma(VF a, VF b, VF c) { return {_mm512_add_ps(_mm512_mul_ps(a.v, b.v), c.v)}; }
static inline VF rcp(VF a) { return {_mm512_div_ps(_mm512_set1_ps(1.0f), a.v)}; }
#endif
// 2^n for integral n in [-126, 127], through the exponent bits
static inline VF pow2i(VF n) {
  return {_mm512_castsi512_ps(_mm512_slli_epi32(_mm512_add_epi32(_mm512_cvtps_epi32(n.v), _mm512_set1_epi32(127)), 23))};
}
static inline VF vmin(VF a, VF b) { return {_mm512_min_ps(a.v, b.v)}; }
static inline MK lt(VF a, VF b) { return _mm512_cmp_ps_mask(a.v, b.v, _CMP_LT_OQ); }
static inline MK le(VF a, VF b) { return _mm512_cmp_ps_mask(a.v, b.v, _CMP_LE_OQ); }
static inline MK ge(VF a, VF b) { return _mm512_cmp_ps_mask(a.v, b.v, _CMP_GE_OQ); }
static inline MK ne(VF a, VF b) { return _mm512_cmp_ps_mask(a.v, b.v, _CMP_NEQ_OQ); }
static inline VF zm(MK m, VF a) { return {_mm512_maskz_mov_ps(m, a.v)}; }
static inline VF sel(MK m, VF a, VF b) { return {_mm512_mask_blend_ps(m, b.v, a.v)}; }
static inline float hsum(VF a) { return _mm512_reduce_add_ps(a.v); }
static inline VF lane_x() { return {_mm512_setr_ps(0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3, 4, 5, 6, 7)}; }
static inline VF lane_y() { return {_mm512_setr_ps(0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1)}; }
static inline VI viload(const int32_t* p) { return {_mm512_load_si512(p)}; }
static inline MK ile(int32_t a, VI b) { return _mm512_cmple_epi32_mask(_mm512_set1_epi32(a), b.v); }
static inline void istore_m(int32_t* p, MK m, int32_t a) { _mm512_mask_store_epi32(p, m, _mm512_set1_epi32(a)); }
static inline int popc(MK m) { return __builtin_popcount(static_cast<unsigned>(m)); }
static inline MK block_mask(int xs, int xe, int ys, int ye) {
  const unsigned m8 = ((1u << (xe + 1)) - 1u) & ~((1u << xs) - 1u);
  return MK((ys == 0 ? m8 : 0u) | (ye == 1 ? m8 << 8 : 0u));
}
#elif defined(__AVX2__) && defined(__FMA__)
constexpr const char* kSimd = "avx2";
struct VF { __m256 lo, hi; };
struct VI { __m256i lo, hi; };
struct MK {  // lane masks as all-ones / all-zeros floats
  __m256 lo, hi;
  MK operator&(MK o) const { return {_mm256_and_ps(lo, o.lo), _mm256_and_ps(hi, o.hi)}; }
  MK& operator&=(MK o) { lo = _mm256_and_ps(lo, o.lo); hi = _mm256_and_ps(hi, o.hi); return *this; }
  MK operator~() const {
    const __m256 ones = _mm256_castsi256_ps(_mm256_set1_epi32(-1));
    return {_mm256_xor_ps(lo, ones), _mm256_xor_ps(hi, ones)};
  }
  bool operator!() const { return _mm256_testz_ps(lo, lo) && _mm256_testz_ps(hi, hi); }
  explicit operator bool() const { return !(!*this); }
};
#define GSLOG_2(expr_lo, expr_hi) VF{expr_lo, expr_hi}
static inline VF vset(float a) { const __m256 v = _mm256_set1_ps(a); return {v, v}; }
static inline VF vload(const float* p) { return {_mm256_load_ps(p), _mm256_load_ps(p + 8)}; }
static inline VF vloadu(const float* p) { return {_mm256_loadu_ps(p), _mm256_loadu_ps(p + 8)}; }
static inline void vstoreu(float* p, VF a) { _mm256_storeu_ps(p, a.lo); _mm256_storeu_ps(p + 8, a.hi); }
static inline void vstore_m(float* p, MK m, VF a) {
  _mm256_store_ps(p, _mm256_blendv_ps(_mm256_load_ps(p), a.lo, m.lo));
  _mm256_store_ps(p + 8, _mm256_blendv_ps(_mm256_load_ps(p + 8), a.hi, m.hi));
}
static inline VF operator+(VF a, VF b) { return GSLOG_2(_mm256_add_ps(a.lo, b.lo), _mm256_add_ps(a.hi, b.hi)); }
static inline VF operator-(VF a, VF b) { return GSLOG_2(_mm256_sub_ps(a.lo, b.lo), _mm256_sub_ps(a.hi, b.hi)); }
static inline VF operator*(VF a, VF b) { return GSLOG_2(_mm256_mul_ps(a.lo, b.lo), _mm256_mul_ps(a.hi, b.hi)); }
#if defined(GSLOG_FUSED)
static inline VF fma(VF a, VF b, VF c) { return GSLOG_2(_mm256_fmadd_ps(a.lo, b.lo, c.lo), _mm256_fmadd_ps(a.hi, b.hi, c.hi)); }
static inline __m256 rcp8(__m256 a) {
  const __m256 r = _mm256_rcp_ps(a);
  return _mm256_mul_ps(r, _mm256_fnmadd_ps(a, r, _mm256_set1_ps(2.0f)));
}
static inline VF rcp(VF a) { return {rcp8(a.lo), rcp8(a.hi)}; }
#else
static inline VF fma(VF a, VF b, VF c) { return a * b + c; }
static inline VF rcp(VF a) { const __m256 one = _mm256_set1_ps(1.0f); return GSLOG_2(_mm256_div_ps(one, a.lo), _mm256_div_ps(one, a.hi)); }
#endif
static inline __m256 pow2i8(__m256 n) {
  return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23));
}
static inline VF pow2i(VF n) { return {pow2i8(n.lo), pow2i8(n.hi)}; }
static inline VF vmin(VF a, VF b) { return GSLOG_2(_mm256_min_ps(a.lo, b.lo), _mm256_min_ps(a.hi, b.hi)); }
static inline MK lt(VF a, VF b) { return {_mm256_cmp_ps(a.lo, b.lo, _CMP_LT_OQ), _mm256_cmp_ps(a.hi, b.hi, _CMP_LT_OQ)}; }
static inline MK le(VF a, VF b) { return {_mm256_cmp_ps(a.lo, b.lo, _CMP_LE_OQ), _mm256_cmp_ps(a.hi, b.hi, _CMP_LE_OQ)}; }
static inline MK ge(VF a, VF b) { return {_mm256_cmp_ps(a.lo, b.lo, _CMP_GE_OQ), _mm256_cmp_ps(a.hi, b.hi, _CMP_GE_OQ)}; }
static inline MK ne(VF a, VF b) { return {_mm256_cmp_ps(a.lo, b.lo, _CMP_NEQ_OQ), _mm256_cmp_ps(a.hi, b.hi, _CMP_NEQ_OQ)}; }
static inline VF zm(MK m, VF a) { return GSLOG_2(_mm256_and_ps(m.lo, a.lo), _mm256_and_ps(m.hi, a.hi)); }
static inline VF sel(MK m, VF a, VF b) { return GSLOG_2(_mm256_blendv_ps(b.lo, a.lo, m.lo), _mm256_blendv_ps(b.hi, a.hi, m.hi)); }
static inline float hsum(VF a) {
  __m256 s = _mm256_add_ps(a.lo, a.hi);
  __m128 h = _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps(s, 1));
  h = _mm_add_ps(h, _mm_movehl_ps(h, h));
  h = _mm_add_ss(h, _mm_shuffle_ps(h, h, 1));
  return _mm_cvtss_f32(h);
}
static inline VF lane_x() { const __m256 x = _mm256_setr_ps(0, 1, 2, 3, 4, 5, 6, 7); return {x, x}; }
static inline VF lane_y() { return {_mm256_setzero_ps(), _mm256_set1_ps(1.0f)}; }
static inline VI viload(const int32_t* p) {
  return {_mm256_load_si256(reinterpret_cast<const __m256i*>(p)), _mm256_load_si256(reinterpret_cast<const __m256i*>(p + 8))};
}
static inline MK ile(int32_t a, VI b) {  // a <= b  ⇔  !(a > b)
  const __m256i va = _mm256_set1_epi32(a);
  return ~MK{_mm256_castsi256_ps(_mm256_cmpgt_epi32(va, b.lo)), _mm256_castsi256_ps(_mm256_cmpgt_epi32(va, b.hi))};
}
static inline void istore_m(int32_t* p, MK m, int32_t a) {
  const __m256 va = _mm256_castsi256_ps(_mm256_set1_epi32(a));
  float* f = reinterpret_cast<float*>(p);
  _mm256_store_ps(f, _mm256_blendv_ps(_mm256_load_ps(f), va, m.lo));
  _mm256_store_ps(f + 8, _mm256_blendv_ps(_mm256_load_ps(f + 8), va, m.hi));
}
static inline int popc(MK m) { return __builtin_popcount(unsigned(_mm256_movemask_ps(m.lo) | (_mm256_movemask_ps(m.hi) << 8))); }
static inline MK block_mask(int xs, int xe, int ys, int ye) {
  const VF x = lane_x(), y = lane_y();
  return lt(vset(xs - 0.5f), x) & lt(x, vset(xe + 0.5f)) & lt(vset(ys - 0.5f), y) & lt(y, vset(ye + 0.5f));
}
#undef GSLOG_2
#else
constexpr const char* kSimd = "portable";
struct VF { float v[16]; };
struct VI { int32_t v[16]; };
using MK = uint32_t;
#define GSLOG_LANES for (int l = 0; l < 16; ++l)
static inline VF vset(float a) { VF r; GSLOG_LANES r.v[l] = a; return r; }
static inline VF vload(const float* p) { VF r; GSLOG_LANES r.v[l] = p[l]; return r; }
static inline VF vloadu(const float* p) { return vload(p); }
static inline void vstoreu(float* p, VF a) { GSLOG_LANES p[l] = a.v[l]; }
// masked stores without branches (a mispredicted branch per lane costs more than the store)
static inline void vstore_m(float* p, MK m, VF a) { GSLOG_LANES { const float o = p[l]; p[l] = (m >> l & 1u) ? a.v[l] : o; } }
static inline VF operator+(VF a, VF b) { VF r; GSLOG_LANES r.v[l] = a.v[l] + b.v[l]; return r; }
static inline VF operator-(VF a, VF b) { VF r; GSLOG_LANES r.v[l] = a.v[l] - b.v[l]; return r; }
static inline VF operator*(VF a, VF b) { VF r; GSLOG_LANES r.v[l] = a.v[l] * b.v[l]; return r; }
// a·b + c with two roundings: std::fma is a slow library call where the CPU has no FMA
static inline VF fma(VF a, VF b, VF c) { VF r; GSLOG_LANES r.v[l] = a.v[l] * b.v[l] + c.v[l]; return r; }
static inline VF vmin(VF a, VF b) { VF r; GSLOG_LANES r.v[l] = a.v[l] < b.v[l] ? a.v[l] : b.v[l]; return r; }
static inline MK lt(VF a, VF b) { MK m = 0; GSLOG_LANES m |= MK(a.v[l] < b.v[l]) << l; return m; }
static inline MK le(VF a, VF b) { MK m = 0; GSLOG_LANES m |= MK(a.v[l] <= b.v[l]) << l; return m; }
static inline MK ge(VF a, VF b) { MK m = 0; GSLOG_LANES m |= MK(a.v[l] >= b.v[l]) << l; return m; }
static inline MK ne(VF a, VF b) { MK m = 0; GSLOG_LANES m |= MK(a.v[l] < b.v[l] || a.v[l] > b.v[l]) << l; return m; }
static inline VF zm(MK m, VF a) { VF r; GSLOG_LANES r.v[l] = (m >> l & 1u) ? a.v[l] : 0.0f; return r; }
static inline VF sel(MK m, VF a, VF b) { VF r; GSLOG_LANES r.v[l] = (m >> l & 1u) ? a.v[l] : b.v[l]; return r; }
static inline float hsum(VF a) {  // pairwise, a fixed order
  float t[16];
  GSLOG_LANES t[l] = a.v[l];
  for (int w = 8; w > 0; w >>= 1)
    for (int l = 0; l < w; ++l) t[l] += t[l + w];
  return t[0];
}
static inline VF rcp(VF a) { VF r; GSLOG_LANES r.v[l] = 1.0f / a.v[l]; return r; }
static inline VF pow2i(VF n) {
  VF r;
  GSLOG_LANES {
    const int32_t bits = (int32_t(n.v[l]) + 127) << 23;
    std::memcpy(&r.v[l], &bits, sizeof(float));
  }
  return r;
}
static inline VF lane_x() { VF r; GSLOG_LANES r.v[l] = float(l & 7); return r; }
static inline VF lane_y() { VF r; GSLOG_LANES r.v[l] = float(l >> 3); return r; }
static inline VI viload(const int32_t* p) { VI r; GSLOG_LANES r.v[l] = p[l]; return r; }
static inline MK ile(int32_t a, VI b) { MK m = 0; GSLOG_LANES m |= MK(a <= b.v[l]) << l; return m; }
static inline void istore_m(int32_t* p, MK m, int32_t a) { GSLOG_LANES { const int32_t o = p[l]; p[l] = (m >> l & 1u) ? a : o; } }
static inline int popc(MK m) { return __builtin_popcount(m); }
static inline MK block_mask(int xs, int xe, int ys, int ye) {
  const MK m8 = ((1u << (xe + 1)) - 1u) & ~((1u << xs) - 1u);
  return (ys == 0 ? m8 : 0u) | (ye == 1 ? m8 << 8 : 0u);
}
#undef GSLOG_LANES
#endif

// exp for x <= 0 (Cephes expf polynomial), written once over the vector helpers so that every path
// evaluates the same operations: round to nearest even by adding and subtracting 1.5·2^23, 2^n
// through the exponent bits (exact), the polynomial through fma() (unfused unless GSLOG_FUSED).
static inline VF vexp(VF x) {
  const VF a = sel(lt(x, vset(-87.0f)), vset(-87.0f), x);
  const VF big = vset(12582912.0f);
  const VF n = (a * vset(1.44269504088896341f) + big) - big;
  VF r = fma(n, vset(-0.693359375f), a);
  r = fma(n, vset(2.12194440e-4f), r);
  VF p = vset(1.9875691500e-4f);
  p = fma(p, r, vset(1.3981999507e-3f));
  p = fma(p, r, vset(8.3334519073e-3f));
  p = fma(p, r, vset(4.1665795894e-2f));
  p = fma(p, r, vset(1.6666665459e-1f));
  p = fma(p, r, vset(5.0000001201e-1f));
  p = fma(p, r * r, r + vset(1.0f));
  return p * pow2i(n);
}

// ln x for finite x > 0 from +, ·, / and the exact frexp only, so it is the same on every CPU
// (libm's log has per-ISA variants chosen at run time): ln x = e·ln 2 + 2·atanh((m−1)/(m+1)).
static inline double ln_fixed(double x) {
  int e;
  double m = std::frexp(x, &e);  // x = m·2^e, m in [0.5, 1)
  if (m < 0.70710678118654752) { m *= 2.0; --e; }
  const double s = (m - 1.0) / (m + 1.0), s2 = s * s;
  double t = 1.0 / 23.0;
  for (int k = 21; k >= 1; k -= 2) t = t * s2 + 1.0 / k;
  return e * 0.69314718055994530942 + 2.0 * s * t;
}

// ---------------------------------------------------------------- small 3-vector helpers (double)
struct V3 { double x, y, z; };
static inline V3 operator+(V3 a, V3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
static inline V3 operator*(double s, V3 a) { return {s * a.x, s * a.y, s * a.z}; }
static inline double dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
static inline V3 cross(V3 a, V3 b) { return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x}; }

struct Params {
  double fx, fy, cx, cy;
  int W, H;
  double near, amax, amin, tmin, filt;
  double Rcw[9], tcw[3];
};

// Camera-space geometry of one splat, in double: what the forward projects and the backward re-derives.
struct Geo {
  double qn[4], qnorm;  // unit quaternion wxyz and |q|
  double R[9];          // splat rotation (world), row-major
  double Rc[9];         // R_cw · R
  V3 mu_c;
  V3 r0, r1, r2;        // rows of T = K·[s_u t_uc, s_v t_vc, μ_c]
};

// The pose-independent part: the unit quaternion, its norm and the splat's world rotation.
static inline void rotation(const float* quat, Geo& g) {
  double w = quat[0], x = quat[1], y = quat[2], z = quat[3];
  g.qnorm = std::sqrt(w * w + x * x + y * y + z * z);
  double inv = g.qnorm > 0 ? 1.0 / g.qnorm : 0.0;
  w *= inv; x *= inv; y *= inv; z *= inv;
  g.qn[0] = w; g.qn[1] = x; g.qn[2] = y; g.qn[3] = z;
  double* R = g.R;
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z); R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z); R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y); R[7] = 2 * (y * z + w * x); R[8] = 1 - 2 * (x * x + y * y);
}

// Per splat, what rendering at any pose starts from (``prepare``): qn(4), |q|, R(9), then
// ln(o / amin) of the support box. A tracker renders the same splats at many poses.
constexpr int PREP = 16;  // ... and the amin it was prepared for

// The camera-space part, given rotation()'s (or the prepared) qn, |q| and R in g.
static inline void placement(const Params& P, const float* mean, const float* scale, Geo& g) {
  const double* R = g.R;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      g.Rc[3 * i + j] = P.Rcw[3 * i] * R[j] + P.Rcw[3 * i + 1] * R[3 + j] + P.Rcw[3 * i + 2] * R[6 + j];
  const double* A = P.Rcw;
  g.mu_c = {A[0] * mean[0] + A[1] * mean[1] + A[2] * mean[2] + P.tcw[0],
            A[3] * mean[0] + A[4] * mean[1] + A[5] * mean[2] + P.tcw[1],
            A[6] * mean[0] + A[7] * mean[1] + A[8] * mean[2] + P.tcw[2]};
  const double su = scale[0], sv = scale[1];
  V3 tu = {su * g.Rc[0], su * g.Rc[3], su * g.Rc[6]};
  V3 tv = {sv * g.Rc[1], sv * g.Rc[4], sv * g.Rc[7]};
  const V3& m = g.mu_c;
  g.r0 = {P.fx * tu.x + P.cx * tu.z, P.fx * tv.x + P.cx * tv.z, P.fx * m.x + P.cx * m.z};
  g.r1 = {P.fy * tu.y + P.cy * tu.z, P.fy * tv.y + P.cy * tv.z, P.fy * m.y + P.cy * m.z};
  g.r2 = {tu.z, tv.z, m.z};
}

// The camera depth of a splat's centre, computed as placement() computes mu_c.z (the same bits): a splat
// whose centre is not beyond the near plane is culled (support_box_ln's first test), so projection asks
// this before deriving the rest (behind a camera inside a room lies about half the map).
static inline double centre_depth(const Params& P, const float* mean) {
  const double* A = P.Rcw;
  return A[6] * mean[0] + A[7] * mean[1] + A[8] * mean[2] + P.tcw[2];
}

static inline void geometry(const Params& P, const float* mean, const float* quat, const float* scale, Geo& g) {
  rotation(quat, g);
  placement(P, mean, scale, g);
}

// geometry() from a prepared row (PREP doubles) when there is one: the same values, fewer operations.
static inline void geometry(const Params& P, const float* mean, const float* quat, const float* scale,
                            const double* prep, Geo& g) {
  if (prep == nullptr) return geometry(P, mean, quat, scale, g);
  std::memcpy(g.qn, prep, sizeof(double) * 4);
  g.qnorm = prep[4];
  std::memcpy(g.R, prep + 5, sizeof(double) * 9);
  placement(P, mean, scale, g);
}

// Frustum culling and the pixel box of the α ≥ amin support; mirrors reference.support_box (amin = 1/255,
// whose reciprocal is 255 exactly; a coarse tracking level may ask for a larger amin, a smaller box).
// Its ln(o / amin) comes from log_support (or a prepared row).
static inline double log_support(const Params& P, double o) { return ln_fixed((1.0 / P.amin) * o); }

static inline bool support_box_ln(const Params& P, const Geo& g, double lnv, int32_t* box) {
  const double Tw2 = g.r2.z;
  if (!(Tw2 > P.near) || !(lnv > 0)) return false;
  const double r3 = 2.0 * lnv;
  const V3 Tu = {g.r0.x, g.r1.x, g.r2.x}, Tv = {g.r0.y, g.r1.y, g.r2.y}, Tw = {g.r0.z, g.r1.z, g.r2.z};
  auto dual = [&](int i, int j) {
    const double* u = &Tu.x; const double* v = &Tv.x; const double* t = &Tw.x;
    return r3 * (u[i] * u[j] + v[i] * v[j]) - t[i] * t[j];
  };
  const double d22 = dual(2, 2);
  if (!(d22 < 0)) return false;
  const double r2 = std::sqrt(lnv);
  const int size[2] = {P.W, P.H};
  for (int axis = 0; axis < 2; ++axis) {
    const double c = dual(axis, 2) / d22;
    const double half = std::sqrt(std::max(c * c - dual(axis, axis) / d22, 0.0));
    const double centre = (&Tw.x)[axis] / Tw2;
    const double pad = 0.01 + 1e-3 * std::max(half, r2);
    double lo = std::min(c - half, centre - r2) - pad, hi = std::max(c + half, centre + r2) + pad;
    const double s = size[axis];
    lo = std::isnan(lo) ? s : std::min(std::max(lo, -1.0), s);
    hi = std::isnan(hi) ? -1.0 : std::min(std::max(hi, -1.0), s);
    box[2 * axis] = std::max(0, int(std::ceil(lo)));
    box[2 * axis + 1] = std::min(size[axis] - 1, int(std::floor(hi)));
    if (box[2 * axis] > box[2 * axis + 1]) return false;
  }
  return true;
}

static inline bool support_box(const Params& P, const Geo& g, double o, int32_t* box) {
  return support_box_ln(P, g, log_support(P, o), box);
}

static Params make_params(const at::Tensor& viewmat, double fx, double fy, double cx, double cy, int64_t W,
                          int64_t H, double near, double amax, double amin, double tmin, double filt) {
  Params P{fx, fy, cx, cy, int(W), int(H), near, amax, amin, tmin, filt, {}, {}};
  auto vm = viewmat.to(at::kDouble).contiguous();
  const double* m = vm.data_ptr<double>();
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) P.Rcw[3 * i + j] = m[4 * i + j];
    P.tcw[i] = m[4 * i + 3];
  }
  return P;
}

// A small pool of sleeping workers. The caller runs tasks too and returns as soon as every task is
// done, without waiting for workers to check in: on a machine shared with other busy processes a
// descheduled worker then costs nothing, where a fork-join barrier (OpenMP) would wait for it.
// Tasks are claimed dynamically; each writes its own outputs, so results never depend on who ran what.
// Denormals (the Gaussian's far tail, masked-out lanes) cost microcode assists of ~100 cycles per
// instruction; the kernel's tasks run with flush-to-zero / denormals-are-zero, restored afterwards.
struct FlushDenormals {
#if defined(__SSE__)
  unsigned saved = _mm_getcsr();
  FlushDenormals() { _mm_setcsr(saved | 0x8040u); }  // FTZ | DAZ
  ~FlushDenormals() { _mm_setcsr(saved); }
#endif
};

class Pool {
 public:
  void run(int64_t ntasks, int nthreads, const std::function<void(int64_t)>& task) {
    if (ntasks <= 0) return;
    const int helpers = int(std::min<int64_t>(std::max(nthreads, 1) - 1, ntasks - 1));
    if (helpers <= 0) {
      FlushDenormals ftz;
      for (int64_t i = 0; i < ntasks; ++i) task(i);
      return;
    }
    auto job = std::make_shared<Job>();
    job->task = &task;
    job->total = ntasks;
    {
      std::lock_guard<std::mutex> lock(mu_);
      for (; started_ < helpers; ++started_) std::thread([this] { work(); }).detach();
      job_ = job;
      job_helpers_ = helpers;
      ++generation_;
    }
    wake_.notify_all();
    execute(*job);
    std::unique_lock<std::mutex> lock(job->mu);
    job->finished.wait(lock, [&] { return job->done.load() == job->total; });
  }

 private:
  struct Job {
    const std::function<void(int64_t)>* task = nullptr;
    int64_t total = 0;
    std::atomic<int64_t> next{0}, done{0};
    std::mutex mu;
    std::condition_variable finished;
  };

  static void execute(Job& job) {
    FlushDenormals ftz;
    for (int64_t i = job.next.fetch_add(1); i < job.total; i = job.next.fetch_add(1)) {
      (*job.task)(i);
      if (job.done.fetch_add(1) + 1 == job.total) {
        std::lock_guard<std::mutex> lock(job.mu);
        job.finished.notify_all();
      }
    }
  }

  void work() {
    int64_t seen = 0;
    int id;
    {
      std::lock_guard<std::mutex> lock(mu_);
      id = ids_++;
    }
    for (;;) {
      std::shared_ptr<Job> job;
      {
        std::unique_lock<std::mutex> lock(mu_);
        wake_.wait(lock, [&] { return generation_ != seen; });
        seen = generation_;
        if (id < job_helpers_) job = job_;
      }
      if (job) execute(*job);  // tasks of a job already finished are all claimed: no-op
    }
  }

  std::mutex mu_;
  std::condition_variable wake_;
  std::shared_ptr<Job> job_;
  int started_ = 0, job_helpers_ = 0, ids_ = 0;  // workers are detached threads, never joined
  int64_t generation_ = 0;
};

// After fork() the child has none of the parent's workers (and maybe a held mutex): start afresh.
Pool* g_pool = nullptr;
static Pool& pool() {
  static bool registered = (pthread_atfork(nullptr, nullptr, [] { g_pool = nullptr; }), true);
  (void)registered;
  if (g_pool == nullptr) g_pool = new Pool();  // never destroyed: detached workers may still sleep on it
  return *g_pool;
}

// The kernel's own thread count (set_threads), independent of torch's intra-op threads, which the
// reproducible profile keeps at 1; 0 means torch's.
int g_threads = 0;
static int kernel_threads() { return g_threads > 0 ? g_threads : at::get_num_threads(); }
void set_threads(int64_t n) { g_threads = int(n); }

// Work over [0, n) in fixed blocks of BLOCK; the blocks, not the threads, fix the order of reductions.
// Below PARALLEL_MIN items the work (< ~1 ms) runs on the caller alone: a helper preempted by another
// process in the middle of a block would make the caller wait for it far longer than that.
constexpr int64_t PARALLEL_MIN = 16384;
template <class F>
static void for_blocks(int64_t n, F&& f) {
  const int64_t nb = (n + BLOCK - 1) / BLOCK;
  const std::function<void(int64_t)> task = [&](int64_t b) { f(b, b * BLOCK, std::min(n, (b + 1) * BLOCK)); };
  pool().run(nb, n < PARALLEL_MIN ? 1 : kernel_threads(), task);
}

// Run f(tile) over tiles, biggest lists first.
template <class F>
static void for_tiles(const std::vector<int32_t>& order, F&& f) {
  const std::function<void(int64_t)> task = [&](int64_t i) { f(order[i]); };
  pool().run(int64_t(order.size()), kernel_threads(), task);
}

// Wall time of the phases of the last forward and backward call, for benchmarks/render.py.
double g_phase_ms[5] = {0, 0, 0, 0, 0};  // projection, binning, raster forward, raster backward, splat backward
using Clock = std::chrono::steady_clock;
static inline double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

// A buffer left uninitialised (std::vector would zero it: ~0.3 ms a call for the backward's partials).
template <class T>
static std::unique_ptr<T[]> uninit(size_t n) { return std::unique_ptr<T[]>(new T[n]); }

// A tile is 16 blocks of 8×2 pixels, one 16-lane vector each: lane l of block (h, k) is the pixel
// (8h + l % 8, 2k + l / 8). Small splats fill 8×2 blocks better than 16-pixel rows.
static inline int tile_slot(int i, int j) { return ((i >> 3) * 8 + (j >> 1)) * 16 + (j & 1) * 8 + (i & 7); }
// The first block row k >= y0 / 2 of block column h that a sparse render (0 or 1: one colour of the
// checkerboard (h + k) % 2 == sparse) draws; its rows then step by 2 (by 1 when sparse is -1).
static inline int first_block_row(int h, int y0, int64_t sparse) {
  const int k = y0 >> 1;
  return k + int(sparse >= 0 && ((h + k + sparse) & 1));
}

struct alignas(64) TileState {
  float T[256], a0[256], a1[256], a2[256], a3[256], a4[256], a5[256], a6[256], a7[256], tfin[256];
  int32_t last[256];
};

// The splats a tracker may see while the pose moves a little: those whose α-support box meets the image
// grown by `margin` pixels on every side, centre in front of near/2, for the α ≥ amin support. Returns {indices (int64, ascending),
// the smallest camera depth among them (double; inf when none)}. Rendering that subset gives the same bits
// as rendering all splats wherever it holds every splat forward() finds visible: forward() keeps the
// visible splats in index order, so their depth order, tile entries and reduction blocks are unchanged.
std::vector<at::Tensor> cull(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor opacities,
                             at::Tensor viewmat, double fx, double fy, double cx, double cy, int64_t W, int64_t H,
                             double near, double amin, double margin) {
  const double m = std::max(0.0, margin);
  const int64_t pad = int64_t(std::ceil(m));
  const Params P = make_params(viewmat, fx, fy, cx + pad, cy + pad, W + 2 * pad, H + 2 * pad, 0.5 * near, 0, amin, 0, 0);
  means = means.contiguous(); quats = quats.contiguous(); scales = scales.contiguous(); opacities = opacities.contiguous();
  const int64_t N = means.size(0);
  const float* mp = means.data_ptr<float>(); const float* qp = quats.data_ptr<float>();
  const float* sp = scales.data_ptr<float>(); const float* op = opacities.data_ptr<float>();
  std::vector<int64_t> keep;
  keep.reserve(size_t(N));
  double zmin = INFINITY;
  for (int64_t k = 0; k < N; ++k) {
    if (!(centre_depth(P, mp + 3 * k) > P.near)) continue;
    Geo g;
    geometry(P, mp + 3 * k, qp + 4 * k, sp + 2 * k, g);
    int32_t box[4];
    if (!support_box(P, g, op[k], box)) continue;
    keep.push_back(k);
    zmin = std::min(zmin, g.r2.z);
  }
  at::Tensor idx = at::empty({int64_t(keep.size())}, means.options().dtype(at::kLong));
  std::copy(keep.begin(), keep.end(), idx.data_ptr<int64_t>());
  at::Tensor z = at::empty({}, means.options().dtype(at::kDouble));
  z.data_ptr<double>()[0] = zmin;
  return {idx, z};
}

// The visible splats (records rp, V of them) in depth order, ties in index order: what a stable sort of
// 0..V-1 by centre depth gives. The depths are positive (each passed the near plane), so their float
// bits order as unsigned integers, and a stable LSD radix sort on those bits (four passes of 8 bits)
// gives that order in linear time (a comparison sort over the 80-byte records cost most of the binning).
static std::vector<int32_t> depth_order(const float* rp, int64_t V) {
  std::vector<uint32_t> key(V), key2(V);
  std::vector<int32_t> order(V), order2(V);
  for (int64_t v = 0; v < V; ++v) {
    const float z = rp[REC * v + 12];
    if (!(z > 0.0f) || !std::isfinite(z)) {  // not a visible splat's depth: the plain stable sort
      std::iota(order.begin(), order.end(), 0);
      std::stable_sort(order.begin(), order.end(), [&](int32_t a, int32_t b) { return rp[REC * a + 12] < rp[REC * b + 12]; });
      return order;
    }
    std::memcpy(&key[v], &z, sizeof z);
    order[v] = int32_t(v);
  }
  for (int shift = 0; shift < 32; shift += 8) {
    size_t count[257] = {0};
    for (int64_t v = 0; v < V; ++v) ++count[((key[v] >> shift) & 0xFFu) + 1];
    for (int b = 0; b < 256; ++b) count[b + 1] += count[b];
    for (int64_t v = 0; v < V; ++v) {
      const size_t at = count[(key[v] >> shift) & 0xFFu]++;
      key2[at] = key[v];
      order2[at] = order[v];
    }
    key.swap(key2);
    order.swap(order2);
  }
  return order;
}

// The PREP doubles per splat that forward() and backward() otherwise derive at every call (rotation()
// and log_support() for amin): a tracker passes them back for each of a frame's renders.
at::Tensor prepare(at::Tensor quats, at::Tensor opacities, double amin) {
  quats = quats.contiguous(); opacities = opacities.contiguous();
  const int64_t N = quats.size(0);
  const float* qp = quats.data_ptr<float>(); const float* op = opacities.data_ptr<float>();
  at::Tensor out = at::empty({N, PREP}, quats.options().dtype(at::kDouble));
  double* o = out.data_ptr<double>();
  Params P{};
  P.amin = amin;
  for (int64_t k = 0; k < N; ++k) {
    Geo g;
    rotation(qp + 4 * k, g);
    double* r = o + PREP * k;
    std::memcpy(r, g.qn, sizeof(double) * 4);
    r[4] = g.qnorm;
    std::memcpy(r + 5, g.R, sizeof(double) * 9);
    r[14] = log_support(P, op[k]);
    r[15] = amin;
  }
  return out;
}

static const double* prepared_rows(const at::Tensor& prepared, int64_t N, double amin) {
  if (prepared.numel() == 0) return nullptr;
  TORCH_CHECK(prepared.dim() == 2 && prepared.size(0) == N && prepared.size(1) == PREP &&
              prepared.scalar_type() == at::kDouble && prepared.is_contiguous(), "prepared: (N, 16) float64 from prepare()");
  const double* p = prepared.data_ptr<double>();
  TORCH_CHECK(N == 0 || p[15] == amin, "prepared for another amin");
  return p;
}

std::vector<at::Tensor> forward(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor colors,
                                at::Tensor opacities, at::Tensor viewmat, double fx, double fy, double cx, double cy,
                                int64_t W, int64_t H, double near, double amax, double amin, double tmin,
                                double filt, at::Tensor prepared, int64_t sparse) {
  const Params P = make_params(viewmat, fx, fy, cx, cy, W, H, near, amax, amin, tmin, filt);
  TORCH_CHECK(sparse >= -1 && sparse <= 1, "sparse: -1 (every pixel), 0 or 1 (one colour of the block checkerboard)");
  means = means.contiguous(); quats = quats.contiguous(); scales = scales.contiguous();
  colors = colors.contiguous(); opacities = opacities.contiguous();
  const int64_t N = means.size(0);
  const float* mp = means.data_ptr<float>(); const float* qp = quats.data_ptr<float>();
  const float* sp = scales.data_ptr<float>(); const float* cp = colors.data_ptr<float>();
  const float* op = opacities.data_ptr<float>();
  const auto fopt = means.options();
  const auto iopt = fopt.dtype(at::kInt);
  const double* prep = prepared_rows(prepared, N, amin);

  // 1. fused projection and culling, per splat
  auto t0 = Clock::now();
  const auto rec_all = uninit<float>(size_t(N) * REC);  // read back for the visible splats only
  const auto box_all = uninit<int32_t>(size_t(N) * 4);
  at::Tensor visible = at::empty({N}, fopt.dtype(at::kBool));
  bool* vis = visible.data_ptr<bool>();
  for_blocks(N, [&](int64_t, int64_t k0, int64_t k1) {
    for (int64_t k = k0; k < k1; ++k) {
      if (!(centre_depth(P, mp + 3 * k) > P.near)) { vis[k] = false; continue; }
      Geo g;
      const double* pr = prep ? prep + PREP * k : nullptr;
      geometry(P, mp + 3 * k, qp + 4 * k, sp + 2 * k, pr, g);
      int32_t* b = box_all.get() + 4 * k;
      vis[k] = support_box_ln(P, g, pr ? pr[14] : log_support(P, op[k]), b);
      if (!vis[k]) continue;
      const V3 A = cross(g.r1, g.r2), B = cross(g.r2, g.r0), C = cross(g.r0, g.r1);
      float* r = rec_all.get() + REC * k;
      r[0] = A.x; r[1] = A.y; r[2] = A.z; r[3] = B.x; r[4] = B.y; r[5] = B.z; r[6] = C.x; r[7] = C.y; r[8] = C.z;
      r[9] = dot(g.r0, A);
      r[10] = g.r0.z / g.r2.z; r[11] = g.r1.z / g.r2.z; r[12] = g.r2.z; r[13] = op[k];
      r[14] = cp[3 * k]; r[15] = cp[3 * k + 1]; r[16] = cp[3 * k + 2];
      r[17] = g.Rc[2]; r[18] = g.Rc[5]; r[19] = g.Rc[8];
    }
  });

  g_phase_ms[0] = ms_since(t0);
  t0 = Clock::now();
  // 2. compact the visible splats, give each its (splat, tile) entries, bin them in depth order
  std::vector<int32_t> vis_idx;
  for (int64_t k = 0; k < N; ++k) if (vis[k]) vis_idx.push_back(int32_t(k));
  const int64_t V = int64_t(vis_idx.size());
  const int ntx = int((W + TS - 1) / TS), nty = int((H + TS - 1) / TS), ntiles = ntx * nty;
  at::Tensor rec = at::empty({V, REC}, fopt), box = at::empty({V, 4}, iopt);
  at::Tensor entry_off = at::empty({V + 1}, iopt);
  float* rp = rec.data_ptr<float>(); int32_t* bp = box.data_ptr<int32_t>(); int32_t* eoff = entry_off.data_ptr<int32_t>();
  eoff[0] = 0;
  for (int64_t v = 0; v < V; ++v) {
    const int64_t k = vis_idx[v];
    std::memcpy(rp + REC * v, rec_all.get() + REC * k, sizeof(float) * REC);
    std::memcpy(bp + 4 * v, box_all.get() + 4 * k, sizeof(int32_t) * 4);
    const int32_t* b = bp + 4 * v;
    eoff[v + 1] = eoff[v] + (b[1] / TS - b[0] / TS + 1) * (b[3] / TS - b[2] / TS + 1);
  }
  const int64_t E = eoff[V];
  const std::vector<int32_t> by_depth = depth_order(rp, V);
  at::Tensor tile_off = at::zeros({ntiles + 1}, iopt), tile_entries = at::empty({E}, iopt);
  at::Tensor entry_splat = at::empty({E}, iopt);
  int32_t* toff = tile_off.data_ptr<int32_t>(); int32_t* tent = tile_entries.data_ptr<int32_t>();
  int32_t* esplat = entry_splat.data_ptr<int32_t>();
  for (int64_t v = 0; v < V; ++v) {
    const int32_t* b = bp + 4 * v;
    for (int ty = b[2] / TS; ty <= b[3] / TS; ++ty)
      for (int tx = b[0] / TS; tx <= b[1] / TS; ++tx) toff[ty * ntx + tx + 1]++;
  }
  for (int t = 0; t < ntiles; ++t) toff[t + 1] += toff[t];
  {
    std::vector<int32_t> fill(toff, toff + ntiles);
    for (int32_t v : by_depth) {
      const int32_t* b = bp + 4 * v;
      int32_t e = eoff[v];
      for (int ty = b[2] / TS; ty <= b[3] / TS; ++ty)
        for (int tx = b[0] / TS; tx <= b[1] / TS; ++tx, ++e) {
          tent[fill[ty * ntx + tx]++] = e;
          esplat[e] = v;
        }
    }
  }

  g_phase_ms[1] = ms_since(t0);
  t0 = Clock::now();
  // 3. raster, tile by tile
  at::Tensor color = at::empty({H, W, 3}, fopt), depth = at::empty({H, W}, fopt);
  at::Tensor normal = at::empty({H, W, 3}, fopt), opacity = at::empty({H, W}, fopt);
  at::Tensor t_final = at::empty({H, W}, fopt), last_out = at::empty({H, W}, iopt);
  std::vector<float> contrib_part(static_cast<size_t>(E));
  at::Tensor live_blocks = at::empty({E}, iopt);
  int32_t* livep = live_blocks.data_ptr<int32_t>();
  float* colp = color.data_ptr<float>(); float* dep = depth.data_ptr<float>(); float* nop = normal.data_ptr<float>();
  float* opp = opacity.data_ptr<float>(); float* tfp = t_final.data_ptr<float>(); int32_t* lop = last_out.data_ptr<int32_t>();
  std::vector<int32_t> tile_order(ntiles);
  std::iota(tile_order.begin(), tile_order.end(), 0);
  std::stable_sort(tile_order.begin(), tile_order.end(),
                   [&](int32_t a, int32_t b) { return toff[a + 1] - toff[a] > toff[b + 1] - toff[b]; });
  const float famax = P.amax, famin = P.amin, ftmin = P.tmin, ffilt = P.filt;
  for_tiles(tile_order, [&](int32_t t) {
    TileState s;
    const int X0 = (t % ntx) * TS, Y0 = (t / ntx) * TS;
    const int tw = std::min<int>(TS, W - X0), th = std::min<int>(TS, H - Y0);
    int alive = 0;
    for (int q = 0; q < 256; ++q) {
      // a pixel of a skipped block starts terminated with nothing in front (T = 0 stops the raster there,
      // tfin = 1 gives it opacity 0), so the backward, which walks only pixels with a last splat, skips it too
      const int blk = q >> 4, h = blk >> 3, k = blk & 7, i = 8 * h + (q & 7), j = 2 * k + ((q >> 3) & 1);
      const bool skip = sparse >= 0 && ((h + k + sparse) & 1);
      s.T[q] = skip ? 0.0f : 1.0f; s.a0[q] = s.a1[q] = s.a2[q] = s.a3[q] = s.a4[q] = s.a5[q] = s.a6[q] = 0.0f;
      s.tfin[q] = skip ? 1.0f : -1.0f; s.last[q] = -1;
      alive += !skip && i < tw && j < th;
    }
    const VF LX = lane_x(), LY = lane_y(), zero = vset(0.0f);
    const int row_step = sparse >= 0 ? 2 : 1;
    const int begin = toff[t], end = toff[t + 1];
    int li = begin;
    for (; li < end && alive > 0; ++li) {
      const int32_t e = tent[li];
      const float* r = rp + REC * esplat[e];
      const int32_t* b = bp + 4 * esplat[e];
      const int x0 = std::max(b[0], X0) - X0, x1 = std::min(b[1], X0 + TS - 1) - X0;
      const int y0 = std::max(b[2], Y0) - Y0, y1 = std::min(b[3], Y0 + TS - 1) - Y0;
      const float c0 = float(double(r[0]) * X0 + double(r[3]) * Y0 + r[6]);
      const float c1 = float(double(r[1]) * X0 + double(r[4]) * Y0 + r[7]);
      const float c2 = float(double(r[2]) * X0 + double(r[5]) * Y0 + r[8]);
      const VF A0 = vset(r[0]), A1 = vset(r[1]), A2 = vset(r[2]), B0 = vset(r[3]), B1 = vset(r[4]), B2 = vset(r[5]);
      const VF det = vset(r[9]), zc = vset(r[12]), o = vset(r[13]);
      const VF col0 = vset(r[14]), col1 = vset(r[15]), col2 = vset(r[16]);
      const VF n0 = vset(r[17]), n1 = vset(r[18]), n2 = vset(r[19]);
      const float cxl = r[10] - X0, cyl = r[11] - Y0;
      const int32_t idx = li - begin;
      VF acc = zero;
      int32_t live = 0;
      for (int h = x0 >> 3; h <= x1 >> 3; ++h)
      for (int k = first_block_row(h, y0, sparse); k <= y1 >> 1; k += row_step) {
        const int q = (h * 8 + k) * 16;
        const VF Tv = vload(s.T + q);
        MK m = block_mask(std::max(x0 - 8 * h, 0), std::min(x1 - 8 * h, 7), std::max(y0 - 2 * k, 0),
                          std::min(y1 - 2 * k, 1)) & lt(zero, Tv);
        if (!m) continue;
        const float xb = float(8 * h), yb = float(2 * k);
        const VF p0 = fma(A0, LX, fma(B0, LY, vset(r[0] * xb + r[3] * yb + c0)));
        const VF p1 = fma(A1, LX, fma(B1, LY, vset(r[1] * xb + r[4] * yb + c1)));
        const VF p2 = fma(A2, LX, fma(B2, LY, vset(r[2] * xb + r[5] * yb + c2)));
        m &= ne(p2, zero);
        const VF inv = rcp(p2);
        const VF u = p0 * inv, v = p1 * inv;
        const VF rho3 = fma(u, u, v * v);
        const VF dx = LX - vset(cxl - xb), dy = LY - vset(cyl - yb);
        const VF rho2 = vset(ffilt) * fma(dx, dx, dy * dy);
        const VF G = vexp(vset(-0.5f) * vmin(rho3, rho2));
        const VF al = vmin(vset(famax), o * G);
        m &= ge(al, vset(famin));
        live |= int32_t(bool(m)) << (h * 8 + k);
        const VF w = al * Tv;
        const VF Tn = Tv - w;
        const MK term = m & lt(Tn, vset(ftmin));
        const MK cont = m & ~term;
        if (term) {
          vstore_m(s.tfin + q, term, Tv);
          vstore_m(s.T + q, term, zero);
          alive -= popc(term);
        }
        const VF z = sel(le(rho3, rho2), det * inv, zc);
        vstore_m(s.T + q, cont, Tn);
        vstore_m(s.a0 + q, cont, fma(w, col0, vload(s.a0 + q)));
        vstore_m(s.a1 + q, cont, fma(w, col1, vload(s.a1 + q)));
        vstore_m(s.a2 + q, cont, fma(w, col2, vload(s.a2 + q)));
        vstore_m(s.a3 + q, cont, fma(w, z, vload(s.a3 + q)));
        vstore_m(s.a4 + q, cont, fma(w, n0, vload(s.a4 + q)));
        vstore_m(s.a5 + q, cont, fma(w, n1, vload(s.a5 + q)));
        vstore_m(s.a6 + q, cont, fma(w, n2, vload(s.a6 + q)));
        istore_m(s.last + q, cont, idx);
        acc = acc + zm(cont, w);
      }
      contrib_part[e] = hsum(acc);
      livep[e] = live;
    }
    for (; li < end; ++li) { contrib_part[tent[li]] = 0.0f; livep[tent[li]] = 0; }
    for (int j = 0; j < th; ++j)
      for (int i = 0; i < tw; ++i) {
        const int q = tile_slot(i, j);
        const int64_t p = int64_t(Y0 + j) * W + X0 + i;
        const float tf = s.tfin[q] >= 0.0f ? s.tfin[q] : s.T[q];
        const float O = 1.0f - tf;
        colp[3 * p] = s.a0[q]; colp[3 * p + 1] = s.a1[q]; colp[3 * p + 2] = s.a2[q];
        dep[p] = O > 0.0f ? s.a3[q] / O : 0.0f;
        nop[3 * p] = s.a4[q]; nop[3 * p + 1] = s.a5[q]; nop[3 * p + 2] = s.a6[q];
        opp[p] = O; tfp[p] = tf; lop[p] = s.last[q];
      }
  });

  // 4. per-splat contribution, summed over its tiles in order
  at::Tensor contribution = at::empty({N}, fopt);
  float* ctp = contribution.data_ptr<float>();
  std::vector<int32_t> vis_of(N, -1);
  for (int64_t v = 0; v < V; ++v) vis_of[vis_idx[v]] = int32_t(v);
  for_blocks(N, [&](int64_t, int64_t k0, int64_t k1) {
    for (int64_t k = k0; k < k1; ++k) {
      const int32_t v = vis_of[k];
      double sum = 0.0;
      if (v >= 0) for (int32_t e = eoff[v]; e < eoff[v + 1]; ++e) sum += contrib_part[e];
      ctp[k] = float(sum);
    }
  });
  g_phase_ms[2] = ms_since(t0);
  at::Tensor vis_t = at::from_blob(vis_idx.data(), {V}, iopt).clone();
  return {color, depth, normal, opacity, contribution, visible,
          rec, box, vis_t, entry_off, tile_off, tile_entries, entry_splat, t_final, last_out, live_blocks};
}

// Backward of the raster: per (splat, tile) gradient partials of the projected quantities. An empty
// output gradient (numel 0) means zero. It visits only the blocks the forward marked live for an entry
// (``live_blocks``: bit 8h + k when a lane of block (h, k) had α ≥ amin): in any other block every lane
// would be masked and add +0 to accumulators that are never −0, so skipping it changes no bit; ~15 % of
// the blocks inside a support box hold no such lane (its corners).
// Layout of a partial: ΣgP(3) Σi·gP(3) Σj·gP(3) (gP = ∂L/∂p at local pixel (i, j)), ∂det, ∂z_centre,
// Σ∂ρ2·dx, Σ∂ρ2·dy, ∂opacity, ∂colour(3), ∂normal(3).
// SPLATS: the colour and opacity partials (only splat gradients need them); NORMALS: the output normal has a
// gradient (tracking's loss has none). Skipping what is zero or unused changes no other partial's bits.
template <bool SPLATS, bool NORMALS>
static void raster_backward(const Params& P, const float* rp, const int32_t* bp, const int32_t* toff,
                            const int32_t* tent, const int32_t* esplat, const float* tfp, const int32_t* lop,
                            const int32_t* livep, const float* opp, const float* dep, const at::Tensor& g_color,
                            const at::Tensor& g_depth, const at::Tensor& g_normal, const at::Tensor& g_opacity,
                            int64_t sparse, float* part) {
  const int W = P.W, H = P.H, ntx = (W + TS - 1) / TS, nty = (H + TS - 1) / TS, ntiles = ntx * nty;
  auto ptr = [](const at::Tensor& g) { return g.numel() > 0 ? g.data_ptr<float>() : nullptr; };
  const float* gcp = ptr(g_color);
  const float* gdp = ptr(g_depth);
  const float* gnp = ptr(g_normal);
  const float* gop = ptr(g_opacity);
  std::vector<int32_t> tile_order(ntiles);
  std::iota(tile_order.begin(), tile_order.end(), 0);
  std::stable_sort(tile_order.begin(), tile_order.end(),
                   [&](int32_t a, int32_t b) { return toff[a + 1] - toff[a] > toff[b + 1] - toff[b]; });
  const float famax = P.amax, famin = P.amin, ffilt = P.filt;
  for_tiles(tile_order, [&](int32_t t) {
    TileState s;  // T, a0..a2 gC, a3 g(Σwz), a4..a6 gN, a7 gO', tfin = Q
    const int X0 = (t % ntx) * TS, Y0 = (t / ntx) * TS;
    const int tw = std::min(TS, W - X0), th = std::min(TS, H - Y0);
    int maxlast = -1;
    for (int q = 0; q < 256; ++q) {
      s.T[q] = 0.0f; s.a0[q] = s.a1[q] = s.a2[q] = s.a3[q] = s.a4[q] = s.a5[q] = s.a6[q] = s.a7[q] = 0.0f;
      s.tfin[q] = 0.0f; s.last[q] = -1;
    }
    for (int j = 0; j < th; ++j)
      for (int i = 0; i < tw; ++i) {
        const int q = tile_slot(i, j);
        const int64_t p = int64_t(Y0 + j) * W + X0 + i;
        s.T[q] = tfp[p]; s.last[q] = lop[p];
        maxlast = std::max(maxlast, lop[p]);
        if (gcp) { s.a0[q] = gcp[3 * p]; s.a1[q] = gcp[3 * p + 1]; s.a2[q] = gcp[3 * p + 2]; }
        if (NORMALS) { s.a4[q] = gnp[3 * p]; s.a5[q] = gnp[3 * p + 1]; s.a6[q] = gnp[3 * p + 2]; }
        float go = gop ? gop[p] : 0.0f;
        const float O = opp[p];
        if (gdp && O > 0.0f) {  // depth = Σwz / O
          s.a3[q] = gdp[p] / O;
          go -= gdp[p] * dep[p] / O;
        }
        s.a7[q] = go;
      }
    const int begin = toff[t], end = toff[t + 1];
    for (int li = begin + maxlast + 1; li < end; ++li) std::memset(part + size_t(GREC) * tent[li], 0, sizeof(float) * GREC);
    const VF LX = lane_x(), LY = lane_y(), zero = vset(0.0f), one = vset(1.0f);
    const int row_step = sparse >= 0 ? 2 : 1;
    for (int li = begin + maxlast; li >= begin; --li) {
      const int32_t e = tent[li];
      const int32_t live = livep[e];
      if (live == 0) {  // no live block: its partial is the +0 that the sums below would give
        std::memset(part + size_t(GREC) * e, 0, sizeof(float) * GREC);
        continue;
      }
      const float* r = rp + REC * esplat[e];
      const int32_t* b = bp + 4 * esplat[e];
      const int x0 = std::max(b[0], X0) - X0, x1 = std::min(b[1], X0 + TS - 1) - X0;
      const int y0 = std::max(b[2], Y0) - Y0, y1 = std::min(b[3], Y0 + TS - 1) - Y0;
      const float c0 = float(double(r[0]) * X0 + double(r[3]) * Y0 + r[6]);
      const float c1 = float(double(r[1]) * X0 + double(r[4]) * Y0 + r[7]);
      const float c2 = float(double(r[2]) * X0 + double(r[5]) * Y0 + r[8]);
      const VF A0 = vset(r[0]), A1 = vset(r[1]), A2 = vset(r[2]), B0 = vset(r[3]), B1 = vset(r[4]), B2 = vset(r[5]);
      const VF det = vset(r[9]), zc = vset(r[12]), o = vset(r[13]);
      const VF col0 = vset(r[14]), col1 = vset(r[15]), col2 = vset(r[16]);
      const VF n0 = vset(r[17]), n1 = vset(r[18]), n2 = vset(r[19]);
      const float cxl = r[10] - X0, cyl = r[11] - Y0;
      const int32_t idx = li - begin;
      VF s10 = zero, s11 = zero, s12 = zero, sx0 = zero, sx1 = zero, sx2 = zero, sy0 = zero, sy1 = zero, sy2 = zero;
      VF gdet = zero, gzc = zero, gcx = zero, gcy = zero, gop_ = zero;
      VF gc0 = zero, gc1 = zero, gc2 = zero, gn0 = zero, gn1 = zero, gn2 = zero;
      for (int h = x0 >> 3; h <= x1 >> 3; ++h)
      for (int k = first_block_row(h, y0, sparse); k <= y1 >> 1; k += row_step) {
        if (!(live >> (h * 8 + k) & 1)) continue;
        const int q = (h * 8 + k) * 16;
        MK m = block_mask(std::max(x0 - 8 * h, 0), std::min(x1 - 8 * h, 7), std::max(y0 - 2 * k, 0),
                          std::min(y1 - 2 * k, 1)) & ile(idx, viload(s.last + q));
        if (!m) continue;
        const float xb = float(8 * h), yb = float(2 * k);
        const VF p0 = fma(A0, LX, fma(B0, LY, vset(r[0] * xb + r[3] * yb + c0)));
        const VF p1 = fma(A1, LX, fma(B1, LY, vset(r[1] * xb + r[4] * yb + c1)));
        const VF p2 = fma(A2, LX, fma(B2, LY, vset(r[2] * xb + r[5] * yb + c2)));
        m &= ne(p2, zero);
        const VF inv = rcp(p2);
        const VF u = p0 * inv, v = p1 * inv;
        const VF rho3 = fma(u, u, v * v);
        const VF dx = LX - vset(cxl - xb), dy = LY - vset(cyl - yb);
        const VF rho2 = vset(ffilt) * fma(dx, dx, dy * dy);
        const VF G = vexp(vset(-0.5f) * vmin(rho3, rho2));
        const VF oG = o * G;
        const VF al = vmin(vset(famax), oG);
        m &= ge(al, vset(famin));
        const MK s3 = le(rho3, rho2);
        const VF z = sel(s3, det * inv, zc);
        const VF Tafter = vload(s.T + q);
        const VF Tk = Tafter * rcp(one - al);
        const VF w = zm(m, al * Tk);
        const VF gC0 = vload(s.a0 + q), gC1 = vload(s.a1 + q), gC2 = vload(s.a2 + q), gD = vload(s.a3 + q);
        const VF gO = vload(s.a7 + q);
        VF gv = fma(gD, z, gO);
        if constexpr (NORMALS) {
          const VF gN0 = vload(s.a4 + q), gN1 = vload(s.a5 + q), gN2 = vload(s.a6 + q);
          gv = fma(gN0, n0, fma(gN1, n1, fma(gN2, n2, gv)));
          gn0 = fma(w, gN0, gn0); gn1 = fma(w, gN1, gn1); gn2 = fma(w, gN2, gn2);
        }
        gv = fma(gC0, col0, fma(gC1, col1, fma(gC2, col2, gv)));
        const VF Q = vload(s.tfin + q);
        const VF diff = gv - Q;
        vstore_m(s.tfin + q, m, fma(al, diff, Q));
        vstore_m(s.T + q, m, Tk);
        const VF ga = zm(m, Tk * diff);
        if constexpr (SPLATS) { gc0 = fma(w, gC0, gc0); gc1 = fma(w, gC1, gc1); gc2 = fma(w, gC2, gc2); }
        const VF gz = w * gD;
        const MK unclamped = lt(oG, vset(famax));
        if constexpr (SPLATS) gop_ = fma(zm(unclamped, ga), G, gop_);
        const VF grho = vset(-0.5f) * G * zm(unclamped, ga * o);
        const VF grho3 = zm(s3, grho), grho2 = grho - grho3;
        const VF gz3 = zm(s3, gz);
        // Lanes where the low-pass filter won (or that are masked) carry no gradient through the
        // homography; there 1/p2, u, v or rho3 may be inf (edge-on splats) and 0·inf would be NaN.
        const MK s3m = s3 & m;
        gdet = fma(gz3, zm(s3m, inv), gdet);
        gzc = gzc + (gz - gz3);
        const VF two_g3_inv = vset(2.0f) * grho3 * inv;
        const VF gp0 = zm(s3m, two_g3_inv * u), gp1 = zm(s3m, two_g3_inv * v);
        const VF gp2 = zm(s3m, vset(-1.0f) * fma(two_g3_inv, rho3, gz3 * z * inv));
        const VF xl = LX + vset(xb), yl = LY + vset(yb);  // tile-local pixel coordinates
        s10 = s10 + gp0; s11 = s11 + gp1; s12 = s12 + gp2;
        sx0 = fma(gp0, xl, sx0); sx1 = fma(gp1, xl, sx1); sx2 = fma(gp2, xl, sx2);
        sy0 = fma(gp0, yl, sy0); sy1 = fma(gp1, yl, sy1); sy2 = fma(gp2, yl, sy2);
        gcx = fma(grho2, dx, gcx); gcy = fma(grho2, dy, gcy);
      }
      float* g = part + size_t(GREC) * e;
      g[0] = hsum(s10); g[1] = hsum(s11); g[2] = hsum(s12);
      g[3] = hsum(sx0); g[4] = hsum(sx1); g[5] = hsum(sx2);
      g[6] = hsum(sy0); g[7] = hsum(sy1); g[8] = hsum(sy2);
      g[9] = hsum(gdet); g[10] = hsum(gzc); g[11] = hsum(gcx); g[12] = hsum(gcy); g[13] = hsum(gop_);
      g[14] = hsum(gc0); g[15] = hsum(gc1); g[16] = hsum(gc2);
      g[17] = hsum(gn0); g[18] = hsum(gn1); g[19] = hsum(gn2);
    }
  });
}

// d(rotation of unit quaternion)/dq contracted with gR (row-major).
static inline void quat_backward(const double* q, const double* G, double* gq) {
  const double w = q[0], x = q[1], y = q[2], z = q[3];
  gq[0] = 2 * (-z * G[1] + y * G[2] + z * G[3] - x * G[5] - y * G[6] + x * G[7]);
  gq[1] = 2 * (y * G[1] + z * G[2] + y * G[3] - 2 * x * G[4] - w * G[5] + z * G[6] + w * G[7] - 2 * x * G[8]);
  gq[2] = 2 * (-2 * y * G[0] + x * G[1] + w * G[2] + x * G[3] + z * G[5] - w * G[6] + z * G[7] - 2 * y * G[8]);
  gq[3] = 2 * (-2 * z * G[0] - w * G[1] + x * G[2] + w * G[3] - 2 * z * G[4] + y * G[5] + x * G[6] + y * G[7]);
}

std::vector<at::Tensor> backward(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor viewmat,
                                 double fx, double fy, double cx, double cy, int64_t W, int64_t H, double near,
                                 double amax, double amin, double tmin, double filt, at::Tensor rec, at::Tensor box,
                                 at::Tensor vis_idx, at::Tensor entry_off, at::Tensor tile_off,
                                 at::Tensor tile_entries, at::Tensor entry_splat, at::Tensor t_final,
                                 at::Tensor last, at::Tensor live_blocks, at::Tensor opacity, at::Tensor depth,
                                 at::Tensor g_color,
                                 at::Tensor g_depth, at::Tensor g_normal, at::Tensor g_opacity, bool need_splats,
                                 bool need_pose, at::Tensor prepared, int64_t sparse) {
  const Params P = make_params(viewmat, fx, fy, cx, cy, W, H, near, amax, amin, tmin, filt);
  TORCH_CHECK(sparse >= -1 && sparse <= 1, "sparse: the forward's");
  means = means.contiguous(); quats = quats.contiguous(); scales = scales.contiguous();
  g_color = g_color.contiguous(); g_depth = g_depth.contiguous();
  g_normal = g_normal.contiguous(); g_opacity = g_opacity.contiguous();
  const int64_t N = means.size(0), V = vis_idx.size(0), E = tile_entries.size(0);
  const auto fopt = means.options();
  const double* prep = prepared_rows(prepared, N, amin);
  const int32_t* eoff = entry_off.data_ptr<int32_t>();
  const int32_t* bp = box.data_ptr<int32_t>();
  const int32_t* vidx = vis_idx.data_ptr<int32_t>();
  auto t0 = Clock::now();
  const auto part = uninit<float>(static_cast<size_t>(E) * GREC);  // raster_backward writes every entry
  const bool normals = g_normal.numel() > 0;
  auto raster = need_splats ? (normals ? raster_backward<true, true> : raster_backward<true, false>)
                            : (normals ? raster_backward<false, true> : raster_backward<false, false>);
  raster(P, rec.data_ptr<float>(), bp, tile_off.data_ptr<int32_t>(), tile_entries.data_ptr<int32_t>(),
                  entry_splat.data_ptr<int32_t>(), t_final.data_ptr<float>(), last.data_ptr<int32_t>(),
                  live_blocks.data_ptr<int32_t>(), opacity.data_ptr<float>(), depth.data_ptr<float>(), g_color,
                  g_depth, g_normal, g_opacity, sparse, part.get());

  g_phase_ms[3] = ms_since(t0);
  t0 = Clock::now();
  at::Tensor g_means, g_quats, g_scales, g_colors, g_opac;
  float *gm = nullptr, *gq = nullptr, *gs = nullptr, *gc = nullptr, *go = nullptr;
  if (need_splats) {
    g_means = at::zeros({N, 3}, fopt); g_quats = at::zeros({N, 4}, fopt); g_scales = at::zeros({N, 2}, fopt);
    g_colors = at::zeros({N, 3}, fopt); g_opac = at::zeros({N}, fopt);
    gm = g_means.data_ptr<float>(); gq = g_quats.data_ptr<float>(); gs = g_scales.data_ptr<float>();
    gc = g_colors.data_ptr<float>(); go = g_opac.data_ptr<float>();
  }
  const float* mp = means.data_ptr<float>(); const float* qp = quats.data_ptr<float>(); const float* sp = scales.data_ptr<float>();
  const int64_t nblocks = (V + BLOCK - 1) / BLOCK;
  std::vector<double> pose_part(size_t(nblocks) * 12, 0.0);
  for_blocks(V, [&](int64_t blk, int64_t v0, int64_t v1) {
    double* pp = pose_part.data() + 12 * blk;
    for (int64_t v = v0; v < v1; ++v) {
      const int64_t k = vidx[v];
      const int32_t* b = bp + 4 * v;
      const int tx0 = b[0] / TS, ntxs = b[1] / TS - tx0 + 1, ty0 = b[2] / TS;
      double gA[3] = {0, 0, 0}, gB[3] = {0, 0, 0}, gC[3] = {0, 0, 0}, sc[11] = {0};
      for (int32_t e = eoff[v]; e < eoff[v + 1]; ++e) {
        const float* g = part.get() + size_t(GREC) * e;
        const int jj = e - eoff[v];
        const double X0 = double((tx0 + jj % ntxs) * TS), Y0 = double((ty0 + jj / ntxs) * TS);
        for (int c = 0; c < 3; ++c) {
          gA[c] += X0 * g[c] + g[3 + c];
          gB[c] += Y0 * g[c] + g[6 + c];
          gC[c] += g[c];
        }
        for (int c = 0; c < 11; ++c) sc[c] += g[9 + c];
      }
      const double gdet = sc[0], gzc = sc[1], gcx = -2.0 * P.filt * sc[2], gcy = -2.0 * P.filt * sc[3];
      Geo geo;
      geometry(P, mp + 3 * k, qp + 4 * k, sp + 2 * k, prep ? prep + PREP * k : nullptr, geo);
      const V3 r0 = geo.r0, r1 = geo.r1, r2 = geo.r2;
      const V3 GA = {gA[0], gA[1], gA[2]}, GB = {gB[0], gB[1], gB[2]}, GC = {gC[0], gC[1], gC[2]};
      // A = r1×r2, B = r2×r0, C = r0×r1, det = r0·(r1×r2)
      V3 g0 = cross(GB, r2) + cross(r1, GC) + gdet * cross(r1, r2);
      V3 g1 = cross(r2, GA) + cross(GC, r0) + gdet * cross(r2, r0);
      V3 g2 = cross(GA, r1) + cross(r0, GB) + gdet * cross(r0, r1);
      // centre (Tw0/Tw2, Tw1/Tw2) and centre depth Tw2
      const double Tw2 = r2.z, pcx = r0.z / Tw2, pcy = r1.z / Tw2;
      g0.z += gcx / Tw2; g1.z += gcy / Tw2; g2.z += gzc - (gcx * pcx + gcy * pcy) / Tw2;
      // T = K·M, M = [s_u t_uc, s_v t_vc, μ_c]: ∂M rows
      const V3 m0 = P.fx * g0, m1 = P.fy * g1, m2 = P.cx * g0 + P.cy * g1 + g2;
      const double su = sp[2 * k], sv = sp[2 * k + 1];
      const double* Rc = geo.Rc;
      const V3 tuc = {Rc[0], Rc[3], Rc[6]}, tvc = {Rc[1], Rc[4], Rc[7]};
      const V3 gMu = {m0.x, m1.x, m2.x}, gMv = {m0.y, m1.y, m2.y}, gmu_c = {m0.z, m1.z, m2.z};
      const V3 gtn = {sc[8], sc[9], sc[10]};
      double gRc[9];  // ∂L/∂R_c, columns t_uc, t_vc, t_nc
      const V3 gtu = su * gMu, gtv = sv * gMv;
      gRc[0] = gtu.x; gRc[3] = gtu.y; gRc[6] = gtu.z;
      gRc[1] = gtv.x; gRc[4] = gtv.y; gRc[7] = gtv.z;
      gRc[2] = gtn.x; gRc[5] = gtn.y; gRc[8] = gtn.z;
      const double* Rcw = P.Rcw;
      if (need_pose) {  // ∂R_cw += ∂R_c·Rᵀ + ∂μ_c·μᵀ, ∂t_cw += ∂μ_c
        const float* mu = mp + 3 * k;
        const double gmc[3] = {gmu_c.x, gmu_c.y, gmu_c.z};
        for (int i = 0; i < 3; ++i) {
          for (int j = 0; j < 3; ++j) {
            double acc = gmc[i] * mu[j];
            for (int l = 0; l < 3; ++l) acc += gRc[3 * i + l] * geo.R[3 * j + l];
            pp[3 * i + j] += acc;
          }
          pp[9 + i] += gmc[i];
        }
      }
      if (need_splats) {
        double gR[9];  // R_cwᵀ·∂R_c
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j)
            gR[3 * i + j] = Rcw[i] * gRc[j] + Rcw[3 + i] * gRc[3 + j] + Rcw[6 + i] * gRc[6 + j];
        double gqn[4];
        quat_backward(geo.qn, gR, gqn);
        const double proj = geo.qn[0] * gqn[0] + geo.qn[1] * gqn[1] + geo.qn[2] * gqn[2] + geo.qn[3] * gqn[3];
        for (int c = 0; c < 4; ++c) gq[4 * k + c] = float((gqn[c] - geo.qn[c] * proj) / geo.qnorm);
        gm[3 * k] = float(Rcw[0] * gmu_c.x + Rcw[3] * gmu_c.y + Rcw[6] * gmu_c.z);
        gm[3 * k + 1] = float(Rcw[1] * gmu_c.x + Rcw[4] * gmu_c.y + Rcw[7] * gmu_c.z);
        gm[3 * k + 2] = float(Rcw[2] * gmu_c.x + Rcw[5] * gmu_c.y + Rcw[8] * gmu_c.z);
        gs[2 * k] = float(dot(tuc, gMu));
        gs[2 * k + 1] = float(dot(tvc, gMv));
        go[k] = float(sc[4]);
        gc[3 * k] = float(sc[5]); gc[3 * k + 1] = float(sc[6]); gc[3 * k + 2] = float(sc[7]);
      }
    }
  });
  at::Tensor g_view;
  if (need_pose) {
    double tot[12] = {0};
    for (int64_t b = 0; b < nblocks; ++b)
      for (int c = 0; c < 12; ++c) tot[c] += pose_part[12 * b + c];
    g_view = at::zeros({4, 4}, fopt);
    float* gv = g_view.data_ptr<float>();
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) gv[4 * i + j] = float(tot[3 * i + j]);
      gv[4 * i + 3] = float(tot[9 + i]);
    }
  }
  g_phase_ms[4] = ms_since(t0);
  return {g_means, g_quats, g_scales, g_colors, g_opac, g_view};
}

// The tracking loss mean_p M_n·(M_c·|g·C_r + b − C|₁/3 + λ_d·w_p·M_d·[D > 0]·|D_r − D|), M_n = [N_r·r < 0],
// M_c = [O_r > o_color], M_d = [O_r > o_min], w_p the pixel's depth weight (depth_weights, or 1 where it is
// empty; slam/losses.py), with its gradients: per pixel for colour and depth, summed for log-gain and offset.
// One pass in pixel order with double sums: the same bits at any thread count and on every -march.
// Returns {loss (double), ∂colour (H,W,3), ∂depth (H,W), ∂(log-gain, offset) (2, double)}.
std::vector<at::Tensor> tracking_loss(at::Tensor color_r, at::Tensor depth_r, at::Tensor normal_r,
                                      at::Tensor opacity_r, at::Tensor color, at::Tensor depth, at::Tensor rays,
                                      double gain, double offset, double depth_weight, double opacity_min,
                                      double color_opacity_min, at::Tensor depth_weights) {
  color_r = color_r.contiguous(); depth_r = depth_r.contiguous(); normal_r = normal_r.contiguous();
  depth_weights = depth_weights.contiguous();
  TORCH_CHECK(depth_weights.numel() == 0 || depth_weights.numel() == depth_r.numel(),
              "tracking_loss: depth_weights must be empty or one per pixel");
  const float* dw = depth_weights.numel() ? depth_weights.data_ptr<float>() : nullptr;
  opacity_r = opacity_r.contiguous(); color = color.contiguous(); depth = depth.contiguous(); rays = rays.contiguous();
  const int64_t n = depth_r.numel();
  const auto fopt = color_r.options();
  at::Tensor g_color = at::empty_like(color_r), g_depth = at::empty_like(depth_r);
  const float* cr = color_r.data_ptr<float>(); const float* dr = depth_r.data_ptr<float>();
  const float* nr = normal_r.data_ptr<float>(); const float* orp = opacity_r.data_ptr<float>();
  const float* c = color.data_ptr<float>(); const float* d = depth.data_ptr<float>(); const float* ry = rays.data_ptr<float>();
  float* gc = g_color.data_ptr<float>(); float* gd = g_depth.data_ptr<float>();
  const float fg = float(gain), fb = float(offset), fl = float(depth_weight), fo = float(opacity_min);
  const float foc = float(color_opacity_min);
  const float third = 1.0f / 3.0f;
  const float gc_scale = fg * third / float(n), gd_scale = fl / float(n);
  auto sgn = [](float x) { return x > 0.0f ? 1.0f : x < 0.0f ? -1.0f : 0.0f; };
  double loss = 0.0, g_gain = 0.0, g_off = 0.0;
  for (int64_t p = 0; p < n; ++p) {
    const float* np_ = nr + 3 * p; const float* rp = ry + 3 * p;
    const bool front = (np_[0] * rp[0] + np_[1] * rp[1] + np_[2] * rp[2]) < 0.0f;
    const bool mc = front && orp[p] > foc, md = front && orp[p] > fo;
    gc[3 * p] = gc[3 * p + 1] = gc[3 * p + 2] = 0.0f;
    gd[p] = 0.0f;
    if (!mc && !md) continue;
    float li = 0.0f, sg = 0.0f, sgc = 0.0f;
    for (int k = 0; k < 3 && mc; ++k) {
      const float e = (fg * cr[3 * p + k] + fb) - c[3 * p + k];
      const float s = sgn(e);
      li = li + std::fabs(e);
      sg = sg + s;
      sgc = sgc + s * cr[3 * p + k];
      gc[3 * p + k] = s * gc_scale;
    }
    float ld = 0.0f;
    if (md && d[p] > 0.0f) {
      const float e = dr[p] - d[p];
      ld = dw ? std::fabs(e) * dw[p] : std::fabs(e);
      gd[p] = dw ? sgn(e) * gd_scale * dw[p] : sgn(e) * gd_scale;
    }
    loss += double(li * third + fl * ld);
    g_gain += double(sgc);
    g_off += double(sg);
  }
  const double inv = 1.0 / double(n);
  at::Tensor out_loss = at::empty({}, fopt.dtype(at::kDouble));
  out_loss.data_ptr<double>()[0] = loss * inv;
  at::Tensor g_expo = at::empty({2}, fopt.dtype(at::kDouble));
  g_expo.data_ptr<double>()[0] = g_gain * gain / 3.0 * inv;
  g_expo.data_ptr<double>()[1] = g_off / 3.0 * inv;
  return {out_loss, g_color, g_depth, g_expo};
}

// The Gauss-Newton curvature of the tracking loss in (τ, log-gain, offset), 8×8 double (slam/tracking.py
// curvature; curvature_reference spells it out in numpy): Σ_p w_p J_pᵀJ_p over the colour channels and the
// depth of the interior pixels whose rendered depth and its four neighbours' are positive and smooth (central
// differences within 5 % of the depth), with J the residual's derivative when the rendered surface moves
// rigidly with the camera (the render warped by the pixel motion: −∇I·∂u/∂τ, plus ∂Z/∂τ for depth) and
// w_p = |∂L/∂r_p| / s, s the median |r| over the pixels with a gradient (every MEDIAN_STRIDE-th pixel's)
// divided by ln 2 (a Laplacian's curvature at its mode). Partial sums per block of ROWS rows, added in block
// order: the same bits at any thread count and on every -march.
constexpr int64_t MEDIAN_STRIDE = 5;  // the scale's residuals: every 5th pixel in raster order
at::Tensor tracking_curvature(at::Tensor color_r, at::Tensor depth_r, at::Tensor color, at::Tensor depth,
                              at::Tensor g_color, at::Tensor g_depth, double fx, double fy, double cx, double cy,
                              double gain, double offset, bool exposure) {
  color_r = color_r.contiguous(); depth_r = depth_r.contiguous(); color = color.contiguous(); depth = depth.contiguous();
  g_color = g_color.contiguous(); g_depth = g_depth.contiguous();
  const int H = int(depth_r.size(0)), W = int(depth_r.size(1));
  const float* C = color_r.data_ptr<float>(); const float* D = depth_r.data_ptr<float>();
  const float* c = color.data_ptr<float>(); const float* d = depth.data_ptr<float>();
  const float* gc = g_color.data_ptr<float>(); const float* gd = g_depth.data_ptr<float>();
  const int64_t n = int64_t(H) * W;
  const float fg = float(gain), fb = float(offset);
  std::vector<float> rc, rd;
  rc.reserve(size_t(3 * (n / MEDIAN_STRIDE + 1))); rd.reserve(size_t(n / MEDIAN_STRIDE + 1));
  for (int64_t p = 0; p < n; p += MEDIAN_STRIDE) {
    for (int k = 0; k < 3; ++k)
      if (gc[3 * p + k] != 0.0f) rc.push_back(std::fabs((fg * C[3 * p + k] + fb) - c[3 * p + k]));
    if (gd[p] != 0.0f) rd.push_back(std::fabs(D[p] - d[p]));
  }
  auto scale = [](std::vector<float>& r) {  // the median (upper middle) / ln 2, 1 without residuals
    if (r.empty()) return 1.0;
    std::nth_element(r.begin(), r.begin() + r.size() / 2, r.end());
    return std::max(double(r[r.size() / 2]), 1e-9) / 0.69314718055994530942;
  };
  const double wc = 1.0 / scale(rc), wd = 1.0 / scale(rd);
  constexpr int ROWS = 8, NH = 36;
  const int nb = (H + ROWS - 1) / ROWS;
  std::vector<double> part(size_t(nb) * NH, 0.0);
  const std::function<void(int64_t)> task = [&](int64_t b) {
    double h[NH] = {0};
    auto add = [&](const double* J, double w) {
      int e = 0;
      for (int i = 0; i < 8; ++i) {
        const double wi = w * J[i];
        for (int j = i; j < 8; ++j) h[e++] += wi * J[j];
      }
    };
    for (int v = std::max(1, int(b) * ROWS); v < std::min(H - 1, int(b + 1) * ROWS); ++v)
      for (int u = 1; u + 1 < W; ++u) {
        const int64_t p = int64_t(v) * W + u;
        if (gd[p] == 0.0f && gc[3 * p] == 0.0f && gc[3 * p + 1] == 0.0f && gc[3 * p + 2] == 0.0f) continue;
        const double Z = D[p], zl = D[p - 1], zr = D[p + 1], zu = D[p - W], zd = D[p + W];
        if (!(Z > 0.0 && zl > 0.0 && zr > 0.0 && zu > 0.0 && zd > 0.0)) continue;
        const double Dx = 0.5 * (zr - zl), Dy = 0.5 * (zd - zu);
        if (std::fabs(Dx) > 0.05 * Z || std::fabs(Dy) > 0.05 * Z) continue;
        const double x = (u - cx) / fx, y = (v - cy) / fy, iz = 1.0 / Z;
        const double du[6] = {fx * iz, 0.0, -fx * x * iz, -fx * x * y, fx * (1.0 + x * x), -fx * y};
        const double dv[6] = {0.0, fy * iz, -fy * y * iz, -fy * (1.0 + y * y), fy * x * y, fy * x};
        double J[8];
        for (int k = 0; k < 3; ++k) {
          const float g = gc[3 * p + k];
          if (g == 0.0f) continue;
          const double Cx = 0.5 * (double(C[3 * (p + 1) + k]) - C[3 * (p - 1) + k]);
          const double Cy = 0.5 * (double(C[3 * (p + W) + k]) - C[3 * (p - W) + k]);
          for (int i = 0; i < 6; ++i) J[i] = -gain * (Cx * du[i] + Cy * dv[i]);
          J[6] = exposure ? gain * C[3 * p + k] : 0.0;
          J[7] = exposure ? 1.0 : 0.0;
          add(J, std::fabs(double(g)) * wc);
        }
        if (gd[p] != 0.0f) {
          const double dz[6] = {0.0, 0.0, 1.0, y * Z, -x * Z, 0.0};
          for (int i = 0; i < 6; ++i) J[i] = dz[i] - (Dx * du[i] + Dy * dv[i]);
          J[6] = J[7] = 0.0;
          add(J, std::fabs(double(gd[p])) * wd);
        }
      }
    std::copy(h, h + NH, part.begin() + b * NH);
  };
  pool().run(nb, n < PARALLEL_MIN ? 1 : kernel_threads(), task);
  at::Tensor out = at::zeros({8, 8}, color_r.options().dtype(at::kDouble));
  double* o = out.data_ptr<double>();
  double tot[NH] = {0};
  for (int b = 0; b < nb; ++b)
    for (int e = 0; e < NH; ++e) tot[e] += part[size_t(b) * NH + e];
  int e = 0;
  for (int i = 0; i < 8; ++i)
    for (int j = i; j < 8; ++j, ++e) o[8 * i + j] = o[8 * j + i] = tot[e];
  return out;
}

// Separable "same" filter of an H×W plane with the odd, symmetric 1-D window g (zero padding): rows, then
// columns. Every output is g[R]·x[R] plus, for k < R in order, g[k]·(x[k] + x[2R−k]), summed into a register
// (loops vectorise across pixels, never across taps): the symmetry halves the multiplications. ``pad`` holds the
// plane, (H+2R)×(W+2R), whose R-wide border of zeros the caller writes once (so no tap needs a bounds test:
// a padded tap adds +0); ``tmp`` holds H×(W+2R) with its border columns zero, which the column pass reads.
static void blur(const float* in, float* out, float* pad, float* tmp, int H, int W, const float* g, int R) {
  const int Wp = W + 2 * R;
  for (int h = 0; h < H; ++h) std::copy(in + size_t(h) * W, in + size_t(h + 1) * W, pad + size_t(h + R) * Wp + R);
  constexpr int B = 16;  // lanes of VF
  for (int h = 0; h < H; ++h) {  // rows of the padded plane: only its W inner columns are nonzero
    const float* src = pad + size_t(h) * Wp + R;
    float* dst = tmp + size_t(h) * Wp + R;
    int w = 0;
    for (; w + B <= W; w += B) {
      VF acc = vset(g[R]) * vloadu(src + size_t(R) * Wp + w);
      for (int k = 0; k < R; ++k)
        acc = acc + vset(g[k]) * (vloadu(src + size_t(k) * Wp + w) + vloadu(src + size_t(2 * R - k) * Wp + w));
      vstoreu(dst + w, acc);
    }
    for (; w < W; ++w) {
      float acc = g[R] * src[size_t(R) * Wp + w];
      for (int k = 0; k < R; ++k) acc = acc + g[k] * (src[size_t(k) * Wp + w] + src[size_t(2 * R - k) * Wp + w]);
      dst[w] = acc;
    }
  }
  for (int h = 0; h < H; ++h) {
    const float* src = tmp + size_t(h) * Wp;
    float* dst = out + size_t(h) * W;
    int w = 0;
    for (; w + B <= W; w += B) {
      VF acc = vset(g[R]) * vloadu(src + w + R);
      for (int k = 0; k < R; ++k) acc = acc + vset(g[k]) * (vloadu(src + w + k) + vloadu(src + w + 2 * R - k));
      vstoreu(dst + w, acc);
    }
    for (; w < W; ++w) {
      float acc = g[R] * src[w + R];
      for (int k = 0; k < R; ++k) acc = acc + g[k] * (src[w + k] + src[w + 2 * R - k]);
      dst[w] = acc;
    }
  }
}

// Run f(i) for i in [0, n) on the pool's threads. For work whose every item writes outputs of its own and
// computes them the same way on any thread (no reduction crosses items), so the bits do not depend on the
// thread count.
template <class F>
static void for_items(int64_t n, int64_t work, F&& f) {
  const std::function<void(int64_t)> task = [&](int64_t i) { f(i); };
  pool().run(n, work < PARALLEL_MIN ? 1 : kernel_threads(), task);
}

// A thread's buffers for blur: the padded plane and the row pass's output, their zero borders written
// once for the shape they were made for (blur writes only the inner parts).
struct BlurScratch {
  std::vector<float> pad, tmp, plane;
  int H = -1, W = -1, R = -1;
  void fit(int h, int w, int r) {
    if (h == H && w == W && r == R) return;
    H = h; W = w; R = r;
    pad.assign(size_t(h + 2 * r) * (w + 2 * r), 0.0f);
    tmp.assign(size_t(h) * (w + 2 * r), 0.0f);
    plane.resize(size_t(h) * w);
  }
};
static thread_local BlurScratch t_blur;

constexpr int TASK_ROWS = 16;  // image rows per task of the mapping loss's per-pixel passes (SSIM, normal loss)

// Mean SSIM of two (H,W,3) images with the Gaussian window g (slam/losses.py ssim) and, when grad is set,
// its gradient with respect to x (the filter is symmetric, so its adjoint is itself). Returns {ssim, ∂/∂x}.
// The 15 blurs (5 maps of each channel), then the 9 of the gradient, are tasks of their own on the kernel's
// threads, and the per-pixel passes run in blocks of rows; the sum is taken afterwards in pixel order, so the
// bits are those of one thread.
std::vector<at::Tensor> ssim(at::Tensor x, at::Tensor y, at::Tensor window, double c1, double c2, bool grad) {
  x = x.contiguous(); y = y.contiguous(); window = window.contiguous();
  const int H = int(x.size(0)), W = int(x.size(1)), R = int(window.size(0)) / 2;
  const size_t n = size_t(H) * W;
  const float* xp = x.data_ptr<float>(); const float* yp = y.data_ptr<float>(); const float* g = window.data_ptr<float>();
  for (int k = 0; k < R; ++k) TORCH_CHECK(g[k] == g[2 * R - k], "ssim: the window must be symmetric");
  const float fc1 = float(c1), fc2 = float(c2);
  // maps[5c + k]: channel c's blurred x, y, x², y², xy (k = 0..4); S[c]: its per-pixel SSIM; with grad,
  // gsrc[3c + j]: ∂S/∂μx, ∂S/∂E[x²], ∂S/∂E[xy] (j = 0..2), and gblur[3c + j] their blurs
  auto maps_b = uninit<float>(15 * n), S_b = uninit<float>(3 * n), gsrc_b = uninit<float>(grad ? 9 * n : 0),
       gblur_b = uninit<float>(grad ? 9 * n : 0);
  float *maps = maps_b.get(), *S = S_b.get(), *gsrc = gsrc_b.get(), *gblur = gblur_b.get();
  at::Tensor gx = grad ? at::empty_like(x) : at::Tensor();
  float* gxp = grad ? gx.data_ptr<float>() : nullptr;
  const float scale = 1.0f / float(3 * n);
  const int64_t work = int64_t(3 * n);
  for_items(15, work, [&](int64_t i) {
    const int c = int(i / 5), k = int(i % 5);
    t_blur.fit(H, W, R);
    float* f = t_blur.plane.data();
    const float* u = k == 1 || k == 3 ? yp : xp;
    const float* w = k == 0 || k == 2 ? xp : yp;
    if (k < 2)
      for (size_t p = 0; p < n; ++p) f[p] = u[3 * p + c];
    else
      for (size_t p = 0; p < n; ++p) f[p] = u[3 * p + c] * w[3 * p + c];
    blur(f, maps + size_t(i) * n, t_blur.pad.data(), t_blur.tmp.data(), H, W, g, R);
  });
  const int blocks = (H + TASK_ROWS - 1) / TASK_ROWS;
  for_items(3 * blocks, work, [&](int64_t i) {
    const int c = int(i / blocks), h0 = int(i % blocks) * TASK_ROWS, h1 = std::min(H, h0 + TASK_ROWS);
    const float *mx = maps + size_t(5 * c) * n, *my = mx + n, *exx = my + n, *eyy = exx + n, *exy = eyy + n;
    float* s_c = S + size_t(c) * n;
    float *gm = grad ? gsrc + size_t(3 * c) * n : nullptr, *ge = gm + (grad ? n : 0), *gxy = ge + (grad ? n : 0);
    for (size_t p = size_t(h0) * W; p < size_t(h1) * W; ++p) {
      const float ux = mx[p], uy = my[p];
      const float sxx = exx[p] - ux * ux, syy = eyy[p] - uy * uy, sxy = exy[p] - ux * uy;
      const float A1 = 2.0f * ux * uy + fc1, A2 = 2.0f * sxy + fc2;
      const float B1 = ux * ux + uy * uy + fc1, B2 = sxx + syy + fc2;
      const float B = B1 * B2, Sp = (A1 * A2) / B;
      s_c[p] = Sp;
      if (grad) {  // ∂S/∂μx, ∂S/∂E[x²], ∂S/∂E[xy], times 1/(3HW)
        gm[p] = scale * ((2.0f * uy * (A2 - A1)) / B - (2.0f * ux * Sp * (B2 - B1)) / B);
        ge[p] = scale * (-Sp / B2);
        gxy[p] = scale * ((2.0f * A1) / B);
      }
    }
  });
  double total = 0.0;
  for (size_t i = 0; i < 3 * n; ++i) total += double(S[i]);  // channel by channel, each in pixel order
  if (grad) {
    for_items(9, work, [&](int64_t i) {
      t_blur.fit(H, W, R);
      blur(gsrc + size_t(i) * n, gblur + size_t(i) * n, t_blur.pad.data(), t_blur.tmp.data(), H, W, g, R);
    });
    for_items(3 * blocks, work, [&](int64_t i) {
      const int c = int(i / blocks), h0 = int(i % blocks) * TASK_ROWS, h1 = std::min(H, h0 + TASK_ROWS);
      const float *bm = gblur + size_t(3 * c) * n, *be = bm + n, *bxy = be + n;
      for (size_t p = size_t(h0) * W; p < size_t(h1) * W; ++p)
        gxp[3 * p + c] = bm[p] + 2.0f * xp[3 * p + c] * be[p] + yp[3 * p + c] * bxy[p];
    });
  }
  at::Tensor out = at::empty({}, x.options());
  out.data_ptr<float>()[0] = float(total / double(3 * n));
  return {out, gx};
}

// The normal loss L_n = mean_p ok·(1 − n_D·n̂_r) (slam/losses.py mapping_loss): n_D the normal of the
// rendered depth (cross product of central differences of the back-projected points, turned towards the
// camera, normalised), n̂_r the normalised rendered normal, ok: the 5-point stencil has depth and has_depth.
// Returns {L_n, ∂/∂depth_r, ∂/∂normal_r}. Each pixel's terms are computed in blocks of rows on the kernel's
// threads; a point's gradient then gathers its four neighbours' shares in the order a pass over the pixels
// would have scattered them (above, left, right, below), and the sum is taken in pixel order: one thread's bits.
std::vector<at::Tensor> normal_loss(at::Tensor depth_r, at::Tensor normal_r, at::Tensor has_depth, double fx,
                                    double fy, double cx, double cy, bool grad) {
  depth_r = depth_r.contiguous(); normal_r = normal_r.contiguous(); has_depth = has_depth.contiguous();
  const int H = int(depth_r.size(0)), W = int(depth_r.size(1));
  const size_t n = size_t(H) * W;
  const float* d = depth_r.data_ptr<float>(); const float* N = normal_r.data_ptr<float>();
  const bool* hd = has_depth.data_ptr<bool>();
  at::Tensor g_depth = at::zeros_like(depth_r), g_normal = at::zeros_like(normal_r);
  float* gd = g_depth.data_ptr<float>(); float* gn = g_normal.data_ptr<float>();
  const float ffx = float(fx), ffy = float(fy), fcx = float(cx), fcy = float(cy);
  const float eps = 1e-12f, scale = 1.0f / float(n);
  auto point = [&](int u, int v, float* P) {
    const float z = d[size_t(v) * W + u];
    P[0] = (float(u) - fcx) / ffx * z; P[1] = (float(v) - fcy) / ffy * z; P[2] = z;
  };
  std::vector<uint8_t> ok(n, 0);
  // a pixel's 1 − n·n̂ and its ∂/∂a, ∂/∂b, written (and read) where ok
  auto term_b = uninit<float>(n), ga_b = uninit<float>(grad ? 3 * n : 0), gb_b = uninit<float>(grad ? 3 * n : 0);
  float *term = term_b.get(), *ga = ga_b.get(), *gb = gb_b.get();
  const int blocks = (H + TASK_ROWS - 1) / TASK_ROWS;
  for_items(blocks, int64_t(n), [&](int64_t i) {
    const int v0 = std::max(1, int(i) * TASK_ROWS), v1 = std::min(H - 1, int(i + 1) * TASK_ROWS);
    for (int v = v0; v < v1; ++v)
      for (int u = 1; u + 1 < W; ++u) {
        const size_t p = size_t(v) * W + u;
        if (!(hd[p] && d[p] > 0.0f && d[p + 1] > 0.0f && d[p - 1] > 0.0f && d[p + W] > 0.0f && d[p - W] > 0.0f)) continue;
        ok[p] = 1;
        float Pr[3], Pl[3], Pd[3], Pu[3], Pc[3];
        point(u + 1, v, Pr); point(u - 1, v, Pl); point(u, v + 1, Pd); point(u, v - 1, Pu); point(u, v, Pc);
        const float a[3] = {Pr[0] - Pl[0], Pr[1] - Pl[1], Pr[2] - Pl[2]};
        const float b[3] = {Pd[0] - Pu[0], Pd[1] - Pu[1], Pd[2] - Pu[2]};
        const float c[3] = {a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]};
        const float cl = std::sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]), cn = std::max(cl, eps);
        float nv[3] = {c[0] / cn, c[1] / cn, c[2] / cn};
        const float sgn = (nv[0] * Pc[0] + nv[1] * Pc[1] + nv[2] * Pc[2]) > 0.0f ? -1.0f : 1.0f;
        nv[0] = sgn * nv[0]; nv[1] = sgn * nv[1]; nv[2] = sgn * nv[2];
        const float* q = N + 3 * p;
        const float ql = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]), qn = std::max(ql, eps);
        const float r[3] = {q[0] / qn, q[1] / qn, q[2] / qn};
        term[p] = 1.0f - (nv[0] * r[0] + nv[1] * r[1] + nv[2] * r[2]);
        if (!grad) continue;
        // ∂/∂n̂_r = −n·scale, through q/max(|q|, ε)
        const float g_r[3] = {-nv[0] * scale, -nv[1] * scale, -nv[2] * scale};
        const float rg = ql > eps ? r[0] * g_r[0] + r[1] * g_r[1] + r[2] * g_r[2] : 0.0f;
        for (int k = 0; k < 3; ++k) gn[3 * p + k] = (g_r[k] - r[k] * rg) / qn;
        // ∂/∂n = −n̂_r·scale, through sgn·c/max(|c|, ε), then c = a × b
        const float g_n[3] = {-r[0] * scale * sgn, -r[1] * scale * sgn, -r[2] * scale * sgn};
        const float ch[3] = {c[0] / cn, c[1] / cn, c[2] / cn};
        const float cg = cl > eps ? ch[0] * g_n[0] + ch[1] * g_n[1] + ch[2] * g_n[2] : 0.0f;
        const float g_c[3] = {(g_n[0] - ch[0] * cg) / cn, (g_n[1] - ch[1] * cg) / cn, (g_n[2] - ch[2] * cg) / cn};
        float* A = ga + 3 * p; float* Bv = gb + 3 * p;
        A[0] = b[1] * g_c[2] - b[2] * g_c[1]; A[1] = b[2] * g_c[0] - b[0] * g_c[2]; A[2] = b[0] * g_c[1] - b[1] * g_c[0];
        Bv[0] = g_c[1] * a[2] - g_c[2] * a[1]; Bv[1] = g_c[2] * a[0] - g_c[0] * a[2]; Bv[2] = g_c[0] * a[1] - g_c[1] * a[0];
      }
  });
  double total = 0.0;
  for (size_t p = 0; p < n; ++p)
    if (ok[p]) total += double(term[p]);
  if (grad)
    for_items(blocks, int64_t(n), [&](int64_t i) {
      const int v0 = int(i) * TASK_ROWS, v1 = std::min(H, int(i + 1) * TASK_ROWS);
      for (int v = v0; v < v1; ++v)
        for (int u = 0; u < W; ++u) {
          const size_t p = size_t(v) * W + u;
          float g[3] = {0.0f, 0.0f, 0.0f};  // ∂/∂P of this pixel's back-projected point
          if (v > 0 && ok[p - W]) for (int k = 0; k < 3; ++k) g[k] += gb[3 * (p - W) + k];
          if (u > 0 && ok[p - 1]) for (int k = 0; k < 3; ++k) g[k] += ga[3 * (p - 1) + k];
          if (u + 1 < W && ok[p + 1]) for (int k = 0; k < 3; ++k) g[k] -= ga[3 * (p + 1) + k];
          if (v + 1 < H && ok[p + W]) for (int k = 0; k < 3; ++k) g[k] -= gb[3 * (p + W) + k];
          gd[p] = g[0] * ((float(u) - fcx) / ffx) + g[1] * ((float(v) - fcy) / ffy) + g[2];
        }
    });
  at::Tensor out = at::empty({}, depth_r.options());
  out.data_ptr<float>()[0] = float(total / double(n));
  return {out, g_depth, g_normal};
}

// The mapping loss L_m = (1−w)·L1 + w·(1−SSIM) + w_d·L_D + w_n·L_n of one view (slam/losses.py mapping_loss,
// whose torch code is its reference), value and gradients in the rendered colour, depth and normal in one call:
// the ~20 small torch operations and autograd nodes it replaces cost about as much as the arithmetic at
// 160×120. L_D counts pixels with depth whose rendered opacity exceeds 1e-3 (has_depth, which L_n uses too).
// Sums are doubles in pixel order; the per-pixel passes run in blocks on the kernel's threads. Returns
// {L_m, ∂/∂color_r, ∂/∂depth_r, ∂/∂normal_r}.
std::vector<at::Tensor> mapping_loss(at::Tensor color_r, at::Tensor depth_r, at::Tensor normal_r, at::Tensor opacity_r,
                                     at::Tensor color, at::Tensor depth, at::Tensor window, double c1, double c2,
                                     double fx, double fy, double cx, double cy, double ssim_weight,
                                     double depth_weight, double normal_weight, bool grad) {
  color_r = color_r.contiguous(); depth_r = depth_r.contiguous(); opacity_r = opacity_r.contiguous();
  color = color.contiguous(); depth = depth.contiguous();
  const size_t n = size_t(depth_r.numel());
  const float* cr = color_r.data_ptr<float>(); const float* c = color.data_ptr<float>();
  const float* dr = depth_r.data_ptr<float>(); const float* d = depth.data_ptr<float>();
  const float* op = opacity_r.data_ptr<float>();
  at::Tensor has_depth = at::empty(depth_r.sizes(), depth_r.options().dtype(at::kBool));
  bool* hd = has_depth.data_ptr<bool>();
  for_blocks(int64_t(n), [&](int64_t, int64_t p0, int64_t p1) {
    for (int64_t p = p0; p < p1; ++p) hd[p] = d[p] > 0.0f && op[p] > 1e-3f;
  });
  const auto s = ssim(color_r, color, window, c1, c2, grad);
  const auto nl = normal_loss(depth_r, normal_r, has_depth, fx, fy, cx, cy, grad);
  const float w = float(ssim_weight), wd = float(depth_weight), wn = float(normal_weight);
  const float gc_l1 = (1.0f - w) / float(3 * n), gd_l1 = wd / float(n);
  auto sgn = [](float x) { return x > 0.0f ? 1.0f : x < 0.0f ? -1.0f : x; };  // NaN stays NaN, as torch's sign
  at::Tensor g_color = grad ? at::empty_like(color_r) : at::Tensor();
  at::Tensor g_depth = grad ? at::empty_like(depth_r) : at::Tensor();
  double l1 = 0.0, ld = 0.0;
  for (size_t i = 0; i < 3 * n; ++i) l1 += double(std::fabs(cr[i] - c[i]));
  for (size_t p = 0; p < n; ++p) ld += hd[p] ? double(std::fabs(dr[p] - d[p])) : 0.0;
  if (grad) {
    const float* gs = s[1].data_ptr<float>(); const float* gnd = nl[1].data_ptr<float>();
    float* gc = g_color.data_ptr<float>(); float* gd = g_depth.data_ptr<float>();
    for_blocks(int64_t(n), [&](int64_t, int64_t p0, int64_t p1) {
      for (int64_t i = 3 * p0; i < 3 * p1; ++i) gc[i] = gc_l1 * sgn(cr[i] - c[i]) - w * gs[i];
      for (int64_t p = p0; p < p1; ++p) gd[p] = gd_l1 * sgn(hd[p] ? dr[p] - d[p] : 0.0f) + wn * gnd[p];
    });
  }
  const double value = double(1.0f - w) * (l1 / double(3 * n)) + double(w) * (1.0 - double(s[0].item<float>()))
                       + double(wd) * (ld / double(n)) + double(wn) * double(nl[0].item<float>());
  at::Tensor out = at::empty({}, depth_r.options());
  out.data_ptr<float>()[0] = float(value);
  return {out, g_color, g_depth, grad ? nl[2] * wn : at::Tensor()};
}

// One Adam step of the back-end's map (slam/gaussian_map.py adam_step, whose torch code is its reference):
// a row takes the step when some parameter's gradient is nonzero there and every one is finite; each row
// counts its own steps, so its bias corrections are its own. One pass over the rows, torch's float32
// operations in torch's order (b^t by double products in a fixed order, not libm's pow, which differs
// between CPUs), replacing ~15 gathers and scatters per parameter. params, grads, m, v: per parameter (N, d) float32 (opacities (N,)), updated in
// place with steps (N,). Returns the number of rows stepped.
int64_t sparse_adam(std::vector<at::Tensor> params, std::vector<at::Tensor> grads, std::vector<at::Tensor> m,
                    std::vector<at::Tensor> v, at::Tensor steps, std::vector<double> lrs, double b1, double b2,
                    double eps) {
  const size_t P = params.size();
  const int64_t N = steps.size(0);
  std::vector<float*> pp(P), mp(P), vp(P);
  std::vector<const float*> gp(P);
  std::vector<int64_t> width(P);
  for (size_t i = 0; i < P; ++i) {
    TORCH_CHECK(params[i].is_contiguous() && grads[i].is_contiguous() && m[i].is_contiguous() && v[i].is_contiguous(),
                "sparse_adam: contiguous tensors only");
    width[i] = N ? params[i].numel() / N : 0;
    pp[i] = params[i].data_ptr<float>(); mp[i] = m[i].data_ptr<float>(); vp[i] = v[i].data_ptr<float>();
    gp[i] = grads[i].data_ptr<float>();
  }
  float* st = steps.data_ptr<float>();
  const float fb1 = float(b1), fb2 = float(b2), fc1 = float(1.0 - b1), fc2 = float(1.0 - b2), feps = float(eps);
  int64_t stepped = 0;
  for (int64_t r = 0; r < N; ++r) {
    bool touched = false, finite = true;
    for (size_t i = 0; i < P; ++i)
      for (int64_t k = 0; k < width[i]; ++k) {
        const float g = gp[i][r * width[i] + k];
        touched = touched || g != 0.0f;
        finite = finite && std::isfinite(g);
      }
    if (!touched || !finite) continue;
    ++stepped;
    const float t = st[r] + 1.0f;
    st[r] = t;
    double p1 = 1.0, p2 = 1.0, q1 = b1, q2 = b2;  // b^t by squaring (t is a small whole number)
    for (int64_t e = int64_t(t); e > 0; e >>= 1) {
      if (e & 1) { p1 *= q1; p2 *= q2; }
      q1 *= q1; q2 *= q2;
    }
    const float bias1 = 1.0f - float(p1), bias2 = 1.0f - float(p2);
    for (size_t i = 0; i < P; ++i) {
      const float lr = float(lrs[i]);
      for (int64_t k = 0; k < width[i]; ++k) {
        const int64_t j = r * width[i] + k;
        const float g = gp[i][j];
        const float mj = mp[i][j] * fb1 + fc1 * g, vj = vp[i][j] * fb2 + (fc2 * g) * g;
        mp[i][j] = mj; vp[i][j] = vj;
        pp[i][j] = pp[i][j] - (lr * (mj / bias1)) / (std::sqrt(vj / bias2) + feps);
      }
    }
  }
  return stepped;
}

std::string simd() { return kSimd; }

#if defined(GSLOG_FUSED)
std::string arith() { return "fused"; }
#else
std::string arith() { return "exact"; }
#endif

std::vector<double> phase_ms() { return std::vector<double>(g_phase_ms, g_phase_ms + 5); }

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("prepare", &prepare, "per-splat rotation and support log of a tracker's renders (forward/backward's prepared)");
  m.def("forward", &forward, "2DGS raster forward (CPU)");
  m.def("backward", &backward, "2DGS raster backward (CPU)");
  m.def("cull", &cull, "indices of the splats whose support meets the image grown by a margin (tracking's subset)");
  m.def("tracking_loss", &tracking_loss, "the tracking loss and its gradients (slam/losses.py tracking_residual)");
  m.def("tracking_curvature", &tracking_curvature, "Gauss-Newton curvature of the tracking loss (slam/tracking.py)");
  m.def("ssim", &ssim, "mean SSIM of two (H,W,3) images and its gradient in the first (slam/losses.py ssim)");
  m.def("mapping_loss", &mapping_loss, "the mapping loss of one view and its gradients (slam/losses.py mapping_loss)");
  m.def("normal_loss", &normal_loss, "the depth-normal consistency loss and its gradients (slam/losses.py mapping_loss)");
  m.def("sparse_adam", &sparse_adam, "one Adam step on the map rows with a finite nonzero gradient (slam/gaussian_map.py)");
  m.def("simd", &simd, "the SIMD path compiled in");
  m.def("arith", &arith, "exact (unfused, divisions: the same bits on every path) or fused (FMA, reciprocal estimates)");
  m.def("set_threads", &set_threads, "threads of the kernel's own pool (0: torch's intra-op count)");
  m.def("phase_ms", &phase_ms, "ms of the last call's projection, binning, raster forward, raster backward, splat backward");
}
