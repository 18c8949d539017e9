// A small deterministic task runner: tasks are independent and write to
// disjoint places, so results do not depend on which thread ran them.
// The calling thread only waits and polls (e.g. for Ctrl-C), so a long
// render can be interrupted within a poll interval.
#pragma once
#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <exception>
#include <functional>
#include <mutex>
#include <pthread.h>
#include <sched.h>
#include <stdexcept>
#include <thread>
#include <utility>
#include <vector>

namespace tigd {

// Thrown when the poll asked to stop; the caller translates it (e.g. to KeyboardInterrupt).
struct Cancelled : std::exception {
    const char* what() const noexcept override { return "render cancelled"; }
};

// Asks a callback (e.g. "was Ctrl-C pressed?") whether to stop, at most once
// per interval. Only the thread that called into the C++ code uses it: while
// waiting on workers, and between the serial steps of long computations.
class Poll {
  public:
    static constexpr std::chrono::milliseconds kInterval{50};
    Poll() = default;
    explicit Poll(std::function<bool()> ask) : ask_(std::move(ask)), last_(std::chrono::steady_clock::now()) {}

    // True once the callback has asked to stop (or thrown: the error is rethrown by check()).
    bool stop_requested() const {
        if (stopped_ || !ask_) return stopped_;
        const auto now = std::chrono::steady_clock::now();
        if (now - last_ < kInterval) return false;
        last_ = now;
        try {
            stopped_ = ask_();
        } catch (...) {
            error_ = std::current_exception();
            stopped_ = true;
        }
        return stopped_;
    }
    // Throws Cancelled (or the callback's own error) when a stop was requested.
    void check() const {
        if (!stop_requested()) return;
        if (error_) std::rethrow_exception(error_);
        throw Cancelled();
    }

  private:
    std::function<bool()> ask_;
    mutable std::chrono::steady_clock::time_point last_;
    mutable bool stopped_ = false;
    mutable std::exception_ptr error_;
};

// Lets tasks 0, 1, 2, ... each run one step in task order (adding their part
// to a shared sum, say) while the rest of their work runs in parallel: a
// deterministic reduction without a buffer per task. Tasks are claimed in
// increasing order, so the one a waiter waits for is always running.
class InOrder {
  public:
    template <class F>
    void run(int k, F&& f) {
        std::unique_lock<std::mutex> lock(mutex_);
        cv_.wait(lock, [&] { return next_ == k || aborted_; });
        if (aborted_) return;
        f();
        ++next_;
        cv_.notify_all();
    }
    // A task failed: let the others go (their result is discarded with the error).
    void abort() {
        std::lock_guard<std::mutex> lock(mutex_);
        aborted_ = true;
        cv_.notify_all();
    }

