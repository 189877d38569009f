#include "pointsss/integrator.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstring>
#include <functional>
#include <limits>
#include <type_traits>
#include <vector>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#include <immintrin.h>
#endif

#include "pointsss/parallel.h"
#include "pointsss/profile_table.h"

namespace pointsss {

namespace {

constexpr int64_t kQueryBlock = 64;  // queries per work item

inline double box_dist2(const double q[3], const float *lo, const float *hi) {
    double d2 = 0;
    for (int i = 0; i < 3; ++i) {
        const double below = double(lo[i]) - q[i], above = q[i] - double(hi[i]);
        const double d = below > 0 ? below : (above > 0 ? above : 0.0);
        d2 += d * d;
    }
    return d2;
}

inline double dist2(const double q[3], const float *p) {
    double d2 = 0;
    for (int i = 0; i < 3; ++i) {
        const double d = double(p[i]) - q[i];
        d2 += d * d;
    }
    return d2;
}

constexpr double kPi = 3.14159265358979323846;

#if defined(__GNUC__) || defined(__clang__)
#define POINTSSS_NOINLINE __attribute__((noinline))
#elif defined(_MSC_VER)
#define POINTSSS_NOINLINE __declspec(noinline)
#else
#define POINTSSS_NOINLINE
#endif

std::atomic<bool> leaf_simd_enabled_{true};
inline bool leaf_simd_enabled() { return leaf_simd_enabled_.load(std::memory_order_relaxed); }

// A leaf's points' squared distances to q (dist2's arithmetic) and Rd of their three channels
// (RdTable::lookup's), per point, into d2 and rd0..rd2: four points at a time with AVX2 where the
// processor has it (chosen at run time; the module itself is built for any x86-64), else one by
// one. Both give the same bits: the same IEEE operations in the same order, no fused multiply-add.
// rd of a point at d2 >= t.s_max, or NaN, is not Rd (the caller skips it, or takes 0); the table is
// read inside its bounds whatever the distance.
void leaf_rd_scalar(const RdTable &t, const double q[3], const float *position, int64_t k, int64_t n, double *d2,
                    double *rd0, double *rd1, double *rd2) {
    for (; k < n; ++k) {
        const double s = dist2(q, &position[3 * k]);
        double rd[3];
        t.lookup(s, rd);
        d2[k] = s;
        rd0[k] = rd[0];
        rd1[k] = rd[1];
        rd2[k] = rd[2];
    }
}

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define POINTSSS_LEAF_AVX2 1
// RdTable::lookup's constants, four lanes wide
struct RdLanes {
    __m256d q0, q1, q2;  // the query
    __m128i bits0, last, zero, one;
    __m256d step;
};

__attribute__((target("avx2"), always_inline)) inline RdLanes rd_lanes(const RdTable &t, const double q[3]) {
    RdLanes c;
    c.q0 = _mm256_set1_pd(q[0]);
    c.q1 = _mm256_set1_pd(q[1]);
    c.q2 = _mm256_set1_pd(q[2]);
    // s >= 0: its float bits are below 2^31, so bits - bits0 in int32 is RdTable::lookup's int64 difference
    c.bits0 = _mm_set1_epi32(int32_t(t.bits0));
    c.last = _mm_set1_epi32(int32_t(t.n - 2));
    c.zero = _mm_setzero_si128();
    c.one = _mm_set1_epi32(int32_t(1) << RdTable::kShift);
    c.step = _mm256_set1_pd(1.0 / double(int64_t(1) << RdTable::kShift));
    return c;
}

// Four points (positions p, 3 floats each): their offsets to the query, squared distances (dist2's
// arithmetic) and Rd of the three channels (RdTable::lookup's)
struct Rd4 {
    __m256d dx, dy, dz, s, f0, f1, f2;
};

__attribute__((target("avx2"), always_inline)) inline Rd4 rd4(const RdTable &t, const RdLanes &c, const float *p) {
    Rd4 r;
    r.dx = _mm256_sub_pd(_mm256_cvtps_pd(_mm_setr_ps(p[0], p[3], p[6], p[9])), c.q0);
    r.dy = _mm256_sub_pd(_mm256_cvtps_pd(_mm_setr_ps(p[1], p[4], p[7], p[10])), c.q1);
    r.dz = _mm256_sub_pd(_mm256_cvtps_pd(_mm_setr_ps(p[2], p[5], p[8], p[11])), c.q2);
    // dist2: ((0 + dx^2) + dy^2) + dz^2, and 0 + dx^2 is dx^2
    r.s = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(r.dx, r.dx), _mm256_mul_pd(r.dy, r.dy)),
                        _mm256_mul_pd(r.dz, r.dz));
    const __m128i u = _mm_max_epi32(_mm_sub_epi32(_mm_castps_si128(_mm256_cvtpd_ps(r.s)), c.bits0), c.zero);
    const __m128i node = _mm_min_epi32(_mm_srli_epi32(u, RdTable::kShift), c.last);
    // past the last node the weight is 1 (2^kShift x step)
    const __m128i rem = _mm_min_epi32(_mm_sub_epi32(u, _mm_slli_epi32(node, RdTable::kShift)), c.one);
    const __m256d w = _mm256_mul_pd(_mm256_cvtepi32_pd(rem), c.step);
    alignas(16) int32_t row[4];
    _mm_store_si128(reinterpret_cast<__m128i *>(row), node);
    const float *r0 = t.f + 3 * int64_t(row[0]), *r1 = t.f + 3 * int64_t(row[1]), *r2 = t.f + 3 * int64_t(row[2]),
                *r3 = t.f + 3 * int64_t(row[3]);
    // each row's F0..F2 of its node and of the next: [0, 4) and [2, 6), transposed to columns
    __m128 a0 = _mm_loadu_ps(r0), a1 = _mm_loadu_ps(r1), a2 = _mm_loadu_ps(r2), a3 = _mm_loadu_ps(r3);
    __m128 b0 = _mm_loadu_ps(r0 + 2), b1 = _mm_loadu_ps(r1 + 2), b2 = _mm_loadu_ps(r2 + 2), b3 = _mm_loadu_ps(r3 + 2);
    _MM_TRANSPOSE4_PS(a0, a1, a2, a3);  // a0..a2: F0..F2 of the node
    _MM_TRANSPOSE4_PS(b0, b1, b2, b3);  // b1..b3: F0..F2 of the next node
    // lookup: t[c] + w * (t[3 + c] - t[c]), the difference in float
    r.f0 = _mm256_add_pd(_mm256_cvtps_pd(a0), _mm256_mul_pd(w, _mm256_cvtps_pd(_mm_sub_ps(b1, a0))));
    r.f1 = _mm256_add_pd(_mm256_cvtps_pd(a1), _mm256_mul_pd(w, _mm256_cvtps_pd(_mm_sub_ps(b2, a1))));
    r.f2 = _mm256_add_pd(_mm256_cvtps_pd(a2), _mm256_mul_pd(w, _mm256_cvtps_pd(_mm_sub_ps(b3, a2))));
    return r;
}

__attribute__((target("avx2"))) void leaf_rd_avx2(const RdTable &t, const double q[3], const float *position,
                                                  int64_t n, double *d2, double *rd0, double *rd1, double *rd2) {
    const RdLanes c = rd_lanes(t, q);
    int64_t k = 0;
    for (; k + 4 <= n; k += 4) {
        const Rd4 r = rd4(t, c, &position[3 * k]);
        _mm256_storeu_pd(&d2[k], r.s);
        _mm256_storeu_pd(&rd0[k], r.f0);
        _mm256_storeu_pd(&rd1[k], r.f1);
        _mm256_storeu_pd(&rd2[k], r.f2);
    }
    // the callers are SSE code: with the upper halves of the ymm registers left dirty each of their
    // instructions would pay for the transition (the compiler does not insert this here)
    _mm256_zeroupper();
    leaf_rd_scalar(t, q, position, k, n, d2, rd0, rd1, rd2);
}
// The fields of the points inside the largest disk (DiskPoints, which leaf_sums_avx2 appends to): squared
// distance, area, irradiance (3), offset p - x (3), Rd (3), and the point's Rd (3: its own-disk mean inside it)
enum : int { kDiskD2 = 0, kDiskA = 1, kDiskE = 2, kDiskD = 5, kDiskRd = 8, kDiskRp = 11, kDiskPushed = 14 };

// For each mask of four lanes, the 32-bit lane indices that move its set double lanes to the front, in order
struct PackLanes {
    int32_t index[16][8] = {};
    constexpr PackLanes() {
        for (int m = 0; m < 16; ++m) {
            int j = 0;
            for (int l = 0; l < 4; ++l)
                if (m >> l & 1) {
                    index[m][2 * j] = 2 * l;
                    index[m][2 * j + 1] = 2 * l + 1;
                    ++j;
                }
            for (; j < 4; ++j) {
                index[m][2 * j] = 0;
                index[m][2 * j + 1] = 1;
            }
        }
    }
};
constexpr PackLanes kPackLanes{};

// the lanes of v that perm selects, packed, at dst (all four written: the room past them is the caller's);
// all four lanes (all): v as it is
__attribute__((target("avx2"), always_inline)) inline void pack_store(double *dst, __m256d v, __m256i perm, bool all) {
    _mm256_storeu_pd(dst, all ? v : _mm256_castps_pd(_mm256_permutevar8x32_ps(_mm256_castpd_ps(v), perm)));
}

// The leaf's vector sums (AVX2, four points at a time): leaf_rd_avx2's distances and Rd into d2 and
// rd0..rd2, and into sum the points' Rd E A of those that count (of group g where g >= 0, area > 0,
// d2 < s_max) and are not inside their own disk, in four partial sums per channel. Those of them inside
// the largest disk (disk, d2 < a2) are appended to the disk's points (keep: DiskPoints::field's arrays,
// with room for n more; *kept_n of them there); those inside their own disk (d2 pi < A: their mean Rd)
// go to special for the caller to take one by one, and so do the last n % 4 points. Returns how many
// are in special.
__attribute__((target("avx2"))) int64_t leaf_sums_avx2(const RdTable &t, const double q[3], const float *position,
                                                        const float *area, const float *irradiance,
                                                        const int32_t *group, int32_t g, int64_t n, double s_max,
                                                        double a2, bool disk, double *d2, double *rd0, double *rd1,
                                                        double *rd2, double sum[3], int32_t *special,
                                                        double *const *keep, size_t *kept_n) {
    const RdLanes c = rd_lanes(t, q);
    const __m256d smax = _mm256_set1_pd(s_max), disk2 = _mm256_set1_pd(disk ? a2 : -1.0), pi = _mm256_set1_pd(kPi);
    const __m256d zero_d = _mm256_setzero_pd();
    const __m128i gv = _mm_set1_epi32(g);
    __m256d acc0 = zero_d, acc1 = zero_d, acc2 = zero_d;
    int64_t m = 0, k = 0;
    size_t at = *kept_n;
    for (; k + 4 <= n; k += 4) {
        const Rd4 r = rd4(t, c, &position[3 * k]);
        const __m256d dx = r.dx, dy = r.dy, dz = r.dz, s = r.s, f0 = r.f0, f1 = r.f1, f2 = r.f2;
        _mm256_storeu_pd(&d2[k], s);
        _mm256_storeu_pd(&rd0[k], f0);
        _mm256_storeu_pd(&rd1[k], f1);
        _mm256_storeu_pd(&rd2[k], f2);
        // which points count: the group, area > 0 (not NaN), d2 < s_max (not NaN)
        const __m256d a = _mm256_cvtps_pd(_mm_loadu_ps(&area[k]));
        __m256d counts = _mm256_and_pd(_mm256_cmp_pd(a, zero_d, _CMP_GT_OQ), _mm256_cmp_pd(s, smax, _CMP_LT_OQ));
        if (g >= 0) {
            const __m128i same = _mm_cmpeq_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i *>(&group[k])), gv);
            counts = _mm256_and_pd(counts, _mm256_castsi256_pd(_mm256_cvtepi32_epi64(same)));
        }
        // which of them the caller takes: inside their own disk; and which it keeps: inside the largest disk
        const __m256d own = _mm256_cmp_pd(_mm256_mul_pd(s, pi), a, _CMP_LT_OQ);
        const int taken = _mm256_movemask_pd(_mm256_and_pd(counts, own));
        const __m256d plain = _mm256_andnot_pd(own, counts);
        const int kept = _mm256_movemask_pd(_mm256_and_pd(plain, _mm256_cmp_pd(s, disk2, _CMP_LT_OQ)));
        const float *e = &irradiance[3 * k];
        const __m256d e0 = _mm256_cvtps_pd(_mm_setr_ps(e[0], e[3], e[6], e[9]));
        const __m256d e1 = _mm256_cvtps_pd(_mm_setr_ps(e[1], e[4], e[7], e[10]));
        const __m256d e2 = _mm256_cvtps_pd(_mm_setr_ps(e[2], e[5], e[8], e[11]));
        // rd E A as the one-by-one sum has it, (rd E) A; the others' lanes 0 (a NaN of theirs too)
        acc0 = _mm256_add_pd(acc0, _mm256_and_pd(plain, _mm256_mul_pd(_mm256_mul_pd(f0, e0), a)));
        acc1 = _mm256_add_pd(acc1, _mm256_and_pd(plain, _mm256_mul_pd(_mm256_mul_pd(f1, e1), a)));
        acc2 = _mm256_add_pd(acc2, _mm256_and_pd(plain, _mm256_mul_pd(_mm256_mul_pd(f2, e2), a)));
        if (taken)
            for (int l = 0; l < 4; ++l)
                if (taken >> l & 1) special[m++] = int32_t(k + l);
        if (kept) {
            // DiskPoints::push's values, the kept lanes packed to the front (Rd is the point's Rd: not
            // inside its own disk)
            const __m256i perm = _mm256_loadu_si256(reinterpret_cast<const __m256i *>(kPackLanes.index[kept]));
            const bool all = kept == 15;
            // in the fields' order: d2, area, irradiance, offset, Rd, the point's Rd
            const __m256d field[kDiskPushed] = {s, a, e0, e1, e2, dx, dy, dz, f0, f1, f2, f0, f1, f2};
            static_assert(kDiskA == 1 && kDiskE == 2 && kDiskD == 5 && kDiskRd == 8 && kDiskRp == 11, "field order");
            for (int f = 0; f < kDiskPushed; ++f) pack_store(keep[f] + at, field[f], perm, all);
            at += size_t(__builtin_popcount(unsigned(kept)));
        }
    }
    *kept_n = at;
    // (lane 0 + lane 2) + (lane 1 + lane 3) of each channel, in registers
    const __m128d s0 = _mm_add_pd(_mm256_castpd256_pd128(acc0), _mm256_extractf128_pd(acc0, 1));
    const __m128d s1 = _mm_add_pd(_mm256_castpd256_pd128(acc1), _mm256_extractf128_pd(acc1, 1));
    const __m128d s2 = _mm_add_pd(_mm256_castpd256_pd128(acc2), _mm256_extractf128_pd(acc2, 1));
    _mm256_zeroupper();  // see leaf_rd_avx2
    sum[0] += _mm_cvtsd_f64(_mm_add_sd(s0, _mm_unpackhi_pd(s0, s0)));
    sum[1] += _mm_cvtsd_f64(_mm_add_sd(s1, _mm_unpackhi_pd(s1, s1)));
    sum[2] += _mm_cvtsd_f64(_mm_add_sd(s2, _mm_unpackhi_pd(s2, s2)));
    leaf_rd_scalar(t, q, position, k, n, d2, rd0, rd1, rd2);
    for (; k < n; ++k) special[m++] = int32_t(k);
    return m;
}
#endif

