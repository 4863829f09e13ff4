//! Work on the CPU's cores without candle's thread pool: each piece on a thread of its own, inside a one-thread
//! rayon pool of its own, so its rayon work (the sparse convolutions' splits) stays on that core and splits as it
//! does at one thread — the bytes of each piece do not depend on `RAYON_NUM_THREADS`. Used by the data-parallel
//! trainer's shards (`train::train_data_parallel`) and by videos tracked side by side (`track::track_videos`);
//! it imports only the error type, so both can.

use crate::error::{Error, Result};

/// `count` one-thread rayon pools, their threads named `{name}-{j}`.
pub fn one_thread_pools(count: usize, name: &'static str) -> Result<Vec<rayon::ThreadPool>> {
    (0..count)
        .map(|j| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .thread_name(move |_| format!("{name}-{j}"))
                .build()
                .map_err(|e| Error::invalid(format!("{name} thread {j}: {e}")))
        })
        .collect()
}

/// Runs `work(j)` inside `pools[j]` for every pool at once — the first from the calling thread, the others from
/// scoped threads — and returns the outcomes in pool order after all have ended: the first error in pool order, a
/// panicking piece as an error naming `what`.
pub fn run_in_pools<T: Send>(
    pools: &[rayon::ThreadPool],
    what: &str,
    work: impl Fn(usize) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let work = &work;
    std::thread::scope(|scope| {
        let others: Vec<_> = pools
            .iter()
            .enumerate()
            .skip(1)
            .map(|(j, pool)| scope.spawn(move || pool.install(|| work(j))))
            .collect();
        let mut outcomes = Vec::with_capacity(pools.len());
        if let Some(first) = pools.first() {
            outcomes.push(first.install(|| work(0)));
        }
        for h in others {
            outcomes.push(
                h.join()
                    .unwrap_or_else(|_| Err(Error::invalid(format!("a {what} thread panicked")))),
            );
        }
        outcomes.into_iter().collect()
    })
}
