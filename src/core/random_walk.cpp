#include "pointsss/random_walk.h"

#include <algorithm>
#include <cmath>
#include <mutex>
#include <stdexcept>

#include "pointsss/parallel.h"

namespace pointsss {

namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr int64_t kPhotonBlock = 1024;

// Any unit vector perpendicular to the unit vector d, and the third of the frame.
void frame_of(const double d[3], double u[3], double v[3]) {
    if (std::fabs(d[2]) < 0.9) {
        const double inv = 1.0 / std::sqrt(d[0] * d[0] + d[1] * d[1]);
        u[0] = d[1] * inv; u[1] = -d[0] * inv; u[2] = 0.0;
    } else {
        const double inv = 1.0 / std::sqrt(d[1] * d[1] + d[2] * d[2]);
        u[0] = 0.0; u[1] = d[2] * inv; u[2] = -d[1] * inv;
    }
    v[0] = d[1] * u[2] - d[2] * u[1];
    v[1] = d[2] * u[0] - d[0] * u[2];
    v[2] = d[0] * u[1] - d[1] * u[0];
}

// The bin of r among edges [e0, e1), [e1, e2), ...; -1 beyond the last edge.
int radial_bin(const std::vector<double> &edges, double r) {
    const auto it = std::upper_bound(edges.begin(), edges.end(), r);
    const int i = static_cast<int>(it - edges.begin()) - 1;
    return i >= static_cast<int>(edges.size()) - 1 ? -1 : std::max(i, 0);
}

void check(double albedo, const WalkSettings &s) {
    if (!(albedo >= 0.0 && albedo <= 1.0)) throw std::invalid_argument("random walk: albedo must lie in [0, 1]");
    if (!(s.g > -1.0 && s.g < 1.0)) throw std::invalid_argument("random walk: g must lie in (-1, 1)");
    if (!(s.eta >= 1.0 && s.eta <= 3.0)) throw std::invalid_argument("random walk: eta must lie in [1, 3]");
    if (s.photons < 0) throw std::invalid_argument("random walk: photons must be >= 0");
    if (s.edges.size() < 2 || !(s.edges[0] == 0.0)) throw std::invalid_argument("random walk: edges start at 0");
    for (size_t i = 1; i < s.edges.size(); ++i)
        if (!(s.edges[i] > s.edges[i - 1]) || !std::isfinite(s.edges[i]))
            throw std::invalid_argument("random walk: edges must increase and be finite");
    if (!(s.incidence_cosine > 0.0 && s.incidence_cosine <= 1.0))
        throw std::invalid_argument("random walk: incidence_cosine must lie in (0, 1]");
    if (s.angle_bins < 0) throw std::invalid_argument("random walk: angle_bins must be >= 0");
    if (s.max_collisions < 1) throw std::invalid_argument("random walk: max_collisions must be >= 1");
}

// One photon's walk, added to tally t.
void walk_photon(Pcg32 &rng, double albedo, const WalkSettings &s, WalkTally &t) {
    double p[3] = {0.0, 0.0, 0.0};
    // into the medium (z > 0), refracted: sin theta inside = sin theta outside / eta
    const double sin_in = std::sqrt(std::max(0.0, 1.0 - s.incidence_cosine * s.incidence_cosine)) / s.eta;
    double d[3] = {sin_in, 0.0, std::sqrt(std::max(0.0, 1.0 - sin_in * sin_in))};
    int64_t n = 0;                  // collisions so far
    for (;;) {
        const double step = sample_free_path(rng);
        const double z = p[2] + step * d[2];
        if (z <= 0.0) {
            // reaches the surface: where, and at what inside cosine
            const double f = -p[2] / d[2];
            p[0] += f * d[0];
            p[1] += f * d[1];
            p[2] = 0.0;
            const double cos_i = -d[2];
            if (s.eta > 1.0 && rng.uniform() < fresnel_exit_reflectance(cos_i, s.eta)) {
                d[2] = -d[2];  // specular reflection back in, the walk goes on from the surface
                continue;
            }
            t.collisions += n;
            const double r = std::sqrt(p[0] * p[0] + p[1] * p[1]);
            const int bin = radial_bin(s.edges, r);
            const bool once = n == 1;
            if (bin < 0) (once ? t.beyond_single : t.beyond_multiple) += 1;
            else (once ? t.single : t.multiple)[bin] += 1;
            if (s.angle_bins > 0) {
                const double sin2 = s.eta * s.eta * (1.0 - cos_i * cos_i);  // Snell, outside
                const double cos_o = std::sqrt(std::max(0.0, 1.0 - sin2));
                t.angle[std::min(s.angle_bins - 1, static_cast<int>(cos_o * s.angle_bins))] += 1;
            }
            return;
        }
        p[0] += step * d[0];
        p[1] += step * d[1];
        p[2] = z;
        ++n;
        if (rng.uniform() >= albedo) { t.absorbed += 1; t.collisions += n; return; }
        if (n >= s.max_collisions) { t.lost += 1; t.collisions += n; return; }
        sample_direction(rng, s.g, d);
    }
}

void add_into(WalkTally &total, const WalkTally &part) {
    for (size_t i = 0; i < total.single.size(); ++i) {
        total.single[i] += part.single[i];
        total.multiple[i] += part.multiple[i];
    }
    for (size_t i = 0; i < total.angle.size(); ++i) total.angle[i] += part.angle[i];
    total.beyond_single += part.beyond_single;
    total.beyond_multiple += part.beyond_multiple;
    total.absorbed += part.absorbed;
    total.lost += part.lost;
    total.collisions += part.collisions;
}

WalkTally empty_tally(const WalkSettings &s) {
    WalkTally t;
    t.single.assign(s.edges.size() - 1, 0);
    t.multiple.assign(s.edges.size() - 1, 0);
    t.angle.assign(s.angle_bins, 0);
    return t;
}

}  // namespace

