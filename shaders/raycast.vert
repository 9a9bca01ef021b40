#version 450
// Full-screen triangle for the ray caster: vertices (-1,-1), (3,-1), (-1,3)
// in NDC cover the whole viewport with one primitive and no vertex buffer.
//
// The camera is applied here, not in the fragment shader: lavapipe (Mesa
// 22) inlines uniform values that decide branches into the fragment shader
// and recompiles it whenever they change (~0.3 s for the ray caster), so a
// camera read there made every frame of an orbit a shader compile. The
// fragment shader gets the ray's end points as varyings instead.

// The leading members of the fragment shaders' RenderParams (binding 1,
// mirrored by gpu::gpu_data::RenderParams).
layout(std140, set = 0, binding = BINDING_RAY_PARAMS) uniform RenderParams {
    mat4 world_from_clip;   // inverse of projection * view (Vulkan clip space, y down)
    vec4 eye_mm;            // xyz: eye; w: step length in mm
} u_render;

// world_from_clip applied to the near and far points of this vertex; linear
// in NDC, so interpolating them (w = 1 everywhere) is exact.
layout(location = 0) noperspective out vec4 v_near_h;
layout(location = 1) noperspective out vec4 v_far_h;
layout(location = 2) flat out vec3 v_eye_mm;

void main() {
    vec2 uv = vec2(float((gl_VertexIndex << 1) & 2), float(gl_VertexIndex & 2));
    vec2 ndc = uv * 2.0 - 1.0;
    v_near_h = u_render.world_from_clip * vec4(ndc, 0.0, 1.0);
    v_far_h = u_render.world_from_clip * vec4(ndc, 1.0, 1.0);
    v_eye_mm = u_render.eye_mm.xyz;
    gl_Position = vec4(ndc, 0.0, 1.0);
}
