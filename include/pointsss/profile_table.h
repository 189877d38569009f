// Profiles that vary per shading point: a 2D table over albedo x r/mfp.
//
// Both profiles scale with the mean free path l in the artist
// parameterisation (Jensen & Buehler 2002; Christensen & Burley 2015):
// Rd(r; A, l) = g_A(r / l) / l^2 and T(alpha; A, l) = T_A(alpha / l). So one
// profile per albedo node, built at l = 1, holds the r/mfp axis (its Rd and
// local-term tables), and the albedo axis is linear between nodes (see
// PointProfile): normalisation is exact at every albedo, and at a node the
// table is that node's 1D profile.
#pragma once

#include <array>
#include <cmath>
#include <memory>
#include <vector>

#include "pointsss/profile.h"

namespace pointsss {

class ProfileTable {
public:
    static constexpr double kMaxAlbedo = 0.999;
    // the albedo nodes: steps of kLowStep up to kKnee, then steps of kHighLogStep in ln(1 - A) up to
    // kMaxAlbedo (the dipole's Rd near r = 0 goes as 1 / (1 - A)^2: its shape changes with ln(1 - A))
    static constexpr double kLowStep = 0.005;
    static constexpr double kKnee = 0.8;
    static constexpr double kHighLogStep = 0.03;
    // node 0 stands for albedo 0 with the shape of this albedo (Burley's and the dipole's shapes
    // tend to a limit as A -> 0; the point's albedo scales it)
    static constexpr double kTinyAlbedo = 1e-6;

    // shapes: the tabulated kind's data (and only that kind's)
    static ProfileTable build(ProfileKind kind, double eta, std::shared_ptr<const TabulatedShapes> shapes = nullptr);

    ProfileKind kind() const { return kind_; }
    double eta() const { return eta_; }
    int nodes() const { return static_cast<int>(albedo_.size()); }
    double node_albedo(int j) const { return albedo_[j]; }
    // node j's profile at mean free path 1 is channel node_channel(j) of node_profile(j): three
    // nodes share one Profile, one a channel
    const Profile &node_profile(int j) const { return packed_[j / 3]; }
    static int node_channel(int j) { return j % 3; }
    // node j and weight t of node j + 1 for an albedo (clamped to [0, kMaxAlbedo]): linear in A
    void locate(double albedo, int &j, double &t) const;

private:
    ProfileKind kind_ = ProfileKind::Burley;
    double eta_ = 1.3;
    std::vector<double> albedo_;
    std::vector<Profile> packed_;
};

// One shading point's profile, per channel its own albedo and mean free path,
// read from a ProfileTable: the same interface as Profile for the integrator. Between two albedo
// nodes, the blend (linear in A) of their shapes each scaled to a total of 1, times the albedo: the
// total is the albedo exactly, at a node the profile is that node's.
class PointProfile {
public:
    PointProfile(const ProfileTable &table, const double albedo[3], const double mfp[3]);

    bool is_local(int c) const { return local_[c]; }
    double total(int c) const { return total_[c]; }
    double max_radius() const { return max_radius_; }
    // all but the profile's energy tail of channel c lies within (0 for a local channel)
    double radius(int c) const { return local_[c] ? 0.0 : std::sqrt(s_max_[c]); }
    double rd_s_max() const { return rd_s_max_; }
    double rd(double r, int c) const;
    double rd_point(double r, double area, int c) const;
    double local_term(double alpha, int c, Weight w) const;
    void rd_fast(double s, double out[3]) const;
    void rd_fast_derivatives(double s, double f[3], double df[3], double ddf[3]) const;

private:
    const ProfileTable &table_;
    std::array<int, 3> j_{};
    // per channel the weights of the two nodes' profiles (their blend of unit-total shapes times the albedo)
    std::array<double, 3> k0_{}, k1_{};
    std::array<double, 3> t_{}, length_{}, inv_l2_{}, total_{}, s_max_{};
    std::array<bool, 3> local_{};
    double max_radius_ = 0.0, rd_s_max_ = 0.0;
};

}  // namespace pointsss
