#version 450
// Postclassified ray casting (features + MLP per ray sample), weights from
// the uniform variant (see lib/raycast_main.glsl and gpu::raycast).
#define MODE_POST
#define WEIGHTS_UNIFORM
#include "raycast_main.glsl"
