//! `matchgs-core`: frozen coarse-to-fine matching without heap.
#![cfg_attr(not(feature = "std"), no_std)]
