//! COLMAP sparse models (`sparse/0/`), text and binary, in exactly COLMAP's on-disk formats;
//! readers, writers and the conversion to [`Frame`]s.
//!
//! **Files.** Text: `cameras.txt`, `images.txt` and optionally `points3D.txt`; binary (little
//! endian): `cameras.bin`, `images.bin` and optionally `points3D.bin`. [`find_model`] picks
//! the format (binary first, as COLMAP's own scripts do) in the folder or, failing that, in
//! its `0/` subfolder.
//!
//! **Poses.** COLMAP stores each registered image's **world-to-camera** pose with **OpenCV**
//! camera axes: `x_cam = R(q) x_world + t`, `q = (QW, QX, QY, QZ)` (normalised on reading).
//! [`w2c_to_c2w`] turns it into the internal camera-to-world with OpenGL axes
//! (`c2w_opencv = [R^T | -R^T t]`, then [`pm_render::camera::opengl_to_opencv_host`]);
//! [`c2w_to_w2c`] is the inverse, for writing.
//!
//! **Cameras.** [`load`] supports SIMPLE_PINHOLE `(f, cx, cy)`, PINHOLE `(fx, fy, cx, cy)`,
//! SIMPLE_RADIAL `(f, cx, cy, k)`, RADIAL `(f, cx, cy, k1, k2)` and OPENCV
//! `(fx, fy, cx, cy, k1, k2, p1, p2)`; the coefficients become a [`Distortion`]
//! (`k -> k1`; none where all are zero). COLMAP's principal point uses the same pixel
//! convention as pmrs (the centre of the top-left pixel is `(0.5, 0.5)`), so it is taken as
//! is. The readers and writers handle every COLMAP model; only frames whose camera has another
//! model are an error, naming the model.

use crate::{check_camera, check_pose, text, Distortion, Frame, SceneFrames};
use nalgebra::{Matrix3, Matrix4, Vector3};
use pm_render::camera::{opengl_to_opencv_host, Intrinsics};
use pm_render::error::{RenderError, Result};
use pm_render::se3::host::{matrix_to_quat, quat_to_matrix};
use std::collections::{HashMap, HashSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The camera models of COLMAP, with their numeric ids as stored in `cameras.bin`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CameraModel {
    /// `f, cx, cy` (id 0).
    SimplePinhole,
    /// `fx, fy, cx, cy` (id 1).
    Pinhole,
    /// `f, cx, cy, k` (id 2).
    SimpleRadial,
    /// `f, cx, cy, k1, k2` (id 3).
    Radial,
    /// `fx, fy, cx, cy, k1, k2, p1, p2` (id 4).
    OpenCv,
    /// `fx, fy, cx, cy, k1, k2, k3, k4` (id 5; not supported by [`load`]).
    OpenCvFisheye,
    /// `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6` (id 6; not supported by [`load`]).
    FullOpenCv,
    /// `fx, fy, cx, cy, omega` (id 7; not supported by [`load`]).
    Fov,
    /// `f, cx, cy, k` (id 8; not supported by [`load`]).
    SimpleRadialFisheye,
    /// `f, cx, cy, k1, k2` (id 9; not supported by [`load`]).
    RadialFisheye,
    /// `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1` (id 10; not supported by [`load`]).
    ThinPrismFisheye,
    /// `fx, fy, cx, cy, k0..k5, p0, p1, s0..s3` (id 11; not supported by [`load`]).
    RadTanThinPrismFisheye,
}

impl CameraModel {
    /// Every model, in id order.
    pub const ALL: [CameraModel; 12] = [
        Self::SimplePinhole,
        Self::Pinhole,
        Self::SimpleRadial,
        Self::Radial,
        Self::OpenCv,
        Self::OpenCvFisheye,
        Self::FullOpenCv,
        Self::Fov,
        Self::SimpleRadialFisheye,
        Self::RadialFisheye,
        Self::ThinPrismFisheye,
        Self::RadTanThinPrismFisheye,
    ];

    /// COLMAP's numeric model id.
    pub fn id(self) -> i32 {
        match self {
            Self::SimplePinhole => 0,
            Self::Pinhole => 1,
            Self::SimpleRadial => 2,
            Self::Radial => 3,
            Self::OpenCv => 4,
            Self::OpenCvFisheye => 5,
            Self::FullOpenCv => 6,
            Self::Fov => 7,
            Self::SimpleRadialFisheye => 8,
            Self::RadialFisheye => 9,
            Self::ThinPrismFisheye => 10,
            Self::RadTanThinPrismFisheye => 11,
        }
    }

    /// The model of a numeric id.
    pub fn from_id(id: i32) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.id() == id)
    }

    /// COLMAP's name of the model (`PINHOLE`, `OPENCV`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::SimplePinhole => "SIMPLE_PINHOLE",
            Self::Pinhole => "PINHOLE",
            Self::SimpleRadial => "SIMPLE_RADIAL",
            Self::Radial => "RADIAL",
            Self::OpenCv => "OPENCV",
            Self::OpenCvFisheye => "OPENCV_FISHEYE",
            Self::FullOpenCv => "FULL_OPENCV",
            Self::Fov => "FOV",
            Self::SimpleRadialFisheye => "SIMPLE_RADIAL_FISHEYE",
            Self::RadialFisheye => "RADIAL_FISHEYE",
            Self::ThinPrismFisheye => "THIN_PRISM_FISHEYE",
            Self::RadTanThinPrismFisheye => "RAD_TAN_THIN_PRISM_FISHEYE",
        }
    }

    /// The model of a name as written in `cameras.txt`.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Number of parameters of the model.
    pub fn num_params(self) -> usize {
        match self {
            Self::SimplePinhole => 3,
            Self::Pinhole | Self::SimpleRadial | Self::SimpleRadialFisheye => 4,
            Self::Radial | Self::Fov | Self::RadialFisheye => 5,
            Self::OpenCv | Self::OpenCvFisheye => 8,
            Self::FullOpenCv | Self::ThinPrismFisheye => 12,
            Self::RadTanThinPrismFisheye => 16,
        }
    }

    /// Whether [`load`] turns cameras of this model into [`Frame`] intrinsics.
    pub fn is_supported(self) -> bool {
        matches!(
            self,
            Self::SimplePinhole | Self::Pinhole | Self::SimpleRadial | Self::Radial | Self::OpenCv
        )
    }
}

