//! Cambridge Landmarks (Kendall et al., PoseNet, ICCV 2015), in either of two layouts, detected
//! by [`detect_layout`].
//!
//! **Original layout** ([`CambridgeLayout::Original`]): `<scene>/dataset_train.txt` and
//! `dataset_test.txt`, three header lines, then one line per image
//!
//! ```text
//! seq1/frame00001.png X Y Z W P Q R
//! ```
//!
//! with `(X, Y, Z)` the camera **centre** in world coordinates (metres) and `(W, P, Q, R)` the
//! **world-to-camera** rotation as a wxyz quaternion (normalised on reading), OpenCV camera
//! axes. Hence `R_c2w = R(q)^T`, `t_c2w = (X, Y, Z)`, then the axes are converted to OpenGL.
//! Image paths are relative to the scene folder; frames keep the file's order. The files do
//! not state intrinsics: they are [`default_intrinsics`] of each image's size, read from the
//! image header — `fx = fy = 744`, principal point `(427, 240)` for the usual 854x480 images
//! (the 1920x1080 originals downsampled); for another size the focal length is scaled with
//! the image width (`744 W / 854`) and the principal point is the image centre.
//!
//! **DSAC\* / ACE layout** ([`CambridgeLayout::Dsac`]): `<scene>/{train,test}/` with
//! `rgb/<name>.png` (or `.jpg`, `.jpeg`), `poses/<name>.txt` (4x4 camera-to-world, OpenCV
//! axes, 4 lines of 4 numbers) and `calibration/<name>.txt`: a single focal length in pixels
//! (`fx = fy`, principal point at the centre of the image, whose size is read from its
//! header) or a 3x3 calibration matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`. Frames are
//! found by listing `poses/` and sorted by name.
//!
//! **Broken poses.** A few ground-truth entries of the published files are corrupt, with the
//! camera thousands of kilometres away. Any frame whose camera centre has a norm above
//! [`BROKEN_CENTRE_NORM`] (10 km, far outside every scene; this covers any single coordinate
//! above 10000 as well) is dropped, in both layouts and both splits, before subsampling; see
//! [`is_broken_centre`]. The rule is applied as such: no frame names are hard-coded.
//!
//! **Subsampling** keeps frames `0, k, 2k, ...` of each split's list (after dropping the
//! broken ones); only the kept frames' images are looked at.
//!
//! Frame names are the image path without extension (`seq1/frame00001`, or the DSAC\* `<name>`,
//! e.g. `seq1_frame00001`); the sequence is the leading `seqN` of the name where there is one.

use crate::seven_scenes::read_pose;
use crate::{check_pose, non_empty_split, text, Frame, SceneFrames};
use nalgebra::{Matrix4, Vector3};
use pm_render::camera::{opengl_to_opencv_host, Intrinsics};
use pm_render::error::{RenderError, Result};
use pm_render::se3::host::quat_to_matrix;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Image width at which [`DEFAULT_FOCAL`] applies (pixels).
pub const DEFAULT_WIDTH: i64 = 854;
/// Image height of the standard downsampled images (pixels).
pub const DEFAULT_HEIGHT: i64 = 480;
/// Focal length of the 854x480 images (pixels, `fx = fy`).
pub const DEFAULT_FOCAL: f64 = 744.0;
/// Camera centres farther than this from the origin (metres) are corrupt ground truth.
pub const BROKEN_CENTRE_NORM: f64 = 1.0e4;

/// Which of the two published layouts a scene folder uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CambridgeLayout {
    /// `dataset_train.txt` / `dataset_test.txt` with centre + quaternion lines.
    Original,
    /// `{train,test}/{rgb,poses,calibration}` as prepared by DSAC\* and ACE.
    Dsac,
}

/// Subsampling of the two splits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CambridgeOptions {
    /// Keep every `train_every`-th training frame (>= 1; the paper: 2).
    pub train_every: usize,
    /// Keep every `test_every`-th test frame (>= 1; the paper: 1).
    pub test_every: usize,
}

impl Default for CambridgeOptions {
    /// The paper's setting: `train_every = 2`, `test_every = 1`.
    fn default() -> Self {
        Self {
            train_every: 2,
            test_every: 1,
        }
    }
}

