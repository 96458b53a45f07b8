// Fused CPU forward and hand-derived backward of safe_pilco.moments.se.se_moment_match_factor.
//
// One call computes, for a batch of L Gaussian inputs x ~ N(m_l, S_l) (E dims), the exact
// moments of an SE-ARD GP posterior mean f (D outputs, n training inputs X):
//   mean_f: (L, D), cov_f: (L, D, D), factor: (L, E, D) with Cov[x, f] = S factor,
// with the formulas and steps of se.py (scaled SPD forms B_a = diag(il_a) S diag(il_a) + I and
// R~ = diag(p) S diag(p) + I, p = (lam_a + lam_b)^(1/2); pairs a <= b; the (n, n) pass of the
// second moments by exp_bilinear_forward of _fused.cpp). The small E x E algebra is done by plain
// loops: at E <= 10 a torch operation costs far more in overhead than in arithmetic, and one
// propagation step issued ~1600 of them.
//
// The backward pass is derived by hand (see se.py's _SEMomentMatch for the chain in formulas);
// it reuses what the forward pass keeps: t = B^-1 nu~ and q per output, B^-1, R~^-1 and T = R^-1 S
// per pair, and the (n, n) pass's vector-Jacobian ingredients (dy/dU, dy/ds, and with gradients
// for the GP's own parameters also dy/dV, dy/dbeta_a, dy/dbeta_b).
//
// Notation of the batch: the inputs m, S carry L entries; X, il (1/lengthscales), lsf (log signal
// variances) and beta carry Lt in {1, L} (one shared GP, or one per input: a batch of controllers).
// inv_k: (D, n, n) constant (K + s2 I)^-1 of a dynamics GP (adds the expected posterior variance),
// or an empty tensor (a deterministic GP mean: the RBF policy).

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <tuple>
#include <utility>
#include <vector>

#include "_scratch.h"

// From _fused.cpp: the (n, n) pass with V transposed, Vt (L or 1, P, k, m), and beta_a, beta_b
// (L or 1, P, .).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
exp_bilinear_forward_vt(const at::Tensor& U_in, const at::Tensor& Vt_in, const at::Tensor& s_in,
                        const at::Tensor& ba_in, const at::Tensor& bb_in, const at::Tensor& M_in,
                        bool need_u, bool need_v, bool need_ba, bool need_bb, bool need_s,
                        int64_t sym_pairs);

namespace {

// Cholesky of the SPD E x E matrix A (row-major); inv = A^-1, returns log|A|, or NaN when A has
// no Cholesky factor (a non-positive or non-finite pivot).
template <typename scalar_t, int EC = 0>
scalar_t spd_inverse_logdet(const scalar_t* A, int64_t E_rt, scalar_t* inv, scalar_t* work) {
  const int64_t E = EC > 0 ? EC : E_rt;
  scalar_t* Lc = work;          // E x E lower factor
  scalar_t* Li = work + E * E;  // E x E inverse of the factor
  scalar_t logdet = 0;
  for (int64_t i = 0; i < E; ++i) {
    for (int64_t j = 0; j <= i; ++j) {
      scalar_t sum = A[i * E + j];
      for (int64_t k = 0; k < j; ++k) sum -= Lc[i * E + k] * Lc[j * E + k];
      if (i == j) {
        if (!(sum > 0) || !std::isfinite(sum)) return std::numeric_limits<scalar_t>::quiet_NaN();
        Lc[i * E + i] = std::sqrt(sum);
        logdet += std::log(sum);
      } else {
        Lc[i * E + j] = sum / Lc[j * E + j];
      }
    }
  }
  for (int64_t j = 0; j < E; ++j) {  // Li = Lc^-1 (lower triangular), column by column
    for (int64_t i = 0; i < E; ++i) {
      if (i < j) {
        Li[i * E + j] = 0;
        continue;
      }
      scalar_t sum = i == j ? scalar_t(1) : scalar_t(0);
      for (int64_t k = j; k < i; ++k) sum -= Lc[i * E + k] * Li[k * E + j];
      Li[i * E + j] = sum / Lc[i * E + i];
    }
  }
  for (int64_t i = 0; i < E; ++i) {  // A^-1 = Li^T Li
    for (int64_t j = 0; j <= i; ++j) {
      scalar_t sum = 0;
      for (int64_t k = i; k < E; ++k) sum += Li[k * E + i] * Li[k * E + j];
      inv[i * E + j] = sum;
      inv[j * E + i] = sum;
    }
  }
  return logdet;
}

// grad_A = -A^-1 sym(G) A^-1 + g_logdet A^-1 for (inv, logdet) = spd_inverse_logdet(A); G is
// overwritten (symmetrised); out is E x E; work E x E.
template <typename scalar_t, int EC = 0>
void spd_inverse_logdet_backward(const scalar_t* inv, scalar_t* G, scalar_t g_logdet,
                                 int64_t E_rt, scalar_t* out, scalar_t* work) {
  const int64_t E = EC > 0 ? EC : E_rt;
  for (int64_t i = 0; i < E; ++i) {
    for (int64_t j = 0; j < i; ++j) {
      const scalar_t s = scalar_t(0.5) * (G[i * E + j] + G[j * E + i]);
      G[i * E + j] = s;
      G[j * E + i] = s;
    }
  }
  for (int64_t i = 0; i < E; ++i) {  // work = G inv
    for (int64_t j = 0; j < E; ++j) {
      scalar_t sum = 0;
      for (int64_t k = 0; k < E; ++k) sum += G[i * E + k] * inv[k * E + j];
      work[i * E + j] = sum;
    }
  }
  for (int64_t i = 0; i < E; ++i) {
    for (int64_t j = 0; j < E; ++j) {
      scalar_t sum = 0;
      for (int64_t k = 0; k < E; ++k) sum += inv[i * E + k] * work[k * E + j];
      out[i * E + j] = g_logdet * inv[i * E + j] - sum;
    }
  }
}

struct Sizes {
  int64_t L, Lt, n, E, D, P;
};

// f(std::integral_constant<int, E>{}) for the input dimensions of most models (state or its
// features plus action, 2 to 10), f(std::integral_constant<int, 0>{}) for any other: the
// functions below take it as EC, and with EC > 0 their loops over E have compile-time bounds
// (unrolled; this about halved the rollout's backward pass at n = 300 and n = 1000).
template <typename F>
void dispatch_dim(int64_t E, F&& f) {
  switch (E) {
    case 2: f(std::integral_constant<int, 2>{}); break;
    case 3: f(std::integral_constant<int, 3>{}); break;
    case 4: f(std::integral_constant<int, 4>{}); break;
    case 5: f(std::integral_constant<int, 5>{}); break;
    case 6: f(std::integral_constant<int, 6>{}); break;
    case 7: f(std::integral_constant<int, 7>{}); break;
    case 8: f(std::integral_constant<int, 8>{}); break;
    case 9: f(std::integral_constant<int, 9>{}); break;
    case 10: f(std::integral_constant<int, 10>{}); break;
    default: f(std::integral_constant<int, 0>{}); break;
  }
}

template <typename scalar_t>
struct Inputs {
  const scalar_t* mean;  // (L, E)
  const scalar_t* cov;   // (L, E, E)
  const scalar_t* X;     // (Lt, n, E)
  const scalar_t* il;    // (Lt, D, E)
  const scalar_t* lsf;   // (Lt, D)
  const scalar_t* beta;  // (Lt, D, n)
  const scalar_t* xref;  // (Lt, E) reference point of the inputs (their mean)
  bool latent;           // inv_k given: the expected posterior variance enters cov_f
};

// Pair p -> outputs (a, b): the D diagonal pairs first, then a < b row-major (as se.py).
void pair_outputs(int64_t D, std::vector<int64_t>& ia, std::vector<int64_t>& ib) {
  ia.clear();
  ib.clear();
  for (int64_t a = 0; a < D; ++a) {
    ia.push_back(a);
    ib.push_back(a);
  }
  for (int64_t a = 0; a < D; ++a) {
    for (int64_t b = a + 1; b < D; ++b) {
      ia.push_back(a);
      ib.push_back(b);
    }
  }
}

// Forward of one task of batch entry l: task < D fills the step-1 results of output a = task,
// task >= D the inputs of the (n, n) pass of pair task - D (the tasks write disjoint slices, so
// they run in parallel). Returns false when a Cholesky factor does not exist.
template <typename scalar_t, int EC>
bool forward_entry(const Sizes& z, const Inputs<scalar_t>& in, int64_t l, int64_t task,
                   const scalar_t* nu, const std::vector<int64_t>& ia,
                   const std::vector<int64_t>& ib,
                   scalar_t* mean_f, scalar_t* factor, scalar_t* tb, scalar_t* q, scalar_t* binv,
                   scalar_t* rinv, scalar_t* tmat, scalar_t* logdet_r, scalar_t* U, scalar_t* V,
                   scalar_t* s, scalar_t* BA, scalar_t* BB, bool need_v_const) {
  const int64_t n = z.n, E = EC > 0 ? EC : z.E, D = z.D, P = z.P, k = E + 1;
  const int64_t lt = z.Lt == 1 ? 0 : l;
  const scalar_t* m = in.mean + l * E;
  const scalar_t* S = in.cov + l * E * E;
  const scalar_t* X = in.X + lt * n * E;
  const scalar_t* il = in.il + lt * D * E;
  const scalar_t* lsf = in.lsf + lt * D;
  const scalar_t* beta = in.beta + lt * D * n;
  const scalar_t* xref = in.xref + lt * E;
  ScratchBuf<scalar_t> A(E * E), work(2 * E * E), nut(E), lam_a(E), lam_b(E), p(E), w(E), ta(E),
      b(E), tb_row(E);

  // Step 1: q_a, mean_f, Cov[x, f] = S factor.
  for (int64_t a = task; a < std::min(task + 1, D); ++a) {
    const scalar_t* ila = il + a * E;
    for (int64_t e = 0; e < E; ++e)
      for (int64_t f = 0; f < E; ++f)
        A[e * E + f] = ila[e] * S[e * E + f] * ila[f] + (e == f ? scalar_t(1) : scalar_t(0));
    scalar_t* Bi = binv + a * E * E;
    const scalar_t logdet = spd_inverse_logdet<scalar_t, EC>(A.data(), E, Bi, work.data());
    if (std::isnan(logdet)) return false;
    const scalar_t c0 = lsf[a] - scalar_t(0.5) * logdet;
    scalar_t mu = 0;
    ScratchBuf<scalar_t> v(E);
    for (int64_t i = 0; i < n; ++i) {
      for (int64_t e = 0; e < E; ++e) nut[e] = ila[e] * nu[i * E + e];
      scalar_t quad = 0;
      scalar_t* t = tb + (a * n + i) * E;
      for (int64_t e = 0; e < E; ++e) {
        scalar_t sum = 0;
        for (int64_t f = 0; f < E; ++f) sum += Bi[e * E + f] * nut[f];
        t[e] = sum;
        quad += sum * nut[e];
      }
      const scalar_t qi = std::exp(c0 - scalar_t(0.5) * quad);
      q[a * n + i] = qi;
      const scalar_t bq = beta[a * n + i] * qi;
      mu += bq;
      for (int64_t e = 0; e < E; ++e) v[e] += bq * t[e];
    }
    mean_f[a] = mu;
    for (int64_t e = 0; e < E; ++e) factor[e * D + a] = v[e] * ila[e];
  }

  // Step 2: per pair, T = R^-1 S, log|R| and the factors of the exponent.
  for (int64_t pp = std::max<int64_t>(task - D, 0); pp < std::min(task - D + 1, P); ++pp) {
    const int64_t a = ia[pp], bo = ib[pp];
    for (int64_t e = 0; e < E; ++e) {
      lam_a[e] = il[a * E + e] * il[a * E + e];
      lam_b[e] = il[bo * E + e] * il[bo * E + e];
      p[e] = std::sqrt(lam_a[e] + lam_b[e]);
      w[e] = lam_b[e] * (m[e] - xref[e]);
    }
    for (int64_t e = 0; e < E; ++e)
      for (int64_t f = 0; f < E; ++f)
        A[e * E + f] = p[e] * S[e * E + f] * p[f] + (e == f ? scalar_t(1) : scalar_t(0));
    scalar_t* Ri = rinv + pp * E * E;
    const scalar_t logdet = spd_inverse_logdet<scalar_t, EC>(A.data(), E, Ri, work.data());
    if (std::isnan(logdet)) return false;
    logdet_r[pp] = logdet;
    scalar_t* T = tmat + pp * E * E;
    for (int64_t e = 0; e < E; ++e)
      for (int64_t f = 0; f < E; ++f)
        T[e * E + f] = ((e == f ? scalar_t(1) : scalar_t(0)) - Ri[e * E + f]) / (p[e] * p[f]);
    scalar_t* Up = U + pp * n * k;
    scalar_t* sp = s + pp * n;
    scalar_t* Vp = V + pp * n * k;
    const scalar_t c_a = lsf[a] - scalar_t(0.5) * logdet, c_b = lsf[bo];
    for (int64_t i = 0; i < n; ++i) {
      const scalar_t* nui = nu + i * E;
      scalar_t kern_a = 0, kern_b = 0;
      for (int64_t e = 0; e < E; ++e) {
        nut[e] = lam_a[e] * nui[e];  // a_i
        b[e] = lam_b[e] * nui[e];    // b_i
        kern_a += lam_a[e] * nui[e] * nui[e];
        kern_b += lam_b[e] * nui[e] * nui[e];
      }
      scalar_t rho = c_a - scalar_t(0.5) * kern_a, sig = c_b - scalar_t(0.5) * kern_b;
      for (int64_t e = 0; e < E; ++e) {
        scalar_t sa = 0, sb = 0;
        for (int64_t f = 0; f < E; ++f) {
          sa += T[e * E + f] * nut[f];
          sb += T[e * E + f] * b[f];
        }
        ta[e] = sa;
        tb_row[e] = sb;
        rho += (scalar_t(0.5) * nut[e] - w[e]) * sa;
        sig += scalar_t(0.5) * b[e] * sb;
      }
      for (int64_t e = 0; e < E; ++e) Up[i * k + e] = ta[e];
      Up[i * k + E] = rho;
      sp[i] = sig;
      if (need_v_const) {
        for (int64_t e = 0; e < E; ++e) Vp[e * n + i] = lam_b[e] * (X[i * E + e] - xref[e]);
        Vp[E * n + i] = 1;
      }
      BA[pp * n + i] = beta[a * n + i];
      BB[pp * n + i] = beta[bo * n + i];
    }
  }
  return true;
}

}  // namespace

