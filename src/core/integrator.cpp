#include "pointsss/integrator.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <vector>

#include "pointsss/parallel.h"
#include "pointsss/profile_table.h"

namespace pointsss {

namespace {

constexpr int64_t kQueryBlock = 64;  // queries per work item

inline double box_dist2(const double q[3], const float *lo, const float *hi) {
    double d2 = 0;
    for (int i = 0; i < 3; ++i) {
        const double below = double(lo[i]) - q[i], above = q[i] - double(hi[i]);
        const double d = below > 0 ? below : (above > 0 ? above : 0.0);
        d2 += d * d;
    }
    return d2;
}

inline double dist2(const double q[3], const float *p) {
    double d2 = 0;
    for (int i = 0; i < 3; ++i) {
        const double d = double(p[i]) - q[i];
        d2 += d * d;
    }
    return d2;
}

constexpr double kPi = 3.14159265358979323846;

// Moments of the cloud's summed irradiance inside the disk about E(x), each point
// weighted by v = 1 - w (the local term's share): enough for the weighted
// least-squares plane through E(x) and its residual, in one pass.
struct DiskMoments {
    double v = 0.0;         // sum v
    double d1[3] = {};      // sum v d, d = p - x
    double dd[6] = {};      // sum v d d^T (xx, xy, xz, yy, yz, zz)
    double de[3] = {};      // sum v d (e - e_x)
    double e1 = 0.0;        // sum v (e - e_x)
    double ee = 0.0;        // sum v (e - e_x)^2

    void add(const double d[3], double de_x, double weight) {
        v += weight;
        e1 += weight * de_x;
        for (int a = 0; a < 3; ++a) d1[a] += weight * d[a];
        dd[0] += weight * d[0] * d[0];
        dd[1] += weight * d[0] * d[1];
        dd[2] += weight * d[0] * d[2];
        dd[3] += weight * d[1] * d[1];
        dd[4] += weight * d[1] * d[2];
        dd[5] += weight * d[2] * d[2];
        for (int a = 0; a < 3; ++a) de[a] += weight * d[a] * de_x;
        ee += weight * de_x * de_x;
    }

    // The best plane g.d through E(x) (g, per unit length, summed over channels) and the RMS
    // residual about it: a gradient integrates to zero over the disk, so only what is left can
    // change the local term. mean: the residual's weighted mean, what of it does not cancel.
    double fit(double g[3], double &mean) const {
        g[0] = g[1] = g[2] = 0.0;
        mean = 0.0;
        if (!(v > 0.0)) return 0.0;
        mean = e1 / v;
        const double plain = std::sqrt(std::max(ee, 0.0) / v);
        // a small ridge keeps the solve finite on a flat disk, where d_z = 0
        const double ridge = 1e-9 * (dd[0] + dd[3] + dd[5]) + 1e-300;
        const double a00 = dd[0] + ridge, a01 = dd[1], a02 = dd[2], a11 = dd[3] + ridge, a12 = dd[4],
                     a22 = dd[5] + ridge;
        // Cholesky of the symmetric positive definite 3x3
        const double l00 = std::sqrt(a00);
        const double l10 = a01 / l00, l20 = a02 / l00;
        const double t11 = a11 - l10 * l10;
        if (!(t11 > 0.0)) return plain;
        const double l11 = std::sqrt(t11);
        const double l21 = (a12 - l20 * l10) / l11;
        const double t22 = a22 - l20 * l20 - l21 * l21;
        if (!(t22 > 0.0)) return plain;
        const double l22 = std::sqrt(t22);
        // L y = b, then L^T g = y; the explained part b^T A^-1 b = |y|^2
        const double y0 = de[0] / l00;
        const double y1 = (de[1] - l10 * y0) / l11;
        const double y2 = (de[2] - l20 * y0 - l21 * y1) / l22;
        g[2] = y2 / l22;
        g[1] = (y1 - l21 * g[2]) / l11;
        g[0] = (y0 - l10 * g[1] - l20 * g[2]) / l00;
        mean = (e1 - g[0] * d1[0] - g[1] * d1[1] - g[2] * d1[2]) / v;
        const double rss = ee - (y0 * y0 + y1 * y1 + y2 * y2);
        return std::sqrt(std::max(rss, 0.0) / v);
    }
};

// ProfileT: a Profile, or a per-point profile with the same interface (integrate_varying)
template <class ProfileT>
struct Traversal {
    const PointTree &tree;
    const ProfileT &profile;
    const IntegratorSettings &settings;
    std::vector<int64_t> stack;
    std::vector<double> knn_dist;
    std::vector<int64_t> knn_index;

