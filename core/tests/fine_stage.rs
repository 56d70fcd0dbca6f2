//! The sparse fine FPN pass against the dense one, on random weights and maps, for band patterns
//! the matches of a real pair rarely make (isolated bands, gaps of one band, the last band
//! alone), in f32 and int8, on every backend this host runs: every marked 1/2-resolution row has
//! the dense bits, and the work reported counts what was computed.

mod common;

use common::{Rng, Threads};
use matchgs_core::fine_preprocess::{self, FpnScratch, FpnWeights, Level, Work};
use matchgs_core::geometry::{ImageDims, BAND};
use matchgs_core::kernels::batchnorm::BatchNorm;
use matchgs_core::kernels::conv3x3::Conv3x3;
use matchgs_core::kernels::conv3x3_int8::QuantConv3x3;
use matchgs_core::kernels::linear_int8::QuantLinear;
use matchgs_core::{Backend, FineStage, Kernels, Parallel, Sequential};
use matchgs_weights::ModelConfig;

const C1: usize = 8;
const C2: usize = 16;
const D: usize = 24;

/// Weights of one level in f32 and symmetric per-output-channel int8.
struct LevelData {
    lateral: Vec<f32>,
    conv_a: Vec<f32>,
    conv_b: Vec<f32>,
    bn: [Vec<f32>; 4],
    q: [(Vec<i8>, Vec<f32>); 3],
}

fn quantize(w: &[f32], rows: usize) -> (Vec<i8>, Vec<f32>) {
    let k = w.len() / rows;
    let mut values = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(rows);
    for row in w.chunks_exact(k) {
        let s = row.iter().fold(0.0f32, |m, v| m.max(v.abs())) / 127.0;
        scales.push(s);
        values.extend(row.iter().map(|v| (v / s).round().clamp(-127.0, 127.0) as i8));
    }
    (values, scales)
}

impl LevelData {
    fn new(rng: &mut Rng, cskip: usize, cmid: usize) -> LevelData {
        let scaled = |rng: &mut Rng, n: usize, fan_in: usize| -> Vec<f32> {
            let s = 1.5 / (fan_in as f32).sqrt();
            rng.vec(n).into_iter().map(|v| v * s).collect()
        };
        let lateral = scaled(rng, cmid * cskip, cskip);
        let conv_a = scaled(rng, cmid * cmid * 9, cmid * 9);
        let conv_b = scaled(rng, cskip * cmid * 9, cmid * 9);
        let bn = [
            rng.vec(cmid).iter().map(|v| 1.0 + 0.2 * v).collect(),
            rng.vec(cmid).iter().map(|v| 0.1 * v).collect(),
            rng.vec(cmid).iter().map(|v| 0.1 * v).collect(),
            rng.vec(cmid).iter().map(|v| 1.0 + 0.5 * v.abs()).collect(),
        ];
        let q = [quantize(&lateral, cmid), quantize(&conv_a, cmid), quantize(&conv_b, cskip)];
        LevelData { lateral, conv_a, conv_b, bn, q }
    }

    fn level<'a>(&'a self, cskip: usize, cmid: usize, int8: bool) -> Level<'a> {
        let conv_a = Conv3x3 { weight: &self.conv_a, bias: None, cin: cmid, cout: cmid, stride: 1 };
        let conv_b = Conv3x3 { weight: &self.conv_b, bias: None, cin: cmid, cout: cskip, stride: 1 };
        let q = |k: usize, conv: Conv3x3<'a>| -> Option<QuantConv3x3<'a>> {
            let (values, scales) = (&self.q[k].0[..], &self.q[k].1[..]);
            int8.then_some(QuantConv3x3 { conv, values, scales, diag: None })
        };
        Level {
            lateral: &self.lateral,
            lateral_q: int8.then(|| QuantLinear { values: &self.q[0].0, scales: &self.q[0].1, n: cmid, k: cskip }),
            conv_a,
            conv_a_q: q(1, conv_a),
            bn: BatchNorm { weight: &self.bn[0], bias: &self.bn[1], mean: &self.bn[2], var: &self.bn[3] },
            conv_b,
            conv_b_q: q(2, conv_b),
        }
    }
}

