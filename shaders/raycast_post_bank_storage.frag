#version 450
// Postclassified ray casting of a feature-bank MLP, weights from the storage
// variant: the paper's inputs from the interpolated volume, the bank's
// interpolated from gpu::bank's images (bindings 8..=23).
#define MODE_POST
#define WEIGHTS_STORAGE
#define BANK_FEATURES
#define VOLPAINT_BANK_BINDING BINDING_RAY_POST_BANK_0
#include "raycast_main.glsl"
