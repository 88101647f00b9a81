//! The matcher flags shared by `eval` and `match` (`--matcher`, `--ratio`, `--descriptor`, …)
//! and the matcher they build ([`crate::guide::matcher`]).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::guide::matcher::{FeatureMatcher, Matcher, MatchesDir, NnParams};

/// The matcher to use (`--matcher`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum MatcherKind {
    /// Built-in SIFT + Lowe's ratio test (`--ratio`, 0.8), like OpenCV's `knnMatch` + ratio.
    SiftRatio,
    /// Built-in SIFT + mutual nearest neighbour with distance ≤ 0.7 (dloc's `NN`).
    SiftMnn,
    /// Keypoints + matches read per pair from `--matches DIR` (format: `guide::matcher` docs).
    File,
}

/// Descriptor normalisation of the built-in SIFT (`--descriptor`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Descriptor {
    /// L2-normalised SIFT (OpenCV's descriptor / 512).
    Sift,
    /// RootSIFT: L1-normalised, square root (Arandjelović & Zisserman 2012).
    RootSift,
}

/// Matcher flags shared by `eval` and `match`.
#[derive(clap::Args, Debug, Clone, PartialEq)]
pub struct MatcherArgs {
    /// Matcher; the default has the best pose AUC on the slambook pairs (README).
    #[arg(long, value_enum, default_value_t = MatcherKind::SiftRatio)]
    pub matcher: MatcherKind,
    /// Lowe ratio of `sift-ratio` (best ≤ ratio · second-best distance).
    #[arg(long, default_value_t = 0.8)]
    pub ratio: f32,
    /// Also require mutual nearest neighbours with `sift-ratio`.
    #[arg(long)]
    pub mutual: bool,
    /// Maximum L2 distance of unit descriptors (default: 0.7 for `sift-mnn`, none for
    /// `sift-ratio`; 0 disables).
    #[arg(long)]
    pub max_distance: Option<f32>,
    /// Descriptor normalisation of the built-in SIFT (default: the better pose AUC, README).
    #[arg(long, value_enum, default_value_t = Descriptor::RootSift)]
    pub descriptor: Descriptor,
    /// SIFT: keep the best N keypoints by response (0 = all).
    #[arg(long, default_value_t = 0)]
    pub max_features: usize,
    /// `--matcher file`: the folder of per-pair match files.
    #[arg(long, required_if_eq("matcher", "file"))]
    pub matches: Option<PathBuf>,
}

impl Default for MatcherArgs {
    fn default() -> Self {
        MatcherArgs {
            matcher: MatcherKind::SiftRatio,
            ratio: 0.8,
            mutual: false,
            max_distance: None,
            descriptor: Descriptor::RootSift,
            max_features: 0,
            matches: None,
        }
    }
}

impl MatcherArgs {
    /// The nearest-neighbour constants of the built-in matchers.
    pub fn nn_params(&self) -> Result<NnParams> {
        if let Some(d) = self.max_distance {
            if !(d >= 0.0) || !d.is_finite() {
                return Err(Error::Config(format!(
                    "--max-distance must be ≥ 0, got {d}"
                )));
            }
        }
        let dist = |default: Option<f32>| match self.max_distance {
            Some(d) if d > 0.0 => Some(d),
            Some(_) => None,
            None => default,
        };
        match self.matcher {
            MatcherKind::SiftRatio => {
                if !(self.ratio > 0.0 && self.ratio <= 1.0) {
                    return Err(Error::Config(format!(
                        "--ratio must be in (0, 1], got {}",
                        self.ratio
                    )));
                }
                Ok(NnParams {
                    distance_threshold: dist(None),
                    ratio_threshold: Some(self.ratio),
                    mutual: self.mutual,
                })
            }
            _ => Ok(NnParams {
                distance_threshold: dist(Some(0.7)),
                ratio_threshold: None,
                mutual: true,
            }),
        }
    }

    /// Build the matcher the flags describe.
    pub fn build(&self) -> Result<Box<dyn Matcher>> {
        if self.matcher == MatcherKind::File {
            let dir = self
                .matches
                .clone()
                .ok_or_else(|| Error::Config("--matcher file needs --matches DIR".into()))?;
            if !dir.is_dir() {
                return Err(Error::Config(format!(
                    "--matches {}: not a folder",
                    dir.display()
                )));
            }
            return Ok(Box::new(MatchesDir { dir }));
        }
        let p = crate::guide::sift::SiftParams {
            max_features: self.max_features,
            root_sift: self.descriptor == Descriptor::RootSift,
            ..Default::default()
        };
        Ok(Box::new(FeatureMatcher {
            detector: crate::guide::sift::Sift::new(p),
            nn: self.nn_params()?,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matcher_args_defaults_and_errors() {
        let a = MatcherArgs::default();
        assert_eq!(a.nn_params().unwrap(), NnParams::ratio(0.8));
        assert_eq!(a.build().unwrap().name(), "rootsift-ratio0.8");
        let mnn = MatcherArgs {
            matcher: MatcherKind::SiftMnn,
            descriptor: Descriptor::Sift,
            ..Default::default()
        };
        assert_eq!(mnn.nn_params().unwrap(), NnParams::default());
        assert_eq!(mnn.build().unwrap().name(), "sift-mnn-d0.7");
        let off = MatcherArgs {
            max_distance: Some(0.0),
            ..mnn.clone()
        };
        assert_eq!(off.nn_params().unwrap().distance_threshold, None);
        for bad in [
            MatcherArgs {
                ratio: 1.5,
                ..Default::default()
            },
            MatcherArgs {
                ratio: f32::NAN,
                ..Default::default()
            },
            MatcherArgs {
                max_distance: Some(-1.0),
                ..Default::default()
            },
            MatcherArgs {
                matcher: MatcherKind::File,
                ..Default::default()
            },
            MatcherArgs {
                matcher: MatcherKind::File,
                matches: Some("/nonexistent-samatcher-dir".into()),
                ..Default::default()
            },
        ] {
            assert!(bad.build().is_err(), "{bad:?}");
        }
        // the flags parse as typed values
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            m: MatcherArgs,
        }
        let c =
            Cli::try_parse_from(["x", "--matcher", "sift-mnn", "--descriptor", "sift"]).unwrap();
        assert_eq!(c.m, mnn);
        assert!(Cli::try_parse_from(["x", "--matcher", "sift-nn"]).is_err());
        assert!(
            Cli::try_parse_from(["x", "--matcher", "file"]).is_err(),
            "file needs --matches"
        );
    }
}
