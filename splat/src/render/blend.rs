//! The per-tile blend: front-to-back alpha compositing of a tile's splats over 8-pixel blocks,
//! in a portable lane-array form the compiler vectorises and an AVX2 twin with the same
//! operations in the same order (bit-identical).

use super::{exp, exp_f32, Features, RenderOptions, Scratch, Splat, View, CH_FIXED, LANES, TILE, TILE_PX};

/// The blend implementation a frame runs. The CPU is asked once, when a
/// [`Renderer`](super::Renderer) is made (the renderer's only feature check); each frame then
/// picks between that and the portable kernel ([`RenderOptions::scalar_kernel`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum BlendKernel {
    /// The portable lane-array loop.
    Portable,
    /// The AVX2 twin (only ever made where the CPU has AVX2).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    Avx2,
}

impl Default for BlendKernel {
    /// The best kernel this CPU runs.
    fn default() -> BlendKernel {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") {
                return BlendKernel::Avx2;
            }
        }
        BlendKernel::Portable
    }
}

impl BlendKernel {
    /// This kernel, or the portable one when `portable` is asked for.
    pub(super) fn for_frame(self, portable: bool) -> BlendKernel {
        if portable {
            BlendKernel::Portable
        } else {
            self
        }
    }
}

/// Renders one tile into its staging chunk (channel-major, 256 pixels per channel).
#[allow(clippy::too_many_arguments)]
pub(super) fn render_tile(
    tile: usize,
    list: &[u32],
    splats: &[Splat],
    features: Option<Features>,
    view: &View,
    opts: &RenderOptions,
    kernel: BlendKernel,
    sc: &mut Scratch,
    out: &mut [f32],
) {
    let fdim = features.map(|f| f.dim).unwrap_or(0);
    sc.splats.clear();
    sc.gids.clear();
    sc.feats.clear();
    sc.used.clear();
    for &g in list {
        sc.splats.push(splats[g as usize]);
        sc.gids.push(g);
        if let Some(f) = features {
            sc.feats.extend_from_slice(&f.data[g as usize * f.dim..(g as usize + 1) * f.dim]);
        }
    }
    sc.used.resize(list.len(), false);
    sc.facc.resize(fdim * LANES, 0.0);
    let tx = tile % view.grid_x;
    let ty = tile / view.grid_x;
    let x_base = tx * TILE;
    let y_base = ty * TILE;
    out.fill(0.0);
    let mut blended = 0u64;
    for row in 0..TILE {
        let y = y_base + row;
        if y >= view.height {
            // Rows outside the image: T = 1 so the staging stays well-defined.
            for half in 0..TILE / LANES {
                for l in 0..LANES {
                    out[3 * TILE_PX + row * TILE + half * LANES + l] = 1.0;
                }
            }
            continue;
        }
        for half in 0..TILE / LANES {
            let x0 = x_base + half * LANES;
            let lanes = view.width.saturating_sub(x0).min(LANES);
            let acc = blend_block(
                &sc.splats,
                &sc.feats,
                &mut sc.facc,
                x0 as f32,
                y as f32,
                lanes,
                opts.tau_dominant,
                &mut sc.used,
                kernel,
            );
            blended += acc.blended;
            let p0 = row * TILE + half * LANES;
            for l in 0..LANES {
                let p = p0 + l;
                out[p] = acc.c[0][l];
                out[TILE_PX + p] = acc.c[1][l];
                out[2 * TILE_PX + p] = acc.c[2][l];
                out[3 * TILE_PX + p] = acc.t[l];
                out[4 * TILE_PX + p] = acc.z[l];
                out[5 * TILE_PX + p] = acc.dom[l];
                out[6 * TILE_PX + p] = acc.n[0][l];
                out[7 * TILE_PX + p] = acc.n[1][l];
                out[8 * TILE_PX + p] = acc.n[2][l];
                out[9 * TILE_PX + p] = acc.d[l];
                for k in 0..fdim {
                    out[(CH_FIXED + k) * TILE_PX + p] = sc.facc[k * LANES + l];
                }
            }
        }
    }
    sc.blended += blended;
    for (j, &u) in sc.used.iter().enumerate() {
        if u {
            let g = sc.gids[j] as usize;
            sc.bits[g >> 6] |= 1u64 << (g & 63);
        }
    }
}

