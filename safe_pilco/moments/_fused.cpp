// Fused CPU kernel of safe_pilco.moments.se._ExpBilinearSum's forward pass.
//
// For each pair (l, p) of the flattened inputs
//   U: (L, P, n, k), V: (L, P, m, k), s: (L, P, m), beta_a: (L, P, n), beta_b: (L, P, m),
//   M: (Pd, n, m) or (L, Pd, n, m) (applies to the pairs p < Pd) or an empty tensor,
// with Q[i, j] = exp(U[i] . V[j] + s[j]) and G = (beta_a beta_b^T - M) o Q, it computes
//   y = sum_ij G[i, j]                     (L, P)
//   jac_u = dy/dU = G V                    (L, P, n, k)   when need_u
//   jac_v = dy/dV = G^T U                  (L, P, m, k)   when need_v
//   col_sum = dy/ds = G^T 1                (L, P, m)      when need_s
//   jac_ba = dy/dbeta_a = Q beta_b         (L, P, n)      when need_ba
//   q_t_beta_a = dy/dbeta_b = Q^T beta_a   (L, P, m)      when need_bb
// (the ones not needed are returned as empty tensors), never storing an (n, m) block: the rows
// are taken in blocks of kRows, each block sweeps the columns in chunks of kChunk that stay in L1
// (exponent, exp, then every accumulation), row by row.
//
// Work split: the L * P * n rows, in (pair, row) order, are cut into one contiguous range per
// thread (at::parallel_for, so torch.get_num_threads() is respected). A pair wholly inside a range
// accumulates its column sums straight into the outputs; a pair cut between ranges accumulates
// into per-range buffers that are added up after the parallel section.
//
// Build flags (see fused.py): -O3 -fno-math-errno -fno-trapping-math -fassociative-math
// -fno-signed-zeros -ffp-contract=fast (vectorised reductions and libmvec exp; no -ffast-math,
// which would assume finite values and, linked into a shared library by gcc < 13, set
// flush-to-zero for the whole process), plus -mavx2 -mfma when the CPU has them, which selects
// the kernel's own float64 exp (exp4 below). The summation order differs from the torch path's,
// so results agree to rounding (~1e-15 relative), not bit for bit, and depend on the thread count.

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <tuple>
#include <vector>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define SAFE_PILCO_AVX2_EXP 1
#endif

#if defined(__x86_64__) && defined(__GLIBC__) && !defined(SAFE_PILCO_NO_LIBMVEC)
// glibc's math.h only declares its vector variants (libmvec: _ZGVdN8v_expf, ...) under
// -ffast-math; declaring them here lets gcc vectorise the exp loops with finite-math left off.
extern "C" __attribute__((simd("notinbranch"))) double exp(double) noexcept;
extern "C" __attribute__((simd("notinbranch"))) float expf(float) noexcept;
#endif

