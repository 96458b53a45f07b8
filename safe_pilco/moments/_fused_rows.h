// The row pass of _fused.cpp's kernel (its exp, reductions and process_rows), included there
// twice: once compiled with the build's flags (baseline or AVX2) and once under
// `#pragma GCC target` for AVX-512, where SP_ROWS_AVX512 is 1, the loops vectorise at 512 bits
// and exp8 takes the place of exp4. No include guard, no includes: the includer provides the
// headers, PairData, ColumnAcc, kChunk, kRows and kLanes, and the enclosing namespace.

#if SP_ROWS_AVX512
// exp of 8 doubles, within 1 ulp of glibc's exp (measured over 1.6e7 arguments in [-760, 720]
// and [-5, 5], subnormal results included), ~2.7x the throughput of exp4. x = (16 k + j) ln2/16
// + r with |r| <= ln2/32, so exp(x) = 2^k 2^(j/16) exp(r):
//   - k and j by the "magic number" rounding of x 16/ln2 (the integer 16 k + j sits in the low
//     mantissa bits); ln2/16 split in a 32-bit head (k ln2/16 exact) and a tail;
//   - 2^(j/16) from a 16-entry table held in two registers, indexed (vpermt2pd) by the low 4
//     bits of those same bits; entries correctly rounded;
//   - exp(r) - 1 = r + r^2 q(r), q the Taylor polynomial of degree 5 (truncation < 2e-18
//     relative), and 2^(j/16) exp(r) = t + t (exp(r) - 1) in one fma;
//   - 2^k by vscalefpd, which rounds subnormal results once and gives 0 and inf past the range.
// x is clamped to [-746, 710] first (so inf and huge finite x give inf and 0; NaN passes through
// min/max, whose second operand is returned when one is NaN).
inline __m512d exp8(__m512d x) {
#define SP_C8(v) _mm512_set1_pd(v)
  const __m512d tab_lo = _mm512_setr_pd(
      0x1.0000000000000p+0, 0x1.0b5586cf9890fp+0, 0x1.172b83c7d517bp+0, 0x1.2387a6e756238p+0,
      0x1.306fe0a31b715p+0, 0x1.3dea64c123422p+0, 0x1.4bfdad5362a27p+0, 0x1.5ab07dd485429p+0);
  const __m512d tab_hi = _mm512_setr_pd(
      0x1.6a09e667f3bcdp+0, 0x1.7a11473eb0187p+0, 0x1.8ace5422aa0dbp+0, 0x1.9c49182a3f090p+0,
      0x1.ae89f995ad3adp+0, 0x1.c199bdd85529cp+0, 0x1.d5818dcfba487p+0, 0x1.ea4afa2a490dap+0);
  const __m512d magic = SP_C8(6755399441055744.0);  // 1.5 * 2^52
  const __m512d xc = _mm512_max_pd(SP_C8(-746.0), _mm512_min_pd(SP_C8(710.0), x));
  __m512d kb = _mm512_fmadd_pd(xc, SP_C8(0x1.71547652b82fep+4), magic);  // 16 / ln2
  __asm__("" : "+v"(kb));  // keep (x 16/ln2 + magic) - magic from being folded away
  const __m512d kd = _mm512_sub_pd(kb, magic);
  const __m512d r = _mm512_fnmadd_pd(kd, SP_C8(0x1.473de6af278edp-38),
                                     _mm512_fnmadd_pd(kd, SP_C8(0x1.62e42fef00000p-5), xc));
  const __m512d r2 = _mm512_mul_pd(r, r), r4 = _mm512_mul_pd(r2, r2);
  const __m512d q01 = _mm512_fmadd_pd(r, SP_C8(1.0 / 6), SP_C8(0.5));
  const __m512d q23 = _mm512_fmadd_pd(r, SP_C8(1.0 / 120), SP_C8(1.0 / 24));
  const __m512d q45 = _mm512_fmadd_pd(r, SP_C8(1.0 / 5040), SP_C8(1.0 / 720));
  const __m512d q = _mm512_fmadd_pd(q45, r4, _mm512_fmadd_pd(q23, r2, q01));
  const __m512d pm1 = _mm512_fmadd_pd(q, r2, r);  // exp(r) - 1
  const __m512d tj = _mm512_permutex2var_pd(tab_lo, _mm512_castpd_si512(kb), tab_hi);
  return _mm512_scalef_pd(_mm512_fmadd_pd(tj, pm1, tj), _mm512_mul_pd(kd, SP_C8(1.0 / 16)));
#undef SP_C8
}
#endif

#if !SP_ROWS_AVX512 && defined(SAFE_PILCO_AVX2_EXP)  // (the AVX-512 copy uses exp8)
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

// e[j] = exp(e[j]) for j < len; e has room up to the next multiple of 8 past len.
template <typename scalar_t>
inline void exp_inplace(scalar_t* __restrict e, int64_t len) {
  for (int64_t j = 0; j < len; ++j) e[j] = std::exp(e[j]);
}

