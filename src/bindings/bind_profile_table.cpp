// Bindings for pointsss/profile_table.h and the per-point integrators of pointsss/integrator.h.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/optional.h>
#include <nanobind/stl/shared_ptr.h>

#include <optional>
#include <stdexcept>

#include "pointsss/integrator.h"
#include "pointsss/profile_table.h"
#include "queries.h"

namespace nb = nanobind;
using namespace pointsss;

using bindings::In;
using bindings::make_queries;
using bindings::Out;

namespace {

// per-point (m,3) albedo and mean free path
PointParams point_params(const In<double> &albedo, const In<double> &mfp, int64_t m) {
    if (albedo.size() != size_t(3 * m) || mfp.size() != size_t(3 * m))
        throw std::invalid_argument("albedo and mfp must be (m,3), one row per point");
    return PointParams{albedo.data(), mfp.data()};
}

}  // namespace

void bind_profile_table(nb::module_ &m) {
    nb::class_<ProfileTable>(m, "ProfileTable", "Profiles over albedo x r/mfp, for per-point parameters")
        .def_static("build", [](int kind, double eta, std::shared_ptr<const TabulatedShapes> shapes) {
            if (kind < 0 || kind > 2) throw std::invalid_argument("unknown profile kind");
            nb::gil_scoped_release release;
            return ProfileTable::build(static_cast<ProfileKind>(kind), eta, std::move(shapes));
        }, nb::arg("kind"), nb::arg("eta"), nb::arg("shapes").none() = nb::none())
        .def_prop_ro("kind", [](const ProfileTable &t) { return static_cast<int>(t.kind()); })
        .def_prop_ro("eta", &ProfileTable::eta)
        .def_prop_ro("nodes", &ProfileTable::nodes)
        .def("node_albedo", &ProfileTable::node_albedo, nb::arg("j"))
        .def("evaluate_into", [](const ProfileTable &t, In<double> r, In<double> albedo, In<double> mfp, int what,
                                 int weight, Out<double> out) {
            // what: 0 Rd(r), 1 T(r) (r as alpha), 2 total, 3 radius; per point its own parameters
            const int64_t n = int64_t(r.size());
            const PointParams p = point_params(albedo, mfp, n);
            if (out.size() != size_t(3 * n)) throw std::invalid_argument("output has the wrong size");
            if (weight < 0 || weight > 2 || what < 0 || what > 3) throw std::invalid_argument("unknown quantity");
            const double *rp = r.data();
            double *op = out.data();
            nb::gil_scoped_release release;
            for (int64_t i = 0; i < n; ++i) {
                const PointProfile pp(t, &p.albedo[3 * i], &p.mfp[3 * i]);
                for (int c = 0; c < 3; ++c) {
                    double v = 0.0;
                    if (what == 0) v = pp.rd(rp[i], c);
                    else if (what == 1) v = pp.local_term(rp[i], c, static_cast<Weight>(weight));
                    else if (what == 2) v = pp.total(c);
                    else v = pp.max_radius();
                    op[3 * i + c] = v;
                }
            }
        });

    m.def(
        "integrate_varying",
        [](const PointTree &tree, const ProfileTable &table, const IntegratorSettings &settings, In<double> points,
           In<float> irradiance, std::optional<In<int32_t>> groups, In<double> albedo, In<double> mfp,
           Out<double> exitance, Out<double> local, Out<double> global, Out<double> alpha, Out<int64_t> nodes,
           Out<int64_t> missing, Out<double> spread, Out<double> knn_seconds, Out<double> query_seconds,
           Out<double> residual, Out<double> gradient, Out<double> residual_mean, std::optional<Out<double>> scale,
           std::optional<In<float>> normals) {
            Queries q = make_queries(points, &irradiance, groups);
            if (normals) {
                if (normals->size() != size_t(3 * q.m)) throw std::invalid_argument("normals length");
                q.normals = normals->data();
            }
            const PointParams p = point_params(albedo, mfp, q.m);
            const size_t m3 = size_t(3 * q.m), m1 = size_t(q.m);
            if (exitance.size() != m3 || local.size() != m3 || global.size() != m3 || alpha.size() != m3 ||
                nodes.size() != m1 || missing.size() != m1 || spread.size() != m1 || knn_seconds.size() != m1 ||
                query_seconds.size() != m1 || residual.size() != m1 || gradient.size() != m3 ||
                residual_mean.size() != m1 || (scale && scale->size() != m1))
                throw std::invalid_argument("integrate_varying: output arrays have the wrong size");
            Results r{exitance.data(), local.data(), global.data(), alpha.data(), nodes.data(), missing.data(),
                      spread.data(), knn_seconds.data(), query_seconds.data(), residual.data(),
                      gradient.data(), residual_mean.data(), scale ? scale->data() : nullptr};
            nb::gil_scoped_release release;
            integrate_varying(tree, table, settings, q, p, r);
        },
        nb::arg("tree"), nb::arg("table"), nb::arg("settings"), nb::arg("points"), nb::arg("irradiance"),
        nb::arg("groups").none(), nb::arg("albedo"), nb::arg("mfp"), nb::arg("exitance"), nb::arg("local"),
        nb::arg("global_"), nb::arg("alpha"), nb::arg("nodes"), nb::arg("missing"), nb::arg("spread"),
        nb::arg("knn_seconds"), nb::arg("query_seconds"), nb::arg("residual"), nb::arg("gradient"),
        nb::arg("residual_mean"), nb::arg("scale").none() = nb::none(), nb::arg("normals").none() = nb::none());

    m.def(
        "brute_force_varying",
        [](const PointTree &tree, const ProfileTable &table, In<double> points, std::optional<In<int32_t>> groups,
           In<double> albedo, In<double> mfp, Out<double> exitance, int threads,
           std::optional<In<float>> irradiance) {
            Queries q = make_queries(points, irradiance ? &*irradiance : nullptr, groups);
            const PointParams p = point_params(albedo, mfp, q.m);
            if (exitance.size() != size_t(3 * q.m)) throw std::invalid_argument("brute_force_varying: output size");
            double *o = exitance.data();
            nb::gil_scoped_release release;
            brute_force_varying(tree, table, q, p, o, threads);
        },
        nb::arg("tree"), nb::arg("table"), nb::arg("points"), nb::arg("groups").none(), nb::arg("albedo"),
        nb::arg("mfp"), nb::arg("exitance"), nb::arg("threads"), nb::arg("irradiance").none() = nb::none());
}
