//! The zero-copy reader: validates a whole file once, then hands out borrowed, typed tensor views.
//!
//! Validation is complete at `WeightsFile::parse`: every later accessor only re-reads fields that
//! were already checked, so lookups cannot fail except for a missing name or a wrong dtype. All
//! arithmetic is on `u64` with checked operations, and every offset is converted to `usize` with
//! `try_from` before slicing, so the reader is correct on 32-bit targets.

use half::f16;

use crate::config::{le_u32, le_u64, ModelConfig, RECORD_LEN};
use crate::crc32c::{crc32c, Crc32c};
use crate::error::{Error, NameBuf, TensorFault};
use crate::format::*;

/// A tensor's dimensions (rank 0..=6).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    rank: u8,
    dims: [usize; MAX_RANK],
}

impl Shape {
    /// A shape from `dims`, or `None` if the rank exceeds [`MAX_RANK`].
    pub fn new(dims: &[usize]) -> Option<Shape> {
        if dims.len() > MAX_RANK {
            return None;
        }
        let mut d = [0usize; MAX_RANK];
        d.get_mut(..dims.len())?.copy_from_slice(dims);
        Some(Shape { rank: dims.len() as u8, dims: d })
    }

    pub fn dims(&self) -> &[usize] {
        self.dims.get(..self.rank as usize).unwrap_or(&[])
    }

    pub fn rank(&self) -> usize {
        self.rank as usize
    }

    /// Number of elements (the reader guarantees it fits `usize`).
    pub fn numel(&self) -> usize {
        self.dims().iter().product()
    }
}

/// Borrowed tensor data, typed.
#[derive(Clone, Copy, Debug)]
pub enum TensorData<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
    /// `value[i] = values[i] as f32 * scales[i / (numel / dims[0])]`.
    I8 {
        values: &'a [i8],
        scales: &'a [f32],
    },
}

impl TensorData<'_> {
    pub fn dtype(&self) -> Dtype {
        match self {
            TensorData::F32(_) => Dtype::F32,
            TensorData::F16(_) => Dtype::F16,
            TensorData::I8 { .. } => Dtype::I8,
        }
    }
}

/// One tensor of a parsed file.
#[derive(Clone, Copy, Debug)]
pub struct Tensor<'a> {
    pub name: &'a str,
    pub shape: Shape,
    pub data: TensorData<'a>,
    index: u32,
    data_bytes: &'a [u8],
    scales_bytes: &'a [u8],
    crc: u32,
    scales_crc: u32,
}

impl<'a> Tensor<'a> {
    /// Bytes of data plus scales.
    pub fn byte_len(&self) -> usize {
        self.data_bytes.len() + self.scales_bytes.len()
    }

    /// The f32 data, or `WrongDtype`.
    pub fn f32(&self) -> Result<&'a [f32], Error> {
        match self.data {
            TensorData::F32(v) => Ok(v),
            other => Err(self.wrong(Dtype::F32, other.dtype())),
        }
    }

    /// The f16 data, or `WrongDtype`.
    pub fn f16(&self) -> Result<&'a [f16], Error> {
        match self.data {
            TensorData::F16(v) => Ok(v),
            other => Err(self.wrong(Dtype::F16, other.dtype())),
        }
    }

    /// The int8 values and per-channel scales, or `WrongDtype`.
    pub fn i8(&self) -> Result<(&'a [i8], &'a [f32]), Error> {
        match self.data {
            TensorData::I8 { values, scales } => Ok((values, scales)),
            other => Err(self.wrong(Dtype::I8, other.dtype())),
        }
    }

    fn wrong(&self, expected: Dtype, found: Dtype) -> Error {
        Error::WrongDtype { name: NameBuf::new(self.name.as_bytes()), expected, found }
    }

    /// Recomputes the CRC32C of data and scales and compares with the directory.
    pub fn verify(&self) -> Result<(), Error> {
        let fault = |fault| Error::Tensor { index: self.index, name: NameBuf::new(self.name.as_bytes()), fault };
        let computed = crc32c(self.data_bytes);
        if computed != self.crc {
            return Err(fault(TensorFault::DataChecksum { stored: self.crc, computed }));
        }
        let computed = crc32c(self.scales_bytes);
        if computed != self.scales_crc {
            return Err(fault(TensorFault::ScalesChecksum { stored: self.scales_crc, computed }));
        }
        Ok(())
    }
}

