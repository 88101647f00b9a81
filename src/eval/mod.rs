//! Relative-pose evaluation as the official `scripts/eval_pose_estimation.py` does it
//! (MATCHING.md §b): OpenCV-equivalent essential-matrix RANSAC with the 5-point solver,
//! cheirality-checked pose recovery, pose errors, AUC / Acc / mAA / precision / matching score per
//! scene and their mean over scenes; plus ground-truth co-visibility from depth and poses.

pub mod covis;
pub mod dataset;
pub mod fivepoint;
pub mod metrics;
pub mod pose;
pub mod ransac;

pub type Mat3 = nalgebra::Matrix3<f64>;
pub type Mat4 = nalgebra::Matrix4<f64>;
pub type Vec3 = nalgebra::Vector3<f64>;
