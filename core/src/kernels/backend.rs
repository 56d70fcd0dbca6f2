//! The kernel families' backend switch and the CPU feature detection behind it: the only place
//! in the crate that asks what the CPU can run.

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

/// Whether the CPU runs the AVX-512 VNNI integer kernels.
pub(crate) fn has_avx512_vnni() -> bool {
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
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) fn has_avx_vnni() -> bool {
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
pub(crate) fn has_neon_dotprod() -> bool {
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
