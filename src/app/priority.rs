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

/// Lowers the calling thread's priority to the main thread's nice value
/// plus [`background_nice_increment`] (at most 19). Idempotent, and never
/// raises a priority: a thread that inherited a lowered value from its
/// creator (or was lowered already) keeps it. Threads it creates later
/// inherit the new value (Linux), e.g. the rasteriser threads of a Vulkan
/// device created on it. Best effort: a failure is logged and ignored, and
/// on other systems this does nothing.
pub fn lower_current_thread_priority() {
    #[cfg(target_os = "linux")]
    {
        let increment = background_nice_increment();
        // On Linux the nice value is per thread: PRIO_PROCESS with a thread
        // id affects that thread only (setpriority(2), NOTES); the main
        // thread's id is the process id.
        // SAFETY: getpid/gettid cannot fail.
        let (pid, tid) = unsafe { (libc::getpid() as libc::id_t, libc::gettid() as libc::id_t) };
        let (Some(main), Some(current)) = (nice_of(pid), nice_of(tid)) else {
            tracing::debug!("getpriority: {}", std::io::Error::last_os_error());
            return;
        };
        let nice = (main + increment).min(19);
        if increment == 0 || current >= nice {
            return;
        }
        // SAFETY: a plain syscall on the calling thread.
        if unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, nice) } != 0 {
            tracing::debug!("setpriority({nice}): {}", std::io::Error::last_os_error());
        }
    }
}

/// Nice value of thread `id` (getpriority returns -1 both as a value and
/// as the error, so errno tells them apart).
#[cfg(target_os = "linux")]
fn nice_of(id: libc::id_t) -> Option<i32> {
    // SAFETY: errno is thread-local; it is cleared and read around the call.
    unsafe {
        *libc::__errno_location() = 0;
        let nice = libc::getpriority(libc::PRIO_PROCESS, id);
        (nice != -1 || *libc::__errno_location() == 0).then_some(nice)
    }
}

/// The calling thread's nice value (Linux; None elsewhere or on error).
pub fn current_thread_nice() -> Option<i32> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid cannot fail.
        nice_of(unsafe { libc::gettid() } as libc::id_t)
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
