// Weighted sample elimination (Yuksel 2015, "Sample Elimination for
// Generating Poisson Disk Sample Sets"): from m candidates on a surface keep
// n with blue-noise spacing. Every candidate i carries the weight
//   w_i = sum_j (1 - d_hat_ij / (2 r_max))^alpha  over the j within 2 r_max,
// d_hat = max(d, r_min) (weight limiting), and the candidate of the largest
// weight is removed, its neighbours' weights lowered, until n are left.
// Distances are Euclidean in 3D; two candidates interact only when their
// facet normals are less than 120 degrees apart, so that the two sides of a
// sheet thinner than 2 r_max do not thin each other out.
//
// The neighbour search is a hash grid of cell 2 r_max (a fixed-radius
// query, which is all the method needs), its cells numbered in Morton order.
// The largest weight is found through a small heap of per-block upper
// bounds (blocks of consecutive candidates, rescanned when they reach the
// top), which touches far less memory than a heap of every candidate.
// Deterministic: the initial weights are computed by one thread each, and
// the elimination is serial with ties broken by index.
#pragma once

#include <cstdint>
#include <vector>

namespace pointsss {

struct EliminationParams {
    int64_t target = 0;          // candidates to keep
    double r_max = 0.0;          // sqrt(A / (2 sqrt(3) n)) for a surface of area A
    double alpha = 8.0;          // weight exponent
    double beta = 0.65;          // weight limiting: r_min = r_max (1 - (n / m)^gamma) beta
    double gamma = 1.5;
    double min_cos = -0.5;       // candidates whose normals' dot is at or below this do not interact
    int threads = 0;
};

// positions (m,3) float32, relative to any origin near them; normals (m,3)
// float32 unit (facet normals) or null for no facing test. Returns, per
// candidate, the step at which it was eliminated (0 first), or -1 if kept.
std::vector<int32_t> eliminate_samples(const float *positions, const float *normals, int64_t m,
                                       const EliminationParams &params);

// Voronoi cell areas of n samples on a surface: each sample's cell in its
// tangent plane (normal: its facet normal), cut by the bisectors of the
// neighbours within `reach` that face it (normals' dot above min_cos),
// inside a square of half-side `reach`. A cell that still touches the
// square (no neighbours on some side: an open border) is -1.
std::vector<double> voronoi_areas(const float *positions, const float *normals, int64_t n, double reach,
                                  double min_cos, int threads);

}  // namespace pointsss
