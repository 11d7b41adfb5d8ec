//! Datasets and scenes: loaders for 7-Scenes, Cambridge Landmarks (both layouts), NeRF /
//! instant-ngp `transforms*.json` and COLMAP sparse models; image decoding; the automatic
//! world set-up; the built-in synthetic scene.
//!
//! **One internal convention.** Every loader returns [`Frame`]s whose `c2w` is a 4x4
//! camera-to-world matrix with **OpenGL camera axes** (x right, y up, looking along -z), in the
//! dataset's own units (metres for 7-Scenes and Cambridge). Datasets stored with OpenCV axes
//! (7-Scenes, Cambridge, COLMAP) are converted with [`crate::camera::opengl_to_opencv_host`]
//! (its own inverse). Intrinsics are those of the image file at full resolution.
//!
//! **Bad input** is an error naming the file (and the 1-based line for text formats): missing
//! files are [`RenderError::NotFound`], malformed content [`RenderError::Dataset`]; a dataset is
//! never returned partially.

pub mod cambridge;
pub mod colmap;
pub mod image;
pub mod seven_scenes;
pub mod synthetic;
pub mod text;
pub mod transforms;
pub mod world;

use crate::camera::Intrinsics;
use crate::error::{RenderError, Result};
use nalgebra::Matrix4;
use std::path::{Path, PathBuf};

/// OpenCV radial-tangential distortion coefficients (`k1, k2, p1, p2`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Distortion {
    /// Radial coefficient of r^2.
    pub k1: f64,
    /// Radial coefficient of r^4.
    pub k2: f64,
    /// Tangential coefficient p1.
    pub p1: f64,
    /// Tangential coefficient p2.
    pub p2: f64,
}

impl Distortion {
    /// Whether all coefficients are zero.
    pub fn is_zero(&self) -> bool {
        self.k1 == 0.0 && self.k2 == 0.0 && self.p1 == 0.0 && self.p2 == 0.0
    }
}

/// One posed image.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// A stable identifier within the dataset (e.g. `seq-01/frame-000000`).
    pub name: String,
    /// The image file.
    pub image_path: PathBuf,
    /// Camera-to-world, OpenGL camera axes, dataset units.
    pub c2w: Matrix4<f64>,
    /// Intrinsics of the image file at full resolution.
    pub intrinsics: Intrinsics,
    /// Lens distortion of the image file, where the dataset gives one.
    pub distortion: Option<Distortion>,
    /// Sequence (trajectory) the frame belongs to, where the dataset has them.
    pub sequence: Option<String>,
}

/// The frames of a scene, by split, in a deterministic order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneFrames {
    /// Training frames.
    pub train: Vec<Frame>,
    /// Test (or validation) frames.
    pub test: Vec<Frame>,
}

/// Check that a rotation block is a proper rotation (orthonormal, det +1) within `tol`, and
/// that the matrix is finite with bottom row `[0, 0, 0, 1]`.
pub fn check_pose(path: &Path, line: Option<usize>, c2w: &Matrix4<f64>) -> Result<()> {
    if c2w.iter().any(|v| !v.is_finite()) {
        return Err(RenderError::dataset(path, line, "pose contains NaN or inf"));
    }
    let bottom = [c2w[(3, 0)], c2w[(3, 1)], c2w[(3, 2)], c2w[(3, 3)]];
    if bottom
        .iter()
        .zip([0.0, 0.0, 0.0, 1.0])
        .any(|(a, b)| (a - b).abs() > 1e-6)
    {
        return Err(RenderError::dataset(
            path,
            line,
            format!("pose's last row is {bottom:?}, expected [0, 0, 0, 1]"),
        ));
    }
    let r = c2w.fixed_view::<3, 3>(0, 0);
    let err = (r.transpose() * r - nalgebra::Matrix3::identity())
        .abs()
        .max();
    let det = r.determinant();
    if err > 1e-3 || (det - 1.0).abs() > 1e-3 {
        return Err(RenderError::dataset(
            path,
            line,
            format!("pose's rotation is not a rotation (|R^T R - I| = {err:.2e}, det = {det:.4})"),
        ));
    }
    Ok(())
}

/// Require a split to be non-empty.
pub fn non_empty_split(path: &Path, split: &str, frames: &[Frame]) -> Result<()> {
    if frames.is_empty() {
        return Err(RenderError::dataset(
            path,
            None,
            format!("the {split} split is empty"),
        ));
    }
    Ok(())
}