void leaf_rd(const RdTable &t, const double q[3], const float *position, int64_t n, double *d2, double *rd0,
             double *rd1, double *rd2) {
#ifdef POINTSSS_LEAF_AVX2
    static const bool avx2 = __builtin_cpu_supports("avx2");
    if (avx2 && leaf_simd_enabled()) return leaf_rd_avx2(t, q, position, n, d2, rd0, rd1, rd2);
#endif
    leaf_rd_scalar(t, q, position, 0, n, d2, rd0, rd1, rd2);
}

// Moments of the cloud's summed irradiance inside the disk about E(x), each point
// weighted by v = 1 - w (the local term's share): enough for the weighted
// least-squares plane through E(x) and its residual, in one pass.
struct DiskMoments {
    double v = 0.0;         // sum v
    double d1[3] = {};      // sum v d, d = p - x
    double dd[6] = {};      // sum v d d^T (xx, xy, xz, yy, yz, zz)
    double de[3] = {};      // sum v d (e - e_x)
    double e1 = 0.0;        // sum v (e - e_x)
    double ee = 0.0;        // sum v (e - e_x)^2

    void add(const double d[3], double de_x, double weight) {
        v += weight;
        e1 += weight * de_x;
        for (int a = 0; a < 3; ++a) d1[a] += weight * d[a];
        dd[0] += weight * d[0] * d[0];
        dd[1] += weight * d[0] * d[1];
        dd[2] += weight * d[0] * d[2];
        dd[3] += weight * d[1] * d[1];
        dd[4] += weight * d[1] * d[2];
        dd[5] += weight * d[2] * d[2];
        for (int a = 0; a < 3; ++a) de[a] += weight * d[a] * de_x;
        ee += weight * de_x * de_x;
    }

    // The best plane g.d through E(x) (g, per unit length, summed over channels) and the RMS
    // residual about it: a gradient integrates to zero over the disk, so only what is left can
    // change the local term. mean: the residual's weighted mean, what of it does not cancel.
    double fit(double g[3], double &mean) const {
        g[0] = g[1] = g[2] = 0.0;
        mean = 0.0;
        if (!(v > 0.0)) return 0.0;
        mean = e1 / v;
        const double plain = std::sqrt(std::max(ee, 0.0) / v);
        // a small ridge keeps the solve finite on a flat disk, where d_z = 0
        const double ridge = 1e-9 * (dd[0] + dd[3] + dd[5]) + 1e-300;
        const double a00 = dd[0] + ridge, a01 = dd[1], a02 = dd[2], a11 = dd[3] + ridge, a12 = dd[4],
                     a22 = dd[5] + ridge;
        // Cholesky of the symmetric positive definite 3x3
        const double l00 = std::sqrt(a00);
        const double l10 = a01 / l00, l20 = a02 / l00;
        const double t11 = a11 - l10 * l10;
        if (!(t11 > 0.0)) return plain;
        const double l11 = std::sqrt(t11);
        const double l21 = (a12 - l20 * l10) / l11;
        const double t22 = a22 - l20 * l20 - l21 * l21;
        if (!(t22 > 0.0)) return plain;
        const double l22 = std::sqrt(t22);
        // L y = b, then L^T g = y; the explained part b^T A^-1 b = |y|^2
        const double y0 = de[0] / l00;
        const double y1 = (de[1] - l10 * y0) / l11;
        const double y2 = (de[2] - l20 * y0 - l21 * y1) / l22;
        g[2] = y2 / l22;
        g[1] = (y1 - l21 * g[2]) / l11;
        g[0] = (y0 - l10 * g[1] - l20 * g[2]) / l00;
        mean = (e1 - g[0] * d1[0] - g[1] * d1[1] - g[2] * d1[2]) / v;
        const double rss = ee - (y0 * y0 + y1 * y1 + y2 * y2);
        return std::sqrt(std::max(rss, 0.0) / v);
    }
};

// Solve (a + ridge) x = b for the symmetric positive semi-definite 3x3 a (xx, xy, xz, yy, yz, zz);
// the ridge keeps a flat (rank-2) a solvable, with x's component off its plane ~ 0.
void solve_spd3(const double a[6], const double b[3], double x[3]) {
    x[0] = x[1] = x[2] = 0.0;
    const double ridge = 1e-9 * (a[0] + a[3] + a[5]) + 1e-300;
    const double l00 = std::sqrt(a[0] + ridge);
    const double l10 = a[1] / l00, l20 = a[2] / l00;
    const double t11 = a[3] + ridge - l10 * l10;
    if (!(t11 > 0.0)) return;
    const double l11 = std::sqrt(t11);
    const double l21 = (a[4] - l20 * l10) / l11;
    const double t22 = a[5] + ridge - l20 * l20 - l21 * l21;
    if (!(t22 > 0.0)) return;
    const double l22 = std::sqrt(t22);
    const double y0 = b[0] / l00, y1 = (b[1] - l10 * y0) / l11, y2 = (b[2] - l20 * y0 - l21 * y1) / l22;
    x[2] = y2 / l22;
    x[1] = (y1 - l21 * x[2]) / l11;
    x[0] = (y0 - l10 * x[1] - l20 * x[2]) / l00;
}

// The local term's curvature (IntegratorSettings::curvature), per candidate and channel: the sums, over the
// cloud inside the disk, weights u = (1 - w) Rd A (the local term's own: light where Rd is negligible does
// not steer the fit), of the least-squares fit E - E(x) ~ b + g.t + c r^2 (t: the
// offset in the tangent plane, r the distance: on a sphere under a distant light the fit is exact, b = 0 and
// c = -E(x) / 2R^2), and q, the cloud's sum of (1 - w) Rd A r^2: the local term is then off by about c q. The
// offset b keeps c clear of a difference between the cloud's light and E(x) (sampled lights' noise in E(x)).
struct CurvatureSums {
    double u = 0.0;     // sum u
    double t1[3] = {};  // sum u t
    double r1 = 0.0;    // sum u r^2
    double e1 = 0.0;    // sum u (E - E(x))
    double tt[6] = {};  // sum u t t^T (xx, xy, xz, yy, yz, zz)
    double tr[3] = {};  // sum u t r^2
    double rr = 0.0;    // sum u r^4
    double te[3] = {};  // sum u t (E - E(x))
    double re = 0.0;    // sum u r^2 (E - E(x))
    double q = 0.0;     // sum (1 - w) Rd A r^2
    // the least and the largest E - E(x) of the points inside the disk
    double lo = std::numeric_limits<double>::infinity(), hi = -std::numeric_limits<double>::infinity();

    // c of the fit (the offset eliminated by centring the sums, the gradient by the Schur complement); 0
    // where r^2 is not told apart from the plane (too few points)
    double coefficient() const {
        if (!(u > 0.0)) return 0.0;
        // the sums about their weighted means
        const double k = 1.0 / u;
        const double a[6] = {tt[0] - k * t1[0] * t1[0], tt[1] - k * t1[0] * t1[1], tt[2] - k * t1[0] * t1[2],
                             tt[3] - k * t1[1] * t1[1], tt[4] - k * t1[1] * t1[2], tt[5] - k * t1[2] * t1[2]};
        double br[3], be[3];
        for (int x = 0; x < 3; ++x) {
            br[x] = tr[x] - k * t1[x] * r1;
            be[x] = te[x] - k * t1[x] * e1;
        }
        const double rr_c = rr - k * r1 * r1, re_c = re - k * r1 * e1;
        double xe[3], xr[3];
        solve_spd3(a, be, xe);
        solve_spd3(a, br, xr);
        const double den = rr_c - (br[0] * xr[0] + br[1] * xr[1] + br[2] * xr[2]);
        if (!(rr_c > 0.0) || !(den > 1e-6 * rr)) return 0.0;
        return (re_c - (br[0] * xe[0] + br[1] * xe[1] + br[2] * xe[2])) / den;
    }
    // the local term's error that the fit predicts, c q, within what the light inside the disk allows:
    // Int wbar Rd (E - E(x)) dA lies between the least and the largest E - E(x) times T(alpha), t_alpha
    double correction(double t_alpha) const {
        if (!(q > 0.0) || !(hi >= lo)) return 0.0;
        return std::clamp(coefficient() * q, lo * t_alpha, hi * t_alpha);
    }
};

// Per query, the candidate radii of each channel and what the traversal gathers inside the largest
// disk to choose among them afterwards (AlphaRule::Channel; AlphaRule::Scale has one candidate).
struct Candidates {
    int n = 1;
    double open = 0.0;                   // the largest radius: nodes reaching into it are opened
    double alpha[kMaxCandidates][3] = {};
    double inner[kMaxCandidates][3] = {};  // sum of w Rd E A over the points inside the largest disk
    // the cloud's estimate of the local term's constant-E error: sum of (1 - w) Rd A (E - E(x)), and
    // sum of (1 - w) Rd A d_t, to remove the tangent gradient's share once it is known
    double s0[kMaxCandidates][3] = {};
    double s1[kMaxCandidates][3][3] = {};
    // sum of (1 - w) A: how much of the disk the cloud covers (less than all where it reaches off the surface)
    double cover[kMaxCandidates][3] = {};
    // per candidate, the radius of its largest channel's disk
    double reach[kMaxCandidates] = {};
    // per candidate and channel, the local term's curvature (IntegratorSettings::curvature > 0)
    CurvatureSums curvature[kMaxCandidates][3];
    // over the chosen candidate's largest channel's disk (DiskPoints::moments): the spread and the
    // moments of Results
    double spread = 0.0;
    DiskMoments moments;
    // the tangent gradient's least-squares fit, weights u = 1 - w(r / open): sum u d_t d_t^T, sum u d_t (E - E(x))
    double fa[6] = {};
    double fb[3][3] = {};
};

// Four doubles side by side (Lanes): the per-point loops over the points inside the disk add four
// points at a time into four partial sums each. One source serves both builds of those loops: the
// AVX2 one (one ymm register per Lanes; the compiler may fuse multiply-adds), chosen at run time,
// and the baseline x86-64 one (two SSE2 registers), which adds in the same order.
#if defined(__GNUC__) || defined(__clang__)
#define POINTSSS_LANES_INLINE inline __attribute__((always_inline))
#define POINTSSS_BODY_INLINE __attribute__((always_inline))
#pragma GCC diagnostic push
// the lane helpers are always inlined: no call passes a 32-byte vector
#pragma GCC diagnostic ignored "-Wpsabi"
using Lanes = double __attribute__((vector_size(32)));
using LaneMask = long long __attribute__((vector_size(32)));
POINTSSS_LANES_INLINE Lanes lanes_load(const double *p) {
    Lanes v;
    __builtin_memcpy(&v, p, sizeof v);
    return v;
}
POINTSSS_LANES_INLINE void lanes_store(double *p, Lanes v) { __builtin_memcpy(p, &v, sizeof v); }
POINTSSS_LANES_INLINE Lanes lanes_splat(double x) { return Lanes{x, x, x, x}; }
POINTSSS_LANES_INLINE LaneMask lanes_less(Lanes a, Lanes b) { return a < b; }
POINTSSS_LANES_INLINE Lanes lanes_select(LaneMask m, Lanes a, Lanes b) {
    return (Lanes)(((LaneMask)a & m) | ((LaneMask)b & ~m));
}
// lanes [0, k) set
POINTSSS_LANES_INLINE LaneMask lanes_first(size_t k) {
    const long long kk = (long long)k;
    return LaneMask{0, 1, 2, 3} < LaneMask{kk, kk, kk, kk};
}
POINTSSS_LANES_INLINE LaneMask lanes_and(LaneMask a, LaneMask b) { return a & b; }
POINTSSS_LANES_INLINE double lanes_sum(Lanes v) { return (v[0] + v[1]) + (v[2] + v[3]); }
POINTSSS_LANES_INLINE double lanes_lowest(Lanes v) { return std::min(std::min(v[0], v[1]), std::min(v[2], v[3])); }
POINTSSS_LANES_INLINE double lanes_highest(Lanes v) { return std::max(std::max(v[0], v[1]), std::max(v[2], v[3])); }
#else
#define POINTSSS_LANES_INLINE inline
#define POINTSSS_BODY_INLINE
struct Lanes {
    double v[4];
};
struct LaneMask {
    bool m[4];
};
#define POINTSSS_LANES_OP(op)                                                                        \
    inline Lanes operator op(Lanes a, Lanes b) {                                                     \
        return Lanes{{a.v[0] op b.v[0], a.v[1] op b.v[1], a.v[2] op b.v[2], a.v[3] op b.v[3]}};      \
    }                                                                                                \
    inline Lanes &operator op##=(Lanes &a, Lanes b) { return a = a op b; }
