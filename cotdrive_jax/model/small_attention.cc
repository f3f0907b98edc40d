// Masked multi-head attention over a few tokens per row, forward and backward, float32:
// the agent attention of the interaction encoder (9 agents x 8 heads of 8 channels per
// history frame) and the cross-modal attention (cotdrive_jax/model/attention_kernel.py
// builds, loads and calls it; layers.masked_attention decides when).
//
// Why a kernel of our own: per frame the work is 8 heads of 9x9x8 products, ~10k
// multiply-adds. XLA:CPU runs each of the attention's dots as thousands of tiny batched
// GEMMs and its softmax as a reduction over a minor axis of 9, with transposes between
// them, ~15 ms per layer for a batch of 128 on one core (bench/forecaster_profile.py),
// for work that takes well under 1 ms. Here one pass per (row, head) keeps the head's
// keys and values in registers and L1: logits 8 keys at a time (8 lanes), mask, softmax
// with a polynomial exp, the weighted sum of values 8 channels at a time.
//
// Layouts (row-major): q (R, Nq, H, D), k and v (R, Nk, H, D), mask (R, Nk) bool,
// out (R, Nq, H, D); the softmax weights p, kept for the backward pass, are (R, H, Nq, Nk),
// or (R, Nq, Nk, 8) with 8 heads (the heads-in-lanes path below). D % 8 == 0, Nk <= MAX_KEYS. A query whose keys are
// all masked gets p = 0 and out = 0; masked keys get p exactly 0 (as the XLA formulation).
// Backward: dL = p * (dP - rowsum(p * dP)) / sqrt(D) with dP = dO V^T, dQ = dL K,
// dK = dL^T Q, dV = p^T dO.
//
// Built with -mavx2 -mfma; the Python side loads it only on a CPU that reports both.
// Threads: blocks of rows are claimed from a shared counter by the caller and the tasks
// it puts on XLA's intra-op pool (the FFI ThreadPool), as in lm/int8_matmul.cc.

#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t MAX_KEYS = 64;
constexpr int64_t MAX_KEY_BLOCKS = MAX_KEYS / 8;

