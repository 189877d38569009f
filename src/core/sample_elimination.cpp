// Weighted sample elimination; see pointsss/sample_elimination.h.
#include "pointsss/sample_elimination.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>

#include "pointsss/parallel.h"

namespace pointsss {

namespace {

// The candidates sorted by grid cell, with each cell's neighbouring cells.
struct CellGrid {
    std::vector<int32_t> order;       // sorted slot -> candidate
    std::vector<int32_t> cell_of;     // sorted slot -> cell
    std::vector<int64_t> cell_start;  // cell -> first sorted slot (n_cells + 1)
    std::vector<int64_t> nbr_start;   // cell -> first entry in nbr_cells (n_cells + 1)
    std::vector<int32_t> nbr_cells;   // the existing cells among the 27 around each cell
};

inline uint64_t mix(uint64_t x) {
    x ^= x >> 33;
    x *= 0xff51afd7ed558ccdULL;
    x ^= x >> 33;
    x *= 0xc4ceb9fe1a85ec53ULL;
    x ^= x >> 33;
    return x;
}

// Open-addressing map from integer cell coordinates to a dense cell id.
class CellTable {
public:
    explicit CellTable(int64_t expected) {
        uint64_t cap = 16;
        while (cap < uint64_t(2 * expected + 16)) cap <<= 1;
        mask_ = cap - 1;
        keys_.assign(cap * 3, 0);
        ids_.assign(cap, -1);
    }
    int32_t find(int64_t x, int64_t y, int64_t z) const {
        for (uint64_t h = hash(x, y, z);; h = (h + 1) & mask_) {
            if (ids_[h] < 0) return -1;
            if (keys_[3 * h] == x && keys_[3 * h + 1] == y && keys_[3 * h + 2] == z) return ids_[h];
        }
    }
    int32_t insert(int64_t x, int64_t y, int64_t z) {
        for (uint64_t h = hash(x, y, z);; h = (h + 1) & mask_) {
            if (ids_[h] < 0) {
                keys_[3 * h] = x, keys_[3 * h + 1] = y, keys_[3 * h + 2] = z;
                ids_[h] = static_cast<int32_t>(cells.size() / 3);
                cells.insert(cells.end(), {x, y, z});
                return ids_[h];
            }
            if (keys_[3 * h] == x && keys_[3 * h + 1] == y && keys_[3 * h + 2] == z) return ids_[h];
        }
    }
    std::vector<int64_t> cells;  // 3 per cell id

private:
    uint64_t hash(int64_t x, int64_t y, int64_t z) const {
        return mix(uint64_t(x) * 0x9E3779B97F4A7C15ULL ^ uint64_t(y) * 0xC2B2AE3D27D4EB4FULL ^
                   uint64_t(z) * 0x165667B19E3779F9ULL) & mask_;
    }
    uint64_t mask_;
    std::vector<int64_t> keys_;
    std::vector<int32_t> ids_;
};

CellGrid build_grid(const float *p, int64_t m, double cell) {
    double lo[3] = {std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity(),
                    std::numeric_limits<double>::infinity()};
    for (int64_t i = 0; i < m; ++i)
        for (int k = 0; k < 3; ++k) lo[k] = std::min(lo[k], double(p[3 * i + k]));
    CellTable table(m);
    std::vector<int32_t> cell_of_input(m);
    for (int64_t i = 0; i < m; ++i) {
        int64_t c[3];
        for (int k = 0; k < 3; ++k) c[k] = static_cast<int64_t>(std::floor((double(p[3 * i + k]) - lo[k]) / cell));
        cell_of_input[i] = table.insert(c[0], c[1], c[2]);
    }
    const int64_t n_cells = static_cast<int64_t>(table.cells.size() / 3);
    CellGrid g;
    g.cell_start.assign(n_cells + 1, 0);
    for (int64_t i = 0; i < m; ++i) ++g.cell_start[cell_of_input[i] + 1];
    for (int64_t c = 0; c < n_cells; ++c) g.cell_start[c + 1] += g.cell_start[c];
    std::vector<int64_t> fill(g.cell_start.begin(), g.cell_start.end() - 1);
    g.order.resize(m);
    g.cell_of.resize(m);
    for (int64_t i = 0; i < m; ++i) {
        const int64_t s = fill[cell_of_input[i]]++;
        g.order[s] = static_cast<int32_t>(i);
        g.cell_of[s] = cell_of_input[i];
    }
    g.nbr_start.assign(n_cells + 1, 0);
    g.nbr_cells.reserve(size_t(n_cells) * 12);
    for (int64_t c = 0; c < n_cells; ++c) {
        const int64_t *xyz = &table.cells[3 * c];
        for (int dx = -1; dx <= 1; ++dx)
            for (int dy = -1; dy <= 1; ++dy)
                for (int dz = -1; dz <= 1; ++dz) {
                    const int32_t id = table.find(xyz[0] + dx, xyz[1] + dy, xyz[2] + dz);
                    if (id >= 0) g.nbr_cells.push_back(id);
                }
        g.nbr_start[c + 1] = static_cast<int64_t>(g.nbr_cells.size());
    }
    return g;
}

class Eliminator {
public:
    Eliminator(const float *positions, const float *normals, int64_t m, const EliminationParams &prm)
        : m_(m), prm_(prm), reach_(2.0 * prm.r_max) {
        const double ratio = double(prm.target) / double(m);
        r_min_ = prm.r_max * (1.0 - std::pow(ratio, prm.gamma)) * prm.beta;
        grid_ = build_grid(positions, m, reach_);
        p_.resize(size_t(3 * m));
        for (int64_t s = 0; s < m; ++s)
            for (int k = 0; k < 3; ++k) p_[3 * s + k] = positions[3 * int64_t(grid_.order[s]) + k];
        if (normals) {
            n_.resize(size_t(3 * m));
            for (int64_t s = 0; s < m; ++s)
                for (int k = 0; k < 3; ++k) n_[3 * s + k] = normals[3 * int64_t(grid_.order[s]) + k];
        }
        alive_.assign(m, 1);
        weight_.assign(m, 0.0);
    }