// Returns {mean_f, cov_f, factor, tb, q, binv, rinv, tmat, y, jac_u, jac_v, col_sum, jac_ba,
// jac_bb}; the saved tensors after the first three are empty when need_grad is false.
std::vector<at::Tensor> se_moments_forward(const at::Tensor& mean, const at::Tensor& cov,
                                           const at::Tensor& X, const at::Tensor& il,
                                           const at::Tensor& lsf, const at::Tensor& beta,
                                           const at::Tensor& inv_k, bool need_grad,
                                           bool need_term_grad) {
  TORCH_CHECK(mean.dim() == 2 && cov.dim() == 3, "mean (L, E), cov (L, E, E)");
  const int64_t L = mean.size(0), E = mean.size(1);
  TORCH_CHECK(cov.size(0) == L && cov.size(1) == E && cov.size(2) == E, "cov must be (L, E, E)");
  TORCH_CHECK(X.dim() == 3 && X.size(2) == E, "X must be (Lt, n, E)");
  const int64_t Lt = X.size(0), n = X.size(1);
  TORCH_CHECK(Lt == 1 || Lt == L, "X: Lt must be 1 or L");
  TORCH_CHECK(il.dim() == 3 && il.size(0) == Lt && il.size(2) == E, "il must be (Lt, D, E)");
  const int64_t D = il.size(1), P = D * (D + 1) / 2;
  TORCH_CHECK(lsf.dim() == 2 && lsf.size(0) == Lt && lsf.size(1) == D, "lsf must be (Lt, D)");
  TORCH_CHECK(beta.dim() == 3 && beta.size(0) == Lt && beta.size(1) == D && beta.size(2) == n,
              "beta must be (Lt, D, n)");
  const bool latent = inv_k.defined() && inv_k.numel() > 0;
  if (latent)
    TORCH_CHECK(inv_k.dim() == 3 && inv_k.size(0) == D && inv_k.size(1) == n &&
                    inv_k.size(2) == n,
                "inv_k must be (D, n, n)");
  const auto dtype = mean.scalar_type();
  TORCH_CHECK(dtype == at::kDouble || dtype == at::kFloat, "float64 or float32 only");
  for (const at::Tensor* t : {&cov, &X, &il, &lsf, &beta}) {
    TORCH_CHECK(t->scalar_type() == dtype && t->device().is_cpu(), "dtype/device mismatch");
    TORCH_CHECK(t->is_contiguous(), "inputs must be contiguous");
  }
  TORCH_CHECK(mean.is_contiguous() && mean.device().is_cpu(), "mean: contiguous CPU tensor");
  const auto opts = mean.options();
  const int64_t k = E + 1;
  at::Tensor mean_f = pool_empty({L, D}, opts), cov_f = pool_empty({L, D, D}, opts);
  at::Tensor factor = pool_empty({L, E, D}, opts);
  at::Tensor tb = pool_empty({L, D, n, E}, opts), q = pool_empty({L, D, n}, opts);
  at::Tensor binv = pool_empty({L, D, E, E}, opts), rinv = pool_empty({L, P, E, E}, opts);
  at::Tensor tmat = pool_empty({L, P, E, E}, opts), logdet_r = pool_empty({L, P}, opts);
  at::Tensor U = pool_empty({L, P, n, k}, opts), s = pool_empty({L, P, n}, opts);
  // V (transposed, as the kernel reads it), BA, BB depend on the GP only: one copy when the GP
  // is shared, read by the kernel for every entry.
  at::Tensor V = pool_empty({Lt, P, k, n}, opts);  // transposed: the kernel's layout
  at::Tensor BA = pool_empty({Lt, P, n}, opts), BB = pool_empty({Lt, P, n}, opts);
  at::Tensor xref = pool_empty({Lt, E}, opts);  // (Lt, E) the mean of X (a loop: a torch
  AT_DISPATCH_FLOATING_TYPES(dtype, "se_moments_xref", [&] {  // mean costs ~10 us per call)
    const scalar_t* px = X.data_ptr<scalar_t>();
    scalar_t* pr = xref.data_ptr<scalar_t>();
    for (int64_t l = 0; l < Lt; ++l) {
      for (int64_t e = 0; e < E; ++e) {
        scalar_t sum = 0;
        for (int64_t i = 0; i < n; ++i) sum += px[(l * n + i) * E + e];
        pr[l * E + e] = n > 0 ? sum / static_cast<scalar_t>(n) : scalar_t(0);
      }
    }
  });
  std::vector<int64_t> ia, ib;
  pair_outputs(D, ia, ib);
  std::vector<char> ok_task(L * (D + P), 1);
  AT_DISPATCH_FLOATING_TYPES(dtype, "se_moments_forward", [&] {
    Inputs<scalar_t> in{mean.data_ptr<scalar_t>(), cov.data_ptr<scalar_t>(),
                        X.data_ptr<scalar_t>(),    il.data_ptr<scalar_t>(),
                        lsf.data_ptr<scalar_t>(),  beta.data_ptr<scalar_t>(),
                        xref.data_ptr<scalar_t>(), latent};
    Sizes z{L, Lt, n, E, D, P};
    // The tasks (batch entry, output or pair) are independent (each writes its own slices; with
    // one shared GP only entry 0 writes V, BA, BB): split between threads when each thread gets
    // enough rows.
    const int64_t tasks = D + P;
    std::vector<scalar_t> nu(L * n * E);  // nu = X - m of every entry, shared by its tasks
    for (int64_t l = 0; l < L; ++l) {
      const scalar_t* Xl = in.X + (Lt == 1 ? 0 : l) * n * E;
      const scalar_t* ml = in.mean + l * E;
      for (int64_t i = 0; i < n; ++i)
        for (int64_t e = 0; e < E; ++e) nu[(l * n + i) * E + e] = Xl[i * E + e] - ml[e];
    }
    dispatch_dim(E, [&](auto ec) {
    constexpr int EC = decltype(ec)::value;
    const int64_t grain = std::max<int64_t>(1, 512 / std::max<int64_t>(n, 1));  // ~512 rows
    at::parallel_for(0, L * tasks, grain, [&](int64_t t0, int64_t t1) {
    std::vector<scalar_t> bscratch(2 * P * n);
    for (int64_t lt_task = t0; lt_task < t1; ++lt_task) {
      const int64_t l = lt_task / tasks, task = lt_task % tasks;
      const int64_t lt = Lt == 1 ? 0 : l;
      const bool own = Lt > 1 || l == 0;  // this entry writes V, BA, BB of its GP
      scalar_t* ba = own ? BA.data_ptr<scalar_t>() + lt * P * n : bscratch.data();
      scalar_t* bb = own ? BB.data_ptr<scalar_t>() + lt * P * n : bscratch.data() + P * n;
      ok_task[lt_task] = forward_entry<scalar_t, EC>(
          z, in, l, task, nu.data() + l * n * E, ia, ib, mean_f.data_ptr<scalar_t>() + l * D,
          factor.data_ptr<scalar_t>() + l * E * D, tb.data_ptr<scalar_t>() + l * D * n * E,
          q.data_ptr<scalar_t>() + l * D * n, binv.data_ptr<scalar_t>() + l * D * E * E,
          rinv.data_ptr<scalar_t>() + l * P * E * E, tmat.data_ptr<scalar_t>() + l * P * E * E,
          logdet_r.data_ptr<scalar_t>() + l * P, U.data_ptr<scalar_t>() + l * P * n * k,
          V.data_ptr<scalar_t>() + lt * P * n * k, s.data_ptr<scalar_t>() + l * P * n, ba, bb,
          own);
    }
    });
    });
  });
  const bool ok = std::all_of(ok_task.begin(), ok_task.end(), [](char c) { return c != 0; });
  TORCH_CHECK(ok, "se_moments_forward: cholesky failed (the input covariance is not positive "
                  "semi-definite or not finite)");
  const bool need_v = need_grad && need_term_grad;
  // The diagonal pairs (a = b, the first D) have symmetric (n, n) terms; the kernel sweeps half
  // of each unless the GP's own gradients need its dy/dV, dy/dbeta.
  auto kernel = exp_bilinear_forward_vt(U, V, s, BA, BB, latent ? inv_k : at::Tensor(),
                                        need_grad, need_v, need_v, need_v, need_grad,
                                        need_v ? 0 : D);
  at::Tensor y = std::get<0>(kernel);  // (L, P)
  AT_DISPATCH_FLOATING_TYPES(dtype, "se_moments_cov", [&] {
    const scalar_t* py = y.data_ptr<scalar_t>();
    const scalar_t* pm = mean_f.data_ptr<scalar_t>();
    const scalar_t* plsf = lsf.data_ptr<scalar_t>();
    scalar_t* pc = cov_f.data_ptr<scalar_t>();
    for (int64_t l = 0; l < L; ++l) {
      const int64_t lt = Lt == 1 ? 0 : l;
      for (int64_t pp = 0; pp < P; ++pp) {
        const int64_t a = ia[pp], b = ib[pp];
        scalar_t v = py[l * P + pp] - pm[l * D + a] * pm[l * D + b];
        if (latent && a == b) v += std::exp(plsf[lt * D + a]);
        pc[(l * D + a) * D + b] = v;
        pc[(l * D + b) * D + a] = v;
      }
    }
  });
  if (!need_grad) return {mean_f, cov_f, factor};
  return {mean_f, cov_f, factor, tb, q, binv, rinv, tmat, xref,
          std::get<1>(kernel), std::get<2>(kernel), std::get<3>(kernel), std::get<4>(kernel),
          std::get<5>(kernel)};
}

