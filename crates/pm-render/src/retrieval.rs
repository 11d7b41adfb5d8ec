//! Nearest-neighbour image retrieval: the localisation baseline an APR is measured against,
//! and a starting pose for refinement. Each query image takes the pose of the training image
//! whose global descriptor is most similar.
//!
//! # Descriptor
//!
//! [`thumbnail_descriptors`] turns an image `[H, W, 3]` into a vector of `D = 3 * size * size`
//! numbers:
//!
//! 1. area downsampling to `size x size` by adaptive average pooling (each output cell is the
//!    mean of the input pixels it covers; the aspect ratio is **not** kept, so every image
//!    gives the same `D`; an image smaller than `size` has pixels repeated);
//! 2. the colour is kept; the vector is laid out channel-major: index `(c * size + y) * size +
//!    x` for channel `c` (RGB), row `y`, column `x`;
//! 3. the mean of the vector is subtracted and the result divided by its L2 norm, so the dot
//!    product of two descriptors is their normalised cross-correlation, in `[-1, 1]`.
//!
//! A (nearly) constant image has no direction: when the root-mean-square deviation of its
//! thumbnail from its mean is below [`FLAT_RMS`] (`1e-6`, i.e. the norm below
//! `FLAT_RMS * sqrt(D)`), its descriptor is all zeros (no NaN), and it scores 0 against
//! everything.
//!
//! Images may be floating point in `[0, 1]` (float16 and bfloat16 are computed in float32) or
//! `uint8` in `[0, 255]` (divided by 255). Descriptors are float64 for float64 images and
//! float32 otherwise, on the images' device.
//!
//! # Search
//!
//! [`nearest`] ranks a database by cosine similarity (each row divided by
//! `max(norm, 1e-12)`, as `torch.nn.functional.normalize`; a no-op on descriptors): one matrix
//! product and `topk` per block of queries, blocks sized to hold at most [`SCORE_BLOCK`]
//! scores. Among equal scores the order is libtorch's `topk`'s.
//!
//! [`RetrievalIndex`] holds the descriptors and `c2w` poses of a set of training images;
//! [`RetrievalIndex::localize`] gives each query the pose of its top-1 match (no averaging of
//! several matches).

use crate::check;
use crate::error::{RenderError, Result};
use crate::metrics;
use nalgebra::Matrix4;
use tch::{Device, Kind, Tensor};

/// Default thumbnail side (`D = 3 * 32 * 32 = 3072`).
pub const DEFAULT_THUMBNAIL_SIZE: i64 = 32;
/// Thumbnails whose RMS deviation from their mean is below this are constant: zero descriptor.
pub const FLAT_RMS: f64 = 1e-6;
/// The rows of [`nearest`]'s inputs are divided by `max(norm, NORMALIZE_EPS)`.
pub const NORMALIZE_EPS: f64 = 1e-12;
/// [`nearest`] scores at most this many (query, database) pairs at once.
pub const SCORE_BLOCK: i64 = 1 << 22;
/// [`thumbnail_descriptors`] converts and pools at most this many images at once.
pub const IMAGE_BLOCK: i64 = 64;

const IMAGES: &str = "[B, H, W, 3]";

/// Zero-mean, unit-norm thumbnail descriptors `[B, 3 * size * size]` of `images`
/// `[B, H, W, 3]` (see the [module documentation](self) for the rule, the dtypes and constant
/// images). Differentiable for floating inputs.
///
/// Errors (naming the argument): `images` not `[B, H, W, 3]`, empty, of another dtype than
/// floating point or `uint8`, or holding NaN or inf; `size < 1`.
pub fn thumbnail_descriptors(images: &Tensor, size: i64) -> Result<Tensor> {
    let shape = check::ndim("images", images, 4, IMAGES)?;
    if shape[3] != 3 {
        return Err(RenderError::Shape {
            arg: "images".into(),
            expected: format!("a tensor of shape {IMAGES} (3 colour channels last)"),
            got: shape,
        });
    }
    check::non_empty("images", &shape, IMAGES)?;
    if size < 1 {
        return Err(RenderError::value(
            "size",
            format!("expected a thumbnail size >= 1, got {size}"),
        ));
    }
    // [N, 3, size, size] descriptors, before anything is allocated.
    check::alloc_size("size", &[shape[0], 3, size, size], "descriptor values")?;
    let kind = check::kind_of("images", images)?;
    let compute = match kind {
        Kind::Double => Kind::Double,
        Kind::Float | Kind::Half | Kind::BFloat16 | Kind::Uint8 => Kind::Float,
        other => {
            return Err(RenderError::DType {
                arg: "images".into(),
                expected: "a floating-point dtype (values in [0, 1]) or torch.uint8 (in [0, 255])"
                    .into(),
                got: check::kind_name(other).into(),
            })
        }
    };
    if kind != Kind::Uint8 {
        check::finite("images", images, None)?;
    }
    let b = shape[0];
    let d = 3 * size * size;
    let mut parts = Vec::new();
    let mut start = 0;
    while start < b {
        let n = IMAGE_BLOCK.min(b - start);
        let x = images.f_narrow(0, start, n)?.f_to_kind(compute)?;
        let x = if kind == Kind::Uint8 {
            x.f_div_scalar(255.0)?
        } else {
            x
        };
        let pooled = x
            .f_permute([0, 3, 1, 2])?
            .f_adaptive_avg_pool2d([size, size])?
            .f_reshape([n, d])?;
        parts.push(normalize_descriptors(&pooled, d)?);
        start += n;
    }
    Ok(Tensor::f_cat(&parts, 0)?)
}

