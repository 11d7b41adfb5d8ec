//! Test-time pose refinement against a trained NeRF-P: from an initial guess (an APR's
//! prediction, retrieval, another tool's pose) to the pose whose render matches the image.
//!
//! ```text
//! c2w(xi) = c2w_0 . exp(xi^)        xi = [rho, omega] in R^6, a RIGHT increment: rho and omega
//!                                   are in the frame of the initial camera (OpenGL axes:
//!                                   x right, y up, looking down -z), rho in NeRF-world units,
//!                                   omega an axis-angle in radians
//! L(xi)   = mean_pixels rho_robust(render(c2w(xi))[p] - image[p])   (+ w_f L_feature)
//! ```
//!
//! Optimised per image, all images of a batch at once, by [`Method::Lm`] (the default:
//! Levenberg-Marquardt on the IRLS-weighted residuals, a step kept only if it lowers the loss;
//! the Jacobian's 6 columns from the images, [`Jacobian::Image`]: each pixel's flow at the
//! render's depth times the image gradient, one render per iteration; or by forward
//! differences of renders without gradients, [`Jacobian::Differences`], 8 per iteration) or
//! [`Method::Adam`] (autograd gradients through the renderer; learning rate decayed
//! exponentially from `lr` to `lr_final` in each level, fresh state per level). Coarse to fine:
//! `levels` pyramid levels, level `l` at `2^(levels - 1 - l)` times lower resolution. A coarse
//! level renders its whole (small) image and compares it with the area-downsampled query image,
//! both blurred by a Gaussian of `blur_sigma` level pixels, which widens the basin to the
//! errors of an APR; the finest level compares `pixels` pixels drawn at random per image
//! (every pixel when the image has fewer), unblurred, for precision: one fixed set per image
//! by default (a deterministic objective, on which Levenberg-Marquardt's step test is
//! consistent), or a fresh set each iteration with `resample`. `coarse_fraction` of the
//! iterations go to the coarse levels, the rest to the finest: the coarse levels find the
//! basin, whose optimum is off by the blur, and most of the budget is spent at full resolution.
//!
//! Stopping rule (finest level only): an image stops, *converged*, once its update has stayed
//! below `tol_t` (NeRF-world units) and `tol_r_deg` (LM: or its step was rejected) for
//! `patience` consecutive iterations; the
//! others run the whole budget. An image whose loss or gradient becomes non-finite stops
//! where it was, not converged (its last finite pose is returned).
//!
//! The optional feature term (`feature_weight`, with an [`AprNet`]) adds, at the coarse
//! levels, `1 - cos` between the APR's DFNet features of the query image and of the level's
//! render (bilinearly resized to the APR's input), averaged over positions and scales.
//!
//! Determinism: pixel draws come from a ChaCha8 stream keyed by `(seed, level, iteration,
//! image)`; renders use deterministic sample positions; so a run is bit-identical for the same
//! inputs and configuration. Memory is bounded by `chunk`: images are rendered in groups of at
//! most `chunk` rays (at least one image), each group's loss back-propagated on its own (the
//! images' increments are independent, so grouping does not change the result's mathematics).

use crate::apr::AprNet;
use crate::model::NerfModel;
use crate::nerf::luminance_histogram;
use crate::render::RenderSettings;
use crate::{AprError, Result};
use pm_render::camera::{camera_directions, check_c2w, image_rays, pixel_grid, Intrinsics};
use pm_render::{check, se3, RenderError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Reduction, Tensor};

/// The robust penalty of a colour residual `r` (per channel).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Robust {
    /// `r^2 / 2`.
    L2,
    /// Huber: `r^2 / 2` for `|r| <= delta`, `delta (|r| - delta / 2)` beyond.
    Huber(f64),
    /// Cauchy (Lorentzian): `c^2 / 2 log(1 + (r / c)^2)`.
    Cauchy(f64),
}

impl Robust {
    /// Parse `"l2"`, `"huber"` or `"cauchy"` with its scale.
    pub fn from_name(name: &str, scale: f64) -> Result<Self> {
        match name {
            "l2" => Ok(Self::L2),
            "huber" => Ok(Self::Huber(scale)),
            "cauchy" => Ok(Self::Cauchy(scale)),
            other => Err(config(
                "robust",
                format!("expected \"l2\", \"huber\" or \"cauchy\", got {other:?}"),
            )),
        }
    }

    /// The name ([`from_name`](Self::from_name)'s first argument).
    pub fn name(&self) -> &'static str {
        match self {
            Self::L2 => "l2",
            Self::Huber(_) => "huber",
            Self::Cauchy(_) => "cauchy",
        }
    }

    /// IRLS weights `rho'(r) / r` (Gauss-Newton on the robust loss).
    fn weight(&self, r: &Tensor) -> Result<Tensor> {
        Ok(match *self {
            Self::L2 => r.f_ones_like()?,
            Self::Huber(delta) => r
                .f_abs()?
                .f_clamp_min(delta)?
                .f_reciprocal()?
                .f_mul_scalar(delta)?,
            Self::Cauchy(c) => r
                .f_div_scalar(c)?
                .f_square()?
                .f_add_scalar(1.0)?
                .f_reciprocal()?,
        })
    }

    fn apply(&self, r: &Tensor) -> Result<Tensor> {
        Ok(match *self {
            Self::L2 => r.f_square()?.f_mul_scalar(0.5)?,
            Self::Huber(delta) => {
                let zeros = r.f_zeros_like()?;
                r.f_huber_loss(&zeros, Reduction::None, delta)?
            }
            Self::Cauchy(c) => r
                .f_div_scalar(c)?
                .f_square()?
                .f_log1p()?
                .f_mul_scalar(0.5 * c * c)?,
        })
    }
}

/// The optimiser of [`refine`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// Levenberg-Marquardt on the IRLS-weighted residuals, the Jacobian by [`Jacobian`]; a
    /// step is kept only if it lowers the loss.
    Lm,
    /// Adam on the increment, gradients by autograd through the renderer.
    Adam,
}

impl Method {
    /// Parse `"lm"` or `"adam"`.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "lm" => Ok(Self::Lm),
            "adam" => Ok(Self::Adam),
            other => Err(config(
                "method",
                format!("expected \"lm\" or \"adam\", got {other:?}"),
            )),
        }
    }

    /// The name [`Method::from_name`] parses.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Lm => "lm",
            Self::Adam => "adam",
        }
    }
}

/// How [`Method::Lm`] takes the Jacobian of the colour residuals in the 6 increment
/// coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Jacobian {
    /// From the images, as direct image alignment does: each pixel's residual moves with
    /// the pixel's flow under the increment, `J = -grad(I) . d(pi(X')) / d(xi)`, where `X`
    /// is the pixel's surface point at the render's expected depth (pixels the NeRF leaves
    /// empty take the image's mean surface depth, in proportion to their transparency) and
    /// `grad(I)` the image gradient (central differences in level pixels): the mean of the
    /// render's and the query image's where the level is rendered whole (ESM), the query
    /// image's at sampled pixels. No extra render: with the candidate step's render kept for
    /// the next iteration, one render per image and iteration.
    Image,
    /// Forward differences of renders without gradients, one per column (8 renders per image
    /// and iteration: the residual, 6 columns, the candidate step): the NeRF's own derivative,
    /// view-dependent colour and occlusion included, at 8x the cost.
    Differences,
}

impl Jacobian {
    /// Parse `"image"` or `"differences"`.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "image" => Ok(Self::Image),
            "differences" => Ok(Self::Differences),
            other => Err(config(
                "jacobian",
                format!("expected \"image\" or \"differences\", got {other:?}"),
            )),
        }
    }

    /// The name [`Jacobian::from_name`] parses.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Image => "image",
            Self::Differences => "differences",
        }
    }
}

/// Settings of [`refine`] (defaults measured on lego in BENCHMARKS.md, *refinement*).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineConfig {
    /// The optimiser.
    pub method: Method,
    /// Levenberg-Marquardt's Jacobian (ignored by Adam).
    pub jacobian: Jacobian,
    /// Iterations per image in all: `coarse_fraction` of them (rounded) split evenly over the
    /// coarse levels, the rest at the finest.
    pub iterations: i64,
    /// Pyramid levels (1 = full resolution only), at most 6.
    pub levels: i64,
    /// Share of the iterations spent at the coarse levels (0..1; ignored with one level).
    pub coarse_fraction: f64,
    /// Adam's learning rate on the increment at the start of each level.
    pub lr: f64,
    /// The learning rate at the end of each level (exponential decay), `0 < lr_final <= lr`.
    pub lr_final: f64,
    /// Pixels drawn per image and iteration at the finest level (all when the image has
    /// fewer).
    pub pixels: i64,
    /// Gaussian blur of the coarse levels (standard deviation in level pixels; 0: none).
    pub blur_sigma: f64,
    /// Robust penalty of the colour residuals.
    pub robust: Robust,
    /// Seed of the pixel draws.
    pub seed: u64,
    /// Draw new random pixels every iteration (else one fixed set per image and level: a
    /// deterministic objective, on which Levenberg-Marquardt's step test is consistent).
    pub resample: bool,
    /// Stopping rule: translation update below this (NeRF-world units) ...
    pub tol_t: f64,
    /// ... and rotation update below this (degrees) ...
    pub tol_r_deg: f64,
    /// ... for this many consecutive iterations of the finest level.
    pub patience: i64,
    /// Most rays rendered at once (memory bound; at least one image per group).
    pub chunk: i64,
    /// Weight of the feature term (coarse levels; needs an APR), 0: off.
    pub feature_weight: f64,
    /// Render the coarse levels at full resolution and area-downsample the render like the
    /// image (else one ray per level pixel, which samples the NeRF where no training ray went
    /// and biases the coarse optimum; BENCHMARKS.md, *refinement*).
    pub supersample: bool,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            method: Method::Lm,
            jacobian: Jacobian::Image,
            iterations: 30,
            // Chosen on lego's training-split validation frames from the Exp. 4 model's
            // predictions (BENCHMARKS.md, *refinement*): 1-4 levels at 30 iterations gave
            // 0.124 / 0.054 / 0.049 / 0.058 units (1.41 / 0.50 / 0.46 / 0.63 deg); at 10
            // iterations 3 levels 0.069 / 0.87 against 0.113 / 1.44 with 2.
            levels: 3,
            coarse_fraction: 0.5,
            lr: 0.02,
            lr_final: 0.002,
            pixels: 4096,
            blur_sigma: 1.0,
            robust: Robust::Huber(0.1),
            seed: 0,
            resample: false,
            tol_t: 2e-4,
            tol_r_deg: 0.01,
            patience: 8,
            chunk: 16384,
            feature_weight: 0.0,
            supersample: true,
        }
    }
}

