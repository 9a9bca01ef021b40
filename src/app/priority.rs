//! OS scheduling priority of the viewer's background threads.
//!
//! On a machine with few cores (lavapipe renders on the CPU too) the UI
//! thread shares them with the trainer, the slice classifier, the 3-D
//! worker and its software rasteriser. Those threads run at a higher nice
//! value, so the UI thread (and the rasteriser threads of its own Vulkan
//! device, which it created) win every contended time slice; when the UI
//! is idle the background threads still get all the CPU there is.

/// Nice increment of background threads (0 normal, 19 lowest). With the
/// Linux CFS weights, nice 10 against nice 0 is about 1 to 10.
pub const BACKGROUND_NICE_INCREMENT: i32 = 10;

/// Environment variable that overrides [`BACKGROUND_NICE_INCREMENT`]
/// (0 to 19; 0 keeps background threads at the UI's priority, e.g. on a
/// machine with cores to spare).
pub const BACKGROUND_NICE_ENV: &str = "VOLPAINT_BACKGROUND_NICE";

/// The increment in effect: [`BACKGROUND_NICE_ENV`] when it is a number in
/// 0..=19, else [`BACKGROUND_NICE_INCREMENT`].
pub fn background_nice_increment() -> i32 {
    std::env::var(BACKGROUND_NICE_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<i32>().ok())
        .filter(|n| (0..=19).contains(n))
        .unwrap_or(BACKGROUND_NICE_INCREMENT)
}

/// Lowers the calling thread's priority by [`background_nice_increment`]
/// (relative to what it has, never raising it). Threads it creates later
/// inherit the new value (Linux), e.g. the rasteriser threads of a Vulkan
/// device created on it. Best effort: a failure is logged and ignored, and
/// on other systems this does nothing.
pub fn lower_current_thread_priority() {
    #[cfg(target_os = "linux")]
    {
        // On Linux the nice value is per thread: PRIO_PROCESS with a thread
        // id affects that thread only (setpriority(2), NOTES).
        // SAFETY: plain syscalls on the calling thread; errno is read right
        // after the call that may set it.
        unsafe {
            let tid = libc::gettid() as libc::id_t;
            *libc::__errno_location() = 0;
            let current = libc::getpriority(libc::PRIO_PROCESS, tid);
            if current == -1 && *libc::__errno_location() != 0 {
                tracing::debug!("getpriority: {}", std::io::Error::last_os_error());
                return;
            }
            let increment = background_nice_increment();
            if increment == 0 {
                return;
            }
            let nice = (current + increment).min(19);
            if libc::setpriority(libc::PRIO_PROCESS, tid, nice) != 0 {
                tracing::debug!("setpriority({nice}): {}", std::io::Error::last_os_error());
            }
        }
    }
}

/// The calling thread's nice value (Linux; None elsewhere or on error).
pub fn current_thread_nice() -> Option<i32> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: as above.
        unsafe {
            let tid = libc::gettid() as libc::id_t;
            *libc::__errno_location() = 0;
            let current = libc::getpriority(libc::PRIO_PROCESS, tid);
            if current == -1 && *libc::__errno_location() != 0 {
                return None;
            }
            Some(current)
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lowers_only_the_calling_thread() {
        let before = current_thread_nice();
        let (inner, child) = std::thread::spawn(|| {
            let start = current_thread_nice();
            lower_current_thread_priority();
            let lowered = current_thread_nice();
            // A thread made after the call inherits the lowered value.
            let child = std::thread::spawn(current_thread_nice).join().unwrap();
            ((start, lowered), child)
        })
        .join()
        .unwrap();
        assert_eq!(
            current_thread_nice(),
            before,
            "the caller's thread is untouched"
        );
        if cfg!(target_os = "linux") {
            let (start, lowered) = (inner.0.unwrap(), inner.1.unwrap());
            assert_eq!(lowered, (start + background_nice_increment()).min(19));
            assert_eq!(child, Some(lowered));
        }
    }
}
