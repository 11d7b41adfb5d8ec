//! The synthetic dataset on disk: frames, PNG images, depth maps and pose files in the 7-Scenes
//! layout.

use super::*;

/// A generated dataset: the scene, the options, and the frames (not rendered yet).
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticDataset {
    /// The scene the frames look at.
    pub scene: SyntheticScene,
    /// The options it was generated with.
    pub options: TrajectoryOptions,
    /// Frames by split; `image_path`s relative to the dataset root, `c2w` OpenGL axes.
    pub frames: SceneFrames,
    /// Training sequence folders (`seq-01`, ...): 7-Scenes `sequence1`, ...
    pub train_sequences: Vec<String>,
    /// Test sequence folders, numbered after the training ones.
    pub test_sequences: Vec<String>,
}

/// 7-Scenes' split-file name of a `seq-XX` folder: `sequenceN` (no leading zero).
pub(super) fn split_name(seq: &str) -> String {
    let n = seq
        .trim_start_matches("seq-")
        .trim_start_matches('0')
        .to_owned();
    format!("sequence{n}")
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::File::create(path).map_err(|e| RenderError::io(path, e))?;
    f.write_all(bytes).map_err(|e| RenderError::io(path, e))
}

fn encode_png(
    path: &Path,
    w: usize,
    h: usize,
    data: &[u8],
    ty: image::ExtendedColorType,
) -> Result<()> {
    let (w32, h32) = match (u32::try_from(w), u32::try_from(h)) {
        (Ok(a), Ok(b)) => (a, b),
        _ => return Err(RenderError::value("intrinsics", "image too large for PNG")),
    };
    let mut bytes = Vec::new();
    image::codecs::png::PngEncoder::new(&mut bytes)
        .write_image(data, w32, h32, ty)
        .map_err(|e| RenderError::dataset(path, None, format!("could not encode PNG: {e}")))?;
    write_file(path, &bytes)
}

/// The 7-Scenes pose text of an OpenGL `c2w`: the OpenCV-axes 4x4, one row per line.
pub fn pose_text(c2w_opengl: &Matrix4<f64>) -> String {
    let cv = opengl_to_opencv_host(c2w_opengl);
    let mut s = String::new();
    for r in 0..4 {
        let row: Vec<String> = (0..4).map(|c| format!("{:.12}", cv[(r, c)])).collect();
        s.push_str(&row.join("\t"));
        s.push('\n');
    }
    s
}

/// Millimetre z-depth for a 7-Scenes depth PNG ([`DEPTH_INVALID`] for no hit or too far).
pub(super) fn depth_mm(z_m: f32) -> u16 {
    let mm = (f64::from(z_m) * 1000.0).round();
    if z_m > 0.0 && mm < f64::from(DEPTH_INVALID) {
        mm as u16
    } else {
        DEPTH_INVALID
    }
}

impl SyntheticDataset {
    /// Render one frame of this dataset.
    pub fn render(&self, frame: &Frame) -> Rendered {
        self.scene.render(&frame.c2w, &frame.intrinsics)
    }

    /// The frames with `image_path`s under `dir` (where [`Self::write`] puts them).
    pub fn rooted(&self, dir: &Path) -> SceneFrames {
        let root = |fs: &[Frame]| -> Vec<Frame> {
            fs.iter()
                .map(|f| Frame {
                    image_path: dir.join(&f.image_path),
                    ..f.clone()
                })
                .collect()
        };
        SceneFrames {
            train: root(&self.frames.train),
            test: root(&self.frames.test),
        }
    }

    /// Render every frame and write the dataset to `dir` (created if needed; existing files
    /// of the same names are overwritten) in the 7-Scenes format of the module
    /// documentation. Frames are rendered and encoded in parallel. Returns [`Self::rooted`].
    pub fn write(&self, dir: &Path) -> Result<SceneFrames> {
        std::fs::create_dir_all(dir).map_err(|e| RenderError::io(dir, e))?;
        for seq in self.train_sequences.iter().chain(&self.test_sequences) {
            let p = dir.join(seq);
            std::fs::create_dir_all(&p).map_err(|e| RenderError::io(&p, e))?;
        }
        let all: Vec<&Frame> = self.frames.train.iter().chain(&self.frames.test).collect();
        all.par_iter().try_for_each(|f| -> Result<()> {
            let img = self.render(f);
            let colour: Vec<u8> = img
                .rgb
                .iter()
                .map(|&c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
                .collect();
            encode_png(
                &dir.join(&f.image_path),
                img.width,
                img.height,
                &colour,
                image::ExtendedColorType::Rgb8,
            )?;
            let depth: Vec<u8> = img
                .z_depth
                .iter()
                .flat_map(|&z| depth_mm(z).to_ne_bytes())
                .collect();
            let depth_path = dir.join(format!("{}.depth.png", f.name));
            encode_png(
                &depth_path,
                img.width,
                img.height,
                &depth,
                image::ExtendedColorType::L16,
            )?;
            let pose_path = dir.join(format!("{}.pose.txt", f.name));
            write_file(&pose_path, pose_text(&f.c2w).as_bytes())
        })?;
        let split =
            |seqs: &[String]| -> String { seqs.iter().map(|s| split_name(s) + "\n").collect() };
        write_file(
            &dir.join("TrainSplit.txt"),
            split(&self.train_sequences).as_bytes(),
        )?;
        write_file(
            &dir.join("TestSplit.txt"),
            split(&self.test_sequences).as_bytes(),
        )?;
        let i = &self.options.intrinsics;
        let s = &self.scene;
        let meta = serde_json::json!({
            "format": "7-scenes",
            "generator": "pmrs synthetic default_room",
            "fx": i.fx,
            "fy": i.fy,
            "cx": i.cx,
            "cy": i.cy,
            "width": i.width,
            "height": i.height,
            "units": "m",
            "pose_axes": "opencv",
            "depth_kind": "z",
            "depth_unit_m": 0.001,
            "depth_invalid": DEPTH_INVALID,
            "seed": self.options.seed,
            "frames_per_sequence": self.options.frames_per_sequence,
            "train_sequences": self.train_sequences,
            "test_sequences": self.test_sequences,
            "room_min": [s.room_min.x, s.room_min.y, s.room_min.z],
            "room_max": [s.room_max.x, s.room_max.y, s.room_max.z],
        });
        let json_path = dir.join("scene.json");
        let text = serde_json::to_string_pretty(&meta)
            .map_err(|e| RenderError::dataset(&json_path, None, e.to_string()))?;
        write_file(&json_path, (text + "\n").as_bytes())?;
        Ok(self.rooted(dir))
    }
}