impl RefineConfig {
    /// Check every setting; the error names it and the accepted range.
    pub fn validate(&self) -> Result<()> {
        if self.iterations < 1 {
            return Err(config(
                "iterations",
                format!("expected >= 1, got {}", self.iterations),
            ));
        }
        if !(1..=6).contains(&self.levels) {
            return Err(config(
                "levels",
                format!("expected 1..=6, got {}", self.levels),
            ));
        }
        if !(self.coarse_fraction.is_finite() && (0.0..1.0).contains(&self.coarse_fraction)) {
            return Err(config(
                "coarse_fraction",
                format!("expected a share in [0, 1), got {}", self.coarse_fraction),
            ));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(config(
                "lr",
                format!("expected a finite value > 0, got {}", self.lr),
            ));
        }
        if !(self.lr_final.is_finite() && self.lr_final > 0.0 && self.lr_final <= self.lr) {
            return Err(config(
                "lr_final",
                format!(
                    "expected 0 < lr_final <= lr = {}, got {}",
                    self.lr, self.lr_final
                ),
            ));
        }
        if self.pixels < 1 {
            return Err(config(
                "pixels",
                format!("expected >= 1, got {}", self.pixels),
            ));
        }
        for (arg, v) in [
            ("blur_sigma", self.blur_sigma),
            ("tol_t", self.tol_t),
            ("tol_r_deg", self.tol_r_deg),
            ("feature_weight", self.feature_weight),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(config(
                    arg,
                    format!("expected a finite value >= 0, got {v}"),
                ));
            }
        }
        if self.blur_sigma > 8.0 {
            return Err(config(
                "blur_sigma",
                format!("expected at most 8 level pixels, got {}", self.blur_sigma),
            ));
        }
        match self.robust {
            Robust::Huber(s) | Robust::Cauchy(s) if !(s.is_finite() && s > 0.0) => {
                return Err(config(
                    "robust",
                    format!(
                        "{}: expected a finite scale > 0, got {s}",
                        self.robust.name()
                    ),
                ))
            }
            _ => {}
        }
        if self.patience < 1 {
            return Err(config(
                "patience",
                format!("expected >= 1, got {}", self.patience),
            ));
        }
        if self.chunk < 1 {
            return Err(config(
                "chunk",
                format!("expected >= 1 rays, got {}", self.chunk),
            ));
        }
        Ok(())
    }

    /// The downsampling factor and iteration count of each level, coarsest first.
    pub fn schedule(&self) -> Vec<(i64, i64)> {
        let coarse_levels = self.levels - 1;
        let coarse = if coarse_levels == 0 {
            0
        } else {
            ((self.iterations as f64 * self.coarse_fraction).round() as i64)
                .min(self.iterations - 1)
        };
        let per = if coarse_levels == 0 {
            0
        } else {
            coarse / coarse_levels
        };
        (0..self.levels)
            .map(|l| {
                let factor = 1i64 << (self.levels - 1 - l);
                let n = if l == self.levels - 1 {
                    self.iterations - per * coarse_levels
                } else {
                    per
                };
                (factor, n)
            })
            .filter(|&(_, n)| n > 0)
            .collect()
    }
}

/// What [`refine`] returns.
#[derive(Debug)]
pub struct RefineOutput {
    /// Refined poses, the layout (`[B, 3, 4]` / `[B, 4, 4]`), dtype and device of the input.
    pub c2w: Tensor,
    /// The increments `xi = [rho, omega]` `[B, 6]` (float64) with `c2w = c2w_0 . exp(xi^)`.
    pub twist: Tensor,
    /// Loss of each image at each iteration `[B, iterations]` (float64; NaN once it stopped).
    pub losses: Tensor,
    /// Iterations each image ran.
    pub iterations: Vec<i64>,
    /// Whether each image met the stopping rule.
    pub converged: Vec<bool>,
}

/// Refine the poses `c2w` (`[B, 3, 4]` or `[B, 4, 4]`, NeRF world, OpenGL axes; rotation blocks
/// must be rotations) of the query `images` (`[B, H, W, 3]`, float in `[0, 1]` or uint8; `H x
/// W` the size of `intr`) against `model`, with appearance `histograms` (`[B, bins]` or
/// `[1, bins]`; `None`: each image's own luminance histogram) and render `settings` (its
/// `seed` is ignored: refinement renders at deterministic sample positions). `apr` is needed
/// only for the feature term. See the module documentation.
#[allow(clippy::too_many_arguments)]
pub fn refine(
    model: &NerfModel,
    images: &Tensor,
    intr: &Intrinsics,
    c2w: &Tensor,
    histograms: Option<&Tensor>,
    settings: &RenderSettings,
    config_: &RefineConfig,
    apr: Option<&AprNet>,
) -> Result<RefineOutput> {
    config_.validate()?;
    if config_.feature_weight > 0.0 && apr.is_none() {
        return Err(config(
            "feature_weight",
            format!(
                "{} needs an APR for its features; none was given",
                config_.feature_weight
            ),
        ));
    }
    let device = model.device();
    let kind = model.kind();
    let (c2w0, images, hist, settings) = prepare(model, images, intr, c2w, histograms, settings)?;
    let b = c2w0.size()[0];
    if config_.method == Method::Lm {
        let (pose, lm) = refine_lm(model, &images, intr, &c2w0, &hist, &settings, config_)?;
        let twist = se3::se3_log(&se3::se3_compose(&se3::se3_inverse(&c2w0)?, &pose)?)?;
        return finish(c2w, &pose, &twist, lm, kind, device);
    }
    let feat_target = match (apr, config_.feature_weight > 0.0) {
        (Some(net), true) => Some(tch::no_grad(|| net.features(&images, false))?),
        _ => None,
    };

    let total = config_.iterations as usize;
    let mut twist = Tensor::f_zeros([b, 6], (kind, device))?;
    let mut losses = vec![vec![f64::NAN; total]; b as usize];
    let mut ran = vec![0i64; b as usize];
    let mut converged = vec![false; b as usize];
    let mut active: Vec<bool> = vec![true; b as usize];
    let mut quiet = vec![0i64; b as usize];
    let mut it_global = 0usize;
    let schedule = config_.schedule();
    let last_level = schedule.len() - 1;

    for (level, &(factor, n_iter)) in schedule.iter().enumerate() {
        let finest = factor == 1;
        let (lk, target) = level_target(&images, intr, factor, config_.blur_sigma)?;
        let LevelRays {
            full,
            up,
            per_image,
        } = level_rays(config_, intr, &lk, factor);
        let group = (config_.chunk / per_image.max(1)).max(1);
        let mut m = Tensor::f_zeros([b, 6], (kind, device))?;
        let mut v = Tensor::f_zeros([b, 6], (kind, device))?;
        for it in 0..n_iter {
            let idx: Vec<i64> = (0..b).filter(|&i| active[i as usize]).collect();
            if idx.is_empty() {
                break;
            }
            let frac = if n_iter > 1 {
                it as f64 / (n_iter - 1) as f64
            } else {
                1.0
            };
            let lr = config_.lr * (config_.lr_final / config_.lr).powf(frac);
            let leaf = twist.detach().f_set_requires_grad(true)?;
            let mut grad = Tensor::f_zeros([b, 6], (kind, device))?;
            let mut step_ok = vec![false; b as usize];
            for chunk in idx.chunks(group as usize) {
                let sel = Tensor::from_slice(chunk).f_to_device(device)?;
                let xi = leaf.f_index_select(0, &sel)?;
                let level_ref = Level {
                    intr: &lk,
                    up,
                    target: &target,
                    full,
                    finest,
                    seeds: chunk
                        .iter()
                        .map(|&i| stream(config_.seed, level as u64, draw(config_, it), i as u64))
                        .collect(),
                };
                let ft = match (apr, feat_target.as_ref()) {
                    (Some(net), Some(f)) => Some((net, f, intr)),
                    _ => None,
                };
                let per_loss = group_loss(
                    model, &c2w0, &xi, &sel, &hist, &level_ref, &settings, config_, ft,
                )?;
                // One backward per group: the group's images are independent.
                let sum = per_loss.f_sum(kind)?;
                let g = Tensor::f_run_backward(&[&sum], &[&leaf], false, false)?
                    .into_iter()
                    .next()
                    .ok_or_else(|| config("twist", "autograd returned no gradient".into()))?;
                let vals = host(&per_loss)?;
                let g_rows = g.f_index_select(0, &sel)?;
                let finite_rows = host(
                    &g_rows
                        .f_isfinite()?
                        .f_all_dim(1, false)?
                        .f_to_kind(Kind::Double)?,
                )?;
                grad = grad.f_index_copy(0, &sel, &g_rows.f_nan_to_num(0.0, 0.0, 0.0)?)?;
                for (j, &i) in chunk.iter().enumerate() {
                    let iu = i as usize;
                    losses[iu][it_global] = vals[j];
                    ran[iu] += 1;
                    if vals[j].is_finite() && finite_rows[j] > 0.5 {
                        step_ok[iu] = true;
                    } else {
                        active[iu] = false; // stops where it was, not converged
                    }
                }
            }
            // Adam on the increments of the images that took a step (the others keep their
            // state: they are done).
            let mask_v: Vec<f64> = step_ok
                .iter()
                .map(|&ok| if ok { 1.0 } else { 0.0 })
                .collect();
            let mask = Tensor::from_slice(&mask_v)
                .f_to_kind(kind)?
                .f_to_device(device)?
                .f_unsqueeze(1)?;
            let t = (it + 1) as i32;
            let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
            let m_new = m.f_mul_scalar(b1)?.f_add(&grad.f_mul_scalar(1.0 - b1)?)?;
            let v_new = v
                .f_mul_scalar(b2)?
                .f_add(&grad.f_square()?.f_mul_scalar(1.0 - b2)?)?;
            let mhat = m_new.f_div_scalar(1.0 - b1.powi(t))?;
            let vhat = v_new.f_div_scalar(1.0 - b2.powi(t))?;
            let step = mhat
                .f_div(&vhat.f_sqrt()?.f_add_scalar(eps)?)?
                .f_mul_scalar(-lr)?
                .f_mul(&mask)?;
            let keep = mask.f_neg()?.f_add_scalar(1.0)?;
            m = m_new.f_mul(&mask)?.f_add(&m.f_mul(&keep)?)?;
            v = v_new.f_mul(&mask)?.f_add(&v.f_mul(&keep)?)?;
            twist = twist.f_add(&step)?.detach();
            if level == last_level && finest {
                let s = host(&step)?;
                for (iu, ok) in step_ok.iter().enumerate() {
                    if !ok {
                        continue;
                    }
                    let r = &s[6 * iu..6 * iu + 6];
                    let st = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
                    let sr = (r[3] * r[3] + r[4] * r[4] + r[5] * r[5])
                        .sqrt()
                        .to_degrees();
                    quiet[iu] = if st < config_.tol_t && sr < config_.tol_r_deg {
                        quiet[iu] + 1
                    } else {
                        0
                    };
                    if quiet[iu] >= config_.patience {
                        converged[iu] = true;
                        active[iu] = false;
                    }
                }
            }
            it_global += 1;
        }
        // Iterations a level skipped because every image had stopped still count.
        it_global = schedule[..=level].iter().map(|&(_, n)| n as usize).sum();
    }

    let refined = c2w0.f_matmul(&se3::se3_exp(&twist)?)?; // [B, 3, 4]
    let trace = Trace {
        losses,
        ran,
        converged,
        total,
    };
    finish(c2w, &refined, &twist, trace, kind, device)
}

