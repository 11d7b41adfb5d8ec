//! The APR checkpoint schema, owned here: a pmrs checkpoint is one safetensors file (metadata
//! `pmrs_format = "pmrs-checkpoint-1"`, model tensors under `model/<name>`, the training state
//! as JSON in the metadata entry `state`; written by `python/pmrs/nerf/checkpoint.py`); an APR
//! run's state has `format = "pmrs-apr-1"` and the fields of [`AprState`].
//!
//! [`AprState::from_state`] is the one reader of that state: `pm-eval` calls it through
//! [`AprState::from_checkpoint`], the Python trainer checks every state it writes with it and
//! `pmrs.Localizer` reads through it (`pmrs._core.apr_checkpoint_state`). Fields the schema
//! does not name (the run's NeRF, the unlabelled split) pass through untouched.

use anyhow::{anyhow, bail, Context, Result};
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{Kind, Tensor};

use crate::apr::Backbone;
use crate::AprConfig;
use pm_data::world::WorldSetup;

/// Value of the `pmrs_format` metadata entry of every pmrs checkpoint.
pub const CHECKPOINT_FORMAT: &str = "pmrs-checkpoint-1";
/// Value of `state.format` in the checkpoints of APR runs.
pub const APR_FORMAT: &str = "pmrs-apr-1";
/// Prefix of the model tensors' keys in a checkpoint.
pub const MODEL_PREFIX: &str = "model/";
/// `adapt_hidden` of APR checkpoints whose state does not give it (the Python default).
pub const DEFAULT_ADAPT_HIDDEN: i64 = 64;

/// The model name of a checkpoint key (`model/<name>` -> `<name>`), `None` for other keys
/// (optimizer state, ...).
pub fn model_name(key: &str) -> Option<&str> {
    key.strip_prefix(MODEL_PREFIX).filter(|n| !n.is_empty())
}

/// The tch dtype of a safetensors dtype, where libtorch has one.
pub fn kind_of(dtype: Dtype) -> Option<Kind> {
    Some(match dtype {
        Dtype::F64 => Kind::Double,
        Dtype::F32 => Kind::Float,
        Dtype::F16 => Kind::Half,
        Dtype::BF16 => Kind::BFloat16,
        Dtype::I64 => Kind::Int64,
        Dtype::I32 => Kind::Int,
        Dtype::I16 => Kind::Int16,
        Dtype::I8 => Kind::Int8,
        Dtype::U8 => Kind::Uint8,
        Dtype::BOOL => Kind::Bool,
        _ => return None,
    })
}

/// A pmrs checkpoint read from disk: its metadata, state and model tensors (on the CPU).
#[derive(Debug)]
pub struct Checkpoint {
    /// The file.
    pub path: PathBuf,
    /// The safetensors header's metadata (`pmrs_format`, `state`, ...).
    pub metadata: HashMap<String, String>,
    /// The JSON of the metadata entry `state`.
    pub state: serde_json::Value,
    /// The model tensors by name (the `model/` prefix removed), sorted by name.
    pub tensors: Vec<(String, Tensor)>,
}

