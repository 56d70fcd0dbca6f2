//! Stride-1 3x3 convolution by Winograd's minimal filtering F(4x4, 3x3) (Lavin and Gray 2016,
//! interpolation points 0, ±1, ±2, ∞): each 4x4 block of output pixels comes from its 6x6 input
//! tile (tiles at stride 4) with 36 multiplications per (input, output) channel pair instead of
//! 144 directly and 64 by F(2x2, 3x3) (`conv3x3::winograd`): 2.25 per output pixel against 4,
//! 1.78x fewer (measured on AVX2, whole 240x320 maps, one thread: 1.5x faster than F(2x2) at 128
//! and 196 channels, the transforms taking the rest). Only run when asked for
//! ([`super::Algo::Winograd4`]); [`super::Algo::Auto`] never picks it. Its rounding error is
//! larger (the transforms' coefficients up to 5 and 8 amplify it): against an f64 reference
//! about 7e-6 of the largest output at 128-256 channels, 3x the direct kernel's and 20x
//! F(2x2)'s (`core/tests/simd_winograd4.rs` prints it).
//!
//! The pipeline is F(2x2)'s: per convolution the filters are transformed once, `U = G g G^T` (in
//! f64, rounded once), into 36 matrices in the column panels of the packed product; per chunk of
//! tile rows a task stages each input row once (zero padded and split by column modulo 4, so that
//! every tile column is one contiguous vector along tiles), transforms every channel's 6x6 tiles
//! into 36 matrices `V`, runs the 36 products `M_c = V_c U_c` (`simd::gemm_packed_x`) and
//! transforms `M` back (`Y = A^T M A`, + bias, activation) into the output rows.
//!
//! Exactness: tile row `ty` gives output rows `4ty .. 4ty + 4` and reads input rows
//! `4ty - 1 ..= 4ty + 4` (those inside the map; the others are the zero padding). Unlike F(2x2),
//! every output row of a tile depends on all six of its input rows (the transforms mix them, the
//! contributions of the rows outside its 3x3 window cancel only up to rounding). Every output
//! value is a fixed function of its tile's inputs and the weights, so results do not depend on
//! bands, tasks or which rows `[a, b)` are asked for (any rows, not only multiples of 4) as long
//! as the input slab holds every input row of the tiles involved. A tile whose rows the slab
//! lacks (a slab holding only `conv.input_rows(a, b)` of a band that does not end on a tile
//! boundary) is never read outside the slab: its output rows are computed by the scalar
//! reference kernel instead (correct, with the scalar rounding).

use super::layer::Conv3x3;
use super::winograd::{gcd, input_row, SHAPES};
use super::winograd4_simd as wk;
use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::gemm::packed::{gemm_packed_x, pack_rows, panel_cols, PANEL_N};
use crate::kernels::simd::lanes;
use crate::parallel::{run_row_bands_aligned, task_count, Band, Parallel, SharedRows};
use crate::tensor::{Slab, SlabMut};

/// Transformed components per filter (6x6).
const NC: usize = 36;

/// Floats of the transformed weights for every backend.
pub(crate) fn packed_len(cin: usize, cout: usize) -> usize {
    NC * cout.div_ceil(PANEL_N) * PANEL_N * cin
}

/// Chunk geometry for output width `ow` on a backend with `lanes` lanes and packed row blocks
/// of `mb` rows.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    /// Output width, and its tiles per tile row rounded up to the lanes.
    ow: usize,
    tiles_pad: usize,
    /// Tile rows per chunk (so that a chunk fills whole packed blocks), and its rows of `V`.
    rows: usize,
    m_pad: usize,
    /// A staged row's phase length (`tiles_pad + 1`: padded columns `4j + k` at `k * phase + j`)
    /// and the staged row's length (four phases).
    phase: usize,
    staged: usize,
}

