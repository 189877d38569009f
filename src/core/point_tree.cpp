#include "pointsss/point_tree.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <stdexcept>
#include <thread>

#include "pointsss/morton.h"
#include "pointsss/parallel.h"

namespace pointsss {

namespace {

struct SortKey {
    uint64_t code;
    uint32_t group;
    uint32_t index;
};

inline bool key_less(const SortKey &a, const SortKey &b) {
    if (a.group != b.group) return a.group < b.group;
    if (a.code != b.code) return a.code < b.code;
    return a.index < b.index;
}

// Parallel merge sort: each thread sorts a slice, slices are merged pairwise.
void parallel_sort(std::vector<SortKey> &keys, int threads) {
    const int64_t n = static_cast<int64_t>(keys.size());
    int parts = std::max(1, std::min<int>(resolve_threads(threads), static_cast<int>(n / 65536 + 1)));
    std::vector<int64_t> bounds(parts + 1);
    for (int p = 0; p <= parts; ++p) bounds[p] = n * p / parts;
    parallel_for(parts, 1, parts, [&](int64_t b, int64_t e) {
        for (int64_t p = b; p < e; ++p) std::sort(keys.begin() + bounds[p], keys.begin() + bounds[p + 1], key_less);
    });
    if (parts == 1) return;
    std::vector<SortKey> buffer(keys.size());
    std::vector<SortKey> *src = &keys, *dst = &buffer;
    while (bounds.size() > 2) {
        const int64_t runs = static_cast<int64_t>(bounds.size()) - 1;
        std::vector<int64_t> next;
        for (int64_t r = 0; r < runs; r += 2) next.push_back(bounds[r]);
        next.push_back(n);
        parallel_for((runs + 1) / 2, 1, threads, [&](int64_t b, int64_t e) {
            for (int64_t m = b; m < e; ++m) {
                const int64_t r = 2 * m;
                const int64_t lo = bounds[r], mid = bounds[std::min(r + 1, runs)],
                              hi = bounds[std::min(r + 2, runs)];
                std::merge(src->begin() + lo, src->begin() + mid, src->begin() + mid, src->begin() + hi,
                           dst->begin() + lo, key_less);
            }
        });
        std::swap(src, dst);
        bounds.swap(next);
    }
    if (src != &keys) keys.swap(buffer);
}

// A point during the spatial split: position relative to the origin.
struct SplitItem {
    float p[3];
    uint32_t group;
    uint32_t index;
};

// Reorders items[lo, hi) (nominal range [lo, lo + size), clipped to n) so
// that every index-midpoint split of the tree layout is a spatial median
// split: first by group, then along the longest axis of the range's box.
// Every node of the implicit trees then covers a compact box.
void split_range(std::vector<SplitItem> &items, int64_t lo, int64_t size, int64_t leaf, int spawn_depth) {
    const int64_t n = static_cast<int64_t>(items.size());
    const int64_t hi = std::min(lo + size, n);
    if (hi - lo <= leaf || size <= leaf) {
        // a leaf's points: grouped, so that the whole order is group-major
        std::sort(items.begin() + lo, items.begin() + std::max(lo, hi),
                  [](const SplitItem &x, const SplitItem &y) { return x.group < y.group; });
        return;
    }
    const int64_t mid = lo + size / 2;
    if (mid < hi) {
        float bmin[3] = {items[lo].p[0], items[lo].p[1], items[lo].p[2]};
        float bmax[3] = {bmin[0], bmin[1], bmin[2]};
        uint32_t gmin = items[lo].group, gmax = gmin;
        for (int64_t i = lo + 1; i < hi; ++i) {
            for (int a = 0; a < 3; ++a) {
                bmin[a] = std::min(bmin[a], items[i].p[a]);
                bmax[a] = std::max(bmax[a], items[i].p[a]);
            }
            gmin = std::min(gmin, items[i].group);
            gmax = std::max(gmax, items[i].group);
        }
        int axis = 0;
        for (int a = 1; a < 3; ++a)
            if (bmax[a] - bmin[a] > bmax[axis] - bmin[axis]) axis = a;
        // nth_element is deterministic for a given input, so ties need no
        // tie-break for the result to be the same whatever the thread count
        auto first = items.begin() + lo, nth = items.begin() + mid, last = items.begin() + hi;
        if (gmin == gmax) {
            std::nth_element(first, nth, last,
                             [axis](const SplitItem &x, const SplitItem &y) { return x.p[axis] < y.p[axis]; });
        } else {
            std::nth_element(first, nth, last, [axis](const SplitItem &x, const SplitItem &y) {
                return x.group != y.group ? x.group < y.group : x.p[axis] < y.p[axis];
            });
        }
    }
    if (spawn_depth > 0 && mid < hi && hi - lo > (1 << 15)) {
        std::thread left([&] { split_range(items, lo, size / 2, leaf, spawn_depth - 1); });
        split_range(items, mid, size / 2, leaf, spawn_depth - 1);
        left.join();
    } else {
        split_range(items, lo, size / 2, leaf, 0);
        if (mid < hi) split_range(items, mid, size / 2, leaf, 0);
    }
}

// Aggregate sums of a node, kept in double while building.
struct Acc {
    double area = 0, ea[3] = {0, 0, 0};
    double w = 0, wp[3] = {0, 0, 0}, ap[3] = {0, 0, 0}, p[3] = {0, 0, 0};
    int64_t count = 0;
    float lo[3] = {0, 0, 0}, hi[3] = {0, 0, 0};
    int32_t group = kGroupEmpty;

