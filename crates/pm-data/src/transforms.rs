//! NeRF-synthetic and instant-ngp `transforms*.json`.
//!
//! Intrinsics come from `camera_angle_x` (square pixels, centred principal point; the image
//! size is read from the image header) or from `fl_x`, `fl_y`, `cx`, `cy`, `w`, `h`; either at
//! the top level or per frame (per-frame values win). OpenCV distortion `k1, k2, p1, p2` is
//! kept on the frame and undone when the image is decoded ([`crate::image`]).
//! `frames[i].transform_matrix` is a 4x4 camera-to-world with OpenGL axes, already the
//! internal convention. `file_path` is relative to the JSON file; a path without extension
//! gets `.png` (nerf_synthetic), then `.jpg`, `.jpeg`.

use crate::{check_camera, check_pose, non_empty_split, Distortion, Frame, SceneFrames};
use nalgebra::Matrix4;
use pm_render::camera::Intrinsics;
use pm_render::error::{RenderError, Result};
use serde_json::Value;
use std::path::{Path, PathBuf};

fn number(obj: &Value, key: &str) -> Option<f64> {
    obj.get(key).and_then(Value::as_f64)
}

/// The first of `frame[key]`, `top[key]`.
fn lookup(frame: &Value, top: &Value, key: &str) -> Option<f64> {
    number(frame, key).or_else(|| number(top, key))
}

fn resolve_image(dir: &Path, file: &str) -> Result<PathBuf> {
    let rel = file.strip_prefix("./").unwrap_or(file);
    let base = dir.join(rel);
    if base.extension().is_some() && base.is_file() {
        return Ok(base);
    }
    for ext in ["png", "jpg", "jpeg", "PNG", "JPG"] {
        let mut p = base.clone().into_os_string();
        p.push(format!(".{ext}"));
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
    }
    if base.is_file() {
        return Ok(base);
    }
    // A missing image is a missing file, as in the other loaders (the path names it; the
    // extensions tried are png, jpg, jpeg).
    Err(RenderError::NotFound { path: base })
}

/// Load the frames of one `transforms*.json` file.
pub fn load_file(path: &Path) -> Result<Vec<Frame>> {
    let text = crate::text::read(path)?;
    let top: Value = serde_json::from_str(&text)
        .map_err(|e| RenderError::dataset(path, Some(e.line()), format!("invalid JSON: {e}")))?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let frames = top
        .get("frames")
        .and_then(Value::as_array)
        .ok_or_else(|| RenderError::dataset(path, None, "no \"frames\" array"))?;
    let mut out = Vec::with_capacity(frames.len());
    for (i, fr) in frames.iter().enumerate() {
        let file = fr.get("file_path").and_then(Value::as_str).ok_or_else(|| {
            RenderError::dataset(path, None, format!("frames[{i}]: no file_path"))
        })?;
        let image_path = resolve_image(dir, file)?;
        let c2w = parse_matrix(fr.get("transform_matrix")).ok_or_else(|| {
            RenderError::dataset(
                path,
                None,
                format!("frames[{i}]: transform_matrix is not a 4x4 array of numbers"),
            )
        })?;
        check_pose(path, None, &c2w)
            .map_err(|e| RenderError::dataset(path, None, format!("frames[{i}]: {e}")))?;
        let intrinsics = intrinsics_of(fr, &top, &image_path, path, i)?;
        let distortion = Distortion {
            k1: lookup(fr, &top, "k1").unwrap_or(0.0),
            k2: lookup(fr, &top, "k2").unwrap_or(0.0),
            p1: lookup(fr, &top, "p1").unwrap_or(0.0),
            p2: lookup(fr, &top, "p2").unwrap_or(0.0),
        };
        let distortion = (!distortion.is_zero()).then_some(distortion);
        check_camera(&intrinsics, distortion.as_ref())
            .map_err(|e| RenderError::dataset(path, None, format!("frames[{i}] ({file}): {e}")))?;
        for key in ["k3", "k4"] {
            if lookup(fr, &top, key).is_some_and(|v| v != 0.0) {
                return Err(RenderError::dataset(
                    path,
                    None,
                    format!("frames[{i}]: distortion coefficient {key} is not supported (only k1, k2, p1, p2)"),
                ));
            }
        }
        let name = file.strip_prefix("./").unwrap_or(file).to_owned();
        out.push(Frame {
            name,
            image_path,
            c2w,
            intrinsics,
            distortion,
            sequence: None,
        });
    }
    Ok(out)
}

fn parse_matrix(v: Option<&Value>) -> Option<Matrix4<f64>> {
    let rows = v?.as_array()?;
    if rows.len() != 4 {
        return None;
    }
    let mut m = Matrix4::zeros();
    for (i, row) in rows.iter().enumerate() {
        let row = row.as_array()?;
        if row.len() != 4 {
            return None;
        }
        for (j, x) in row.iter().enumerate() {
            m[(i, j)] = x.as_f64()?;
        }
    }
    Some(m)
}

