//! Test-time refinement in `pm-eval` (`--refine N`): the NeRF-P checkpoint beside an APR
//! checkpoint, its model and render settings, and the refinement of the predictions.

use super::*;

/// The NeRF-P checkpoint of the run an APR checkpoint belongs to: `explicit`, else the one its
/// state records (`nerf.checkpoint`, relative to its folder), else the newest
/// `step-*.safetensors` in `<folder>/../checkpoints`.
pub fn nerf_checkpoint_path(apr: &Checkpoint, explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    let folder = apr.path.parent().unwrap_or_else(|| Path::new("."));
    if let Some(rel) = apr
        .state
        .pointer("/nerf/checkpoint")
        .and_then(|v| v.as_str())
    {
        return Ok(folder.join(rel));
    }
    let dir = folder.join("..").join("checkpoints");
    let mut best: Option<(u64, PathBuf)> = None;
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            let step = name
                .strip_prefix("step-")
                .and_then(|s| s.strip_suffix(".safetensors"))
                .and_then(|s| s.parse::<u64>().ok());
            if let Some(step) = step {
                if best.as_ref().is_none_or(|(b, _)| step > *b) {
                    best = Some((step, e.path()));
                }
            }
        }
    }
    best.map(|(_, p)| p).ok_or_else(|| {
        anyhow!(
            "--refine: no NeRF-P checkpoint recorded in {} and none in {}; pass --nerf FILE",
            apr.path.display(),
            dir.display()
        )
    })
}

fn json_i64(v: &serde_json::Value, key: &str, p: &Path) -> Result<i64> {
    v.get(key)
        .and_then(serde_json::Value::as_i64)
        .ok_or_else(|| {
            anyhow!(
                "checkpoint {}: config.model.{key} is missing or not an integer",
                p.display()
            )
        })
}

/// The unlabelled part of the test split an APR run set aside (`state.unlabelled`: the
/// fraction and the seed of `pmrs.data.split_unlabelled`, else `apr.unlabelled_fraction` and
/// `seed` of the state's `config`); `None` when the checkpoint records neither (written
/// before pm-eval left those frames out).
pub fn unlabelled_split(ck: &Checkpoint) -> Option<(f64, u64)> {
    let get = |f: &str, s: &str| {
        let fraction = ck.state.pointer(f)?.as_f64()?;
        let seed = ck.state.pointer(s)?.as_u64()?;
        Some((fraction, seed))
    };
    get("/unlabelled/fraction", "/unlabelled/seed")
        .or_else(|| get("/config/apr/unlabelled_fraction", "/config/seed"))
}

/// Build the NeRF-P of a NeRF checkpoint (its `state.config.model`), variables loaded and
/// frozen, on `device`.
pub fn build_nerf(ck: &Checkpoint, device: Device) -> Result<crate::NerfModel> {
    use crate::{FieldConfig, HashConfig, NerfHConfig, NerfModel};
    let p = ck.path.as_path();
    let m = ck.state.pointer("/config/model").ok_or_else(|| {
        anyhow!(
            "checkpoint {}: not a NeRF-P checkpoint (no config.model in its state)",
            p.display()
        )
    })?;
    let config = NerfHConfig {
        width: json_i64(m, "width", p)?,
        depth: json_i64(m, "depth", p)?,
        skip: json_i64(m, "skip", p)?,
        pos_freqs: json_i64(m, "pos_freqs", p)?,
        dir_freqs: json_i64(m, "dir_freqs", p)?,
        appearance_dim: json_i64(m, "appearance_dim", p)?,
        histogram_bins: json_i64(m, "histogram_bins", p)?,
        transient: m
            .get("transient")
            .and_then(serde_json::Value::as_bool)
            .unwrap_or(false),
        transient_dim: json_i64(m, "transient_dim", p)?,
        pose_feature_dim: json_i64(m, "pose_feature_dim", p)?,
    };
    let field = match m.get("field").and_then(serde_json::Value::as_str) {
        Some("mlp") | None => FieldConfig::Mlp,
        Some("hash") => FieldConfig::Hash(HashConfig {
            levels: json_i64(m, "hash_levels", p)?,
            log2_table_size: json_i64(m, "hash_log2_table_size", p)?,
            features_per_level: json_i64(m, "hash_features_per_level", p)?,
            base_resolution: json_i64(m, "hash_base_resolution", p)?,
            max_resolution: json_i64(m, "hash_max_resolution", p)?,
            bound: m
                .get("hash_bound")
                .and_then(serde_json::Value::as_f64)
                .unwrap_or(1.0),
            occupancy_resolution: json_i64(m, "occupancy_resolution", p)?,
            pose_freqs: json_i64(m, "hash_pose_freqs", p)?,
        }),
        Some(other) => bail!("checkpoint {}: unknown field {other:?}", p.display()),
    };
    let kind = match ck.tensors.first().map(|(_, t)| t.kind()) {
        Some(Kind::Double) => Kind::Double,
        _ => Kind::Float,
    };
    let mut model = NerfModel::with_field(config, field, kind, device).map_err(|e| {
        anyhow!(
            "checkpoint {}: invalid NeRF-P configuration: {e}",
            p.display()
        )
    })?;
    model.load_variables(&ck.tensors).map_err(|e| {
        anyhow!(
            "checkpoint {}: its tensors do not fit the NeRF-P: {e}",
            p.display()
        )
    })?;
    model.set_trainable(crate::Group::Color, false);
    model.set_trainable(crate::Group::Pose, false);
    Ok(model)
}

