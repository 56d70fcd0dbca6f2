//! Executors and the seeded generator shared by the test crates (each file uses what it needs).
#![allow(dead_code)]

use std::sync::atomic::{AtomicUsize, Ordering};

use matchgs_core::Parallel;

/// Real threads claiming tasks from a counter (the runtime's executor, in test form).
pub struct Threads(pub usize);
// SAFETY: every index is claimed once from the counter; the scope joins all threads.
unsafe impl Parallel for Threads {
    fn tasks(&self) -> usize {
        self.0
    }
    fn run(&self, n: usize, task: &(dyn Fn(usize) + Sync)) {
        let next = AtomicUsize::new(0);
        let work = || loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= n {
                break;
            }
            task(i);
        };
        std::thread::scope(|s| {
            for _ in 1..self.0 {
                s.spawn(work);
            }
            work();
        });
    }
}

/// `tasks` tasks run last to first on the calling thread (a different order than any pool).
pub struct Reversed(pub usize);
// SAFETY: each index of 0..n once, before returning.
unsafe impl Parallel for Reversed {
    fn tasks(&self) -> usize {
        self.0
    }
    fn run(&self, n: usize, task: &(dyn Fn(usize) + Sync)) {
        (0..n).rev().for_each(task);
    }
}

/// A seeded linear congruential generator of values in [-1, 1).
pub struct Rng(pub u64);
impl Rng {
    pub fn f(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    pub fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.f()).collect()
    }
}
