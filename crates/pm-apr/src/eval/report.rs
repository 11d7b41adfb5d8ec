//! The outputs of `pm-eval`: the JSON report's entries and the plain-text tables.

use super::*;

/// One recall of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecallEntry {
    /// Name, e.g. `5cm_5deg`.
    pub key: String,
    /// Translation threshold, metres.
    pub t_m: f64,
    /// Rotation threshold, degrees.
    pub r_deg: f64,
    /// Frames within both.
    pub count: usize,
    /// `count / n`.
    pub fraction: f64,
}

/// The summary of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SummaryEntry {
    /// Frames.
    pub n: usize,
    /// Median translation error (dataset units, metres for 7-Scenes / Cambridge).
    pub median_t_err_m: f64,
    /// Median rotation error, degrees.
    pub median_r_err_deg: f64,
    /// Mean translation error.
    pub mean_t_err_m: f64,
    /// Mean rotation error.
    pub mean_r_err_deg: f64,
    /// Recalls at the default thresholds, then the extra ones.
    pub recalls: Vec<RecallEntry>,
}

impl From<&PoseSummary> for SummaryEntry {
    fn from(s: &PoseSummary) -> Self {
        Self {
            n: s.n,
            median_t_err_m: s.median_t_err_m,
            median_r_err_deg: s.median_r_err_deg,
            mean_t_err_m: s.mean_t_err_m,
            mean_r_err_deg: s.mean_r_err_deg,
            recalls: s
                .recalls
                .iter()
                .map(|r| RecallEntry {
                    key: r.key(),
                    t_m: r.threshold.t_m,
                    r_deg: r.threshold.r_deg,
                    count: r.count,
                    fraction: r.fraction,
                })
                .collect(),
        }
    }
}

/// The outlier analysis of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OutlierEntry {
    /// k-means clusters of the training positions.
    pub k: usize,
    /// Test poses averaged (at most 30).
    pub top_k: usize,
    /// Seed of k-means++.
    pub seed: u64,
    /// Training positions clustered.
    pub n_train: usize,
    /// Mean translation error over the selected frames.
    pub mean_t_err_m: f64,
    /// Mean rotation error over them.
    pub mean_r_err_deg: f64,
    /// Indices of the selected frames (farthest first) into `frames`.
    pub indices: Vec<usize>,
    /// Their names.
    pub names: Vec<String>,
    /// Their distances to the nearest cluster centre (dataset units).
    pub distance_m: Vec<f64>,
    /// Cluster centres (dataset units).
    pub centres: Vec<[f64; 3]>,
}

/// One frame of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameEntry {
    /// Frame name.
    pub name: String,
    /// Translation error.
    pub t_err_m: f64,
    /// Rotation error.
    pub r_err_deg: f64,
    /// Predicted c2w (dataset frame and units, OpenGL axes), rows of the 3x4 `[R | t]`.
    pub pred_c2w: [[f64; 4]; 3],
    /// Predicted rotation as a wxyz quaternion (`w >= 0`).
    pub pred_quat_wxyz: [f64; 4],
    /// Ground-truth c2w, same convention.
    pub gt_c2w: [[f64; 4]; 3],
}

fn rows34(m: &Matrix4<f64>) -> [[f64; 4]; 3] {
    let mut r = [[0.0; 4]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    r
}

impl FrameEntry {
    /// The report entry of a result.
    pub fn new(r: &FrameResult) -> Result<Self> {
        Ok(Self {
            name: r.name.clone(),
            t_err_m: r.t_err_m,
            r_err_deg: r.r_err_deg,
            pred_c2w: rows34(&r.pred_c2w),
            pred_quat_wxyz: quat_translation(&r.pred_c2w)?.0,
            gt_c2w: rows34(&r.gt_c2w),
        })
    }
}

/// The checkpoint part of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CheckpointEntry {
    /// The file.
    pub path: String,
    /// [`APR_FORMAT`].
    pub format: String,
    /// `pmnet` / `pmnet_ud`.
    pub kind: Option<String>,
    /// Training step.
    pub step: Option<u64>,
    /// `feature_dim`, `adapt_hidden`, `feature_stride`.
    pub feature_dim: i64,
    /// Hidden channels of the adaptation blocks.
    pub adapt_hidden: i64,
    /// Feature stride.
    pub feature_stride: i64,
    /// The backbone (`vgg16`, `vgg16_bn` or `compact`).
    pub backbone: String,
    /// `float32` / `float64`.
    pub dtype: String,
    /// Trainable parameters.
    pub parameters: i64,
    /// `[width, height]` it was trained on.
    pub image_size: [i64; 2],
    /// The world set-up used to map predictions to the dataset.
    pub world: WorldState,
}

/// The data part of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DataEntry {
    /// Scene name (the root's folder name).
    pub scene: String,
    /// Dataset kind.
    pub kind: String,
    /// Scene folder.
    pub root: String,
    /// `test` or `train`.
    pub split: String,
    /// Downsampling factor.
    pub downsample: usize,
    /// Composite on white.
    pub white_background: bool,
    /// Held-out split of `transforms` datasets.
    pub eval_split: String,
    /// Frames evaluated.
    pub n_frames: usize,
    /// Training frames (clustered by the outlier analysis).
    pub n_train: usize,
}

