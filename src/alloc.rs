//! Process allocator tunables for the tensor-heavy commands (serving, correction, training,
//! evaluation, benchmarks).

/// Keeps freed memory in the process instead of returning every large block to the system.
///
/// A training step or an evaluated pair allocates and frees hundreds of multi-megabyte
/// tensors, and a corrected pair dozens of megabyte-sized planes; glibc's defaults (a fresh
/// `mmap` per block above its threshold, zeroed page by page on first touch, and trimming the
/// heap top) turn that into page faults and system time: guided training steps were 3× slower
/// (9.1 s vs 3.0 s for 4 pairs), `drsc eval` spent more system than user time, and a one-frame
/// 640×480 request to the server took 68 instead of 60 ms of engine time (README, "Geometric
/// corrector speed"), measured on the 2-core CPU. The process then keeps about its peak
/// working set. `DRSC_KEEP_FREED=off` (read here) leaves glibc's defaults. Call it before the
/// worker threads start.
pub fn keep_freed_memory() {
    if std::env::var("DRSC_KEEP_FREED").is_ok_and(|v| v.eq_ignore_ascii_case("off")) {
        return;
    }
    // SAFETY: mallopt only changes allocator tunables; callers run it before spawning threads.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 512 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}
