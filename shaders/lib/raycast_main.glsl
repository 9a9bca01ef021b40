// Body of the raycast_*.frag shaders: one ray per fragment through the
// volume's physical box [0, box_mm], front-to-back compositing with opacity
// correction for the step length, early ray termination, up to 3 cutting
// planes, up to 4 materials, Blinn-Phong shading with a head light.
//
// The includer defines MODE_PRE (certainty images from the compute pass,
// bindings 2-5, normals 7) or MODE_POST (features + classifier per sample;
// bindings 2 and 3, plus WEIGHTS_PUSH, WEIGHTS_UNIFORM or WEIGHTS_STORAGE
// for an MLP, or CLASSIFIER_SVM). Binding 6: the brick grid (RC_SKIP).
//
// Texture coordinates: tc = p / box_mm, so voxel i's centre sits at
// (i + 0.5) / n, and the volume sampler is trilinear, clamp-to-edge.
#ifndef VOLPAINT_RAYCAST_MAIN_GLSL
#define VOLPAINT_RAYCAST_MAIN_GLSL

// The ray from raycast.vert (see there why the camera is applied per vertex).
layout(location = 0) noperspective in vec4 v_near_h;
layout(location = 1) noperspective in vec4 v_far_h;
layout(location = 2) flat in vec3 v_eye_mm;
layout(location = 0) out vec4 o_colour; // premultiplied alpha

const int MAX_MATERIALS = 4;
const int MAX_PLANES = 3;

// Per-pipeline constants (mirrored by gpu::raycast::RaySpecialization; ids
// from 16 so POST can share 0-9 with the classify shaders). Lavapipe (Mesa
// 22) runs both sides of every branch under an execution mask, so a
// condition that is uniform for a whole frame must be folded away here, not
// tested per sample: every texture fetch in the loop body costs, taken or not.
layout(constant_id = 16) const int RC_MATERIALS = 1;       // 1..4
layout(constant_id = 17) const int RC_SHADE = 1;           // 0 or 1
layout(constant_id = 18) const int RC_COLOUR_FROM_DATA = 0; // 0 or 1 (RGB)
layout(constant_id = 19) const int RC_SKIP = 0;            // 1: brick grid at binding 6
// Opacity correction of a full step: 0 general pow, 1 step = reference
// (none), 2 step = half the reference (1 - sqrt(1 - a)).
layout(constant_id = 20) const int RC_STEP_KIND = 0;
// 1: the axis-aligned slicer planes (slice_* in RenderParams) are drawn.
layout(constant_id = 21) const int RC_SLICES = 0;
// k >= 1: the shininess is 2^k, raised by k squarings (no exp2/log2); 0: pow.
layout(constant_id = 22) const int RC_SPECULAR_SQUARINGS = 0;
// POST: 1 = full bricks shade from the normals texture (binding 5).
layout(constant_id = 23) const int RC_FULL_NORMALS = 0;
// POST: 8 or 16 = a sample reads the neighbourhood image of 8- or 16-bit
// texels (binding 7, fetch_packed); 0 = seven trilinear volume lookups.
layout(constant_id = 24) const int RC_PACKED_BITS = 0;

// Mirrored by gpu::raycast::RenderParams.
layout(std140, set = 0, binding = BINDING_RAY_PARAMS) uniform RenderParams {
    mat4 world_from_clip;   // inverse of projection * view (Vulkan clip space, y down)
    vec4 eye_mm;            // xyz: eye; w: step length in mm
    vec4 box_mm;            // xyz: box size (spacing * dims); w: reference step in mm
    vec4 texel_size;        // xyz: 1 / dims; w: early-termination opacity
    vec4 light;             // ambient, diffuse, specular, shininess
    vec4 luminance;         // xyz: channel weights of the shading gradient; w: 1 = shade
    vec4 planes[MAX_PLANES];            // keep p where dot(xyz, p) + w >= 0
    vec4 material_colour[MAX_MATERIALS]; // rgb; a: maximum opacity
    vec4 material_ramp[MAX_MATERIALS];   // x: lo; y: 1 / (hi - lo); z: 1 = enabled
    ivec4 counts;           // x: planes; y: materials; z: max steps; w: 1 = colour from data
    ivec4 weight_base;      // POST: first weight of material m
    vec4 brick;             // skipping: xyz brick counts; w: brick side in voxels (0 = off)
    vec4 occupied_lo_mm;    // skipping: xyz corner of the occupied bricks' bounding box
    vec4 occupied_hi_mm;    // xyz: opposite corner (empty box: lo > hi)
    vec4 slice_mm;          // xyz: slicer plane positions along x, y, z; w: their opacity
    vec4 slice_on;          // xyz: 1 = that plane is drawn
    vec4 slice_window;      // x: texel value shown black; y: 1 / (white - black)
} u_render;

// The frame constants a sample reads, copied once per fragment by
// hoist_render_params. Lavapipe (Mesa 22) reads a uniform or storage block
// value as a per-lane gather (eight scalar loads behind a bounds test)
// even at a constant offset, so reading u_render at every sample cost more
// than the arithmetic; these live in registers or on the stack instead.
vec4 g_ramp[MAX_MATERIALS];   // material_ramp
vec4 g_colour[MAX_MATERIALS]; // material_colour
vec4 g_light;
vec3 g_luminance;
vec3 g_box_mm;
float g_ref_step_mm;          // box_mm.w
vec3 g_texel;                 // texel_size.xyz
float g_opaque;               // texel_size.w: early-termination opacity
vec3 g_half_inv_spacing_mm;   // 0.5 / spacing (shading gradient)
// The ray in texture coordinates, tc = g_tc_origin + g_tc_dir * t: no
// division per sample (lavapipe's vdivps is the slowest op a sample has).
vec3 g_tc_origin;
vec3 g_tc_dir;

