//! Validated tensor lookups in a `.mgw` file, by the deploy-form names of the reference.
//!
//! The same loader serves model building (where every tensor the config implies is checked once:
//! presence, shape) and inference (where it hands out `&[f32]`: borrowed for f32 files, widened
//! into the workspace for f16 and int8 ones).

use core::fmt::Write;

use matchgs_weights::{NameBuf, TensorData, WeightsFile};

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

/// Hands out tensors as f32 slices: f32 tensors borrowed from the file, f16 and int8 ones
/// (`value = q * scale[channel]`, channel = first dimension) widened into a buffer, front to back.
///
/// One loader serves one phase's tensors; the workspace's dequantization region is sized for the
/// largest phase ([`dequant_len`](crate::workspace::Plan)). A checking loader (no buffer) only
/// validates names, shapes and dtypes and hands out empty slices for the non-f32 tensors.
pub(crate) struct Loader<'s> {
    file: WeightsFile<'s>,
    buf: &'s mut [f32],
    check_only: bool,
    int8_kernels: bool,
}

impl<'s> Loader<'s> {
    pub(crate) fn new(file: &WeightsFile<'s>, buf: &'s mut [f32]) -> Loader<'s> {
        Loader { file: *file, buf, check_only: false, int8_kernels: false }
    }

    pub(crate) fn check(file: &WeightsFile<'s>) -> Loader<'s> {
        Loader { file: *file, buf: &mut [], check_only: true, int8_kernels: false }
    }

    /// Tells the loader whether the integer kernels will run the int8 tensors handed out by
    /// [`Loader::conv3x3`] and [`Loader::get_unless_int8`], which then skip widening them.
    pub(crate) fn int8_kernels(mut self, on: bool) -> Loader<'s> {
        self.int8_kernels = on;
        self
    }

    /// [`Loader::get`], but an int8 tensor comes back empty when the integer kernels run it
    /// ([`Loader::int8_kernels`]): the caller uses the stored int8 data instead.
    pub(crate) fn get_unless_int8(&mut self, name: &Name, dims: &[usize]) -> Result<&'s [f32], Error> {
        let t = self.checked(name, dims)?;
        if self.runs_int8(&t) {
            return Ok(&[]);
        }
        self.as_f32(t)
    }

    /// Two matrices that run on the integer kernel only together (an MLP): both as
    /// [`Loader::get_unless_int8`] when both are stored as int8, else both widened
    /// ([`Loader::get`]).
    pub(crate) fn get_pair_unless_int8(
        &mut self,
        (n0, d0): (&Name, &[usize]),
        (n1, d1): (&Name, &[usize]),
    ) -> Result<(&'s [f32], &'s [f32]), Error> {
        let is_int8 = |d: TensorData| matches!(d, TensorData::I8 { .. });
        if is_int8(self.raw(n0)?) && is_int8(self.raw(n1)?) {
            Ok((self.get_unless_int8(n0, d0)?, self.get_unless_int8(n1, d1)?))
        } else {
            Ok((self.get(n0, d0)?, self.get(n1, d1)?))
        }
    }

    /// Whether `t` is int8 and the integer kernels will run it.
    fn runs_int8(&self, t: &matchgs_weights::Tensor) -> bool {
        self.int8_kernels && matches!(t.data, TensorData::I8 { .. })
    }

    /// The tensor `name`, which must have exactly `dims`, as f32.
    pub(crate) fn get(&mut self, name: &Name, dims: &[usize]) -> Result<&'s [f32], Error> {
        let t = self.checked(name, dims)?;
        self.as_f32(t)
    }

    /// `t` borrowed (f32) or widened into the buffer.
    fn as_f32(&mut self, t: matchgs_weights::Tensor<'s>) -> Result<&'s [f32], Error> {
        if let TensorData::F32(v) = t.data {
            return Ok(v);
        }
        if self.check_only {
            return Ok(&[]);
        }
        let dst = self.take(t.shape.numel())?;
        widen(&t.data, t.shape.dims().first().copied().unwrap_or(1), dst)?;
        Ok(dst)
    }

    /// Tensor `name`, which must have exactly `dims`.
    fn checked(&self, name: &Name, dims: &[usize]) -> Result<matchgs_weights::Tensor<'s>, Error> {
        let n = name.as_str();
        let t = self.file.tensor(n)?;
        if t.shape.dims() != dims {
            return Err(Error::WrongShape {
                name: NameBuf::new(n.as_bytes()),
                expected: ShapeBuf::new(dims),
                found: ShapeBuf::new(t.shape.dims()),
            });
        }
        Ok(t)
    }

    /// The next `len` floats of the buffer.
    fn take(&mut self, len: usize) -> Result<&'s mut [f32], Error> {
        if self.buf.len() < len {
            return Err(crate::error::internal("dequantization region too small"));
        }
        let (dst, rest) = core::mem::take(&mut self.buf).split_at_mut(len);
        self.buf = rest;
        Ok(dst)
    }

    /// The 3x3 convolution weight `name` (`X.weight`, exactly `dims`) as f32, with its optional
    /// `X.diag` (`[c]`, square convolutions only: int8 files keep the diagonal centre taps apart,
    /// see `matchgs_weights::convert::to_mgw`) added back in; returns the diagonal too.
    pub(crate) fn conv3x3(&mut self, name: &Name, dims: &[usize]) -> Result<(&'s [f32], Option<&'s [f32]>), Error> {
        let dn = Name::new(format_args!("{}.diag", name.as_str().trim_end_matches(".weight")));
        let diag = match self.file.tensor(dn.as_str()) {
            Ok(_) => {
                let c = dims.first().copied().unwrap_or(0);
                if dims != [c, c, 3, 3] {
                    return Err(Error::UnsupportedConfig { reason: "a .diag tensor on a non-square 3x3 convolution" });
                }
                Some(self.get(&dn, &[c])?)
            }
            Err(matchgs_weights::Error::MissingTensor { .. }) => None,
            Err(e) => return Err(e.into()),
        };
        let Some(diag) = diag else { return Ok((self.get_unless_int8(name, dims)?, None)) };
        let t = self.checked(name, dims)?;
        if self.check_only || self.runs_int8(&t) {
            return Ok((&[], Some(diag)));
        }
        // W + diag at [co][co][1][1], in the buffer.
        let dst = self.take(t.shape.numel())?;
        widen(&t.data, dims.first().copied().unwrap_or(1), dst)?;
        let c = diag.len();
        for (co, &d) in diag.iter().enumerate() {
            if let Some(v) = dst.get_mut((co * c + co) * 9 + 4) {
                *v += d;
            }
        }
        Ok((dst, Some(diag)))
    }

    /// The raw data of tensor `name` (already checked by [`Loader::get`] or validation).
    pub(crate) fn raw(&self, name: &Name) -> Result<TensorData<'s>, Error> {
        Ok(self.file.tensor(name.as_str())?.data)
    }
}

/// Writes `data` (`channels` rows along the first dimension) as f32 into `dst`.
fn widen(data: &TensorData, channels: usize, dst: &mut [f32]) -> Result<(), Error> {
    match *data {
        TensorData::F32(v) => dst.copy_from_slice(v.get(..dst.len()).unwrap_or(&[])),
        TensorData::F16(v) => {
            for (d, h) in dst.iter_mut().zip(v) {
                *d = h.to_f32();
            }
        }
        TensorData::I8 { values, scales } => {
            let per = dst.len() / channels.max(1);
            if scales.len() < channels || values.len() < dst.len() {
                return Err(crate::error::internal("int8 tensor scales"));
            }
            for ((row, q), &s) in dst.chunks_mut(per.max(1)).zip(values.chunks(per.max(1))).zip(scales) {
                for (d, &v) in row.iter_mut().zip(q) {
                    *d = v as f32 * s;
                }
            }
        }
    }
    Ok(())
}
