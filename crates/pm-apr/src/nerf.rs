//! NeRF-H and NeRF-P fields (DFNet's NeRF-H, a NeRF-W variant, and PoseMap's pose branch).
//!
//! Networks only: no sampling, compositing or training loop (those live in `pm-render` and
//! the trainer).
//!
//! ```text
//! gamma(x) --> [Linear W + ReLU] x depth (gamma(x) concatenated again after layer `skip`)
//!          --> h (the static features, [.., W]) -+-> static_sigma: softplus(Linear W->1)
//!                                                +-> xyz_encoding_final: Linear W->W = f
//! [f, gamma(d), a(hist)] --> dir_encoding: Linear + ReLU -> W/2 --> static_rgb: sigmoid(.. ->3)
//! [f, t(hist)] --> transient_encoding: Linear + ReLU -> W/2 --> transient_sigma (softplus),
//!                  transient_rgb (sigmoid), transient_beta (softplus + BETA_MIN)
//! h --> PoseBranch: Linear W->256 + ReLU -> Linear 256->C   (per-sample pose features)
//! ```
//!
//! The appearance embedding `a` and the transient embedding `t` are linear functions of a
//! [`luminance_histogram`] of the training image (DFNet), not per-image lookup tables, so that
//! an unseen image gets embeddings from its histogram.
//!
//! Variable names in the [`nn::VarStore`] are stable (they are the checkpoint format):
//! `xyz_encoding_1` ... `xyz_encoding_{depth}`, `xyz_encoding_final`, `static_sigma`,
//! `dir_encoding`, `static_rgb`, `appearance_embedding`, `transient_embedding`,
//! `transient_encoding`, `transient_sigma`, `transient_rgb`, `transient_beta` (each with
//! `weight` `[out, in]` and `bias` `[out]`, as `torch.nn.Linear`), below the path given to
//! [`NerfH::new`]; [`PoseBranch`] has `pose_1`, `pose_2`; [`PoseDecoder`] has `decoder_1` ...
//! `decoder_3`.

use crate::encoding::{encoded_dims, positional_encoding};
use crate::{AprError, Result};
use pm_render::{check, RenderError};
use tch::{nn, Kind, Tensor};

/// NeRF-W's lower bound on the uncertainty `beta`, added after the softplus.
pub const BETA_MIN: f64 = 0.03;

/// Hidden width of [`PoseBranch`] (PoseMap: 256).
pub const POSE_HIDDEN: i64 = 256;

/// Samples per block in [`PoseBranch::composite`] and [`PoseBranch::composite_packed`]: the
/// hidden layer's `[samples, 256]` float32 intermediates (and their gradients) are built a
/// block at a time, 2 MiB each, instead of one `[M, 256]` tensor per op. glibc serves blocks
/// above its mmap threshold (adaptive up to 32 MiB) with fresh pages that every first write
/// faults in: on the 2-core benchmark machine a 38 000-sample multiply + ReLU took 47 ms as one
/// tensor and 6.5 ms without the faults (BENCHMARKS.md, issue 19). Below that, smaller blocks
/// stay in cache between the ops: fox's PMNet step on one thread took 0.30-0.35 s at 2048
/// samples against 0.40-0.42 at 8192 (0.33-0.37 at 1024, 0.41 at 256). Same sums, block by
/// block. CPU tensors only (on a GPU the composites run in one piece).
pub const POSE_COMPOSITE_BLOCK: i64 = 2048;

/// Pooled grid of [`PoseDecoder`]: `(rows, cols)` cells of the PoseMap.
pub const DECODER_GRID: (i64, i64) = (2, 3);

/// Hidden widths of [`PoseDecoder`]'s MLP (after the pooled input).
pub const DECODER_HIDDEN: (i64, i64) = (256, 128);

/// Weights of the Rec. 709 luma `Y = 0.2126 R + 0.7152 G + 0.0722 B`.
pub const REC709_LUMA: [f64; 3] = [0.2126, 0.7152, 0.0722];

/// Configuration of [`NerfH`] (defaults: DFNet's NeRF-H).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NerfHConfig {
    /// Width `W` of the hidden layers (even, at least 2: the colour heads use `W / 2`).
    pub width: i64,
    /// Number of hidden linear + ReLU layers of the static MLP.
    pub depth: i64,
    /// The encoded position is concatenated again after this many layers (`1 <= skip <
    /// depth`); 0 disables the skip connection.
    pub skip: i64,
    /// Frequencies of the positional encoding of points (raw input kept).
    pub pos_freqs: i64,
    /// Frequencies of the positional encoding of view directions (raw input kept).
    pub dir_freqs: i64,
    /// Width of the appearance embedding (a linear function of the histogram).
    pub appearance_dim: i64,
    /// Bins of the luminance histogram that keys the embeddings.
    pub histogram_bins: i64,
    /// Whether the NeRF-W transient branch exists.
    pub transient: bool,
    /// Width of the transient embedding (ignored without the transient branch).
    pub transient_dim: i64,
    /// Channels `C` of the pose features ([`PoseBranch`] output, PoseMap channels).
    pub pose_feature_dim: i64,
}

impl Default for NerfHConfig {
    fn default() -> Self {
        Self {
            width: 128,
            depth: 8,
            skip: 4,
            pos_freqs: 10,
            dir_freqs: 4,
            appearance_dim: 48,
            histogram_bins: 10,
            transient: true,
            transient_dim: 16,
            pose_feature_dim: 256,
        }
    }
}

fn config_err(arg: &str, message: String) -> AprError {
    AprError::Config {
        arg: arg.to_owned(),
        message,
    }
}

fn at_least(arg: &str, value: i64, min: i64) -> Result<()> {
    if value < min {
        return Err(config_err(arg, format!("expected >= {min}, got {value}")));
    }
    Ok(())
}

impl NerfHConfig {
    /// Check every field; the error names the offending one.
    pub fn validate(&self) -> Result<()> {
        at_least("width", self.width, 2)?;
        if self.width % 2 != 0 {
            return Err(config_err(
                "width",
                format!(
                    "expected an even width (the colour heads use width / 2), got {}",
                    self.width
                ),
            ));
        }
        at_least("depth", self.depth, 1)?;
        if self.skip != 0 && !(1..self.depth).contains(&self.skip) {
            return Err(config_err(
                "skip",
                format!(
                    "expected 0 (no skip) or 1..{} (below depth), got {}",
                    self.depth, self.skip
                ),
            ));
        }
        for (arg, value) in [("pos_freqs", self.pos_freqs), ("dir_freqs", self.dir_freqs)] {
            if !(0..=30).contains(&value) {
                return Err(config_err(
                    arg,
                    format!("expected 0..=30 frequencies, got {value}"),
                ));
            }
        }
        at_least("appearance_dim", self.appearance_dim, 1)?;
        at_least("histogram_bins", self.histogram_bins, 1)?;
        if self.transient {
            at_least("transient_dim", self.transient_dim, 1)?;
        }
        at_least("pose_feature_dim", self.pose_feature_dim, 1)?;
        Ok(())
    }