// exp on 8 lanes: Cephes' expf (range reduction by ln 2, degree-5 polynomial), relative
// error ~1e-7 over the float range; inputs below -87.3 give 0 (masked lanes use -1e30).
inline __m256 Exp(__m256 x) {
  const __m256 hi = _mm256_set1_ps(88.3762626647949f);
  const __m256 lo = _mm256_set1_ps(-88.3762626647949f);
  const __m256 below = _mm256_cmp_ps(x, _mm256_set1_ps(-87.3f), _CMP_LT_OQ);
  x = _mm256_min_ps(_mm256_max_ps(x, lo), hi);
  __m256 fx = _mm256_fmadd_ps(x, _mm256_set1_ps(1.44269504088896341f), _mm256_set1_ps(0.5f));
  fx = _mm256_floor_ps(fx);
  x = _mm256_fnmadd_ps(fx, _mm256_set1_ps(0.693359375f), x);
  x = _mm256_fnmadd_ps(fx, _mm256_set1_ps(-2.12194440e-4f), x);
  __m256 y = _mm256_set1_ps(1.9875691500E-4f);
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.3981999507E-3f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(8.3334519073E-3f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(4.1665795894E-2f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.6666665459E-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(5.0000001201E-1f));
  const __m256 xx = _mm256_mul_ps(x, x);
  y = _mm256_fmadd_ps(y, xx, _mm256_add_ps(x, _mm256_set1_ps(1.0f)));
  __m256i e = _mm256_add_epi32(_mm256_cvttps_epi32(fx), _mm256_set1_epi32(127));
  const __m256 pow2 = _mm256_castsi256_ps(_mm256_slli_epi32(e, 23));
  return _mm256_andnot_ps(below, _mm256_mul_ps(y, pow2));
}

inline float HorizontalSum(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
  return _mm_cvtss_f32(s);
}

inline float HorizontalMax(__m256 v) {
  __m128 s = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_max_ps(s, _mm_movehl_ps(s, s));
  s = _mm_max_ss(s, _mm_shuffle_ps(s, s, 1));
  return _mm_cvtss_f32(s);
}

struct Shape {
  int64_t R, Nq, Nk, H, D;
  int64_t QRow() const { return Nq * H * D; }  // floats per row of q / out
  int64_t KRow() const { return Nk * H * D; }  // floats per row of k / v
  int64_t PRow() const { return H * Nq * Nk; }
};

// The key-side block of one (row, head): x[k, h, :] transposed to xt[d][k] (keys padded
// with zeros to a multiple of 8), so that a query's logits are D broadcast-FMAs per 8 keys.
inline void Transpose(const float* x, const Shape& s, int64_t h, int64_t kb, float* xt) {
  const int64_t nkp = kb * 8;
  for (int64_t d = 0; d < s.D; ++d)
    for (int64_t j = 0; j < nkp; ++j)
      xt[d * nkp + j] = j < s.Nk ? x[(j * s.H + h) * s.D + d] : 0.0f;
}

// Lanes of key block b: all ones where the key is valid (and exists).
inline __m256 KeyLanes(const bool* mask, const Shape& s, int64_t b) {
  alignas(32) float m[8];
  for (int j = 0; j < 8; ++j) {
    const int64_t key = b * 8 + j;
    m[j] = (key < s.Nk && mask[key]) ? -1.0f : 0.0f;  // sign bit set = valid
  }
  return _mm256_cmp_ps(_mm256_load_ps(m), _mm256_setzero_ps(), _CMP_LT_OQ);
}

void ForwardRow(const float* q, const float* k, const float* v, const bool* mask,
                const Shape& s, float* out, float* p) {
  const int64_t kb = (s.Nk + 7) / 8, nkp = kb * 8;
  const float scale = 1.0f / std::sqrt(static_cast<float>(s.D));
  alignas(32) float kt[MAX_KEYS * 64];  // D <= 64 (checked by the caller)
  alignas(32) float pr[MAX_KEYS];
  __m256 valid[MAX_KEY_BLOCKS];
  for (int64_t b = 0; b < kb; ++b) valid[b] = KeyLanes(mask, s, b);
  const __m256 neg = _mm256_set1_ps(-1e30f);
  for (int64_t h = 0; h < s.H; ++h) {
    Transpose(k, s, h, kb, kt);
    for (int64_t i = 0; i < s.Nq; ++i) {
      const float* qi = q + (i * s.H + h) * s.D;
      __m256 logit[MAX_KEY_BLOCKS];
      __m256 mx = neg;
      for (int64_t b = 0; b < kb; ++b) {
        __m256 acc = _mm256_setzero_ps();
        for (int64_t d = 0; d < s.D; ++d)
          acc = _mm256_fmadd_ps(_mm256_set1_ps(qi[d]), _mm256_load_ps(kt + d * nkp + b * 8),
                                acc);
        logit[b] = _mm256_blendv_ps(neg, _mm256_mul_ps(acc, _mm256_set1_ps(scale)), valid[b]);
        mx = _mm256_max_ps(mx, logit[b]);
      }
      const float m = HorizontalMax(mx);
      float* prow = p + (h * s.Nq + i) * s.Nk;
      float* oi = out + (i * s.H + h) * s.D;
      if (m <= -1e29f) {  // every key masked: zero weights, zero output
        std::fill(prow, prow + s.Nk, 0.0f);
        std::fill(oi, oi + s.D, 0.0f);
        continue;
      }
      __m256 sum = _mm256_setzero_ps();
      const __m256 mv = _mm256_set1_ps(m);
      for (int64_t b = 0; b < kb; ++b) {
        logit[b] = _mm256_and_ps(Exp(_mm256_sub_ps(logit[b], mv)), valid[b]);
        sum = _mm256_add_ps(sum, logit[b]);
      }
      const __m256 inv = _mm256_set1_ps(1.0f / HorizontalSum(sum));
      for (int64_t b = 0; b < kb; ++b) _mm256_store_ps(pr + b * 8, _mm256_mul_ps(logit[b], inv));
      std::copy(pr, pr + s.Nk, prow);
      for (int64_t c = 0; c < s.D; c += 8) {
        __m256 acc = _mm256_setzero_ps();
        for (int64_t j = 0; j < s.Nk; ++j)
          acc = _mm256_fmadd_ps(_mm256_set1_ps(pr[j]),
                                _mm256_loadu_ps(v + (j * s.H + h) * s.D + c), acc);
        _mm256_storeu_ps(oi + c, acc);
      }
    }
  }
}

void BackwardRow(const float* q, const float* k, const float* v, const float* p,
                 const float* dout, const Shape& s, float* dq, float* dk, float* dv) {
  const int64_t kb = (s.Nk + 7) / 8, nkp = kb * 8;
  const float scale = 1.0f / std::sqrt(static_cast<float>(s.D));
  alignas(32) float vt[MAX_KEYS * 64];
  alignas(32) float pr[MAX_KEYS];
  alignas(32) float dl[MAX_KEYS];
  for (int64_t h = 0; h < s.H; ++h) {
    Transpose(v, s, h, kb, vt);
    for (int64_t j = 0; j < s.Nk; ++j) {
      std::fill(dk + (j * s.H + h) * s.D, dk + (j * s.H + h + 1) * s.D, 0.0f);
      std::fill(dv + (j * s.H + h) * s.D, dv + (j * s.H + h + 1) * s.D, 0.0f);
    }
    for (int64_t i = 0; i < s.Nq; ++i) {
      const float* prow = p + (h * s.Nq + i) * s.Nk;
      const float* doi = dout + (i * s.H + h) * s.D;
      const float* qi = q + (i * s.H + h) * s.D;
      std::fill(pr, pr + nkp, 0.0f);
      std::copy(prow, prow + s.Nk, pr);
      __m256 dp[MAX_KEY_BLOCKS];
      __m256 rs = _mm256_setzero_ps();
      for (int64_t b = 0; b < kb; ++b) {  // dP = dO V^T, 8 keys at a time
        __m256 acc = _mm256_setzero_ps();
        for (int64_t d = 0; d < s.D; ++d)
          acc = _mm256_fmadd_ps(_mm256_set1_ps(doi[d]), _mm256_load_ps(vt + d * nkp + b * 8),
                                acc);
        dp[b] = acc;
        rs = _mm256_fmadd_ps(_mm256_load_ps(pr + b * 8), acc, rs);
      }
      const __m256 r = _mm256_set1_ps(HorizontalSum(rs));
      const __m256 sc = _mm256_set1_ps(scale);
      for (int64_t b = 0; b < kb; ++b)
        _mm256_store_ps(dl + b * 8, _mm256_mul_ps(_mm256_mul_ps(_mm256_load_ps(pr + b * 8),
                                                                _mm256_sub_ps(dp[b], r)), sc));
      float* dqi = dq + (i * s.H + h) * s.D;
      for (int64_t c = 0; c < s.D; c += 8) {
        const __m256 qc = _mm256_loadu_ps(qi + c), dc = _mm256_loadu_ps(doi + c);
        __m256 acc = _mm256_setzero_ps();
        for (int64_t j = 0; j < s.Nk; ++j) {
          const int64_t at = (j * s.H + h) * s.D + c;
          const __m256 lj = _mm256_set1_ps(dl[j]);
          acc = _mm256_fmadd_ps(lj, _mm256_loadu_ps(k + at), acc);
          _mm256_storeu_ps(dk + at, _mm256_fmadd_ps(lj, qc, _mm256_loadu_ps(dk + at)));
          _mm256_storeu_ps(dv + at, _mm256_fmadd_ps(_mm256_set1_ps(pr[j]), dc,
                                                    _mm256_loadu_ps(dv + at)));
        }
        _mm256_storeu_ps(dqi + c, acc);
      }
    }
  }
}

// ---- Eight heads: heads in the 8 lanes (the forecaster's layers: 8 heads of 8 channels).
// Each token's (8 heads, D) block is transposed to (D, 8 heads) once, so that a query-key
// pair's 8 logits are D FMAs with no horizontal sums and no padded lanes, and the softmax
// over keys is lane-wise max / exp / sum over Nk vectors.

inline void Transpose8(__m256& r0, __m256& r1, __m256& r2, __m256& r3, __m256& r4, __m256& r5,
                       __m256& r6, __m256& r7) {
  const __m256 t0 = _mm256_unpacklo_ps(r0, r1), t1 = _mm256_unpackhi_ps(r0, r1);
  const __m256 t2 = _mm256_unpacklo_ps(r2, r3), t3 = _mm256_unpackhi_ps(r2, r3);
  const __m256 t4 = _mm256_unpacklo_ps(r4, r5), t5 = _mm256_unpackhi_ps(r4, r5);
  const __m256 t6 = _mm256_unpacklo_ps(r6, r7), t7 = _mm256_unpackhi_ps(r6, r7);
  const __m256 u0 = _mm256_shuffle_ps(t0, t2, 0x44), u1 = _mm256_shuffle_ps(t0, t2, 0xEE);
  const __m256 u2 = _mm256_shuffle_ps(t1, t3, 0x44), u3 = _mm256_shuffle_ps(t1, t3, 0xEE);
  const __m256 u4 = _mm256_shuffle_ps(t4, t6, 0x44), u5 = _mm256_shuffle_ps(t4, t6, 0xEE);
  const __m256 u6 = _mm256_shuffle_ps(t5, t7, 0x44), u7 = _mm256_shuffle_ps(t5, t7, 0xEE);
  r0 = _mm256_permute2f128_ps(u0, u4, 0x20);
  r1 = _mm256_permute2f128_ps(u1, u5, 0x20);
  r2 = _mm256_permute2f128_ps(u2, u6, 0x20);
  r3 = _mm256_permute2f128_ps(u3, u7, 0x20);
  r4 = _mm256_permute2f128_ps(u0, u4, 0x31);
  r5 = _mm256_permute2f128_ps(u1, u5, 0x31);
  r6 = _mm256_permute2f128_ps(u2, u6, 0x31);
  r7 = _mm256_permute2f128_ps(u3, u7, 0x31);
}

// One token x (8 heads, D) -> xt[d] = its channel d of the 8 heads.
inline void ToLanes(const float* x, int64_t D, __m256* xt) {
  for (int64_t c = 0; c < D; c += 8) {
    __m256 r[8];
    for (int h = 0; h < 8; ++h) r[h] = _mm256_loadu_ps(x + h * D + c);
    Transpose8(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7]);
    for (int i = 0; i < 8; ++i) xt[c + i] = r[i];
  }
}

