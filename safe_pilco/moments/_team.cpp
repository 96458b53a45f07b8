// The fused kernels' OpenMP regions: virtual threads on a team sized to the free cores (issue 26).
//
// Why: the kernels parallelise with at::parallel_for, i.e. libgomp regions on torch's OpenMP
// team: a fixed share of the work per thread number, a barrier at the end that waits for every
// thread of the team, and threads that spin between regions (libgomp's default). A rollout opens
// ~120 regions per objective and gradient (n = 300, T = 40, 2 threads; ~400 for the
// cart-double-pendulum's size). When another process takes a core, the team thread on it holds
// every region's barrier for a time slice and the spinning threads take CPU time from the one
// that has work: with 2 threads the objective took 1.2-1.6x the 1-thread time beside one
// CPU-bound process, and 8-30x beside two, at 12x its CPU time (benchmarks/bench_threads.py).
// OMP_WAIT_POLICY=PASSIVE only acts if set before libgomp starts (torch's import) and slows small
// regions on a quiet machine. A pool of the kernel's own (work-claiming, sleeping) threads fixed
// the busy case but cost 12% on a quiet one: torch's own operations (~24 small libgomp regions per
// evaluation: MKL gemm, tril, exp) leave libgomp's threads spinning beside the pool's. So the
// kernels stay on torch's team (one set of threads), and only the size of their team adapts.
//
// How: the extension is linked with --wrap for the OpenMP entry points its inline at::parallel_for
// code calls (GOMP_parallel, omp_get_num_threads, omp_get_thread_num, at::in_parallel_region: see
// fused.py's link_flags), so that its own regions, and only those, come here:
//  * a region asked for n threads (torch.set_num_threads) runs as n *virtual* threads: the body
//    runs n times, as thread t of n (omp_get_thread_num() == t, omp_get_num_threads() == n). The
//    work split and the summation order depend on n only, so results are bit for bit those of
//    libgomp's team of n, whoever runs the virtual threads (the kernels' sources and machine code
//    are unchanged);
//  * the virtual threads are claimed one by one (an atomic counter) by a libgomp team of k <= n
//    threads: a thread that starts late finds its share taken by the ones running;
//  * k is n while the cores this process may use are free, else the cores left free by the other
//    processes (at least 1: then the region runs in the calling thread, no team, nothing waits
//    or spins). The free cores are the allowed CPUs minus the CPU time other processes used over
//    the last window (kWindowMs, from /proc/stat and /proc/self/stat; refreshed by the region
//    that finds it stale; the first window starts when the kernel is loaded). So a busy
//    machine, parallel test runs or a sweep's workers beside this process do not oversubscribe
//    the cores, and a quiet machine gets the whole team.
// torch's own regions (its operations around the kernel) are not touched: they keep
// torch.get_num_threads() threads and libgomp's waiting.
// Regions nested in a virtual thread run as a team of one. A region met inside one of libgomp's
// own regions, and every region under the "openmp" backend (for comparisons: the kernels'
// behaviour before; same results), go to libgomp unchanged. The C functions at the end are called
// through ctypes by fused.py.

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <string>

#include <fcntl.h>
#include <time.h>
#include <unistd.h>
#ifdef __linux__
#include <sched.h>
#endif

#define SP_EXPORT extern "C" __attribute__((visibility("default")))

namespace {

constexpr int64_t kWindowMs = 100;
constexpr int64_t kFirstWindowMs = 20;  // the first estimate after the baseline sample

std::atomic<int> g_backend{0};     // 0: adaptive (virtual threads), 1: libgomp's team (openmp)
std::atomic<int> g_fixed_team{0};  // > 0: the team size (capped at n); 0: from the free cores
std::atomic<int64_t> g_team_regions{0};    // regions run by a team of 2+
std::atomic<int64_t> g_serial_regions{0};  // regions of 2+ virtual threads run by the caller
std::atomic<int> g_last_team{0};
std::atomic<double> g_free{-1.0};  // free cores at the last sample; -1: unknown

int64_t now_ms() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<int64_t>(ts.tv_sec) * 1000 + ts.tv_nsec / 1000000;
}

bool read_file(const char* path, std::string& out) {
  const int fd = open(path, O_RDONLY | O_CLOEXEC);
  if (fd < 0) return false;
  out.clear();
  char buf[8192];
  for (;;) {
    const ssize_t got = read(fd, buf, sizeof(buf));
    if (got <= 0) break;
    out.append(buf, static_cast<size_t>(got));
    if (out.size() > (size_t(8) << 20)) break;
  }
  close(fd);
  return !out.empty();
}

