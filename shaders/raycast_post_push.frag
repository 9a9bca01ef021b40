#version 450
// Postclassified ray casting (features + MLP per ray sample), weights from
// the push variant (see lib/raycast_main.glsl and gpu::raycast).
#define MODE_POST
#define WEIGHTS_PUSH
#include "raycast_main.glsl"