inline void FromLanes(const __m256* xt, int64_t D, float* x) {
  for (int64_t c = 0; c < D; c += 8) {
    __m256 r[8];
    for (int i = 0; i < 8; ++i) r[i] = xt[c + i];
    Transpose8(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7]);
    for (int h = 0; h < 8; ++h) _mm256_storeu_ps(x + h * D + c, r[h]);
  }
}

// Per-thread scratch: tokens of one row in lanes form (q, k, v, and dO / dQ / dK / dV).
struct Lanes {
  std::vector<__m256> q, k, v, a, b, c, d, p;
  Lanes(const Shape& s)
      : q(s.Nq * s.D), k(s.Nk * s.D), v(s.Nk * s.D), a(s.Nq * s.D), b(s.Nq * s.D),
        c(s.Nk * s.D), d(s.Nk * s.D), p(s.Nk) {}
};

// p is stored as (R, Nq, Nk, 8 heads) on this path.
void ForwardRow8(const float* q, const float* k, const float* v, const bool* mask,
                 const Shape& s, float* out, float* p, Lanes& w) {
  const int64_t D = s.D, tok_q = 8 * D;
  const __m256 scale = _mm256_set1_ps(1.0f / std::sqrt(static_cast<float>(D)));
  const __m256 neg = _mm256_set1_ps(-1e30f);
  bool any = false;
  for (int64_t j = 0; j < s.Nk; ++j) any |= mask[j];
  if (!any) {  // every key masked: zero weights, zero output
    std::fill(p, p + s.Nq * s.Nk * 8, 0.0f);
    std::fill(out, out + s.Nq * tok_q, 0.0f);
    return;
  }
  for (int64_t j = 0; j < s.Nk; ++j) {
    ToLanes(k + j * tok_q, D, &w.k[j * D]);
    ToLanes(v + j * tok_q, D, &w.v[j * D]);
  }
  for (int64_t i = 0; i < s.Nq; ++i) {
    __m256* qi = &w.q[0];
    ToLanes(q + i * tok_q, D, qi);
    __m256* lg = &w.p[0];
    __m256 mx = neg;
    for (int64_t j = 0; j < s.Nk; ++j) {
      if (!mask[j]) {
        lg[j] = neg;
        continue;
      }
      const __m256* kj = &w.k[j * D];
      __m256 acc = _mm256_mul_ps(qi[0], kj[0]);
      for (int64_t d = 1; d < D; ++d) acc = _mm256_fmadd_ps(qi[d], kj[d], acc);
      lg[j] = _mm256_mul_ps(acc, scale);
      mx = _mm256_max_ps(mx, lg[j]);
    }
    __m256 sum = _mm256_setzero_ps();
    for (int64_t j = 0; j < s.Nk; ++j) {
      lg[j] = mask[j] ? Exp(_mm256_sub_ps(lg[j], mx)) : _mm256_setzero_ps();
      sum = _mm256_add_ps(sum, lg[j]);
    }
    const __m256 inv = _mm256_div_ps(_mm256_set1_ps(1.0f), sum);
    float* pi = p + i * s.Nk * 8;
    __m256* oi = &w.a[0];
    for (int64_t d = 0; d < D; ++d) oi[d] = _mm256_setzero_ps();
    for (int64_t j = 0; j < s.Nk; ++j) {
      const __m256 pj = _mm256_mul_ps(lg[j], inv);
      _mm256_storeu_ps(pi + j * 8, pj);
      if (!mask[j]) continue;
      const __m256* vj = &w.v[j * D];
      for (int64_t d = 0; d < D; ++d) oi[d] = _mm256_fmadd_ps(pj, vj[d], oi[d]);
    }
    FromLanes(oi, D, out + i * tok_q);
  }
}