/// Parsed fixed header fields.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    pub major: u16,
    pub minor: u16,
    pub flags_required: u64,
    pub flags_optional: u64,
    pub file_len: u64,
    pub tensor_count: u32,
    pub config_count: u32,
    pub data_offset: u64,
    pub meta_crc: u32,
}

/// A validated weights file borrowing its bytes.
#[derive(Clone, Copy, Debug)]
pub struct WeightsFile<'a> {
    bytes: &'a [u8],
    header: Header,
    config: ModelConfig,
}

fn to_usize(v: u64) -> Result<usize, Error> {
    usize::try_from(v).map_err(|_| Error::TooLargeForTarget { value: v })
}

fn slice(bytes: &[u8], start: u64, len: u64) -> Result<&[u8], Error> {
    let end = start.checked_add(len).ok_or(Error::TooLargeForTarget { value: u64::MAX })?;
    bytes.get(to_usize(start)?..to_usize(end)?).ok_or(Error::Truncated { needed: end, len: bytes.len() as u64 })
}

fn le_u16(b: &[u8], at: usize) -> u16 {
    let mut a = [0u8; 2];
    if let Some(s) = b.get(at..at.saturating_add(2)) {
        a.copy_from_slice(s);
    }
    u16::from_le_bytes(a)
}

fn byte(b: &[u8], at: usize) -> u8 {
    b.get(at).copied().unwrap_or(0)
}

/// The name field of a directory entry, if well-formed.
fn entry_name(entry: &[u8]) -> Option<&str> {
    let field = entry.get(..NAME_FIELD_LEN)?;
    let len = field.iter().position(|&b| b == 0)?;
    if len == 0 || field.get(len..)?.iter().any(|&b| b != 0) {
        return None;
    }
    core::str::from_utf8(field.get(..len)?).ok()
}

/// Decoded directory entry (all fields checked by `parse`).
struct Entry<'a> {
    name: Option<&'a str>,
    raw_name: &'a [u8],
    dtype: u8,
    quant: u8,
    rank: u8,
    crc: u32,
    dims: [u64; MAX_RANK],
    data_offset: u64,
    data_len: u64,
    scales_offset: u64,
    scales_len: u64,
    scales_crc: u32,
    reserved_zero: bool,
}