/// Per-image bookkeeping of a run.
struct Trace {
    losses: Vec<Vec<f64>>,
    ran: Vec<i64>,
    converged: Vec<bool>,
    total: usize,
}

/// The output in the caller's layout, dtype and device.
fn finish(
    c2w: &Tensor,
    refined: &Tensor,
    twist: &Tensor,
    trace: Trace,
    kind: Kind,
    device: Device,
) -> Result<RefineOutput> {
    let b = refined.size()[0];
    let out = if c2w.size()[1] == 4 {
        let bottom = c2w
            .f_narrow(1, 3, 1)?
            .f_to_device(device)?
            .f_to_kind(kind)?;
        Tensor::f_cat(&[refined.shallow_clone(), bottom], 1)?
    } else {
        refined.shallow_clone()
    };
    let flat: Vec<f64> = trace.losses.concat();
    Ok(RefineOutput {
        c2w: out.f_to_kind(c2w.f_kind()?)?.f_to_device(c2w.device())?,
        twist: twist.f_to_kind(Kind::Double)?.f_to_device(Device::Cpu)?,
        losses: Tensor::from_slice(&flat).f_view([b, trace.total as i64])?,
        iterations: trace.ran,
        converged: trace.converged,
    })
}

/// One Levenberg-Marquardt evaluation of a group of `g` images at given poses: residuals
/// and, for [`Jacobian::Image`], what the image Jacobian needs.
struct Eval {
    /// Colour residuals `[g, M]` (`M = 3 P`, pixel-major).
    r: Tensor,
    /// With [`Jacobian::Image`]: pixel centres `[g, P, 2]`, image gradients `gu`, `gv`
    /// `[g, P, 3]` and surface distances `[g, P]`.
    geo: Option<(Tensor, Tensor, Tensor, Tensor)>,
}

impl Eval {
    /// Row `j` (one image) as a group of one.
    fn row(&self, j: i64) -> Result<Eval> {
        let cut = |t: &Tensor| t.f_narrow(0, j, 1);
        Ok(Eval {
            r: cut(&self.r)?,
            geo: match &self.geo {
                Some((uv, gu, gv, d)) => Some((cut(uv)?, cut(gu)?, cut(gv)?, cut(d)?)),
                None => None,
            },
        })
    }

    /// Groups of one image joined (all with or all without `geo`).
    fn join(rows: &[&Eval]) -> Result<Eval> {
        let cat = |v: Vec<&Tensor>| -> Result<Tensor> { Ok(Tensor::f_cat(&v, 0)?) };
        let geo = match rows
            .iter()
            .map(|e| e.geo.as_ref())
            .collect::<Option<Vec<_>>>()
        {
            Some(g) => Some((
                cat(g.iter().map(|x| &x.0).collect())?,
                cat(g.iter().map(|x| &x.1).collect())?,
                cat(g.iter().map(|x| &x.2).collect())?,
                cat(g.iter().map(|x| &x.3).collect())?,
            )),
            None => None,
        };
        Ok(Eval {
            r: cat(rows.iter().map(|e| &e.r).collect())?,
            geo,
        })
    }
}

/// A pyramid level as Levenberg-Marquardt evaluates it.
struct LmLevel<'a> {
    lk: Intrinsics,
    target: Tensor,
    rays: LevelRays<'a>,
    sigma: f64,
    /// The query images' gradients `[B, h, w, 3]` ([`Jacobian::Image`]).
    tgrad: Option<(Tensor, Tensor)>,
    /// The level's pixel centres `[1, h w, 2]` ([`Jacobian::Image`] on whole level images).
    grid: Option<Tensor>,
}

/// Evaluate the images `sel` of a level at `poses` `[g, 3, 4]` (pixel streams `seeds`),
/// with the image Jacobian's inputs when `geo`.
#[allow(clippy::too_many_arguments)]
fn lm_eval(
    model: &NerfModel,
    lv: &LmLevel<'_>,
    poses: &Tensor,
    sel: &Tensor,
    seeds: &[u64],
    hist: &Tensor,
    settings: &RenderSettings,
    cfg: &RefineConfig,
    geo: bool,
) -> Result<Eval> {
    let g = poses.size()[0];
    let lk = &lv.lk;
    if lv.rays.full {
        let LevelRender { blurred, dist, .. } =
            render_full(model, poses, lk, lv.rays.up, hist, sel, settings, lv.sigma)?;
        let tgt = lv.target.f_index_select(0, sel)?;
        let r = blurred.f_sub(&tgt)?.f_flatten(1, -1)?;
        let geo = match (&lv.tgrad, &lv.grid, geo) {
            (Some((tu, tv)), Some(grid), true) => {
                // ESM: the mean of the render's and the query image's gradients.
                let (ru, rv) = image_gradient(&blurred)?;
                let mean = |a: &Tensor, t: &Tensor| -> Result<Tensor> {
                    Ok(a.f_add(&t.f_index_select(0, sel)?)?
                        .f_mul_scalar(0.5)?
                        .f_reshape([g, -1, 3])?)
                };
                let uv = grid.f_expand([g, -1, 2], false)?;
                Some((uv, mean(&ru, tu)?, mean(&rv, tv)?, dist.f_reshape([g, -1])?))
            }
            _ => None,
        };
        return Ok(Eval { r, geo });
    }
    let sr = sampled_render(
        model, poses, lk, &lv.target, hist, sel, seeds, settings, cfg,
    )?;
    let geo = match (&lv.tgrad, geo) {
        (Some((tu, tv)), true) => {
            // The query image's gradient at the sampled pixels.
            let at = |t: &Tensor| -> Result<Tensor> {
                Ok(t.f_index_select(0, sel)?
                    .f_reshape([-1, 3])?
                    .f_index_select(0, &sr.lin)?
                    .f_view([g, -1, 3])?)
            };
            Some((sr.uv, at(tu)?, at(tv)?, sr.dist))
        }
        _ => None,
    };
    Ok(Eval { r: sr.r, geo })
}

