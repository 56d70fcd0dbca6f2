//! Minimal NumPy `.npy` (format 1.0) writing and reading for f32, f64 and i64 arrays, little-endian,
//! C order: what `--dump`, the data generator and the parity tests exchange with Python.

use std::path::Path;

/// Element types we exchange.
pub trait NpyElement: Copy {
    const DESCR: &'static str;
    fn write_le(self, out: &mut Vec<u8>);
    fn read_le(bytes: &[u8]) -> Self;
    const SIZE: usize;
}

macro_rules! npy_elem {
    ($t:ty, $descr:expr) => {
        impl NpyElement for $t {
            const DESCR: &'static str = $descr;
            const SIZE: usize = core::mem::size_of::<$t>();
            fn write_le(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            fn read_le(bytes: &[u8]) -> Self {
                <$t>::from_le_bytes(bytes.try_into().unwrap_or([0; core::mem::size_of::<$t>()]))
            }
        }
    };
}
npy_elem!(f32, "<f4");
npy_elem!(f64, "<f8");
npy_elem!(i64, "<i8");
npy_elem!(u8, "|u1");
npy_elem!(i32, "<i4");

/// Serialises `data` with `shape` as a `.npy` byte vector.
pub fn to_bytes<T: NpyElement>(data: &[T], shape: &[usize]) -> Vec<u8> {
    let shape_str = match shape.len() {
        1 => format!("({},)", shape[0]),
        _ => format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut header = format!("{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}", T::DESCR, shape_str);
    // Pad so that magic(6) + version(2) + len(2) + header + '\n' is a multiple of 64.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * T::SIZE);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &v in data {
        v.write_le(&mut out);
    }
    out
}

/// Writes a `.npy` file atomically (see [`crate::atomic_file`]).
pub fn write<T: NpyElement>(path: &Path, data: &[T], shape: &[usize]) -> std::io::Result<()> {
    let expected: usize = shape.iter().product();
    if expected != data.len() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("npy shape {shape:?} needs {expected} values, got {}", data.len()),
        ));
    }
    crate::atomic_file::write(path, &to_bytes(data, shape))
}

/// Reads a `.npy` array of element type `T` (little-endian, C order). Returns data and shape.
pub fn read<T: NpyElement>(path: &Path) -> Result<(Vec<T>, Vec<usize>), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    parse(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// Parses `.npy` bytes (versions 1 and 2).
pub fn parse<T: NpyElement>(bytes: &[u8]) -> Result<(Vec<T>, Vec<usize>), String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file".into());
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header =
        bytes.get(start..start + hlen).and_then(|h| std::str::from_utf8(h).ok()).ok_or("truncated .npy header")?;
    if !header.contains(&format!("'descr': '{}'", T::DESCR)) {
        return Err(format!("expected dtype {}, header is {header}", T::DESCR));
    }
    if header.contains("'fortran_order': True") {
        return Err("Fortran-order arrays are not supported".into());
    }
    let shape_src = header
        .split("'shape':")
        .nth(1)
        .and_then(|s| s.split('(').nth(1))
        .and_then(|s| s.split(')').next())
        .ok_or("no shape in .npy header")?;
    let shape: Vec<usize> = shape_src
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|e| format!("bad shape {shape_src:?}: {e}")))
        .collect::<Result<_, _>>()?;
    let n: usize = shape.iter().product();
    let body = &bytes[start + hlen..];
    if body.len() != n * T::SIZE {
        return Err(format!("data is {} bytes, shape {shape:?} needs {}", body.len(), n * T::SIZE));
    }
    Ok((body.chunks_exact(T::SIZE).map(T::read_le).collect(), shape))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_shapes_and_types() {
        let v: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        let b = to_bytes(&v, &[3, 4]);
        assert_eq!(b.len() % 64, (12 * 4));
        let (back, shape) = parse::<f32>(&b).unwrap();
        assert_eq!((back, shape), (v, vec![3, 4]));
        let ids: Vec<i64> = vec![-1, 5, 7];
        let (back, shape) = parse::<i64>(&to_bytes(&ids, &[3])).unwrap();
        assert_eq!((back, shape), (ids, vec![3]));
        assert!(parse::<f64>(&to_bytes(&[1.0f32], &[1])).is_err());
        let (e, s) = parse::<f32>(&to_bytes::<f32>(&[], &[0, 2])).unwrap();
        assert!(e.is_empty() && s == vec![0, 2]);
    }
}
