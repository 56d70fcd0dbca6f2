//! Reads a safetensors file into an f32 state dict (std).

use std::collections::BTreeMap;

use safetensors::{Dtype as StDtype, SafeTensors};

/// One imported tensor, widened to f32.
#[derive(Clone, Debug, PartialEq)]
pub struct ImportedTensor {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// Tensor name -> tensor, in name order.
pub type StateDict = BTreeMap<String, ImportedTensor>;

/// Why a safetensors file could not be imported.
#[derive(Debug, Clone, PartialEq)]
pub enum ImportError {
    /// The bytes are not a valid safetensors file.
    Format(String),
    /// A floating-point-model tensor has a dtype we do not convert.
    UnsupportedDtype { name: String, dtype: String },
}

impl std::fmt::Display for ImportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ImportError::Format(e) => write!(f, "not a valid safetensors file: {e}"),
            ImportError::UnsupportedDtype { name, dtype } => {
                write!(f, "tensor {name:?} has dtype {dtype}; only F32, F16, BF16 and F64 are converted")
            }
        }
    }
}

impl std::error::Error for ImportError {}

/// A safetensors library error as a sentence (its variant names mean little to a user).
pub fn describe(e: &safetensors::SafeTensorError) -> String {
    use safetensors::SafeTensorError as E;
    match e {
        E::InvalidHeader => "its JSON header is not valid UTF-8 text".into(),
        E::InvalidHeaderStart => "its header does not start with '{' (is this a safetensors file?)".into(),
        E::InvalidHeaderDeserialization => "its header is not valid JSON".into(),
        E::HeaderTooLarge => {
            "the first 8 bytes declare a header larger than 100 MB: this is not a safetensors file (or it is damaged)"
                .into()
        }
        E::HeaderTooSmall => "the file is shorter than the 8-byte header length".into(),
        E::InvalidHeaderLength => "the declared header length runs past the end of the file (truncated?)".into(),
        E::TensorNotFound(n) => format!("tensor {n:?} is not in the file"),
        E::TensorInvalidInfo => "a tensor's dtype, shape and byte offsets disagree".into(),
        E::InvalidOffset(n) => format!("the byte offsets of tensor {n:?} are invalid (overlapping or out of order)"),
        E::IoError(e) => format!("read error: {e}"),
        E::JsonError(e) => format!("its header is not valid JSON: {e}"),
        E::InvalidTensorView(d, shape, len) => {
            format!("a {d:?} tensor of shape {shape:?} does not fit its {len} bytes")
        }
        E::MetadataIncompleteBuffer => {
            "the tensors do not cover the data section exactly (the file is truncated, or has bytes after the last tensor)"
                .into()
        }
        E::ValidationOverflow => "a tensor's shape is so large that its size overflows (damaged header)".into(),
    }
}

/// Parses safetensors bytes. Float tensors are widened to f32 exactly (F16, BF16) or rounded (F64).
/// Integer tensors named `*num_batches_tracked` are dropped; any other non-float tensor is an error.
pub fn import(bytes: &[u8]) -> Result<StateDict, ImportError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| ImportError::Format(describe(&e)))?;
    let mut out = StateDict::new();
    for (name, view) in st.tensors() {
        let data = view.data();
        let values: Vec<f32> = match view.dtype() {
            StDtype::F32 => data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            StDtype::F16 => data.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            StDtype::BF16 => data.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            StDtype::F64 => {
                data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32).collect()
            }
            _ if name.ends_with("num_batches_tracked") => continue,
            other => return Err(ImportError::UnsupportedDtype { name, dtype: format!("{other:?}") }),
        };
        out.insert(name, ImportedTensor { shape: view.shape().to_vec(), values });
    }
    Ok(out)
}

/// The string metadata of a safetensors file (its header's `__metadata__`; empty when absent).
pub fn metadata(bytes: &[u8]) -> Result<BTreeMap<String, String>, ImportError> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| ImportError::Format(describe(&e)))?;
    Ok(meta.metadata().iter().flatten().map(|(k, v)| (k.clone(), v.clone())).collect())
}

/// Serialises an f32 state dict as safetensors (used by tests and tools). Fails if a tensor's
/// shape does not match its number of values.
pub fn export(dict: &StateDict) -> Result<Vec<u8>, ImportError> {
    export_with_metadata(dict, &BTreeMap::new())
}

/// [`export`] with string metadata in the header's `__metadata__`.
pub fn export_with_metadata(dict: &StateDict, metadata: &BTreeMap<String, String>) -> Result<Vec<u8>, ImportError> {
    let mut views = Vec::with_capacity(dict.len());
    for (k, t) in dict {
        let bytes: &[u8] = bytemuck::cast_slice(&t.values);
        let view = safetensors::tensor::TensorView::new(StDtype::F32, t.shape.clone(), bytes)
            .map_err(|e| ImportError::Format(format!("tensor {k:?}: {e}")))?;
        views.push((k.clone(), view));
    }
    let meta = (!metadata.is_empty()).then(|| metadata.iter().map(|(k, v)| (k.clone(), v.clone())).collect());
    safetensors::serialize(views, &meta).map_err(|e| ImportError::Format(e.to_string()))
}
