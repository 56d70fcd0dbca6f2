//! Borrowed views of feature maps.
//!
//! Maps are stored channel-major (`[C][H][W]`, like PyTorch's NCHW without the batch). A [`Slab`]
//! is a window of consecutive rows `[row0, row0 + rows)` of a map of full height `h`: its data is
//! `[C][rows][W]`. A whole map is the slab with `row0 = 0, rows = h`. Rows outside `[0, h)` are the
//! zero padding of the convolutions; rows inside the map but outside the slab are simply not
//! available, and kernels report asking for them as an error.
//!
//! Token matrices (the coarse transformer's `[L, C]`, one row per coarse cell in row-major grid
//! order) are plain `&[f32]` with their dimensions passed alongside.

use crate::error::{internal, Error};

/// Read-only rows of a channel-major map.
#[derive(Clone, Copy, Debug)]
pub struct Slab<'a> {
    pub data: &'a [f32],
    /// Channels.
    pub c: usize,
    /// Full map height (for zero padding).
    pub h: usize,
    /// Map width.
    pub w: usize,
    /// First row held.
    pub row0: usize,
    /// Rows held.
    pub rows: usize,
}

/// Writable rows of a channel-major map.
#[derive(Debug)]
pub struct SlabMut<'a> {
    pub data: &'a mut [f32],
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub row0: usize,
    pub rows: usize,
}

fn check_len(len: usize, c: usize, rows: usize, w: usize) -> Result<usize, Error> {
    let need = c.checked_mul(rows).and_then(|v| v.checked_mul(w)).ok_or(Error::SizeOverflow)?;
    if len < need {
        return Err(internal("slab data shorter than its dimensions"));
    }
    Ok(need)
}

impl<'a> Slab<'a> {
    /// A whole `c x h x w` map.
    pub fn full(data: &'a [f32], c: usize, h: usize, w: usize) -> Result<Slab<'a>, Error> {
        Slab::rows(data, c, h, w, 0, h)
    }

    /// Rows `[row0, row0 + rows)` of a `c x h x w` map, stored `[c][rows][w]`.
    pub fn rows(data: &'a [f32], c: usize, h: usize, w: usize, row0: usize, rows: usize) -> Result<Slab<'a>, Error> {
        let need = check_len(data.len(), c, rows, w)?;
        Ok(Slab { data: data.get(..need).unwrap_or(&[]), c, h, w, row0, rows })
    }

    /// Row `y` (absolute) of channel `ch`, or `None` when not held.
    #[inline]
    pub fn row(&self, ch: usize, y: usize) -> Option<&'a [f32]> {
        if ch >= self.c || y < self.row0 || y >= self.row0 + self.rows {
            return None;
        }
        let start = (ch * self.rows + (y - self.row0)) * self.w;
        self.data.get(start..start + self.w)
    }

    /// Whether absolute rows `[lo, hi)` clipped to the map are all held.
    pub fn holds(&self, lo: isize, hi: isize) -> bool {
        let lo = lo.max(0) as usize;
        let hi = (hi.max(0) as usize).min(self.h);
        lo >= hi || (lo >= self.row0 && hi <= self.row0 + self.rows)
    }
}

impl<'a> SlabMut<'a> {
    pub fn full(data: &'a mut [f32], c: usize, h: usize, w: usize) -> Result<SlabMut<'a>, Error> {
        SlabMut::rows(data, c, h, w, 0, h)
    }

    pub fn rows(
        data: &'a mut [f32],
        c: usize,
        h: usize,
        w: usize,
        row0: usize,
        rows: usize,
    ) -> Result<SlabMut<'a>, Error> {
        let need = check_len(data.len(), c, rows, w)?;
        let (data, _) = data.split_at_mut(need);
        Ok(SlabMut { data, c, h, w, row0, rows })
    }

    /// Mutable row `y` (absolute) of channel `ch`.
    #[inline]
    pub fn row_mut(&mut self, ch: usize, y: usize) -> Option<&mut [f32]> {
        if ch >= self.c || y < self.row0 || y >= self.row0 + self.rows {
            return None;
        }
        let start = (ch * self.rows + (y - self.row0)) * self.w;
        self.data.get_mut(start..start + self.w)
    }

    pub fn as_slab(&self) -> Slab<'_> {
        Slab { data: self.data, c: self.c, h: self.h, w: self.w, row0: self.row0, rows: self.rows }
    }
}
