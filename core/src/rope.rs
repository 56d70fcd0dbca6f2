//! Rotary position encoding of the coarse self-attention layers, exactly as upstream builds its
//! tables (`RoPEPositionEncodingSine` with `ropefp16=True`):
//!
//! * positions are 1-based on the *aggregated* grid and rescaled in f32:
//!   `pos_y = f32(f32(i + 1) * npe[0]) / npe[2]`, `pos_x = f32(f32(j + 1) * npe[1]) / npe[3]`;
//! * frequencies `w_f = exp(f32(f) * f32(-ln(10000) / (d/4)))` for `f = 0 .. d/4`, the exponential
//!   rounded as the reference rounds it (see [`frequency`]);
//! * channel `c` uses pair `p = c / 2`, frequency `f = c / 4`, and axis `p % 2` (0 = row, 1 = column);
//! * `sin` and `cos` of `pos * w_f` are computed in f32 and **rounded to f16** (the reference keeps
//!   its tables in half precision in every mode), then multiplied in f32:
//!   `y[2p] = x[2p]*cos - x[2p+1]*sin`, `y[2p+1] = x[2p+1]*cos + x[2p]*sin`.
//!
//! Tables are computed on the fly per grid position instead of being stored (256x256 positions
//! x d channels in the reference).
//!
//! Bit-exactness: sine and cosine are the correctly rounded f32 values of the f32 angle
//! (computed in f64, then rounded), which after the f16 rounding reproduces the reference's
//! tables for every tested configuration (d in {32, 48, 64, 128, 256} with npe test sizes 832,
//! 640, 1152: all 256x256 positions identical; a few entries of exotic npe ratios can differ by one
//! f16 step). The reference's `torch.exp` (MKL on x86, torch 2.15) is not correctly rounded for
//! about 1 % of the frequency arguments, and a one-ulp difference in a frequency changes many
//! table entries, so [`frequency`] applies the reference's recorded roundings for every
//! `d_model <= 1024` (table [`EXP_EXCEPTIONS`], generated from the reference).

use half::f16;

use crate::error::{internal, Error};

/// Largest aggregated grid side the reference tables cover (`max_shape=(256, 256)`).
pub const MAX_GRID: usize = 256;

