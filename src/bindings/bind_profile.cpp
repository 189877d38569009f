// Bindings for pointsss/profile.h.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/array.h>
#include <nanobind/stl/shared_ptr.h>

#include "pointsss/profile.h"

namespace nb = nanobind;
using namespace pointsss;

using Radii = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Out3 = nb::ndarray<double, nb::shape<-1, 3>, nb::c_contig, nb::device::cpu>;

void bind_profile(nb::module_ &m) {
    nb::class_<Profile>(m, "Profile", "Diffusion profile Rd(r) per RGB channel (units: per scene unit)")
        .def_static("dipole", &Profile::dipole, nb::arg("sigma_a"), nb::arg("sigma_s_prime"), nb::arg("eta"),
                    nb::arg("local_albedo") = std::array<double, 3>{-1.0, -1.0, -1.0})
        .def_static("burley", &Profile::burley, nb::arg("albedo"), nb::arg("mfp"), nb::arg("eta"))
        .def_static("tabulated", &Profile::tabulated, nb::arg("shapes"), nb::arg("albedo"), nb::arg("mfp"),
                    nb::arg("eta"))
        .def_prop_ro("kind", [](const Profile &p) { return static_cast<int>(p.kind()); })
        .def_prop_ro("eta", &Profile::eta)
        .def_prop_ro("max_radius", &Profile::max_radius)
        .def("local", [](const Profile &p) { return std::array<bool, 3>{p.is_local(0), p.is_local(1), p.is_local(2)}; })
        .def("total", [](const Profile &p) { return std::array<double, 3>{p.total(0), p.total(1), p.total(2)}; })
        .def("radius", [](const Profile &p) { return std::array<double, 3>{p.radius(0), p.radius(1), p.radius(2)}; })
        .def("sigma_tr", [](const Profile &p) {
            return std::array<double, 3>{p.channel(0).sigma_tr, p.channel(1).sigma_tr, p.channel(2).sigma_tr};
        })
        .def("alpha_prime", [](const Profile &p) {
            return std::array<double, 3>{p.channel(0).alpha_prime, p.channel(1).alpha_prime,
                                         p.channel(2).alpha_prime};
        })
        .def("rd_into", [](const Profile &p, Radii r, Out3 out) {
            if (out.shape(0) != r.shape(0)) throw std::invalid_argument("rd: output has the wrong length");
            const double *rp = r.data();
            double *op = out.data();
            nb::gil_scoped_release release;
            for (size_t i = 0; i < r.shape(0); ++i)
                for (int c = 0; c < 3; ++c) op[3 * i + c] = p.rd(rp[i], c);
        })
        .def("local_term_into", [](const Profile &p, Radii alpha, int weight, Out3 out) {
            if (out.shape(0) != alpha.shape(0)) throw std::invalid_argument("local_term: output has the wrong length");
            if (weight < 0 || weight > 2) throw std::invalid_argument("unknown weight");
            const double *ap = alpha.data();
            double *op = out.data();
            nb::gil_scoped_release release;
            for (size_t i = 0; i < alpha.shape(0); ++i)
                for (int c = 0; c < 3; ++c) op[3 * i + c] = p.local_term(ap[i], c, static_cast<Weight>(weight));
        });
    m.def("dipole_total_reflectance", &dipole_total_reflectance, nb::arg("alpha_prime"), nb::arg("eta"));
    m.def("dipole_alpha_prime_from_albedo", &dipole_alpha_prime_from_albedo, nb::arg("albedo"), nb::arg("eta"));
    m.def("fresnel_diffuse_reflectance", &fresnel_diffuse_reflectance, nb::arg("eta"));
}