/// Subtract each row's mean, divide by its norm; rows of RMS below [`FLAT_RMS`] become zero.
fn normalize_descriptors(x: &Tensor, d: i64) -> Result<Tensor> {
    let centred = x.f_sub(&x.f_mean_dim([1i64].as_slice(), true, None::<Kind>)?)?;
    let norm = centred.f_norm_scalaropt_dim(2.0, [1i64], true)?;
    let floor = FLAT_RMS * (d as f64).sqrt();
    let keep = norm.f_ge(floor)?.f_to_kind(x.kind())?;
    let inv = norm.f_clamp_min(floor)?.f_reciprocal()?.f_mul(&keep)?;
    Ok(centred.f_mul(&inv)?)
}

/// The `k` most similar database rows of each query row, by cosine similarity (see the
/// [module documentation](self)): `(scores [Q, k], indices [Q, k] int64)`, best first, on the
/// inputs' device (scores in their dtype). Not differentiable.
///
/// Errors (naming the argument): `query` not `[Q, D]` or empty; `database` not `[N, D]` with
/// the same `D`, empty, of another dtype or device than `query`; NaN or inf in either; `k < 1`
/// or `k > N`.
pub fn nearest(query: &Tensor, database: &Tensor, k: i64) -> Result<(Tensor, Tensor)> {
    let qs = check::ndim("query", query, 2, "[Q, D]")?;
    check::non_empty("query", &qs, "[Q, D]")?;
    let kind = check::floating("query", query)?;
    let ds = check::ndim("database", database, 2, "[N, D]")?;
    check::non_empty("database", &ds, "[N, D] (at least one database entry)")?;
    if ds[1] != qs[1] {
        return Err(RenderError::Shape {
            arg: "database".into(),
            expected: format!("[N, {}] (D of query)", qs[1]),
            got: ds,
        });
    }
    check::same_kind("database", database, "query", kind)?;
    check::same_device("database", database, "query", query.device())?;
    let n = ds[0];
    if k < 1 || k > n {
        return Err(RenderError::value(
            "k",
            format!("expected 1 <= k <= {n} (the number of database entries), got {k}"),
        ));
    }
    check::finite("query", query, None)?;
    check::finite("database", database, None)?;
    tch::no_grad(|| {
        let unit = |t: &Tensor| -> Result<Tensor> {
            let norm = t
                .f_norm_scalaropt_dim(2.0, [1i64], true)?
                .f_clamp_min(NORMALIZE_EPS)?;
            Ok(t.f_detach()?.f_div(&norm)?)
        };
        let db_t = unit(database)?.f_transpose(0, 1)?;
        let q = unit(query)?;
        let block = (SCORE_BLOCK / n).max(1);
        let (mut scores, mut indices) = (Vec::new(), Vec::new());
        let mut start = 0;
        while start < qs[0] {
            let m = block.min(qs[0] - start);
            let sim = q.f_narrow(0, start, m)?.f_matmul(&db_t)?;
            let (s, i) = sim.f_topk(k, 1, true, true)?;
            scores.push(s);
            indices.push(i);
            start += m;
        }
        Ok((Tensor::f_cat(&scores, 0)?, Tensor::f_cat(&indices, 0)?))
    })
}

