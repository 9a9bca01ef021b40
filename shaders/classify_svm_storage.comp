#version 450
// RBF-SVM preclassification, single dispatch: one invocation per voxel; support vectors are
// staged from the storage buffer through workgroup shared memory in tiles of
// SVM_TILE, so each is read from memory once per workgroup.
#include "features.glsl"
#define SVM_CENTER_ARRAY s_model.center
#include "svm.glsl"

layout(local_size_x_id = 6, local_size_y_id = 7, local_size_z_id = 8) in;

layout(set = 0, binding = BINDING_CLASSIFY_OUTPUT) writeonly uniform image3D u_certainty;

// Mirrored by gpu::gpu_data::SvmParams.
layout(push_constant) uniform SvmParams {
    float neg_gamma_log2e; // -γ log2(e)
    float bias;            // b
    float slope_log2e;     // Platt slope s times log2(e)
    uint n_records;        // support vectors incl. padding (multiple of SVM_TILE)
} pc;

// Mirrored by gpu::gpu_data::SVM_CENTER_VEC4S / SVM_RECORD_OFFSET.
layout(std430, set = 0, binding = BINDING_MODEL) readonly restrict buffer SvmModel {
    vec4 center[6];  // support-vector centroid c, 24 lanes
    vec4 records[];  // n_records × SV_VEC4
} s_model;

shared vec4 tile[SVM_TILE * SVM_MAX_VEC4];

const uint WG_SIZE = gl_WorkGroupSize.x * gl_WorkGroupSize.y * gl_WorkGroupSize.z;

void main() {
    ivec3 dims = u_features.dims.xyz;
    ivec3 voxel = ivec3(gl_GlobalInvocationID);
    // Invocations past the edge still help load tiles (barriers need the
    // whole workgroup); they compute a clamped voxel and store nothing.
    bool inside = inside_volume(voxel, dims);
    float feat[MAX_FEATURES];
    extract_features(min(voxel, dims - 1), feat);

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

    float sum = 0.0;
    uint local = gl_LocalInvocationIndex;
    for (uint base = 0u; base < pc.n_records; base += uint(SVM_TILE)) {
        barrier(); // everyone is done with the previous tile
        uint first = base * uint(SV_VEC4);
        for (uint i = local; i < uint(SVM_TILE * SV_VEC4); i += WG_SIZE) {
            tile[i] = s_model.records[first + i];
        }
        barrier(); // the tile is complete
        for (int k = 0; k < SVM_TILE; ++k) {
            int r = k * SV_VEC4;
            float a;
            if (SVM_DIRECT != 0) {
                float d2 = 0.0;
                SVM_DIRECT_TERM(0, tile, r)
                SVM_DIRECT_TERM(1, tile, r)
                SVM_DIRECT_TERM(2, tile, r)
                SVM_DIRECT_TERM(3, tile, r)
                SVM_DIRECT_TERM(4, tile, r)
                SVM_DIRECT_TERM(5, tile, r)
                SVM_DIRECT_TERM(6, tile, r)
                a = tile[r + (KS_LANE >> 2)][KS_LANE & 3] * d2;
            } else {
                a = kx + dot(x[0], tile[r]);
                if (SV_VEC4 > 1) { a += dot(x[1], tile[r + 1]); }
                if (SV_VEC4 > 2) { a += dot(x[2], tile[r + 2]); }
                if (SV_VEC4 > 3) { a += dot(x[3], tile[r + 3]); }
                if (SV_VEC4 > 4) { a += dot(x[4], tile[r + 4]); }
                if (SV_VEC4 > 5) { a += dot(x[5], tile[r + 5]); }
                if (SV_VEC4 > 6) { a += dot(x[6], tile[r + 6]); }
                a = min(a, 0.0);
            }
            float coef = tile[k * SV_VEC4 + (COEF_LANE >> 2)][COEF_LANE & 3];
            sum = fma(coef, exp2(a), sum);
        }
    }
    if (inside) {
        imageStore(u_certainty, voxel, vec4(svm_certainty(sum + pc.bias, pc.slope_log2e)));
    }
}
