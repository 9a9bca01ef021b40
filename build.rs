//! Build script. Shader compilation (shaderc, shaders/ -> SPIR-V) arrives with
//! the Vulkan compute issue; until then it only tracks the shaders folder.
fn main() {
    println!("cargo:rerun-if-changed=shaders");
    println!("cargo:rerun-if-changed=build.rs");
}