void BackwardRow8(const float* q, const float* k, const float* v, const float* p,
                  const float* dout, const Shape& s, float* dq, float* dk, float* dv,
                  Lanes& w) {
  const int64_t D = s.D, tok_q = 8 * D;
  const __m256 scale = _mm256_set1_ps(1.0f / std::sqrt(static_cast<float>(D)));
  for (int64_t j = 0; j < s.Nk; ++j) {
    ToLanes(k + j * tok_q, D, &w.k[j * D]);
    ToLanes(v + j * tok_q, D, &w.v[j * D]);
  }
  std::fill(w.c.begin(), w.c.end(), _mm256_setzero_ps());
  std::fill(w.d.begin(), w.d.end(), _mm256_setzero_ps());
  __m256* dl = &w.p[0];
  for (int64_t i = 0; i < s.Nq; ++i) {
    __m256* qi = &w.q[0];
    __m256* doi = &w.a[0];
    __m256* dqi = &w.b[0];
    ToLanes(q + i * tok_q, D, qi);
    ToLanes(dout + i * tok_q, D, doi);
    const float* pi = p + i * s.Nk * 8;
    __m256 rs = _mm256_setzero_ps();
    for (int64_t j = 0; j < s.Nk; ++j) {  // dP = dO V^T, 8 heads at a time
      const __m256* vj = &w.v[j * D];
      __m256 acc = _mm256_mul_ps(doi[0], vj[0]);
      for (int64_t d = 1; d < D; ++d) acc = _mm256_fmadd_ps(doi[d], vj[d], acc);
      dl[j] = acc;
      rs = _mm256_fmadd_ps(_mm256_loadu_ps(pi + j * 8), acc, rs);
    }
    for (int64_t d = 0; d < D; ++d) dqi[d] = _mm256_setzero_ps();
    for (int64_t j = 0; j < s.Nk; ++j) {
      const __m256 pj = _mm256_loadu_ps(pi + j * 8);
      const __m256 lj = _mm256_mul_ps(_mm256_mul_ps(pj, _mm256_sub_ps(dl[j], rs)), scale);
      const __m256* kj = &w.k[j * D];
      __m256* dkj = &w.c[j * D];
      __m256* dvj = &w.d[j * D];
      for (int64_t d = 0; d < D; ++d) {
        dqi[d] = _mm256_fmadd_ps(lj, kj[d], dqi[d]);
        dkj[d] = _mm256_fmadd_ps(lj, qi[d], dkj[d]);
        dvj[d] = _mm256_fmadd_ps(pj, doi[d], dvj[d]);
      }
    }
    FromLanes(dqi, D, dq + i * tok_q);
  }
  for (int64_t j = 0; j < s.Nk; ++j) {
    FromLanes(&w.c[j * D], D, dk + j * tok_q);
    FromLanes(&w.d[j * D], D, dv + j * tok_q);
  }
}