    /// Width of the encoded position `gamma(x)`.
    pub fn pos_dims(&self) -> i64 {
        encoded_dims(3, self.pos_freqs, true)
    }

    /// Width of the encoded direction `gamma(d)`.
    pub fn dir_dims(&self) -> i64 {
        encoded_dims(3, self.dir_freqs, true)
    }
}

/// A fully connected layer `y = x W^T + b` built without panics (`torch.nn.Linear` layout,
/// tch's default Kaiming-uniform weights and `U(-1/sqrt(in), 1/sqrt(in))` bias).
#[derive(Debug)]
pub(crate) struct Dense {
    pub(crate) ws: Tensor,
    pub(crate) bs: Tensor,
}

impl Dense {
    pub(crate) fn new(path: &nn::Path<'_>, name: &str, in_dim: i64, out_dim: i64) -> Result<Self> {
        let p = path.sub(name);
        let bound = 1.0 / (in_dim as f64).sqrt();
        let bs = p.f_var(
            "bias",
            &[out_dim],
            nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let ws = p.f_var(
            "weight",
            &[out_dim, in_dim],
            nn::init::DEFAULT_KAIMING_UNIFORM,
        )?;
        Ok(Self { ws, bs })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.f_linear(&self.ws, Some(&self.bs))?)
    }

    pub(crate) fn relu(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward(x)?.f_relu()?)
    }
}

/// Luminance histogram of images in `[0, 1]`: `image` `[H, W, 3]` or `[B, H, W, 3]` gives
/// `[B, bins]` (`B = 1` for a single image), each row summing to 1.
///
/// Per pixel `Y = 0.2126 R + 0.7152 G + 0.0722 B` (Rec. 709, [`REC709_LUMA`]), clamped to
/// `[0, 1]` and counted in bin `min(floor(Y * bins), bins - 1)` (equal-width bins, 1.0 in the
/// last one). Not differentiable (an input key, computed once per image).
pub fn luminance_histogram(image: &Tensor, bins: i64) -> Result<Tensor> {
    if bins < 1 {
        return Err(config_err("bins", format!("expected >= 1, got {bins}")));
    }
    let kind = check::floating("image", image)?;
    let size = image.size();
    let batched = match size.len() {
        3 => image.f_unsqueeze(0)?,
        4 => image.shallow_clone(),
        _ => {
            return Err(RenderError::Shape {
                arg: "image".into(),
                expected: "a 3-d [H, W, 3] or 4-d [B, H, W, 3] tensor".into(),
                got: size,
            }
            .into())
        }
    };
    let bsize = batched.size();
    if bsize[3] != 3 {
        return Err(RenderError::Shape {
            arg: "image".into(),
            expected: "3 colour channels last ([H, W, 3] or [B, H, W, 3])".into(),
            got: size,
        }
        .into());
    }
    check::non_empty("image", &size, "[H, W, 3] or [B, H, W, 3]")?;
    check::finite("image", image, None)?;
    tch::no_grad(|| {
        let luma_w = Tensor::from_slice(&REC709_LUMA)
            .f_to_kind(kind)?
            .f_to_device(image.device())?;
        let pixels = bsize[1] * bsize[2];
        let y = batched
            .f_reshape([bsize[0], pixels, 3])?
            .f_matmul(&luma_w)?
            .f_clamp(0.0, 1.0)?;
        let idx = y
            .f_mul_scalar(bins as f64)?
            .f_floor()?
            .f_clamp(0.0, (bins - 1) as f64)?
            .f_to_kind(Kind::Int64)?;
        let ones = Tensor::f_ones([bsize[0], pixels], (kind, image.device()))?;
        let counts = Tensor::f_zeros([bsize[0], bins], (kind, image.device()))?
            .f_scatter_add(1, &idx, &ones)?;
        Ok(counts.f_div_scalar(pixels as f64)?)
    })
}

/// The NeRF-W transient outputs of [`NerfH::forward`], per sample.
#[derive(Debug)]
pub struct TransientOutput {
    /// Transient density `softplus(.)`, `[R, N]`.
    pub sigma: Tensor,
    /// Transient colour `sigmoid(.)`, `[R, N, 3]`.
    pub rgb: Tensor,
    /// Uncertainty `softplus(.) + BETA_MIN`, `[R, N]` (NeRF-W composites it with the transient
    /// weights; this per-sample value already includes [`BETA_MIN`]).
    pub beta: Tensor,
}

/// Everything [`NerfH::forward`] computes, per sample.
#[derive(Debug)]
pub struct FieldOutput {
    /// Static density `softplus(static_sigma(h))`, `[R, N]`.
    pub sigma: Tensor,
    /// Static colour `sigmoid(.)`, `[R, N, 3]`.
    pub rgb: Tensor,
    /// The transient branch, when the field has one.
    pub transient: Option<TransientOutput>,
    /// The static branch's last hidden features `h` (after the last ReLU, the input of
    /// `static_sigma` and `xyz_encoding_final`), `[R, N, width]`: the input of [`PoseBranch`].
    pub features: Tensor,
}

/// DFNet's NeRF-H field (see the module docs for the architecture).
#[derive(Debug)]
pub struct NerfH {
    config: NerfHConfig,
    xyz: Vec<Dense>,
    xyz_final: Dense,
    static_sigma: Dense,
    dir_encoding: Dense,
    static_rgb: Dense,
    appearance: Dense,
    transient: Option<TransientHeads>,
}

/// NeRF-W's transient heads, shared by the MLP and the hash field: `transient_embedding`
/// (linear in the histogram), `transient_encoding` (Linear + ReLU on `[features, embedding]`
/// -> `width / 2`), and the `transient_sigma` / `transient_rgb` / `transient_beta` heads.
#[derive(Debug)]
pub(crate) struct TransientHeads {
    embedding: Dense,
    encoding: Dense,
    sigma: Dense,
    rgb: Dense,
    beta: Dense,
}

impl TransientHeads {
    /// The heads below `path` for `features_dim` input features and hidden `width`.
    pub(crate) fn new(
        path: &nn::Path<'_>,
        config: &NerfHConfig,
        features_dim: i64,
        width: i64,
    ) -> Result<Self> {
        Ok(Self {
            embedding: Dense::new(
                path,
                "transient_embedding",
                config.histogram_bins,
                config.transient_dim,
            )?,
            encoding: Dense::new(
                path,
                "transient_encoding",
                features_dim + config.transient_dim,
                width / 2,
            )?,
            sigma: Dense::new(path, "transient_sigma", width / 2, 1)?,
            rgb: Dense::new(path, "transient_rgb", width / 2, 3)?,
            beta: Dense::new(path, "transient_beta", width / 2, 1)?,
        })
    }