// Literal indices throughout, so the arrays stay registers.
void hoist_render_params() {
    g_ramp[0] = u_render.material_ramp[0];
    g_ramp[1] = u_render.material_ramp[1];
    g_ramp[2] = u_render.material_ramp[2];
    g_ramp[3] = u_render.material_ramp[3];
    g_colour[0] = u_render.material_colour[0];
    g_colour[1] = u_render.material_colour[1];
    g_colour[2] = u_render.material_colour[2];
    g_colour[3] = u_render.material_colour[3];
    g_light = u_render.light;
    g_luminance = u_render.luminance.xyz;
    g_box_mm = u_render.box_mm.xyz;
    g_ref_step_mm = u_render.box_mm.w;
    g_texel = u_render.texel_size.xyz;
    g_opaque = u_render.texel_size.w;
    g_half_inv_spacing_mm = 0.5 / (g_box_mm * g_texel);
}

#if defined(MODE_POST)

#include "features.glsl"

// First weight (MLP) or vec4 (SVM) of the material being evaluated.
int g_weight_base = 0;
// The material being evaluated (a literal after inlining, see post_material).
int g_material = 0;

// FeatureParams as a sample reads them, copied once per fragment (see
// hoist_render_params for why).
vec2 g_decode;
vec4 g_norm_offset;
vec4 g_norm_scale;
vec4 g_half_inv_spacing;
vec3 g_dims;
vec4 g_position0;
vec4 g_position1;
vec4 g_position2;

void hoist_feature_params() {
    g_decode = u_features.decode.xy;
    g_norm_offset = u_features.norm_offset;
    g_norm_scale = u_features.norm_scale;
    g_half_inv_spacing = u_features.half_inv_spacing;
    g_dims = vec3(u_features.dims.xyz);
    g_position0 = u_features.position_from_voxel[0];
    g_position1 = u_features.position_from_voxel[1];
    g_position2 = u_features.position_from_voxel[2];
}

#if defined(CLASSIFIER_SVM)
#define SVM_CENTER_ARRAY svm_center
#include "svm.glsl"

// Every material's RBF-SVM, one block each from weight_base[m] (vec4s):
// header (−γ log2 e, bias, Platt slope × log2 e, support-vector count as
// int bits), the centroid (6 vec4), then SV_VEC4 vec4s per support vector
// as in svm.glsl. Built by gpu::raycast::svm_blocks.
layout(std430, set = 0, binding = BINDING_MODEL) readonly restrict buffer SvmModels {
    vec4 v[];
} s_svm;

// The whole support-vector loop per sample: the cost the caller is warned of.
float classifier_forward(float feat[MAX_FEATURES]) {
    int base = g_weight_base;
    vec4 head = s_svm.v[base];
    vec4 svm_center[6];
    for (int j = 0; j < 6; ++j) {
        svm_center[j] = s_svm.v[base + 1 + j];
    }
    vec4 x[SVM_MAX_VEC4];
    for (int j = 0; j < SVM_MAX_VEC4; ++j) {
        x[j] = vec4(0.0);
    }
    float kx = 0.0;
    SVM_CENTRE(0) SVM_CENTRE(1) SVM_CENTRE(2) SVM_CENTRE(3) SVM_CENTRE(4) SVM_CENTRE(5)
    SVM_CENTRE(6) SVM_CENTRE(7) SVM_CENTRE(8) SVM_CENTRE(9) SVM_CENTRE(10) SVM_CENTRE(11)
    SVM_CENTRE(12) SVM_CENTRE(13) SVM_CENTRE(14) SVM_CENTRE(15) SVM_CENTRE(16) SVM_CENTRE(17)
    SVM_CENTRE(18) SVM_CENTRE(19) SVM_CENTRE(20) SVM_CENTRE(21) SVM_CENTRE(22) SVM_CENTRE(23)
    kx *= head.x;
    x[KS_LANE >> 2][KS_LANE & 3] = 1.0;
    float sum = 0.0;
    int n_sv = floatBitsToInt(head.w);
    int first = base + 7;
    for (int k = 0; k < n_sv; ++k) {
        int r = first + k * SV_VEC4;
        float a;
        if (SVM_DIRECT != 0) {
            // Extreme γ: the distance itself (as classify_svm.comp).
            float d2 = 0.0;
            SVM_DIRECT_TERM(0, s_svm.v, r)
            SVM_DIRECT_TERM(1, s_svm.v, r)
            SVM_DIRECT_TERM(2, s_svm.v, r)
            SVM_DIRECT_TERM(3, s_svm.v, r)
            SVM_DIRECT_TERM(4, s_svm.v, r)
            SVM_DIRECT_TERM(5, s_svm.v, r)
            SVM_DIRECT_TERM(6, s_svm.v, r)
            a = s_svm.v[r + (KS_LANE >> 2)][KS_LANE & 3] * d2;
        } else {
            a = kx + dot(x[0], s_svm.v[r]);
            if (SV_VEC4 > 1) { a += dot(x[1], s_svm.v[r + 1]); }
            if (SV_VEC4 > 2) { a += dot(x[2], s_svm.v[r + 2]); }
            if (SV_VEC4 > 3) { a += dot(x[3], s_svm.v[r + 3]); }
            if (SV_VEC4 > 4) { a += dot(x[4], s_svm.v[r + 4]); }
            if (SV_VEC4 > 5) { a += dot(x[5], s_svm.v[r + 5]); }
            if (SV_VEC4 > 6) { a += dot(x[6], s_svm.v[r + 6]); }
        }
        float coef = s_svm.v[r + (COEF_LANE >> 2)][COEF_LANE & 3];
        sum = fma(coef, exp2(min(a, 0.0)), sum);
    }
    return svm_certainty(sum + head.y, head.z);
}
#else
// One material only with WEIGHTS_PUSH (32 floats).
#include "mlp_weights.glsl"

float mlp_weight(int i); // after mlp.glsl, which sizes the nets

#include "mlp.glsl"