    std::vector<int32_t> run() {
        parallel_for(m_, 4096, prm_.threads, [&](int64_t lo, int64_t hi) {
            for (int64_t s = lo; s < hi; ++s) {
                double w = 0.0;
                for_neighbours(s, [&](int64_t, double ws) { w += ws; });
                weight_[s] = w;
            }
        });
        // A lazy max-heap: a neighbour's weight only drops, so its key stays an upper bound and is
        // brought up to date when it reaches the top; the top whose key is current is the true maximum.
        heap_.resize(m_);
        for (int64_t s = 0; s < m_; ++s) heap_[s] = Entry{weight_[s], static_cast<int32_t>(s)};
        size_ = m_;
        for (int64_t h = size_ / 2 - 1; h >= 0; --h) sift_down(h);
        std::vector<int32_t> removed(m_, -1);
        int32_t step = 0;
        while (size_ > prm_.target) {
            const int32_t s = heap_[0].slot;
            if (heap_[0].weight != weight_[s]) {
                heap_[0].weight = weight_[s];
                sift_down(0);
                continue;
            }
            heap_[0] = heap_[--size_];
            sift_down(0);
            alive_[s] = 0;
            removed[grid_.order[s]] = step++;
            for_neighbours(s, [&](int64_t t, double ws) { weight_[t] -= ws; });
        }
        return removed;
    }

private:
    // body(t, w_st) for every live neighbour t != s within reach that faces s
    template <class Body>
    void for_neighbours(int64_t s, Body &&body) const {
        const float *ps = &p_[3 * s];
        const float *ns = n_.empty() ? nullptr : &n_[3 * s];
        const double reach2 = reach_ * reach_;
        const int32_t c = grid_.cell_of[s];
        for (int64_t e = grid_.nbr_start[c]; e < grid_.nbr_start[c + 1]; ++e) {
            const int32_t cc = grid_.nbr_cells[e];
            for (int64_t t = grid_.cell_start[cc]; t < grid_.cell_start[cc + 1]; ++t) {
                if (t == s || !alive_[t]) continue;
                const float *pt = &p_[3 * t];
                const double dx = double(ps[0]) - pt[0], dy = double(ps[1]) - pt[1], dz = double(ps[2]) - pt[2];
                const double d2 = dx * dx + dy * dy + dz * dz;
                if (d2 >= reach2) continue;
                if (ns) {
                    const float *nt = &n_[3 * t];
                    if (double(ns[0]) * nt[0] + double(ns[1]) * nt[1] + double(ns[2]) * nt[2] <= prm_.min_cos) continue;
                }
                body(t, weight_of(std::sqrt(d2)));
            }
        }
    }

    double weight_of(double d) const {
        const double x = 1.0 - std::max(d, r_min_) / reach_;
        if (prm_.alpha == 8.0) {
            const double x2 = x * x, x4 = x2 * x2;
            return x4 * x4;
        }
        return std::pow(x, prm_.alpha);
    }

    struct Entry {
        double weight;  // the slot's weight when it was last placed in the heap
        int32_t slot;
    };
    // max-heap on weight; equal weights: the lower slot first
    static bool above(const Entry &a, const Entry &b) {
        return a.weight > b.weight || (a.weight == b.weight && a.slot < b.slot);
    }
    void sift_down(int64_t h) {
        const Entry e = heap_[h];
        for (;;) {
            const int64_t l = 2 * h + 1;
            if (l >= size_) break;
            int64_t best = l;
            if (l + 1 < size_ && above(heap_[l + 1], heap_[l])) best = l + 1;
            if (!above(heap_[best], e)) break;
            heap_[h] = heap_[best];
            h = best;
        }
        heap_[h] = e;
    }

    int64_t m_;
    EliminationParams prm_;
    double reach_, r_min_ = 0.0;
    CellGrid grid_;
    std::vector<float> p_, n_;
    std::vector<uint8_t> alive_;
    std::vector<double> weight_;
    std::vector<Entry> heap_;
    int64_t size_ = 0;
};

}  // namespace

std::vector<int32_t> eliminate_samples(const float *positions, const float *normals, int64_t m,
                                       const EliminationParams &params) {
    if (m < 0 || m > std::numeric_limits<int32_t>::max())
        throw std::invalid_argument("sample elimination takes at most 2^31 - 1 candidates");
    if (params.target < 0) throw std::invalid_argument("sample elimination: target must be >= 0");
    if (!(std::isfinite(params.r_max) && params.r_max > 0))
        throw std::invalid_argument("sample elimination: r_max must be positive and finite");
    if (!(std::isfinite(params.alpha) && params.alpha > 0))
        throw std::invalid_argument("sample elimination: alpha must be positive and finite");
    for (int64_t i = 0; i < 3 * m; ++i)
        if (!std::isfinite(positions[i]))
            throw std::invalid_argument("sample elimination: candidate " + std::to_string(i / 3) +
                                        " has a non-finite position");
    if (params.target >= m) return std::vector<int32_t>(m, -1);
    Eliminator e(positions, normals, m, params);
    return e.run();
}

}  // namespace pointsss
