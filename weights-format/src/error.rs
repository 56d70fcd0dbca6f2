//! Every way a weights file (or a lookup in it) can be wrong, as a value that says what and where.

use core::fmt;

/// A tensor name copied into an error so the message can name it without borrowing the file.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct NameBuf {
    bytes: [u8; crate::format::NAME_FIELD_LEN],
    len: u8,
}

impl NameBuf {
    pub fn new(name: &[u8]) -> NameBuf {
        let mut bytes = [0u8; crate::format::NAME_FIELD_LEN];
        let len = name.len().min(bytes.len());
        if let (Some(dst), Some(src)) = (bytes.get_mut(..len), name.get(..len)) {
            dst.copy_from_slice(src);
        }
        NameBuf { bytes, len: len as u8 }
    }

    pub fn as_str(&self) -> &str {
        let raw = self.bytes.get(..self.len as usize).unwrap_or(&[]);
        match core::str::from_utf8(raw) {
            Ok(s) => s,
            Err(e) => core::str::from_utf8(raw.get(..e.valid_up_to()).unwrap_or(&[])).unwrap_or(""),
        }
    }
}

impl fmt::Debug for NameBuf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

/// What is wrong with one directory entry or its data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TensorFault {
    /// The name field is empty, not NUL-terminated, not UTF-8, or has bytes after its NUL.
    BadName,
    /// Names must be in strictly ascending byte order.
    Unsorted,
    /// The same name appears twice.
    DuplicateName,
    UnknownDtype(u8),
    UnknownQuant(u8),
    /// int8 data needs per-channel scales, and only int8 data may have them.
    QuantDtypeMismatch,
    RankTooLarge(u8),
    /// A used dimension is zero.
    ZeroDim {
        axis: u8,
    },
    /// A dimension past the rank is not zero.
    UnusedDimNonZero {
        axis: u8,
    },
    /// The product of the dimensions (or the byte count) overflows 64 bits.
    ShapeOverflow,
    /// The data length does not match dtype and shape.
    LengthMismatch {
        expected: u64,
        found: u64,
    },
    /// The scales length does not match the first dimension.
    ScalesLengthMismatch {
        expected: u64,
        found: u64,
    },
    /// The data or scales offset is not a multiple of the 64-byte alignment.
    Misaligned {
        offset: u64,
    },
    /// The region starts before the previous region ends.
    Overlap {
        offset: u64,
        previous_end: u64,
    },
    /// The region does not start at the next aligned position after the previous one (a hole).
    Gap {
        offset: u64,
        expected: u64,
    },
    /// The region extends past the end of the file.
    OutOfBounds {
        end: u64,
        file_len: u64,
    },
    /// Padding before the region holds a non-zero byte.
    NonZeroPadding {
        offset: u64,
    },
    /// A scale is zero, negative, or not finite.
    BadScale {
        channel: u64,
    },
    /// A reserved field is not zero.
    ReservedNonZero,
    DataChecksum {
        stored: u32,
        computed: u32,
    },
    ScalesChecksum {
        stored: u32,
        computed: u32,
    },
}

/// Why a weights file was rejected or a lookup failed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Error {
    /// The buffer ends before `needed` bytes (the header says or implies more).
    Truncated {
        needed: u64,
        len: u64,
    },
    BadMagic,
    UnsupportedVersion {
        major: u16,
        minor: u16,
    },
    BadHeaderLength {
        found: u32,
    },
    UnknownRequiredFlags {
        bits: u64,
    },
    /// The header's `file_len` is not the buffer length.
    FileLengthMismatch {
        header: u64,
        actual: u64,
    },
    TooManyTensors {
        count: u32,
    },
    TooManyConfigRecords {
        count: u32,
    },
    /// `data_offset` is not where header, directory and config end (rounded up to 64).
    BadDataOffset {
        expected: u64,
        found: u64,
    },
    /// The buffer does not start at an address aligned for f32 (4 bytes); see `AlignedBytes`.
    MisalignedBuffer {
        address_mod_4: u8,
    },
    /// The header, directory or config bytes do not match their checksum.
    MetadataChecksum {
        stored: u32,
        computed: u32,
    },
    /// A reserved header field or the padding before the data section is not zero.
    HeaderReservedNonZero,
    /// Bytes after the last tensor (up to `file_len`) are not zero or exceed the final padding.
    TrailingBytes {
        offset: u64,
    },
    /// An offset does not fit this target's address space (32-bit targets).
    TooLargeForTarget {
        value: u64,
    },
    /// A directory entry is wrong.
    Tensor {
        index: u32,
        name: NameBuf,
        fault: TensorFault,
    },
    ConfigUnsorted {
        index: u32,
    },
    ConfigDuplicateKey {
        key: u32,
    },
    ConfigUnknownRequiredKey {
        key: u32,
    },
    ConfigBadKind {
        key: &'static str,
        kind: u32,
    },
    ConfigBadValue {
        key: &'static str,
    },
    ConfigMissingKey {
        key: &'static str,
    },
    InvalidConfig {
        reason: &'static str,
    },
    /// A lookup asked for a tensor the file does not hold.
    MissingTensor {
        name: NameBuf,
    },
    /// A lookup asked for a dtype the tensor does not have.
    WrongDtype {
        name: NameBuf,
        expected: crate::Dtype,
        found: crate::Dtype,
    },
}