impl Geometry {
    fn new(ow: usize, cin: usize, cout: usize, lanes: usize, mb: usize) -> Geometry {
        let tiles_pad = tiles_pad(ow, lanes);
        let step = mb / gcd(tiles_pad, mb);
        let rows = (chunk_target(cin, cout) / tiles_pad).clamp(1, ROWS_MAX).div_ceil(step) * step;
        let phase = tiles_pad + 1;
        Geometry { ow, tiles_pad, rows, m_pad: rows * tiles_pad, phase, staged: 4 * phase }
    }
}

/// Most tile rows per chunk before rounding to whole blocks (which adds at most 3: `mb / lanes`
/// is at most 4).
const ROWS_MAX: usize = 4;

/// Input rows staged per chunk, at most.
const STAGED_MAX: usize = 4 * (ROWS_MAX + 3) + 2;

/// Tiles of a tile row of output width `ow`, rounded up to `lanes`.
fn tiles_pad(ow: usize, lanes: usize) -> usize {
    ow.div_ceil(4).div_ceil(lanes).max(1) * lanes
}

/// Tiles per chunk aimed at: about 1 MB of `V` and `M`.
fn chunk_target(cin: usize, cout: usize) -> usize {
    (7168 / (cin + cout).max(1)).max(1)
}

/// Floats of one task's scratch for output width `ow` and every narrower one (see
/// `winograd::task_len_upto`).
fn task_len_upto(ow: usize, cin: usize, cout: usize, lanes: usize, mb: usize) -> usize {
    let top = tiles_pad(ow, lanes);
    (1..=top / lanes)
        .map(|k| {
            let g = Geometry::new(4 * k * lanes, cin, cout, lanes, mb);
            STAGED_MAX * g.staged + NC * g.m_pad * (cin + cout)
        })
        .max()
        .unwrap_or(0)
}

/// Floats of one task's scratch for input width `w` (every backend).
pub(crate) fn task_len(cin: usize, cout: usize, w: usize) -> usize {
    SHAPES.iter().map(|&(l, mb)| task_len_upto(w, cin, cout, l, mb)).max().unwrap_or(0)
}

/// Transforms `conv`'s filters for backend `be` into `out` (at least [`packed_len`] floats):
/// component `c = 6i + j`, output channel `co`, input channel `ci` at
/// `c * np * cin + (co / nr) * cin * nr + ci * nr + co % nr` (`nr` = panel width, `np` = `cout`
/// rounded up to it; zero past `cout`).
pub(crate) fn pack(be: Kernels, conv: &Conv3x3, out: &mut [f32]) -> Result<(), Error> {
    super::winograd::pack_components(be, conv, out, transform_filter)
}

/// `G v` for one column `v` of three, `G = [1/4 0 0; -1/6 -1/6 -1/6; -1/6 1/6 -1/6;
/// 1/24 1/12 1/6; 1/24 -1/12 1/6; 0 0 1]`.
/// (Multiplications by the f64 reciprocals: within an f64 ulp or two of the exact quotients, far
/// below the single f32 rounding of the result.)
#[inline(always)]
fn g6(a: f64, b: f64, c: f64) -> [f64; 6] {
    const SIXTH: f64 = 1.0 / 6.0;
    const TWELFTH: f64 = 1.0 / 12.0;
    const TWENTY_FOURTH: f64 = 1.0 / 24.0;
    let (ac, ac24) = (a + c, a * TWENTY_FOURTH + c * SIXTH);
    [a * 0.25, -(ac + b) * SIXTH, -(ac - b) * SIXTH, ac24 + b * TWELFTH, ac24 - b * TWELFTH, c]
}

/// `G g G^T`, row-major 6x6, computed in f64 and rounded once.
fn transform_filter(g: &[f32]) -> [f32; NC] {
    let gd = |r: usize, c: usize| g.get(r * 3 + c).copied().map_or(0.0, f64::from);
    // t[i][col] = sum_r G[i][r] g[r][col].
    let mut t = [[0.0f64; 3]; 6];
    for col in 0..3 {
        let v = g6(gd(0, col), gd(1, col), gd(2, col));
        for (row, &vi) in t.iter_mut().zip(&v) {
            row[col] = vi;
        }
    }
    let mut u = [0.0f32; NC];
    for (i, ti) in t.iter().enumerate() {
        let v = g6(ti[0], ti[1], ti[2]);
        for (j, &vj) in v.iter().enumerate() {
            u[i * 6 + j] = vj as f32;
        }
    }
    u
}

