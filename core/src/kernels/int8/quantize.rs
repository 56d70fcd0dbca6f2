//! Portable loops of the int8 convolution (quantizing the staged rows, the activation range, the
//! float epilogue), compiled once more per x86 backend with its target features so that the
//! compiler vectorises them at that width. The operations and their order are those of the
//! portable build (Rust never contracts a multiply and an add into an FMA), so every path gives
//! the same bits. aarch64 has NEON in its baseline, so the portable build is its vector build.

use crate::kernels::activation::Act;
#[cfg(target_arch = "x86_64")]
use crate::kernels::backend::Backend;
use crate::kernels::backend::Kernels;

/// One activation quantized: `x * inv + z + 0.5` clamped to `[0, 255]` (NaN to 0) and truncated
/// (what `clamp(..) as u8` gives, written so that it vectorises: the saturating `as` does not).
#[inline(always)]
pub(crate) fn quantize(x: f32, inv: f32, z: f32) -> u32 {
    let v = x * inv + z + 0.5;
    let v = if v >= 0.0 { v } else { 0.0 }.min(255.0);
    // SAFETY: `v` is finite and within [0, 255] (a NaN fails `>= 0` and becomes 0; `min` caps it),
    // so its truncation is a valid i32.
    unsafe { v.to_int_unchecked::<i32>() as u32 }
}

/// `dst[k] = q(src[0][k]) | q(src[1][k]) << 8 | q(src[2][k]) << 16 | q(src[3][k]) << 24` with
/// `q` = [`quantize`], over the shortest input.
#[inline(always)]
pub(crate) fn quantize_quads_body(src: [&[f32]; 4], inv: f32, z: f32, dst: &mut [u32]) {
    let quant = |x: f32| quantize(x, inv, z);
    for ((((d, &a), &b), &e), &f) in dst.iter_mut().zip(src[0]).zip(src[1]).zip(src[2]).zip(src[3]) {
        *d = quant(a) | quant(b) << 8 | quant(e) << 16 | quant(f) << 24;
    }
}

/// Folds `row` into 16 running minima and maxima (lane `k % 16` for the full chunks, lane 0 for
/// the rest; NaNs are skipped, as the comparisons say).
#[inline(always)]
pub(crate) fn min_max_body(row: &[f32], mins: &mut [f32; 16], maxs: &mut [f32; 16]) {
    let chunks = row.chunks_exact(16);
    for &v in chunks.remainder() {
        mins[0] = if v < mins[0] { v } else { mins[0] };
        maxs[0] = if v > maxs[0] { v } else { maxs[0] };
    }
    for c in chunks {
        for l in 0..16 {
            mins[l] = if c[l] < mins[l] { c[l] } else { mins[l] };
            maxs[l] = if c[l] > maxs[l] { c[l] } else { maxs[l] };
        }
    }
}

/// `dst[k] = act(src[k] + d * x[k])` with `(d, x)` from `diag` (x already at the output's
/// columns), else `act(src[k])`, over the shortest input.
#[inline(always)]
pub(crate) fn epilogue_body(src: &[f32], diag: Option<(f32, &[f32])>, act: Act, dst: &mut [f32]) {
    match diag {
        Some((d, x)) => {
            for ((o, &v), &xv) in dst.iter_mut().zip(src).zip(x) {
                *o = act.apply(v + d * xv);
            }
        }
        None => {
            for (o, &v) in dst.iter_mut().zip(src) {
                *o = act.apply(v);
            }
        }
    }
}

/// `dst[j] = q(row[4j]) | q(row[4j + 1]) << 8 | q(row[4j + 2]) << 16 | q(row[4j + 3]) << 24` over
/// the whole quads of `row` (one token's channels into its quads), `q` = [`quantize`].
#[inline(always)]
pub(crate) fn quantize_words_body(row: &[f32], inv: f32, z: f32, dst: &mut [u32]) {
    let quant = |x: f32| quantize(x, inv, z);
    for (d, c) in dst.iter_mut().zip(row.chunks_exact(4)) {
        *d = quant(c[0]) | quant(c[1]) << 8 | quant(c[2]) << 16 | quant(c[3]) << 24;
    }
}

/// `dst[t] |= quantize(src[t], inv[t], z[t]) << shift` (one channel of many tokens, each with its
/// own scale), over the shortest input.
#[inline(always)]
pub(crate) fn quantize_columns_body(src: &[f32], inv: &[f32], z: &[f32], shift: u32, dst: &mut [u32]) {
    for (((d, &v), &iv), &zt) in dst.iter_mut().zip(src).zip(inv).zip(z) {
        *d |= quantize(v, iv, zt) << shift;
    }
}

