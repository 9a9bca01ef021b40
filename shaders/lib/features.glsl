// Per-voxel feature extraction, the GLSL twin of src/features (see the
// contract in src/features/mod.rs): same order, normalisation, clamp-to-edge
// neighbours, central differences with the real spacing and position affine.
// Arithmetic that the CPU does as separate roundings is marked `precise`, so
// the driver may not fuse it into FMAs.
//
// The feature layout is fixed per pipeline by specialization constants 0-5
// (mirrored by gpu::gpu_data::ClassifySpecialization), so loops unroll and the
// feature array lives in registers. Bindings used: 0 (volume) and 2
// (FeatureParams).
#ifndef VOLPAINT_FEATURES_GLSL
#define VOLPAINT_FEATURES_GLSL

#include "common.glsl"

layout(constant_id = 0) const int CHANNELS = 1;      // 1 (scalar) or 3 (RGB)
layout(constant_id = 1) const int USE_VALUE = 1;     // 0 or 1
layout(constant_id = 2) const int USE_GRADIENT = 1;  // 0 or 1 (scalar only)
layout(constant_id = 3) const int USE_NEIGHBORS = 1; // 0 or 1
layout(constant_id = 4) const int USE_POSITION = 1;  // 0 or 1
// 1: the texel is UNORM and the raw value is round(texel * scale) + offset
// (exact for integer data); 0: raw = texel * scale + offset (R32F, scale 1).
layout(constant_id = 5) const int DECODE_ROUND = 0;

// BANK_FEATURES (the classify_bank_*.comp shaders): the feature bank's
// images follow the paper's inputs, four slots per RGBA image in
// gpu::bank's packing order (the model's inputs are permuted to match).
#ifdef BANK_FEATURES
// gpu::bank::MAX_BANK_IMAGES RGBA images after the paper's 24.
#define VOLPAINT_MAX_FEATURES 88
layout(constant_id = 11) const int N_BANK_IMAGES = 1; // 1..=16
// 1: RGBA16 UNORM holding (v - NORM_MIN) / (NORM_MAX - NORM_MIN); 0: float.
layout(constant_id = 12) const int BANK_UNORM = 0;
#else
#define VOLPAINT_MAX_FEATURES 24
const int N_BANK_IMAGES = 0;
#endif
const int MAX_FEATURES = VOLPAINT_MAX_FEATURES;
const int OFF_GRADIENT = USE_VALUE * CHANNELS;
const int OFF_NEIGHBORS = OFF_GRADIENT + USE_GRADIENT;
const int OFF_POSITION = OFF_NEIGHBORS + USE_NEIGHBORS * 6 * CHANNELS;
const int OFF_BANK = OFF_POSITION + USE_POSITION * 3;
const int N_FEATURES = OFF_BANK + 4 * N_BANK_IMAGES;

#include "normalise.glsl"

layout(set = 0, binding = BINDING_VOLUME) uniform sampler3D u_volume;

// Mirrored by gpu::gpu_data::FeatureParams (checked against this SPIR-V).
layout(std140, set = 0, binding = BINDING_FEATURE_PARAMS) uniform FeatureParams {
    ivec4 dims;                  // xyz: volume size in voxels
    vec4 half_inv_spacing;       // xyz: 0.5 / spacing_mm; w: gradient_scale
    vec4 position_from_voxel[3]; // row a: pos_a = ((m.x*x + m.y*y) + m.z*z) + m.w
    vec4 norm_offset;            // per channel (x, y, z)
    vec4 norm_scale;             // per channel
    vec4 decode;                 // x: raw scale, y: raw offset
} u_features;

#ifdef BANK_FEATURES
// Bindings VOLPAINT_BANK_BINDING + 0..=15: the bank's images (unused ones
// bound to a 1-voxel image); BINDING_CLASSIFY_BANK_0 in the classify
// shaders, BINDING_RAY_POST_BANK_0 in the ray caster's POST (which define
// it so). Numbers in src/gpu/bindings.rs.
#ifndef VOLPAINT_BANK_BINDING
#define VOLPAINT_BANK_BINDING BINDING_CLASSIFY_BANK_0
#endif
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 0) uniform sampler3D u_bank0;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 1) uniform sampler3D u_bank1;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 2) uniform sampler3D u_bank2;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 3) uniform sampler3D u_bank3;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 4) uniform sampler3D u_bank4;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 5) uniform sampler3D u_bank5;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 6) uniform sampler3D u_bank6;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 7) uniform sampler3D u_bank7;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 8) uniform sampler3D u_bank8;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 9) uniform sampler3D u_bank9;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 10) uniform sampler3D u_bank10;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 11) uniform sampler3D u_bank11;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 12) uniform sampler3D u_bank12;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 13) uniform sampler3D u_bank13;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 14) uniform sampler3D u_bank14;
layout(set = 0, binding = VOLPAINT_BANK_BINDING + 15) uniform sampler3D u_bank15;