namespace {

// Columns per chunk: the exponent/exp buffers, the chunk of V^T and the column accumulators of
// the chunk stay in L1 while a block of kRows rows sweeps it.
#ifndef SAFE_PILCO_CHUNK
#define SAFE_PILCO_CHUNK 128
#endif
#ifndef SAFE_PILCO_ROWS
#define SAFE_PILCO_ROWS 8
#endif
constexpr int64_t kChunk = SAFE_PILCO_CHUNK;
constexpr int64_t kRows = SAFE_PILCO_ROWS;
static_assert(kChunk > 0 && kChunk % 8 == 0, "exp_inplace rounds a chunk up to whole vectors");
static_assert(kRows > 0, "kRows");
// Independent partial sums of a row reduction.
constexpr int kLanes = 16;

template <typename scalar_t>
struct PairData {
  const scalar_t* u;   // (n, k)
  const scalar_t* vt;  // (k, m) V transposed
  const scalar_t* s;   // (m,)
  const scalar_t* ba;  // (n,)
  const scalar_t* bb;  // (m,)
  const scalar_t* M;   // (n, m) or nullptr
  scalar_t* jac_u;     // (n, k) or nullptr
  scalar_t* jac_ba;    // (n,) or nullptr
};

// Column accumulators of one pair (each nullptr when not needed).
template <typename scalar_t>
struct ColumnAcc {
  scalar_t* col;  // (m,) sum_i G[i, j]
  scalar_t* qtb;  // (m,) sum_i beta_a[i] Q[i, j]
  scalar_t* jvt;  // (k, m) sum_i G[i, j] U[i, :] (transposed)
};

#ifdef SAFE_PILCO_AVX2_EXP
// exp of 4 doubles, within 1 ulp of glibc's exp (and ~20% faster than libmvec's here, for the
// short dependency chains). x = k ln2 + r, |r| <= ln2/2, with k rounded by the "magic number"
// 1.5 2^52 (the integer k then sits in the low mantissa bits); exp(r) = 1 + r + r^2 q(r), q of
// degree 11 (Taylor, error < 2e-18) in Estrin's scheme; 2^k added to the exponent bits. Inputs
// with |x| > 708 or NaN (results subnormal, 0 or inf) take a slow path that scales by two
// factors 2^(k/2) 2^(k - k/2).
inline __m256d exp_r_poly(__m256d r) {  // exp(r) for |r| <= ln2/2 (or a little more)
#define SP_C(v) _mm256_set1_pd(v)
  const __m256d r2 = _mm256_mul_pd(r, r), r4 = _mm256_mul_pd(r2, r2), r8 = _mm256_mul_pd(r4, r4);
  const __m256d a1 = _mm256_fmadd_pd(r, SP_C(1.0 / 6), SP_C(0.5));
  const __m256d a2 = _mm256_fmadd_pd(r, SP_C(1.0 / 120), SP_C(1.0 / 24));
  const __m256d a3 = _mm256_fmadd_pd(r, SP_C(1.0 / 5040), SP_C(1.0 / 720));
  const __m256d a4 = _mm256_fmadd_pd(r, SP_C(1.0 / 362880), SP_C(1.0 / 40320));
  const __m256d a5 = _mm256_fmadd_pd(r, SP_C(1.0 / 39916800), SP_C(1.0 / 3628800));
  const __m256d a6 = _mm256_fmadd_pd(r, SP_C(1.0 / 6227020800.0), SP_C(1.0 / 479001600));
  const __m256d b1 = _mm256_fmadd_pd(a2, r2, a1), b2 = _mm256_fmadd_pd(a4, r2, a3);
  const __m256d b3 = _mm256_fmadd_pd(a6, r2, a5);
  const __m256d q = _mm256_fmadd_pd(b3, r8, _mm256_fmadd_pd(b2, r4, b1));
  return _mm256_add_pd(_mm256_fmadd_pd(q, r2, r), SP_C(1.0));
#undef SP_C
}

inline __m256d exp4(__m256d x) {
  const __m256d log2e = _mm256_set1_pd(1.4426950408889634);
  const __m256d ln2_hi = _mm256_set1_pd(6.93147180369123816490e-01);
  const __m256d ln2_lo = _mm256_set1_pd(1.90821492927058770002e-10);
  const __m256d magic = _mm256_set1_pd(6755399441055744.0);  // 1.5 * 2^52
  const __m256d absx = _mm256_andnot_pd(_mm256_set1_pd(-0.0), x);
  const __m256d slow = _mm256_cmp_pd(absx, _mm256_set1_pd(708.0), _CMP_NLE_UQ);  // or NaN
  if (__builtin_expect(_mm256_movemask_pd(slow) == 0, 1)) {
    __m256d kb = _mm256_fmadd_pd(x, log2e, magic);
    __asm__("" : "+x"(kb));  // keep (x log2e + magic) - magic from being folded away
    const __m256d kd = _mm256_sub_pd(kb, magic);
    const __m256d r = _mm256_fnmadd_pd(kd, ln2_lo, _mm256_fnmadd_pd(kd, ln2_hi, x));
    const __m256i scale = _mm256_slli_epi64(_mm256_castpd_si256(kb), 52);
    return _mm256_castsi256_pd(_mm256_add_epi64(_mm256_castpd_si256(exp_r_poly(r)), scale));
  }
  const __m256d xc =
      _mm256_min_pd(_mm256_set1_pd(710.0), _mm256_max_pd(_mm256_set1_pd(-746.0), x));
  const __m256d kd = _mm256_round_pd(_mm256_mul_pd(xc, log2e),
                                     _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  const __m256d r = _mm256_fnmadd_pd(kd, ln2_lo, _mm256_fnmadd_pd(kd, ln2_hi, xc));
  const __m128i k = _mm256_cvtpd_epi32(kd);
  const __m128i k1 = _mm_srai_epi32(k, 1), k2 = _mm_sub_epi32(k, k1);
  const __m256i bias = _mm256_set1_epi64x(1023);
  const __m256d f1 = _mm256_castsi256_pd(
      _mm256_slli_epi64(_mm256_add_epi64(_mm256_cvtepi32_epi64(k1), bias), 52));
  const __m256d f2 = _mm256_castsi256_pd(
      _mm256_slli_epi64(_mm256_add_epi64(_mm256_cvtepi32_epi64(k2), bias), 52));
  __m256d half = _mm256_mul_pd(exp_r_poly(r), f1);
  __asm__("" : "+x"(half));  // no reassociation into p (f1 f2): f1 f2 itself may under/overflow
  const __m256d res = _mm256_mul_pd(half, f2);
  return _mm256_blendv_pd(res, x, _mm256_cmp_pd(x, x, _CMP_UNORD_Q));  // NaN stays NaN
}
#endif

// e[j] = exp(e[j]) for j < len; e has room for a multiple of 4 entries past len.
template <typename scalar_t>
inline void exp_inplace(scalar_t* __restrict e, int64_t len) {
  for (int64_t j = 0; j < len; ++j) e[j] = std::exp(e[j]);
}

#ifdef SAFE_PILCO_AVX2_EXP
template <>
inline void exp_inplace<double>(double* __restrict e, int64_t len) {
  for (int64_t j = 0; j < len; j += 4) _mm256_store_pd(e + j, exp4(_mm256_load_pd(e + j)));
}
#endif

// sum_{j < len} f(j) with kLanes independent partial sums: the loop vectorises and no single
// accumulator serialises it on the add latency.
template <typename scalar_t, typename F>
inline scalar_t lane_sum(int64_t len, F&& f) {
  scalar_t part[kLanes] = {};
  int64_t j = 0;
  for (; j + kLanes <= len; j += kLanes) {
    for (int q = 0; q < kLanes; ++q) part[q] += f(j + q);
  }
  scalar_t total = 0;
  for (; j < len; ++j) total += f(j);
  for (int q = 0; q < kLanes; ++q) total += part[q];
  return total;
}

// Rows [r0, r1) of one pair; returns their contribution to y. The rows are taken kRows at a
// time, and each column chunk is swept by all rows of the block before the next chunk, so the
// chunk's V^T, s, beta_b and column accumulators are reused from L1. K > 0: k known at compile
// time (register accumulation over k); K == 0: any k.
template <typename scalar_t, int K>
scalar_t process_rows(const PairData<scalar_t>& d, const ColumnAcc<scalar_t>& acc, int64_t k,
                      int64_t m, int64_t r0, int64_t r1) {
  alignas(64) scalar_t e[kChunk] = {};  // kChunk is a multiple of the vector width
  alignas(64) scalar_t g[kChunk];
  const int64_t kk = K > 0 ? K : k;
  const scalar_t* __restrict vt = d.vt;
  std::vector<scalar_t> ju(kRows * std::max<int64_t>(kk, 1));
  scalar_t y = 0;
  for (int64_t ib = r0; ib < r1; ib += kRows) {
    const int64_t nr = std::min<int64_t>(kRows, r1 - ib);
    std::fill(ju.begin(), ju.end(), scalar_t(0));
    scalar_t jba[kRows] = {};
    for (int64_t j0 = 0; j0 < m; j0 += kChunk) {
      const int64_t len = std::min(kChunk, m - j0);
      const scalar_t* __restrict sj = d.s + j0;
      const scalar_t* __restrict bbj = d.bb + j0;
      const scalar_t* __restrict vtj = vt + j0;
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t i = ib + r;
        const scalar_t* __restrict ui = d.u + i * kk;
        const scalar_t bai = d.ba[i];
        // Exponent U[i] . V[j] + s[j], then Q[i, j] = exp of it.
        if constexpr (K > 0) {
          scalar_t uc[K];
          for (int c = 0; c < K; ++c) uc[c] = ui[c];
          for (int64_t j = 0; j < len; ++j) {
            scalar_t a = sj[j];
#pragma GCC unroll 16
            for (int c = 0; c < K; ++c) a += uc[c] * vtj[c * m + j];
            e[j] = a;
          }
        } else {
          for (int64_t j = 0; j < len; ++j) e[j] = sj[j];
          for (int64_t c = 0; c < kk; ++c) {
            const scalar_t u = ui[c];
            const scalar_t* __restrict v = vtj + c * m;
            for (int64_t j = 0; j < len; ++j) e[j] += u * v[j];
          }
        }
        exp_inplace(e, len);
        // G = (beta_a beta_b - M) o Q, its row sum and (Q beta_b)[i].
        if (d.M) {
          const scalar_t* __restrict mj = d.M + i * m + j0;
          y += lane_sum<scalar_t>(len, [&](int64_t j) {
            const scalar_t gj = (bai * bbj[j] - mj[j]) * e[j];
            g[j] = gj;
            return gj;
          });
        } else {
          y += lane_sum<scalar_t>(len, [&](int64_t j) {
            const scalar_t gj = bai * bbj[j] * e[j];
            g[j] = gj;
            return gj;
          });
        }
        if (d.jac_ba) jba[r] += lane_sum<scalar_t>(len, [&](int64_t j) { return e[j] * bbj[j]; });
        if (acc.qtb) {
          scalar_t* __restrict q = acc.qtb + j0;
          for (int64_t j = 0; j < len; ++j) q[j] += bai * e[j];
        }
        if (acc.col) {
          scalar_t* __restrict cs = acc.col + j0;
          for (int64_t j = 0; j < len; ++j) cs[j] += g[j];
        }
        if (d.jac_u) {
          scalar_t* jur = ju.data() + r * kk;
          if constexpr (K > 0) {
            scalar_t a[K] = {};
            for (int64_t j = 0; j < len; ++j) {
              const scalar_t gj = g[j];
#pragma GCC unroll 16
              for (int c = 0; c < K; ++c) a[c] += gj * vtj[c * m + j];
            }
            for (int c = 0; c < K; ++c) jur[c] += a[c];
          } else {
            for (int64_t c = 0; c < kk; ++c) {
              const scalar_t* __restrict v = vtj + c * m;
              jur[c] += lane_sum<scalar_t>(len, [&](int64_t j) { return g[j] * v[j]; });
            }
          }
        }
        if (acc.jvt) {
          for (int64_t c = 0; c < kk; ++c) {
            const scalar_t u = ui[c];
            scalar_t* __restrict jv = acc.jvt + c * m + j0;
            for (int64_t j = 0; j < len; ++j) jv[j] += g[j] * u;
          }
        }
      }
    }
    for (int64_t r = 0; r < nr; ++r) {
      const int64_t i = ib + r;
      if (d.jac_u) {
        for (int64_t c = 0; c < kk; ++c) d.jac_u[i * kk + c] = ju[r * kk + c];
      }
      if (d.jac_ba) d.jac_ba[i] = jba[r];
    }
  }
  return y;
}

template <typename scalar_t>
using RowFn = scalar_t (*)(const PairData<scalar_t>&, const ColumnAcc<scalar_t>&, int64_t,
                           int64_t, int64_t, int64_t);

template <typename scalar_t>
RowFn<scalar_t> select_row_fn(int64_t k) {
  switch (k) {
    case 1: return &process_rows<scalar_t, 1>;
    case 2: return &process_rows<scalar_t, 2>;
    case 3: return &process_rows<scalar_t, 3>;
    case 4: return &process_rows<scalar_t, 4>;
    case 5: return &process_rows<scalar_t, 5>;
    case 6: return &process_rows<scalar_t, 6>;
    case 7: return &process_rows<scalar_t, 7>;
    case 8: return &process_rows<scalar_t, 8>;
    case 9: return &process_rows<scalar_t, 9>;
    case 10: return &process_rows<scalar_t, 10>;
    case 11: return &process_rows<scalar_t, 11>;
    case 12: return &process_rows<scalar_t, 12>;
    default: return &process_rows<scalar_t, 0>;
  }
}

template <typename scalar_t>
void run_kernel(const at::Tensor& U, const at::Tensor& Vt, const at::Tensor& s,
                const at::Tensor& beta_a, const at::Tensor& beta_b, const at::Tensor& M,
                int64_t pd, at::Tensor& y, at::Tensor& jac_u, at::Tensor& jvt,
                at::Tensor& col_sum, at::Tensor& jac_ba, at::Tensor& qtb) {
  const int64_t L = U.size(0), P = U.size(1), n = U.size(2), k = U.size(3);
  const int64_t m = Vt.size(3);
  const int64_t pairs = L * P;
  const int64_t rows = pairs * n;
  const bool need_u = jac_u.defined(), need_v = jvt.defined(), need_s = col_sum.defined();
  const bool need_ba = jac_ba.defined(), need_bb = qtb.defined();
  const int64_t col_width = (need_s ? m : 0) + (need_bb ? m : 0) + (need_v ? k * m : 0);

  const scalar_t* pu = U.data_ptr<scalar_t>();
  const scalar_t* pvt = Vt.data_ptr<scalar_t>();
  const scalar_t* ps = s.data_ptr<scalar_t>();
  const scalar_t* pba = beta_a.data_ptr<scalar_t>();
  const scalar_t* pbb = beta_b.data_ptr<scalar_t>();
  const scalar_t* pM = pd > 0 ? M.data_ptr<scalar_t>() : nullptr;
  // M's (n, m) matrices are contiguous; the pair and batch dims may be strided (broadcast).
  const int64_t m_stride_l = pd > 0 && M.dim() == 4 && M.size(0) > 1 ? M.stride(0) : 0;
  const int64_t m_stride_p = pd > 0 ? M.stride(-3) : 0;
  scalar_t* py = y.data_ptr<scalar_t>();
  scalar_t* pju = need_u ? jac_u.data_ptr<scalar_t>() : nullptr;
  scalar_t* pjvt = need_v ? jvt.data_ptr<scalar_t>() : nullptr;
  scalar_t* pcol = need_s ? col_sum.data_ptr<scalar_t>() : nullptr;
  scalar_t* pjba = need_ba ? jac_ba.data_ptr<scalar_t>() : nullptr;
  scalar_t* pqtb = need_bb ? qtb.data_ptr<scalar_t>() : nullptr;
  const RowFn<scalar_t> row_fn = select_row_fn<scalar_t>(k);

  // One contiguous range of rows per thread (at least ~32k entries of Q each, so that a small
  // problem does not pay for waking threads); at most two cut pairs (first, last) per range.
  const int64_t min_rows = std::max<int64_t>(8, 32768 / std::max<int64_t>(m, 1));
  const int64_t ranges = std::max<int64_t>(
      1, std::min<int64_t>(at::get_num_threads(), (rows + min_rows - 1) / min_rows));
  std::vector<scalar_t> part_cols(ranges * 2 * col_width, scalar_t(0));
  std::vector<scalar_t> part_y(ranges * 2, scalar_t(0));
  std::vector<int64_t> part_pair(ranges * 2, -1);

  auto pair_data = [&](int64_t pr) {
    const int64_t l = pr / P, p = pr % P;
    PairData<scalar_t> d;
    d.u = pu + pr * n * k;
    d.vt = pvt + pr * k * m;
    d.s = ps + pr * m;
    d.ba = pba + pr * n;
    d.bb = pbb + pr * m;
    d.M = nullptr;
    if (p < pd) d.M = pM + l * m_stride_l + p * m_stride_p;
    d.jac_u = need_u ? pju + pr * n * k : nullptr;
    d.jac_ba = need_ba ? pjba + pr * n : nullptr;
    return d;
  };

  at::parallel_for(0, ranges, 1, [&](int64_t b, int64_t e) {
    for (int64_t t = b; t < e; ++t) {
      const int64_t start = rows * t / ranges, stop = rows * (t + 1) / ranges;
      if (start >= stop) continue;
      for (int64_t pr = start / n; pr * n < stop; ++pr) {
        const int64_t r0 = std::max(start, pr * n) - pr * n;
        const int64_t r1 = std::min(stop, (pr + 1) * n) - pr * n;
        const PairData<scalar_t> d = pair_data(pr);
        ColumnAcc<scalar_t> acc{nullptr, nullptr, nullptr};
        if (r0 == 0 && r1 == n) {  // whole pair in this range: accumulate in place
          acc.col = need_s ? pcol + pr * m : nullptr;
          acc.qtb = need_bb ? pqtb + pr * m : nullptr;
          acc.jvt = need_v ? pjvt + pr * k * m : nullptr;
          py[pr] = row_fn(d, acc, k, m, r0, r1);
        } else {  // cut pair: slot 0 if it is this range's first pair, else slot 1
          const int64_t slot = 2 * t + (pr == start / n ? 0 : 1);
          scalar_t* buf = part_cols.data() + slot * col_width;
          if (need_s) { acc.col = buf; buf += m; }
          if (need_bb) { acc.qtb = buf; buf += m; }
          if (need_v) acc.jvt = buf;
          part_pair[slot] = pr;
          part_y[slot] = row_fn(d, acc, k, m, r0, r1);
        }
      }
    }
  });

  for (int64_t slot = 0; slot < 2 * ranges; ++slot) {
    const int64_t pr = part_pair[slot];
    if (pr < 0) continue;
    py[pr] += part_y[slot];
    const scalar_t* buf = part_cols.data() + slot * col_width;
    auto add = [&](scalar_t* out, int64_t len) {
      for (int64_t j = 0; j < len; ++j) out[j] += buf[j];
      buf += len;
    };
    if (need_s) add(pcol + pr * m, m);
    if (need_bb) add(pqtb + pr * m, m);
    if (need_v) add(pjvt + pr * k * m, k * m);
  }
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
exp_bilinear_forward(const at::Tensor& U_in, const at::Tensor& V_in, const at::Tensor& s_in,
                     const at::Tensor& ba_in, const at::Tensor& bb_in, const at::Tensor& M_in,
                     bool need_u, bool need_v, bool need_ba, bool need_bb, bool need_s) {
  TORCH_CHECK(U_in.dim() == 4, "U must be (L, P, n, k)");
  const int64_t L = U_in.size(0), P = U_in.size(1), n = U_in.size(2), k = U_in.size(3);
  TORCH_CHECK(V_in.dim() == 4 && V_in.size(0) == L && V_in.size(1) == P && V_in.size(3) == k,
              "V must be (L, P, m, k)");
  const int64_t m = V_in.size(2);
  TORCH_CHECK(s_in.dim() == 3 && s_in.size(0) == L && s_in.size(1) == P && s_in.size(2) == m,
              "s must be (L, P, m)");
  TORCH_CHECK(ba_in.dim() == 3 && ba_in.size(0) == L && ba_in.size(1) == P && ba_in.size(2) == n,
              "beta_a must be (L, P, n)");
  TORCH_CHECK(bb_in.dim() == 3 && bb_in.size(0) == L && bb_in.size(1) == P && bb_in.size(2) == m,
              "beta_b must be (L, P, m)");
  const auto dtype = U_in.scalar_type();
  TORCH_CHECK(dtype == at::kDouble || dtype == at::kFloat, "float64 or float32 only");
  for (const at::Tensor* t : {&V_in, &s_in, &ba_in, &bb_in}) {
    TORCH_CHECK(t->scalar_type() == dtype, "all inputs must have the same dtype");
    TORCH_CHECK(t->device().is_cpu(), "CPU tensors only");
  }
  TORCH_CHECK(U_in.device().is_cpu(), "CPU tensors only");
  int64_t pd = 0;
  at::Tensor M;
  if (M_in.defined() && M_in.numel() > 0) {
    TORCH_CHECK(M_in.scalar_type() == dtype && M_in.device().is_cpu(), "M: dtype/device");
    const bool lead_ok = M_in.dim() == 3 ||
                         (M_in.dim() == 4 && (M_in.size(0) == L || M_in.size(0) == 1));
    TORCH_CHECK(lead_ok && M_in.size(-2) == n && M_in.size(-1) == m && M_in.size(-3) <= P,
                "M must be (Pd, n, m) or (L or 1, Pd, n, m) with Pd <= P");
    pd = M_in.size(-3);
    M = M_in;
    if (M.stride(-1) != 1 || M.stride(-2) != m) M = M.contiguous();
  }
  const at::Tensor U = U_in.contiguous();
  const at::Tensor Vt = V_in.transpose(-1, -2).contiguous();  // (L, P, k, m)
  const at::Tensor s = s_in.contiguous();
  const at::Tensor ba = ba_in.contiguous();
  const at::Tensor bb = bb_in.contiguous();
  const auto opts = U.options();
  at::Tensor y = at::zeros({L, P}, opts);
  at::Tensor jac_u = need_u ? at::empty({L, P, n, k}, opts) : at::Tensor();
  at::Tensor jvt = need_v ? at::zeros({L, P, k, m}, opts) : at::Tensor();
  at::Tensor col_sum = need_s ? at::zeros({L, P, m}, opts) : at::Tensor();
  at::Tensor jac_ba = need_ba ? at::empty({L, P, n}, opts) : at::Tensor();
  at::Tensor qtb = need_bb ? at::zeros({L, P, m}, opts) : at::Tensor();
  if (L * P * n * m > 0) {
    AT_DISPATCH_FLOATING_TYPES(dtype, "exp_bilinear_forward", [&] {
      run_kernel<scalar_t>(U, Vt, s, ba, bb, M, pd, y, jac_u, jvt, col_sum, jac_ba, qtb);
    });
  } else {
    if (need_u) jac_u.zero_();
    if (need_ba) jac_ba.zero_();
  }
  at::Tensor jac_v = need_v ? jvt.transpose(-1, -2).contiguous() : at::empty({0}, opts);
  auto or_empty = [&](const at::Tensor& t) { return t.defined() ? t : at::empty({0}, opts); };
  return {y, or_empty(jac_u), jac_v, or_empty(col_sum), or_empty(jac_ba), or_empty(qtb)};
}

// From _se_moments.cpp: the bindings of its operations.
void register_se_moments(pybind11::module& m);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "Fused CPU kernels of safe_pilco.moments.se (exp-bilinear pass, SE moment matching)";
  register_se_moments(m);
  m.def("exp_bilinear_forward", &exp_bilinear_forward, "Fused exp-bilinear forward", py::arg("U"),
        py::arg("V"), py::arg("s"), py::arg("beta_a"), py::arg("beta_b"), py::arg("M"),
        py::arg("need_u"), py::arg("need_v"), py::arg("need_ba"), py::arg("need_bb"),
        py::arg("need_s"), py::call_guard<py::gil_scoped_release>());
}