// Every material's net has this many weights; they are concatenated
// (weight_base[m] = m * MLP_COUNT).
const int MLP_COUNT = MLP_B2 + 1;
// Nets of up to MLP_HOIST_MAX weights in all are copied into registers once
// per fragment (load_weights): read from the block per sample, each weight
// was a per-lane gather (hoist_render_params), most of an 11-8-1 sample.
const int MLP_HOIST_MAX = 256;
const bool MLP_HOISTED = RC_MATERIALS * MLP_COUNT <= MLP_HOIST_MAX && N_HIDDEN <= 32;
float g_weights[MLP_HOIST_MAX];

float mlp_weight(int i) {
    return MLP_HOISTED ? g_weights[g_material * MLP_COUNT + i] : mlp_raw_weight(g_weight_base + i);
}

#define MLP_LOAD(k) if (k < RC_MATERIALS * MLP_COUNT) { g_weights[k] = mlp_raw_weight(k); }
#define MLP_LOAD8(k) MLP_LOAD(k) MLP_LOAD(k + 1) MLP_LOAD(k + 2) MLP_LOAD(k + 3) \
    MLP_LOAD(k + 4) MLP_LOAD(k + 5) MLP_LOAD(k + 6) MLP_LOAD(k + 7)
#define MLP_LOAD64(k) MLP_LOAD8(k) MLP_LOAD8(k + 8) MLP_LOAD8(k + 16) MLP_LOAD8(k + 24) \
    MLP_LOAD8(k + 32) MLP_LOAD8(k + 40) MLP_LOAD8(k + 48) MLP_LOAD8(k + 56)

// Literal indices past the block's end must not appear even in dead code
// (the validation layer checks them), hence the #if.
void load_weights() {
    if (MLP_HOISTED) {
        MLP_LOAD8(0) MLP_LOAD8(8) MLP_LOAD8(16) MLP_LOAD8(24)
#if MLP_WEIGHT_SLOTS > 32
        MLP_LOAD8(32) MLP_LOAD8(40) MLP_LOAD8(48) MLP_LOAD8(56)
        MLP_LOAD64(64) MLP_LOAD64(128) MLP_LOAD64(192)
#endif
    }
}

float classifier_forward(float feat[MAX_FEATURES]) { return mlp_forward(feat); }
#endif

// POST skipping: per-brick certified lower bound of each material's MLP
// certainty (gpu::raycast::PostOccupancy; the upper bound is binding 6).
layout(set = 0, binding = BINDING_RAY_POST_LOWER_BOUNDS) uniform sampler3D u_occupancy_lo;
// Per-voxel shading normals as PRE's (read only with RC_FULL_NORMALS).
layout(set = 0, binding = BINDING_RAY_POST_NORMALS) uniform sampler3D u_normals;
// Each voxel's texel and its six face neighbours', one-voxel apron
// (shaders/neighbourhood.comp; read only with RC_PACKED_BITS).
layout(set = 0, binding = BINDING_RAY_POST_NEIGHBOURHOOD) uniform usampler3D u_neighbourhood;

// Normalised channels of an interpolated texel. No rounding: between voxel
// centres the decoded value is not an integer.
vec4 normalise_texel(vec4 texel) {
    vec4 n = vec4(0.0);
    if (RC_PACKED_BITS != 0) {
        // Integer texels (8/16-bit data): no NaN to test for.
        float raw = texel.x * g_decode.x + g_decode.y;
        n.x = clamp((raw - g_norm_offset.x) * g_norm_scale.x, NORM_MIN, NORM_MAX);
        return n;
    }
    n.x = normalise_with(texel.x * g_decode.x + g_decode.y, g_norm_offset.x, g_norm_scale.x);
    if (CHANNELS == 3) {
        n.y = normalise_with(texel.y * g_decode.x + g_decode.y, g_norm_offset.y, g_norm_scale.y);
        n.z = normalise_with(texel.z * g_decode.x + g_decode.y, g_norm_offset.z, g_norm_scale.z);
    }
    return n;
}

#elif defined(MODE_PRE)

layout(set = 0, binding = BINDING_VOLUME) uniform sampler3D u_volume;
// One binding per material (constant indices: no descriptor-indexing feature
// needed). Unused slots repeat the first image.
layout(set = 0, binding = BINDING_RAY_PRE_CERTAINTY_0 + 0) uniform sampler3D u_certainty0;
layout(set = 0, binding = BINDING_RAY_PRE_CERTAINTY_0 + 1) uniform sampler3D u_certainty1;
layout(set = 0, binding = BINDING_RAY_PRE_CERTAINTY_0 + 2) uniform sampler3D u_certainty2;
layout(set = 0, binding = BINDING_RAY_PRE_CERTAINTY_0 + 3) uniform sampler3D u_certainty3;
// Shading texture: rgb the per-voxel normal, 0.5 + 0.5 n (shaders/normals.comp),
// a material 0's certainty (shaders/pack_certainty.comp). Bound when RC_SHADE = 1.
layout(set = 0, binding = BINDING_RAY_PRE_NORMALS) uniform sampler3D u_normals;

// m is a constant after unrolling: the other branches fold away.
float certainty(int m, vec3 tc) {
    if (m == 0) {
        return texture(u_certainty0, tc).r;
    } else if (m == 1) {
        return texture(u_certainty1, tc).r;
    } else if (m == 2) {
        return texture(u_certainty2, tc).r;
    }
    return texture(u_certainty3, tc).r;
}

#else
#error "define MODE_PRE or MODE_POST"
#endif

// Per-brick upper bound of each material's certainty (gpu::raycast::Occupancy;
// PRE: the maximum over the brick, POST: an interval-arithmetic bound of
// the MLP). Read only when RC_SKIP = 1.
layout(set = 0, binding = BINDING_RAY_OCCUPANCY) uniform sampler3D u_occupancy;

