#version 450
// RBF-SVM preclassification, support vectors from uniform blocks: every
// invocation of a dispatch reads the same record at the same time, which
// drivers serve from a broadcast/constant path (lavapipe hoists uniform
// loads; it does not for storage buffers or shared memory). The support
// vectors are split into chunks of one 16 KiB block each; one dispatch per
// chunk adds its kernel sum to a partial-sum image, the last one writes the
// certainty. classify_svm_storage.comp is the single-dispatch variant.
#include "features.glsl"
#define SVM_CENTER_ARRAY u_chunk.center
#include "svm.glsl"

layout(local_size_x_id = 6, local_size_y_id = 7, local_size_z_id = 8) in;

layout(set = 0, binding = 1) writeonly uniform image3D u_certainty;

// Mirrored by gpu::gpu_data::SvmChunkParams.
layout(push_constant) uniform SvmChunkParams {
    float neg_gamma_log2e; // -γ log2(e)
    float bias;            // b
    float slope_log2e;     // Platt slope s times log2(e)
    uint n_records;        // support vectors in this chunk
    uint flags;            // bit 0: first chunk, bit 1: last chunk
} pc;

// Mirrored by gpu::gpu_data::SVM_UNIFORM_VEC4S: 16 KiB, the guaranteed
// maxUniformBufferRange. Same record layout as the storage variant.
layout(std140, set = 0, binding = 3) uniform SvmChunk {
    vec4 center[6];
    vec4 records[1018];
} u_chunk;

// Running decision sums between chunks (R32F, voxel-aligned).
layout(set = 0, binding = 4, r32f) uniform image3D u_partial;

void main() {
    ivec3 voxel = ivec3(gl_GlobalInvocationID);
    if (!inside_volume(voxel, u_features.dims.xyz)) {
        return;
    }
    float feat[MAX_FEATURES];
    extract_features(voxel, feat);

    vec4 x[SVM_MAX_VEC4];
    for (int j = 0; j < SVM_MAX_VEC4; ++j) {
        x[j] = vec4(0.0);
    }
    float kx = 0.0;
    SVM_CENTRE(0) SVM_CENTRE(1) SVM_CENTRE(2) SVM_CENTRE(3) SVM_CENTRE(4) SVM_CENTRE(5)
    SVM_CENTRE(6) SVM_CENTRE(7) SVM_CENTRE(8) SVM_CENTRE(9) SVM_CENTRE(10) SVM_CENTRE(11)
    SVM_CENTRE(12) SVM_CENTRE(13) SVM_CENTRE(14) SVM_CENTRE(15) SVM_CENTRE(16) SVM_CENTRE(17)
    SVM_CENTRE(18) SVM_CENTRE(19) SVM_CENTRE(20) SVM_CENTRE(21) SVM_CENTRE(22) SVM_CENTRE(23)
    kx *= pc.neg_gamma_log2e;
    x[KS_LANE >> 2][KS_LANE & 3] = 1.0;

    float sum = (pc.flags & 1u) != 0u ? 0.0 : imageLoad(u_partial, voxel).x;
    for (uint k = 0u; k < pc.n_records; ++k) {
        uint r = k * uint(SV_VEC4);
        float a;
        if (SVM_DIRECT != 0) {
            float d2 = 0.0;
            SVM_DIRECT_TERM(0, u_chunk.records, r)
            SVM_DIRECT_TERM(1, u_chunk.records, r)
            SVM_DIRECT_TERM(2, u_chunk.records, r)
            SVM_DIRECT_TERM(3, u_chunk.records, r)
            SVM_DIRECT_TERM(4, u_chunk.records, r)
            SVM_DIRECT_TERM(5, u_chunk.records, r)
            SVM_DIRECT_TERM(6, u_chunk.records, r)
            a = u_chunk.records[r + uint(KS_LANE >> 2)][KS_LANE & 3] * d2;
        } else {
            a = kx + dot(x[0], u_chunk.records[r]);
            if (SV_VEC4 > 1) { a += dot(x[1], u_chunk.records[r + 1u]); }
            if (SV_VEC4 > 2) { a += dot(x[2], u_chunk.records[r + 2u]); }
            if (SV_VEC4 > 3) { a += dot(x[3], u_chunk.records[r + 3u]); }
            if (SV_VEC4 > 4) { a += dot(x[4], u_chunk.records[r + 4u]); }
            if (SV_VEC4 > 5) { a += dot(x[5], u_chunk.records[r + 5u]); }
            if (SV_VEC4 > 6) { a += dot(x[6], u_chunk.records[r + 6u]); }
            a = min(a, 0.0);
        }
        float coef = u_chunk.records[r + uint(COEF_LANE >> 2)][COEF_LANE & 3];
        sum = fma(coef, exp2(a), sum);
    }
    if ((pc.flags & 2u) != 0u) {
        imageStore(u_certainty, voxel, vec4(svm_certainty(sum + pc.bias, pc.slope_log2e)));
    } else {
        imageStore(u_partial, voxel, vec4(sum));
    }
}
