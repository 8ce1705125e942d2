//! Allocator settings for a process that allocates and frees tensors of megabytes in a loop.
//!
//! glibc's malloc serves blocks above its mmap threshold (128 KiB by default, raised dynamically)
//! with fresh mmaps and trims freed memory back to the OS, so every large tensor of every layer pays
//! its page faults again. Keeping freed memory for reuse cut one ViT-L encoder block (5 steps) from
//! 235 to 192 ms on the reference machine (docs/PERFORMANCE.md). Peak RSS is unchanged; RSS simply
//! stays near the peak while requests keep coming. The service gives the kept memory back once it
//! has been idle for a second (`release_free_memory`), so a burst's peak does not stay resident.

/// Blocks up to this size come from the heap and are reused; larger ones still use mmap.
pub(crate) const MMAP_THRESHOLD: usize = 32 << 20;

/// Applies the settings; a no-op off glibc, or with SURGWAM_MALLOC_TUNING=0 (for before/after
/// figures). Environment variables (MALLOC_MMAP_THRESHOLD_, MALLOC_TRIM_THRESHOLD_) set by the user win.
pub fn tune_for_tensors() {
    if std::env::var("SURGWAM_MALLOC_TUNING").is_ok_and(|v| v == "0") {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let user_set = |k: &str| std::env::var_os(k).is_some();
        // SAFETY: mallopt only changes allocator parameters; called before worker threads start.
        unsafe {
            if !user_set("MALLOC_MMAP_THRESHOLD_") {
                libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD as libc::c_int);
            }
            if !user_set("MALLOC_TRIM_THRESHOLD_") {
                libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX);
            }
        }
    }
}

/// Returns the heap's free memory to the OS (glibc's `malloc_trim`, over every arena); whether
/// anything was released. A no-op off glibc. It costs a few milliseconds, and the next large
/// allocations their page faults again, so the service calls it only when idle.
pub(crate) fn release_free_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: malloc_trim only returns free pages; it is thread-safe.
        unsafe { libc::malloc_trim(0) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}