// Whether any enabled material can be visible in brick b: its maximum
// certainty there (rounded up) exceeds the ramp start.
bool brick_occupied(ivec3 b) {
    vec4 mx = texelFetch(u_occupancy, b, 0);
    for (int m = 0; m < RC_MATERIALS; ++m) {
        vec4 ramp = g_ramp[m];
        if (ramp.z != 0.0 && mx[m] > ramp.x) {
            return true;
        }
    }
    return false;
}

#if defined(MODE_POST)
// What the certified bounds say of brick b: 0 no enabled material can be
// visible (skip), 1 "full": every enabled material is either invisible or
// saturated (its lower bound at or past the ramp end, so ramp_opacity would
// return exactly its maximum opacity), `alpha` then holds each material's
// opacity; 2 mixed (the MLP runs).
int post_brick_kind(ivec3 b, out vec4 alpha) {
    vec4 hi = texelFetch(u_occupancy, b, 0);
    vec4 lo = texelFetch(u_occupancy_lo, b, 0);
    bool visible = false;
    bool decided = true;
    alpha = vec4(0.0);
    for (int m = 0; m < RC_MATERIALS; ++m) {
        vec4 ramp = g_ramp[m];
        if (ramp.z != 0.0 && hi[m] > ramp.x) {
            visible = true;
            // The same expression as ramp_opacity: past 1 it clamps to 1.
            bool saturated = (lo[m] - ramp.x) * ramp.y >= 1.0;
            decided = decided && saturated;
            alpha[m] = g_colour[m].a;
        }
    }
    return visible ? (decided ? 1 : 2) : 0;
}
#endif

// The frame is stored sRGB-encoded, as PNG viewers and egui read 8-bit
// colour; compositing and shading happen on linear colour (material colours
// are linear, like egui's colour picker edits them), so the data's own 8-bit
// colours (RGB volumes, the greyscale slicer planes) are decoded first.
vec3 linear_from_srgb(vec3 c) {
    return mix(c / 12.92, pow((c + 0.055) / 1.055, vec3(2.4)), greaterThan(c, vec3(0.04045)));
}

vec3 srgb_from_linear(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, greaterThan(c, vec3(0.0031308)));
}

// Material m's opacity for certainty c: the linear ramp from lo to hi,
// scaled by the maximum opacity; 0 when the material is disabled.
float ramp_opacity(int m, float c) {
    vec4 ramp = g_ramp[m];
    if (ramp.z == 0.0) {
        return 0.0;
    }
    return clamp((c - ramp.x) * ramp.y, 0.0, 1.0) * g_colour[m].a;
}

// Blinn-Phong with the light at the eye: L = V = -dir, so H = -dir too.
// Two-sided (|N.V|), since the gradient points either way across a boundary.
// `min_len`: shorter gradients count as a homogeneous region (no normal,
// lit as if facing the light).
vec3 shade(vec3 rgb, vec3 gradient, vec3 dir, float min_len) {
    vec4 k = g_light;
    float len = length(gradient);
    float ndv = len > min_len ? abs(dot(gradient, dir)) / len : 1.0;
    float lit = k.x + k.y * ndv;
    float power = ndv;
    for (int j = 0; j < RC_SPECULAR_SQUARINGS; ++j) {
        power *= power;
    }
    float spec = k.z * (RC_SPECULAR_SQUARINGS > 0 ? power : pow(ndv, k.w));
    return min(rgb * lit + vec3(spec), vec3(1.0));
}

// Shading gradient (per mm) from the six face neighbours, normalised
// (features::ChannelNorm), so shading does not depend on the data's units.
vec3 shading_gradient(vec4 nb[6]) {
    vec3 w = g_luminance;
    return vec3(dot(nb[1].xyz - nb[0].xyz, w), dot(nb[3].xyz - nb[2].xyz, w),
                dot(nb[5].xyz - nb[4].xyz, w)) * g_half_inv_spacing_mm;
}

void fetch_neighbours(vec3 tc, out vec4 nb[6]) {
    vec3 d = g_texel;
    nb[0] = texture(u_volume, tc - vec3(d.x, 0.0, 0.0));
    nb[1] = texture(u_volume, tc + vec3(d.x, 0.0, 0.0));
    nb[2] = texture(u_volume, tc - vec3(0.0, d.y, 0.0));
    nb[3] = texture(u_volume, tc + vec3(0.0, d.y, 0.0));
    nb[4] = texture(u_volume, tc - vec3(0.0, 0.0, d.z));
    nb[5] = texture(u_volume, tc + vec3(0.0, 0.0, d.z));
}

#if defined(MODE_POST)
// The volume at tc and at tc ± one voxel along each axis, as texture()
// returns them (clamp-to-edge trilinear; unused channels 0): from the eight
// neighbourhood texels around tc with RC_PACKED_BITS, else seven lookups.
// The eight texels hold the 32 voxels those lookups read, so on lavapipe,
// where every lookup gathers its eight texels lane by lane, this reads 8
// texels instead of 56.
// Corner k of the eight around the sample (literal k: constant offsets).
#define PACKED_CORNER(k) { \
        ivec3 o = ivec3(k & 1, (k >> 1) & 1, k >> 2); \
        uvec4 t = texelFetch(u_neighbourhood, a + o, 0); \
        vec3 w3 = mix(1.0 - f, f, vec3(o)); \
        vec4 w = vec4(w3.x * w3.y * w3.z); \
        if (RC_PACKED_BITS == 8) { \
            s0 = fma(w, vec4((t.xxxx >> uvec4(0u, 8u, 16u, 24u)) & 0xffu), s0); \
            s1 = fma(w.xyz, vec3((t.yyy >> uvec3(0u, 8u, 16u)) & 0xffu), s1); \
        } else { \
            s0 = fma(w, vec4((t.xxyy >> uvec4(0u, 16u, 0u, 16u)) & 0xffffu), s0); \
            s1 = fma(w.xyz, vec3((t.zzw >> uvec3(0u, 16u, 0u)) & 0xffffu), s1); \
        } \
    }