/// One camera of `cameras.txt` / `cameras.bin`.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapCamera {
    /// `CAMERA_ID`.
    pub id: u32,
    /// `MODEL`.
    pub model: CameraModel,
    /// Image width (pixels).
    pub width: u64,
    /// Image height (pixels).
    pub height: u64,
    /// `PARAMS[]`, [`CameraModel::num_params`] of them.
    pub params: Vec<f64>,
}

/// One 2D point (keypoint) of an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColmapPoint2D {
    /// Pixel coordinates `(x, y)`.
    pub xy: [f64; 2],
    /// The 3D point it observes, if any (`-1` in text, `u64::MAX` in binary when none).
    pub point3d_id: Option<u64>,
}

/// One registered image of `images.txt` / `images.bin`.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImage {
    /// `IMAGE_ID`.
    pub id: u32,
    /// World-to-camera rotation, wxyz quaternion (`QW, QX, QY, QZ`), OpenCV camera axes.
    pub qvec: [f64; 4],
    /// World-to-camera translation (`TX, TY, TZ`).
    pub tvec: [f64; 3],
    /// `CAMERA_ID`.
    pub camera_id: u32,
    /// `NAME`: the image file, relative to the images folder.
    pub name: String,
    /// `POINTS2D[]`.
    pub points2d: Vec<ColmapPoint2D>,
}

/// One 3D point of `points3D.txt` / `points3D.bin`.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapPoint3D {
    /// `POINT3D_ID`.
    pub id: u64,
    /// World position.
    pub xyz: [f64; 3],
    /// Colour.
    pub rgb: [u8; 3],
    /// Mean reprojection error (pixels).
    pub error: f64,
    /// `TRACK[]` as `(IMAGE_ID, POINT2D_IDX)`.
    pub track: Vec<(u32, u32)>,
}

/// The contents of a COLMAP sparse model, in file order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SparseModel {
    /// The cameras.
    pub cameras: Vec<ColmapCamera>,
    /// The registered images.
    pub images: Vec<ColmapImage>,
    /// The 3D points (empty when the model has no points file).
    pub points: Vec<ColmapPoint3D>,
}

/// Text or binary model files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelFormat {
    /// `cameras.txt`, `images.txt`, `points3D.txt`.
    Text,
    /// `cameras.bin`, `images.bin`, `points3D.bin`.
    Binary,
}

impl ModelFormat {
    fn ext(self) -> &'static str {
        match self {
            Self::Text => "txt",
            Self::Binary => "bin",
        }
    }
}

/// What [`load`] returns: the registered images as frames and the sparse points.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapModel {
    /// Every registered image, sorted by name (then image id).
    pub frames: Vec<Frame>,
    /// The 3D points' positions, in file order (empty without a points file).
    pub points: Vec<Vector3<f64>>,
}

impl ColmapModel {
    /// All frames as the training split, the test split empty (see [`split_every`] for a
    /// held-out split).
    pub fn into_scene_frames(self) -> SceneFrames {
        SceneFrames {
            train: self.frames,
            test: Vec::new(),
        }
    }
}

/// The internal camera-to-world (OpenGL axes) of a COLMAP world-to-camera pose (OpenCV axes).
///
/// Errors: `qvec` non-finite or zero, `tvec` non-finite ([`RenderError::Value`]).
pub fn w2c_to_c2w(qvec: [f64; 4], tvec: [f64; 3]) -> Result<Matrix4<f64>> {
    let r = quat_to_matrix(qvec)?;
    let t = Vector3::from(tvec);
    if t.iter().any(|v| !v.is_finite()) {
        return Err(RenderError::value("tvec", "contains NaN or inf"));
    }
    let rt = r.transpose();
    let mut c2w = Matrix4::identity();
    c2w.fixed_view_mut::<3, 3>(0, 0).copy_from(&rt);
    c2w.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-(rt * t)));
    Ok(opengl_to_opencv_host(&c2w))
}

