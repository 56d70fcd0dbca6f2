//! The 3x3 layer description and the row bookkeeping every 3x3 driver (f32 direct, Winograd,
//! int8) shares: the call checks, the staged-row geometry and the ring of staged rows.

use crate::error::{internal, Error};
use crate::kernels::simd::LANES_MAX;
use crate::tensor::{Slab, SlabMut};

/// Weights of one 3x3 convolution, PyTorch layout `[cout][cin][3][3]`.
#[derive(Clone, Copy, Debug)]
pub struct Conv3x3<'w> {
    pub weight: &'w [f32],
    pub bias: Option<&'w [f32]>,
    pub cin: usize,
    pub cout: usize,
    pub stride: usize,
}

impl Conv3x3<'_> {
    /// Output size along one axis of input size `n`.
    pub fn out_size(&self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (n - 1) / self.stride + 1
        }
    }

    /// Input rows `[lo, hi)` (clipped to the map of height `h`) that output rows `[a, b)` read.
    pub fn input_rows(&self, a: usize, b: usize, h: usize) -> (usize, usize) {
        if a >= b {
            return (0, 0);
        }
        let lo = (a * self.stride).saturating_sub(1);
        let hi = ((b - 1) * self.stride + 2).min(h);
        (lo, hi)
    }
}

/// Staged row length and the three tap offsets for input width `w` (in elements: f32 here,
/// 4-byte channel quads in the int8 kernel).
pub(crate) fn stage_geometry(w: usize, stride: usize) -> (usize, [usize; 3]) {
    let round = |n: usize| n.div_ceil(LANES_MAX) * LANES_MAX;
    if stride == 2 {
        // [even columns | odd columns shifted by one (column -1 first)].
        let ne = round(w.div_ceil(2));
        (2 * ne + LANES_MAX, [ne, 0, ne + 1])
    } else {
        // [0, row, 0...]: tap kx of column x is element x + kx.
        (round(w) + LANES_MAX, [0, 1, 2])
    }
}

/// The ring of three staged input rows of the SIMD drivers (f32 and int8).
pub(crate) struct StageRing {
    held: [usize; 3],
}

impl StageRing {
    pub(crate) fn new() -> StageRing {
        StageRing { held: [usize::MAX; 3] }
    }

    /// For output row `y` of a stride-`s` convolution over `ih` input rows: stages every input
    /// row it reads that the ring does not hold yet (`stage(slot, iy)`, slot = iy mod 3), and
    /// returns the slot offsets (`slot * slot_len`) per kernel row and the used kernel rows
    /// `[ky0, ky1)` (those inside the map).
    pub(crate) fn rows(
        &mut self,
        y: usize,
        s: usize,
        ih: usize,
        slot_len: usize,
        stage: &mut dyn FnMut(usize, usize) -> Result<(), Error>,
    ) -> Result<([usize; 3], usize, usize), Error> {
        let mut rows = [0usize; 3];
        let (mut ky0, mut ky1) = (3, 0);
        for (ky, r) in rows.iter_mut().enumerate() {
            let iy = (y * s + ky) as isize - 1;
            if iy < 0 || iy as usize >= ih {
                continue;
            }
            let iy = iy as usize;
            ky0 = ky0.min(ky);
            ky1 = ky + 1;
            let slot = iy % 3;
            *r = slot * slot_len;
            if self.held[slot] != iy {
                stage(slot, iy)?;
                self.held[slot] = iy;
            }
        }
        if ky0 >= ky1 {
            (ky0, ky1) = (0, 0);
        }
        Ok((rows, ky0, ky1))
    }
}

/// The checks every 3x3 driver makes: stride, shapes, bias, output rows `[a, b)` inside `out`
/// and the input rows they read inside `input`. `Ok(false)` when there is nothing to compute.
pub(crate) fn check_rows(conv: &Conv3x3, input: &Slab, out: &SlabMut, a: usize, b: usize) -> Result<bool, Error> {
    if conv.stride != 1 && conv.stride != 2 {
        return Err(internal("conv3x3 stride must be 1 or 2"));
    }
    if input.c != conv.cin || out.c != conv.cout {
        return Err(internal("conv3x3 channel mismatch"));
    }
    if out.w != conv.out_size(input.w) || out.h != conv.out_size(input.h) {
        return Err(internal("conv3x3 output size mismatch"));
    }
    if conv.bias.is_some_and(|bias| bias.len() != conv.cout) {
        return Err(internal("conv3x3 bias length"));
    }
    if a >= b {
        return Ok(false);
    }
    if a < out.row0 || b > out.row0 + out.rows || b > out.h {
        return Err(internal("conv3x3 output rows outside the output slab"));
    }
    let (lo, hi) = conv.input_rows(a, b, input.h);
    if !input.holds(lo as isize, hi as isize) {
        return Err(internal("conv3x3 input rows outside the input slab"));
    }
    Ok(true)
}
