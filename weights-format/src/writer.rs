//! Writes `.mgw` files (std). The output always satisfies every rule the reader checks.

use half::f16;

use crate::config::{Key, ModelConfig};
use crate::crc32c::{crc32c, Crc32c};
use crate::format::*;

/// Owned tensor data handed to the writer.
#[derive(Clone, Debug, PartialEq)]
pub enum OwnedData {
    F32(Vec<f32>),
    F16(Vec<f16>),
    /// Symmetric per-output-channel int8: one scale per index of the first dimension.
    I8 {
        values: Vec<i8>,
        scales: Vec<f32>,
    },
}

impl OwnedData {
    pub fn dtype(&self) -> Dtype {
        match self {
            OwnedData::F32(_) => Dtype::F32,
            OwnedData::F16(_) => Dtype::F16,
            OwnedData::I8 { .. } => Dtype::I8,
        }
    }

    fn len(&self) -> usize {
        match self {
            OwnedData::F32(v) => v.len(),
            OwnedData::F16(v) => v.len(),
            OwnedData::I8 { values, .. } => values.len(),
        }
    }

    fn bytes(&self) -> &[u8] {
        match self {
            OwnedData::F32(v) => bytemuck::cast_slice(v),
            OwnedData::F16(v) => bytemuck::cast_slice(v),
            OwnedData::I8 { values, .. } => bytemuck::cast_slice(values),
        }
    }
}

