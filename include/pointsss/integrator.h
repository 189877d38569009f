// The hierarchical point-cloud integrator of DESIGN §1: the plain sum of eq. (1)
// by tree traversal, and the disk-corrected split of eq. (2). Plus the exact
// brute-force sum used as the reference.
#pragma once

#include <cstdint>

#include "pointsss/point_tree.h"
#include "pointsss/profile.h"
#include "pointsss/profile_table.h"

namespace pointsss {

// How the disk radius follows the cloud's local density.
enum class AlphaMode : int {
    KthDistance = 0,     // Langlands & Mertens: disk_scale x distance to the k-th neighbour
    NeighbourArea = 1,   // disk_scale x radius of a disk whose area is the k neighbours' total area
};

struct IntegratorSettings {
    bool disk = true;
    int k = 10;                    // neighbours for alpha
    double disk_scale = 3.0;       // alpha = disk_scale * distance to k-th neighbour
    double max_solid_angle = 0.3;  // accept a node when area / d_box^2 < this (steradians)
    Weight weight = Weight::Smoothstep;
    AlphaMode alpha_mode = AlphaMode::KthDistance;
    int threads = 0;
};

struct Queries {
    const double *points = nullptr;      // (m,3) world
    const float *irradiance = nullptr;   // (m,3) E(x), Fresnel-transmitted
    const int32_t *groups = nullptr;     // (m,) or null: every cloud point counts
    int64_t m = 0;
};

// Outputs, each (m,3) or (m,); any may be null except exitance.
struct Results {
    double *exitance = nullptr;
    double *local = nullptr;
    double *global = nullptr;
    double *alpha = nullptr;
    int64_t *nodes = nullptr;
    int64_t *missing = nullptr;
    // max over cloud points inside the disk of |sum E_i - sum E(x)| / max(sum E_i, sum E(x))
    double *spread = nullptr;
    // seconds spent per query in the k-NN search and in all (timing only: never part of a result)
    double *knn_seconds = nullptr;
    double *query_seconds = nullptr;
    // RMS, weighted by the local term's share 1 - w(r / alpha), of the cloud's summed irradiance
    // inside the disk about the least-squares plane through sum E(x) (absolute, in irradiance units)
    double *residual = nullptr;
    // (m,3) that plane's gradient, world axes, summed irradiance per scene unit
    double *gradient = nullptr;
    // the same weighted mean (not RMS) of the residual: the part that does not cancel over the disk
    double *residual_mean = nullptr;
};

void integrate(const PointTree &tree, const Profile &profile, const IntegratorSettings &settings,
               const Queries &queries, const Results &out);

// Per shading point, per channel: albedo and mean free path (scene units), each (m,3).
struct PointParams {
    const double *albedo = nullptr;
    const double *mfp = nullptr;
};

// integrate() with each shading point's own profile, read from the table: Rd of the
// global term and the local term both take the point's albedo and mean free path.
void integrate_varying(const PointTree &tree, const ProfileTable &table, const IntegratorSettings &settings,
                       const Queries &queries, const PointParams &params, const Results &out);

// brute_force() with each query's own profile from the table.
void brute_force_varying(const PointTree &tree, const ProfileTable &table, const Queries &queries,
                         const PointParams &params, double *exitance, int threads);

// Exact sum over every present point of the query's group: Rd(r) E A, with
// rd_point's own-disk average for r inside a sample's disk.
void brute_force(const PointTree &tree, const Profile &profile, const Queries &queries, double *exitance,
                 int threads);

}  // namespace pointsss
