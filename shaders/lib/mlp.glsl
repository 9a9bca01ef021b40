// MLP forward pass, the GLSL twin of classify::mlp (weight layout of
// Mlp::parameters: w1 row-major [h * N_FEATURES + f], then b1, w2, b2).
// The includer defines `float mlp_weight(int i)` (push constants, uniform or
// storage block) and includes features.glsl first.
#ifndef VOLPAINT_MLP_GLSL
#define VOLPAINT_MLP_GLSL

layout(constant_id = 9) const int N_HIDDEN = 8;

const int MLP_B1 = N_HIDDEN * N_FEATURES;
const int MLP_W2 = MLP_B1 + N_HIDDEN;
const int MLP_B2 = MLP_W2 + N_HIDDEN;

// fastmath::SIGMOID_Z_LIMIT: exp(80) and exp(-80) are finite and normal in
// f32, so the logistic never sees Inf and never returns NaN.
const float SIGMOID_Z_LIMIT = 80.0;

// NaN (Inf - Inf in the sums of a net with weights near f32::MAX) maps to
// -SIGMOID_Z_LIMIT, as fastmath::sigmoid does; GLSL's clamp is undefined for
// NaN (lavapipe returned the upper bound). Tested on the bits, immune to
// fast-math folding of isnan.
float sigmoid_safe(float z) {
    bool nan = (floatBitsToUint(z) & 0x7fffffffu) > 0x7f800000u;
    float zc = nan ? -SIGMOID_Z_LIMIT : clamp(z, -SIGMOID_Z_LIMIT, SIGMOID_Z_LIMIT);
    return 1.0 / (1.0 + exp(-zc));
}

// x[f] * w[h * N_FEATURES + f] summed over f with literal indices: after
// specialization the `f < N_FEATURES` tests fold, so the feature array
// stays in registers even where the driver does not unroll a loop (on
// lavapipe a loop over f made 11-input nets ~2.5x slower per hidden unit).
#define MLP_TERM(f) if (f < N_FEATURES) { acc = fma(mlp_weight(row + f), x[f], acc); }

float mlp_hidden_sum(int h, float x[MAX_FEATURES]) {
    int row = h * N_FEATURES;
    float acc = mlp_weight(MLP_B1 + h);
    MLP_TERM(0) MLP_TERM(1) MLP_TERM(2) MLP_TERM(3) MLP_TERM(4) MLP_TERM(5)
    MLP_TERM(6) MLP_TERM(7) MLP_TERM(8) MLP_TERM(9) MLP_TERM(10) MLP_TERM(11)
    MLP_TERM(12) MLP_TERM(13) MLP_TERM(14) MLP_TERM(15) MLP_TERM(16) MLP_TERM(17)
    MLP_TERM(18) MLP_TERM(19) MLP_TERM(20) MLP_TERM(21) MLP_TERM(22) MLP_TERM(23)
    return acc;
}

float mlp_forward(float x[MAX_FEATURES]) {
    float o = mlp_weight(MLP_B2);
    for (int h = 0; h < N_HIDDEN; ++h) {
        o = fma(mlp_weight(MLP_W2 + h), sigmoid_safe(mlp_hidden_sum(h, x)), o);
    }
    return sigmoid_safe(o);
}

#endif
