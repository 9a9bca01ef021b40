//! The crate's layers (lib.rs: "data flows one way"): a lower module never
//! names a higher one in code (doc links are fine). A `use` that breaks the
//! rule fails here with the file and line.

use std::path::Path;

/// Each module and the modules it must not use.
const RULES: [(&str, &[&str]); 4] = [
    (
        "volume",
        &[
            "features", "paint", "classify", "gpu", "app", "viewer", "cli", "bench", "bricks",
            "remote",
        ],
    ),
    (
        "features",
        &[
            "paint", "classify", "gpu", "app", "viewer", "cli", "bench", "bricks", "remote",
        ],
    ),
    (
        "paint",
        &["gpu", "app", "viewer", "cli", "bench", "bricks", "remote"],
    ),
    (
        "classify",
        &["gpu", "app", "viewer", "cli", "bench", "bricks", "remote"],
    ),
];

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn lower_layers_never_use_higher_ones() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut broken = Vec::new();
    for (module, forbidden) in RULES {
        let mut files = Vec::new();
        rust_files(&src.join(module), &mut files);
        assert!(!files.is_empty(), "src/{module} has no files");
        for file in files {
            let text = std::fs::read_to_string(&file).unwrap();
            for (n, line) in text.lines().enumerate() {
                let code = line.trim_start();
                if code.starts_with("//") {
                    continue;
                }
                for higher in forbidden {
                    if code.contains(&format!("crate::{higher}::"))
                        || code.contains(&format!("crate::{higher};"))
                        || code.contains(&format!("crate::{higher}::{{"))
                    {
                        broken.push(format!("{}:{}: {}", file.display(), n + 1, code));
                    }
                }
            }
        }
    }
    assert!(broken.is_empty(), "layering broken:\n{}", broken.join("\n"));
}
