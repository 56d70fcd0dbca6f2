//! The SIMD body of the 7x7 stride-2 stem: one output row chunk of [`CHUNK`] columns, all output
//! channels. The chunk's seven input rows are staged once, zero padded and split into even and
//! odd columns, so that tap `(ky, kx)` of output columns `x..x + LANES` is one contiguous load
//! (`even[ky][x + kx / 2]` for even `kx`, `odd[ky][x + kx / 2]` for odd), multiplied by the
//! broadcast weight of four output channels at a time.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::simd::Simd;

/// Output columns per chunk.
pub(crate) const CHUNK: usize = 64;

/// Staged columns per row and parity: the chunk, three taps beyond it, and room for whole
/// vectors of the widest backend.
pub(crate) const STAGED: usize = CHUNK + 3 + 16;

/// One chunk: output row `y`, columns `[x0, x0 + n)` (`n <= CHUNK`) of every channel.
pub(crate) struct Chunk<'a> {
    /// `[14][STAGED]`: rows `ky` even columns at `2 * ky`, odd at `2 * ky + 1`.
    pub stage: &'a [f32; 14 * STAGED],
    pub n: usize,
    /// `[cout][49]`.
    pub weight: &'a [f32],
    pub bias: &'a [f32],
    pub act: Act,
}

/// Stages the chunk's input rows: padded column `j` of parity `p` of row `ky` is input column
/// `2 (x0 + j) + p - 3` of input row `2 y + ky - 3` (zero outside the `h x w` plane).
pub(crate) fn stage(input: &[f32], h: usize, w: usize, y: usize, x0: usize, out: &mut [f32; 14 * STAGED]) {
    for ky in 0..7 {
        let iy = (2 * y + ky) as isize - 3;
        let row = if iy >= 0 && (iy as usize) < h { input.get(iy as usize * w..(iy as usize + 1) * w) } else { None };
        for p in 0..2 {
            let dst = &mut out[(2 * ky + p) * STAGED..(2 * ky + p + 1) * STAGED];
            for (j, d) in dst.iter_mut().enumerate() {
                let ix = (2 * (x0 + j) + p) as isize - 3;
                *d = match row {
                    Some(r) if ix >= 0 => r.get(ix as usize).copied().unwrap_or(0.0),
                    _ => 0.0,
                };
            }
        }
    }
}

/// Writes channel `co`'s `n` outputs of the chunk to `outs(co)`, every channel.
pub(crate) fn chunk(be: Kernels, c: &Chunk, outs: &mut dyn FnMut(usize) -> Option<*mut f32>) -> Result<(), Error> {
    let cout = c.bias.len();
    if c.weight.len() < cout * 49 || c.n > CHUNK {
        return Err(internal("conv7x7 simd bounds"));
    }
    let mut co = 0;
    while co < cout {
        let nb = 4.min(cout - co);
        let mut ptrs = [core::ptr::null_mut(); 4];
        for (k, p) in ptrs.iter_mut().enumerate().take(nb) {
            *p = outs(co + k).ok_or(internal("conv7x7 output row"))?;
        }
        let (w, b) = (&c.weight[co * 49..(co + nb) * 49], &c.bias[co..co + nb]);
        match be.backend() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); loads stay inside the stage
            // (column x + kx / 2 + LANES <= CHUNK + 3 + 16 = STAGED for x < n <= CHUNK); each of
            // the `nb` output pointers holds `n` floats (`outs` hands out rows of at least the
            // chunk's end) and stores touch only the first `n - x` lanes of the last vector.
            Backend::Avx512 => unsafe { x86::block_avx512(c, w, b, nb, &ptrs) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above, with AVX2 and FMA detected.
            Backend::Avx2Fma => unsafe { x86::block_avx2(c, w, b, nb, &ptrs) },
            #[cfg(target_arch = "aarch64")]
            // SAFETY: as above, with NEON detected.
            Backend::Neon => unsafe { neon::block_neon(c, w, b, nb, &ptrs) },
            _ => return Err(internal("conv7x7 simd without a SIMD backend")),
        }
        co += nb;
    }
    Ok(())
}

/// # Safety
/// `S` available; as documented at the call in [`chunk`].
#[inline(always)]
unsafe fn block_body<S: Simd>(c: &Chunk, w: &[f32], b: &[f32], nb: usize, outs: &[*mut f32; 4]) {
    let l = S::LANES;
    let st = c.stage.as_ptr();
    let mut x = 0;
    while x < c.n {
        let mut acc = [S::zero(); 4];
        for ky in 0..7 {
            for kx in 0..7 {
                let v = S::load(st.add((2 * ky + kx % 2) * STAGED + x + kx / 2));
                for k in 0..4 {
                    if k < nb {
                        acc[k] = S::fmadd(S::splat(*w.get_unchecked(k * 49 + ky * 7 + kx)), v, acc[k]);
                    }
                }
            }
        }
        let m = l.min(c.n - x);
        for k in 0..nb {
            let y = S::act(S::add(acc[k], S::splat(*b.get_unchecked(k))), c.act);
            S::store_n(outs[k].add(x), y, m);
        }
        x += l;
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Chunk;
    use crate::kernels::simd::x86::{Avx2, Avx512};

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn block_avx512(c: &Chunk, w: &[f32], b: &[f32], nb: usize, o: &[*mut f32; 4]) {
        super::block_body::<Avx512>(c, w, b, nb, o)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn block_avx2(c: &Chunk, w: &[f32], b: &[f32], nb: usize, o: &[*mut f32; 4]) {
        super::block_body::<Avx2>(c, w, b, nb, o)
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::Chunk;
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn block_neon(c: &Chunk, w: &[f32], b: &[f32], nb: usize, o: &[*mut f32; 4]) {
        super::block_body::<Neon>(c, w, b, nb, o)
    }
}