#ifdef __linux__
// Busy ticks (user, nice, system, irq, softirq, steal) of the CPUs this process may run on
// (/proc/stat's cpuN lines), and how many CPUs those are.
bool busy_ticks(int64_t* busy, int* cpus) {
  static std::string text;  // used under the sampler's lock only
  if (!read_file("/proc/stat", text)) return false;
  cpu_set_t mask;
  CPU_ZERO(&mask);
  const bool have_mask = sched_getaffinity(0, sizeof(mask), &mask) == 0;
  int64_t total = 0;
  int count = 0;
  size_t pos = 0;
  while (pos < text.size()) {
    const size_t end = std::min(text.find('\n', pos), text.size());
    const char* line = text.c_str() + pos;
    if (std::strncmp(line, "cpu", 3) != 0) break;  // the cpu lines come first
    if (line[3] >= '0' && line[3] <= '9') {
      char* p = nullptr;
      const long cpu = std::strtol(line + 3, &p, 10);
      if (!have_mask || (cpu >= 0 && cpu < CPU_SETSIZE && CPU_ISSET(cpu, &mask))) {
        long long v[8] = {0, 0, 0, 0, 0, 0, 0, 0};
        for (long long& x : v) x = std::strtoll(p, &p, 10);
        total += v[0] + v[1] + v[2] + v[5] + v[6] + v[7];  // not idle (3), iowait (4)
        ++count;
      }
    }
    pos = end + 1;
  }
  *busy = total;
  *cpus = count;
  return count > 0;
}

// This process's CPU ticks: utime + stime (fields 14 and 15 of /proc/self/stat).
bool self_ticks(int64_t* ticks) {
  std::string text;
  if (!read_file("/proc/self/stat", text)) return false;
  const size_t paren = text.rfind(')');
  if (paren == std::string::npos) return false;
  const char* p = text.c_str() + paren + 1;  // the space before field 3 (the state)
  for (int field = 3; field < 14; ++field) {  // to the space before field 14 (utime)
    p = std::strchr(p + 1, ' ');
    if (p == nullptr) return false;
  }
  char* q = nullptr;
  const long long utime = std::strtoll(p, &q, 10);
  const long long stime = std::strtoll(q, &q, 10);
  *ticks = utime + stime;
  return true;
}
#else
bool busy_ticks(int64_t*, int*) { return false; }  // no /proc: the team is n
bool self_ticks(int64_t*) { return false; }
#endif

std::mutex g_sampler_mutex;
int64_t g_sample_ms = -1, g_sample_busy = 0, g_sample_self = 0;

// The cores free for this process: its allowed CPUs minus the CPU time the other processes used
// over the last window; refreshed when the last sample is kWindowMs old (kFirstWindowMs for the
// first estimate; fused.py takes the baseline sample when it loads the kernel). -1 where unknown
// (no /proc, or before the second sample).
double free_cores() {
  const int64_t t = now_ms();
  std::unique_lock<std::mutex> lock(g_sampler_mutex, std::try_to_lock);
  const int64_t window = g_free.load(std::memory_order_relaxed) < 0 ? kFirstWindowMs : kWindowMs;
  if (!lock.owns_lock() || (g_sample_ms >= 0 && t - g_sample_ms < window))
    return g_free.load(std::memory_order_relaxed);
  int64_t busy = 0, self = 0;
  int cpus = 0;
  if (!busy_ticks(&busy, &cpus) || !self_ticks(&self)) return g_free.load();
  if (g_sample_ms >= 0 && t > g_sample_ms) {
    const double ticks = static_cast<double>(t - g_sample_ms) * sysconf(_SC_CLK_TCK) / 1000.0;
    const double others =
        std::max(0.0, static_cast<double>((busy - g_sample_busy) - (self - g_sample_self)) / ticks);
    g_free.store(std::max(0.0, cpus - others), std::memory_order_relaxed);
  }
  g_sample_ms = t;
  g_sample_busy = busy;
  g_sample_self = self;
  return g_free.load(std::memory_order_relaxed);
}

// The real team for a region of n virtual threads.
[[maybe_unused]] int team_size(int n) {
  const int fixed = g_fixed_team.load(std::memory_order_relaxed);
  if (fixed > 0) return std::min(fixed, n);
  const double free = free_cores();
  if (free < 0 || free >= n - 0.5) return n;
  return std::max(1, std::min(n, static_cast<int>(free + 0.5)));
}