    /// The transient embedding of histograms `[B, bins]` -> `[B, transient_dim]`.
    pub(crate) fn embedding(&self, histogram: &Tensor) -> Result<Tensor> {
        self.embedding.forward(histogram)
    }

    /// The transient outputs of `features` `[.., F]` with embeddings `emb` `[.., transient_dim]`
    /// broadcast to the same leading shape.
    pub(crate) fn forward(&self, features: &Tensor, emb: &Tensor) -> Result<TransientOutput> {
        let th = self.encoding.relu(&Tensor::f_cat(&[features, emb], -1)?)?;
        Ok(TransientOutput {
            sigma: self.sigma.forward(&th)?.f_softplus()?.f_squeeze_dim(-1)?,
            rgb: self.rgb.forward(&th)?.f_sigmoid()?,
            beta: self
                .beta
                .forward(&th)?
                .f_softplus()?
                .f_add_scalar(BETA_MIN)?
                .f_squeeze_dim(-1)?,
        })
    }
}

impl NerfH {
    /// Create the field's variables below `path` (validates `config` first).
    pub fn new(path: &nn::Path<'_>, config: NerfHConfig) -> Result<Self> {
        config.validate()?;
        let w = config.width;
        let pos = config.pos_dims();
        let mut xyz = Vec::with_capacity(config.depth as usize);
        for i in 0..config.depth {
            let in_dim = if i == 0 {
                pos
            } else if config.skip != 0 && i == config.skip {
                w + pos
            } else {
                w
            };
            xyz.push(Dense::new(
                path,
                &format!("xyz_encoding_{}", i + 1),
                in_dim,
                w,
            )?);
        }
        let transient = if config.transient {
            Some(TransientHeads::new(path, &config, w, w)?)
        } else {
            None
        };
        Ok(Self {
            xyz,
            xyz_final: Dense::new(path, "xyz_encoding_final", w, w)?,
            static_sigma: Dense::new(path, "static_sigma", w, 1)?,
            dir_encoding: Dense::new(
                path,
                "dir_encoding",
                w + config.dir_dims() + config.appearance_dim,
                w / 2,
            )?,
            static_rgb: Dense::new(path, "static_rgb", w / 2, 3)?,
            appearance: Dense::new(
                path,
                "appearance_embedding",
                config.histogram_bins,
                config.appearance_dim,
            )?,
            transient,
            config,
        })
    }

    /// The configuration the field was built with.
    pub fn config(&self) -> &NerfHConfig {
        &self.config
    }

    /// Appearance embedding of histograms `[B, bins]` -> `[B, appearance_dim]` (linear).
    pub fn appearance_embedding(&self, histogram: &Tensor) -> Result<Tensor> {
        self.appearance.forward(histogram)
    }

    /// Evaluate the field at `points` `[R, N, 3]` seen along `dirs` `[R, 3]` (one direction
    /// per ray) or `[R, N, 3]`, for images with luminance histograms `histogram` `[R, bins]`
    /// (per ray) or `[1, bins]` (one image for all rays).
    ///
    /// Directions are encoded as given (pass unit vectors, as NeRF-W does). Inputs must have
    /// the dtype and device of the field's variables.
    pub fn forward(
        &self,
        points: &Tensor,
        dirs: &Tensor,
        histogram: &Tensor,
    ) -> Result<FieldOutput> {
        let (rays, samples) = self.check_inputs(points, dirs, histogram)?;
        let dirs = if dirs.dim() == 2 {
            dirs.f_unsqueeze(1)?.f_expand([rays, samples, 3], false)?
        } else {
            dirs.shallow_clone()
        };
        let expand = |t: Tensor| -> Result<Tensor> {
            let d = t.size()[1];
            Ok(t.f_unsqueeze(1)?.f_expand([rays, samples, d], false)?)
        };

        let x_enc = positional_encoding(points, self.config.pos_freqs, true)?;
        let mut h = x_enc.shallow_clone();
        for (i, layer) in self.xyz.iter().enumerate() {
            if self.config.skip != 0 && i as i64 == self.config.skip {
                h = Tensor::f_cat(&[&x_enc, &h], -1)?;
            }
            h = layer.relu(&h)?;
        }
        let sigma = self
            .static_sigma
            .forward(&h)?
            .f_softplus()?
            .f_squeeze_dim(-1)?;
        let feature = self.xyz_final.forward(&h)?;

        let d_enc = positional_encoding(&dirs, self.config.dir_freqs, true)?;
        let a = expand(
            self.appearance
                .forward(histogram)?
                .f_expand([rays, -1], false)?,
        )?;
        let rgb_h = self
            .dir_encoding
            .relu(&Tensor::f_cat(&[&feature, &d_enc, &a], -1)?)?;
        let rgb = self.static_rgb.forward(&rgb_h)?.f_sigmoid()?;

        let transient = match &self.transient {
            None => None,
            Some(t) => {
                let emb = expand(t.embedding(histogram)?.f_expand([rays, -1], false)?)?;
                Some(t.forward(&feature, &emb)?)
            }
        };
        Ok(FieldOutput {
            sigma,
            rgb,
            transient,
            features: h,
        })
    }

    fn check_inputs(
        &self,
        points: &Tensor,
        dirs: &Tensor,
        histogram: &Tensor,
    ) -> Result<(i64, i64)> {
        let p = check::ndim("points", points, 3, "[R, N, 3]")?;
        if p[2] != 3 {
            return Err(RenderError::Shape {
                arg: "points".into(),
                expected: "shape [R, N, 3]".into(),
                got: p,
            }
            .into());
        }
        check::non_empty("points", &p, "[R, N, 3]")?;
        let kind = check::floating("points", points)?;
        let weight_kind = check::kind_of("points", &self.static_sigma.ws)?;
        check::same_kind("points", points, "the field's variables", weight_kind)?;
        let device = self.static_sigma.ws.device();
        check::same_device("points", points, "the field's variables", device)?;
        let (rays, samples) = (p[0], p[1]);

        let d = dirs.size();
        let ok = match d.len() {
            2 => d == [rays, 3],
            3 => d == [rays, samples, 3],
            _ => false,
        };
        if !ok {
            return Err(RenderError::Shape {
                arg: "dirs".into(),
                expected: format!(
                    "shape [{rays}, 3] or [{rays}, {samples}, 3] ([R, 3] or [R, N, 3] of points)"
                ),
                got: d,
            }
            .into());
        }
        check::same_kind("dirs", dirs, "points", kind)?;
        check::same_device("dirs", dirs, "points", device)?;

        let h = histogram.size();
        let bins = self.config.histogram_bins;
        if !(h.len() == 2 && (h[0] == rays || h[0] == 1) && h[1] == bins) {
            return Err(RenderError::Shape {
                arg: "histogram".into(),
                expected: format!("shape [{rays}, {bins}] or [1, {bins}] ([R, bins] or [1, bins])"),
                got: h,
            }
            .into());
        }
        check::same_kind("histogram", histogram, "points", kind)?;
        check::same_device("histogram", histogram, "points", device)?;
        Ok((rays, samples))
    }
}