/// Output rows `[a, b)` of the stride-1 `conv` with the weights [`pack`]ed for `be` (a SIMD
/// backend) and `scratch` of `task_count` tasks of [`task_len`]. The caller checked the shapes
/// and rows (`conv3x3::check_rows`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn rows_packed(
    be: Kernels,
    par: &dyn Parallel,
    conv: &Conv3x3,
    packed: &[f32],
    input: &Slab,
    out: &mut SlabMut,
    act: Act,
    a: usize,
    b: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    if conv.stride != 1 || be.backend() == Backend::Scalar {
        return Err(internal("winograd4 needs stride 1 and a SIMD backend"));
    }
    if packed.len() < packed_len(conv.cin, conv.cout) {
        return Err(internal("winograd4 packed weights"));
    }
    let geo = Geometry::new(out.w, conv.cin, conv.cout, lanes(be), pack_rows(be));
    let slot = task_len(conv.cin, conv.cout, out.w);
    // Tasks own whole tile rows (each computed once).
    let n = task_count(par, b.div_ceil(4) - a / 4);
    if scratch.len() < n * slot {
        return Err(internal("winograd4 scratch smaller than scratch_len_algo"));
    }
    let shared = SharedRows::new(out);
    run_row_bands_aligned(par, n, &shared, a, b, 4, scratch, slot, &|slot, band| {
        task(be, conv, packed, input, band, act, &geo, slot)
    })
}

/// Whether `input` holds every input row tile row `ty` reads (those inside the map).
fn tile_row_held(input: &Slab, ty: usize) -> bool {
    let lo = (4 * ty).saturating_sub(1).min(input.h);
    let hi = (4 * ty + 5).min(input.h);
    input.holds(lo as isize, hi as isize)
}

