//! The error type of the matcher. Every fallible entry point returns `Result<_, Error>`; nothing in
//! this crate panics on input.

use core::fmt;

use matchgs_weights::NameBuf;

/// A tensor shape small enough to carry in an error value (rank <= 6; dimensions saturate at
/// `u32::MAX`).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct ShapeBuf {
    rank: u8,
    dims: [u32; 6],
}

impl ShapeBuf {
    /// A shape from `dims` (dimensions past the sixth are dropped).
    pub fn new(dims: &[usize]) -> ShapeBuf {
        let mut d = [0u32; 6];
        let rank = dims.len().min(6);
        for (slot, &v) in d.iter_mut().zip(dims.iter()) {
            *slot = u32::try_from(v).unwrap_or(u32::MAX);
        }
        ShapeBuf { rank: rank as u8, dims: d }
    }

    pub fn dims(&self) -> &[u32] {
        self.dims.get(..self.rank as usize).unwrap_or(&[])
    }
}

impl fmt::Debug for ShapeBuf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

impl fmt::Display for ShapeBuf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[")?;
        for (k, d) in self.dims().iter().enumerate() {
            if k > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{d}")?;
        }
        f.write_str("]")
    }
}

/// What went wrong.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Error {
    /// An image side is below the 32-pixel minimum.
    ImageTooSmall { image: u8, width: usize, height: usize },
    /// An image side is not a multiple of 32 (the 1/8 coarse grid times the 4x4 aggregation).
    SizeNotMultipleOf32 { image: u8, width: usize, height: usize },
    /// An image is larger than the RoPE tables of the reference allow (aggregated grid over 256).
    ImageTooLarge { image: u8, width: usize, height: usize, max: usize },
    /// The pixel buffer is shorter than `stride * (height - 1) + width`, or the stride is below the width.
    BadImageBuffer { image: u8, needed: usize, found: usize },
    /// The caller's workspace is smaller than [`workspace_len`](crate::workspace_len) says.
    WorkspaceTooSmall { needed: usize, found: usize },
    /// A size computation overflowed `usize` (absurd image or model dimensions).
    SizeOverflow,
    /// The weights file lacks a tensor this architecture needs.
    MissingTensor { name: NameBuf },
    /// A tensor has the wrong shape: the weights are for another architecture.
    WrongShape { name: NameBuf, expected: ShapeBuf, found: ShapeBuf },
    /// A configuration this implementation does not run (with the reason).
    UnsupportedConfig { reason: &'static str },
    /// A [`Stream`](crate::Stream) call it cannot serve: an empty or missing slot, a frame of
    /// another size, a workspace that holds another stream (with the reason).
    Stream { reason: &'static str },
    /// The weights file itself is invalid.
    Weights(matchgs_weights::Error),
    /// An internal consistency check failed (a bug; please report it). Never a panic.
    Internal { what: &'static str },
}

impl From<matchgs_weights::Error> for Error {
    fn from(e: matchgs_weights::Error) -> Error {
        match e {
            matchgs_weights::Error::MissingTensor { name } => Error::MissingTensor { name },
            other => Error::Weights(other),
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::ImageTooSmall { image, width, height } => {
                write!(f, "image {image} is {width}x{height}; both sides must be at least 32 pixels")
            }
            Error::SizeNotMultipleOf32 { image, width, height } => {
                write!(f, "image {image} is {width}x{height}; width and height must be multiples of 32 (resize first)")
            }
            Error::ImageTooLarge { image, width, height, max } => {
                write!(f, "image {image} is {width}x{height}; sides above {max} pixels are not supported")
            }
            Error::BadImageBuffer { image, needed, found } => {
                write!(f, "image {image}: pixel buffer has {found} bytes, its width, height and stride need {needed}")
            }
            Error::WorkspaceTooSmall { needed, found } => {
                write!(f, "workspace is {found} bytes, {needed} are needed (see workspace_len)")
            }
            Error::SizeOverflow => write!(f, "image or model dimensions overflow the address space"),
            Error::MissingTensor { name } => {
                write!(f, "weights for another architecture: tensor {:?} is missing", name.as_str())
            }
            Error::WrongShape { name, expected, found } => write!(
                f,
                "weights for another architecture: tensor {:?} has shape {found}, the config needs {expected}",
                name.as_str()
            ),
            Error::UnsupportedConfig { reason } => write!(f, "unsupported model configuration: {reason}"),
            Error::Stream { reason } => write!(f, "stream: {reason}"),
            Error::Weights(e) => write!(f, "{e}"),
            Error::Internal { what } => write!(f, "internal error ({what}); please report this"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for Error {}

/// Shorthand for internal consistency failures.
pub(crate) const fn internal(what: &'static str) -> Error {
    Error::Internal { what }
}