struct Inputs {
    config: ModelConfig,
    dims: ImageDims,
    tokens: Vec<f32>,
    x2: Vec<f32>,
    x1: Vec<f32>,
    layer3: Vec<f32>,
    layer3_q: (Vec<i8>, Vec<f32>),
    level2: LevelData,
    level1: LevelData,
}

fn inputs(h: usize, w: usize) -> Inputs {
    let mut rng = Rng(22);
    let config =
        ModelConfig { backbone_widths: [C1 as u32, C1 as u32, C2 as u32, D as u32], ..ModelConfig::released_eloftr() };
    let dims = ImageDims::new(h, w, config.agg_size0 as usize);
    let layer3: Vec<f32> = rng.vec(D * D).iter().map(|v| v / (D as f32).sqrt()).collect();
    // Magnitudes that fall with the row, so that an int8 call's activation range is set by its
    // first rows and a call starting at another row than the dense one gives other bits.
    let falling = |rng: &mut Rng, c: usize, h: usize, w: usize| -> Vec<f32> {
        let v = rng.vec(c * h * w);
        v.iter().enumerate().map(|(i, x)| x * 1.15f32.powi((h - i / w % h) as i32)).collect()
    };
    Inputs {
        tokens: rng.vec(D * dims.l),
        x2: falling(&mut rng, C2, dims.h4, dims.w4),
        x1: falling(&mut rng, C1, dims.h2, dims.w2),
        layer3_q: quantize(&layer3, D),
        layer3,
        level2: LevelData::new(&mut rng, C2, D),
        level1: LevelData::new(&mut rng, C1, C2),
        config,
        dims,
    }
}

/// Runs the FPN on copies of the backbone maps with the marks `need1` (`None`: dense); returns
/// the 1/2 output and the work.
fn fpn(be: Kernels, par: &dyn Parallel, inp: &Inputs, int8: bool, need1: Option<&[u8]>) -> (Vec<f32>, Work) {
    let fw = FpnWeights {
        layer3_outconv: &inp.layer3,
        layer3_outconv_q: int8.then(|| QuantLinear { values: &inp.layer3_q.0, scales: &inp.layer3_q.1, n: D, k: D }),
        level2: inp.level2.level(C2, D, int8),
        level1: inp.level1.level(C1, C2, int8),
    };
    let sizes = fine_preprocess::plan(&inp.config, &[inp.dims, inp.dims], par.tasks()).expect("plan");
    let f = |n: usize| vec![0.0f32; n];
    let (mut lateral, mut line_in, mut line_mid) = (f(sizes.lateral), f(sizes.line_in), f(sizes.line_mid));
    let (mut conv, mut pack, mut int8_s) = (f(sizes.conv), f(sizes.pack), f(sizes.int8));
    let mut marks1 = vec![0u8; sizes.need1];
    let mut marks2 = vec![0u8; sizes.need2];
    if let Some(n) = need1 {
        marks1[..n.len()].copy_from_slice(n);
    }
    let s = FpnScratch {
        lateral: &mut lateral,
        line_in: &mut line_in,
        line_mid: &mut line_mid,
        conv: &mut conv,
        pack: &mut pack,
        int8: &mut int8_s,
        need1: &mut marks1,
        need2: &mut marks2,
    };
    let (mut x2, mut x1) = (inp.x2.clone(), inp.x1.clone());
    let stage = if need1.is_some() { FineStage::Sparse } else { FineStage::Dense };
    let work = fine_preprocess::run(be, par, &fw, &inp.config, &inp.dims, &inp.tokens, &mut x2, &mut x1, stage, s)
        .expect("fpn");
    (x1, work)
}