/// Levenberg-Marquardt (see [`Method::Lm`]): the refined poses `[B, 3, 4]` and the trace.
fn refine_lm(
    model: &NerfModel,
    images: &Tensor,
    intr: &Intrinsics,
    c2w0: &Tensor,
    hist: &Tensor,
    settings: &RenderSettings,
    cfg: &RefineConfig,
) -> Result<(Tensor, Trace)> {
    let device = model.device();
    let kind = model.kind();
    let b = c2w0.size()[0];
    let bu = b as usize;
    let total = cfg.iterations as usize;
    let mut trace = Trace {
        losses: vec![vec![f64::NAN; total]; bu],
        ran: vec![0; bu],
        converged: vec![false; bu],
        total,
    };
    let mut pose = c2w0.shallow_clone();
    let mut active = vec![true; bu];
    let mut quiet = vec![0i64; bu];
    let schedule = cfg.schedule();
    let last_level = schedule.len() - 1;
    let image_jac = cfg.jacobian == Jacobian::Image;
    // Forward-difference steps of the Jacobian's columns: NeRF-world units, radians.
    let h = 1e-3;
    let mut it_global = 0usize;
    tch::no_grad(|| -> Result<()> {
        for (level, &(factor, n_iter)) in schedule.iter().enumerate() {
            let finest = factor == 1;
            let (lk, target) = level_target(images, intr, factor, cfg.blur_sigma)?;
            let tgrad = if image_jac {
                Some(image_gradient(&target)?)
            } else {
                None
            };
            let rays = level_rays(cfg, intr, &lk, factor);
            let grid = if image_jac && rays.full {
                Some(pixel_grid(&lk, (kind, device))?.f_reshape([1, -1, 2])?)
            } else {
                None
            };
            // Renders per image and iteration, all within `chunk` rays: 8 with differences,
            // at most 2 with the image Jacobian (the current pose when not kept, the step).
            let per_it = if image_jac { 2 } else { 8 };
            let group = (cfg.chunk / (per_it * rays.per_image).max(1)).max(1);
            let lv = LmLevel {
                lk,
                target,
                rays,
                sigma: if finest { 0.0 } else { cfg.blur_sigma },
                tgrad,
                grid,
            };
            // Image Jacobian: each image's evaluation at its current pose, kept from the
            // step that moved it there (valid while the pixels stay: not with `resample` at
            // sampled pixels).
            let keep_evals = lv.rays.full || !cfg.resample;
            let mut evals: Vec<Option<Eval>> = (0..bu).map(|_| None).collect();
            let mut lambda = vec![1e-3f64; bu];
            for it in 0..n_iter {
                let idx: Vec<i64> = (0..b).filter(|&i| active[i as usize]).collect();
                if idx.is_empty() {
                    break;
                }
                if !keep_evals {
                    evals.iter_mut().for_each(|e| *e = None);
                }
                for chunk in idx.chunks(group as usize) {
                    let g = chunk.len() as i64;
                    let sel = Tensor::from_slice(chunk).f_to_device(device)?;
                    let seeds: Vec<u64> = chunk
                        .iter()
                        .map(|&i| stream(cfg.seed, level as u64, draw(cfg, it), i as u64))
                        .collect();
                    let p0 = pose.f_index_select(0, &sel)?; // [g, 3, 4]
                    let (r0, jac) = if image_jac {
                        // Evaluate the images without a kept evaluation (the level's first
                        // iteration), together.
                        let missing: Vec<usize> = (0..chunk.len())
                            .filter(|&j| evals[chunk[j] as usize].is_none())
                            .collect();
                        if !missing.is_empty() {
                            let ids: Vec<i64> = missing.iter().map(|&j| chunk[j]).collect();
                            let msel = Tensor::from_slice(&ids).f_to_device(device)?;
                            let mseeds: Vec<u64> = missing.iter().map(|&j| seeds[j]).collect();
                            let e = lm_eval(
                                model,
                                &lv,
                                &pose.f_index_select(0, &msel)?,
                                &msel,
                                &mseeds,
                                hist,
                                settings,
                                cfg,
                                true,
                            )?;
                            for (k, &j) in missing.iter().enumerate() {
                                evals[chunk[j] as usize] = Some(e.row(k as i64)?);
                            }
                        }
                        let rows: Vec<&Eval> = chunk
                            .iter()
                            .map(|&i| evals[i as usize].as_ref().expect("evaluated above"))
                            .collect();
                        let e0 = Eval::join(&rows)?;
                        let (uv, gu, gv, dist) = e0.geo.expect("image Jacobian inputs");
                        let jac = image_jacobian(&uv, &gu, &gv, &dist, &lv.lk)?
                            .f_to_kind(Kind::Double)?;
                        (e0.r.f_to_kind(Kind::Double)?, jac)
                    } else {
                        // The 7 poses of each image: current, 6 perturbed.
                        let mut eps = vec![0.0f64; 7 * 6];
                        for k in 0..6 {
                            eps[(k + 1) * 6 + k] = h;
                        }
                        let e = Tensor::from_slice(&eps)
                            .f_to_kind(kind)?
                            .f_to_device(device)?
                            .f_view([1, 7, 6])?
                            .f_expand([g, 7, 6], false)?
                            .f_reshape([-1, 6])?;
                        let p7 = p0
                            .f_unsqueeze(1)?
                            .f_expand([g, 7, 3, 4], false)?
                            .f_reshape([-1, 3, 4])?
                            .f_matmul(&se3::se3_exp(&e)?)?;
                        let sel7 = sel
                            .f_unsqueeze(1)?
                            .f_expand([g, 7], false)?
                            .f_reshape([-1])?;
                        let seeds7: Vec<u64> = seeds.iter().flat_map(|&s| [s; 7]).collect();
                        let r7 =
                            lm_eval(model, &lv, &p7, &sel7, &seeds7, hist, settings, cfg, false)?.r;
                        let m = r7.size()[1];
                        let r7 = r7.f_view([g, 7, m])?.f_to_kind(Kind::Double)?;
                        let r0 = r7.f_select(1, 0)?; // [g, M]
                        let jac = r7
                            .f_narrow(1, 1, 6)?
                            .f_sub(&r0.f_unsqueeze(1)?)?
                            .f_div_scalar(h)?; // [g, 6, M]
                        (r0, jac)
                    };
                    let w = cfg.robust.weight(&r0)?; // [g, M]
                    let jw = jac.f_mul(&w.f_unsqueeze(1)?)?;
                    let a = jw.f_matmul(&jac.f_transpose(1, 2)?)?; // [g, 6, 6]
                    let grad = jw.f_matmul(&r0.f_unsqueeze(2)?)?; // [g, 6, 1]
                    let loss0 = host(&cfg.robust.apply(&r0)?.f_mean_dim(1, false, None)?)?;
                    let lam: Vec<f64> = chunk.iter().map(|&i| lambda[i as usize]).collect();
                    let lam_t = Tensor::from_slice(&lam)
                        .f_to_device(device)?
                        .f_view([g, 1, 1])?;
                    let diag = a.f_diagonal(0, 1, 2)?.f_diag_embed(0, 1, 2)?;
                    let eye = Tensor::f_eye(6, (Kind::Double, device))?.f_mul_scalar(1e-9)?;
                    let damped = a.f_add(&diag.f_add(&eye)?.f_mul(&lam_t)?)?;
                    let delta =
                        Tensor::f_linalg_solve(&damped, &grad.f_neg()?, true)?.f_squeeze_dim(2)?; // [g, 6]
                    let delta = delta.f_nan_to_num(0.0, 0.0, 0.0)?;
                    let cand = p0.f_matmul(&se3::se3_exp(&delta.f_to_kind(kind)?)?)?;
                    let ec = lm_eval(
                        model, &lv, &cand, &sel, &seeds, hist, settings, cfg, image_jac,
                    )?;
                    let rc = ec.r.f_to_kind(Kind::Double)?;
                    let loss_c = host(&cfg.robust.apply(&rc)?.f_mean_dim(1, false, None)?)?;
                    let d = host(&delta)?;
                    let mut accept = vec![0.0f64; chunk.len()];
                    for (j, &i) in chunk.iter().enumerate() {
                        let iu = i as usize;
                        trace.losses[iu][it_global] = loss0[j];
                        trace.ran[iu] += 1;
                        if !loss0[j].is_finite() {
                            active[iu] = false; // stops where it was, not converged
                            continue;
                        }
                        let ok = loss_c[j].is_finite() && loss_c[j] < loss0[j];
                        let dj = &d[6 * j..6 * j + 6];
                        let st = (dj[0] * dj[0] + dj[1] * dj[1] + dj[2] * dj[2]).sqrt();
                        let sr = (dj[3] * dj[3] + dj[4] * dj[4] + dj[5] * dj[5])
                            .sqrt()
                            .to_degrees();
                        if ok {
                            accept[j] = 1.0;
                            lambda[iu] = (lambda[iu] / 3.0).max(1e-7);
                            if image_jac {
                                evals[iu] = Some(ec.row(j as i64)?);
                            }
                        } else {
                            lambda[iu] = (lambda[iu] * 4.0).min(1e7);
                        }
                        if level == last_level && finest {
                            let small = !ok || (st < cfg.tol_t && sr < cfg.tol_r_deg);
                            quiet[iu] = if small { quiet[iu] + 1 } else { 0 };
                            if quiet[iu] >= cfg.patience {
                                trace.converged[iu] = true;
                                active[iu] = false;
                            }
                        }
                    }
                    let acc = Tensor::from_slice(&accept)
                        .f_to_kind(kind)?
                        .f_to_device(device)?
                        .f_view([g, 1, 1])?;
                    let keep = acc.f_neg()?.f_add_scalar(1.0)?;
                    let newp = cand.f_mul(&acc)?.f_add(&p0.f_mul(&keep)?)?;
                    pose = pose.f_index_copy(0, &sel, &newp)?;
                }
                it_global += 1;
            }
            it_global = schedule[..=level].iter().map(|&(_, n)| n as usize).sum();
        }
        Ok(())
    })?;
    Ok((pose, trace))
}

/// How a pyramid level is rendered (the same for both optimisers).
struct LevelRays<'a> {
    /// Whole images (every coarse level; the finest when `pixels` covers it), else `pixels`
    /// sampled pixels.
    full: bool,
    /// Supersampling (coarse levels with `supersample`): the full-resolution intrinsics and
    /// the level's factor.
    up: Option<(&'a Intrinsics, i64)>,
    /// Rays rendered per image and pose.
    per_image: i64,
}

/// The rendering of the level `lk`, `factor` times coarser than `intr`.
fn level_rays<'a>(
    cfg: &RefineConfig,
    intr: &'a Intrinsics,
    lk: &Intrinsics,
    factor: i64,
) -> LevelRays<'a> {
    let finest = factor == 1;
    let pixels_all = lk.height * lk.width;
    let full = !finest || cfg.pixels >= pixels_all;
    let up = (!finest && cfg.supersample).then_some((intr, factor));
    let per_image = if up.is_some() {
        intr.height * intr.width
    } else if full {
        pixels_all
    } else {
        cfg.pixels
    };
    LevelRays {
        full,
        up,
        per_image,
    }
}

/// One pyramid level as the loss sees it.
struct Level<'a> {
    intr: &'a Intrinsics,
    /// Supersampling: the full-resolution intrinsics and the level's factor.
    up: Option<(&'a Intrinsics, i64)>,
    target: &'a Tensor,
    full: bool,
    finest: bool,
    seeds: Vec<u64>,
}

/// The per-image loss `[g]` of the images `sel` at increments `xi` `[g, 6]` (differentiable
/// in `xi`).
#[allow(clippy::too_many_arguments)]
fn group_loss(
    model: &NerfModel,
    c2w0: &Tensor,
    xi: &Tensor,
    sel: &Tensor,
    hist: &Tensor,
    level: &Level<'_>,
    settings: &RenderSettings,
    cfg: &RefineConfig,
    features: Option<(&AprNet, &Tensor, &Intrinsics)>,
) -> Result<Tensor> {
    // [g, 3, 4] @ [g, 4, 4] -> [g, 3, 4]: the right increment.
    let pose = c2w0.f_index_select(0, sel)?.f_matmul(&se3::se3_exp(xi)?)?;
    if !level.full {
        let r = sampled_render(
            model,
            &pose,
            level.intr,
            level.target,
            hist,
            sel,
            &level.seeds,
            settings,
            cfg,
        )?
        .r;
        return Ok(cfg.robust.apply(&r)?.f_mean_dim(1, false, None)?);
    }
    let sigma = if level.finest { 0.0 } else { cfg.blur_sigma };
    let LevelRender {
        blurred: rgb,
        plain,
        ..
    } = render_full(
        model, &pose, level.intr, level.up, hist, sel, settings, sigma,
    )?;
    let tgt = level.target.f_index_select(0, sel)?;
    let mut l = image_loss(&rgb, &tgt, &cfg.robust)?;
    if let (Some((net, ft, intr)), false) = (features, level.finest) {
        if cfg.feature_weight > 0.0 {
            let fl = feature_loss(net, &plain, ft, sel, intr)?;
            l = l.f_add(&fl.f_mul_scalar(cfg.feature_weight)?)?;
        }
    }
    Ok(l)
}