  private:
    std::mutex mutex_;
    std::condition_variable cv_;
    int next_ = 0;
    bool aborted_ = false;
};

inline int resolve_threads(int requested) {
    if (requested > 0) return requested;
    return std::max(1u, std::thread::hardware_concurrency());
}

// Threads started for this call alone: when the pool is busy (another Python thread is
// rendering, or a task itself runs parallel_for) or cannot be started.
inline void parallel_for_spawned(int n, int threads, const std::function<void(int)>& task, const Poll& poll) {
    std::atomic<int> next{0};
    std::atomic<bool> stop{false};
    std::exception_ptr error;
    std::mutex mutex;
    std::condition_variable done_cv;
    int running = threads;
    auto worker = [&]() {
        try {
            for (int i = next++; i < n && !stop; i = next++) task(i);
        } catch (...) {
            std::lock_guard<std::mutex> lock(mutex);
            if (!error) error = std::current_exception();
            stop = true;
        }
        std::lock_guard<std::mutex> lock(mutex);
        if (--running == 0) done_cv.notify_all();
    };
    std::vector<std::thread> pool;
    pool.reserve(threads);
    for (int t = 0; t < threads; ++t) {
        try {
            pool.emplace_back(worker);
        } catch (...) {  // no more threads: the ones started (or this one) do the work
            std::lock_guard<std::mutex> lock(mutex);
            running -= threads - t;
            break;
        }
    }
    if (pool.empty()) {
        running = 1;
        worker();
    }
    bool cancelled = false;
    {
        std::unique_lock<std::mutex> lock(mutex);
        while (running > 0) {
            done_cv.wait_for(lock, Poll::kInterval);
            if (running > 0 && !cancelled) {
                lock.unlock();
                if (poll.stop_requested()) { cancelled = true; stop = true; }
                lock.lock();
            }
        }
    }
    for (auto& t : pool) t.join();
    if (error) std::rethrow_exception(error);
    if (cancelled) poll.check();
}

// Worker threads kept from one call to the next: starting and joining threads
// costs 20-80 us per call here, a tenth of a small render's backward, which
// runs several parallel loops. One loop runs on the pool at a time, with the
// calling thread as one of its threads (waking it when the loop ends took a
// context switch more). The pool is never destroyed (its threads wait until
// the process exits) and a forked child, which inherits none of its threads,
// starts a new one.
class WorkerPool {
  public:
    // The process's pool, or nullptr when its threads cannot be started.
    static WorkerPool* get() {
        static std::once_flag at_fork;
        // fork waits for a pool being created (prepare), and the child, whose copy of the
        // lock its forking thread holds, releases it and starts afresh
        std::call_once(at_fork, [] {
            pthread_atfork([] { create_mutex().lock(); }, [] { create_mutex().unlock(); },
                           [] {
                               slot() = nullptr;
                               create_mutex().unlock();
                           });
        });
        std::lock_guard<std::mutex> lock(create_mutex());
        if (slot() == nullptr && !failed()) {
            WorkerPool* pool = new WorkerPool(resolve_threads(0));
            if (pool->size() > 0) {
                slot() = pool;
            } else {  // no threads to be had: every call spawns (or runs serially) instead
                delete pool;
                failed() = true;
            }
        }
        return slot();
    }
    int size() const { return size_; }

    // Runs task(0..n-1) on this thread and up to `threads` - 1 workers; false (nothing run)
    // when the pool is busy. This thread works too: one wake-up fewer per loop, and no
    // wake-up of this thread when the loop ends. Ctrl-C is polled between its tasks.
    bool try_run(int n, int threads, const std::function<void(int)>& task, const Poll& poll) {
        // a task of this thread's own loop asking for another: busy (and try_lock on a mutex
        // this thread holds would be undefined)
        if (owner_.load() == std::this_thread::get_id()) return false;
        std::unique_lock<std::mutex> busy(busy_, std::try_to_lock);
        if (!busy.owns_lock()) return false;
        const Owner mark(owner_);
        Job job;
        job.n = n;
        job.limit = std::min({threads, n, size() + 1}) - 1;  // workers beside this thread
        job.task = &task;
        steer_workers();
        std::unique_lock<std::mutex> lock(mutex_);
        job_ = &job;
        ++generation_;
        if (job.limit == 1) {
            wake_.notify_one();
        } else {
            wake_.notify_all();
        }
        lock.unlock();
        bool cancelled = false;
        try {
            for (int i = job.next++; i < n && !job.stop; i = job.next++) {
                task(i);
                if (poll.stop_requested()) {
                    cancelled = true;
                    job.stop = true;
                }
            }
        } catch (...) {
            std::lock_guard<std::mutex> relock(mutex_);
            if (!job.error) job.error = std::current_exception();
            job.stop = true;
        }
        lock.lock();
        // done when every task is claimed (or the loop stopped) and no worker is inside it
        while (!((job.next >= n || job.stop) && job.inside == 0)) {
            done_.wait_for(lock, Poll::kInterval);
            if (!cancelled && !job.stop) {
                lock.unlock();
                if (poll.stop_requested()) cancelled = true;
                lock.lock();
                if (cancelled) job.stop = true;
            }
        }
        job_ = nullptr;  // under the lock: no worker joins a finished job
        lock.unlock();
        if (job.error) std::rethrow_exception(job.error);
        if (cancelled) poll.check();
        return true;
    }