/// The top-1 matches of a batch of queries (host values, query order).
#[derive(Debug, Clone, PartialEq)]
pub struct Localized {
    /// The pose of each query's best database entry (c2w, as given to the index; the last row
    /// is `[0, 0, 0, 1]`).
    pub c2w: Vec<Matrix4<f64>>,
    /// Index of that entry in the database.
    pub indices: Vec<usize>,
    /// Its cosine similarity to the query, in `[-1, 1]`.
    pub scores: Vec<f64>,
}

impl Localized {
    /// `(c2w [Q, 4, 4] float64, indices [Q] int64, scores [Q] float64)`, CPU tensors.
    pub fn to_tensors(&self) -> Result<(Tensor, Tensor, Tensor)> {
        let q = self.c2w.len() as i64;
        let flat: Vec<f64> = self
            .c2w
            .iter()
            .flat_map(|m| m.transpose().as_slice().to_vec())
            .collect();
        let c2w = Tensor::f_from_slice(&flat)?.f_view([q, 4, 4])?;
        let idx: Vec<i64> = self.indices.iter().map(|&i| i as i64).collect();
        Ok((
            c2w,
            Tensor::f_from_slice(&idx)?,
            Tensor::f_from_slice(&self.scores)?,
        ))
    }
}

/// Descriptors and `c2w` poses of a database of images (the training split): localisation by
/// top-1 retrieval.
#[derive(Debug)]
pub struct RetrievalIndex {
    descriptors: Tensor,
    c2w: Vec<Matrix4<f64>>,
    size: i64,
}

impl RetrievalIndex {
    /// The index of `train_images` `[N, H, W, 3]` (see [`thumbnail_descriptors`]) with their
    /// poses `train_c2w` `[N, 4, 4]`, `[N, 3, 4]` or `[N, 12]` (any floating dtype and device;
    /// copied to the host in float64). Errors name `train_images`, `train_c2w` (also: not one
    /// pose per image, NaN) or `size`.
    pub fn new(train_images: &Tensor, train_c2w: &Tensor, size: i64) -> Result<Self> {
        let descriptors =
            thumbnail_descriptors(train_images, size).map_err(|e| rename_to(e, "train_images"))?;
        let poses = metrics::poses_from_tensor("train_c2w", train_c2w)?;
        let c2w = poses.iter().map(to_matrix4).collect();
        Self::from_descriptors(descriptors, c2w, size)
    }

    /// An index of descriptors already computed (`[N, 3 * size * size]`, floating, e.g.
    /// [`thumbnail_descriptors`] of chunks of a large split) with one finite pose per row.
    pub fn from_descriptors(
        descriptors: Tensor,
        c2w: Vec<Matrix4<f64>>,
        size: i64,
    ) -> Result<Self> {
        if size < 1 {
            return Err(RenderError::value(
                "size",
                format!("expected a thumbnail size >= 1, got {size}"),
            ));
        }
        let d = 3 * size * size;
        let what = format!("[N, {d}] (3 * size * size for size {size})");
        let s = check::ndim("descriptors", &descriptors, 2, &what)?;
        check::non_empty("descriptors", &s, &what)?;
        if s[1] != d {
            return Err(RenderError::Shape {
                arg: "descriptors".into(),
                expected: what,
                got: s,
            });
        }
        check::floating("descriptors", &descriptors)?;
        if c2w.len() as i64 != s[0] {
            return Err(RenderError::Shape {
                arg: "train_c2w".into(),
                expected: format!("{} poses (one per database image)", s[0]),
                got: vec![c2w.len() as i64],
            });
        }
        if let Some(i) = c2w.iter().position(|m| !m.iter().all(|v| v.is_finite())) {
            return Err(RenderError::value(
                "train_c2w",
                format!("pose {i} contains NaN or inf"),
            ));
        }
        Ok(Self {
            descriptors,
            c2w,
            size,
        })
    }

    /// Number of database images.
    pub fn len(&self) -> usize {
        self.c2w.len()
    }

    /// Whether the index is empty (never true: construction rejects it).
    pub fn is_empty(&self) -> bool {
        self.c2w.is_empty()
    }

    /// Thumbnail side of the descriptors.
    pub fn size(&self) -> i64 {
        self.size
    }

    /// The database descriptors `[N, 3 * size * size]`.
    pub fn descriptors(&self) -> &Tensor {
        &self.descriptors
    }

    /// The database poses (c2w, last row `[0, 0, 0, 1]`).
    pub fn c2w(&self) -> &[Matrix4<f64>] {
        &self.c2w
    }