    void add_point(const float *pos, float a, const float *e, int32_t g) {
        if (count == 0) {
            for (int i = 0; i < 3; ++i) lo[i] = hi[i] = pos[i];
            group = g;
        } else {
            for (int i = 0; i < 3; ++i) { lo[i] = std::min(lo[i], pos[i]); hi[i] = std::max(hi[i], pos[i]); }
            if (group != g) group = kGroupMixed;
        }
        ++count;
        area += a;
        // centroid weight: area times mean irradiance
        const double weight = double(a) * (double(e[0]) + double(e[1]) + double(e[2]));
        w += weight;
        for (int i = 0; i < 3; ++i) {
            ea[i] += double(e[i]) * a;
            wp[i] += weight * pos[i];
            ap[i] += double(a) * pos[i];
            p[i] += pos[i];
        }
    }
    void add(const Acc &o) {
        if (o.count == 0) return;
        if (count == 0) { *this = o; return; }
        for (int i = 0; i < 3; ++i) { lo[i] = std::min(lo[i], o.lo[i]); hi[i] = std::max(hi[i], o.hi[i]); }
        if (group != o.group) group = kGroupMixed;
        count += o.count;
        area += o.area;
        w += o.w;
        for (int i = 0; i < 3; ++i) {
            ea[i] += o.ea[i];
            wp[i] += o.wp[i];
            ap[i] += o.ap[i];
            p[i] += o.p[i];
        }
    }
    void store(NodeArrays &out, int64_t j) const {
        for (int i = 0; i < 3; ++i) {
            out.lo[3 * j + i] = lo[i];
            out.hi[3 * j + i] = hi[i];
            double c = 0;
            if (w > 0) c = wp[i] / w;
            else if (area > 0) c = ap[i] / area;
            else if (count > 0) c = p[i] / double(count);
            out.centroid[3 * j + i] = static_cast<float>(c);
            out.irradiance[3 * j + i] = area > 0 ? static_cast<float>(ea[i] / area) : 0.0f;
        }
        out.area[j] = static_cast<float>(area);
        out.group[j] = count > 0 ? group : kGroupEmpty;
    }
};

inline double box_dist2(const double q[3], const float *lo, const float *hi) {
    double d2 = 0;
    for (int i = 0; i < 3; ++i) {
        const double below = double(lo[i]) - q[i], above = q[i] - double(hi[i]);
        const double d = below > 0 ? below : (above > 0 ? above : 0.0);
        d2 += d * d;
    }
    return d2;
}

// The aggregates of one chunk's nodes from its points (slot s): acc[j] for node j, bottom up.
void chunk_nodes(const PointTree &t, int64_t s, std::vector<Acc> &acc) {
    const int64_t K = t.nodes_per_chunk;
    const int64_t first_leaf = (int64_t(1) << t.depth) - 1;
    const int64_t base = t.slot_offset[s], count = t.chunk_count(t.slot_chunk[s]);
    acc.assign(K, Acc());
    for (int64_t j = first_leaf; j < K; ++j) {
        Acc a;
        const int64_t l = j - first_leaf;
        for (int64_t i = l * t.leaf_size; i < std::min((l + 1) * t.leaf_size, count); ++i) {
            const int64_t p = base + i;
            a.add_point(&t.position[3 * p], t.area[p], &t.irradiance[3 * p], t.group[p]);
        }
        acc[j] = a;
    }
    for (int64_t j = first_leaf - 1; j >= 0; --j) {
        Acc a = acc[2 * j + 1];
        a.add(acc[2 * j + 2]);
        acc[j] = a;
    }
}

// Every present chunk's nodes into t.nodes; roots (when given) gets each slot's root aggregate.
void build_chunk_nodes(PointTree &t, int threads, std::vector<Acc> *roots) {
    const int64_t K = t.nodes_per_chunk;
    const int64_t slots = static_cast<int64_t>(t.slot_chunk.size());
    t.nodes.resize(slots * K);
    if (roots) roots->assign(slots, Acc());
    parallel_for(slots, 1, threads, [&](int64_t b, int64_t e) {
        std::vector<Acc> acc;
        for (int64_t s = b; s < e; ++s) {
            chunk_nodes(t, s, acc);
            for (int64_t j = 0; j < K; ++j) acc[j].store(t.nodes, s * K + j);
            if (roots) (*roots)[s] = acc[0];
        }
    });
}

}  // namespace

void encode_octahedral(const float n[3], uint16_t out[2]) {
    const double l1 = std::abs(double(n[0])) + std::abs(double(n[1])) + std::abs(double(n[2]));
    const double inv = 1.0 / (l1 > 0 ? l1 : 1.0);
    const double x = n[0] * inv, y = n[1] * inv, z = n[2] * inv;
    double u = x, v = y;
    if (z < 0) {  // fold the lower hemisphere over the diagonals
        u = (1 - std::abs(y)) * (x >= 0 ? 1.0 : -1.0);
        v = (1 - std::abs(x)) * (y >= 0 ? 1.0 : -1.0);
    }
    // an even number of steps, so that -1, 0 and 1 are codes (axis normals decode exactly);
    // clamped, then rounded half up by truncation: the same steps as pointsss.cloud.octahedral
    constexpr double kOctSteps = 65534.0;
    const double tu = std::min(std::max((u * 0.5 + 0.5) * kOctSteps, 0.0), kOctSteps);
    const double tv = std::min(std::max((v * 0.5 + 0.5) * kOctSteps, 0.0), kOctSteps);
    out[0] = static_cast<uint16_t>(tu + 0.5);
    out[1] = static_cast<uint16_t>(tv + 0.5);
}

void PointTree::build_nodes(int threads) { build_chunk_nodes(*this, threads, nullptr); }

void NodeArrays::resize(int64_t n) {
    lo.assign(3 * n, 0.0f);
    hi.assign(3 * n, 0.0f);
    centroid.assign(3 * n, 0.0f);
    area.assign(n, 0.0f);
    irradiance.assign(3 * n, 0.0f);
    group.assign(n, kGroupEmpty);
}

int64_t NodeArrays::nbytes() const {
    return static_cast<int64_t>((lo.size() + hi.size() + centroid.size() + area.size() + irradiance.size()) *
                                    sizeof(float) +
                                group.size() * sizeof(int32_t));
}

int64_t PointTree::chunk_count(int64_t chunk) const {
    return std::max<int64_t>(0, std::min(chunk_size, n_total - chunk * chunk_size));
}

int64_t PointTree::nbytes() const {
    return static_cast<int64_t>((position.size() + area.size() + irradiance.size()) * sizeof(float) +
                                normal.size() * sizeof(uint16_t) + group.size() * sizeof(int32_t) + order.size() * sizeof(uint32_t) +
                                (slot_chunk.size() + slot_offset.size() + chunk_slot.size()) * sizeof(int64_t)) +
           nodes.nbytes() + top.nbytes();
}

void PointTree::set_layout(int64_t n_points, int64_t chunk, int64_t leaf, int64_t chunks) {
    if (n_points < 0 || leaf < 1 || chunk < leaf) throw std::invalid_argument("bad tree layout");
    int d = 0;
    while ((leaf << d) < chunk) ++d;
    if ((leaf << d) != chunk) throw std::invalid_argument("chunk_size must be leaf_size * 2^d");
    n_total = n_points;
    chunk_size = chunk;
    leaf_size = leaf;
    depth = d;
    nodes_per_chunk = (int64_t(2) << d) - 1;
    n_chunks = (n_points + chunk - 1) / chunk;
    if (chunks != n_chunks) throw std::invalid_argument("n_chunks does not match n_points / chunk_size");
    top_leaves = 1;
    while (top_leaves < n_chunks) top_leaves *= 2;
}

void PointTree::set_slots(const std::vector<int64_t> &chunk_ids) {
    chunk_slot.assign(n_chunks, -1);
    slot_chunk = chunk_ids;
    slot_offset.resize(chunk_ids.size());
    int64_t offset = 0;
    for (size_t s = 0; s < chunk_ids.size(); ++s) {
        const int64_t c = chunk_ids[s];
        if (c < 0 || c >= n_chunks) throw std::invalid_argument("chunk id out of range");
        if (chunk_slot[c] >= 0) throw std::invalid_argument("chunk id listed twice");
        chunk_slot[c] = static_cast<int64_t>(s);
        slot_offset[s] = offset;
        offset += chunk_count(c);
    }
}

PointTree PointTree::build(const BuildInput &in, int64_t leaf_size, int64_t chunk_size, int threads, int ordering,
                           bool keep_order) {
    if (leaf_size < 1) throw std::invalid_argument("leaf_size must be >= 1");
    if (in.n >= (int64_t(1) << 32)) throw std::invalid_argument("at most 2^32 - 1 points per cloud");
    int64_t chunk = leaf_size;
    while (chunk < chunk_size) chunk *= 2;
    PointTree t;
    const int64_t n = in.n;
    t.set_layout(n, chunk, leaf_size, (n + chunk - 1) / chunk);

    // bounds and origin (centre of the box)
    double lo[3] = {0, 0, 0}, hi[3] = {0, 0, 0};
    if (n > 0) {
        const int parts = resolve_threads(threads);
        std::vector<double> part_lo(3 * parts, std::numeric_limits<double>::infinity()),
            part_hi(3 * parts, -std::numeric_limits<double>::infinity());
        const int64_t block = (n + parts - 1) / parts;
        parallel_for(parts, 1, parts, [&](int64_t b, int64_t e) {
            for (int64_t p = b; p < e; ++p)
                for (int64_t i = p * block; i < std::min(n, (p + 1) * block); ++i)
                    for (int a = 0; a < 3; ++a) {
                        part_lo[3 * p + a] = std::min(part_lo[3 * p + a], in.positions[3 * i + a]);
                        part_hi[3 * p + a] = std::max(part_hi[3 * p + a], in.positions[3 * i + a]);
                    }
        });
        for (int a = 0; a < 3; ++a) {
            lo[a] = std::numeric_limits<double>::infinity();
            hi[a] = -std::numeric_limits<double>::infinity();
            for (int p = 0; p < parts; ++p) {
                lo[a] = std::min(lo[a], part_lo[3 * p + a]);
                hi[a] = std::max(hi[a], part_hi[3 * p + a]);
            }
        }
    }
    for (int a = 0; a < 3; ++a) t.origin[a] = 0.5 * (lo[a] + hi[a]);
    const double extent = std::max({hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]});
    const double scale = extent > 0 ? double((1u << kMortonBits) - 1) / extent : 0.0;

