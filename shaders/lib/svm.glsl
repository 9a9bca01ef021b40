// RBF-SVM decision, the GLSL twin of classify::svm's fast path: expanded
// distance relative to the support-vector centroid c, in base-2 exponents,
//   log2 K = kx + ks_i + x'.s'_i,  x' = x - c,  kx = -γ log2(e) |x'|²,
//   s'_i = 2γ log2(e) (s_i - c),  ks_i = -γ log2(e) |s_i - c|²,
// clamped at 0 (a rounding-negative distance never gives K > 1).
// For extreme γ that form cancels catastrophically (SVM_DIRECT = 1, chosen
// by classify::svm::fast::use_direct_distance): records hold s' = s - c and
// ks = -γ log2(e) instead, and log2 K = ks · |x' - s'|² (svm_log2_kernel).
//
// Storage layout (mirrored by gpu::gpu_data::SVM_* constants): each support
// vector is SV_VEC4 vec4s: lanes 0..N_FEATURES-1 hold s', lane N_FEATURES
// holds ks (the voxel vector has 1 there, so the dot product adds it), lane
// N_FEATURES+1 holds αᵢyᵢ (the voxel vector has 0 there). The list is padded
// with zero records to a multiple of SVM_TILE (coefficient 0: no effect).
#ifndef VOLPAINT_SVM_GLSL
#define VOLPAINT_SVM_GLSL

// 1: direct distances (gpu::gpu_data::ClassifySpecialization::svm_direct).
layout(constant_id = 10) const int SVM_DIRECT = 0;

const int SVM_TILE = 128;     // support vectors per shared-memory tile
// ceil((MAX_FEATURES + 2) / 4): 7, or 23 with a feature bank.
const int SVM_MAX_VEC4 = (VOLPAINT_MAX_FEATURES + 2 + 3) / 4;
// vec4s of the centroid in the model blocks (gpu::gpu_data::SVM_CENTER_VEC4S
// and SVM_BANK_CENTER_VEC4S).
#define SVM_CENTER_VEC4 ((VOLPAINT_MAX_FEATURES + 3) / 4)
const int SV_VEC4 = (N_FEATURES + 2 + 3) / 4;
const int KS_LANE = N_FEATURES;
const int COEF_LANE = N_FEATURES + 1;

// Next f32 above / below 0.5 (svm::fast::HALF_UP / HALF_DOWN): a positive
// decision maps strictly above 0.5 even where the logistic rounds to 0.5.
const float HALF_UP = 0.500000059604644775390625;
const float HALF_DOWN = 0.4999999701976776123046875;

// x'[f] = feat[f] - c[f] into x (vec4 lanes) and |x'|² into kx, with literal
// indices (registers; see mlp.glsl). Needs `feat`, `x`, `kx` and a `center`
// array expression SVM_CENTER_ARRAY in scope.
#define SVM_CENTRE(f) if (f < N_FEATURES) { \
        float d = feat[f] - SVM_CENTER_ARRAY[f >> 2][f & 3]; \
        x[f >> 2][f & 3] = d; \
        kx = fma(d, d, kx); \
    }

// Lanes of vec4 j that hold features (1) rather than ks / αy / padding (0);
// folds to constants after specialization.
vec4 svm_feature_mask(int j) {
    return vec4(lessThan(ivec4(4 * j) + ivec4(0, 1, 2, 3), ivec4(N_FEATURES)));
}

// SVM_DIRECT: adds |x'_j - s'_j|² over the feature lanes of vec4 j of
// record REC[r ..] to d2 (literal j keeps x in registers, as SVM_CENTRE).
#define SVM_DIRECT_TERM(j, REC, r) if (SV_VEC4 > j) { \
        vec4 d = (x[j] - REC[r + j]) * svm_feature_mask(j); \
        d2 += dot(d, d); \
    }

// 1 / (1 + exp(-slope f)) with the sign guarantee; NaN -> 0.
float svm_certainty(float f, float slope_log2e) {
    float t = f * slope_log2e;
    float e = exp2(-abs(t));
    float inv = 1.0 / (1.0 + e);
    if (f > 0.0) {
        return max(inv, HALF_UP);
    }
    if (f < 0.0) {
        return min(e * inv, HALF_DOWN);
    }
    return f == 0.0 ? 0.5 : 0.0;
}

#endif
