//! Co-visibility-guided matching: the official dloc "+SAMatcher" pipeline (MATCHING.md §a).
//!
//! Flow per pair: a [`RegionSource`](crate::source::RegionSource) gives soft masks + boxes at original
//! resolution ([`region::PairRegion`]); [`region::refine_region`] refines the boxes with the masks
//! and decides crop vs fallback A; [`pipeline::guided_match`] crops and rescales both views
//! ([`crop`]), runs any [`matcher::Matcher`] with the keypoint prefilter ([`filter`]), maps the
//! matches back, applies fallback B (< 30 matches → full images) and the grid post-filter.
//!
//! [`Mode::Official`] reproduces the code, quirks included; [`Mode::Clean`] fixes the quirks
//! MATCHING.md lists (see [`Mode`]).

pub mod crop;
pub mod draw;
pub mod filter;
pub mod image;
pub mod matcher;
pub mod pipeline;
pub mod region;
pub mod sift;

use serde::{Deserialize, Serialize};

/// Parity switch.
///
/// | quirk (MATCHING.md) | Official | Clean |
/// |---|---|---|
/// | grey of an RGB array through `COLOR_BGR2GRAY` | 0.114 R + 0.587 G + 0.299 B | 0.299 R + 0.587 G + 0.114 B |
/// | crop end exclusive at a box end ≤ W−1 | last row/column never cropped | box ends inclusive |
/// | crop scale (isotropic fit) | fit inside the larger original image (small regions upscaled 2–3×) | the same fit, never upscaled (native resolution) |
/// | size divisor | second bicubic resize of the resized crop | one resize to the rounded size |
/// | back-mapping | `x / ratio + float box x0` | `(x + 0.5) / ratio − 0.5 + integer crop x0` |
/// | crop masks | bicubic on {0, 1} (rings) | bilinear |
/// | SuperGlue keypoint normalisation size | full original images | the matcher's actual inputs |
/// | RANSAC pixel threshold scale | mean(fx0, fy1) | mean(fx0, fy0, fx1, fy1) |
/// | `recoverPose` over stacked candidates | later candidate sees the mask left by the earlier | each sees the RANSAC mask |
/// | `recoverPose` distance threshold | 50 (the `1e9` argument lands in the `R` slot of the 4-return overload) | 1e9 |
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    #[default]
    Official,
    Clean,
}

impl Mode {
    pub fn gray_weights(self) -> image::GrayWeights {
        match self {
            Mode::Official => image::GrayWeights::SWAPPED,
            Mode::Clean => image::GrayWeights::BT601,
        }
    }
}
