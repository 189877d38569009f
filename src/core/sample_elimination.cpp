// Weighted sample elimination; see pointsss/sample_elimination.h.
#include "pointsss/sample_elimination.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <utility>

#include "pointsss/morton.h"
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
    // number the cells in Morton order, so that a query's neighbouring cells lie close in memory
    std::vector<std::pair<uint64_t, int32_t>> keyed(n_cells);
    for (int64_t c = 0; c < n_cells; ++c)
        keyed[c] = {morton_code(uint64_t(table.cells[3 * c]), uint64_t(table.cells[3 * c + 1]),
                           uint64_t(table.cells[3 * c + 2])), static_cast<int32_t>(c)};
    std::sort(keyed.begin(), keyed.end());
    std::vector<int32_t> rank(n_cells);
    for (int64_t r = 0; r < n_cells; ++r) rank[keyed[r].second] = static_cast<int32_t>(r);
    for (int64_t i = 0; i < m; ++i) cell_of_input[i] = rank[cell_of_input[i]];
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
        const int64_t *xyz = &table.cells[3 * int64_t(keyed[c].second)];
        for (int dx = -1; dx <= 1; ++dx)
            for (int dy = -1; dy <= 1; ++dy)
                for (int dz = -1; dz <= 1; ++dz) {
                    const int32_t id = table.find(xyz[0] + dx, xyz[1] + dy, xyz[2] + dz);
                    if (id >= 0) g.nbr_cells.push_back(rank[id]);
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
        facing_ = normals != nullptr;
        slot_.resize(size_t(m));
        for (int64_t s = 0; s < m; ++s) {
            const int64_t i = grid_.order[s];
            for (int k = 0; k < 3; ++k) {
                slot_[s].p[k] = positions[3 * i + k];
                slot_[s].n[k] = facing_ ? normals[3 * i + k] : 0.0f;
            }
        }
    }

    std::vector<int32_t> run() {
        parallel_for(m_, 4096, prm_.threads, [&](int64_t lo, int64_t hi) {
            for (int64_t s = lo; s < hi; ++s) {
                double w = 0.0;
                for_neighbours(s, [&](int64_t, double ws) { w += ws; });
                slot_[s].w = w;
            }
        });
        // The candidates' slots are cut into blocks of kBlock; a max-heap holds one key per block, an upper
        // bound of its live weights (weights only drop). The top block is scanned: when its largest weight
        // is still its key, that candidate is the most crowded of all; else its key is lowered and it sinks.
        const int64_t n_blocks = (m_ + kBlock - 1) / kBlock;
        heap_.resize(n_blocks);
        for (int64_t b = 0; b < n_blocks; ++b) heap_[b] = Entry{scan(b).second, static_cast<int32_t>(b)};
        size_ = n_blocks;
        for (int64_t h = (size_ - 2) / kArity; h >= 0; --h) sift_down(h);
        std::vector<int32_t> removed(m_, -1);
        int32_t step = 0;
        for (int64_t alive = m_; alive > prm_.target;) {
            const auto [s, w] = scan(heap_[0].block);
            if (w != heap_[0].weight) {
                heap_[0].weight = w;
                sift_down(0);
                continue;
            }
            slot_[s].w = kDead;
            --alive;
            removed[grid_.order[s]] = step++;
            for_neighbours(s, [&](int64_t t, double ws) { slot_[t].w -= ws; });
        }
        return removed;
    }

