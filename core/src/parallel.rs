//! The parallelism seam (docs/architecture.md §3): `core` cuts work into independent tasks, an executor
//! that the caller provides runs them.
//!
//! `core` has no threads of its own. [`Sequential`] runs every task in order on the calling
//! thread; the `matchgs` runtime crate (`std`) runs them on scoped threads, and firmware can run
//! them on its RTOS. Every task computes whole outputs (rows of a map, tiles of tokens) in the same
//! arithmetic order whichever task or thread runs it, so results are bit-identical for any
//! executor and any task count.
//!
//! The only `unsafe` outside the SIMD kernels lives here: `Disjoint` hands every task its own
//! part of a shared output, which is sound because an executor must run each task exactly once
//! (the contract of the `unsafe` trait [`Parallel`]) and the parts of different tasks never
//! overlap (checked where they are made).
#![allow(unsafe_code)]
// The task closures' signatures are the contract of each helper: spelled out where they are used
// rather than hidden behind one alias per shape.
#![allow(clippy::type_complexity)]

use core::cell::UnsafeCell;
use core::marker::PhantomData;

use crate::error::{internal, Error};

/// Most tasks one parallel region is cut into (more threads than this are not used).
pub const MAX_TASKS: usize = 64;

/// Runs the tasks of one parallel region.
///
/// # Safety
///
/// Implementations must call `task(i)` exactly once for every `i` in `0..n` (in any order, on any
/// threads, possibly concurrently) and return only after every call has returned. `core` hands
/// task `i` exclusive access to memory on the strength of this promise.
pub unsafe trait Parallel: Sync {
    /// How many tasks a region should be cut into (usually the number of threads; at least 1).
    fn tasks(&self) -> usize;

    /// Runs `task(0) .. task(n - 1)`.
    fn run(&self, n: usize, task: &(dyn Fn(usize) + Sync));
}

/// Runs every task in order on the calling thread.
#[derive(Clone, Copy, Debug, Default)]
pub struct Sequential;

// SAFETY: each index of 0..n is visited once, in order, before `run` returns.
unsafe impl Parallel for Sequential {
    fn tasks(&self) -> usize {
        1
    }

    fn run(&self, n: usize, task: &(dyn Fn(usize) + Sync)) {
        for i in 0..n {
            task(i);
        }
    }
}

/// The task count to use for `items` independent items (at least 1, at most [`MAX_TASKS`]).
pub fn task_count(par: &dyn Parallel, items: usize) -> usize {
    par.tasks().clamp(1, MAX_TASKS).min(items.max(1))
}

/// Item range `[lo, hi)` of task `i` of `n` over `items` items: contiguous, in order, sizes
/// differing by at most one.
pub fn split(items: usize, n: usize, i: usize) -> (usize, usize) {
    let n = n.max(1);
    let (q, r) = (items / n, items % n);
    let lo = i * q + i.min(r);
    (lo, lo + q + usize::from(i < r))
}

/// A mutable slice that tasks share, each taking parts no other task takes.
pub(crate) struct Disjoint<'a, T> {
    ptr: *mut T,
    len: usize,
    _borrow: PhantomData<&'a mut [T]>,
}

// SAFETY: a `Disjoint` only hands out `&mut` to non-overlapping parts (see `part`), so sharing it
// between threads is sharing disjoint `&mut [T]`, which is sound for `T: Send`.
unsafe impl<T: Send> Sync for Disjoint<'_, T> {}
// SAFETY: as above.
unsafe impl<T: Send> Send for Disjoint<'_, T> {}