impl Checkpoint {
    /// Read and validate a checkpoint file. Errors name the path: missing file, not a regular
    /// file, not a safetensors file, not a pmrs checkpoint, no or invalid `state`, a tensor of
    /// a dtype libtorch cannot hold.
    pub fn read(path: &Path) -> Result<Self> {
        let meta = std::fs::metadata(path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                anyhow!("checkpoint not found: {}", path.display())
            } else {
                anyhow!("cannot read checkpoint {}: {e}", path.display())
            }
        })?;
        if !meta.is_file() {
            bail!("checkpoint {} is not a regular file", path.display());
        }
        let bytes = std::fs::read(path)
            .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
        Self::parse(path, &bytes)
    }

    /// [`Checkpoint::read`] of bytes already in memory (`path` names them in errors).
    pub fn parse(path: &Path, bytes: &[u8]) -> Result<Self> {
        let p = path.display();
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| anyhow!("checkpoint {p} is not a valid safetensors file: {e}"))?;
        let metadata: HashMap<String, String> = header.metadata().clone().unwrap_or_default();
        match metadata.get("pmrs_format").map(String::as_str) {
            None => bail!("checkpoint {p} is not a pmrs checkpoint: no 'pmrs_format' in its metadata"),
            Some(CHECKPOINT_FORMAT) => {}
            Some(other) => bail!(
                "checkpoint {p} has an unsupported format {other:?} (expected {CHECKPOINT_FORMAT:?})"
            ),
        }
        let text = metadata
            .get("state")
            .ok_or_else(|| anyhow!("checkpoint {p}: no 'state' in its metadata"))?;
        let state: serde_json::Value = serde_json::from_str(text).map_err(|e| {
            anyhow!("checkpoint {p}: metadata entry 'state' is not valid JSON: {e}")
        })?;
        if !state.is_object() {
            bail!("checkpoint {p}: metadata 'state' is not a JSON object");
        }
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| anyhow!("checkpoint {p} is not a valid safetensors file: {e}"))?;
        let mut tensors = Vec::new();
        for (key, view) in st.iter() {
            let Some(name) = model_name(key) else {
                continue;
            };
            let kind = kind_of(view.dtype()).ok_or_else(|| {
                anyhow!(
                    "checkpoint {p}: tensor {key:?} has dtype {:?}, which libtorch cannot hold",
                    view.dtype()
                )
            })?;
            let shape: Vec<i64> = view
                .shape()
                .iter()
                .map(|&d| i64::try_from(d))
                .collect::<Result<_, _>>()
                .map_err(|_| anyhow!("checkpoint {p}: tensor {key:?} has an absurd shape"))?;
            let numel: usize = view.shape().iter().product();
            if numel.checked_mul(kind.elt_size_in_bytes()) != Some(view.data().len()) {
                bail!(
                    "checkpoint {p}: tensor {key:?} holds {} bytes, not those of shape {shape:?}",
                    view.data().len()
                );
            }
            let t = Tensor::f_from_data_size(view.data(), &shape, kind)
                .map_err(|e| anyhow!("checkpoint {p}: cannot read tensor {key:?}: {e}"))?;
            tensors.push((name.to_owned(), t));
        }
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Self {
            path: path.to_path_buf(),
            metadata,
            state,
            tensors,
        })
    }

    /// The model tensor `name`, if present.
    pub fn tensor(&self, name: &str) -> Option<&Tensor> {
        self.tensors.iter().find(|(n, _)| n == name).map(|(_, t)| t)
    }
}

/// `state.apr` of an APR checkpoint.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct AprSection {
    /// Channels of each feature level.
    pub feature_dim: i64,
    /// Feature stride.
    pub feature_stride: i64,
    /// Hidden channels of the adaptation blocks (absent in checkpoints of pmrs' trainer: then
    /// read from the tensors, else [`DEFAULT_ADAPT_HIDDEN`]).
    #[serde(default)]
    pub adapt_hidden: Option<i64>,
    /// The backbone (`"vgg16"`, `"vgg16_bn"` or `"compact"`; absent or null in checkpoints
    /// written before backbones were selectable: [`Backbone::Vgg16`]). An unknown name fails
    /// to parse, naming `apr.backbone`.
    #[serde(
        default,
        deserialize_with = "backbone_from_name",
        serialize_with = "backbone_to_name"
    )]
    pub backbone: Backbone,
    /// The APR reads the dataset's images (`data.downsample`) downsampled by this further
    /// factor (`apr.downsample`; absent in checkpoints written before it existed: 1); the
    /// NeRF-P and test-time refinement keep the dataset's resolution.
    #[serde(default = "one")]
    pub downsample: usize,
}

fn backbone_from_name<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Backbone, D::Error> {
    match serde_json::Value::deserialize(d)? {
        serde_json::Value::Null => Ok(Backbone::default()),
        serde_json::Value::String(name) => name
            .parse()
            .map_err(|e| serde::de::Error::custom(format!("apr.{e}"))),
        other => Err(serde::de::Error::custom(format!(
            "apr.backbone: expected a string (one of {}), got {other}",
            Backbone::ALL
                .map(|b| format!("{:?}", b.as_str()))
                .join(", ")
        ))),
    }
}

fn backbone_to_name<S: serde::Serializer>(b: &Backbone, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(b.as_str())
}

/// `state.world`: the mapping of the NeRF world the APR predicts in to the dataset.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct WorldState {
    /// The average training pose (c2w, OpenGL axes, dataset units), row-major 4x4.
    pub average_c2w: Option<[[f64; 4]; 4]>,
    /// NeRF units per dataset unit.
    pub scale: f64,
}

/// `state.data`: the dataset the APR was trained on (`[data]` of the training configuration).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct DataState {
    /// Dataset kind, one of [`pm_data::KINDS`].
    pub kind: String,
    /// The scene folder (relative paths are relative to the current directory).
    pub root: String,
    /// Integer downsampling factor of the images.
    #[serde(default = "one")]
    pub downsample: usize,
    /// Composite RGBA images on white.
    #[serde(default = "yes")]
    pub white_background: bool,
    /// Held-out split of `transforms` datasets.
    #[serde(default = "test_or_val")]
    pub eval_split: String,
}

