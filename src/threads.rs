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

/// Environment variable that stops [`bound_openmp_spinning`] from re-executing (set by it, so
/// the new image does not loop; users may set it to opt out).
pub const SPIN_ENV_SET: &str = "DRSC_OMP_ENV_SET";

/// OpenMP (libgomp, inside libtorch) lets idle pool threads spin for a long time before they
/// sleep; when other processes need the cores, those spinning threads take them from the thread
/// doing the work, and on a busy 2-core machine a 640×640 geometric correction took 45 s with
/// two threads instead of 6 s with one. A short spin (`GOMP_SPINCOUNT=10000`) keeps almost all
/// of the idle-machine speed and takes the slowdown away (9 s). libgomp reads its environment
/// when the binary is loaded, so the binary re-executes itself once with it set, unless the
/// user already chose (`OMP_WAIT_POLICY`, `GOMP_SPINCOUNT`, or [`SPIN_ENV_SET`] to opt out).
/// Returns only when no re-execution happened (or it failed).
#[cfg(unix)]
pub fn bound_openmp_spinning() {
    use std::os::unix::process::CommandExt;
    let chosen = ["OMP_WAIT_POLICY", "GOMP_SPINCOUNT", SPIN_ENV_SET]
        .iter()
        .any(|v| std::env::var_os(v).is_some());
    if chosen {
        return;
    }
    let Ok(exe) = std::env::current_exe() else {
        return;
    };
    let err = std::process::Command::new(exe)
        .args(std::env::args_os().skip(1))
        .env("GOMP_SPINCOUNT", "10000")
        .env(SPIN_ENV_SET, "1")
        .exec();
    // `exec` returns only on failure: carry on with libgomp's defaults.
    eprintln!("drsc: note: could not re-execute with a bounded OpenMP spin ({err}); continuing");
}

/// No OpenMP environment to set on this platform.
#[cfg(not(unix))]
pub fn bound_openmp_spinning() {}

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
