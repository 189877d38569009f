// Embree 3 scene of a shot's triangles (see pointsss/ray_scene.h).
#include "pointsss/ray_scene.h"

#include <embree3/rtcore.h>

#include <cmath>
#include <limits>
#include <stdexcept>

#include "pointsss/parallel.h"

namespace pointsss {

namespace {

// rays per block handed to one thread: large enough to amortise the hand-out, small enough to balance
constexpr int64_t kRayBlock = 2048;

RTCDevice dev(void *p) { return static_cast<RTCDevice>(p); }
RTCScene scn(void *p) { return static_cast<RTCScene>(p); }

const char *error_name(RTCError code) {
    switch (code) {
        case RTC_ERROR_NONE: return "no error";
        case RTC_ERROR_INVALID_ARGUMENT: return "invalid argument";
        case RTC_ERROR_INVALID_OPERATION: return "invalid operation";
        case RTC_ERROR_OUT_OF_MEMORY: return "out of memory";
        case RTC_ERROR_UNSUPPORTED_CPU: return "unsupported CPU";
        case RTC_ERROR_CANCELLED: return "cancelled";
        default: return "unknown error";
    }
}

RTCRay make_ray(const float *org, const float *dir, const float *tfar, int64_t i) {
    RTCRay r;
    r.org_x = org[3 * i];
    r.org_y = org[3 * i + 1];
    r.org_z = org[3 * i + 2];
    r.dir_x = dir[3 * i];
    r.dir_y = dir[3 * i + 1];
    r.dir_z = dir[3 * i + 2];
    r.tnear = 0.0f;
    r.tfar = tfar[i];
    r.time = 0.0f;
    r.mask = 0xFFFFFFFFu;
    r.id = 0;
    r.flags = 0;
    return r;
}

}  // namespace

struct ErrorSink {
    static void on_error(void *self, RTCError code, const char *message) {
        auto *scene = static_cast<RayScene *>(self);
        if (scene->error_kind_.empty()) {
            scene->error_kind_ = error_name(code);
            scene->error_ = message ? message : "";
        }
    }
};

struct MemorySink {
    // Embree asks before each allocation (bytes > 0, post false: false refuses it, and the build fails
    // as out of memory), tells of allocations it cannot refuse (post true) and of releases (bytes < 0)
    static bool on_memory(void *self, ssize_t bytes, bool post) {
        auto *scene = static_cast<RayScene *>(self);
        const int64_t used = scene->memory_used_.fetch_add(bytes) + bytes;
        if (bytes > 0 && !post && used > scene->memory_limit_) {
            scene->memory_used_.fetch_sub(bytes);  // refused: never allocated
            return false;
        }
        return true;
    }
};

RayScene::RayScene(int threads, int64_t memory_limit) : memory_limit_(memory_limit) {
    const std::string config = "threads=" + std::to_string(resolve_threads(threads));
    device_ = rtcNewDevice(config.c_str());
    if (!device_) throw EmbreeError("device", error_name(rtcGetDeviceError(nullptr)), "");
    rtcSetDeviceErrorFunction(dev(device_), &ErrorSink::on_error, this);
    if (memory_limit_ > 0) rtcSetDeviceMemoryMonitorFunction(dev(device_), &MemorySink::on_memory, this);
    scene_ = rtcNewScene(dev(device_));
    rtcSetSceneFlags(scn(scene_), RTC_SCENE_FLAG_ROBUST);
    rtcSetSceneBuildQuality(scn(scene_), RTC_BUILD_QUALITY_MEDIUM);
    check("new scene");
}

RayScene::~RayScene() {
    if (scene_) rtcReleaseScene(scn(scene_));
    for (auto &p : protos_) rtcReleaseScene(scn(p.scene));
    if (device_) rtcReleaseDevice(dev(device_));
}

void RayScene::check(const char *what) {
    if (!error_kind_.empty()) {
        EmbreeError err(what, error_kind_, error_);
        error_.clear();
        error_kind_.clear();
        throw err;
    }
}

void *RayScene::new_triangles(const float *vertices, int64_t nv, const uint32_t *triangles, int64_t nt) {
    if (nv <= 0 || nt <= 0) throw std::invalid_argument("a ray-scene mesh needs vertices and triangles");
    if (nv > int64_t(std::numeric_limits<uint32_t>::max()) || nt > int64_t(std::numeric_limits<uint32_t>::max()))
        throw std::invalid_argument("a ray-scene mesh has more than 2^32-1 vertices or triangles");
    RTCGeometry g = rtcNewGeometry(dev(device_), RTC_GEOMETRY_TYPE_TRIANGLE);
    rtcSetSharedGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, vertices, 0, 3 * sizeof(float),
                               static_cast<size_t>(nv));
    rtcSetSharedGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, triangles, 0, 3 * sizeof(uint32_t),
                               static_cast<size_t>(nt));
    rtcCommitGeometry(g);
    check("triangle geometry");
    return g;
}

