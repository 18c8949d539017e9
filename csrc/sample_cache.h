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
#include <utility>
#include <vector>

#include "embree_scene.h"
#include "params.h"

namespace tigd {

// A kept camera hit: its HitRecord less what its mesh gives back, 24 bytes
// instead of 80, so that 3.3x more hits fit a budget (at 80 bytes, the hits of
// a 1024^2 render of the benchmark meshes took about twice the default budget,
// and a re-traced band costs the backward 3x a kept one). The rest-frame point
// is the face's point at the barycentrics, which the trace computed from these
// same float values (make_hit_record), and the normal is the face's unit normal
// up to its sign; logJ0 is 0 (the image's trace does not store the density).
// Unpacking thus gives the traced record bit for bit.
struct KeptHit {
    uint64_t visible;
    uint32_t face;
    float b1, b2;
    uint32_t mesh_flip;  // mesh << 1 | (n_rest is the face's unit normal negated)

    static KeptHit pack(const HitRecord& r, const MeshBVH& mesh) {
        const bool flip = dot(r.n_rest, mesh.unit_normal(r.face)) < 0;
        return {r.visible, r.face, r.b1, r.b2, static_cast<uint32_t>(r.mesh) << 1 | (flip ? 1u : 0u)};
    }
    int mesh() const { return static_cast<int>(mesh_flip >> 1); }
    HitRecord unpack(const MeshBVH& mesh) const {
        HitRecord r;
        r.x_rest = mesh.point(face, b1, b2);
        const Vec3 n = mesh.unit_normal(face);
        r.n_rest = mesh_flip & 1u ? -n : n;
        r.visible = visible;
        r.mesh = this->mesh();
        r.face = face;
        r.b1 = b1;
        r.b2 = b2;
        return r;
    }
};
static_assert(sizeof(KeptHit) == 24, "a kept hit is 24 bytes");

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
    void add_block(KeptHit* block) {
        blocks_.push_back(block);
        last_ = 0;
    }
    void push_back(const HitRecord& r, const MeshBVH& mesh) { blocks_.back()[last_++] = KeptHit::pack(r, mesh); }
    const std::vector<KeptHit*>& blocks() const { return blocks_; }
    void clear() {
        blocks_.clear();
        last_ = 0;
    }
    size_t size() const { return blocks_.empty() ? 0 : (blocks_.size() - 1) * kHitBlock + last_; }
    const KeptHit& operator[](size_t i) const { return blocks_[i / kHitBlock][i % kHitBlock]; }
    // f on every hit in order, unpacked against `meshes` a run at a time (the runs' loads
    // overlap, where one hit's unpacking right before its use would wait on each), and
    // ahead(the kept hit `distance` later) before it (prefetching)
    template <class Meshes, class A, class F>
    void for_each_ahead(const Meshes& meshes, size_t distance, A&& ahead, F&& f) const {
        const size_t n = size();
        for_each_run(meshes, [&](size_t i, const HitRecord& r) {
            if (i + distance < n) ahead((*this)[i + distance]);
            f(r);
        });
    }
    template <class Meshes, class F>
    void for_each(const Meshes& meshes, F&& f) const {
        for_each_run(meshes, [&](size_t, const HitRecord& r) { f(r); });
    }

  private:
    static constexpr size_t kRun = 16;
    template <class Meshes, class F>
    void for_each_run(const Meshes& meshes, F&& f) const {
        HitRecord run[kRun];
        for (size_t b = 0; b < blocks_.size(); ++b) {
            const size_t n = b + 1 == blocks_.size() ? last_ : kHitBlock;
            for (size_t i0 = 0; i0 < n; i0 += kRun) {
                const size_t m = std::min(kRun, n - i0);
                for (size_t j = 0; j < m; ++j) {
                    const KeptHit& h = blocks_[b][i0 + j];
                    run[j] = h.unpack(*meshes[h.mesh()]);
                }
                for (size_t j = 0; j < m; ++j) f(b * kHitBlock + i0 + j, run[j]);
            }
        }
    }
    std::vector<KeptHit*> blocks_;
    size_t last_ = 0;  // hits in the last block
};

// Returns a cache's arena to the pool.
struct ArenaRelease {
    size_t bytes = 0;
    void operator()(KeptHit* p) const { ArenaPool::give(p, bytes); }
};

class SampleCache {
  public:
    // The pool is one arena of `budget_bytes` from ArenaPool (pages of a fresh
    // one become resident only as blocks are filled, so an unused budget costs nothing).
    SampleCache(int bands, size_t budget_bytes)
        : bands_(bands), kept_(bands, 0), capacity_(budget_bytes / (kHitBlock * sizeof(KeptHit))) {
        if (capacity_) pool_.reset(static_cast<KeptHit*>(ArenaPool::take(capacity_ * kHitBlock * sizeof(KeptHit),
                                                                           pool_.get_deleter().bytes)));
        if (capacity_ && !pool_) capacity_ = 0;  // no memory: keep nothing, re-trace everything
    }

    bool has(int band) const { return kept_[band] != 0; }
    const HitList& band(int k) const { return bands_[k]; }
    size_t bytes() const {
        std::lock_guard<std::mutex> lock(mutex_);
        return (next_ - free_.size()) * kHitBlock * sizeof(KeptHit);
    }

    // A free block of the pool, or nullptr when the budget is spent. Any thread.
    KeptHit* take_block() {
        std::lock_guard<std::mutex> lock(mutex_);
        if (!free_.empty()) {
            KeptHit* b = free_.back();
            free_.pop_back();
            return b;
        }
        return next_ < capacity_ ? pool_.get() + kHitBlock * next_++ : nullptr;
    }
    void give_back(HitList& hits) {
        std::lock_guard<std::mutex> lock(mutex_);
        for (KeptHit* b : hits.blocks()) free_.push_back(b);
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
    std::unique_ptr<KeptHit, ArenaRelease> pool_;
    mutable std::mutex mutex_;
    std::vector<KeptHit*> free_;
    size_t next_ = 0;
};

}  // namespace tigd