/// The COLMAP world-to-camera `(qvec, tvec)` (OpenCV axes, `qw >= 0`) of an internal
/// camera-to-world (OpenGL axes); the inverse of [`w2c_to_c2w`].
///
/// Errors: the rotation block is not a rotation ([`RenderError::Value`]).
pub fn c2w_to_w2c(c2w: &Matrix4<f64>) -> Result<([f64; 4], [f64; 3])> {
    let cv = opengl_to_opencv_host(c2w);
    let r: Matrix3<f64> = cv.fixed_view::<3, 3>(0, 0).into_owned();
    let c = Vector3::new(cv[(0, 3)], cv[(1, 3)], cv[(2, 3)]);
    let r_w2c = r.transpose();
    let t = -(r_w2c * c);
    Ok((matrix_to_quat(&r_w2c)?, [t.x, t.y, t.z]))
}

/// Split frames the LLFF / instant-ngp way: frames `0, k, 2k, ...` (of the given order) go
/// to `test`, the others to `train` (`k = 8` is the usual choice).
///
/// Errors: `k = 0` ([`RenderError::Value`]).
pub fn split_every(frames: Vec<Frame>, k: usize) -> Result<SceneFrames> {
    if k == 0 {
        return Err(RenderError::value("k", "expected >= 1"));
    }
    let mut out = SceneFrames::default();
    for (i, f) in frames.into_iter().enumerate() {
        if i % k == 0 {
            out.test.push(f);
        } else {
            out.train.push(f);
        }
    }
    Ok(out)
}

/// Find the model files: in `sparse_dir` or else in `sparse_dir/0`. Binary is preferred
/// when both `cameras.bin` and `images.bin` exist, then text with both `.txt` files; a
/// folder with only one of a pair gets that format (and the missing file is reported on
/// reading).
///
/// Errors: `sparse_dir` missing ([`RenderError::NotFound`]) or holding no model files.
pub fn find_model(sparse_dir: &Path) -> Result<(PathBuf, ModelFormat)> {
    let has = |dir: &Path, f: ModelFormat| {
        let c = dir.join(format!("cameras.{}", f.ext())).is_file();
        let i = dir.join(format!("images.{}", f.ext())).is_file();
        (c && i, c || i)
    };
    for dir in [sparse_dir.to_path_buf(), sparse_dir.join("0")] {
        let (bin_both, bin_any) = has(&dir, ModelFormat::Binary);
        let (txt_both, txt_any) = has(&dir, ModelFormat::Text);
        let format = if bin_both {
            ModelFormat::Binary
        } else if txt_both {
            ModelFormat::Text
        } else if bin_any {
            ModelFormat::Binary
        } else if txt_any {
            ModelFormat::Text
        } else {
            continue;
        };
        return Ok((dir, format));
    }
    if !sparse_dir.is_dir() {
        return Err(RenderError::NotFound {
            path: sparse_dir.to_path_buf(),
        });
    }
    Err(RenderError::dataset(
        sparse_dir,
        None,
        "no COLMAP sparse model: expected cameras.bin and images.bin, or cameras.txt and \
         images.txt, here or in 0/",
    ))
}

/// Read the model found by [`find_model`], in whichever format it is.
///
/// Errors: those of [`find_model`], [`read_text`] or [`read_binary`].
pub fn read_model(sparse_dir: &Path) -> Result<SparseModel> {
    let (dir, format) = find_model(sparse_dir)?;
    Ok(read_in(&dir, format)?.0)
}

/// Read a text model (`cameras.txt`, `images.txt`, optional `points3D.txt`) from `dir`.
///
/// Errors: a missing file ([`RenderError::NotFound`]); a malformed line, a duplicate id, an
/// image whose camera is not listed ([`RenderError::Dataset`] with the 1-based line).
pub fn read_text(dir: &Path) -> Result<SparseModel> {
    Ok(read_in(dir, ModelFormat::Text)?.0)
}

/// Read a binary model (`cameras.bin`, `images.bin`, optional `points3D.bin`) from `dir`.
///
/// Errors: a missing file ([`RenderError::NotFound`]); a truncated file, trailing bytes, an
/// unknown model id, a duplicate id, an image whose camera is not listed
/// ([`RenderError::Dataset`] with the byte offset in the message).
pub fn read_binary(dir: &Path) -> Result<SparseModel> {
    Ok(read_in(dir, ModelFormat::Binary)?.0)
}

/// Where each camera and image was read, for error messages.
#[derive(Default)]
struct Origins {
    cameras: PathBuf,
    images: PathBuf,
    camera_line: HashMap<u32, usize>,
    image_line: HashMap<u32, usize>,
}