/// NeRF-P's pose branch: per-sample pose features from the static features `h`,
/// `Linear(width -> 256) + ReLU -> Linear(256 -> pose_feature_dim)`.
///
/// The output has no activation: the features are composited linearly into the PoseMap and may
/// be signed. The branch reads `h` only, so it never changes the colour field's outputs; build
/// it in its own [`nn::VarStore`] to train it with the colour field frozen.
#[derive(Debug)]
pub struct PoseBranch {
    hidden: Dense,
    out: Dense,
    width: i64,
    /// Samples per block of the composites (0: one piece); see
    /// [`set_composite_block`](Self::set_composite_block).
    block: std::sync::atomic::AtomicI64,
}

impl PoseBranch {
    /// Create `pose_1`, `pose_2` below `path` for features of `width` channels giving
    /// `pose_feature_dim` channels.
    pub fn new(path: &nn::Path<'_>, width: i64, pose_feature_dim: i64) -> Result<Self> {
        at_least("width", width, 1)?;
        at_least("pose_feature_dim", pose_feature_dim, 1)?;
        Ok(Self {
            hidden: Dense::new(path, "pose_1", width, POSE_HIDDEN)?,
            out: Dense::new(path, "pose_2", POSE_HIDDEN, pose_feature_dim)?,
            width,
            block: std::sync::atomic::AtomicI64::new(POSE_COMPOSITE_BLOCK),
        })
    }

    /// Samples per block of the hidden layer in [`composite`](Self::composite) and
    /// [`composite_packed`](Self::composite_packed) on the CPU: [`POSE_COMPOSITE_BLOCK`] by
    /// default, 0 for one piece (the layout before blocks, kept for side-by-side benchmarks;
    /// other devices always composite in one piece). The same
    /// values and input gradients either way (a weight gradient summed block by block may
    /// differ by float rounding). Errors for a negative count.
    pub fn set_composite_block(&self, samples: i64) -> Result<()> {
        at_least("samples", samples, 0)?;
        self.block
            .store(samples, std::sync::atomic::Ordering::Relaxed);
        Ok(())
    }