// Image i's four slots at the voxel, decoded to normalised feature values.
#define BANK_FETCH(i) if (i < N_BANK_IMAGES) { \
        vec4 t = texelFetch(u_bank##i, voxel, 0); \
        if (BANK_UNORM != 0) { t = t * (NORM_MAX - NORM_MIN) + NORM_MIN; } \
        feat[OFF_BANK + 4 * i] = t.x; \
        feat[OFF_BANK + 4 * i + 1] = t.y; \
        feat[OFF_BANK + 4 * i + 2] = t.z; \
        feat[OFF_BANK + 4 * i + 3] = t.w; \
    }
// The same at texture coordinate TC, interpolated trilinearly (POST).
#define BANK_SAMPLE(i, TC) if (i < N_BANK_IMAGES) { \
        vec4 t = texture(u_bank##i, TC); \
        if (BANK_UNORM != 0) { t = t * (NORM_MAX - NORM_MIN) + NORM_MIN; } \
        feat[OFF_BANK + 4 * i] = t.x; \
        feat[OFF_BANK + 4 * i + 1] = t.y; \
        feat[OFF_BANK + 4 * i + 2] = t.z; \
        feat[OFF_BANK + 4 * i + 3] = t.w; \
    }
#endif

float normalise(float raw, int c) {
    return normalise_with(raw, u_features.norm_offset[c], u_features.norm_scale[c]);
}

// Normalised channels of an in-range voxel (unused channels 0).
vec4 fetch_normalised(ivec3 p) {
    vec4 texel = texelFetch(u_volume, p, 0);
    vec4 n = vec4(0.0);
    for (int c = 0; c < CHANNELS; ++c) {
        precise float raw = texel[c] * u_features.decode.x;
        if (DECODE_ROUND != 0) {
            raw = round(raw);
        }
        raw = raw + u_features.decode.y;
        n[c] = normalise(raw, c);
    }
    return n;
}

// The feature vector of an in-range voxel; entries >= N_FEATURES are 0.
void extract_features(ivec3 voxel, out float feat[MAX_FEATURES]) {
    for (int k = 0; k < MAX_FEATURES; ++k) {
        feat[k] = 0.0;
    }
    ivec3 last = u_features.dims.xyz - 1;
    vec4 centre = fetch_normalised(voxel);
    if (USE_VALUE != 0) {
        for (int c = 0; c < CHANNELS; ++c) {
            feat[c] = centre[c];
        }
    }
    if (USE_GRADIENT != 0 || USE_NEIGHBORS != 0) {
        // Face neighbours -x, +x, -y, +y, -z, +z with clamp-to-edge.
        vec4 nb[6];
        nb[0] = fetch_normalised(ivec3(max(voxel.x - 1, 0), voxel.y, voxel.z));
        nb[1] = fetch_normalised(ivec3(min(voxel.x + 1, last.x), voxel.y, voxel.z));
        nb[2] = fetch_normalised(ivec3(voxel.x, max(voxel.y - 1, 0), voxel.z));
        nb[3] = fetch_normalised(ivec3(voxel.x, min(voxel.y + 1, last.y), voxel.z));
        nb[4] = fetch_normalised(ivec3(voxel.x, voxel.y, max(voxel.z - 1, 0)));
        nb[5] = fetch_normalised(ivec3(voxel.x, voxel.y, min(voxel.z + 1, last.z)));
        if (USE_GRADIENT != 0) {
            vec3 h = u_features.half_inv_spacing.xyz;
            precise float gx = (nb[1].x - nb[0].x) * h.x;
            precise float gy = (nb[3].x - nb[2].x) * h.y;
            precise float gz = (nb[5].x - nb[4].x) * h.z;
            precise float sq = (gx * gx + gy * gy) + gz * gz;
            precise float g = sqrt(sq) * u_features.half_inv_spacing.w;
            feat[OFF_GRADIENT] = g;
        }
        if (USE_NEIGHBORS != 0) {
            for (int j = 0; j < 6; ++j) {
                for (int c = 0; c < CHANNELS; ++c) {
                    feat[OFF_NEIGHBORS + j * CHANNELS + c] = nb[j][c];
                }
            }
        }
    }
    if (USE_POSITION != 0) {
        vec3 p = vec3(voxel);
        for (int a = 0; a < 3; ++a) {
            vec4 m = u_features.position_from_voxel[a];
            precise float pos = ((m.x * p.x + m.y * p.y) + m.z * p.z) + m.w;
            feat[OFF_POSITION + a] = pos;
        }
    }
#ifdef BANK_FEATURES
    BANK_FETCH(0) BANK_FETCH(1) BANK_FETCH(2) BANK_FETCH(3)
    BANK_FETCH(4) BANK_FETCH(5) BANK_FETCH(6) BANK_FETCH(7)
    BANK_FETCH(8) BANK_FETCH(9) BANK_FETCH(10) BANK_FETCH(11)
    BANK_FETCH(12) BANK_FETCH(13) BANK_FETCH(14) BANK_FETCH(15)
#endif
}

#endif