fn read_in(dir: &Path, format: ModelFormat) -> Result<(SparseModel, Origins)> {
    let ext = format.ext();
    let mut origins = Origins {
        cameras: dir.join(format!("cameras.{ext}")),
        images: dir.join(format!("images.{ext}")),
        ..Origins::default()
    };
    let points_path = dir.join(format!("points3D.{ext}"));
    let model = match format {
        ModelFormat::Text => {
            let cameras = text_cameras(&origins.cameras, &mut origins.camera_line)?;
            let images = text_images(
                &origins.images,
                &origins.camera_line,
                &mut origins.image_line,
            )?;
            let points = if points_path.is_file() {
                text_points(&points_path)?
            } else {
                Vec::new()
            };
            SparseModel {
                cameras,
                images,
                points,
            }
        }
        ModelFormat::Binary => {
            let cameras = binary_cameras(&origins.cameras)?;
            let ids: HashMap<u32, usize> = cameras.iter().map(|c| (c.id, 0)).collect();
            let images = binary_images(&origins.images, &ids)?;
            let points = if points_path.is_file() {
                binary_points(&points_path)?
            } else {
                Vec::new()
            };
            SparseModel {
                cameras,
                images,
                points,
            }
        }
    };
    Ok((model, origins))
}

/// Load a COLMAP sparse model as frames: every registered image, sorted by name, its image
/// file at `images_dir.join(NAME)`; plus the 3D points where the model has them. Put the
/// frames into splits with [`split_every`] (or use them all for training).
///
/// Errors: those of [`find_model`], [`read_text`] and [`read_binary`]; an image file missing
/// ([`RenderError::NotFound`] naming it); a camera of an unsupported model or with invalid
/// intrinsics, an invalid quaternion ([`RenderError::Dataset`]).
pub fn load(sparse_dir: &Path, images_dir: &Path) -> Result<ColmapModel> {
    let (dir, format) = find_model(sparse_dir)?;
    let (model, origins) = read_in(&dir, format)?;
    let mut intrinsics = HashMap::new();
    for cam in &model.cameras {
        intrinsics.insert(cam.id, cam);
    }
    let mut frames: Vec<(u32, Frame)> = Vec::with_capacity(model.images.len());
    for img in &model.images {
        let line = origins.image_line.get(&img.id).copied();
        let cam = intrinsics.get(&img.camera_id).ok_or_else(|| {
            RenderError::dataset(
                &origins.images,
                line,
                format!(
                    "image {} refers to camera {}, which is not in {}",
                    img.id,
                    img.camera_id,
                    origins.cameras.display()
                ),
            )
        })?;
        let cam_line = origins.camera_line.get(&cam.id).copied();
        let (k, distortion) = camera_intrinsics(cam).map_err(|message| {
            RenderError::dataset(
                &origins.cameras,
                cam_line,
                format!(
                    "camera {} (used by image {:?}): {message}",
                    cam.id, img.name
                ),
            )
        })?;
        let c2w = w2c_to_c2w(img.qvec, img.tvec).map_err(|e| {
            RenderError::dataset(
                &origins.images,
                line,
                format!("image {} ({:?}): invalid pose: {e}", img.id, img.name),
            )
        })?;
        check_pose(&origins.images, line, &c2w)?;
        let image_path = images_dir.join(&img.name);
        if !image_path.is_file() {
            return Err(RenderError::NotFound { path: image_path });
        }
        frames.push((
            img.id,
            Frame {
                name: img.name.clone(),
                image_path,
                c2w,
                intrinsics: k,
                distortion: (!distortion.is_zero()).then_some(distortion),
                sequence: None,
            },
        ));
    }
    frames.sort_by(|(ia, a), (ib, b)| a.name.cmp(&b.name).then(ia.cmp(ib)));
    let frames = frames.into_iter().map(|(_, f)| f).collect();
    let points = model.points.iter().map(|p| Vector3::from(p.xyz)).collect();
    Ok(ColmapModel { frames, points })
}

/// Intrinsics and distortion of a supported camera; the error message otherwise.
fn camera_intrinsics(cam: &ColmapCamera) -> std::result::Result<(Intrinsics, Distortion), String> {
    if !cam.model.is_supported() {
        let supported: Vec<&str> = CameraModel::ALL
            .into_iter()
            .filter(|m| m.is_supported())
            .map(CameraModel::name)
            .collect();
        return Err(format!(
            "camera model {} is not supported (supported: {})",
            cam.model.name(),
            supported.join(", ")
        ));
    }
    if cam.params.len() != cam.model.num_params() {
        return Err(format!(
            "model {} takes {} parameters, got {}",
            cam.model.name(),
            cam.model.num_params(),
            cam.params.len()
        ));
    }
    let p = &cam.params;
    let zero = Distortion::default();
    let (fx, fy, cx, cy, d) = match cam.model {
        CameraModel::SimplePinhole => (p[0], p[0], p[1], p[2], zero),
        CameraModel::Pinhole => (p[0], p[1], p[2], p[3], zero),
        CameraModel::SimpleRadial => (p[0], p[0], p[1], p[2], Distortion { k1: p[3], ..zero }),
        CameraModel::Radial => (
            p[0],
            p[0],
            p[1],
            p[2],
            Distortion {
                k1: p[3],
                k2: p[4],
                ..zero
            },
        ),
        _ => (
            p[0],
            p[1],
            p[2],
            p[3],
            Distortion {
                k1: p[4],
                k2: p[5],
                p1: p[6],
                p2: p[7],
            },
        ),
    };
    let size = |v: u64| i64::try_from(v).map_err(|_| format!("image size {v} is too large"));
    let k = Intrinsics::new(fx, fy, cx, cy, size(cam.width)?, size(cam.height)?)
        .map_err(|e| e.to_string())?;
    check_camera(&k, (!d.is_zero()).then_some(&d))?;
    Ok((k, d))
}

