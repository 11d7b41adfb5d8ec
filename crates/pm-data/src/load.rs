//! The one entry point to every dataset kind: [`load_scene`] (what `pmrs.data.load_scene`,
//! `pm-eval` and training call) and the kinds' rules, defined once.
//!
//! | kind | layout | split |
//! |---|---|---|
//! | `synthetic` | the built-in scene (7-Scenes layout) | every frame of the sequences |
//! | `7scenes` | 7-Scenes | the paper's subsampling of each sequence ([`SevenScenesOptions::paper`]) |
//! | `transforms` (`nerf`, `instant-ngp`) | `transforms_*.json` | `transforms_train.json` and the [`EvalSplit`] file |
//! | `cambridge` | Cambridge Landmarks | the dataset's train / test lists |
//! | `colmap` | a COLMAP sparse model | every 8th image held out |
//!
//! `train_every` / `test_every` override the subsampling of `synthetic`, `7scenes` and
//! `cambridge`; `images_dir` and `holdout_every` apply to `colmap`.

use crate::cambridge::{self, CambridgeOptions};
use crate::colmap;
use crate::seven_scenes::{self, SevenScenesOptions};
use crate::transforms::{self, EvalSplit};
use crate::SceneFrames;
use nalgebra::Vector3;
use pm_render::error::{RenderError, Result};
use std::path::{Path, PathBuf};

/// The dataset kinds [`load_scene`] understands (without aliases).
pub const KINDS: &[&str] = &["synthetic", "transforms", "7scenes", "cambridge", "colmap"];

/// Other names of kinds: `(alias, kind)`.
pub const KIND_ALIASES: &[(&str, &str)] = &[("nerf", "transforms"), ("instant-ngp", "transforms")];

/// Valid names of [`EvalSplit`]s, as [`parse_eval_split`] reads them.
pub const EVAL_SPLITS: &[&str] = &["test_or_val", "val", "test"];

/// The kind a name (a kind or an alias) stands for.
pub fn canonical_kind(name: &str) -> Result<&'static str> {
    if let Some(k) = KINDS.iter().find(|&&k| k == name) {
        return Ok(k);
    }
    if let Some((_, k)) = KIND_ALIASES.iter().find(|(a, _)| *a == name) {
        return Ok(k);
    }
    Err(RenderError::value(
        "kind",
        format!("unknown dataset kind {name:?}; expected one of {KINDS:?}"),
    ))
}

/// `"test_or_val"`, `"val"` or `"test"` as an [`EvalSplit`].
pub fn parse_eval_split(name: &str) -> Result<EvalSplit> {
    match name {
        "test_or_val" => Ok(EvalSplit::TestOrVal),
        "val" => Ok(EvalSplit::Val),
        "test" => Ok(EvalSplit::Test),
        other => Err(RenderError::value(
            "eval_split",
            format!("expected \"test_or_val\", \"val\" or \"test\", got {other:?}"),
        )),
    }
}

/// Options of [`load_scene`] that only some kinds use (see the module's table).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoadOptions {
    /// Held-out split of `transforms` datasets.
    pub eval_split: EvalSplit,
    /// Keep every k-th training frame (`synthetic`, `7scenes`, `cambridge`).
    pub train_every: Option<usize>,
    /// Keep every k-th test frame (`synthetic`, `7scenes`, `cambridge`).
    pub test_every: Option<usize>,
    /// The images of a `colmap` model (default `<root>/images`).
    pub images_dir: Option<PathBuf>,
    /// Hold out every k-th image of a `colmap` model (default 8).
    pub holdout_every: Option<usize>,
}

/// A loaded scene: its frames, and sparse points (dataset units) where the format has them.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadedScene {
    /// Training and test frames.
    pub frames: SceneFrames,
    /// Sparse scene points (`colmap`), for the world set-up.
    pub points: Option<Vec<Vector3<f64>>>,
}