impl fmt::Display for TensorFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use TensorFault::*;
        match *self {
            BadName => write!(f, "name is empty, unterminated, not UTF-8, or has bytes after its NUL"),
            Unsorted => write!(f, "names are not in ascending order"),
            DuplicateName => write!(f, "duplicate name"),
            UnknownDtype(d) => write!(f, "unknown dtype code {d}"),
            UnknownQuant(q) => write!(f, "unknown quantization scheme {q}"),
            QuantDtypeMismatch => {
                write!(f, "int8 data needs per-channel scales and only int8 data may have them")
            }
            RankTooLarge(r) => write!(f, "rank {r} exceeds the maximum of {}", crate::format::MAX_RANK),
            ZeroDim { axis } => write!(f, "dimension {axis} is zero"),
            UnusedDimNonZero { axis } => write!(f, "dimension slot {axis} is past the rank but not zero"),
            ShapeOverflow => write!(f, "the element or byte count overflows 64 bits"),
            LengthMismatch { expected, found } => {
                write!(f, "data is {found} bytes but dtype and shape need {expected}")
            }
            ScalesLengthMismatch { expected, found } => {
                write!(f, "scales are {found} bytes but the first dimension needs {expected}")
            }
            Misaligned { offset } => write!(f, "offset {offset} is not a multiple of 64"),
            Overlap { offset, previous_end } => {
                write!(f, "region at {offset} overlaps the previous one ending at {previous_end}")
            }
            Gap { offset, expected } => {
                write!(f, "region at {offset} leaves a hole (expected it at {expected})")
            }
            OutOfBounds { end, file_len } => {
                write!(f, "region ends at {end}, past the end of the file ({file_len} bytes)")
            }
            NonZeroPadding { offset } => write!(f, "non-zero padding byte at offset {offset}"),
            BadScale { channel } => write!(f, "scale of channel {channel} is not finite and positive"),
            ReservedNonZero => write!(f, "a reserved field is not zero"),
            DataChecksum { stored, computed } => {
                write!(f, "data CRC32C is {computed:#010x}, the directory says {stored:#010x}")
            }
            ScalesChecksum { stored, computed } => {
                write!(f, "scales CRC32C is {computed:#010x}, the directory says {stored:#010x}")
            }
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use Error::*;
        match self {
            Truncated { needed, len } => {
                write!(f, "truncated weights file: {len} bytes, at least {needed} needed")
            }
            BadMagic => write!(f, "not a MatchGS weights file (bad magic)"),
            UnsupportedVersion { major, minor } => {
                write!(f, "unsupported weights format version {major}.{minor} (this reader knows 1.x)")
            }
            BadHeaderLength { found } => write!(f, "header length is {found}, expected 64"),
            UnknownRequiredFlags { bits } => {
                write!(f, "file requires features this reader does not know (flags {bits:#x})")
            }
            FileLengthMismatch { header, actual } => {
                write!(f, "header says the file is {header} bytes but it is {actual}")
            }
            TooManyTensors { count } => {
                write!(f, "{count} tensors exceeds the maximum of {}", crate::format::MAX_TENSORS)
            }
            TooManyConfigRecords { count } => {
                write!(f, "{count} config records exceeds the maximum of {}", crate::format::MAX_CONFIG_RECORDS)
            }
            BadDataOffset { expected, found } => {
                write!(f, "data section starts at {found}, expected {expected}")
            }
            MisalignedBuffer { address_mod_4 } => write!(
                f,
                "weights buffer is not 4-byte aligned (address % 4 = {address_mod_4}); load it into an AlignedBytes"
            ),
            MetadataChecksum { stored, computed } => {
                write!(f, "header/directory/config CRC32C is {computed:#010x}, the header says {stored:#010x}")
            }
            HeaderReservedNonZero => write!(f, "a reserved header field or padding byte is not zero"),
            TrailingBytes { offset } => write!(f, "unexpected bytes after the last tensor at offset {offset}"),
            TooLargeForTarget { value } => {
                write!(f, "offset or size {value} does not fit this target's address space")
            }
            Tensor { index, name, fault } => {
                write!(f, "tensor #{index} ({:?}): {fault}", name.as_str())
            }
            ConfigUnsorted { index } => write!(f, "config record #{index} is out of key order"),
            ConfigDuplicateKey { key } => write!(f, "config key {key:#010x} appears twice"),
            ConfigUnknownRequiredKey { key } => {
                write!(f, "config key {key:#010x} is required but unknown to this reader")
            }
            ConfigBadKind { key, kind } => write!(f, "config key {key} has wrong value kind {kind}"),
            ConfigBadValue { key } => write!(f, "config key {key} has an invalid value"),
            ConfigMissingKey { key } => write!(f, "config key {key} is missing"),
            InvalidConfig { reason } => write!(f, "invalid model config: {reason}"),
            MissingTensor { name } => write!(f, "tensor {:?} is not in the weights file", name.as_str()),
            WrongDtype { name, expected, found } => {
                write!(f, "tensor {:?} is {}, expected {}", name.as_str(), found.name(), expected.name())
            }
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for Error {}