/// `mins[t] = min(mins[t], src[t])`, `maxs[t]` likewise (NaNs skipped), over the shortest input.
#[inline(always)]
pub(crate) fn min_max_columns_body(src: &[f32], mins: &mut [f32], maxs: &mut [f32]) {
    for ((&v, mn), mx) in src.iter().zip(mins.iter_mut()).zip(maxs.iter_mut()) {
        *mn = if v < *mn { v } else { *mn };
        *mx = if v > *mx { v } else { *mx };
    }
}

/// One output channel of the int8 linear product over its tokens:
/// `row[t] = act((row[t] - zero[t] * ws) * (scale[t] * sw) + b)`, over the shortest input.
#[inline(always)]
pub(crate) fn token_epilogue_body(row: &mut [f32], c: ChannelScale, scale: &[f32], zero: &[f32], act: Act) {
    for ((v, &st), &zt) in row.iter_mut().zip(scale).zip(zero) {
        *v = act.apply((*v - zt * c.ws) * (st * c.sw) + c.b);
    }
}

/// An output channel's weight sum, weight scale and bias (see [`token_epilogue_body`]).
#[derive(Clone, Copy)]
pub(crate) struct ChannelScale {
    pub ws: f32,
    pub sw: f32,
    pub b: f32,
}

/// [`quantize_quads_body`] for backend `be`.
pub(crate) fn quantize_quads(be: Kernels, src: [&[f32]; 4], inv: f32, z: f32, dst: &mut [u32]) {
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); the body is safe, bounds-checked code.
        Backend::Avx512 => unsafe { x86::quantize_quads_avx512(src, inv, z, dst) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX2 and FMA detected; the body is safe, bounds-checked code.
        Backend::Avx2Fma => unsafe { x86::quantize_quads_avx2(src, inv, z, dst) },
        _ => quantize_quads_body(src, inv, z, dst),
    }
}

/// [`min_max_body`] for backend `be`.
pub(crate) fn min_max(be: Kernels, row: &[f32], mins: &mut [f32; 16], maxs: &mut [f32; 16]) {
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); the body is safe, bounds-checked code.
        Backend::Avx512 => unsafe { x86::min_max_avx512(row, mins, maxs) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX2 and FMA detected; the body is safe, bounds-checked code.
        Backend::Avx2Fma => unsafe { x86::min_max_avx2(row, mins, maxs) },
        _ => min_max_body(row, mins, maxs),
    }
}

/// [`epilogue_body`] for backend `be`.
pub(crate) fn epilogue(be: Kernels, src: &[f32], diag: Option<(f32, &[f32])>, act: Act, dst: &mut [f32]) {
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); the body is safe, bounds-checked code.
        Backend::Avx512 => unsafe { x86::epilogue_avx512(src, diag, act, dst) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX2 and FMA detected; the body is safe, bounds-checked code.
        Backend::Avx2Fma => unsafe { x86::epilogue_avx2(src, diag, act, dst) },
        _ => epilogue_body(src, diag, act, dst),
    }
}

/// [`quantize_words_body`] for backend `be`.
pub(crate) fn quantize_words(be: Kernels, row: &[f32], inv: f32, z: f32, dst: &mut [u32]) {
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); the body is safe, bounds-checked code.
        Backend::Avx512 => unsafe { x86::quantize_words_avx512(row, inv, z, dst) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX2 and FMA detected; the body is safe, bounds-checked code.
        Backend::Avx2Fma => unsafe { x86::quantize_words_avx2(row, inv, z, dst) },
        _ => quantize_words_body(row, inv, z, dst),
    }
}

/// [`quantize_columns_body`] for backend `be`.
pub(crate) fn quantize_columns(be: Kernels, src: &[f32], inv: &[f32], z: &[f32], shift: u32, dst: &mut [u32]) {
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); the body is safe, bounds-checked code.
        Backend::Avx512 => unsafe { x86::quantize_columns_avx512(src, inv, z, shift, dst) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX2 and FMA detected; the body is safe, bounds-checked code.
        Backend::Avx2Fma => unsafe { x86::quantize_columns_avx2(src, inv, z, shift, dst) },
        _ => quantize_columns_body(src, inv, z, shift, dst),
    }
}

/// [`min_max_columns_body`] for backend `be`.
pub(crate) fn min_max_columns(be: Kernels, src: &[f32], mins: &mut [f32], maxs: &mut [f32]) {
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); the body is safe, bounds-checked code.
        Backend::Avx512 => unsafe { x86::min_max_columns_avx512(src, mins, maxs) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX2 and FMA detected; the body is safe, bounds-checked code.
        Backend::Avx2Fma => unsafe { x86::min_max_columns_avx2(src, mins, maxs) },
        _ => min_max_columns_body(src, mins, maxs),
    }
}