impl<'a> Entry<'a> {
    fn decode(e: &'a [u8]) -> Entry<'a> {
        let mut dims = [0u64; MAX_RANK];
        for (i, d) in dims.iter_mut().enumerate() {
            *d = le_u64(e, E_DIMS + 8 * i);
        }
        Entry {
            name: entry_name(e),
            raw_name: e.get(..NAME_FIELD_LEN).unwrap_or(&[]),
            dtype: byte(e, E_DTYPE),
            quant: byte(e, E_QUANT),
            rank: byte(e, E_RANK),
            crc: le_u32(e, E_CRC),
            dims,
            data_offset: le_u64(e, E_DATA_OFFSET),
            data_len: le_u64(e, E_DATA_LEN),
            scales_offset: le_u64(e, E_SCALES_OFFSET),
            scales_len: le_u64(e, E_SCALES_LEN),
            scales_crc: le_u32(e, E_SCALES_CRC),
            reserved_zero: byte(e, E_RESERVED0) == 0 && le_u32(e, E_RESERVED1) == 0,
        }
    }

    fn display_name(&self) -> NameBuf {
        let raw = self.raw_name;
        let end = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
        NameBuf::new(raw.get(..end).unwrap_or(&[]))
    }
}

impl<'a> WeightsFile<'a> {
    /// Validates `bytes` completely (layout, names, shapes, lengths, padding, metadata checksum,
    /// config) without allocating. Tensor data checksums are checked by [`Self::verify_checksums`].
    pub fn parse(bytes: &'a [u8]) -> Result<WeightsFile<'a>, Error> {
        let len = bytes.len() as u64;
        // Foreign bytes say so even when they are short; a cut-off real file says truncated.
        let prefix = bytes.len().min(MAGIC.len());
        if bytes.get(..prefix) != MAGIC.get(..prefix) {
            return Err(Error::BadMagic);
        }
        let head = bytes.get(..HEADER_LEN).ok_or(Error::Truncated { needed: HEADER_LEN as u64, len })?;
        let header = Header {
            major: le_u16(head, H_MAJOR),
            minor: le_u16(head, H_MINOR),
            flags_required: le_u64(head, H_FLAGS_REQUIRED),
            flags_optional: le_u64(head, H_FLAGS_OPTIONAL),
            file_len: le_u64(head, H_FILE_LEN),
            tensor_count: le_u32(head, H_TENSOR_COUNT),
            config_count: le_u32(head, H_CONFIG_COUNT),
            data_offset: le_u64(head, H_DATA_OFFSET),
            meta_crc: le_u32(head, H_META_CRC),
        };
        if header.major != VERSION_MAJOR {
            return Err(Error::UnsupportedVersion { major: header.major, minor: header.minor });
        }
        let header_len = le_u32(head, H_HEADER_LEN);
        if header_len as usize != HEADER_LEN {
            return Err(Error::BadHeaderLength { found: header_len });
        }
        if header.flags_required & !KNOWN_REQUIRED_FLAGS != 0 {
            return Err(Error::UnknownRequiredFlags { bits: header.flags_required & !KNOWN_REQUIRED_FLAGS });
        }
        if le_u32(head, H_RESERVED) != 0 {
            return Err(Error::HeaderReservedNonZero);
        }
        if header.file_len != len {
            if header.file_len > len {
                return Err(Error::Truncated { needed: header.file_len, len });
            }
            return Err(Error::FileLengthMismatch { header: header.file_len, actual: len });
        }
        if header.tensor_count > MAX_TENSORS {
            return Err(Error::TooManyTensors { count: header.tensor_count });
        }
        if header.config_count > MAX_CONFIG_RECORDS {
            return Err(Error::TooManyConfigRecords { count: header.config_count });
        }
        let addr_mod = (bytes.as_ptr() as usize % 4) as u8;
        if addr_mod != 0 {
            return Err(Error::MisalignedBuffer { address_mod_4: addr_mod });
        }
        // Counts are bounded above, so these products cannot overflow u64.
        let dir_len = header.tensor_count as u64 * ENTRY_LEN as u64;
        let config_len = header.config_count as u64 * RECORD_LEN as u64;
        let meta_end = HEADER_LEN as u64 + dir_len + config_len;
        let expected_data = align_up(meta_end).ok_or(Error::TooLargeForTarget { value: meta_end })?;
        if header.data_offset != expected_data {
            return Err(Error::BadDataOffset { expected: expected_data, found: header.data_offset });
        }
        let meta = slice(bytes, 0, expected_data)?;
        let computed = Crc32c::new()
            .update(meta.get(..H_META_CRC).unwrap_or(&[]))
            .update(&[0u8; 4])
            .update(meta.get(H_META_CRC + 4..).unwrap_or(&[]))
            .finish();
        if computed != header.meta_crc {
            return Err(Error::MetadataChecksum { stored: header.meta_crc, computed });
        }
        if meta.get(to_usize(meta_end)?..).unwrap_or(&[]).iter().any(|&b| b != 0) {
            return Err(Error::HeaderReservedNonZero);
        }
        let config_bytes = slice(bytes, HEADER_LEN as u64 + dir_len, config_len)?;
        let config = ModelConfig::parse(config_bytes)?;
        let file = WeightsFile { bytes, header, config };
        file.validate_directory()?;
        Ok(file)
    }

    fn entry_bytes(&self, index: u32) -> Result<&'a [u8], Error> {
        let start = HEADER_LEN as u64 + index as u64 * ENTRY_LEN as u64;
        slice(self.bytes, start, ENTRY_LEN as u64)
    }

