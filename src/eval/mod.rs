//! Relative-pose evaluation as the official `scripts/eval_pose_estimation.py` does it
//! (MATCHING.md §b): OpenCV-equivalent essential-matrix RANSAC with the 5-point solver,
//! cheirality-checked pose recovery, pose errors, AUC / Acc / mAA / precision / matching score per
//! scene and their mean over scenes; plus ground-truth co-visibility from depth and poses.

pub mod covis;
pub mod dataset;
pub mod fivepoint;
pub mod geom;
pub mod metrics;
pub mod pose;
pub mod ransac;
