// y (M, N) f32 = x (M, K) f32 . (q (N, K) int8 * s (N) f32)^T: the int8 weight-only matmul
// of the student's decode steps (cotdrive_jax/lm/int8.py builds, loads and calls it).
//
// Why a kernel of our own: XLA:CPU runs an int8 dot as Eigen's generic contraction and
// lowers a (1, K) x (K, N) int8 or bf16 dot to a scalar loop (~0.5 GB/s of weights, 40x
// slower than its f32 GEMV), and it materialises a dequantised f32 copy of a converted
// weight before every dot. Decode at batch 1-16 reads every weight once per token, so it
// is bound by the bytes of weights: int8 reads 4x fewer than f32. Here each weight is
// loaded once per call as 8 int8 lanes, widened to f32 in registers and used for up to 4
// activation rows (FMA into f32 accumulators), so nothing but the int8 weights streams
// from memory. Accumulation is f32 in the order k = 0, 8, 16, ... per lane, then the 8
// lanes: results match a float32 matmul of the dequantised weights to rounding.
//
// Built with -mavx2 -mfma; the Python side loads it only on a CPU that reports both.
// Threads: the output channels are split over XLA's own intra-op pool (the FFI
// ThreadPool), so the kernel uses exactly the cores XLA was given.

#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

inline float HorizontalSum(__m256 v) {
  __m128 lo = _mm256_castps256_ps128(v);
  __m128 hi = _mm256_extractf128_ps(v, 1);
  lo = _mm_add_ps(lo, hi);
  lo = _mm_add_ps(lo, _mm_movehl_ps(lo, lo));
  lo = _mm_add_ss(lo, _mm_shuffle_ps(lo, lo, 1));
  return _mm_cvtss_f32(lo);
}

inline __m256 LoadWeights(const int8_t* p) {
  __m128i bytes = _mm_loadl_epi64(reinterpret_cast<const __m128i*>(p));
  return _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(bytes));
}

// MR activation rows x NR output channels; K is a multiple of 8. The next tile's rows
// (NR * K bytes ahead) are prefetched a cache line at a time: at 1-4 rows the loop is bound
// by memory latency, and the hardware prefetcher alone left a core at ~5.5 GB/s (measured
// here: 7-11 GB/s with it).
template <int MR, int NR>
inline void Tile(const float* x, const int8_t* q, const float* s, float* y, int64_t K,
                 int64_t N) {
  __m256 acc[MR][NR];
  for (int i = 0; i < MR; ++i)
    for (int j = 0; j < NR; ++j) acc[i][j] = _mm256_setzero_ps();
  const int64_t ahead = NR * K;
  for (int64_t k = 0; k < K; k += 8) {
    if ((k & 63) == 0) {
      for (int j = 0; j < NR; ++j)
        _mm_prefetch(reinterpret_cast<const char*>(q + j * K + k + ahead), _MM_HINT_T0);
    }
    __m256 w[NR];
    for (int j = 0; j < NR; ++j) w[j] = LoadWeights(q + j * K + k);
    for (int i = 0; i < MR; ++i) {
      __m256 xv = _mm256_loadu_ps(x + i * K + k);
      for (int j = 0; j < NR; ++j) acc[i][j] = _mm256_fmadd_ps(xv, w[j], acc[i][j]);
    }
  }
  for (int i = 0; i < MR; ++i)
    for (int j = 0; j < NR; ++j) y[i * N + j] = HorizontalSum(acc[i][j]) * s[j];
}

template <int NR>
inline void Rows(const float* x, const int8_t* q, const float* s, float* y, int64_t M,
                 int64_t K, int64_t N) {
  int64_t m = 0;
  for (; m + 4 <= M; m += 4) Tile<4, NR>(x + m * K, q, s, y + m * N, K, N);
  switch (M - m) {
    case 3: Tile<3, NR>(x + m * K, q, s, y + m * N, K, N); break;
    case 2: Tile<2, NR>(x + m * K, q, s, y + m * N, K, N); break;
    case 1: Tile<1, NR>(x + m * K, q, s, y + m * N, K, N); break;
    default: break;
  }
}