POINTSSS_LANES_OP(+)
POINTSSS_LANES_OP(-)
POINTSSS_LANES_OP(*)
POINTSSS_LANES_OP(/)
#undef POINTSSS_LANES_OP
inline Lanes lanes_load(const double *p) { return Lanes{{p[0], p[1], p[2], p[3]}}; }
inline void lanes_store(double *p, Lanes v) { std::memcpy(p, v.v, sizeof v.v); }
inline Lanes lanes_splat(double x) { return Lanes{{x, x, x, x}}; }
inline LaneMask lanes_less(Lanes a, Lanes b) {
    return LaneMask{{a.v[0] < b.v[0], a.v[1] < b.v[1], a.v[2] < b.v[2], a.v[3] < b.v[3]}};
}
inline Lanes lanes_select(LaneMask m, Lanes a, Lanes b) {
    return Lanes{{m.m[0] ? a.v[0] : b.v[0], m.m[1] ? a.v[1] : b.v[1], m.m[2] ? a.v[2] : b.v[2], m.m[3] ? a.v[3] : b.v[3]}};
}
inline LaneMask lanes_first(size_t k) { return LaneMask{{0 < k, 1 < k, 2 < k, 3 < k}}; }
inline LaneMask lanes_and(LaneMask a, LaneMask b) {
    return LaneMask{{a.m[0] && b.m[0], a.m[1] && b.m[1], a.m[2] && b.m[2], a.m[3] && b.m[3]}};
}
inline double lanes_sum(Lanes v) { return (v.v[0] + v.v[1]) + (v.v[2] + v.v[3]); }
inline double lanes_lowest(Lanes v) { return std::min(std::min(v.v[0], v.v[1]), std::min(v.v[2], v.v[3])); }
inline double lanes_highest(Lanes v) { return std::max(std::max(v.v[0], v.v[1]), std::max(v.v[2], v.v[3])); }
#endif
POINTSSS_LANES_INLINE Lanes lanes_min(Lanes a, Lanes b) { return lanes_select(lanes_less(a, b), a, b); }
POINTSSS_LANES_INLINE Lanes lanes_max(Lanes a, Lanes b) { return lanes_select(lanes_less(b, a), a, b); }
POINTSSS_LANES_INLINE Lanes lanes_abs(Lanes a) { return lanes_max(a, lanes_splat(0.0) - a); }
// acc (xx, xy, xz, yy, yz, zz) += the upper triangle of a b^T, a moment matrix's sum
POINTSSS_LANES_INLINE void lanes_add_upper(Lanes acc[6], const Lanes a[3], const Lanes b[3]) {
    acc[0] += a[0] * b[0];
    acc[1] += a[0] * b[1];
    acc[2] += a[0] * b[2];
    acc[3] += a[1] * b[1];
    acc[4] += a[1] * b[2];
    acc[5] += a[2] * b[2];
}

// weight_value(W, t), W known at compile time, four at a time: t clamped to [0, 1] gives its 0 and 1 exactly
template <Weight W>
POINTSSS_LANES_INLINE Lanes lanes_weight(Lanes t) {
    const Lanes zero = lanes_splat(0.0), one = lanes_splat(1.0);
    if constexpr (W == Weight::None) return lanes_select(lanes_less(t, one), zero, one);
    const Lanes c = lanes_min(lanes_max(t, zero), one);
    if constexpr (W == Weight::Smoothstep) return c * c * (lanes_splat(3.0) - lanes_splat(2.0) * c);
    else return c * c * c * (c * (lanes_splat(6.0) * c - lanes_splat(15.0)) + lanes_splat(10.0));
}

inline size_t round_up4(size_t n) { return (n + 3) & ~size_t(3); }

// The cloud points inside the largest disk (structure of arrays, one array per field), gathered in
// traversal order: the sums of the largest radius run over them as they are. For the query's smaller
// candidate radii the points inside the second largest are copied (compact) in order from the innermost
// radius outwards, so that the points inside any of those radii are a prefix of that copy. Every sum
// runs over contiguous memory, four points at a time, without a test per point. Every array holds zeros
// past its last point up to a multiple of four.
struct DiskPoints {
    // the fields pushed per point: squared distance, area, irradiance (3), offset p - x (3), Rd (3),
    // and the point's Rd (3: its own-disk mean inside it)
    enum : int { kD2 = kDiskD2, kA = kDiskA, kE = kDiskE, kD = kDiskD, kRd = kDiskRd, kRp = kDiskRp, kPushed = kDiskPushed };
    // computed afterwards: the distance, the offset in the query's tangent plane (3), and the weights of
    // the radius being summed (one array for both views)
    enum : int { kR = kPushed, kT = kPushed + 1, kW = kPushed + 4, kFields = kPushed + 5 };
    static constexpr int kMaxRadii = 3 * kMaxCandidates + 1;

    // one array per field (each under malloc's threshold for fresh pages: a Traversal lives for one block
    // of queries), 8 doubles longer than the capacity, so that consecutive arrays do not start at the
    // same place of the cache (a power-of-two distance would put every field of a point into one set)
    std::vector<double> pushed[kFields], compacted[kFields - 1];
    double *field[kPushed] = {};  // pushed's arrays
    std::vector<uint8_t> bin;     // per point: how many of the radii it lies inside
    std::vector<uint32_t> slot, place;  // the copy's points: where from, where to
    size_t n = 0, cap = 0;
    // the two views' fields (0: all the points in traversal order; 1: the copy) and their lengths
    double *col[2][kFields] = {};
    size_t count[2] = {};
    // the query's radii, largest first, and how many points lie inside each
    int n_radii = 0;
    double radii[kMaxRadii] = {};
    size_t prefix[kMaxRadii] = {};

    void clear() {
        n = 0;
        n_radii = 0;
    }
    // room for k more points (and the zeros past them)
    void reserve(size_t k) {
        while (n + k + 4 > cap) grow();
    }
    void push(const double q[3], const float *position, double area, const float *irradiance, double dist2,
              const double rd_p[3], const double rp_p[3]) {
        if (n + 4 > cap) grow();
        field[kD2][n] = dist2;
        field[kA][n] = area;
        for (int c = 0; c < 3; ++c) {
            field[kE + c][n] = double(irradiance[c]);
            field[kD + c][n] = double(position[c]) - q[c];
            field[kRd + c][n] = rd_p[c];
            field[kRp + c][n] = rp_p[c];
        }
        ++n;
    }
    void grow() {
        cap = std::max<size_t>(256, 2 * cap);
        for (auto &v : pushed) v.resize(cap + 8);
        for (auto &v : compacted) v.resize(cap + 8);
        for (int f = 0; f < kPushed; ++f) field[f] = pushed[f].data();
        bin.resize(cap);
        slot.resize(cap);
        place.resize(cap);
    }
    // The view and the number of its first points that lie inside radius ac (one of radii; else all)
    int view_of(double ac, size_t &m) const {
        for (int k = 1; k < n_radii; ++k)
            if (radii[k] == ac) {
                m = prefix[k];
                return 1;
            }
        m = n;
        return 0;
    }
    // The query's radii r (m of them, distinct, largest first; every point lies inside the first), and
    // view 0: the points as pushed
    void set_radii(const double *r, int m) {
        if (cap == 0) grow();
        n_radii = m;
        for (int k = 0; k < m; ++k) radii[k] = r[k];
        for (int f = 0; f < kFields; ++f) col[0][f] = pushed[f].data();
        count[0] = n;
        prefix[0] = n;
        for (int f = 0; f < kFields; ++f)
            for (size_t i = n; i < round_up4(n); ++i) col[0][f][i] = 0.0;
    }
    // View 1 (m > 1): the points inside the second radius, those inside all the radii first, then those
    // inside all but the last, ...; within each band in traversal order. Copies every field but kW
    // (view 0's kR and kT as they are now).
    void compact() {
        const int m = n_radii;
        if (m < 2) return;
        double r2[kMaxRadii];
        for (int k = 0; k < m; ++k) r2[k] = radii[k] * radii[k];
        const double *d2 = field[kD2];
        // the points inside the second radius, in order
        size_t inside = 0;
        for (size_t i = 0; i < n; ++i) {
            slot[inside] = uint32_t(i);
            inside += d2[i] < r2[1] ? 1 : 0;
        }
        // how many of the radii each lies inside, and the bands' sizes
        size_t band[kMaxRadii + 1] = {};
        for (size_t t = 0; t < inside; ++t) {
            const double x = d2[slot[t]];
            int b = 2;
            for (int k = 2; k < m; ++k) b += x < r2[k] ? 1 : 0;
            bin[t] = uint8_t(b);
            ++band[b];
        }
        // band b (inside b radii) starts after the bands inside more; radius k's points: the bands b > k
        size_t start[kMaxRadii + 1];
        start[m] = 0;
        for (int b = m - 1; b >= 1; --b) start[b] = start[b + 1] + band[b + 1];
        for (int k = 1; k < m; ++k) prefix[k] = start[k];
        for (size_t t = 0; t < inside; ++t) place[t] = uint32_t(start[bin[t]]++);
        for (int f = 0; f < kFields - 1; ++f) {
            const double *src = col[0][f];
            double *dst = compacted[f].data();
            for (size_t t = 0; t < inside; ++t) dst[place[t]] = src[slot[t]];
            for (size_t t = inside; t < round_up4(inside); ++t) dst[t] = 0.0;
            col[1][f] = dst;
        }
        col[1][kW] = col[0][kW];
        count[1] = inside;
    }
};

// Lanes i..i+3 of the loops below: body(i, mask) for every full group of four, then the last,
// partial one with its lanes past n masked off (their inputs are the zeros past the last point,
// or points outside the radius: the body selects its terms to 0 there)
template <class Body>
POINTSSS_LANES_INLINE void for_lanes(size_t begin, size_t end, Body &&body) {
    size_t i = begin;
    for (; i + 4 <= end; i += 4) body(i, std::false_type{}, lanes_first(4));
    if (i < end) body(i, std::true_type{}, lanes_first(end - i));
}
template <class Body>
POINTSSS_LANES_INLINE void for_lanes(size_t n, Body &&body) {
    for_lanes(0, n, std::forward<Body>(body));
}

// The tangent gradient's fit (AlphaRule::Channel) over all the points, weights u = 1 - w(r / open), and
// the offsets in the tangent plane (normal: the query's, or null: the offsets as they are) into kT
template <Weight W>
POINTSSS_LANES_INLINE void tangent_fit_lanes(double *const *col, size_t n, Candidates &cd, const float *normal,
                                             const float *ex) {
    const double *dx = col[DiskPoints::kD], *dy = col[DiskPoints::kD + 1], *dz = col[DiskPoints::kD + 2];
    const double *r = col[DiskPoints::kR];
    const double *e[3] = {col[DiskPoints::kE], col[DiskPoints::kE + 1], col[DiskPoints::kE + 2]};
    double *t[3] = {col[DiskPoints::kT], col[DiskPoints::kT + 1], col[DiskPoints::kT + 2]};
    const Lanes n0 = lanes_splat(normal ? double(normal[0]) : 0.0), n1 = lanes_splat(normal ? double(normal[1]) : 0.0),
                n2 = lanes_splat(normal ? double(normal[2]) : 0.0);
    const Lanes radius = lanes_splat(cd.open), one = lanes_splat(1.0), zero = lanes_splat(0.0);
    const Lanes exc[3] = {lanes_splat(double(ex[0])), lanes_splat(double(ex[1])), lanes_splat(double(ex[2]))};
    Lanes fa[6], fb[3][3];
    for (auto &v : fa) v = zero;
    for (auto &row : fb)
        for (auto &v : row) v = zero;
    for_lanes(n, [&](size_t i, auto masked, LaneMask valid) POINTSSS_BODY_INLINE {
        Lanes u = one - lanes_weight<W>(lanes_load(&r[i]) / radius);
        if constexpr (decltype(masked)::value) u = lanes_select(valid, u, zero);
        const Lanes d0 = lanes_load(&dx[i]), d1 = lanes_load(&dy[i]), d2 = lanes_load(&dz[i]);
        // on a curved surface the offset along the normal grows as r^2 and would absorb the
        // irradiance's curvature into the gradient
        const Lanes dn = d0 * n0 + d1 * n1 + d2 * n2;
        const Lanes tt[3] = {d0 - dn * n0, d1 - dn * n1, d2 - dn * n2};
        for (int x = 0; x < 3; ++x) lanes_store(&t[x][i], tt[x]);
        const Lanes ut[3] = {u * tt[0], u * tt[1], u * tt[2]};
        lanes_add_upper(fa, ut, tt);
        for (int c = 0; c < 3; ++c) {
            const Lanes de = lanes_load(&e[c][i]) - exc[c];
            for (int x = 0; x < 3; ++x) fb[c][x] += ut[x] * de;
        }
    });
    for (int x = 0; x < 6; ++x) cd.fa[x] += lanes_sum(fa[x]);
    for (int c = 0; c < 3; ++c)
        for (int x = 0; x < 3; ++x) cd.fb[c][x] += lanes_sum(fb[c][x]);
}

