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
// (exponent, exp, then the row accumulations, row by row; the column accumulations once per block
// and chunk).
//
// Symmetric pairs: the caller may declare the pairs p < sym_pairs symmetric (m == n, U[i] . V[j] +
// s[j] = U[j] . V[i] + s[i] in exact arithmetic, beta_a = beta_b and M symmetric: the diagonal
// pairs a = b of the SE moments). Their row blocks then sweep only the columns from the block's
// first row on: each entry right of the diagonal block stands for itself and its mirror image
// (twice in y; its mirror adds G[i, j] to col_sum[i] and G[i, j] V[i] to jac_u[j], the latter
// through a (k, m) column accumulator added to jac_u at the end). Half the exponentials and half
// of M's traffic; only for y, jac_u and col_sum (need_v, need_ba and need_bb must be false).
//
// Work split: the L * P * n rows, in (pair, row) order, are cut into one contiguous range per
// thread (at::parallel_for, so torch.get_num_threads() is respected), of equal work (a row of a
// symmetric pair sweeps fewer columns). A pair wholly inside a range accumulates its column sums
// straight into the outputs; a pair cut between ranges accumulates into per-range buffers that
// are added up after the parallel section.
//
// Build flags (see fused.py): -O3 -fno-math-errno -fno-trapping-math -fassociative-math
// -fno-signed-zeros -ffp-contract=fast (vectorised reductions and libmvec exp; no -ffast-math,
// which would assume finite values and, linked into a shared library by gcc < 13, set
// flush-to-zero for the whole process), plus -mavx2 -mfma when the CPU has them, which selects
// the kernel's own float64 exp (exp4 in _fused_rows.h).
//
// Row passes: the row pass (_fused_rows.h) is compiled twice, once with the build's flags and
// once for AVX-512 (#pragma GCC target; 512-bit loops and the table-driven exp8), and the
// AVX-512 copy runs where the CPU and OS support it (kernel_isa / set_kernel_isa below; about 2x
// faster per entry of Q on the 2-core Xeon this was written on). The summation order differs
// from the torch path's and between the passes, so results agree to rounding (~1e-15 relative),
// not bit for bit, and depend on the thread count.

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <string>
#include <tuple>
#include <vector>

#include "_scratch.h"

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && \
    !defined(SAFE_PILCO_NO_AVX512)
// gcc compiles an AVX-512 copy of the row pass whatever the build's flags (#pragma GCC target);
// it runs only where the CPU and OS support it.
#include <immintrin.h>
#define SAFE_PILCO_HAVE_AVX512 1
#endif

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
  bool sym;            // G is symmetric (m == n): only the blocks on and right of the diagonal
};

// Column accumulators of one pair (each nullptr when not needed).
template <typename scalar_t>
struct ColumnAcc {
  scalar_t* col;  // (m,) sum_i G[i, j]
  scalar_t* qtb;  // (m,) sum_i beta_a[i] Q[i, j]
  scalar_t* jvt;  // (k, m) sum_i G[i, j] U[i, :] (transposed)
  scalar_t* jmt;  // (k, m) symmetric pair: the mirrored entries' part of dy/dU (transposed)
};

template <typename scalar_t>
using RowFn = scalar_t (*)(const PairData<scalar_t>&, const ColumnAcc<scalar_t>&, int64_t,
                           int64_t, int64_t, int64_t);

// The row pass, with the build's flags...
namespace rows_default {
#define SP_ROWS_AVX512 0
#include "_fused_rows.h"
#undef SP_ROWS_AVX512
}  // namespace rows_default

#ifdef SAFE_PILCO_HAVE_AVX512
// ... and for AVX-512 (selected at run time, see use_avx512).
#pragma GCC push_options
#pragma GCC target("avx2,fma,avx512f,avx512dq,avx512vl,avx512bw,prefer-vector-width=512")
namespace rows_avx512 {
#define SP_ROWS_AVX512 1
#include "_fused_rows.h"
#undef SP_ROWS_AVX512
}  // namespace rows_avx512
#pragma GCC pop_options
#endif

// Which row pass runs: AVX-512 where the CPU has it, unless set_kernel_isa("default") asked for
// the build's own (for tests and benchmarks).
std::atomic<bool> g_force_default{false};

