//! `pm-eval`: evaluate an APR checkpoint (PMNet / PMNet_ud, written by `pmrs apr train` or
//! `pmrs apr finetune` as `<run_dir>/<run_name>/best.safetensors`) on a dataset split, with
//! no Python at run time.
//!
//! ```text
//! pm-eval --checkpoint FILE [--data ROOT] [--kind KIND] [--split test|train]
//!         [--downsample N] [--device cpu|cuda|cuda:N] [--batch 16] [--json OUT.json]
//!         [--poses OUT.txt] [--thresholds T_M,R_DEG ...] [--retrieval] [--quiet]
//! ```
//!
//! What it does:
//!
//! 1. Reads the checkpoint (one safetensors file: model tensors `model/<name>`, metadata
//!    `pmrs_format = "pmrs-checkpoint-1"` and the JSON `state` with `format = "pmrs-apr-1"`,
//!    the network configuration, the world set-up, the image size and the training data).
//! 2. Loads the split of the dataset (root, kind and downsampling default to the checkpoint's
//!    training data) and the training split's poses, with the loaders of
//!    `pm_data` exactly as `pmrs.data.load_scene` does; checks that the images have
//!    the size the network was trained on.
//! 3. Decodes the images in parallel (quantised to 8 bits, as the trainer keeps them), runs the
//!    network in batches without gradients (batch norm in evaluation mode), projects each
//!    predicted rotation onto SO(3) (SVD) and maps the pose from the NeRF world to the
//!    dataset's frame and units with the checkpoint's world set-up
//!    (`WorldSetup::to_dataset`: `R = A_R R'`, `t = A_R t' / scale + A_t`).
//! 4. Reports per-frame translation errors (dataset units: metres for 7-Scenes and Cambridge)
//!    and rotation errors (degrees), their medians and means, recalls at the default
//!    thresholds of `pm_render::metrics` (5 cm / 5 deg, 2 cm / 2 deg, 10 cm / 5 deg) and at
//!    every `--thresholds`, the inference throughput (images per second and ms per image at
//!    the dataset's resolution, warm-up and decoding excluded; decoding is timed separately),
//!    and PoseMap's outlier analysis: the mean errors of the 30 frames farthest from 10 k-means
//!    clusters (seed 0) of the training positions.
//!
//! With `--retrieval`, the nearest-neighbour retrieval baseline (`pm_render::retrieval`: each
//! frame takes the pose of the training frame with the most similar 32x32 thumbnail) is scored
//! on the same frames, printed beside the APR and added to the JSON as `retrieval`.
//!
//! Outputs: a table on stdout (unless `--quiet`), `--json` one JSON object (`tool`, `version`,
//! `checkpoint`, `data`, `summary`, `outliers`, `timing`, `frames`; `retrieval` with
//! `--retrieval`), `--poses` a text file of
//! one line per frame `name qw qx qy qz tx ty tz t_err_m r_err_deg` after a `#` header (the
//! predicted camera-to-world pose, dataset frame and units, quaternion wxyz with `w >= 0`,
//! OpenGL camera axes: x right, y up, looking along -z).
//!
//! Exit status: 0 on success; 2 with `pm-eval: error: ...` on stderr for a missing or invalid
//! checkpoint, a checkpoint that is not an APR's, a missing or malformed dataset, an image
//! size mismatch, an unavailable device or an unwritable output; clap's own status (2) for
//! usage errors.
//!
//! The binary links libtorch_cuda when the libtorch it is built against has it (see
//! `crates/pm-apr/build.rs`), so `--device cuda` works with a CUDA build of torch.

use anyhow::{bail, Context, Result};
use clap::Parser;
use pm_apr::eval::{self, Checkpoint, DataSpec, Evaluator, Report};
use pm_render::metrics::{self, PoseErrors, Threshold};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

const LONG_ABOUT: &str = "\
Evaluate an APR checkpoint (PMNet / PMNet_ud: the best.safetensors that `pmrs apr train` or \
`pmrs apr finetune` writes) on a dataset split, without Python.

