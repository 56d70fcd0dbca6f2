//! Stride-1 3x3 convolution by Winograd's minimal filtering F(2x2, 3x3) (Lavin and Gray 2016):
//! each 2x2 block of output pixels comes from its 4x4 input tile with 16 multiplications per
//! (input, output) channel pair instead of 36, a 2.25x saving on the layers that dominate the
//! matcher (stride-1 3x3 convolutions are ~96 % of its 3x3 work).
//!
//! Per convolution the filters are transformed once, `U = G g G^T` (in f64, rounded once), into
//! 16 matrices in the column panels of the packed product. Per chunk of tile rows a task stages
//! each input row once, zero padded (split into even and odd columns in registers), transforms
//! every channel's 4x4 tiles into 16 matrices `V` (vectors along tiles, already in the packed
//! product's row blocks), runs the 16 products `M_c = V_c U_c` (`simd::gemm_packed_x`,
//! column-major so the tiles stay contiguous) and transforms `M` back, adding the bias and the
//! activation, straight into the output rows.
//!
//! Exactness: every output value is a fixed function of its tile's inputs and the weights (the
//! same lanes, the same order over channels), so results do not depend on bands, tasks or which
//! rows are asked for; a tile's top output row never reads its bottom input row and vice versa,
//! so a band starting or ending on an odd row needs no input row outside `conv.input_rows`. The
//! rounding differs from the direct kernels (`kernels::conv3x3`; the transforms add and subtract
//! inputs and products before summing), within the SIMD tolerance against the scalar reference.

use super::layer::Conv3x3;
use super::winograd_simd as wk;
use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::gemm::packed::{gemm_packed_x, pack_rows, panel_cols, PACK_M, PANEL_N};
use crate::kernels::simd::{lanes, LANES_MAX};
use crate::parallel::{run_row_bands, task_count, Band, Parallel, SharedRows};
use crate::tensor::{Slab, SlabMut};

/// Floats of the transformed weights for every backend.
pub(crate) fn packed_len(cin: usize, cout: usize) -> usize {
    16 * cout.div_ceil(PANEL_N) * PANEL_N * cin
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
    /// A staged (zero-padded) input row's length.
    staged: usize,
}

impl Geometry {
    fn new(ow: usize, cin: usize, cout: usize, lanes: usize, mb: usize) -> Geometry {
        let tiles_pad = tiles_pad(ow, lanes);
        let step = mb / gcd(tiles_pad, mb);
        let rows = (chunk_target(cin, cout) / tiles_pad).clamp(1, ROWS_MAX).div_ceil(step) * step;
        Geometry { ow, tiles_pad, rows, m_pad: rows * tiles_pad, staged: staged_len(tiles_pad) }
    }
}

/// Most tile rows per chunk before rounding to whole blocks (which adds at most 3: `mb / lanes`
/// is at most 4).
const ROWS_MAX: usize = 8;

/// Input rows staged per chunk, at most.
const STAGED_MAX: usize = 2 * (ROWS_MAX + 3) + 2;

/// A staged row: `[0, input row, 0...]` covering `2 * tiles_pad + 2 * LANES_MAX` columns.
fn staged_len(tiles_pad: usize) -> usize {
    2 * tiles_pad + 2 * LANES_MAX
}

/// Tiles of a tile row of output width `ow`, rounded up to `lanes`.
fn tiles_pad(ow: usize, lanes: usize) -> usize {
    ow.div_ceil(2).div_ceil(lanes).max(1) * lanes
}

/// Tiles per chunk aimed at: about 1 MB of `V` and `M`.
fn chunk_target(cin: usize, cout: usize) -> usize {
    (16384 / (cin + cout).max(1)).max(1)
}

/// Floats of one task's scratch for output width `ow` and every narrower one (workspaces are
/// sized for the widest image and used for narrower ones, and the chunk shape is not monotone
/// in the width): the largest need over the tile-row lengths up to `ow`'s.
fn task_len_upto(ow: usize, cin: usize, cout: usize, lanes: usize, mb: usize) -> usize {
    let top = tiles_pad(ow, lanes);
    (1..=top / lanes)
        .map(|k| {
            let g = Geometry::new(2 * k * lanes, cin, cout, lanes, mb);
            STAGED_MAX * g.staged + 16 * g.m_pad * (cin + cout)
        })
        .max()
        .unwrap_or(0)
}

