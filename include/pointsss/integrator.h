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

// How the density's scale becomes each channel's disk radius (docs/defaults.md,
// "Per-channel disk radius").
enum class AlphaRule : int {
    Scale = 0,    // one radius for every channel: disk_scale x the scale
    // per channel: of the candidate radii disk_scale x candidate_top / candidate_step^j x the scale (each at most
    // 3x the channel's profile radius), the one whose estimated error is least, the local term's
    // (the cloud's irradiance inside the disk against E(x), its tangent gradient removed) against
    // the point sum's (noise_constant x (disk_scale x scale / alpha)^2 of the exitance)
    Channel = 1,
};

// When a tree node may stand for its points (docs/defaults.md, "Tree error criterion").
enum class TreeCriterion : int {
    SolidAngle = 0,  // area / d_box^2 < max_solid_angle
    // that, and the bound on the node's error, (Rd(d_near) - Rd(d_far)) x area x E_node per channel, Rd monotone
    // over the node's distance range, is at most max_error x min(1, scale / the channel's radius) x the
    // channel's reference: the larger of E(x) x total (the exitance of a uniformly lit surface, known
    // before the traversal) and the sum so far. scale: the density's (k-th distance or area radius)
    Error = 1,
};

// AlphaRule::Channel tries at most this many radii per channel
constexpr int kMaxCandidates = 4;

struct IntegratorSettings {
    bool disk = true;
    int k = 10;                    // neighbours for alpha
    double disk_scale = 3.0;       // alpha = disk_scale * distance to k-th neighbour
    AlphaRule alpha_rule = AlphaRule::Channel;
    // AlphaRule::Channel: the point sum's relative error at alpha = disk_scale x the scale; the
    // candidate radii, disk_scale x candidate_top / candidate_step^j x the scale for j < candidates, largest first
    // (of two with the same estimated error the larger disk is taken)
    double noise_constant = 0.004;
    double candidate_top = 4.0;
    double candidate_step = 2.0;
    int candidates = 4;
    // AlphaRule::Channel: the local term's curvature correction (docs/defaults.md, "Per-channel disk radius"):
    // 0 none; 1 each channel's local term gets c x sum (1 - w) Rd A r^2 over the cloud inside its chosen disk, c
    // the r^2 coefficient of the least-squares fit E - E(x) ~ b + g.t + c r^2 there, weights (1 - w) Rd A
    // (t: the tangent offset);
    // 2 that, and each candidate's estimated local-term error in the choice is what the correction leaves
    int curvature = 0;
    TreeCriterion criterion = TreeCriterion::Error;
    double max_solid_angle = 0.3;  // accept a node only when area / d_box^2 < this (steradians), either criterion
    double max_error = 0.25;       // TreeCriterion::Error: the target (see TreeCriterion::Error)
    // Packets (docs/defaults.md, "Packets"): the queries of one group inside one cell of space (a cube of side
    // 2^l, the largest whose diagonal is at most packet_extent x the query's largest disk radius, l also
    // classing that radius by octave; without the disk, x a fifth of the profile's shortest radius), and inside
    // the box of the cloud's points there, share the far field: the tree's upper part is traversed once per
    // cell, a node that the tree's criterion accepts for every point of that box, outside every disk its
    // queries can have, adds its second-order expansion about the box's centre, and each query traverses only
    // what is left. A cell's far field follows from the cell and the cloud alone, so a query's result does not
    // depend on the others in the call. false: every query traverses the whole tree (the per-point profile path
    // always does).
    bool packets = false;
    double packet_extent = 3.0;
    Weight weight = Weight::Smoothstep;
    AlphaMode alpha_mode = AlphaMode::KthDistance;
    int threads = 0;
};

struct Queries {
    const double *points = nullptr;      // (m,3) world
    const float *irradiance = nullptr;   // (m,3) E(x), Fresnel-transmitted
    const int32_t *groups = nullptr;     // (m,) or null: every cloud point counts
    int64_t m = 0;
    const float *normals = nullptr;      // (m,3) or null: the tangent plane of AlphaRule::Channel's fit
};

// Outputs, each (m,3) or (m,); any may be null except exitance.
struct Results {
    double *exitance = nullptr;
    double *local = nullptr;
    double *global = nullptr;
    double *alpha = nullptr;  // (m,3): each channel's disk radius
    int64_t *nodes = nullptr;
    int64_t *missing = nullptr;
    // max over cloud points inside the disk of |sum E_i - sum E(x)| / max(sum E_i, sum E(x))
    double *spread = nullptr;
    // seconds spent per query in the k-NN search and in all (timing only: never part of a result):
    // each query's even share of its block's time (queries go in blocks of 64, their k-NN searches
    // first), so that sums over queries are the time spent
    double *knn_seconds = nullptr;
    double *query_seconds = nullptr;
    // RMS, weighted by the local term's share 1 - w(r / alpha), of the cloud's summed irradiance
    // inside the disk about the least-squares plane through sum E(x) (absolute, in irradiance units)
    double *residual = nullptr;
    // (m,3) that plane's gradient, world axes, summed irradiance per scene unit
    double *gradient = nullptr;
    // the same weighted mean (not RMS) of the residual: the part that does not cancel over the disk
    double *residual_mean = nullptr;
    // (m,) the density's scale that the radii follow: the k-th distance or the neighbours' area radius
    double *scale = nullptr;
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

// The per-point loops' vector path (AVX2: a leaf's distances and Rd four points at a time; with FMA
// as well, the candidates' sums over the points inside the disk) where the processor has it: on by
// default; off, the baseline path, which agrees to rounding (for tests). leaf_simd: whether the leaf's
// vector path runs, i.e. enabled and supported.
void set_leaf_simd(bool enabled);
bool leaf_simd();

// Exact sum over every present point of the query's group: Rd(r) E A, with
// rd_point's own-disk average for r inside a sample's disk.
void brute_force(const PointTree &tree, const Profile &profile, const Queries &queries, double *exitance,
                 int threads);

}  // namespace pointsss
