// The point cloud and its tree (docs/architecture.md, "Tree arrays").
// Points are sorted by (group, Morton code) and cut into chunks of
// chunk_size = leaf_size * 2^depth points. Each chunk holds an implicit binary
// tree in heap order over its nominal index range [0, chunk_size): node j at
// level l covers a 1/2^l slice of it, clipped to the chunk's real points, so a
// short last chunk is padded with empty nodes. A top tree in the same layout
// spans the chunks. Positions are float32 relative to a float64 origin.
#pragma once

#include <array>
#include <cstdint>
#include <vector>

namespace pointsss {

constexpr int32_t kGroupMixed = -1;
constexpr int32_t kGroupEmpty = -2;

// May a node of group node_group hold points of group g (g < 0: any)? Not when it is empty.
inline bool group_admits(int32_t node_group, int32_t g) {
    return node_group != kGroupEmpty && (g < 0 || node_group == kGroupMixed || node_group == g);
}

// Aggregates of a set of nodes (structure of arrays).
struct NodeArrays {
    std::vector<float> lo, hi, centroid;  // 3 per node, relative to origin
    std::vector<float> area;              // sum of areas
    std::vector<float> irradiance;        // 3 per node: sum E A / sum A
    std::vector<int32_t> group;           // group, kGroupMixed or kGroupEmpty
    void resize(int64_t n);
    int64_t size() const { return static_cast<int64_t>(area.size()); }
    int64_t nbytes() const;
};

struct BuildInput {
    const double *positions = nullptr;   // (n,3) world
    const float *normals = nullptr;      // (n,3)
    const float *areas = nullptr;        // (n,)
    const float *irradiance = nullptr;   // (n,3)
    const int32_t *groups = nullptr;     // (n,) or null (all 0)
    int64_t n = 0;
};

// Unit direction <-> 2 x uint16 on the octahedral map (Cigolle et al. 2014, "A survey of
// efficient representations for independent unit vectors"): under 0.004 degrees off.
// Non-unit input is normalised; a zero vector decodes to +z.
void encode_octahedral(const float n[3], uint16_t out[2]);

class PointTree {
public:
    // Sorts, chunks and aggregates. chunk_size is rounded up to leaf_size * 2^d.
    // keep_order: keep `order` (4 bytes per point) for callers that map back to the input.
    static PointTree build(const BuildInput &in, int64_t leaf_size, int64_t chunk_size, int threads, int ordering = 1,
                           bool keep_order = true);

    // geometry of the layout
    int64_t n_total = 0;        // points of the whole cloud (meta[0])
    int64_t chunk_size = 0;
    int64_t leaf_size = 0;
    int64_t n_chunks = 0;
    int depth = 0;              // chunk_size = leaf_size << depth
    int64_t nodes_per_chunk = 0;  // 2^(depth+1) - 1
    int64_t top_leaves = 1;       // next power of two >= n_chunks
    std::array<double, 3> origin{0, 0, 0};

    // present chunks (all of them unless partially loaded), in storage order
    std::vector<int64_t> slot_chunk;    // slot -> chunk id
    std::vector<int64_t> slot_offset;   // slot -> first point (local index)
    std::vector<int64_t> chunk_slot;    // chunk id -> slot or -1 when absent

    // per point, present points only, local index
    std::vector<float> position, area, irradiance;
    std::vector<uint16_t> normal;       // 2 per point: octahedral unit direction (encode_octahedral)
    std::vector<int32_t> group;
    std::vector<uint32_t> order;        // sorted -> input index (builds that keep it only)
    bool has_order = false;

    NodeArrays nodes;   // slot * nodes_per_chunk + j
    NodeArrays top;     // 2 * top_leaves - 1

    int64_t n_local() const { return static_cast<int64_t>(area.size()); }
    int64_t chunk_count(int64_t chunk) const;  // points in chunk (full cloud)
    int64_t nbytes() const;

    // Layout from meta alone (used by from_arrays).
    void set_layout(int64_t n_points, int64_t chunk_size, int64_t leaf_size, int64_t n_chunks);
    void set_slots(const std::vector<int64_t> &chunk_ids);
    // The chunk trees of the present chunks from their points, in one pass per chunk: the
    // same arithmetic as build, so a tree rebuilt from the same points is bit-identical.
    void build_nodes(int threads);

    // k nearest present points of group g (g < 0: any group); query relative to origin.
    // Writes k (dist, index) pairs sorted ascending; missing ones are (inf, -1).
    void knn(const double q[3], int k, int32_t g, double *dist, int64_t *index) const;
};

}  // namespace pointsss
