#include "pointsss/profile.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>

#include "quadrature.h"

namespace pointsss {

using quadrature::kGaussN;
using quadrature::kGaussW;
using quadrature::kGaussX;
using quadrature::kPi;

double fresnel_diffuse_reflectance(double eta) {
    return -1.440 / (eta * eta) + 0.710 / eta + 0.668 + 0.0636 * eta;
}

double dipole_total_reflectance(double alpha_prime, double eta) {
    // JMLH 2001: (a'/2)(1 + exp(-(4/3) A sqrt(3(1-a')))) exp(-sqrt(3(1-a')))
    const double fdr = fresnel_diffuse_reflectance(eta);
    const double a = (1.0 + fdr) / (1.0 - fdr);
    const double root = std::sqrt(3.0 * (1.0 - alpha_prime));
    return 0.5 * alpha_prime * (1.0 + std::exp(-(4.0 / 3.0) * a * root)) * std::exp(-root);
}

double dipole_alpha_prime_from_albedo(double albedo, double eta) {
    // total reflectance rises monotonically from 0 (a' = 0) to 1 (a' = 1): bisect
    double lo = 0.0, hi = 1.0;
    for (int it = 0; it < 200; ++it) {
        const double mid = 0.5 * (lo + hi);
        if (mid == lo || mid == hi) break;
        if (dipole_total_reflectance(mid, eta) < albedo) lo = mid; else hi = mid;
    }
    return 0.5 * (lo + hi);
}

Profile Profile::dipole(const std::array<double, 3> &sigma_a, const std::array<double, 3> &sigma_s_prime,
                        double eta, const std::array<double, 3> &local_albedo) {
    Profile p;
    p.kind_ = ProfileKind::Dipole;
    p.eta_ = eta;
    p.small_power_ = 2.0;  // Rd(0) finite: T ~ alpha^2
    const double fdr = fresnel_diffuse_reflectance(eta);
    const double a = (1.0 + fdr) / (1.0 - fdr);
    for (int c = 0; c < 3; ++c) {
        Channel &ch = p.ch_[c];
        if (local_albedo[c] >= 0.0) {
            if (!(local_albedo[c] < 1.0)) throw std::invalid_argument("dipole: a local channel needs albedo < 1");
            ch.local = true;
            ch.albedo = ch.total = local_albedo[c];
            ch.null = !(ch.total > 0.0);
            ch.length = 0.0;
            continue;
        }
        ch.sigma_a = sigma_a[c];
        ch.sigma_s_prime = sigma_s_prime[c];
        if (!(ch.sigma_a > 0.0) || !(ch.sigma_s_prime >= 0.0))
            throw std::invalid_argument("dipole needs sigma_a > 0 and sigma_s_prime >= 0");
        const double sigma_t_prime = ch.sigma_a + ch.sigma_s_prime;   // reduced extinction
        ch.alpha_prime = ch.sigma_s_prime / sigma_t_prime;             // reduced albedo
        ch.sigma_tr = std::sqrt(3.0 * ch.sigma_a * sigma_t_prime);     // effective transport
        ch.zr = 1.0 / sigma_t_prime;                                   // real source depth
        ch.zv = ch.zr * (1.0 + 4.0 * a / 3.0);                         // virtual source height
        ch.total = dipole_total_reflectance(ch.alpha_prime, eta);
        ch.length = 1.0 / ch.sigma_tr;
        ch.null = !(ch.alpha_prime > 0.0);
    }
    p.build_tables();
    return p;
}

Profile Profile::burley(const std::array<double, 3> &albedo, const std::array<double, 3> &mfp, double eta) {
    Profile p;
    p.kind_ = ProfileKind::Burley;
    p.eta_ = eta;
    p.small_power_ = 1.0;  // Rd ~ 1/r: T ~ alpha
    for (int c = 0; c < 3; ++c) {
        Channel &ch = p.ch_[c];
        ch.albedo = albedo[c];
        ch.mfp = mfp[c];
        if (!(ch.albedo >= 0.0 && ch.albedo < 1.0) || !(ch.mfp >= 0.0))
            throw std::invalid_argument("burley needs 0 <= albedo < 1 and mfp >= 0");
        if (ch.mfp == 0.0) {
            ch.local = true;
            ch.total = ch.albedo;
            ch.null = !(ch.albedo > 0.0);
            ch.length = 0.0;
            continue;
        }
        // Christensen & Burley 2015, fit for diffuse surface transmission
        const double d = ch.albedo - 0.8;
        ch.s = 1.9 - ch.albedo + 3.5 * d * d;
        ch.burley_scale = ch.albedo * ch.s / (8.0 * kPi * ch.mfp);
        ch.total = ch.albedo;
        ch.length = ch.mfp;
        ch.null = !(ch.albedo > 0.0);
    }
    p.build_tables();
    return p;
}

Profile Profile::tabulated(std::shared_ptr<const TabulatedShapes> shapes, const std::array<double, 3> &albedo,
                           const std::array<double, 3> &mfp, double eta) {
    if (!shapes) throw std::invalid_argument("tabulated profile needs its shapes");
    Profile p;
    p.kind_ = ProfileKind::Tabulated;
    p.eta_ = eta;
    p.small_power_ = 1.0;  // Rd ~ 1/r near 0: T ~ alpha
    p.shapes_ = std::move(shapes);
    for (int c = 0; c < 3; ++c) {
        Channel &ch = p.ch_[c];
        ch.albedo = albedo[c];
        ch.mfp = mfp[c];
        if (!(ch.albedo >= 0.0 && ch.albedo < 1.0) || !(ch.mfp >= 0.0))
            throw std::invalid_argument("tabulated profile needs 0 <= albedo < 1 and mfp >= 0");
        ch.total = ch.albedo;
        ch.null = !(ch.albedo > 0.0);
        if (ch.mfp == 0.0) {
            ch.local = true;
            ch.length = 0.0;
            continue;
        }
        double t = 0.0;
        p.shapes_->locate(ch.albedo, ch.tab_node, t);
        const int j = ch.tab_node;
        ch.tab_k0 = (1.0 - t) * ch.albedo / p.shapes_->integral(j);
        ch.tab_k1 = t * ch.albedo / p.shapes_->integral(j + 1);
        ch.length = ch.mfp;
    }
    p.build_tables();
    return p;
}

double Profile::rd(double r, int c) const {
    const Channel &ch = ch_[c];
    if (ch.null || ch.local) return 0.0;
    if (kind_ == ProfileKind::Tabulated) {
        const double u = std::fabs(r) / ch.length;
        const double v0 = ch.tab_k0 > 0.0 ? ch.tab_k0 * shapes_->rd(ch.tab_node, u) : 0.0;
        const double v1 = ch.tab_k1 > 0.0 ? ch.tab_k1 * shapes_->rd(ch.tab_node + 1, u) : 0.0;
        return (v0 + v1) / (ch.length * ch.length);
    }
    if (kind_ == ProfileKind::Dipole) {
        const double r2 = r * r;
        const double dr = std::sqrt(r2 + ch.zr * ch.zr);
        const double dv = std::sqrt(r2 + ch.zv * ch.zv);
        const double real = ch.zr * (1.0 + ch.sigma_tr * dr) * std::exp(-ch.sigma_tr * dr) / (dr * dr * dr);
        const double virt = ch.zv * (1.0 + ch.sigma_tr * dv) * std::exp(-ch.sigma_tr * dv) / (dv * dv * dv);
        return ch.alpha_prime / (4.0 * kPi) * (real + virt);
    }
    r = std::fabs(r);
    if (r == 0.0) return std::numeric_limits<double>::infinity();
    const double x = ch.s * r / ch.mfp;
    return ch.burley_scale * (std::exp(-x) + std::exp(-x / 3.0)) / r;
}

double Profile::rd_point(double r, double area, int c) const {
    if (ch_[c].local) return 0.0;
    if (area > 0.0 && r * r * kPi < area) {
        const double rho = std::sqrt(area / kPi);
        return local_term(rho, c, Weight::None) / area;
    }
    return rd(r, c);
}

double Profile::max_radius() const {
    return std::max(ch_[0].radius, std::max(ch_[1].radius, ch_[2].radius));
}

void Profile::build_tables() {
    const double ln10 = std::log(10.0);
    du_ = ln10 / kTablePerDecade;
    n_table_ = static_cast<int>(std::lround((kTableLog10Hi - kTableLog10Lo) * kTablePerDecade)) + 1;
    const double u0 = kTableLog10Lo * ln10;
    for (int c = 0; c < 3; ++c) {
        Channel &ch = ch_[c];
        for (int w = 0; w < 3; ++w) log_table_[w][c].assign(n_table_, 0.0);
        if (ch.null || ch.local) { ch.radius = 0.0; continue; }
        // Rd(r) r^k without the 1/r singularity of Burley
        auto rd_r = [&](double r) {
            if (kind_ == ProfileKind::Burley) {
                const double x = ch.s * r / ch.mfp;
                return ch.burley_scale * (std::exp(-x) + std::exp(-x / 3.0));
            }
            return rd(r, c) * r;
        };
        double m[5] = {0, 0, 0, 0, 0};
        auto add = [&](double r, double weight) {
            const double f = rd_r(r) * weight;  // Rd r dr
            const double r2 = r * r;
            m[0] += f;                   // k = 1
            m[1] += f * r2;              // k = 3
            m[2] += f * r2 * r;          // k = 4
            m[3] += f * r2 * r2;         // k = 5
            m[4] += f * r2 * r2 * r;     // k = 6
        };
        // [0, alpha_0] in r
        const double a0 = ch.length * std::exp(u0);
        for (int g = 0; g < kGaussN; ++g) add(0.5 * a0 * (kGaussX[g] + 1.0), 0.5 * a0 * kGaussW[g]);
        for (int i = 0; i < n_table_; ++i) {
            if (i > 0) {
                // [alpha_{i-1}, alpha_i] in u = ln r: dr = r du
                const double ua = u0 + (i - 1) * du_;
                for (int g = 0; g < kGaussN; ++g) {
                    const double r = ch.length * std::exp(ua + 0.5 * du_ * (kGaussX[g] + 1.0));
                    add(r, 0.5 * du_ * kGaussW[g] * r);
                }
            }
            const double alpha = ch.length * std::exp(u0 + i * du_);
            const double a2 = alpha * alpha, a3 = a2 * alpha;
            const double t_none = 2.0 * kPi * m[0];
            // wbar = 1 - 3t^2 + 2t^3
            const double t_smooth = 2.0 * kPi * (m[0] - 3.0 * m[1] / a2 + 2.0 * m[2] / a3);
            // wbar = 1 - 10t^3 + 15t^4 - 6t^5
            const double t_smoother =
                2.0 * kPi * (m[0] - 10.0 * m[2] / a3 + 15.0 * m[3] / (a3 * alpha) - 6.0 * m[4] / (a3 * a2));
            const double tiny = std::numeric_limits<double>::min();
            log_table_[0][c][i] = std::log(std::max(t_none, tiny));
            log_table_[1][c][i] = std::log(std::max(t_smooth, tiny));
            log_table_[2][c][i] = std::log(std::max(t_smoother, tiny));
        }
        // radius: the unweighted cumulative reaches (1 - tail) of the table's total
        const std::vector<double> &lt = log_table_[0][c];
        const double target = lt.back() + std::log1p(-kEnergyTail);
        int i = 0;
        while (i < n_table_ - 1 && lt[i + 1] < target) ++i;
        double frac = 0.0;
        if (i < n_table_ - 1 && lt[i + 1] > lt[i]) frac = (target - lt[i]) / (lt[i + 1] - lt[i]);
        frac = std::min(1.0, std::max(0.0, frac));
        ch.radius = ch.length * std::exp(u0 + (i + frac) * du_);
    }
    build_rd_table();
}

void Profile::build_rd_table() {
    // the shortest transport length; local channels have none (and no Rd to tabulate)
    double length = std::numeric_limits<double>::infinity();
    for (int c = 0; c < 3; ++c)
        if (!ch_[c].local) length = std::min(length, ch_[c].length);
    if (!std::isfinite(length)) length = 1.0;
    const double s_lo = (kRdTableLo * length) * (kRdTableLo * length);
    rd_s_max_ = max_radius() * max_radius();
    const float s_lo_f = static_cast<float>(s_lo);
    std::memcpy(&rd_bits0_, &s_lo_f, sizeof rd_bits0_);
    rd_bits0_ &= ~((uint32_t(1) << kRdShift) - 1);  // start on a node
    // nodes up to and past s_max
    const float s_max_f = static_cast<float>(rd_s_max_);
    uint32_t bits_max;
    std::memcpy(&bits_max, &s_max_f, sizeof bits_max);
    rd_n_ = std::max<int64_t>(2, ((int64_t(bits_max) - int64_t(rd_bits0_)) >> kRdShift) + 2);
    rd_f_.assign(3 * rd_n_, 0.0f);
    rd_fd_.assign(9 * rd_n_, 0.0f);
    constexpr double kStep = 1e-3;  // relative step of the finite differences
    for (int64_t i = 0; i < rd_n_; ++i) {
        const uint32_t bits = rd_bits0_ + static_cast<uint32_t>(i << kRdShift);
        float sf;
        std::memcpy(&sf, &bits, sizeof sf);
        const double s = sf;
        for (int c = 0; c < 3; ++c) {
            const double f0 = rd(std::sqrt(s), c);
            const double fp = rd(std::sqrt(s * (1 + kStep)), c), fm = rd(std::sqrt(s * (1 - kStep)), c);
            rd_f_[3 * i + c] = static_cast<float>(f0);
            rd_fd_[9 * i + c] = static_cast<float>(f0);
            rd_fd_[9 * i + 3 + c] = static_cast<float>((fp - fm) / (2 * s * kStep));
            rd_fd_[9 * i + 6 + c] = static_cast<float>((fp - 2 * f0 + fm) / (s * kStep * s * kStep));
        }
    }
}

double Profile::local_term(double alpha, int c, Weight w) const {
    const Channel &ch = ch_[c];
    if (ch.null || !(alpha > 0.0)) return 0.0;
    if (ch.local) return ch.total;  // the delta at r = 0 lies inside every disk, where wbar = 1
    const std::vector<double> &lt = log_table_[static_cast<int>(w)][c];
    if (std::isinf(alpha)) return std::exp(lt.back());
    const double u = (std::log(alpha / ch.length) - kTableLog10Lo * std::log(10.0)) / du_;
    if (u <= 0.0) return std::exp(lt[0] + small_power_ * u * du_);
    if (u >= n_table_ - 1) return std::exp(lt.back());
    const int i = static_cast<int>(u);
    const double f = u - i;
    return std::exp(lt[i] + f * (lt[i + 1] - lt[i]));
}

}  // namespace pointsss
