#version 450
// The feature bank at one scale (gpu::bank), second half: the x passes of
// the z/y-filtered planes (lib/bank_x.glsl), the groups' pointwise
// formulas of features::bank::compute_raw in the same order and roundings,
// each feature's normalisation (features::ChannelNorm::apply), and the
// scale's features packed four to an RGBA image in slot order: smooth
// (1 or 3 channels), gradient magnitude, Laplacian, Hessian eigenvalues
// (3), structure-tensor eigenvalues (3), DoG, for the groups present.
#include "common.glsl"
#include "normalise.glsl"

layout(local_size_x = 64, local_size_y = 4, local_size_z = 1) in;

// Bit g: BankGroup g present (Smooth 0, GradientMagnitude 1, Laplacian 2,
// Hessian 3, StructureTensor 4, Dog 5). Mirrored by gpu::bank.
layout(constant_id = 0) const int GROUPS = 15;
layout(constant_id = 1) const int CHANNELS = 1;
// 1: the images are RGBA16 UNORM, storing (v - NORM_MIN) / (NORM_MAX - NORM_MIN).
layout(constant_id = 2) const int OUT_UNORM = 0;

const bool HAS_SMOOTH = (GROUPS & 1) != 0;
const bool HAS_GM = (GROUPS & 2) != 0;
const bool HAS_LOG = (GROUPS & 4) != 0;
const bool HAS_HESS = (GROUPS & 8) != 0;
const bool HAS_ST = (GROUPS & 16) != 0;
const bool HAS_DOG = (GROUPS & 32) != 0;
const int OFF_GM = HAS_SMOOTH ? CHANNELS : 0;
const int OFF_LOG = OFF_GM + (HAS_GM ? 1 : 0);
const int OFF_HESS = OFF_LOG + (HAS_LOG ? 1 : 0);
const int OFF_ST = OFF_HESS + (HAS_HESS ? 3 : 0);
const int OFF_DOG = OFF_ST + (HAS_ST ? 3 : 0);
const int N_SLOTS = OFF_DOG + (HAS_DOG ? 1 : 0);
const int MAX_SLOTS = 12;

// Planes by role (gpu::bank::Plane): z/y passes (z order, y order) at
// sigma, then DoG's inner Gaussian, the structure tensor's smoothed
// products, and RGB channels smoothed at sigma (z, y).
layout(set = 0, binding = 0, r32f) readonly uniform image3D u_zy00;
layout(set = 0, binding = 1, r32f) readonly uniform image3D u_zy01;
layout(set = 0, binding = 2, r32f) readonly uniform image3D u_zy10;
layout(set = 0, binding = 3, r32f) readonly uniform image3D u_zy02;
layout(set = 0, binding = 4, r32f) readonly uniform image3D u_zy20;
layout(set = 0, binding = 5, r32f) readonly uniform image3D u_zy11;
layout(set = 0, binding = 6, r32f) readonly uniform image3D u_dog;
layout(set = 0, binding = 7, r32f) readonly uniform image3D u_st_xx;
layout(set = 0, binding = 8, r32f) readonly uniform image3D u_st_yy;
layout(set = 0, binding = 9, r32f) readonly uniform image3D u_st_zz;
layout(set = 0, binding = 10, r32f) readonly uniform image3D u_st_xy;
layout(set = 0, binding = 11, r32f) readonly uniform image3D u_st_xz;
layout(set = 0, binding = 12, r32f) readonly uniform image3D u_st_yz;
layout(set = 0, binding = 13, r32f) readonly uniform image3D u_red;
layout(set = 0, binding = 14, r32f) readonly uniform image3D u_green;
layout(set = 0, binding = 15, r32f) readonly uniform image3D u_blue;
// The scale's feature images (RGBA16F, RGBA16 UNORM or RGBA32F; written
// without a format qualifier, shaderStorageImageWriteWithoutFormat).
layout(set = 0, binding = 16) writeonly uniform image3D u_out0;
layout(set = 0, binding = 17) writeonly uniform image3D u_out1;
layout(set = 0, binding = 18) writeonly uniform image3D u_out2;
layout(std430, set = 0, binding = 19) readonly restrict buffer BankTaps {
    float taps[];
} s_taps;
// Per slot of every scale: offset, scale (features::ChannelNorm).
layout(std430, set = 0, binding = 20) readonly restrict buffer BankNorms {
    vec2 norm[];
} s_norms;

// Mirrored by gpu::gpu_data::BankCombineParams.
layout(push_constant) uniform BankCombineParams {
    ivec4 dims;    // xyz: grid voxels
    vec4 k;        // xyz: sigma_mm / spacing_mm per axis
    ivec4 x_taps;  // x kernels at sigma, orders 0, 1, 2; w: their radius
    ivec4 x_extra; // x: DoG inner Gaussian, y: its radius; z: the structure
                   // tensor's outer Gaussian, w: its radius
    int norm_base; // this scale's first entry of s_norms
    int pad0;
    int pad1;
    int pad2;
} pc;