// Gradients {g_mean (L, E), g_cov (L, E, E), g_X, g_il, g_lsf, g_beta (Lt-shaped, or empty
// unless need_term_grad)} of <g_mean_f, mean_f> + <g_cov_f, cov_f> + <g_factor, factor>.
std::vector<at::Tensor> se_moments_backward(
    const at::Tensor& mean, const at::Tensor& cov, const at::Tensor& X, const at::Tensor& il,
    const at::Tensor& lsf, const at::Tensor& beta, bool latent, const at::Tensor& mean_f,
    const at::Tensor& tb, const at::Tensor& q, const at::Tensor& binv, const at::Tensor& rinv,
    const at::Tensor& tmat, const at::Tensor& xref, const at::Tensor& jac_u,
    const at::Tensor& jac_v, const at::Tensor& col_sum, const at::Tensor& jac_ba,
    const at::Tensor& jac_bb, const at::Tensor& g_mean_f_in, const at::Tensor& g_cov_f_in,
    const at::Tensor& g_factor_in, bool need_term_grad) {
  const int64_t L = mean.size(0), E_in = mean.size(1), Lt = X.size(0), n = X.size(1);
  const int64_t D = il.size(1), P = D * (D + 1) / 2;
  const auto opts = mean.options();
  const at::Tensor g_mean_f = g_mean_f_in.contiguous(), g_cov_f = g_cov_f_in.contiguous();
  const at::Tensor g_factor = g_factor_in.contiguous();
  at::Tensor g_mean = pool_zeros({L, E_in}, opts), g_cov = pool_zeros({L, E_in, E_in}, opts);
  at::Tensor g_X, g_il, g_lsf, g_beta;
  if (need_term_grad) {
    g_X = pool_zeros({Lt, n, E_in}, opts);
    g_il = pool_zeros({Lt, D, E_in}, opts);
    g_lsf = pool_zeros({Lt, D}, opts);
    g_beta = pool_zeros({Lt, D, n}, opts);
  }
  std::vector<int64_t> ia, ib;
  pair_outputs(D, ia, ib);
  AT_DISPATCH_FLOATING_TYPES(mean.scalar_type(), "se_moments_backward", [&] {
    using st = scalar_t;
    const st half = st(0.5);
    dispatch_dim(E_in, [&](auto ec) {
    constexpr int EC = decltype(ec)::value;
    const int64_t E = EC > 0 ? EC : E_in, k = E + 1;
    auto entries = [&](int64_t l0, int64_t l1) {
    std::vector<st> nu(n * E), g_nu(n * E), g_beta_l(D * n);
    ScratchBuf<st> g_il_l(D * E), g_lam(D * E), g_lsf_l(D), gA(E * E), gB(E * E), work(E * E),
        g_w(E), g_T(E * E), g_p(E), lam_a(E), lam_b(E), p(E), w(E), av(E), bv(E), ta(E), tbv(E),
        gv(E), g_nut(E), g_t(E), g_a(E), g_b(E), g_y(P), g_mu(D), mom1(E * E + 2 * E);
    for (int64_t l = l0; l < l1; ++l) {
      const int64_t lt = Lt == 1 ? 0 : l;
      const st* m = mean.data_ptr<st>() + l * E;
      const st* S = cov.data_ptr<st>() + l * E * E;
      const st* Xl = X.data_ptr<st>() + lt * n * E;
      const st* il_l = il.data_ptr<st>() + lt * D * E;
      const st* lsf_l = lsf.data_ptr<st>() + lt * D;
      const st* beta_l = beta.data_ptr<st>() + lt * D * n;
      const st* xr = xref.data_ptr<st>() + lt * E;
      const st* mf = mean_f.data_ptr<st>() + l * D;
      const st* gmf = g_mean_f.data_ptr<st>() + l * D;
      const st* gcf = g_cov_f.data_ptr<st>() + l * D * D;
      const st* gfa = g_factor.data_ptr<st>() + l * E * D;
      st* gm = g_mean.data_ptr<st>() + l * E;
      st* gS = g_cov.data_ptr<st>() + l * E * E;
      for (int64_t i = 0; i < n; ++i)
        for (int64_t e = 0; e < E; ++e) nu[i * E + e] = Xl[i * E + e] - m[e];
      std::fill(g_nu.begin(), g_nu.end(), st(0));
      std::fill(g_il_l.begin(), g_il_l.end(), st(0));
      std::fill(g_lam.begin(), g_lam.end(), st(0));
      std::fill(g_lsf_l.begin(), g_lsf_l.end(), st(0));
      std::fill(g_beta_l.begin(), g_beta_l.end(), st(0));
      // cov_f[a, b] = y_p (+ s2_a) - mu_a mu_b.
      for (int64_t a = 0; a < D; ++a) g_mu[a] = gmf[a];
      for (int64_t a = 0; a < D; ++a) {
        for (int64_t b = 0; b < D; ++b) {
          g_mu[a] -= (gcf[a * D + b] + gcf[b * D + a]) * mf[b];
        }
        if (latent) g_lsf_l[a] += gcf[a * D + a] * std::exp(lsf_l[a]);
      }
      for (int64_t pp = 0; pp < P; ++pp) {
        const int64_t a = ia[pp], b = ib[pp];
        g_y[pp] = a == b ? gcf[a * D + a] : gcf[a * D + b] + gcf[b * D + a];
      }

      // Step 2 backward, pair by pair; with no gradient for a shared GP's own parameters the
      // pairs are split between threads (each with its own accumulators, added up after).
      struct PairAcc {
        std::vector<st> g_nu, g_lam, g_lsf, gm, gS;
      };
      auto pair_pass = [&](int64_t p0, int64_t p1, PairAcc& acc) {
        ScratchBuf<st> gA(E * E), gB(E * E), work(E * E), g_w(E), g_T(E * E), g_p(E), lam_a(E),
            lam_b(E), p(E), w(E), av(E), bv(E), ta(E), tbv(E), gv(E), g_t(E), g_a(E), g_b(E),
            mom(3 * E * E + 3 * E);
        for (int64_t pp = p0; pp < p1; ++pp) {
          const int64_t a = ia[pp], bo = ib[pp];
          const st gy = g_y[pp];
          if (gy == 0) continue;
          const st* Ri = rinv.data_ptr<st>() + (l * P + pp) * E * E;
          const st* T = tmat.data_ptr<st>() + (l * P + pp) * E * E;
          const st* JU = jac_u.data_ptr<st>() + (l * P + pp) * n * k;
          const st* CS = col_sum.data_ptr<st>() + (l * P + pp) * n;
          for (int64_t e = 0; e < E; ++e) {
            lam_a[e] = il_l[a * E + e] * il_l[a * E + e];
            lam_b[e] = il_l[bo * E + e] * il_l[bo * E + e];
            p[e] = std::sqrt(lam_a[e] + lam_b[e]);
            w[e] = lam_b[e] * (m[e] - xr[e]);
          }
          std::fill(g_T.begin(), g_T.end(), st(0));
          std::fill(g_w.begin(), g_w.end(), st(0));
          for (int64_t e = 0; e < E; ++e) {  // T w, the same for every row
            st sw = 0;
            for (int64_t f = 0; f < E; ++f) sw += T[e * E + f] * w[f];
            gv[e] = sw;
          }
          st g_rho_sum = 0, g_s_sum = 0;
          st* g_lam_a = acc.g_lam.data() + a * E;
          st* g_lam_b = acc.g_lam.data() + bo * E;
          if (!need_term_grad) {
            // Moment form of the row loop below: without the GP's own gradients g_nu is only
            // summed over the rows (into g_mean), so every row term is a contraction of the
            // weighted moments N_rho = sum_i g_rho_i nu_i nu_i^T, N_s (the same with g_s),
            // G_t = sum_i g_t_i nu_i^T, m1_rho = sum_i g_rho_i nu_i, m1_s and sum_i g_t_i:
            // about 3 E^2 per row instead of 7 E^2. The sum of g_nu goes into row 0, and
            // g_lam (the lengthscales' gradient, unused without term gradients) is skipped.
            std::fill(mom.begin(), mom.end(), st(0));
            st* NR = mom.data();
            st* NS = NR + E * E;
            st* Gt = NS + E * E;
            st* m1r = Gt + E * E;
            st* m1s = m1r + E;
            st* stt = m1s + E;
            for (int64_t i = 0; i < n; ++i) {
              const st* nui = nu.data() + i * E;
              const st g_rho = gy * JU[i * k + E];
              const st g_s = gy * CS[i];
              g_rho_sum += g_rho;
              g_s_sum += g_s;
              for (int64_t e = 0; e < E; ++e) {
                const st r = g_rho * nui[e], sv = g_s * nui[e], t = gy * JU[i * k + e];
                m1r[e] += r;
                m1s[e] += sv;
                stt[e] += t;
                for (int64_t f = 0; f < E; ++f) {
                  NR[e * E + f] += r * nui[f];
                  NS[e * E + f] += sv * nui[f];
                  Gt[e * E + f] += t * nui[f];
                }
              }
            }
            st* gnu0 = acc.g_nu.data();
            for (int64_t e = 0; e < E; ++e) {
              st tam = 0, tbm = 0, tst = 0;
              for (int64_t f = 0; f < E; ++f) {
                const st Tef = T[e * E + f];
                tam += Tef * lam_a[f] * m1r[f];  // (T (lam_a o m1_rho))_e
                tbm += Tef * lam_b[f] * m1s[f];
                tst += Tef * stt[f];
                g_T[e * E + f] += Gt[e * E + f] * lam_a[f] +
                                  half * lam_a[e] * NR[e * E + f] * lam_a[f] -
                                  w[e] * lam_a[f] * m1r[f] +
                                  half * lam_b[e] * NS[e * E + f] * lam_b[f];
              }
              g_w[e] -= tam;
              if (n > 0) gnu0[e] += -lam_a[e] * m1r[e] - lam_b[e] * m1s[e] +
                         lam_a[e] * (tst + tam - g_rho_sum * gv[e]) + lam_b[e] * tbm;
            }
          }
          for (int64_t i = 0; i < (need_term_grad ? n : 0); ++i) {
            const st* nui = nu.data() + i * E;
            st* gnui = acc.g_nu.data() + i * E;
            const st g_rho = gy * JU[i * k + E];
            const st g_s = gy * CS[i];
            g_rho_sum += g_rho;
            g_s_sum += g_s;
            for (int64_t e = 0; e < E; ++e) {
              av[e] = lam_a[e] * nui[e];
              bv[e] = lam_b[e] * nui[e];
            }
            for (int64_t e = 0; e < E; ++e) {
              st sa = 0, sb = 0;
              for (int64_t f = 0; f < E; ++f) {
                sa += T[e * E + f] * av[f];
                sb += T[e * E + f] * bv[f];
              }
              ta[e] = sa;   // T a_i
              tbv[e] = sb;  // T b_i
            }
            // U_i = [T a_i, rho_i]: rho_i = c_a - 1/2 sum lam_a nu^2 + (a_i/2 - w)^T T a_i.
            for (int64_t e = 0; e < E; ++e) g_t[e] = gy * JU[i * k + e];  // d/d(T a_i)
            for (int64_t e = 0; e < E; ++e) {
              st s1 = 0;
              for (int64_t f = 0; f < E; ++f) s1 += T[e * E + f] * g_t[f];
              g_a[e] = s1 + g_rho * (ta[e] - gv[e]);
              g_w[e] -= g_rho * ta[e];
              g_b[e] = g_s * tbv[e];
            }
            for (int64_t e = 0; e < E; ++e) {
              for (int64_t f = 0; f < E; ++f) {
                g_T[e * E + f] += g_t[e] * av[f] + g_rho * (half * av[e] - w[e]) * av[f] +
                                  half * g_s * bv[e] * bv[f];
              }
            }
            for (int64_t e = 0; e < E; ++e) {
              const st nsq = nui[e] * nui[e];
              g_lam_a[e] += -half * g_rho * nsq + g_a[e] * nui[e];
              g_lam_b[e] += -half * g_s * nsq + g_b[e] * nui[e];
              gnui[e] += -g_rho * lam_a[e] * nui[e] - g_s * lam_b[e] * nui[e] + lam_a[e] * g_a[e] +
                         lam_b[e] * g_b[e];
            }
          }
          // rho carries lsf_a - 1/2 log|R|; s carries lsf_b.
          acc.g_lsf[a] += g_rho_sum;
          acc.g_lsf[bo] += g_s_sum;
          const st g_logdet = -half * g_rho_sum;
          // w = lam_b o (m - x_ref).
          for (int64_t e = 0; e < E; ++e) {
            g_lam_b[e] += g_w[e] * (m[e] - xr[e]);
            acc.gm[e] += lam_b[e] * g_w[e];
          }
          // T = (I - R~^-1) / (p p^T), R~ = p p^T o S + I.
          for (int64_t e = 0; e < E; ++e) {
            for (int64_t f = 0; f < E; ++f) {
              const st pf = p[e] * p[f];
              gA[e * E + f] = -g_T[e * E + f] / pf;  // d/d(R~^-1)
            }
          }
          spd_inverse_logdet_backward<st, EC>(Ri, gA.data(), g_logdet, E, gB.data(), work.data());
          std::fill(g_p.begin(), g_p.end(), st(0));
          for (int64_t e = 0; e < E; ++e) {
            for (int64_t f = 0; f < E; ++f) {
              const st pf = p[e] * p[f];
              acc.gS[e * E + f] += gB[e * E + f] * pf;
              const st delta = e == f ? st(1) : st(0);
              const st g_pf = gB[e * E + f] * S[e * E + f] -
                              g_T[e * E + f] * (delta - Ri[e * E + f]) / (pf * pf);
              g_p[e] += g_pf * p[f];
              g_p[f] += g_pf * p[e];
            }
          }
          for (int64_t e = 0; e < E; ++e) {
            const st g_sum = g_p[e] / (2 * p[e]);  // p = (lam_a + lam_b)^(1/2)
            g_lam_a[e] += g_sum;
            g_lam_b[e] += g_sum;
          }
          if (need_term_grad) {
            // V_j = [lam_b o (x_j - x_ref), 1]; beta_a, beta_b.
            const st* JV = jac_v.data_ptr<st>() + (l * P + pp) * n * k;
            const st* JBA = jac_ba.data_ptr<st>() + (l * P + pp) * n;
            const st* JBB = jac_bb.data_ptr<st>() + (l * P + pp) * n;
            st* gX = g_X.data_ptr<st>() + lt * n * E;
            for (int64_t j = 0; j < n; ++j) {
              for (int64_t e = 0; e < E; ++e) {
                const st gvc = gy * JV[j * k + e];
                g_lam_b[e] += gvc * (Xl[j * E + e] - xr[e]);
                gX[j * E + e] += lam_b[e] * gvc;
              }
              g_beta_l[a * n + j] += gy * JBA[j];
              g_beta_l[bo * n + j] += gy * JBB[j];
            }
          }
        }
      };
      auto new_acc = [&]() {
        return PairAcc{std::vector<st>(n * E, st(0)), std::vector<st>(D * E, st(0)),
                       std::vector<st>(D, st(0)), std::vector<st>(E, st(0)),
                       std::vector<st>(E * E, st(0))};
      };
      auto merge = [&](const PairAcc& acc) {
        for (int64_t i = 0; i < n * E; ++i) g_nu[i] += acc.g_nu[i];
        for (int64_t i = 0; i < D * E; ++i) g_lam[i] += acc.g_lam[i];
        for (int64_t a = 0; a < D; ++a) g_lsf_l[a] += acc.g_lsf[a];
        for (int64_t e = 0; e < E; ++e) gm[e] += acc.gm[e];
        for (int64_t i = 0; i < E * E; ++i) gS[i] += acc.gS[i];
      };
      if (!need_term_grad && P > 1 && !at::in_parallel_region() && at::get_num_threads() > 1 &&
          n * P >= 512) {
        const int64_t chunks = std::min<int64_t>(P, at::get_num_threads());
        std::vector<PairAcc> accs;
        for (int64_t c = 0; c < chunks; ++c) accs.push_back(new_acc());
        at::parallel_for(0, chunks, 1, [&](int64_t c0, int64_t c1) {
          for (int64_t c = c0; c < c1; ++c) pair_pass(P * c / chunks, P * (c + 1) / chunks, accs[c]);
        });
        for (const auto& acc : accs) merge(acc);
      } else {
        PairAcc acc = new_acc();
        pair_pass(0, P, acc);
        merge(acc);
      }

      // Step 1 backward, output by output.
      for (int64_t a = 0; a < D; ++a) {
        const st* ila = il_l + a * E;
        const st* Bi = binv.data_ptr<st>() + (l * D + a) * E * E;
        const st* tq = tb.data_ptr<st>() + ((l * D + a) * n) * E;
        const st* qa = q.data_ptr<st>() + (l * D + a) * n;
        // v = sum_i beta q t; factor[:, a] = v o il_a.
        for (int64_t e = 0; e < E; ++e) gv[e] = gfa[e * D + a] * ila[e];
        std::fill(gA.begin(), gA.end(), st(0));  // d/d(B^-1)
        st g_log_sum = 0;
        ScratchBuf<st> vsum(E);
        st* g_il_a = g_il_l.data() + a * E;
        if (!need_term_grad) {
          // Moment form of the row loop below (as the pair pass): without the GP's own
          // gradients only d/d(B^-1) and the sum of g_nu (into row 0) are needed, from
          // sum_i beta_i q_i, sum_i beta_i q_i nu_i, W = sum_i g_log_i nu_i nu_i^T and
          // sum_i g_log_i t_i.
          std::fill(mom1.begin(), mom1.end(), st(0));
          st* W = mom1.data();
          st* sbn = W + E * E;
          st* sgt = sbn + E;
          st sbq = 0;
          for (int64_t i = 0; i < n; ++i) {
            const st* t = tq + i * E;
            const st* nui = nu.data() + i * E;
            const st bq = beta_l[a * n + i] * qa[i];
            st g_bq = g_mu[a];
            for (int64_t e = 0; e < E; ++e) g_bq += gv[e] * t[e];
            const st g_log = g_bq * bq;
            g_log_sum += g_log;
            sbq += bq;
            for (int64_t e = 0; e < E; ++e) {
              sbn[e] += bq * nui[e];
              sgt[e] += g_log * t[e];
              const st r = g_log * nui[e];
              for (int64_t f = 0; f < E; ++f) W[e * E + f] += r * nui[f];
            }
          }
          for (int64_t e = 0; e < E; ++e) {
            st bg = 0;  // (B^-1 gv)_e
            for (int64_t f = 0; f < E; ++f) {
              gA[e * E + f] = gv[e] * ila[f] * sbn[f] - half * ila[e] * W[e * E + f] * ila[f];
              bg += Bi[e * E + f] * gv[f];
            }
            if (n > 0) g_nu[e] += ila[e] * (bg * sbq - sgt[e]);
          }
        }
        for (int64_t i = 0; i < (need_term_grad ? n : 0); ++i) {
          const st* t = tq + i * E;
          const st* nui = nu.data() + i * E;
          st* gnui = g_nu.data() + i * E;
          const st qi = qa[i], bi = beta_l[a * n + i], bq = bi * qi;
          st g_bq = g_mu[a];
          for (int64_t e = 0; e < E; ++e) {
            g_bq += gv[e] * t[e];
            vsum[e] += bq * t[e];
          }
          g_beta_l[a * n + i] += g_bq * qi;
          const st g_log = g_bq * bi * qi;
          g_log_sum += g_log;
          for (int64_t e = 0; e < E; ++e) {
            g_nut[e] = 0;
            g_t[e] = bq * gv[e];
            av[e] = ila[e] * nui[e];  // nu~
          }
          // t = B^-1 nu~ and -1/2 nu~^T B^-1 nu~ = -1/2 nu~ . t.
          for (int64_t e = 0; e < E; ++e) {
            st sum = 0;
            for (int64_t f = 0; f < E; ++f) sum += Bi[e * E + f] * g_t[f];
            g_nut[e] = sum - g_log * t[e];
          }
          for (int64_t e = 0; e < E; ++e)
            for (int64_t f = 0; f < E; ++f)
              gA[e * E + f] += g_t[e] * av[f] - half * g_log * av[e] * av[f];
          for (int64_t e = 0; e < E; ++e) {
            gnui[e] += ila[e] * g_nut[e];
            g_il_a[e] += g_nut[e] * nui[e];
          }
        }
        for (int64_t e = 0; e < E; ++e) g_il_a[e] += gfa[e * D + a] * vsum[e];
        g_lsf_l[a] += g_log_sum;
        spd_inverse_logdet_backward<st, EC>(Bi, gA.data(), -half * g_log_sum, E, gB.data(),
                                          work.data());
        for (int64_t e = 0; e < E; ++e) {
          for (int64_t f = 0; f < E; ++f) {
            gS[e * E + f] += ila[e] * gB[e * E + f] * ila[f];
            g_il_a[e] += 2 * gB[e * E + f] * S[e * E + f] * ila[f];  // gB is symmetric
          }
        }
      }
      // nu = X - m.
      for (int64_t i = 0; i < n; ++i)
        for (int64_t e = 0; e < E; ++e) gm[e] -= g_nu[i * E + e];
      if (need_term_grad) {
        st* gX = g_X.data_ptr<st>() + lt * n * E;
        for (int64_t i = 0; i < n * E; ++i) gX[i] += g_nu[i];
        st* gil = g_il.data_ptr<st>() + lt * D * E;
        for (int64_t i = 0; i < D * E; ++i) gil[i] += g_il_l[i] + 2 * il_l[i] * g_lam[i];
        st* gl = g_lsf.data_ptr<st>() + lt * D;
        for (int64_t a = 0; a < D; ++a) gl[a] += g_lsf_l[a];
        st* gb = g_beta.data_ptr<st>() + lt * D * n;
        for (int64_t i = 0; i < D * n; ++i) gb[i] += g_beta_l[i];
      }
    }
    };
    // Entries write their own slices, except the gradients of a GP shared by all of them.
    if (Lt == L || !need_term_grad) at::parallel_for(0, L, 1, entries);
    else entries(0, L);
    });
  });
  auto or_empty = [&](const at::Tensor& t) { return t.defined() ? t : pool_empty({0}, opts); };
  return {g_mean, g_cov, or_empty(g_X), or_empty(g_il), or_empty(g_lsf), or_empty(g_beta)};
}