/// Accumulators of one 8-pixel block.
pub(crate) struct BlockAcc {
    pub t: [f32; LANES],
    pub c: [[f32; LANES]; 3],
    pub z: [f32; LANES],
    pub dom: [f32; LANES],
    pub n: [[f32; LANES]; 3],
    pub d: [f32; LANES],
    pub blended: u64,
}

#[allow(clippy::too_many_arguments)]
fn blend_block(
    splats: &[Splat],
    feats: &[f32],
    facc: &mut [f32],
    x0: f32,
    y: f32,
    lanes: usize,
    tau: f32,
    used: &mut [bool],
    kernel: BlendKernel,
) -> BlockAcc {
    #[cfg(target_arch = "x86_64")]
    {
        if kernel == BlendKernel::Avx2 {
            // SAFETY: `BlendKernel::Avx2` is only made where the CPU supports AVX2 (its
            // `Default`), the only requirement of `blend_block_avx2`; its memory accesses are
            // bounds-checked slices.
            return unsafe { blend_block_avx2(splats, feats, facc, x0, y, lanes, tau, used) };
        }
    }
    let _ = kernel;
    blend_block_generic(splats, feats, facc, x0, y, lanes, tau, used)
}

/// The same blend loop as [`blend_block_generic`], written with AVX2 intrinsics. Every lane
/// operation mirrors the scalar code (same operations in the same order, no FMA; `min`/`max`
/// operand order chosen so NaN handling matches `f32::min`/`max`), so the output is bit-identical.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn blend_block_avx2(
    splats: &[Splat],
    feats: &[f32],
    facc: &mut [f32],
    x0: f32,
    y: f32,
    lanes: usize,
    tau: f32,
    used: &mut [bool],
) -> BlockAcc {
    use std::arch::x86_64::*;
    let set = |v: f32| _mm256_set1_ps(v);
    let idx = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
    let px = _mm256_add_ps(set(x0), idx);
    let mut live = _mm256_cmp_ps::<_CMP_LT_OQ>(idx, set(lanes as f32));
    let zero = _mm256_setzero_ps();
    let one = set(1.0);
    let mut t = one;
    let (mut c0, mut c1, mut c2, mut z, mut dom, mut found) = (zero, zero, zero, zero, zero, zero);
    let (mut n0, mut n1, mut n2, mut d) = (zero, zero, zero, zero);
    let fdim = facc.len() / LANES;
    facc.fill(0.0);
    let x_last = x0 + (LANES - 1) as f32;
    let mut blended = 0u64;
    let round_bits = _mm256_set1_epi32(exp::ROUND.to_bits() as i32);
    let bias = _mm256_set1_epi32(127);
    for (j, s) in splats.iter().enumerate() {
        let dy = s.my - y;
        if dy.abs() > s.ey || s.mx + s.ex < x0 || s.mx - s.ex > x_last {
            continue;
        }
        let cdy = s.cc * dy * dy;
        let dx = _mm256_sub_ps(set(s.mx), px);
        let q = _mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(set(s.ca), dx), dx), set(cdy));
        let power = _mm256_sub_ps(_mm256_mul_ps(set(-0.5), q), _mm256_mul_ps(_mm256_mul_ps(set(s.cb), dx), set(dy)));
        // exp_f32, lane-wise.
        let x = _mm256_min_ps(_mm256_max_ps(power, set(-87.0)), set(88.0));
        let shifted = _mm256_add_ps(_mm256_mul_ps(x, set(exp::LOG2E)), set(exp::ROUND));
        let n = _mm256_sub_ps(shifted, set(exp::ROUND));
        let r = _mm256_sub_ps(_mm256_sub_ps(x, _mm256_mul_ps(n, set(exp::LN2_HI))), _mm256_mul_ps(n, set(exp::LN2_LO)));
        let mut p = set(exp::P[0]);
        for &coef in &exp::P[1..] {
            p = _mm256_add_ps(_mm256_mul_ps(p, r), set(coef));
        }
        let yv = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(p, _mm256_mul_ps(r, r)), r), one);
        let bits =
            _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_sub_epi32(_mm256_castps_si256(shifted), round_bits), bias));
        let e = _mm256_mul_ps(yv, _mm256_castsi256_ps(bits));
        let a = _mm256_min_ps(_mm256_mul_ps(set(s.opacity), e), set(0.99));
        let ok = _mm256_and_ps(
            _mm256_and_ps(live, _mm256_cmp_ps::<_CMP_LE_OQ>(power, zero)),
            _mm256_cmp_ps::<_CMP_GE_OQ>(a, set(1.0 / 255.0)),
        );
        if _mm256_movemask_ps(ok) == 0 {
            continue;
        }
        let a = _mm256_and_ps(a, ok);
        let test_t = _mm256_mul_ps(t, _mm256_sub_ps(one, a));
        let pos = _mm256_cmp_ps::<_CMP_GT_OQ>(a, zero);
        let stop = _mm256_and_ps(pos, _mm256_cmp_ps::<_CMP_LT_OQ>(test_t, set(1e-4)));
        let add = _mm256_andnot_ps(stop, pos);
        live = _mm256_andnot_ps(stop, live);
        let w = _mm256_and_ps(_mm256_mul_ps(a, t), add);
        t = _mm256_blendv_ps(t, test_t, add);
        let first = _mm256_andnot_ps(found, _mm256_and_ps(add, _mm256_cmp_ps::<_CMP_GE_OQ>(a, set(tau))));
        dom = _mm256_blendv_ps(dom, set(s.z), first);
        found = _mm256_or_ps(found, first);
        let add_bits = _mm256_movemask_ps(add);
        if add_bits != 0 {
            blended += add_bits.count_ones() as u64;
            used[j] = true;
            c0 = _mm256_add_ps(c0, _mm256_mul_ps(set(s.color[0]), w));
            c1 = _mm256_add_ps(c1, _mm256_mul_ps(set(s.color[1]), w));
            c2 = _mm256_add_ps(c2, _mm256_mul_ps(set(s.color[2]), w));
            z = _mm256_add_ps(z, _mm256_mul_ps(set(s.z), w));
            n0 = _mm256_add_ps(n0, _mm256_mul_ps(set(s.normal[0]), w));
            n1 = _mm256_add_ps(n1, _mm256_mul_ps(set(s.normal[1]), w));
            n2 = _mm256_add_ps(n2, _mm256_mul_ps(set(s.normal[2]), w));
            d = _mm256_add_ps(d, _mm256_mul_ps(set(s.dist), w));
            if fdim > 0 {
                let fv = &feats[j * fdim..(j + 1) * fdim];
                for (k, &fk) in fv.iter().enumerate() {
                    let acc = &mut facc[k * LANES..(k + 1) * LANES];
                    // SAFETY: `acc` is exactly LANES = 8 f32s long; unaligned load/store.
                    unsafe {
                        let v = _mm256_loadu_ps(acc.as_ptr());
                        _mm256_storeu_ps(acc.as_mut_ptr(), _mm256_add_ps(v, _mm256_mul_ps(set(fk), w)));
                    }
                }
            }
        }
        if _mm256_movemask_ps(live) == 0 {
            break;
        }
    }
    let out = |v: __m256| {
        let mut a = [0f32; LANES];
        // SAFETY: `a` holds 8 f32s; unaligned store.
        unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) };
        a
    };
    BlockAcc {
        t: out(t),
        c: [out(c0), out(c1), out(c2)],
        z: out(z),
        dom: out(dom),
        n: [out(n0), out(n1), out(n2)],
        d: out(d),
        blended,
    }
}

