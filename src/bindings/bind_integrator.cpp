// Bindings for pointsss/integrator.h.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/optional.h>

#include <cmath>
#include <optional>
#include <stdexcept>

#include "pointsss/integrator.h"
#include "queries.h"

namespace nb = nanobind;
using namespace pointsss;

using bindings::In;
using bindings::make_queries;
using bindings::Out;

void bind_integrator(nb::module_ &m) {
    nb::class_<IntegratorSettings>(m, "IntegratorSettings")
        .def(nb::init<>())
        .def_rw("disk", &IntegratorSettings::disk)
        .def_rw("k", &IntegratorSettings::k)
        .def_rw("disk_scale", &IntegratorSettings::disk_scale)
        .def_rw("max_solid_angle", &IntegratorSettings::max_solid_angle)
        .def_rw("max_error", &IntegratorSettings::max_error)
        .def_prop_rw(
            "criterion", [](const IntegratorSettings &s) { return static_cast<int>(s.criterion); },
            [](IntegratorSettings &s, int c) {
                if (c < 0 || c > 1) throw std::invalid_argument("unknown tree criterion");
                s.criterion = static_cast<TreeCriterion>(c);
            })
        .def_prop_rw(
            "weight", [](const IntegratorSettings &s) { return static_cast<int>(s.weight); },
            [](IntegratorSettings &s, int w) {
                if (w < 0 || w > 2) throw std::invalid_argument("unknown weight");
                s.weight = static_cast<Weight>(w);
            })
        .def_prop_rw(
            "alpha_mode", [](const IntegratorSettings &s) { return static_cast<int>(s.alpha_mode); },
            [](IntegratorSettings &s, int a) {
                if (a < 0 || a > 1) throw std::invalid_argument("unknown alpha mode");
                s.alpha_mode = static_cast<AlphaMode>(a);
            })
        .def_prop_rw(
            "alpha_rule", [](const IntegratorSettings &s) { return static_cast<int>(s.alpha_rule); },
            [](IntegratorSettings &s, int a) {
                if (a < 0 || a > 1) throw std::invalid_argument("unknown alpha rule");
                s.alpha_rule = static_cast<AlphaRule>(a);
            })
        .def_rw("noise_constant", &IntegratorSettings::noise_constant)
        .def_rw("candidate_top", &IntegratorSettings::candidate_top)
        .def_rw("candidate_step", &IntegratorSettings::candidate_step)
        .def_prop_rw(
            "curvature", [](const IntegratorSettings &s) { return s.curvature; },
            [](IntegratorSettings &s, int n) {
                if (n < 0 || n > 2) throw std::invalid_argument("unknown curvature mode");
                s.curvature = n;
            })
        .def_prop_rw(
            "candidates", [](const IntegratorSettings &s) { return s.candidates; },
            [](IntegratorSettings &s, int n) {
                if (n < 1 || n > kMaxCandidates) throw std::invalid_argument("candidates out of range");
                s.candidates = n;
            })
        .def_rw("packets", &IntegratorSettings::packets)
        .def_prop_rw(
            "packet_extent", [](const IntegratorSettings &s) { return s.packet_extent; },
            [](IntegratorSettings &s, double x) {
                if (!(x > 0.0) || !std::isfinite(x)) throw std::invalid_argument("packet_extent must be > 0");
                s.packet_extent = x;
            })
        .def_rw("threads", &IntegratorSettings::threads);
    m.attr("MAX_CANDIDATES") = kMaxCandidates;

    m.def(
        "integrate",
        [](const PointTree &tree, const Profile &profile, const IntegratorSettings &settings, In<double> points,
           In<float> irradiance, std::optional<In<int32_t>> groups, Out<double> exitance, Out<double> local,
           Out<double> global, Out<double> alpha, Out<int64_t> nodes, Out<int64_t> missing, Out<double> spread,
           Out<double> knn_seconds, Out<double> query_seconds, Out<double> residual,
           Out<double> gradient, Out<double> residual_mean, std::optional<Out<double>> scale,
           std::optional<In<float>> normals) {
            Queries q = make_queries(points, &irradiance, groups);
            if (normals) {
                if (normals->size() != size_t(3 * q.m)) throw std::invalid_argument("normals length");
                q.normals = normals->data();
            }
            const size_t m3 = size_t(3 * q.m), m1 = size_t(q.m);
            if (exitance.size() != m3 || local.size() != m3 || global.size() != m3 || alpha.size() != m3 ||
                nodes.size() != m1 || missing.size() != m1 || spread.size() != m1 ||
                knn_seconds.size() != m1 || query_seconds.size() != m1 || residual.size() != m1 ||
                gradient.size() != m3 || residual_mean.size() != m1 || (scale && scale->size() != m1))
                throw std::invalid_argument("integrate: output arrays have the wrong size");
            Results r{exitance.data(), local.data(), global.data(), alpha.data(), nodes.data(), missing.data(),
                      spread.data(), knn_seconds.data(), query_seconds.data(), residual.data(),
                      gradient.data(), residual_mean.data(), scale ? scale->data() : nullptr};
            nb::gil_scoped_release release;
            integrate(tree, profile, settings, q, r);
        },
        nb::arg("tree"), nb::arg("profile"), nb::arg("settings"), nb::arg("points"), nb::arg("irradiance"),
        nb::arg("groups").none(), nb::arg("exitance"), nb::arg("local"), nb::arg("global_"), nb::arg("alpha"),
        nb::arg("nodes"), nb::arg("missing"), nb::arg("spread"),
        nb::arg("knn_seconds"), nb::arg("query_seconds"), nb::arg("residual"), nb::arg("gradient"),
        nb::arg("residual_mean"), nb::arg("scale").none() = nb::none(), nb::arg("normals").none() = nb::none());

    m.def(
        "brute_force",
        [](const PointTree &tree, const Profile &profile, In<double> points, std::optional<In<int32_t>> groups,
           Out<double> exitance, int threads, std::optional<In<float>> irradiance) {
            Queries q = make_queries(points, irradiance ? &*irradiance : nullptr, groups);
            if (exitance.size() != size_t(3 * q.m)) throw std::invalid_argument("brute_force: output size");
            double *out = exitance.data();
            nb::gil_scoped_release release;
            brute_force(tree, profile, q, out, threads);
        },
        nb::arg("tree"), nb::arg("profile"), nb::arg("points"), nb::arg("groups").none(), nb::arg("exitance"),
        nb::arg("threads"), nb::arg("irradiance").none() = nb::none());

    // for tests: the per-point loops' vector path (AVX2, where the processor has it) on or off
    m.def("_set_leaf_simd", &set_leaf_simd, nb::arg("enabled"));
    m.def("_leaf_simd", &leaf_simd);
}