// ---------------------------------------------------------------------------------------------
// One whole PILCO propagation step (safe_pilco.pilco.propagate_step) for an SE-ARD (RBF-network)
// controller with optional sine saturation and an SE-ARD GP model, with state features
// phi = [x, sin th, cos th] (th = x[angles], K angles, Dp = D + 2K features; without angles
// phi = x), of which the controller reads phi[pol] (Pn) and the model [phi[mod], u] (E = Mn + F):
//   0. (mp, Sp, Cx) = trig moments of x ~ N(m, S): E[phi], Cov[phi], Cov[x, phi] (trig.py)
//   1. (mu~, S~, C~) = se_moments(mp[pol], Sp[pol, pol]; controller), Cov[phi_pol, u~] = . C~
//   2. squash: u = e o sin(u~) ("sin") or e o (9 sin u~ + sin 3u~) / 8 ("sat"), or none:
//      (mu_u, S_u, dgain) exact for u~ ~ N(mu~, S~); C_u = C~ diag(dgain)
//   3. joint z = [phi[mod], u]: mean [mp[mod], mu_u],
//      cov Z = [[Sp[mod, mod], Sp[mod, pol] C_u], [(.)^T, S_u]]
//   4. (mu_d, S_d, C_d) = se_moments(z; model); Cov[x, z] = Cxz = [Cx[:, mod], Cx[:, pol] C_u]
//      and Cov[x, Delta] = Cxz C_d (without features Cxz = Z[:D, :], the exact state rows)
//   5. m' = m + mu_d, S' = sym(S + S_d + Cov[x, Delta] + Cov[x, Delta]^T)
// The backward pass runs these steps in reverse, with se_moments_backward for 1 and 4.
namespace {

constexpr int kSquashNone = 0, kSquashSin = 1, kSquashSat = 2;

// Moments of sin(v), v ~ N(mu, C) (K dims), and their vector-Jacobian product.
template <typename st>
void unit_sine(const st* mu, const st* C, int64_t K, st* ms, st* cs) {
  for (int64_t a = 0; a < K; ++a) ms[a] = std::exp(-st(0.5) * C[a * K + a]) * std::sin(mu[a]);
  for (int64_t a = 0; a < K; ++a) {
    for (int64_t b = 0; b < K; ++b) {
      const st vs = -st(0.5) * (C[a * K + a] + C[b * K + b]);
      const st e1 = std::exp(vs + C[a * K + b]), e2 = std::exp(vs - C[a * K + b]);
      cs[a * K + b] = st(0.5) * (e1 * std::cos(mu[a] - mu[b]) - e2 * std::cos(mu[a] + mu[b])) -
                      ms[a] * ms[b];
    }
  }
}

template <typename st>
void unit_sine_backward(const st* mu, const st* C, int64_t K, const st* ms, const st* g_ms_in,
                        const st* g_cs, st* g_mu, st* g_C) {
  ScratchBuf<st> g_ms(K), g_var(K);
  std::copy(g_ms_in, g_ms_in + K, g_ms.data());
  for (int64_t a = 0; a < K; ++a)
    for (int64_t b = 0; b < K; ++b) {
      g_ms[a] -= g_cs[a * K + b] * ms[b];
      g_ms[b] -= g_cs[a * K + b] * ms[a];
    }
  for (int64_t a = 0; a < K; ++a) {
    for (int64_t b = 0; b < K; ++b) {
      const st g = g_cs[a * K + b];
      const st vs = -st(0.5) * (C[a * K + a] + C[b * K + b]);
      const st e1 = std::exp(vs + C[a * K + b]), e2 = std::exp(vs - C[a * K + b]);
      const st c1 = std::cos(mu[a] - mu[b]), c2 = std::cos(mu[a] + mu[b]);
      const st s1 = std::sin(mu[a] - mu[b]), s2 = std::sin(mu[a] + mu[b]);
      const st second = st(0.5) * (e1 * c1 - e2 * c2);
      g_C[a * K + b] += g * st(0.5) * (e1 * c1 + e2 * c2);
      g_var[a] -= g * st(0.5) * second;
      g_var[b] -= g * st(0.5) * second;
      g_mu[a] += g * st(0.5) * (-e1 * s1 + e2 * s2);
      g_mu[b] += g * st(0.5) * (e1 * s1 + e2 * s2);
    }
  }
  for (int64_t a = 0; a < K; ++a) {
    const st ea = std::exp(-st(0.5) * C[a * K + a]);
    g_mu[a] += g_ms[a] * ea * std::cos(mu[a]);
    g_var[a] -= g_ms[a] * st(0.5) * ms[a];
    g_C[a * K + a] += g_var[a];
  }
}

// The Gaussian whose sines make up the squashing, and their weights: "sin": v = u~ (K = F),
// weights e; "sat": v = [u~, 3 u~] (K = 2F), weights e [9, 1] / 8. Then g(u~) = sum of
// weight_a sin(v_a) over the entries a of each action.
template <typename st>
void sine_inputs(int kind, const st* amp, const st* mu, const st* C, int64_t F, st* m2, st* C2,
                 st* mix) {
  const int64_t K = kind == kSquashSin ? F : 2 * F;
  for (int64_t a = 0; a < K; ++a) {
    const int64_t fa = a % F;
    const st sa = a < F ? st(1) : st(3);
    m2[a] = sa * mu[fa];
    for (int64_t b = 0; b < K; ++b) C2[a * K + b] = sa * (b < F ? st(1) : st(3)) * C[fa * F + b % F];
    mix[a] = kind == kSquashSin ? amp[fa] : amp[fa] * (a < F ? st(9) : st(1)) / st(8);
  }
}

// Squashed moments of u~ ~ N(mu, C) (F dims): mean mg, cov Sg, expected derivative dgain.
template <typename st>
void squash_forward(int kind, const st* amp, const st* mu, const st* C, int64_t F, st* mg, st* Sg,
                    st* dgain) {
  if (kind == kSquashNone) {
    for (int64_t a = 0; a < F; ++a) {
      mg[a] = mu[a];
      dgain[a] = 1;
    }
    for (int64_t i = 0; i < F * F; ++i) Sg[i] = C[i];
    return;
  }
  const int64_t K = kind == kSquashSin ? F : 2 * F;
  ScratchBuf<st> m2(K), C2(K * K), ms(K), cs(K * K), mix(K);
  sine_inputs<st>(kind, amp, mu, C, F, m2.data(), C2.data(), mix.data());
  unit_sine(m2.data(), C2.data(), K, ms.data(), cs.data());
  for (int64_t a = 0; a < F; ++a) mg[a] = 0;
  for (int64_t i = 0; i < F * F; ++i) Sg[i] = 0;
  for (int64_t a = 0; a < K; ++a) {
    mg[a % F] += mix[a] * ms[a];
    for (int64_t b = 0; b < K; ++b) Sg[(a % F) * F + b % F] += mix[a] * mix[b] * cs[a * K + b];
  }
  for (int64_t a = 0; a < F; ++a) {
    const st v = C[a * F + a];
    dgain[a] = kind == kSquashSin
                   ? amp[a] * std::exp(-st(0.5) * v) * std::cos(mu[a])
                   : amp[a] *
                         (9 * std::exp(-st(0.5) * v) * std::cos(mu[a]) +
                          3 * std::exp(-st(4.5) * v) * std::cos(3 * mu[a])) /
                         8;
  }
}

template <typename st>
void squash_backward(int kind, const st* amp, const st* mu, const st* C, int64_t F,
                     const st* g_mg, const st* g_Sg, const st* g_dgain, st* g_mu, st* g_C) {
  if (kind == kSquashNone) {
    for (int64_t a = 0; a < F; ++a) g_mu[a] += g_mg[a];
    for (int64_t i = 0; i < F * F; ++i) g_C[i] += g_Sg[i];
    return;
  }
  const int64_t K = kind == kSquashSin ? F : 2 * F;
  ScratchBuf<st> m2(K), C2(K * K), ms(K), cs(K * K), mix(K), g_ms(K), g_cs(K * K), g_m2(K, 0),
      g_C2(K * K, 0);
  sine_inputs<st>(kind, amp, mu, C, F, m2.data(), C2.data(), mix.data());
  unit_sine(m2.data(), C2.data(), K, ms.data(), cs.data());
  for (int64_t a = 0; a < K; ++a) {
    g_ms[a] = mix[a] * g_mg[a % F];
    for (int64_t b = 0; b < K; ++b) g_cs[a * K + b] = mix[a] * mix[b] * g_Sg[(a % F) * F + b % F];
  }
  unit_sine_backward(m2.data(), C2.data(), K, ms.data(), g_ms.data(), g_cs.data(), g_m2.data(),
                     g_C2.data());
  for (int64_t a = 0; a < K; ++a) {
    const int64_t fa = a % F;
    const st sa = a < F ? st(1) : st(3);
    g_mu[fa] += sa * g_m2[a];
    for (int64_t b = 0; b < K; ++b) g_C[fa * F + b % F] += sa * (b < F ? st(1) : st(3)) * g_C2[a * K + b];
  }
  for (int64_t a = 0; a < F; ++a) {
    const st v = C[a * F + a], g = g_dgain[a];
    if (kind == kSquashSin) {
      const st ev = std::exp(-st(0.5) * v);
      g_mu[a] -= g * amp[a] * ev * std::sin(mu[a]);
      g_C[a * F + a] -= g * st(0.5) * amp[a] * ev * std::cos(mu[a]);
    } else {
      const st e1 = std::exp(-st(0.5) * v), e3 = std::exp(-st(4.5) * v);
      g_mu[a] -= g * amp[a] * (9 * e1 * std::sin(mu[a]) + 9 * e3 * std::sin(3 * mu[a])) / 8;
      g_C[a * F + a] -= g * amp[a] * (st(4.5) * e1 * std::cos(mu[a]) +
                                      st(13.5) * e3 * std::cos(3 * mu[a])) / 8;
    }
  }
}

}  // namespace

