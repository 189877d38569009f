// Bindings for pointsss/ray_scene.h. Vertex and index arrays are shared with
// Embree, not copied: the Python object that adds them keeps them alive (see
// pointsss.lighting.rays.RayScene). Queries release the GIL.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/string.h>

#include <cstring>
#include <stdexcept>
#include <string>

#include <embree3/rtcore_config.h>

#include "pointsss/ray_scene.h"

namespace nb = nanobind;
using namespace pointsss;

namespace {

template <class T>
using In = nb::ndarray<const T, nb::c_contig, nb::device::cpu>;

template <class T>
nb::ndarray<nb::numpy, T> owned(size_t n, std::initializer_list<size_t> shape) {
    T *data = new T[n > 0 ? n : 1];
    nb::capsule owner(data, [](void *p) noexcept { delete[] static_cast<T *>(p); });
    return nb::ndarray<nb::numpy, T>(data, shape, owner);
}

void check_rows3(const char *name, size_t ndim, size_t cols) {
    if (ndim != 2 || cols != 3) throw std::invalid_argument(std::string(name) + " must have shape (N, 3)");
}

// vertices rows [first, first + nv) with the row after them readable (Embree's 16-byte loads)
const float *vertex_rows(const In<float> &v, int64_t first, int64_t nv) {
    check_rows3("vertices", v.ndim(), v.ndim() == 2 ? v.shape(1) : 0);
    if (first < 0 || nv <= 0 || first + nv + 1 > static_cast<int64_t>(v.shape(0)))
        throw std::invalid_argument("vertices: rows [" + std::to_string(first) + ", " + std::to_string(first + nv) +
                                    ") and one padding row do not fit in " + std::to_string(v.shape(0)) + " rows");
    return v.data() + 3 * first;
}

const uint32_t *triangle_rows(const In<uint32_t> &t, int64_t nv) {
    check_rows3("triangles", t.ndim(), t.ndim() == 2 ? t.shape(1) : 0);
    const uint32_t *p = t.data();
    const size_t n = t.size();
    uint32_t hi = 0;
    for (size_t i = 0; i < n; ++i) hi = p[i] > hi ? p[i] : hi;
    if (n && static_cast<int64_t>(hi) >= nv)
        throw std::invalid_argument("triangles: index " + std::to_string(hi) + " lies outside the " +
                                    std::to_string(nv) + " vertices");
    return p;
}

int64_t ray_count(const In<float> &org, const In<float> &dir, const In<float> &tfar) {
    check_rows3("origins", org.ndim(), org.ndim() == 2 ? org.shape(1) : 0);
    const int64_t m = static_cast<int64_t>(org.shape(0));
    if (dir.size() != size_t(3 * m) || tfar.size() != size_t(m))
        throw std::invalid_argument("ray arrays disagree: origins " + std::to_string(m) + " rows, dirs " +
                                    std::to_string(dir.size() / 3) + ", tfar " + std::to_string(tfar.size()));
    return m;
}

}  // namespace

void bind_ray_scene(nb::module_ &m) {
    m.def("embree_version", [] { return std::string(RTC_VERSION_STRING); }, "The Embree version the core was built with.");
    nb::exception<EmbreeError>(m, "EmbreeError", PyExc_RuntimeError);
    nb::class_<RayScene>(m, "RayScene", "Embree 3 scene of triangle meshes and instances of prototypes")
        .def(nb::init<int, int64_t>(), nb::arg("threads") = 0, nb::arg("memory_limit") = 0)
        .def(
            "add_prototype",
            [](RayScene &s, In<float> vertices, int64_t first, int64_t nv, In<uint32_t> triangles) {
                const float *v = vertex_rows(vertices, first, nv);
                return s.add_prototype(v, nv, triangle_rows(triangles, nv), static_cast<int64_t>(triangles.shape(0)));
            },
            nb::arg("vertices"), nb::arg("first"), nb::arg("count"), nb::arg("triangles"),
            "A prototype's local triangles (shared, not copied); returns its id.")
        .def(
            "add_mesh",
            [](RayScene &s, int32_t mesh, In<float> vertices, int64_t first, int64_t nv, In<uint32_t> triangles) {
                const float *v = vertex_rows(vertices, first, nv);
                s.add_mesh(mesh, v, nv, triangle_rows(triangles, nv), static_cast<int64_t>(triangles.shape(0)));
            },
            nb::arg("mesh"), nb::arg("vertices"), nb::arg("first"), nb::arg("count"), nb::arg("triangles"),
            "A mesh in the scene's frame (shared, not copied), answering as index `mesh`.")
        .def(
            "add_instance",
            [](RayScene &s, int32_t mesh, int prototype, In<double> transform) {
                if (transform.size() != 12) throw std::invalid_argument("transform must have shape (3, 4)");
                s.add_instance(mesh, prototype, transform.data());
            },
            nb::arg("mesh"), nb::arg("prototype"), nb::arg("transform"),
            "Prototype placed by the row-major 3x4 [L | t] (world = L local + t), answering as index `mesh`.")
        .def("commit", [](RayScene &s) {
            nb::gil_scoped_release release;
            s.commit();
        })
        .def_prop_ro("n_geometries", &RayScene::n_geometries)
        .def_prop_ro("n_prototypes", &RayScene::n_prototypes)
        .def(
            "occluded",
            [](RayScene &s, In<float> org, In<float> dir, In<float> tfar, int threads) {
                const int64_t n = ray_count(org, dir, tfar);
                auto out = owned<bool>(size_t(n), {size_t(n)});
                static_assert(sizeof(bool) == 1, "bool must be one byte");
                {
                    nb::gil_scoped_release release;
                    s.occluded(n, org.data(), dir.data(), tfar.data(), reinterpret_cast<uint8_t *>(out.data()),
                               threads);
                }
                return out;
            },
            nb::arg("origins"), nb::arg("dirs"), nb::arg("tfar"), nb::arg("threads") = 0,
            "(M,) bool: the segment origin + t dir, 0 < t < tfar, hits a triangle.")
        .def(
            "intersect",
            [](RayScene &s, In<float> org, In<float> dir, In<float> tfar, int threads) {
                const size_t n = size_t(ray_count(org, dir, tfar));
                auto t = owned<float>(n, {n});
                auto mesh = owned<int32_t>(n, {n});
                auto prim = owned<int32_t>(n, {n});
                auto u = owned<float>(n, {n});
                auto v = owned<float>(n, {n});
                auto ng = owned<double>(3 * n, {n, 3});
                if (n) std::memcpy(t.data(), tfar.data(), n * sizeof(float));
                FirstHits hits{t.data(), mesh.data(), prim.data(), u.data(), v.data(), ng.data()};
                {
                    nb::gil_scoped_release release;
                    s.intersect(static_cast<int64_t>(n), org.data(), dir.data(), tfar.data(), hits, threads);
                }
                return nb::make_tuple(t, mesh, prim, u, v, ng);
            },
            nb::arg("origins"), nb::arg("dirs"), nb::arg("tfar"), nb::arg("threads") = 0,
            "First hits: (t, mesh, prim, u, v, ng); mesh -1 on a miss.");
}
