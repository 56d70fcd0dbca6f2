//! Softmax pieces over rows (the tiled coarse matching and the fine matching), SIMD.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use crate::error::{internal, Error};
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::simd::Simd;

/// One of the row operations of [`super::softmax`].
#[derive(Clone, Copy)]
pub(crate) enum RowOp {
    /// Returns `sum_j e^(row[j] - m)`.
    SumExp { m: f32 },
    /// `acc[j] += e^(row[j] - shift[j])`.
    AddExpCols,
    /// `row[j] = (e^(row[j] - cmax[j]) / csum[j]) * (e^(row[j] - m) * inv)` (the dual softmax).
    /// With `floor_row`: 0 for a vector whose lanes all lie below `max(floor[j], floor_row)`
    /// (`floor` in the third column pointer).
    DualSoftmax { m: f32, inv: f32, floor_row: Option<f32> },
    /// `acc[j] = row[j] > acc[j] ? row[j] : acc[j]`.
    MaxInto,
    /// `row[j] = e^row[j]`.
    Exp,
    /// `row[j] = elu(row[j]) + 1`, as `max(x + 1, e^min(x, 0))`: `x + 1` above 0, `e^x` below
    /// (LoFTR's linear-attention feature map).
    EluPlusOne,
    /// `row[j] = e^(row[j] - m)`, returns their sum.
    ExpShiftSum { m: f32 },
    /// Returns the maximum, NaN never replacing (`-inf` for an empty row).
    Max,
    /// Returns the maximum, NaN propagating (as `softmax::max`).
    MaxNan,
}

/// `sum_j e^(x[j] - m)`.
pub(crate) fn sum_exp(be: Kernels, x: &[f32], m: f32) -> f32 {
    dispatch_row(be, RowOp::SumExp { m }, &Rows::read(x))
}

/// Maximum of `x`; `nan`: a NaN propagates (as `softmax::max`), else it never replaces.
pub(crate) fn row_max(be: Kernels, x: &[f32], nan: bool) -> f32 {
    dispatch_row(be, if nan { RowOp::MaxNan } else { RowOp::Max }, &Rows::read(x))
}

/// `x[j] = e^x[j]`.
pub(crate) fn exp_in_place(be: Kernels, x: &mut [f32]) {
    if let Some(r) = Rows::in_place(x, &[], &[]) {
        dispatch_row(be, RowOp::Exp, &r);
    }
}

/// `x[j] = elu(x[j]) + 1`.
pub(crate) fn elu_plus_one_in_place(be: Kernels, x: &mut [f32]) {
    if let Some(r) = Rows::in_place(x, &[], &[]) {
        dispatch_row(be, RowOp::EluPlusOne, &r);
    }
}

/// `x[j] = e^(x[j] - m)`, returns their sum.
pub(crate) fn exp_shift_sum(be: Kernels, x: &mut [f32], m: f32) -> f32 {
    match Rows::in_place(x, &[], &[]) {
        Some(r) => dispatch_row(be, RowOp::ExpShiftSum { m }, &r),
        None => 0.0,
    }
}

/// `x[j] = (e^(x[j] - cmax[j]) / csum[j]) * (e^(x[j] - m) * inv)`; with `floor = (f, fr)`, 0 for
/// a vector of lanes all below `max(f[j], fr)`.
pub(crate) fn dual_softmax(
    be: Kernels,
    x: &mut [f32],
    m: f32,
    inv: f32,
    cmax: &[f32],
    csum: &[f32],
    floor: Option<(&[f32], f32)>,
) -> Result<(), Error> {
    let mut r = Rows::in_place(x, cmax, csum).ok_or(internal("dual softmax lengths"))?;
    if let Some((f, _)) = floor {
        if f.len() < r.n {
            return Err(internal("dual softmax floor length"));
        }
        r.c3 = f.as_ptr();
    }
    dispatch_row(be, RowOp::DualSoftmax { m, inv, floor_row: floor.map(|(_, fr)| fr) }, &r);
    Ok(())
}

