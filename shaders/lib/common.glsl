// Shared helpers for volpaint's compute shaders. Included by path from
// shaders/lib (build.rs resolves every #include there).
#ifndef VOLPAINT_COMMON_GLSL
#define VOLPAINT_COMMON_GLSL

// True when `voxel` lies inside a volume of `dims` voxels. Dispatches round the
// grid up to whole workgroups, so every shader must discard the overhang.
bool inside_volume(ivec3 voxel, ivec3 dims) {
    return all(greaterThanEqual(voxel, ivec3(0))) && all(lessThan(voxel, dims));
}

#endif