/// [`token_epilogue_body`] for backend `be`.
pub(crate) fn token_epilogue(be: Kernels, row: &mut [f32], c: ChannelScale, scale: &[f32], zero: &[f32], act: Act) {
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); the body is safe, bounds-checked code.
        Backend::Avx512 => unsafe { x86::token_epilogue_avx512(row, c, scale, zero, act) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX2 and FMA detected; the body is safe, bounds-checked code.
        Backend::Avx2Fma => unsafe { x86::token_epilogue_avx2(row, c, scale, zero, act) },
        _ => token_epilogue_body(row, c, scale, zero, act),
    }
}

// Entry points. Safety (all of them): the caller has checked that the CPU has the enabled
// features and that the arguments satisfy the bounds the generic body documents.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;

    #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
    pub(super) unsafe fn quantize_quads_avx512(src: [&[f32]; 4], inv: f32, z: f32, dst: &mut [u32]) {
        super::quantize_quads_body(src, inv, z, dst)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn quantize_quads_avx2(src: [&[f32]; 4], inv: f32, z: f32, dst: &mut [u32]) {
        super::quantize_quads_body(src, inv, z, dst)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
    pub(super) unsafe fn min_max_avx512(row: &[f32], mins: &mut [f32; 16], maxs: &mut [f32; 16]) {
        super::min_max_body(row, mins, maxs)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn min_max_avx2(row: &[f32], mins: &mut [f32; 16], maxs: &mut [f32; 16]) {
        super::min_max_body(row, mins, maxs)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
    pub(super) unsafe fn epilogue_avx512(src: &[f32], diag: Option<(f32, &[f32])>, act: Act, dst: &mut [f32]) {
        super::epilogue_body(src, diag, act, dst)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn epilogue_avx2(src: &[f32], diag: Option<(f32, &[f32])>, act: Act, dst: &mut [f32]) {
        super::epilogue_body(src, diag, act, dst)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
    pub(super) unsafe fn quantize_words_avx512(row: &[f32], inv: f32, z: f32, dst: &mut [u32]) {
        super::quantize_words_body(row, inv, z, dst)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn quantize_words_avx2(row: &[f32], inv: f32, z: f32, dst: &mut [u32]) {
        super::quantize_words_body(row, inv, z, dst)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
    pub(super) unsafe fn quantize_columns_avx512(src: &[f32], inv: &[f32], z: &[f32], shift: u32, dst: &mut [u32]) {
        super::quantize_columns_body(src, inv, z, shift, dst)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn quantize_columns_avx2(src: &[f32], inv: &[f32], z: &[f32], shift: u32, dst: &mut [u32]) {
        super::quantize_columns_body(src, inv, z, shift, dst)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
    pub(super) unsafe fn min_max_columns_avx512(src: &[f32], mins: &mut [f32], maxs: &mut [f32]) {
        super::min_max_columns_body(src, mins, maxs)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn min_max_columns_avx2(src: &[f32], mins: &mut [f32], maxs: &mut [f32]) {
        super::min_max_columns_body(src, mins, maxs)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
    pub(super) unsafe fn token_epilogue_avx512(
        row: &mut [f32],
        c: super::ChannelScale,
        scale: &[f32],
        zero: &[f32],
        act: Act,
    ) {
        super::token_epilogue_body(row, c, scale, zero, act)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn token_epilogue_avx2(
        row: &mut [f32],
        c: super::ChannelScale,
        scale: &[f32],
        zero: &[f32],
        act: Act,
    ) {
        super::token_epilogue_body(row, c, scale, zero, act)
    }
}

/// Scale and zero point of the range `[min, max]` (`min <= 0 <= max`): asymmetric, onto 0..=255
/// with 0.0 at the integer `z`, so that a skewed range (LeakyReLU outputs, say) keeps all 8 bits;
/// `None` for an empty or infinite range.
pub(crate) fn asymmetric(min: f32, max: f32) -> Option<(f32, u8)> {
    let s = (max - min) / 255.0;
    (s > 0.0 && s.is_finite()).then(|| (s, (-min / s + 0.5).clamp(0.0, 255.0) as u8))
}

#[cfg(test)]
mod tests {
    use super::quantize;

    #[test]
    fn quantize_equals_clamp_as_u8() {
        let specials = [
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            -0.0,
            0.0,
            0.49,
            0.5,
            254.5,
            254.99,
            255.0,
            255.5,
            1e30,
            -1e30,
        ];
        let mut xs: Vec<f32> = specials.to_vec();
        xs.extend((-3000..3000).map(|i| i as f32 * 0.1037));
        for &x in &xs {
            for (inv, z) in [(1.0, 0.0), (0.37, 128.0), (12.5, 0.0)] {
                let want = (x * inv + z + 0.5).clamp(0.0, 255.0) as u8 as u32;
                assert_eq!(quantize(x, inv, z), want, "x {x} inv {inv} z {z}");
            }
        }
    }
}
