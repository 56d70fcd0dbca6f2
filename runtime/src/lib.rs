//! `matchgs`: the integration layer between the `no_std` matcher and the world.
//!
//! * Without `std`: the C ABI ([`capi`]; header `include/matchgs.h`).
//! * With `std` (default): file loading, image I/O and the `matchgs` CLI, whose `datagen`
//!   commands drive the splat data generator (`matchgs-splat`) and whose `convert` drives
//!   `matchgs-convert`.
#![cfg_attr(not(feature = "std"), no_std)]

pub mod capi;
#[cfg(feature = "std")]
pub mod cli;
#[cfg(feature = "std")]
pub mod image_io;
#[cfg(feature = "std")]
pub mod threads;
#[cfg(feature = "std")]
pub mod viz;