impl<'a, T> Disjoint<'a, T> {
    pub(crate) fn new(data: &'a mut [T]) -> Disjoint<'a, T> {
        Disjoint { ptr: data.as_mut_ptr(), len: data.len(), _borrow: PhantomData }
    }

    /// Elements `[lo, hi)`, or `None` when out of bounds.
    ///
    /// # Safety
    ///
    /// No two parts alive at the same time may overlap.
    // `&self` on purpose: tasks share the `Disjoint`; exclusivity is the caller's contract above.
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn part(&self, lo: usize, hi: usize) -> Option<&mut [T]> {
        if lo > hi || hi > self.len {
            return None;
        }
        // SAFETY: in bounds (checked above) of a slice borrowed mutably for 'a; the caller
        // guarantees that no other live part overlaps `[lo, hi)`.
        Some(unsafe { core::slice::from_raw_parts_mut(self.ptr.add(lo), hi - lo) })
    }
}

/// Runs `f(i, slot_i)` for `i` in `0..n` on `par`, where `slot_i` is the `i`-th of `n`
/// consecutive chunks of `slot_len` elements of `slots` (task-private scratch). Returns the error
/// of the lowest-numbered failing task, if any.
pub(crate) fn run_tasks<T: Send>(
    par: &dyn Parallel,
    n: usize,
    slots: &mut [T],
    slot_len: usize,
    f: &(dyn Fn(usize, &mut [T]) -> Result<(), Error> + Sync),
) -> Result<(), Error> {
    if n == 0 {
        return Ok(());
    }
    if n > MAX_TASKS {
        return Err(internal("more tasks than MAX_TASKS"));
    }
    let need = n.checked_mul(slot_len).ok_or(Error::SizeOverflow)?;
    let slots = slots.get_mut(..need).ok_or(internal("task scratch shorter than tasks x slot"))?;
    let errors: [ErrorSlot; MAX_TASKS] = [const { ErrorSlot(UnsafeCell::new(None)) }; MAX_TASKS];
    let shared = Disjoint::new(slots);
    par.run(n, &|i| {
        if i >= n {
            return;
        }
        // SAFETY: task i takes chunk i only, and the executor runs each i once (`Parallel`), so
        // the chunks alive at one time are distinct and disjoint.
        let result = match unsafe { shared.part(i * slot_len, (i + 1) * slot_len) } {
            Some(slot) => f(i, slot),
            None => Err(internal("task slot")),
        };
        if let (Err(e), Some(cell)) = (result, errors.get(i)) {
            // SAFETY: only task i writes slot i, and nothing reads the slots before `run` returns.
            unsafe { *cell.0.get() = Some(e) };
        }
    });
    for cell in errors.iter().take(n) {
        // SAFETY: every task has returned (`Parallel` contract), so no one writes any more.
        if let Some(e) = unsafe { *cell.0.get() } {
            return Err(e);
        }
    }
    Ok(())
}

struct ErrorSlot(UnsafeCell<Option<Error>>);
// SAFETY: slot i is written by task i alone and read only after every task has finished.
unsafe impl Sync for ErrorSlot {}

/// Rows of a channel-major map (`[c][rows][w]` holding rows `[row0, row0 + rows)`) shared by
/// tasks that each write their own band of rows.
pub(crate) struct SharedRows<'a> {
    data: Disjoint<'a, f32>,
    pub c: usize,
    pub w: usize,
    pub row0: usize,
    pub rows: usize,
}

impl<'a> SharedRows<'a> {
    pub(crate) fn new(out: &'a mut crate::tensor::SlabMut<'_>) -> SharedRows<'a> {
        let (c, w, row0, rows) = (out.c, out.w, out.row0, out.rows);
        SharedRows { data: Disjoint::new(&mut *out.data), c, w, row0, rows }
    }
}

/// One task's band `[y0, y1)` of a [`SharedRows`].
pub(crate) struct Band<'s, 'a> {
    rows: &'s SharedRows<'a>,
    y0: usize,
    y1: usize,
}

impl<'s, 'a> Band<'s, 'a> {
    /// The band `[y0, y1)` (absolute rows).
    ///
    /// # Safety
    ///
    /// No two bands of the same `SharedRows` alive at the same time may share a row.
    pub(crate) unsafe fn new(rows: &'s SharedRows<'a>, y0: usize, y1: usize) -> Band<'s, 'a> {
        Band { rows, y0, y1 }
    }

    /// The band's rows `[y0, y1)`.
    pub(crate) fn range(&self) -> (usize, usize) {
        (self.y0, self.y1)
    }

    /// Row `y` of channel `ch`, when `y` is in the band and the map.
    pub(crate) fn row_mut(&mut self, ch: usize, y: usize) -> Option<&mut [f32]> {
        let r = self.rows;
        if ch >= r.c || y < self.y0 || y >= self.y1 || y < r.row0 || y >= r.row0 + r.rows {
            return None;
        }
        let start = (ch * r.rows + (y - r.row0)) * r.w;
        // SAFETY: row (ch, y) belongs to this band alone (bands never share a row, `new`), and the
        // `&mut self` borrow keeps at most one row of this band alive at a time.
        unsafe { r.data.part(start, start + r.w) }
    }