fn intrinsics_of(
    fr: &Value,
    top: &Value,
    image: &Path,
    json: &Path,
    i: usize,
) -> Result<Intrinsics> {
    let size = || -> Result<(i64, i64)> {
        let (w, h) = match (lookup(fr, top, "w"), lookup(fr, top, "h")) {
            (Some(w), Some(h)) => (w as i64, h as i64),
            _ => {
                let (w, h) = image::image_dimensions(image).map_err(|e| {
                    RenderError::dataset(image, None, format!("cannot read the image size: {e}"))
                })?;
                (i64::from(w), i64::from(h))
            }
        };
        Ok((w, h))
    };
    let bad = |e: RenderError| RenderError::dataset(json, None, format!("frames[{i}]: {e}"));
    if let Some(fx) = lookup(fr, top, "fl_x") {
        let (w, h) = size()?;
        let fy = lookup(fr, top, "fl_y").unwrap_or(fx);
        let cx = lookup(fr, top, "cx").unwrap_or(w as f64 / 2.0);
        let cy = lookup(fr, top, "cy").unwrap_or(h as f64 / 2.0);
        return Intrinsics::new(fx, fy, cx, cy, w, h).map_err(bad);
    }
    if let Some(ax) = lookup(fr, top, "camera_angle_x") {
        let (w, h) = size()?;
        let mut k = Intrinsics::from_fov_x(w, h, ax).map_err(bad)?;
        if let Some(ay) = lookup(fr, top, "camera_angle_y") {
            if !(ay.is_finite() && ay > 0.0 && ay < std::f64::consts::PI) {
                return Err(RenderError::dataset(
                    json,
                    None,
                    format!(
                        "frames[{i}]: camera_angle_y = {ay}, expected an angle in (0, pi) radians"
                    ),
                ));
            }
            k.fy = 0.5 * h as f64 / (0.5 * ay).tan();
        }
        return Ok(k);
    }
    Err(RenderError::dataset(
        json,
        None,
        format!("frames[{i}]: no intrinsics (need camera_angle_x, or fl_x/fl_y/cx/cy/w/h)"),
    ))
}

/// Which file holds the evaluation split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EvalSplit {
    /// `transforms_test.json`, else `transforms_val.json`.
    #[default]
    TestOrVal,
    /// `transforms_val.json`.
    Val,
    /// `transforms_test.json`.
    Test,
}

