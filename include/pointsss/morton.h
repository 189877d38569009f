// Morton codes: the low 21 bits of x, y and z interleaved, so cells close in space get close codes
// (the point tree's sort and the sample elimination's cell order).
#pragma once

#include <cstdint>

namespace pointsss {

constexpr int kMortonBits = 21;  // per axis: 63-bit codes

// insert two zeros between each of the 21 low bits
inline uint64_t spread_bits(uint64_t v) {
    v &= 0x1fffff;
    v = (v | v << 32) & 0x1f00000000ffffULL;
    v = (v | v << 16) & 0x1f0000ff0000ffULL;
    v = (v | v << 8) & 0x100f00f00f00f00fULL;
    v = (v | v << 4) & 0x10c30c30c30c30c3ULL;
    v = (v | v << 2) & 0x1249249249249249ULL;
    return v;
}

inline uint64_t morton_code(uint64_t x, uint64_t y, uint64_t z) {
    return spread_bits(x) | spread_bits(y) << 1 | spread_bits(z) << 2;
}

}  // namespace pointsss
