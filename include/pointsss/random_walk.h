// Analog Monte Carlo transport in a semi-infinite, homogeneous medium: a pencil
// beam (at normal incidence unless told) enters at the origin, photons walk with free paths
// exp(-s) (lengths in mean free paths 1/sigma_t), scatter with probability
// `albedo` (sigma_s / sigma_t) at each collision, isotropically or by
// Henyey-Greenstein g, and leave through the surface z = 0. A matched boundary
// (eta = 1) lets every photon that reaches it out; eta > 1 reflects it back with
// the dielectric Fresnel reflectance. Each photon draws from its own random
// stream, keyed by (seed, photon index), and the tallies are integer counts, so
// the result depends on the seed alone, never on the thread count.
#pragma once

#include <cstdint>
#include <vector>

namespace pointsss {

// PCG32 (O'Neill 2014): one stream per photon, selected by the increment.
class Pcg32 {
public:
    Pcg32(uint64_t seed, uint64_t stream) : state_(0), inc_((stream << 1u) | 1u) {
        next();
        state_ += seed;
        next();
    }
    uint32_t next() {
        const uint64_t old = state_;
        state_ = old * 6364136223846793005ULL + inc_;
        const uint32_t xorshifted = static_cast<uint32_t>(((old >> 18u) ^ old) >> 27u);
        const uint32_t rot = static_cast<uint32_t>(old >> 59u);
        return (xorshifted >> rot) | (xorshifted << ((32u - rot) & 31u));
    }
    // uniform in (0, 1): never 0 nor 1, so -log(u) is finite
    double uniform() { return (double(next()) + 0.5) * (1.0 / 4294967296.0); }

private:
    uint64_t state_, inc_;
};

struct WalkSettings {
    int64_t photons = 100000;
    uint64_t seed = 1;
    double g = 0.0;    // Henyey-Greenstein asymmetry (0: isotropic)
    double eta = 1.0;  // relative index of the medium (1: matched boundary)
    // cosine of the beam's incidence angle outside (1: normal); for eta > 1 it refracts by Snell's law
    double incidence_cosine = 1.0;
    // radial bin edges in mean free paths, increasing, from 0; exits beyond the last edge count as "beyond"
    std::vector<double> edges;
    int angle_bins = 0;               // bins of the exit cosine (outside the surface) over [0, 1]
    int64_t max_collisions = 100000000;  // a photon still inside after this many is counted "lost"
    int threads = 0;
};

struct WalkTally {
    // per radial bin, photons leaving after one collision and after more
    std::vector<int64_t> single, multiple;
    int64_t beyond_single = 0, beyond_multiple = 0;
    int64_t absorbed = 0, lost = 0;
    int64_t collisions = 0;      // summed over all photons (the cost)
    std::vector<int64_t> angle;  // exits per bin of the exit cosine
};

// The free-path sampler and the phase-function sampler the walk uses.
double sample_free_path(Pcg32 &rng);
// New direction for a photon travelling along d (unit), Henyey-Greenstein g (0: isotropic).
void sample_direction(Pcg32 &rng, double g, double d[3]);
// Unpolarised Fresnel reflectance leaving a medium of relative index eta at inside cosine cos_i.
double fresnel_exit_reflectance(double cos_i, double eta);

WalkTally simulate_walk(double albedo, const WalkSettings &settings);

}  // namespace pointsss