/// Everything `pm-eval --json` writes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// `"pm-eval"`.
    pub tool: String,
    /// Crate version.
    pub version: String,
    /// The checkpoint.
    pub checkpoint: CheckpointEntry,
    /// The data.
    pub data: DataEntry,
    /// Errors summary.
    pub summary: SummaryEntry,
    /// Outlier analysis.
    pub outliers: OutlierEntry,
    /// The retrieval baseline (`--retrieval`; absent from the JSON otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub retrieval: Option<RetrievalEntry>,
    /// Test-time refinement of the predictions (`--refine N`; absent otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refined: Option<RefinedEntry>,
    /// Wall times.
    pub timing: Timing,
    /// Per-frame results, in dataset order.
    pub frames: Vec<FrameEntry>,
}

fn pct(f: f64) -> String {
    format!("{:.1}%", 100.0 * f)
}

/// The refined predictions of `--refine N` in the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefinedEntry {
    /// The NeRF-P checkpoint refined against.
    pub nerf_checkpoint: String,
    /// The iteration budget.
    pub iterations: u32,
    /// Levenberg-Marquardt's Jacobian (`"image"` or `"differences"`).
    pub jacobian: String,
    /// Errors of the refined poses.
    pub summary: SummaryEntry,
    /// Share of frames that met the stopping rule.
    pub converged_fraction: f64,
    /// Mean iterations run.
    pub mean_iterations: f64,
    /// Seconds of refinement in all (decoding included).
    pub total_s: f64,
    /// Milliseconds per image.
    pub ms_per_image: f64,
    /// Per-frame refined errors.
    pub frames: Vec<RefinedFrame>,
}

/// One refined frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefinedFrame {
    /// Frame name.
    pub name: String,
    /// Translation error after refinement (dataset units).
    pub t_err_m: f64,
    /// Rotation error after refinement (degrees).
    pub r_err_deg: f64,
    /// Whether the stopping rule was met.
    pub converged: bool,
}

/// The human-readable tables of a report: one per scene, then the outlier table.
pub fn format_tables(r: &Report) -> String {
    let mut o = String::new();
    let s = &r.summary;
    let d = &r.data;
    let t = &r.timing;
    let ck = &r.checkpoint;
    let _ = writeln!(
        o,
        "pm-eval: {} ({}{}), {} split of {} [{}], {}x{}, device {}",
        ck.path,
        ck.kind.as_deref().unwrap_or("apr"),
        ck.step.map(|s| format!(", step {s}")).unwrap_or_default(),
        d.split,
        d.root,
        d.kind,
        t.width,
        t.height,
        t.device
    );
    let _ = writeln!(o);
    let _ = writeln!(o, "scene {}", d.scene);
    let row = |o: &mut String, k: &str, v: String| {
        let _ = writeln!(o, "  {k:<22} {v}");
    };
    row(&mut o, "frames", format!("{} (train {})", s.n, d.n_train));
    // With --retrieval, the baseline's numbers in a second column.
    let nn = r.retrieval.as_ref().map(|x| &x.summary);
    let beside = |apr: String, f: &dyn Fn(&SummaryEntry) -> Option<String>| match nn.and_then(f) {
        Some(v) => format!("{apr:<24} | {v}"),
        None => apr,
    };
    if let Some(x) = &r.retrieval {
        row(
            &mut o,
            "",
            beside("APR".into(), &|_| {
                Some(format!(
                    "retrieval (NN of {}, {}x{})",
                    x.n_database, x.size, x.size
                ))
            }),
        );
    }
    let median =
        |s: &SummaryEntry| format!("{:.4} m  {:.3} deg", s.median_t_err_m, s.median_r_err_deg);
    let mean = |s: &SummaryEntry| format!("{:.4} m  {:.3} deg", s.mean_t_err_m, s.mean_r_err_deg);
    let recall = |s: &SummaryEntry, i: usize| {
        s.recalls
            .get(i)
            .map(|rc| format!("{:>6}  ({}/{})", pct(rc.fraction), rc.count, s.n))
    };
    row(
        &mut o,
        "median t / r",
        beside(median(s), &|x| Some(median(x))),
    );
    row(&mut o, "mean t / r", beside(mean(s), &|x| Some(mean(x))));
    for (i, rc) in s.recalls.iter().enumerate() {
        let apr = recall(s, i).unwrap_or_default();
        row(
            &mut o,
            &format!("recall {}", rc.key),
            beside(apr, &|x| recall(x, i)),
        );
    }
    row(
        &mut o,
        "inference",
        format!(
            "{:.2} ms/image, {:.1} images/s (batch {}, {}, {} threads)",
            t.ms_per_image, t.images_per_s, t.batch, t.device, t.torch_threads
        ),
    );
    row(
        &mut o,
        "decode",
        format!(
            "{:.2} ms/image ({:.3} s in all)",
            t.decode_ms_per_image, t.decode_s
        ),
    );
    row(&mut o, "warm-up", format!("{:.3} s", t.warmup_s));
    if let Some(x) = &r.refined {
        row(
            &mut o,
            "refined median t / r",
            format!(
                "{} ({} iterations, {:.0} ms/image, {} converged)",
                median(&x.summary),
                x.iterations,
                x.ms_per_image,
                pct(x.converged_fraction)
            ),
        );
        row(&mut o, "refined mean t / r", mean(&x.summary));
    }
    let u = &r.outliers;
    let _ = writeln!(o);
    let _ = writeln!(
        o,
        "outliers: the {} frames farthest from {} k-means clusters of the {} training positions",
        u.indices.len(),
        u.k,
        u.n_train
    );
    let (lo, hi) = u
        .distance_m
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(a, b), &x| (a.min(x), b.max(x)));
    row(
        &mut o,
        "distance to clusters",
        format!("{lo:.3} .. {hi:.3} m"),
    );
    row(
        &mut o,
        "mean t / r",
        format!("{:.4} m  {:.3} deg", u.mean_t_err_m, u.mean_r_err_deg),
    );
    o
}