namespace {

// Which state features a step reads (safe_pilco.features.StateFeatures): the angle indices into
// x, and the indices into phi = [x, sin th, cos th] read by the controller and by the model.
struct StepFeatures {
  std::vector<int64_t> angles, pol, mod;
  int64_t D = 0, Dp = 0;
  bool no_angles = true;  // phi = x
  bool pol_all = true;    // pol = 0..Dp-1: the controller reads all of phi

  StepFeatures(int64_t D_, std::vector<int64_t> angles_, std::vector<int64_t> pol_,
               std::vector<int64_t> mod_)
      : angles(std::move(angles_)), pol(std::move(pol_)), mod(std::move(mod_)), D(D_) {
    Dp = D + 2 * static_cast<int64_t>(angles.size());
    for (int64_t a : angles) TORCH_CHECK(a >= 0 && a < D, "angles: indices into the state");
    for (const auto* dims : {&pol, &mod}) {
      TORCH_CHECK(!dims->empty(), "policy and model dims must not be empty");
      for (int64_t i : *dims) TORCH_CHECK(i >= 0 && i < Dp, "feature dims: indices into phi");
    }
    no_angles = angles.empty();
    pol_all = static_cast<int64_t>(pol.size()) == Dp;
    for (int64_t i = 0; pol_all && i < Dp; ++i) pol_all = pol[i] == i;
  }
};

// The Gaussian v = [th, th + pi/2] (2K dims) whose sines are the features' sines and cosines:
// mean mv, cov Cv with every block S[th, th] (as sine_inputs does for the squashing). Cv[K + j, i]
// reads S[th_i, th_j], the entry trig.py's Cov[cos th_j, sin th_i] reads, so that the gradients
// land on the same entries of S.
template <typename st>
void angle_sines(const st* m, const st* S, int64_t D, const std::vector<int64_t>& A, st* mv,
                 st* Cv) {
  const int64_t K = static_cast<int64_t>(A.size()), K2 = 2 * K;
  const st half_pi = st(1.5707963267948966);
  for (int64_t a = 0; a < K2; ++a) mv[a] = m[A[a % K]] + (a < K ? st(0) : half_pi);
  for (int64_t a = 0; a < K2; ++a)
    for (int64_t b = 0; b < K2; ++b)
      Cv[a * K2 + b] = a >= K && b < K ? S[A[b] * D + A[a - K]] : S[A[a % K] * D + A[b % K]];
}

// Moments of phi = [x, sin th, cos th] for x ~ N(m, S) (D dims; trig.py's trig_moments):
// mp (Dp), Sp (Dp x Dp), Cx = Cov[x, phi] (D x Dp). The trigonometric block is unit_sine of
// angle_sines; the cross terms are Stein's Cov[x, sin th] = S[:, th] E[cos th] and
// Cov[x, cos th] = -S[:, th] E[sin th].
template <typename st>
void trig_forward(const st* m, const st* S, int64_t D, const std::vector<int64_t>& A, st* mp,
                  st* Sp, st* Cx) {
  const int64_t K = static_cast<int64_t>(A.size()), K2 = 2 * K, Dp = D + K2;
  ScratchBuf<st> mv(K2), Cv(K2 * K2), ms(K2), cs(K2 * K2);
  angle_sines(m, S, D, A, mv.data(), Cv.data());
  unit_sine(mv.data(), Cv.data(), K2, ms.data(), cs.data());  // ms = [E sin th, E cos th]
  for (int64_t d = 0; d < D; ++d) mp[d] = m[d];
  for (int64_t a = 0; a < K2; ++a) mp[D + a] = ms[a];
  for (int64_t r = 0; r < D; ++r) {
    for (int64_t c = 0; c < D; ++c) Sp[r * Dp + c] = Cx[r * Dp + c] = S[r * D + c];
    for (int64_t a = 0; a < K2; ++a) {
      const st stein = a < K ? ms[K + a] : -ms[a - K];
      Sp[r * Dp + D + a] = Sp[(D + a) * Dp + r] = Cx[r * Dp + D + a] = S[r * D + A[a % K]] * stein;
    }
  }
  for (int64_t a = 0; a < K2; ++a)
    for (int64_t b = 0; b < K2; ++b) Sp[(D + a) * Dp + D + b] = cs[a * K2 + b];
}

// Adds to gm (D), gS (D x D) the vector-Jacobian product of trig_forward with the gradients gmp
// (Dp), gSp (Dp x Dp) and gCx (D x Dp) of its outputs (each entry of S as read: no symmetrising).
template <typename st>
void trig_backward(const st* m, const st* S, int64_t D, const std::vector<int64_t>& A,
                   const st* gmp, const st* gSp, const st* gCx, st* gm, st* gS) {
  const int64_t K = static_cast<int64_t>(A.size()), K2 = 2 * K, Dp = D + K2;
  for (int64_t d = 0; d < D; ++d) gm[d] += gmp[d];
  for (int64_t r = 0; r < D; ++r)
    for (int64_t c = 0; c < D; ++c) gS[r * D + c] += gSp[r * Dp + c] + gCx[r * Dp + c];
  if (K == 0) return;
  ScratchBuf<st> mv(K2), Cv(K2 * K2), ms(K2), cs(K2 * K2), g_ms(K2), g_cs(K2 * K2),
      g_mv(K2, st(0)), g_Cv(K2 * K2, st(0));
  angle_sines(m, S, D, A, mv.data(), Cv.data());
  unit_sine(mv.data(), Cv.data(), K2, ms.data(), cs.data());
  for (int64_t a = 0; a < K2; ++a) g_ms[a] = gmp[D + a];
  // The Stein blocks S[:, th] E[cos th] and -S[:, th] E[sin th] (twice in Sp, once in Cx).
  for (int64_t a = 0; a < K2; ++a)
    for (int64_t r = 0; r < D; ++r) {
      const st h = gSp[r * Dp + D + a] + gSp[(D + a) * Dp + r] + gCx[r * Dp + D + a];
      const st stein = a < K ? ms[K + a] : -ms[a - K];
      gS[r * D + A[a % K]] += h * stein;
      if (a < K) g_ms[K + a] += S[r * D + A[a]] * h;
      else g_ms[a - K] -= S[r * D + A[a - K]] * h;
    }
  for (int64_t a = 0; a < K2; ++a)
    for (int64_t b = 0; b < K2; ++b) g_cs[a * K2 + b] = gSp[(D + a) * Dp + D + b];
  unit_sine_backward(mv.data(), Cv.data(), K2, ms.data(), g_ms.data(), g_cs.data(), g_mv.data(),
                     g_Cv.data());
  for (int64_t a = 0; a < K2; ++a) {
    gm[A[a % K]] += g_mv[a];
    for (int64_t b = 0; b < K2; ++b) {
      if (a >= K && b < K) gS[A[b] * D + A[a - K]] += g_Cv[a * K2 + b];
      else gS[A[a % K] * D + A[b % K]] += g_Cv[a * K2 + b];
    }
  }
}

// (L, k) mean and (L, k, k) cov of the coordinates dims of (L, Dp) mp and (L, Dp, Dp) Sp.
template <typename st>
void gather_marginal(const at::Tensor& mp, const at::Tensor& Sp, const std::vector<int64_t>& dims,
                     at::Tensor& mo, at::Tensor& So) {
  const int64_t L = mp.size(0), Dp = mp.size(1), k = static_cast<int64_t>(dims.size());
  const st* pm = mp.data_ptr<st>();
  const st* pS = Sp.data_ptr<st>();
  st* om = mo.data_ptr<st>();
  st* oS = So.data_ptr<st>();
  for (int64_t l = 0; l < L; ++l)
    for (int64_t i = 0; i < k; ++i) {
      om[l * k + i] = pm[l * Dp + dims[i]];
      for (int64_t j = 0; j < k; ++j)
        oS[(l * k + i) * k + j] = pS[(l * Dp + dims[i]) * Dp + dims[j]];
    }
}

// Positions of pilco_step_forward's saved tensors (its output from index 3 on): 13 of the step,
// then the 11 of the controller's and the 11 of the model's se_moments_forward, then mean_f.
enum StepSaved : int {
  kUMeanT, kUCovT, kCT, kDGain, kCU, kZMean, kZ, kCD, kCxz, kPolMean, kPolCov, kPhiCov, kCx,
  kCtrlSaved, kModelSaved = kCtrlSaved + 11, kModelMean = kModelSaved + 11, kNumSaved
};

}  // namespace

