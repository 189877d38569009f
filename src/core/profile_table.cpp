#include "pointsss/profile_table.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "quadrature.h"

namespace pointsss {

namespace {

using quadrature::kPi;

// Three albedos at mean free path 1, one a channel.
Profile unit_profile(ProfileKind kind, const std::array<double, 3> &albedo, double eta,
                     const std::shared_ptr<const TabulatedShapes> &shapes) {
    if (kind == ProfileKind::Tabulated) return Profile::tabulated(shapes, albedo, {1.0, 1.0, 1.0}, eta);
    if (kind == ProfileKind::Burley) return Profile::burley(albedo, {1.0, 1.0, 1.0}, eta);
    // Jensen & Buehler 2002: invert the total for alpha', then sigma_tr = 1 / mfp = 1
    std::array<double, 3> sigma_a{}, sigma_s_prime{};
    for (int c = 0; c < 3; ++c) {
        const double alpha_prime = albedo[c] > 0.0 ? dipole_alpha_prime_from_albedo(albedo[c], eta) : 0.0;
        const double sigma_t_prime = 1.0 / std::sqrt(3.0 * (1.0 - alpha_prime));
        sigma_s_prime[c] = alpha_prime * sigma_t_prime;
        sigma_a[c] = sigma_t_prime - sigma_s_prime[c];
    }
    return Profile::dipole(sigma_a, sigma_s_prime, eta);
}

std::vector<double> albedo_nodes() {
    std::vector<double> a;
    const int n_low = static_cast<int>(std::lround(ProfileTable::kKnee / ProfileTable::kLowStep));
    for (int i = 0; i <= n_low; ++i) a.push_back(i * ProfileTable::kLowStep);
    const double w0 = std::log(1.0 - ProfileTable::kKnee), w1 = std::log(1.0 - ProfileTable::kMaxAlbedo);
    const int n_high = static_cast<int>(std::ceil((w0 - w1) / ProfileTable::kHighLogStep));
    for (int i = 1; i < n_high; ++i) a.push_back(1.0 - std::exp(w0 + (w1 - w0) * double(i) / n_high));
    a.push_back(ProfileTable::kMaxAlbedo);
    return a;
}

// The tabulated kind's nodes are its shapes' own (and 0, which stands for their first shape): between them
// the table's blend is the constant profile's.
std::vector<double> tabulated_nodes(const TabulatedShapes &shapes) {
    std::vector<double> a{0.0};
    for (int j = 0; j < shapes.nodes() && shapes.node_albedo(j) < ProfileTable::kMaxAlbedo; ++j)
        a.push_back(shapes.node_albedo(j));
    a.push_back(ProfileTable::kMaxAlbedo);
    return a;
}

}  // namespace

ProfileTable ProfileTable::build(ProfileKind kind, double eta, std::shared_ptr<const TabulatedShapes> shapes) {
    if (!(eta >= 1.0 && eta <= 3.0)) throw std::invalid_argument("profile table: eta must lie in [1, 3]");
    if ((kind == ProfileKind::Tabulated) != bool(shapes))
        throw std::invalid_argument("profile table: the tabulated kind, and it alone, takes shapes");
    ProfileTable t;
    t.kind_ = kind;
    t.eta_ = eta;
    t.albedo_ = shapes ? tabulated_nodes(*shapes) : albedo_nodes();
    const int n = t.nodes();
    for (int j = 0; j < n; j += 3) {
        // the last Profile's spare channels repeat the last node
        std::array<double, 3> a{t.albedo_[j], t.albedo_[std::min(j + 1, n - 1)],
                                t.albedo_[std::min(j + 2, n - 1)]};
        if (j == 0) a[0] = kTinyAlbedo;  // the shape albedo 0 tends to (its total is scaled away)
        t.packed_.push_back(unit_profile(kind, a, eta, shapes));
    }
    return t;
}

void ProfileTable::locate(double albedo, int &j, double &t) const {
    const double a = std::min(kMaxAlbedo, std::max(0.0, std::isfinite(albedo) ? albedo : 0.0));
    // the last node at or below a, and not the last node
    const auto it = std::upper_bound(albedo_.begin(), albedo_.end(), a);
    j = std::min(nodes() - 2, std::max(0, static_cast<int>(it - albedo_.begin()) - 1));
    t = std::min(1.0, std::max(0.0, (a - albedo_[j]) / (albedo_[j + 1] - albedo_[j])));
}

PointProfile::PointProfile(const ProfileTable &table, const double albedo[3], const double mfp[3])
    : table_(table) {
    for (int c = 0; c < 3; ++c) {
        table.locate(albedo[c], j_[c], t_[c]);
        const int j0 = j_[c], j1 = j_[c] + 1;
        const Profile &p0 = table.node_profile(j0), &p1 = table.node_profile(j1);
        const int c0 = ProfileTable::node_channel(j0), c1 = ProfileTable::node_channel(j1);
        // blend the nodes' unit-total shapes, times the albedo: the total is the albedo exactly
        const double a = std::min(ProfileTable::kMaxAlbedo, std::max(0.0, std::isfinite(albedo[c]) ? albedo[c] : 0.0));
        k0_[c] = (1.0 - t_[c]) * a / p0.total(c0);
        k1_[c] = t_[c] > 0.0 ? t_[c] * a / p1.total(c1) : 0.0;
        total_[c] = k0_[c] * p0.total(c0) + k1_[c] * p1.total(c1);
        if (!(mfp[c] > 0.0)) {
            // no transport: local diffuse with the authored albedo (Channel::local)
            local_[c] = true;
            total_[c] = std::min(ProfileTable::kMaxAlbedo, std::max(0.0, albedo[c]));
            continue;
        }
        length_[c] = mfp[c];
        inv_l2_[c] = 1.0 / (mfp[c] * mfp[c]);
        const double unit_radius = std::max(p0.radius(c0), p1.radius(c1));
        max_radius_ = std::max(max_radius_, unit_radius * mfp[c]);
        s_max_[c] = unit_radius * unit_radius * mfp[c] * mfp[c];
        rd_s_max_ = std::max(rd_s_max_, s_max_[c]);
    }
}

double PointProfile::rd(double r, int c) const {
    if (local_[c]) return 0.0;
    const double u = r / length_[c];
    const int j0 = j_[c], j1 = j0 + 1;
    const double a = table_.node_profile(j0).rd(u, ProfileTable::node_channel(j0));
    const double b = k1_[c] > 0.0 ? table_.node_profile(j1).rd(u, ProfileTable::node_channel(j1)) : 0.0;
    return (k0_[c] * a + k1_[c] * b) * inv_l2_[c];
}

double PointProfile::rd_point(double r, double area, int c) const {
    if (local_[c]) return 0.0;
    if (area > 0.0 && r * r * kPi < area) return local_term(std::sqrt(area / kPi), c, Weight::None) / area;
    return rd(r, c);
}

double PointProfile::local_term(double alpha, int c, Weight w) const {
    if (!(total_[c] > 0.0) || !(alpha > 0.0)) return 0.0;
    if (local_[c]) return total_[c];
    const double u = alpha / length_[c];
    const int j0 = j_[c], j1 = j0 + 1;
    const double a = table_.node_profile(j0).local_term(u, ProfileTable::node_channel(j0), w);
    const double b =
        k1_[c] > 0.0 ? table_.node_profile(j1).local_term(u, ProfileTable::node_channel(j1), w) : 0.0;
    return k0_[c] * a + k1_[c] * b;
}

void PointProfile::rd_fast(double s, double out[3]) const {
    for (int c = 0; c < 3; ++c) {
        out[c] = 0.0;
        if (local_[c] || !(s < s_max_[c])) continue;
        const double su = s * inv_l2_[c];
        const int j0 = j_[c], j1 = j0 + 1;
        double v = k0_[c] * table_.node_profile(j0).rd_fast_channel(su, ProfileTable::node_channel(j0));
        if (k1_[c] > 0.0) v += k1_[c] * table_.node_profile(j1).rd_fast_channel(su, ProfileTable::node_channel(j1));
        out[c] = v * inv_l2_[c];
    }
}

void PointProfile::rd_fast_derivatives(double s, double f[3], double df[3], double ddf[3]) const {
    for (int c = 0; c < 3; ++c) {
        f[c] = df[c] = ddf[c] = 0.0;
        if (local_[c] || !(s < s_max_[c])) continue;
        // F_l(s) = F_1(s / l^2) / l^2: each derivative brings another 1 / l^2
        const double k = inv_l2_[c], su = s * k;
        const int j0 = j_[c], j1 = j0 + 1;
        double fa, da, dda, fb = 0.0, db = 0.0, ddb = 0.0;
        table_.node_profile(j0).rd_fast_derivatives_channel(su, ProfileTable::node_channel(j0), fa, da, dda);
        if (k1_[c] > 0.0)
            table_.node_profile(j1).rd_fast_derivatives_channel(su, ProfileTable::node_channel(j1), fb, db, ddb);
        const double w0 = k0_[c], w1 = k1_[c];
        f[c] = (w0 * fa + w1 * fb) * k;
        df[c] = (w0 * da + w1 * db) * k * k;
        ddf[c] = (w0 * dda + w1 * ddb) * k * k * k;
    }
}

}  // namespace pointsss
