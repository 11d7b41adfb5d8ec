//! Evaluation of APR checkpoints: the logic of the `pm-eval` binary, in a library module so
//! that it can be tested.
//!
//! * [`Checkpoint::read`] and [`AprState::from_checkpoint`] read an APR checkpoint through the
//!   schema of [`crate::checkpoint`] (re-exported here).
//! * [`load_frames`] loads a dataset through [`pm_data::load_scene`], as the Python side does.
//! * [`Evaluator`] runs the network: images decoded in parallel and quantised to 8 bits as the
//!   trainer stores them, batched inference without gradients, predictions (row-major 3x4 `c2w`
//!   in the NeRF world) made rigid ([`pose12_to_dataset`]: SVD projection onto SO(3)) and mapped
//!   back to the dataset's frame and units with [`WorldSetup::to_dataset`].
//! * [`format_poses`], [`format_tables`] and [`Report`] give the outputs (`eval/report.rs`).
//! * [`refine_predictions`] refines them against the run's NeRF-P (`eval/refine.rs`).

use anyhow::{anyhow, bail, Context, Result};
use nalgebra::{Matrix3, Matrix4, Vector3};
use pm_data::image::{self as img, ImageOptions};
use pm_data::world::WorldSetup;
use pm_data::{Frame, SceneFrames};
use pm_render::metrics::{self, HostPose, OutlierOptions, PoseErrors, PoseSummary, Threshold};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

use crate::AprNet;

pub use crate::checkpoint::{
    kind_of, model_name, AprSection, AprState, Checkpoint, DataState, WorldState, APR_FORMAT,
    CHECKPOINT_FORMAT, DEFAULT_ADAPT_HIDDEN, MODEL_PREFIX,
};
/// Dataset kinds understood (those of `pmrs.data.load_scene` and `pmrs.nerf.config`).
pub use pm_data::KINDS;

mod refine;
mod report;

pub use refine::{
    build_nerf, nerf_checkpoint_path, refine_predictions, refine_settings, unlabelled_split,
    Refined,
};
pub use report::{
    format_tables, CheckpointEntry, DataEntry, FrameEntry, OutlierEntry, RecallEntry, RefinedEntry,
    RefinedFrame, Report, SummaryEntry,
};

/// Build the APR of a checkpoint on `device`, in the dtype of its `pose_head.weight` (float32
/// or float64), with the checkpoint's variables loaded.
pub fn build_network(ck: &Checkpoint, state: &AprState, device: Device) -> Result<AprNet> {
    let p = ck.path.display();
    let kind = match ck.tensor("pose_head.weight").map(Tensor::kind) {
        Some(Kind::Double) => Kind::Double,
        _ => Kind::Float,
    };
    let config = state.apr_config(ck);
    let mut net = AprNet::new(config, kind, device)
        .map_err(|e| anyhow!("checkpoint {p}: invalid APR configuration: {e}"))?;
    net.load_variables(&ck.tensors)
        .map_err(|e| anyhow!("checkpoint {p}: its tensors do not fit the APR network: {e}"))?;
    net.set_trainable(false);
    Ok(net)
}

/// Parse a device: `cpu`, `cuda` (= `cuda:0`) or `cuda:N`, checking that it is visible.
pub fn parse_device(s: &str) -> Result<Device> {
    let dev = match s {
        "cpu" => Device::Cpu,
        "cuda" => Device::Cuda(0),
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(i)) => Device::Cuda(i),
            _ => bail!("device: expected \"cpu\", \"cuda\" or \"cuda:N\", got {s:?}"),
        },
    };
    if let Device::Cuda(i) = dev {
        let n = tch::Cuda::device_count();
        if i as i64 >= n {
            bail!("device: {s:?} asked for, but {n} CUDA device(s) are visible");
        }
    }
    Ok(dev)
}

/// The name of a device as `cpu` / `cuda:N`.
pub fn device_name(d: Device) -> String {
    match d {
        Device::Cuda(i) => format!("cuda:{i}"),
        Device::Mps => "mps".into(),
        Device::Vulkan => "vulkan".into(),
        Device::Cpu => "cpu".into(),
    }
}

/// Parse a `--thresholds` value `T_M,R_DEG` (metres, degrees), e.g. `0.25,2`.
pub fn parse_threshold(s: &str) -> Result<Threshold, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [t, r] = parts.as_slice() else {
        return Err(format!("expected METRES,DEGREES (e.g. 0.25,2), got {s:?}"));
    };
    let num = |v: &str, what: &str| {
        v.parse::<f64>()
            .map_err(|_| format!("{what} threshold {v:?} is not a number"))
    };
    Threshold::new(num(t, "translation")?, num(r, "rotation")?).map_err(|e| e.to_string())
}

/// Which dataset to load and how.
#[derive(Debug, Clone, PartialEq)]
pub struct DataSpec {
    /// Dataset kind, one of [`KINDS`].
    pub kind: String,
    /// Scene folder.
    pub root: PathBuf,
    /// Integer downsampling factor.
    pub downsample: usize,
    /// Composite RGBA on white.
    pub white_background: bool,
    /// Held-out split of `transforms` datasets.
    pub eval_split: String,
}

impl DataSpec {
    /// The scene's name: the data root's folder name.
    pub fn scene_name(&self) -> String {
        let abs = std::path::absolute(&self.root).unwrap_or_else(|_| self.root.clone());
        let norm: PathBuf = abs.components().collect();
        norm.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| self.root.display().to_string())
    }

    /// Image decoding options.
    pub fn image_options(&self) -> ImageOptions {
        ImageOptions {
            downsample: self.downsample,
            white_background: self.white_background,
        }
    }
}

