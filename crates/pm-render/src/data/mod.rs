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

/// An image whose pose is withheld: the unlabelled split for PMNet_ud's self-supervised
/// fine-tuning. It has no pose field at all, so code that receives it cannot read one.
#[derive(Debug, Clone, PartialEq)]
pub struct UnposedFrame {
    /// Identifier within the dataset.
    pub name: String,
    /// The image file.
    pub image_path: PathBuf,
    /// Intrinsics of the image file.
    pub intrinsics: Intrinsics,
    /// Lens distortion, where known.
    pub distortion: Option<Distortion>,
}

/// Split `frames` (a validation or test split) into an unlabelled part of about
/// `fraction` of the frames (the paper: 10% indoors, 50% outdoors), drawn with a seeded
/// shuffle and returned in dataset order **without poses**, and the remaining labelled frames,
/// also in dataset order. At least one frame stays labelled.
pub fn split_unlabelled(
    frames: &[Frame],
    fraction: f64,
    seed: u64,
) -> Result<(Vec<UnposedFrame>, Vec<Frame>)> {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    if !(0.0..1.0).contains(&fraction) {
        return Err(RenderError::value(
            "fraction",
            format!("expected a fraction in [0, 1), got {fraction}"),
        ));
    }
    let n = ((frames.len() as f64) * fraction).round() as usize;
    let n = n.min(frames.len().saturating_sub(1));
    let mut order: Vec<usize> = (0..frames.len()).collect();
    order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    let mut chosen = vec![false; frames.len()];
    for &i in &order[..n] {
        chosen[i] = true;
    }
    let mut unlabelled = Vec::with_capacity(n);
    let mut labelled = Vec::with_capacity(frames.len() - n);
    for (f, &c) in frames.iter().zip(&chosen) {
        if c {
            unlabelled.push(UnposedFrame {
                name: f.name.clone(),
                image_path: f.image_path.clone(),
                intrinsics: f.intrinsics,
                distortion: f.distortion,
            });
        } else {
            labelled.push(f.clone());
        }
    }
    Ok((unlabelled, labelled))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unlabelled_split_is_seeded_disjoint_and_poseless() {
        let frames: Vec<Frame> = (0..20)
            .map(|i| Frame {
                name: format!("f{i:02}"),
                image_path: PathBuf::from(format!("f{i:02}.png")),
                c2w: Matrix4::identity(),
                intrinsics: Intrinsics::new(1.0, 1.0, 0.5, 0.5, 1, 1).expect("k"),
                distortion: None,
                sequence: None,
            })
            .collect();
        let (u, l) = split_unlabelled(&frames, 0.5, 3).expect("split");
        assert_eq!((u.len(), l.len()), (10, 10));
        let (u2, _) = split_unlabelled(&frames, 0.5, 3).expect("split");
        assert_eq!(u, u2);
        let (u3, _) = split_unlabelled(&frames, 0.5, 4).expect("split");
        assert_ne!(u, u3);
        for x in &u {
            assert!(l.iter().all(|f| f.name != x.name));
        }
        assert!(u.windows(2).all(|w| w[0].name < w[1].name));
        assert_eq!(split_unlabelled(&frames, 0.1, 0).expect("s").0.len(), 2);
        assert!(split_unlabelled(&frames, 1.0, 0).is_err());
    }
}