/// The loss of whole-image level `factor` (`1`: full resolution, every pixel; `> 1`: the
/// area-downsampled level, blurred by `cfg.blur_sigma`), per image `[B]`, and its gradient
/// with respect to the increments `twist` `[B, 6]` (right increments as in [`refine`]), at
/// `c2w . exp(twist^)`, by autograd through the renderer (the importance samples' positions
/// are not differentiated: with `n_fine = 0` and no occupancy skipping the loss is smooth and
/// the gradient exact). Inputs as for [`refine`] (no feature term).
#[allow(clippy::too_many_arguments)]
pub fn loss_and_grad(
    model: &NerfModel,
    images: &Tensor,
    intr: &Intrinsics,
    c2w: &Tensor,
    twist: &Tensor,
    histograms: Option<&Tensor>,
    settings: &RenderSettings,
    cfg: &RefineConfig,
    factor: i64,
) -> Result<(Tensor, Tensor)> {
    cfg.validate()?;
    if factor < 1 {
        return Err(config("factor", format!("expected >= 1, got {factor}")));
    }
    let (c2w0, images, hist, settings) = prepare(model, images, intr, c2w, histograms, settings)?;
    let b = c2w0.size()[0];
    let ts = twist.size();
    if ts != [b, 6] {
        return Err(RenderError::Shape {
            arg: "twist".into(),
            expected: format!("shape [{b}, 6] (one per pose)"),
            got: ts,
        }
        .into());
    }
    let (lk, target) = level_target(&images, intr, factor, cfg.blur_sigma)?;
    let level = Level {
        intr: &lk,
        up: None,
        target: &target,
        full: true,
        finest: factor == 1,
        seeds: Vec::new(),
    };
    let leaf = twist
        .f_to_device(model.device())?
        .f_to_kind(model.kind())?
        .f_detach()?
        .f_set_requires_grad(true)?;
    let sel = Tensor::f_arange(b, (Kind::Int64, model.device()))?;
    let l = group_loss(
        model, &c2w0, &leaf, &sel, &hist, &level, &settings, cfg, None,
    )?;
    let g = Tensor::f_run_backward(&[&l.f_sum(model.kind())?], &[&leaf], false, false)?
        .into_iter()
        .next()
        .ok_or_else(|| config("twist", "autograd returned no gradient".into()))?;
    Ok((l.f_detach()?, g))
}

/// Validated inputs on the model's device and kind: initial poses `[B, 3, 4]`, images
/// `[B, H, W, 3]`, histograms `[B, bins]` and the render settings of refinement.
fn prepare(
    model: &NerfModel,
    images: &Tensor,
    intr: &Intrinsics,
    c2w: &Tensor,
    histograms: Option<&Tensor>,
    settings: &RenderSettings,
) -> Result<(Tensor, Tensor, Tensor, RenderSettings)> {
    settings.validate()?;
    let device = model.device();
    let kind = model.kind();
    let b = check_c2w("c2w", c2w)?;
    check_rotations(c2w)?;
    let images = query_images(images, intr, b, kind, device)?;
    let bins = model.config().histogram_bins;
    let hist = match histograms {
        Some(h) => {
            check::floating("histograms", h)?;
            let s = h.size();
            if !(s.len() == 2 && (s[0] == 1 || s[0] == b) && s[1] == bins) {
                return Err(RenderError::Shape {
                    arg: "histograms".into(),
                    expected: format!("shape [1, {bins}] or [{b}, {bins}] (one per image)"),
                    got: s,
                }
                .into());
            }
            check::finite("histograms", h, Some(0.0))?;
            h.f_to_device(device)?
                .f_to_kind(kind)?
                .f_expand([b, bins], false)?
                .f_contiguous()?
        }
        None => luminance_histogram(&images, bins)?,
    };
    let settings = RenderSettings {
        seed: None,
        transient: false,
        ..*settings
    };
    let c2w0 = c2w
        .f_to_device(device)?
        .f_to_kind(kind)?
        .f_narrow(1, 0, 3)?
        .f_contiguous()?;
    Ok((c2w0, images, hist, settings))
}

/// A tensor's values as float64 on the host.
fn host(t: &Tensor) -> Result<Vec<f64>> {
    Vec::<f64>::try_from(
        t.f_to_kind(Kind::Double)?
            .f_to_device(Device::Cpu)?
            .f_reshape([-1])?,
    )
    .map_err(AprError::Torch)
}

fn config(arg: &str, message: String) -> AprError {
    AprError::Config {
        arg: arg.into(),
        message,
    }
}

/// The draw index of an iteration: a fresh pixel set each iteration (`resample`), else one
/// fixed set per level.
fn draw(cfg: &RefineConfig, it: i64) -> u64 {
    if cfg.resample {
        it as u64
    } else {
        0
    }
}

/// The pixel stream of one image at one iteration of one level.
fn stream(seed: u64, level: u64, it: u64, image: u64) -> u64 {
    let mut h = seed ^ 0x9E37_79B9_7F4A_7C15;
    for x in [level, it, image] {
        h = (h ^ x).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h ^= h >> 31;
    }
    h
}

/// Rotation blocks must be rotations (max |R^T R - I| and |det R - 1| within 1e-3).
fn check_rotations(c2w: &Tensor) -> Result<()> {
    let rot = c2w
        .f_narrow(1, 0, 3)?
        .f_narrow(2, 0, 3)?
        .f_to_kind(Kind::Double)?;
    let flat = Vec::<f64>::try_from(rot.f_reshape([-1])?.f_to_device(Device::Cpu)?)
        .map_err(AprError::Torch)?;
    for (i, m) in flat.chunks(9).enumerate() {
        let r = nalgebra::Matrix3::from_row_slice(m);
        if !se3::host::is_rotation(&r, 1e-3) {
            return Err(RenderError::value(
                "c2w",
                format!(
                    "pose {i}: the rotation block is not a rotation (max |R^T R - I| = {:.3e}, \
                     det = {:.4}); project it onto SO(3) first",
                    (r.transpose() * r - nalgebra::Matrix3::identity())
                        .abs()
                        .max(),
                    r.determinant()
                ),
            )
            .into());
        }
    }
    Ok(())
}

/// Query images as `[B, H, W, 3]` floats of the model's kind in `[0, 1]`.
fn query_images(
    images: &Tensor,
    intr: &Intrinsics,
    b: i64,
    kind: Kind,
    device: Device,
) -> Result<Tensor> {
    let s = check::ndim("images", images, 4, "[B, H, W, 3]")?;
    if s != [b, intr.height, intr.width, 3] {
        return Err(RenderError::Shape {
            arg: "images".into(),
            expected: format!(
                "shape [{b}, {}, {}, 3] (one per pose, the size of the intrinsics)",
                intr.height, intr.width
            ),
            got: s,
        }
        .into());
    }
    let x = match images.f_kind()? {
        Kind::Uint8 => images.f_to_kind(kind)?.f_div_scalar(255.0)?,
        Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16 => {
            check::finite("images", images, None)?;
            let lo = f64::try_from(images.f_min()?).map_err(AprError::Torch)?;
            let hi = f64::try_from(images.f_max()?).map_err(AprError::Torch)?;
            if lo < -1e-3 || hi > 1.0 + 1e-3 {
                return Err(RenderError::value(
                    "images",
                    format!(
                        "expected float colours in [0, 1] (or uint8), got values in [{lo}, {hi}]{}",
                        if hi > 1.5 { "; divide by 255" } else { "" }
                    ),
                )
                .into());
            }
            images.f_to_kind(kind)?
        }
        other => {
            return Err(RenderError::value(
                "images",
                format!("expected uint8 or floating-point colours, got {other:?}"),
            )
            .into())
        }
    };
    Ok(x.f_to_device(device)?.f_contiguous()?)
}

/// The intrinsics of a level and its target `[B, h, w, 3]`: the query images area-averaged by
/// `factor` and, at coarse levels, blurred.
fn level_target(
    images: &Tensor,
    intr: &Intrinsics,
    factor: i64,
    sigma: f64,
) -> Result<(Intrinsics, Tensor)> {
    if factor == 1 {
        return Ok((*intr, images.shallow_clone()));
    }
    let lk = intr.scaled(factor as f64)?;
    let x = blur(&area_downsample(images, &lk, factor)?, sigma)?;
    Ok((lk, x.f_permute([0, 2, 3, 1])?.f_contiguous()?))
}

/// Area-downsample images `[B, H, W, C]` by `factor` to the level `lk` (`[B, C, h, w]`; the
/// rows and columns beyond `factor * h`, `factor * w` dropped, as [`Intrinsics::scaled`]
/// does). The one downsampling of both the query image and a supersampled render.
fn area_downsample(images: &Tensor, lk: &Intrinsics, factor: i64) -> Result<Tensor> {
    Ok(images
        .f_permute([0, 3, 1, 2])?
        .f_narrow(2, 0, lk.height * factor)?
        .f_narrow(3, 0, lk.width * factor)?
        .f_avg_pool2d(
            [factor, factor],
            [factor, factor],
            [0, 0],
            false,
            true,
            None,
        )?)
}

/// Separable Gaussian blur of `[B, 3, h, w]` (replicated borders); identity for `sigma = 0`.
fn blur(x: &Tensor, sigma: f64) -> Result<Tensor> {
    if sigma <= 0.0 {
        return Ok(x.shallow_clone());
    }
    let r = (2.0 * sigma).ceil() as i64;
    let w: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f64 = w.iter().sum();
    let k = Tensor::from_slice(&w.iter().map(|v| v / sum).collect::<Vec<_>>())
        .f_to_kind(x.f_kind()?)?
        .f_to_device(x.device())?;
    let n = 2 * r + 1;
    let kh = k
        .f_view([1, 1, 1, n])?
        .f_expand([3, 1, 1, n], false)?
        .f_contiguous()?;
    let kv = k
        .f_view([1, 1, n, 1])?
        .f_expand([3, 1, n, 1], false)?
        .f_contiguous()?;
    let p = x.f_replication_pad2d([r, r, r, r])?;
    let y = p.f_conv2d(&kh, None::<Tensor>, [1, 1], [0, 0], [1, 1], 3)?;
    Ok(y.f_conv2d(&kv, None::<Tensor>, [1, 1], [0, 0], [1, 1], 3)?)
}

/// The whole level image of each pose of a group, as [`render_full`] renders it.
struct LevelRender {
    /// Blurred by the level's `sigma` `[g, h, w, 3]` (what the loss compares).
    blurred: Tensor,
    /// Unblurred (for the feature term) `[g, h, w, 3]`.
    plain: Tensor,
    /// Distance of each level pixel's surface point along its unit ray `[g, h, w]` (see
    /// [`surface_distance`]).
    dist: Tensor,
}

