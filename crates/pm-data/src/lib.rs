//! Datasets and scenes: loaders for 7-Scenes, Cambridge Landmarks (both layouts), NeRF /
//! instant-ngp `transforms*.json` and COLMAP sparse models; image decoding; the automatic
//! world set-up; the built-in synthetic scene.
//!
//! **One internal convention.** Every loader returns [`Frame`]s whose `c2w` is a 4x4
//! camera-to-world matrix with **OpenGL camera axes** (x right, y up, looking along -z), in the
//! dataset's own units (metres for 7-Scenes and Cambridge). Datasets stored with OpenCV axes
//! (7-Scenes, Cambridge, COLMAP) are converted with [`pm_render::camera::opengl_to_opencv_host`]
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

mod load;
pub use load::{
    canonical_kind, load_scene, parse_eval_split, LoadOptions, LoadedScene, EVAL_SPLITS, KINDS,
    KIND_ALIASES,
};

use nalgebra::Matrix4;
use pm_render::camera::Intrinsics;
use pm_render::error::{RenderError, Result};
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

impl SceneFrames {
    /// Require every frame of both splits to have the image size of the first training frame
    /// (the networks take one size); the error names the first frame that differs, its file
    /// and both sizes. `root` names the dataset in the message.
    pub fn check_one_size(&self, root: &Path) -> Result<()> {
        let Some(first) = self.train.first() else {
            return Ok(());
        };
        let want = (first.intrinsics.width, first.intrinsics.height);
        for (split, frames) in [("train", &self.train), ("test", &self.test)] {
            for f in frames {
                let got = (f.intrinsics.width, f.intrinsics.height);
                if got != want {
                    return Err(RenderError::dataset(
                        &f.image_path,
                        None,
                        format!(
                            "{split} frame {} is {}x{} pixels, but the dataset at {} has {}x{} \
                             (frame {}); every image of a scene must have one size",
                            f.name,
                            got.0,
                            got.1,
                            root.display(),
                            want.0,
                            want.1,
                            first.name
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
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

/// Field of view a pinhole camera may have, in degrees (both axes): narrower than a 2000 mm
/// lens on full frame, wider than any lens a pinhole model describes, is a unit or typing
/// error in the file.
pub const FOV_RANGE_DEG: (f64, f64) = (0.5, 170.0);

/// Largest change of the radius a lens distortion may make anywhere in the image (a factor of
/// the ideal radius, either way).
pub const DISTORTION_MAX_FACTOR: f64 = 4.0;

/// Check that a camera is physically plausible: both fields of view in [`FOV_RANGE_DEG`], the
/// principal point inside the image, and a distortion that is finite, changes the radius by at
/// most [`DISTORTION_MAX_FACTOR`] and keeps the radius monotonic (an invertible lens) out to
/// the image corners. The message names the offending value; callers add the file and frame.
pub fn check_camera(k: &Intrinsics, d: Option<&Distortion>) -> std::result::Result<(), String> {
    let (lo, hi) = FOV_RANGE_DEG;
    for (axis, size, f) in [("x", k.width, k.fx), ("y", k.height, k.fy)] {
        let fov_deg = 2.0 * (0.5 * size as f64 / f).atan().to_degrees();
        if !(lo..=hi).contains(&fov_deg) {
            return Err(format!(
                "field of view in {axis} is {fov_deg:.3} deg (f{axis} = {f:e} px over {size} px), \
                 expected {lo}..{hi} deg"
            ));
        }
    }
    for (name, c, size) in [("cx", k.cx, k.width), ("cy", k.cy, k.height)] {
        if !(0.0..=size as f64).contains(&c) {
            return Err(format!(
                "principal point {name} = {c} lies outside the image (0..{size} px)"
            ));
        }
    }
    let Some(d) = d else { return Ok(()) };
    for (name, v) in [("k1", d.k1), ("k2", d.k2), ("p1", d.p1), ("p2", d.p2)] {
        if !v.is_finite() {
            return Err(format!("distortion {name} = {v} is not finite"));
        }
    }
    // Normalised radius of the farthest image corner.
    let r_max = [
        (0.0, 0.0),
        (k.width as f64, 0.0),
        (0.0, k.height as f64),
        (k.width as f64, k.height as f64),
    ]
    .iter()
    .map(|&(u, v)| ((u - k.cx) / k.fx).hypot((v - k.cy) / k.fy))
    .fold(0.0, f64::max);
    let radius = |r: f64| {
        let r2 = r * r;
        r * (1.0 + d.k1 * r2 + d.k2 * r2 * r2)
    };
    let steps = 256;
    let mut last = 0.0;
    for i in 1..=steps {
        let r = r_max * i as f64 / steps as f64;
        let rd = radius(r);
        let factor = rd / r;
        if !(1.0 / DISTORTION_MAX_FACTOR..=DISTORTION_MAX_FACTOR).contains(&factor) {
            return Err(format!(
                "distortion k1 = {}, k2 = {} scales the radius by {factor:.3e} at normalised \
                 radius {r:.3} (the image corners are at {r_max:.3}), expected within \
                 {DISTORTION_MAX_FACTOR}x either way",
                d.k1, d.k2
            ));
        }
        if rd <= last {
            return Err(format!(
                "distortion k1 = {}, k2 = {} folds the image over (the distorted radius stops \
                 growing at normalised radius {r:.3}; corners at {r_max:.3})",
                d.k1, d.k2
            ));
        }
        last = rd;
    }
    // |2 p1 x y + p2 (r^2 + 2 x^2)| <= (|p1| + 3 |p2|) r^2 (and likewise in y): at most the
    // radius itself at the corners.
    let shift = (d.p1.abs() + 3.0 * d.p2.abs()).max(3.0 * d.p1.abs() + d.p2.abs()) * r_max * r_max;
    if shift > r_max {
        return Err(format!(
            "tangential distortion p1 = {}, p2 = {} moves the corners by up to {shift:.3e} \
             normalised units, more than their radius {r_max:.3}",
            d.p1, d.p2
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

    #[test]
    fn one_size_per_scene_names_the_odd_frame() {
        let frame = |name: &str, w: i64, h: i64| Frame {
            name: name.to_owned(),
            image_path: PathBuf::from(format!("{name}.png")),
            c2w: Matrix4::identity(),
            intrinsics: Intrinsics::new(10.0, 10.0, 0.5 * w as f64, 0.5 * h as f64, w, h)
                .expect("k"),
            distortion: None,
            sequence: None,
        };
        let mut scene = SceneFrames {
            train: vec![frame("a", 8, 6), frame("b", 8, 6)],
            test: vec![frame("c", 8, 6)],
        };
        scene.check_one_size(Path::new("root")).expect("one size");
        scene.test.push(frame("d", 6, 8));
        let err = scene.check_one_size(Path::new("root")).expect_err("mixed");
        let msg = err.to_string();
        assert!(matches!(err, RenderError::Dataset { .. }), "{msg}");
        for words in ["test frame d", "6x8", "8x6", "d.png", "frame a"] {
            assert!(msg.contains(words), "{words}: {msg}");
        }
    }
}