    /// The current block size of the composites (0: one piece).
    pub fn composite_block(&self) -> i64 {
        self.block.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Samples per block on `device`: blocks on the CPU only (a GPU's caching allocator
    /// reuses its memory, and blocks would only add kernel launches).
    fn block_samples(&self, device: tch::Device) -> i64 {
        match self.composite_block() {
            n if n > 0 && device == tch::Device::Cpu => n,
            _ => i64::MAX,
        }
    }

    /// Pose features `[R, N, pose_feature_dim]` of `features` `[R, N, width]` (any leading
    /// dimensions are kept).
    pub fn forward(&self, features: &Tensor) -> Result<Tensor> {
        let size = features.size();
        if size.last() != Some(&self.width) {
            return Err(RenderError::Shape {
                arg: "features".into(),
                expected: format!("shape [..., {}] (the field's width last)", self.width),
                got: size,
            }
            .into());
        }
        check::floating("features", features)?;
        self.out.forward(&self.hidden.relu(features)?)
    }

    /// The composited pose features `sum_i w_i pose(h_i)` `[R, pose_feature_dim]` of the
    /// per-sample field features `[R, N, width]` and weights `[R, N]`, computed by compositing
    /// the hidden layer first and applying the linear output layer once per ray: exact, since
    /// `sum_i w_i (W x_i + b) = W (sum_i w_i x_i) + b sum_i w_i`, and `N` times cheaper.
    pub fn composite(&self, features: &Tensor, weights: &Tensor) -> Result<Tensor> {
        // Blocks of whole rays of about POSE_COMPOSITE_BLOCK samples (see there).
        let size = check::ndim("weights", weights, 2, "[R, N]")?;
        let (rays, n) = (size[0], size[1].max(1));
        let fsize = features.size();
        if fsize.len() != 3 || fsize[..2] != size[..] {
            return Err(RenderError::Shape {
                arg: "features".into(),
                expected: format!(
                    "shape [{rays}, {}, width] (the weights' [R, N] first)",
                    size[1]
                ),
                got: fsize,
            }
            .into());
        }
        // sum_i w_i relu(W x_i + b) of rays `f` [r, N, width], `w` [r, N]: [r, 256].
        let pool = |f: &Tensor, w: &Tensor| -> Result<Tensor> {
            let hidden = self.hidden.relu(f)?; // [r, N, 256]
            Ok(w.f_unsqueeze(1)?.f_matmul(&hidden)?.f_squeeze_dim(1)?)
        };
        let per = (self.block_samples(features.device()) / n).max(1);
        let pooled = if rays <= per {
            pool(features, weights)?
        } else {
            // `split` as in composite_packed.
            let f = features.f_split(per, 0)?;
            let w = weights.f_split(per, 0)?;
            let parts = f
                .iter()
                .zip(&w)
                .map(|(f, w)| pool(f, w))
                .collect::<Result<Vec<_>>>()?;
            Tensor::f_cat(&parts, 0)?
        };
        let opacity = weights.f_sum_dim_intlist(-1, true, None)?; // [R, 1]
        Ok(pooled
            .f_linear(&self.out.ws, None::<&Tensor>)?
            .f_add(&opacity.f_mul(&self.out.bs)?)?)
    }

    /// [`composite`](Self::composite) for packed samples: features `[M, width]` and weights
    /// `[M]` of samples on rays `ray` `[M]` (int64 in `0..rays`) give `[rays, C]`. The hidden
    /// layer runs in blocks of [`POSE_COMPOSITE_BLOCK`] samples, accumulated in sample order.
    pub fn composite_packed(
        &self,
        features: &Tensor,
        weights: &Tensor,
        ray: &Tensor,
        rays: i64,
    ) -> Result<Tensor> {
        let kind = features.f_kind()?;
        let dev = features.device();
        let m = weights.size().first().copied().unwrap_or(0);
        for (arg, t) in [("features", features), ("ray", ray)] {
            if t.size().first() != Some(&m) {
                return Err(RenderError::Shape {
                    arg: arg.into(),
                    expected: format!("{m} rows, one per sample of the weights"),
                    got: t.size(),
                }
                .into());
            }
        }
        let mut pooled = Tensor::f_zeros([rays, POSE_HIDDEN], (kind, dev))?;
        let block = self.block_samples(dev).min(m.max(1));
        if m > 0 {
            // `split`, not `narrow`: its backward is one concatenation of the blocks'
            // gradients, where each `narrow`'s would fill a zero tensor of all M samples.
            let f = features.f_split(block, 0)?;
            let w = weights.f_split(block, 0)?;
            let r = ray.f_split(block, 0)?;
            for ((f, w), r) in f.iter().zip(&w).zip(&r) {
                let hidden = self.hidden.relu(f)?; // [block, 256]
                pooled = pooled.f_index_add(0, r, &hidden.f_mul(&w.f_unsqueeze(-1)?)?)?;
            }
        }
        let opacity = Tensor::f_zeros([rays], (kind, dev))?
            .f_index_add(0, ray, weights)?
            .f_unsqueeze(-1)?;
        Ok(pooled
            .f_linear(&self.out.ws, None::<&Tensor>)?
            .f_add(&opacity.f_mul(&self.out.bs)?)?)
    }
}

/// Output of [`NerfP::forward`].
#[derive(Debug)]
pub struct NerfPOutput {
    /// The colour field's outputs (identical with or without the pose branch).
    pub field: FieldOutput,
    /// Per-sample pose features `[R, N, pose_feature_dim]`, when asked for.
    pub pose_features: Option<Tensor>,
}

/// NeRF-P: the NeRF-H field plus its pose branch.
#[derive(Debug)]
pub struct NerfP {
    /// The colour field.
    pub field: NerfH,
    /// The pose branch on the field's static features.
    pub pose: PoseBranch,
}

impl NerfP {
    /// Create the field below `field_path` and the pose branch below `pose_path` (pass paths of
    /// two VarStores to freeze the field while the pose branch trains).
    pub fn new(
        field_path: &nn::Path<'_>,
        pose_path: &nn::Path<'_>,
        config: NerfHConfig,
    ) -> Result<Self> {
        let field = NerfH::new(field_path, config)?;
        let pose = PoseBranch::new(pose_path, config.width, config.pose_feature_dim)?;
        Ok(Self { field, pose })
    }

    /// [`NerfH::forward`], plus the pose features when `with_pose` is set.
    pub fn forward(
        &self,
        points: &Tensor,
        dirs: &Tensor,
        histogram: &Tensor,
        with_pose: bool,
    ) -> Result<NerfPOutput> {
        let field = self.field.forward(points, dirs, histogram)?;
        let pose_features = if with_pose {
            Some(self.pose.forward(&field.features)?)
        } else {
            None
        };
        Ok(NerfPOutput {
            field,
            pose_features,
        })
    }
}

/// Decodes a PoseMap `[B, h, w, C]` into a camera pose: adaptive average pooling to the
/// [`DECODER_GRID`] (2 x 3 cells, flattened channel-major as `[B, C, 2, 3]`, i.e. `6 C` inputs),
/// then an MLP `6 C -> 256 -> 128 -> 12` with ReLU between, giving the 12 numbers of a 3x4
/// `[R | t]` in row-major order (no activation, no orthonormalisation).
#[derive(Debug)]
pub struct PoseDecoder {
    layers: [Dense; 3],
    channels: i64,
}

impl PoseDecoder {
    /// Create `decoder_1` ... `decoder_3` below `path` for PoseMaps of `channels` channels.
    pub fn new(path: &nn::Path<'_>, channels: i64) -> Result<Self> {
        at_least("channels", channels, 1)?;
        let cells = DECODER_GRID.0 * DECODER_GRID.1;
        Ok(Self {
            layers: [
                Dense::new(path, "decoder_1", cells * channels, DECODER_HIDDEN.0)?,
                Dense::new(path, "decoder_2", DECODER_HIDDEN.0, DECODER_HIDDEN.1)?,
                Dense::new(path, "decoder_3", DECODER_HIDDEN.1, 12)?,
            ],
            channels,
        })
    }

    /// Pose `[B, 12]` (row-major 3x4 `[R | t]`) of `posemap` `[B, h, w, C]`.
    pub fn forward(&self, posemap: &Tensor) -> Result<Tensor> {
        let s = check::ndim("posemap", posemap, 4, "[B, h, w, C]")?;
        if s[3] != self.channels {
            return Err(RenderError::Shape {
                arg: "posemap".into(),
                expected: format!(
                    "shape [B, h, w, {}] (the decoder's channels last)",
                    self.channels
                ),
                got: s,
            }
            .into());
        }
        check::non_empty("posemap", &s, "[B, h, w, C]")?;
        check::floating("posemap", posemap)?;
        let pooled = posemap
            .f_permute([0, 3, 1, 2])?
            .f_adaptive_avg_pool2d([DECODER_GRID.0, DECODER_GRID.1])?
            .f_flatten(1, -1)?;
        let h = self.layers[0].relu(&pooled)?;
        let h = self.layers[1].relu(&h)?;
        self.layers[2].forward(&h)
    }
}

/// NeRF-W's colour loss with learned uncertainty, or plain MSE without a transient branch.
///
/// `rgb_pred`, `rgb_target` `[R, 3]`; `beta` `[R]` or `[R, 1]` (composited uncertainty, > 0);
/// `transient_sigma` `[R, N]` (per-sample transient densities). With `beta` and
/// `transient_sigma`:
///
/// ```text
/// L = mean_{r,c} (C_rc - C*_rc)^2 / (2 beta_r^2)   + mean_r log beta_r   + lambda_u mean sigma_tau
/// ```
///
/// i.e. `0.5 ||C - C*||^2 / beta^2 + 0.5 log(beta^2)` averaged over channels and rays as in
/// NeRF-W's code (which also adds a constant 3 to the log term, irrelevant to gradients and
/// left out here), plus the transient sparsity penalty (NeRF-W: `lambda_u = 0.01`). With
/// neither: `mean (C - C*)^2`. Passing only one of `beta`, `transient_sigma` is an error.
pub fn nerfw_loss(
    rgb_pred: &Tensor,
    beta: Option<&Tensor>,
    transient_sigma: Option<&Tensor>,
    rgb_target: &Tensor,
    lambda_u: f64,
) -> Result<Tensor> {
    let p = check::ndim("rgb_pred", rgb_pred, 2, "[R, 3]")?;
    if p[1] != 3 {
        return Err(RenderError::Shape {
            arg: "rgb_pred".into(),
            expected: "shape [R, 3]".into(),
            got: p,
        }
        .into());
    }
    check::non_empty("rgb_pred", &p, "[R, 3]")?;
    let kind = check::floating("rgb_pred", rgb_pred)?;
    let device = rgb_pred.device();
    let t = rgb_target.size();
    if t != p {
        return Err(RenderError::Shape {
            arg: "rgb_target".into(),
            expected: format!("shape {p:?} (the shape of rgb_pred)"),
            got: t,
        }
        .into());
    }
    check::same_kind("rgb_target", rgb_target, "rgb_pred", kind)?;
    check::same_device("rgb_target", rgb_target, "rgb_pred", device)?;
    if !(lambda_u.is_finite() && lambda_u >= 0.0) {
        return Err(config_err(
            "lambda_u",
            format!("expected a finite number >= 0, got {lambda_u}"),
        ));
    }
    let sq = rgb_pred.f_sub(rgb_target)?.f_square()?;
    match (beta, transient_sigma) {
        (None, None) => Ok(sq.f_mean(None::<Kind>)?),
        (Some(beta), Some(ts)) => {
            let b = beta.size();
            let beta = match b.as_slice() {
                [r] if *r == p[0] => beta.f_unsqueeze(1)?,
                [r, 1] if *r == p[0] => beta.shallow_clone(),
                _ => {
                    return Err(RenderError::Shape {
                        arg: "beta".into(),
                        expected: format!("shape [{}] or [{}, 1] ([R] of rgb_pred)", p[0], p[0]),
                        got: b,
                    }
                    .into())
                }
            };
            check::same_kind("beta", &beta, "rgb_pred", kind)?;
            check::same_device("beta", &beta, "rgb_pred", device)?;
            let s = check::ndim("transient_sigma", ts, 2, "[R, N]")?;
            if s[0] != p[0] {
                return Err(RenderError::Shape {
                    arg: "transient_sigma".into(),
                    expected: format!("shape [{}, N] ([R] of rgb_pred)", p[0]),
                    got: s,
                }
                .into());
            }
            check::non_empty("transient_sigma", &s, "[R, N]")?;
            check::same_kind("transient_sigma", ts, "rgb_pred", kind)?;
            check::same_device("transient_sigma", ts, "rgb_pred", device)?;
            let colour = sq
                .f_div(&beta.f_square()?.f_mul_scalar(2.0)?)?
                .f_mean(None::<Kind>)?;
            let log_beta = beta.f_log()?.f_mean(None::<Kind>)?;
            let sparsity = ts.f_mean(None::<Kind>)?.f_mul_scalar(lambda_u)?;
            Ok(colour.f_add(&log_beta)?.f_add(&sparsity)?)
        }
        (Some(_), None) => Err(config_err(
            "transient_sigma",
            "required together with beta (the transient branch's outputs)".into(),
        )),
        (None, Some(_)) => Err(config_err(
            "beta",
            "required together with transient_sigma (the transient branch's outputs)".into(),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::OptimizerConfig, Device};

    fn small() -> NerfHConfig {
        NerfHConfig {
            width: 16,
            depth: 4,
            skip: 2,
            pos_freqs: 3,
            dir_freqs: 2,
            appearance_dim: 4,
            histogram_bins: 10,
            transient: true,
            transient_dim: 3,
            pose_feature_dim: 8,
        }
    }

    fn inputs(r: i64, n: i64, bins: i64) -> (Tensor, Tensor, Tensor) {
        let o = (Kind::Float, Device::Cpu);
        let points = Tensor::randn([r, n, 3], o);
        let dirs = Tensor::randn([r, 3], o);
        let dirs = &dirs / dirs.norm_scalaropt_dim(2.0, [-1], true);
        let hist = Tensor::rand([r, bins], o);
        let hist = &hist / hist.sum_dim_intlist([-1i64].as_slice(), true, Kind::Float);
        (points, dirs, hist)
    }

    fn err_starts(r: Result<impl std::fmt::Debug>, arg: &str) {
        let msg = r.expect_err("expected an error").to_string();
        assert!(msg.starts_with(&format!("{arg}: ")), "{msg}");
    }

    #[test]
    fn output_shapes() {
        tch::manual_seed(0);
        let configs = [
            NerfHConfig::default(),
            small(),
            NerfHConfig {
                transient: false,
                skip: 0,
                ..small()
            },
            NerfHConfig {
                depth: 1,
                skip: 0,
                pos_freqs: 0,
                dir_freqs: 0,
                ..small()
            },
        ];
        for config in configs {
            let vs = nn::VarStore::new(Device::Cpu);
            let field = NerfH::new(&vs.root(), config).expect("field");
            let (r, n) = (3, 5);
            let (points, dirs, hist) = inputs(r, n, config.histogram_bins);
            let per_sample_dirs = dirs.unsqueeze(1).expand([r, n, 3], false).contiguous();
            for (d, h) in [
                (&dirs, hist.shallow_clone()),
                (&per_sample_dirs, hist.narrow(0, 0, 1)),
            ] {
                let out = field.forward(&points, d, &h).expect("forward");
                assert_eq!(out.sigma.size(), [r, n]);
                assert_eq!(out.rgb.size(), [r, n, 3]);
                assert_eq!(out.features.size(), [r, n, config.width]);
                match &out.transient {
                    Some(t) => {
                        assert!(config.transient);
                        assert_eq!(t.sigma.size(), [r, n]);
                        assert_eq!(t.rgb.size(), [r, n, 3]);
                        assert_eq!(t.beta.size(), [r, n]);
                        assert!(t.beta.min().double_value(&[]) >= BETA_MIN);
                    }
                    None => assert!(!config.transient),
                }
                assert!(out.sigma.min().double_value(&[]) >= 0.0);
            }
            let names = vs.variables();
            assert!(names.contains_key("xyz_encoding_1.weight"));
            assert!(names.contains_key(&format!("xyz_encoding_{}.bias", config.depth)));
            assert_eq!(
                names.contains_key("transient_beta.weight"),
                config.transient
            );
        }
    }

    #[test]
    fn gradients_reach_every_parameter() {
        tch::manual_seed(1);
        for transient in [false, true] {
            let vs = nn::VarStore::new(Device::Cpu);
            let field = NerfH::new(
                &vs.root(),
                NerfHConfig {
                    transient,
                    ..small()
                },
            )
            .expect("field");
            let (points, dirs, hist) = inputs(8, 6, 10);
            let out = field.forward(&points, &dirs, &hist).expect("forward");
            let mut loss = out.rgb.sum(Kind::Float) + out.sigma.sum(Kind::Float);
            if let Some(t) = &out.transient {
                loss = loss
                    + t.sigma.sum(Kind::Float)
                    + t.rgb.sum(Kind::Float)
                    + t.beta.sum(Kind::Float);
            }
            loss.backward();
            for (name, var) in vs.variables() {
                let g = var.grad();
                assert!(g.defined(), "{name}: no gradient");
                assert!(
                    g.abs().sum(Kind::Float).double_value(&[]) > 0.0,
                    "{name}: zero gradient"
                );
            }
        }
    }

    #[test]
    fn pose_branch_leaves_colour_unchanged() {
        tch::manual_seed(2);
        let field_vs = nn::VarStore::new(Device::Cpu);
        let pose_vs = nn::VarStore::new(Device::Cpu);
        let nerf = NerfP::new(&field_vs.root(), &pose_vs.root(), small()).expect("nerf-p");
        let (points, dirs, hist) = inputs(4, 5, 10);
        let plain = nerf.forward(&points, &dirs, &hist, false).expect("plain");
        let posed = nerf.forward(&points, &dirs, &hist, true).expect("posed");
        assert!(plain.pose_features.is_none());
        assert_eq!(
            posed.pose_features.as_ref().map(Tensor::size),
            Some(vec![4, 5, 8])
        );
        assert!(plain.field.rgb.equal(&posed.field.rgb));
        assert!(plain.field.sigma.equal(&posed.field.sigma));
        let direct = nerf.field.forward(&points, &dirs, &hist).expect("field");
        assert!(direct.rgb.equal(&posed.field.rgb));
        assert!(direct.sigma.equal(&posed.field.sigma));
    }

    #[test]
    fn frozen_field_stays_bit_identical() {
        tch::manual_seed(3);
        let mut field_vs = nn::VarStore::new(Device::Cpu);
        let pose_vs = nn::VarStore::new(Device::Cpu);
        let config = small();
        let nerf = NerfP::new(&field_vs.root(), &pose_vs.root(), config).expect("nerf-p");
        let decoder = PoseDecoder::new(&pose_vs.root().sub("decoder"), config.pose_feature_dim)
            .expect("decoder");
        field_vs.freeze();
        let before: Vec<(String, Tensor)> = field_vs
            .variables()
            .into_iter()
            .map(|(k, v)| (k, v.copy()))
            .collect();
        let pose_before: Vec<(String, Tensor)> = pose_vs
            .variables()
            .into_iter()
            .map(|(k, v)| (k, v.copy()))
            .collect();
        let mut opt = nn::Adam::default().build(&pose_vs, 1e-2).expect("adam");
        let (h, w) = (2, 3);
        let (points, dirs, hist) = inputs(h * w, 4, 10);
        let target = Tensor::randn([1, 12], (Kind::Float, Device::Cpu));
        for _ in 0..2 {
            let out = nerf.forward(&points, &dirs, &hist, true).expect("forward");
            let feats = out.pose_features.expect("pose features");
            let posemap = feats
                .mean_dim([1i64].as_slice(), false, Kind::Float)
                .view([1, h, w, -1]);
            let pose = decoder.forward(&posemap).expect("decode");
            let loss = (pose - &target).square().mean(Kind::Float);
            opt.backward_step(&loss);
        }
        let after = field_vs.variables();
        for (name, v) in &before {
            assert!(after[name].equal(v), "{name} changed");
            assert!(!after[name].grad().defined(), "{name} got a gradient");
        }
        let pose_after = pose_vs.variables();
        for (name, v) in &pose_before {
            assert!(!pose_after[name].equal(v), "{name} did not train");
        }
    }

    #[test]
    fn histogram_of_constant_images() {
        let o = (Kind::Float, Device::Cpu);
        let grey = Tensor::full([4, 5, 3], 0.55, o);
        let h = luminance_histogram(&grey, 10).expect("hist");
        assert_eq!(h.size(), [1, 10]);
        for b in 0..10 {
            let expected = if b == 5 { 1.0 } else { 0.0 };
            assert_eq!(h.double_value(&[0, b]), expected);
        }
        let batch = Tensor::stack(
            &[Tensor::zeros([3, 2, 3], o), Tensor::ones([3, 2, 3], o)],
            0,
        );
        let h = luminance_histogram(&batch, 10).expect("hist");
        assert_eq!(h.size(), [2, 10]);
        assert_eq!(h.double_value(&[0, 0]), 1.0);
        assert_eq!(h.double_value(&[1, 9]), 1.0);
        let sums = h.sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
        assert!(sums.allclose(&Tensor::ones([2], o), 1e-6, 1e-6, false));
        // Pure red: Y = 0.2126 -> bin 2.
        let red = Tensor::from_slice(&[1.0f32, 0.0, 0.0]).view([1, 1, 3]);
        assert_eq!(
            luminance_histogram(&red, 10)
                .expect("hist")
                .double_value(&[0, 2]),
            1.0
        );
    }

    #[test]
    fn decoder_shape() {
        tch::manual_seed(4);
        let vs = nn::VarStore::new(Device::Cpu);
        let decoder = PoseDecoder::new(&vs.root(), 256).expect("decoder");
        let posemap = Tensor::randn([2, 15, 26, 256], (Kind::Float, Device::Cpu));
        let pose = decoder.forward(&posemap).expect("decode");
        assert_eq!(pose.size(), [2, 12]);
        assert_eq!(vs.variables()["decoder_1.weight"].size(), [256, 1536]);
    }

    #[test]
    fn loss_values() {
        let o = (Kind::Double, Device::Cpu);
        let pred = Tensor::full([2, 3], 0.5, o);
        let target = Tensor::zeros([2, 3], o);
        let mse = nerfw_loss(&pred, None, None, &target, 0.01).expect("mse");
        approx::assert_abs_diff_eq!(mse.double_value(&[]), 0.25, epsilon = 1e-12);
        let beta = Tensor::full([2], 0.5, o);
        let ts = Tensor::full([2, 4], 2.0, o);
        let l = nerfw_loss(&pred, Some(&beta), Some(&ts), &target, 0.01).expect("nerf-w");
        // 0.25 / (2 * 0.25) + ln 0.5 + 0.01 * 2
        approx::assert_abs_diff_eq!(
            l.double_value(&[]),
            0.5 + 0.5f64.ln() + 0.02,
            epsilon = 1e-12
        );
        err_starts(
            nerfw_loss(&pred, Some(&beta), None, &target, 0.01),
            "transient_sigma",
        );
        err_starts(
            nerfw_loss(&pred, None, None, &target.narrow(0, 0, 1), 0.01),
            "rgb_target",
        );
        err_starts(
            nerfw_loss(&pred, Some(&ts), Some(&ts), &target, 0.01),
            "beta",
        );
        err_starts(nerfw_loss(&pred, None, None, &target, -1.0), "lambda_u");
    }

    #[test]
    fn errors_name_the_argument() {
        for (config, arg) in [
            (
                NerfHConfig {
                    width: 0,
                    ..small()
                },
                "width",
            ),
            (
                NerfHConfig {
                    width: 15,
                    ..small()
                },
                "width",
            ),
            (
                NerfHConfig {
                    depth: 0,
                    ..small()
                },
                "depth",
            ),
            (NerfHConfig { skip: 4, ..small() }, "skip"),
            (
                NerfHConfig {
                    pos_freqs: 31,
                    ..small()
                },
                "pos_freqs",
            ),
            (
                NerfHConfig {
                    dir_freqs: -1,
                    ..small()
                },
                "dir_freqs",
            ),
            (
                NerfHConfig {
                    appearance_dim: 0,
                    ..small()
                },
                "appearance_dim",
            ),
            (
                NerfHConfig {
                    histogram_bins: 0,
                    ..small()
                },
                "histogram_bins",
            ),
            (
                NerfHConfig {
                    transient_dim: 0,
                    ..small()
                },
                "transient_dim",
            ),
            (
                NerfHConfig {
                    pose_feature_dim: 0,
                    ..small()
                },
                "pose_feature_dim",
            ),
        ] {
            let vs = nn::VarStore::new(Device::Cpu);
            err_starts(NerfH::new(&vs.root(), config), arg);
        }
        assert!(NerfHConfig {
            transient: false,
            transient_dim: 0,
            ..small()
        }
        .validate()
        .is_ok());

        let vs = nn::VarStore::new(Device::Cpu);
        let field = NerfH::new(&vs.root(), small()).expect("field");
        let (points, dirs, hist) = inputs(3, 4, 10);
        err_starts(field.forward(&points.view([12, 3]), &dirs, &hist), "points");
        err_starts(
            field.forward(&points.to_kind(Kind::Double), &dirs, &hist),
            "points",
        );
        err_starts(field.forward(&points, &dirs.narrow(0, 0, 2), &hist), "dirs");
        err_starts(
            field.forward(&points, &dirs.to_kind(Kind::Double), &hist),
            "dirs",
        );
        err_starts(
            field.forward(&points, &dirs, &hist.narrow(1, 0, 9)),
            "histogram",
        );
        err_starts(
            field.forward(&points, &dirs, &hist.narrow(0, 0, 2)),
            "histogram",
        );

        let o = (Kind::Float, Device::Cpu);
        err_starts(
            luminance_histogram(&Tensor::zeros([4, 4, 4], o), 10),
            "image",
        );
        err_starts(luminance_histogram(&Tensor::zeros([4, 4], o), 10), "image");
        err_starts(
            luminance_histogram(&Tensor::zeros([4, 4, 3], (Kind::Int64, Device::Cpu)), 10),
            "image",
        );
        err_starts(luminance_histogram(&Tensor::zeros([4, 4, 3], o), 0), "bins");

        let decoder = PoseDecoder::new(&vs.root().sub("dec"), 8).expect("decoder");
        err_starts(decoder.forward(&Tensor::zeros([1, 3, 4, 7], o)), "posemap");
        err_starts(decoder.forward(&Tensor::zeros([3, 4, 8], o)), "posemap");
        let branch = PoseBranch::new(&vs.root().sub("pose"), 16, 8).expect("branch");
        err_starts(branch.forward(&Tensor::zeros([2, 3, 15], o)), "features");
        err_starts(PoseDecoder::new(&vs.root().sub("bad"), 0), "channels");
        err_starts(
            branch.composite(&Tensor::zeros([2, 3, 16], o), &Tensor::zeros([6], o)),
            "weights",
        );
        err_starts(branch.set_composite_block(-1), "samples");
        err_starts(
            branch.composite(&Tensor::zeros([2, 4, 16], o), &Tensor::zeros([2, 3], o)),
            "features",
        );
        let ray = Tensor::zeros([6], (Kind::Int64, Device::Cpu));
        err_starts(
            branch.composite_packed(&Tensor::zeros([7, 16], o), &Tensor::zeros([6], o), &ray, 2),
            "features",
        );
        err_starts(
            branch.composite_packed(
                &Tensor::zeros([6, 16], o),
                &Tensor::zeros([6], o),
                &ray.narrow(0, 0, 5),
                2,
            ),
            "ray",
        );
        assert_eq!(branch.composite_block(), POSE_COMPOSITE_BLOCK);
    }

    /// The pose branch's composites, built block by block (`POSE_COMPOSITE_BLOCK` samples),
    /// against compositing its per-sample output in one piece, in float64: values and the
    /// gradients with respect to the features and the weights, for several blocks and a
    /// partial last one, packed (samples of uneven rays) and per ray.
    #[test]
    fn pose_composites_in_blocks_match_the_per_sample_sum() {
        tch::manual_seed(3);
        let mut vs = nn::VarStore::new(Device::Cpu);
        let branch = PoseBranch::new(&vs.root().sub("pose"), 6, 5).expect("branch");
        vs.double();
        let d = (Kind::Double, Device::Cpu);
        let grads = |f: &Tensor, w: &Tensor, out: &Tensor, probe: &Tensor| {
            let g = Tensor::run_backward(&[(out * probe).sum(Kind::Double)], &[f, w], false, false);
            (g[0].shallow_clone(), g[1].shallow_clone())
        };
        // Packed: 2.5 blocks of samples on 300 rays of uneven length (sorted by ray).
        let m = POSE_COMPOSITE_BLOCK * 5 / 2 + 7;
        let rays = 300;
        let ray = Tensor::randint(rays, [m], (Kind::Int64, Device::Cpu))
            .sort(0, false)
            .0;
        let f = Tensor::randn([m, 6], d).set_requires_grad(true);
        let w = Tensor::rand([m], d).set_requires_grad(true);
        let probe = Tensor::randn([rays, 5], d);
        let want = Tensor::zeros([rays, 5], d).index_add(
            0,
            &ray,
            &(branch.forward(&f).expect("forward") * w.unsqueeze(-1)),
        );
        let close = |a: &Tensor, b: &Tensor| {
            let e = (a - b).abs().max().double_value(&[]);
            let s = b.abs().max().double_value(&[]);
            assert!(e <= 1e-10 * s.max(1.0), "{e} against {s}");
        };
        let (rf, rw) = grads(&f, &w, &want, &probe);
        // The default blocks, one piece, and blocks of 1000 samples.
        for block in [POSE_COMPOSITE_BLOCK, 0, 1000] {
            branch.set_composite_block(block).expect("block");
            assert_eq!(branch.composite_block(), block);
            let got = branch.composite_packed(&f, &w, &ray, rays).expect("packed");
            close(&got, &want);
            let (gf, gw) = grads(&f, &w, &got, &probe);
            close(&gf, &rf);
            close(&gw, &rw);
        }
        branch
            .set_composite_block(POSE_COMPOSITE_BLOCK)
            .expect("block");
        // Per ray: [R, N] with R N over two blocks; and no samples at all.
        let (r, n) = (POSE_COMPOSITE_BLOCK / 40 + 3, 96);
        let f = Tensor::randn([r, n, 6], d).set_requires_grad(true);
        let w = Tensor::rand([r, n], d).set_requires_grad(true);
        let probe = Tensor::randn([r, 5], d);
        let got = branch.composite(&f, &w).expect("composite");
        let want = (branch.forward(&f).expect("forward") * w.unsqueeze(-1)).sum_dim_intlist(
            1,
            false,
            Kind::Double,
        );
        close(&got, &want);
        let (gf, gw) = grads(&f, &w, &got, &probe);
        let (rf, rw) = grads(&f, &w, &want, &probe);
        close(&gf, &rf);
        close(&gw, &rw);
        let none = branch
            .composite_packed(
                &Tensor::zeros([0, 6], d),
                &Tensor::zeros([0], d),
                &Tensor::zeros([0], (Kind::Int64, Device::Cpu)),
                4,
            )
            .expect("empty");
        assert_eq!(none.size(), [4, 5]);
        assert_eq!(none.abs().sum(Kind::Double).double_value(&[]), 0.0);
    }
}