/// Load the frames of a scene through [`pm_data::load_scene`], the loader `pmrs.data.load_scene`
/// calls too (the kinds' rules are in its module). Errors name the dataset root.
pub fn load_frames(spec: &DataSpec) -> Result<SceneFrames> {
    let root = spec.root.as_path();
    let ctx = || {
        format!(
            "cannot load the {} dataset at {}",
            spec.kind,
            root.display()
        )
    };
    let opts = pm_data::LoadOptions {
        eval_split: pm_data::parse_eval_split(&spec.eval_split)?,
        ..pm_data::LoadOptions::default()
    };
    Ok(pm_data::load_scene(&spec.kind, root, &opts)
        .with_context(ctx)?
        .frames)
}

/// Check that every frame decodes to `[width, height]` at the spec's downsampling (from the
/// intrinsics, before decoding anything).
pub fn check_image_size(frames: &[Frame], spec: &DataSpec, expected: [i64; 2]) -> Result<()> {
    for f in frames {
        let k = f
            .intrinsics
            .scaled(spec.downsample as f64)
            .with_context(|| format!("frame {}", f.name))?;
        if [k.width, k.height] != expected {
            bail!(
                "image size mismatch: the checkpoint was trained on {}x{} images, but frame {} of \
                 {} is {}x{} at downsample {} ({}x{} in the file); pass --downsample to match",
                expected[0],
                expected[1],
                f.name,
                spec.root.display(),
                k.width,
                k.height,
                spec.downsample,
                f.intrinsics.width,
                f.intrinsics.height
            );
        }
    }
    Ok(())
}

/// Quantise `[0, 1]` values to 8 bits and back, as the trainer stores its images
/// (`round(x * 255)`, ties to even as torch rounds, clamped to `[0, 255]`, then `/ 255`).
pub fn quantize_u8(data: &mut [f32]) {
    for v in data.iter_mut() {
        *v = (*v * 255.0).round_ties_even().clamp(0.0, 255.0) / 255.0;
    }
}

/// A predicted pose `[R | t]` (12 numbers, row-major 3x4, NeRF world) made rigid (rotation
/// projected onto SO(3) by SVD) and mapped to the dataset's frame and units.
pub fn pose12_to_dataset(p: &[f64], world: &WorldSetup) -> Result<Matrix4<f64>> {
    if p.len() != 12 {
        bail!("expected 12 pose numbers, got {}", p.len());
    }
    if p.iter().any(|v| !v.is_finite()) {
        bail!("the network predicted a pose with NaN or inf");
    }
    let m = Matrix3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]);
    let r = pm_render::se3::host::project_to_so3(&m)?;
    let mut c2w = Matrix4::identity();
    c2w.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    c2w.fixed_view_mut::<3, 1>(0, 3)
        .copy_from(&Vector3::new(p[3], p[7], p[11]));
    Ok(world.to_dataset(&c2w))
}

/// The wxyz quaternion (`w >= 0`) and translation of a rigid pose.
pub fn quat_translation(c2w: &Matrix4<f64>) -> Result<([f64; 4], [f64; 3])> {
    let r: Matrix3<f64> = c2w.fixed_view::<3, 3>(0, 0).into_owned();
    let q = pm_render::se3::host::matrix_to_quat(&r)?;
    Ok((q, [c2w[(0, 3)], c2w[(1, 3)], c2w[(2, 3)]]))
}

/// One evaluated frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameResult {
    /// Frame name.
    pub name: String,
    /// Predicted c2w, dataset frame and units, OpenGL camera axes.
    pub pred_c2w: Matrix4<f64>,
    /// Ground-truth c2w, same convention.
    pub gt_c2w: Matrix4<f64>,
    /// Translation error (dataset units).
    pub t_err_m: f64,
    /// Rotation error (degrees).
    pub r_err_deg: f64,
}

/// The header of a poses file.
pub const POSES_HEADER: &str = "# pm-eval predicted poses: one line per frame: name qw qx qy qz \
tx ty tz t_err_m r_err_deg. The pose is camera-to-world (c2w: R maps camera axes to world axes, \
t is the camera centre) in the dataset's own world frame and units (metres for 7-Scenes and \
Cambridge); quaternion wxyz (Hamilton, w >= 0) of R; camera axes as pmrs uses them: OpenGL \
(x right, y up, looking along -z). t_err_m: distance to the true camera centre (dataset units); \
r_err_deg: angle of R_pred R_gt^T. Whitespace in names is replaced by '_'.";

/// The poses file: [`POSES_HEADER`], then one line per frame
/// `name qw qx qy qz tx ty tz t_err_m r_err_deg` (numbers in Rust's shortest round-trip form).
pub fn format_poses(frames: &[FrameResult]) -> Result<String> {
    let mut out = String::with_capacity(64 + frames.len() * 160);
    out.push_str(POSES_HEADER);
    out.push('\n');
    for f in frames {
        let (q, t) = quat_translation(&f.pred_c2w)?;
        let name: String = f
            .name
            .chars()
            .map(|c| if c.is_whitespace() { '_' } else { c })
            .collect();
        let name = if name.is_empty() { "_".into() } else { name };
        let _ = writeln!(
            out,
            "{name} {} {} {} {} {} {} {} {} {}",
            q[0], q[1], q[2], q[3], t[0], t[1], t[2], f.t_err_m, f.r_err_deg
        );
    }
    Ok(out)
}