    // the order: per point (group, source index)
    std::vector<SortKey> keys(n);
    if (ordering == 0) {
        // (group, Morton code)
        parallel_for(n, 1 << 16, threads, [&](int64_t b, int64_t e) {
            for (int64_t i = b; i < e; ++i) {
                uint64_t code = 0;
                for (int a = 0; a < 3; ++a) {
                    const double q = (in.positions[3 * i + a] - lo[a]) * scale;
                    const uint64_t v =
                        static_cast<uint64_t>(std::min(std::max(q, 0.0), double((1u << kMortonBits) - 1)));
                    code |= spread_bits(v) << a;
                }
                keys[i] = SortKey{code, in.groups ? static_cast<uint32_t>(in.groups[i]) : 0u, static_cast<uint32_t>(i)};
            }
        });
        parallel_sort(keys, threads);
    } else {
        // group first, then spatial median splits at every index midpoint of the layout
        std::vector<SplitItem> items(n);
        parallel_for(n, 1 << 16, threads, [&](int64_t b, int64_t e) {
            for (int64_t i = b; i < e; ++i) {
                for (int a = 0; a < 3; ++a) items[i].p[a] = static_cast<float>(in.positions[3 * i + a] - t.origin[a]);
                items[i].group = in.groups ? static_cast<uint32_t>(in.groups[i]) : 0u;
                items[i].index = static_cast<uint32_t>(i);
            }
        });
        int spawn = 0;
        while ((1 << spawn) < resolve_threads(threads)) ++spawn;
        split_range(items, 0, t.chunk_size * t.top_leaves, leaf_size, spawn);
        parallel_for(n, 1 << 16, threads, [&](int64_t b, int64_t e) {
            for (int64_t i = b; i < e; ++i) keys[i] = SortKey{0, items[i].group, items[i].index};
        });
    }