mod binary_format;
mod text_format;

pub use binary_format::write_binary;
use binary_format::{binary_cameras, binary_images, binary_points};
pub use text_format::write_text;
use text_format::{text_cameras, text_images, text_points};

// ---------------------------------------------------------------------------------------
// Shared by both formats
// ---------------------------------------------------------------------------------------

fn check_name(i: usize, name: &str, binary: bool) -> Result<()> {
    let bad = name.is_empty()
        || name.trim() != name
        || name.contains(['\n', '\r'])
        || (binary && name.contains('\0'));
    if bad {
        return Err(RenderError::value(
            format!("images[{i}].name"),
            format!(
                "{name:?} cannot be stored (empty, surrounding whitespace, a line break or NUL)"
            ),
        ));
    }
    Ok(())
}

fn check_params(cameras: &[ColmapCamera]) -> Result<()> {
    for (i, c) in cameras.iter().enumerate() {
        if c.params.len() != c.model.num_params() {
            return Err(RenderError::value(
                format!("cameras[{i}].params"),
                format!(
                    "model {} takes {} parameters, got {}",
                    c.model.name(),
                    c.model.num_params(),
                    c.params.len()
                ),
            ));
        }
    }
    Ok(())
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(|e| RenderError::io(path, e))
}

fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| RenderError::io(dir, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    fn cam(id: u32, model: CameraModel, params: &[f64]) -> ColmapCamera {
        ColmapCamera {
            id,
            model,
            width: 64,
            height: 48,
            params: params.to_vec(),
        }
    }

    /// An OpenGL camera-to-world: rotation about an oblique axis, centre `c`.
    fn pose(angle: f64, c: [f64; 3]) -> Matrix4<f64> {
        Matrix4::new_rotation(Vector3::new(0.3, -0.2, 0.9).normalize() * angle)
            .append_translation(&Vector3::from(c))
    }

    fn image(id: u32, camera_id: u32, name: &str, c2w: &Matrix4<f64>) -> ColmapImage {
        let (qvec, tvec) = c2w_to_w2c(c2w).expect("w2c");
        ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name: name.to_owned(),
            points2d: vec![
                ColmapPoint2D {
                    xy: [1.5, 2.25],
                    point3d_id: Some(7),
                },
                ColmapPoint2D {
                    xy: [0.1, 30.0 / 7.0],
                    point3d_id: None,
                },
            ],
        }
    }

    /// Four cameras (one unused, of an unsupported model), four images written out of name
    /// order (one without 2D points), two 3D points.
    fn model() -> SparseModel {
        let mut images = vec![
            image(3, 1, "c.png", &pose(0.5, [1.0, 2.0, 3.0])),
            image(1, 2, "a.png", &pose(-1.0, [0.0, 0.0, -4.0])),
            image(2, 3, "sub/b.jpg", &pose(2.5, [1e-3, 5.0, 1.0 / 3.0])),
            image(10, 1, "b.png", &pose(0.0, [0.0, 0.0, 0.0])),
        ];
        images[1].points2d.clear();
        SparseModel {
            cameras: vec![
                cam(1, CameraModel::Pinhole, &[50.0, 51.0, 32.0, 24.0]),
                cam(2, CameraModel::SimpleRadial, &[40.0, 31.5, 23.5, -0.01]),
                cam(
                    3,
                    CameraModel::OpenCv,
                    &[60.0, 61.0, 30.0, 20.0, 0.1, -0.02, 0.001, -0.002],
                ),
                cam(9, CameraModel::OpenCvFisheye, &[1.0; 8]),
            ],
            images,
            points: vec![
                ColmapPoint3D {
                    id: 7,
                    xyz: [0.5, -1.25, 3.0],
                    rgb: [255, 0, 12],
                    error: 0.75,
                    track: vec![(3, 0), (2, 0)],
                },
                ColmapPoint3D {
                    id: 8,
                    xyz: [1e-9, 1e9, -0.1],
                    rgb: [1, 2, 3],
                    error: 0.0,
                    track: vec![],
                },
            ],
        }
    }

    fn images_dir(root: &Path) -> PathBuf {
        let dir = root.join("images");
        for name in ["a.png", "b.png", "c.png", "sub/b.jpg"] {
            let p = dir.join(name);
            fs::create_dir_all(p.parent().expect("parent")).expect("mkdir");
            fs::write(&p, b"not decoded").expect("w");
        }
        dir
    }

    fn write(dir: &Path, m: &SparseModel, format: ModelFormat) {
        match format {
            ModelFormat::Text => write_text(dir, &m.cameras, &m.images, &m.points),
            ModelFormat::Binary => write_binary(dir, &m.cameras, &m.images, &m.points),
        }
        .expect("write");
    }

    #[test]
    fn text_and_binary_round_trip_identically() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let m = model();
        let (txt, bin) = (tmp.path().join("txt"), tmp.path().join("bin"));
        write(&txt, &m, ModelFormat::Text);
        write(&bin, &m, ModelFormat::Binary);
        assert_eq!(read_text(&txt).expect("text"), m);
        assert_eq!(read_binary(&bin).expect("binary"), m);
        assert_eq!(find_model(&txt).expect("find").1, ModelFormat::Text);
        assert_eq!(find_model(&bin).expect("find").1, ModelFormat::Binary);
        let images = images_dir(tmp.path());
        let a = load(&txt, &images).expect("load text");
        let b = load(&bin, &images).expect("load binary");
        assert_eq!(a, b);
        // COLMAP's layout: a u64 count, then per camera u32 id, i32 model, u64 width,
        // u64 height and the parameters as f64.
        let size = fs::metadata(bin.join("cameras.bin")).expect("meta").len();
        assert_eq!(size, 8 + 4 * 24 + 8 * (4 + 4 + 8 + 8));
    }

    #[test]
    fn frames_sorted_with_intrinsics_poses_and_points() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let m = model();
        let sparse = tmp.path().join("sparse");
        write(&sparse.join("0"), &m, ModelFormat::Binary); // found through 0/
        let images = images_dir(tmp.path());
        let out = load(&sparse, &images).expect("load");
        let names: Vec<&str> = out.frames.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["a.png", "b.png", "c.png", "sub/b.jpg"]);
        assert_eq!(out.frames[3].image_path, images.join("sub/b.jpg"));
        let want = [
            pose(-1.0, [0.0, 0.0, -4.0]),
            pose(0.0, [0.0, 0.0, 0.0]),
            pose(0.5, [1.0, 2.0, 3.0]),
            pose(2.5, [1e-3, 5.0, 1.0 / 3.0]),
        ];
        for (f, w) in out.frames.iter().zip(&want) {
            assert!(
                (f.c2w - w).abs().max() < 1e-12,
                "{}: {} vs {w}",
                f.name,
                f.c2w
            );
            check_pose(Path::new("x"), None, &f.c2w).expect("rotation");
            assert_eq!(f.sequence, None);
        }
        let k = out.frames[0].intrinsics; // SIMPLE_RADIAL
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (40.0, 40.0, 31.5, 23.5, 64, 48)
        );
        assert_eq!(
            out.frames[0].distortion,
            Some(Distortion {
                k1: -0.01,
                ..Distortion::default()
            })
        );
        let k = out.frames[1].intrinsics; // PINHOLE
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (50.0, 51.0, 32.0, 24.0));
        assert_eq!(out.frames[1].distortion, None);
        assert_eq!(
            out.frames[3].distortion,
            Some(Distortion {
                k1: 0.1,
                k2: -0.02,
                p1: 0.001,
                p2: -0.002
            })
        );
        assert_eq!(
            out.points,
            vec![Vector3::new(0.5, -1.25, 3.0), Vector3::new(1e-9, 1e9, -0.1)]
        );

        // Without a points file: no points.
        fs::remove_file(sparse.join("0/points3D.bin")).expect("rm");
        assert!(load(&sparse, &images).expect("load").points.is_empty());
    }

    #[test]
    fn hand_written_text_model_and_axes() {
        // A camera at (1, 2, 3) looking along world +x with world z up: OpenCV c2w columns
        // x = (0, -1, 0), y = (0, 0, -1), z = (1, 0, 0); R_w2c is their transpose,
        // q = (0.5, 0.5, -0.5, 0.5), t = -R_w2c c = (2, 3, -1). A RADIAL camera and a
        // SIMPLE_PINHOLE one; a CRLF line; an empty 2D-points line, a full one, and a last
        // image without its second line. A name with a space.
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        fs::write(
            dir.join("cameras.txt"),
            "# Camera list with one line of data per camera:\n\
             #   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n\
             # Number of cameras: 2\n\
             1 RADIAL 640 480 500 320 240 0.01 -0.001\r\n\
             2 SIMPLE_PINHOLE 100 80 90 50 40\n",
        )
        .expect("w");
        fs::write(
            dir.join("images.txt"),
            "# Image list with two lines of data per image:\n\
             #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
             #   POINTS2D[] as (X, Y, POINT3D_ID)\n\
             # Number of images: 3, mean observations per image: 1\n\
             5 0.5 0.5 -0.5 0.5 2 3 -1 1 look x.png\n\
             \n\
             6 2 0 0 0 0 0 0 2 id.png\n\
             10.5 20.5 -1 1 2 3\n\
             7 1 0 0 0 0 0 1 2 z.png",
        )
        .expect("w");
        for n in ["look x.png", "id.png", "z.png"] {
            fs::write(dir.join(n), b"x").expect("w");
        }
        let raw = read_text(dir).expect("read");
        assert_eq!(raw.images[0].points2d, vec![]);
        assert_eq!(raw.images[1].points2d.len(), 2);
        assert_eq!(raw.images[1].points2d[1].point3d_id, Some(3));
        assert_eq!(raw.images[2].points2d, vec![]);
        assert_eq!(raw.images[2].tvec, [0.0, 0.0, 1.0]);
        let out = load(dir, dir).expect("load");
        assert_eq!(out.frames[1].name, "look x.png");
        let c2w = out.frames[1].c2w;
        let col = |j: usize| [c2w[(0, j)], c2w[(1, j)], c2w[(2, j)]];
        let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert!(
            close(col(2), [-1.0, 0.0, 0.0]),
            "OpenGL -z is world +x: {c2w}"
        );
        assert!(
            close(col(1), [0.0, 0.0, 1.0]),
            "OpenGL y is world up: {c2w}"
        );
        assert!(close(col(3), [1.0, 2.0, 3.0]), "centre: {c2w}");
        assert_eq!(
            out.frames[1].distortion,
            Some(Distortion {
                k1: 0.01,
                k2: -0.001,
                ..Distortion::default()
            })
        );
        // Unnormalised identity quaternion: OpenGL c2w = diag(1, -1, -1, 1).
        assert_eq!(
            out.frames[0].c2w,
            Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0))
        );
        let k = out.frames[0].intrinsics;
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (90.0, 90.0, 50.0, 40.0, 100, 80)
        );
        assert!(out.points.is_empty());
        // And back.
        let (q, t) = c2w_to_w2c(&c2w).expect("w2c");
        assert!(q
            .iter()
            .zip([0.5, 0.5, -0.5, 0.5])
            .all(|(a, b)| (a - b).abs() < 1e-12));
        assert!(t
            .iter()
            .zip([2.0, 3.0, -1.0])
            .all(|(a, b)| (a - b).abs() < 1e-12));
    }

    #[test]
    fn split_every_kth() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let images = images_dir(tmp.path());
        write(tmp.path(), &model(), ModelFormat::Text);
        let frames = load(tmp.path(), &images).expect("load").frames;
        let s = split_every(frames.clone(), 3).expect("split");
        let names = |v: &[Frame]| v.iter().map(|f| f.name.clone()).collect::<Vec<_>>();
        assert_eq!(names(&s.test), ["a.png", "sub/b.jpg"]);
        assert_eq!(names(&s.train), ["b.png", "c.png"]);
        let all = load(tmp.path(), &images).expect("load").into_scene_frames();
        assert_eq!((all.train, all.test.len()), (frames.clone(), 0));
        let s = split_every(frames.clone(), 8).expect("split");
        assert_eq!((s.train.len(), s.test.len()), (3, 1));
        assert!(split_every(frames, 0).is_err());
    }

    #[test]
    fn unsupported_model_in_use_is_an_error() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let images = images_dir(tmp.path());
        let mut m = model();
        m.images[0].camera_id = 9; // OPENCV_FISHEYE
        for format in [ModelFormat::Text, ModelFormat::Binary] {
            let dir = tmp.path().join(format.ext());
            write(&dir, &m, format);
            let msg = load(&dir, &images).expect_err("fisheye").to_string();
            assert!(
                msg.contains("OPENCV_FISHEYE") && msg.contains("not supported"),
                "{msg}"
            );
            if format == ModelFormat::Text {
                assert!(msg.contains("cameras.txt:7:"), "{msg}");
            }
        }
    }

    #[test]
    fn missing_files() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let images = images_dir(tmp.path());
        let dir = tmp.path().join("m");
        write(&dir, &model(), ModelFormat::Text);
        let img = images.join("sub/b.jpg");
        fs::remove_file(&img).expect("rm");
        match load(&dir, &images) {
            Err(RenderError::NotFound { path }) => assert_eq!(path, img),
            other => panic!("expected NotFound, got {other:?}"),
        }
        fs::remove_file(dir.join("images.txt")).expect("rm");
        match load(&dir, &images) {
            Err(RenderError::NotFound { path }) => assert_eq!(path, dir.join("images.txt")),
            other => panic!("expected NotFound, got {other:?}"),
        }
        let msg = load(&images, &images).expect_err("no model").to_string();
        assert!(msg.contains("no COLMAP sparse model"), "{msg}");
        assert!(matches!(
            load(&tmp.path().join("nope"), &images),
            Err(RenderError::NotFound { .. })
        ));
    }

    #[test]
    fn malformed_text_names_file_and_line() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        let m = model();
        write(dir, &m, ModelFormat::Text);
        let cams = dir.join("cameras.txt");
        let good_cams = fs::read_to_string(&cams).expect("r");
        let cases = [
            (
                "1 PINHOLE 64 48 50 51 32\n",
                "cameras.txt:1:",
                "takes 4 parameters, got 3",
            ),
            (
                "1 PINHOLE_X 64 48 50 51 32 24\n",
                "cameras.txt:1:",
                "unknown camera model",
            ),
            ("1 PINHOLE 64.5 48 50 51 32 24\n", "cameras.txt:1:", "WIDTH"),
            (
                "1 PINHOLE 64 48 50 51 32 y\n",
                "cameras.txt:1:",
                "expected a number",
            ),
            ("1 PINHOLE 64\n", "cameras.txt:1:", "CAMERA_ID MODEL"),
        ];
        for (content, at, what) in cases {
            fs::write(&cams, content).expect("w");
            let msg = read_text(dir).expect_err(content).to_string();
            assert!(msg.contains(at) && msg.contains(what), "{content:?}: {msg}");
        }
        fs::write(&cams, format!("{good_cams}1 PINHOLE 64 48 50 51 32 24\n")).expect("w");
        let msg = read_text(dir).expect_err("dup").to_string();
        assert!(
            msg.contains("cameras.txt:8:") && msg.contains("twice"),
            "{msg}"
        );
        fs::write(&cams, &good_cams).expect("w");

        let imgs = dir.join("images.txt");
        let cases = [
            ("1 1 0 0 0 0 0 0 1 a.png\n1 2\n", "images.txt:2:", "triples"),
            (
                "1 1 0 0 0 0 0 0 1 a.png\n1 2 x\n",
                "images.txt:2:",
                "POINT3D_ID",
            ),
            (
                "1 1 0 0 0 0 0 0 1 a.png\n1 2 -5\n",
                "images.txt:2:",
                "invalid POINT3D_ID",
            ),
            (
                "\n1 1 0 0 q 0 0 0 1 a.png\n\n",
                "images.txt:2:",
                "expected a number",
            ),
            ("1 1 0 0 0 0 0 0 1\n\n", "images.txt:1:", "NAME"),
            ("1 1 0 0 0 0 0 0 4 a.png\n\n", "images.txt:1:", "camera 4"),
            (
                "1 1 0 0 0 0 0 0 1 a.png\n\n1 1 0 0 0 0 0 0 1 b.png\n\n",
                "images.txt:3:",
                "twice",
            ),
        ];
        for (content, at, what) in cases {
            fs::write(&imgs, content).expect("w");
            let msg = read_text(dir).expect_err(content).to_string();
            assert!(msg.contains(at) && msg.contains(what), "{content:?}: {msg}");
        }
        // A zero quaternion parses but is no pose.
        fs::write(&imgs, "# c\n1 0 0 0 0 0 0 0 1 a.png\n\n").expect("w");
        fs::write(dir.join("a.png"), b"x").expect("w");
        let msg = load(dir, dir).expect_err("zero q").to_string();
        assert!(
            msg.contains("images.txt:2:") && msg.contains("invalid pose"),
            "{msg}"
        );

        let pts = dir.join("points3D.txt");
        fs::write(&pts, "7 0 0 0 1 2 3 0.5 1\n").expect("w");
        let msg = read_text(dir).expect_err("odd track").to_string();
        assert!(msg.contains("points3D.txt:1:"), "{msg}");
        fs::write(&pts, "7 0 0 0 1 2 300 0.5\n").expect("w");
        let msg = read_text(dir).expect_err("rgb").to_string();
        assert!(
            msg.contains("points3D.txt:1:") && msg.contains("0-255"),
            "{msg}"
        );
    }

    #[test]
    fn malformed_binary() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        let m = model();
        write(dir, &m, ModelFormat::Binary);
        let cams = dir.join("cameras.bin");
        let good = fs::read(&cams).expect("r");
        fs::write(&cams, &good[..good.len() - 3]).expect("w");
        let msg = read_binary(dir).expect_err("truncated").to_string();
        assert!(
            msg.contains("cameras.bin") && msg.contains("truncated"),
            "{msg}"
        );
        let mut long = good.clone();
        long.push(0);
        fs::write(&cams, &long).expect("w");
        let msg = read_binary(dir).expect_err("trailing").to_string();
        assert!(msg.contains("1 trailing bytes"), "{msg}");
        let mut bad = good.clone();
        bad[12..16].copy_from_slice(&42i32.to_le_bytes()); // first camera's model id
        fs::write(&cams, &bad).expect("w");
        let msg = read_binary(dir).expect_err("model id").to_string();
        assert!(msg.contains("unknown camera model id 42"), "{msg}");
        // A huge count must not allocate: it is just truncated.
        let mut huge = good.clone();
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        fs::write(&cams, &huge).expect("w");
        assert!(read_binary(dir)
            .expect_err("count")
            .to_string()
            .contains("truncated"));
        fs::write(&cams, &good).expect("w");

        let imgs = dir.join("images.bin");
        let good = fs::read(&imgs).expect("r");
        // Cut inside the first name: no NUL left.
        fs::write(&imgs, &good[..8 + 4 + 56 + 4 + 2]).expect("w");
        let msg = read_binary(dir).expect_err("name").to_string();
        assert!(msg.contains("images.bin") && msg.contains("NUL"), "{msg}");
        let mut nan = good.clone();
        nan[12..20].copy_from_slice(&f64::NAN.to_le_bytes()); // first image's QW
        fs::write(&imgs, &nan).expect("w");
        let msg = read_binary(dir).expect_err("nan").to_string();
        assert!(msg.contains("QVEC is not finite"), "{msg}");
    }

    #[test]
    fn writers_validate() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let mut m = model();
        m.cameras[0].params.pop();
        assert!(write_text(tmp.path(), &m.cameras, &m.images, &m.points).is_err());
        let mut m = model();
        m.images[0].name = "a\nb.png".into();
        assert!(write_text(tmp.path(), &m.cameras, &m.images, &m.points).is_err());
        m.images[0].name = "a\0b.png".into();
        assert!(write_binary(tmp.path(), &m.cameras, &m.images, &m.points).is_err());
        for model in CameraModel::ALL {
            assert_eq!(CameraModel::from_id(model.id()), Some(model));
            assert_eq!(CameraModel::from_name(model.name()), Some(model));
        }
        assert_eq!(CameraModel::from_id(12), None);
    }
}
