//! Shared helpers of the MatchGS benches (`benches/benches/*.rs`) and the comparison script
//! (`benches/compare/`): the core's FMA peak, the kernel backends to compare, the released model
//! with seeded random weights, test images, and analytic FLOP counts of a pair.
//!
//! Everything that depends on the kernel API as it evolves (which [`Backend`]s exist, which
//! weight precisions and thread counts the model runs) is confined here and at the top of each
//! bench file, so that new variants are added by listing them.

use std::time::{Duration, Instant};

use matchgs_convert::random::{options_for, training_form};
use matchgs_convert::{convert_eloftr, to_mgw, ConvertOptions, TargetDtype};
use matchgs_core::{Backend, Inspector, Kernels, Phase};
use matchgs_weights::{AlignedVec, ModelConfig};

// ---------------------------------------------------------------------------------------------
// Environment
// ---------------------------------------------------------------------------------------------

/// `name` parsed, or `default` when unset or unparsable.
pub fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.trim().parse().ok()).unwrap_or(default)
}

/// Parses `"WxH"` (e.g. `640x480`) into `(width, height)`.
pub fn parse_size(s: &str) -> Option<(usize, usize)> {
    let (w, h) = s.trim().to_ascii_lowercase().split_once('x').map(|(a, b)| (a.to_string(), b.to_string()))?;
    Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
}

/// [`parse_size`], kept only when both sides are multiples of 32 (at least 32): the sizes the
/// models take.
pub fn parse_model_size(s: &str) -> Option<(usize, usize)> {
    parse_size(s).filter(|&(w, h)| w >= 32 && h >= 32 && w % 32 == 0 && h % 32 == 0)
}

/// The end-to-end image size: `MATCHGS_BENCH_SIZE=WxH` (default 640x480, the size).
/// Sides must be multiples of 32.
pub fn bench_size() -> (usize, usize) {
    let s = std::env::var("MATCHGS_BENCH_SIZE").unwrap_or_else(|_| "640x480".into());
    match parse_model_size(&s) {
        Some(size) => size,
        None => panic!("MATCHGS_BENCH_SIZE={s:?}: expected WxH with sides multiples of 32 (e.g. 320x224)"),
    }
}

/// Seconds from an environment variable, as a [`Duration`].
pub fn env_secs(name: &str, default: f64) -> Duration {
    Duration::from_secs_f64(env_or(name, default).max(0.001))
}

// ---------------------------------------------------------------------------------------------
// Backends
// ---------------------------------------------------------------------------------------------

/// Name of a backend as `MATCHGS_KERNELS` spells it (`scalar`, `avx2`, `avx512`, `neon`), as
/// printed and as matched by `MATCHGS_BENCH_BACKENDS`.
pub fn backend_name(be: Kernels) -> String {
    be.name().to_string()
}

/// The kernels to bench side by side: those of every [`Backend`] this CPU supports, scalar first
/// and best last, optionally filtered by `MATCHGS_BENCH_BACKENDS=scalar,avx512` (comma-separated names of
/// [`backend_name`], case-insensitive).
///
/// ADAPT HERE if the `Backend` API changes (this is the only place that enumerates backends).
pub fn backends() -> Vec<Kernels> {
    let mut v: Vec<Kernels> = Backend::ALL.into_iter().filter(|b| b.is_supported()).map(Kernels::new).collect();
    if !v.contains(&Kernels::SCALAR) {
        v.insert(0, Kernels::SCALAR);
    }
    if let Ok(filter) = std::env::var("MATCHGS_BENCH_BACKENDS") {
        let want: Vec<String> =
            filter.split(',').map(|s| s.trim().to_ascii_lowercase()).filter(|s| !s.is_empty()).collect();
        v.retain(|&be| want.iter().any(|w| *w == backend_name(be)));
    }
    v
}

// ---------------------------------------------------------------------------------------------
// FMA peak
// ---------------------------------------------------------------------------------------------