    t.position.resize(3 * n);
    t.normal.resize(2 * n);
    t.area.resize(n);
    t.irradiance.resize(3 * n);
    t.group.resize(n);
    t.has_order = keep_order;
    if (keep_order) t.order.resize(n);
    parallel_for(n, 1 << 14, threads, [&](int64_t b, int64_t e) {
        for (int64_t i = b; i < e; ++i) {
            const int64_t s = keys[i].index;
            if (keep_order) t.order[i] = keys[i].index;
            for (int a = 0; a < 3; ++a) {
                t.position[3 * i + a] = static_cast<float>(in.positions[3 * s + a] - t.origin[a]);
                t.irradiance[3 * i + a] = in.irradiance[3 * s + a];
            }
            encode_octahedral(&in.normals[3 * s], &t.normal[2 * i]);
            t.area[i] = in.areas[s];
            t.group[i] = static_cast<int32_t>(keys[i].group);
        }
    });
    std::vector<SortKey>().swap(keys);

    std::vector<int64_t> all(t.n_chunks);
    for (int64_t c = 0; c < t.n_chunks; ++c) all[c] = c;
    t.set_slots(all);
    std::vector<Acc> roots;
    build_chunk_nodes(t, threads, &roots);

    // top tree over the chunks
    const int64_t L = t.top_leaves;
    t.top.resize(2 * L - 1);
    std::vector<Acc> top_acc(2 * L - 1);
    for (int64_t c = 0; c < t.n_chunks; ++c) top_acc[L - 1 + c] = roots[c];
    for (int64_t j = L - 2; j >= 0; --j) {
        Acc a = top_acc[2 * j + 1];
        a.add(top_acc[2 * j + 2]);
        top_acc[j] = a;
    }
    for (int64_t j = 0; j < 2 * L - 1; ++j) top_acc[j].store(t.top, j);
    return t;
}