struct Progress {
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> done{0};
};

// Runs fn(r0, r1) over blocks of rows on the caller and XLA's pool (see lm/int8_matmul.cc
// for why a shared counter rather than a fixed split). fn must stay valid until all blocks
// are done: the caller waits for every block, so a late task finds nothing left.
template <typename Fn>
void ParallelRows(ffi::ThreadPool& pool, int64_t rows, const Fn& fn) {
  constexpr int64_t BLOCK = 32;
  const int64_t items = (rows + BLOCK - 1) / BLOCK;
  const int64_t parts = std::min<int64_t>(std::max<int64_t>(1, pool.num_threads()), items);
  auto progress = std::make_shared<Progress>();
  auto work = [progress, items, rows, &fn] {
    for (;;) {
      const int64_t i = progress->next.fetch_add(1, std::memory_order_relaxed);
      if (i >= items) return;
      fn(i * BLOCK, std::min(rows, (i + 1) * BLOCK));
      progress->done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t t = 1; t < parts; ++t) pool.Schedule([work] { work(); });
  work();
  while (progress->done.load(std::memory_order_acquire) < items) std::this_thread::yield();
}

// Leading axes beyond the row axis (vmap's, with vmap_method="broadcast_all") fold into R.
Shape ShapeOf(ffi::Span<const int64_t> qd, ffi::Span<const int64_t> kd) {
  const size_t n = qd.size();
  if (n < 4 || kd.size() != n) return Shape{-1, 0, 0, 0, 0};
  int64_t rows = 1;
  for (size_t i = 0; i + 3 < n; ++i) rows *= qd[i];
  return Shape{rows, qd[n - 3], kd[n - 3], qd[n - 2], qd[n - 1]};
}

ffi::Error CheckShapes(const Shape& s, ffi::Span<const int64_t> qd,
                       ffi::Span<const int64_t> kd, int64_t k_count, int64_t mask_count) {
  if (s.R < 0 || kd[kd.size() - 2] != s.H || kd[kd.size() - 1] != s.D ||
      k_count != s.R * s.KRow())
    return ffi::Error::InvalidArgument(
        "small_attention: q (..., R, Nq, H, D), k/v (..., R, Nk, H, D)");
  if (s.D % 8 != 0 || s.D > 64 || s.Nk > MAX_KEYS || mask_count != s.R * s.Nk)
    return ffi::Error::InvalidArgument(
        "small_attention: needs D % 8 == 0, D <= 64, Nk <= 64, mask (..., R, Nk)");
  return ffi::Error::Success();
}

ffi::Error ForwardImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                       ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::PRED> mask,
                       ffi::ResultBuffer<ffi::F32> out, ffi::ResultBuffer<ffi::F32> p) {
  const Shape s = ShapeOf(q.dimensions(), k.dimensions());
  if (auto e = CheckShapes(s, q.dimensions(), k.dimensions(), k.element_count(),
                           mask.element_count());
      e.failure())
    return e;
  const float *qp = q.typed_data(), *kp = k.typed_data(), *vp = v.typed_data();
  const bool* mp = mask.typed_data();
  float *op = out->typed_data(), *pp = p->typed_data();
  ParallelRows(pool, s.R, [&](int64_t r0, int64_t r1) {
    if (s.H == 8) {
      Lanes w(s);
      for (int64_t r = r0; r < r1; ++r)
        ForwardRow8(qp + r * s.QRow(), kp + r * s.KRow(), vp + r * s.KRow(), mp + r * s.Nk,
                    s, op + r * s.QRow(), pp + r * s.PRow(), w);
      return;
    }
    for (int64_t r = r0; r < r1; ++r)
      ForwardRow(qp + r * s.QRow(), kp + r * s.KRow(), vp + r * s.KRow(), mp + r * s.Nk, s,
                 op + r * s.QRow(), pp + r * s.PRow());
  });
  return ffi::Error::Success();
}

