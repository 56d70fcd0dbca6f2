//! `matchgs`: the integration layer between the `no_std` matcher and the world.
//!
//! * Without `std`: the C ABI ([`capi`]; header `include/matchgs.h`).
//! * With `std` (default): file loading, image I/O, the `matchgs` CLI and the splat data
//!   generator.
#![cfg_attr(not(feature = "std"), no_std)]

#[cfg(feature = "std")]
pub mod atomic_file;
pub mod capi;
#[cfg(feature = "std")]
pub mod cli;
#[cfg(feature = "std")]
pub mod image_io;
#[cfg(feature = "std")]
pub mod npy;
#[cfg(feature = "std")]
pub mod splat;
#[cfg(feature = "std")]
pub mod threads;
#[cfg(feature = "std")]
pub mod viz;
