//! NumPy `.npy` writing and reading (through `ndarray-npy`), little-endian, C order: what `--dump`,
//! the data generator and the parity tests exchange with Python. A thin wrapper over flat `Vec`s and
//! shapes, the form the callers keep their arrays in.

use std::path::Path;

use ndarray::{ArrayD, ArrayViewD, IxDyn};
use ndarray_npy::{ReadNpyExt, ReadableElement, WritableElement, WriteNpyExt};

/// Element types we exchange (every `ndarray-npy` primitive: f32, f64, i32, i64, u8, ...).
pub trait NpyElement: ReadableElement + WritableElement + Clone {}
impl<T: ReadableElement + WritableElement + Clone> NpyElement for T {}

fn invalid(e: impl std::fmt::Display) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::InvalidInput, e.to_string())
}

/// Serialises `data` with `shape` as a `.npy` byte vector.
pub fn to_bytes<T: NpyElement>(data: &[T], shape: &[usize]) -> std::io::Result<Vec<u8>> {
    let a = ArrayViewD::from_shape(IxDyn(shape), data)
        .map_err(|_| invalid(format!("npy shape {shape:?} does not hold {} values", data.len())))?;
    let mut out = Vec::new();
    a.write_npy(&mut out).map_err(invalid)?;
    Ok(out)
}

/// Writes a `.npy` file atomically (see [`crate::atomic_file`]).
pub fn write<T: NpyElement>(path: &Path, data: &[T], shape: &[usize]) -> std::io::Result<()> {
    crate::atomic_file::write(path, &to_bytes(data, shape)?)
}

/// Reads a `.npy` array of element type `T`. Returns data (C order) and shape.
pub fn read<T: NpyElement>(path: &Path) -> Result<(Vec<T>, Vec<usize>), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    parse(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// Parses `.npy` bytes.
pub fn parse<T: NpyElement>(bytes: &[u8]) -> Result<(Vec<T>, Vec<usize>), String> {
    let a = ArrayD::<T>::read_npy(bytes).map_err(|e| e.to_string())?;
    let shape = a.shape().to_vec();
    let data = if a.is_standard_layout() { a.into_raw_vec_and_offset().0 } else { a.iter().cloned().collect() };
    Ok((data, shape))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_shapes_and_types() {
        let v: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        let b = to_bytes(&v, &[3, 4]).unwrap();
        assert_eq!(b.len() % 64, (12 * 4));
        let (back, shape) = parse::<f32>(&b).unwrap();
        assert_eq!((back, shape), (v, vec![3, 4]));
        let ids: Vec<i64> = vec![-1, 5, 7];
        let (back, shape) = parse::<i64>(&to_bytes(&ids, &[3]).unwrap()).unwrap();
        assert_eq!((back, shape), (ids, vec![3]));
        assert!(parse::<f64>(&to_bytes(&[1.0f32], &[1]).unwrap()).is_err());
        let (e, s) = parse::<f32>(&to_bytes::<f32>(&[], &[0, 2]).unwrap()).unwrap();
        assert!(e.is_empty() && s == vec![0, 2]);
        assert!(to_bytes(&[1u8, 2], &[3]).is_err());
    }
}