/// The blend loop over one block of `LANES` pixels in a row (lanes ≥ `lanes` are outside the image).
///
/// Written as straight-line lane loops over arrays with selects instead of branches, so that the
/// compiler turns each loop into a few vector instructions; flags are f32 (0 or 1) for the same reason.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn blend_block_generic(
    splats: &[Splat],
    feats: &[f32],
    facc: &mut [f32],
    x0: f32,
    y: f32,
    lanes: usize,
    tau: f32,
    used: &mut [bool],
) -> BlockAcc {
    let mut t = [1.0f32; LANES];
    let mut c = [[0.0f32; LANES]; 3];
    let mut z = [0.0f32; LANES];
    let mut dom = [0.0f32; LANES];
    let mut found = [0.0f32; LANES];
    let mut nn = [[0.0f32; LANES]; 3];
    let mut d = [0.0f32; LANES];
    let mut live = [0.0f32; LANES];
    for (l, v) in live.iter_mut().enumerate() {
        *v = if l < lanes { 1.0 } else { 0.0 };
    }
    let fdim = facc.len() / LANES;
    facc.fill(0.0);
    let mut px = [0.0f32; LANES];
    for (l, p) in px.iter_mut().enumerate() {
        *p = x0 + l as f32;
    }
    let x_last = x0 + (LANES - 1) as f32;
    let mut blended = 0u64;
    for (j, s) in splats.iter().enumerate() {
        let dy = s.my - y;
        // Conservative skip: the block is outside the α ≥ 1/255 ellipse's bounding box.
        if dy.abs() > s.ey || s.mx + s.ex < x0 || s.mx - s.ex > x_last {
            continue;
        }
        let mut power = [0.0f32; LANES];
        let mut alpha = [0.0f32; LANES];
        let cdy = s.cc * dy * dy;
        for l in 0..LANES {
            let dx = s.mx - px[l];
            power[l] = -0.5 * (s.ca * dx * dx + cdy) - s.cb * dx * dy;
        }
        for l in 0..LANES {
            alpha[l] = (s.opacity * exp_f32(power[l])).min(0.99);
        }
        let mut any = 0u32;
        for l in 0..LANES {
            let ok = (live[l] > 0.0) & (power[l] <= 0.0) & (alpha[l] >= 1.0 / 255.0);
            alpha[l] = if ok { alpha[l] } else { 0.0 };
            any |= ok as u32;
        }
        if any == 0 {
            continue;
        }
        let mut w = [0.0f32; LANES];
        let mut n_added = 0u32;
        let mut n_live = 0u32;
        for l in 0..LANES {
            let a = alpha[l];
            let test_t = t[l] * (1.0 - a);
            let stop = (a > 0.0) & (test_t < 1e-4);
            let add = (a > 0.0) & !stop;
            live[l] = if stop { 0.0 } else { live[l] };
            w[l] = if add { a * t[l] } else { 0.0 };
            t[l] = if add { test_t } else { t[l] };
            let first = add & (a >= tau) & (found[l] == 0.0);
            dom[l] = if first { s.z } else { dom[l] };
            found[l] = if first { 1.0 } else { found[l] };
            n_added += add as u32;
            n_live += (live[l] > 0.0) as u32;
        }
        if n_added > 0 {
            blended += n_added as u64;
            used[j] = true;
            for l in 0..LANES {
                let wl = w[l];
                c[0][l] += s.color[0] * wl;
                c[1][l] += s.color[1] * wl;
                c[2][l] += s.color[2] * wl;
                z[l] += s.z * wl;
                nn[0][l] += s.normal[0] * wl;
                nn[1][l] += s.normal[1] * wl;
                nn[2][l] += s.normal[2] * wl;
                d[l] += s.dist * wl;
            }
            if fdim > 0 {
                let fv = &feats[j * fdim..(j + 1) * fdim];
                for (k, &fk) in fv.iter().enumerate() {
                    let acc = &mut facc[k * LANES..(k + 1) * LANES];
                    for l in 0..LANES {
                        acc[l] += fk * w[l];
                    }
                }
            }
        }
        if n_live == 0 {
            break;
        }
    }
    BlockAcc { t, c, z, dom, n: nn, d, blended }
}
