//! Image sizes and the tiling constants that the stages and the workspace plan share, and the
//! size rules an image must meet.

use matchgs_weights::ModelConfig;

use crate::error::Error;
use crate::rope;

/// Output rows per band of the streamed (line-buffered) convolutions.
pub const BAND: usize = 16;
/// Rows of similarity computed per block in coarse matching.
pub const SIM_ROWS: usize = 32;
/// Tokens per MLP tile in the coarse transformer.
pub const MLP_TILE: usize = 64;
/// Query rows per block of attention scores in the coarse transformer.
pub const ATTENTION_ROWS: usize = 8;

/// Sizes derived from one image's height and width.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImageDims {
    pub h: usize,
    pub w: usize,
    /// 1/2, 1/4, 1/8 resolution.
    pub h2: usize,
    pub w2: usize,
    pub h4: usize,
    pub w4: usize,
    pub hc: usize,
    pub wc: usize,
    /// Coarse cells `hc * wc`.
    pub l: usize,
    /// Aggregated grid.
    pub ha: usize,
    pub wa: usize,
}

impl ImageDims {
    pub fn new(h: usize, w: usize, agg: usize) -> ImageDims {
        let agg = agg.max(1);
        ImageDims {
            h,
            w,
            h2: h / 2,
            w2: w / 2,
            h4: h / 4,
            w4: w / 4,
            hc: h / 8,
            wc: w / 8,
            l: (h / 8) * (w / 8),
            ha: h / 8 / agg,
            wa: w / 8 / agg,
        }
    }

    pub fn la(&self) -> usize {
        self.ha * self.wa
    }
}

/// The larger of the two images' `f` (the workspace is planned for both).
pub fn max_of(dims: &[ImageDims; 2], f: impl Fn(&ImageDims) -> usize) -> usize {
    f(&dims[0]).max(f(&dims[1]))
}

/// Checks one image size against the model's size rules.
pub(crate) fn check_size(config: &ModelConfig, image: u8, width: usize, height: usize) -> Result<(), Error> {
    if width < 32 || height < 32 {
        return Err(Error::ImageTooSmall { image, width, height });
    }
    let multiple = 8 * config.agg_size0.max(1) as usize;
    if !width.is_multiple_of(multiple) || !height.is_multiple_of(multiple) {
        return Err(Error::SizeNotMultipleOf32 { image, width, height });
    }
    if config.rope {
        let max = rope::MAX_GRID * multiple;
        if width > max || height > max {
            return Err(Error::ImageTooLarge { image, width, height, max });
        }
    }
    Ok(())
}