/// Whether a camera centre is one of the corrupt entries (norm above [`BROKEN_CENTRE_NORM`],
/// or not finite).
pub fn is_broken_centre(centre: &Vector3<f64>) -> bool {
    let norm = centre.norm();
    norm.is_nan() || norm > BROKEN_CENTRE_NORM
}

/// The intrinsics assumed for a Cambridge image of `width x height` pixels:
/// `fx = fy = 744 width / 854`, principal point at the image centre (exactly
/// `744, 744, 427, 240` for 854x480).
pub fn default_intrinsics(width: i64, height: i64) -> Result<Intrinsics> {
    let f = DEFAULT_FOCAL * width as f64 / DEFAULT_WIDTH as f64;
    Intrinsics::new(f, f, width as f64 / 2.0, height as f64 / 2.0, width, height)
}

/// The layout of the scene folder `root`: [`CambridgeLayout::Original`] when
/// `dataset_train.txt` exists, else [`CambridgeLayout::Dsac`] when `train/poses/` does.
///
/// Errors: `root` missing ([`RenderError::NotFound`]) or holding neither.
pub fn detect_layout(root: &Path) -> Result<CambridgeLayout> {
    if root.join("dataset_train.txt").is_file() {
        Ok(CambridgeLayout::Original)
    } else if root.join("train").join("poses").is_dir() {
        Ok(CambridgeLayout::Dsac)
    } else if !root.is_dir() {
        Err(RenderError::NotFound {
            path: root.to_path_buf(),
        })
    } else {
        Err(RenderError::dataset(
            root,
            None,
            "not a Cambridge Landmarks scene: neither dataset_train.txt (original layout) nor \
             train/poses/ (DSAC*/ACE layout) found",
        ))
    }
}

/// Load a Cambridge Landmarks scene in either layout (see the module documentation).
///
/// Errors: missing split files, images, pose or calibration files ([`RenderError::NotFound`]
/// naming the file); malformed lines or files, invalid quaternions, poses that are not rigid
/// transforms, unreadable image headers, an empty split ([`RenderError::Dataset`], with the
/// 1-based line for the text lists); `train_every` or `test_every` of 0
/// ([`RenderError::Value`]).
pub fn load(root: &Path, opts: &CambridgeOptions) -> Result<SceneFrames> {
    for (arg, v) in [
        ("train_every", opts.train_every),
        ("test_every", opts.test_every),
    ] {
        if v == 0 {
            return Err(RenderError::value(arg, "expected >= 1"));
        }
    }
    let layout = detect_layout(root)?;
    let split = |name: &str, every: usize| match layout {
        CambridgeLayout::Original => load_original(root, name, every),
        CambridgeLayout::Dsac => load_dsac(root, name, every),
    };
    Ok(SceneFrames {
        train: split("train", opts.train_every)?,
        test: split("test", opts.test_every)?,
    })
}

/// The leading `seqN` of a frame name (`seq1/frame00001`, `seq1_frame00001`).
fn sequence_of(name: &str) -> Option<String> {
    let head = name.split(['/', '_']).next()?;
    let digits = head.strip_prefix("seq")?;
    (!digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit())).then(|| head.to_owned())
}

/// `(width, height)` from the image header; the pixels are not decoded.
fn image_size(path: &Path) -> Result<(i64, i64)> {
    if !path.is_file() {
        return Err(RenderError::NotFound {
            path: path.to_path_buf(),
        });
    }
    match image::image_dimensions(path) {
        Ok((w, h)) => Ok((i64::from(w), i64::from(h))),
        Err(image::ImageError::IoError(e)) => Err(RenderError::io(path, e)),
        Err(e) => Err(RenderError::dataset(
            path,
            None,
            format!("cannot read the image header: {e}"),
        )),
    }
}

fn intrinsics_for(image_path: &Path) -> Result<Intrinsics> {
    let (w, h) = image_size(image_path)?;
    default_intrinsics(w, h).map_err(|e| RenderError::dataset(image_path, None, e.to_string()))
}

/// One parsed entry of `dataset_<split>.txt`, before its image is looked at.
struct Entry {
    file: String,
    c2w_cv: Matrix4<f64>,
}

