//! The update's worker threads: a persistent pool of `ppo.update_shards` threads that
//! computes chunks' advantages and minibatch shards.
//!
//! Fresh threads per minibatch paid for new allocator heaps every time, so the pool is
//! started on first use and kept. Work is split by a function of the config and the data
//! only, and results come back in item order, so an update never depends on how many
//! threads ran it.

use std::sync::OnceLock;

use crate::error::{LearnerError, Result};

/// Fewest robot rows (env steps × robots) worth a minibatch shard of their own: below it a
/// shard costs more in hand-off than it saves.
pub const MIN_SHARD_ROWS: usize = 256;

/// A lazily started thread pool of a fixed size.
#[derive(Debug)]
pub struct Pool {
    threads: usize,
    pool: OnceLock<rayon::ThreadPool>,
}

impl Pool {
    /// A pool of `threads` threads (started on first use; 1 runs everything in place).
    pub fn new(threads: usize) -> Self {
        Self {
            threads: threads.max(1),
            pool: OnceLock::new(),
        }
    }

    fn get(&self) -> Result<&rayon::ThreadPool> {
        if let Some(p) = self.pool.get() {
            return Ok(p);
        }
        let p = rayon::ThreadPoolBuilder::new()
            .num_threads(self.threads)
            .thread_name(|i| format!("update-{i}"))
            .build()
            .map_err(|e| LearnerError::Threads {
                reason: e.to_string(),
            })?;
        Ok(self.pool.get_or_init(|| p))
    }

    /// `f` over `items`, on the pool when it has more than one thread, results in item order.
    pub fn map<T: Sync, R: Send>(
        &self,
        items: &[T],
        f: impl Fn(&T) -> Result<R> + Sync,
    ) -> Result<Vec<R>> {
        use rayon::prelude::*;
        if self.threads <= 1 || items.len() <= 1 {
            return items.iter().map(&f).collect();
        }
        self.get()?.install(|| items.par_iter().map(&f).collect())
    }

    /// The shards of a minibatch of `rows` env steps with `agents` robots each: at most one
    /// per thread and one per [`MIN_SHARD_ROWS`] robot rows, as contiguous runs of rows.
    pub fn shards<'a>(&self, mb: &'a [u32], agents: usize) -> Vec<&'a [u32]> {
        let m = mb.len();
        let shards = self.threads.clamp(1, (m * agents / MIN_SHARD_ROWS).max(1));
        mb.chunks(m.div_ceil(shards).max(1)).collect()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn shards_depend_on_rows_and_threads_only_and_keep_row_order() {
        let rows: Vec<u32> = (0..100).collect();
        // 100 steps × 4 robots = 400 robot rows: one shard of 256 fits, not two.
        assert_eq!(Pool::new(2).shards(&rows, 4).len(), 1);
        // × 8 robots = 800: two shards of 50 steps, in order.
        let two = Pool::new(2).shards(&rows, 8);
        assert_eq!(two.len(), 2);
        assert_eq!((two[0][0], two[1][0], two[1].len()), (0, 50, 50));
        assert_eq!(Pool::new(1).shards(&rows, 8).len(), 1);
        assert!(Pool::new(4).shards(&[], 8).is_empty());
    }

    #[test]
    fn map_keeps_item_order_on_any_pool() {
        let items: Vec<u64> = (0..37).collect();
        let one = Pool::new(1).map(&items, |x| Ok(x * x)).unwrap();
        let two = Pool::new(2).map(&items, |x| Ok(x * x)).unwrap();
        assert_eq!(one, two);
        assert_eq!(two[36], 36 * 36);
    }
}
