// Bindings for pointsss/sample_elimination.h.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/optional.h>

#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "pointsss/sample_elimination.h"

namespace nb = nanobind;
using namespace pointsss;

void bind_sample_elimination(nb::module_ &m) {
    using InF = nb::ndarray<const float, nb::c_contig, nb::device::cpu>;
    m.def(
        "eliminate_samples",
        [](InF positions, std::optional<InF> normals, int64_t target, double r_max, double alpha, double beta,
           double gamma, double min_cos, int threads) {
            if (positions.ndim() != 2 || positions.shape(1) != 3)
                throw std::invalid_argument("eliminate_samples: positions must have shape (m, 3)");
            const int64_t n = static_cast<int64_t>(positions.shape(0));
            if (normals && (normals->ndim() != 2 || normals->shape(0) != size_t(n) || normals->shape(1) != 3))
                throw std::invalid_argument("eliminate_samples: normals must have shape (m, 3) like positions");
            EliminationParams prm;
            prm.target = target, prm.r_max = r_max, prm.alpha = alpha, prm.beta = beta, prm.gamma = gamma;
            prm.min_cos = min_cos, prm.threads = threads;
            auto *out = new std::vector<int32_t>();
            {
                nb::gil_scoped_release release;
                *out = eliminate_samples(positions.data(), normals ? normals->data() : nullptr, n, prm);
            }
            nb::capsule owner(out, [](void *p) noexcept { delete static_cast<std::vector<int32_t> *>(p); });
            return nb::ndarray<nb::numpy, int32_t>(out->data(), {size_t(n)}, owner);
        },
        nb::arg("positions"), nb::arg("normals").none(), nb::arg("target"), nb::arg("r_max"), nb::arg("alpha") = 8.0,
        nb::arg("beta") = 0.65, nb::arg("gamma") = 1.5, nb::arg("min_cos") = -0.5, nb::arg("threads") = 0,
        "Weighted sample elimination (Yuksel 2015): per candidate, the step at which it was removed, -1 if kept.");
    m.def(
        "voronoi_areas",
        [](InF positions, InF normals, double reach, double min_cos, int threads) {
            if (positions.ndim() != 2 || positions.shape(1) != 3)
                throw std::invalid_argument("voronoi_areas: positions must have shape (n, 3)");
            const int64_t n = static_cast<int64_t>(positions.shape(0));
            if (normals.ndim() != 2 || normals.shape(0) != size_t(n) || normals.shape(1) != 3)
                throw std::invalid_argument("voronoi_areas: normals must have shape (n, 3) like positions");
            auto *out = new std::vector<double>();
            {
                nb::gil_scoped_release release;
                *out = voronoi_areas(positions.data(), normals.data(), n, reach, min_cos, threads);
            }
            nb::capsule owner(out, [](void *p) noexcept { delete static_cast<std::vector<double> *>(p); });
            return nb::ndarray<nb::numpy, double>(out->data(), {size_t(n)}, owner);
        },
        nb::arg("positions"), nb::arg("normals"), nb::arg("reach"), nb::arg("min_cos") = -0.5, nb::arg("threads") = 0,
        "Tangent-plane Voronoi cell area of each sample (-1 where the cell is not closed within reach).");
}