    fn validate_directory(&self) -> Result<(), Error> {
        let mut cursor = self.header.data_offset; // where the previous region ended
        let mut prev_name: Option<&str> = None;
        for index in 0..self.header.tensor_count {
            let e = Entry::decode(self.entry_bytes(index)?);
            let fail = |fault| Error::Tensor { index, name: e.display_name(), fault };
            let name = e.name.ok_or(fail(TensorFault::BadName))?;
            if let Some(p) = prev_name {
                if name == p {
                    return Err(fail(TensorFault::DuplicateName));
                }
                if name < p {
                    return Err(fail(TensorFault::Unsorted));
                }
            }
            prev_name = Some(name);
            if !e.reserved_zero {
                return Err(fail(TensorFault::ReservedNonZero));
            }
            let dtype = Dtype::from_code(e.dtype).ok_or(fail(TensorFault::UnknownDtype(e.dtype)))?;
            match e.quant {
                QUANT_NONE if dtype != Dtype::I8 => {}
                QUANT_SYMMETRIC_PER_CHANNEL if dtype == Dtype::I8 => {}
                QUANT_NONE | QUANT_SYMMETRIC_PER_CHANNEL => return Err(fail(TensorFault::QuantDtypeMismatch)),
                q => return Err(fail(TensorFault::UnknownQuant(q))),
            }
            if e.rank as usize > MAX_RANK {
                return Err(fail(TensorFault::RankTooLarge(e.rank)));
            }
            let mut numel: u64 = 1;
            for (axis, &d) in e.dims.iter().enumerate() {
                if axis < e.rank as usize {
                    if d == 0 {
                        return Err(fail(TensorFault::ZeroDim { axis: axis as u8 }));
                    }
                    numel = numel.checked_mul(d).ok_or(fail(TensorFault::ShapeOverflow))?;
                } else if d != 0 {
                    return Err(fail(TensorFault::UnusedDimNonZero { axis: axis as u8 }));
                }
            }
            if dtype == Dtype::I8 && e.rank == 0 {
                return Err(fail(TensorFault::QuantDtypeMismatch));
            }
            let expected = numel.checked_mul(dtype.size()).ok_or(fail(TensorFault::ShapeOverflow))?;
            if e.data_len != expected {
                return Err(fail(TensorFault::LengthMismatch { expected, found: e.data_len }));
            }
            // Both regions: data, then scales (int8 only).
            let scales_expected =
                if dtype == Dtype::I8 { e.dims[0].checked_mul(4).ok_or(fail(TensorFault::ShapeOverflow))? } else { 0 };
            if e.scales_len != scales_expected {
                return Err(fail(TensorFault::ScalesLengthMismatch { expected: scales_expected, found: e.scales_len }));
            }
            if dtype != Dtype::I8 && (e.scales_offset != 0 || e.scales_crc != 0) {
                return Err(fail(TensorFault::ReservedNonZero));
            }
            let mut regions = [(e.data_offset, e.data_len), (e.scales_offset, e.scales_len)];
            let used = if dtype == Dtype::I8 { 2 } else { 1 };
            for &mut (offset, rlen) in regions.get_mut(..used).unwrap_or(&mut []) {
                cursor = self.check_region(cursor, offset, rlen).map_err(fail)?;
            }
            if dtype == Dtype::I8 {
                let scales = slice(self.bytes, e.scales_offset, e.scales_len)?;
                for (channel, s) in scales.chunks_exact(4).enumerate() {
                    let v = f32::from_le_bytes([s[0], s[1], s[2], s[3]]);
                    if !(v.is_finite() && v > 0.0) {
                        return Err(fail(TensorFault::BadScale { channel: channel as u64 }));
                    }
                }
            }
        }
        // After the last region: only zero padding up to the next alignment, which must be the end.
        let end = align_up(cursor).ok_or(Error::TooLargeForTarget { value: cursor })?;
        if end != self.header.file_len {
            return Err(Error::TrailingBytes { offset: end.min(self.header.file_len) });
        }
        if let Some(pos) = slice(self.bytes, cursor, end - cursor)?.iter().position(|&b| b != 0) {
            return Err(Error::TrailingBytes { offset: cursor + pos as u64 });
        }
        Ok(())
    }