// The virtual thread the calling thread runs: its number and team size (size 0: none), and
// whether an enclosing region has more than one thread (what omp_in_parallel() would say).
struct Virtual {
  int tid = 0;
  int size = 0;
  bool active = false;
};
thread_local Virtual tl_virtual;

struct Region {
  void (*body)(void*);
  void* data;
  int size;
  std::atomic<int> next{0};
};

void run_virtual_thread(Region& region, int t) {
  const Virtual before = tl_virtual;
  tl_virtual = Virtual{t, region.size, before.active || region.size > 1};
  region.body(region.data);  // an OpenMP body does not throw (at::parallel_for's catches)
  tl_virtual = before;
}

// Run by each thread of the real team: claim virtual threads until none is left.
[[maybe_unused]] void claim_virtual_threads(void* arg) {
  Region& region = *static_cast<Region*>(arg);
  for (int t = region.next.fetch_add(1, std::memory_order_relaxed); t < region.size;
       t = region.next.fetch_add(1, std::memory_order_relaxed))
    run_virtual_thread(region, t);
}

}  // namespace

#ifdef _OPENMP
#include <omp.h>

extern "C" {
void __real_GOMP_parallel(void (*fn)(void*), void* data, unsigned num_threads, unsigned flags);
int __real_omp_get_num_threads();
int __real_omp_get_thread_num();
bool __real__ZN2at18in_parallel_regionEv();

// `#pragma omp parallel` (at::parallel_for's invoke_parallel) in the extension's own code.
__attribute__((visibility("hidden"))) void __wrap_GOMP_parallel(void (*fn)(void*), void* data,
                                                                unsigned num_threads,
                                                                unsigned flags) {
  if (g_backend.load(std::memory_order_relaxed) != 0 ||
      (tl_virtual.size == 0 && omp_in_parallel())) {  // or inside one of libgomp's regions
    __real_GOMP_parallel(fn, data, num_threads, flags);
    return;
  }
  // libgomp's team size: the requested one, else the calling thread's nthreads ICV; one thread
  // inside a region (nested regions are inactive, max-active-levels being 1).
  int size = 1;
  if (tl_virtual.size == 0)
    size = static_cast<int>(num_threads > 0 ? num_threads : omp_get_max_threads());
  size = std::max(1, std::min(size, omp_get_thread_limit()));
  Region region{fn, data, size};
  const int team = size > 1 ? team_size(size) : 1;
  if (size > 1) g_last_team.store(team, std::memory_order_relaxed);
  if (team > 1) {
    g_team_regions.fetch_add(1, std::memory_order_relaxed);
    __real_GOMP_parallel(&claim_virtual_threads, &region, static_cast<unsigned>(team), flags);
    return;
  }
  if (size > 1) g_serial_regions.fetch_add(1, std::memory_order_relaxed);
  for (int t = 0; t < size; ++t) run_virtual_thread(region, t);
}

__attribute__((visibility("hidden"))) int __wrap_omp_get_num_threads() {
  return tl_virtual.size > 0 ? tl_virtual.size : __real_omp_get_num_threads();
}

__attribute__((visibility("hidden"))) int __wrap_omp_get_thread_num() {
  return tl_virtual.size > 0 ? tl_virtual.tid : __real_omp_get_thread_num();
}

// at::in_parallel_region() (omp_in_parallel() in torch's OpenMP build) as the extension asks it.
__attribute__((visibility("hidden"))) bool __wrap__ZN2at18in_parallel_regionEv() {
  return tl_virtual.active || __real__ZN2at18in_parallel_regionEv();
}
}  // extern "C"
#endif  // _OPENMP

// Controls, for fused.py (ctypes).
SP_EXPORT int safe_pilco_team_wrapped() {
#ifdef _OPENMP
  return 1;
#else
  return 0;
#endif
}
SP_EXPORT int safe_pilco_team_backend() { return g_backend.load(); }
SP_EXPORT void safe_pilco_team_set_backend(int backend) { g_backend.store(backend == 0 ? 0 : 1); }
SP_EXPORT int safe_pilco_team_fixed() { return g_fixed_team.load(); }
SP_EXPORT void safe_pilco_team_set_fixed(int threads) { g_fixed_team.store(std::max(0, threads)); }
SP_EXPORT double safe_pilco_team_free_cores() { return free_cores(); }
SP_EXPORT int safe_pilco_team_last() { return g_last_team.load(); }
SP_EXPORT int64_t safe_pilco_team_regions(int serial) {
  return serial ? g_serial_regions.load() : g_team_regions.load();
}