    /// Device of the descriptors (queries must be on it).
    pub fn device(&self) -> Device {
        self.descriptors.device()
    }

    /// Localise `query_images` `[Q, H, W, 3]` (any size; same rules as the training images,
    /// same device as the index): each gets the pose of its top-1 database image. Errors name
    /// `query_images`.
    pub fn localize(&self, query_images: &Tensor) -> Result<Localized> {
        let q = thumbnail_descriptors(query_images, self.size)
            .map_err(|e| rename_to(e, "query_images"))?;
        check::same_device(
            "query_images",
            &q,
            "the index (train_images)",
            self.device(),
        )?;
        self.localize_descriptors(&q)
    }

    /// [`RetrievalIndex::localize`] of query descriptors `[Q, 3 * size * size]` (cast to the
    /// database's dtype). Errors name `query`.
    pub fn localize_descriptors(&self, query: &Tensor) -> Result<Localized> {
        let query = query.f_to_kind(self.descriptors.kind())?;
        let (scores, indices) = nearest(&query, &self.descriptors, 1)?;
        let scores = Vec::<f64>::try_from(
            &scores
                .f_to_device(Device::Cpu)?
                .f_to_kind(Kind::Double)?
                .f_reshape([-1])?,
        )?;
        let idx = Vec::<i64>::try_from(&indices.f_to_device(Device::Cpu)?.f_reshape([-1])?)?;
        let mut indices = Vec::with_capacity(idx.len());
        for i in idx {
            let i = usize::try_from(i)
                .ok()
                .filter(|&i| i < self.c2w.len())
                .ok_or_else(|| {
                    RenderError::value("query", format!("topk returned an invalid index {i}"))
                })?;
            indices.push(i);
        }
        Ok(Localized {
            c2w: indices.iter().map(|&i| self.c2w[i]).collect(),
            indices,
            scores,
        })
    }
}

/// A host pose `[R | t]` as a 4x4 matrix with last row `[0, 0, 0, 1]`.
pub fn to_matrix4(p: &metrics::HostPose) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 4>(0, 0).copy_from(p);
    m
}