impl DataState {
    /// The dataset `kind` at `root` with the schema's defaults for every other field (those of
    /// a state that leaves them out).
    pub fn with_defaults(kind: String, root: String) -> Self {
        Self {
            kind,
            root,
            downsample: one(),
            white_background: yes(),
            eval_split: test_or_val(),
        }
    }
}

fn one() -> usize {
    1
}
fn yes() -> bool {
    true
}
fn test_or_val() -> String {
    "test_or_val".to_owned()
}

/// The state an APR run stores with its checkpoints (the fields `pm-eval` reads).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct AprState {
    /// [`APR_FORMAT`].
    pub format: String,
    /// `"pmnet"` or `"pmnet_ud"`.
    #[serde(default)]
    pub kind: Option<String>,
    /// The training step the checkpoint was written at.
    #[serde(default)]
    pub step: Option<u64>,
    /// Network configuration.
    pub apr: AprSection,
    /// World set-up.
    pub world: WorldState,
    /// `[width, height]` of the images the network was trained on.
    pub image_size: [i64; 2],
    /// `[fx, fy, cx, cy]` of those images.
    #[serde(default)]
    pub intrinsics: Option<[f64; 4]>,
    /// The dataset (always written by pmrs' trainer; absent in hand-made checkpoints, which
    /// `pm-eval` then needs `--data` and `--kind` for).
    #[serde(default)]
    pub data: Option<DataState>,
}

impl AprState {
    /// The APR state of a checkpoint. Errors: not an APR checkpoint (another `format`, e.g. a
    /// NeRF checkpoint), missing or invalid fields; all name the file.
    pub fn from_checkpoint(ck: &Checkpoint) -> Result<Self> {
        Self::from_state(&ck.state, &format!("checkpoint {}", ck.path.display()))
    }

    /// The APR state `state` (the JSON a run stores), validated; errors start with `source`
    /// (e.g. `checkpoint <path>`).
    pub fn from_state(state: &serde_json::Value, source: &str) -> Result<Self> {
        let p = source;
        match state.get("format") {
            Some(serde_json::Value::String(f)) if f == APR_FORMAT => {}
            Some(other) => bail!(
                "{p} is not an APR checkpoint: its state has format {other}, expected \
                 {APR_FORMAT:?}"
            ),
            None => {
                let hint = if state.get("stage").is_some() {
                    " (it looks like a NeRF checkpoint: evaluate the APR's best.safetensors)"
                } else {
                    ""
                };
                bail!(
                    "{p} is not an APR checkpoint: its state has no \"format\" \
                     {APR_FORMAT:?}{hint}"
                )
            }
        }
        let s: Self = serde_json::from_value(state.clone())
            .map_err(|e| anyhow!("{p}: invalid APR state: {e}"))?;
        let [w, h] = s.image_size;
        if w < 1 || h < 1 {
            bail!("{p}: invalid image_size [{w}, {h}]");
        }
        if !(s.world.scale.is_finite() && s.world.scale > 0.0) {
            bail!("{p}: invalid world scale {} (expected > 0)", s.world.scale);
        }
        match &s.world.average_c2w {
            None => bail!("{p}: its state has no world.average_c2w"),
            Some(a) if a.iter().flatten().any(|v| !v.is_finite()) => {
                bail!("{p}: world.average_c2w contains NaN or inf")
            }
            Some(_) => {}
        }
        if s.data.as_ref().is_some_and(|d| d.downsample == 0) {
            bail!("{p}: data.downsample is 0");
        }
        if s.apr.downsample == 0 {
            bail!("{p}: apr.downsample is 0");
        }
        if s.apr.feature_dim < 1 || s.apr.feature_stride < 1 {
            bail!(
                "{p}: invalid apr.feature_dim {} / apr.feature_stride {} (expected >= 1)",
                s.apr.feature_dim,
                s.apr.feature_stride
            );
        }
        if let Some(hidden) = s.apr.adapt_hidden {
            if hidden < 1 {
                bail!("{p}: invalid apr.adapt_hidden {hidden} (expected >= 1)");
            }
        }
        Ok(s)
    }

    /// The world set-up (mapping only: near/far are not used here).
    pub fn world_setup(&self) -> WorldSetup {
        WorldSetup {
            average_c2w: self.world.average_c2w.unwrap_or([
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ]),
            scale: self.world.scale,
            near: 0.0,
            far: 1.0,
            n_train: 0,
            key: None,
        }
    }

    /// The network configuration: `adapt_hidden` from the state, else from the first
    /// adaptation block's weight in `ck`, else [`DEFAULT_ADAPT_HIDDEN`].
    pub fn apr_config(&self, ck: &Checkpoint) -> AprConfig {
        self.network(
            ck.tensor("adapt1.conv1.weight")
                .and_then(|t| t.size().first().copied()),
        )
    }