ffi::Error BackwardImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q,
                        ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                        ffi::Buffer<ffi::F32> p, ffi::Buffer<ffi::F32> dout,
                        ffi::ResultBuffer<ffi::F32> dq, ffi::ResultBuffer<ffi::F32> dk,
                        ffi::ResultBuffer<ffi::F32> dv) {
  const Shape s = ShapeOf(q.dimensions(), k.dimensions());
  if (auto e = CheckShapes(s, q.dimensions(), k.dimensions(), k.element_count(), s.R * s.Nk);
      e.failure())
    return e;
  if (p.element_count() != s.R * s.PRow() || dout.element_count() != s.R * s.QRow())
    return ffi::Error::InvalidArgument("small_attention_bwd: p (R, H, Nq, Nk), dout as q");
  const float *qp = q.typed_data(), *kp = k.typed_data(), *vp = v.typed_data();
  const float *pp = p.typed_data(), *dop = dout.typed_data();
  float *dqp = dq->typed_data(), *dkp = dk->typed_data(), *dvp = dv->typed_data();
  ParallelRows(pool, s.R, [&](int64_t r0, int64_t r1) {
    if (s.H == 8) {
      Lanes w(s);
      for (int64_t r = r0; r < r1; ++r)
        BackwardRow8(qp + r * s.QRow(), kp + r * s.KRow(), vp + r * s.KRow(),
                     pp + r * s.PRow(), dop + r * s.QRow(), s, dqp + r * s.QRow(),
                     dkp + r * s.KRow(), dvp + r * s.KRow(), w);
      return;
    }
    for (int64_t r = r0; r < r1; ++r)
      BackwardRow(qp + r * s.QRow(), kp + r * s.KRow(), vp + r * s.KRow(), pp + r * s.PRow(),
                  dop + r * s.QRow(), s, dqp + r * s.QRow(), dkp + r * s.KRow(),
                  dvp + r * s.KRow());
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(CotdriveSmallAttentionFwd, ForwardImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(CotdriveSmallAttentionBwd, BackwardImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
