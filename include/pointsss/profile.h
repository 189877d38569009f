// Diffusion profiles Rd(r) per RGB channel: the JMLH 2001 dipole and
// Christensen & Burley 2015 normalized diffusion, with the local-term table of
// eq. (2) (DESIGN §1): T(alpha) = 2 pi Int_0^alpha wbar(r/alpha) Rd(r) r dr.
// Units: coefficients per scene unit, radii in scene units.
#pragma once

#include <algorithm>
#include <array>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include "pointsss/tabulated_profile.h"

namespace pointsss {

enum class ProfileKind : int { Dipole = 0, Burley = 1, Tabulated = 2 };

// The blending weight w(t), t = r / alpha: 0 at 0, 1 for t >= 1.
// None is the unweighted cumulative integral (w == 0 inside the disk).
enum class Weight : int { None = 0, Smoothstep = 1, Smootherstep = 2 };

inline double weight_value(Weight w, double t) {
    if (t >= 1.0) return 1.0;
    if (t <= 0.0) return 0.0;
    switch (w) {
        case Weight::Smoothstep: return t * t * (3.0 - 2.0 * t);
        case Weight::Smootherstep: return t * t * t * (t * (6.0 * t - 15.0) + 10.0);
        default: return 0.0;
    }
}

// One channel's constants, precomputed from the parameters.
struct Channel {
    // inputs
    double sigma_a = 0, sigma_s_prime = 0;  // dipole, per scene unit
    double albedo = 0, mfp = 0;             // burley (mfp in scene units)
    // dipole derived (JMLH 2001): reduced albedo, transport coefficient, source depths
    double alpha_prime = 0, sigma_tr = 0, zr = 0, zv = 0;
    // burley derived: shape factor s and prefactor A s / (8 pi l)
    double s = 0, burley_scale = 0;
    // tabulated: Rd = (tab_k0 g_j(r/l) + tab_k1 g_{j+1}(r/l)) / l^2 of the shapes' nodes j = tab_node, j + 1
    int tab_node = 0;
    double tab_k0 = 0, tab_k1 = 0;
    double total = 0;         // Int Rd 2 pi r dr
    double length = 1;        // table length scale: 1/sigma_tr (dipole) or mfp (burley)
    double radius = 0;        // all but kEnergyTail of `total` lies within
    bool null = false;        // Rd == 0 everywhere
    // no transport (zero mean free path): the light leaves where it entered, so
    // M = total * E(x) exactly; Rd is a delta at r = 0 that no point sum sees
    bool local = false;
};

// A view of a Profile's Rd table (Profile::rd_table) for loops over many points: the same lookup
// and arithmetic as Profile::rd_fast, with the table's fields held by value so that a loop keeps
// them in registers (no reload through the profile on every point).
struct RdTable {
    const float *f = nullptr;  // 3 per node: F
    uint32_t bits0 = 0;
    int64_t n = 0;
    double s_max = 0.0;
    static constexpr int kShift = 23 - 6;  // Profile::kRdShift

    // Rd of all three channels at squared distance s (s < s_max): Profile::rd_fast's value
    void lookup(double s, double out[3]) const {
        const float sf = static_cast<float>(s);
        uint32_t bits;
        std::memcpy(&bits, &sf, sizeof bits);
        const int64_t u = std::max<int64_t>(0, int64_t(bits) - int64_t(bits0));
        const int64_t i = std::min<int64_t>(u >> kShift, n - 2);
        const float *t = f + 3 * i;
        const double w = u >> kShift > n - 2 ? 1.0
                                             : double(u & ((int64_t(1) << kShift) - 1)) *
                                                   (1.0 / double(int64_t(1) << kShift));
        for (int c = 0; c < 3; ++c) out[c] = t[c] + w * (t[3 + c] - t[c]);
    }
};

class Profile {
public:
    static constexpr double kEnergyTail = 1e-4;
    // table span, in alpha / length, and density (points per decade)
    static constexpr double kTableLog10Lo = -7.0;
    static constexpr double kTableLog10Hi = 4.0;
    static constexpr int kTablePerDecade = 256;

    // A channel with local_albedo[c] >= 0 has no transport (see Channel::local)
    // and that total reflectance; its sigma_a and sigma_s_prime are ignored.
    static Profile dipole(const std::array<double, 3> &sigma_a,
                          const std::array<double, 3> &sigma_s_prime, double eta,
                          const std::array<double, 3> &local_albedo = {-1.0, -1.0, -1.0});
    // mfp[c] == 0 makes channel c local (see Channel::local).
    static Profile burley(const std::array<double, 3> &albedo, const std::array<double, 3> &mfp,
                          double eta);
    // Total reflectance albedo[c] with the shape tabulated for it (the blend, linear in the albedo, of the
    // two nearest nodes' shapes each scaled to a total of 1), at mean free path mfp[c] (scene units);
    // mfp[c] == 0 makes channel c local. eta: the boundary the shapes were made for (recorded only).
    static Profile tabulated(std::shared_ptr<const TabulatedShapes> shapes, const std::array<double, 3> &albedo,
                             const std::array<double, 3> &mfp, double eta);

    ProfileKind kind() const { return kind_; }
    double eta() const { return eta_; }
    const Channel &channel(int c) const { return ch_[c]; }
    bool is_local(int c) const { return ch_[c].local; }