/// Wall times of an evaluation.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Timing {
    /// Images evaluated.
    pub images: usize,
    /// Batch size of the inference.
    pub batch: usize,
    /// Image width and height (the dataset's resolution after downsampling).
    pub width: i64,
    /// Image height.
    pub height: i64,
    /// Device of the inference.
    pub device: String,
    /// Threads of libtorch's CPU operations.
    pub torch_threads: i32,
    /// Seconds spent decoding images (parallel decode, downsampling, 8-bit quantisation).
    pub decode_s: f64,
    /// `decode_s` per image, milliseconds.
    pub decode_ms_per_image: f64,
    /// Seconds of one untimed warm-up forward pass on the first batch.
    pub warmup_s: f64,
    /// Seconds of inference alone: from decoded host batches to host poses (copy to the
    /// device, forward pass without gradients, copy back), warm-up excluded.
    pub inference_s: f64,
    /// `inference_s` per image, milliseconds.
    pub ms_per_image: f64,
    /// Images per second of the inference.
    pub images_per_s: f64,
    /// Seconds from start to the end of the evaluation (loading included).
    pub total_s: f64,
}

/// Runs an APR over the frames of a split.
#[derive(Debug)]
pub struct Evaluator<'a> {
    /// The network (evaluation mode is used: running batch-norm statistics).
    pub net: &'a AprNet,
    /// Images per forward pass.
    pub batch: usize,
    /// Decoding options.
    pub options: ImageOptions,
}

impl Evaluator<'_> {
    /// Predicted poses `[R | t]` (12 numbers each, NeRF world) of `frames`, in order, with the
    /// timing. Images are decoded in chunks (parallel within a chunk) to bound memory.
    pub fn predict(&self, frames: &[Frame]) -> Result<(Vec<[f64; 12]>, Timing)> {
        if self.batch == 0 {
            bail!("batch: expected >= 1, got 0");
        }
        let device = self.net.device();
        let kind = self.net.kind();
        let chunk = self.batch * (256 / self.batch).max(1);
        let mut timing = Timing {
            images: frames.len(),
            batch: self.batch,
            device: device_name(device),
            torch_threads: tch::get_num_threads(),
            ..Default::default()
        };
        let mut poses = Vec::with_capacity(frames.len());
        let mut warm = false;
        for part in frames.chunks(chunk) {
            let t0 = Instant::now();
            let paths: Vec<PathBuf> = part.iter().map(|f| f.image_path.clone()).collect();
            let intr: Vec<_> = part.iter().map(|f| Some(f.intrinsics)).collect();
            let dist: Vec<_> = part.iter().map(|f| f.distortion).collect();
            let mut images = img::load_many(&paths, &self.options, &intr, &dist)?;
            let (w, h) = (images[0].width, images[0].height);
            for (im, f) in images.iter_mut().zip(part) {
                if (im.width, im.height) != (w, h) {
                    bail!(
                        "image {} is {}x{}, unlike the {w}x{h} of the others",
                        f.image_path.display(),
                        im.width,
                        im.height
                    );
                }
                quantize_u8(&mut im.data);
            }
            timing.width = w as i64;
            timing.height = h as i64;
            let mut flat = Vec::with_capacity(images.len() * w * h * 3);
            for im in &images {
                flat.extend_from_slice(&im.data);
            }
            drop(images);
            let host =
                Tensor::f_from_slice(&flat)?.f_view([part.len() as i64, h as i64, w as i64, 3])?;
            timing.decode_s += t0.elapsed().as_secs_f64();
            for start in (0..part.len()).step_by(self.batch) {
                let n = self.batch.min(part.len() - start);
                let x = host.f_narrow(0, start as i64, n as i64)?;
                if !warm {
                    let t = Instant::now();
                    self.forward(&x, device, kind)?;
                    timing.warmup_s = t.elapsed().as_secs_f64();
                    warm = true;
                }
                let t = Instant::now();
                let p = self.forward(&x, device, kind)?;
                timing.inference_s += t.elapsed().as_secs_f64();
                for row in p.chunks_exact(12) {
                    let mut a = [0.0; 12];
                    a.copy_from_slice(row);
                    poses.push(a);
                }
            }
        }
        let n = frames.len().max(1) as f64;
        timing.decode_ms_per_image = 1e3 * timing.decode_s / n;
        timing.ms_per_image = 1e3 * timing.inference_s / n;
        timing.images_per_s = if timing.inference_s > 0.0 {
            frames.len() as f64 / timing.inference_s
        } else {
            0.0
        };
        Ok((poses, timing))
    }

    /// One batch: host `[B, H, W, 3]` float32 -> host poses (12 per image, float64).
    fn forward(&self, x: &Tensor, device: Device, kind: Kind) -> Result<Vec<f64>> {
        let out = tch::no_grad(|| -> Result<Tensor> {
            let x = x.f_to_device(device)?.f_to_kind(kind)?;
            let pose = self.net.forward(&x, false, false)?.pose;
            Ok(pose
                .f_to_device(Device::Cpu)?
                .f_to_kind(Kind::Double)?
                .f_contiguous()?
                .f_view([-1])?)
        })?;
        Ok(Vec::<f64>::try_from(&out)?)
    }
}

/// Per-frame errors of predictions (NeRF world, 12 numbers each) against `frames`' poses.
pub fn frame_results(
    frames: &[Frame],
    pred: &[[f64; 12]],
    world: &WorldSetup,
) -> Result<Vec<FrameResult>> {
    if frames.len() != pred.len() {
        bail!("{} predictions for {} frames", pred.len(), frames.len());
    }
    let mapped: Vec<Matrix4<f64>> = frames
        .iter()
        .zip(pred)
        .map(|(f, p)| pose12_to_dataset(p, world).with_context(|| format!("frame {}", f.name)))
        .collect::<Result<_>>()?;
    let as34 = |m: &Matrix4<f64>| -> HostPose { m.fixed_view::<3, 4>(0, 0).into_owned() };
    let e = metrics::pose_errors(
        &mapped.iter().map(as34).collect::<Vec<_>>(),
        &frames.iter().map(|f| as34(&f.c2w)).collect::<Vec<_>>(),
    )?;
    Ok(frames
        .iter()
        .zip(mapped)
        .enumerate()
        .map(|(i, (f, m))| FrameResult {
            name: f.name.clone(),
            pred_c2w: m,
            gt_c2w: f.c2w,
            t_err_m: e.t_err_m[i],
            r_err_deg: e.r_err_deg[i],
        })
        .collect())
}