void fetch_sample(vec3 tc, out vec4 centre, out vec4 nb[6]) {
    if (RC_PACKED_BITS == 0) {
        centre = texture(u_volume, tc);
        fetch_neighbours(tc, nb);
        return;
    }
    vec3 g = tc * g_dims - 0.5;
    vec3 lower = floor(g);
    vec3 f = g - lower;
    // Voxel lower + 1 in apron coordinates; a sample a rounding error
    // outside the box still reads inside the image.
    ivec3 a = clamp(ivec3(lower) + 1, ivec3(0), ivec3(g_dims));
    // Sums of weight × stored integer; UNORM scaling once at the end.
    vec4 s0 = vec4(0.0);
    vec3 s1 = vec3(0.0);
    PACKED_CORNER(0) PACKED_CORNER(1) PACKED_CORNER(2) PACKED_CORNER(3)
    PACKED_CORNER(4) PACKED_CORNER(5) PACKED_CORNER(6) PACKED_CORNER(7)
    float unorm = RC_PACKED_BITS == 8 ? 1.0 / 255.0 : 1.0 / 65535.0;
    s0 *= unorm;
    s1 *= unorm;
    centre = vec4(s0.x, 0.0, 0.0, 0.0);
    nb[0] = vec4(s0.y, 0.0, 0.0, 0.0);
    nb[1] = vec4(s0.z, 0.0, 0.0, 0.0);
    nb[2] = vec4(s0.w, 0.0, 0.0, 0.0);
    nb[3] = vec4(s1.x, 0.0, 0.0, 0.0);
    nb[4] = vec4(s1.y, 0.0, 0.0, 0.0);
    nb[5] = vec4(s1.z, 0.0, 0.0, 0.0);
}
#endif

#if defined(MODE_POST)
// Material m's opacity at the sample: 0 for m >= RC_MATERIALS or a
// disabled material (m a literal: the weights and constants it indexes
// stay registers).
float post_opacity(int m, float feat[MAX_FEATURES]) {
    if (m >= RC_MATERIALS || g_ramp[m].z == 0.0) {
        return 0.0;
    }
    g_material = m;
    g_weight_base = u_render.weight_base[m];
    return ramp_opacity(m, classifier_forward(feat));
}
#endif

#if defined(MODE_POST)
// The feature vector of the sample at tc from its normalised value nc and
// normalised neighbours nn.
void post_features(vec3 tc, vec4 nc, vec4 nn[6], out float feat[MAX_FEATURES]) {
    for (int k = 0; k < MAX_FEATURES; ++k) {
        feat[k] = 0.0;
    }
    if (USE_VALUE != 0) {
        for (int c = 0; c < CHANNELS; ++c) {
            feat[c] = nc[c];
        }
    }
    if (USE_GRADIENT != 0 || USE_NEIGHBORS != 0) {
        if (USE_GRADIENT != 0) {
            vec3 h = g_half_inv_spacing.xyz;
            float gx = (nn[1].x - nn[0].x) * h.x;
            float gy = (nn[3].x - nn[2].x) * h.y;
            float gz = (nn[5].x - nn[4].x) * h.z;
            feat[OFF_GRADIENT] = sqrt((gx * gx + gy * gy) + gz * gz) * g_half_inv_spacing.w;
        }
        if (USE_NEIGHBORS != 0) {
            for (int j = 0; j < 6; ++j) {
                for (int c = 0; c < CHANNELS; ++c) {
                    feat[OFF_NEIGHBORS + j * CHANNELS + c] = nn[j][c];
                }
            }
        }
    }
    if (USE_POSITION != 0) {
        // Continuous voxel index of the sample (voxel i's centre is at
        // tc = (i + 0.5) / n), clamped like the clamp-to-edge value fetches,
        // then the CPU's position affine (Grid: i / (n - 1)).
        vec3 v = clamp(tc * g_dims - 0.5, vec3(0.0), g_dims - 1.0);
        vec4 m0 = g_position0;
        vec4 m1 = g_position1;
        vec4 m2 = g_position2;
        feat[OFF_POSITION] = ((m0.x * v.x + m0.y * v.y) + m0.z * v.z) + m0.w;
        feat[OFF_POSITION + 1] = ((m1.x * v.x + m1.y * v.y) + m1.z * v.z) + m1.w;
        feat[OFF_POSITION + 2] = ((m2.x * v.x + m2.y * v.y) + m2.z * v.z) + m2.w;
    }
#ifdef BANK_FEATURES
    // The bank's features interpolated at the sample, as the volume is.
    BANK_SAMPLE(0, tc) BANK_SAMPLE(1, tc) BANK_SAMPLE(2, tc) BANK_SAMPLE(3, tc)
    BANK_SAMPLE(4, tc) BANK_SAMPLE(5, tc) BANK_SAMPLE(6, tc) BANK_SAMPLE(7, tc)
    BANK_SAMPLE(8, tc) BANK_SAMPLE(9, tc) BANK_SAMPLE(10, tc) BANK_SAMPLE(11, tc)
    BANK_SAMPLE(12, tc) BANK_SAMPLE(13, tc) BANK_SAMPLE(14, tc) BANK_SAMPLE(15, tc)
#endif
}

// Each material's opacity at the sample (0 for disabled or absent ones).
vec4 post_opacities(vec3 tc, vec4 nc, vec4 nn[6]) {
    float feat[MAX_FEATURES];
    post_features(tc, nc, nn, feat);
    // Literal material indices (weights and constants index by them).
    return vec4(post_opacity(0, feat), post_opacity(1, feat), post_opacity(2, feat),
                post_opacity(3, feat));
}