The dataset (root, kind, downsampling) defaults to the checkpoint's training data; the split is \
loaded with pmrs' own loaders (as pmrs.data.load_scene), together with the training split's \
poses for the outlier analysis. The images must have the size the network was trained on. \
They are decoded in parallel, quantised to 8 bits as the trainer keeps them, and run through \
the network in batches without gradients. Each predicted 3x4 pose (NeRF world) has its \
rotation projected onto SO(3) and is mapped back to the dataset's frame and units with the \
checkpoint's world set-up.

Reported: per-frame translation error t_err_m (dataset units: metres for 7-Scenes and \
Cambridge) and rotation error r_err_deg; their medians and means; recalls at 5cm/5deg, \
2cm/2deg, 10cm/5deg and at every --thresholds; inference throughput (images/s and ms/image at \
the dataset's resolution, warm-up and decoding excluded; decoding timed separately); the \
outlier analysis (mean errors of the 30 frames farthest from 10 k-means clusters of the \
training positions).

--json writes one object with the keys tool, version, checkpoint, data, summary (n, medians, \
means, recalls [{key, t_m, r_deg, count, fraction}]), outliers, timing and frames ([{name, \
t_err_m, r_err_deg, pred_c2w, pred_quat_wxyz, gt_c2w}]); with --retrieval also retrieval \
(method, size, n_database, total_s, summary, frames [{name, train_name, train_index, score, \
t_err_m, r_err_deg}]): the nearest-training-image baseline on the same frames. --poses writes one line per frame: \
`name qw qx qy qz tx ty tz t_err_m r_err_deg`, the predicted camera-to-world pose in the \
dataset's frame and units, quaternion wxyz (w >= 0), OpenGL camera axes (x right, y up, \
looking along -z), after a '#' header line.

Errors (missing or invalid checkpoint, not an APR checkpoint, missing dataset, image size \
mismatch, unavailable device) print `pm-eval: error: ...` and exit with status 2.";

/// Evaluate an APR checkpoint on a dataset split: pose errors, recalls, throughput, outliers.
#[derive(Debug, Parser)]
#[command(name = "pm-eval", version, long_about = LONG_ABOUT)]
struct Cli {
    /// The APR checkpoint (a pmrs safetensors checkpoint with state format "pmrs-apr-1").
    #[arg(long, value_name = "FILE")]
    checkpoint: PathBuf,
    /// Dataset root [default: the checkpoint's data.root].
    #[arg(long, value_name = "ROOT")]
    data: Option<PathBuf>,
    /// Dataset kind [default: the checkpoint's data.kind].
    #[arg(long, value_name = "KIND", value_parser = clap::builder::PossibleValuesParser::new(eval::KINDS))]
    kind: Option<String>,
    /// Which split to evaluate.
    #[arg(long, value_enum, default_value_t = Split::Test)]
    split: Split,
    /// Integer downsampling factor of the images the APR reads [default: the checkpoint's
    /// data.downsample times its apr.downsample]; --refine works at this divided by
    /// apr.downsample (the NeRF-P's resolution).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    downsample: Option<u32>,
    /// Device of the inference: cpu, cuda (= cuda:0) or cuda:N.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Images per forward pass.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..))]
    batch: u32,
    /// Write the whole report as one JSON object to this file.
    #[arg(long, value_name = "OUT.json")]
    json: Option<PathBuf>,
    /// Write the predicted poses (one line per frame) to this file.
    #[arg(long, value_name = "OUT.txt")]
    poses: Option<PathBuf>,
    /// An extra recall threshold METRES,DEGREES (e.g. 0.25,2); may be repeated.
    #[arg(long = "thresholds", value_name = "T_M,R_DEG", value_parser = eval::parse_threshold)]
    thresholds: Vec<Threshold>,
    /// Evaluate only the frames named in this file (one name per line as in the pose file,
    /// e.g. `seq-04/frame-000012`; blank lines and `#` comments ignored), in the split's order.
    /// A name not in the split is an error.
    #[arg(long, value_name = "FILE")]
    frames: Option<PathBuf>,
    /// Also score the test frames that PMNet_ud fine-tuned on without their poses (by default
    /// the unlabelled part, `apr.unlabelled_fraction` of the test split drawn with the run's
    /// seed as in training, is left out of the test split's scores).
    #[arg(long)]
    include_unlabelled: bool,
    /// Also score the retrieval baseline: each evaluated frame takes the pose of the training
    /// frame with the most similar 32x32 thumbnail (normalised cross-correlation); its
    /// medians and recalls are printed beside the APR's and written as "retrieval" in --json.
    #[arg(long)]
    retrieval: bool,
    /// Refine every prediction with N iterations of test-time refinement against the run's
    /// NeRF-P (pmrs.refine's defaults otherwise); the refined errors are printed beside the
    /// APR's, written as "refined" in --json, and --poses then holds the refined poses.
    #[arg(long, value_name = "N", default_value_t = 0)]
    refine: u32,
    /// Levenberg-Marquardt's Jacobian for --refine: "image" (each pixel's flow at the render's
    /// depth times the image gradient, one render per iteration) or "differences" (forward
    /// differences of renders, 8 per iteration).
    #[arg(long, value_name = "KIND", default_value = "image")]
    refine_jacobian: String,
    /// The NeRF-P checkpoint for --refine [default: the one the APR checkpoint records, else
    /// the newest in <checkpoint folder>/../checkpoints].
    #[arg(long, value_name = "FILE")]
    nerf: Option<PathBuf>,
    /// Print nothing on success (files are still written).
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Split {
    Test,
    Train,
}

impl Split {
    fn name(self) -> &'static str {
        match self {
            Split::Test => "test",
            Split::Train => "train",
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("pm-eval: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// Fail early when an output file's folder does not exist.
fn check_output(what: &str, path: &Path) -> Result<()> {
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !parent.is_dir() {
        bail!(
            "{what}: cannot write {}: folder {} does not exist",
            path.display(),
            parent.display()
        );
    }
    if path.is_dir() {
        bail!("{what}: cannot write {}: it is a folder", path.display());
    }
    Ok(())
}

fn write_file(what: &str, path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("{what}: cannot write {}", path.display()))
}

fn run(cli: &Cli) -> Result<()> {
    let t_start = Instant::now();
    if let Some(p) = &cli.json {
        check_output("--json", p)?;
    }
    if let Some(p) = &cli.poses {
        check_output("--poses", p)?;
    }
    let ck = Checkpoint::read(&cli.checkpoint)?;
    let state = eval::AprState::from_checkpoint(&ck)?;
    let device = eval::parse_device(&cli.device)?;
    let data = match (&state.data, &cli.data, &cli.kind) {
        (Some(d), _, _) => d.clone(),
        (None, Some(root), Some(kind)) => {
            eval::DataState::with_defaults(kind.clone(), root.display().to_string())
        }
        (None, _, _) => bail!(
            "checkpoint {}: its state has no data section (the dataset it was trained on); \
             pass --data ROOT and --kind KIND",
            cli.checkpoint.display()
        ),
    };
    let spec = DataSpec {
        kind: cli.kind.clone().unwrap_or_else(|| data.kind.clone()),
        root: cli
            .data
            .clone()
            .unwrap_or_else(|| PathBuf::from(&data.root)),
        downsample: cli
            .downsample
            .map(|d| d as usize)
            .unwrap_or(data.downsample * state.apr.downsample),
        white_background: data.white_background,
        eval_split: data.eval_split.clone(),
    };
    let scene = eval::load_frames(&spec).map_err(|e| {
        if cli.data.is_none() {
            e.context(format!(
                "loading the checkpoint's dataset (data.root {:?}, relative to the current \
                 folder; pass --data ROOT for another)",
                data.root
            ))
        } else {
            e
        }
    })?;
    let labelled;
    let all = match cli.split {
        Split::Test => match eval::unlabelled_split(&ck) {
            Some((fraction, seed)) if fraction > 0.0 && !cli.include_unlabelled => {
                let (unlabelled, rest) = pm_data::split_unlabelled(&scene.test, fraction, seed)
                    .context("splitting off the unlabelled test frames")?;
                println!(
                    "test split: {} labelled frames scored; {} unlabelled ones (apr.unlabelled_fraction \
                     {fraction}, seed {seed}) left out (--include-unlabelled scores them too)",
                    rest.len(),
                    unlabelled.len()
                );
                labelled = rest;
                &labelled
            }
            None => {
                println!(
                    "test split: the checkpoint does not record an unlabelled part; every test \
                     frame is scored"
                );
                &scene.test
            }
            _ => &scene.test,
        },
        Split::Train => &scene.train,
    };
    let selected;
    let frames = match &cli.frames {
        None => all,
        Some(path) => {
            selected = select_frames(all, path, cli.split.name())?;
            &selected
        }
    };
    if frames.is_empty() {
        bail!(
            "dataset {}: the {} split is empty",
            spec.root.display(),
            cli.split.name()
        );
    }
    if scene.train.is_empty() {
        bail!(
            "dataset {}: the training split is empty (the outlier analysis clusters it)",
            spec.root.display()
        );
    }
    eval::check_image_size(frames, &spec, state.image_size)?;
    let net = eval::build_network(&ck, &state, device)?;
    let parameters = net.parameter_count();
    let dtype = if net.kind() == tch::Kind::Double {
        "float64"
    } else {
        "float32"
    };
    let checkpoint = eval::CheckpointEntry {
        path: cli.checkpoint.display().to_string(),
        format: state.format.clone(),
        kind: state.kind.clone(),
        step: state.step,
        feature_dim: net.config().feature_dim,
        adapt_hidden: net.config().adapt_hidden,
        feature_stride: net.config().feature_stride,
        backbone: net.config().backbone.as_str().into(),
        dtype: dtype.into(),
        parameters,
        image_size: state.image_size,
        world: state.world.clone(),
    };
    let ck_keep = ck;
    let mut results_refined: Option<Vec<eval::FrameResult>> = None;
    let world = state.world_setup();
    let evaluator = Evaluator {
        net: &net,
        batch: cli.batch as usize,
        options: spec.image_options(),
    };
    let (pred, mut timing) = evaluator.predict(frames)?;
    let mut results = eval::frame_results(frames, &pred, &world)?;
    let mut refined = None;
    if cli.refine > 0 {
        // The NeRF-P's resolution: the APR's images are apr.downsample times smaller.
        let apr_ds = state.apr.downsample;
        if spec.downsample % apr_ds != 0 {
            bail!(
                "--refine: --downsample {} is not a multiple of the checkpoint's apr.downsample \
                 {apr_ds} (refinement works at --downsample / apr.downsample)",
                spec.downsample
            );
        }
        let refine_options = pm_data::image::ImageOptions {
            downsample: spec.downsample / apr_ds,
            ..spec.image_options()
        };
        let nerf_path = eval::nerf_checkpoint_path(&ck_keep, cli.nerf.as_deref())?;
        let nerf_ck = Checkpoint::read(&nerf_path).context("--refine: the NeRF-P checkpoint")?;
        let model = eval::build_nerf(&nerf_ck, device)?;
        let settings = eval::refine_settings(&ck_keep, &nerf_ck)?;
        let config = pm_apr::RefineConfig {
            iterations: i64::from(cli.refine),
            jacobian: pm_apr::Jacobian::from_name(&cli.refine_jacobian)
                .context("--refine-jacobian")?,
            ..Default::default()
        };
        let eval::Refined {
            poses,
            converged,
            iterations,
            seconds: secs,
        } = eval::refine_predictions(
            &model,
            frames,
            &pred,
            &refine_options,
            &settings,
            &config,
            8,
        )?;
        let r = eval::frame_results(frames, &poses, &world)?;
        let errors = PoseErrors::new(
            r.iter().map(|x| x.t_err_m).collect(),
            r.iter().map(|x| x.r_err_deg).collect(),
        )?;
        let s = metrics::summarize(&errors, &cli.thresholds)?;
        refined = Some(eval::RefinedEntry {
            nerf_checkpoint: nerf_path.display().to_string(),
            iterations: cli.refine,
            jacobian: config.jacobian.name().to_string(),
            summary: (&s).into(),
            converged_fraction: converged.iter().filter(|&&c| c).count() as f64
                / converged.len().max(1) as f64,
            mean_iterations: iterations.iter().sum::<i64>() as f64 / iterations.len().max(1) as f64,
            total_s: secs,
            ms_per_image: 1e3 * secs / frames.len().max(1) as f64,
            frames: r
                .iter()
                .zip(&converged)
                .map(|(x, &c)| eval::RefinedFrame {
                    name: x.name.clone(),
                    t_err_m: x.t_err_m,
                    r_err_deg: x.r_err_deg,
                    converged: c,
                })
                .collect(),
        });
        results_refined = Some(r);
    }
    let errors = PoseErrors::new(
        results.iter().map(|r| r.t_err_m).collect(),
        results.iter().map(|r| r.r_err_deg).collect(),
    )?;
    let summary = metrics::summarize(&errors, &cli.thresholds)?;
    let outliers = eval::outliers(&scene.train, &results)?;
    timing.total_s = t_start.elapsed().as_secs_f64();
    let retrieval = if cli.retrieval {
        eval::check_image_size(&scene.train, &spec, state.image_size)
            .context("--retrieval: the training split (the retrieval database)")?;
        let r = eval::retrieval(
            &scene.train,
            frames,
            &spec.image_options(),
            eval::RETRIEVAL_SIZE,
            &cli.thresholds,
        )?;
        Some(r)
    } else {
        None
    };
    let report = Report {
        tool: "pm-eval".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        checkpoint,
        data: eval::DataEntry {
            scene: spec.scene_name(),
            kind: spec.kind.clone(),
            root: spec.root.display().to_string(),
            split: cli.split.name().into(),
            downsample: spec.downsample,
            white_background: spec.white_background,
            eval_split: spec.eval_split.clone(),
            n_frames: frames.len(),
            n_train: scene.train.len(),
        },
        summary: (&summary).into(),
        outliers,
        retrieval,
        refined,
        timing,
        frames: results
            .iter()
            .map(eval::FrameEntry::new)
            .collect::<Result<_>>()?,
    };
    if let Some(p) = &cli.json {
        let text = serde_json::to_string_pretty(&report).context("--json: cannot serialise")?;
        write_file("--json", p, &(text + "\n"))?;
    }
    if let Some(r) = results_refined.take() {
        results = r;
    }
    if let Some(p) = &cli.poses {
        write_file("--poses", p, &eval::format_poses(&results)?)?;
    }
    if !cli.quiet {
        print!("{}", eval::format_tables(&report));
        for (what, p) in [("report", &cli.json), ("poses", &cli.poses)] {
            if let Some(p) = p {
                println!("{what} written to {}", p.display());
            }
        }
    }
    Ok(())
}

/// The frames of `all` named in the file `path` (see `--frames`), in `all`'s order.
fn select_frames(
    all: &[pm_data::Frame],
    path: &std::path::Path,
    split: &str,
) -> Result<Vec<pm_data::Frame>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("--frames {}: cannot read the file", path.display()))?;
    let wanted: std::collections::HashSet<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect();
    if let Some(missing) = wanted.iter().find(|n| !all.iter().any(|f| f.name == **n)) {
        bail!(
            "--frames {}: frame {missing:?} is not in the {split} split",
            path.display()
        );
    }
    if wanted.is_empty() {
        bail!("--frames {}: the file names no frame", path.display());
    }
    Ok(all
        .iter()
        .filter(|f| wanted.contains(f.name.as_str()))
        .cloned()
        .collect())
}