// Forward of the step. Returns {m', S', bad (L,) int8: S' has no Cholesky factor, then the saved
// tensors in the order of StepSaved: u_mean~ (L,F), u_cov~ (L,F,F), C~ (L,Pn,F), dgain (L,F),
// C_u (L,Pn,F), z_mean (L,E), Z (L,E,E), C_d (L,E,D), Cxz (L,D,E), the controller's input
// mean (L,Pn) and cov (L,Pn,Pn), Sp (L,Dp,Dp), Cx (L,D,Dp) (the last four alias mean and cov
// where the features are the state), 11 controller and 11 model tensors of se_moments_forward,
// the model's mean_f}.
std::vector<at::Tensor> pilco_step_forward(
    const at::Tensor& mean, const at::Tensor& cov, const at::Tensor& cX, const at::Tensor& cil,
    const at::Tensor& clsf, const at::Tensor& cbeta, const at::Tensor& amp, int64_t squash,
    const at::Tensor& gX, const at::Tensor& gil, const at::Tensor& glsf, const at::Tensor& gbeta,
    const at::Tensor& inv_k, const StepFeatures& feat, bool need_grad, bool need_ctrl_grad,
    bool need_model_grad) {
  TORCH_CHECK(squash >= kSquashNone && squash <= kSquashSat, "squash: 0, 1 or 2");
  const int64_t L = mean.size(0), D = mean.size(1), F = cil.size(1), Dp = feat.Dp;
  const int64_t Pn = static_cast<int64_t>(feat.pol.size()), Mn = static_cast<int64_t>(feat.mod.size());
  const int64_t E = Mn + F;
  TORCH_CHECK(feat.D == D, "features: state dim");
  TORCH_CHECK(cX.size(2) == Pn && cil.size(2) == Pn, "controller: inputs phi[pol]");
  TORCH_CHECK(gX.size(2) == E && gil.size(1) == D, "model: inputs [phi[mod], u], outputs x");
  TORCH_CHECK(squash == kSquashNone || (amp.numel() == F && amp.is_contiguous()),
              "amplitude must be (F,)");
  const auto opts = mean.options();
  at::Tensor phi_mean = mean, phi_cov = cov, cx = cov;
  if (!feat.no_angles) {
    phi_mean = pool_empty({L, Dp}, opts);
    phi_cov = pool_empty({L, Dp, Dp}, opts);
    cx = pool_empty({L, D, Dp}, opts);
    AT_DISPATCH_FLOATING_TYPES(mean.scalar_type(), "pilco_step_forward_trig", [&] {
      for (int64_t l = 0; l < L; ++l)
        trig_forward<scalar_t>(mean.data_ptr<scalar_t>() + l * D,
                               cov.data_ptr<scalar_t>() + l * D * D, D, feat.angles,
                               phi_mean.data_ptr<scalar_t>() + l * Dp,
                               phi_cov.data_ptr<scalar_t>() + l * Dp * Dp,
                               cx.data_ptr<scalar_t>() + l * D * Dp);
    });
  }
  at::Tensor pol_mean = phi_mean, pol_cov = phi_cov;
  if (!feat.pol_all) {
    pol_mean = pool_empty({L, Pn}, opts);
    pol_cov = pool_empty({L, Pn, Pn}, opts);
    AT_DISPATCH_FLOATING_TYPES(mean.scalar_type(), "pilco_step_forward_pol", [&] {
      gather_marginal<scalar_t>(phi_mean, phi_cov, feat.pol, pol_mean, pol_cov);
    });
  }
  auto ctrl = se_moments_forward(pol_mean, pol_cov, cX, cil, clsf, cbeta, at::Tensor(), need_grad,
                                 need_grad && need_ctrl_grad);
  at::Tensor u_mean = pool_empty({L, F}, opts), u_cov = pool_empty({L, F, F}, opts);
  at::Tensor dgain = pool_empty({L, F}, opts), C_u = pool_empty({L, Pn, F}, opts);
  at::Tensor z_mean = pool_empty({L, E}, opts), Z = pool_empty({L, E, E}, opts);
  at::Tensor cxz = pool_empty({L, D, E}, opts);
  AT_DISPATCH_FLOATING_TYPES(mean.scalar_type(), "pilco_step_forward_a", [&] {
    using st = scalar_t;
    const st* pmt = ctrl[0].data_ptr<st>();
    const st* pct = ctrl[1].data_ptr<st>();
    const st* pCt = ctrl[2].data_ptr<st>();
    const st* pa = squash == kSquashNone ? nullptr : amp.data_ptr<st>();
    const auto& pol = feat.pol;
    const auto& mod = feat.mod;
    for (int64_t l = 0; l < L; ++l) {
      st* um = u_mean.data_ptr<st>() + l * F;
      st* uc = u_cov.data_ptr<st>() + l * F * F;
      st* dg = dgain.data_ptr<st>() + l * F;
      squash_forward<st>(static_cast<int>(squash), pa, pmt + l * F, pct + l * F * F, F, um, uc,
                         dg);
      st* Cu = C_u.data_ptr<st>() + l * Pn * F;
      for (int64_t p = 0; p < Pn; ++p)
        for (int64_t f = 0; f < F; ++f) Cu[p * F + f] = pCt[(l * Pn + p) * F + f] * dg[f];
      const st* mp = phi_mean.data_ptr<st>() + l * Dp;
      const st* Sp = phi_cov.data_ptr<st>() + l * Dp * Dp;
      const st* Cx = cx.data_ptr<st>() + l * D * Dp;
      st* zm = z_mean.data_ptr<st>() + l * E;
      st* z = Z.data_ptr<st>() + l * E * E;
      st* cz = cxz.data_ptr<st>() + l * D * E;
      for (int64_t i = 0; i < Mn; ++i) zm[i] = mp[mod[i]];
      for (int64_t f = 0; f < F; ++f) zm[Mn + f] = um[f];
      for (int64_t i = 0; i < Mn; ++i) {
        for (int64_t j = 0; j < Mn; ++j) z[i * E + j] = Sp[mod[i] * Dp + mod[j]];
        for (int64_t f = 0; f < F; ++f) {  // Cov[phi_mod, u] = Sp[mod, pol] C_u
          st sum = 0;
          for (int64_t p = 0; p < Pn; ++p) sum += Sp[mod[i] * Dp + pol[p]] * Cu[p * F + f];
          z[i * E + Mn + f] = sum;
          z[(Mn + f) * E + i] = sum;
        }
      }
      for (int64_t f = 0; f < F; ++f)
        for (int64_t g = 0; g < F; ++g) z[(Mn + f) * E + Mn + g] = uc[f * F + g];
      for (int64_t r = 0; r < D; ++r) {  // Cov[x, z] = [Cx[:, mod], Cx[:, pol] C_u]
        for (int64_t i = 0; i < Mn; ++i) cz[r * E + i] = Cx[r * Dp + mod[i]];
        for (int64_t f = 0; f < F; ++f) {
          st sum = 0;
          for (int64_t p = 0; p < Pn; ++p) sum += Cx[r * Dp + pol[p]] * Cu[p * F + f];
          cz[r * E + Mn + f] = sum;
        }
      }
    }
  });
  auto model = se_moments_forward(z_mean, Z, gX, gil, glsf, gbeta, inv_k, need_grad,
                                  need_grad && need_model_grad);
  at::Tensor m_next = pool_empty({L, D}, opts), S_next = pool_empty({L, D, D}, opts);
  at::Tensor bad = pool_zeros({L}, opts.dtype(at::kChar));
  AT_DISPATCH_FLOATING_TYPES(mean.scalar_type(), "pilco_step_forward_b", [&] {
    using st = scalar_t;
    ScratchBuf<st> cxd(D * D), inv(D * D), work(2 * D * D);
    for (int64_t l = 0; l < L; ++l) {
      const st* m = mean.data_ptr<st>() + l * D;
      const st* S = cov.data_ptr<st>() + l * D * D;
      const st* md = model[0].data_ptr<st>() + l * D;
      const st* Sd = model[1].data_ptr<st>() + l * D * D;
      const st* Cd = model[2].data_ptr<st>() + l * E * D;
      const st* cz = cxz.data_ptr<st>() + l * D * E;
      st* mn = m_next.data_ptr<st>() + l * D;
      st* Sn = S_next.data_ptr<st>() + l * D * D;
      for (int64_t d = 0; d < D; ++d) mn[d] = m[d] + md[d];
      for (int64_t d = 0; d < D; ++d)
        for (int64_t c = 0; c < D; ++c) {
          st sum = 0;
          for (int64_t e = 0; e < E; ++e) sum += cz[d * E + e] * Cd[e * D + c];
          cxd[d * D + c] = sum;
        }
      for (int64_t d = 0; d < D; ++d)
        for (int64_t c = 0; c < D; ++c)
          Sn[d * D + c] = st(0.5) * (S[d * D + c] + S[c * D + d] + Sd[d * D + c] + Sd[c * D + d]) +
                          cxd[d * D + c] + cxd[c * D + d];
      if (std::isnan(spd_inverse_logdet(Sn, D, inv.data(), work.data())))
        bad.data_ptr<int8_t>()[l] = 1;
    }
  });
  std::vector<at::Tensor> out{m_next, S_next, bad};
  if (!need_grad) return out;
  for (const at::Tensor& t : {ctrl[0], ctrl[1], ctrl[2], dgain, C_u, z_mean, Z, model[2], cxz,
                              pol_mean, pol_cov, phi_cov, cx})
    out.push_back(t);
  for (size_t i = 3; i < ctrl.size(); ++i) out.push_back(ctrl[i]);
  for (size_t i = 3; i < model.size(); ++i) out.push_back(model[i]);
  out.push_back(model[0]);
  return out;
}

