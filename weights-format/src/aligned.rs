//! Alignment helpers. `include_bytes!` and most file reads give 1-byte aligned buffers, while the
//! reader hands out `&[f32]` in place and kernels prefer 64-byte aligned rows.

/// Bytes aligned to 64. Wrap embedded data with [`include_weights!`](crate::include_weights):
///
/// ```
/// # use matchgs_weights::AlignedBytes;
/// static RAW: &AlignedBytes<[u8]> = &AlignedBytes(*b"\x89MGW....");
/// assert_eq!(RAW.0.as_ptr() as usize % 64, 0);
/// ```
#[repr(C, align(64))]
pub struct AlignedBytes<B: ?Sized>(pub B);

/// Embeds a file with 64-byte alignment and evaluates to `&'static [u8]`.
#[macro_export]
macro_rules! include_weights {
    ($path:expr) => {{
        static ALIGNED: &$crate::AlignedBytes<[u8]> = &$crate::AlignedBytes(*include_bytes!($path));
        &ALIGNED.0
    }};
}

/// A heap buffer of bytes whose start is 64-byte aligned (std only).
#[cfg(feature = "std")]
pub struct AlignedVec {
    blocks: Vec<AlignedBytes<[u8; 64]>>,
    len: usize,
}

#[cfg(feature = "std")]
impl AlignedVec {
    pub fn from_bytes(bytes: &[u8]) -> AlignedVec {
        let mut blocks = Vec::with_capacity(bytes.len().div_ceil(64));
        for chunk in bytes.chunks(64) {
            let mut b = [0u8; 64];
            b[..chunk.len()].copy_from_slice(chunk);
            blocks.push(AlignedBytes(b));
        }
        AlignedVec { blocks, len: bytes.len() }
    }

    /// Reads a whole file into an aligned buffer.
    pub fn read_file(path: &std::path::Path) -> std::io::Result<AlignedVec> {
        Ok(AlignedVec::from_bytes(&std::fs::read(path)?))
    }

    pub fn as_slice(&self) -> &[u8] {
        let all: &[u8] = bytemuck::cast_slice(self.blocks_as_arrays());
        &all[..self.len]
    }

    fn blocks_as_arrays(&self) -> &[[u8; 64]] {
        // AlignedBytes<[u8; 64]> is repr(C) around [u8; 64] with size 64: same layout.
        // SAFETY: `AlignedBytes<[u8; 64]>` is `repr(C, align(64))` with a single `[u8; 64]`
        // field, so its size is exactly 64 with no padding and each element is a valid `[u8; 64]`.
        unsafe { core::slice::from_raw_parts(self.blocks.as_ptr().cast::<[u8; 64]>(), self.blocks.len()) }
    }
}

#[cfg(feature = "std")]
impl core::ops::Deref for AlignedVec {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        self.as_slice()
    }
}