  private:
    // The thread running the pool's current loop (cleared when it ends, even by an exception).
    struct Owner {
        std::atomic<std::thread::id>& id;
        explicit Owner(std::atomic<std::thread::id>& i) : id(i) { id.store(std::this_thread::get_id()); }
        ~Owner() { id.store(std::thread::id()); }
    };
    struct Job {
        int n = 0, limit = 0, joined = 0, inside = 0;
        std::atomic<int> next{0};
        std::atomic<bool> stop{false};
        const std::function<void(int)>* task = nullptr;
        std::exception_ptr error;
    };
    explicit WorkerPool(int count) {
        CPU_ZERO(&started_on_);
        if (sched_getaffinity(0, sizeof started_on_, &started_on_) != 0) CPU_ZERO(&started_on_);  // the workers inherit it
        for (int t = 0; t < count; ++t) {
            try {
                std::thread worker([this] { loop(); });
                workers_.push_back(worker.native_handle());
                worker.detach();  // the handle stays valid: the thread never ends
                ++size_;
            } catch (...) {  // fewer threads than cores: the pool serves loops that ask for no more
                break;
            }
        }
    }
    static std::mutex& create_mutex() {
        static std::mutex m;
        return m;
    }
    static WorkerPool*& slot() {
        static WorkerPool* pool = nullptr;
        return pool;
    }
    static bool& failed() {
        static bool f = false;
        return f;
    }
    // Linux wakes a sleeping worker on the CPU of the thread that woke it when it judges the two
    // to share a cache ("wake affine"); here that put a 64^2 render's worker beside the calling
    // thread for up to 12 ms while the other core idled, the two taking turns (perf sched
    // timehist): 2 threads ran it only 1.34x faster than 1. So the workers may run on any CPU
    // they were started with, except the one the calling thread is on (set again only when that
    // changes: the calling thread, running, keeps its CPU while the loop runs). No effect on any result.
    void steer_workers() {
        const int cpu = sched_getcpu();
        if (cpu < 0 || cpu == steered_cpu_) return;
        steered_cpu_ = cpu;
        cpu_set_t set = started_on_;
        if (CPU_COUNT(&set) < 2) return;  // one CPU to run on (or no answer): nothing to steer
        CPU_CLR(cpu, &set);
        for (pthread_t t : workers_) pthread_setaffinity_np(t, sizeof set, &set);
    }
    void loop() {
        uint64_t seen = 0;
        std::unique_lock<std::mutex> lock(mutex_);
        for (;;) {
            wake_.wait(lock, [&] { return generation_ != seen; });
            seen = generation_;
            Job* job = job_;
            if (job == nullptr || job->joined >= job->limit) continue;
            ++job->joined;
            ++job->inside;
            lock.unlock();
            try {
                for (int i = job->next++; i < job->n && !job->stop; i = job->next++) (*job->task)(i);
            } catch (...) {
                std::lock_guard<std::mutex> relock(mutex_);
                if (!job->error) job->error = std::current_exception();
                job->stop = true;
            }
            lock.lock();
            if (--job->inside == 0) done_.notify_all();
        }
    }
    int size_ = 0;
    std::vector<pthread_t> workers_;
    cpu_set_t started_on_;  // the CPUs the workers were started with
    int steered_cpu_ = -1;  // the CPU the workers were last steered off (under busy_)
    std::mutex busy_, mutex_;
    std::condition_variable wake_, done_;
    Job* job_ = nullptr;
    uint64_t generation_ = 0;
    std::atomic<std::thread::id> owner_{};
};

// task(0..n-1) on up to `threads` threads (0: every core); Ctrl-C (poll) is honoured between tasks.
// The tasks must not depend on the thread they run on: a single one runs on the calling thread.
inline void parallel_for(int n, int threads, const std::function<void(int)>& task, const Poll& poll) {
    if (n <= 0) return;
    poll.check();
    threads = std::min(resolve_threads(threads), n);
    if (threads <= 1) {  // one task (one image to assemble) or one thread asked for: on this thread, no wake-up
        for (int i = 0; i < n; ++i) {
            task(i);
            if (i + 1 < n) poll.check();
        }
        return;
    }
    WorkerPool* pool = WorkerPool::get();
    if (pool && threads <= pool->size() + 1 && pool->try_run(n, threads, task, poll)) return;
    parallel_for_spawned(n, threads, task, poll);
}

}  // namespace tigd