    // Rd(r) of channel c; +inf at r = 0 for Burley; 0 for a local channel.
    double rd(double r, int c) const;
    // Rd of a point sample of area `area` seen from distance r: inside the
    // sample's own disk (r^2 < area/pi) the disk average of Rd, so that a
    // coincident point gives a finite answer.
    double rd_point(double r, double area, int c) const;
    double total(int c) const { return ch_[c].total; }
    double radius(int c) const { return ch_[c].radius; }
    double max_radius() const;
    // T(alpha) of eq. (2) from the table; a local channel's total for any alpha > 0.
    double local_term(double alpha, int c, Weight w) const;

    // Fast Rd of all three channels at squared distance s, from a table
    // indexed by the float bits of s (kRdStepsPerOctave nodes per octave of
    // s, linear in s between them; relative error ~1e-4). 0 beyond the
    // largest radius; constant below kRdTableLo lengths.
    void rd_fast(double s, double out[3]) const {
        if (!(s < rd_s_max_)) { out[0] = out[1] = out[2] = 0.0; return; }
        const float *t;
        const double f = rd_locate(s, t, 3);
        for (int c = 0; c < 3; ++c) out[c] = t[c] + f * (t[3 + c] - t[c]);
    }
    // The same plus F'(s) and F''(s) of F(s) = Rd(sqrt(s)), for the
    // second-order estimate of a node's mean Rd.
    void rd_fast_derivatives(double s, double f[3], double df[3], double ddf[3]) const {
        if (!(s < rd_s_max_)) {
            for (int c = 0; c < 3; ++c) f[c] = df[c] = ddf[c] = 0.0;
            return;
        }
        const float *t;
        const double w = rd_locate(s, t, 9);
        for (int c = 0; c < 3; ++c) {
            f[c] = t[c] + w * (t[9 + c] - t[c]);
            df[c] = t[3 + c] + w * (t[12 + c] - t[3 + c]);
            ddf[c] = t[6 + c] + w * (t[15 + c] - t[6 + c]);
        }
    }
    // rd_fast and rd_fast_derivatives of channel c alone (pointsss/profile_table.h reads one
    // channel of each node profile)
    double rd_fast_channel(double s, int c) const {
        if (!(s < rd_s_max_)) return 0.0;
        const float *t;
        const double f = rd_locate(s, t, 3);
        return t[c] + f * (t[3 + c] - t[c]);
    }
    void rd_fast_derivatives_channel(double s, int c, double &f, double &df, double &ddf) const {
        if (!(s < rd_s_max_)) { f = df = ddf = 0.0; return; }
        const float *t;
        const double w = rd_locate(s, t, 9);
        f = t[c] + w * (t[9 + c] - t[c]);
        df = t[3 + c] + w * (t[12 + c] - t[3 + c]);
        ddf = t[6 + c] + w * (t[15 + c] - t[6 + c]);
    }
    double rd_s_max() const { return rd_s_max_; }
    RdTable rd_table() const { return RdTable{rd_f_.data(), rd_bits0_, rd_n_, rd_s_max_}; }
    static constexpr int kRdMantissaBits = 6;  // 64 nodes per octave of s
    static constexpr double kRdTableLo = 1e-4;

private:
    void build_tables();
    ProfileKind kind_ = ProfileKind::Dipole;
    double eta_ = 1.3;
    std::shared_ptr<const TabulatedShapes> shapes_;  // the tabulated kind's data
    std::array<Channel, 3> ch_{};
    int n_table_ = 0;
    double du_ = 0;  // natural-log step of the table
    // ln T per weight and channel, n_table_ values each
    std::vector<double> log_table_[3][3];
    double small_power_ = 2.0;  // T ~ alpha^p as alpha -> 0

    void build_rd_table();
    // index and interpolation weight of s in the Rd tables
    double rd_locate(double s, const float *&row, int stride) const {
        const float sf = static_cast<float>(s);
        uint32_t bits;
        std::memcpy(&bits, &sf, sizeof bits);
        const int64_t u = std::max<int64_t>(0, int64_t(bits) - int64_t(rd_bits0_));
        const int64_t i = std::min<int64_t>(u >> kRdShift, rd_n_ - 2);
        row = (stride == 3 ? rd_f_.data() : rd_fd_.data()) + stride * i;
        if (u >> kRdShift > rd_n_ - 2) return 1.0;
        return double(u & ((int64_t(1) << kRdShift) - 1)) * (1.0 / double(int64_t(1) << kRdShift));
    }
    static constexpr int kRdShift = 23 - kRdMantissaBits;
    static_assert(kRdShift == RdTable::kShift, "RdTable reads the same table");
    uint32_t rd_bits0_ = 0;
    int64_t rd_n_ = 0;
    double rd_s_max_ = 0.0;
    std::vector<float> rd_f_;   // 3 per node: F
    std::vector<float> rd_fd_;  // 9 per node: F, F', F''
};

// Fresnel diffuse reflectance fit (JMLH 2001, after Egan & Hilgeman).
double fresnel_diffuse_reflectance(double eta);
// The dipole's total diffuse reflectance for reduced albedo alpha' (JMLH 2001).
double dipole_total_reflectance(double alpha_prime, double eta);
// Inverse of dipole_total_reflectance in alpha' (Jensen & Buehler 2002).
double dipole_alpha_prime_from_albedo(double albedo, double eta);

}  // namespace pointsss
