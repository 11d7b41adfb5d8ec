//! Image decoding for datasets: on demand, in parallel (rayon), RGBA composited on white,
//! downsampled by an integer factor with an area (box) filter, optionally undistorted.
//!
//! Images are `f32` RGB in `[0, 1]`, row-major `[H, W, 3]`. Downsampling by `f` keeps
//! `floor(W / f) x floor(H / f)` pixels, each the mean of an `f x f` block: consistent with
//! [`Intrinsics::scaled`] and the pixel-centre convention of [`pm_render::camera`].

use crate::Distortion;
use pm_render::camera::Intrinsics;
use pm_render::error::{RenderError, Result};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// A decoded RGB image, `f32` in `[0, 1]`, row-major `[height, width, 3]`.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width * 3` values.
    pub data: Vec<f32>,
}

impl RgbImage {
    /// The pixel at (row, column).
    pub fn pixel(&self, row: usize, col: usize) -> [f32; 3] {
        let i = 3 * (row * self.width + col);
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// As a `[H, W, 3]` float32 CPU tensor.
    pub fn to_tensor(&self) -> Result<tch::Tensor> {
        Ok(tch::Tensor::from_slice(&self.data).f_view([
            self.height as i64,
            self.width as i64,
            3,
        ])?)
    }
}

/// How to decode dataset images.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageOptions {
    /// Integer downsampling factor (1 = full resolution).
    pub downsample: usize,
    /// Composite RGBA images on white (the NeRF-synthetic convention); otherwise on black.
    pub white_background: bool,
}

impl Default for ImageOptions {
    fn default() -> Self {
        Self {
            downsample: 1,
            white_background: true,
        }
    }
}

/// Reject files whose end is missing, which some decoders fill in silently: a JPEG
/// (`FF D8` magic) must contain its end-of-image marker `FF D9` in its last 64 KiB (bytes after
/// it, as some cameras append, are allowed); a PNG (its 8-byte signature) must end with an
/// `IEND` chunk.
fn check_complete(path: &Path, bytes: &[u8]) -> Result<()> {
    let truncated = |what: &str| {
        RenderError::dataset(
            path,
            None,
            format!("truncated or corrupt image: {what} ({} bytes)", bytes.len()),
        )
    };
    if bytes.starts_with(&[0xFF, 0xD8]) {
        let tail = &bytes[bytes.len().saturating_sub(65536)..];
        if !tail.windows(2).any(|w| w == [0xFF, 0xD9]) {
            return Err(truncated("the JPEG has no end-of-image marker"));
        }
    } else if bytes.starts_with(&[0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A]) {
        let tail = &bytes[bytes.len().saturating_sub(32)..];
        if !tail.windows(4).any(|w| w == b"IEND") {
            return Err(truncated("the PNG has no IEND chunk"));
        }
    }
    Ok(())
}

/// Decode one image file to RGB (alpha composited on the background of `opts`), then undistort
/// (when `distortion` is given, with `intr` the intrinsics of the file) and downsample.
pub fn load(
    path: &Path,
    opts: &ImageOptions,
    intr: Option<&Intrinsics>,
    distortion: Option<&Distortion>,
) -> Result<RgbImage> {
    if opts.downsample == 0 {
        return Err(RenderError::value(
            "downsample",
            "expected a factor >= 1, got 0",
        ));
    }
    let bytes = std::fs::read(path).map_err(|e| RenderError::io(path, e))?;
    check_complete(path, &bytes)?;
    let decoded = image::load_from_memory(&bytes)
        .map_err(|e| RenderError::dataset(path, None, format!("cannot decode image: {e}")))?;
    let rgba = decoded.to_rgba32f();
    let (w, h) = (rgba.width() as usize, rgba.height() as usize);
    if let Some(k) = intr {
        if k.width as usize != w || k.height as usize != h {
            return Err(RenderError::dataset(
                path,
                None,
                format!(
                    "image is {w}x{h} but its intrinsics say {}x{}",
                    k.width, k.height
                ),
            ));
        }
    }
    let bg = if opts.white_background { 1.0 } else { 0.0 };
    let mut data = Vec::with_capacity(w * h * 3);
    for px in rgba.pixels() {
        let a = px.0[3];
        for c in 0..3 {
            data.push(px.0[c] * a + bg * (1.0 - a));
        }
    }
    let mut img = RgbImage {
        width: w,
        height: h,
        data,
    };
    if let (Some(k), Some(d)) = (intr, distortion) {
        if !d.is_zero() {
            img = undistort(&img, k, d);
        }
    }
    area_downsample(&img, opts.downsample)
}

