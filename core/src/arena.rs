//! Carving the caller's workspace into typed regions, and the one declaration of a stage's
//! scratch layout ([`scratch_layout!`]).
//!
//! Every region starts 64-byte aligned (the first up-to-63 bytes of the caller's buffer are
//! skipped to align it, which is why workspace lengths include 64 bytes of slack). A leaf module:
//! the stages import it, and [`workspace`](crate::workspace) composes their layouts.

use crate::error::{internal, Error};

/// Alignment of every region.
pub(crate) const ALIGN: usize = 64;

pub(crate) fn mul(a: usize, b: usize) -> Result<usize, Error> {
    a.checked_mul(b).ok_or(Error::SizeOverflow)
}

pub(crate) fn sum(parts: &[usize]) -> Result<usize, Error> {
    parts.iter().try_fold(0usize, |acc, &p| acc.checked_add(p).ok_or(Error::SizeOverflow))
}

/// Bytes of a region of `n` elements of `T`, rounded up to the alignment.
pub(crate) fn region_bytes<T>(n: usize) -> Result<usize, Error> {
    let b = mul(n, core::mem::size_of::<T>())?;
    b.checked_add(ALIGN - 1).map(|v| v / ALIGN * ALIGN).ok_or(Error::SizeOverflow)
}

/// Cuts 64-byte aligned typed regions off the front of a byte buffer.
pub(crate) struct Arena<'a> {
    rest: &'a mut [u8],
}

impl<'a> Arena<'a> {
    /// Aligns the start of `buf`.
    pub(crate) fn new(buf: &'a mut [u8]) -> Arena<'a> {
        let skip = buf.as_ptr().align_offset(ALIGN).min(buf.len());
        let (_, rest) = buf.split_at_mut(skip);
        Arena { rest }
    }

    /// The next region of `n` elements of `T`.
    pub(crate) fn take<T: bytemuck::Pod>(&mut self, n: usize) -> Result<&'a mut [T], Error> {
        let len = region_bytes::<T>(n)?;
        if self.rest.len() < len {
            return Err(internal("workspace region does not fit"));
        }
        let (head, tail) = core::mem::take(&mut self.rest).split_at_mut(len);
        self.rest = tail;
        let used = mul(n, core::mem::size_of::<T>())?;
        let head = head.get_mut(..used).ok_or(internal("workspace region"))?;
        bytemuck::try_cast_slice_mut(head).map_err(|_| internal("workspace alignment"))
    }

    pub(crate) fn f32s(&mut self, n: usize) -> Result<&'a mut [f32], Error> {
        self.take(n)
    }

    /// Everything left.
    pub(crate) fn rest(self) -> &'a mut [u8] {
        self.rest
    }
}

/// Declares a stage's scratch once: a struct of element counts (`$Sizes`, which the stage's
/// `plan` fills), the struct of regions the stage runs on (`$Scratch<'a>`), and, from the same
/// field list, `$Sizes::bytes` (what the workspace reserves) and `$Sizes::carve` (cutting the
/// regions from an [`Arena`]), so the layout cannot disagree with its size.
macro_rules! scratch_layout {
    (
        $(#[$sm:meta])* $vis:vis struct $sizes:ident;
        $(#[$rm:meta])* struct $scratch:ident {
            $( $(#[$fm:meta])* $field:ident: $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$sm])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
        $vis struct $sizes {
            $( $(#[$fm])* pub $field: usize, )*
        }

        $(#[$rm])*
        $vis struct $scratch<'a> {
            $( $(#[$fm])* pub $field: &'a mut [$ty], )*
        }

        impl $sizes {
            /// Bytes of the regions, each rounded up to the workspace alignment.
            pub fn bytes(&self) -> Result<usize, $crate::Error> {
                $crate::arena::sum(&[$( $crate::arena::region_bytes::<$ty>(self.$field)? ),*])
            }

            /// Cuts the regions off the front of `arena`.
            #[allow(dead_code)]
            pub(crate) fn carve<'a>(&self, arena: &mut $crate::arena::Arena<'a>) -> Result<$scratch<'a>, $crate::Error> {
                Ok($scratch { $( $field: arena.take::<$ty>(self.$field)?, )* })
            }
        }
    };
}
pub(crate) use scratch_layout;