float plane_load(int plane, ivec3 q) {
    switch (plane) {
    case 0: return imageLoad(u_zy00, q).x;
    case 1: return imageLoad(u_zy01, q).x;
    case 2: return imageLoad(u_zy10, q).x;
    case 3: return imageLoad(u_zy02, q).x;
    case 4: return imageLoad(u_zy20, q).x;
    case 5: return imageLoad(u_zy11, q).x;
    case 6: return imageLoad(u_dog, q).x;
    case 7: return imageLoad(u_st_xx, q).x;
    case 8: return imageLoad(u_st_yy, q).x;
    case 9: return imageLoad(u_st_zz, q).x;
    case 10: return imageLoad(u_st_xy, q).x;
    case 11: return imageLoad(u_st_xz, q).x;
    case 12: return imageLoad(u_st_yz, q).x;
    case 13: return imageLoad(u_red, q).x;
    case 14: return imageLoad(u_green, q).x;
    default: return imageLoad(u_blue, q).x;
    }
}

#include "bank_x.glsl"
#include "bank_eigen.glsl"

void main() {
    ivec3 p = ivec3(gl_GlobalInvocationID);
    if (!inside_volume(p, pc.dims.xyz)) {
        return;
    }
    int nx = pc.dims.x;
    int r = pc.x_taps.w;
    vec3 k = pc.k.xyz;
    float slot[MAX_SLOTS];
    for (int i = 0; i < MAX_SLOTS; ++i) {
        slot[i] = 0.0;
    }
    // Derivatives d_xyz at sigma (orders per axis), as the groups need them.
    float d000 = 0.0;
    if (HAS_DOG || (HAS_SMOOTH && CHANNELS == 1)) {
        d000 = conv_x(0, p, nx, pc.x_taps.x, r, false);
    }
    if (HAS_SMOOTH) {
        if (CHANNELS == 1) {
            slot[0] = d000;
        } else {
            slot[0] = conv_x(13, p, nx, pc.x_taps.x, r, false);
            slot[1] = conv_x(14, p, nx, pc.x_taps.x, r, false);
            slot[2] = conv_x(15, p, nx, pc.x_taps.x, r, false);
        }
    }
    if (HAS_GM) {
        precise float gx = k.x * conv_x(0, p, nx, pc.x_taps.y, r, true);
        precise float gy = k.y * conv_x(1, p, nx, pc.x_taps.x, r, false);
        precise float gz = k.z * conv_x(2, p, nx, pc.x_taps.x, r, false);
        precise float sq = (gx * gx + gy * gy) + gz * gz;
        slot[OFF_GM] = sqrt(sq);
    }
    if (HAS_LOG || HAS_HESS) {
        float hxx = conv_x(0, p, nx, pc.x_taps.z, r, false);
        float hyy = conv_x(3, p, nx, pc.x_taps.x, r, false);
        float hzz = conv_x(4, p, nx, pc.x_taps.x, r, false);
        precise vec3 kk = k * k;
        if (HAS_LOG) {
            precise float a = kk.x * hxx;
            precise float b = kk.y * hyy;
            precise float c = kk.z * hzz;
            slot[OFF_LOG] = (a + b) + c;
        }
        if (HAS_HESS) {
            float hxy = conv_x(1, p, nx, pc.x_taps.y, r, true);
            float hxz = conv_x(2, p, nx, pc.x_taps.y, r, true);
            float hyz = conv_x(5, p, nx, pc.x_taps.x, r, false);
            precise float kxy = k.x * k.y;
            precise float kxz = k.x * k.z;
            precise float kyz = k.y * k.z;
            vec3 e = eigen_sym3(hxx, hyy, hzz, hxy, hxz, hyz, vec3(kk), vec3(kxy, kxz, kyz));
            slot[OFF_HESS] = e.x;
            slot[OFF_HESS + 1] = e.y;
            slot[OFF_HESS + 2] = e.z;
        }
    }
    if (HAS_ST) {
        int o = pc.x_extra.z;
        int ro = pc.x_extra.w;
        float txx = conv_x(7, p, nx, o, ro, false);
        float tyy = conv_x(8, p, nx, o, ro, false);
        float tzz = conv_x(9, p, nx, o, ro, false);
        float txy = conv_x(10, p, nx, o, ro, false);
        float txz = conv_x(11, p, nx, o, ro, false);
        float tyz = conv_x(12, p, nx, o, ro, false);
        vec3 e = eigen_sym3(txx, tyy, tzz, txy, txz, tyz, vec3(1.0), vec3(1.0));
        slot[OFF_ST] = e.x;
        slot[OFF_ST + 1] = e.y;
        slot[OFF_ST + 2] = e.z;
    }
    if (HAS_DOG) {
        precise float inner = conv_x(6, p, nx, pc.x_extra.x, pc.x_extra.y, false);
        precise float dog = inner - d000;
        slot[OFF_DOG] = dog;
    }
    for (int i = 0; i < MAX_SLOTS; ++i) {
        if (i < N_SLOTS) {
            vec2 nm = s_norms.norm[pc.norm_base + i];
            float v = normalise_with(slot[i], nm.x, nm.y);
            slot[i] = OUT_UNORM != 0 ? (v - NORM_MIN) / (NORM_MAX - NORM_MIN) : v;
        }
    }
    imageStore(u_out0, p, vec4(slot[0], slot[1], slot[2], slot[3]));
    if (N_SLOTS > 4) {
        imageStore(u_out1, p, vec4(slot[4], slot[5], slot[6], slot[7]));
    }
    if (N_SLOTS > 8) {
        imageStore(u_out2, p, vec4(slot[8], slot[9], slot[10], slot[11]));
    }
}