bool cpu_has_avx512() {
#ifdef SAFE_PILCO_HAVE_AVX512
  // libgcc's check covers the OS's saving of the AVX-512 registers (XCR0) as well as CPUID.
  static const bool has = (__builtin_cpu_init(), true) && __builtin_cpu_supports("avx512f") &&
                          __builtin_cpu_supports("avx512dq") &&
                          __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512bw");
  return has;
#else
  return false;
#endif
}

bool use_avx512() { return !g_force_default.load() && cpu_has_avx512(); }

template <typename scalar_t>
RowFn<scalar_t> avx512_row_fn(int64_t k) {
#ifdef SAFE_PILCO_HAVE_AVX512
  return rows_avx512::select_row_fn<scalar_t>(k);
#else
  return rows_default::select_row_fn<scalar_t>(k);
#endif
}

template <typename scalar_t>
void run_kernel(const at::Tensor& U, const at::Tensor& Vt, const at::Tensor& s,
                const at::Tensor& beta_a, const at::Tensor& beta_b, const at::Tensor& M,
                int64_t pd, int64_t psym, at::Tensor& y, at::Tensor& jac_u, at::Tensor& jvt,
                at::Tensor& col_sum, at::Tensor& jac_ba, at::Tensor& qtb) {
  const int64_t L = U.size(0), P = U.size(1), n = U.size(2), k = U.size(3);
  const int64_t m = Vt.size(3);
  const int64_t pairs = L * P;
  const int64_t rows = pairs * n;
  const bool need_u = jac_u.defined(), need_v = jvt.defined(), need_s = col_sum.defined();
  const bool need_ba = jac_ba.defined(), need_bb = qtb.defined();
  const bool need_m = need_u && psym > 0;  // the mirrored part of dy/dU of symmetric pairs
  const int64_t col_width =
      (need_s ? m : 0) + (need_bb ? m : 0) + (need_v ? k * m : 0) + (need_m ? k * m : 0);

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
  // (L, psym, k, m), added to jac_u after the parallel section (a plain buffer: at small n a
  // tensor and a torch add_ would cost more than the pass).
  std::vector<scalar_t> jmt(need_m ? L * psym * k * m : 0, scalar_t(0));
  scalar_t* pjmt = need_m ? jmt.data() : nullptr;
  scalar_t* pcol = need_s ? col_sum.data_ptr<scalar_t>() : nullptr;
  scalar_t* pjba = need_ba ? jac_ba.data_ptr<scalar_t>() : nullptr;
  scalar_t* pqtb = need_bb ? qtb.data_ptr<scalar_t>() : nullptr;
  const RowFn<scalar_t> row_fn = use_avx512() ? avx512_row_fn<scalar_t>(k)
                                               : rows_default::select_row_fn<scalar_t>(k);

  // One contiguous range of rows per thread (at least ~8k entries of Q each, so that a tiny
  // problem does not pay for waking threads; 32k before, which left n <= 50 rollouts on one
  // thread: 8k was 6-13% faster at n = 40-200, equal at 300-1000); at most two cut pairs
  // (first, last) per range.
  const int64_t min_rows = std::max<int64_t>(8, 8192 / std::max<int64_t>(m, 1));
  const int64_t ranges = std::max<int64_t>(
      1, std::min<int64_t>(at::get_num_threads(), (rows + min_rows - 1) / min_rows));
  std::vector<scalar_t> part_cols(ranges * 2 * col_width, scalar_t(0));
  std::vector<scalar_t> part_y(ranges * 2, scalar_t(0));
  std::vector<int64_t> part_pair(ranges * 2, -1);

  // Range boundaries (global row indices) of equal work: rows [0, r) of a pair cost r m entries,
  // or about r m - r (r - 1) / 2 for a symmetric one, whose entries cost ~1.4 times as much
  // (the mirrored column accumulation; measured on the AVX-512 pass, one thread, n = 1000).
  auto is_sym = [&](int64_t pr) { return pr % P < psym; };
  // The (k, m) mirror buffer of a symmetric pair pr.
  auto jmt_of = [&](int64_t pr) { return pjmt + ((pr / P) * psym + pr % P) * k * m; };
  auto work_rows = [&](int64_t pr, int64_t r) {
    const double dr = static_cast<double>(r), dm = static_cast<double>(m);
    return is_sym(pr) ? 1.4 * (dr * dm - 0.5 * dr * (dr - 1)) : dr * dm;
  };
  std::vector<double> pair_start(pairs + 1, 0.0);
  for (int64_t pr = 0; pr < pairs; ++pr) pair_start[pr + 1] = pair_start[pr] + work_rows(pr, n);
  std::vector<int64_t> bound(ranges + 1, rows);
  bound[0] = 0;
  for (int64_t t = 1; t < ranges; ++t) {
    const double target = pair_start[pairs] * static_cast<double>(t) / static_cast<double>(ranges);
    const int64_t pr = std::min<int64_t>(
        pairs - 1,
        std::upper_bound(pair_start.begin(), pair_start.end(), target) - pair_start.begin() - 1);
    int64_t lo = 0, hi = n;  // first row r with work_rows(pr, r) >= target - pair_start[pr]
    while (lo < hi) {
      const int64_t mid = (lo + hi) / 2;
      if (work_rows(pr, mid) < target - pair_start[pr]) lo = mid + 1;
      else hi = mid;
    }
    bound[t] = std::max(bound[t - 1], pr * n + lo);
  }

  // V, beta_a and beta_b may be shared by the batch (leading dim 1: one GP for all entries).
  const int64_t v_lead = Vt.size(0) == 1 ? 0 : 1, ba_lead = beta_a.size(0) == 1 ? 0 : 1;
  const int64_t bb_lead = beta_b.size(0) == 1 ? 0 : 1;
  auto pair_data = [&](int64_t pr) {
    const int64_t l = pr / P, p = pr % P;
    PairData<scalar_t> d;
    d.u = pu + pr * n * k;
    d.vt = pvt + (v_lead * l * P + p) * k * m;
    d.s = ps + pr * m;
    d.ba = pba + (ba_lead * l * P + p) * n;
    d.bb = pbb + (bb_lead * l * P + p) * m;
    d.M = nullptr;
    if (p < pd) d.M = pM + l * m_stride_l + p * m_stride_p;
    d.jac_u = need_u ? pju + pr * n * k : nullptr;
    d.jac_ba = need_ba ? pjba + pr * n : nullptr;
    d.sym = p < psym;
    return d;
  };

  at::parallel_for(0, ranges, 1, [&](int64_t b, int64_t e) {
    for (int64_t t = b; t < e; ++t) {
      const int64_t start = bound[t], stop = bound[t + 1];
      if (start >= stop) continue;
      for (int64_t pr = start / n; pr * n < stop; ++pr) {
        const int64_t r0 = std::max(start, pr * n) - pr * n;
        const int64_t r1 = std::min(stop, (pr + 1) * n) - pr * n;
        const PairData<scalar_t> d = pair_data(pr);
        ColumnAcc<scalar_t> acc{nullptr, nullptr, nullptr, nullptr};
        const bool mirror = need_m && d.sym;
        if (r0 == 0 && r1 == n) {  // whole pair in this range: accumulate in place
          acc.col = need_s ? pcol + pr * m : nullptr;
          acc.qtb = need_bb ? pqtb + pr * m : nullptr;
          acc.jvt = need_v ? pjvt + pr * k * m : nullptr;
          acc.jmt = mirror ? jmt_of(pr) : nullptr;
          py[pr] = row_fn(d, acc, k, m, r0, r1);
        } else {  // cut pair: slot 0 if it is this range's first pair, else slot 1
          const int64_t slot = 2 * t + (pr == start / n ? 0 : 1);
          scalar_t* buf = part_cols.data() + slot * col_width;
          if (need_s) { acc.col = buf; buf += m; }
          if (need_bb) { acc.qtb = buf; buf += m; }
          if (need_v) { acc.jvt = buf; buf += k * m; }
          if (mirror) acc.jmt = buf;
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
    if (need_m && is_sym(pr)) add(jmt_of(pr), k * m);
  }
  if (need_m) {  // jac_u[l, p, i, c] += jmt[l, p, c, i]
    for (int64_t l = 0; l < L; ++l)
      for (int64_t p = 0; p < psym; ++p) {
        scalar_t* ju = pju + (l * P + p) * n * k;
        const scalar_t* jm = jmt_of(l * P + p);
        for (int64_t i = 0; i < n; ++i)
          for (int64_t c = 0; c < k; ++c) ju[i * k + c] += jm[c * m + i];
      }
  }
}

}  // namespace

// exp_bilinear_forward with V given transposed, Vt: (Lv, P, k, m), and beta_a: (La, P, n),
// beta_b: (Lb, P, m), whose leading dims are L or 1 (shared by the batch: no copies per entry).
// Outputs as exp_bilinear_forward's, all (L, ...).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
exp_bilinear_forward_vt(const at::Tensor& U_in, const at::Tensor& Vt_in, const at::Tensor& s_in,
                        const at::Tensor& ba_in, const at::Tensor& bb_in, const at::Tensor& M_in,
                        bool need_u, bool need_v, bool need_ba, bool need_bb, bool need_s,
                        int64_t sym_pairs) {
  TORCH_CHECK(U_in.dim() == 4, "U must be (L, P, n, k)");
  const int64_t L = U_in.size(0), P = U_in.size(1), n = U_in.size(2), k = U_in.size(3);
  auto lead_ok = [&](const at::Tensor& t) { return t.size(0) == L || t.size(0) == 1; };
  TORCH_CHECK(Vt_in.dim() == 4 && lead_ok(Vt_in) && Vt_in.size(1) == P && Vt_in.size(2) == k,
              "Vt must be (L or 1, P, k, m)");
  const int64_t m = Vt_in.size(3);
  TORCH_CHECK(s_in.dim() == 3 && s_in.size(0) == L && s_in.size(1) == P && s_in.size(2) == m,
              "s must be (L, P, m)");
  TORCH_CHECK(ba_in.dim() == 3 && lead_ok(ba_in) && ba_in.size(1) == P && ba_in.size(2) == n,
              "beta_a must be (L or 1, P, n)");
  TORCH_CHECK(bb_in.dim() == 3 && lead_ok(bb_in) && bb_in.size(1) == P && bb_in.size(2) == m,
              "beta_b must be (L or 1, P, m)");
  const auto dtype = U_in.scalar_type();
  TORCH_CHECK(dtype == at::kDouble || dtype == at::kFloat, "float64 or float32 only");
  for (const at::Tensor* t : {&Vt_in, &s_in, &ba_in, &bb_in}) {
    TORCH_CHECK(t->scalar_type() == dtype, "all inputs must have the same dtype");
    TORCH_CHECK(t->device().is_cpu(), "CPU tensors only");
  }
  TORCH_CHECK(U_in.device().is_cpu(), "CPU tensors only");
  int64_t pd = 0;
  at::Tensor M;
  if (M_in.defined() && M_in.numel() > 0) {
    TORCH_CHECK(M_in.scalar_type() == dtype && M_in.device().is_cpu(), "M: dtype/device");
    const bool m_lead_ok = M_in.dim() == 3 ||
                           (M_in.dim() == 4 && (M_in.size(0) == L || M_in.size(0) == 1));
    TORCH_CHECK(m_lead_ok && M_in.size(-2) == n && M_in.size(-1) == m && M_in.size(-3) <= P,
                "M must be (Pd, n, m) or (L or 1, Pd, n, m) with Pd <= P");
    pd = M_in.size(-3);
    M = M_in;
    if (M.stride(-1) != 1 || M.stride(-2) != m) M = M.contiguous();
  }
  TORCH_CHECK(sym_pairs >= 0 && sym_pairs <= P, "sym_pairs must be in [0, P]");
  TORCH_CHECK(sym_pairs == 0 || (m == n && !need_v && !need_ba && !need_bb),
              "sym_pairs > 0 needs m == n and only y, jac_u and col_sum");
  const int64_t psym = sym_pairs;
  const at::Tensor U = U_in.contiguous();
  const at::Tensor Vt = Vt_in.contiguous();
  const at::Tensor s = s_in.contiguous();
  const at::Tensor ba = ba_in.contiguous();
  const at::Tensor bb = bb_in.contiguous();
  const auto opts = U.options();
  at::Tensor y = pool_zeros({L, P}, opts);
  at::Tensor jac_u = need_u ? pool_empty({L, P, n, k}, opts) : at::Tensor();
  at::Tensor jvt = need_v ? pool_zeros({L, P, k, m}, opts) : at::Tensor();
  at::Tensor col_sum = need_s ? pool_zeros({L, P, m}, opts) : at::Tensor();
  at::Tensor jac_ba = need_ba ? pool_empty({L, P, n}, opts) : at::Tensor();
  at::Tensor qtb = need_bb ? pool_zeros({L, P, m}, opts) : at::Tensor();
  if (L * P * n * m > 0) {
    AT_DISPATCH_FLOATING_TYPES(dtype, "exp_bilinear_forward", [&] {
      run_kernel<scalar_t>(U, Vt, s, ba, bb, M, pd, psym, y, jac_u, jvt, col_sum, jac_ba, qtb);
    });
  } else {
    if (need_u) jac_u.zero_();
    if (need_ba) jac_ba.zero_();
  }
  at::Tensor jac_v = need_v ? jvt.transpose(-1, -2).contiguous() : pool_empty({0}, opts);
  auto or_empty = [&](const at::Tensor& t) { return t.defined() ? t : pool_empty({0}, opts); };
  return {y, or_empty(jac_u), jac_v, or_empty(col_sum), or_empty(jac_ba), or_empty(qtb)};
}

// The bound operation: V (L, P, m, k), beta_a (L, P, n), beta_b (L, P, m).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
exp_bilinear_forward(const at::Tensor& U_in, const at::Tensor& V_in, const at::Tensor& s_in,
                     const at::Tensor& ba_in, const at::Tensor& bb_in, const at::Tensor& M_in,
                     bool need_u, bool need_v, bool need_ba, bool need_bb, bool need_s,
                     int64_t sym_pairs) {
  TORCH_CHECK(U_in.dim() == 4, "U must be (L, P, n, k)");
  const int64_t L = U_in.size(0), P = U_in.size(1), k = U_in.size(3);
  TORCH_CHECK(V_in.dim() == 4 && V_in.size(0) == L && V_in.size(1) == P && V_in.size(3) == k,
              "V must be (L, P, m, k)");
  TORCH_CHECK(ba_in.dim() == 3 && ba_in.size(0) == L, "beta_a must be (L, P, n)");
  TORCH_CHECK(bb_in.dim() == 3 && bb_in.size(0) == L, "beta_b must be (L, P, m)");
  return exp_bilinear_forward_vt(U_in, V_in.transpose(-1, -2), s_in, ba_in, bb_in, M_in, need_u,
                                 need_v, need_ba, need_bb, need_s, sym_pairs);
}

// The row pass in use: "avx512" or the build's ("avx2" or "baseline").
std::string kernel_isa() {
  if (use_avx512()) return "avx512";
#ifdef SAFE_PILCO_AVX2_EXP
  return "avx2";
#else
  return "baseline";
#endif
}

// request: "auto", "default" (the build's own flags) or "avx512"; returns the row pass now in use.
std::string set_kernel_isa(const std::string& request) {
  if (request == "auto") {
    g_force_default = false;
  } else if (request == "default") {
    g_force_default = true;
  } else if (request == "avx512") {  // as "auto", but refused where it would not be AVX-512
    TORCH_CHECK(cpu_has_avx512(), "set_kernel_isa: this CPU (or this build) has no AVX-512");
    g_force_default = false;
  } else {
    TORCH_CHECK(false, "set_kernel_isa: expected 'auto', 'default' or 'avx512', got '", request,
                "'");
  }
  return kernel_isa();
}

// From _se_moments.cpp: the bindings of its operations.
void register_se_moments(pybind11::module& m);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "Fused CPU kernels of safe_pilco.moments.se (exp-bilinear pass, SE moment matching)";
  register_se_moments(m);
  m.def("kernel_isa", &kernel_isa, "The instruction set of the row pass in use");
  m.def("set_kernel_isa", &set_kernel_isa, "Choose the row pass: auto, default or avx512",
        py::arg("request"));
  m.def("exp_bilinear_forward", &exp_bilinear_forward, "Fused exp-bilinear forward", py::arg("U"),
        py::arg("V"), py::arg("s"), py::arg("beta_a"), py::arg("beta_b"), py::arg("M"),
        py::arg("need_u"), py::arg("need_v"), py::arg("need_ba"), py::arg("need_bb"),
        py::arg("need_s"), py::arg("sym_pairs") = 0, py::call_guard<py::gil_scoped_release>());
}
