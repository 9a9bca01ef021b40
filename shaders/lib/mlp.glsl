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

float sigmoid_safe(float z) {
    float zc = clamp(z, -SIGMOID_Z_LIMIT, SIGMOID_Z_LIMIT);
    return 1.0 / (1.0 + exp(-zc));
}

float mlp_forward(float x[MAX_FEATURES]) {
    float o = mlp_weight(MLP_B2);
    for (int h = 0; h < N_HIDDEN; ++h) {
        float acc = mlp_weight(MLP_B1 + h);
        for (int f = 0; f < N_FEATURES; ++f) {
            acc = fma(mlp_weight(h * N_FEATURES + f), x[f], acc);
        }
        o = fma(mlp_weight(MLP_W2 + h), sigmoid_safe(acc), o);
    }
    return sigmoid_safe(o);
}

#endif
