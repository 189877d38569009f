// Bindings for pointsss/tabulated_profile.h.
#include <nanobind/nanobind.h>
#include <nanobind/stl/shared_ptr.h>
#include <nanobind/stl/vector.h>

#include "pointsss/tabulated_profile.h"

namespace nb = nanobind;
using namespace pointsss;

void bind_tabulated_profile(nb::module_ &m) {
    nb::class_<TabulatedShapes>(m, "TabulatedShapes", "Profiles tabulated over albedo x ln(r/mfp), per node ln Rd")
        .def_static("make", &TabulatedShapes::make, nb::arg("albedo"), nb::arg("log_r"), nb::arg("log_rd"))
        .def_prop_ro("nodes", &TabulatedShapes::nodes)
        .def_prop_ro("radii", &TabulatedShapes::radii)
        .def("node_albedo", &TabulatedShapes::node_albedo, nb::arg("j"))
        .def("integral", &TabulatedShapes::integral, nb::arg("j"))
        .def("rd", &TabulatedShapes::rd, nb::arg("j"), nb::arg("r"));
}
