//! Weight quantizers (std): f32 -> f16, and f32 -> int8 symmetric per output channel.

use half::f16;

/// Rounds every value to the nearest f16 (ties to even).
pub fn to_f16(values: &[f32]) -> Vec<f16> {
    values.iter().map(|&v| f16::from_f32(v)).collect()
}

/// Symmetric per-output-channel int8: channel c (a contiguous run of `values.len() / channels`
/// values, i.e. the first dimension) gets `scale = max|w| / qmax` and `q = round(w / scale)`
/// clamped to `[-qmax, qmax]`. An all-zero channel gets scale 1 so every scale stays positive.
///
/// `qmax` is 127 for full int8 (what `.mgw` files store); smaller values give fewer bits.
///
/// Returns `None` if `channels` is zero or does not divide the length, or `qmax` is not in 1..=127,
/// or a value is not finite.
pub fn to_i8_per_channel(values: &[f32], channels: usize, qmax: i8) -> Option<(Vec<i8>, Vec<f32>)> {
    if channels == 0 || !values.len().is_multiple_of(channels) || qmax < 1 || values.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let per = values.len() / channels;
    let mut q = Vec::with_capacity(values.len());
    let mut scales = Vec::with_capacity(channels);
    for row in values.chunks(per.max(1)).take(channels) {
        let max = row.iter().fold(0.0f32, |m, &v| m.max(v.abs()));
        let scale = if max > 0.0 { max / qmax as f32 } else { 1.0 };
        let scale = if scale > 0.0 && scale.is_finite() { scale } else { f32::MIN_POSITIVE };
        scales.push(scale);
        let lim = qmax as f32;
        q.extend(row.iter().map(|&v| (v / scale).round().clamp(-lim, lim) as i8));
    }
    Some((q, scales))
}

/// Dequantizes int8 values with their per-channel scales.
pub fn dequantize_i8(values: &[i8], scales: &[f32]) -> Vec<f32> {
    if scales.is_empty() {
        return Vec::new();
    }
    let per = values.len() / scales.len();
    values.iter().enumerate().map(|(i, &q)| q as f32 * scales[(i / per.max(1)).min(scales.len() - 1)]).collect()
}
