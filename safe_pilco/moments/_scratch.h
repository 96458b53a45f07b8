// Allocation helpers of the fused kernels.
//
// ScratchBuf: the fixed-size scratch arrays of the per-task E x E algebra without a heap
// allocation per use. A rollout step ran ~450 small std::vector allocations (11 per forward task,
// ~50 per backward entry): at n <= 100 malloc and free were a quarter of the rollout's time.
//
// TensorPool: the ~55 tensors a rollout step creates (forward, and as many in the backward),
// reused by the next rollout of the same shapes instead of allocated again.
#ifndef SAFE_PILCO_SCRATCH_H
#define SAFE_PILCO_SCRATCH_H

#include <ATen/ATen.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <memory>
#include <utility>
#include <vector>

// n elements, all set to `value`: in the object itself when n <= N, else on the heap.
template <typename T, int64_t N = 256>
class ScratchBuf {
 public:
  explicit ScratchBuf(int64_t n, T value = T(0)) : n_(n) {
    if (n > N) heap_.reset(new T[n]);
    std::fill(data(), data() + n, value);
  }
  ScratchBuf(const ScratchBuf&) = delete;
  ScratchBuf& operator=(const ScratchBuf&) = delete;
  T* data() { return n_ > N ? heap_.get() : local_; }
  const T* data() const { return n_ > N ? heap_.get() : local_; }
  T& operator[](int64_t i) { return data()[i]; }
  const T& operator[](int64_t i) const { return data()[i]; }
  T* begin() { return data(); }
  T* end() { return data() + n_; }
  int64_t size() const { return n_; }

 private:
  alignas(64) T local_[N];
  std::unique_ptr<T[]> heap_;
  int64_t n_;
};

// Tensors handed out in a fixed order (the order of a rollout's allocations), each kept in its
// slot after use. A slot's tensor is handed out again only when it has the requested sizes and
// dtype and nothing else references it or its storage (no saved graph, gradient or view of it):
// a tensor still in use is never overwritten, it is replaced in its slot by a new one. The slots
// hold at most kBudgetBytes in all (further tensors are allocated as usual and not kept), which
// bounds what a pool holds between rollouts.
class TensorPool {
 public:
  static constexpr int64_t kBudgetBytes = int64_t(64) << 20;

  void rewind() { cursor_ = 0; }
  int64_t held_bytes() const { return held_bytes_; }
  // Drop every slot (a tensor still used elsewhere lives on with its other owners); returns the
  // bytes the slots held.
  int64_t release() {
    const int64_t held = held_bytes_;
    slots_.clear();
    cursor_ = 0;
    held_bytes_ = 0;
    return held;
  }
  at::Tensor empty(at::IntArrayRef sizes, const at::TensorOptions& opts) {
    const size_t i = cursor_++;
    if (i < slots_.size()) {
      const at::Tensor& t = slots_[i];
      if (t.defined() && t.use_count() == 1 && t.storage().use_count() == 1 &&
          t.dtype() == opts.dtype() && t.sizes() == sizes)
        return t;
    }
    at::Tensor t = at::empty(sizes, opts);
    if (i == slots_.size()) slots_.emplace_back();
    at::Tensor& slot = slots_[i];
    if (slot.defined()) held_bytes_ -= static_cast<int64_t>(slot.nbytes());
    slot = at::Tensor();
    const int64_t bytes = static_cast<int64_t>(t.nbytes());
    if (held_bytes_ + bytes <= kBudgetBytes) {
      slot = t;
      held_bytes_ += bytes;
    }
    return t;
  }

 private:
  std::vector<at::Tensor> slots_;
  size_t cursor_ = 0;
  int64_t held_bytes_ = 0;
};

// The pool the calling thread allocates from (nullptr: plain at::empty), set by ActivePool for
// the duration of a rollout's forward or backward call. One instance per thread for the whole
// extension (an inline function's static).
inline TensorPool*& active_tensor_pool() {
  thread_local TensorPool* pool = nullptr;
  return pool;
}

class ActivePool {
 public:
  explicit ActivePool(TensorPool& pool) : previous_(active_tensor_pool()) {
    pool.rewind();
    active_tensor_pool() = &pool;
  }
  ~ActivePool() { active_tensor_pool() = previous_; }
  ActivePool(const ActivePool&) = delete;
  ActivePool& operator=(const ActivePool&) = delete;

 private:
  TensorPool* previous_;
};

// at::empty / at::zeros from the active pool, if any (contiguous either way).
inline at::Tensor pool_empty(at::IntArrayRef sizes, const at::TensorOptions& opts) {
  TensorPool* pool = active_tensor_pool();
  return pool ? pool->empty(sizes, opts) : at::empty(sizes, opts);
}
inline at::Tensor pool_zeros(at::IntArrayRef sizes, const at::TensorOptions& opts) {
  TensorPool* pool = active_tensor_pool();
  if (!pool) return at::zeros(sizes, opts);
  at::Tensor t = pool->empty(sizes, opts);
  if (t.nbytes() > 0) std::memset(t.data_ptr(), 0, t.nbytes());
  return t;
}

#endif  // SAFE_PILCO_SCRATCH_H
