// A minimal fork-join loop. Work is cut into fixed blocks handed out in any
// order; each result element is computed by exactly one thread, so output does
// not depend on the thread count. No pool, no global state.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <exception>
#include <mutex>
#include <thread>
#include <vector>

namespace pointsss {

// threads <= 0 means "all hardware threads".
inline int resolve_threads(int threads) {
    if (threads <= 0) {
        unsigned hw = std::thread::hardware_concurrency();
        threads = hw == 0 ? 1 : static_cast<int>(hw);
    }
    return std::max(1, threads);
}

// Calls body(begin, end) on blocks of [0, n) of at most `block` items.
template <class Body>
void parallel_for(int64_t n, int64_t block, int threads, Body &&body) {
    if (n <= 0) return;
    block = std::max<int64_t>(1, block);
    const int64_t n_blocks = (n + block - 1) / block;
    const int workers = static_cast<int>(std::min<int64_t>(resolve_threads(threads), n_blocks));
    if (workers <= 1) {
        body(int64_t(0), n);
        return;
    }
    std::atomic<int64_t> next{0};
    std::exception_ptr error;
    std::mutex error_mutex;
    auto run = [&]() {
        try {
            for (;;) {
                const int64_t b = next.fetch_add(1);
                if (b >= n_blocks) break;
                body(b * block, std::min(n, (b + 1) * block));
            }
        } catch (...) {
            std::lock_guard<std::mutex> lock(error_mutex);
            if (!error) error = std::current_exception();
            next.store(n_blocks);
        }
    };
    std::vector<std::thread> pool;
    pool.reserve(workers - 1);
    for (int t = 1; t < workers; ++t) pool.emplace_back(run);
    run();
    for (auto &th : pool) th.join();
    if (error) std::rethrow_exception(error);
}

}  // namespace pointsss