    /// Rows `y` and `y + 1` of channel `ch` at once, each when in the band and the map.
    pub(crate) fn row_pair_mut(&mut self, ch: usize, y: usize) -> [Option<&mut [f32]>; 2] {
        let r = self.rows;
        let at = |y: usize| {
            (ch < r.c && y >= self.y0 && y < self.y1 && y >= r.row0 && y < r.row0 + r.rows)
                .then(|| (ch * r.rows + (y - r.row0)) * r.w)
        };
        // SAFETY: as in `row_mut`; the two rows are distinct, so the slices do not overlap, and
        // the `&mut self` borrow keeps them the only rows of this band alive.
        [at(y), at(y + 1)].map(|s| s.and_then(|s| unsafe { r.data.part(s, s + r.w) }))
    }

    /// Rows `y .. y + N` of channel `ch` at once, each when in the band and the map.
    pub(crate) fn row_group_mut<const N: usize>(&mut self, ch: usize, y: usize) -> [Option<&mut [f32]>; N] {
        let r = self.rows;
        let (y0, y1) = (self.y0, self.y1);
        core::array::from_fn(|k| {
            let y = y + k;
            let start = (ch < r.c && y >= y0 && y < y1 && y >= r.row0 && y < r.row0 + r.rows)
                .then(|| (ch * r.rows + (y - r.row0)) * r.w);
            // SAFETY: as in `row_mut`; the N rows are distinct, so the slices do not overlap, and
            // the `&mut self` borrow keeps them the only rows of this band alive.
            start.and_then(|s| unsafe { r.data.part(s, s + r.w) })
        })
    }

    /// The part `[y0, y1)` of this band (clipped to it), borrowing the band meanwhile.
    pub(crate) fn sub(&mut self, y0: usize, y1: usize) -> Band<'_, 'a> {
        let y0 = y0.clamp(self.y0, self.y1);
        let y1 = y1.clamp(y0, self.y1);
        // SAFETY: the rows are this band's, and the `&mut self` borrow keeps the band (and any
        // other part of it) unused while the part lives.
        unsafe { Band::new(self.rows, y0, y1) }
    }
}

/// Runs `f(i, slot_i, band_i)` for `n` tasks, task `i` owning rows `split(b - a, n, i)` (offset by
/// `a`) of `out` and scratch chunk `i` of `slots` (see [`run_tasks`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_row_bands(
    par: &dyn Parallel,
    n: usize,
    out: &SharedRows,
    a: usize,
    b: usize,
    slots: &mut [f32],
    slot_len: usize,
    f: &(dyn Fn(&mut [f32], &mut Band) -> Result<(), Error> + Sync),
) -> Result<(), Error> {
    let rows = b.saturating_sub(a);
    run_tasks(par, n, slots, slot_len, &|i, slot| {
        let (lo, hi) = split(rows, n, i);
        // SAFETY: `split` gives the n tasks disjoint ranges, and each task index runs once.
        let mut band = unsafe { Band::new(out, a + lo, a + hi) };
        f(slot, &mut band)
    })
}

/// [`run_row_bands`] with every boundary between two tasks' bands on a multiple of `align`
/// (absolute rows): task `i` owns the rows `[a, b)` of the groups of `align` rows
/// `split(groups, n, i)` (the Winograd drivers compute whole tiles, so a boundary inside a tile
/// would compute it twice).
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_row_bands_aligned(
    par: &dyn Parallel,
    n: usize,
    out: &SharedRows,
    a: usize,
    b: usize,
    align: usize,
    slots: &mut [f32],
    slot_len: usize,
    f: &(dyn Fn(&mut [f32], &mut Band) -> Result<(), Error> + Sync),
) -> Result<(), Error> {
    let align = align.max(1);
    let g0 = a / align;
    let groups = b.div_ceil(align).saturating_sub(g0);
    run_tasks(par, n, slots, slot_len, &|i, slot| {
        let (lo, hi) = split(groups, n, i);
        let y0 = ((g0 + lo) * align).clamp(a, b.max(a));
        let y1 = ((g0 + hi) * align).clamp(y0, b.max(a));
        // SAFETY: `split` gives the n tasks disjoint group ranges, hence disjoint row ranges, and
        // each task index runs once.
        let mut band = unsafe { Band::new(out, y0, y1) };
        f(slot, &mut band)
    })
}