// Straight colour and opacity of a sample whose materials have opacities
// `alpha`: layers combine as in sample_rgba; shaded from the normals
// texture when `from_normals` (as PRE), else from the neighbours.
// `centre`: the raw texel (colour from data); `nn`: normalised neighbours.
vec4 post_rgba(vec3 dir, vec4 centre, vec4 nn[6], vec4 alpha, bool from_normals, vec3 tc) {
    float transmit = 1.0;
    float alpha_sum = 0.0;
    vec3 colour_sum = vec3(0.0);
    for (int m = 0; m < RC_MATERIALS; ++m) {
        float a = alpha[m];
        transmit *= 1.0 - a;
        alpha_sum += a;
        colour_sum += a * g_colour[m].rgb;
    }
    if (alpha_sum <= 0.0) {
        return vec4(0.0);
    }
    // One material: its colour (the weighted mean without the division).
    vec3 rgb = RC_MATERIALS == 1 ? g_colour[0].rgb : colour_sum / alpha_sum;
    if (RC_COLOUR_FROM_DATA != 0) {
        rgb = linear_from_srgb(centre.rgb);
    }
    if (RC_SHADE != 0) {
        // Normalised values (the CPU's FeatureSpec::shading_gradient): raw
        // texels made the shading depend on the units (no shading for data
        // ~1e-30, |g|² overflowing for data ~1e30) and NaN voxels poison it.
        vec3 gradient = shading_gradient(nn);
        float min_len = 1e-6;
        if (RC_FULL_NORMALS != 0 && from_normals) {
            // As PRE: interpolated unit normals, below 0.05 homogeneous.
            gradient = texture(u_normals, tc).xyz * 2.0 - 1.0;
            min_len = 0.05;
        }
        rgb = shade(rgb, gradient, dir, min_len);
    }
    return vec4(rgb, 1.0 - transmit);
}
#endif

// Straight (not premultiplied) colour and opacity of the sample at tc:
// materials combine as independent layers, alpha = 1 - prod(1 - a_m), colour
// the opacity-weighted mean of the materials' colours.
vec4 sample_rgba(vec3 tc, vec3 dir) {
#if defined(MODE_POST)
    vec4 centre;
    vec4 nb[6];
    fetch_sample(tc, centre, nb);
    vec4 nn[6];
    for (int j = 0; j < 6; ++j) {
        nn[j] = normalise_texel(nb[j]);
    }
    return post_rgba(dir, centre, nn, post_opacities(tc, normalise_texel(centre), nn), false, tc);
#else
    float transmit = 1.0;
    float alpha_sum = 0.0;
    vec3 colour_sum = vec3(0.0);
    // Shaded: one fetch gives the normal and material 0's certainty (RGBA8,
    // 1/255 steps); unshaded, material 0 samples its own certainty image.
    vec4 shading = RC_SHADE != 0 ? texture(u_normals, tc) : vec4(0.0);
    for (int m = 0; m < RC_MATERIALS; ++m) {
        float c = RC_SHADE != 0 && m == 0 ? shading.a : certainty(m, tc);
        float a = ramp_opacity(m, c);
        transmit *= 1.0 - a;
        alpha_sum += a;
        colour_sum += a * g_colour[m].rgb;
    }
    if (alpha_sum <= 0.0) {
        return vec4(0.0);
    }
    // One material: its colour (the weighted mean without the division).
    vec3 rgb = RC_MATERIALS == 1 ? g_colour[0].rgb : colour_sum / alpha_sum;
    if (RC_COLOUR_FROM_DATA != 0) {
        rgb = linear_from_srgb(texture(u_volume, tc).rgb);
    }
    if (RC_SHADE != 0) {
        // Interpolated unit normals; a flat voxel stores 0 (decoded with
        // 1/255 quantisation), so below 0.05 counts as homogeneous.
        vec3 n = shading.xyz * 2.0 - 1.0;
        rgb = shade(rgb, n, dir, 0.05);
    }
    return vec4(rgb, 1.0 - transmit);
#endif
}

#if defined(MODE_POST)
// sample_rgba with the brick's verdict: lanes in a mixed brick run the
// classifier, lanes in a full one take the opacities `known` (no features,
// no MLP). Each part is a loop run once or not at all, as llvmpipe skips a
// loop no lane enters but runs both sides of every branch.
vec4 sample_rgba_brick(vec3 tc, vec3 dir, bool mixed, vec4 known) {
    vec4 centre = vec4(0.0);
    vec4 nb[6];
    for (int j = 0; j < 6; ++j) {
        nb[j] = vec4(0.0);
    }
    bool fetch = mixed || RC_COLOUR_FROM_DATA != 0 || (RC_SHADE != 0 && RC_FULL_NORMALS == 0);
    for (int k = fetch ? 0 : 1; k < 1; ++k) {
        fetch_sample(tc, centre, nb);
    }
    vec4 nn[6];
    for (int j = 0; j < 6; ++j) {
        nn[j] = normalise_texel(nb[j]);
    }
    vec4 alpha = known;
    for (int k = mixed ? 0 : 1; k < 1; ++k) {
        alpha = post_opacities(tc, normalise_texel(centre), nn);
    }
    return post_rgba(dir, centre, nn, alpha, !mixed, tc);
}
#endif

// The ray's sample grid, set once per fragment in main: sample i sits at
// the middle of its segment, [t0 + i step, t0 + (i + 1) step], except that
// the last segment ends where the ray leaves (seg_last_mm <= step).
float g_t0;
float g_step_mm;
int g_last_sample;
float g_seg_last_mm;

// POST: the short last sample goes through the sample loops, so the
// shader holds one inlined copy of sample_rgba (fetch, features,
// classifier, shading) instead of two: half the JIT compile time, the
// frame rate the same within noise. PRE: a sample is one fetch, and the
// loops' test for the last segment cost 11-24 % of a frame, so the last
// sample is composited on its own after its range (march_last_sample).
#if defined(MODE_POST)
const bool RC_LAST_IN_LOOP = true;
#else
const bool RC_LAST_IN_LOOP = false;
#endif

// Whether sample i spans a whole step (a constant true in PRE's loops).
bool full_step(int i) {
    return !RC_LAST_IN_LOOP || i != g_last_sample || g_seg_last_mm >= g_step_mm;
}

