// Shared by the bindings of the integrators: the array types they take and their query batch.
#pragma once

#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/optional.h>

#include <optional>
#include <stdexcept>

#include "pointsss/integrator.h"

namespace pointsss::bindings {

template <class T>
using In = nanobind::ndarray<const T, nanobind::c_contig, nanobind::device::cpu>;
template <class T>
using Out = nanobind::ndarray<T, nanobind::c_contig, nanobind::device::cpu>;

// The query batch of (m,3) points, with (m,3) irradiance and (m,) groups when given (lengths checked).
inline Queries make_queries(const In<double> &points, const In<float> *irradiance,
                            const std::optional<In<int32_t>> &groups) {
    Queries q;
    q.m = int64_t(points.size() / 3);
    q.points = points.data();
    if (irradiance) {
        if (irradiance->size() != size_t(3 * q.m)) throw std::invalid_argument("irradiance length");
        q.irradiance = irradiance->data();
    }
    if (groups) {
        if (groups->size() != size_t(q.m)) throw std::invalid_argument("groups length");
        q.groups = groups->data();
    }
    return q;
}

}  // namespace pointsss::bindings
