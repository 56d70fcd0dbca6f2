//! Kernel selection: the [`Backend`] a caller asks for, the [`Kernels`] token it resolves to once
//! (when a [`Model`](crate::Model) is built), and the CPU feature detection behind both. This is
//! the only place in the crate that asks what the CPU can run; every kernel dispatches on the
//! token it is handed and detects nothing.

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
    /// scalar, NEON -> scalar): what [`Kernels::new`] runs, so forcing an unsupported path falls
    /// back instead of faulting.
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

    /// The backend a new [`Model`](crate::Model) asks for: with `std`, the environment variable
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

/// The integer 3x3 kernel a [`Kernels`] token runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Int8Path {
    /// The scalar twin (the scalar backend).
    Scalar,
    /// `vpmaddubsw` on split weights (AVX2 without AVX-VNNI, or forced).
    Avx2,
    /// 256-bit AVX-VNNI.
    AvxVnni,
    /// AVX-512 VNNI.
    Avx512Vnni,
    /// NEON `sdot`.
    NeonDot,
    /// No integer kernel on this backend (int8 weights are widened to f32 instead).
    None,
}

/// The kernels one model runs: a [`Backend`] resolved against this CPU, with its integer
/// kernel, decided once.
///
/// A token can only be made by [`Kernels::new`] (or [`Kernels::detect`], or the always-valid
/// [`Kernels::SCALAR`]), which checks the CPU, so a token never names an instruction set the
/// CPU lacks: every kernel dispatches on it with a plain `match` and no feature detection (the
/// SIMD entry points' `// SAFETY:` lines rest on this). Copy it freely; it is two bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Kernels {
    backend: Backend,
    int8: Int8Path,
}

impl Default for Kernels {
    fn default() -> Kernels {
        Kernels::SCALAR
    }
}

impl From<Backend> for Kernels {
    fn from(backend: Backend) -> Kernels {
        Kernels::new(backend)
    }
}

impl Kernels {
    /// The portable scalar kernels (valid on every CPU, no detection needed).
    pub const SCALAR: Kernels = Kernels { backend: Backend::Scalar, int8: Int8Path::Scalar };

    /// `requested` resolved against this CPU ([`Backend::resolve`]: an unsupported backend falls
    /// back to the best supported one below it), with that backend's dot-product integer kernel
    /// where the CPU has one (else int8 weights are widened to f32; the scalar backend runs the
    /// integer twin).
    pub fn new(requested: Backend) -> Kernels {
        let backend = requested.resolve();
        let int8 = match backend {
            Backend::Scalar => Int8Path::Scalar,
            Backend::Avx512 if has_avx512_vnni() => Int8Path::Avx512Vnni,
            Backend::Avx512 => Int8Path::None,
            Backend::Avx2Fma if has_avx_vnni() => Int8Path::AvxVnni,
            // Plain AVX2's split-weight kernel does twice the multiplies and ran slower than the
            // f32 kernels (docs/decisions.md, int8 policy): int8 files run widened to f32 there;
            // `with_plain_avx2_int8` still selects it.
            Backend::Avx2Fma => Int8Path::None,
            Backend::Neon if has_neon_dotprod() => Int8Path::NeonDot,
            Backend::Neon => Int8Path::None,
        };
        Kernels { backend, int8 }
    }

    /// The kernels of [`Backend::detect`] (`MATCHGS_KERNELS`, else the best this CPU runs).
    pub fn detect() -> Kernels {
        Kernels::new(Backend::detect())
    }

    /// The same kernels with the plain AVX2 integer kernel on the AVX2 backend, with or without
    /// AVX-VNNI (tests and benches compare it with the other integer kernels: they give the same
    /// bits). Any other token is returned as is.
    pub fn with_plain_avx2_int8(self) -> Kernels {
        match (self.backend, self.int8) {
            (Backend::Avx2Fma, Int8Path::AvxVnni | Int8Path::None) => Kernels { int8: Int8Path::Avx2, ..self },
            _ => self,
        }
    }

    /// The backend these kernels run (always one this CPU supports).
    #[inline]
    pub fn backend(self) -> Backend {
        self.backend
    }

    /// The backend's name ([`Backend::name`]).
    pub fn name(self) -> &'static str {
        self.backend.name()
    }

    /// Whether int8 weights run on an integer kernel (else they are widened to f32).
    pub fn has_int8(self) -> bool {
        self.int8 != Int8Path::None
    }

    /// Whether the integer kernel multiplies with dot-product instructions (AVX-512 VNNI,
    /// AVX-VNNI, NEON `sdot`), or is the scalar twin (so that the scalar backend tests it).
    /// AVX2's split-weight `vpmaddubsw` does twice the multiplies: on LoFTR's wide 3x3 layers it
    /// ran 2.7x slower than the f32 Winograd kernel (2-core AMD EPYC, 2026-12-22), so LoFTR
    /// widens int8 weights there instead.
    pub fn has_dot_int8(self) -> bool {
        matches!(self.int8, Int8Path::Scalar | Int8Path::AvxVnni | Int8Path::Avx512Vnni | Int8Path::NeonDot)
    }

    #[inline]
    pub(crate) fn int8(self) -> Int8Path {
        self.int8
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

/// Whether the CPU runs the AVX-512 VNNI integer kernels.
fn has_avx512_vnni() -> bool {
    #[cfg(all(target_arch = "x86_64", feature = "std"))]
    {
        Backend::Avx512.is_supported()
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(all(target_arch = "x86_64", not(feature = "std")))]
    {
        Backend::Avx512.is_supported() && cfg!(all(target_feature = "avx512bw", target_feature = "avx512vnni"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the CPU runs the AVX-VNNI (256-bit) integer kernels.
fn has_avx_vnni() -> bool {
    #[cfg(all(target_arch = "x86_64", feature = "std"))]
    {
        Backend::Avx2Fma.is_supported() && std::is_x86_feature_detected!("avxvnni")
    }
    #[cfg(all(target_arch = "x86_64", not(feature = "std")))]
    {
        Backend::Avx2Fma.is_supported() && cfg!(target_feature = "avxvnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the CPU runs the NEON dot-product (`sdot`) integer kernels.
fn has_neon_dotprod() -> bool {
    #[cfg(all(target_arch = "aarch64", feature = "std"))]
    {
        Backend::Neon.is_supported() && std::arch::is_aarch64_feature_detected!("dotprod")
    }
    #[cfg(all(target_arch = "aarch64", not(feature = "std")))]
    {
        Backend::Neon.is_supported() && cfg!(target_feature = "dotprod")
    }
    #[cfg(not(target_arch = "aarch64"))]
    {
        false
    }
}
