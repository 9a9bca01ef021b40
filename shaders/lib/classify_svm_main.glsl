// RBF-SVM preclassification, support vectors from uniform blocks: every
// invocation of a dispatch reads the same record at the same time, which
// drivers serve from a broadcast/constant path (lavapipe hoists uniform
// loads; it does not for storage buffers or shared memory). The support
// vectors are split into chunks of one 16 KiB block each; one dispatch per
// chunk adds its kernel sum to a partial-sum image, the last one writes the
// certainty. classify_svm_storage.comp is the single-dispatch variant.
// Body of classify_svm.comp and classify_bank_svm.comp.
#include "features.glsl"
#define SVM_CENTER_ARRAY u_chunk.center
#include "svm.glsl"

layout(local_size_x_id = 6, local_size_y_id = 7, local_size_z_id = 8) in;

layout(set = 0, binding = BINDING_CLASSIFY_OUTPUT) writeonly uniform image3D u_certainty;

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
layout(std140, set = 0, binding = BINDING_MODEL) uniform SvmChunk {
    vec4 center[SVM_CENTER_VEC4];
    vec4 records[1024 - SVM_CENTER_VEC4];
} u_chunk;

// Running decision sums between chunks (R32F, voxel-aligned).
layout(set = 0, binding = BINDING_CLASSIFY_SVM_PARTIAL, r32f) uniform image3D u_partial;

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
#if VOLPAINT_MAX_FEATURES > 24
    SVM_CENTRE(24) SVM_CENTRE(25) SVM_CENTRE(26) SVM_CENTRE(27) SVM_CENTRE(28) SVM_CENTRE(29) SVM_CENTRE(30) SVM_CENTRE(31)
    SVM_CENTRE(32) SVM_CENTRE(33) SVM_CENTRE(34) SVM_CENTRE(35) SVM_CENTRE(36) SVM_CENTRE(37) SVM_CENTRE(38) SVM_CENTRE(39)
    SVM_CENTRE(40) SVM_CENTRE(41) SVM_CENTRE(42) SVM_CENTRE(43) SVM_CENTRE(44) SVM_CENTRE(45) SVM_CENTRE(46) SVM_CENTRE(47)
    SVM_CENTRE(48) SVM_CENTRE(49) SVM_CENTRE(50) SVM_CENTRE(51) SVM_CENTRE(52) SVM_CENTRE(53) SVM_CENTRE(54) SVM_CENTRE(55)
    SVM_CENTRE(56) SVM_CENTRE(57) SVM_CENTRE(58) SVM_CENTRE(59) SVM_CENTRE(60) SVM_CENTRE(61) SVM_CENTRE(62) SVM_CENTRE(63)
    SVM_CENTRE(64) SVM_CENTRE(65) SVM_CENTRE(66) SVM_CENTRE(67) SVM_CENTRE(68) SVM_CENTRE(69) SVM_CENTRE(70) SVM_CENTRE(71)
    SVM_CENTRE(72) SVM_CENTRE(73) SVM_CENTRE(74) SVM_CENTRE(75) SVM_CENTRE(76) SVM_CENTRE(77) SVM_CENTRE(78) SVM_CENTRE(79)
    SVM_CENTRE(80) SVM_CENTRE(81) SVM_CENTRE(82) SVM_CENTRE(83) SVM_CENTRE(84) SVM_CENTRE(85) SVM_CENTRE(86) SVM_CENTRE(87)
#endif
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
#if VOLPAINT_MAX_FEATURES > 24
            SVM_DIRECT_TERM(7, u_chunk.records, r)
            SVM_DIRECT_TERM(8, u_chunk.records, r)
            SVM_DIRECT_TERM(9, u_chunk.records, r)
            SVM_DIRECT_TERM(10, u_chunk.records, r)
            SVM_DIRECT_TERM(11, u_chunk.records, r)
            SVM_DIRECT_TERM(12, u_chunk.records, r)
            SVM_DIRECT_TERM(13, u_chunk.records, r)
            SVM_DIRECT_TERM(14, u_chunk.records, r)
            SVM_DIRECT_TERM(15, u_chunk.records, r)
            SVM_DIRECT_TERM(16, u_chunk.records, r)
            SVM_DIRECT_TERM(17, u_chunk.records, r)
            SVM_DIRECT_TERM(18, u_chunk.records, r)
            SVM_DIRECT_TERM(19, u_chunk.records, r)
            SVM_DIRECT_TERM(20, u_chunk.records, r)
            SVM_DIRECT_TERM(21, u_chunk.records, r)
            SVM_DIRECT_TERM(22, u_chunk.records, r)
#endif
            a = u_chunk.records[r + uint(KS_LANE >> 2)][KS_LANE & 3] * d2;
        } else {
            a = kx + dot(x[0], u_chunk.records[r]);
            if (SV_VEC4 > 1) { a += dot(x[1], u_chunk.records[r + 1u]); }
            if (SV_VEC4 > 2) { a += dot(x[2], u_chunk.records[r + 2u]); }
            if (SV_VEC4 > 3) { a += dot(x[3], u_chunk.records[r + 3u]); }
            if (SV_VEC4 > 4) { a += dot(x[4], u_chunk.records[r + 4u]); }
            if (SV_VEC4 > 5) { a += dot(x[5], u_chunk.records[r + 5u]); }
            if (SV_VEC4 > 6) { a += dot(x[6], u_chunk.records[r + 6u]); }
#if VOLPAINT_MAX_FEATURES > 24
            if (SV_VEC4 > 7) { a += dot(x[7], u_chunk.records[r + 7u]); }
            if (SV_VEC4 > 8) { a += dot(x[8], u_chunk.records[r + 8u]); }
            if (SV_VEC4 > 9) { a += dot(x[9], u_chunk.records[r + 9u]); }
            if (SV_VEC4 > 10) { a += dot(x[10], u_chunk.records[r + 10u]); }
            if (SV_VEC4 > 11) { a += dot(x[11], u_chunk.records[r + 11u]); }
            if (SV_VEC4 > 12) { a += dot(x[12], u_chunk.records[r + 12u]); }
            if (SV_VEC4 > 13) { a += dot(x[13], u_chunk.records[r + 13u]); }
            if (SV_VEC4 > 14) { a += dot(x[14], u_chunk.records[r + 14u]); }
            if (SV_VEC4 > 15) { a += dot(x[15], u_chunk.records[r + 15u]); }
            if (SV_VEC4 > 16) { a += dot(x[16], u_chunk.records[r + 16u]); }
            if (SV_VEC4 > 17) { a += dot(x[17], u_chunk.records[r + 17u]); }
            if (SV_VEC4 > 18) { a += dot(x[18], u_chunk.records[r + 18u]); }
            if (SV_VEC4 > 19) { a += dot(x[19], u_chunk.records[r + 19u]); }
            if (SV_VEC4 > 20) { a += dot(x[20], u_chunk.records[r + 20u]); }
            if (SV_VEC4 > 21) { a += dot(x[21], u_chunk.records[r + 21u]); }
            if (SV_VEC4 > 22) { a += dot(x[22], u_chunk.records[r + 22u]); }
#endif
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
