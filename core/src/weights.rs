//! Validated tensor lookups in a `.mgw` file, by the deploy-form names of the reference.
//!
//! The same functions serve model building (where every tensor the config implies is checked
//! once: presence, dtype, shape) and inference (where they hand out the borrowed `&[f32]`).

use core::fmt::Write;

use matchgs_weights::{Dtype, NameBuf, TensorData, WeightsFile};

use crate::error::{Error, ShapeBuf};

/// A tensor name built on the stack.
pub(crate) struct Name {
    buf: [u8; 64],
    len: usize,
}

impl Name {
    pub(crate) fn new(args: core::fmt::Arguments) -> Name {
        let mut n = Name { buf: [0; 64], len: 0 };
        let _ = n.write_fmt(args);
        n
    }

    pub(crate) fn as_str(&self) -> &str {
        core::str::from_utf8(self.buf.get(..self.len).unwrap_or(&[])).unwrap_or("")
    }
}

impl Write for Name {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        let b = s.as_bytes();
        let dst = self.buf.get_mut(self.len..self.len + b.len()).ok_or(core::fmt::Error)?;
        dst.copy_from_slice(b);
        self.len += b.len();
        Ok(())
    }
}

macro_rules! name {
    ($($t:tt)*) => { $crate::weights::Name::new(format_args!($($t)*)) };
}
pub(crate) use name;

/// The f32 data of tensor `name`, which must have exactly `dims`.
pub(crate) fn get<'a>(file: &WeightsFile<'a>, name: &Name, dims: &[usize]) -> Result<&'a [f32], Error> {
    let n = name.as_str();
    let t = file.tensor(n)?;
    let data = match t.data {
        TensorData::F32(v) => v,
        TensorData::F16(_) => {
            return Err(Error::UnsupportedDtype { name: NameBuf::new(n.as_bytes()), dtype: Dtype::F16 })
        }
        TensorData::I8 { .. } => {
            return Err(Error::UnsupportedDtype { name: NameBuf::new(n.as_bytes()), dtype: Dtype::I8 })
        }
    };
    if t.shape.dims() != dims {
        return Err(Error::WrongShape {
            name: NameBuf::new(n.as_bytes()),
            expected: ShapeBuf::new(dims),
            found: ShapeBuf::new(t.shape.dims()),
        });
    }
    Ok(data)
}