/// One task: the tile rows covering its band, a chunk at a time; the band's rows in tile rows
/// the input slab does not fully hold by the scalar kernel.
#[allow(clippy::too_many_arguments)]
fn task(
    be: Kernels,
    conv: &Conv3x3,
    packed: &[f32],
    input: &Slab,
    band: &mut Band,
    act: Act,
    geo: &Geometry,
    slot: &mut [f32],
) -> Result<(), Error> {
    let (y0, y1) = band.range();
    if y0 >= y1 {
        return Ok(());
    }
    // The held tile rows form one run (the slab is one window of rows): [wa, wb).
    let (t0, t1) = (y0 / 4, y1.div_ceil(4));
    let wa = (t0..t1).find(|&ty| tile_row_held(input, ty)).unwrap_or(t1);
    let wb = (wa..t1).find(|&ty| !tile_row_held(input, ty)).unwrap_or(t1);
    if (wb..t1).any(|ty| tile_row_held(input, ty)) {
        return Err(internal("winograd4 tile rows"));
    }
    let (fa, fb) = if wa < wb { ((4 * wa).max(y0), (4 * wb).min(y1)) } else { (y1, y1) };
    if y0 < fa {
        super::scalar(conv, input, &mut band.sub(y0, fa), act)?;
    }
    if fb < y1 {
        super::scalar(conv, input, &mut band.sub(fb.max(y0), y1), act)?;
    }
    let (cin, cout) = (conv.cin, conv.cout);
    let (n_stage, n_v) = (STAGED_MAX * geo.staged, NC * geo.m_pad * cin);
    if slot.len() < n_stage + n_v + NC * geo.m_pad * cout {
        return Err(internal("winograd4 scratch"));
    }
    let (stage, rest) = slot.split_at_mut(n_stage);
    let (v, m) = rest.split_at_mut(n_v);
    let mb = pack_rows(be);
    let wcomp = cout.div_ceil(panel_cols(be)) * panel_cols(be) * cin;
    let mut ty = wa;
    while ty < wb {
        let rows = geo.rows.min(wb - ty);
        // Input transform, channel by channel: stage the chunk's input rows once, then each
        // tile row reads six of them.
        let top = 4 * ty as isize - 1;
        let staged_rows = 4 * rows + 2;
        for ci in 0..cin {
            for (k, dst) in stage.chunks_exact_mut(geo.staged).take(staged_rows).enumerate() {
                stage_row(input_row(input, ci, top + k as isize), dst, geo.phase);
            }
            for r in 0..rows {
                let row = |k: usize| stage.get((4 * r + k) * geo.staged..(4 * r + k + 1) * geo.staged).unwrap_or(&[]);
                let rs = [row(0), row(1), row(2), row(3), row(4), row(5)];
                wk::input(be, rs, geo.phase, geo.tiles_pad, v, r * geo.tiles_pad, geo.m_pad, ci, cin)?;
            }
        }
        let used = (rows * geo.tiles_pad).div_ceil(mb) * mb;
        for c in 0..NC {
            let vc = v.get(c * geo.m_pad * cin..(c + 1) * geo.m_pad * cin).ok_or(internal("winograd4 V"))?;
            let mc = m.get_mut(c * geo.m_pad * cout..(c + 1) * geo.m_pad * cout).ok_or(internal("winograd4 M"))?;
            let uc = packed.get(c * wcomp..(c + 1) * wcomp).ok_or(internal("winograd4 packed weights"))?;
            gemm_packed_x(be, vc, used, cin, uc, cout, mc, geo.m_pad)?;
        }
        // Output transform into the band's rows.
        for r in 0..rows {
            let ya = 4 * (ty + r);
            for co in 0..cout {
                let rows4 = band.row_group_mut::<4>(co, ya);
                if rows4.iter().all(|r| r.is_none()) {
                    continue;
                }
                let bias = conv.bias.and_then(|bias| bias.get(co).copied()).unwrap_or(0.0);
                let mc = m.get(co * geo.m_pad + r * geo.tiles_pad..).ok_or(internal("winograd4 M"))?;
                wk::output(be, mc, geo.m_pad * cout, geo.tiles_pad, bias, act, rows4, geo.ow)?;
            }
        }
        ty += rows;
    }
    Ok(())
}

/// Stages `src` (zeros for a missing row) zero padded by one column on the left and split by
/// padded column modulo 4: padded column `p` (input column `p - 1`) at `(p % 4) * phase + p / 4`.
fn stage_row(src: Option<&[f32]>, dst: &mut [f32], phase: usize) {
    let src = src.unwrap_or(&[]);
    let dst = dst.get_mut(..4 * phase).unwrap_or(&mut []);
    dst.iter_mut().for_each(|v| *v = 0.0);
    let (p0, rest) = dst.split_at_mut(phase.min(dst.len()));
    let (p1, rest) = rest.split_at_mut(phase.min(rest.len()));
    let (p2, p3) = rest.split_at_mut(phase.min(rest.len()));
    // Input columns 4j .. 4j + 4 are padded columns 4j + 1 .. 4j + 5: phases 1, 2, 3 at j and
    // phase 0 at j + 1.
    let p0 = p0.get_mut(1..).unwrap_or(&mut []);
    let quads = src.chunks_exact(4);
    let tail = quads.remainder();
    let n = quads.len();
    for ((((q, a), b), c), d) in quads.zip(p1.iter_mut()).zip(p2.iter_mut()).zip(p3.iter_mut()).zip(p0.iter_mut()) {
        (*a, *b, *c, *d) = (q[0], q[1], q[2], q[3]);
    }
    for (&v, ph) in tail.iter().zip([p1, p2, p3]) {
        if let Some(d) = ph.get_mut(n) {
            *d = v;
        }
    }
}
