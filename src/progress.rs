//! Progress reporting for long work: an indicatif bar on the CLI, silent in
//! tests and library use unless asked for.

use indicatif::{ProgressBar, ProgressStyle};

/// Creates a progress bar of `len` steps when `show` is true, a hidden one otherwise.
pub fn bar(len: u64, message: &str, show: bool) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(
            "{msg:>12} [{bar:40}] {pos}/{len} ({elapsed_precise}, eta {eta})",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    pb.set_message(message.to_string());
    pb
}

/// A spinner for work of unknown length (training, generating), hidden when
/// `show` is false. Ticks on its own thread until finished.
pub fn spinner(message: &str, show: bool) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new_spinner();
    pb.set_style(
        ProgressStyle::with_template("{spinner} {msg} ({elapsed})").expect("static template"),
    );
    pb.set_message(message.to_string());
    pb.enable_steady_tick(std::time::Duration::from_millis(120));
    pb
}