    /// Checks one region against the running cursor; returns the new cursor (region end).
    fn check_region(&self, cursor: u64, offset: u64, len: u64) -> Result<u64, TensorFault> {
        let file_len = self.header.file_len;
        if !offset.is_multiple_of(ALIGN) {
            return Err(TensorFault::Misaligned { offset });
        }
        if offset < cursor {
            return Err(TensorFault::Overlap { offset, previous_end: cursor });
        }
        let expected = align_up(cursor).ok_or(TensorFault::ShapeOverflow)?;
        let end = offset.checked_add(len).ok_or(TensorFault::ShapeOverflow)?;
        if end > file_len {
            return Err(TensorFault::OutOfBounds { end, file_len });
        }
        if offset != expected {
            return Err(TensorFault::Gap { offset, expected });
        }
        // Padding between cursor and offset must be zero (file_len == buffer length, so in range).
        let pad = self.bytes.get(cursor as usize..offset as usize).unwrap_or(&[]);
        if let Some(pos) = pad.iter().position(|&b| b != 0) {
            return Err(TensorFault::NonZeroPadding { offset: cursor + pos as u64 });
        }
        Ok(end)
    }

    pub fn header(&self) -> &Header {
        &self.header
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The whole file.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    pub fn tensor_count(&self) -> usize {
        self.header.tensor_count as usize
    }

    /// Tensor `index` in directory (name) order.
    pub fn tensor_at(&self, index: usize) -> Result<Tensor<'a>, Error> {
        let index = u32::try_from(index).map_err(|_| Error::TooLargeForTarget { value: index as u64 })?;
        let e = Entry::decode(self.entry_bytes(index)?);
        let fail = |fault| Error::Tensor { index, name: e.display_name(), fault };
        let name = e.name.ok_or(fail(TensorFault::BadName))?;
        let dtype = Dtype::from_code(e.dtype).ok_or(fail(TensorFault::UnknownDtype(e.dtype)))?;
        let mut dims = [0usize; MAX_RANK];
        for (d, &raw) in dims.iter_mut().zip(e.dims.iter()) {
            *d = to_usize(raw)?;
        }
        let shape = Shape { rank: e.rank.min(MAX_RANK as u8), dims };
        let data_bytes = slice(self.bytes, e.data_offset, e.data_len)?;
        let scales_bytes = if dtype == Dtype::I8 { slice(self.bytes, e.scales_offset, e.scales_len)? } else { &[] };
        let misaligned = |_| fail(TensorFault::Misaligned { offset: e.data_offset });
        let data = match dtype {
            Dtype::F32 => TensorData::F32(bytemuck::try_cast_slice(data_bytes).map_err(misaligned)?),
            Dtype::F16 => TensorData::F16(bytemuck::try_cast_slice(data_bytes).map_err(misaligned)?),
            Dtype::I8 => TensorData::I8 {
                values: bytemuck::try_cast_slice(data_bytes).map_err(misaligned)?,
                scales: bytemuck::try_cast_slice(scales_bytes).map_err(misaligned)?,
            },
        };
        Ok(Tensor { name, shape, data, index, data_bytes, scales_bytes, crc: e.crc, scales_crc: e.scales_crc })
    }

    /// Looks a tensor up by name (binary search over the sorted directory).
    pub fn tensor(&self, name: &str) -> Result<Tensor<'a>, Error> {
        let (mut lo, mut hi) = (0usize, self.tensor_count());
        while lo < hi {
            let mid = lo + (hi - lo) / 2;
            let e = Entry::decode(self.entry_bytes(mid as u32)?);
            match e.name.unwrap_or("").cmp(name) {
                core::cmp::Ordering::Less => lo = mid + 1,
                core::cmp::Ordering::Greater => hi = mid,
                core::cmp::Ordering::Equal => return self.tensor_at(mid),
            }
        }
        Err(Error::MissingTensor { name: NameBuf::new(name.as_bytes()) })
    }

    /// All tensors in directory order.
    pub fn tensors(&self) -> impl Iterator<Item = Result<Tensor<'a>, Error>> + '_ {
        (0..self.tensor_count()).map(move |i| self.tensor_at(i))
    }

    /// Recomputes every tensor's CRC32C (O(file size)).
    pub fn verify_checksums(&self) -> Result<(), Error> {
        for t in self.tensors() {
            t?.verify()?;
        }
        Ok(())
    }
}
