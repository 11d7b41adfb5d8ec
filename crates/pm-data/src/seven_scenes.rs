//! Microsoft 7-Scenes (Shotton et al., CVPR 2013).
//!
//! **Layout** of one scene (`chess`, `fire`, ...):
//!
//! ```text
//! <scene>/TrainSplit.txt                 lines "sequence1", "sequence2", ... (seq-01, seq-02)
//! <scene>/TestSplit.txt
//! <scene>/seq-01/frame-000000.color.png  640x480 RGB
//! <scene>/seq-01/frame-000000.pose.txt   4x4 camera-to-world, 4 lines of 4 numbers
//! ```
//!
//! The poses are camera-to-world with **OpenCV** camera axes (x right, y down, looking along
//! +z), in metres; they are converted to the internal OpenGL axes with
//! [`pm_render::camera::opengl_to_opencv_host`]. Every frame gets the nominal Kinect colour
//! intrinsics [`intrinsics`]: 640x480, `fx = fy = 585`, principal point at the centre
//! `(320, 240)` (the size is not read from the files).
//!
//! **Order and subsampling.** Sequences in increasing number (whatever the order of the split
//! file), frames by increasing frame index; a sequence's frames are found by listing its
//! `frame-*.pose.txt` files. Subsampling keeps frames `0, k, 2k, ...` of **each sequence**
//! (the MapNet / DFNet loaders' `skip`); only the kept frames' poses are read. A frame whose
//! colour image is missing is [`RenderError::NotFound`] naming the image.

use crate::{check_pose, non_empty_split, text, Frame, SceneFrames};
use nalgebra::Matrix4;
use pm_render::camera::{opengl_to_opencv_host, Intrinsics};
use pm_render::error::{RenderError, Result};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Image width of every 7-Scenes colour frame (pixels).
pub const WIDTH: i64 = 640;
/// Image height of every 7-Scenes colour frame (pixels).
pub const HEIGHT: i64 = 480;
/// Nominal focal length of the colour camera (pixels, `fx = fy`).
pub const FOCAL: f64 = 585.0;
/// Training-split size above which [`SevenScenesOptions::paper`] subsamples by 10 instead of 5.
pub const LARGE_SCENE_FRAMES: usize = 2000;

/// The intrinsics shared by all 7-Scenes frames: 640x480, `f = 585`, centred principal point.
pub fn intrinsics() -> Intrinsics {
    Intrinsics {
        fx: FOCAL,
        fy: FOCAL,
        cx: WIDTH as f64 / 2.0,
        cy: HEIGHT as f64 / 2.0,
        width: WIDTH,
        height: HEIGHT,
    }
}

/// Subsampling of the two splits (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SevenScenesOptions {
    /// Keep every `train_every`-th training frame of each sequence (>= 1).
    pub train_every: usize,
    /// Keep every `test_every`-th test frame of each sequence (>= 1).
    pub test_every: usize,
}

impl Default for SevenScenesOptions {
    /// `train_every = 5`, `test_every = 1`: the paper's setting for scenes with at most
    /// [`LARGE_SCENE_FRAMES`] training frames. [`SevenScenesOptions::paper`] picks the
    /// setting per scene.
    fn default() -> Self {
        Self {
            train_every: 5,
            test_every: 1,
        }
    }
}

impl SevenScenesOptions {
    /// The paper's subsampling for the scene at `root`: training frames every
    /// [`paper_train_every`] (10 when the training split has over [`LARGE_SCENE_FRAMES`]
    /// frames, else 5), every test frame. Counts the training frames by listing the training
    /// sequences (their poses are not read).
    pub fn paper(root: &Path) -> Result<Self> {
        let split = root.join("TrainSplit.txt");
        let mut n = 0;
        for seq in read_split(&split)? {
            n += list_frames(&root.join(&seq))?.len();
        }
        Ok(Self {
            train_every: paper_train_every(n),
            test_every: 1,
        })
    }
}

/// The paper's training subsampling for a training split of `n_train` frames: 10 above
/// [`LARGE_SCENE_FRAMES`], else 5.
pub fn paper_train_every(n_train: usize) -> usize {
    if n_train > LARGE_SCENE_FRAMES {
        10
    } else {
        5
    }
}

