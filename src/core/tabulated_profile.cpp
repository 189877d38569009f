#include "pointsss/tabulated_profile.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "quadrature.h"

namespace pointsss {

namespace {

using quadrature::kGaussN;
using quadrature::kGaussW;
using quadrature::kGaussX;
using quadrature::kPi;
// sub-intervals per table interval in the integral (the interpolant is cubic in ln r, Rd r^2 is not)
constexpr int kIntegralSplits = 4;

// Fritsch & Carlson 1980: derivatives at the nodes that keep a monotone data set's interpolant monotone.
std::vector<double> monotone_slopes(const double *x, const double *y, int n) {
    std::vector<double> m(n, 0.0), delta(std::max(n - 1, 0));
    for (int i = 0; i + 1 < n; ++i) delta[i] = (y[i + 1] - y[i]) / (x[i + 1] - x[i]);
    if (n < 2) return m;
    m[0] = delta[0];
    m[n - 1] = delta[n - 2];
    for (int i = 1; i + 1 < n; ++i) {
        if (delta[i - 1] * delta[i] <= 0.0) continue;  // a local extremum: flat
        // weighted harmonic mean (Fritsch & Butland 1984), inside the monotone region
        const double h0 = x[i] - x[i - 1], h1 = x[i + 1] - x[i];
        const double w0 = 2.0 * h1 + h0, w1 = h1 + 2.0 * h0;
        m[i] = (w0 + w1) / (w0 / delta[i - 1] + w1 / delta[i]);
    }
    return m;
}

}  // namespace

std::shared_ptr<const TabulatedShapes> TabulatedShapes::make(std::vector<double> albedo, std::vector<double> log_r,
                                                             std::vector<double> log_rd) {
    const size_t n = albedo.size(), k = log_r.size();
    if (n < 2 || k < 2) throw std::invalid_argument("tabulated profile: needs at least 2 albedos and 2 radii");
    if (log_rd.size() != n * k) throw std::invalid_argument("tabulated profile: log_rd must be albedos x radii");
    for (size_t j = 0; j < n; ++j) {
        if (!(albedo[j] > 0.0 && albedo[j] < 1.0) || (j > 0 && !(albedo[j] > albedo[j - 1])))
            throw std::invalid_argument("tabulated profile: node albedos must increase within (0, 1)");
    }
    for (size_t i = 0; i < k; ++i)
        if (!std::isfinite(log_r[i]) || (i > 0 && !(log_r[i] > log_r[i - 1])))
            throw std::invalid_argument("tabulated profile: radii must increase");
    for (double v : log_rd)
        if (!std::isfinite(v)) throw std::invalid_argument("tabulated profile: ln Rd must be finite");
    auto t = std::make_shared<TabulatedShapes>();
    t->albedo_ = std::move(albedo);
    t->log_r_ = std::move(log_r);
    t->log_rd_ = std::move(log_rd);
    t->slope_.resize(n * k);
    for (size_t j = 0; j < n; ++j) {
        const std::vector<double> m = monotone_slopes(t->log_r_.data(), t->log_rd_.data() + j * k, int(k));
        std::copy(m.begin(), m.end(), t->slope_.begin() + j * k);
    }
    t->integral_.resize(n);
    for (size_t j = 0; j < n; ++j) t->integral_[j] = t->node_integral(int(j));
    for (double v : t->integral_)
        if (!(v > 0.0 && std::isfinite(v))) throw std::invalid_argument("tabulated profile: a node integrates to 0");
    return t;
}

double TabulatedShapes::rd(int j, double r) const {
    const int k = radii();
    const double *y = log_rd_.data() + size_t(j) * k, *m = slope_.data() + size_t(j) * k;
    if (!(r > 0.0)) return r == 0.0 ? HUGE_VAL : 0.0;
    const double u = std::log(r);
    if (u <= log_r_[0]) return std::exp(y[0] - (u - log_r_[0]));  // Rd ~ 1/r
    if (u >= log_r_[k - 1]) return u == log_r_[k - 1] ? std::exp(y[k - 1]) : 0.0;
    const int i = static_cast<int>(std::upper_bound(log_r_.begin(), log_r_.end(), u) - log_r_.begin()) - 1;
    const double h = log_r_[i + 1] - log_r_[i], s = (u - log_r_[i]) / h;
    // cubic Hermite basis
    const double s2 = s * s, s3 = s2 * s;
    const double v = (2 * s3 - 3 * s2 + 1) * y[i] + (s3 - 2 * s2 + s) * h * m[i] + (-2 * s3 + 3 * s2) * y[i + 1] +
                     (s3 - s2) * h * m[i + 1];
    return std::exp(v);
}

double TabulatedShapes::node_integral(int j) const {
    const int k = radii();
    // below the first radius, Rd = c / r: Int c / r 2 pi r dr = 2 pi c r0 = 2 pi Rd(r0) r0^2
    const double r0 = std::exp(log_r_[0]);
    double sum = 2.0 * kPi * rd(j, r0) * r0 * r0;
    // Int Rd 2 pi r dr = Int Rd 2 pi r^2 d(ln r)
    for (int i = 0; i + 1 < k; ++i) {
        const double h = (log_r_[i + 1] - log_r_[i]) / kIntegralSplits;
        for (int p = 0; p < kIntegralSplits; ++p) {
            const double ua = log_r_[i] + p * h;
            for (int g = 0; g < kGaussN; ++g) {
                const double r = std::exp(ua + 0.5 * h * (kGaussX[g] + 1.0));
                sum += 0.5 * h * kGaussW[g] * 2.0 * kPi * rd(j, r) * r * r;
            }
        }
    }
    return sum;
}

void TabulatedShapes::locate(double albedo, int &j, double &t) const {
    const int n = nodes();
    if (!(albedo > albedo_[0])) { j = 0; t = 0.0; return; }
    if (albedo >= albedo_[n - 1]) { j = n - 2; t = 1.0; return; }
    j = static_cast<int>(std::upper_bound(albedo_.begin(), albedo_.end(), albedo) - albedo_.begin()) - 1;
    t = (albedo - albedo_[j]) / (albedo_[j + 1] - albedo_[j]);
}

}  // namespace pointsss