/// Where the reference's f32 `exp` of a RoPE frequency argument is one ulp off the correctly
/// rounded value: entries `(d/4) << 16 | f << 1 | up`, sorted; `up = 1` means the reference is one
/// ulp above. Generated for every `d_model` in `4..=1024` (multiples of 4) by comparing
/// `torch.exp(torch.arange(0, d//4).float() * (-math.log(10000.0) / (d//4)))` with the correctly
/// rounded exponential (torch 2.15.0, MKL 2024.2, AVX-512 CPU capability).
pub const EXP_EXCEPTIONS: [u32; 368] = [
    0x000b0009, 0x000d0011, 0x00160011, 0x001a0021, 0x001f0030, 0x00200017, 0x00270031, 0x00290015, 0x002b003f,
    0x002c000b, 0x002c0021, 0x002d001d, 0x00340041, 0x0036000e, 0x00370029, 0x00390049, 0x0039005f, 0x003a0047,
    0x003e0060, 0x0040002d, 0x00420056, 0x00430009, 0x0044003b, 0x00450005, 0x0045000b, 0x0045001a, 0x00470079,
    0x00480023, 0x0048005f, 0x004d0003, 0x004e0061, 0x004e009b, 0x004f007b, 0x004f0088, 0x00500003, 0x0051001d,
    0x00520029, 0x0053005d, 0x00550062, 0x0056007d, 0x00570069, 0x00570073, 0x00570099, 0x00580015, 0x00580041,
    0x00590011, 0x00590059, 0x005a0039, 0x005b0071, 0x005d004d, 0x005d0090, 0x005d00b1, 0x005f0079, 0x00600043,
    0x00610023, 0x00620007, 0x0062005b, 0x0065000a, 0x006600be, 0x00670035, 0x00680081, 0x006c001c, 0x006c0053,
    0x006d00b3, 0x006e0051, 0x006e00b7, 0x006f005c, 0x00710031, 0x00720091, 0x007200bd, 0x00730025, 0x0074008d,
    0x007400a7, 0x00750091, 0x007500d5, 0x007600d7, 0x007700ce, 0x007800a2, 0x007b0039, 0x007b003d, 0x007c004b,
    0x007c00c0, 0x007c00cb, 0x007d000d, 0x007d00a7, 0x007d00db, 0x007f005b, 0x007f0068, 0x007f00e9, 0x0080001b,
    0x00800059, 0x008000ef, 0x008100a1, 0x008200f7, 0x0083002b, 0x0083005a, 0x00830072, 0x00830089, 0x008300ef,
    0x0084004a, 0x008400ac, 0x00850003, 0x00850043, 0x00850075, 0x00860011, 0x00870003, 0x00870055, 0x0087005e,
    0x00880075, 0x00890009, 0x008a0009, 0x008a0015, 0x008a0034, 0x008b0033, 0x008b0044, 0x008b007d, 0x008b00cf,
    0x008e00db, 0x008e00f1, 0x008e00f7, 0x008f00b1, 0x00900045, 0x009000bd, 0x0091002d, 0x009100bf, 0x0092000b,
    0x009200e2, 0x009200f7, 0x009300fb, 0x009500cc, 0x009800f3, 0x00990039, 0x0099006b, 0x0099009f, 0x009a0005,
    0x009b0094, 0x009b00f0, 0x009c00c1, 0x009c0135, 0x009d0052, 0x009d00fb, 0x009e00f5, 0x009e0110, 0x00a00005,
    0x00a0006f, 0x00a1001b, 0x00a10059, 0x00a2002a, 0x00a20039, 0x00a20113, 0x00a300fb, 0x00a40051, 0x00a40117,
    0x00a50079, 0x00a6006b, 0x00a6007f, 0x00a600b9, 0x00a700ab, 0x00a900d1, 0x00aa00c4, 0x00aa00db, 0x00ac00f9,
    0x00ad0157, 0x00ae00d1, 0x00ae00e5, 0x00ae00e6, 0x00ae0131, 0x00af0023, 0x00af00cf, 0x00af0107, 0x00b00029,
    0x00b0005f, 0x00b00081, 0x00b100f1, 0x00b20021, 0x00b200b1, 0x00b30161, 0x00b40071, 0x00b50102, 0x00b600e1,
    0x00b70047, 0x00b9007b, 0x00b90083, 0x00ba0099, 0x00ba0120, 0x00ba0161, 0x00bb0089, 0x00bc0003, 0x00bc00d3,
    0x00bd0123, 0x00be00f1, 0x00bf005b, 0x00bf0077, 0x00c00085, 0x00c100ef, 0x00c20045, 0x00c20077, 0x00c200ff,
    0x00c300f1, 0x00c4000d, 0x00c40027, 0x00c400b5, 0x00c50091, 0x00c600fb, 0x00c60102, 0x00c700d3, 0x00c70149,
    0x00c90014, 0x00c90019, 0x00ca0014, 0x00ca0047, 0x00ca007b, 0x00cb010b, 0x00cb0183, 0x00cc00af, 0x00cc017c,
    0x00cd0023, 0x00cd0025, 0x00ce001b, 0x00ce0069, 0x00ce012f, 0x00cf000b, 0x00cf004e, 0x00d0004b, 0x00d00101,
    0x00d10099, 0x00d2002f, 0x00d30043, 0x00d50135, 0x00d50141, 0x00d50143, 0x00d50169, 0x00d60057, 0x00d60083,
    0x00d60103, 0x00d6010b, 0x00d70127, 0x00d70137, 0x00d80038, 0x00d8005b, 0x00d800a5, 0x00d900b3, 0x00d90150,
    0x00d9018a, 0x00da0033, 0x00da008b, 0x00da0165, 0x00db00f9, 0x00dc0033, 0x00dc00a1, 0x00dc016d, 0x00dc0182,
    0x00dd00cf, 0x00dd0135, 0x00dd01b5, 0x00de00b8, 0x00de0113, 0x00de0162, 0x00df00cf, 0x00df010f, 0x00df0155,
    0x00df0180, 0x00df01a1, 0x00e0000b, 0x00e0001b, 0x00e00083, 0x00e0009b, 0x00e000df, 0x00e000fe, 0x00e001bf,
    0x00e1008d, 0x00e10179, 0x00e10185, 0x00e101a0, 0x00e20061, 0x00e2011e, 0x00e3003f, 0x00e3006b, 0x00e300fc,
    0x00e30111, 0x00e30165, 0x00e40113, 0x00e40121, 0x00e40179, 0x00e50091, 0x00e50149, 0x00e60049, 0x00e60107,
    0x00e70007, 0x00e70101, 0x00e70113, 0x00e7018f, 0x00e8008f, 0x00e8009f, 0x00e80119, 0x00e8014d, 0x00e900ee,
    0x00ea0121, 0x00ea01a9, 0x00ea01cf, 0x00ec0027, 0x00ec01ad, 0x00ed0027, 0x00ed00ad, 0x00ed00c5, 0x00ed0101,
    0x00ed0154, 0x00ed0198, 0x00ee019c, 0x00ef001f, 0x00ef0023, 0x00ef0081, 0x00ef00ab, 0x00ef0118, 0x00ef013c,
    0x00f00144, 0x00f1003f, 0x00f100b7, 0x00f101b5, 0x00f101b9, 0x00f20107, 0x00f3013f, 0x00f3014d, 0x00f3016f,
    0x00f400cf, 0x00f40123, 0x00f401da, 0x00f50101, 0x00f5012b, 0x00f5013b, 0x00f60071, 0x00f60079, 0x00f6007b,
    0x00f6012e, 0x00f601c7, 0x00f700b9, 0x00f700f1, 0x00f70118, 0x00f70139, 0x00f8006b, 0x00f80095, 0x00f800f3,
    0x00f80180, 0x00f80195, 0x00f801ab, 0x00f801c3, 0x00f900bd, 0x00f90115, 0x00fa0019, 0x00fa0077, 0x00fa014d,
    0x00fa01b5, 0x00fd000b, 0x00fd00b9, 0x00fd0113, 0x00fd0131, 0x00fd015f, 0x00fd01ef, 0x00fe002f, 0x00fe00b5,
    0x00fe00d0, 0x00fe01d1, 0x00ff0126, 0x01000035, 0x0100004f, 0x0100006a, 0x010000b1, 0x010001dd,
];

