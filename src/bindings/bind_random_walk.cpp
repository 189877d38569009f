// Bindings for pointsss/random_walk.h.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/vector.h>

#include <stdexcept>

#include "pointsss/random_walk.h"

namespace nb = nanobind;
using namespace pointsss;

using Edges = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Out1 = nb::ndarray<double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Out3 = nb::ndarray<double, nb::shape<-1, 3>, nb::c_contig, nb::device::cpu>;

void bind_random_walk(nb::module_ &m) {
    m.def(
        "simulate_walk",
        [](double albedo, int64_t photons, uint64_t seed, Edges edges, double g, double eta, int angle_bins,
           int64_t max_collisions, int threads, double incidence_cosine) {
            WalkSettings s;
            s.photons = photons;
            s.seed = seed;
            s.g = g;
            s.eta = eta;
            s.edges.assign(edges.data(), edges.data() + edges.shape(0));
            s.angle_bins = angle_bins;
            s.max_collisions = max_collisions;
            s.threads = threads;
            s.incidence_cosine = incidence_cosine;
            WalkTally t;
            {
                nb::gil_scoped_release release;
                t = simulate_walk(albedo, s);
            }
            nb::dict d;
            d["single"] = t.single;
            d["multiple"] = t.multiple;
            d["beyond_single"] = t.beyond_single;
            d["beyond_multiple"] = t.beyond_multiple;
            d["absorbed"] = t.absorbed;
            d["lost"] = t.lost;
            d["collisions"] = t.collisions;
            d["angle"] = t.angle;
            return d;
        },
        nb::arg("albedo"), nb::arg("photons"), nb::arg("seed"), nb::arg("edges"), nb::arg("g"), nb::arg("eta"),
        nb::arg("angle_bins"), nb::arg("max_collisions"), nb::arg("threads"), nb::arg("incidence_cosine") = 1.0,
        "Photon counts of the random walk (pointsss/random_walk.h) per radial bin and exit cosine");
    m.def(
        "sample_free_paths_into",
        [](uint64_t seed, uint64_t stream, Out1 out) {
            Pcg32 rng(seed, stream);
            double *o = out.data();
            for (size_t i = 0; i < out.shape(0); ++i) o[i] = sample_free_path(rng);
        },
        nb::arg("seed"), nb::arg("stream"), nb::arg("out"), "Free path lengths (mean free paths) the walk draws");
    m.def(
        "sample_directions_into",
        [](uint64_t seed, uint64_t stream, double g, Out3 out) {
            if (!(g > -1.0 && g < 1.0)) throw std::invalid_argument("g must lie in (-1, 1)");
            Pcg32 rng(seed, stream);
            double *o = out.data();
            for (size_t i = 0; i < out.shape(0); ++i) {
                double d[3] = {0.0, 0.0, 1.0};  // scattered from +z: cos theta is d[2]
                sample_direction(rng, g, d);
                o[3 * i] = d[0]; o[3 * i + 1] = d[1]; o[3 * i + 2] = d[2];
            }
        },
        nb::arg("seed"), nb::arg("stream"), nb::arg("g"), nb::arg("out"),
        "Directions the walk scatters into from +z");
    m.def("fresnel_exit_reflectance", &fresnel_exit_reflectance, nb::arg("cos_i"), nb::arg("eta"));
}