/// Errors of [`thumbnail_descriptors`] (which name `images`) renamed to the caller's argument.
fn rename_to(e: RenderError, to: &str) -> RenderError {
    match e {
        RenderError::Shape { arg, expected, got } if arg == "images" => RenderError::Shape {
            arg: to.into(),
            expected,
            got,
        },
        RenderError::DType { arg, expected, got } if arg == "images" => RenderError::DType {
            arg: to.into(),
            expected,
            got,
        },
        RenderError::Value { arg, message } if arg == "images" => RenderError::Value {
            arg: to.into(),
            message,
        },
        RenderError::Device { arg, expected, got } if arg == "images" => RenderError::Device {
            arg: to.into(),
            expected,
            got,
        },
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    fn rand_images(b: i64, h: i64, w: i64, seed: i64) -> Tensor {
        tch::manual_seed(seed);
        Tensor::rand([b, h, w, 3], (Kind::Double, Device::Cpu))
    }

    fn to_vec(t: &Tensor) -> Vec<f64> {
        Vec::<f64>::try_from(&t.to_kind(Kind::Double).contiguous().view([-1])).expect("vec")
    }

    /// Plain f64 reference of one descriptor: box averages over adaptive cells, channel-major.
    fn reference_descriptor(img: &[f64], h: usize, w: usize, s: usize) -> Vec<f64> {
        let cell = |i: usize, n: usize| (i * n / s, ((i + 1) * n).div_ceil(s));
        let mut d = Vec::new();
        for c in 0..3 {
            for y in 0..s {
                for x in 0..s {
                    let (y0, y1) = cell(y, h);
                    let (x0, x1) = cell(x, w);
                    let mut sum = 0.0;
                    for yy in y0..y1 {
                        for xx in x0..x1 {
                            sum += img[(yy * w + xx) * 3 + c];
                        }
                    }
                    d.push(sum / ((y1 - y0) * (x1 - x0)) as f64);
                }
            }
        }
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        d.iter_mut().for_each(|v| *v -= mean);
        let norm = d.iter().map(|v| v * v).sum::<f64>().sqrt();
        d.iter().map(|v| v / norm).collect()
    }

    #[test]
    fn descriptors_match_a_brute_force_reference() {
        let (b, h, w, s) = (3, 11, 7, 4);
        let images = rand_images(b, h, w, 1);
        let d = thumbnail_descriptors(&images, s).expect("descriptors");
        assert_eq!(d.size(), [b, 3 * s * s]);
        assert_eq!(d.kind(), Kind::Double);
        let got = to_vec(&d);
        let all = to_vec(&images);
        let n = (h * w * 3) as usize;
        for i in 0..b as usize {
            let want = reference_descriptor(&all[i * n..(i + 1) * n], 11, 7, 4);
            for (a, r) in got[i * want.len()..(i + 1) * want.len()].iter().zip(&want) {
                assert_abs_diff_eq!(*a, *r, epsilon = 1e-12);
            }
        }
        // float32 and uint8 inputs: float32 descriptors.
        let d32 = thumbnail_descriptors(&images.to_kind(Kind::Float), s).expect("f32");
        assert_eq!(d32.kind(), Kind::Float);
        let u8 = (&images * 255.0).round().to_kind(Kind::Uint8);
        let du = thumbnail_descriptors(&u8, s).expect("u8");
        let df = thumbnail_descriptors(&(u8.to_kind(Kind::Double) / 255.0), s).expect("f");
        for (a, r) in to_vec(&du).iter().zip(to_vec(&df)) {
            assert_abs_diff_eq!(*a, r, epsilon = 1e-5);
        }
    }

    #[test]
    fn constant_images_give_finite_zero_descriptors() {
        let images = Tensor::full([2, 9, 13, 3], 0.3, (Kind::Float, Device::Cpu));
        let d = thumbnail_descriptors(&images, 4).expect("descriptors");
        let v = to_vec(&d);
        assert!(v.iter().all(|x| *x == 0.0), "{v:?}");
        let db = thumbnail_descriptors(&rand_images(3, 9, 13, 2), 4).expect("db");
        let (s, _) = nearest(&d, &db.to_kind(Kind::Float), 2).expect("nearest");
        assert!(to_vec(&s).iter().all(|x| *x == 0.0));
    }

    #[test]
    fn nearest_matches_brute_force() {
        tch::manual_seed(3);
        let (q, n, d, k) = (5i64, 9i64, 6i64, 3i64);
        let query = Tensor::randn([q, d], (Kind::Double, Device::Cpu));
        let db = Tensor::randn([n, d], (Kind::Double, Device::Cpu));
        let (scores, indices) = nearest(&query, &db, k).expect("nearest");
        assert_eq!(scores.size(), [q, k]);
        assert_eq!(indices.kind(), Kind::Int64);
        let (qv, dv) = (to_vec(&query), to_vec(&db));
        let (sv, iv) = (to_vec(&scores), to_vec(&indices));
        let d = d as usize;
        for i in 0..q as usize {
            let a = &qv[i * d..(i + 1) * d];
            let mut sims: Vec<(f64, usize)> = (0..n as usize)
                .map(|j| {
                    let b = &dv[j * d..(j + 1) * d];
                    let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
                    let na = a.iter().map(|x| x * x).sum::<f64>().sqrt();
                    let nb = b.iter().map(|x| x * x).sum::<f64>().sqrt();
                    (dot / (na * nb), j)
                })
                .collect();
            sims.sort_by(|x, y| y.0.total_cmp(&x.0));
            for r in 0..k as usize {
                assert_abs_diff_eq!(sv[i * k as usize + r], sims[r].0, epsilon = 1e-12);
                assert_eq!(iv[i * k as usize + r] as usize, sims[r].1);
            }
        }
    }

    #[test]
    fn a_training_image_is_recovered_exactly() {
        let images = rand_images(6, 16, 20, 4);
        let mut c2w = Tensor::eye(4, (Kind::Double, Device::Cpu))
            .unsqueeze(0)
            .repeat([6, 1, 1]);
        c2w.narrow(2, 3, 1)
            .narrow(1, 0, 3)
            .copy_(&Tensor::randn([6, 3, 1], (Kind::Double, Device::Cpu)));
        c2w = c2w.to_kind(Kind::Float);
        let index = RetrievalIndex::new(&images, &c2w, 8).expect("index");
        assert_eq!(index.len(), 6);
        let query = images.index_select(0, &Tensor::from_slice(&[4i64, 1]));
        let out = index.localize(&query).expect("localize");
        assert_eq!(out.indices, [4, 1]);
        for s in &out.scores {
            assert_abs_diff_eq!(*s, 1.0, epsilon = 1e-9);
        }
        let want = to_vec(&c2w.get(4).to_kind(Kind::Double));
        assert_eq!(out.c2w[0].transpose().as_slice(), want.as_slice());
        let (t, i, s) = out.to_tensors().expect("tensors");
        assert_eq!(t.size(), [2, 4, 4]);
        assert_eq!(to_vec(&t.get(0)), want);
        assert_eq!((i.kind(), s.kind()), (Kind::Int64, Kind::Double));
        // A query of another resolution and dtype still works.
        let small = query.to_kind(Kind::Float).permute([0, 3, 1, 2]);
        let small = small
            .upsample_nearest2d([32, 40], None, None)
            .permute([0, 2, 3, 1]);
        let out = index.localize(&small).expect("upsampled");
        assert_eq!(out.indices, [4, 1]);
    }

    fn arg_of(e: &RenderError) -> String {
        match e {
            RenderError::Shape { arg, .. }
            | RenderError::DType { arg, .. }
            | RenderError::Value { arg, .. }
            | RenderError::Device { arg, .. } => arg.clone(),
            other => panic!("unexpected error {other}"),
        }
    }

    #[test]
    fn errors_name_the_argument() {
        let cpu = (Kind::Float, Device::Cpu);
        let err = |r: Result<Tensor>| arg_of(&r.expect_err("error"));
        assert_eq!(
            err(thumbnail_descriptors(&Tensor::zeros([2, 4, 4], cpu), 4)),
            "images"
        );
        assert_eq!(
            err(thumbnail_descriptors(&Tensor::zeros([2, 4, 4, 4], cpu), 4)),
            "images"
        );
        assert_eq!(
            err(thumbnail_descriptors(&Tensor::zeros([0, 4, 4, 3], cpu), 4)),
            "images"
        );
        let ints = Tensor::zeros([1, 4, 4, 3], (Kind::Int64, Device::Cpu));
        assert_eq!(err(thumbnail_descriptors(&ints, 4)), "images");
        let nan = Tensor::full([1, 4, 4, 3], f64::NAN, cpu);
        assert_eq!(err(thumbnail_descriptors(&nan, 4)), "images");
        assert_eq!(
            err(thumbnail_descriptors(&Tensor::zeros([1, 4, 4, 3], cpu), 0)),
            "size"
        );
        let e = thumbnail_descriptors(&Tensor::zeros([2, 4, 4], cpu), 4).expect_err("e");
        assert!(e.to_string().starts_with("images: expected"), "{e}");

        let q = Tensor::randn([2, 5], cpu);
        let nerr = |r: Result<(Tensor, Tensor)>| arg_of(&r.expect_err("error"));
        assert_eq!(
            nerr(nearest(&q, &Tensor::zeros([0, 5], cpu), 1)),
            "database"
        );
        assert_eq!(
            nerr(nearest(&q, &Tensor::zeros([3, 4], cpu), 1)),
            "database"
        );
        let db64 = Tensor::zeros([3, 5], (Kind::Double, Device::Cpu));
        assert_eq!(nerr(nearest(&q, &db64, 1)), "database");
        assert_eq!(nerr(nearest(&Tensor::zeros([5], cpu), &q, 1)), "query");
        assert_eq!(nerr(nearest(&q, &q, 3)), "k");
        assert_eq!(nerr(nearest(&q, &q, 0)), "k");
        let e = nearest(&q, &q, 3).expect_err("k");
        assert!(e.to_string().contains("k <= 2"), "{e}");

        let images = rand_images(3, 8, 8, 5);
        let poses = Tensor::eye(4, (Kind::Double, Device::Cpu))
            .unsqueeze(0)
            .repeat([2, 1, 1]);
        let ierr = |r: Result<RetrievalIndex>| arg_of(&r.expect_err("error"));
        assert_eq!(ierr(RetrievalIndex::new(&images, &poses, 4)), "train_c2w");
        let bad = Tensor::zeros([3, 8, 8], cpu);
        assert_eq!(ierr(RetrievalIndex::new(&bad, &poses, 4)), "train_images");
        let poses3 = Tensor::eye(4, (Kind::Double, Device::Cpu))
            .unsqueeze(0)
            .repeat([3, 1, 1]);
        assert_eq!(
            ierr(RetrievalIndex::new(&images, &poses3.narrow(1, 0, 2), 4)),
            "train_c2w"
        );
        let index = RetrievalIndex::new(&images, &poses3, 4).expect("index");
        let e = index
            .localize(&Tensor::zeros([2, 8, 8], cpu))
            .expect_err("q");
        assert_eq!(arg_of(&e), "query_images");
    }
}