private:
    // body(t, w_st) for every live neighbour t != s within reach that faces s
    template <class Body>
    void for_neighbours(int64_t s, Body &&body) const {
        const Slot &a = slot_[s];
        const double reach2 = reach_ * reach_;
        const int32_t c = grid_.cell_of[s];
        // the cells lie apart in memory: ask for all of them before reading any (the misses overlap)
        for (int64_t e = grid_.nbr_start[c]; e < grid_.nbr_start[c + 1]; ++e)
            __builtin_prefetch(&grid_.cell_start[grid_.nbr_cells[e]]);
        for (int64_t e = grid_.nbr_start[c]; e < grid_.nbr_start[c + 1]; ++e)
            __builtin_prefetch(&slot_[grid_.cell_start[grid_.nbr_cells[e]]]);
        for (int64_t e = grid_.nbr_start[c]; e < grid_.nbr_start[c + 1]; ++e) {
            const int32_t cc = grid_.nbr_cells[e];
            for (int64_t t = grid_.cell_start[cc]; t < grid_.cell_start[cc + 1]; ++t) {
                const Slot &b = slot_[t];
                if (t == s || b.w == kDead) continue;
                const double dx = double(a.p[0]) - b.p[0], dy = double(a.p[1]) - b.p[1], dz = double(a.p[2]) - b.p[2];
                const double d2 = dx * dx + dy * dy + dz * dz;
                if (d2 >= reach2) continue;
                if (facing_ && double(a.n[0]) * b.n[0] + double(a.n[1]) * b.n[1] + double(a.n[2]) * b.n[2] <= prm_.min_cos)
                    continue;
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

    static constexpr int64_t kBlock = 128;
    static constexpr int64_t kArity = 4;
    struct Entry {
        double weight;  // at least the largest live weight of the block
        int32_t block;
    };
    // max-heap on weight; equal weights: the lower block first
    static bool above(const Entry &a, const Entry &b) {
        return a.weight > b.weight || (a.weight == b.weight && a.block < b.block);
    }
    // the block's most crowded live slot (the first of equals) and its weight; -inf when none is left
    std::pair<int64_t, double> scan(int64_t b) const {
        const int64_t lo = b * kBlock, hi = std::min(m_, lo + kBlock);
        int64_t best = lo;
        for (int64_t s = lo + 1; s < hi; ++s)
            if (slot_[s].w > slot_[best].w) best = s;
        return {best, slot_[best].w};
    }
    void sift_down(int64_t h) {
        const Entry e = heap_[h];
        for (;;) {
            const int64_t first = kArity * h + 1;
            if (first >= size_) break;
            const int64_t last = std::min(first + kArity, size_);
            int64_t best = first;
            for (int64_t c = first + 1; c < last; ++c)
                if (above(heap_[c], heap_[best])) best = c;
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
    // a candidate's position, facet normal and weight together: a query touches one cache line per pair
    struct Slot {
        float p[3];
        float n[3];
        double w;  // kDead once eliminated
    };
    static constexpr double kDead = -std::numeric_limits<double>::infinity();
    bool facing_ = false;
    std::vector<Slot> slot_;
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

namespace {

// Area of the convex polygon (x, y pairs) clipped to the half-plane {p : p.d <= c}.
void clip(std::vector<double> &poly, std::vector<double> &scratch, double dx, double dy, double c) {
    scratch.clear();
    const size_t n = poly.size() / 2;
    for (size_t i = 0; i < n; ++i) {
        const double ax = poly[2 * i], ay = poly[2 * i + 1];
        const double bx = poly[2 * ((i + 1) % n)], by = poly[2 * ((i + 1) % n) + 1];
        const double fa = ax * dx + ay * dy - c, fb = bx * dx + by * dy - c;
        if (fa <= 0) scratch.insert(scratch.end(), {ax, ay});
        if ((fa < 0) != (fb < 0) && fa != fb) {
            const double t = fa / (fa - fb);
            scratch.insert(scratch.end(), {ax + t * (bx - ax), ay + t * (by - ay)});
        }
    }
    poly.swap(scratch);
}

double polygon_area(const std::vector<double> &poly) {
    double a = 0.0;
    const size_t n = poly.size() / 2;
    for (size_t i = 0; i < n; ++i)
        a += poly[2 * i] * poly[2 * ((i + 1) % n) + 1] - poly[2 * ((i + 1) % n)] * poly[2 * i + 1];
    return 0.5 * std::abs(a);
}

}  // namespace

std::vector<double> voronoi_areas(const float *positions, const float *normals, int64_t n, double reach,
                                  double min_cos, int threads) {
    if (n < 0 || n > std::numeric_limits<int32_t>::max())
        throw std::invalid_argument("voronoi areas take at most 2^31 - 1 samples");
    if (!(std::isfinite(reach) && reach > 0))
        throw std::invalid_argument("voronoi areas: reach must be positive and finite");
    std::vector<double> area(n, -1.0);
    if (n == 0) return area;
    const CellGrid g = build_grid(positions, n, reach);
    parallel_for(n, 1024, threads, [&](int64_t lo, int64_t hi) {
        std::vector<double> poly, scratch;
        for (int64_t s = lo; s < hi; ++s) {
            const int64_t i = g.order[s];
            const float *p = &positions[3 * i];
            const float *nn = &normals[3 * i];
            // a tangent frame (Duff et al. 2017)
            const double nz = nn[2], sign = nz >= 0 ? 1.0 : -1.0, a = -1.0 / (sign + nz), b = nn[0] * nn[1] * a;
            const double t0[3] = {1.0 + sign * nn[0] * nn[0] * a, sign * b, -sign * nn[0]};
            const double t1[3] = {b, sign + nn[1] * nn[1] * a, -double(nn[1])};
            const double h = reach;
            poly.assign({-h, -h, h, -h, h, h, -h, h});
            double far2 = 2.0 * h * h;  // the polygon's farthest vertex, squared: a neighbour beyond twice it cuts nothing
            const int32_t c = g.cell_of[s];
            for (int64_t e = g.nbr_start[c]; e < g.nbr_start[c + 1]; ++e) {
                const int32_t cc = g.nbr_cells[e];
                for (int64_t u = g.cell_start[cc]; u < g.cell_start[cc + 1]; ++u) {
                    const int64_t j = g.order[u];
                    if (j == i) continue;
                    const float *q = &positions[3 * j];
                    const float *m = &normals[3 * j];
                    if (double(nn[0]) * m[0] + double(nn[1]) * m[1] + double(nn[2]) * m[2] <= min_cos) continue;
                    const double d[3] = {double(q[0]) - p[0], double(q[1]) - p[1], double(q[2]) - p[2]};
                    const double dx = d[0] * t0[0] + d[1] * t0[1] + d[2] * t0[2];
                    const double dy = d[0] * t1[0] + d[1] * t1[1] + d[2] * t1[2];
                    const double d2 = dx * dx + dy * dy;
                    if (d2 <= 0 || 0.25 * d2 >= far2) continue;
                    clip(poly, scratch, dx, dy, 0.5 * d2);
                    far2 = 0.0;
                    for (size_t k = 0; k + 1 < poly.size(); k += 2)
                        far2 = std::max(far2, poly[k] * poly[k] + poly[k + 1] * poly[k + 1]);
                }
            }
            // a cell still reaching the square's edge is not closed by neighbours (an open border): unknown
            bool closed = !poly.empty();
            for (size_t k = 0; closed && k < poly.size(); ++k)
                if (std::abs(poly[k]) >= h * (1.0 - 1e-9)) closed = false;
            area[i] = closed ? polygon_area(poly) : -1.0;
        }
    });
    return area;
}

}  // namespace pointsss