/// Outlier analysis (PoseMap, Sec. 4): mean errors of the 30 evaluated frames farthest from
/// k-means clusters (k = 10, seed 0) of the training positions.
pub fn outliers(train: &[Frame], results: &[FrameResult]) -> Result<OutlierEntry> {
    let opts = OutlierOptions::default();
    let pos = |m: &Matrix4<f64>| Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    let tp: Vec<Vector3<f64>> = train.iter().map(|f| pos(&f.c2w)).collect();
    let sp: Vec<Vector3<f64>> = results.iter().map(|r| pos(&r.gt_c2w)).collect();
    let e = PoseErrors::new(
        results.iter().map(|r| r.t_err_m).collect(),
        results.iter().map(|r| r.r_err_deg).collect(),
    )?;
    let a = metrics::outlier_analysis(&tp, &sp, &e, &opts)?;
    Ok(OutlierEntry {
        k: a.centres.len(),
        top_k: opts.top_k,
        seed: opts.seed,
        n_train: tp.len(),
        mean_t_err_m: a.mean_t_err_m,
        mean_r_err_deg: a.mean_r_err_deg,
        names: a.indices.iter().map(|&i| results[i].name.clone()).collect(),
        distance_m: a.indices.iter().map(|&i| a.distance_m[i]).collect(),
        indices: a.indices,
        centres: a.centres.iter().map(|c| [c.x, c.y, c.z]).collect(),
    })
}

/// Thumbnail side of `pm-eval --retrieval`.
pub const RETRIEVAL_SIZE: i64 = pm_render::retrieval::DEFAULT_THUMBNAIL_SIZE;

/// Thumbnail descriptors `[N, 3 * size * size]` (float32, see
/// `pm_render::retrieval::thumbnail_descriptors`) of the frames' images, decoded and quantised
/// to 8 bits as [`Evaluator`] does, 64 images at a time (images may differ in size).
pub fn frame_descriptors(frames: &[Frame], options: &ImageOptions, size: i64) -> Result<Tensor> {
    if frames.is_empty() {
        bail!("no frames to describe");
    }
    let mut parts = Vec::with_capacity(frames.len());
    for part in frames.chunks(64) {
        let paths: Vec<PathBuf> = part.iter().map(|f| f.image_path.clone()).collect();
        let intr: Vec<_> = part.iter().map(|f| Some(f.intrinsics)).collect();
        let dist: Vec<_> = part.iter().map(|f| f.distortion).collect();
        let images = img::load_many(&paths, options, &intr, &dist)?;
        for (mut im, f) in images.into_iter().zip(part) {
            quantize_u8(&mut im.data);
            let x = Tensor::f_from_slice(&im.data)?.f_view([
                1,
                im.height as i64,
                im.width as i64,
                3,
            ])?;
            let d = pm_render::retrieval::thumbnail_descriptors(&x, size)
                .with_context(|| format!("image {}", f.image_path.display()))?;
            parts.push(d);
        }
    }
    Ok(Tensor::f_cat(&parts, 0)?)
}

/// One frame of the retrieval baseline.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RetrievalMatch {
    /// Frame name.
    pub name: String,
    /// The nearest training frame, whose pose is the prediction.
    pub train_name: String,
    /// Index of that frame in the training split.
    pub train_index: usize,
    /// Cosine similarity of the two descriptors, in `[-1, 1]`.
    pub score: f64,
    /// Translation error (dataset units).
    pub t_err_m: f64,
    /// Rotation error (degrees).
    pub r_err_deg: f64,
}

/// The retrieval baseline of the report (`--retrieval`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RetrievalEntry {
    /// What it is, in words.
    pub method: String,
    /// Thumbnail side.
    pub size: i64,
    /// Training frames in the database.
    pub n_database: usize,
    /// Seconds of decoding, describing and searching, both splits.
    pub total_s: f64,
    /// Errors summary (same thresholds as the APR's).
    pub summary: SummaryEntry,
    /// Per-frame matches, in the order of the evaluated frames.
    pub frames: Vec<RetrievalMatch>,
}

