//! The int8 3x3 row kernel shared by the int8 convolution and the int8 linear layers: argument
//! checks and the dispatch to the per-ISA integer kernels.

use crate::error::{internal, Error};
use crate::kernels::backend::{Int8Path, Kernels};
use crate::kernels::simd::PK;

pub(crate) use super::row_args::Conv3RowI8;

#[cfg(target_arch = "aarch64")]
use super::neon;
#[cfg(target_arch = "x86_64")]
use super::x86;

/// Runs the integer row kernel of backend `be` after checking every access it makes.
pub(crate) fn conv3x3_row_i8(be: Kernels, a: &Conv3RowI8, out: &mut [f32]) -> Result<(), Error> {
    let bad = || internal("int8 conv simd bounds");
    if a.cout == 0 || a.owp == 0 {
        return Ok(());
    }
    let blocks = a.cout.div_ceil(PK);
    if !a.owp.is_multiple_of(16) || a.ky0 > a.ky1 || a.ky1 > 3 || a.cq == 0 {
        return Err(bad());
    }
    if a.packed.len() < blocks * 9 * a.cq * PK * 4 || a.wsum.len() < blocks * PK * 3 || a.cscale.len() < blocks * PK {
        return Err(bad());
    }
    if a.bias.is_some_and(|b| b.len() < a.cout) || out.len() < a.cout * a.owp {
        return Err(bad());
    }
    // The last byte any load of any used row touches.
    let reach = (a.cq - 1) * a.cs + (a.offs.iter().copied().max().unwrap_or(0) + a.owp) * 4;
    for ky in a.ky0..a.ky1 {
        if a.rows[ky].checked_add(reach).is_none_or(|end| end > a.stage.len()) {
            return Err(bad());
        }
    }
    match be.int8() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the token holds Avx512Vnni only where the CPU has AVX-512F/BW/VNNI
        // (`Kernels::new`); every staged byte, weight and output element the body touches was
        // bounds-checked above.
        Int8Path::Avx512Vnni => unsafe { x86::conv3x3_row_i8_avx512(a, out.as_mut_ptr()) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AvxVnni only with AVX2, FMA and AVX-VNNI (`Kernels::new`); the same checked bounds.
        Int8Path::AvxVnni => unsafe { x86::conv3x3_row_i8_avxvnni(a, out.as_mut_ptr()) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Avx2 only with AVX2 and FMA (`Kernels::new`); the same checked bounds.
        Int8Path::Avx2 => unsafe { x86::conv3x3_row_i8_avx2(a, out.as_mut_ptr()) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: NeonDot only with NEON and the dot-product extension (`Kernels::new`); the same
        // checked bounds.
        Int8Path::NeonDot => unsafe { neon::conv3x3_row_i8_neon(a, out.as_mut_ptr()) },
        _ => return Err(internal("int8 conv simd without an integer kernel")),
    }
    Ok(())
}

/// Whether kernels `be` have an integer 3x3 kernel ([`Kernels::has_int8`]).
pub fn supported(be: Kernels) -> bool {
    be.has_int8()
}

/// One output row of the integer kernel of `be` (which must be [`supported`]) or its scalar twin.
pub(crate) fn run_row(be: Kernels, a: &Conv3RowI8, out: &mut [f32]) -> Result<(), Error> {
    match be.int8() {
        Int8Path::Scalar => row_scalar(a, out),
        _ => conv3x3_row_i8(be, a, out),
    }
}

/// The scalar twin of the vector row kernels (same integer sums, same float epilogue).
fn row_scalar(a: &Conv3RowI8, out: &mut [f32]) -> Result<(), Error> {
    let bad = || internal("int8 conv scalar bounds");
    for co in 0..a.cout {
        let (cb, m) = (co / PK, co % PK);
        let mut zw = 0i32;
        for ky in a.ky0..a.ky1 {
            zw += a.z * a.wsum.get(co * 3 + ky).copied().ok_or(bad())?;
        }
        let cs = a.cscale.get(co).copied().ok_or(bad())?;
        let bias = a.bias.and_then(|b| b.get(co).copied()).unwrap_or(0.0);
        let orow = out.get_mut(co * a.owp..(co + 1) * a.owp).ok_or(bad())?;
        for (x, o) in orow.iter_mut().enumerate() {
            let mut acc = 0i32;
            for ky in a.ky0..a.ky1 {
                for kx in 0..3 {
                    let tap = ky * 3 + kx;
                    for g in 0..a.cq {
                        let w0 = (((cb * 9 + tap) * a.cq + g) * PK + m) * 4;
                        let s0 = a.rows[ky] + g * a.cs + (a.offs[kx] + x) * 4;
                        let w = a.packed.get(w0..w0 + 4).ok_or(bad())?;
                        let u = a.stage.get(s0..s0 + 4).ok_or(bad())?;
                        for l in 0..4 {
                            acc += w[l] as i32 * u[l] as i32;
                        }
                    }
                }
            }
            *o = (acc - zw) as f32 * cs + bias;
        }
    }
    Ok(())
}