/// Why the writer refused a tensor or a config.
#[derive(Debug, Clone, PartialEq)]
pub enum WriteError {
    BadName(String),
    DuplicateName(String),
    BadShape { name: String, reason: &'static str },
    LengthMismatch { name: String, expected: usize, found: usize },
    Config(crate::Error),
}

impl std::fmt::Display for WriteError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WriteError::BadName(n) => {
                write!(f, "tensor name {n:?} must be 1..={} bytes without NUL", NAME_FIELD_LEN - 1)
            }
            WriteError::DuplicateName(n) => write!(f, "tensor {n:?} added twice"),
            WriteError::BadShape { name, reason } => write!(f, "tensor {name:?}: {reason}"),
            WriteError::LengthMismatch { name, expected, found } => {
                write!(f, "tensor {name:?}: shape needs {expected} elements, data has {found}")
            }
            WriteError::Config(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for WriteError {}

struct Pending {
    name: String,
    dims: Vec<usize>,
    data: OwnedData,
}

/// The file `file` with its config replaced by `config` and every tensor copied as it is stored
/// (same dtype, values and scales): re-stamps a config field, such as `output.offset`, on an
/// existing file without re-converting it.
pub fn with_config(file: &crate::WeightsFile, config: ModelConfig) -> Result<Vec<u8>, WriteError> {
    use crate::TensorData;
    let mut w = Writer::new(config)?;
    for t in file.tensors() {
        let t = t.map_err(WriteError::Config)?;
        let data = match t.data {
            TensorData::F32(v) => OwnedData::F32(v.to_vec()),
            TensorData::F16(v) => OwnedData::F16(v.to_vec()),
            TensorData::I8 { values, scales } => OwnedData::I8 { values: values.to_vec(), scales: scales.to_vec() },
        };
        w.add(t.name, t.shape.dims(), data)?;
    }
    Ok(w.to_bytes())
}

/// Collects a config and tensors, then serialises them.
pub struct Writer {
    config: ModelConfig,
    tensors: Vec<Pending>,
}

impl Writer {
    pub fn new(config: ModelConfig) -> Result<Writer, WriteError> {
        config.validate().map_err(WriteError::Config)?;
        Ok(Writer { config, tensors: Vec::new() })
    }

    pub fn add(&mut self, name: &str, dims: &[usize], data: OwnedData) -> Result<(), WriteError> {
        if name.is_empty() || name.len() >= NAME_FIELD_LEN || name.as_bytes().contains(&0) {
            return Err(WriteError::BadName(name.to_string()));
        }
        if self.tensors.iter().any(|t| t.name == name) {
            return Err(WriteError::DuplicateName(name.to_string()));
        }
        let bad = |reason| Err(WriteError::BadShape { name: name.to_string(), reason });
        if dims.len() > MAX_RANK {
            return bad("rank exceeds 6");
        }
        if dims.contains(&0) {
            return bad("zero-sized dimension");
        }
        let numel: usize = dims.iter().product();
        if numel != data.len() {
            return Err(WriteError::LengthMismatch { name: name.to_string(), expected: numel, found: data.len() });
        }
        if let OwnedData::I8 { scales, .. } = &data {
            if dims.is_empty() {
                return bad("int8 tensors need at least one dimension");
            }
            if scales.len() != dims[0] {
                return bad("int8 scales must have one entry per index of the first dimension");
            }
            if scales.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
                return bad("int8 scales must be finite and positive");
            }
        }
        self.tensors.push(Pending { name: name.to_string(), dims: dims.to_vec(), data });
        Ok(())
    }

    /// Serialises the file: header, directory sorted by name, config, then 64-byte aligned data.
    pub fn to_bytes(mut self) -> Vec<u8> {
        self.tensors.sort_by(|a, b| a.name.as_bytes().cmp(b.name.as_bytes()));
        let mut records = [(0u32, 0u32, 0u64); Key::ALL.len()];
        let n_records = self.config.to_records(&mut records);
        let meta_end = HEADER_LEN + self.tensors.len() * ENTRY_LEN + n_records * 16;
        let data_offset = align(meta_end);

        // Lay out regions.
        let mut cursor = data_offset;
        let mut placed = Vec::with_capacity(self.tensors.len());
        for t in &self.tensors {
            let data_at = align(cursor);
            cursor = data_at + t.data.bytes().len();
            let scales_at = match &t.data {
                OwnedData::I8 { scales, .. } => {
                    let at = align(cursor);
                    cursor = at + scales.len() * 4;
                    at
                }
                _ => 0,
            };
            placed.push((data_at, scales_at));
        }
        let file_len = align(cursor);
        let mut out = vec![0u8; file_len];

        let quantized = self.tensors.iter().any(|t| t.data.dtype() != Dtype::F32);
        out[..8].copy_from_slice(&MAGIC);
        put16(&mut out, H_MAJOR, VERSION_MAJOR);
        put16(&mut out, H_MINOR, VERSION_MINOR);
        put32(&mut out, H_HEADER_LEN, HEADER_LEN as u32);
        put64(&mut out, H_FLAGS_REQUIRED, 0);
        put64(&mut out, H_FLAGS_OPTIONAL, if quantized { FLAG_QUANTIZED } else { 0 });
        put64(&mut out, H_FILE_LEN, file_len as u64);
        put32(&mut out, H_TENSOR_COUNT, self.tensors.len() as u32);
        put32(&mut out, H_CONFIG_COUNT, n_records as u32);
        put64(&mut out, H_DATA_OFFSET, data_offset as u64);

        for (i, (t, &(data_at, scales_at))) in self.tensors.iter().zip(&placed).enumerate() {
            let e = HEADER_LEN + i * ENTRY_LEN;
            out[e..e + t.name.len()].copy_from_slice(t.name.as_bytes());
            out[e + E_DTYPE] = t.data.dtype() as u8;
            out[e + E_QUANT] = if t.data.dtype() == Dtype::I8 { QUANT_SYMMETRIC_PER_CHANNEL } else { QUANT_NONE };
            out[e + E_RANK] = t.dims.len() as u8;
            let bytes = t.data.bytes();
            put32(&mut out, e + E_CRC, crc32c(bytes));
            for (k, &d) in t.dims.iter().enumerate() {
                put64(&mut out, e + E_DIMS + 8 * k, d as u64);
            }
            put64(&mut out, e + E_DATA_OFFSET, data_at as u64);
            put64(&mut out, e + E_DATA_LEN, bytes.len() as u64);
            out[data_at..data_at + bytes.len()].copy_from_slice(bytes);
            if let OwnedData::I8 { scales, .. } = &t.data {
                let sb: &[u8] = bytemuck::cast_slice(scales);
                put64(&mut out, e + E_SCALES_OFFSET, scales_at as u64);
                put64(&mut out, e + E_SCALES_LEN, sb.len() as u64);
                put32(&mut out, e + E_SCALES_CRC, crc32c(sb));
                out[scales_at..scales_at + sb.len()].copy_from_slice(sb);
            }
        }
        let cfg_at = HEADER_LEN + self.tensors.len() * ENTRY_LEN;
        for (i, &(key, kind, value)) in records[..n_records].iter().enumerate() {
            put32(&mut out, cfg_at + 16 * i, key);
            put32(&mut out, cfg_at + 16 * i + 4, kind);
            put64(&mut out, cfg_at + 16 * i + 8, value);
        }
        let crc = Crc32c::new().update(&out[..data_offset]).finish();
        put32(&mut out, H_META_CRC, crc);
        out
    }
}

/// Recomputes the metadata checksum of a serialised file in place (used by tests and tools that
/// patch headers on purpose).
pub fn reseal(file: &mut [u8]) {
    if file.len() < HEADER_LEN {
        return;
    }
    let data_offset = u64::from_le_bytes(file[H_DATA_OFFSET..H_DATA_OFFSET + 8].try_into().unwrap_or([0; 8]));
    let end = (data_offset as usize).min(file.len());
    put32(file, H_META_CRC, 0);
    let crc = Crc32c::new().update(&file[..end]).finish();
    put32(file, H_META_CRC, crc);
}

fn align(v: usize) -> usize {
    (v + ALIGN as usize - 1) & !(ALIGN as usize - 1)
}

fn put16(b: &mut [u8], at: usize, v: u16) {
    b[at..at + 2].copy_from_slice(&v.to_le_bytes());
}
fn put32(b: &mut [u8], at: usize, v: u32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}
fn put64(b: &mut [u8], at: usize, v: u64) {
    b[at..at + 8].copy_from_slice(&v.to_le_bytes());
}