/// Load a scene folder: `transforms_train.json` and the evaluation split's file.
pub fn load(root: &Path, eval: EvalSplit) -> Result<SceneFrames> {
    let train_path = root.join("transforms_train.json");
    let train = load_file(&train_path)?;
    non_empty_split(&train_path, "train", &train)?;
    let test_path = match eval {
        EvalSplit::Val => root.join("transforms_val.json"),
        EvalSplit::Test => root.join("transforms_test.json"),
        EvalSplit::TestOrVal => {
            let t = root.join("transforms_test.json");
            if t.is_file() {
                t
            } else {
                root.join("transforms_val.json")
            }
        }
    };
    let test = load_file(&test_path)?;
    non_empty_split(&test_path, "test", &test)?;
    Ok(SceneFrames { train, test })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_scene(dir: &Path, json: &str, names: &[&str]) {
        for n in names {
            image::RgbaImage::from_pixel(8, 6, image::Rgba([10, 20, 30, 255]))
                .save(dir.join(format!("{n}.png")))
                .expect("png");
        }
        std::fs::write(dir.join("transforms_train.json"), json).expect("json");
        std::fs::write(dir.join("transforms_val.json"), json).expect("json");
    }

    const POSE: &str = "[[1,0,0,0.5],[0,1,0,0],[0,0,1,4],[0,0,0,1]]";

    #[test]
    fn nerf_synthetic_layout() {
        let dir = tempfile::tempdir().expect("tmp");
        let json = format!(
            r#"{{"camera_angle_x": 0.69, "frames": [{{"file_path": "./a", "transform_matrix": {POSE}}},
               {{"file_path": "./b", "transform_matrix": {POSE}}}]}}"#
        );
        write_scene(dir.path(), &json, &["a", "b"]);
        let scene = load(dir.path(), EvalSplit::TestOrVal).expect("scene");
        assert_eq!(scene.train.len(), 2);
        let f = &scene.train[0];
        assert_eq!(f.image_path, dir.path().join("a.png"));
        assert_eq!((f.intrinsics.width, f.intrinsics.height), (8, 6));
        approx::assert_relative_eq!(
            f.intrinsics.fx,
            4.0 / (0.345f64).tan(),
            max_relative = 1e-12
        );
        assert_eq!(f.c2w[(2, 3)], 4.0);
        assert!(f.distortion.is_none());
    }

    #[test]
    fn instant_ngp_with_distortion() {
        let dir = tempfile::tempdir().expect("tmp");
        let json = format!(
            r#"{{"fl_x": 7.0, "fl_y": 7.5, "cx": 4.1, "cy": 2.9, "w": 8, "h": 6, "k1": -0.1, "k2": 0.01,
               "p1": 0.001, "p2": 0.0, "frames": [{{"file_path": "a.png", "transform_matrix": {POSE}}}]}}"#
        );
        write_scene(dir.path(), &json, &["a"]);
        let frames = load_file(&dir.path().join("transforms_train.json")).expect("frames");
        let k = frames[0].intrinsics;
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (7.0, 7.5, 4.1, 2.9, 8, 6)
        );
        let d = frames[0].distortion.expect("distortion");
        assert_eq!((d.k1, d.k2, d.p1, d.p2), (-0.1, 0.01, 0.001, 0.0));
    }

    #[test]
    fn bad_files() {
        let dir = tempfile::tempdir().expect("tmp");
        let err = load(dir.path(), EvalSplit::Val).expect_err("missing");
        assert!(matches!(err, RenderError::NotFound { .. }), "{err}");
        let json_path = dir.path().join("transforms_train.json");
        std::fs::write(&json_path, "{\"frames\": [\n{\"file_path\": 3}").expect("w");
        let err = load_file(&json_path).expect_err("bad json");
        assert!(err.to_string().contains("transforms_train.json:"), "{err}");
        let rot = "[[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";
        let json = format!(
            r#"{{"camera_angle_x": 0.7, "frames": [{{"file_path": "a", "transform_matrix": {rot}}}]}}"#
        );
        write_scene(dir.path(), &json, &["a"]);
        let err = load_file(&json_path).expect_err("not a rotation");
        assert!(err.to_string().contains("not a rotation"), "{err}");
        let json = format!(
            r#"{{"camera_angle_x": 0.7, "frames": [{{"file_path": "zz", "transform_matrix": {POSE}}}]}}"#
        );
        std::fs::write(&json_path, json).expect("w");
        let err = load_file(&json_path).expect_err("no image");
        assert!(err.to_string().contains("zz"), "{err}");
        std::fs::write(&json_path, r#"{"camera_angle_x": 0.7, "frames": []}"#).expect("w");
        std::fs::write(
            dir.path().join("transforms_val.json"),
            r#"{"camera_angle_x": 0.7, "frames": []}"#,
        )
        .expect("w");
        let err = load(dir.path(), EvalSplit::Val).expect_err("empty");
        assert!(err.to_string().contains("empty"), "{err}");
    }

    #[test]
    fn implausible_cameras_name_the_frame_and_the_value() {
        let dir = tempfile::tempdir().expect("tmp");
        let json_path = dir.path().join("transforms_train.json");
        let cases = [
            (
                r#""camera_angle_x": 0.7, "camera_angle_y": 3.1415"#,
                "field of view in y",
            ),
            (
                r#""camera_angle_x": 0.7, "camera_angle_y": -0.5"#,
                "camera_angle_y = -0.5",
            ),
            (r#""fl_x": 1e-300, "w": 8, "h": 6"#, "field of view in x"),
            (r#""fl_x": 1e300, "w": 8, "h": 6"#, "field of view in x"),
            (
                r#""fl_x": 7.0, "cx": 40.0, "w": 8, "h": 6"#,
                "principal point cx",
            ),
            (
                r#""fl_x": 7.0, "w": 8, "h": 6, "k1": 1e10"#,
                "scales the radius",
            ),
            (
                r#""fl_x": 7.0, "w": 8, "h": 6, "k1": -2.0"#,
                "folds the image over",
            ),
            (
                r#""fl_x": 7.0, "w": 8, "h": 6, "p1": 50.0"#,
                "tangential distortion",
            ),
        ];
        for (camera, expected) in cases {
            let json = format!(
                r#"{{{camera}, "frames": [{{"file_path": "a", "transform_matrix": {POSE}}}]}}"#
            );
            write_scene(dir.path(), &json, &["a"]);
            let err = load_file(&json_path).expect_err(camera);
            let msg = err.to_string();
            assert!(
                matches!(err, RenderError::Dataset { .. }),
                "{camera}: {msg}"
            );
            assert!(msg.contains(expected), "{camera}: {msg}");
            assert!(msg.contains("frames[0]"), "{camera}: {msg}");
            assert!(msg.contains("transforms_train.json"), "{camera}: {msg}");
        }
        // A real wide-angle lens with barrel distortion is accepted.
        let json = format!(
            r#"{{"fl_x": 4.0, "w": 8, "h": 6, "k1": -0.25, "k2": 0.05, "frames": [{{"file_path": "a", "transform_matrix": {POSE}}}]}}"#
        );
        write_scene(dir.path(), &json, &["a"]);
        load_file(&json_path).expect("plausible lens");
    }
}
