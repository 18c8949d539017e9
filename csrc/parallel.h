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
#include <stdexcept>
#include <thread>
#include <vector>

namespace tigd {

// Thrown when poll() asked to stop; the caller translates it (e.g. to KeyboardInterrupt).
struct Cancelled : std::exception {
    const char* what() const noexcept override { return "render cancelled"; }
};

using Poll = std::function<bool()>;  // returns true to cancel

inline int resolve_threads(int requested) {
    if (requested > 0) return requested;
    return std::max(1u, std::thread::hardware_concurrency());
}

inline void parallel_for(int n, int threads, const std::function<void(int)>& task, const Poll& poll) {
    if (n <= 0) return;
    threads = std::min(resolve_threads(threads), n);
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
    for (int t = 0; t < threads; ++t) pool.emplace_back(worker);
    bool cancelled = false;
    {
        std::unique_lock<std::mutex> lock(mutex);
        while (running > 0) {
            done_cv.wait_for(lock, std::chrono::milliseconds(50));
            if (running > 0 && poll && !cancelled) {
                lock.unlock();
                if (poll()) { cancelled = true; stop = true; }
                lock.lock();
            }
        }
    }
    for (auto& t : pool) t.join();
    if (error) std::rethrow_exception(error);
    if (cancelled) throw Cancelled();
}

}  // namespace tigd
