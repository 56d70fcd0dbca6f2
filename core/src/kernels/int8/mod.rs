//! int8 kernels: the 3x3 convolution and the linear layers on 8-bit weights, both running the
//! same integer row kernel (`row`) on activations quantized per call (`quantize`).

pub mod conv3x3;
pub mod linear;
#[cfg(target_arch = "aarch64")]
#[allow(unsafe_code)]
mod neon;
#[allow(unsafe_code)]
pub(crate) mod quantize;
#[allow(unsafe_code)]
pub(crate) mod row;
mod row_args;
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod x86;