/// Decode many images in parallel (rayon), in order; the first failure is returned.
pub fn load_many(
    paths: &[PathBuf],
    opts: &ImageOptions,
    intr: &[Option<Intrinsics>],
    distortion: &[Option<Distortion>],
) -> Result<Vec<RgbImage>> {
    paths
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            load(
                p,
                opts,
                intr.get(i).and_then(|k| k.as_ref()),
                distortion.get(i).and_then(|d| d.as_ref()),
            )
        })
        .collect()
}

/// Mean over `f x f` blocks: `floor(W / f) x floor(H / f)` pixels.
pub fn area_downsample(img: &RgbImage, f: usize) -> Result<RgbImage> {
    if f == 0 {
        return Err(RenderError::value(
            "downsample",
            "expected a factor >= 1, got 0",
        ));
    }
    if f == 1 {
        return Ok(img.clone());
    }
    let (w, h) = (img.width / f, img.height / f);
    if w == 0 || h == 0 {
        return Err(RenderError::value(
            "downsample",
            format!(
                "factor {f} leaves no pixel of a {}x{} image",
                img.width, img.height
            ),
        ));
    }
    let norm = 1.0 / (f * f) as f32;
    let mut data = vec![0.0f32; w * h * 3];
    data.par_chunks_mut(w * 3)
        .enumerate()
        .for_each(|(row, out)| {
            for dy in 0..f {
                let src = &img.data[(row * f + dy) * img.width * 3..];
                for col in 0..w {
                    for dx in 0..f {
                        let s = 3 * (col * f + dx);
                        for c in 0..3 {
                            out[3 * col + c] += src[s + c];
                        }
                    }
                }
            }
            for v in out.iter_mut() {
                *v *= norm;
            }
        });
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

/// Where the ideal (undistorted) normalised point `(x, y)` lands in the distorted image
/// (OpenCV radial-tangential model, image y down).
pub fn distort_point(x: f64, y: f64, d: &Distortion) -> (f64, f64) {
    let r2 = x * x + y * y;
    let radial = 1.0 + d.k1 * r2 + d.k2 * r2 * r2;
    let xd = x * radial + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
    (xd, yd)
}

/// Undistort an image: each output pixel (an ideal pinhole camera with the same intrinsics)
/// takes the bilinearly interpolated colour at its distorted position (edges clamped).
pub fn undistort(img: &RgbImage, k: &Intrinsics, d: &Distortion) -> RgbImage {
    let (w, h) = (img.width, img.height);
    let mut data = vec![0.0f32; w * h * 3];
    data.par_chunks_mut(w * 3)
        .enumerate()
        .for_each(|(row, out)| {
            let v = row as f64 + 0.5;
            for col in 0..w {
                let u = col as f64 + 0.5;
                let (xd, yd) = distort_point((u - k.cx) / k.fx, (v - k.cy) / k.fy, d);
                let px = bilinear(img, xd * k.fx + k.cx - 0.5, yd * k.fy + k.cy - 0.5);
                out[3 * col..3 * col + 3].copy_from_slice(&px);
            }
        });
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

/// Bilinear sample at continuous index coordinates (x = column, y = row), edges clamped.
fn bilinear(img: &RgbImage, x: f64, y: f64) -> [f32; 3] {
    let xm = (img.width - 1) as f64;
    let ym = (img.height - 1) as f64;
    let x = x.clamp(0.0, xm);
    let y = y.clamp(0.0, ym);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(img.width - 1), (y0 + 1).min(img.height - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let p00 = img.pixel(y0, x0);
    let p01 = img.pixel(y0, x1);
    let p10 = img.pixel(y1, x0);
    let p11 = img.pixel(y1, x1);
    let mut out = [0.0f32; 3];
    for c in 0..3 {
        let top = p00[c] * (1.0 - fx) + p01[c] * fx;
        let bottom = p10[c] * (1.0 - fx) + p11[c] * fx;
        out[c] = top * (1.0 - fy) + bottom * fy;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checker(w: u32, h: u32) -> image::RgbaImage {
        image::RgbaImage::from_fn(w, h, |x, y| {
            let v = if (x + y) % 2 == 0 { 255 } else { 0 };
            image::Rgba([v, (x * 10) as u8, (y * 10) as u8, 255])
        })
    }

    #[test]
    fn truncated_files_are_errors() {
        let dir = tempfile::tempdir().expect("tmp");
        let rgb = image::RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([(x * 4) as u8, (y * 5) as u8, ((x * y) % 251) as u8])
        });
        for name in ["a.jpg", "a.png"] {
            let path = dir.path().join(name);
            rgb.save(&path).expect("save");
            load(&path, &ImageOptions::default(), None, None).expect("the whole file loads");
            let bytes = std::fs::read(&path).expect("read");
            let cut = dir.path().join(format!("cut_{name}"));
            std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).expect("write");
            let e = load(&cut, &ImageOptions::default(), None, None)
                .expect_err("a truncated file must not load")
                .to_string();
            assert!(
                e.contains("cut_a") && (e.contains("truncated") || e.contains("decode")),
                "{e}"
            );
        }
    }

    #[test]
    fn decode_composite_and_downsample() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("a.png");
        let mut img = checker(8, 6);
        img.put_pixel(0, 0, image::Rgba([0, 0, 0, 0])); // transparent
        img.save(&path).expect("save");
        let full = load(&path, &ImageOptions::default(), None, None).expect("load");
        assert_eq!((full.width, full.height), (8, 6));
        assert_eq!(full.pixel(0, 0), [1.0, 1.0, 1.0]); // white behind transparency
        let black = ImageOptions {
            white_background: false,
            ..Default::default()
        };
        assert_eq!(
            load(&path, &black, None, None).expect("load").pixel(0, 0),
            [0.0; 3]
        );
        let half = load(
            &path,
            &ImageOptions {
                downsample: 2,
                white_background: false,
            },
            None,
            None,
        )
        .expect("half");
        assert_eq!((half.width, half.height), (4, 3));
        // Block (1, 2): pixels (2..4, 4..6); red is a checkerboard: mean 0.5.
        let px = half.pixel(1, 2);
        approx::assert_abs_diff_eq!(px[0], 0.5, epsilon = 1e-6);
        let g = (40.0 + 50.0) / 2.0 / 255.0;
        approx::assert_abs_diff_eq!(px[1], g, epsilon = 1e-6);
    }

    #[test]
    fn errors_name_the_file() {
        let dir = tempfile::tempdir().expect("tmp");
        let missing = dir.path().join("missing.png");
        let err = load(&missing, &ImageOptions::default(), None, None).expect_err("missing");
        assert!(matches!(err, RenderError::NotFound { .. }), "{err}");
        let junk = dir.path().join("junk.png");
        std::fs::write(&junk, b"not an image").expect("write");
        let err = load(&junk, &ImageOptions::default(), None, None).expect_err("junk");
        assert!(err.to_string().contains("junk.png"), "{err}");
        let good = dir.path().join("g.png");
        checker(8, 6).save(&good).expect("save");
        let k = Intrinsics::new(10.0, 10.0, 5.0, 4.0, 10, 8).expect("k");
        let err = load(&good, &ImageOptions::default(), Some(&k), None).expect_err("size");
        assert!(err.to_string().contains("8x6"), "{err}");
    }

    #[test]
    fn undistortion_inverts_distortion() {
        // Render a smooth pattern through a distorted camera, undistort, compare with the
        // ideal image away from the borders.
        let k = Intrinsics::new(60.0, 60.0, 32.0, 24.0, 64, 48).expect("k");
        let d = Distortion {
            k1: -0.1,
            k2: 0.02,
            p1: 0.001,
            p2: -0.002,
        };
        let pattern = |x: f64, y: f64| [(3.0 * x).sin() as f32, (2.0 * y).cos() as f32, 0.5];
        let ideal = |u: f64, v: f64| pattern((u - k.cx) / k.fx, (v - k.cy) / k.fy);
        // Distorted image: pixel (u, v) shows the ideal point p with distort(p) = (u, v);
        // invert by fixed-point iteration.
        let mut data = Vec::new();
        for row in 0..48 {
            for col in 0..64 {
                let (xd, yd) = (
                    (col as f64 + 0.5 - k.cx) / k.fx,
                    (row as f64 + 0.5 - k.cy) / k.fy,
                );
                let (mut x, mut y) = (xd, yd);
                for _ in 0..50 {
                    let (ex, ey) = distort_point(x, y, &d);
                    x += xd - ex;
                    y += yd - ey;
                }
                data.extend_from_slice(&pattern(x, y));
            }
        }
        let distorted = RgbImage {
            width: 64,
            height: 48,
            data,
        };
        let fixed = undistort(&distorted, &k, &d);
        let mut worst = 0.0f32;
        for row in 8..40 {
            for col in 8..56 {
                let want = ideal(col as f64 + 0.5, row as f64 + 0.5);
                let got = fixed.pixel(row, col);
                for c in 0..3 {
                    worst = worst.max((want[c] - got[c]).abs());
                }
            }
        }
        assert!(worst < 0.01, "{worst}");
    }
}