/// Load a 7-Scenes scene: the sequences of `TrainSplit.txt` into `train`, those of
/// `TestSplit.txt` into `test`, subsampled per `opts`.
///
/// Errors: a missing split file, sequence folder, pose file or colour image
/// ([`RenderError::NotFound`]); a malformed split line or pose file, a pose that is not a
/// rigid transform, a sequence without frames or an empty split ([`RenderError::Dataset`]);
/// `train_every` or `test_every` of 0 ([`RenderError::Value`]).
pub fn load(root: &Path, opts: &SevenScenesOptions) -> Result<SceneFrames> {
    for (arg, v) in [
        ("train_every", opts.train_every),
        ("test_every", opts.test_every),
    ] {
        if v == 0 {
            return Err(RenderError::value(arg, "expected >= 1"));
        }
    }
    if !root.is_dir() {
        return Err(RenderError::NotFound {
            path: root.to_path_buf(),
        });
    }
    let mut train = load_split(root, "TrainSplit.txt", "train", opts.train_every)?;
    let mut test = load_split(root, "TestSplit.txt", "test", opts.test_every)?;
    if let Some(k) = scene_intrinsics(root)? {
        for f in train.iter_mut().chain(test.iter_mut()) {
            f.intrinsics = k;
        }
    }
    Ok(SceneFrames { train, test })
}

/// Name of the optional intrinsics file of a scene in the 7-Scenes layout whose camera is not
/// the Kinect's (the built-in synthetic scene writes one).
pub const SCENE_FILE: &str = "scene.json";

/// Intrinsics from `<root>/scene.json` (`fx, fy, cx, cy, width, height`, at the top level or
/// under `"intrinsics"`), if the file exists.
pub fn scene_intrinsics(root: &Path) -> Result<Option<Intrinsics>> {
    let path = root.join(SCENE_FILE);
    if !path.is_file() {
        return Ok(None);
    }
    let text = crate::text::read(&path)?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| RenderError::dataset(&path, Some(e.line()), format!("invalid JSON: {e}")))?;
    let obj = v.get("intrinsics").unwrap_or(&v);
    let num = |key: &str| {
        obj.get(key)
            .and_then(serde_json::Value::as_f64)
            .ok_or_else(|| RenderError::dataset(&path, None, format!("missing number {key:?}")))
    };
    let k = Intrinsics::new(
        num("fx")?,
        num("fy")?,
        num("cx")?,
        num("cy")?,
        num("width")? as i64,
        num("height")? as i64,
    )
    .map_err(|e| RenderError::dataset(&path, None, e.to_string()))?;
    Ok(Some(k))
}

fn load_split(root: &Path, file: &str, split: &str, every: usize) -> Result<Vec<Frame>> {
    let path = root.join(file);
    let mut todo: Vec<(String, String)> = Vec::new(); // (sequence, frame stem)
    for seq in read_split(&path)? {
        let frames = list_frames(&root.join(&seq))?;
        todo.extend(
            frames
                .into_iter()
                .step_by(every)
                .map(|(_, stem)| (seq.clone(), stem)),
        );
    }
    let frames = todo
        .par_iter()
        .map(|(seq, stem)| load_frame(root, seq, stem))
        .collect::<Result<Vec<_>>>()?;
    non_empty_split(&path, split, &frames)?;
    Ok(frames)
}