/// Load the scene at `root` of dataset kind `kind` (a name of [`KINDS`] or [`KIND_ALIASES`]).
///
/// Errors: a missing file (or `root`) is [`RenderError::NotFound`] naming the first file the
/// kind needs; a file in place of `root` or a malformed dataset [`RenderError::Dataset`]; an
/// unknown kind [`RenderError::Value`]. The split's images must share one size
/// ([`SceneFrames::check_one_size`]).
pub fn load_scene(kind: &str, root: &Path, o: &LoadOptions) -> Result<LoadedScene> {
    let kind = canonical_kind(kind)?;
    // A missing root is reported by the loader, naming the first file it needs.
    if root.exists() && !root.is_dir() {
        return Err(RenderError::dataset(
            root,
            None,
            format!("the {kind} dataset must be a folder"),
        ));
    }
    // The kind's subsampling, overridden where the options give one.
    let every =
        |train: usize, test: usize| (o.train_every.unwrap_or(train), o.test_every.unwrap_or(test));
    let (frames, points) = match kind {
        "transforms" => (transforms::load(root, o.eval_split)?, None),
        "synthetic" | "7scenes" => {
            // The built-in scene uses every frame; real 7-Scenes sequences the paper's
            // subsampling.
            let base = if kind == "synthetic" {
                SevenScenesOptions {
                    train_every: 1,
                    test_every: 1,
                }
            } else {
                SevenScenesOptions::paper(root)?
            };
            let (train_every, test_every) = every(base.train_every, base.test_every);
            let opts = SevenScenesOptions {
                train_every,
                test_every,
            };
            (seven_scenes::load(root, &opts)?, None)
        }
        "cambridge" => {
            let base = CambridgeOptions::default();
            let (train_every, test_every) = every(base.train_every, base.test_every);
            let opts = CambridgeOptions {
                train_every,
                test_every,
            };
            (cambridge::load(root, &opts)?, None)
        }
        "colmap" => {
            let images = o.images_dir.clone().unwrap_or_else(|| root.join("images"));
            let sparse = if root.join("sparse").is_dir() {
                root.join("sparse")
            } else {
                root.to_path_buf()
            };
            let model = colmap::load(&sparse, &images)?;
            let points = model.points.clone();
            let frames = colmap::split_every(model.frames, o.holdout_every.unwrap_or(8))?;
            (frames, Some(points))
        }
        other => unreachable!("canonical_kind returned {other:?}"),
    };
    frames.check_one_size(root)?;
    Ok(LoadedScene { frames, points })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_and_aliases_resolve_and_unknown_ones_are_named() {
        for k in KINDS {
            assert_eq!(canonical_kind(k).expect("kind"), *k);
        }
        assert_eq!(canonical_kind("nerf").expect("alias"), "transforms");
        assert_eq!(canonical_kind("instant-ngp").expect("alias"), "transforms");
        let e = canonical_kind("Synthetic").expect_err("case").to_string();
        assert!(
            e.starts_with("kind: unknown dataset kind \"Synthetic\""),
            "{e}"
        );
        for s in EVAL_SPLITS {
            parse_eval_split(s).expect("split");
        }
        let e = parse_eval_split("train").expect_err("split").to_string();
        assert!(
            e.starts_with("eval_split:") && e.contains("\"train\""),
            "{e}"
        );
    }

    #[test]
    fn a_missing_root_is_not_found_and_a_file_is_a_dataset_error() {
        let e = load_scene(
            "7scenes",
            Path::new("/nonexistent/scene"),
            &LoadOptions::default(),
        )
        .expect_err("missing");
        assert!(matches!(e, RenderError::NotFound { .. }), "{e}");
        let dir = tempfile::tempdir().expect("tmp");
        let f = dir.path().join("file");
        std::fs::write(&f, "x").expect("write");
        let e = load_scene("colmap", &f, &LoadOptions::default()).expect_err("file");
        assert!(matches!(e, RenderError::Dataset { .. }), "{e}");
        assert!(e.to_string().contains("must be a folder"), "{e}");
        let e = load_scene("nope", dir.path(), &LoadOptions::default()).expect_err("kind");
        assert!(e.to_string().contains("unknown dataset kind"), "{e}");
    }

    #[test]
    fn the_synthetic_kind_keeps_every_frame_and_7scenes_subsamples() {
        let dir = tempfile::tempdir().expect("tmp");
        let root = dir.path().join("scene");
        let opts = crate::synthetic::TrajectoryOptions {
            intrinsics: pm_render::camera::Intrinsics::new(20.0, 20.0, 16.0, 12.0, 32, 24)
                .expect("intrinsics"),
            train_sequences: 1,
            test_sequences: 1,
            frames_per_sequence: 5,
            ..crate::synthetic::TrajectoryOptions::default()
        };
        crate::synthetic::SyntheticScene::default_room()
            .write_dataset(&root, &opts)
            .expect("scene");
        let all = load_scene("synthetic", &root, &LoadOptions::default()).expect("synthetic");
        let direct = seven_scenes::load(
            &root,
            &SevenScenesOptions {
                train_every: 1,
                test_every: 1,
            },
        )
        .expect("direct");
        assert_eq!(all.frames, direct);
        let half = load_scene(
            "synthetic",
            &root,
            &LoadOptions {
                train_every: Some(2),
                ..LoadOptions::default()
            },
        )
        .expect("every 2nd");
        assert_eq!(half.frames.train.len(), all.frames.train.len().div_ceil(2));
        assert_eq!(half.frames.test.len(), all.frames.test.len());
    }
}