/// The single-core f32 FMA peak of this host.
///
/// `peak [GFLOP/s] = lanes x 2 (an FMA is two flops) x FMA ports x clock [GHz]`, with
/// * `lanes`: f32 lanes of the widest FMA vector the core has (detected at run time):
///   AVX-512F 16, AVX2+FMA 8, aarch64 NEON 4; 1 (scalar, one op per cycle) otherwise;
/// * `ports`: FMA units of that width per core, `MATCHGS_FMA_PORTS` (default 2: Intel server
///   cores since Skylake-SP Gold/Platinum, Ice Lake-SP and Sapphire Rapids issue two 512-bit
///   FMAs per cycle, Haswell and later two 256-bit; a Xeon Silver/Bronze of the Skylake or
///   Cascade Lake generation has one 512-bit unit, Zen 4 splits a 512-bit FMA over its two 256-bit
///   units: set 1 there);
/// * `clock`: `MATCHGS_CPU_MHZ`, else the largest `cpu MHz` of `/proc/cpuinfo` (on a VM the
///   nominal clock; turbo can be higher, so fractions may be slightly optimistic), else
///   `cpufreq/cpuinfo_max_freq`.
#[derive(Clone, Debug)]
pub struct Peak {
    pub isa: &'static str,
    pub lanes: u32,
    pub ports: u32,
    pub mhz: f64,
    pub mhz_source: &'static str,
    pub cpu_model: String,
}

impl Peak {
    /// GFLOP/s of one core.
    pub fn gflops(&self) -> f64 {
        self.lanes as f64 * 2.0 * self.ports as f64 * self.mhz / 1000.0
    }

    /// One line describing the formula with this host's numbers.
    pub fn describe(&self) -> String {
        format!(
            "core f32 FMA peak {:.1} GFLOP/s = {} lanes ({}) x 2 flops x {} FMA ports x {:.0} MHz ({}); CPU: {}",
            self.gflops(),
            self.lanes,
            self.isa,
            self.ports,
            self.mhz,
            self.mhz_source,
            self.cpu_model
        )
    }
}

fn widest_fma() -> (&'static str, u32) {
    #[cfg(target_arch = "x86_64")]
    {
        if Backend::Avx512.is_supported() {
            return ("AVX-512F", 16);
        }
        if Backend::Avx2Fma.is_supported() {
            return ("AVX2+FMA", 8);
        }
        ("x86-64 without FMA", 1)
    }
    #[cfg(target_arch = "aarch64")]
    {
        ("NEON", 4)
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        ("scalar", 1)
    }
}

fn cpuinfo() -> String {
    std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default()
}

/// `model name` (x86) or `CPU part`/`Hardware` (arm) of `/proc/cpuinfo`.
pub fn cpu_model() -> String {
    let info = cpuinfo();
    for key in ["model name", "Hardware", "CPU part"] {
        if let Some(v) =
            info.lines().find(|l| l.starts_with(key)).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim())
        {
            return v.to_string();
        }
    }
    "unknown CPU".into()
}

/// Detects the core's peak (see [`Peak`]).
pub fn core_peak() -> Peak {
    let (isa, lanes) = widest_fma();
    let ports = env_or("MATCHGS_FMA_PORTS", 2u32).max(1);
    let (mhz, mhz_source) = if let Some(m) = std::env::var("MATCHGS_CPU_MHZ").ok().and_then(|v| v.parse::<f64>().ok()) {
        (m, "MATCHGS_CPU_MHZ")
    } else {
        let max = cpuinfo()
            .lines()
            .filter(|l| l.starts_with("cpu MHz"))
            .filter_map(|l| l.split_once(':').and_then(|(_, v)| v.trim().parse::<f64>().ok()))
            .fold(0.0f64, f64::max);
        if max > 0.0 {
            (max, "/proc/cpuinfo cpu MHz")
        } else {
            let khz = std::fs::read_to_string("/sys/devices/system/cpu/cpu0/cpufreq/cpuinfo_max_freq")
                .ok()
                .and_then(|v| v.trim().parse::<f64>().ok())
                .unwrap_or(0.0);
            if khz > 0.0 {
                (khz / 1000.0, "cpufreq cpuinfo_max_freq")
            } else {
                (1000.0, "unknown, 1000 assumed; set MATCHGS_CPU_MHZ")
            }
        }
    };
    Peak { isa, lanes, ports, mhz, mhz_source, cpu_model: cpu_model() }
}