#if SP_ROWS_AVX512
template <>
inline void exp_inplace<double>(double* __restrict e, int64_t len) {
  for (int64_t j = 0; j < len; j += 8) _mm512_store_pd(e + j, exp8(_mm512_load_pd(e + j)));
}
#elif defined(SAFE_PILCO_AVX2_EXP)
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
// time (register accumulation over k); K == 0: any k. A symmetric pair (d.sym) sweeps, per row
// block [ib, ib + nr), the segment of columns [ib, ib + nr) as it is and the segment [ib + nr, m)
// with each entry standing also for its mirror image (see _fused.cpp).
template <typename scalar_t, int K>
scalar_t process_rows(const PairData<scalar_t>& d, const ColumnAcc<scalar_t>& acc, int64_t k,
                      int64_t m, int64_t r0, int64_t r1) {
  alignas(64) scalar_t e[kChunk] = {};  // kChunk is a multiple of the vector width
  // G of the block's rows on the chunk: the column sums are taken once per block (one store per
  // column and block, not per entry); the rows past the block's end stay zero.
  alignas(64) scalar_t gblk[kRows][kChunk] = {};
  const int64_t kk = K > 0 ? K : k;
  const scalar_t* __restrict vt = d.vt;
  ScratchBuf<scalar_t> ju(kRows * std::max<int64_t>(kk, 1));
  // Symmetric pair: V of the block's rows, for the mirrored entries' part of dy/dU.
  ScratchBuf<scalar_t> vrow(d.sym && acc.jmt ? kRows * kk : 0);
  scalar_t y = 0;
  for (int64_t ib = r0; ib < r1; ib += kRows) {
    const int64_t nr = std::min<int64_t>(kRows, r1 - ib);
    std::fill(ju.begin(), ju.end(), scalar_t(0));
    scalar_t jba[kRows] = {};
    scalar_t mirror_row[kRows] = {};  // symmetric pair: sum of the row's mirrored entries
    if (nr < kRows) {
      for (int64_t r = nr; r < kRows; ++r) std::fill(gblk[r], gblk[r] + kChunk, scalar_t(0));
    }
    if (vrow.size() > 0) {
      std::fill(vrow.begin(), vrow.end(), scalar_t(0));
      for (int64_t r = 0; r < nr; ++r)
        for (int64_t c = 0; c < kk; ++c) vrow[r * kk + c] = vt[c * m + ib + r];
    }
    for (int seg = 0; seg < (d.sym ? 2 : 1); ++seg) {
    const bool mirror = d.sym && seg == 1;
    const int64_t c0 = d.sym ? (seg == 0 ? ib : ib + nr) : 0;
    const int64_t c1 = d.sym && seg == 0 ? ib + nr : m;
    for (int64_t j0 = c0; j0 < c1; j0 += kChunk) {
      const int64_t len = std::min(kChunk, c1 - j0);
      const scalar_t* __restrict sj = d.s + j0;
      const scalar_t* __restrict bbj = d.bb + j0;
      const scalar_t* __restrict vtj = vt + j0;
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t i = ib + r;
        const scalar_t* __restrict ui = d.u + i * kk;
        const scalar_t bai = d.ba[i];
        scalar_t* __restrict g = gblk[r];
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
        scalar_t row_part;
        if (d.M) {
          const scalar_t* __restrict mj = d.M + i * m + j0;
          row_part = lane_sum<scalar_t>(len, [&](int64_t j) {
            const scalar_t gj = (bai * bbj[j] - mj[j]) * e[j];
            g[j] = gj;
            return gj;
          });
        } else {
          row_part = lane_sum<scalar_t>(len, [&](int64_t j) {
            const scalar_t gj = bai * bbj[j] * e[j];
            g[j] = gj;
            return gj;
          });
        }
        y += row_part;
        if (mirror) {
          y += row_part;
          mirror_row[r] += row_part;
        }
        if (d.jac_ba) jba[r] += lane_sum<scalar_t>(len, [&](int64_t j) { return e[j] * bbj[j]; });
        if (acc.qtb) {
          scalar_t* __restrict q = acc.qtb + j0;
          for (int64_t j = 0; j < len; ++j) q[j] += bai * e[j];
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
      // Column sums of the block's G on the chunk, and for a symmetric pair's mirrored entries
      // sum_r G[i_r, j] V[i_r] into dy/dU[j].
      if (acc.col) {
        scalar_t* __restrict cs = acc.col + j0;
        for (int64_t j = 0; j < len; ++j) {
          scalar_t sum = 0;
#pragma GCC unroll 16
          for (int64_t r = 0; r < kRows; ++r) sum += gblk[r][j];
          cs[j] += sum;
        }
      }
      if (mirror && acc.jmt) {
        const scalar_t* __restrict vr = vrow.data();
        if constexpr (K > 0) {
          for (int c = 0; c < K; ++c) {
            scalar_t v[kRows];
            for (int64_t r = 0; r < kRows; ++r) v[r] = vr[r * K + c];
            scalar_t* __restrict jm = acc.jmt + c * m + j0;
            for (int64_t j = 0; j < len; ++j) {
              scalar_t sum = jm[j];
#pragma GCC unroll 16
              for (int64_t r = 0; r < kRows; ++r) sum += gblk[r][j] * v[r];
              jm[j] = sum;
            }
          }
        } else {
          for (int64_t c = 0; c < kk; ++c) {
            scalar_t* __restrict jm = acc.jmt + c * m + j0;
            for (int64_t r = 0; r < nr; ++r) {
              const scalar_t v = vr[r * kk + c];
              for (int64_t j = 0; j < len; ++j) jm[j] += gblk[r][j] * v;
            }
          }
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
      if (d.sym && acc.col) acc.col[i] += mirror_row[r];
    }
  }
  return y;
}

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