/// The retrieval baseline (`pm_render::retrieval`): each of `frames` takes the pose of the
/// training frame (of `train`) with the most similar `size x size` thumbnail descriptor;
/// errors against `frames`' poses, summarised at the defaults and `thresholds`.
pub fn retrieval(
    train: &[Frame],
    frames: &[Frame],
    options: &ImageOptions,
    size: i64,
    thresholds: &[Threshold],
) -> Result<RetrievalEntry> {
    let t0 = Instant::now();
    if train.is_empty() {
        bail!("retrieval: the training split is empty");
    }
    let db = frame_descriptors(train, options, size).context("retrieval: training images")?;
    let index = pm_render::retrieval::RetrievalIndex::from_descriptors(
        db,
        train.iter().map(|f| f.c2w).collect(),
        size,
    )?;
    let q = frame_descriptors(frames, options, size).context("retrieval: evaluated images")?;
    let found = index.localize_descriptors(&q)?;
    let as34 = |m: &Matrix4<f64>| -> HostPose { m.fixed_view::<3, 4>(0, 0).into_owned() };
    let e = metrics::pose_errors(
        &found.c2w.iter().map(as34).collect::<Vec<_>>(),
        &frames.iter().map(|f| as34(&f.c2w)).collect::<Vec<_>>(),
    )?;
    let summary = metrics::summarize(&e, thresholds)?;
    let matches = frames
        .iter()
        .enumerate()
        .map(|(i, f)| RetrievalMatch {
            name: f.name.clone(),
            train_name: train[found.indices[i]].name.clone(),
            train_index: found.indices[i],
            score: found.scores[i],
            t_err_m: e.t_err_m[i],
            r_err_deg: e.r_err_deg[i],
        })
        .collect();
    Ok(RetrievalEntry {
        method: format!(
            "nearest training image by {size}x{size} RGB thumbnail (zero-mean, unit-norm: \
             normalised cross-correlation); its pose"
        ),
        size,
        n_database: index.len(),
        total_s: t0.elapsed().as_secs_f64(),
        summary: (&summary).into(),
        frames: matches,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{AprConfig, Backbone};
    use approx::assert_abs_diff_eq;
    use pm_render::camera::Intrinsics;
    use safetensors::Dtype;

    /// A safetensors file in memory with `tensors` (f32) and `metadata`.
    fn st_bytes(tensors: &[(&str, Vec<usize>, Vec<f32>)], metadata: &[(&str, &str)]) -> Vec<u8> {
        let mut header = serde_json::Map::new();
        let meta: serde_json::Map<String, serde_json::Value> = metadata
            .iter()
            .map(|(k, v)| ((*k).to_owned(), serde_json::Value::String((*v).to_owned())))
            .collect();
        if !meta.is_empty() {
            header.insert("__metadata__".into(), meta.into());
        }
        let mut data = Vec::new();
        for (name, shape, values) in tensors {
            let start = data.len();
            for v in values {
                data.extend_from_slice(&v.to_le_bytes());
            }
            header.insert(
                (*name).to_owned(),
                serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [start, data.len()]}),
            );
        }
        let mut h = serde_json::to_vec(&header).expect("json");
        while h.len() % 8 != 0 {
            h.push(b' ');
        }
        let mut out = (h.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(&h);
        out.extend_from_slice(&data);
        out
    }

    fn apr_state() -> serde_json::Value {
        serde_json::json!({
            "format": APR_FORMAT, "kind": "pmnet", "step": 7,
            "apr": {"feature_dim": 8, "feature_stride": 4},
            "world": {"average_c2w": [[1.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 2.0],
                                      [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]],
                      "scale": 0.5},
            "image_size": [64, 48], "intrinsics": [40.0, 40.0, 32.0, 24.0],
            "data": {"kind": "synthetic", "root": "out/x/dataset", "downsample": 1,
                     "white_background": true, "eval_split": "test_or_val"},
        })
    }

    #[test]
    fn model_names_and_dtypes() {
        assert_eq!(model_name("model/pose_head.bias"), Some("pose_head.bias"));
        assert_eq!(model_name("optim/apr/0/exp_avg"), None);
        assert_eq!(model_name("model/"), None);
        assert_eq!(kind_of(Dtype::F32), Some(Kind::Float));
        assert_eq!(kind_of(Dtype::F64), Some(Kind::Double));
        assert_eq!(kind_of(Dtype::U8), Some(Kind::Uint8));
    }

    #[test]
    fn checkpoint_header_state_and_tensors() {
        let state = apr_state().to_string();
        let bytes = st_bytes(
            &[
                ("model/b", vec![2], vec![1.0, 2.0]),
                ("model/a", vec![2, 1], vec![3.0, 4.0]),
                ("optim/apr/0/exp_avg", vec![1], vec![9.0]),
            ],
            &[("pmrs_format", CHECKPOINT_FORMAT), ("state", &state)],
        );
        let ck = Checkpoint::parse(Path::new("x.safetensors"), &bytes).expect("parse");
        let names: Vec<&str> = ck.tensors.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["a", "b"]);
        let a = ck.tensor("a").expect("a");
        assert_eq!(a.size(), [2, 1]);
        assert_eq!(Vec::<f32>::try_from(a.view([-1])).expect("v"), [3.0, 4.0]);
        let s = AprState::from_checkpoint(&ck).expect("state");
        assert_eq!(s.image_size, [64, 48]);
        assert_eq!(s.apr.feature_dim, 8);
        assert_eq!(s.data.as_ref().map(|d| d.kind.as_str()), Some("synthetic"));
        // adapt_hidden: absent from the state and the tensors -> the default.
        assert_eq!(s.apr_config(&ck).adapt_hidden, DEFAULT_ADAPT_HIDDEN);
        let w = s.world_setup();
        let back = w.to_dataset(&Matrix4::identity());
        assert_abs_diff_eq!(back[(2, 3)], 3.0, epsilon = 1e-12);
    }

    #[test]
    fn adapt_hidden_is_read_from_the_tensors() {
        let state = apr_state().to_string();
        let bytes = st_bytes(
            &[(
                "model/adapt1.conv1.weight",
                vec![4, 64, 1, 1],
                vec![0.0; 256],
            )],
            &[("pmrs_format", CHECKPOINT_FORMAT), ("state", &state)],
        );
        let ck = Checkpoint::parse(Path::new("x"), &bytes).expect("parse");
        let s = AprState::from_checkpoint(&ck).expect("state");
        assert_eq!(s.apr_config(&ck).adapt_hidden, 4);
    }

    #[test]
    fn backbone_is_read_from_the_state() {
        tch::manual_seed(11);
        let config = AprConfig {
            feature_dim: 8,
            adapt_hidden: 4,
            feature_stride: 4,
            backbone: Backbone::Compact,
        };
        let src = AprNet::new(config, Kind::Float, Device::Cpu).expect("net");
        let vars: Vec<(String, Vec<usize>, Vec<f32>)> = src
            .variables()
            .into_iter()
            .map(|(n, t)| {
                let shape = t.size().iter().map(|&d| d as usize).collect();
                let v = Vec::<f32>::try_from(t.detach().reshape([-1])).expect("values");
                (format!("{MODEL_PREFIX}{n}"), shape, v)
            })
            .collect();
        let named: Vec<(&str, Vec<usize>, Vec<f32>)> = vars
            .iter()
            .map(|(n, s, v)| (n.as_str(), s.clone(), v.clone()))
            .collect();
        let ck_with = |apr: serde_json::Value| {
            let mut st = apr_state();
            st["apr"] = apr;
            let state = st.to_string();
            let b = st_bytes(
                &named,
                &[("pmrs_format", CHECKPOINT_FORMAT), ("state", &state)],
            );
            Checkpoint::parse(Path::new("dir/c.safetensors"), &b).expect("parse")
        };

        let ck = ck_with(serde_json::json!(
            {"feature_dim": 8, "feature_stride": 4, "backbone": "compact"}));
        let s = AprState::from_checkpoint(&ck).expect("state");
        assert_eq!(s.apr.backbone, Backbone::Compact);
        let c = s.apr_config(&ck);
        assert_eq!(c, config); // adapt_hidden 4 from the tensors
        let net = build_network(&ck, &s, Device::Cpu).expect("build");
        assert_eq!(net.config().backbone, Backbone::Compact);
        assert_eq!(net.parameter_count(), src.parameter_count());
        for ((n, a), (_, b)) in src.variables().iter().zip(net.variables().iter()) {
            assert!(a.equal(b), "{n}");
        }
        // The state serialises the name back.
        let back = serde_json::to_value(&s.apr).expect("json");
        assert_eq!(back["backbone"], "compact");

        // No backbone (older checkpoints), or null: vgg16, which these tensors do not fit.
        for apr in [
            serde_json::json!({"feature_dim": 8, "feature_stride": 4}),
            serde_json::json!({"feature_dim": 8, "feature_stride": 4, "backbone": null}),
        ] {
            let ck = ck_with(apr);
            let s = AprState::from_checkpoint(&ck).expect("state");
            assert_eq!(s.apr.backbone, Backbone::Vgg16);
            assert_eq!(s.apr_config(&ck).backbone, Backbone::Vgg16);
            let e = format!(
                "{:#}",
                build_network(&ck, &s, Device::Cpu).expect_err("vgg16")
            );
            assert!(
                e.contains("dir/c.safetensors") && e.contains("do not fit"),
                "{e}"
            );
        }

        // An unknown name: a named error listing the valid ones.
        for bad in [serde_json::json!("resnet50"), serde_json::json!(3)] {
            let ck = ck_with(serde_json::json!(
                {"feature_dim": 8, "feature_stride": 4, "backbone": bad}));
            let e = format!(
                "{:#}",
                AprState::from_checkpoint(&ck).expect_err("bad backbone")
            );
            assert!(
                e.contains("dir/c.safetensors") && e.contains("backbone"),
                "{e}"
            );
            if bad.is_string() {
                assert!(
                    e.contains("apr.backbone: ")
                        && e.contains("\"resnet50\"")
                        && e.contains("\"vgg16\"")
                        && e.contains("\"vgg16_bn\"")
                        && e.contains("\"compact\""),
                    "{e}"
                );
            }
        }
    }

    #[test]
    fn bad_checkpoints_are_named_errors() {
        let p = Path::new("dir/bad.safetensors");
        let err = |b: &[u8]| format!("{:#}", Checkpoint::parse(p, b).expect_err("bad"));
        let e = err(b"garbage, not a safetensors file at all");
        assert!(
            e.contains("bad.safetensors") && e.contains("safetensors"),
            "{e}"
        );
        let e = err(b"");
        assert!(e.contains("bad.safetensors"), "{e}");
        let e = err(&st_bytes(&[], &[]));
        assert!(e.contains("not a pmrs checkpoint"), "{e}");
        let e = err(&st_bytes(&[], &[("pmrs_format", "other-9")]));
        assert!(e.contains("unsupported format"), "{e}");
        let e = err(&st_bytes(&[], &[("pmrs_format", CHECKPOINT_FORMAT)]));
        assert!(e.contains("no 'state'"), "{e}");
        let e = err(&st_bytes(
            &[],
            &[("pmrs_format", CHECKPOINT_FORMAT), ("state", "{oops")],
        ));
        assert!(e.contains("not valid JSON"), "{e}");
        // A NeRF checkpoint is not an APR checkpoint.
        let nerf = st_bytes(
            &[],
            &[
                ("pmrs_format", CHECKPOINT_FORMAT),
                ("state", "{\"stage\": 2}"),
            ],
        );
        let ck = Checkpoint::parse(p, &nerf).expect("parse");
        let e = AprState::from_checkpoint(&ck)
            .expect_err("nerf")
            .to_string();
        assert!(
            e.contains("not an APR checkpoint") && e.contains("NeRF"),
            "{e}"
        );
        let mut st = apr_state();
        st["world"]["scale"] = serde_json::json!(-1.0);
        let b = st_bytes(
            &[],
            &[
                ("pmrs_format", CHECKPOINT_FORMAT),
                ("state", &st.to_string()),
            ],
        );
        let e = AprState::from_checkpoint(&Checkpoint::parse(p, &b).expect("p"))
            .expect_err("scale")
            .to_string();
        assert!(e.contains("scale"), "{e}");
        let e = format!(
            "{:#}",
            Checkpoint::read(Path::new("/nonexistent/ck.safetensors")).expect_err("missing")
        );
        assert!(
            e.contains("checkpoint not found: /nonexistent/ck.safetensors"),
            "{e}"
        );
    }

    #[test]
    fn thresholds_and_devices_parse() {
        let t = parse_threshold("0.25,2").expect("t");
        assert_eq!((t.t_m, t.r_deg), (0.25, 2.0));
        assert_eq!(t.key(), "25cm_2deg");
        assert!(parse_threshold("0.25").is_err());
        assert!(parse_threshold("a,2").is_err());
        assert!(parse_threshold("-1,2").is_err());
        assert_eq!(parse_device("cpu").expect("cpu"), Device::Cpu);
        assert!(parse_device("gpu").is_err());
        assert!(parse_device("cuda:999").is_err());
    }

    #[test]
    fn quantisation_matches_torch() {
        // round half to even, as torch.round: 0.5 / 255 * 255 = 0.5 -> 0; 1.5 -> 2.
        let mut v = [0.5 / 255.0, 1.5 / 255.0, 1.2, -0.1, 128.0 / 255.0];
        quantize_u8(&mut v);
        assert_eq!(v, [0.0, 2.0 / 255.0, 1.0, 0.0, 128.0 / 255.0]);
    }

    #[test]
    fn predictions_are_projected_and_mapped_to_the_dataset() {
        let state: AprState = serde_json::from_value(apr_state()).expect("state");
        let w = state.world_setup();
        // A slightly non-orthonormal identity at NeRF position (1, 0, 0).
        let p = [1.01, 0.0, 0.0, 1.0, 0.0, 0.99, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let m = pose12_to_dataset(&p, &w).expect("map");
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        assert_abs_diff_eq!(r, Matrix3::identity(), epsilon = 1e-12);
        // dataset = A * (t / scale): (1 / 0.5 + 1, 2, 3).
        assert_abs_diff_eq!(m[(0, 3)], 3.0, epsilon = 1e-12);
        assert_abs_diff_eq!(m[(1, 3)], 2.0, epsilon = 1e-12);
        assert!(pose12_to_dataset(&[f64::NAN; 12], &w).is_err());
        assert!(pose12_to_dataset(&[0.0; 11], &w).is_err());
    }

    fn frame(name: &str, c2w: Matrix4<f64>) -> Frame {
        Frame {
            name: name.into(),
            image_path: PathBuf::from(format!("{name}.png")),
            c2w,
            intrinsics: Intrinsics::new(40.0, 40.0, 32.0, 24.0, 64, 48).expect("k"),
            distortion: None,
            sequence: None,
        }
    }

    #[test]
    fn pose_file_lines_and_errors() {
        let state: AprState = serde_json::from_value(apr_state()).expect("state");
        let w = state.world_setup();
        let rot = nalgebra::Rotation3::from_euler_angles(0.1, 0.2, 0.3);
        let mut gt = Matrix4::identity();
        gt.fixed_view_mut::<3, 3>(0, 0).copy_from(rot.matrix());
        gt[(0, 3)] = 1.5;
        let frames = vec![frame("seq-01/frame 0", gt), frame("b", Matrix4::identity())];
        // Predict the NeRF-world versions of (gt shifted by 0.1 m along x, identity).
        let mut shifted = gt;
        shifted[(0, 3)] += 0.1;
        let pred: Vec<[f64; 12]> = [shifted, Matrix4::identity()]
            .iter()
            .map(|m| {
                let n = w.to_nerf(m);
                let mut a = [0.0; 12];
                for i in 0..3 {
                    for j in 0..4 {
                        a[i * 4 + j] = n[(i, j)];
                    }
                }
                a
            })
            .collect();
        let res = frame_results(&frames, &pred, &w).expect("results");
        assert_abs_diff_eq!(res[0].t_err_m, 0.1, epsilon = 1e-9);
        assert_abs_diff_eq!(res[0].r_err_deg, 0.0, epsilon = 1e-6);
        assert_abs_diff_eq!(res[1].t_err_m, 0.0, epsilon = 1e-9);
        let text = format_poses(&res).expect("format");
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        assert!(lines[0].starts_with('#') && lines[0].contains("OpenGL"));
        assert!(lines[0].contains("qw qx qy qz tx ty tz t_err_m r_err_deg"));
        let f: Vec<&str> = lines[1].split(' ').collect();
        assert_eq!(f.len(), 10);
        assert_eq!(f[0], "seq-01/frame_0");
        let q: Vec<f64> = f[1..5].iter().map(|v| v.parse().expect("n")).collect();
        let want = pm_render::se3::host::matrix_to_quat(rot.matrix()).expect("q");
        for (a, b) in q.iter().zip(want) {
            assert_abs_diff_eq!(*a, b, epsilon = 1e-12);
        }
        assert!(q[0] >= 0.0);
        assert_abs_diff_eq!(f[5].parse::<f64>().expect("tx"), 1.6, epsilon = 1e-12);
        assert_abs_diff_eq!(f[8].parse::<f64>().expect("t"), 0.1, epsilon = 1e-9);
        assert_eq!(lines[2].split(' ').next(), Some("b"));
        // Outliers over the two frames (top_k caps at the number of frames).
        let o = outliers(&frames, &res).expect("outliers");
        assert_eq!(o.indices.len(), 2);
        assert_abs_diff_eq!(o.mean_t_err_m, 0.05, epsilon = 1e-9);
        assert!(frame_results(&frames[..1], &pred, &w).is_err());
    }

    #[test]
    fn image_size_is_checked_from_the_intrinsics() {
        let frames = vec![frame("a", Matrix4::identity())];
        let mut spec = DataSpec {
            kind: "synthetic".into(),
            root: PathBuf::from("/data/scene"),
            downsample: 1,
            white_background: true,
            eval_split: "test_or_val".into(),
        };
        check_image_size(&frames, &spec, [64, 48]).expect("same size");
        spec.downsample = 2;
        let e = check_image_size(&frames, &spec, [64, 48])
            .expect_err("mismatch")
            .to_string();
        assert!(e.contains("64x48") && e.contains("32x24"), "{e}");
        assert_eq!(spec.scene_name(), "scene");
        let e = load_frames(&DataSpec {
            root: PathBuf::from("/nonexistent/scene"),
            ..spec.clone()
        })
        .expect_err("missing")
        .to_string();
        assert!(e.contains("/nonexistent/scene"), "{e}");
        let dir = tempfile::tempdir().expect("tmp");
        let e = load_frames(&DataSpec {
            root: dir.path().to_path_buf(),
            kind: "nope".into(),
            ..spec
        })
        .expect_err("kind");
        let e = format!("{e:#}"); // as pm-eval prints it: with the chain
        assert!(e.contains("unknown dataset kind"), "{e}");
    }

    #[test]
    fn retrieval_finds_the_training_frame_of_a_copy() {
        let dir = tempfile::tempdir().expect("tmp");
        let mut train = Vec::new();
        for i in 0..4u32 {
            let path = dir.path().join(format!("t{i}.png"));
            image::RgbImage::from_fn(40, 30, |x, y| {
                let v = ((x * (i + 1) + y * (3 - i)) * 7 % 256) as u8;
                image::Rgb([v, 255 - v, (x * 6) as u8])
            })
            .save(&path)
            .expect("save");
            let mut c2w = Matrix4::identity();
            c2w[(0, 3)] = f64::from(i);
            let mut f = frame(&format!("train{i}"), c2w);
            f.image_path = path;
            f.intrinsics = Intrinsics::new(30.0, 30.0, 20.0, 15.0, 40, 30).expect("k");
            train.push(f);
        }
        // Queries: copies of training frames 2 and 0, with poses 0.5 m off along y.
        let queries: Vec<Frame> = [2usize, 0]
            .iter()
            .map(|&i| {
                let mut f = train[i].clone();
                f.name = format!("query{i}");
                f.c2w[(1, 3)] = 0.5;
                f
            })
            .collect();
        let r = retrieval(&train, &queries, &ImageOptions::default(), 8, &[]).expect("nn");
        assert_eq!((r.size, r.n_database), (8, 4));
        let idx: Vec<usize> = r.frames.iter().map(|m| m.train_index).collect();
        assert_eq!(idx, [2, 0]);
        assert_eq!(r.frames[0].train_name, "train2");
        for m in &r.frames {
            assert_abs_diff_eq!(m.score, 1.0, epsilon = 1e-5);
            assert_abs_diff_eq!(m.t_err_m, 0.5, epsilon = 1e-12);
            assert_abs_diff_eq!(m.r_err_deg, 0.0, epsilon = 1e-9);
        }
        assert_abs_diff_eq!(r.summary.median_t_err_m, 0.5, epsilon = 1e-12);
        assert_eq!(r.summary.recalls.len(), 3);
        let d = frame_descriptors(&train, &ImageOptions::default(), 8).expect("d");
        assert_eq!(d.size(), [4, 3 * 8 * 8]);
        assert!(retrieval(&[], &queries, &ImageOptions::default(), 8, &[]).is_err());
    }

    #[test]
    fn evaluator_runs_a_tiny_network_end_to_end() {
        // Two 32x32 PNGs in the 7-Scenes-less layout: just frames with paths.
        let dir = tempfile::tempdir().expect("tmp");
        let mut frames = Vec::new();
        for i in 0..3u8 {
            let path = dir.path().join(format!("{i}.png"));
            image::RgbImage::from_fn(32, 32, |x, y| {
                image::Rgb([x as u8 * 8, y as u8 * 8, i * 80])
            })
            .save(&path)
            .expect("save");
            let mut f = frame(&format!("f{i}"), Matrix4::identity());
            f.image_path = path;
            f.intrinsics = Intrinsics::new(30.0, 30.0, 16.0, 16.0, 32, 32).expect("k");
            frames.push(f);
        }
        tch::manual_seed(0);
        let net = AprNet::new(
            AprConfig {
                feature_dim: 4,
                adapt_hidden: 4,
                feature_stride: 4,
                ..AprConfig::default()
            },
            Kind::Float,
            Device::Cpu,
        )
        .expect("net");
        let ev = Evaluator {
            net: &net,
            batch: 2,
            options: ImageOptions::default(),
        };
        let (poses, timing) = ev.predict(&frames).expect("predict");
        assert_eq!(poses.len(), 3);
        assert_eq!((timing.width, timing.height, timing.images), (32, 32, 3));
        assert!(timing.inference_s > 0.0 && timing.images_per_s > 0.0);
        // Same as one forward over all three (batch composition does not matter here much).
        let (again, _) = Evaluator { batch: 3, ..ev }
            .predict(&frames)
            .expect("again");
        for (a, b) in poses.iter().zip(&again) {
            for (x, y) in a.iter().zip(b) {
                assert_abs_diff_eq!(x, y, epsilon = 1e-5);
            }
        }
    }
}
