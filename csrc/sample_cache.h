// The hits of one render, kept for its backward or jvp so that they need not
// be traced again, up to a fixed byte budget: bands that do not fit are
// re-traced instead (same seed, same samples, same order, so the result is
// bit-identical either way). Memory is thus bounded whatever the spp.
#pragma once
#include <cstddef>
#include <cstdlib>
#include <memory>
#include <mutex>
#include <new>
#include <utility>
#include <vector>

#include "params.h"

namespace tigd {

constexpr size_t kHitBlock = 4096;  // hits per block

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

class SampleCache {
  public:
    // The pool is one allocation of `budget_bytes`; its pages become resident
    // only as blocks are filled, so an unused budget costs nothing.
    SampleCache(int bands, size_t budget_bytes)
        : bands_(bands),
          kept_(bands, 0),
          capacity_(budget_bytes / (kHitBlock * sizeof(HitRecord))),
          pool_(static_cast<HitRecord*>(capacity_ ? std::malloc(capacity_ * kHitBlock * sizeof(HitRecord)) : nullptr)) {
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
    struct Free {
        void operator()(HitRecord* p) const { std::free(p); }
    };
    std::vector<HitList> bands_;
    std::vector<char> kept_;
    size_t capacity_;  // blocks
    std::unique_ptr<HitRecord, Free> pool_;
    mutable std::mutex mutex_;
    std::vector<HitRecord*> free_;
    size_t next_ = 0;
};

}  // namespace tigd