// The weights w(r / ac) of the first m points (those inside radius ac) into kW; returns their sum of
// (1 - w) A (Candidates::cover)
template <Weight W>
POINTSSS_LANES_INLINE double fill_weights_lanes(double *const *col, size_t m, double ac) {
    const double *r = col[DiskPoints::kR], *a = col[DiskPoints::kA];
    double *w = col[DiskPoints::kW];
    const Lanes radius = lanes_splat(ac), one = lanes_splat(1.0), zero = lanes_splat(0.0);
    Lanes cover = zero;
    for_lanes(m, [&](size_t i, auto masked, LaneMask valid) POINTSSS_BODY_INLINE {
        const Lanes wi = lanes_weight<W>(lanes_load(&r[i]) / radius);
        lanes_store(&w[i], wi);
        Lanes v = (one - wi) * lanes_load(&a[i]);
        if constexpr (decltype(masked)::value) v = lanes_select(valid, v, zero);
        cover += v;
    });
    return lanes_sum(cover);
}

// Candidate j's sums of channel c over the first m points (inside its radius, weights in kW; outside,
// w = 1: counted in the point sum): what the weight takes back from the point sum (inner), and with
// errors (AlphaRule::Channel) the local term's error estimate, with curvature its curvature sums.
template <bool errors, bool curvature>
POINTSSS_LANES_INLINE void channel_sums_lanes(double *const *col, size_t m, Candidates &cd, int j, int c,
                                              double ex_c) {
    const double *w = col[DiskPoints::kW], *a = col[DiskPoints::kA], *d2 = col[DiskPoints::kD2];
    const double *e = col[DiskPoints::kE + c], *rd = col[DiskPoints::kRd + c], *rp = col[DiskPoints::kRp + c];
    const double *t[3] = {col[DiskPoints::kT], col[DiskPoints::kT + 1], col[DiskPoints::kT + 2]};
    const Lanes zero = lanes_splat(0.0), one = lanes_splat(1.0), exl = lanes_splat(ex_c);
    const Lanes inf = lanes_splat(std::numeric_limits<double>::infinity());
    // s0 and s1 of the error estimate are the curvature's e1 and t1 (the same weights)
    Lanes inner = zero, u1 = zero, r1 = zero, e1 = zero, t1[3] = {zero, zero, zero}, tt[6], tr[3] = {zero, zero, zero},
          te[3] = {zero, zero, zero}, rr = zero, re = zero, lo = inf, hi = zero - inf;
    for (auto &v : tt) v = zero;
    // the weights u = (1 - w) Rd A of the local term's error, 0 past the last point
    auto weights = [&](size_t i, auto masked, LaneMask valid) POINTSSS_BODY_INLINE {
        Lanes u = (one - lanes_load(&w[i])) * lanes_load(&rd[i]) * lanes_load(&a[i]);
        if constexpr (decltype(masked)::value) u = lanes_select(valid, u, zero);
        return u;
    };
    // what the weight takes back from the point sum, and the sums of the error estimate: inner, e1, t1;
    // with curvature also u1, r1, rr, re, lo and hi
    auto first = [&](size_t i, auto masked, LaneMask valid) POINTSSS_BODY_INLINE {
        const Lanes ei = lanes_load(&e[i]);
        Lanes in = (lanes_load(&w[i]) * lanes_load(&rd[i]) - lanes_load(&rp[i])) * ei * lanes_load(&a[i]);
        if constexpr (decltype(masked)::value) in = lanes_select(valid, in, zero);
        inner += in;
        if constexpr (errors) {
            const Lanes u = weights(i, masked, valid), de = ei - exl;
            e1 += u * de;
            for (int x = 0; x < 3; ++x) t1[x] += u * lanes_load(&t[x][i]);
            if constexpr (curvature) {
                const Lanes r2 = lanes_load(&d2[i]), ur2 = u * r2;
                Lanes de_lo = de, de_hi = de;
                if constexpr (decltype(masked)::value) {
                    de_lo = lanes_select(valid, de, inf);
                    de_hi = lanes_select(valid, de, zero - inf);
                }
                lo = lanes_min(lo, de_lo);
                hi = lanes_max(hi, de_hi);
                u1 += u;
                r1 += ur2;
                rr += ur2 * r2;
                re += ur2 * de;
            }
        }
    };
    // the curvature's sums over the tangent offsets: tt, tr, te
    auto second = [&](size_t i, auto masked, LaneMask valid) POINTSSS_BODY_INLINE {
        const Lanes u = weights(i, masked, valid), de = lanes_load(&e[i]) - exl, r2 = lanes_load(&d2[i]);
        const Lanes t0 = lanes_load(&t[0][i]), t1i = lanes_load(&t[1][i]), t2 = lanes_load(&t[2][i]);
        const Lanes ut0 = u * t0, ut1 = u * t1i, ut2 = u * t2;
        const Lanes ti[3] = {t0, t1i, t2}, uti[3] = {ut0, ut1, ut2};
        lanes_add_upper(tt, uti, ti);
        tr[0] += ut0 * r2;
        tr[1] += ut1 * r2;
        tr[2] += ut2 * r2;
        te[0] += ut0 * de;
        te[1] += ut1 * de;
        te[2] += ut2 * de;
    };
    if constexpr (curvature) {
        // two passes of fewer partial sums each (one pass's would not fit the registers), block by block
        // so that the second reads what the first brought into the cache
        constexpr size_t kBlock = 256;
        for (size_t b = 0; b < m; b += kBlock) {
            const size_t end = std::min(m, b + kBlock);
            for_lanes(b, end, first);
            for_lanes(b, end, second);
        }
    } else {
        for_lanes(m, first);
    }
    cd.inner[j][c] += lanes_sum(inner);
    if constexpr (errors) {
        cd.s0[j][c] += lanes_sum(e1);
        for (int x = 0; x < 3; ++x) cd.s1[j][c][x] += lanes_sum(t1[x]);
    }
    if constexpr (curvature) {
        CurvatureSums &cs = cd.curvature[j][c];
        cs.u += lanes_sum(u1);
        cs.r1 += lanes_sum(r1);
        cs.q += lanes_sum(r1);  // sum (1 - w) Rd A r^2: the same sum
        cs.e1 += lanes_sum(e1);
        for (int x = 0; x < 6; ++x) cs.tt[x] += lanes_sum(tt[x]);
        for (int x = 0; x < 3; ++x) {
            cs.t1[x] += lanes_sum(t1[x]);
            cs.tr[x] += lanes_sum(tr[x]);
            cs.te[x] += lanes_sum(te[x]);
        }
        cs.rr += lanes_sum(rr);
        cs.re += lanes_sum(re);
        cs.lo = std::min(cs.lo, lanes_lowest(lo));
        cs.hi = std::max(cs.hi, lanes_highest(hi));
    }
}

// The candidates' sums over the points inside the largest disk (Traversal::candidate_sums): every
// distinct radius once, over the channels of each candidate that share it.
template <Weight W>
POINTSSS_LANES_INLINE void disk_sums_lanes(DiskPoints &dp, Candidates &cd, const float *normal, const float *ex,
                                           bool curvature, bool distances) {
    // the radii, largest first
    double radii[DiskPoints::kMaxRadii];
    int m = 0;
    radii[m++] = cd.open;
    for (int j = 0; j < cd.n; ++j)
        for (int c = 0; c < 3; ++c)
            if (std::find(radii, radii + m, cd.alpha[j][c]) == radii + m) radii[m++] = cd.alpha[j][c];
    std::sort(radii, radii + m, std::greater<double>());
    dp.set_radii(radii, m);
    double *const *all = dp.col[0];
    const double *d2 = all[DiskPoints::kD2];
    double *r = all[DiskPoints::kR];
    if (!distances)
        for (size_t i = 0; i < dp.n; ++i) r[i] = std::sqrt(d2[i]);
    const bool errors = cd.n > 1;
    if (errors) tangent_fit_lanes<W>(all, dp.n, cd, normal, ex);
    dp.compact();
    for (int j = 0; j < cd.n; ++j) {
        const double *alpha = cd.alpha[j];
        bool done[3] = {false, false, false};
        for (int c = 0; c < 3; ++c) {
            if (done[c]) continue;
            size_t inside = 0;
            double *const *col = dp.col[dp.view_of(alpha[c], inside)];
            const double cover = fill_weights_lanes<W>(col, inside, alpha[c]);
            for (int c2 = c; c2 < 3; ++c2) {
                if (done[c2] || alpha[c2] != alpha[c]) continue;
                done[c2] = true;
                if (!errors) channel_sums_lanes<false, false>(col, inside, cd, j, c2, double(ex[c2]));
                else if (curvature) channel_sums_lanes<true, true>(col, inside, cd, j, c2, double(ex[c2]));
                else channel_sums_lanes<true, false>(col, inside, cd, j, c2, double(ex[c2]));
                if (errors) cd.cover[j][c2] += cover;
            }
        }
    }
}

// The spread and the moments (Traversal::moments) over the points inside radius sqrt(reach2), weights
// 1 - w(r / reach)
template <Weight W>
POINTSSS_LANES_INLINE void disk_moments_lanes(const DiskPoints &dp, double reach2, double reach, const float *ex,
                                              double &spread, DiskMoments &mo) {
    size_t m = dp.n;
    int view = 0;
    for (int k = 1; k < dp.n_radii; ++k)
        if (dp.radii[k] * dp.radii[k] == reach2) {
            m = dp.prefix[k];
            view = 1;
        }
    double *const *col = dp.col[view];
    const double *d2 = col[DiskPoints::kD2], *r = col[DiskPoints::kR];
    const double *e[3] = {col[DiskPoints::kE], col[DiskPoints::kE + 1], col[DiskPoints::kE + 2]};
    const double *d[3] = {col[DiskPoints::kD], col[DiskPoints::kD + 1], col[DiskPoints::kD + 2]};
    const Lanes zero = lanes_splat(0.0), one = lanes_splat(1.0), radius = lanes_splat(reach), r2max = lanes_splat(reach2);
    const Lanes ex_sum = lanes_splat(double(ex[0]) + double(ex[1]) + double(ex[2]));
    Lanes sp = zero, v = zero, e1 = zero, ee = zero, d1[3] = {zero, zero, zero}, dd[6], de[3] = {zero, zero, zero};
    for (auto &x : dd) x = zero;
    for_lanes(m, [&](size_t i, auto, LaneMask valid) POINTSSS_BODY_INLINE {
        // the prefix is the points inside the radius: the test only keeps what is not (none)
        const LaneMask in = lanes_and(valid, lanes_less(lanes_load(&d2[i]), r2max));
        const Lanes wt = lanes_select(in, one - lanes_weight<W>(lanes_load(&r[i]) / radius), zero);
        const Lanes e_sum = lanes_load(&e[0][i]) + lanes_load(&e[1][i]) + lanes_load(&e[2][i]);
        const Lanes dex = e_sum - ex_sum;
        const Lanes top = lanes_max(e_sum, ex_sum);
        const Lanes strays = lanes_select(lanes_and(in, lanes_less(zero, top)), lanes_abs(dex) / top, zero);
        sp = lanes_max(sp, strays);
        const Lanes di[3] = {lanes_load(&d[0][i]), lanes_load(&d[1][i]), lanes_load(&d[2][i])};
        const Lanes wd[3] = {wt * di[0], wt * di[1], wt * di[2]};
        v += wt;
        e1 += wt * dex;
        ee += wt * dex * dex;
        for (int x = 0; x < 3; ++x) {
            d1[x] += wd[x];
            de[x] += wd[x] * dex;
        }
        lanes_add_upper(dd, wd, di);
    });
    spread = std::max(spread, lanes_highest(sp));
    mo.v += lanes_sum(v);
    mo.e1 += lanes_sum(e1);
    mo.ee += lanes_sum(ee);
    for (int x = 0; x < 3; ++x) {
        mo.d1[x] += lanes_sum(d1[x]);
        mo.de[x] += lanes_sum(de[x]);
    }
    for (int x = 0; x < 6; ++x) mo.dd[x] += lanes_sum(dd[x]);
}

// The two builds of the disk loops: AVX2 (with FMA) where the processor has it, else baseline x86-64
// (the same order of additions; multiply-adds not fused). leaf_simd_enabled() off forces the baseline.
#ifdef POINTSSS_LEAF_AVX2
template <Weight W>
__attribute__((target("avx2,fma"))) void disk_sums_avx2(DiskPoints &dp, Candidates &cd, const float *normal,
                                                        const float *ex, bool curvature) {
    // the distances (kR) four at a time
    const double *d2 = dp.field[DiskPoints::kD2];
    double *r = dp.pushed[DiskPoints::kR].data();
    size_t i = 0;
    for (; i + 4 <= dp.n; i += 4) _mm256_storeu_pd(&r[i], _mm256_sqrt_pd(_mm256_loadu_pd(&d2[i])));
    for (; i < dp.n; ++i) r[i] = std::sqrt(d2[i]);
    disk_sums_lanes<W>(dp, cd, normal, ex, curvature, true);
    _mm256_zeroupper();  // back to SSE code (see leaf_rd_avx2)
}
template <Weight W>
__attribute__((target("avx2,fma"))) void disk_moments_avx2(const DiskPoints &dp, double reach2, double reach,
                                                           const float *ex, double &spread, DiskMoments &mo) {
    disk_moments_lanes<W>(dp, reach2, reach, ex, spread, mo);
    _mm256_zeroupper();
}
#endif
template <Weight W>
void disk_sums_baseline(DiskPoints &dp, Candidates &cd, const float *normal, const float *ex, bool curvature) {
    disk_sums_lanes<W>(dp, cd, normal, ex, curvature, false);
}
template <Weight W>
void disk_moments_baseline(const DiskPoints &dp, double reach2, double reach, const float *ex, double &spread,
                           DiskMoments &mo) {
    disk_moments_lanes<W>(dp, reach2, reach, ex, spread, mo);
}