// Gradients {g_mean, g_cov, g_cX, g_cil, g_clsf, g_cbeta, g_gX, g_gil, g_glsf, g_gbeta} (term
// gradients empty unless requested) of <g_m', m'> + <g_S', S'>; `saved` is the tail of
// pilco_step_forward's output (from index 3).
std::vector<at::Tensor> pilco_step_backward(
    const at::Tensor& mean, const at::Tensor& cov, const at::Tensor& cX, const at::Tensor& cil,
    const at::Tensor& clsf, const at::Tensor& cbeta, const at::Tensor& amp, int64_t squash,
    const at::Tensor& gX, const at::Tensor& gil, const at::Tensor& glsf, const at::Tensor& gbeta,
    const StepFeatures& feat, bool latent, const std::vector<at::Tensor>& saved,
    const at::Tensor& g_mn_in, const at::Tensor& g_Sn_in, bool need_ctrl_grad,
    bool need_model_grad) {
  const int64_t L = mean.size(0), D = mean.size(1), F = cil.size(1), Dp = feat.Dp;
  const int64_t Pn = static_cast<int64_t>(feat.pol.size()), Mn = static_cast<int64_t>(feat.mod.size());
  const int64_t E = Mn + F;
  TORCH_CHECK(saved.size() == kNumSaved, "pilco_step_backward: saved tensors");
  const at::Tensor &u_mean_t = saved[kUMeanT], &u_cov_t = saved[kUCovT], &C_t = saved[kCT];
  const at::Tensor &dgain = saved[kDGain], &C_u = saved[kCU], &z_mean = saved[kZMean];
  const at::Tensor &Z = saved[kZ], &C_d = saved[kCD], &cxz = saved[kCxz];
  const at::Tensor &pol_mean = saved[kPolMean], &pol_cov = saved[kPolCov];
  const at::Tensor &phi_cov = saved[kPhiCov], &cx = saved[kCx];
  auto cs = [&](int i) -> const at::Tensor& { return saved[kCtrlSaved + i]; };
  auto ms = [&](int i) -> const at::Tensor& { return saved[kModelSaved + i]; };
  const at::Tensor& model_mean = saved[kModelMean];
  const at::Tensor g_mn = g_mn_in.contiguous(), g_Sn = g_Sn_in.contiguous();
  const auto opts = mean.options();
  // Step 5 and the output side of 4: gradients of mu_d, S_d, C_d and of Cov[x, z].
  at::Tensor g_md = g_mn, g_Sd = pool_empty({L, D, D}, opts), g_Cd = pool_empty({L, E, D}, opts);
  at::Tensor g_mean = g_mn.clone(), g_cov = pool_empty({L, D, D}, opts);
  at::Tensor g_cxz = pool_empty({L, D, E}, opts);
  AT_DISPATCH_FLOATING_TYPES(mean.scalar_type(), "pilco_step_backward_a", [&] {
    using st = scalar_t;
    ScratchBuf<st> sym(D * D);
    for (int64_t l = 0; l < L; ++l) {
      const st* gS = g_Sn.data_ptr<st>() + l * D * D;
      const st* cz = cxz.data_ptr<st>() + l * D * E;
      const st* Cd = C_d.data_ptr<st>() + l * E * D;
      st* gsd = g_Sd.data_ptr<st>() + l * D * D;
      st* gcd = g_Cd.data_ptr<st>() + l * E * D;
      st* gc = g_cov.data_ptr<st>() + l * D * D;
      st* gcz = g_cxz.data_ptr<st>() + l * D * E;
      for (int64_t d = 0; d < D; ++d)
        for (int64_t c = 0; c < D; ++c) sym[d * D + c] = st(0.5) * (gS[d * D + c] + gS[c * D + d]);
      for (int64_t i = 0; i < D * D; ++i) {
        gsd[i] = sym[i];
        gc[i] = sym[i];
      }
      // Cov[x, Delta] = Cxz C_d enters as cxd + cxd^T: its gradient is 2 sym.
      for (int64_t e = 0; e < E; ++e)
        for (int64_t c = 0; c < D; ++c) {
          st sum = 0;
          for (int64_t d = 0; d < D; ++d) sum += cz[d * E + e] * 2 * sym[d * D + c];
          gcd[e * D + c] = sum;
        }
      for (int64_t d = 0; d < D; ++d)
        for (int64_t e = 0; e < E; ++e) {
          st sum = 0;
          for (int64_t c = 0; c < D; ++c) sum += 2 * sym[d * D + c] * Cd[e * D + c];
          gcz[d * E + e] = sum;
        }
    }
  });
  auto gm = se_moments_backward(z_mean, Z, gX, gil, glsf, gbeta, latent, model_mean, ms(0), ms(1),
                                ms(2), ms(3), ms(4), ms(5), ms(6), ms(7), ms(8), ms(9), ms(10),
                                g_md, g_Sd, g_Cd, need_model_grad);
  // Steps 3 and 2 backward: to the features' moments and the controller's outputs (mu~, S~, C~).
  at::Tensor g_pm = pool_zeros({L, Dp}, opts), g_pS = pool_zeros({L, Dp, Dp}, opts);
  at::Tensor g_pcx = pool_zeros({L, D, Dp}, opts);
  at::Tensor g_ut = pool_zeros({L, F}, opts), g_Ut = pool_zeros({L, F, F}, opts);
  at::Tensor g_Ct = pool_empty({L, Pn, F}, opts);
  AT_DISPATCH_FLOATING_TYPES(mean.scalar_type(), "pilco_step_backward_b", [&] {
    using st = scalar_t;
    const st* pa = squash == kSquashNone ? nullptr : amp.data_ptr<st>();
    const auto& pol = feat.pol;
    const auto& mod = feat.mod;
    ScratchBuf<st> g_um(F), g_uc(F * F), g_dg(F), g_Cu(Pn * F);
    for (int64_t l = 0; l < L; ++l) {
      const st* gzm = gm[0].data_ptr<st>() + l * E;
      const st* gz = gm[1].data_ptr<st>() + l * E * E;
      const st* gcz = g_cxz.data_ptr<st>() + l * D * E;
      const st* Cu = C_u.data_ptr<st>() + l * Pn * F;
      const st* Ct = C_t.data_ptr<st>() + l * Pn * F;
      const st* dg = dgain.data_ptr<st>() + l * F;
      const st* Sp = phi_cov.data_ptr<st>() + l * Dp * Dp;
      const st* Cx = cx.data_ptr<st>() + l * D * Dp;
      st* gmp = g_pm.data_ptr<st>() + l * Dp;
      st* gSp = g_pS.data_ptr<st>() + l * Dp * Dp;
      st* gCx = g_pcx.data_ptr<st>() + l * D * Dp;
      std::fill(g_Cu.begin(), g_Cu.end(), st(0));
      for (int64_t i = 0; i < Mn; ++i) gmp[mod[i]] += gzm[i];
      for (int64_t f = 0; f < F; ++f) g_um[f] = gzm[Mn + f];
      for (int64_t i = 0; i < Mn; ++i) {
        for (int64_t j = 0; j < Mn; ++j) gSp[mod[i] * Dp + mod[j]] += gz[i * E + j];
        for (int64_t f = 0; f < F; ++f) {  // Z's block Sp[mod, pol] C_u, in two places
          const st g = gz[i * E + Mn + f] + gz[(Mn + f) * E + i];
          for (int64_t p = 0; p < Pn; ++p) {
            gSp[mod[i] * Dp + pol[p]] += g * Cu[p * F + f];
            g_Cu[p * F + f] += Sp[mod[i] * Dp + pol[p]] * g;
          }
        }
      }
      for (int64_t f = 0; f < F; ++f)
        for (int64_t g = 0; g < F; ++g) g_uc[f * F + g] = gz[(Mn + f) * E + Mn + g];
      for (int64_t r = 0; r < D; ++r) {  // Cxz = [Cx[:, mod], Cx[:, pol] C_u]
        for (int64_t i = 0; i < Mn; ++i) gCx[r * Dp + mod[i]] += gcz[r * E + i];
        for (int64_t f = 0; f < F; ++f) {
          const st g = gcz[r * E + Mn + f];
          for (int64_t p = 0; p < Pn; ++p) {
            gCx[r * Dp + pol[p]] += g * Cu[p * F + f];
            g_Cu[p * F + f] += Cx[r * Dp + pol[p]] * g;
          }
        }
      }
      // C_u = C~ diag(dgain).
      st* gct = g_Ct.data_ptr<st>() + l * Pn * F;
      for (int64_t f = 0; f < F; ++f) g_dg[f] = 0;
      for (int64_t p = 0; p < Pn; ++p)
        for (int64_t f = 0; f < F; ++f) {
          gct[p * F + f] = g_Cu[p * F + f] * dg[f];
          g_dg[f] += g_Cu[p * F + f] * Ct[p * F + f];
        }
      squash_backward<st>(static_cast<int>(squash), pa, u_mean_t.data_ptr<st>() + l * F,
                          u_cov_t.data_ptr<st>() + l * F * F, F, g_um.data(), g_uc.data(),
                          g_dg.data(), g_ut.data_ptr<st>() + l * F,
                          g_Ut.data_ptr<st>() + l * F * F);
    }
  });
  auto gc = se_moments_backward(pol_mean, pol_cov, cX, cil, clsf, cbeta, false, u_mean_t, cs(0),
                                cs(1), cs(2), cs(3), cs(4), cs(5), cs(6), cs(7), cs(8), cs(9),
                                cs(10), g_ut, g_Ut, g_Ct, need_ctrl_grad);
  // Step 1's input phi[pol], then step 0: the features' moments back to m and S.
  AT_DISPATCH_FLOATING_TYPES(mean.scalar_type(), "pilco_step_backward_c", [&] {
    using st = scalar_t;
    const auto& pol = feat.pol;
    for (int64_t l = 0; l < L; ++l) {
      const st* gpm = gc[0].data_ptr<st>() + l * Pn;
      const st* gpS = gc[1].data_ptr<st>() + l * Pn * Pn;
      st* gmp = g_pm.data_ptr<st>() + l * Dp;
      st* gSp = g_pS.data_ptr<st>() + l * Dp * Dp;
      for (int64_t p = 0; p < Pn; ++p) {
        gmp[pol[p]] += gpm[p];
        for (int64_t q = 0; q < Pn; ++q) gSp[pol[p] * Dp + pol[q]] += gpS[p * Pn + q];
      }
      trig_backward<st>(mean.data_ptr<st>() + l * D, cov.data_ptr<st>() + l * D * D, D,
                        feat.angles, gmp, gSp, g_pcx.data_ptr<st>() + l * D * Dp,
                        g_mean.data_ptr<st>() + l * D, g_cov.data_ptr<st>() + l * D * D);
    }
  });
  return {g_mean, g_cov, gc[2], gc[3], gc[4], gc[5], gm[2], gm[3], gm[4], gm[5]};
}