/// The sequence folders (`seq-01`, ...) named by a split file, sorted by number.
fn read_split(path: &Path) -> Result<Vec<String>> {
    let content = text::read(path)?;
    let mut seqs: Vec<(u32, usize)> = Vec::new(); // (number, line)
    for (i, line) in content.lines().enumerate() {
        let line_no = i + 1;
        let entry = line.trim();
        if entry.is_empty() {
            continue;
        }
        let number = entry
            .strip_prefix("sequence")
            .filter(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
            .and_then(|d| d.parse::<u32>().ok())
            .ok_or_else(|| {
                RenderError::dataset(
                    path,
                    Some(line_no),
                    format!("expected a line like \"sequence1\", got {entry:?}"),
                )
            })?;
        if let Some((_, first)) = seqs.iter().find(|(n, _)| *n == number) {
            return Err(RenderError::dataset(
                path,
                Some(line_no),
                format!("sequence {number} is listed twice (first on line {first})"),
            ));
        }
        seqs.push((number, line_no));
    }
    seqs.sort_unstable();
    Ok(seqs
        .into_iter()
        .map(|(n, _)| format!("seq-{n:02}"))
        .collect())
}

/// The frames of a sequence folder as `(index, "frame-XXXXXX")`, sorted by index.
fn list_frames(dir: &Path) -> Result<Vec<(u64, String)>> {
    let entries = std::fs::read_dir(dir).map_err(|e| RenderError::io(dir, e))?;
    let mut frames = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| RenderError::io(dir, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        let Some(stem) = name.strip_suffix(".pose.txt") else {
            continue;
        };
        let Some(index) = stem
            .strip_prefix("frame-")
            .filter(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
            .and_then(|d| d.parse::<u64>().ok())
        else {
            continue;
        };
        frames.push((index, stem.to_owned()));
    }
    if frames.is_empty() {
        return Err(RenderError::dataset(
            dir,
            None,
            "no frame-XXXXXX.pose.txt files in this sequence",
        ));
    }
    frames.sort_unstable();
    Ok(frames)
}

fn load_frame(root: &Path, seq: &str, stem: &str) -> Result<Frame> {
    let dir = root.join(seq);
    let pose_path = dir.join(format!("{stem}.pose.txt"));
    let image_path: PathBuf = dir.join(format!("{stem}.color.png"));
    let c2w_cv = read_pose(&pose_path)?;
    if !image_path.is_file() {
        return Err(RenderError::NotFound { path: image_path });
    }
    Ok(Frame {
        name: format!("{seq}/{stem}"),
        image_path,
        c2w: opengl_to_opencv_host(&c2w_cv),
        intrinsics: intrinsics(),
        distortion: None,
        sequence: Some(seq.to_owned()),
    })
}

/// Read a 4x4 matrix stored as 4 lines of 4 numbers (blank lines ignored) and check that it
/// is a rigid transform.
pub fn read_pose(path: &Path) -> Result<Matrix4<f64>> {
    let content = text::read(path)?;
    let mut m = Matrix4::zeros();
    let mut row = 0;
    for (i, line) in content.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        if row == 4 {
            return Err(RenderError::dataset(
                path,
                Some(i + 1),
                "expected 4 lines of 4 numbers, got more",
            ));
        }
        let v = text::floats(path, i + 1, line, Some(4))?;
        for (j, x) in v.into_iter().enumerate() {
            m[(row, j)] = x;
        }
        row += 1;
    }
    if row != 4 {
        return Err(RenderError::dataset(
            path,
            None,
            format!("expected 4 lines of 4 numbers, got {row}"),
        ));
    }
    check_pose(path, None, &m)?;
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    /// A camera at `(s, 2s, 3s)` rotated by `0.1 s` about an oblique axis (OpenCV axes), as the
    /// 7-Scenes pose file text.
    fn pose_text(s: f64) -> String {
        let m = Matrix4::new_rotation(nalgebra::Vector3::new(0.1 * s, 0.05, -0.02))
            .append_translation(&nalgebra::Vector3::new(s, 2.0 * s, 3.0 * s));
        let mut out = String::new();
        for i in 0..4 {
            // Tab-separated with a trailing tab, as in the dataset.
            for j in 0..4 {
                out.push_str(&format!("{:e}\t", m[(i, j)]));
            }
            out.push('\n');
        }
        out
    }

    fn write_png(path: &Path) {
        image::RgbImage::from_pixel(4, 3, image::Rgb([10, 20, 30]))
            .save(path)
            .expect("png");
    }

    /// Scene with train sequences 1 and 2 (3 and 4 frames), test sequence 3 (2 frames).
    fn scene() -> tempfile::TempDir {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path();
        // Listed out of order and with surrounding blank lines / spaces.
        fs::write(root.join("TrainSplit.txt"), "sequence2\n\n  sequence1 \n").expect("w");
        fs::write(root.join("TestSplit.txt"), "sequence3\n").expect("w");
        for (seq, n) in [(1, 3), (2, 4), (3, 2)] {
            let d = root.join(format!("seq-{seq:02}"));
            fs::create_dir(&d).expect("mkdir");
            for f in 0..n {
                let stem = format!("frame-{f:06}");
                fs::write(d.join(format!("{stem}.pose.txt")), pose_text(f as f64)).expect("w");
                write_png(&d.join(format!("{stem}.color.png")));
            }
            // Something that is not a frame.
            fs::write(d.join("notes.txt"), "x").expect("w");
        }
        dir
    }

    fn all() -> SevenScenesOptions {
        SevenScenesOptions {
            train_every: 1,
            test_every: 1,
        }
    }

    #[test]
    fn loads_splits_in_order_with_intrinsics() {
        let dir = scene();
        let s = load(dir.path(), &all()).expect("load");
        let names: Vec<&str> = s.train.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "seq-01/frame-000000",
                "seq-01/frame-000001",
                "seq-01/frame-000002",
                "seq-02/frame-000000",
                "seq-02/frame-000001",
                "seq-02/frame-000002",
                "seq-02/frame-000003",
            ]
        );
        assert_eq!(s.test.len(), 2);
        assert_eq!(s.test[1].sequence.as_deref(), Some("seq-03"));
        assert_eq!(
            s.test[1].image_path,
            dir.path().join("seq-03/frame-000001.color.png")
        );
        for f in s.train.iter().chain(&s.test) {
            assert_eq!(f.intrinsics, intrinsics());
            assert_eq!(f.distortion, None);
            check_pose(Path::new("x"), None, &f.c2w).expect("rotation");
        }
        let k = intrinsics();
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (585.0, 585.0, 320.0, 240.0, 640, 480)
        );
        // Translation kept, camera y and z axes flipped.
        let f = &s.train[5]; // seq-02 frame 2
        let cv = opengl_to_opencv_host(&f.c2w);
        approx::assert_abs_diff_eq!(f.c2w[(0, 3)], 2.0, epsilon = 1e-12);
        approx::assert_abs_diff_eq!(f.c2w[(2, 3)], 6.0, epsilon = 1e-12);
        for r in 0..3 {
            assert_eq!(cv[(r, 0)], f.c2w[(r, 0)]);
            assert_eq!(cv[(r, 1)], -f.c2w[(r, 1)]);
            assert_eq!(cv[(r, 2)], -f.c2w[(r, 2)]);
        }
    }

    #[test]
    fn opencv_pose_becomes_opengl() {
        // A camera looking along world +x: OpenCV +z column = world +x, y (down) = world -z.
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("frame-000000.pose.txt");
        // Columns x = (0, 0, 1), y = (0, -1, 0), z = (1, 0, 0): x cross y = z, a rotation.
        fs::write(&p, "0 0 1 5\n0 -1 0 6\n1 0 0 7\n0 0 0 1\n").expect("w");
        let cv = read_pose(&p).expect("pose");
        let gl = opengl_to_opencv_host(&cv);
        // OpenGL looks along -z: minus the third column is world +x.
        assert_eq!([-gl[(0, 2)], -gl[(1, 2)], -gl[(2, 2)]], [1.0, 0.0, 0.0]);
        // OpenGL up (+y) is world +y (OpenCV's down was world -y).
        assert_eq!([gl[(0, 1)], gl[(1, 1)], gl[(2, 1)]], [0.0, 1.0, 0.0]);
        assert_eq!([gl[(0, 3)], gl[(1, 3)], gl[(2, 3)]], [5.0, 6.0, 7.0]);
    }

    #[test]
    fn subsamples_each_sequence() {
        let dir = scene();
        let opts = SevenScenesOptions {
            train_every: 2,
            test_every: 5,
        };
        let s = load(dir.path(), &opts).expect("load");
        let names: Vec<&str> = s.train.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "seq-01/frame-000000",
                "seq-01/frame-000002",
                "seq-02/frame-000000",
                "seq-02/frame-000002",
            ]
        );
        assert_eq!(s.test.len(), 1);
        assert!(load(
            dir.path(),
            &SevenScenesOptions {
                train_every: 0,
                test_every: 1
            }
        )
        .is_err());
    }

    #[test]
    fn paper_options_count_the_training_frames() {
        let dir = scene();
        let opts = SevenScenesOptions::paper(dir.path()).expect("paper");
        assert_eq!(opts, SevenScenesOptions::default());
        assert_eq!(paper_train_every(2000), 5);
        assert_eq!(paper_train_every(2001), 10);
        assert_eq!(paper_train_every(7000), 10);
    }

    #[test]
    fn missing_files_are_not_found() {
        let dir = scene();
        let img = dir.path().join("seq-02/frame-000001.color.png");
        fs::remove_file(&img).expect("rm");
        match load(dir.path(), &all()) {
            Err(RenderError::NotFound { path }) => assert_eq!(path, img),
            other => panic!("expected NotFound, got {other:?}"),
        }
        fs::remove_file(dir.path().join("TestSplit.txt")).expect("rm");
        fs::remove_dir_all(dir.path().join("seq-02")).expect("rm");
        match load(dir.path(), &all()) {
            Err(RenderError::NotFound { path }) => assert_eq!(path, dir.path().join("seq-02")),
            other => panic!("expected NotFound, got {other:?}"),
        }
        fs::write(dir.path().join("TrainSplit.txt"), "sequence1\n").expect("w");
        let err = load(dir.path(), &all()).expect_err("no test split");
        assert!(err.to_string().contains("TestSplit.txt"), "{err}");
        assert!(matches!(err, RenderError::NotFound { .. }));
    }

    #[test]
    fn malformed_input_names_file_and_line() {
        let dir = scene();
        let split = dir.path().join("TrainSplit.txt");
        fs::write(&split, "sequence1\nseq-02\n").expect("w");
        let err = load(dir.path(), &all()).expect_err("bad split");
        let msg = err.to_string();
        assert!(msg.contains("TrainSplit.txt:2:"), "{msg}");
        fs::write(&split, "sequence1\nsequence1\n").expect("w");
        let msg = load(dir.path(), &all()).expect_err("dup").to_string();
        assert!(
            msg.contains("TrainSplit.txt:2:") && msg.contains("twice"),
            "{msg}"
        );
        fs::write(&split, "sequence1\n").expect("w");

        let pose = dir.path().join("seq-01/frame-000001.pose.txt");
        fs::write(&pose, "1 0 0 0\n0 1 0 0\n0 0 x 0\n0 0 0 1\n").expect("w");
        let msg = load(dir.path(), &all())
            .expect_err("bad number")
            .to_string();
        assert!(msg.contains("frame-000001.pose.txt:3:"), "{msg}");
        fs::write(&pose, "1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n").expect("w");
        let msg = load(dir.path(), &all())
            .expect_err("short line")
            .to_string();
        assert!(msg.contains("frame-000001.pose.txt:3:"), "{msg}");
        fs::write(&pose, "1 0 0 0\n0 1 0 0\n0 0 1 0\n").expect("w");
        let msg = load(dir.path(), &all()).expect_err("3 rows").to_string();
        assert!(
            msg.contains("frame-000001.pose.txt") && msg.contains("got 3"),
            "{msg}"
        );
        // Not a rotation (scaled): check_pose.
        fs::write(&pose, "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").expect("w");
        let err = load(dir.path(), &all()).expect_err("not rigid");
        assert!(matches!(err, RenderError::Dataset { .. }));
        assert!(err.to_string().contains("not a rotation"), "{err}");
    }

    #[test]
    fn empty_split_is_an_error() {
        let dir = scene();
        fs::write(dir.path().join("TestSplit.txt"), "\n").expect("w");
        let err = load(dir.path(), &all()).expect_err("empty");
        assert!(err.to_string().contains("test split is empty"), "{err}");
        let empty = dir.path().join("seq-03");
        for e in fs::read_dir(&empty).expect("ls") {
            fs::remove_file(e.expect("e").path()).expect("rm");
        }
        fs::write(dir.path().join("TestSplit.txt"), "sequence3\n").expect("w");
        let err = load(dir.path(), &all()).expect_err("no frames");
        assert!(err.to_string().contains("no frame-"), "{err}");
    }
}