inline bool disk_avx2() {
#ifdef POINTSSS_LEAF_AVX2
    static const bool avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
    return avx2 && leaf_simd_enabled();
#else
    return false;
#endif
}

template <Weight W>
void disk_sums_of(DiskPoints &dp, Candidates &cd, const float *normal, const float *ex, bool curvature) {
#ifdef POINTSSS_LEAF_AVX2
    if (disk_avx2()) return disk_sums_avx2<W>(dp, cd, normal, ex, curvature);
#endif
    disk_sums_baseline<W>(dp, cd, normal, ex, curvature);
}

void disk_sums(Weight w, DiskPoints &dp, Candidates &cd, const float *normal, const float *ex, bool curvature) {
    switch (w) {
        case Weight::Smoothstep: return disk_sums_of<Weight::Smoothstep>(dp, cd, normal, ex, curvature);
        case Weight::Smootherstep: return disk_sums_of<Weight::Smootherstep>(dp, cd, normal, ex, curvature);
        default: return disk_sums_of<Weight::None>(dp, cd, normal, ex, curvature);
    }
}

template <Weight W>
void disk_moments_of(const DiskPoints &dp, double reach2, double reach, const float *ex, double &spread,
                     DiskMoments &mo) {
#ifdef POINTSSS_LEAF_AVX2
    if (disk_avx2()) return disk_moments_avx2<W>(dp, reach2, reach, ex, spread, mo);
#endif
    disk_moments_baseline<W>(dp, reach2, reach, ex, spread, mo);
}

void disk_moments(Weight w, const DiskPoints &dp, double reach2, double reach, const float *ex, double &spread,
                  DiskMoments &mo) {
    switch (w) {
        case Weight::Smoothstep: return disk_moments_of<Weight::Smoothstep>(dp, reach2, reach, ex, spread, mo);
        case Weight::Smootherstep: return disk_moments_of<Weight::Smootherstep>(dp, reach2, reach, ex, spread, mo);
        default: return disk_moments_of<Weight::None>(dp, reach2, reach, ex, spread, mo);
    }
}
#if defined(__GNUC__) || defined(__clang__)
#pragma GCC diagnostic pop
#endif

// The tree's node ids as the traversals number them: top nodes 0 .. top_count - 1, then each present chunk's
// nodes at top_count + slot * 2^(depth+1) + local, so that slot and local index come from a shift and a mask.
struct NodeIds {
    int64_t top_count, K, first_leaf;
    int level_bits;  // K + 1 == 1 << level_bits
    explicit NodeIds(const PointTree &tree)
        : top_count(2 * tree.top_leaves - 1), K(tree.nodes_per_chunk), first_leaf((int64_t(1) << tree.depth) - 1),
          level_bits(tree.depth + 1) {}
    bool is_top(int64_t id) const { return id < top_count; }
    // the arrays that hold node id, and its index in them
    const NodeArrays &arrays(const PointTree &tree, int64_t id, int64_t &j) const {
        if (id < top_count) {
            j = id;
            return tree.top;
        }
        const int64_t gj = id - top_count;
        j = (gj >> level_bits) * K + (gj & K);
        return tree.nodes;
    }
    // a chunk's leaf (not a top node)
    bool is_leaf(int64_t id) const { return id >= top_count && ((id - top_count) & K) >= first_leaf; }
};

enum class Opened { Children, Missing, Leaf };

// Opens node id: pushes its admissible children (a top leaf: its chunk's root) and says Children; a top leaf
// whose chunk is absent: Missing; a chunk's leaf: Leaf, its points [b, e).
template <class Admissible, class Push>
inline Opened open_node(const PointTree &tree, const NodeIds &ids, int64_t id, Admissible &&admissible, Push &&push,
                        int64_t &b, int64_t &e) {
    if (ids.is_top(id)) {
        if (id >= tree.top_leaves - 1) {
            const int64_t chunk = id - (tree.top_leaves - 1);
            const int64_t s = chunk < tree.n_chunks ? tree.chunk_slot[chunk] : -1;
            if (s < 0) return Opened::Missing;
            push(ids.top_count + (s << ids.level_bits));
        } else {
            for (int64_t child = 2 * id + 1; child <= 2 * id + 2; ++child)
                if (admissible(tree.top.group[child])) push(child);
        }
        return Opened::Children;
    }
    const int64_t gj = id - ids.top_count;
    const int64_t s = gj >> ids.level_bits, local = gj & ids.K;
    if (local >= ids.first_leaf) {
        const int64_t l = local - ids.first_leaf;
        const int64_t count = tree.chunk_count(tree.slot_chunk[s]);
        b = tree.slot_offset[s] + l * tree.leaf_size;
        e = tree.slot_offset[s] + std::min((l + 1) * tree.leaf_size, count);
        return Opened::Leaf;
    }
    for (int64_t child = 2 * local + 1; child <= 2 * local + 2; ++child)
        if (admissible(tree.nodes.group[s * ids.K + child])) push(ids.top_count + (s << ids.level_bits) + child);
    return Opened::Children;
}

// ProfileT: a Profile, or a per-point profile with the same interface (integrate_varying)
template <class ProfileT>
struct Traversal {
    const PointTree &tree;
    const ProfileT &profile;
    const IntegratorSettings &settings;
    std::vector<int64_t> stack;
    std::vector<double> knn_dist;
    std::vector<int64_t> knn_index;
    DiskPoints disk_points;
    // a leaf's distances and Rd per channel (add_leaf_table)
    std::vector<double> leaf_d2;
    std::vector<double> leaf_rd_c[3];
    // the nodes to start from (a packet's seed, packet_far_field), or null: the root
    const std::vector<int64_t> *seed = nullptr;

    // A node's contribution: its area times its irradiance times the mean of
    // Rd over its points, to second order about the centroid with the points
    // taken as spread uniformly over the box: with F(s) = Rd(sqrt(s)) and
    // d = c - x, mean F ~ F + F' tr(C) + 2 F'' d.C.d, C = diag(extent^2 / 12).
    void add_node(const double q[3], const NodeArrays &na, int64_t j, double d2, double sum[3]) const {
        double f[3], df[3], ddf[3];
        profile.rd_fast_derivatives(d2, f, df, ddf);
        double tr = 0.0, dcd = 0.0;
        for (int a = 0; a < 3; ++a) {
            const double ext = double(na.hi[3 * j + a]) - double(na.lo[3 * j + a]);
            const double var = ext * ext * (1.0 / 12.0);
            const double d = double(na.centroid[3 * j + a]) - q[a];
            tr += var;
            dcd += d * d * var;
        }
        const double area = na.area[j];
        for (int c = 0; c < 3; ++c) {
            // the correction stays a correction: at most the value itself either way
            const double corr = std::max(-f[c], std::min(f[c], df[c] * tr + 2.0 * ddf[c] * dcd));
            sum[c] += (f[c] + corr) * double(na.irradiance[3 * j + c]) * area;
        }
    }

    // The tree's error criterion (TreeCriterion): may node j, bd2 from q to its box, stand for its
    // points? tolerance: per channel, the relative bound; reference: E(x) x total; sum: the global sum so far.
    bool accepts(const double q[3], const NodeArrays &na, int64_t j, double bd2, const double tolerance[3],
                 const double reference[3], const double sum[3]) const {
        const double area = na.area[j];
        // the solid angle guards the geometry in both: alone, the error bound lets many far nodes each
        // take a share of the target, and their errors add up (ketchup's red on a sparse plane)
        if (!(area < settings.max_solid_angle * bd2)) return false;
        if (settings.criterion == TreeCriterion::SolidAngle) return true;
        double near_rd[3], far_rd[3] = {0.0, 0.0, 0.0};
        profile.rd_fast(bd2, near_rd);
        // Rd >= 0 falls with r: Rd(d_near) alone bounds the variation, and where that passes (far
        // nodes) the farthest corner's Rd is not looked up
        bool loose = true;
        for (int c = 0; c < 3 && loose; ++c)
            loose = profile.is_local(c) ||
                    near_rd[c] * area * double(na.irradiance[3 * j + c]) <= tolerance[c] * std::max(reference[c], sum[c]);
        if (loose) return true;
        // the box's farthest corner: every point of the node lies between bd2 and far2
        double far2 = 0.0;
        for (int a = 0; a < 3; ++a) {
            const double lo = double(na.lo[3 * j + a]) - q[a], hi = double(na.hi[3 * j + a]) - q[a];
            far2 += std::max(lo * lo, hi * hi);
        }
        profile.rd_fast(far2, far_rd);
        for (int c = 0; c < 3; ++c) {
            if (profile.is_local(c)) continue;  // its exitance is E(x) x total, whatever the sum
            const double bound = std::fabs(near_rd[c] - far_rd[c]) * area * double(na.irradiance[3 * j + c]);
            if (!(bound <= tolerance[c] * std::max(reference[c], sum[c]))) return false;
        }
        return true;
    }

    // Cloud point p (area a > 0, d2 < s_max from q, rd its Rd there) as if beyond the disks (w = 1) into sum0..2:
    // inside the sample's own disk its mean Rd, where the weight is 1. Not inside the local term's disk, where w
    // already tames Rd at r -> 0 and the mean (dominated by r ~ 0, where w ~ 0) would overcount w Rd. Inside the
    // largest disk (disk, a2 = its radius squared) also into disk_points, for the candidates' sums.
    inline void add_point(const double q[3], int64_t p, double a, double d2, const double rd[3], double a2, bool disk,
                          double &sum0, double &sum1, double &sum2) {
        double rp[3] = {rd[0], rd[1], rd[2]};
        if (d2 * kPi < a)
            for (int c = 0; c < 3; ++c) rp[c] = profile.rd_point(std::sqrt(d2), a, c);
        const float *e_p = &tree.irradiance[3 * p];
        sum0 += rp[0] * double(e_p[0]) * a;
        sum1 += rp[1] * double(e_p[1]) * a;
        sum2 += rp[2] * double(e_p[2]) * a;
        if (disk && d2 < a2) disk_points.push(q, &tree.position[3 * p], a, e_p, d2, rd, rp);
    }

    // A leaf's points [b, e): each as if beyond the disks (w = 1) into sum; those inside the
    // largest disk (a2 = its radius squared) also into disk_points, for the candidates' sums.
    void add_leaf(const double q[3], int32_t g, int64_t b, int64_t e, double s_max, double a2, bool disk,
                  double sum[3]) {
        // a Profile's table by value (RdTable: the same lookup), so that the loop holds it in registers
        if constexpr (std::is_same_v<ProfileT, Profile>) add_leaf_table(q, g, b, e, s_max, a2, disk, sum);
        else add_leaf_points(q, g, b, e, s_max, a2, disk, sum, profile);
    }

    // add_leaf for a Profile: every point's distance and Rd first (vectorised), then the points' sums as
    // add_leaf_points (the same values): with AVX2 the sums of the points that need nothing else in the
    // vector loop too (leaf_sums_avx2; in another order: the same to rounding), the others one by one
    POINTSSS_NOINLINE void add_leaf_table(const double q[3], int32_t g, int64_t b, int64_t e, double s_max,
                                          double a2, bool disk, double sum[3]) {
        const int64_t n = e - b;
        if (int64_t(leaf_d2.size()) < n) {
            leaf_d2.resize(size_t(n));
            for (auto &v : leaf_rd_c) v.resize(size_t(n));
        }
        double *d2s = leaf_d2.data(), *rd0 = leaf_rd_c[0].data(), *rd1 = leaf_rd_c[1].data(), *rd2 = leaf_rd_c[2].data();
        double sum0 = sum[0], sum1 = sum[1], sum2 = sum[2];
        const float *position = tree.position.data(), *area = tree.area.data();
        const int32_t *group = tree.group.data();
        auto point = [&](int64_t k) {
            const int64_t p = b + k;
            if (g >= 0 && group[p] != g) return;
            const double a = area[p];
            if (!(a > 0.0)) return;
            const double d2 = d2s[k];
            if (d2 >= s_max) return;
            double rd[3] = {rd0[k], rd1[k], rd2[k]};
            if (!(d2 < s_max)) rd[0] = rd[1] = rd[2] = 0.0;  // NaN: Profile::rd_fast's 0
            add_point(q, p, a, d2, rd, a2, disk, sum0, sum1, sum2);
        };
#ifdef POINTSSS_LEAF_AVX2
        static const bool avx2 = __builtin_cpu_supports("avx2");
        constexpr int64_t kMaxLeaf = 1024;  // the largest leaf_size
        if (avx2 && leaf_simd_enabled() && n <= kMaxLeaf) {
            int32_t special[kMaxLeaf];
            double vec[3] = {0.0, 0.0, 0.0};
            if (disk) disk_points.reserve(size_t(n));
            const int64_t m = leaf_sums_avx2(profile.rd_table(), q, position + 3 * b, area + b,
                                             tree.irradiance.data() + 3 * b, group + b, g, n, s_max, a2, disk, d2s,
                                             rd0, rd1, rd2, vec, special, disk_points.field, &disk_points.n);
            sum0 += vec[0];
            sum1 += vec[1];
            sum2 += vec[2];
            for (int64_t i = 0; i < m; ++i) point(special[i]);
            sum[0] = sum0;
            sum[1] = sum1;
            sum[2] = sum2;
            return;
        }
#endif
        leaf_rd(profile.rd_table(), q, position + 3 * b, n, d2s, rd0, rd1, rd2);
        for (int64_t k = 0; k < n; ++k) point(k);
        sum[0] = sum0;
        sum[1] = sum1;
        sum[2] = sum2;
    }