/// Render the whole level image of each pose of a group. With `up = (full, factor)` the
/// image is rendered at the full-resolution intrinsics and area-downsampled by `factor`,
/// exactly as [`level_target`] downsamples the query image (depth and opacity too).
#[allow(clippy::too_many_arguments)]
fn render_full(
    model: &NerfModel,
    pose: &Tensor,
    lk: &Intrinsics,
    up: Option<(&Intrinsics, i64)>,
    hist: &Tensor,
    sel: &Tensor,
    settings: &RenderSettings,
    sigma: f64,
) -> Result<LevelRender> {
    let g = pose.size()[0];
    let rk = up.map_or(lk, |(full, _)| full);
    let rays = image_rays(pose, rk)?;
    let o = rays.origins.f_reshape([-1, 3])?;
    let d = rays.directions.f_reshape([-1, 3])?;
    let p = rk.height * rk.width;
    let h = hist
        .f_index_select(0, sel)?
        .f_unsqueeze(1)?
        .f_expand([g, p, hist.size()[1]], false)?
        .f_reshape([g * p, -1])?;
    let out = model.render_rays(&o, &d, &h, settings, false)?;
    let mut img = out.rgb.f_reshape([g, rk.height, rk.width, 3])?;
    // Depth and opacity ride along as two more channels of the downsampling.
    let mut geo =
        Tensor::f_stack(&[&out.depth, &out.opacity], -1)?.f_reshape([g, rk.height, rk.width, 2])?;
    if let Some((_, factor)) = up {
        img = area_downsample(&img, lk, factor)?.f_permute([0, 2, 3, 1])?;
        geo = area_downsample(&geo, lk, factor)?.f_permute([0, 2, 3, 1])?;
    }
    let blurred = if sigma > 0.0 {
        blur(&img.f_permute([0, 3, 1, 2])?, sigma)?.f_permute([0, 2, 3, 1])?
    } else {
        img.shallow_clone()
    };
    let dist = surface_distance(
        &geo.f_select(-1, 0)?.f_flatten(1, -1)?,
        &geo.f_select(-1, 1)?.f_flatten(1, -1)?,
    )?
    .f_view([g, lk.height, lk.width])?;
    Ok(LevelRender {
        blurred,
        plain: img,
        dist,
    })
}

/// The distance of each pixel's surface point along its unit ray `[g, P]`, from the render's
/// expected depth `sum_i w_i t_i` and opacity `sum_i w_i` `[g, P]`: `depth + (1 - opacity)
/// d_mean`, where `d_mean = sum depth / sum opacity` is the image's mean surface distance (an
/// empty pixel is put at it, a half-covered one half-way; `1` when the image is empty).
fn surface_distance(depth: &Tensor, opacity: &Tensor) -> Result<Tensor> {
    let num = depth.f_sum_dim_intlist(1, true, None::<Kind>)?;
    let den = opacity.f_sum_dim_intlist(1, true, None::<Kind>)?;
    let mean = num
        .f_div(&den.f_clamp_min(1e-6)?)?
        .f_where_self(&den.f_gt(1e-6)?, &den.f_ones_like()?)?;
    let empty = opacity.f_clamp(0.0, 1.0)?.f_neg()?.f_add_scalar(1.0)?;
    Ok(depth.f_add(&empty.f_mul(&mean)?)?)
}

/// Central differences `(d/du, d/dv)` of images `[g, h, w, 3]` in pixels (replicated borders:
/// one-sided halves at the edges), each `[g, h, w, 3]`.
fn image_gradient(img: &Tensor) -> Result<(Tensor, Tensor)> {
    let x = img
        .f_permute([0, 3, 1, 2])?
        .f_replication_pad2d([1, 1, 1, 1])?; // [g, 3, h+2, w+2]
    let (h, w) = (img.size()[1], img.size()[2]);
    let part = |dy: i64, dx: i64| -> Result<Tensor> {
        Ok(x.f_narrow(2, 1 + dy, h)?.f_narrow(3, 1 + dx, w)?)
    };
    let gu = part(0, 1)?.f_sub(&part(0, -1)?)?.f_mul_scalar(0.5)?;
    let gv = part(1, 0)?.f_sub(&part(-1, 0)?)?.f_mul_scalar(0.5)?;
    Ok((gu.f_permute([0, 2, 3, 1])?, gv.f_permute([0, 2, 3, 1])?))
}

/// The image Jacobian ([`Jacobian::Image`]) `[g, 6, 3 P]` of the colour residuals (laid out
/// pixel-major, channel-minor, as the residuals are) at pixel centres `uv` `[g, P, 2]` of the
/// level `lk`, with image gradients `gu`, `gv` `[g, P, 3]` and surface distances `dist`
/// `[g, P]`: `J = -grad(I) . d pi(X') / d xi` for the right increment `xi = [rho, omega]`
/// (`X' = exp(xi^)^-1 X ~ X - rho + [X]x omega` in the camera's OpenGL axes; `pi(X) = (c_x
/// + f_x X / s, c_y - f_y Y / s)`, `s = -Z`).
fn image_jacobian(
    uv: &Tensor,
    gu: &Tensor,
    gv: &Tensor,
    dist: &Tensor,
    lk: &Intrinsics,
) -> Result<Tensor> {
    let dir = camera_directions(uv, lk)?; // [g, P, 3], z = -1
    let unit = dir.f_div(
        &dir.f_square()?
            .f_sum_dim_intlist(-1, true, None)?
            .f_sqrt()?,
    )?;
    let p3 = unit.f_mul(&dist.f_unsqueeze(-1)?)?;
    let (x, y) = (p3.f_select(-1, 0)?, p3.f_select(-1, 1)?);
    // A point closer than 1e-3 units to the camera plane would blow up the flow.
    let s = p3.f_select(-1, 2)?.f_neg()?.f_clamp_min(1e-3)?;
    let z = s.f_neg()?;
    let (fx, fy) = (lk.fx, lk.fy);
    // d pi / d X: row u = (a0, 0, a2), row v = (0, b1, b2).
    let a0 = s.f_reciprocal()?.f_mul_scalar(fx)?;
    let a2 = x.f_div(&s.f_square()?)?.f_mul_scalar(fx)?;
    let b1 = s.f_reciprocal()?.f_mul_scalar(-fy)?;
    let b2 = y.f_div(&s.f_square()?)?.f_mul_scalar(-fy)?;
    let zero = s.f_zeros_like()?;
    // times [-I | [X]x], [X]x = [[0, -Z, Y], [Z, 0, -X], [-Y, X, 0]].
    let pu = Tensor::f_stack(
        &[
            a0.f_neg()?,
            zero.shallow_clone(),
            a2.f_neg()?,
            a2.f_mul(&y)?.f_neg()?,
            a2.f_mul(&x)?.f_sub(&a0.f_mul(&z)?)?,
            a0.f_mul(&y)?,
        ],
        -1,
    )?; // [g, P, 6]
    let pv = Tensor::f_stack(
        &[
            zero.shallow_clone(),
            b1.f_neg()?,
            b2.f_neg()?,
            b1.f_mul(&z)?.f_sub(&b2.f_mul(&y)?)?,
            b2.f_mul(&x)?,
            b1.f_mul(&x)?.f_neg()?,
        ],
        -1,
    )?;
    // J[p, c, k] = -(gu[p, c] pu[p, k] + gv[p, c] pv[p, k]).
    let j = gu
        .f_unsqueeze(-1)?
        .f_mul(&pu.f_unsqueeze(2)?)?
        .f_add(&gv.f_unsqueeze(-1)?.f_mul(&pv.f_unsqueeze(2)?)?)?
        .f_neg()?; // [g, P, 3, 6]
    let g = j.size()[0];
    Ok(j.f_reshape([g, -1, 6])?.f_transpose(1, 2)?)
}

/// Per-image mean robust penalty `[g]` of renders against targets `[g, h, w, 3]`.
fn image_loss(rgb: &Tensor, target: &Tensor, robust: &Robust) -> Result<Tensor> {
    let r = rgb.f_sub(target)?;
    Ok(robust
        .apply(&r)?
        .f_flatten(1, -1)?
        .f_mean_dim(1, false, None)?)
}

/// What [`sampled_render`] returns for a group of `g` images and `n` pixels each.
struct SampledRender {
    /// Colour residuals (render - image) `[g, 3 n]`.
    r: Tensor,
    /// Surface distances along the pixels' unit rays `[g, n]` ([`surface_distance`]).
    dist: Tensor,
    /// The pixels' centres `[g, n, 2]` (u, v).
    uv: Tensor,
    /// The pixels' flat indices into the group's level images `[g n]` (image-major).
    lin: Tensor,
}

/// Render `cfg.pixels` random pixels per image of a group (pixel streams `seeds`).
#[allow(clippy::too_many_arguments)]
fn sampled_render(
    model: &NerfModel,
    pose: &Tensor,
    lk: &Intrinsics,
    target: &Tensor,
    hist: &Tensor,
    sel: &Tensor,
    seeds: &[u64],
    settings: &RenderSettings,
    cfg: &RefineConfig,
) -> Result<SampledRender> {
    let g = pose.size()[0];
    let n = cfg.pixels;
    let device = pose.device();
    let kind = pose.f_kind()?;
    let mut rows = Vec::with_capacity((g * n) as usize);
    let mut cols = Vec::with_capacity((g * n) as usize);
    for &s in seeds {
        let mut rng = ChaCha8Rng::seed_from_u64(s);
        for _ in 0..n {
            rows.push(rng.gen_range(0..lk.height));
            cols.push(rng.gen_range(0..lk.width));
        }
    }
    let rows = Tensor::from_slice(&rows).f_to_device(device)?;
    let cols = Tensor::from_slice(&cols).f_to_device(device)?;
    let uv = Tensor::f_stack(&[&cols, &rows], -1)?
        .f_to_kind(kind)?
        .f_add_scalar(0.5)?
        .f_view([g, n, 2])?;
    let dirs = camera_directions(&uv, lk)?; // [g, n, 3]
    let rot = pose.f_narrow(2, 0, 3)?; // [g, 3, 3]
    let raw = dirs.f_matmul(&rot.f_transpose(1, 2)?)?; // [g, n, 3]
    let unit = raw.f_div(
        &raw.f_square()?
            .f_sum_dim_intlist(-1, true, None)?
            .f_sqrt()?,
    )?;
    let o = pose
        .f_select(2, 3)?
        .f_unsqueeze(1)?
        .f_expand([g, n, 3], false)?
        .f_reshape([-1, 3])?;
    let h = hist
        .f_index_select(0, sel)?
        .f_unsqueeze(1)?
        .f_expand([g, n, hist.size()[1]], false)?
        .f_reshape([g * n, -1])?;
    let out = model.render_rays(&o, &unit.f_reshape([-1, 3])?, &h, settings, false)?;
    let img = Tensor::f_arange(g, (Kind::Int64, device))?
        .f_unsqueeze(1)?
        .f_expand([g, n], false)?
        .f_reshape([-1])?;
    let tgt_all = target.f_index_select(0, sel)?; // [g, H, W, 3]
    let flat = tgt_all.f_reshape([-1, 3])?;
    let lin = img
        .f_mul_scalar(lk.height * lk.width)?
        .f_add(&rows.f_mul_scalar(lk.width)?)?
        .f_add(&cols)?;
    let tgt = flat.f_index_select(0, &lin)?; // [g n, 3]
    let dist = surface_distance(&out.depth.f_view([g, n])?, &out.opacity.f_view([g, n])?)?;
    Ok(SampledRender {
        r: out.rgb.f_sub(&tgt)?.f_view([g, n * 3])?,
        dist,
        uv,
        lin,
    })
}