fn load_original(root: &Path, split: &str, every: usize) -> Result<Vec<Frame>> {
    let path = root.join(format!("dataset_{split}.txt"));
    let entries = read_original_list(&path)?;
    let frames = entries
        .into_iter()
        .step_by(every)
        .collect::<Vec<_>>()
        .into_par_iter()
        .map(|e| {
            let image_path = root.join(&e.file);
            let intrinsics = intrinsics_for(&image_path)?;
            let name = match e.file.rsplit_once('.') {
                Some((stem, ext)) if !ext.contains('/') => stem.to_owned(),
                _ => e.file.clone(),
            };
            Ok(Frame {
                sequence: sequence_of(&name),
                name,
                image_path,
                c2w: opengl_to_opencv_host(&e.c2w_cv),
                intrinsics,
                distortion: None,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    non_empty_split(&path, split, &frames)?;
    Ok(frames)
}

/// Parse a `dataset_<split>.txt` (three header lines), dropping the broken poses.
fn read_original_list(path: &Path) -> Result<Vec<Entry>> {
    let content = text::read(path)?;
    let mut out = Vec::new();
    for (i, line) in content.lines().enumerate().skip(3) {
        let line_no = i + 1;
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let (file, rest) = line.split_once(char::is_whitespace).ok_or_else(|| {
            RenderError::dataset(
                path,
                Some(line_no),
                "expected \"ImageFile X Y Z W P Q R\", got a single field",
            )
        })?;
        let v = text::floats(path, line_no, rest, Some(7))?;
        let centre = Vector3::new(v[0], v[1], v[2]);
        if is_broken_centre(&centre) {
            continue;
        }
        let r_w2c = quat_to_matrix([v[3], v[4], v[5], v[6]]).map_err(|e| {
            RenderError::dataset(path, Some(line_no), format!("invalid quaternion: {e}"))
        })?;
        let mut c2w_cv = Matrix4::identity();
        c2w_cv
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&r_w2c.transpose());
        c2w_cv.fixed_view_mut::<3, 1>(0, 3).copy_from(&centre);
        check_pose(path, Some(line_no), &c2w_cv)?;
        out.push(Entry {
            file: file.to_owned(),
            c2w_cv,
        });
    }
    Ok(out)
}

fn load_dsac(root: &Path, split: &str, every: usize) -> Result<Vec<Frame>> {
    let dir = root.join(split);
    let poses = dir.join("poses");
    let entries = std::fs::read_dir(&poses).map_err(|e| RenderError::io(&poses, e))?;
    let mut stems = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| RenderError::io(&poses, e))?;
        let name = entry.file_name();
        if let Some(stem) = name.to_str().and_then(|n| n.strip_suffix(".txt")) {
            stems.push(stem.to_owned());
        }
    }
    stems.sort_unstable();
    // Parse every pose (to drop the broken ones before subsampling), in parallel.
    let parsed = stems
        .into_par_iter()
        .map(|stem| {
            let c2w_cv = read_pose(&poses.join(format!("{stem}.txt")))?;
            let centre = Vector3::new(c2w_cv[(0, 3)], c2w_cv[(1, 3)], c2w_cv[(2, 3)]);
            Ok((!is_broken_centre(&centre)).then_some((stem, c2w_cv)))
        })
        .collect::<Result<Vec<_>>>()?;
    let frames = parsed
        .into_iter()
        .flatten()
        .step_by(every)
        .collect::<Vec<_>>()
        .into_par_iter()
        .map(|(stem, c2w_cv)| {
            let image_path = find_image(&dir.join("rgb"), &stem)?;
            let intrinsics = read_calibration(
                &dir.join("calibration").join(format!("{stem}.txt")),
                &image_path,
            )?;
            Ok(Frame {
                sequence: sequence_of(&stem),
                name: stem,
                image_path,
                c2w: opengl_to_opencv_host(&c2w_cv),
                intrinsics,
                distortion: None,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    non_empty_split(&poses, split, &frames)?;
    Ok(frames)
}

/// `rgb/<stem>.png`, `.jpg` or `.jpeg`; NotFound names the `.png`.
fn find_image(rgb: &Path, stem: &str) -> Result<PathBuf> {
    for ext in ["png", "jpg", "jpeg", "PNG", "JPG", "JPEG"] {
        let p = rgb.join(format!("{stem}.{ext}"));
        if p.is_file() {
            return Ok(p);
        }
    }
    Err(RenderError::NotFound {
        path: rgb.join(format!("{stem}.png")),
    })
}

/// A DSAC\* calibration file: one focal length (principal point at the image centre), or a
/// 3x3 calibration matrix.
fn read_calibration(path: &Path, image_path: &Path) -> Result<Intrinsics> {
    let content = text::read(path)?;
    let mut v = Vec::new();
    for (i, line) in content.lines().enumerate() {
        v.extend(text::floats(path, i + 1, line, None)?);
    }
    let (w, h) = image_size(image_path)?;
    let (fx, fy, cx, cy) = match v.as_slice() {
        [f] => (*f, *f, w as f64 / 2.0, h as f64 / 2.0),
        [fx, s, cx, l0, fy, cy, l1, l2, one] => {
            if *s != 0.0 || *l0 != 0.0 || *l1 != 0.0 || *l2 != 0.0 || *one != 1.0 {
                return Err(RenderError::dataset(
                    path,
                    None,
                    "expected a calibration matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]",
                ));
            }
            (*fx, *fy, *cx, *cy)
        }
        other => {
            return Err(RenderError::dataset(
                path,
                None,
                format!(
                    "expected a focal length or a 3x3 calibration matrix, got {} numbers",
                    other.len()
                ),
            ))
        }
    };
    let k = Intrinsics::new(fx, fy, cx, cy, w, h)
        .map_err(|e| RenderError::dataset(path, None, e.to_string()))?;
    crate::check_camera(&k, None).map_err(|e| RenderError::dataset(path, None, e))?;
    Ok(k)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    const HEADER: &str =
        "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n";

    /// The known case: a camera looking along world +x with world z up. In OpenCV axes its
    /// columns are x = (0, -1, 0), y (down) = (0, 0, -1), z (forward) = (1, 0, 0); the
    /// world-to-camera rotation is their transpose, quaternion (0.5, 0.5, -0.5, 0.5).
    const Q_LOOK_X: [f64; 4] = [0.5, 0.5, -0.5, 0.5];

    fn png(path: &Path, w: u32, h: u32) {
        if let Some(d) = path.parent() {
            fs::create_dir_all(d).expect("mkdir");
        }
        image::RgbImage::new(w, h).save(path).expect("png");
    }

    fn line(file: &str, c: [f64; 3], q: [f64; 4]) -> String {
        format!(
            "{file} {} {} {} {} {} {} {}\n",
            c[0], c[1], c[2], q[0], q[1], q[2], q[3]
        )
    }

    /// Original layout: train = 5 lines (one broken), test = 2 lines, 854x480 images except
    /// one 427x240.
    fn original() -> tempfile::TempDir {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path();
        let mut train = HEADER.to_owned();
        train += &line("seq1/frame00001.png", [1.0, 2.0, 3.0], Q_LOOK_X);
        // Unnormalised quaternion (the same rotation).
        train += &line(
            "seq1/frame00002.png",
            [4.0, 5.0, 6.0],
            Q_LOOK_X.map(|x| 2.0 * x),
        );
        train += &line("seq1/frame00003.png", [8000.0, 8000.0, 0.0], Q_LOOK_X); // broken: norm
        train += &line("seq2/frame00001.png", [7.0, 8.0, 9.0], [1.0, 0.0, 0.0, 0.0]);
        train += &line("seq2/frame00002.png", [0.0, -2.5e4, 0.0], Q_LOOK_X); // broken
        train += "\n";
        fs::write(root.join("dataset_train.txt"), train).expect("w");
        let mut test = HEADER.to_owned();
        test += &line("seq3/frame00001.png", [0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]);
        test += &line("seq3/frame00002.png", [1.5, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]);
        fs::write(root.join("dataset_test.txt"), test).expect("w");
        for f in [
            "seq1/frame00001.png",
            "seq1/frame00002.png",
            "seq2/frame00001.png",
        ] {
            png(&root.join(f), 854, 480);
        }
        png(&root.join("seq3/frame00001.png"), 427, 240);
        png(&root.join("seq3/frame00002.png"), 854, 480);
        dir
    }

    fn all() -> CambridgeOptions {
        CambridgeOptions {
            train_every: 1,
            test_every: 1,
        }
    }

    #[test]
    fn original_layout_maths_and_intrinsics() {
        let dir = original();
        assert_eq!(
            detect_layout(dir.path()).expect("layout"),
            CambridgeLayout::Original
        );
        let s = load(dir.path(), &all()).expect("load");
        let names: Vec<&str> = s.train.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            ["seq1/frame00001", "seq1/frame00002", "seq2/frame00001"]
        );
        assert_eq!(s.train[2].sequence.as_deref(), Some("seq2"));
        assert_eq!(
            s.train[0].image_path,
            dir.path().join("seq1/frame00001.png")
        );
        for f in &s.train[..2] {
            let c2w = f.c2w;
            // OpenGL: looking along -z = world +x; up (+y) = world +z; right = world -y.
            let col = |j: usize| [c2w[(0, j)], c2w[(1, j)], c2w[(2, j)]];
            let close =
                |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
            assert!(close(col(2), [-1.0, 0.0, 0.0]), "{c2w}");
            assert!(close(col(1), [0.0, 0.0, 1.0]), "{c2w}");
            assert!(close(col(0), [0.0, -1.0, 0.0]), "{c2w}");
            check_pose(Path::new("x"), None, &c2w).expect("rotation");
        }
        assert_eq!(
            [
                s.train[1].c2w[(0, 3)],
                s.train[1].c2w[(1, 3)],
                s.train[1].c2w[(2, 3)]
            ],
            [4.0, 5.0, 6.0]
        );
        // Identity w2c: the OpenCV camera is the world frame, so OpenGL c2w = diag(1, -1, -1, 1).
        let expect = Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0))
            .append_translation(&Vector3::new(7.0, 8.0, 9.0));
        assert_eq!(s.train[2].c2w, expect);
        // A 180-degree turn about x: camera-to-world rotation diag(1, -1, -1) in OpenCV,
        // identity in OpenGL.
        assert!(
            (s.test[1].c2w.fixed_view::<3, 3>(0, 0) - nalgebra::Matrix3::identity())
                .abs()
                .max()
                < 1e-12
        );

        let k = s.train[0].intrinsics;
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (744.0, 744.0, 427.0, 240.0, 854, 480)
        );
        let k = s.test[0].intrinsics;
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (372.0, 372.0, 213.5, 120.0, 427, 240)
        );
    }

    #[test]
    fn broken_centres() {
        assert!(!is_broken_centre(&Vector3::new(9999.0, 0.0, 0.0)));
        assert!(is_broken_centre(&Vector3::new(10001.0, 0.0, 0.0)));
        assert!(is_broken_centre(&Vector3::new(0.0, 0.0, -1.0e6)));
        assert!(is_broken_centre(&Vector3::new(8000.0, 8000.0, 0.0)));
        assert!(is_broken_centre(&Vector3::new(f64::NAN, 0.0, 0.0)));
    }

    #[test]
    fn subsampling_after_dropping_broken_poses() {
        let dir = original();
        let s = load(dir.path(), &CambridgeOptions::default()).expect("load");
        let names: Vec<&str> = s.train.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["seq1/frame00001", "seq2/frame00001"]);
        assert_eq!(s.test.len(), 2);
        let opts = CambridgeOptions {
            train_every: 1,
            test_every: 2,
        };
        assert_eq!(load(dir.path(), &opts).expect("load").test.len(), 1);
        // Images of frames dropped by subsampling are not looked at.
        fs::remove_file(dir.path().join("seq1/frame00002.png")).expect("rm");
        assert_eq!(
            load(dir.path(), &CambridgeOptions::default())
                .expect("load")
                .train
                .len(),
            2
        );
        let opts = CambridgeOptions {
            train_every: 0,
            test_every: 1,
        };
        assert!(matches!(
            load(dir.path(), &opts),
            Err(RenderError::Value { .. })
        ));
    }

    #[test]
    fn original_layout_bad_input() {
        let dir = original();
        let root = dir.path();
        let img = root.join("seq2/frame00001.png");
        fs::remove_file(&img).expect("rm");
        match load(root, &all()) {
            Err(RenderError::NotFound { path }) => assert_eq!(path, img),
            other => panic!("expected NotFound, got {other:?}"),
        }
        png(&img, 854, 480);

        let train = root.join("dataset_train.txt");
        let good = fs::read_to_string(&train).expect("r");
        fs::write(&train, format!("{good}seq1/frame00001.png 1 2 3 1 0 0\n")).expect("w");
        let msg = load(root, &all()).expect_err("6 numbers").to_string();
        assert!(
            msg.contains("dataset_train.txt:10:") && msg.contains("expected 7"),
            "{msg}"
        );
        fs::write(
            &train,
            format!("{HEADER}seq1/frame00001.png 1 2 3 1 0 0 zero\n"),
        )
        .expect("w");
        let msg = load(root, &all()).expect_err("not a number").to_string();
        assert!(msg.contains("dataset_train.txt:4:"), "{msg}");
        fs::write(&train, format!("{HEADER}seq1/frame00001.png\n")).expect("w");
        let msg = load(root, &all()).expect_err("single field").to_string();
        assert!(msg.contains("dataset_train.txt:4:"), "{msg}");
        fs::write(
            &train,
            format!("{HEADER}seq1/frame00001.png 1 2 3 0 0 0 0\n"),
        )
        .expect("w");
        let msg = load(root, &all()).expect_err("zero quaternion").to_string();
        assert!(
            msg.contains("dataset_train.txt:4:") && msg.contains("quaternion"),
            "{msg}"
        );
        // Only broken poses: the split is empty.
        fs::write(
            &train,
            format!(
                "{HEADER}{}",
                line("seq1/frame00001.png", [2e4, 0.0, 0.0], Q_LOOK_X)
            ),
        )
        .expect("w");
        let msg = load(root, &all()).expect_err("empty").to_string();
        assert!(msg.contains("train split is empty"), "{msg}");
        fs::write(&train, good).expect("w");

        fs::remove_file(root.join("dataset_test.txt")).expect("rm");
        match load(root, &all()) {
            Err(RenderError::NotFound { path }) => assert_eq!(path, root.join("dataset_test.txt")),
            other => panic!("expected NotFound, got {other:?}"),
        }
        // An image that is not an image.
        let bad = root.join("seq1/frame00001.png");
        fs::write(&bad, "not a png").expect("w");
        let err = load(root, &all()).expect_err("bad header");
        assert!(err.to_string().contains("frame00001.png"), "{err}");
    }

    fn pose_file(path: &Path, c2w: &Matrix4<f64>) {
        let mut s = String::new();
        for i in 0..4 {
            let row: Vec<String> = (0..4).map(|j| format!("{}", c2w[(i, j)])).collect();
            s += &row.join(" ");
            s.push('\n');
        }
        fs::create_dir_all(path.parent().expect("parent")).expect("mkdir");
        fs::write(path, s).expect("w");
    }

    /// DSAC* layout: train seq1_frame00001..3 (jpg for one), one broken; test 1 frame with a
    /// 3x3 calibration matrix.
    fn dsac() -> tempfile::TempDir {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path();
        for (split, stem, t, ext) in [
            ("train", "seq1_frame00002", 2.0, "png"),
            ("train", "seq1_frame00001", 1.0, "jpg"),
            ("train", "seq2_frame00001", 3.0, "png"),
            ("train", "seq2_frame00002", 1.0e5, "png"),
            ("test", "seq4_frame00001", 4.0, "png"),
        ] {
            let d = root.join(split);
            // OpenCV camera looking along world +x.
            let mut c2w = Matrix4::new(
                0.0, 0.0, 1.0, t, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
            );
            c2w[(2, 3)] = -t;
            pose_file(&d.join("poses").join(format!("{stem}.txt")), &c2w);
            png(&d.join("rgb").join(format!("{stem}.{ext}")), 8, 6);
            let calib = if split == "test" {
                "500 0 3.5\n0 510 2.5\n0 0 1\n".to_owned()
            } else {
                format!("{}\n", 100.0 + t)
            };
            fs::create_dir_all(d.join("calibration")).expect("mkdir");
            fs::write(d.join("calibration").join(format!("{stem}.txt")), calib).expect("w");
        }
        dir
    }

    #[test]
    fn dsac_layout() {
        let dir = dsac();
        assert_eq!(
            detect_layout(dir.path()).expect("layout"),
            CambridgeLayout::Dsac
        );
        let s = load(dir.path(), &all()).expect("load");
        let names: Vec<&str> = s.train.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            ["seq1_frame00001", "seq1_frame00002", "seq2_frame00001"]
        );
        assert_eq!(s.train[0].sequence.as_deref(), Some("seq1"));
        assert_eq!(
            s.train[0].image_path,
            dir.path().join("train/rgb/seq1_frame00001.jpg")
        );
        let k = s.train[1].intrinsics;
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (102.0, 102.0, 4.0, 3.0, 8, 6)
        );
        let k = s.test[0].intrinsics;
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (500.0, 510.0, 3.5, 2.5, 8, 6)
        );
        let c2w = s.train[2].c2w;
        assert_eq!([-c2w[(0, 2)], -c2w[(1, 2)], -c2w[(2, 2)]], [1.0, 0.0, 0.0]);
        assert_eq!([c2w[(0, 1)], c2w[(1, 1)], c2w[(2, 1)]], [0.0, 0.0, 1.0]);
        assert_eq!([c2w[(0, 3)], c2w[(1, 3)], c2w[(2, 3)]], [3.0, 0.0, -3.0]);
        let sub = load(dir.path(), &CambridgeOptions::default()).expect("load");
        let names: Vec<&str> = sub.train.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["seq1_frame00001", "seq2_frame00001"]);
    }

    #[test]
    fn dsac_layout_bad_input() {
        let dir = dsac();
        let root = dir.path();
        let calib = root.join("train/calibration/seq1_frame00002.txt");
        fs::remove_file(&calib).expect("rm");
        match load(root, &all()) {
            Err(RenderError::NotFound { path }) => assert_eq!(path, calib),
            other => panic!("expected NotFound, got {other:?}"),
        }
        fs::write(&calib, "100 200\n").expect("w");
        let msg = load(root, &all()).expect_err("2 numbers").to_string();
        assert!(
            msg.contains("seq1_frame00002.txt") && msg.contains("got 2 numbers"),
            "{msg}"
        );
        fs::write(&calib, "100\n0 x\n").expect("w");
        let msg = load(root, &all()).expect_err("nan").to_string();
        assert!(msg.contains("seq1_frame00002.txt:2:"), "{msg}");
        fs::write(&calib, "100 1 3\n0 100 2\n0 0 1\n").expect("w");
        let msg = load(root, &all()).expect_err("skew").to_string();
        assert!(msg.contains("calibration matrix"), "{msg}");
        fs::write(&calib, "100\n").expect("w");

        let img = root.join("train/rgb/seq2_frame00001.png");
        fs::remove_file(&img).expect("rm");
        match load(root, &all()) {
            Err(RenderError::NotFound { path }) => assert_eq!(path, img),
            other => panic!("expected NotFound, got {other:?}"),
        }
        png(&img, 8, 6);

        let pose = root.join("train/poses/seq2_frame00001.txt");
        fs::write(&pose, "1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n").expect("w");
        let err = load(root, &all()).expect_err("reflection");
        assert!(
            err.to_string().contains("seq2_frame00001.txt")
                && err.to_string().contains("not a rotation"),
            "{err}"
        );
        fs::write(&pose, "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").expect("w");

        for e in fs::read_dir(root.join("test/poses")).expect("ls") {
            fs::remove_file(e.expect("e").path()).expect("rm");
        }
        let msg = load(root, &all()).expect_err("empty").to_string();
        assert!(msg.contains("test split is empty"), "{msg}");

        let empty = tempfile::tempdir().expect("tempdir");
        let msg = load(empty.path(), &all()).expect_err("nothing").to_string();
        assert!(msg.contains("not a Cambridge Landmarks scene"), "{msg}");
        assert!(matches!(
            load(&empty.path().join("missing"), &all()),
            Err(RenderError::NotFound { .. })
        ));
    }
}
