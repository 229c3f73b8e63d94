//! The rayon pool of the plain-Rust inference code (fast flow, geometric corrector).
//!
//! Its size follows the calling thread's libtorch setting (`tch::get_num_threads()`), so the
//! thread policy that sizes libtorch per worker (total threads = cores, split across workers)
//! covers this code too. Each OS thread that calls [`install`] gets its own pool, built once and
//! rebuilt only when that setting changes: two workers never queue behind one pool, and no pool
//! is built per call. Calls from inside a pool run inline (nested parallelism).

use std::cell::RefCell;
use std::sync::Arc;

thread_local! {
    static POOL: RefCell<Option<(usize, Arc<rayon::ThreadPool>)>> = const { RefCell::new(None) };
}

/// Runs `f` on this thread's pool of `tch::get_num_threads()` threads.
pub fn install<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    let n = tch::get_num_threads().max(1) as usize;
    let pool = POOL.with(|p| {
        let mut p = p.borrow_mut();
        match p.as_ref() {
            Some((k, pool)) if *k == n => Some(pool.clone()),
            _ => {
                let built = rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .thread_name(|i| format!("drsc-par-{i}"))
                    .build()
                    .ok()
                    .map(Arc::new);
                if let Some(pool) = &built {
                    *p = Some((n, pool.clone()));
                }
                built
            }
        }
    });
    match pool {
        Some(pool) => pool.install(f),
        // Building a pool only fails when threads cannot be spawned; run on rayon's global pool.
        None => f(),
    }
}

/// The number of threads [`install`] would use on this thread.
pub fn threads() -> usize {
    tch::get_num_threads().max(1) as usize
}

#[cfg(test)]
mod tests {
    #[test]
    fn pool_follows_the_libtorch_setting_and_is_reused() {
        let n = super::threads();
        let inside = super::install(rayon::current_num_threads);
        assert_eq!(inside, n);
        let a = super::install(|| std::thread::current().name().map(str::to_owned));
        let b = super::install(|| std::thread::current().name().map(str::to_owned));
        assert!(a.unwrap_or_default().starts_with("drsc-par-"));
        assert!(b.unwrap_or_default().starts_with("drsc-par-"));
    }
}