int RayScene::add_prototype(const float *vertices, int64_t nv, const uint32_t *triangles, int64_t nt) {
    if (committed_) throw std::logic_error("the ray scene is committed: no more prototypes");
    RTCGeometry g = static_cast<RTCGeometry>(new_triangles(vertices, nv, triangles, nt));
    RTCScene s = rtcNewScene(dev(device_));
    rtcSetSceneFlags(s, RTC_SCENE_FLAG_ROBUST);
    rtcSetSceneBuildQuality(s, RTC_BUILD_QUALITY_MEDIUM);
    rtcAttachGeometryByID(s, g, 0);
    rtcReleaseGeometry(g);
    check("prototype scene");
    protos_.push_back({s, {vertices, triangles, nt}});
    return static_cast<int>(protos_.size() - 1);
}

void RayScene::add_mesh(int32_t mesh, const float *vertices, int64_t nv, const uint32_t *triangles, int64_t nt) {
    if (committed_) throw std::logic_error("the ray scene is committed: no more meshes");
    RTCGeometry g = static_cast<RTCGeometry>(new_triangles(vertices, nv, triangles, nt));
    Geom geom{mesh, -1, {vertices, triangles, nt}, {1, 0, 0, 0, 1, 0, 0, 0, 1}};
    rtcAttachGeometryByID(scn(scene_), g, static_cast<unsigned>(geoms_.size()));
    rtcReleaseGeometry(g);
    check("mesh geometry");
    geoms_.push_back(geom);
}

void RayScene::add_instance(int32_t mesh, int prototype, const double xf[12]) {
    if (committed_) throw std::logic_error("the ray scene is committed: no more instances");
    if (prototype < 0 || prototype >= static_cast<int>(protos_.size()))
        throw std::invalid_argument("instance of prototype " + std::to_string(prototype) + ", not one of the " +
                                    std::to_string(protos_.size()) + " added");
    // Embree's column-major 3x4: the columns of L, then t
    float cm[12];
    for (int c = 0; c < 4; ++c)
        for (int r = 0; r < 3; ++r) cm[3 * c + r] = static_cast<float>(xf[4 * r + c]);
    RTCGeometry g = rtcNewGeometry(dev(device_), RTC_GEOMETRY_TYPE_INSTANCE);
    rtcSetGeometryInstancedScene(g, scn(protos_[prototype].scene));
    rtcSetGeometryTimeStepCount(g, 1);
    rtcSetGeometryTransform(g, 0, RTC_FORMAT_FLOAT3X4_COLUMN_MAJOR, cm);
    rtcCommitGeometry(g);
    Geom geom{mesh, prototype, {nullptr, nullptr, 0}, {}};
    // cof(L): (L a) x (L b) = cof(L) (a x b), in double from the float64 transform
    auto L = [&](int r, int c) { return xf[4 * r + c]; };
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) {
            const int r1 = (r + 1) % 3, r2 = (r + 2) % 3, c1 = (c + 1) % 3, c2 = (c + 2) % 3;
            geom.cofactor[3 * r + c] = L(r1, c1) * L(r2, c2) - L(r1, c2) * L(r2, c1);
        }
    rtcAttachGeometryByID(scn(scene_), g, static_cast<unsigned>(geoms_.size()));
    rtcReleaseGeometry(g);
    check("instance geometry");
    geoms_.push_back(geom);
}

