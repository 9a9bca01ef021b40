//! Emits link lines for the static glslang / SPIRV-Tools archives that
//! shaderc's combined archive leaves undefined (see src/lib.rs).
use std::path::{Path, PathBuf};

/// Archives in dependency order (a static archive must come before the ones it
/// uses). `OGLCompiler`/`OSDependent` were folded into `glslang` in glslang 14,
/// so archives that do not exist are skipped.
const ARCHIVES: [&str; 8] = [
    "glslang",
    "MachineIndependent",
    "GenericCodeGen",
    "OSDependent",
    "OGLCompiler",
    "SPIRV",
    "SPIRV-Tools-opt",
    "SPIRV-Tools",
];

fn candidate_dirs() -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    if let Ok(dir) = std::env::var("VOLPAINT_GLSLANG_LIB_DIR") {
        dirs.push(PathBuf::from(dir));
    }
    if let Ok(dir) = std::env::var("SHADERC_LIB_DIR") {
        dirs.push(PathBuf::from(dir));
    }
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_else(|_| "x86_64".into());
    for dir in [
        format!("/usr/lib/{arch}-linux-gnu"),
        "/usr/lib64".to_owned(),
        "/usr/lib".to_owned(),
        "/usr/local/lib".to_owned(),
    ] {
        dirs.push(PathBuf::from(dir));
    }
    dirs
}

fn main() {
    println!("cargo:rerun-if-env-changed=VOLPAINT_GLSLANG_LIB_DIR");
    println!("cargo:rerun-if-env-changed=SHADERC_LIB_DIR");
    println!("cargo:rerun-if-changed=build.rs");

    let dirs = candidate_dirs();
    let has = |dir: &Path, lib: &str| dir.join(format!("lib{lib}.a")).is_file();
    let Some(dir) = dirs.iter().find(|dir| has(dir, "glslang") && has(dir, "SPIRV-Tools")) else {
        panic!(
            "shaderc-link: static glslang/SPIRV-Tools archives (libglslang.a, libSPIRV-Tools.a) \
             not found in {dirs:?}; run tools/setup.sh (installs glslang-dev and spirv-tools) \
             or set VOLPAINT_GLSLANG_LIB_DIR"
        );
    };
    println!("cargo:rustc-link-search=native={}", dir.display());
    for lib in ARCHIVES.iter().filter(|lib| has(dir, lib)) {
        println!("cargo:rustc-link-lib=static={lib}");
    }
    // glslang and SPIRV-Tools are C++.
    println!("cargo:rustc-link-lib=dylib=stdc++");
}