/// Frequency `f` of a model with `d` channels: `exp(f32(f) * f32(-ln(10000) / (d/4)))`, rounded
/// like the reference.
pub fn frequency(f: usize, d: usize) -> f32 {
    let n = d / 4;
    let step = (-libm::log(10000.0) / n as f64) as f32;
    let arg = f as f32 * step;
    let cr = libm::exp(arg as f64) as f32;
    if n > 0xffff || f > 0x7fff {
        return cr;
    }
    let key = ((n as u32) << 16) | ((f as u32) << 1);
    match EXP_EXCEPTIONS.binary_search_by(|e| (e & !1).cmp(&key)) {
        Ok(i) => {
            let up = EXP_EXCEPTIONS.get(i).is_some_and(|e| e & 1 == 1);
            let bits = cr.to_bits();
            f32::from_bits(if up { bits.wrapping_add(1) } else { bits.wrapping_sub(1) })
        }
        Err(_) => cr,
    }
}

/// Correctly rounded f32 cosine and sine of an f32 angle.
fn cos_sin(theta: f32) -> (f32, f32) {
    let t = theta as f64;
    (libm::cos(t) as f32, libm::sin(t) as f32)
}

/// Rescaled 1-based position of index `i` (`train` and `test` from `npe`).
pub fn position(i: usize, train: u32, test: u32) -> f32 {
    ((i + 1) as f32 * train as f32) / test as f32
}

/// `(cos, sin)` of channel pair `p`, rounded to f16 and widened back.
pub fn table_entry(pos_y: f32, pos_x: f32, p: usize, d: usize) -> (f32, f32) {
    let f = p / 2;
    let pos = if p.is_multiple_of(2) { pos_y } else { pos_x };
    let theta = pos * frequency(f, d);
    let round = |v: f32| f16::from_f32(v).to_f32();
    let (c, s) = cos_sin(theta);
    (round(c), round(s))
}

/// Rotates every token of a `gh x gw` grid (`x` is `[gh*gw][d]`) in place.
/// `npe = [train_h, train_w, test_h, test_w]`.
pub fn apply(x: &mut [f32], gh: usize, gw: usize, d: usize, npe: [u32; 4], freqs: &mut [f32]) -> Result<(), Error> {
    if !d.is_multiple_of(4) || x.len() < gh * gw * d || freqs.len() < d / 4 {
        return Err(internal("rope shapes"));
    }
    for (f, v) in freqs.iter_mut().enumerate().take(d / 4) {
        *v = frequency(f, d);
    }
    let round = |v: f32| f16::from_f32(v).to_f32();
    for i in 0..gh {
        let pos_y = position(i, npe[0], npe[2]);
        for j in 0..gw {
            let pos_x = position(j, npe[1], npe[3]);
            let tok = x.get_mut((i * gw + j) * d..(i * gw + j + 1) * d).ok_or(internal("rope token"))?;
            for (p, pair) in tok.chunks_exact_mut(2).enumerate() {
                let pos = if p % 2 == 0 { pos_y } else { pos_x };
                let theta = pos * freqs.get(p / 2).copied().unwrap_or(0.0);
                let (c, s) = cos_sin(theta);
                let (c, s) = (round(c), round(s));
                let (a, b) = (pair[0], pair[1]);
                pair[0] = a * c + (-b) * s;
                pair[1] = b * c + a * s;
            }
        }
    }
    Ok(())
}