double sample_free_path(Pcg32 &rng) { return -std::log(rng.uniform()); }

void sample_direction(Pcg32 &rng, double g, double d[3]) {
    const double xi = rng.uniform(), phi = 2.0 * kPi * rng.uniform();
    double cos_t;
    if (std::fabs(g) < 1e-6) {
        cos_t = 1.0 - 2.0 * xi;
    } else {
        // inverse CDF of Henyey-Greenstein (pbrt-v4 SampleHenyeyGreenstein, same convention: cos to d)
        const double q = (1.0 - g * g) / (1.0 - g + 2.0 * g * xi);
        cos_t = std::clamp((1.0 + g * g - q * q) / (2.0 * g), -1.0, 1.0);
    }
    const double sin_t = std::sqrt(std::max(0.0, 1.0 - cos_t * cos_t));
    double u[3], v[3];
    frame_of(d, u, v);
    const double a = sin_t * std::cos(phi), b = sin_t * std::sin(phi);
    for (int k = 0; k < 3; ++k) d[k] = a * u[k] + b * v[k] + cos_t * d[k];
}

double fresnel_exit_reflectance(double cos_i, double eta) {
    const double sin2_t = eta * eta * (1.0 - cos_i * cos_i);
    if (sin2_t >= 1.0) return 1.0;  // total internal reflection
    const double cos_t = std::sqrt(1.0 - sin2_t);
    const double rs = (eta * cos_i - cos_t) / (eta * cos_i + cos_t);
    const double rp = (cos_i - eta * cos_t) / (cos_i + eta * cos_t);
    return 0.5 * (rs * rs + rp * rp);
}

WalkTally simulate_walk(double albedo, const WalkSettings &settings) {
    check(albedo, settings);
    WalkTally total = empty_tally(settings);
    std::mutex merge;
    parallel_for(settings.photons, kPhotonBlock, settings.threads, [&](int64_t begin, int64_t end) {
        WalkTally part = empty_tally(settings);
        for (int64_t i = begin; i < end; ++i) {
            Pcg32 rng(settings.seed, static_cast<uint64_t>(i));
            walk_photon(rng, albedo, settings, part);
        }
        std::lock_guard<std::mutex> lock(merge);
        add_into(total, part);  // integer sums: the same in any order
    });
    return total;
}

}  // namespace pointsss
