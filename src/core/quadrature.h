// Pi and the 8-point Gauss-Legendre rule on [-1, 1], for the profiles' radial integrals (profile.cpp,
// profile_table.cpp, tabulated_profile.cpp).
#pragma once

namespace pointsss::quadrature {

inline constexpr double kPi = 3.14159265358979323846;
inline constexpr int kGaussN = 8;
inline constexpr double kGaussX[kGaussN] = {-0.9602898564975363, -0.7966664774136267, -0.5255324099163290,
                                            -0.1834346424956498, 0.1834346424956498,  0.5255324099163290,
                                            0.7966664774136267,  0.9602898564975363};
inline constexpr double kGaussW[kGaussN] = {0.1012285362903763, 0.2223810344533745, 0.3137066458778873,
                                            0.3626837833783620, 0.3626837833783620, 0.3137066458778873,
                                            0.2223810344533745, 0.1012285362903763};

}  // namespace pointsss::quadrature