/// `1 - cos` between the APR features of the query images and of the level renders resized to
/// the query size, mean over positions and taps `[g]`.
fn feature_loss(
    apr: &AprNet,
    render: &Tensor,
    target: &Tensor,
    sel: &Tensor,
    intr: &Intrinsics,
) -> Result<Tensor> {
    let x = render
        .f_permute([0, 3, 1, 2])?
        .f_upsample_bilinear2d([intr.height, intr.width], false, None, None)?
        .f_clamp(0.0, 1.0)?
        .f_permute([0, 2, 3, 1])?
        .f_contiguous()?;
    let f = apr.features(&x, false)?; // [g, 3, C, h, w]
    let t = target.f_index_select(0, sel)?;
    let cos = Tensor::f_cosine_similarity(&f, &t, 2, 1e-8)?; // [g, 3, h, w]
    Ok(cos
        .f_flatten(1, -1)?
        .f_mean_dim(1, false, None)?
        .f_neg()?
        .f_add_scalar(1.0)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nerf::NerfHConfig;

    fn small() -> NerfHConfig {
        NerfHConfig {
            width: 32,
            depth: 3,
            skip: 1,
            pos_freqs: 4,
            dir_freqs: 2,
            appearance_dim: 4,
            transient: false,
            pose_feature_dim: 8,
            ..NerfHConfig::default()
        }
    }

    fn settings() -> RenderSettings {
        RenderSettings {
            near: 0.5,
            far: 3.0,
            n_coarse: 16,
            n_fine: 16,
            background: Some(1.0),
            ..Default::default()
        }
    }

    /// A random field with its weights scaled up: dense, sharp, solid-looking structures
    /// (the plain initialisation is a faint fog whose look hardly changes with translation).
    fn model(kind: Kind) -> NerfModel {
        tch::manual_seed(7);
        let mut m = NerfModel::new(small(), kind, Device::Cpu).expect("model");
        let all: Vec<(String, Tensor)> = [
            crate::model::Group::Color,
            crate::model::Group::Pose,
            crate::model::Group::State,
        ]
        .into_iter()
        .flat_map(|g| m.variables(g))
        .collect();
        let scaled: Vec<(String, Tensor)> = all
            .into_iter()
            .map(|(n, t)| {
                let f =
                    if n.ends_with("weight") && !n.starts_with("pose") && !n.starts_with("decoder")
                    {
                        WEIGHT_SCALE
                    } else {
                        1.0
                    };
                (n, t.detach() * f)
            })
            .collect();
        m.load_variables(&scaled).expect("load");
        m
    }

    const WEIGHT_SCALE: f64 = 2.0;

    /// Camera at z = 1.5 looking down -z (OpenGL), `[1, 3, 4]`.
    fn pose(kind: Kind) -> Tensor {
        let p = Tensor::eye(4, (kind, Device::Cpu))
            .narrow(0, 0, 3)
            .unsqueeze(0);
        let _ = p.narrow(2, 3, 1).narrow(1, 2, 1).fill_(1.5);
        p.contiguous()
    }

    fn intr() -> Intrinsics {
        // A wide field of view (90 deg): parallax tells rotation from translation.
        Intrinsics::new(12.0, 12.0, 12.0, 9.0, 24, 18).expect("k")
    }

    fn hist(kind: Kind) -> Tensor {
        Tensor::full([1, 10], 0.1, (kind, Device::Cpu))
    }

    /// The model's own render at `c2w` `[1, 3, 4]` as the query image `[1, H, W, 3]`.
    fn target(m: &NerfModel, c2w: &Tensor) -> Tensor {
        m.render_image(c2w, &intr(), &hist(m.kind()), &settings(), 4096)
            .expect("render")
            .rgb
            .unsqueeze(0)
    }

    fn perturbed(c2w: &Tensor, xi: [f64; 6]) -> Tensor {
        let t = Tensor::from_slice(&xi).to_kind(c2w.kind()).view([1, 6]);
        c2w.matmul(&se3::se3_exp(&t).expect("exp"))
    }

    fn errors(a: &Tensor, b: &Tensor) -> (f64, f64) {
        let d = a.to_kind(Kind::Double);
        let e = b.to_kind(Kind::Double);
        let t = f64::try_from(
            (d.select(2, 3) - e.select(2, 3))
                .square()
                .sum(Kind::Double)
                .sqrt(),
        )
        .expect("t");
        let ra = d.narrow(2, 0, 3).get(0);
        let rb = e.narrow(2, 0, 3).get(0);
        let tr = f64::try_from(ra.transpose(0, 1).matmul(&rb).trace()).expect("tr");
        (t, ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees())
    }

    #[test]
    fn gradient_matches_central_differences() {
        let m = model(Kind::Double);
        let p = pose(Kind::Double);
        let img = target(&m, &p);
        // Coarse samples only: importance samples move with the pose but are not
        // differentiated (as in NeRF), which central differences would see.
        let settings = || RenderSettings {
            n_fine: 0,
            ..settings()
        };
        let std = f64::try_from(img.std(false)).expect("std");
        assert!(
            std > 0.01,
            "the test scene is too flat to test with (std {std})"
        );
        let c0 = perturbed(&p, [0.01, -0.02, 0.015, 0.02, -0.01, 0.015]);
        let twist = Tensor::from_slice(&[0.003, 0.002, -0.001, -0.002, 0.004, 0.001]).view([1, 6]);
        for (robust, factor) in [(Robust::L2, 1), (Robust::Huber(0.05), 1), (Robust::L2, 2)] {
            let cfg = RefineConfig {
                robust,
                ..Default::default()
            };
            let (l, g) = loss_and_grad(
                &m,
                &img,
                &intr(),
                &c0,
                &twist,
                None,
                &settings(),
                &cfg,
                factor,
            )
            .expect("loss");
            assert!(f64::try_from(l.sum(Kind::Double)).expect("l") > 0.0);
            let h = 1e-6;
            for k in 0..6 {
                let mut plus = vec![0.0; 6];
                plus[k] = h;
                let dp = Tensor::from_slice(&plus).view([1, 6]);
                let f = |t: &Tensor| {
                    let (l, _) =
                        loss_and_grad(&m, &img, &intr(), &c0, t, None, &settings(), &cfg, factor)
                            .expect("fd");
                    f64::try_from(l.sum(Kind::Double)).expect("f")
                };
                let fd = (f(&(&twist + &dp)) - f(&(&twist - &dp))) / (2.0 * h);
                let an = f64::try_from(g.get(0).get(k as i64)).expect("g");
                let scale = fd.abs().max(an.abs()).max(1e-9);
                assert!(
                    (fd - an).abs() / scale < 1e-3,
                    "{robust:?} factor {factor} coordinate {k}: autograd {an} vs central \
                     differences {fd}"
                );
            }
        }
    }

    #[test]
    fn the_schedule_gives_the_coarse_levels_their_share() {
        let with = |iterations, levels, coarse_fraction| {
            RefineConfig {
                iterations,
                levels,
                coarse_fraction,
                ..Default::default()
            }
            .schedule()
        };
        assert_eq!(with(30, 2, 0.25), vec![(2, 8), (1, 22)]);
        assert_eq!(with(30, 3, 0.5), vec![(4, 7), (2, 7), (1, 16)]);
        assert_eq!(with(30, 1, 0.25), vec![(1, 30)]);
        assert_eq!(with(30, 2, 0.0), vec![(1, 30)]);
        // The finest level always runs at least once.
        assert_eq!(with(1, 2, 0.9), vec![(1, 1)]);
        for bad in [-0.1, 1.0, f64::NAN] {
            let cfg = RefineConfig {
                coarse_fraction: bad,
                ..Default::default()
            };
            let msg = cfg.validate().expect_err("bad share").to_string();
            assert!(msg.contains("coarse_fraction"), "{msg}");
        }
    }

    /// The model, the true pose, its render as the query and a perturbed start with its
    /// errors (translation, degrees): the recovery tests' set-up.
    fn own_render_and_start() -> (NerfModel, Tensor, Tensor, Tensor, (f64, f64)) {
        let m = model(Kind::Float);
        let p = pose(Kind::Float);
        let img = target(&m, &p);
        let init = perturbed(&p, [0.02, -0.015, 0.015, 0.01, -0.015, 0.01]);
        let e = errors(&init, &p);
        (m, p, img, init, e)
    }

    /// Refine the perturbed start of [`own_render_and_start`] twice with `cfg`: within
    /// `bound` times the start's errors in translation and rotation, the poses bit-identical.
    fn recover_twice(cfg: &RefineConfig, bound: f64) -> (RefineOutput, RefineOutput) {
        let (m, p, img, init, (t0, r0)) = own_render_and_start();
        let run =
            || refine(&m, &img, &intr(), &init, None, &settings(), cfg, None).expect("refine");
        let a = run();
        let (t1, r1) = errors(&a.c2w, &p);
        assert!(
            t1 < bound * t0 && r1 < bound * r0,
            "from {t0:.4} / {r0:.3} deg to {t1:.4} / {r1:.3} deg"
        );
        let b = run();
        assert!(a.c2w.equal(&b.c2w));
        (a, b)
    }

    #[test]
    fn recovers_the_pose_of_its_own_render_and_is_deterministic() {
        // Random pixels drawn afresh each iteration (so that the seed matters), half of the
        // budget at the coarse level; the Python twin covers the default schedule. The
        // Jacobian by differences: this random field is a fog, not the surfaces the image
        // Jacobian assumes (see the next test).
        let cfg = RefineConfig {
            iterations: 30,
            levels: 2,
            coarse_fraction: 0.5,
            pixels: 300,
            resample: true,
            seed: 3,
            jacobian: Jacobian::Differences,
            ..Default::default()
        };
        let (a, b) = recover_twice(&cfg, 0.1);
        let (m, _, img, init, _) = own_render_and_start();
        assert_eq!(a.c2w.size(), vec![1, 3, 4]);
        assert_eq!(a.losses.size(), vec![1, 30]);
        assert_eq!(
            a.iterations.iter().sum::<i64>(),
            a.losses.isfinite().sum(Kind::Int64).int64_value(&[])
        );
        // Bit-identical for the same seed (poses: recover_twice), different for another.
        assert!(a
            .losses
            .nan_to_num(-1.0, None, None)
            .equal(&b.losses.nan_to_num(-1.0, None, None)));
        assert_eq!(a.converged, b.converged);
        let c = refine(
            &m,
            &img,
            &intr(),
            &init,
            None,
            &settings(),
            &RefineConfig { seed: 4, ..cfg },
            None,
        )
        .expect("c");
        assert!(!a.c2w.equal(&c.c2w));
        // A 4x4 input comes back 4x4 with its last row.
        let h = Tensor::cat(
            &[
                init.shallow_clone(),
                Tensor::from_slice(&[0.0f32, 0.0, 0.0, 1.0]).view([1, 1, 4]),
            ],
            1,
        );
        let d = refine(
            &m,
            &img,
            &intr(),
            &h,
            None,
            &settings(),
            &RefineConfig {
                iterations: 2,
                ..cfg
            },
            None,
        )
        .expect("4x4");
        assert_eq!(d.c2w.size(), vec![1, 4, 4]);
        assert_eq!(f64::try_from(d.c2w.get(0).get(3).get(3)).expect("w"), 1.0);
    }

    #[test]
    fn a_supersampled_coarse_level_scores_the_true_pose_of_a_render_zero() {
        // The query is the NeRF's own full-resolution render: downsampling the full-resolution
        // render (supersample) reproduces the level target exactly, one ray per level pixel
        // does not (it samples the field between the full-resolution rays).
        let m = model(Kind::Double);
        let p = pose(Kind::Double);
        let img = target(&m, &p);
        let first_loss = |supersample: bool| {
            let cfg = RefineConfig {
                iterations: 2,
                levels: 2,
                coarse_fraction: 0.5,
                supersample,
                ..Default::default()
            };
            // The histogram the target was rendered with (not the image's own).
            let h = hist(Kind::Double);
            let out =
                refine(&m, &img, &intr(), &p, Some(&h), &settings(), &cfg, None).expect("refine");
            out.losses.double_value(&[0, 0])
        };
        let (sup, single) = (first_loss(true), first_loss(false));
        assert!(sup < 1e-20, "supersampled loss at the truth {sup:e}");
        // (measured 1.2e-6: the single-ray level is biased at the truth)
        assert!(single > 1e-8, "single-ray loss at the truth {single:e}");
    }

    #[test]
    fn a_stopping_rule_that_fires_at_once_stops_every_image() {
        let m = model(Kind::Float);
        let p = pose(Kind::Float);
        let img = target(&m, &p);
        let cfg = RefineConfig {
            iterations: 20,
            levels: 1,
            tol_t: 10.0,
            tol_r_deg: 1e3,
            patience: 3,
            ..Default::default()
        };
        let two = Tensor::cat(&[&p, &p], 0);
        let out = refine(
            &m,
            &Tensor::cat(&[&img, &img], 0),
            &intr(),
            &two,
            None,
            &settings(),
            &cfg,
            None,
        )
        .expect("refine");
        assert_eq!(out.iterations, vec![3, 3]);
        assert_eq!(out.converged, vec![true, true]);
        assert!(f64::try_from(out.losses.get(0).get(3))
            .expect("nan")
            .is_nan());
    }

    #[test]
    fn bad_inputs_are_named_errors() {
        let m = model(Kind::Float);
        let p = pose(Kind::Float);
        let img = target(&m, &p);
        let cfg = RefineConfig {
            iterations: 1,
            ..Default::default()
        };
        let err = |images: &Tensor, c2w: &Tensor, cfg: &RefineConfig| {
            refine(&m, images, &intr(), c2w, None, &settings(), cfg, None)
                .expect_err("should fail")
                .to_string()
        };
        let scaled = &p * 2.0;
        assert!(err(&img, &scaled, &cfg).contains("not a rotation"));
        let small = img.narrow(1, 0, 6);
        assert!(err(&small, &p, &cfg).contains("images"));
        let nan = img.copy();
        let _ = nan.get(0).get(0).get(0).fill_(f64::NAN);
        assert!(err(&nan, &p, &cfg).contains("images"));
        assert!(err(&(&img * 255.0), &p, &cfg).contains("divide by 255"));
        let bad_p = p.copy();
        let _ = bad_p.get(0).get(0).get(3).fill_(f64::NAN);
        assert!(err(&img, &bad_p, &cfg).contains("c2w"));
        for (bad, what) in [
            (
                RefineConfig {
                    iterations: 0,
                    ..cfg
                },
                "iterations",
            ),
            (RefineConfig { levels: 9, ..cfg }, "levels"),
            (
                RefineConfig {
                    lr_final: 1.0,
                    ..cfg
                },
                "lr_final",
            ),
            (
                RefineConfig {
                    robust: Robust::Huber(0.0),
                    ..cfg
                },
                "robust",
            ),
            (
                RefineConfig {
                    feature_weight: 1.0,
                    ..cfg
                },
                "feature_weight",
            ),
        ] {
            let e = err(&img, &p, &bad);
            assert!(e.contains(what), "{what}: {e}");
        }
        // uint8 images are accepted (divided by 255).
        let u8 = (&img * 255.0).round().to_kind(Kind::Uint8);
        refine(&m, &u8, &intr(), &p, None, &settings(), &cfg, None).expect("uint8");
    }

    #[test]
    fn the_image_jacobian_recovers_the_pose_of_its_own_render_and_is_deterministic() {
        // The random field is a fog with sharp structures rather than surfaces, so the
        // image Jacobian's flow (from the render's expected depth) is only approximate here:
        // at full resolution it still brings the pose within a fifth of its start (on lego
        // it beats the differences, BENCHMARKS.md, *refinement*).
        let cfg = RefineConfig {
            iterations: 30,
            levels: 1,
            jacobian: Jacobian::Image,
            ..Default::default()
        };
        let (a, b) = recover_twice(&cfg, 0.2);
        assert_eq!(a.iterations, b.iterations);
    }

    #[test]
    fn the_image_jacobian_is_the_flow_of_projected_points() {
        // Independent reference: project fixed 3D points into the camera moved by a small
        // right increment along each axis (se3_exp, explicit inverse and pinhole
        // projection) and difference the pixel positions. With a unit gradient in u (v) of
        // channel 0, that channel's Jacobian row is minus the u (v) flow.
        let k = Intrinsics::new(30.0, 25.0, 12.0, 9.0, 24, 18).expect("k");
        let uv =
            Tensor::from_slice(&[3.5f64, 2.5, 20.5, 15.5, 12.0, 9.0, 7.5, 13.5]).view([1, 4, 2]);
        let dist = Tensor::from_slice(&[1.5f64, 0.7, 2.0, 3.1]).view([1, 4]);
        let dir = camera_directions(&uv, &k).expect("dirs");
        let unit = &dir / dir.square().sum_dim_intlist(-1, true, Kind::Double).sqrt();
        let x = &unit * dist.unsqueeze(-1); // [1, 4, 3] camera frame
        let project = |pts: &Tensor| -> Tensor {
            let s = -pts.select(-1, 2);
            let u = pts.select(-1, 0) / &s * k.fx + k.cx;
            let v = -(pts.select(-1, 1) / &s) * k.fy + k.cy;
            Tensor::stack(&[u, v], -1)
        };
        let base = project(&x);
        let one = Tensor::zeros([1, 4, 3], (Kind::Double, Device::Cpu));
        let _ = one.narrow(2, 0, 1).fill_(1.0);
        let zero = Tensor::zeros([1, 4, 3], (Kind::Double, Device::Cpu));
        let ju = image_jacobian(&uv, &one, &zero, &dist, &k).expect("ju"); // [1, 6, 12]
        let jv = image_jacobian(&uv, &zero, &one, &dist, &k).expect("jv");
        let h = 1e-6;
        for axis in 0..6 {
            let mut xi = [0.0f64; 6];
            xi[axis] = h;
            let e = se3::se3_exp(&Tensor::from_slice(&xi).view([1, 6])).expect("exp");
            let inv = se3::se3_inverse(&e).expect("inv"); // [1, 3, 4]
            let moved =
                x.matmul(&inv.narrow(2, 0, 3).transpose(1, 2)) + inv.select(2, 3).unsqueeze(1);
            let flow = (project(&moved) - &base) / h; // [1, 4, 2]
            for p in 0..4 {
                let want_u = -f64::try_from(flow.get(0).get(p).get(0)).expect("u");
                let want_v = -f64::try_from(flow.get(0).get(p).get(1)).expect("v");
                let got_u = f64::try_from(ju.get(0).get(axis as i64).get(3 * p)).expect("ju");
                let got_v = f64::try_from(jv.get(0).get(axis as i64).get(3 * p)).expect("jv");
                for (got, want) in [(got_u, want_u), (got_v, want_v)] {
                    assert!(
                        (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                        "axis {axis} pixel {p}: {got} against {want}"
                    );
                }
                // The other channels have no gradient, so no Jacobian.
                let other = f64::try_from(ju.get(0).get(axis as i64).get(3 * p + 1)).expect("c1");
                assert_eq!(other, 0.0);
            }
        }
    }

    #[test]
    fn surface_distances_and_image_gradients() {
        // Opaque pixels keep their depth, empty ones take the image's mean surface depth,
        // half-covered ones half of it on top of theirs.
        let depth = Tensor::from_slice(&[2.0f64, 4.0, 0.0, 1.5]).view([1, 4]);
        let opacity = Tensor::from_slice(&[1.0f64, 1.0, 0.0, 0.5]).view([1, 4]);
        let d = surface_distance(&depth, &opacity).expect("dist");
        let mean = 7.5 / 2.5;
        let want = [2.0, 4.0, mean, 1.5 + 0.5 * mean];
        for (i, w) in want.iter().enumerate() {
            let got = f64::try_from(d.get(0).get(i as i64)).expect("d");
            assert!((got - w).abs() < 1e-12, "{i}: {got} against {w}");
        }
        // An empty image: every pixel at distance 1.
        let z = Tensor::zeros([1, 3], (Kind::Double, Device::Cpu));
        let d = surface_distance(&z, &z).expect("empty");
        assert!(d.allclose(&z.ones_like(), 0.0, 0.0, false));
        // A ramp 0.1 u + 0.2 v: those slopes inside, half of them at the edges.
        let u = Tensor::arange(5, (Kind::Double, Device::Cpu)).view([1, 1, 5, 1]);
        let v = Tensor::arange(4, (Kind::Double, Device::Cpu)).view([1, 4, 1, 1]);
        let img = (u * 0.1 + v * 0.2).expand([1, 4, 5, 3], false).contiguous();
        let (gu, gv) = image_gradient(&img).expect("grad");
        let at =
            |t: &Tensor, r: i64, c: i64| f64::try_from(t.get(0).get(r).get(c).get(1)).expect("g");
        assert!((at(&gu, 1, 2) - 0.1).abs() < 1e-12 && (at(&gv, 1, 2) - 0.2).abs() < 1e-12);
        assert!((at(&gu, 1, 0) - 0.05).abs() < 1e-12 && (at(&gv, 0, 2) - 0.1).abs() < 1e-12);
    }
}