pub(super) fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// The (lanes, packed block) pairs of the SIMD backends, for sizes that hold on every one.
pub(super) const SHAPES: [(usize, usize); 3] = [(16, PACK_M), (8, 16), (4, 16)];

/// Floats of one task's scratch for input width `w` (every backend).
pub(crate) fn task_len(cin: usize, cout: usize, w: usize) -> usize {
    SHAPES.iter().map(|&(l, mb)| task_len_upto(w, cin, cout, l, mb)).max().unwrap_or(0)
}

/// Transforms `conv`'s filters for backend `be` into `out` (at least [`packed_len`] floats):
/// component `c = 4i + j`, output channel `co`, input channel `ci` at
/// `c * np * cin + (co / nr) * cin * nr + ci * nr + co % nr` (`nr` = panel width, `np` = `cout`
/// rounded up to it; zero past `cout`).
pub(crate) fn pack(be: Kernels, conv: &Conv3x3, out: &mut [f32]) -> Result<(), Error> {
    pack_components(be, conv, out, transform_filter)
}

/// The packing of [`pack`] for `N` components per filter, `transform` giving a filter's
/// components (F(2x2): 16, F(4x4): 36, `winograd4::pack`).
pub(super) fn pack_components<const N: usize>(
    be: Kernels,
    conv: &Conv3x3,
    out: &mut [f32],
    transform: fn(&[f32]) -> [f32; N],
) -> Result<(), Error> {
    let (cin, cout) = (conv.cin, conv.cout);
    let nr = panel_cols(be);
    let np = cout.div_ceil(nr) * nr;
    let comp = np * cin;
    if conv.weight.len() != cout * cin * 9 || out.len() < N * comp || nr > PANEL_N {
        return Err(internal("winograd pack bounds"));
    }
    // A panel of `nr` output channels at a time, so that each component's lanes are written
    // contiguously (channels past `cout` zero).
    for (pi, panel_base) in (0..np).step_by(nr).enumerate() {
        for ci in 0..cin {
            let mut u = [[0.0f32; N]; PANEL_N];
            for (j, uj) in u.iter_mut().enumerate().take(nr) {
                let at = ((panel_base + j) * cin + ci) * 9;
                if let Some(g) = conv.weight.get(at..at + 9) {
                    *uj = transform(g);
                }
            }
            let at = pi * cin * nr + ci * nr;
            for c in 0..N {
                let dst = out.get_mut(c * comp + at..c * comp + at + nr).ok_or(internal("winograd pack"))?;
                for (d, uj) in dst.iter_mut().zip(&u) {
                    *d = uj[c];
                }
            }
        }
    }
    Ok(())
}

