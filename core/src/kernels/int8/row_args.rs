//! The arguments of one int8 row kernel call, shared by its dispatch ([`super::row`]) and the
//! per-ISA kernels.

/// One output row of the int8 3x3 convolution (`int8::conv3x3`, and `int8::linear`): byte offsets into
/// `stage`, every output channel's row of `owp` (a multiple of 16) values into `out`.
pub(crate) struct Conv3RowI8<'a> {
    /// Weight panels `[ceil(cout/PK)][9][cq][PK][4]`.
    pub packed: &'a [i8],
    /// Staged rows, `[cq][column][4]` bytes each.
    pub stage: &'a [u8],
    /// Input channel quads.
    pub cq: usize,
    pub cout: usize,
    /// Output columns computed (a multiple of 16).
    pub owp: usize,
    /// Bytes between the staged rows of consecutive channel quads.
    pub cs: usize,
    /// Tap `kx` of output column `x` reads column group `offs[kx] + x`.
    pub offs: [usize; 3],
    /// Byte offset of the staged row of kernel row `ky` (only `ky0..ky1` are used).
    pub rows: [usize; 3],
    pub ky0: usize,
    pub ky1: usize,
    /// Activation zero point.
    pub z: i32,
    /// `[padded cout][3]`: the sum of every weight of kernel row `ky`.
    pub wsum: &'a [i32],
    /// `s_x * s_w[co]`, padded to whole panels.
    pub cscale: &'a [f32],
    pub bias: Option<&'a [f32]>,
}