/// Number of online CPUs.
pub fn cores() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// The 1-minute load average (the machine may be shared: timings depend on the neighbours).
pub fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

// ---------------------------------------------------------------------------------------------
// Models and images
// ---------------------------------------------------------------------------------------------

/// The released EfficientLoFTR architecture.
pub fn released_config() -> ModelConfig {
    ModelConfig::released_eloftr()
}

/// A `.mgw` of `config` with seeded random training-form weights (fused by the converter, like
/// `matchgs convert` does for a real checkpoint), in `dtype`.
pub fn random_model(config: &ModelConfig, seed: u64, dtype: TargetDtype) -> Result<AlignedVec, String> {
    let dict = training_form(config, seed, "");
    let conv = convert_eloftr(&dict, &options_for(config)).map_err(|e| format!("convert: {e:?}"))?;
    let bytes = to_mgw(&conv, dtype).map_err(|e| format!("to_mgw: {e:?}"))?;
    Ok(AlignedVec::from_bytes(&bytes))
}

/// The weights of the end-to-end bench in `dtype`, with a description of where they came from:
/// `MATCHGS_BENCH_SAFETENSORS=weights.safetensors` (an upstream state dict, e.g. the seeded,
/// BN-calibrated and conditioned reference model that `benches/compare/compare.py
/// --prepare-only` writes), converted with the defaults of `matchgs convert`; otherwise
/// [`random_model`] of the released architecture with `seed`.
///
/// The Rust seeded weights are not conditioned like the Python reference models: their coarse
/// features are far less distinctive, which makes the coarse matching slower than on a real
/// model (many rows take the tie path) and leaves few matches above the threshold.
pub fn bench_model(seed: u64, dtype: TargetDtype) -> Result<(AlignedVec, String), String> {
    match std::env::var("MATCHGS_BENCH_SAFETENSORS") {
        Ok(path) => {
            let bytes = std::fs::read(&path).map_err(|e| format!("{path}: {e}"))?;
            let dict = matchgs_convert::safetensors_import::import(&bytes).map_err(|e| format!("{path}: {e}"))?;
            let conv = convert_eloftr(&dict, &ConvertOptions::default()).map_err(|e| format!("{path}: {e:?}"))?;
            let mgw = to_mgw(&conv, dtype).map_err(|e| format!("to_mgw: {e:?}"))?;
            Ok((AlignedVec::from_bytes(&mgw), format!("{path} (converted like `matchgs convert`)")))
        }
        Err(_) => Ok((
            random_model(&released_config(), seed, dtype)?,
            format!("seeded random released architecture (matchgs_weights random::training_form, seed {seed})"),
        )),
    }
}

/// Short name of a weight precision.
pub fn dtype_name(d: TargetDtype) -> &'static str {
    match d {
        TargetDtype::F32 => "f32",
        TargetDtype::F16 => "f16",
        TargetDtype::Int8 => "int8",
    }
}

/// A textured grayscale image (smooth blobs and stripes); `shift` moves the content left by that
/// many pixels, so `(image(w, h, 0), image(w, h, 8))` is a pair with a known translation.
pub fn synthetic_image(w: usize, h: usize, shift: usize) -> Vec<u8> {
    let mut v = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = ((x + shift) as f32, y as f32);
            let t = (fx * 0.21).sin() * (fy * 0.17).cos() + ((fx + 2.0 * fy) * 0.05).sin() + ((fx * fy) * 0.002).cos();
            v[y * w + x] = ((t + 3.0) * 42.0).clamp(0.0, 255.0) as u8;
        }
    }
    v
}