    // add_leaf with the profile's own rd_fast (a per-point profile); the sums in locals (through the
    // pointer they would go through memory on every point: disk_points' stores may alias them)
    void add_leaf_points(const double q[3], int32_t g, int64_t b, int64_t e, double s_max, double a2, bool disk,
                         double sum[3], const ProfileT &lookup) {
        double sum0 = sum[0], sum1 = sum[1], sum2 = sum[2];
        const float *position = tree.position.data(), *area = tree.area.data();
        const int32_t *group = tree.group.data();
        for (int64_t p = b; p < e; ++p) {
            if (g >= 0 && group[p] != g) continue;
            const double a = area[p];
            if (!(a > 0.0)) continue;
            const double d2 = dist2(q, &position[3 * p]);
            if (d2 >= s_max) continue;
            double rd[3];
            lookup.rd_fast(d2, rd);
            add_point(q, p, a, d2, rd, a2, disk, sum0, sum1, sum2);
        }
        sum[0] = sum0;
        sum[1] = sum1;
        sum[2] = sum2;
    }

    // global term for query q (relative to origin) of group g: sum (points beyond the largest disk,
    // and nodes) plus cd.inner (points inside it, per candidate). normal: the query's, or null; ex:
    // E(x); scale: the density's scale (0: none). The points inside the largest disk stay in disk_points for moments().
    void run(const double q[3], int32_t g, Candidates &cd, const float *normal, const float *ex, double scale,
             double sum[3], int64_t &visited, int64_t &missing) {
        const NodeIds ids(tree);
        const double radius = profile.max_radius();
        const double r2_cull = radius * radius;
        const double s_max = profile.rd_s_max();
        const double alpha_max = cd.open;
        const double a2 = alpha_max * alpha_max;
        const bool disk = settings.disk && alpha_max > 0;
        double reference[3], tolerance[3];
        for (int c = 0; c < 3; ++c) {
            reference[c] = double(ex[c]) * profile.total(c);
            // the sampling's own error falls with the spacing against the profile's reach: so does the
            // tree's budget (the whole target where no density scale is known: the plain method)
            tolerance[c] = settings.max_error * (scale > 0.0 ? std::min(1.0, scale / profile.radius(c)) : 1.0);
        }
        auto admissible = [&](int32_t ng) { return group_admits(ng, g); };
        double acc[3] = {sum[0], sum[1], sum[2]};
        disk_points.clear();
        stack.clear();
        if (seed) stack.assign(seed->rbegin(), seed->rend());  // admissible for g: the packet's group
        else if (admissible(tree.top.group[0])) stack.push_back(0);
        while (!stack.empty()) {
            const int64_t id = stack.back();
            stack.pop_back();
            int64_t j;
            const NodeArrays &na = ids.arrays(tree, id, j);
            ++visited;
            const double bd2 = box_dist2(q, &na.lo[3 * j], &na.hi[3 * j]);
            if (bd2 > r2_cull) continue;  // all of it beyond the profile's radius
            const int32_t ng = na.group[j];
            // A node may stand for its points when x lies outside its box, the box does not reach into
            // the disk, and the tree's criterion accepts it (accepts: the solid angle, and the error
            // bound against the sum so far)
            if ((g < 0 || ng == g) && bd2 > a2 && bd2 > 0.0 && accepts(q, na, j, bd2, tolerance, reference, acc)) {
                add_node(q, na, j, dist2(q, &na.centroid[3 * j]), acc);
                continue;
            }
            int64_t b = 0, e = 0;
            switch (open_node(tree, ids, id, admissible, [&](int64_t child) { stack.push_back(child); }, b, e)) {
                case Opened::Missing: ++missing; break;
                case Opened::Leaf: add_leaf(q, g, b, e, s_max, a2, disk, acc); break;
                case Opened::Children: break;
            }
        }
        for (int c = 0; c < 3; ++c) sum[c] = acc[c];
        if (disk) candidate_sums(cd, normal, ex);
    }

    // The candidates' sums over disk_points (disk_sums): for AlphaRule::Channel the tangent gradient's fit
    // (weights u = 1 - w(r / open)) and the offsets in the tangent plane; per candidate and channel, what
    // its weight takes back from the point sum (inner) and the local term's error estimate.
    void candidate_sums(Candidates &cd, const float *normal, const float *ex) {
        disk_sums(settings.weight, disk_points, cd, normal, ex, cd.n > 1 && settings.curvature > 0);
    }

    // The spread and the moments of candidate j (its largest channel's disk, cd.reach[j]) over the
    // points of disk_points, into cd: how far the irradiance inside the disk strays from E(x) (where
    // it does, the local term's constant-E assumption does not hold), and the moments of Results.
    void moments(int j, Candidates &cd, const float *ex) const {
        if (disk_points.n == 0) return;
        // a point counts for candidate j when it lies inside every reach up to j's
        double reach2 = std::numeric_limits<double>::infinity();
        for (int m = 0; m <= j; ++m) reach2 = std::min(reach2, cd.reach[m] * cd.reach[m]);
        disk_moments(settings.weight, disk_points, reach2, cd.reach[j], ex, cd.spread, cd.moments);
    }
};

}  // namespace

// Each channel's candidate radii for the density scale (see AlphaRule): one, disk_scale x the
// scale, for AlphaRule::Scale.
template <class ProfileT>
void candidate_radii(const IntegratorSettings &settings, const ProfileT &profile, double scale, Candidates &cd) {
    const double base = settings.disk_scale * scale;
    cd.n = settings.alpha_rule == AlphaRule::Channel ? std::clamp(settings.candidates, 1, kMaxCandidates) : 1;
    cd.open = 0.0;
    for (int j = 0; j < cd.n; ++j)
        for (int c = 0; c < 3; ++c) {
            double a = cd.n > 1 ? base * settings.candidate_top * std::pow(settings.candidate_step, -j) : base;
            // beyond 3x the channel's radius the local term holds all of its Rd: a larger disk changes nothing
            if (cd.n > 1 && !profile.is_local(c))
                a = std::min(a, std::max(base * settings.candidate_top * std::pow(settings.candidate_step, 1 - cd.n),
                                         3.0 * profile.radius(c)));
            // a channel without transport has no use for a disk: it must not widen the others' traversal
            if (profile.is_local(c)) a = base;
            cd.alpha[j][c] = a;
            cd.reach[j] = std::max(cd.reach[j], a);
            cd.open = std::max(cd.open, a);
        }
}

// Int_0^t (1 - w(u)) 2 u du, t <= 1: the share of pi alpha^2 that sum (1 - w) A reaches on a whole
// surface out to t alpha (0.3 at t = 1 for smoothstep)
double weighted_disk_share(Weight w, double t) {
    t = std::min(t, 1.0);
    const double t2 = t * t;
    switch (w) {
        case Weight::Smoothstep: return t2 * (1.0 - t2 * (1.5 - 0.8 * t));
        case Weight::Smootherstep: return t2 * (1.0 - t2 * t * (4.0 - t * (5.0 - t * 12.0 / 7.0)));
        default: return t2;
    }
}

// A disk the cloud covers to less than 1 - this reaches off the surface (its edge, a hole): the local
// term counts surface that is not there. Below it, the cover's sampling noise.
constexpr double kCoverTolerance = 0.05;

// Channel c's candidate with the least estimated error (AlphaRule::Channel): the local term's, from
// the cloud inside the disk (its tangent gradient removed: it integrates to zero over the disk; plus
// E(x) T(alpha) times the share of the disk the cloud does not cover), and the point sum's,
// noise_constant x (base / alpha)^2 of the exitance.
template <class ProfileT>
int choose_candidate(const IntegratorSettings &settings, const ProfileT &profile, const Candidates &cd, int c,
                     double base, double ex_c, const double outer) {
    if (cd.n == 1 || profile.is_local(c)) return 0;
    double grad[3];
    solve_spd3(cd.fa, cd.fb[c], grad);
    int best = 0;
    double best_err = std::numeric_limits<double>::infinity();
    for (int j = 0; j < cd.n; ++j) {
        const double a = cd.alpha[j][c];
        const double t = profile.local_term(a, c, settings.weight);
        // the traversal sees no point beyond the profile's culling radius: the cover is counted out to there
        const double share = weighted_disk_share(settings.weight, profile.max_radius() / a);
        const double uncovered = 1.0 - cd.cover[j][c] / (share * kPi * a * a);
        const double bias = cd.s0[j][c] -
                            (grad[0] * cd.s1[j][c][0] + grad[1] * cd.s1[j][c][1] + grad[2] * cd.s1[j][c][2]) +
                            ex_c * t * std::max(0.0, uncovered - kCoverTolerance) -
                            (settings.curvature > 1 ? cd.curvature[j][c].correction(t) : 0.0);
        const double m = ex_c * t + outer + cd.inner[j][c];
        const double ratio = base / a;
        const double noise = settings.noise_constant * std::fabs(m) * ratio * ratio;
        const double err = bias * bias + noise * noise;
        if (err < best_err) {
            best_err = err;
            best = j;
        }
    }
    return best;
}

// The density's scale of row i (relative position q, group g) that the disk radii follow: the
// k-th neighbour's distance, or the radius of the k neighbours' area (fewer than k neighbours:
// the farthest one there is). 0 without the disk.
template <class ProfileT>
double density_scale(Traversal<ProfileT> &tr, const PointTree &tree, const IntegratorSettings &settings,
                     const double q[3], int32_t g, int k) {
    if (!settings.disk) return 0.0;
    tree.knn(q, k, g, tr.knn_dist.data(), tr.knn_index.data());
    double kth = 0.0, area = 0.0;
    for (int m = 0; m < k; ++m)
        if (tr.knn_index[m] >= 0) {
            kth = tr.knn_dist[m];
            area += double(tree.area[tr.knn_index[m]]);
        }
    // The k-th distance passes through a sample, so the disk's edge is correlated with the
    // points the global term sums; the neighbours' area gives the same scale without that.
    return settings.alpha_mode == AlphaMode::NeighbourArea && area > 0.0 ? std::sqrt(area / kPi) : kth;
}

inline void query_point(const PointTree &tree, const Queries &queries, int64_t i, double q[3], int32_t &g) {
    for (int a = 0; a < 3; ++a) q[a] = queries.points[3 * i + a] - tree.origin[a];
    g = queries.groups ? queries.groups[i] : -1;
}

// The far field of a packet of queries (IntegratorSettings::packets): the nodes that the tree's criterion
// accepts for every point of the packet's box, each as the second-order expansion about the box's centre
// x0 of its add_node value, F(|c - x|^2) with F(s) = Rd(sqrt s): about x0 + t, F - 2 F' d.t + 2 F'' (d.t)^2
// + F' |t|^2, d = c - x0 (the node's own spread correction taken at x0).
struct FarField {
    double x0[3] = {0, 0, 0};
    double v[3] = {0, 0, 0};
    double g[3][3] = {};  // per channel, the gradient in t
    double h[3][6] = {};  // per channel, half the Hessian in t (xx, xy, xz, yy, yz, zz)

    template <class ProfileT>
    void add(const ProfileT &profile, const NodeArrays &na, int64_t j) {
        double d[3], s0 = 0.0, tr = 0.0, dcd = 0.0;
        for (int a = 0; a < 3; ++a) {
            d[a] = double(na.centroid[3 * j + a]) - x0[a];
            s0 += d[a] * d[a];
            const double ext = double(na.hi[3 * j + a]) - double(na.lo[3 * j + a]);
            const double var = ext * ext * (1.0 / 12.0);
            tr += var;
            dcd += d[a] * d[a] * var;
        }
        double f[3], df[3], ddf[3];
        profile.rd_fast_derivatives(s0, f, df, ddf);
        const double area = na.area[j];
        for (int c = 0; c < 3; ++c) {
            const double power = double(na.irradiance[3 * j + c]) * area;
            const double corr = std::max(-f[c], std::min(f[c], df[c] * tr + 2.0 * ddf[c] * dcd));
            v[c] += (f[c] + corr) * power;
            const double g1 = -2.0 * df[c] * power, h2 = 2.0 * ddf[c] * power, h0 = df[c] * power;
            for (int a = 0; a < 3; ++a) g[c][a] += g1 * d[a];
            h[c][0] += h2 * d[0] * d[0] + h0;
            h[c][1] += 2.0 * h2 * d[0] * d[1];
            h[c][2] += 2.0 * h2 * d[0] * d[2];
            h[c][3] += h2 * d[1] * d[1] + h0;
            h[c][4] += 2.0 * h2 * d[1] * d[2];
            h[c][5] += h2 * d[2] * d[2] + h0;
        }
    }

    // the sum at q (relative to the origin), never below 0 (a sum of energies)
    void at(const double q[3], double out[3]) const {
        const double t[3] = {q[0] - x0[0], q[1] - x0[1], q[2] - x0[2]};
        const double tt[6] = {t[0] * t[0], t[0] * t[1], t[0] * t[2], t[1] * t[1], t[1] * t[2], t[2] * t[2]};
        for (int c = 0; c < 3; ++c) {
            double s = v[c] + g[c][0] * t[0] + g[c][1] * t[1] + g[c][2] * t[2];
            for (int x = 0; x < 6; ++x) s += h[c][x] * tt[x];
            out[c] = std::max(0.0, s);
        }
    }
};