/// Runs `f(first, chunk_i, slot_i)` for `n` tasks, task `i` owning items `split(items, n, i)`
/// (`first` is the first of them) of `data`, item `j` being elements `[j * item_len, (j + 1) *
/// item_len)`, and scratch chunk `i` of `slots` (see [`run_tasks`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_chunks(
    par: &dyn Parallel,
    n: usize,
    data: &mut [f32],
    items: usize,
    item_len: usize,
    slots: &mut [f32],
    slot_len: usize,
    f: &(dyn Fn(usize, &mut [f32], &mut [f32]) -> Result<(), Error> + Sync),
) -> Result<(), Error> {
    run_chunks2(par, n, data, item_len, &mut [] as &mut [u32], 0, items, slots, slot_len, &|first, chunk, _, slot| {
        f(first, chunk, slot)
    })
}

/// [`run_chunks`] over two arrays cut at the same items: task `i` gets items `split(items, n, i)`
/// of `a` (`a_len` elements per item) and of `b` (`b_len` per item).
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_chunks2<A: Send, B: Send>(
    par: &dyn Parallel,
    n: usize,
    a: &mut [A],
    a_len: usize,
    b: &mut [B],
    b_len: usize,
    items: usize,
    slots: &mut [f32],
    slot_len: usize,
    f: &(dyn Fn(usize, &mut [A], &mut [B], &mut [f32]) -> Result<(), Error> + Sync),
) -> Result<(), Error> {
    let need_a = items.checked_mul(a_len).ok_or(Error::SizeOverflow)?;
    let need_b = items.checked_mul(b_len).ok_or(Error::SizeOverflow)?;
    let a = a.get_mut(..need_a).ok_or(internal("task data shorter than items x item_len"))?;
    let b = b.get_mut(..need_b).ok_or(internal("task data shorter than items x item_len"))?;
    let (sa, sb) = (Disjoint::new(a), Disjoint::new(b));
    run_tasks(par, n, slots, slot_len, &|i, slot| {
        let (lo, hi) = split(items, n, i);
        // SAFETY: `split` gives the n tasks disjoint item ranges, and each task index runs once.
        let ca = unsafe { sa.part(lo * a_len, hi * a_len) }.ok_or(internal("task chunk"))?;
        // SAFETY: as above.
        let cb = unsafe { sb.part(lo * b_len, hi * b_len) }.ok_or(internal("task chunk"))?;
        f(lo, ca, cb, slot)
    })
}

/// [`run_chunks2`] over three arrays with ragged ends: task `i` gets items `split(items, n, i)` of
/// `a`, `b` and `c` (`a_len`, `b_len`, `c_len` elements per item), each part clipped to the end of
/// its array, so an array may stop inside its last item.
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_chunks3(
    par: &dyn Parallel,
    n: usize,
    items: usize,
    (a, a_len): (&mut [f32], usize),
    (b, b_len): (&mut [u32], usize),
    (c, c_len): (&mut [f32], usize),
    slots: &mut [f32],
    slot_len: usize,
    f: &(dyn Fn(usize, &mut [f32], &mut [u32], &mut [f32], &mut [f32]) -> Result<(), Error> + Sync),
) -> Result<(), Error> {
    for len in [a_len, b_len, c_len] {
        items.checked_mul(len).ok_or(Error::SizeOverflow)?;
    }
    let (sa, sb, sc) = (Disjoint::new(a), Disjoint::new(b), Disjoint::new(c));
    run_tasks(par, n, slots, slot_len, &|i, slot| {
        let (lo, hi) = split(items, n, i);
        let clip = |len: usize, total: usize| ((lo * len).min(total), (hi * len).min(total));
        let ((a0, a1), (b0, b1), (c0, c1)) = (clip(a_len, sa.len), clip(b_len, sb.len), clip(c_len, sc.len));
        // SAFETY: `split` gives the n tasks disjoint item ranges (clipping to a common end keeps
        // them disjoint), and each task index runs once.
        let ca = unsafe { sa.part(a0, a1) }.ok_or(internal("task chunk"))?;
        // SAFETY: as above.
        let cb = unsafe { sb.part(b0, b1) }.ok_or(internal("task chunk"))?;
        // SAFETY: as above.
        let cc = unsafe { sc.part(c0, c1) }.ok_or(internal("task chunk"))?;
        f(lo, ca, cb, cc, slot)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_covers_in_order() {
        for items in 0..40 {
            for n in 1..9 {
                let mut next = 0;
                for i in 0..n {
                    let (lo, hi) = split(items, n, i);
                    assert_eq!(lo, next);
                    assert!(hi - lo <= items / n + 1);
                    next = hi;
                }
                assert_eq!(next, items);
            }
        }
    }
}