/// The image pair of the end-to-end bench, both `w x h`: `MATCHGS_BENCH_IMAGES=a.png,b.png`
/// (decoded to grayscale and resized like `matchgs match` does), else [`synthetic_image`] with a
/// shift of 8 pixels.
pub fn bench_pair(w: usize, h: usize) -> Result<(Vec<u8>, Vec<u8>, String), String> {
    match std::env::var("MATCHGS_BENCH_IMAGES") {
        Ok(list) => {
            let paths: Vec<&str> = list.split(',').map(str::trim).collect();
            if paths.len() != 2 {
                return Err(format!("MATCHGS_BENCH_IMAGES={list:?}: expected two comma-separated paths"));
            }
            let load = |p: &str| -> Result<Vec<u8>, String> {
                let g = matchgs::image_io::load_gray(std::path::Path::new(p))?;
                Ok(matchgs::image_io::resize(&g, w, h).pixels)
            };
            Ok((load(paths[0])?, load(paths[1])?, format!("{} / {}", paths[0], paths[1])))
        }
        Err(_) => Ok((synthetic_image(w, h, 0), synthetic_image(w, h, 8), "synthetic texture, shift 8 px".into())),
    }
}

/// An [`Inspector`] that adds up, for one call, the seconds of each of its `phases` (from the
/// previous `phase_done`, or its start) and the fine FPN's multiply-adds (computed, dense).
pub struct PhaseClock<const N: usize> {
    phases: [Phase; N],
    last: Instant,
    pub secs: [f64; N],
    pub fpn: (u64, u64),
}

impl<const N: usize> PhaseClock<N> {
    /// A clock started now.
    pub fn start(phases: [Phase; N]) -> PhaseClock<N> {
        PhaseClock { phases, last: Instant::now(), secs: [0.0; N], fpn: (0, 0) }
    }
}

impl<const N: usize> Inspector for PhaseClock<N> {
    fn fine_fpn_work(&mut self, _image: usize, computed: u64, dense: u64) {
        self.fpn = (self.fpn.0 + computed, self.fpn.1 + dense);
    }
    fn phase_done(&mut self, phase: Phase) {
        let now = Instant::now();
        if let Some(k) = self.phases.iter().position(|p| *p == phase) {
            self.secs[k] += now.duration_since(self.last).as_secs_f64();
        }
        self.last = now;
    }
}

/// The photograph the stream bench's trajectory moves over (skimage's astronaut, 640x480 gray,
/// one of the LoFTR parity fixtures).
pub const TRAJECTORY_PHOTO: &str = "fixtures/loftr/loftr_small_a_astronaut_640x480/image0.png";

/// The camera of frame `k` of `n` in [`trajectory_frames`]: `(zoom, roll in radians, x and y
/// shift in source pixels)`. A slow loop (one period over the sequence, the roll at 1.5
/// periods), about 2.5 px of shift a frame at 100 frames; at zoom >= 1.25 every frame stays
/// inside the 640x480 photo.
pub fn trajectory_camera(k: usize, n: usize) -> (f32, f32, f32, f32) {
    let t = core::f32::consts::TAU * k as f32 / n.max(1) as f32;
    (1.3 + 0.05 * t.sin(), 0.035 * (1.5 * t).sin(), 40.0 * t.sin(), 25.0 * (1.0 - t.cos()) - 12.5)
}