float segment_mm(int i) {
    return full_step(i) ? g_step_mm : g_seg_last_mm;
}

float sample_t(int i) {
    return g_t0 + float(i) * g_step_mm + 0.5 * segment_mm(i);
}

// Composites the straight colour s of a segment seg_mm long into acc;
// true once the ray is opaque. Opacities are defined per reference step.
// A full step (`full`) has a cheap correction for RC_STEP_KIND 1 and 2; a
// short last segment takes the general pow in a loop only its lanes enter
// (llvmpipe runs both sides of a branch: a pow at every sample was ~30 %
// of an opaque frame).
bool composite(vec4 s, float seg_mm, bool full, inout vec4 acc) {
    float keep = max(1.0 - s.a, 0.0);
    float a;
    if (RC_STEP_KIND == 1) {
        a = s.a;
    } else if (RC_STEP_KIND == 2) {
        a = 1.0 - sqrt(keep);
    } else {
        a = 1.0 - pow(keep, seg_mm / g_ref_step_mm);
    }
    for (int k = RC_STEP_KIND != 0 && !full ? 0 : 1; k < 1; ++k) {
        a = 1.0 - pow(keep, seg_mm / g_ref_step_mm);
    }
    acc.rgb += (1.0 - acc.a) * a * s.rgb;
    acc.a += (1.0 - acc.a) * a;
    return acc.a > g_opaque;
}

// Composites sample i of the ray into acc; true once the ray is opaque.
bool march_sample(int i, vec3 dir, inout vec4 acc) {
    vec4 s = sample_rgba(g_tc_origin + g_tc_dir * sample_t(i), dir);
    return composite(s, segment_mm(i), full_step(i), acc);
}

// PRE: the short last sample, after the loops (RC_LAST_IN_LOOP).
void march_last_sample(vec3 dir, inout vec4 acc) {
    int i = g_last_sample;
    float t = g_t0 + float(i) * g_step_mm + 0.5 * g_seg_last_mm;
    composite(sample_rgba(g_tc_origin + g_tc_dir * t, dir), g_seg_last_mm, false, acc);
}

#if defined(MODE_POST)
// march_sample with the brick's verdict (sample_rgba_brick).
bool march_sample_brick(int i, vec3 dir, bool mixed, vec4 known, inout vec4 acc) {
    vec4 s = sample_rgba_brick(g_tc_origin + g_tc_dir * sample_t(i), dir, mixed, known);
    return composite(s, segment_mm(i), full_step(i), acc);
}
#endif

// The brick b holding sample i and the first sample at or past its exit
// (at least i + 1, at most i_to).
int brick_of_sample(int i, vec3 origin, vec3 dir, vec3 inv, vec3 brick_mm, ivec3 last_brick,
                    int i_to, out ivec3 b) {
    // Sample i's own position (march_sample), so its brick is the one
    // that holds it. The last sample may sit before its grid position: if
    // that puts it in the previous brick, the clamp to i + 1 below hands
    // it to this lookup again, which then finds that brick.
    vec3 p = origin + dir * sample_t(i);
    b = clamp(ivec3(floor(p / brick_mm)), ivec3(0), last_brick);
    vec3 lo = vec3(b) * brick_mm;
    vec3 exits = max((lo - origin) * inv, (lo + brick_mm - origin) * inv);
    float t_exit = min(min(exits.x, exits.y), exits.z);
    // A sample a rounding error past the exit reads only voxels of this
    // brick's apron, so the bound covers it.
    return clamp(int(ceil((t_exit - g_t0) / g_step_mm - 0.5)), i + 1, i_to);
}