void RayScene::commit() {
    std::lock_guard<std::mutex> lock(commit_mutex_);
    if (committed_) return;
    for (auto &p : protos_) rtcCommitScene(scn(p.scene));
    check("prototype BVH build");
    rtcCommitScene(scn(scene_));
    check("BVH build");
    committed_ = true;
}

void RayScene::geometric_normal(const Geom &g, uint32_t prim, double *ng) const {
    const Mesh &m = g.prototype < 0 ? g.own : protos_[g.prototype].mesh;
    const uint32_t *tri = m.triangles + 3 * static_cast<int64_t>(prim);
    const float *p0 = m.vertices + 3 * static_cast<int64_t>(tri[0]);
    const float *p1 = m.vertices + 3 * static_cast<int64_t>(tri[1]);
    const float *p2 = m.vertices + 3 * static_cast<int64_t>(tri[2]);
    const double e1[3] = {double(p1[0]) - p0[0], double(p1[1]) - p0[1], double(p1[2]) - p0[2]};
    const double e2[3] = {double(p2[0]) - p0[0], double(p2[1]) - p0[1], double(p2[2]) - p0[2]};
    const double n[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]};
    double w[3];
    for (int r = 0; r < 3; ++r)
        w[r] = g.cofactor[3 * r] * n[0] + g.cofactor[3 * r + 1] * n[1] + g.cofactor[3 * r + 2] * n[2];
    const double len = std::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    for (int r = 0; r < 3; ++r) ng[r] = len > 0.0 ? w[r] / len : 0.0;
}

void RayScene::occluded(int64_t m, const float *org, const float *dir, const float *tfar, uint8_t *out,
                        int threads) {
    commit();
    RTCScene s = scn(scene_);
    parallel_for(m, kRayBlock, threads, [&](int64_t lo, int64_t hi) {
        RTCIntersectContext ctx;
        rtcInitIntersectContext(&ctx);
        for (int64_t i = lo; i < hi; ++i) {
            RTCRay r = make_ray(org, dir, tfar, i);
            rtcOccluded1(s, &ctx, &r);
            out[i] = r.tfar < 0.0f ? 1 : 0;  // Embree sets tfar to -inf on a hit
        }
    });
}

void RayScene::intersect(int64_t m, const float *org, const float *dir, const float *tfar, const FirstHits &out,
                         int threads) {
    commit();
    RTCScene s = scn(scene_);
    const uint32_t n_geoms = static_cast<uint32_t>(geoms_.size());
    parallel_for(m, kRayBlock, threads, [&](int64_t lo, int64_t hi) {
        RTCIntersectContext ctx;
        rtcInitIntersectContext(&ctx);
        for (int64_t i = lo; i < hi; ++i) {
            RTCRayHit rh;
            rh.ray = make_ray(org, dir, tfar, i);
            rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
            rh.hit.primID = RTC_INVALID_GEOMETRY_ID;
            rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
            rtcIntersect1(s, &ctx, &rh);
            const uint32_t top = rh.hit.instID[0] != RTC_INVALID_GEOMETRY_ID ? rh.hit.instID[0] : rh.hit.geomID;
            if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID || top >= n_geoms) {
                out.mesh[i] = -1;
                out.prim[i] = -1;
                out.u[i] = out.v[i] = 0.0f;
                out.ng[3 * i] = out.ng[3 * i + 1] = out.ng[3 * i + 2] = 0.0;
                continue;
            }
            const Geom &g = geoms_[top];
            out.t[i] = rh.ray.tfar;
            out.mesh[i] = g.mesh;
            out.prim[i] = static_cast<int32_t>(rh.hit.primID);
            out.u[i] = rh.hit.u;
            out.v[i] = rh.hit.v;
            geometric_normal(g, rh.hit.primID, out.ng + 3 * i);
        }
    });
}

}  // namespace pointsss