/// `acc[j] = x[j] > acc[j] ? x[j] : acc[j]`.
pub(crate) fn max_into(be: Kernels, acc: &mut [f32], x: &[f32]) -> Result<(), Error> {
    let r = Rows::into_acc(x, acc, &[]).ok_or(internal("max_into lengths"))?;
    dispatch_row(be, RowOp::MaxInto, &r);
    Ok(())
}

/// `acc[j] += e^(x[j] - shift[j])`.
pub(crate) fn add_exp_cols(be: Kernels, acc: &mut [f32], x: &[f32], shift: &[f32]) -> Result<(), Error> {
    if shift.len() < x.len() {
        return Err(internal("add_exp_cols lengths"));
    }
    let r = Rows::into_acc(x, acc, shift).ok_or(internal("add_exp_cols lengths"))?;
    dispatch_row(be, RowOp::AddExpCols, &r);
    Ok(())
}

/// Runs `op` (the pointers of `r` come from the constructor matching it, see the wrappers above).
fn dispatch_row(be: Kernels, op: RowOp, r: &Rows) -> f32 {
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); each wrapper above builds `r` with the
        // constructor its operation needs, whose checks make every pointer used cover `n` elements;
        // tails use masked accesses.
        Backend::Avx512 => unsafe { x86::row_op_avx512(op, r) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::row_op_avx2(op, r) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::row_op_neon(op, r) },
        _ => 0.0,
    }
}

/// Pointers of one row operation, built only by the checked constructors below.
pub(crate) struct Rows {
    x: *const f32,
    out: *mut f32,
    acc: *mut f32,
    c1: *const f32,
    c2: *const f32,
    /// Third column vector (DualSoftmaxAbove's floors), set after `in_place`.
    c3: *const f32,
    n: usize,
}

impl Rows {
    /// A read-only row (SumExp).
    fn read(x: &[f32]) -> Rows {
        Rows {
            x: x.as_ptr(),
            out: core::ptr::null_mut(),
            acc: core::ptr::null_mut(),
            c1: core::ptr::null(),
            c2: core::ptr::null(),
            c3: core::ptr::null(),
            n: x.len(),
        }
    }

    /// A row rewritten in place (Exp; DualSoftmax with `cmax`, `csum` of at least its length).
    fn in_place(x: &mut [f32], c1: &[f32], c2: &[f32]) -> Option<Rows> {
        let n = x.len();
        let ptr = x.as_mut_ptr();
        let ok = (c1.is_empty() && c2.is_empty()) || (c1.len() >= n && c2.len() >= n);
        ok.then_some(Rows {
            x: ptr,
            out: ptr,
            acc: core::ptr::null_mut(),
            c1: c1.as_ptr(),
            c2: c2.as_ptr(),
            c3: core::ptr::null(),
            n,
        })
    }

    /// A row read into an accumulator of at least its length (MaxInto; AddExpCols with `shift`).
    fn into_acc(x: &[f32], acc: &mut [f32], shift: &[f32]) -> Option<Rows> {
        let n = x.len();
        let ok = acc.len() >= n && (shift.is_empty() || shift.len() >= n);
        ok.then_some(Rows {
            x: x.as_ptr(),
            out: core::ptr::null_mut(),
            acc: acc.as_mut_ptr(),
            c1: shift.as_ptr(),
            c2: core::ptr::null(),
            c3: core::ptr::null(),
            n,
        })
    }
}

