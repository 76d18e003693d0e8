//! The binding's own worker pool, one per process. Library work that runs outside a model's
//! pool (parsing a weight file's tensors) runs here instead of on rayon's global pool: a child
//! forked after the global pool started has its pool's state but none of its threads, and would
//! wait for them forever.

use std::sync::{Arc, Mutex};

use raptr::MAX_THREADS;

/// The pool of this process, with the id of the process that made it.
static POOL: Mutex<Option<(u32, Arc<rayon::ThreadPool>)>> = Mutex::new(None);

/// One worker a CPU (at most the library's [`MAX_THREADS`]): this pool's size, and an
/// estimator's when the caller names none.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get().min(MAX_THREADS))
}

/// Runs `work` on this process's pool (made on first use, and again in a forked child).
pub fn on_process_pool<T: Send>(
    work: impl FnOnce() -> raptr::Result<T> + Send,
) -> raptr::Result<T> {
    let pid = std::process::id();
    let pool = {
        let mut slot = POOL.lock().unwrap_or_else(|p| p.into_inner());
        match &*slot {
            Some((owner, pool)) if *owner == pid => Arc::clone(pool),
            _ => {
                let threads = default_threads();
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .map_err(|e| {
                        raptr::Error::Options(format!("a pool of {threads} threads: {e}"))
                    })?;
                let pool = Arc::new(pool);
                *slot = Some((pid, Arc::clone(&pool)));
                pool
            }
        }
    };
    pool.install(work)
}
