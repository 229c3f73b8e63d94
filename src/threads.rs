//! Thread budgets. libtorch's intra-op pool defaults to every core *per thread that calls it*,
//! so several model workers (or a busy machine) oversubscribe the CPU, and OpenMP's spinning
//! workers then slow each other down several-fold. drsc sizes every pool from the cores this
//! process may actually use (cgroup CPU quotas and the affinity mask included), split across
//! the workers that share them.

/// CPU cores this process may use: `std::thread::available_parallelism`, which reads the
/// affinity mask and cgroup v1/v2 CPU quotas on Linux (1 if it cannot tell).
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Intra-op threads for each of `workers` workers sharing `cores` cores: `cores / workers`,
/// at least 1 (more workers than cores get one thread each).
pub fn per_worker(cores: usize, workers: usize) -> usize {
    (cores / workers.max(1)).max(1)
}

/// Sets the calling thread's libtorch intra-op threads: `explicit` when given (an error for 0),
/// else all available cores. Returns the effective count.
///
/// # Errors
/// [`crate::Error::InvalidArgument`] for `Some(0)`.
pub fn apply(explicit: Option<usize>) -> crate::Result<usize> {
    let n = match explicit {
        Some(0) => {
            return Err(crate::Error::InvalidArgument(
                "--threads must be at least 1".into(),
            ))
        }
        Some(n) => n,
        None => available_cores(),
    };
    tch::set_num_threads(n as i32);
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn workers_split_the_cores_and_never_get_zero() {
        assert_eq!(per_worker(16, 1), 16);
        assert_eq!(per_worker(16, 4), 4);
        assert_eq!(per_worker(2, 2), 1);
        assert_eq!(per_worker(2, 3), 1);
        assert_eq!(per_worker(0, 0), 1);
        assert!(available_cores() >= 1);
        assert!(apply(Some(0)).is_err());
        assert_eq!(apply(Some(1)).unwrap(), 1);
        assert_eq!(tch::get_num_threads(), 1);
    }
}