// A packet: a cell of space, [lo, hi] (relative to the origin), of group g, and what the tree's criterion must
// hold for every query it may hold: the largest disk (a2: its radius squared) and the least tolerance
// (Traversal::run's, per channel). Its reference (run's E(x) x total) is the cloud's: the irradiance of the
// smallest node seen that holds the whole cell, times the total.
struct Packet {
    int32_t g = -1;
    double lo[3], hi[3];
    double a2 = 0.0;
    double tolerance[3];
    double margin = 0.0;  // narrow_to_cloud's: the least density scale of the cell's queries / 4
};

// Traverses the tree once for packet p: the nodes that every point of its box may take as they stand (culled,
// or accepted: outside every disk, passing the solid angle and the error bound between the nearest and the
// farthest pair of points of the two boxes, and subtending from the box no more than a node may) go into far;
// leaves, and nodes no larger than the box, that some query must decide for itself go into seed, for each
// query's own traversal to start from.
template <class ProfileT>
void packet_far_field(const PointTree &tree, const ProfileT &profile, const IntegratorSettings &settings,
                         const Packet &p, FarField &far, std::vector<int64_t> &seed, std::vector<int64_t> &stack) {
    const NodeIds ids(tree);
    const double radius = profile.max_radius(), r2_cull = radius * radius;
    double extent = 0.0, diag2 = 0.0;
    for (int a = 0; a < 3; ++a) {
        far.x0[a] = 0.5 * (p.lo[a] + p.hi[a]);
        extent = std::max(extent, p.hi[a] - p.lo[a]);
        diag2 += (p.hi[a] - p.lo[a]) * (p.hi[a] - p.lo[a]);
    }
    auto admissible = [&](int32_t ng) { return group_admits(ng, p.g); };
    double reference[3] = {0.0, 0.0, 0.0};
    const double inner = std::max(0.0, radius - std::sqrt(diag2)), inner2 = inner * inner;
    seed.clear();
    stack.clear();
    if (admissible(tree.top.group[0])) stack.push_back(0);
    while (!stack.empty()) {
        const int64_t id = stack.back();
        stack.pop_back();
        int64_t j;
        const NodeArrays &na = ids.arrays(tree, id, j);
        // the nearest and the farthest pair of points of the packet's box and the node's
        double near2 = 0.0, far2 = 0.0, node_extent = 0.0;
        bool holds = true;  // the node's box holds the whole cell
        for (int a = 0; a < 3; ++a) {
            const double lo = double(na.lo[3 * j + a]), hi = double(na.hi[3 * j + a]);
            const double gap = std::max(0.0, std::max(lo - p.hi[a], p.lo[a] - hi));
            const double span = std::max(hi - p.lo[a], p.hi[a] - lo);
            near2 += gap * gap;
            far2 += span * span;
            node_extent = std::max(node_extent, hi - lo);
            holds = holds && lo <= p.lo[a] && hi >= p.hi[a];
        }
        if (near2 > r2_cull) continue;  // beyond the profile's radius from every query
        // A node that may lie beyond some query's radius (within the box's diagonal of the profile's) is left to
        // the queries: what the packet takes then lies within every query's radius, in chunks that every load
        // of the cloud holding its queries' reach has, so a tile's far field is the same in any tiling.
        if (near2 > inner2) {
            seed.push_back(id);
            continue;
        }
        if (holds && na.area[j] > 0.0f)
            for (int c = 0; c < 3; ++c) reference[c] = double(na.irradiance[3 * j + c]) * profile.total(c);
        const int32_t ng = na.group[j];
        if ((p.g < 0 || ng == p.g) && near2 > p.a2 && near2 > 0.0) {
            const double area = na.area[j];
            bool accept = area < settings.max_solid_angle * near2 && diag2 < settings.max_solid_angle * near2;
            if (accept && settings.criterion == TreeCriterion::Error) {
                double near_rd[3], far_rd[3];
                profile.rd_fast(near2, near_rd);
                profile.rd_fast(far2, far_rd);
                for (int c = 0; c < 3 && accept; ++c) {
                    if (profile.is_local(c)) continue;
                    const double power = area * double(na.irradiance[3 * j + c]);
                    const double budget = p.tolerance[c] * std::max(reference[c], far.v[c]);
                    accept = near_rd[c] * power <= budget || std::fabs(near_rd[c] - far_rd[c]) * power <= budget;
                }
            }
            if (accept) {
                far.add(profile, na, j);
                continue;
            }
        }
        // a chunk's leaf, or a chunk node no larger than the box: each query decides for itself
        if (!ids.is_top(id) && (ids.is_leaf(id) || node_extent <= extent)) {
            seed.push_back(id);
            continue;
        }
        int64_t b = 0, e = 0;
        if (open_node(tree, ids, id, admissible, [&](int64_t child) { stack.push_back(child); }, b, e) ==
            Opened::Missing)
            seed.push_back(id);  // each query counts it missing (or culls it)
    }
}

// One query of the disk-corrected sum, its density's scale known: each channel's candidate radii,
// the traversal, the choice per channel and the outputs of row i. ProfileT: a Profile, or the
// shading point's own (integrate_varying).
template <class ProfileT>
void integrate_query(Traversal<ProfileT> &tr, const ProfileT &profile, const PointTree &tree,
                     const IntegratorSettings &settings, const Queries &queries, const Results &out,
                     double density, int64_t i, const double *far = nullptr) {
    double q[3];
    int32_t g;
    query_point(tree, queries, i, q, g);
    Candidates cd;
    if (settings.disk) candidate_radii(settings, profile, density, cd);
    int64_t visited = 0, missing = 0;
    double outer[3] = {0, 0, 0};
    if (far)
        for (int c = 0; c < 3; ++c) outer[c] = far[c];
    const float *ex = &queries.irradiance[3 * i];
    tr.run(q, g, cd, queries.normals ? &queries.normals[3 * i] : nullptr, ex, density, outer, visited, missing);
    int widest = cd.n - 1;  // the candidate of the largest disk chosen: its spread and moments
    double alpha[3] = {0, 0, 0}, local[3] = {0, 0, 0}, global[3] = {0, 0, 0};
    for (int c = 0; c < 3; ++c) {
        const int j = choose_candidate(settings, profile, cd, c, settings.disk_scale * density, double(ex[c]),
                                       outer[c]);
        alpha[c] = cd.alpha[j][c];
        if (!profile.is_local(c)) widest = std::min(widest, j);
        global[c] = outer[c] + cd.inner[j][c];
        if (settings.disk && alpha[c] > 0)
            local[c] = double(ex[c]) * profile.local_term(alpha[c], c, settings.weight);
        // a channel without transport is local diffuse, with or without the disk: M = total E(x)
        if (profile.is_local(c)) local[c] = double(ex[c]) * profile.total(c);
        // the curvature of E inside the disk, which the constant-E local term leaves out (an energy: never below 0)
        else if (settings.disk && cd.n > 1 && settings.curvature > 0)
            local[c] = std::max(0.0, local[c] + cd.curvature[j][c].correction(
                                              profile.local_term(alpha[c], c, settings.weight)));
    }
    for (int c = 0; c < 3; ++c) {
        out.exitance[3 * i + c] = local[c] + global[c];
        if (out.local) out.local[3 * i + c] = local[c];
        if (out.global) out.global[3 * i + c] = global[c];
    }
    if (out.alpha)
        for (int c = 0; c < 3; ++c) out.alpha[3 * i + c] = alpha[c];
    if (out.scale) out.scale[i] = density;
    if (out.nodes) out.nodes[i] = visited;
    if (out.missing) out.missing[i] = missing;
    if (!settings.disk) widest = 0;
    tr.moments(widest, cd, ex);
    if (out.spread) out.spread[i] = cd.spread;
    double gradient[3], residual_mean = 0.0;
    const double residual = cd.moments.fit(gradient, residual_mean);
    if (out.residual) out.residual[i] = residual;
    if (out.residual_mean) out.residual_mean[i] = residual_mean;
    if (out.gradient)
        for (int a = 0; a < 3; ++a) out.gradient[3 * i + a] = gradient[a];
}

// Rows [b, e) in two passes, the k-NN searches first, then the traversals: one clock reading per
// pass, not per query. Each row's knn_seconds and query_seconds are its even share of the block's
// (their sums over rows stay the time spent). set_profile(i) makes row i's profile current.
template <class ProfileT, class SetProfile>
void integrate_block(Traversal<ProfileT> &tr, const ProfileT &profile, const PointTree &tree,
                     const IntegratorSettings &settings, const Queries &queries, const Results &out, int k,
                     int64_t b, int64_t e, std::vector<double> &density, SetProfile &&set_profile) {
    using Clock = std::chrono::steady_clock;
    const auto t0 = Clock::now();
    density.assign(size_t(e - b), 0.0);
    if (settings.disk)
        for (int64_t i = b; i < e; ++i) {
            double q[3];
            int32_t g;
            query_point(tree, queries, i, q, g);
            density[size_t(i - b)] = density_scale(tr, tree, settings, q, g, k);
        }
    const auto t1 = Clock::now();
    for (int64_t i = b; i < e; ++i) {
        set_profile(i);
        integrate_query(tr, profile, tree, settings, queries, out, density[size_t(i - b)], i);
    }
    const auto t2 = Clock::now();
    const double rows = double(e - b);
    const double knn_share = settings.disk ? std::chrono::duration<double>(t1 - t0).count() / rows : 0.0;
    const double query_share = std::chrono::duration<double>(t2 - t0).count() / rows;
    for (int64_t i = b; i < e; ++i) {
        if (out.knn_seconds) out.knn_seconds[i] = knn_share;
        if (out.query_seconds) out.query_seconds[i] = query_share;
    }
}

// The cell of space whose packet a query joins (IntegratorSettings::packets), for a reach R (the query's largest
// disk radius; without the disk a fifth of the profile's shortest radius): its class, the l with 2^(l/n) <=
// packet_extent x R / sqrt(3) < 2^((l+1)/n) (n = kCellClassesPerOctave), and in it a cube of side 2^floor(l/n), at
// integer coordinates relative to the tree's origin, so that its diagonal is at most packet_extent x R. A finer
// class bounds R more tightly but splits neighbours whose k-th distances differ. A query without one (no disk
// radius, no transport, a cell as wide as the profile's radius, coordinates beyond range) traverses alone.
// Everything about a cell follows from its key, so a query's result does not depend on which others share its
// cell.
struct CellKey {
    bool has = false;
    int32_t g = -1;
    int32_t level = 0;
    int64_t x = 0, y = 0, z = 0;
    int64_t row = 0;
    bool same_cell(const CellKey &o) const {
        return has && o.has && g == o.g && level == o.level && x == o.x && y == o.y && z == o.z;
    }
    bool operator<(const CellKey &o) const {
        if (has != o.has) return has < o.has;
        if (g != o.g) return g < o.g;
        if (level != o.level) return level < o.level;
        if (x != o.x) return x < o.x;
        if (y != o.y) return y < o.y;
        if (z != o.z) return z < o.z;
        return row < o.row;
    }
};

constexpr double kSqrt3 = 1.7320508075688772;
constexpr int kCellClassesPerOctave = 1;  // 2 and 4 measured slower (docs/performance.md)

double cell_size(int32_t level) {
    const int32_t octave = level >= 0 ? level / kCellClassesPerOctave : -((-level + kCellClassesPerOctave - 1) / kCellClassesPerOctave);
    return std::ldexp(1.0, octave);
}

CellKey cell_key(const IntegratorSettings &settings, double reach, double radius, const double q[3], int32_t g,
                 int64_t row) {
    CellKey key;
    key.row = row;
    key.g = g;
    // a cell as wide as the profile's radius shares nothing (packet_far_field leaves every node to the points),
    // and would reach past what a load of the cloud for its points' reach holds
    if (!(settings.packet_extent * reach < radius)) return key;
    const double side = settings.packet_extent * reach / kSqrt3;
    if (!(side > 0.0) || !std::isfinite(side)) return key;
    const double l = std::floor(std::log2(side) * kCellClassesPerOctave);
    if (!(std::fabs(l) < 4000.0)) return key;
    const int level = int(l);
    const double size = cell_size(level);
    int64_t c[3];
    for (int a = 0; a < 3; ++a) {
        const double v = std::floor(q[a] / size);
        if (!(std::fabs(v) < 4.0e18)) return key;
        c[a] = int64_t(v);
    }
    key.has = true;
    key.level = level;
    key.x = c[0];
    key.y = c[1];
    key.z = c[2];
    return key;
}

// The packet of cell key: its box, and bounds that hold for every query that cell_key could put there: each
// one's largest disk radius R is below sqrt(3) 2^((l+1)/n) / packet_extent, and its density scale at least
// sqrt(3) 2^(l/n) / (packet_extent x disk_scale x the largest candidate's factor).
Packet cell_packet(const IntegratorSettings &settings, const Profile &profile, const CellKey &key) {
    Packet p;
    p.g = key.g;
    const double size = cell_size(key.level);
    const int64_t c[3] = {key.x, key.y, key.z};
    for (int a = 0; a < 3; ++a) {
        p.lo[a] = double(c[a]) * size;
        p.hi[a] = double(c[a] + 1) * size;
    }
    const double least = kSqrt3 * std::exp2(double(key.level) / kCellClassesPerOctave) / settings.packet_extent;
    const double largest = kSqrt3 * std::exp2(double(key.level + 1) / kCellClassesPerOctave) / settings.packet_extent *
                           (1.0 + 1e-9);
    p.a2 = settings.disk ? largest * largest : 0.0;
    const double top = settings.alpha_rule == AlphaRule::Channel && settings.candidates > 1 ? settings.candidate_top : 1.0;
    const double scale = least * (1.0 - 1e-9) / (settings.disk_scale * top);
    p.margin = settings.disk ? 0.25 * scale : 0.05 * least;
    for (int c2 = 0; c2 < 3; ++c2)
        p.tolerance[c2] = settings.max_error * (settings.disk ? std::min(1.0, scale / profile.radius(c2)) : 1.0);
    return p;
}