/// # Safety
/// `S` available; `r` comes from the constructor that matches `op` (`read` for SumExp,
/// `in_place` for Exp and, with both column vectors, DualSoftmax (with `floor_row`: and `c3`
/// covering `n`), `into_acc` for MaxInto and, with the shifts, AddExpCols).
#[inline(always)]
pub(crate) unsafe fn row_op_body<S: Simd>(op: RowOp, r: &Rows) -> f32 {
    let l = S::LANES;
    if let RowOp::Max | RowOp::MaxNan = op {
        // Full vectors lane-wise, then the lanes and the tail in order (a maximum is exact, so
        // the order does not change the value; NaN handling is the scalar one).
        let nan = matches!(op, RowOp::MaxNan);
        let full = r.n - r.n % l;
        let mut acc = S::splat(f32::NEG_INFINITY);
        let mut j = 0;
        while j < full {
            let v = S::load(r.x.add(j));
            acc = if nan { S::max_nan(acc, v) } else { S::max_keep(acc, v) };
            j += l;
        }
        let mut lanes = [f32::NEG_INFINITY; 16];
        S::store(lanes.as_mut_ptr(), acc);
        let mut m = f32::NEG_INFINITY;
        let tail = core::slice::from_raw_parts(r.x.add(full), r.n - full);
        for &v in lanes.iter().take(l).chain(tail) {
            if v > m || (nan && v.is_nan()) {
                m = v;
            }
        }
        return m;
    }
    let mut sum = S::zero();
    let mut j = 0;
    while j < r.n {
        let k = l.min(r.n - j);
        let v = S::load_n(r.x.add(j), k);
        match op {
            RowOp::SumExp { m } => {
                let e = S::exp(S::sub(v, S::splat(m)));
                // The zero-filled tail lanes must not add e^(0 - m).
                let e = if k < l { S::keep(e, k) } else { e };
                sum = S::add(sum, e);
            }
            RowOp::AddExpCols => {
                let e = S::exp(S::sub(v, S::load_n(r.c1.add(j), k)));
                let acc = r.acc.add(j);
                S::store_n(acc, S::add(S::load_n(acc, k), e), k);
            }
            RowOp::DualSoftmax { m, inv, floor_row } => {
                // Zero-filled tail lanes may pass the floor: they are computed and not stored.
                let above =
                    floor_row.is_none_or(|fr| S::any_ge(v, S::max_keep(S::load_n(r.c3.add(j), k), S::splat(fr))));
                let conf = if above {
                    let col = S::div(S::exp(S::sub(v, S::load_n(r.c1.add(j), k))), S::load_n(r.c2.add(j), k));
                    S::mul(col, S::mul(S::exp(S::sub(v, S::splat(m))), S::splat(inv)))
                } else {
                    S::zero()
                };
                S::store_n(r.out.add(j), conf, k);
            }
            RowOp::MaxInto => {
                let acc = r.acc.add(j);
                S::store_n(acc, S::max_keep(S::load_n(acc, k), v), k);
            }
            RowOp::Exp => S::store_n(r.out.add(j), S::exp(v), k),
            RowOp::EluPlusOne => {
                // e^min(x, 0) is 1 above 0, where x + 1 is larger; at or below 0, e^x >= x + 1.
                // A NaN e^(inf - inf) keeps inf + 1; a NaN x keeps NaN.
                let e = S::exp(S::sub(v, S::relu(v)));
                S::store_n(r.out.add(j), S::max_keep(S::add(v, S::splat(1.0)), e), k);
            }
            RowOp::ExpShiftSum { m } => {
                let e = S::exp(S::sub(v, S::splat(m)));
                S::store_n(r.out.add(j), e, k);
                sum = S::add(sum, if k < l { S::keep(e, k) } else { e });
            }
            RowOp::Max | RowOp::MaxNan => {}
        }
        j += l;
    }
    match op {
        RowOp::SumExp { .. } | RowOp::ExpShiftSum { .. } => S::hsum(sum),
        _ => 0.0,
    }
}

// Entry points. Safety (all of them): the caller has checked that the CPU has the enabled
// features and that the arguments satisfy the bounds the generic body documents.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::kernels::simd::x86::{Avx2, Avx512};

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn row_op_avx512(op: RowOp, r: &Rows) -> f32 {
        super::row_op_body::<Avx512>(op, r)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row_op_avx2(op: RowOp, r: &Rows) -> f32 {
        super::row_op_body::<Avx2>(op, r)
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::*;
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn row_op_neon(op: RowOp, r: &Rows) -> f32 {
        super::row_op_body::<Neon>(op, r)
    }
}
