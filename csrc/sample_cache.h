// The hits of one render, kept for its backward or jvp so that they need not
// be traced again, up to a fixed byte budget: bands that do not fit are
// re-traced instead (same seed, same samples, same order, so the result is
// bit-identical either way). Memory is thus bounded whatever the spp.
#pragma once
#include <algorithm>
#include <cstddef>
#include <cstdlib>
#include <memory>
#include <mutex>
#include <new>
#include <utility>
#include <vector>

#include "params.h"

namespace tigd {

// Hits per block. A task takes whole blocks: small ones waste little of the budget where bands
// are short (a 64^2 band of 2 rows holds up to 2,176 samples; a batch of 16 such images, 544 bands).
constexpr size_t kHitBlock = 1024;

// Memory of released caches, handed to the next one. A render keeps tens of
// MB of hits for its backward; fresh memory from malloc is faulted in page by
// page on first write, which cost as much as tracing the rays at 64^2 (and a
// third of a 256^2 forward). At most kRetainedBytes stay allocated between calls.
class ArenaPool {
  public:
    static constexpr size_t kRetainedBytes = size_t{128} << 20;

    // An arena of at least `bytes` (nullptr if malloc fails); `got` is its real size.
    static void* take(size_t bytes, size_t& got) {
        {
            std::lock_guard<std::mutex> lock(mutex());
            auto& free = arenas();
            size_t best = free.size();
            for (size_t i = 0; i < free.size(); ++i)
                if (free[i].second >= bytes && (best == free.size() || free[i].second < free[best].second)) best = i;
            if (best < free.size()) {
                void* p = free[best].first;
                got = free[best].second;
                free.erase(free.begin() + static_cast<long>(best));
                return p;
            }
        }
        got = bytes;
        return std::malloc(bytes);
    }
    // Keeps the arena for reuse while the retained total stays within kRetainedBytes
    // (dropping the smallest ones first), else frees it.
    static void give(void* p, size_t bytes) {
        if (!p) return;
        std::lock_guard<std::mutex> lock(mutex());
        auto& free = arenas();
        free.emplace_back(p, bytes);
        std::sort(free.begin(), free.end(), [](const auto& a, const auto& b) { return a.second > b.second; });
        size_t total = 0, keep = 0;
        for (; keep < free.size() && total + free[keep].second <= kRetainedBytes; ++keep) total += free[keep].second;
        for (size_t i = keep; i < free.size(); ++i) std::free(free[i].first);
        free.resize(keep);
    }

  private:
    static std::mutex& mutex() {
        static std::mutex m;
        return m;
    }
    static std::vector<std::pair<void*, size_t>>& arenas() {
        static auto* v = new std::vector<std::pair<void*, size_t>>();  // never destroyed: no exit-order issues
        return *v;
    }
};

// Append-only hits of one band, in blocks taken from a SampleCache's pool.
class HitList {
  public:
    bool needs_block() const { return blocks_.empty() || last_ == kHitBlock; }
    void add_block(HitRecord* block) {
        blocks_.push_back(block);
        last_ = 0;
    }
    void push_back(const HitRecord& r) { new (blocks_.back() + last_++) HitRecord(r); }
    const std::vector<HitRecord*>& blocks() const { return blocks_; }
    void clear() {
        blocks_.clear();
        last_ = 0;
    }
    size_t size() const { return blocks_.empty() ? 0 : (blocks_.size() - 1) * kHitBlock + last_; }
    const HitRecord& operator[](size_t i) const { return blocks_[i / kHitBlock][i % kHitBlock]; }
    // f on every hit in order, and ahead(the hit `distance` later) before it (prefetching)
    template <class A, class F>
    void for_each_ahead(size_t distance, A&& ahead, F&& f) const {
        const size_t n = size();
        for (size_t i = 0; i < n; ++i) {
            if (i + distance < n) ahead((*this)[i + distance]);
            f((*this)[i]);
        }
    }
    template <class F>
    void for_each(F&& f) const {
        for (size_t b = 0; b < blocks_.size(); ++b) {
            const size_t n = b + 1 == blocks_.size() ? last_ : kHitBlock;
            for (size_t i = 0; i < n; ++i) f(blocks_[b][i]);
        }
    }

  private:
    std::vector<HitRecord*> blocks_;
    size_t last_ = 0;  // hits in the last block
};

// Returns a cache's arena to the pool.
struct ArenaRelease {
    size_t bytes = 0;
    void operator()(HitRecord* p) const { ArenaPool::give(p, bytes); }
};

class SampleCache {
  public:
    // The pool is one arena of `budget_bytes` from ArenaPool (pages of a fresh
    // one become resident only as blocks are filled, so an unused budget costs nothing).
    SampleCache(int bands, size_t budget_bytes)
        : bands_(bands), kept_(bands, 0), capacity_(budget_bytes / (kHitBlock * sizeof(HitRecord))) {
        if (capacity_) pool_.reset(static_cast<HitRecord*>(ArenaPool::take(capacity_ * kHitBlock * sizeof(HitRecord),
                                                                           pool_.get_deleter().bytes)));
        if (capacity_ && !pool_) capacity_ = 0;  // no memory: keep nothing, re-trace everything
    }

    bool has(int band) const { return kept_[band] != 0; }
    const HitList& band(int k) const { return bands_[k]; }
    size_t bytes() const {
        std::lock_guard<std::mutex> lock(mutex_);
        return (next_ - free_.size()) * kHitBlock * sizeof(HitRecord);
    }

    // A free block of the pool, or nullptr when the budget is spent. Any thread.
    HitRecord* take_block() {
        std::lock_guard<std::mutex> lock(mutex_);
        if (!free_.empty()) {
            HitRecord* b = free_.back();
            free_.pop_back();
            return b;
        }
        return next_ < capacity_ ? pool_.get() + kHitBlock * next_++ : nullptr;
    }
    void give_back(HitList& hits) {
        std::lock_guard<std::mutex> lock(mutex_);
        for (HitRecord* b : hits.blocks()) free_.push_back(b);
        hits.clear();
    }
    // Keeps band k's complete hits. Once per band, any thread.
    void keep(int k, HitList&& hits) {
        bands_[k] = std::move(hits);
        kept_[k] = 1;
    }

  private:
    std::vector<HitList> bands_;
    std::vector<char> kept_;
    size_t capacity_;  // blocks
    std::unique_ptr<HitRecord, ArenaRelease> pool_;
    mutable std::mutex mutex_;
    std::vector<HitRecord*> free_;
    size_t next_ = 0;
};

}  // namespace tigd