// The box of the cloud's points of group g (g < 0: any) inside the box [lo, hi], into [out_lo, out_hi]; false
// where none lies there. stack: the caller's, for reuse.
bool cloud_box_within(const PointTree &tree, const double lo[3], const double hi[3], int32_t g, double out_lo[3],
                      double out_hi[3], std::vector<int64_t> &stack) {
    const NodeIds ids(tree);
    for (int a = 0; a < 3; ++a) {
        out_lo[a] = std::numeric_limits<double>::infinity();
        out_hi[a] = -std::numeric_limits<double>::infinity();
    }
    bool any = false;
    auto take = [&](const float *blo, const float *bhi) {
        for (int a = 0; a < 3; ++a) {
            out_lo[a] = std::min(out_lo[a], double(blo[a]));
            out_hi[a] = std::max(out_hi[a], double(bhi[a]));
        }
        any = true;
    };
    auto admissible = [&](int32_t ng) { return group_admits(ng, g); };
    stack.clear();
    if (admissible(tree.top.group[0])) stack.push_back(0);
    while (!stack.empty()) {
        const int64_t id = stack.back();
        stack.pop_back();
        int64_t j;
        const NodeArrays &na = ids.arrays(tree, id, j);
        bool meets = true, within = true;
        for (int a = 0; a < 3; ++a) {
            const double nlo = double(na.lo[3 * j + a]), nhi = double(na.hi[3 * j + a]);
            meets = meets && nlo <= hi[a] && nhi >= lo[a];
            within = within && nlo >= lo[a] && nhi <= hi[a];
        }
        if (!meets) continue;
        if (within && (g < 0 || na.group[j] == g)) {
            take(&na.lo[3 * j], &na.hi[3 * j]);
            continue;
        }
        int64_t b = 0, e = 0;
        if (open_node(tree, ids, id, admissible, [&](int64_t child) { stack.push_back(child); }, b, e) ==
            Opened::Leaf) {
            for (int64_t p = b; p < e; ++p) {
                if (g >= 0 && tree.group[p] != g) continue;
                const float *x = &tree.position[3 * p];
                bool in = true;
                for (int a = 0; a < 3; ++a) in = in && double(x[a]) >= lo[a] && double(x[a]) <= hi[a];
                if (in) take(x, x);
            }
        }
    }
    return any;
}

// Narrows packet p's box to the cloud's points inside it, grown by margin (clipped to the cell): shading
// points lie on the surface the cloud samples, and a flat box lets nearer nodes stand for their points.
void narrow_to_cloud(const PointTree &tree, double margin, Packet &p, std::vector<int64_t> &stack) {
    double lo[3], hi[3];
    if (!cloud_box_within(tree, p.lo, p.hi, p.g, lo, hi, stack)) return;
    for (int a = 0; a < 3; ++a) {
        p.lo[a] = std::max(p.lo[a], lo[a] - margin);
        p.hi[a] = std::min(p.hi[a], hi[a] + margin);
    }
}

inline bool inside(const Packet &p, const double q[3]) {
    return q[0] >= p.lo[0] && q[0] <= p.hi[0] && q[1] >= p.lo[1] && q[1] <= p.hi[1] && q[2] >= p.lo[2] &&
           q[2] <= p.hi[2];
}

// integrate with packets (IntegratorSettings::packets): the k-NN searches of every row first, then the rows
// by cell, each cell's far field traversed once for the rows it holds.
void integrate_cells(const PointTree &tree, const Profile &profile, const IntegratorSettings &settings,
                     const Queries &queries, const Results &out) {
    using Clock = std::chrono::steady_clock;
    const int k = std::max(1, settings.k);
    const int64_t m = queries.m;
    std::vector<double> density(size_t(m), 0.0);
    parallel_for(m, kQueryBlock, settings.threads, [&](int64_t b, int64_t e) {
        Traversal<Profile> tr{tree, profile, settings, {}, std::vector<double>(k), std::vector<int64_t>(k), {}, {}, {}};
        const auto t0 = Clock::now();
        for (int64_t i = b; i < e; ++i) {
            double q[3];
            int32_t g;
            query_point(tree, queries, i, q, g);
            density[size_t(i)] = density_scale(tr, tree, settings, q, g, k);
        }
        const double share = settings.disk ? std::chrono::duration<double>(Clock::now() - t0).count() / double(e - b) : 0.0;
        for (int64_t i = b; i < e; ++i) {
            if (out.knn_seconds) out.knn_seconds[i] = share;
            if (out.query_seconds) out.query_seconds[i] = share;
        }
    });
    double shortest = std::numeric_limits<double>::infinity();
    for (int c = 0; c < 3; ++c)
        if (!profile.is_local(c)) shortest = std::min(shortest, profile.radius(c));
    std::vector<CellKey> keys(static_cast<size_t>(m));
    {
        Candidates cd;
        for (int64_t i = 0; i < m; ++i) {
            double q[3];
            int32_t g;
            query_point(tree, queries, i, q, g);
            double reach = 0.2 * shortest;
            if (settings.disk) {
                candidate_radii(settings, profile, density[size_t(i)], cd);
                reach = cd.open;
            }
            keys[size_t(i)] = cell_key(settings, reach, profile.max_radius(), q, g, i);
        }
    }
    std::sort(keys.begin(), keys.end());
    std::vector<int64_t> runs;  // the first key of each cell (a row without a cell: a run of its own)
    for (int64_t i = 0; i < m; ++i)
        if (i == 0 || !keys[size_t(i)].same_cell(keys[size_t(i - 1)])) runs.push_back(i);
    runs.push_back(m);
    const int64_t n_runs = int64_t(runs.size()) - 1;
    parallel_for(n_runs, 4, settings.threads, [&](int64_t rb, int64_t re) {
        Traversal<Profile> tr{tree, profile, settings, {}, std::vector<double>(k), std::vector<int64_t>(k), {}, {}, {}};
        tr.stack.reserve(256);
        FarField far;
        std::vector<int64_t> seed, stack;
        for (int64_t r = rb; r < re; ++r) {
            const auto t0 = Clock::now();
            const CellKey &first = keys[size_t(runs[size_t(r)])];
            Packet p;
            if (first.has) {
                p = cell_packet(settings, profile, first);
                narrow_to_cloud(tree, p.margin, p, stack);
                far = FarField();
                // its visits are not counted in any row's nodes: shared by the rows of the cell in this call
                packet_far_field(tree, profile, settings, p, far, seed, stack);
            }
            for (int64_t s = runs[size_t(r)]; s < runs[size_t(r) + 1]; ++s) {
                const int64_t i = keys[size_t(s)].row;
                double q[3];
                int32_t g;
                query_point(tree, queries, i, q, g);
                if (first.has && inside(p, q)) {
                    double start[3];
                    tr.seed = &seed;
                    far.at(q, start);
                    integrate_query(tr, profile, tree, settings, queries, out, density[size_t(i)], i, start);
                } else {
                    // beyond the cloud's part of its cell (off the surface): alone
                    tr.seed = nullptr;
                    integrate_query(tr, profile, tree, settings, queries, out, density[size_t(i)], i);
                }
            }
            tr.seed = nullptr;
            const int64_t rows = runs[size_t(r) + 1] - runs[size_t(r)];
            const double share = std::chrono::duration<double>(Clock::now() - t0).count() / double(rows);
            if (out.query_seconds)
                for (int64_t s = runs[size_t(r)]; s < runs[size_t(r) + 1]; ++s) out.query_seconds[keys[size_t(s)].row] += share;
        }
    });
}

void integrate(const PointTree &tree, const Profile &profile, const IntegratorSettings &settings,
               const Queries &queries, const Results &out) {
    const int k = std::max(1, settings.k);
    if (settings.packets) return integrate_cells(tree, profile, settings, queries, out);
    parallel_for(queries.m, kQueryBlock, settings.threads, [&](int64_t b, int64_t e) {
        Traversal<Profile> tr{tree, profile, settings, {}, std::vector<double>(k), std::vector<int64_t>(k), {}, {}, {}};
        tr.stack.reserve(256);
        std::vector<double> density;
        integrate_block(tr, profile, tree, settings, queries, out, k, b, e, density, [](int64_t) {});
    });
}

void set_leaf_simd(bool enabled) { leaf_simd_enabled_.store(enabled); }

bool leaf_simd() {
#ifdef POINTSSS_LEAF_AVX2
    return leaf_simd_enabled() && __builtin_cpu_supports("avx2");
#else
    return false;
#endif
}

void brute_force(const PointTree &tree, const Profile &profile, const Queries &queries, double *exitance,
                 int threads) {
    const int64_t n = tree.n_local();
    parallel_for(queries.m, 16, threads, [&](int64_t b, int64_t e) {
        for (int64_t i = b; i < e; ++i) {
            double q[3];
            for (int a = 0; a < 3; ++a) q[a] = queries.points[3 * i + a] - tree.origin[a];
            const int32_t g = queries.groups ? queries.groups[i] : -1;
            double sum[3] = {0, 0, 0};
            for (int64_t p = 0; p < n; ++p) {
                if (g >= 0 && tree.group[p] != g) continue;
                const double a = tree.area[p];
                if (!(a > 0.0)) continue;
                const double r = std::sqrt(dist2(q, &tree.position[3 * p]));
                for (int c = 0; c < 3; ++c) sum[c] += profile.rd_point(r, a, c) * double(tree.irradiance[3 * p + c]) * a;
            }
            for (int c = 0; c < 3; ++c) {
                // a channel without transport: exactly total E(x), when E(x) is given
                if (profile.is_local(c))
                    sum[c] = queries.irradiance ? profile.total(c) * double(queries.irradiance[3 * i + c]) : 0.0;
                exitance[3 * i + c] = sum[c];
            }
        }
    });
}

namespace {

// The shading point's own profile, swapped per query under one Traversal.
struct CurrentProfile {
    const PointProfile *p = nullptr;
    double max_radius() const { return p->max_radius(); }
    double rd_s_max() const { return p->rd_s_max(); }
    double rd_point(double r, double area, int c) const { return p->rd_point(r, area, c); }
    bool is_local(int c) const { return p->is_local(c); }
    double total(int c) const { return p->total(c); }
    double radius(int c) const { return p->radius(c); }
    double local_term(double alpha, int c, Weight w) const { return p->local_term(alpha, c, w); }
    void rd_fast(double s, double out[3]) const { p->rd_fast(s, out); }
    void rd_fast_derivatives(double s, double f[3], double df[3], double ddf[3]) const {
        p->rd_fast_derivatives(s, f, df, ddf);
    }
};

}  // namespace

void integrate_varying(const PointTree &tree, const ProfileTable &table, const IntegratorSettings &settings,
                       const Queries &queries, const PointParams &params, const Results &out) {
    const int k = std::max(1, settings.k);
    parallel_for(queries.m, kQueryBlock, settings.threads, [&](int64_t b, int64_t e) {
        CurrentProfile current;
        Traversal<CurrentProfile> tr{tree, current, settings, {}, std::vector<double>(k), std::vector<int64_t>(k), {}, {}, {}};
        tr.stack.reserve(256);
        std::vector<PointProfile> profiles;
        profiles.reserve(size_t(e - b));
        for (int64_t i = b; i < e; ++i) profiles.emplace_back(table, &params.albedo[3 * i], &params.mfp[3 * i]);
        std::vector<double> density;
        integrate_block(tr, current, tree, settings, queries, out, k, b, e, density,
                        [&](int64_t i) { current.p = &profiles[size_t(i - b)]; });
    });
}

}  // namespace pointsss

namespace pointsss {

void brute_force_varying(const PointTree &tree, const ProfileTable &table, const Queries &queries,
                         const PointParams &params, double *exitance, int threads) {
    const int64_t n = tree.n_local();
    parallel_for(queries.m, 16, threads, [&](int64_t b, int64_t e) {
        for (int64_t i = b; i < e; ++i) {
            const PointProfile profile(table, &params.albedo[3 * i], &params.mfp[3 * i]);
            double q[3];
            for (int a = 0; a < 3; ++a) q[a] = queries.points[3 * i + a] - tree.origin[a];
            const int32_t g = queries.groups ? queries.groups[i] : -1;
            double sum[3] = {0, 0, 0};
            for (int64_t p = 0; p < n; ++p) {
                if (g >= 0 && tree.group[p] != g) continue;
                const double a = tree.area[p];
                if (!(a > 0.0)) continue;
                const double r = std::sqrt(dist2(q, &tree.position[3 * p]));
                for (int c = 0; c < 3; ++c)
                    sum[c] += profile.rd_point(r, a, c) * double(tree.irradiance[3 * p + c]) * a;
            }
            for (int c = 0; c < 3; ++c) {
                if (profile.is_local(c))
                    sum[c] = queries.irradiance ? profile.total(c) * double(queries.irradiance[3 * i + c]) : 0.0;
                exitance[3 * i + c] = sum[c];
            }
        }
    });
}

}  // namespace pointsss