    /// The network configuration, given the output channels of the checkpoint's
    /// `adapt1.conv1.weight` (where it has one): `adapt_hidden` from the state, else those
    /// channels, else [`DEFAULT_ADAPT_HIDDEN`].
    pub fn network(&self, adapt1_channels: Option<i64>) -> AprConfig {
        AprConfig {
            feature_dim: self.apr.feature_dim,
            adapt_hidden: self
                .apr
                .adapt_hidden
                .or(adapt1_channels)
                .unwrap_or(DEFAULT_ADAPT_HIDDEN),
            feature_stride: self.apr.feature_stride,
            backbone: self.apr.backbone,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn state() -> serde_json::Value {
        json!({
            "format": APR_FORMAT, "kind": "pmnet",
            "apr": {"feature_dim": 8, "feature_stride": 4, "backbone": "compact"},
            "world": {"average_c2w": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0],
                                      [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
                      "scale": 0.5},
            "image_size": [40, 30], "intrinsics": [30.0, 30.0, 20.0, 15.0],
            "data": {"kind": "synthetic", "root": "x"},
            // Fields the schema does not name pass (the trainer writes them).
            "unlabelled": {"fraction": 0.5, "seed": 0},
            "nerf": {"checkpoint": "../checkpoints/step-1.safetensors"}
        })
    }

    #[test]
    fn a_trainer_state_reads_and_the_network_config_resolves_adapt_hidden() {
        let s = AprState::from_state(&state(), "checkpoint a").expect("valid");
        assert_eq!(s.apr.backbone, Backbone::Compact);
        assert_eq!(s.data.as_ref().map(|d| d.downsample), Some(1));
        assert_eq!(s.apr.downsample, 1, "absent: the dataset's resolution");
        // A state's data section that gives only kind and root reads as `with_defaults`.
        assert_eq!(
            s.data,
            Some(DataState::with_defaults("synthetic".into(), "x".into()))
        );
        assert_eq!(s.network(None).adapt_hidden, DEFAULT_ADAPT_HIDDEN);
        assert_eq!(s.network(Some(4)).adapt_hidden, 4);
        let mut v = state();
        v["apr"]["adapt_hidden"] = json!(16);
        let s = AprState::from_state(&v, "checkpoint a").expect("valid");
        assert_eq!(s.network(Some(4)).adapt_hidden, 16); // the state wins
                                                         // Round trip through the normalised JSON.
        let back: serde_json::Value = serde_json::to_value(&s).expect("json");
        assert_eq!(AprState::from_state(&back, "again").expect("valid"), s);
    }

    #[test]
    fn bad_states_are_named_errors() {
        type Change = Box<dyn Fn(&mut serde_json::Value)>;
        let cases: Vec<(Change, &str)> = vec![
            (
                Box::new(|v| v["format"] = json!("pmrs-nerf-1")),
                "is not an APR checkpoint",
            ),
            (
                Box::new(|v| {
                    v.as_object_mut().expect("obj").remove("format");
                    v["stage"] = json!(2);
                }),
                "looks like a NeRF checkpoint",
            ),
            (
                Box::new(|v| {
                    v.as_object_mut().expect("obj").remove("apr");
                }),
                "missing field `apr`",
            ),
            (
                Box::new(|v| v["image_size"] = json!([0, 30])),
                "invalid image_size",
            ),
            (
                Box::new(|v| v["world"]["scale"] = json!(-1.0)),
                "invalid world scale",
            ),
            (
                Box::new(|v| v["apr"]["backbone"] = json!("resnet")),
                "apr.backbone",
            ),
            (
                Box::new(|v| v["apr"]["feature_dim"] = json!(0)),
                "apr.feature_dim 0",
            ),
            (
                Box::new(|v| v["apr"]["adapt_hidden"] = json!(0)),
                "apr.adapt_hidden 0",
            ),
            (
                Box::new(|v| v["data"]["downsample"] = json!(0)),
                "data.downsample is 0",
            ),
            (
                Box::new(|v| v["apr"]["downsample"] = json!(0)),
                "apr.downsample is 0",
            ),
        ];
        for (change, expected) in cases {
            let mut v = state();
            change(&mut v);
            let e = AprState::from_state(&v, "checkpoint a.safetensors")
                .expect_err(expected)
                .to_string();
            assert!(e.starts_with("checkpoint a.safetensors"), "{e}");
            assert!(e.contains(expected), "{expected:?} not in {e:?}");
        }
        // No data section: valid (hand-made checkpoints), pm-eval then asks for --data.
        let mut v = state();
        v.as_object_mut().expect("obj").remove("data");
        assert_eq!(AprState::from_state(&v, "a").expect("valid").data, None);
    }
}