    // A node's contribution: its area times its irradiance times the mean of
    // Rd over its points, to second order about the centroid with the points
    // taken as spread uniformly over the box: with F(s) = Rd(sqrt(s)) and
    // d = c - x, mean F ~ F + F' tr(C) + 2 F'' d.C.d, C = diag(extent^2 / 12).
    void add_node(const double q[3], const NodeArrays &na, int64_t j, double d2, double sum[3]) const {
        double f[3], df[3], ddf[3];
        profile.rd_fast_derivatives(d2, f, df, ddf);
        double tr = 0.0, dcd = 0.0;
        for (int a = 0; a < 3; ++a) {
            const double ext = double(na.hi[3 * j + a]) - double(na.lo[3 * j + a]);
            const double var = ext * ext * (1.0 / 12.0);
            const double d = double(na.centroid[3 * j + a]) - q[a];
            tr += var;
            dcd += d * d * var;
        }
        const double area = na.area[j];
        for (int c = 0; c < 3; ++c) {
            // the correction stays a correction: at most the value itself either way
            const double corr = std::max(-f[c], std::min(f[c], df[c] * tr + 2.0 * ddf[c] * dcd));
            sum[c] += (f[c] + corr) * double(na.irradiance[3 * j + c]) * area;
        }
    }

    // global term for query q (relative to origin) of group g with disk radius alpha
    void run(const double q[3], int32_t g, double alpha, double sum[3], int64_t &visited, int64_t &missing,
             double ex_sum, double &spread, DiskMoments &moments) {
        const int64_t top_count = 2 * tree.top_leaves - 1;
        const int64_t K = tree.nodes_per_chunk;
        const int64_t first_leaf = (int64_t(1) << tree.depth) - 1;
        const int level_bits = tree.depth + 1;  // K + 1 == 1 << level_bits
        const double radius = profile.max_radius();
        const double r2_cull = radius * radius;
        const double s_max = profile.rd_s_max();
        const double a2 = alpha * alpha;
        const bool disk = settings.disk && alpha > 0;
        const double eps = settings.max_solid_angle;
        auto admissible = [&](int32_t ng) {
            return ng != kGroupEmpty && (g < 0 || ng == kGroupMixed || ng == g);
        };
        stack.clear();
        if (admissible(tree.top.group[0])) stack.push_back(0);
        while (!stack.empty()) {
            const int64_t id = stack.back();
            stack.pop_back();
            const bool is_top = id < top_count;
            const NodeArrays &na = is_top ? tree.top : tree.nodes;
            // chunk nodes are numbered top_count + slot * 2^(depth+1) + local, so
            // that slot and local index come from a shift and a mask
            const int64_t gj = id - top_count;
            const int64_t j = is_top ? id : (gj >> level_bits) * K + (gj & K);
            ++visited;
            const double bd2 = box_dist2(q, &na.lo[3 * j], &na.hi[3 * j]);
            if (bd2 > r2_cull) continue;  // all of it beyond the profile's radius
            const int32_t ng = na.group[j];
            const bool pure = g < 0 || ng == g;
            // A node may stand for its points when x lies outside its box, the
            // box does not reach into the disk, and it subtends a small solid
            // angle. The solid angle takes the distance to the box, not to the
            // centroid: an index-midpoint node of a Morton order can be a long
            // sliver whose near end is much closer than its centroid.
            if (pure && bd2 > a2 && bd2 > 0.0) {
                const double d2 = dist2(q, &na.centroid[3 * j]);
                const double node_area = na.area[j];
                if (node_area < eps * bd2) {
                    add_node(q, na, j, d2, sum);
                    continue;
                }
            }
            if (is_top) {
                if (id >= tree.top_leaves - 1) {
                    const int64_t chunk = id - (tree.top_leaves - 1);
                    const int64_t s = chunk < tree.n_chunks ? tree.chunk_slot[chunk] : -1;
                    if (s < 0) { ++missing; continue; }
                    stack.push_back(top_count + (s << level_bits));
                } else {
                    for (int64_t child = 2 * id + 1; child <= 2 * id + 2; ++child)
                        if (admissible(tree.top.group[child])) stack.push_back(child);
                }
                continue;
            }
            const int64_t s = gj >> level_bits, local = gj & K;
            if (local >= first_leaf) {
                const int64_t l = local - first_leaf;
                const int64_t count = tree.chunk_count(tree.slot_chunk[s]);
                const int64_t b = tree.slot_offset[s] + l * tree.leaf_size;
                const int64_t e = tree.slot_offset[s] + std::min((l + 1) * tree.leaf_size, count);
                for (int64_t p = b; p < e; ++p) {
                    if (g >= 0 && tree.group[p] != g) continue;
                    const double a = tree.area[p];
                    if (!(a > 0.0)) continue;
                    const double d2 = dist2(q, &tree.position[3 * p]);
                    if (d2 >= s_max) continue;
                    double w = 1.0;
                    if (disk && d2 < a2) {
                        // how far the irradiance inside the disk strays from E(x): where it
                        // does, the local term's constant-E assumption does not hold
                        const float *e_in = &tree.irradiance[3 * p];
                        const double e_sum = double(e_in[0]) + double(e_in[1]) + double(e_in[2]);
                        const double top = std::max(e_sum, ex_sum);
                        if (top > 0.0) spread = std::max(spread, std::fabs(e_sum - ex_sum) / top);
                        w = weight_value(settings.weight, std::sqrt(d2) / alpha);
                        const double d[3] = {double(tree.position[3 * p]) - q[0],
                                             double(tree.position[3 * p + 1]) - q[1],
                                             double(tree.position[3 * p + 2]) - q[2]};
                        moments.add(d, e_sum - ex_sum, 1.0 - w);
                        if (w == 0.0) continue;
                    }
                    double rd[3];
                    if (d2 * kPi < a && w == 1.0) {
                        // inside the sample's own disk: its mean Rd. Not inside the local
                        // term's disk, where w already tames Rd at r -> 0 and the mean
                        // (dominated by r ~ 0, where w ~ 0) would overcount w Rd.
                        for (int c = 0; c < 3; ++c) rd[c] = profile.rd_point(std::sqrt(d2), a, c);
                    } else {
                        profile.rd_fast(d2, rd);
                    }
                    const float *e_p = &tree.irradiance[3 * p];
                    for (int c = 0; c < 3; ++c) sum[c] += w * rd[c] * double(e_p[c]) * a;
                }
                continue;
            }
            for (int64_t child = 2 * local + 1; child <= 2 * local + 2; ++child)
                if (admissible(tree.nodes.group[s * K + child])) stack.push_back(top_count + (s << level_bits) + child);
        }
    }
};

}  // namespace

void integrate(const PointTree &tree, const Profile &profile, const IntegratorSettings &settings,
               const Queries &queries, const Results &out) {
    const int k = std::max(1, settings.k);
    parallel_for(queries.m, kQueryBlock, settings.threads, [&](int64_t b, int64_t e) {
        Traversal<Profile> tr{tree, profile, settings, {}, std::vector<double>(k), std::vector<int64_t>(k)};
        tr.stack.reserve(256);
        for (int64_t i = b; i < e; ++i) {
            double q[3];
            for (int a = 0; a < 3; ++a) q[a] = queries.points[3 * i + a] - tree.origin[a];
            const int32_t g = queries.groups ? queries.groups[i] : -1;
            using Clock = std::chrono::steady_clock;
            const auto t_query = Clock::now();
            double alpha = 0.0;
            if (settings.disk) {
                const auto t_knn = Clock::now();
                tree.knn(q, k, g, tr.knn_dist.data(), tr.knn_index.data());
                if (out.knn_seconds)
                    out.knn_seconds[i] = std::chrono::duration<double>(Clock::now() - t_knn).count();
                // fewer than k neighbours: the farthest one there is
                double kth = 0.0, area = 0.0;
                for (int m = 0; m < k; ++m)
                    if (tr.knn_index[m] >= 0) {
                        kth = tr.knn_dist[m];
                        area += double(tree.area[tr.knn_index[m]]);
                    }
                // The k-th distance passes through a sample, so the disk's edge is correlated with the
                // points the global term sums; the neighbours' area gives the same scale without that.
                const double scale = settings.alpha_mode == AlphaMode::NeighbourArea && area > 0.0
                                         ? std::sqrt(area / kPi)
                                         : kth;
                alpha = settings.disk_scale * scale;
            }
            double local[3] = {0, 0, 0}, global[3] = {0, 0, 0};
            if (settings.disk && alpha > 0)
                for (int c = 0; c < 3; ++c)
                    local[c] = double(queries.irradiance[3 * i + c]) * profile.local_term(alpha, c, settings.weight);
            // a channel without transport is local diffuse, with or without the disk: M = total E(x)
            for (int c = 0; c < 3; ++c)
                if (profile.is_local(c)) local[c] = double(queries.irradiance[3 * i + c]) * profile.total(c);
            int64_t visited = 0, missing = 0;
            double spread = 0.0;
            DiskMoments moments;
            const float *ex = &queries.irradiance[3 * i];
            tr.run(q, g, alpha, global, visited, missing, double(ex[0]) + double(ex[1]) + double(ex[2]), spread,
                   moments);
            for (int c = 0; c < 3; ++c) {
                out.exitance[3 * i + c] = local[c] + global[c];
                if (out.local) out.local[3 * i + c] = local[c];
                if (out.global) out.global[3 * i + c] = global[c];
            }
            if (out.alpha) out.alpha[i] = alpha;
            if (out.nodes) out.nodes[i] = visited;
            if (out.missing) out.missing[i] = missing;
            if (out.spread) out.spread[i] = spread;
            double gradient[3], residual_mean = 0.0;
            const double residual = moments.fit(gradient, residual_mean);
            if (out.residual) out.residual[i] = residual;
            if (out.residual_mean) out.residual_mean[i] = residual_mean;
            if (out.gradient)
                for (int a = 0; a < 3; ++a) out.gradient[3 * i + a] = gradient[a];
            if (out.knn_seconds && !settings.disk) out.knn_seconds[i] = 0.0;
            if (out.query_seconds)
                out.query_seconds[i] = std::chrono::duration<double>(Clock::now() - t_query).count();
        }
    });
}

void brute_force(const PointTree &tree, const Profile &profile, const Queries &queries, double *exitance,
                 int threads) {
    const int64_t n = tree.n_local();
    parallel_for(queries.m, 16, threads, [&](int64_t b, int64_t e) {
        for (int64_t i = b; i < e; ++i) {
            double q[3];
            for (int a = 0; a < 3; ++a) q[a] = queries.points[3 * i + a] - tree.origin[a];
            const int32_t g = queries.groups ? queries.groups[i] : -1;
            double sum[3] = {0, 0, 0};
            for (int64_t p = 0; p < n; ++p) {
                if (g >= 0 && tree.group[p] != g) continue;
                const double a = tree.area[p];
                if (!(a > 0.0)) continue;
                const double r = std::sqrt(dist2(q, &tree.position[3 * p]));
                for (int c = 0; c < 3; ++c) sum[c] += profile.rd_point(r, a, c) * double(tree.irradiance[3 * p + c]) * a;
            }
            for (int c = 0; c < 3; ++c) {
                // a channel without transport: exactly total E(x), when E(x) is given
                if (profile.is_local(c))
                    sum[c] = queries.irradiance ? profile.total(c) * double(queries.irradiance[3 * i + c]) : 0.0;
                exitance[3 * i + c] = sum[c];
            }
        }
    });
}

namespace {

// The shading point's own profile, swapped per query under one Traversal.
struct CurrentProfile {
    const PointProfile *p = nullptr;
    double max_radius() const { return p->max_radius(); }
    double rd_s_max() const { return p->rd_s_max(); }
    double rd_point(double r, double area, int c) const { return p->rd_point(r, area, c); }
    void rd_fast(double s, double out[3]) const { p->rd_fast(s, out); }
    void rd_fast_derivatives(double s, double f[3], double df[3], double ddf[3]) const {
        p->rd_fast_derivatives(s, f, df, ddf);
    }
};

}  // namespace

void integrate_varying(const PointTree &tree, const ProfileTable &table, const IntegratorSettings &settings,
                       const Queries &queries, const PointParams &params, const Results &out) {
    const int k = std::max(1, settings.k);
    parallel_for(queries.m, kQueryBlock, settings.threads, [&](int64_t b, int64_t e) {
        CurrentProfile current;
        Traversal<CurrentProfile> tr{tree, current, settings, {}, std::vector<double>(k), std::vector<int64_t>(k)};
        tr.stack.reserve(256);
        for (int64_t i = b; i < e; ++i) {
            const PointProfile profile(table, &params.albedo[3 * i], &params.mfp[3 * i]);
            current.p = &profile;
            double q[3];
            for (int a = 0; a < 3; ++a) q[a] = queries.points[3 * i + a] - tree.origin[a];
            const int32_t g = queries.groups ? queries.groups[i] : -1;
            using Clock = std::chrono::steady_clock;
            const auto t_query = Clock::now();
            double alpha = 0.0;
            if (settings.disk) {
                const auto t_knn = Clock::now();
                tree.knn(q, k, g, tr.knn_dist.data(), tr.knn_index.data());
                if (out.knn_seconds)
                    out.knn_seconds[i] = std::chrono::duration<double>(Clock::now() - t_knn).count();
                double kth = 0.0, area = 0.0;
                for (int m = 0; m < k; ++m)
                    if (tr.knn_index[m] >= 0) {
                        kth = tr.knn_dist[m];
                        area += double(tree.area[tr.knn_index[m]]);
                    }
                const double scale = settings.alpha_mode == AlphaMode::NeighbourArea && area > 0.0
                                         ? std::sqrt(area / kPi)
                                         : kth;
                alpha = settings.disk_scale * scale;
            }
            // the local term with the shading point's own albedo and mean free path
            double local[3] = {0, 0, 0}, global[3] = {0, 0, 0};
            for (int c = 0; c < 3; ++c) {
                const double ex = double(queries.irradiance[3 * i + c]);
                if (profile.is_local(c)) local[c] = ex * profile.total(c);
                else if (settings.disk && alpha > 0) local[c] = ex * profile.local_term(alpha, c, settings.weight);
            }
            int64_t visited = 0, missing = 0;
            double spread = 0.0;
            DiskMoments moments;
            const float *ex = &queries.irradiance[3 * i];
            tr.run(q, g, alpha, global, visited, missing, double(ex[0]) + double(ex[1]) + double(ex[2]), spread,
                   moments);
            for (int c = 0; c < 3; ++c) {
                out.exitance[3 * i + c] = local[c] + global[c];
                if (out.local) out.local[3 * i + c] = local[c];
                if (out.global) out.global[3 * i + c] = global[c];
            }
            if (out.alpha) out.alpha[i] = alpha;
            if (out.nodes) out.nodes[i] = visited;
            if (out.missing) out.missing[i] = missing;
            if (out.spread) out.spread[i] = spread;
            double gradient[3], residual_mean = 0.0;
            const double residual = moments.fit(gradient, residual_mean);
            if (out.residual) out.residual[i] = residual;
            if (out.residual_mean) out.residual_mean[i] = residual_mean;
            if (out.gradient)
                for (int a = 0; a < 3; ++a) out.gradient[3 * i + a] = gradient[a];
            if (out.knn_seconds && !settings.disk) out.knn_seconds[i] = 0.0;
            if (out.query_seconds)
                out.query_seconds[i] = std::chrono::duration<double>(Clock::now() - t_query).count();
        }
    });
}

}  // namespace pointsss

