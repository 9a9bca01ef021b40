#version 450
// Preclassified ray casting: samples the certainty images of the compute
// pass (see lib/raycast_main.glsl and gpu::raycast).
#define MODE_PRE
#include "raycast_main.glsl"
