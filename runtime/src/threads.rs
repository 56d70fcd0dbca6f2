//! The scoped-thread executor behind `core`'s parallelism seam ([`matchgs_core::Parallel`]).
//!
//! Each parallel region spawns `threads - 1` scoped threads and joins them before returning; the
//! calling thread works too. Tasks are claimed from an atomic counter, so a thread that finishes
//! early takes the next task. Which thread runs a task never changes its result (`core` fixes the
//! arithmetic order per output), so matches are bit-identical for any thread count.

use std::sync::atomic::{AtomicUsize, Ordering};

use matchgs_core::Parallel;

/// Runs tasks on up to `threads` threads (the caller's included).
#[derive(Clone, Copy, Debug)]
pub struct ScopedThreads {
    threads: usize,
}

impl ScopedThreads {
    /// An executor for `threads` threads (0 and 1 both mean: the calling thread only).
    pub fn new(threads: usize) -> ScopedThreads {
        ScopedThreads { threads: threads.max(1) }
    }

    /// The number of threads the machine offers (1 when unknown).
    pub fn available() -> usize {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }

    pub fn threads(&self) -> usize {
        self.threads
    }
}

// SAFETY: every index of 0..n is claimed exactly once from the counter (fetch_add hands out each
// value once) and run by the thread that claimed it; `thread::scope` joins every spawned thread
// before `run` returns.
unsafe impl Parallel for ScopedThreads {
    fn tasks(&self) -> usize {
        self.threads
    }

    fn run(&self, n: usize, task: &(dyn Fn(usize) + Sync)) {
        let helpers = self.threads.min(n).saturating_sub(1);
        let next = AtomicUsize::new(0);
        let work = || loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= n {
                break;
            }
            task(i);
        };
        if helpers == 0 {
            work();
            return;
        }
        std::thread::scope(|s| {
            for _ in 0..helpers {
                s.spawn(work);
            }
            work();
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[test]
    fn runs_every_task_once() {
        for threads in [1, 2, 3, 8] {
            for n in [0, 1, 2, 7, 64] {
                let seen = Mutex::new(vec![0u32; n]);
                ScopedThreads::new(threads).run(n, &|i| seen.lock().unwrap()[i] += 1);
                assert!(seen.into_inner().unwrap().iter().all(|&c| c == 1), "threads {threads}, n {n}");
            }
        }
    }
}
