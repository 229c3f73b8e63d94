//! Process allocator tunables for the tensor-heavy batch jobs (training, evaluation).

/// Keeps freed memory in the process instead of returning every large block to the system.
///
/// A training step or an evaluated pair allocates and frees hundreds of multi-megabyte
/// tensors; glibc's defaults (a fresh `mmap` per block above its threshold, zeroed page by page
/// on first touch, and trimming the heap top) turn that into system time: guided training
/// steps were 3× slower (9.1 s vs 3.0 s for 4 pairs) and `drsc eval` spent more system than
/// user time, measured on the 2-core CPU. Call it before the worker threads start.
pub fn keep_freed_memory() {
    // SAFETY: mallopt only changes allocator tunables; callers run it before spawning threads.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 512 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}
