// Ray queries against the triangles of a shot, through Embree 3.
//
// Two levels: a mesh placed once goes into the top-level scene as its own
// triangle geometry; a prototype placed by several transforms is one Embree
// scene of its local triangles, built once, and each placement is an instance
// geometry of the top-level scene with its 3x4 transform. Every vertex and
// index buffer is shared with the caller (zero copy): the caller keeps them
// alive and unchanged for the life of the scene.
//
// Queries take whole batches of float32 rays (origins, directions, tfar; tnear
// is 0) and run over threads in fixed blocks; each ray's answer is computed by
// one thread from that ray alone, so results do not depend on the thread count.
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <string>
#include <vector>

namespace pointsss {

// An error Embree reported while the scene was built (raised in Python as pointsss._core.EmbreeError).
// what(): "Embree (<step>): <kind>: <Embree's message>", kind one of Embree's error names ("out of
// memory", "invalid argument", ...); kind() gives it alone.
class EmbreeError : public std::runtime_error {
public:
    EmbreeError(const std::string &step, const std::string &kind, const std::string &message)
        : std::runtime_error("Embree (" + step + "): " + kind + (message.empty() ? "" : ": " + message)),
          kind_(kind) {}
    const std::string &kind() const { return kind_; }

private:
    std::string kind_;
};

struct FirstHits {
    float *t;        // (M,) distance along the ray (in units of the direction's length); unchanged on a miss
    int32_t *mesh;   // (M,) mesh index (-1 on a miss)
    int32_t *prim;   // (M,) triangle index within that mesh (-1 on a miss)
    float *u, *v;    // (M,) barycentrics of the hit (hit = (1-u-v) p0 + u p1 + v p2)
    double *ng;      // (M,3) unit geometric normal, cross(p1-p0, p2-p0) in the scene's frame (zero on a miss)
};

class RayScene {
public:
    // threads: Embree's build threads (<= 0: all hardware threads); memory_limit: the bytes Embree may
    // allocate for the scene (0: no limit), past which a build fails as out of memory
    explicit RayScene(int threads, int64_t memory_limit = 0);
    ~RayScene();
    RayScene(const RayScene &) = delete;
    RayScene &operator=(const RayScene &) = delete;

    // A prototype's local triangles: vertices (nv,3) float32 with one readable row past the last
    // (Embree reads 16 bytes at a time), triangles (nt,3) uint32 < nv. Returns its id.
    int add_prototype(const float *vertices, int64_t nv, const uint32_t *triangles, int64_t nt);
    // A mesh in the top-level scene's frame, answering as `mesh`.
    void add_mesh(int32_t mesh, const float *vertices, int64_t nv, const uint32_t *triangles, int64_t nt);
    // Prototype `prototype` placed by the row-major 3x4 matrix [L | t] (world = L local + t), answering as `mesh`.
    void add_instance(int32_t mesh, int prototype, const double transform[12]);

    // Builds the BVHs (idempotent; the first query calls it too).
    void commit();

    // out[i] = 1 when the segment org + t dir, 0 < t < tfar, hits a triangle.
    void occluded(int64_t m, const float *org, const float *dir, const float *tfar, uint8_t *out, int threads);
    // The first hit of each ray.
    void intersect(int64_t m, const float *org, const float *dir, const float *tfar, const FirstHits &out,
                   int threads);

    int64_t n_geometries() const { return static_cast<int64_t>(geoms_.size()); }
    int64_t n_prototypes() const { return static_cast<int64_t>(protos_.size()); }

private:
    struct Mesh {  // a triangle buffer (a prototype's or a top-level mesh's)
        const float *vertices;
        const uint32_t *triangles;
        int64_t nt;
    };
    struct Geom {  // a top-level geometry: a mesh or an instance of a prototype
        int32_t mesh;
        int prototype;          // -1: a top-level mesh (then `own` holds its buffers)
        Mesh own;
        double cofactor[9];     // row-major: maps a local cross product to the world one
    };
    struct Proto {
        void *scene;            // RTCScene
        Mesh mesh;
    };

    void *device_ = nullptr;    // RTCDevice
    void *scene_ = nullptr;     // RTCScene, top level
    std::vector<Geom> geoms_;
    std::vector<Proto> protos_;
    bool committed_ = false;
    std::mutex commit_mutex_;
    std::string error_, error_kind_;
    int64_t memory_limit_ = 0;
    std::atomic<int64_t> memory_used_{0};

    void check(const char *what);
    void *new_triangles(const float *vertices, int64_t nv, const uint32_t *triangles, int64_t nt);
    void geometric_normal(const Geom &g, uint32_t prim, double *ng) const;
    friend struct ErrorSink;
    friend struct MemorySink;
};

}  // namespace pointsss