// ---------------------------------------------------------------------------------------------
// T steps of pilco_step_forward in one call (PILCO.propagate's fast path), and the backward pass
// through time. The per-step saved tensors stay in C++ (RolloutState), owned by the autograd
// node: they are released with the graph (so a retained graph can be differentiated again).

struct RolloutState {
  std::vector<std::vector<at::Tensor>> steps;  // per step: saved tensors of pilco_step_forward
  std::vector<at::Tensor> means, covs;         // step inputs (L, D), (L, D, D)
  std::vector<int64_t> angles, pol, mod;       // the state features
  bool latent = false;
};

// This thread's tensor pools of the rollout's forward and of its backward (the backward's
// tensors live until the next backward), and their release.
TensorPool& rollout_forward_pool() {
  thread_local TensorPool pool;
  return pool;
}
TensorPool& rollout_backward_pool() {
  thread_local TensorPool pool;
  return pool;
}
int64_t rollout_pool_bytes() {
  return rollout_forward_pool().held_bytes() + rollout_backward_pool().held_bytes();
}
int64_t release_rollout_pools() {
  return rollout_forward_pool().release() + rollout_backward_pool().release();
}

// angles, pol, mod: the state features (StepFeatures); an empty pol or mod stands for all of phi.
std::tuple<at::Tensor, at::Tensor, at::Tensor, std::shared_ptr<RolloutState>> pilco_rollout_forward(
    const at::Tensor& mean, const at::Tensor& cov, const at::Tensor& cX, const at::Tensor& cil,
    const at::Tensor& clsf, const at::Tensor& cbeta, const at::Tensor& amp, int64_t squash,
    const at::Tensor& gX, const at::Tensor& gil, const at::Tensor& glsf, const at::Tensor& gbeta,
    const at::Tensor& inv_k, int64_t horizon, const std::vector<int64_t>& angles,
    const std::vector<int64_t>& pol, const std::vector<int64_t>& mod, bool need_grad,
    bool need_ctrl_grad, bool need_model_grad) {
  TORCH_CHECK(horizon >= 1, "horizon must be >= 1");
  TORCH_CHECK(mean.dim() == 2 && cov.dim() == 3, "mean (L, D), cov (L, D, D)");
  const int64_t D = mean.size(1);
  auto state = std::make_shared<RolloutState>();
  state->latent = inv_k.defined() && inv_k.numel() > 0;
  state->angles = angles;
  std::vector<int64_t> all(D + 2 * static_cast<int64_t>(angles.size()));
  for (size_t d = 0; d < all.size(); ++d) all[d] = static_cast<int64_t>(d);
  state->pol = pol.empty() ? all : pol;
  state->mod = mod.empty() ? all : mod;
  const StepFeatures feat(D, state->angles, state->pol, state->mod);
  // The steps' tensors come from this thread's pool: the previous rollout's, where its graph
  // has been freed (see TensorPool).
  const ActivePool active(rollout_forward_pool());
  std::vector<at::Tensor> means{mean}, covs{cov}, bads;
  at::Tensor m = mean, S = cov;
  for (int64_t t = 0; t < horizon; ++t) {
    std::vector<at::Tensor> out;
    try {
      out = pilco_step_forward(m, S, cX, cil, clsf, cbeta, amp, squash, gX, gil, glsf, gbeta,
                               inv_k, feat, need_grad, need_ctrl_grad, need_model_grad);
    } catch (const c10::Error& exc) {
      TORCH_CHECK(false, "step ", t + 1, " failed: ", exc.what_without_backtrace());
    }
    if (need_grad) {
      state->means.push_back(m);
      state->covs.push_back(S);
      state->steps.emplace_back(out.begin() + 3, out.end());
    }
    m = out[0];
    S = out[1];
    means.push_back(m);
    covs.push_back(S);
    bads.push_back(out[2]);
  }
  return {at::stack(means, 1), at::stack(covs, 1), at::stack(bads, 1), state};
}

// Gradients {g_mean0, g_cov0, g_cX, g_cil, g_clsf, g_cbeta, g_gX, g_gil, g_glsf, g_gbeta} of
// <g_means, means> + <g_covs, covs> (means (L, T+1, D), covs (L, T+1, D, D)).
std::vector<at::Tensor> pilco_rollout_backward(
    const std::shared_ptr<RolloutState>& state, const at::Tensor& cX, const at::Tensor& cil,
    const at::Tensor& clsf, const at::Tensor& cbeta, const at::Tensor& amp, int64_t squash,
    const at::Tensor& gX, const at::Tensor& gil, const at::Tensor& glsf, const at::Tensor& gbeta,
    const at::Tensor& g_means, const at::Tensor& g_covs, bool need_ctrl_grad,
    bool need_model_grad) {
  const int64_t T = static_cast<int64_t>(state->steps.size());
  TORCH_CHECK(T > 0, "pilco_rollout_backward: nothing saved (forward without gradients)");
  const StepFeatures feat(state->means[0].size(1), state->angles, state->pol, state->mod);
  at::Tensor g_m = g_means.select(1, T).contiguous(), g_S = g_covs.select(1, T).contiguous();
  std::vector<at::Tensor> total(8);
  const ActivePool active(rollout_backward_pool());
  for (int64_t t = T - 1; t >= 0; --t) {
    auto g = pilco_step_backward(state->means[t], state->covs[t], cX, cil, clsf, cbeta, amp,
                                 squash, gX, gil, glsf, gbeta, feat, state->latent,
                                 state->steps[t], g_m, g_S, need_ctrl_grad, need_model_grad);
    for (int i = 0; i < 8; ++i) {
      if (g[2 + i].numel() == 0) continue;
      if (total[i].defined()) total[i].add_(g[2 + i]);
      else total[i] = g[2 + i];
    }
    g_m = g[0].add_(g_means.select(1, t));
    g_S = g[1].add_(g_covs.select(1, t));
  }
  std::vector<at::Tensor> out{g_m, g_S};
  const auto opts = g_m.options();
  for (auto& t : total) out.push_back(t.defined() ? t : at::empty({0}, opts));
  return out;
}

void register_se_moments(pybind11::module& m) {
  // module_local: two builds of the extension (flavours, checkouts) can be loaded in one process.
  pybind11::class_<RolloutState, std::shared_ptr<RolloutState>>(
      m, "RolloutState", "Saved tensors of pilco_rollout_forward (opaque)",
      pybind11::module_local());
  m.def("se_moments_forward", &se_moments_forward, "SE moment matching, forward",
        pybind11::call_guard<pybind11::gil_scoped_release>());
  m.def("se_moments_backward", &se_moments_backward, "SE moment matching, backward",
        pybind11::call_guard<pybind11::gil_scoped_release>());
  m.def("rollout_pool_bytes", &rollout_pool_bytes,
        "Bytes the calling thread's rollout tensor pools hold between rollouts");
  m.def("release_rollout_pools", &release_rollout_pools,
        "Free the calling thread's rollout tensor pools; returns the bytes they held");
  m.def("pilco_rollout_forward", &pilco_rollout_forward, "T PILCO propagation steps, forward",
        pybind11::call_guard<pybind11::gil_scoped_release>());
  m.def("pilco_rollout_backward", &pilco_rollout_backward,
        "T PILCO propagation steps, backward through time",
        pybind11::call_guard<pybind11::gil_scoped_release>());
}
