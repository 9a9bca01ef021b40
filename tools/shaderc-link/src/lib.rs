//! Empty on purpose. This crate exists for its build script, which tells
//! rustc to link the static glslang and SPIRV-Tools archives that Debian ships
//! (`glslang-dev`, `spirv-tools`) into whatever depends on it.
//!
//! Why: Debian's `libshaderc_combined.a` and `libshaderc.so.1` are built
//! against *separate* glslang/SPIRV-Tools libraries and leave those symbols
//! undefined, while building shaderc from source takes ~24 minutes here. The
//! `shaderc` crate with `prefer-static-linking` picks up the combined archive;
//! this crate supplies the rest. volpaint's `build.rs` references it with
//! `use shaderc_link as _;` so the link lines reach the build-script binary.
