// Bindings for pointsss/point_tree.h. Arrays come in as numpy views (no copy)
// and go out as read-only views owned by the tree object.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/array.h>
#include <nanobind/stl/optional.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/vector.h>

#include <cstring>
#include <optional>
#include <stdexcept>

#include "pointsss/parallel.h"
#include "pointsss/point_tree.h"

namespace nb = nanobind;
using namespace pointsss;

namespace {

template <class T>
using In = nb::ndarray<const T, nb::c_contig, nb::device::cpu>;

template <class T>
nb::object view(nb::handle owner, const std::vector<T> &v, std::initializer_list<size_t> shape) {
    static const T empty{};
    const T *data = v.empty() ? &empty : v.data();
    return nb::ndarray<nb::numpy, const T>(data, shape, owner).cast();
}

template <class T>
void copy_into(std::vector<T> &dst, const In<T> &src, size_t expected, const char *name) {
    if (src.size() != expected)
        throw std::invalid_argument(std::string("tree array '") + name + "' has " + std::to_string(src.size()) +
                                    " values, expected " + std::to_string(expected));
    dst.assign(src.data(), src.data() + expected);
}

}  // namespace

void bind_point_tree(nb::module_ &m) {
    nb::class_<PointTree>(m, "PointTree", "Morton-ordered, chunked point tree (see docs/architecture.md)")
        .def_static(
            "build",
            [](In<double> positions, In<float> normals, In<float> areas, In<float> irradiance,
               std::optional<In<int32_t>> groups, int64_t leaf_size, int64_t chunk_size, int threads, int ordering,
               bool keep_order) {
                BuildInput in;
                in.n = static_cast<int64_t>(areas.shape(0));
                if (positions.size() != size_t(3 * in.n) || normals.size() != size_t(3 * in.n) ||
                    irradiance.size() != size_t(3 * in.n))
                    throw std::invalid_argument("build: array lengths disagree");
                in.positions = positions.data();
                in.normals = normals.data();
                in.areas = areas.data();
                in.irradiance = irradiance.data();
                if (groups) {
                    if (groups->size() != size_t(in.n)) throw std::invalid_argument("build: groups length");
                    in.groups = groups->data();
                }
                nb::gil_scoped_release release;
                return PointTree::build(in, leaf_size, chunk_size, threads, ordering, keep_order);
            },
            nb::arg("positions"), nb::arg("normals"), nb::arg("areas"), nb::arg("irradiance"),
            nb::arg("groups").none(), nb::arg("leaf_size"), nb::arg("chunk_size"), nb::arg("threads"), nb::arg("ordering") = 1,
            nb::arg("keep_order") = true)
        .def_static(
            "from_points",
            // the chunk trees are rebuilt from the points (one pass per chunk, the GIL released);
            // the top tree spans chunks that may not be present, so it comes as stored
            [](std::array<double, 3> origin, std::array<int64_t, 4> meta, std::vector<int64_t> chunk_ids,
               In<float> position, In<uint16_t> normal, In<float> area, In<float> irradiance, In<int32_t> group,
               In<float> top_lo, In<float> top_hi, In<float> top_centroid, In<float> top_area,
               In<float> top_irradiance, In<int32_t> top_group, int threads) {
                PointTree t;
                t.set_layout(meta[0], meta[1], meta[2], meta[3]);
                t.origin = origin;
                t.set_slots(chunk_ids);
                size_t n = 0;
                for (int64_t c : chunk_ids) n += size_t(t.chunk_count(c));
                const size_t nt = size_t(2 * t.top_leaves - 1);
                copy_into(t.position, position, 3 * n, "position");
                copy_into(t.normal, normal, 2 * n, "normal");
                copy_into(t.area, area, n, "area");
                copy_into(t.irradiance, irradiance, 3 * n, "irradiance");
                copy_into(t.group, group, n, "group");
                copy_into(t.top.lo, top_lo, 3 * nt, "top_lo");
                copy_into(t.top.hi, top_hi, 3 * nt, "top_hi");
                copy_into(t.top.centroid, top_centroid, 3 * nt, "top_centroid");
                copy_into(t.top.area, top_area, nt, "top_area");
                copy_into(t.top.irradiance, top_irradiance, 3 * nt, "top_irradiance");
                copy_into(t.top.group, top_group, nt, "top_group");
                {
                    nb::gil_scoped_release release;
                    t.build_nodes(threads);
                }
                return t;
            })
        .def_prop_ro("n_total", [](const PointTree &t) { return t.n_total; })
        .def_prop_ro("n_local", &PointTree::n_local)
        .def_prop_ro("chunk_size", [](const PointTree &t) { return t.chunk_size; })
        .def_prop_ro("leaf_size", [](const PointTree &t) { return t.leaf_size; })
        .def_prop_ro("n_chunks", [](const PointTree &t) { return t.n_chunks; })
        .def_prop_ro("nodes_per_chunk", [](const PointTree &t) { return t.nodes_per_chunk; })
        .def_prop_ro("top_nodes", [](const PointTree &t) { return 2 * t.top_leaves - 1; })
        .def_prop_ro("origin", [](const PointTree &t) { return t.origin; })
        .def_prop_ro("nbytes", &PointTree::nbytes)
        .def_prop_ro("has_order", [](const PointTree &t) { return t.has_order; })
        .def_prop_ro("slot_chunk", [](const PointTree &t) { return t.slot_chunk; })
        .def("view", [](nb::handle self, const std::string &name) -> nb::object {
            const PointTree &t = nb::cast<const PointTree &>(self);
            const size_t n = size_t(t.n_local());
            const size_t nn = size_t(t.nodes.size()), nt = size_t(t.top.size());
            if (name == "position") return view(self, t.position, {n, 3});
            if (name == "normal") return view(self, t.normal, {n, 2});
            if (name == "area") return view(self, t.area, {n});
            if (name == "irradiance") return view(self, t.irradiance, {n, 3});
            if (name == "group") return view(self, t.group, {n});
            if (name == "order") return view(self, t.order, {t.order.size()});
            if (name == "node_lo") return view(self, t.nodes.lo, {nn, 3});
            if (name == "node_hi") return view(self, t.nodes.hi, {nn, 3});
            if (name == "node_centroid") return view(self, t.nodes.centroid, {nn, 3});
            if (name == "node_area") return view(self, t.nodes.area, {nn});
            if (name == "node_irradiance") return view(self, t.nodes.irradiance, {nn, 3});
            if (name == "node_group") return view(self, t.nodes.group, {nn});
            if (name == "top_lo") return view(self, t.top.lo, {nt, 3});
            if (name == "top_hi") return view(self, t.top.hi, {nt, 3});
            if (name == "top_centroid") return view(self, t.top.centroid, {nt, 3});
            if (name == "top_area") return view(self, t.top.area, {nt});
            if (name == "top_irradiance") return view(self, t.top.irradiance, {nt, 3});
            if (name == "top_group") return view(self, t.top.group, {nt});
            throw std::invalid_argument("no tree array named '" + name + "'");
        })
        .def("knn_into",
             [](const PointTree &t, In<double> points, int k, std::optional<In<int32_t>> groups,
                nb::ndarray<double, nb::c_contig, nb::device::cpu> dist,
                nb::ndarray<int64_t, nb::c_contig, nb::device::cpu> index, int threads) {
                 const int64_t m = int64_t(points.size() / 3);
                 if (dist.size() != size_t(m * k) || index.size() != size_t(m * k))
                     throw std::invalid_argument("knn: output arrays have the wrong size");
                 if (groups && groups->size() != size_t(m)) throw std::invalid_argument("knn: groups length");
                 const double *pp = points.data();
                 const int32_t *gp = groups ? groups->data() : nullptr;
                 double *dp = dist.data();
                 int64_t *ip = index.data();
                 nb::gil_scoped_release release;
                 parallel_for(m, 64, threads, [&](int64_t b, int64_t e) {
                     for (int64_t i = b; i < e; ++i) {
                         double q[3];
                         for (int a = 0; a < 3; ++a) q[a] = pp[3 * i + a] - t.origin[a];
                         t.knn(q, k, gp ? gp[i] : -1, dp + i * k, ip + i * k);
                     }
                 });
             });
}
