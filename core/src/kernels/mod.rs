//! Numerical kernels, one module per family.
//!
//! Every kernel has a public entry point that takes a [`Backend`] and dispatches to an
//! implementation: the portable scalar reference (written so that the compiler can auto-vectorise
//! its inner loops) or a SIMD variant (AVX2+FMA, AVX-512F, NEON; docs/architecture.md §4). The scalar
//! implementations fix the accumulation order, so results do not depend on how work is split;
//! each SIMD variant fixes its own order (per output: FMA chains in a fixed lane pattern, then a
//! fixed reduction tree), so its results do not depend on blocking, row bands or thread splits
//! either, and differ from the scalar twin only by rounding (tests in `core/tests/simd_*.rs`).
//!
//! The SIMD code is one generic body per kernel over the `simd::Simd` trait, instantiated in
//! thin `#[target_feature]` entry points per instruction set (the `matrixmultiply` pattern); all
//! `unsafe` lives in `kernels::simd` (crate-private). A kernel called with a backend the CPU cannot run executes the best
//! supported one below it ([`Backend::resolve`]): nothing ever executes an instruction the CPU
//! lacks.

pub mod activation;
pub mod batchnorm;
pub mod conv1x1;
pub mod conv3x3;
pub mod conv3x3_int8;
pub mod depthwise;
pub mod gemm;
pub mod layernorm;
pub mod linear_int8;
pub mod maxpool;
#[allow(unsafe_code)]
pub(crate) mod simd;
pub mod softmax;
pub mod upsample;
pub(crate) mod winograd;

/// Which implementation family runs the kernels.
///
/// Every variant exists on every target (so code and the C ABI are the same everywhere); the ones
/// of another architecture are simply never supported there.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Backend {
    /// Portable Rust, the reference every other variant is compared with.
    #[default]
    Scalar,
    /// x86-64 AVX2 with FMA (256-bit vectors).
    Avx2Fma,
    /// x86-64 AVX-512F (512-bit vectors).
    Avx512,
    /// aarch64 Advanced SIMD (128-bit vectors).
    Neon,
}

impl Backend {
    /// Every backend, best last.
    pub const ALL: [Backend; 4] = [Backend::Scalar, Backend::Neon, Backend::Avx2Fma, Backend::Avx512];

    /// The name used by `MATCHGS_KERNELS`: `scalar`, `avx2`, `avx512` or `neon`.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Scalar => "scalar",
            Backend::Avx2Fma => "avx2",
            Backend::Avx512 => "avx512",
            Backend::Neon => "neon",
        }
    }

    /// The backend called `name` (see [`Backend::name`]; case-insensitive, surrounding blanks
    /// ignored).
    pub fn from_name(name: &str) -> Option<Backend> {
        let n = name.trim();
        Backend::ALL.into_iter().find(|b| b.name().eq_ignore_ascii_case(n))
    }

    /// Whether this CPU (with `std`: detected at run time; without: the compile-time target
    /// features) can run the backend.
    pub fn is_supported(self) -> bool {
        match self {
            Backend::Scalar => true,
            Backend::Avx2Fma => has_avx2_fma(),
            Backend::Avx512 => has_avx512(),
            Backend::Neon => has_neon(),
        }
    }

    /// `self` when supported, else the best supported backend below it (AVX-512 -> AVX2+FMA ->
    /// scalar, NEON -> scalar). Every kernel dispatches on this, so forcing an unsupported path
    /// falls back instead of faulting.
    #[inline]
    pub fn resolve(self) -> Backend {
        match self {
            Backend::Scalar => Backend::Scalar,
            Backend::Avx512 if has_avx512() => Backend::Avx512,
            Backend::Avx512 | Backend::Avx2Fma if has_avx2_fma() => Backend::Avx2Fma,
            Backend::Neon if has_neon() => Backend::Neon,
            _ => Backend::Scalar,
        }
    }

    /// `self` when supported, else an error value (for callers that want a forced path or nothing).
    pub fn force(self) -> Result<Backend, crate::Error> {
        if self.is_supported() {
            Ok(self)
        } else {
            Err(crate::Error::UnsupportedConfig { reason: "the forced kernel path is not supported by this CPU" })
        }
    }

    /// The fastest supported backend.
    pub fn best() -> Backend {
        Backend::ALL.into_iter().rev().find(|b| b.is_supported()).unwrap_or(Backend::Scalar)
    }

    /// The backend a new [`Model`](crate::Model) uses: with `std`, the environment variable
    /// `MATCHGS_KERNELS=scalar|avx2|avx512|neon` when set and not empty (read once per process; an
    /// unsupported path falls back as [`Backend::resolve`] says, an unknown name is reported on
    /// stderr and ignored), otherwise [`Backend::best`].
    pub fn detect() -> Backend {
        #[cfg(feature = "std")]
        {
            static FORCED: std::sync::OnceLock<Option<Backend>> = std::sync::OnceLock::new();
            let forced = *FORCED.get_or_init(|| {
                let v = std::env::var("MATCHGS_KERNELS").ok().filter(|v| !v.trim().is_empty())?;
                match Backend::from_name(&v) {
                    Some(b) => Some(b.resolve()),
                    None => {
                        std::eprintln!("matchgs: MATCHGS_KERNELS={v:?} is not scalar, avx2, avx512 or neon; ignored");
                        None
                    }
                }
            });
            if let Some(b) = forced {
                return b;
            }
        }
        Backend::best()
    }
}

#[cfg(all(target_arch = "x86_64", feature = "std"))]
#[inline]
fn has_avx2_fma() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

#[cfg(all(target_arch = "x86_64", not(feature = "std")))]
#[inline]
fn has_avx2_fma() -> bool {
    cfg!(all(target_feature = "avx2", target_feature = "fma"))
}

#[cfg(all(target_arch = "x86_64", feature = "std"))]
#[inline]
fn has_avx512() -> bool {
    // The AVX-512 kernels also use AVX2+FMA instructions on their 256-bit tails.
    std::is_x86_feature_detected!("avx512f") && has_avx2_fma()
}

#[cfg(all(target_arch = "x86_64", not(feature = "std")))]
#[inline]
fn has_avx512() -> bool {
    cfg!(all(target_feature = "avx512f", target_feature = "avx2", target_feature = "fma"))
}

#[cfg(not(target_arch = "x86_64"))]
#[inline]
fn has_avx2_fma() -> bool {
    false
}

#[cfg(not(target_arch = "x86_64"))]
#[inline]
fn has_avx512() -> bool {
    false
}

#[cfg(all(target_arch = "aarch64", feature = "std"))]
#[inline]
fn has_neon() -> bool {
    std::arch::is_aarch64_feature_detected!("neon")
}

#[cfg(all(target_arch = "aarch64", not(feature = "std")))]
#[inline]
fn has_neon() -> bool {
    cfg!(target_feature = "neon")
}

#[cfg(not(target_arch = "aarch64"))]
#[inline]
fn has_neon() -> bool {
    false
}

/// Sum of the 8 lanes of a partial-sum vector, in a fixed tree order.
#[inline(always)]
pub(crate) fn hsum8(a: [f32; 8]) -> f32 {
    ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]))
}

/// Dot product with 8 interleaved partial sums (lane `l` takes the indices `k = l mod 8`), then
/// the fixed tree [`hsum8`], then the `len % 8` tail in order.
#[inline(always)]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = hsum8(acc);
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}
