//! Byte layout constants of format 1.0 (FORMAT.md is the normative description).

/// `\x89MGW\r\n\x1a\n`: a high bit to catch 7-bit transfers, CR/LF to catch newline conversion.
pub const MAGIC: [u8; 8] = *b"\x89MGW\r\n\x1a\n";
pub const VERSION_MAJOR: u16 = 1;
pub const VERSION_MINOR: u16 = 0;
pub const HEADER_LEN: usize = 64;
pub const ENTRY_LEN: usize = 160;
pub const NAME_FIELD_LEN: usize = 64;
pub const MAX_RANK: usize = 6;
/// Tensor data, scales and the data section all start on this boundary.
pub const ALIGN: u64 = 64;
pub const MAX_TENSORS: u32 = 65_536;
pub const MAX_CONFIG_RECORDS: u32 = 4096;

/// Required flags this reader understands (none in 1.0): any other set bit means reject.
pub const KNOWN_REQUIRED_FLAGS: u64 = 0;
/// Optional flag: the file was written by the quantizer (some tensors are f16 or int8).
pub const FLAG_QUANTIZED: u64 = 1;

// Header field offsets.
pub(crate) const H_MAJOR: usize = 8;
pub(crate) const H_MINOR: usize = 10;
pub(crate) const H_HEADER_LEN: usize = 12;
pub(crate) const H_FLAGS_REQUIRED: usize = 16;
pub(crate) const H_FLAGS_OPTIONAL: usize = 24;
pub(crate) const H_FILE_LEN: usize = 32;
pub(crate) const H_TENSOR_COUNT: usize = 40;
pub(crate) const H_CONFIG_COUNT: usize = 44;
pub(crate) const H_DATA_OFFSET: usize = 48;
pub(crate) const H_META_CRC: usize = 56;
pub(crate) const H_RESERVED: usize = 60;

// Directory entry field offsets.
pub(crate) const E_DTYPE: usize = 64;
pub(crate) const E_QUANT: usize = 65;
pub(crate) const E_RANK: usize = 66;
pub(crate) const E_RESERVED0: usize = 67;
pub(crate) const E_CRC: usize = 68;
pub(crate) const E_DIMS: usize = 72;
pub(crate) const E_DATA_OFFSET: usize = 120;
pub(crate) const E_DATA_LEN: usize = 128;
pub(crate) const E_SCALES_OFFSET: usize = 136;
pub(crate) const E_SCALES_LEN: usize = 144;
pub(crate) const E_SCALES_CRC: usize = 152;
pub(crate) const E_RESERVED1: usize = 156;

/// Element type of a tensor's data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    F32 = 1,
    F16 = 2,
    /// Signed 8-bit values with one f32 scale per output channel (first dimension).
    I8 = 3,
}

impl Dtype {
    pub fn from_code(code: u8) -> Option<Dtype> {
        match code {
            1 => Some(Dtype::F32),
            2 => Some(Dtype::F16),
            3 => Some(Dtype::I8),
            _ => None,
        }
    }

    pub fn size(self) -> u64 {
        match self {
            Dtype::F32 => 4,
            Dtype::F16 => 2,
            Dtype::I8 => 1,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "f32",
            Dtype::F16 => "f16",
            Dtype::I8 => "int8",
        }
    }
}

/// Quantization scheme codes.
pub const QUANT_NONE: u8 = 0;
/// Symmetric per output channel: `value = q * scale[channel]`, channel = index along dimension 0.
pub const QUANT_SYMMETRIC_PER_CHANNEL: u8 = 1;

/// Rounds `v` up to the next multiple of [`ALIGN`], or `None` on overflow.
pub fn align_up(v: u64) -> Option<u64> {
    v.checked_add(ALIGN - 1).map(|x| x & !(ALIGN - 1))
}