// Output channels [n0, n1) for every row. 4 rows x 3 channels: 12 accumulators + 3
// weights + 1 activation = the 16 ymm registers (fastest of 4x2, 4x3, 2x4 at 16 rows:
// ~60 GFLOP/s a core); fewer rows: 4 channels at a time.
void Channels(const float* x, const int8_t* q, const float* s, float* y, int64_t M,
              int64_t K, int64_t N, int64_t n0, int64_t n1) {
  int64_t n = n0;
  if (M >= 4) {
    for (; n + 3 <= n1; n += 3) Rows<3>(x, q + n * K, s + n, y + n, M, K, N);
  } else {
    for (; n + 4 <= n1; n += 4) Rows<4>(x, q + n * K, s + n, y + n, M, K, N);
  }
  for (; n < n1; ++n) Rows<1>(x, q + n * K, s + n, y + n, M, K, N);
}

// Chunks of output channels claimed from a shared counter by the caller and by the tasks
// it puts on XLA's pool. Why not a fixed split: the caller is itself a pool thread, Eigen
// queues its tasks on the caller's own queue, and a sleeping peer may take one only after
// the caller has finished its share (measured: +2.7 ms late on a 5 ms call). With a shared
// counter a late task finds nothing left and the caller never waits on it. The state is
// shared_ptr-owned, so a task that starts after the call returned touches nothing freed.
struct Progress {
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> done{0};
};

ffi::Error Int8MatmulImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x,
                          ffi::Buffer<ffi::S8> q, ffi::Buffer<ffi::F32> s,
                          ffi::ResultBuffer<ffi::F32> y) {
  auto qd = q.dimensions();
  auto xd = x.dimensions();
  if (qd.size() != 2 || xd.size() < 1 || s.dimensions().size() != 1) {
    return ffi::Error::InvalidArgument("int8_matmul: x (..., K), q (N, K), s (N)");
  }
  const int64_t N = qd[0], K = qd[1];
  if (xd.back() != K || s.dimensions()[0] != N || K % 8 != 0) {
    return ffi::Error::InvalidArgument("int8_matmul: shapes disagree or K % 8 != 0");
  }
  const int64_t M = x.element_count() / K;
  const float* xp = x.typed_data();
  const int8_t* qp = q.typed_data();
  const float* sp = s.typed_data();
  float* yp = y->typed_data();

  // Rows go in blocks of ROW_BLOCK (a block's activations, <= 64 x K floats, stay in L2
  // while every channel of a chunk passes over them); work items are (row block, channel
  // chunk) pairs. Threads: at least ~64k multiply-adds each, so tiny layers stay on one.
  constexpr int64_t ROW_BLOCK = 64;
  const int64_t row_blocks = (M + ROW_BLOCK - 1) / ROW_BLOCK;
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  const int64_t parts = std::min<int64_t>(threads, std::max<int64_t>(1, M * N * K / 65536));
  // ~4 chunks a thread, in multiples of 12 channels (whole 3- and 4-channel tiles).
  const int64_t per_block = std::max<int64_t>(1, (4 * parts + row_blocks - 1) / row_blocks);
  const int64_t chunk = std::max<int64_t>(12, (N + per_block - 1) / per_block / 12 * 12);
  const int64_t chunks = (N + chunk - 1) / chunk;
  const int64_t items = row_blocks * chunks;
  auto progress = std::make_shared<Progress>();
  auto work = [=] {
    for (;;) {
      const int64_t i = progress->next.fetch_add(1, std::memory_order_relaxed);
      if (i >= items) return;
      const int64_t m0 = (i / chunks) * ROW_BLOCK, c = i % chunks;
      Channels(xp + m0 * K, qp, sp, yp + m0 * N, std::min(ROW_BLOCK, M - m0), K, N,
               c * chunk, std::min(N, (c + 1) * chunk));
      progress->done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t p = 1; p < parts && p < items; ++p) pool.Schedule([work] { work(); });
  work();
  while (progress->done.load(std::memory_order_acquire) < items) std::this_thread::yield();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(CotdriveInt8Matmul, Int8MatmulImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S8>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