/// A real-photo frame sequence of `n` frames of `w x h`: [`TRAJECTORY_PHOTO`] seen through the
/// moving camera of [`trajectory_camera`] (bilinear, half-pixel centres), so consecutive frames
/// differ by a small similarity, as a slowly panning, rolling and zooming robot camera's do.
/// `MATCHGS_BENCH_FRAMES=DIR` takes the images of DIR instead (sorted by name, decoded to gray
/// and resized like `matchgs track` does, the first `n` of them). Also returns a description.
pub fn trajectory_frames(w: usize, h: usize, n: usize) -> Result<(Vec<Vec<u8>>, String), String> {
    if let Ok(dir) = std::env::var("MATCHGS_BENCH_FRAMES") {
        let mut paths = matchgs::image_io::images_in(std::path::Path::new(&dir))
            .map_err(|e| format!("MATCHGS_BENCH_FRAMES: {e}"))?;
        paths.truncate(n);
        if paths.len() < 2 {
            return Err(format!("MATCHGS_BENCH_FRAMES={dir}: fewer than two images"));
        }
        let frames = paths
            .iter()
            .map(|p| Ok(matchgs::image_io::resize(&matchgs::image_io::load_gray(p)?, w, h).pixels))
            .collect::<Result<Vec<_>, String>>()?;
        return Ok((frames, format!("{} images of {dir}", paths.len())));
    }
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(TRAJECTORY_PHOTO);
    let src = matchgs::image_io::load_gray(&path)?;
    let (sw, sh) = (src.width as f32, src.height as f32);
    let at = |x: isize, y: isize| -> f32 {
        let x = x.clamp(0, src.width as isize - 1) as usize;
        let y = y.clamp(0, src.height as isize - 1) as usize;
        f32::from(src.pixels[y * src.width + x])
    };
    let frames = (0..n)
        .map(|k| {
            let (zoom, roll, dx, dy) = trajectory_camera(k, n);
            let (c, s) = (roll.cos() / zoom, roll.sin() / zoom);
            let mut v = vec![0u8; w * h];
            for y in 0..h {
                for x in 0..w {
                    // Frame pixel centre -> the 640x480 canvas -> about the photo's centre.
                    let u = (x as f32 + 0.5) * sw / w as f32 - 0.5 * sw;
                    let q = (y as f32 + 0.5) * sh / h as f32 - 0.5 * sh;
                    let px = c * u - s * q + 0.5 * sw + dx - 0.5;
                    let py = s * u + c * q + 0.5 * sh + dy - 0.5;
                    let (fx, fy) = (px.floor(), py.floor());
                    let (ax, ay) = (px - fx, py - fy);
                    let (ix, iy) = (fx as isize, fy as isize);
                    let top = at(ix, iy) * (1.0 - ax) + at(ix + 1, iy) * ax;
                    let bottom = at(ix, iy + 1) * (1.0 - ax) + at(ix + 1, iy + 1) * ax;
                    v[y * w + x] = (top * (1.0 - ay) + bottom * ay).round().clamp(0.0, 255.0) as u8;
                }
            }
            v
        })
        .collect();
    Ok((frames, format!("{n} frames of a camera loop over {TRAJECTORY_PHOTO}")))
}

// ---------------------------------------------------------------------------------------------
// Analytic work of a pair (docs/research/eloftr-reference.md §4; MACs, FLOPs = 2 x MAC)
// ---------------------------------------------------------------------------------------------

/// FLOPs of each phase of one pair of `w x h` images (deploy form).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PairFlops {
    pub backbone: f64,
    pub transformer: f64,
    /// The MatchGS patch head (0 without one).
    pub head: f64,
    pub coarse_matching: f64,
    pub fine_fpn: f64,
    /// Depends on the match count `M` given to [`pair_flops`].
    pub fine_matching: f64,
}

impl PairFlops {
    /// Everything except the fine matching (which depends on the match count).
    pub fn dense(&self) -> f64 {
        self.backbone + self.transformer + self.head + self.coarse_matching + self.fine_fpn
    }
    pub fn total(&self) -> f64 {
        self.dense() + self.fine_matching
    }
}