namespace pointsss {

void brute_force_varying(const PointTree &tree, const ProfileTable &table, const Queries &queries,
                         const PointParams &params, double *exitance, int threads) {
    const int64_t n = tree.n_local();
    parallel_for(queries.m, 16, threads, [&](int64_t b, int64_t e) {
        for (int64_t i = b; i < e; ++i) {
            const PointProfile profile(table, &params.albedo[3 * i], &params.mfp[3 * i]);
            double q[3];
            for (int a = 0; a < 3; ++a) q[a] = queries.points[3 * i + a] - tree.origin[a];
            const int32_t g = queries.groups ? queries.groups[i] : -1;
            double sum[3] = {0, 0, 0};
            for (int64_t p = 0; p < n; ++p) {
                if (g >= 0 && tree.group[p] != g) continue;
                const double a = tree.area[p];
                if (!(a > 0.0)) continue;
                const double r = std::sqrt(dist2(q, &tree.position[3 * p]));
                for (int c = 0; c < 3; ++c)
                    sum[c] += profile.rd_point(r, a, c) * double(tree.irradiance[3 * p + c]) * a;
            }
            for (int c = 0; c < 3; ++c) {
                if (profile.is_local(c))
                    sum[c] = queries.irradiance ? profile.total(c) * double(queries.irradiance[3 * i + c]) : 0.0;
                exitance[3 * i + c] = sum[c];
            }
        }
    });
}

}  // namespace pointsss
