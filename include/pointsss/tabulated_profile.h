// A diffusion profile tabulated over albedo x r/mfp (pointsss/random_walk.h
// makes the data). Each node is one medium's profile at mean free path 1:
// ln Rd at radii ln r, interpolated by monotone cubic Hermite (Fritsch &
// Carlson 1980) in ln Rd against ln r, so Rd stays decreasing where the data
// decrease; below the first radius Rd ~ 1/r (single scattering's limit),
// beyond the last it is 0. Each node's integral of Rd 2 pi r dr is computed
// once, so that a profile built from the nodes can be scaled to any total.
#pragma once

#include <memory>
#include <vector>

namespace pointsss {

class TabulatedShapes {
public:
    // albedo: per node the total diffuse reflectance, strictly increasing; log_r: ln(r / mfp), strictly
    // increasing; log_rd: nodes x radii, ln Rd (per mfp squared, per unit incident power)
    static std::shared_ptr<const TabulatedShapes> make(std::vector<double> albedo, std::vector<double> log_r,
                                                       std::vector<double> log_rd);

    int nodes() const { return static_cast<int>(albedo_.size()); }
    int radii() const { return static_cast<int>(log_r_.size()); }
    double node_albedo(int j) const { return albedo_[j]; }
    // Int Rd 2 pi r dr of node j's interpolant
    double integral(int j) const { return integral_[j]; }
    // node j's Rd at r (mean free paths)
    double rd(int j, double r) const;
    // node j and weight t of node j + 1 for a total reflectance: linear in it between nodes; below the first
    // node the first node alone (t = 0), above the last the last alone (j = nodes - 2, t = 1)
    void locate(double albedo, int &j, double &t) const;

private:
    std::vector<double> albedo_, log_r_, log_rd_, slope_, integral_;
    double node_integral(int j) const;
};

}  // namespace pointsss