void main() {
    hoist_render_params();
#if defined(MODE_POST)
    hoist_feature_params();
#if !defined(CLASSIFIER_SVM)
    load_weights();
#endif
#endif
    // Vulkan clip space on both sides (y down, like framebuffer rows).
    vec4 near_h = v_near_h;
    vec4 far_h = v_far_h;
    vec3 origin = v_eye_mm;
    vec3 dir = normalize(far_h.xyz / far_h.w - near_h.xyz / near_h.w);
    vec3 inv_box_mm = 1.0 / g_box_mm;
    g_tc_origin = origin * inv_box_mm;
    g_tc_dir = dir * inv_box_mm;

    // Slab test against [0, box]; a zero direction component becomes a tiny
    // one of the same sign, so no 0 * inf appears.
    vec3 safe = mix(dir, sign(dir + 1e-30) * 1e-20, lessThan(abs(dir), vec3(1e-20)));
    vec3 inv = 1.0 / safe;
    vec3 ta = -origin * inv;
    vec3 tb = (u_render.box_mm.xyz - origin) * inv;
    vec3 tmin = min(ta, tb);
    vec3 tmax = max(ta, tb);
    float t0 = max(max(tmin.x, tmin.y), max(tmin.z, 0.0));
    float t1 = min(min(tmax.x, tmax.y), tmax.z);

    // Cutting planes shorten the interval exactly (no per-sample test).
    int n_planes = min(u_render.counts.x, MAX_PLANES);
    for (int k = 0; k < n_planes; ++k) {
        vec4 pl = u_render.planes[k];
        float at_origin = dot(pl.xyz, origin) + pl.w;
        float rate = dot(pl.xyz, dir);
        if (abs(rate) < 1e-12) {
            if (at_origin < 0.0) {
                t1 = t0;
            }
        } else {
            float t = -at_origin / rate;
            if (rate > 0.0) {
                t0 = max(t0, t);
            } else {
                t1 = min(t1, t);
            }
        }
    }

    vec4 acc = vec4(0.0);
    float len = t1 - t0;
    if (len > 0.0) {
        float step_mm = u_render.eye_mm.w;
        int n = min(int(ceil(len / step_mm)), u_render.counts.z);
        // The last segment may be shorter than a step (segment_mm).
        g_t0 = t0;
        g_step_mm = step_mm;
        g_last_sample = n - 1;
        g_seg_last_mm = min(step_mm, len - float(n - 1) * step_mm);
        // PRE's loops take the full steps [0, n_loop), its last sample after.
        bool last_done = RC_LAST_IN_LOOP || g_seg_last_mm >= step_mm;
        int n_loop = last_done ? n : n - 1;
        // Samples [i_lo, i_hi) can be visible.
        int i_lo = 0;
        int i_hi = n;
        if (RC_SKIP != 0) {
            // Samples outside the occupied bricks' bounding box are
            // transparent: march only between its faces, on the same sample
            // grid (t0 + (i + 1/2) step), so the image is unchanged.
            vec3 qa = (u_render.occupied_lo_mm.xyz - origin) * inv;
            vec3 qb = (u_render.occupied_hi_mm.xyz - origin) * inv;
            float b0 = max(max(min(qa.x, qb.x), min(qa.y, qb.y)), min(qa.z, qb.z));
            float b1 = min(min(max(qa.x, qb.x), max(qa.y, qb.y)), max(qa.z, qb.z));
            if (b1 < b0 || u_render.occupied_lo_mm.x > u_render.occupied_hi_mm.x) {
                i_hi = 0;
            } else {
                i_lo = max(int(floor((b0 - t0) / step_mm)) - 1, 0);
                i_hi = min(n, int(ceil((b1 - t0) / step_mm)) + 1);
            }
        }
        // Slicer planes cut the march into up to four ranges; each plane is
        // composited where the ray crosses it, between the samples before
        // and after (front to back, like the volume).
        vec3 hit_t = vec3(1e30);
        int n_hits = 0;
        if (RC_SLICES != 0) {
            for (int a = 0; a < 3; ++a) {
                float ta = (u_render.slice_mm[a] - origin[a]) * inv[a];
                if (u_render.slice_on[a] != 0.0 && ta >= t0 && ta < t1) {
                    hit_t[n_hits] = ta;
                    ++n_hits;
                }
            }
            // Sort three values.
            if (hit_t.y < hit_t.x) hit_t.xy = hit_t.yx;
            if (hit_t.z < hit_t.y) hit_t.yz = hit_t.zy;
            if (hit_t.y < hit_t.x) hit_t.xy = hit_t.yx;
        }
        vec3 brick_mm = u_render.brick.w * u_render.box_mm.xyz * u_render.texel_size.xyz;
        ivec3 last_brick = ivec3(u_render.brick.xyz) - 1;
        int i = 0;
        for (int range = 0; range <= 3 * RC_SLICES; ++range) {
            // Samples before the plane: those whose position t precedes it.
            int i_end = range < n_hits
                ? clamp(int(ceil((hit_t[range] - t0) / step_mm - 0.5)), 0, n)
                : n;
            i = max(i, i_lo);
            int i_to = min(min(i_end, i_hi), n_loop);
            if (RC_SKIP != 0) {
#if defined(MODE_POST)
                // One sample per lane per iteration whatever its brick, so
                // lanes in short or different bricks do not wait on each
                // other (llvmpipe runs a loop until its last lane leaves);
                // a brick lookup only for lanes that left theirs, empty
                // bricks skipped inside the lookup loop.
                int i_brick_end = i;
                bool mixed = false;
                vec4 known = vec4(0.0);
                while (i < i_to) {
                    while (i >= i_brick_end && i < i_to) {
                        ivec3 b;
                        int i_next = brick_of_sample(i, origin, dir, inv, brick_mm, last_brick,
                                                     i_to, b);
                        vec4 alpha;
                        int kind = post_brick_kind(b, alpha);
                        mixed = kind == 2;
                        known = alpha;
                        i_brick_end = i_next;
                        if (kind == 0) {
                            i = i_next;
                        }
                    }
                    if (i >= i_to) {
                        break;
                    }
                    if (march_sample_brick(i, dir, mixed, known, acc)) {
                        break;
                    }
                    ++i;
                }
#else
                // One grid lookup per brick the ray crosses, then the
                // brick's samples without tests (a loop, which lavapipe
                // leaves early, unlike a branch).
                while (i < i_to) {
                    ivec3 b;
                    int i_next = brick_of_sample(i, origin, dir, inv, brick_mm, last_brick, i_to,
                                                 b);
                    int i_stop = brick_occupied(b) ? i_next : i;
                    for (; i < i_stop; ++i) {
                        if (march_sample(i, dir, acc)) {
                            break;
                        }
                    }
                    if (acc.a > g_opaque) {
                        break;
                    }
                    i = i_next;
                }
#endif
            } else {
                for (; i < i_to; ++i) {
                    if (march_sample(i, dir, acc)) {
                        break;
                    }
                }
            }
            // The short last sample, in the range it belongs to (outside the
            // occupied box or in an empty brick it is exactly transparent).
            if (!last_done && i_end >= n && acc.a <= g_opaque) {
                march_last_sample(dir, acc);
                last_done = true;
            }
            if (acc.a > g_opaque || range >= n_hits) {
                break;
            }
            i = max(i, i_end);
            // The plane: greyscale of the data (luminance for RGB), windowed.
            vec3 tc = (origin + dir * hit_t[range]) / g_box_mm;
            float v = dot(texture(u_volume, tc).xyz, u_render.luminance.xyz);
            float grey = clamp((v - u_render.slice_window.x) * u_render.slice_window.y, 0.0, 1.0);
            float a = u_render.slice_mm.w;
            acc.rgb += (1.0 - acc.a) * a * linear_from_srgb(vec3(grey));
            acc.a += (1.0 - acc.a) * a;
            if (acc.a > g_opaque) {
                break;
            }
        }
    }
    // Premultiplied sRGB: the straight colour encoded, then premultiplied
    // again (what egui's textures and Frame::straight_rgba expect).
    if (acc.a > 0.0) {
        acc.rgb = srgb_from_linear(acc.rgb / acc.a) * acc.a;
    }
    o_colour = acc;
}

#endif