/// Analytic FLOPs of one pair of `w x h` images with `matches` fine matches. Counts the
/// multiply-adds of convolutions and matrix products (the ~99 % that matters); norms, softmax,
/// exp and elementwise work are not counted. At 640x480 with M = 3000 this gives the reference's
/// ~436 GFLOP.
pub fn pair_flops(cfg: &ModelConfig, w: usize, h: usize, matches: usize) -> PairFlops {
    let wd = cfg.backbone_widths.map(|v| v as f64);
    let blocks = cfg.backbone_blocks;
    let (h, w) = (h as f64, w as f64);
    // Output pixels of each stage: layer0 1/2, layer1 1/2, layer2 1/4, layer3 1/8.
    let px = [h * w / 4.0, h * w / 4.0, h * w / 16.0, h * w / 64.0];
    let mut bb = 0.0;
    let mut cin = 1.0;
    for s in 0..4 {
        for b in 0..blocks[s] as usize {
            let ci = if b == 0 { cin } else { wd[s] };
            bb += 9.0 * ci * wd[s] * px[s];
        }
        cin = wd[s];
    }
    let d = cfg.d_model as f64;
    let hid = cfg.mlp_hidden as f64;
    let l = px[3];
    let a = (cfg.agg_size0 as f64).powi(2);
    let la = l / a;
    // Per layer call: MLP (2d -> hidden -> d) on every token; q/k/v projections, QK^T, AV and
    // merge on the aggregated tokens; the depthwise aggregation; the bilinear x4 upsample.
    let call = l * (2.0 * d * hid + hid * d) + 3.0 * la * d * d + 2.0 * la * la * d + la * d * d + l * d + 4.0 * l * d;
    let tr = call * cfg.layer_count as f64 * 2.0;
    // Head per image: transform d -> t, 3x3 conv t -> e, projection e -> q; the joint
    // similarity adds a q-dimensional product to the d-dimensional one.
    let (hd, hq) = cfg.head.map_or((0.0, 0.0), |hc| {
        let (t, e, q) = (hc.transformed_dim as f64, hc.hidden_dim as f64, hc.embed_dim as f64);
        (l * (d * t + 9.0 * t * e + e * q), q)
    });
    let cm = l * l * (d + hq);
    let (c1, c2) = (wd[1], wd[2]);
    let fpn = 9.0 * (d * d + d * c2) * px[2]
        + 9.0 * (c2 * c2 + c2 * c1) * px[1]
        + d * d * l
        + c2 * d * px[2]
        + c1 * c2 * px[1];
    let ww = (cfg.fine_window as f64).powi(2);
    let ww2 = (cfg.fine_window as f64 + 2.0).powi(2);
    let fm = matches as f64 * (ww * ww2 * (c1 - cfg.regress_slice_dim as f64) + 72.0);
    PairFlops {
        backbone: 2.0 * 2.0 * bb,
        transformer: 2.0 * tr,
        head: 2.0 * 2.0 * hd,
        coarse_matching: 2.0 * cm,
        fine_fpn: 2.0 * 2.0 * fpn,
        fine_matching: 2.0 * fm,
    }
}

/// Median of `v` (NaN for an empty slice).
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_640x480_is_about_436_gflop() {
        let f = pair_flops(&released_config(), 640, 480, 3000);
        // docs/research/eloftr-reference.md §4: backbone 107.7, transformer 32.3, coarse 5.90, FPN 71.1,
        // fine 1.08 GMAC (M = 3000); total ~218 GMAC.
        let gmac = |x: f64| x / 2e9;
        assert!((gmac(f.backbone) - 107.7).abs() < 0.2, "{}", gmac(f.backbone));
        assert!((gmac(f.transformer) - 32.3).abs() < 0.2, "{}", gmac(f.transformer));
        assert!((gmac(f.coarse_matching) - 5.90).abs() < 0.01, "{}", gmac(f.coarse_matching));
        assert!((gmac(f.fine_fpn) - 71.1).abs() < 0.2, "{}", gmac(f.fine_fpn));
        assert!((gmac(f.fine_matching) - 1.08).abs() < 0.01, "{}", gmac(f.fine_matching));
        assert!((f.total() / 1e9 - 436.0).abs() < 2.0, "{}", f.total() / 1e9);
    }

    #[test]
    fn patch_head_flops_match_the_torch_count() {
        // The default model's head (192 -> 3x3 128 -> 128 on d_model 128): torch's FlopCounter
        // gives 5.03 GFLOP for the head of a 640x480 pair (models/README.md).
        let mut cfg = released_config();
        cfg.d_model = 128;
        cfg.head = Some(matchgs_weights::HeadConfig { transformed_dim: 192, hidden_dim: 128, embed_dim: 128, d2: 128 });
        let f = pair_flops(&cfg, 640, 480, 0);
        assert!((f.head / 1e9 - 5.03).abs() < 0.01, "{}", f.head / 1e9);
        cfg.head = None;
        assert_eq!(pair_flops(&cfg, 640, 480, 0).head, 0.0);
    }

    #[test]
    fn sizes_parse() {
        assert_eq!(parse_size("320x240"), Some((320, 240)));
        assert_eq!(parse_size(" 640X480 "), Some((640, 480)));
        assert_eq!(parse_size("640"), None);
    }

    #[test]
    fn scalar_is_always_benched() {
        if std::env::var("MATCHGS_BENCH_BACKENDS").is_err() {
            assert!(backends().contains(&Kernels::SCALAR));
        }
    }
}