/// `G g G^T` with `G = [1 0 0; 1/2 1/2 1/2; 1/2 -1/2 1/2; 0 0 1]`, row-major 4x4.
fn transform_filter(g: &[f32]) -> [f32; 16] {
    let gd = |r: usize, c: usize| f64::from(g[r * 3 + c]);
    let apply = |a: f64, b: f64, c: f64| [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
    // Rows: t[i][col] = sum_r G[i][r] g[r][col].
    let mut t = [[0.0f64; 3]; 4];
    for col in 0..3 {
        let v = apply(gd(0, col), gd(1, col), gd(2, col));
        for (row, &vi) in t.iter_mut().zip(&v) {
            row[col] = vi;
        }
    }
    let mut u = [0.0f32; 16];
    for i in 0..4 {
        let v = apply(t[i][0], t[i][1], t[i][2]);
        for j in 0..4 {
            u[i * 4 + j] = v[j] as f32;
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
        return Err(internal("winograd needs stride 1 and a SIMD backend"));
    }
    if packed.len() < packed_len(conv.cin, conv.cout) {
        return Err(internal("winograd packed weights"));
    }
    let geo = Geometry::new(out.w, conv.cin, conv.cout, lanes(be), pack_rows(be));
    let slot = task_len(conv.cin, conv.cout, out.w);
    let n = task_count(par, b - a);
    if scratch.len() < n * slot {
        return Err(internal("winograd scratch smaller than scratch_len"));
    }
    let shared = SharedRows::new(out);
    run_row_bands(par, n, &shared, a, b, scratch, slot, &|slot, band| {
        task(be, conv, packed, input, band, act, &geo, slot)
    })
}

/// One task: the tile rows covering its band, a chunk at a time.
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
    let (cin, cout) = (conv.cin, conv.cout);
    let (stage, rest) = slot.split_at_mut(STAGED_MAX * geo.staged);
    let (v, rest) = rest.split_at_mut(16 * geo.m_pad * cin);
    let m = rest.get_mut(..16 * geo.m_pad * cout).ok_or(internal("winograd scratch"))?;
    let mb = pack_rows(be);
    let wcomp = cout.div_ceil(panel_cols(be)) * panel_cols(be) * cin;
    let (ty_end, mut ty) = (y1.div_ceil(2), y0 / 2);
    while ty < ty_end {
        let rows = geo.rows.min(ty_end - ty);
        // Input transform, channel by channel: stage the chunk's input rows once, then each
        // tile row reads four of them.
        let top = 2 * ty as isize - 1;
        let staged_rows = 2 * rows + 2;
        for ci in 0..cin {
            for (k, dst) in stage.chunks_exact_mut(geo.staged).take(staged_rows).enumerate() {
                stage_row(input_row(input, ci, top + k as isize), dst);
            }
            for r in 0..rows {
                let row = |k: usize| stage.get((2 * r + k) * geo.staged..(2 * r + k + 1) * geo.staged).unwrap_or(&[]);
                let (m0, rs) = (r * geo.tiles_pad, [row(0), row(1), row(2), row(3)]);
                wk::input(be, rs, geo.tiles_pad, v, m0, geo.m_pad, ci, cin)?;
            }
        }
        let used = (rows * geo.tiles_pad).div_ceil(mb) * mb;
        for c in 0..16 {
            let vc = &v[c * geo.m_pad * cin..(c + 1) * geo.m_pad * cin];
            let mc = &mut m[c * geo.m_pad * cout..(c + 1) * geo.m_pad * cout];
            let uc = packed.get(c * wcomp..(c + 1) * wcomp).ok_or(internal("winograd packed weights"))?;
            gemm_packed_x(be, vc, used, cin, uc, cout, mc, geo.m_pad)?;
        }
        // Output transform into the band's rows.
        for r in 0..rows {
            let ya = 2 * (ty + r);
            for co in 0..cout {
                let rows2 = band.row_pair_mut(co, ya);
                if rows2.iter().all(|r| r.is_none()) {
                    continue;
                }
                let bias = conv.bias.and_then(|bias| bias.get(co).copied()).unwrap_or(0.0);
                let mc = &m[co * geo.m_pad + r * geo.tiles_pad..];
                wk::output(be, mc, geo.m_pad * cout, geo.tiles_pad, bias, act, rows2, geo.ow)?;
            }
        }
        ty += rows;
    }
    Ok(())
}

/// Input row `y` of channel `ci`: `None` (zeros) outside the map or the rows `input` holds.
pub(super) fn input_row<'a>(input: &Slab<'a>, ci: usize, y: isize) -> Option<&'a [f32]> {
    if y < 0 || y as usize >= input.h {
        return None;
    }
    input.row(ci, y as usize)
}

/// `dst = [0, src..., 0...]` (zeros for a missing row).
fn stage_row(src: Option<&[f32]>, dst: &mut [f32]) {
    let n = src.map_or(0, |s| s.len().min(dst.len().saturating_sub(1)));
    if let (Some(src), Some(d)) = (src, dst.get_mut(1..1 + n)) {
        d.copy_from_slice(&src[..n]);
    }
    if let Some(first) = dst.first_mut() {
        *first = 0.0;
    }
    dst.iter_mut().skip(1 + n).for_each(|v| *v = 0.0);
}
