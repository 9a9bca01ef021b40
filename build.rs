//! Build script: compiles every shader under `shaders/` (`*.comp`, `*.vert`,
//! `*.frag`; `shaders/lib/` holds `#include`-only GLSL) to SPIR-V with shaderc
//! and writes `$OUT_DIR/<file name>.spv`, e.g. `copy_test.comp.spv`, which
//! `src/gpu/shaders.rs` embeds. GLSL 450, Vulkan 1.2 target, optimised,
//! warnings are errors: a shader problem fails the build, never the run.
//!
//! shaderc is linked statically from the distribution's archives; the
//! glslang/SPIRV-Tools half of that link comes from `tools/shaderc-link`.
use shaderc_link as _;

use std::path::{Path, PathBuf};

const SHADER_DIR: &str = "shaders";
const INCLUDE_DIR: &str = "shaders/lib";

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if let Err(message) = run() {
        // A build script reports failure by exiting non-zero; cargo prints stderr.
        eprintln!("{message}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), String> {
    let manifest_dir =
        PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").map_err(|e| e.to_string())?);
    let out_dir = PathBuf::from(std::env::var("OUT_DIR").map_err(|e| e.to_string())?);
    let shader_dir = manifest_dir.join(SHADER_DIR);
    let include_dir = manifest_dir.join(INCLUDE_DIR);

    // Watch the folders (new files) and every file (edits).
    println!("cargo:rerun-if-changed={}", shader_dir.display());
    println!("cargo:rerun-if-changed={}", include_dir.display());
    println!(
        "cargo:rerun-if-changed={}",
        manifest_dir.join("src/gpu/bindings.rs").display()
    );
    for lib in list_files(&include_dir)? {
        println!("cargo:rerun-if-changed={}", lib.display());
    }

    let mut jobs = Vec::new();
    for path in list_files(&shader_dir)? {
        println!("cargo:rerun-if-changed={}", path.display());
        if let Some(kind) = shader_kind(&path) {
            jobs.push((path, kind));
        }
    }
    // Largest first, so the last shader to finish is a short one.
    jobs.sort_by_key(|(path, _)| std::cmp::Reverse(std::fs::metadata(path).map_or(0, |m| m.len())));
    // Optimised compiles take seconds each and are the longest step of a
    // fresh build's critical path: spread them over the jobs cargo gives
    // this script (one compiler per thread; each shader is independent).
    let threads = std::env::var("NUM_JOBS")
        .ok()
        .and_then(|n| n.parse::<usize>().ok())
        .unwrap_or(1)
        .clamp(1, jobs.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<Result<usize, String>> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| -> Result<usize, String> {
                    let compiler = shaderc::Compiler::new().map_err(|e| format!("shaderc: {e}"))?;
                    let mut done = 0;
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some((path, kind)) = jobs.get(i) else {
                            return Ok(done);
                        };
                        compile(&compiler, path, *kind, &include_dir, &out_dir)?;
                        done += 1;
                    }
                })
            })
            .collect();
        workers
            .into_iter()
            .map(|w| {
                w.join()
                    .unwrap_or_else(|_| Err("shader thread panicked".into()))
            })
            .collect()
    });
    let mut compiled = 0;
    for r in results {
        compiled += r?;
    }
    if compiled == 0 {
        return Err(format!("no shaders found under {}", shader_dir.display()));
    }
    Ok(())
}

/// Compiles one shader to `out_dir/<file name>.spv`.
fn compile(
    compiler: &shaderc::Compiler,
    path: &Path,
    kind: shaderc::ShaderKind,
    include_dir: &Path,
    out_dir: &Path,
) -> Result<(), String> {
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| format!("non-UTF-8 shader file name {}", path.display()))?;
    let source = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let options = compile_options(include_dir.to_path_buf())?;
    let artifact = compiler
        .compile_into_spirv(
            &source,
            kind,
            &path.display().to_string(),
            "main",
            Some(&options),
        )
        .map_err(|e| format!("shader {name} failed to compile:\n{e}"))?;
    let spv = out_dir.join(format!("{name}.spv"));
    std::fs::write(&spv, artifact.as_binary_u8())
        .map_err(|e| format!("cannot write {}: {e}", spv.display()))
}

/// Sorted regular files directly inside `dir` (the shader tree is flat).
fn list_files(dir: &Path) -> Result<Vec<PathBuf>, String> {
    let entries =
        std::fs::read_dir(dir).map_err(|e| format!("cannot list {}: {e}", dir.display()))?;
    let mut files = Vec::new();
    for entry in entries {
        let path = entry
            .map_err(|e| format!("cannot list {}: {e}", dir.display()))?
            .path();
        if path.is_file() {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

fn shader_kind(path: &Path) -> Option<shaderc::ShaderKind> {
    match path.extension()?.to_str()? {
        "comp" => Some(shaderc::ShaderKind::Compute),
        "vert" => Some(shaderc::ShaderKind::Vertex),
        "frag" => Some(shaderc::ShaderKind::Fragment),
        _ => None,
    }
}

/// The binding numbers shared with Rust (each a `BINDING_<name>` macro).
mod bindings {
    #![allow(dead_code)]
    include!("src/gpu/bindings.rs");
}

fn compile_options(include_dir: PathBuf) -> Result<shaderc::CompileOptions<'static>, String> {
    let mut options = shaderc::CompileOptions::new().map_err(|e| format!("shaderc: {e}"))?;
    for (name, number) in bindings::BINDINGS {
        options.add_macro_definition(&format!("BINDING_{name}"), Some(&number.to_string()));
    }
    options.set_source_language(shaderc::SourceLanguage::GLSL);
    options.set_forced_version_profile(450, shaderc::GlslProfile::None);
    options.set_target_env(
        shaderc::TargetEnv::Vulkan,
        shaderc::EnvVersion::Vulkan1_2 as u32,
    );
    options.set_optimization_level(shaderc::OptimizationLevel::Performance);
    options.set_warnings_as_errors();
    // Both `#include "x.glsl"` and `#include <x.glsl>` resolve in shaders/lib only,
    // so a shader cannot accidentally pick up a file from elsewhere.
    options.set_include_callback(move |requested, _kind, _requester, _depth| {
        let path = include_dir.join(requested);
        let content = std::fs::read_to_string(&path).map_err(|e| {
            format!(
                "#include \"{requested}\": cannot read {}: {e}",
                path.display()
            )
        })?;
        Ok(shaderc::ResolvedInclude {
            resolved_name: path.display().to_string(),
            content,
        })
    });
    Ok(options)
}
