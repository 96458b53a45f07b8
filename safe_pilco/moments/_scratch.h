// ScratchBuf: the fixed-size scratch arrays of the per-task E x E algebra without a heap
// allocation per use. A rollout step ran ~450 small std::vector allocations (11 per forward task,
// ~50 per backward entry): at n <= 100 malloc and free were a quarter of the rollout's time.
#ifndef SAFE_PILCO_SCRATCH_H
#define SAFE_PILCO_SCRATCH_H

#include <algorithm>
#include <cstdint>
#include <memory>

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

#endif  // SAFE_PILCO_SCRATCH_H