void PointTree::knn(const double q[3], int k, int32_t g, double *dist, int64_t *index) const {
    if (k <= 0) return;
    // dist holds squared distances while searching, ascending
    for (int m = 0; m < k; ++m) {
        dist[m] = std::numeric_limits<double>::infinity();
        index[m] = -1;
    }
    const int64_t top_count = 2 * top_leaves - 1;
    const int64_t K = nodes_per_chunk;
    const int64_t first_leaf = (int64_t(1) << depth) - 1;
    struct Item { int64_t id; double d2; };
    // depth-first: at most one pending sibling per level
    constexpr int kStack = 160;
    Item stack[kStack];
    int top_n = 0;
    auto admissible = [&](int32_t ng) { return group_admits(ng, g); };
    if (admissible(top.group[0])) stack[top_n++] = {0, box_dist2(q, &top.lo[0], &top.hi[0])};
    while (top_n > 0) {
        const Item it = stack[--top_n];
        double worst = dist[k - 1];
        if (it.d2 > worst) continue;
        int64_t children[2];
        int n_children = 0;
        if (it.id < top_count) {
            const int64_t tn = it.id;
            if (tn >= top_leaves - 1) {
                const int64_t c = tn - (top_leaves - 1);
                const int64_t s = c < n_chunks ? chunk_slot[c] : -1;
                if (s < 0) continue;
                children[n_children++] = top_count + s * K;  // the chunk's root
            } else {
                children[n_children++] = 2 * tn + 1;
                children[n_children++] = 2 * tn + 2;
            }
        } else {
            const int64_t gj = it.id - top_count;
            const int64_t s = gj / K, j = gj % K;
            if (j >= first_leaf) {
                const int64_t l = j - first_leaf;
                const int64_t count = chunk_count(slot_chunk[s]);
                const int64_t b = slot_offset[s] + l * leaf_size;
                const int64_t e = slot_offset[s] + std::min((l + 1) * leaf_size, count);
                for (int64_t p = b; p < e; ++p) {
                    if (g >= 0 && group[p] != g) continue;
                    double d2 = 0;
                    for (int a = 0; a < 3; ++a) {
                        const double d = double(position[3 * p + a]) - q[a];
                        d2 += d * d;
                    }
                    if (d2 >= worst) continue;
                    int m = k - 1;
                    while (m > 0 && dist[m - 1] > d2) {
                        dist[m] = dist[m - 1];
                        index[m] = index[m - 1];
                        --m;
                    }
                    dist[m] = d2;
                    index[m] = p;
                    worst = dist[k - 1];
                }
                continue;
            }
            children[n_children++] = top_count + s * K + 2 * j + 1;
            children[n_children++] = top_count + s * K + 2 * j + 2;
        }
        Item pushed[2];
        int n_pushed = 0;
        for (int ci = 0; ci < n_children; ++ci) {
            const int64_t id = children[ci];
            const NodeArrays &na = id < top_count ? top : nodes;
            const int64_t j = id < top_count ? id : id - top_count;
            if (!admissible(na.group[j])) continue;
            const double d2 = box_dist2(q, &na.lo[3 * j], &na.hi[3 * j]);
            if (d2 > worst) continue;
            pushed[n_pushed++] = {id, d2};
        }
        // nearer child on top of the stack
        if (n_pushed == 2 && pushed[0].d2 < pushed[1].d2) std::swap(pushed[0], pushed[1]);
        for (int ci = 0; ci < n_pushed && top_n < kStack; ++ci) stack[top_n++] = pushed[ci];
    }
    for (int m = 0; m < k; ++m) dist[m] = std::sqrt(dist[m]);
}

}  // namespace pointsss