#[test]
fn sparse_rows_have_the_dense_bits() {
    // Six bands at 1/2 resolution, three at 1/4.
    let inp = inputs(12 * BAND, 64);
    let (h2, w2) = (inp.dims.h2, inp.dims.w2);
    let bands = h2.div_ceil(BAND);
    assert_eq!(bands, 6);
    // Bit b marks one row of band b.
    let patterns: [u32; 14] = [
        0, 0b1, 0b10, 0b100, 0b1000, 0b100000, 0b100100, 0b010010, 0b101010, 0b010101, 0b100001, 0b110011, 0b001100,
        0b111111,
    ];
    let mut failures = Vec::new();
    let mut kernels: Vec<Kernels> = Backend::ALL.into_iter().filter(|b| b.is_supported()).map(Kernels::new).collect();
    let plain: Vec<Kernels> =
        kernels.iter().map(|k| k.with_plain_avx2_int8()).filter(|k| !kernels.contains(k)).collect();
    kernels.extend(plain);
    for be in kernels {
        let backend = be.backend();
        for int8 in [false, true] {
            for (par, tasks) in [(&Sequential as &dyn Parallel, 1), (&Threads(2), 2)] {
                let (dense, full) = fpn(be, par, &inp, int8, None);
                assert_eq!(full.computed, full.dense, "a dense pass computes the dense work");
                for (k, &p) in patterns.iter().enumerate() {
                    let mut need = vec![0u8; h2];
                    for b in (0..bands).filter(|b| p >> b & 1 == 1) {
                        need[(b * BAND + (3 * k + 5 * b) % BAND).min(h2 - 1)] = 1;
                    }
                    let (sparse, work) = fpn(be, par, &inp, int8, Some(&need));
                    let label = format!("{} ({be:?}) int8 {int8} tasks {tasks} pattern {p:06b}", backend.name());
                    assert_eq!(work.dense, full.dense, "{label}");
                    if p != 0b111111 && work.computed >= work.dense {
                        failures.push(format!("{label}: computed {} of {}", work.computed, work.dense));
                    }
                    for y in (0..h2).filter(|&y| need[y] == 1) {
                        let differ = (0..C1)
                            .flat_map(|c| (0..w2).map(move |x| (c * h2 + y) * w2 + x))
                            .filter(|&i| sparse[i].to_bits() != dense[i].to_bits())
                            .count();
                        if differ > 0 {
                            failures.push(format!("{label}: row {y}: {differ} values differ"));
                        }
                    }
                }
            }
        }
    }
    assert!(failures.is_empty(), "sparse FPN failures:\n{}", failures.join("\n"));
}

#[test]
fn marks_cover_both_taps_and_the_level_inputs() {
    // Full-resolution rows 0..8 read 1/2 rows 0..=4 (row 7 interpolates rows 3 and 4).
    let mut need1 = vec![0u8; 32];
    fine_preprocess::mark_rows(&mut need1, 0, 8, 32);
    assert_eq!(&need1[..6], &[1, 1, 1, 1, 1, 0]);
    // The last row clamps: full row 63 of a 32-row map reads row 31 only.
    let mut last = vec![0u8; 32];
    fine_preprocess::mark_rows(&mut last, 63, 64, 32);
    assert_eq!(last.iter().filter(|&&v| v == 1).count(), 1);
    assert_eq!(last[31], 1);
    // A mark in the 1/2 level's first band reaches the 1/4 rows its input reads: the first
    // convolution computes rows 0 .. BAND + 4 (whole 4-row Winograd tiles), so the input is rows
    // 0 .. BAND + 5, which read 1/4 rows 0 ..= (BAND + 4) / 2, and not the 1/4 level's far rows.
    let (h2, h4) = (4 * BAND, 2 * BAND);
    let mut need1 = vec![0u8; h2];
    need1[3] = 1;
    let mut need2 = vec![1u8; h4];
    fine_preprocess::mark_level_inputs(&need1, h2, &mut need2, h4);
    let marked: Vec<usize> = (0..h4).filter(|&y| need2[y] == 1).collect();
    assert_eq!(marked.first(), Some(&0));
    assert_eq!(marked.last(), Some(&((BAND + 4) / 2)));
    assert_eq!(marked.len(), (BAND + 4) / 2 + 1);
}