/// The render settings of refinement: the APR state's `nerf.render` (written by APR runs since
/// refinement exists), else the NeRF's `config.render` with near / far from the world set-up
/// file (`data.world_dir` or the run folder, `pmrs_world.json`).
pub fn refine_settings(apr: &Checkpoint, nerf: &Checkpoint) -> Result<crate::RenderSettings> {
    let f = |v: Option<&serde_json::Value>| v.and_then(serde_json::Value::as_f64);
    let i = |v: Option<&serde_json::Value>| v.and_then(serde_json::Value::as_i64);
    let (r, from_apr) = match apr.state.pointer("/nerf/render") {
        Some(r) if r.is_object() => (r.clone(), true),
        _ => (
            nerf.state
                .pointer("/config/render")
                .cloned()
                .unwrap_or_default(),
            false,
        ),
    };
    let mut near = f(r.get("near"));
    let mut far = f(r.get("far"));
    if near.is_none() || far.is_none() {
        let run = nerf
            .path
            .parent()
            .and_then(Path::parent)
            .unwrap_or_else(|| Path::new("."));
        let dir = nerf
            .state
            .pointer("/config/data/world_dir")
            .and_then(|v| v.as_str())
            .filter(|s| !s.is_empty())
            .map(PathBuf::from)
            .unwrap_or_else(|| run.to_path_buf());
        let file = dir.join("pmrs_world.json");
        let text = std::fs::read_to_string(&file).with_context(|| {
            format!(
                "--refine: near / far not recorded in {} and no world set-up file {}",
                if from_apr {
                    apr.path.display()
                } else {
                    nerf.path.display()
                },
                file.display()
            )
        })?;
        let w: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{}: not valid JSON", file.display()))?;
        near = near.or(f(w.get("near")));
        far = far.or(f(w.get("far")));
    }
    let d = crate::RenderSettings::default();
    let s = crate::RenderSettings {
        near: near.ok_or_else(|| anyhow!("--refine: no near bound"))?,
        far: far.ok_or_else(|| anyhow!("--refine: no far bound"))?,
        n_coarse: i(r.get("n_coarse")).unwrap_or(d.n_coarse),
        n_fine: i(r.get("n_fine")).unwrap_or(d.n_fine),
        background: f(r.get("background")),
        march_steps: i(r.get("march_steps")).unwrap_or(0),
        min_transmittance: f(r.get("min_transmittance")).unwrap_or(d.min_transmittance),
        ..d
    };
    s.validate()
        .map_err(|e| anyhow!("--refine: render settings: {e}"))?;
    Ok(s)
}

/// What [`refine_predictions`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    /// The refined poses, 12 numbers each (row-major 3x4 `c2w`, NeRF world).
    pub poses: Vec<[f64; 12]>,
    /// Whether each met the stopping rule.
    pub converged: Vec<bool>,
    /// Iterations each ran.
    pub iterations: Vec<i64>,
    /// Seconds spent (decoding included).
    pub seconds: f64,
}

/// Refined predictions of `frames` (their images decoded again, quantised to 8 bits as for
/// the APR): the initial 12 numbers are made rigid (SVD) and refined with
/// [`crate::refine::refine`] in batches of `batch`.
pub fn refine_predictions(
    model: &crate::NerfModel,
    frames: &[Frame],
    pred: &[[f64; 12]],
    options: &ImageOptions,
    settings: &crate::RenderSettings,
    config: &crate::RefineConfig,
    batch: usize,
) -> Result<Refined> {
    let t0 = Instant::now();
    let mut out = Vec::with_capacity(frames.len());
    let (mut conv, mut iters) = (Vec::new(), Vec::new());
    for (part, p) in frames.chunks(batch.max(1)).zip(pred.chunks(batch.max(1))) {
        let paths: Vec<PathBuf> = part.iter().map(|f| f.image_path.clone()).collect();
        let intr: Vec<_> = part.iter().map(|f| Some(f.intrinsics)).collect();
        let dist: Vec<_> = part.iter().map(|f| f.distortion).collect();
        let mut images = img::load_many(&paths, options, &intr, &dist)?;
        let (w, h) = (images[0].width as i64, images[0].height as i64);
        let mut flat = Vec::with_capacity(images.len() * (w * h * 3) as usize);
        for im in images.iter_mut() {
            quantize_u8(&mut im.data);
            flat.extend_from_slice(&im.data);
        }
        let x = Tensor::f_from_slice(&flat)?.f_view([part.len() as i64, h, w, 3])?;
        let p12: Vec<f64> = p.iter().flat_map(|a| a.iter().copied()).collect();
        let m = Tensor::f_from_slice(&p12)?.f_view([-1, 3, 4])?;
        let rot = pm_render::se3::project_to_so3(&m.f_narrow(2, 0, 3)?)?;
        let c2w = Tensor::f_cat(&[rot, m.f_narrow(2, 3, 1)?], 2)?.f_to_kind(Kind::Float)?;
        // Frames carry the intrinsics of the full-size images; the decoded ones may be
        // downsampled.
        let k0 = part[0].intrinsics;
        let k = if k0.width == w && k0.height == h {
            k0
        } else {
            k0.scaled(k0.width as f64 / w as f64)?
        };
        let r = crate::refine::refine(model, &x, &k, &c2w, None, settings, config, None)
            .map_err(|e| anyhow!("--refine: {e}"))?;
        let v = Vec::<f64>::try_from(
            r.c2w
                .f_to_kind(Kind::Double)?
                .f_contiguous()?
                .f_view([-1])?,
        )?;
        for row in v.chunks_exact(12) {
            let mut a = [0.0; 12];
            a.copy_from_slice(row);
            out.push(a);
        }
        conv.extend(r.converged);
        iters.extend(r.iterations);
    }
    Ok(Refined {
        poses: out,
        converged: conv,
        iterations: iters,
        seconds: t0.elapsed().as_secs_f64(),
    })
}
