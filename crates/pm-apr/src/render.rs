//! Rendering rays through NeRF-H / NeRF-P fields with the `pm-render` samplers and
//! compositing: coarse samples, hierarchical fine samples, colour, depth and opacity from the
//! static branch (the transient branch explains training-image clutter and is left out of
//! renders, as in NeRF-W), and the PoseMap features composited with the fine static weights,
//! **detached** by default (NeRF-P's stage 2: the pose branch's loss does not move the
//! geometry); L_posemap renders with `detach_weights = false` so that the gradient with respect
//! to the camera pose includes the weights' dependence on it (the fields are frozen then).
//!
//! Everything is tch ops, so gradients flow to the field's parameters and, through the rays, to
//! the camera pose (L_posemap).

use crate::hashgrid::{HashField, OccupancyGrid};
use crate::nerf::{NerfH, PoseBranch, TransientOutput, BETA_MIN};
use crate::{AprError, Result};
use pm_render::composite::{composite, CompositeOptions};
use pm_render::sampling::{self, NERFW_LAST_DELTA};
use tch::{Kind, Tensor};

/// Sampling and compositing settings of a render.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderSettings {
    /// Near bound along unit rays (NeRF world units).
    pub near: f64,
    /// Far bound.
    pub far: f64,
    /// Stratified coarse samples per ray.
    pub n_coarse: i64,
    /// Importance (fine) samples per ray, added to the coarse ones.
    pub n_fine: i64,
    /// Seed of the stratified jitter and the importance draws (`None`: deterministic midpoints
    /// and quantiles, for evaluation).
    pub seed: Option<u64>,
    /// Background grey level blended in with the leftover transmittance (`None`: black).
    pub background: Option<f64>,
    /// Length of the last interval of each ray.
    pub last_delta: f64,
    /// Composite the pose features with detached weights (no gradient through the density).
    pub detach_weights: bool,
    /// Also composite the fine field's transient branch (NeRF-W training renders; the field
    /// must have one).
    pub transient: bool,
    /// Hash field only: uniform ray-marching steps between near and far (0: `n_coarse +
    /// n_fine`); only steps in occupied cells are evaluated.
    pub march_steps: i64,
    /// Hash field only: early ray termination, a ray stops once its transmittance falls below
    /// this (0: never).
    pub min_transmittance: f64,
    /// Index of the first ray in the `seed`'s stream: rays `first_ray..` of a batch get the
    /// jitter they get when the whole batch is rendered at once (a rank's share of a batch in
    /// distributed training). 0 for a whole batch.
    pub first_ray: u64,
    /// Hash field only: evaluate and composite the colour branch (`false`: `rgb` holds the
    /// background alone; PoseMap renders, which read only the pose features, set this).
    pub colour: bool,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self {
            near: 0.05,
            far: 2.5,
            n_coarse: 64,
            n_fine: 64,
            seed: None,
            background: None,
            last_delta: NERFW_LAST_DELTA,
            detach_weights: true,
            transient: false,
            march_steps: 0,
            min_transmittance: 1e-4,
            first_ray: 0,
            colour: true,
        }
    }
}

impl RenderSettings {
    /// Check the settings; errors name the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |arg: &str, message: String| AprError::Config {
            arg: arg.into(),
            message,
        };
        if !(self.near.is_finite() && self.near >= 0.0) {
            return Err(bad(
                "near",
                format!("expected a finite number >= 0, got {}", self.near),
            ));
        }
        if !(self.far.is_finite() && self.far > self.near) {
            return Err(bad(
                "far",
                format!(
                    "expected a finite number > near ({}), got {}",
                    self.near, self.far
                ),
            ));
        }
        if self.n_coarse < 3 {
            return Err(bad(
                "n_coarse",
                format!("expected >= 3 samples, got {}", self.n_coarse),
            ));
        }
        if self.n_fine < 0 {
            return Err(bad(
                "n_fine",
                format!("expected >= 0 samples, got {}", self.n_fine),
            ));
        }
        if let Some(b) = self.background {
            if !(0.0..=1.0).contains(&b) {
                return Err(bad(
                    "background",
                    format!("expected a grey level in [0, 1], got {b}"),
                ));
            }
        }
        if self.march_steps < 0 {
            return Err(bad(
                "march_steps",
                format!(
                    "expected >= 0 steps (0: n_coarse + n_fine), got {}",
                    self.march_steps
                ),
            ));
        }
        if !(0.0..1.0).contains(&self.min_transmittance) {
            return Err(bad(
                "min_transmittance",
                format!(
                    "expected a number in [0, 1), got {}",
                    self.min_transmittance
                ),
            ));
        }
        if !(self.last_delta.is_finite() && self.last_delta > 0.0) {
            return Err(bad(
                "last_delta",
                format!("expected a finite number > 0, got {}", self.last_delta),
            ));
        }
        Ok(())
    }

    /// Ray-marching steps of the hash field: `march_steps`, or `n_coarse + n_fine` when 0.
    pub fn steps(&self) -> i64 {
        if self.march_steps > 0 {
            self.march_steps
        } else {
            self.n_coarse + self.n_fine
        }
    }
}

/// NeRF-W's training composite of the fine samples: static and transient densities share one
/// transmittance, `T_i = exp(-sum_{j<i} (sigma_j + sigma_tau_j) delta_j)`.
#[derive(Debug)]
pub struct TransientRender {
    /// `sum_i T_i (1 - exp(-sigma_i delta_i)) c_i + sum_i T_i (1 - exp(-sigma_tau_i delta_i))
    /// c_tau_i` (+ background), `[R, 3]`: what the training pixel is compared with.
    pub rgb: Tensor,
    /// Composited uncertainty `BETA_MIN + sum_i w_tau_i (beta_i - BETA_MIN)`, `[R]`.
    pub beta: Tensor,
    /// Per-sample transient densities `[R, N]` (the sparsity penalty's input).
    pub sigma: Tensor,
}

/// What [`render_rays`] returns, per ray.
#[derive(Debug)]
pub struct RenderedRays {
    /// Fine static colour `[R, 3]`.
    pub rgb: Tensor,
    /// Coarse static colour `[R, 3]` (for the coarse network's loss).
    pub rgb_coarse: Tensor,
    /// Expected depth along the unit ray `[R]`.
    pub depth: Tensor,
    /// Accumulated opacity `[R]`.
    pub opacity: Tensor,
    /// Composited pose features `[R, C]` when a pose branch was given.
    pub pose_features: Option<Tensor>,
    /// Field evaluations made for these rays (all rays, coarse and fine passes; for the hash
    /// field only the samples in occupied cells before termination).
    pub samples: i64,
    /// The NeRF-W training composite, with [`RenderSettings::transient`].
    pub transient: Option<TransientRender>,
}

/// Render rays `origins`, `directions` (unit) `[R, 3]` through `coarse` and `fine` fields with
/// the appearance `histogram` `[1, bins]` or `[R, bins]`; with `pose`, also the PoseMap features.
pub fn render_rays(
    coarse: &NerfH,
    fine: &NerfH,
    pose: Option<&PoseBranch>,
    origins: &Tensor,
    directions: &Tensor,
    histogram: &Tensor,
    s: &RenderSettings,
) -> Result<RenderedRays> {
    s.validate()?;
    if s.transient && !fine.config().transient {
        return Err(AprError::Config {
            arg: "transient".into(),
            message: "the fine field has no transient branch (config.transient = false)".into(),
        });
    }
    let rays = pm_render::check::ndim("origins", origins, 2, "[R, 3]")?[0];
    let (near, far) = sampling::near_far_constant(rays, s.near, s.far, origins)?;
    let bg = match s.background {
        Some(v) => Some(Tensor::f_full(
            [3],
            v,
            (origins.f_kind()?, origins.device()),
        )?),
        None => None,
    };
    let t_c = sampling::stratified_at(&near, &far, s.n_coarse, false, s.seed, s.first_ray)?;
    let out_c = coarse.forward(
        &sampling::points(origins, directions, &t_c)?,
        directions,
        histogram,
    )?;
    let opts_c = CompositeOptions {
        t: Some(&t_c),
        background: bg.as_ref(),
    };
    let comp_c = composite(
        &out_c.sigma,
        &sampling::deltas(&t_c, s.last_delta)?,
        &out_c.rgb,
        &opts_c,
    )?;
    let t_f = if s.n_fine > 0 {
        sampling::importance_at(
            &t_c,
            &comp_c.weights.f_detach()?,
            s.n_fine,
            s.seed.map(|x| x ^ 0x9e37),
            s.first_ray,
        )?
    } else {
        t_c.f_detach()?
    };
    let out_f = fine.forward(
        &sampling::points(origins, directions, &t_f)?,
        directions,
        histogram,
    )?;
    let opts_f = CompositeOptions {
        t: Some(&t_f),
        background: bg.as_ref(),
    };
    let comp_f = composite(
        &out_f.sigma,
        &sampling::deltas(&t_f, s.last_delta)?,
        &out_f.rgb,
        &opts_f,
    )?;
    let transient = if s.transient {
        let tr = out_f.transient.as_ref().ok_or_else(|| AprError::Config {
            arg: "transient".into(),
            message: "the fine field returned no transient outputs".into(),
        })?;
        Some(composite_transient(
            &out_f.sigma,
            &out_f.rgb,
            tr,
            &sampling::deltas(&t_f, s.last_delta)?,
            s.background,
        )?)
    } else {
        None
    };
    let pose_features = match pose {
        Some(p) => {
            let w = if s.detach_weights {
                comp_f.weights.f_detach()?
            } else {
                comp_f.weights.shallow_clone()
            };
            Some(p.composite(&out_f.features, &w)?)
        }
        None => None,
    };
    Ok(RenderedRays {
        rgb: comp_f.values,
        rgb_coarse: comp_c.values,
        depth: comp_f.depth,
        opacity: comp_f.opacity,
        pose_features,
        transient,
        samples: rays * (2 * s.n_coarse + s.n_fine),
    })
}

/// Steps marched per pass of [`render_rays_hash`] before early termination is re-checked.
pub const MARCH_SEGMENT: i64 = 32;

/// Rays per pass of [`render_rays_hash`]; more rays are rendered in several passes and
/// joined. A segment of a pass packs at most `RAY_CHUNK * MARCH_SEGMENT` = 65536 samples, so
/// every per-sample tensor of a field evaluation stays at a few MB. Evaluated at once, the
/// ~900 000 samples of 8 renders of a 45x80 image made each `[M, width]` activation hundreds
/// of MB, far above the allocator's mmap threshold: every one was mapped, zero-filled by the
/// kernel and unmapped again.
pub const RAY_CHUNK: i64 = 2048;

/// Render rays through the hash field: `settings.steps()` uniform steps between near and far
/// (stratified jitter with `seed`), of which only those in occupied cells of `grid` are
/// evaluated, packed, in segments of [`MARCH_SEGMENT`] steps; rays whose transmittance has
/// fallen below `min_transmittance` stop. Compositing is exact over the evaluated samples
/// (skipped samples have zero density). `rgb_coarse` is the same render as `rgb` (the hash
/// field has no coarse pass). With `pose`, the PoseMap features; with `settings.transient`,
/// the NeRF-W training composite (its `sigma` `[R, steps]` holds the transient densities of
/// the evaluated samples and 0 elsewhere).
pub fn render_rays_hash(
    field: &HashField,
    grid: &OccupancyGrid,
    pose: Option<&PoseBranch>,
    origins: &Tensor,
    directions: &Tensor,
    histogram: &Tensor,
    s: &RenderSettings,
) -> Result<RenderedRays> {
    s.validate()?;
    if s.transient && !field.config().transient {
        return Err(AprError::Config {
            arg: "transient".into(),
            message: "the field has no transient branch (config.transient = false)".into(),
        });
    }
    let rays = pm_render::check::ndim("origins", origins, 2, "[R, 3]")?[0];
    let hs = histogram.size();
    let per_ray = hs.len() == 2 && hs[0] == rays && rays != 1;
    let steps = s.steps();
    let (near, far) = sampling::near_far_constant(rays, s.near, s.far, origins)?;
    // The samples' depths of every ray are drawn at once (the jitter stream does not depend
    // on how the rays are then split into passes).
    let t = sampling::stratified_at(&near, &far, steps, false, s.seed, s.first_ray)?;
    let dt = (s.far - s.near) / steps as f64;
    let deltas = sampling::deltas(&t, dt)?;
    let pass = |start: i64, len: i64| -> Result<RenderedRays> {
        let cut = |x: &Tensor| x.f_narrow(0, start, len);
        let hist = if per_ray {
            cut(histogram)?
        } else {
            histogram.shallow_clone()
        };
        let rays_in = RaysIn {
            origins: &cut(origins)?,
            directions: &cut(directions)?,
            histogram: &hist,
            per_ray,
            t: &cut(&t)?,
            deltas: &cut(&deltas)?,
        };
        march_hash(field, grid, pose, &rays_in, s)
    };
    if rays <= RAY_CHUNK {
        return pass(0, rays);
    }
    let mut parts = Vec::new();
    let mut start = 0;
    while start < rays {
        let len = RAY_CHUNK.min(rays - start);
        parts.push(pass(start, len)?);
        start += len;
    }
    concat_rendered(parts)
}

/// The rays of one pass of [`render_rays_hash`], with their sample depths and spacings.
struct RaysIn<'a> {
    origins: &'a Tensor,
    directions: &'a Tensor,
    histogram: &'a Tensor,
    per_ray: bool,
    t: &'a Tensor,
    deltas: &'a Tensor,
}

/// Passes of [`render_rays_hash`] joined along the rays.
fn concat_rendered(parts: Vec<RenderedRays>) -> Result<RenderedRays> {
    let cat = |v: Vec<&Tensor>| -> Result<Tensor> { Ok(Tensor::f_cat(&v, 0)?) };
    let all = |get: fn(&RenderedRays) -> &Tensor| cat(parts.iter().map(get).collect());
    let pose_features = match parts
        .iter()
        .map(|p| p.pose_features.as_ref())
        .collect::<Option<Vec<_>>>()
    {
        Some(v) => Some(cat(v)?),
        None => None,
    };
    let transient = match parts
        .iter()
        .map(|p| p.transient.as_ref())
        .collect::<Option<Vec<_>>>()
    {
        Some(v) => Some(TransientRender {
            rgb: cat(v.iter().map(|t| &t.rgb).collect())?,
            beta: cat(v.iter().map(|t| &t.beta).collect())?,
            sigma: cat(v.iter().map(|t| &t.sigma).collect())?,
        }),
        None => None,
    };
    Ok(RenderedRays {
        rgb: all(|p| &p.rgb)?,
        rgb_coarse: all(|p| &p.rgb_coarse)?,
        depth: all(|p| &p.depth)?,
        opacity: all(|p| &p.opacity)?,
        pose_features,
        samples: parts.iter().map(|p| p.samples).sum(),
        transient,
    })
}

/// One pass of [`render_rays_hash`] over `r`'s rays.
fn march_hash(
    field: &HashField,
    grid: &OccupancyGrid,
    pose: Option<&PoseBranch>,
    r: &RaysIn<'_>,
    s: &RenderSettings,
) -> Result<RenderedRays> {
    let (origins, directions, histogram, per_ray) =
        (r.origins, r.directions, r.histogram, r.per_ray);
    let (t, deltas) = (r.t, r.deltas);
    let rays = origins.size()[0];
    let steps = t.size()[1];
    let kind = origins.f_kind()?;
    let dev = origins.device();
    let zeros = |shape: &[i64]| Tensor::f_zeros(shape, (kind, dev));
    let mut trans = Tensor::f_ones([rays], (kind, dev))?;
    let mut trans_all = trans.shallow_clone();
    let mut rgb = zeros(&[rays, 3])?;
    let mut depth = zeros(&[rays])?;
    let mut opacity = zeros(&[rays])?;
    let mut rgb_tr = zeros(&[rays, 3])?;
    let mut beta = zeros(&[rays])?;
    let (mut sig_t, mut feats, mut wts, mut ids) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut evaluated = 0i64;
    let mut s0 = 0;
    while s0 < steps {
        let len = MARCH_SEGMENT.min(steps - s0);
        let t_seg = t.f_narrow(1, s0, len)?;
        let d_seg = deltas.f_narrow(1, s0, len)?;
        s0 += len;
        let pts = sampling::points(origins, directions, &t_seg)?; // [R, len, 3]
        let mut mask = grid.mask(&pts)?;
        if s.min_transmittance > 0.0 {
            let alive = trans.f_detach()?.f_gt(s.min_transmittance)?;
            mask = mask.f_logical_and(&alive.f_unsqueeze(1)?)?;
        }
        let nz = mask.f_nonzero()?;
        let m = nz.size()[0];
        if m == 0 {
            if s.transient {
                sig_t.push(zeros(&[rays, len])?);
            }
            continue;
        }
        evaluated += m;
        let ray = nz.f_select(1, 0)?;
        let flat = ray.f_mul_scalar(len)?.f_add(&nz.f_select(1, 1)?)?;
        let p = pts.f_reshape([-1, 3])?.f_index_select(0, &flat)?;
        let d = directions.f_index_select(0, &ray)?;
        let hist = if per_ray {
            histogram.f_index_select(0, &ray)?
        } else {
            histogram.shallow_clone()
        };
        let out = field.evaluate(&p, &d, &hist, pose.is_some(), s.colour || s.transient)?;
        let dl = d_seg.f_reshape([-1])?.f_index_select(0, &flat)?;
        let tl = t_seg.f_reshape([-1])?.f_index_select(0, &flat)?;
        let dense = |v: &Tensor| -> Result<Tensor> {
            Ok(zeros(&[rays * len])?
                .f_index_add(0, &flat, v)?
                .f_reshape([rays, len])?)
        };
        let packed =
            |v: &Tensor| -> Result<Tensor> { Ok(v.f_reshape([-1])?.f_index_select(0, &flat)?) };
        let alpha = |tau: &Tensor| -> Result<Tensor> {
            Ok(tau.f_neg()?.f_exp()?.f_neg()?.f_add_scalar(1.0)?)
        };
        let tau_s = dense(&out.sigma.f_mul(&dl)?)?;
        let excl = tau_s.f_cumsum(-1, None::<Kind>)?.f_sub(&tau_s)?;
        let w = trans
            .f_unsqueeze(1)?
            .f_mul(&excl.f_neg()?.f_exp()?)?
            .f_mul(&alpha(&tau_s)?)?;
        let wp = packed(&w)?;
        if s.colour {
            rgb = rgb.f_index_add(0, &ray, &out.rgb.f_mul(&wp.f_unsqueeze(-1)?)?)?;
        }
        depth = depth.f_index_add(0, &ray, &wp.f_mul(&tl)?)?;
        opacity = opacity.f_index_add(0, &ray, &wp)?;
        trans = trans.f_mul(
            &tau_s
                .f_sum_dim_intlist(-1, false, None::<Kind>)?
                .f_neg()?
                .f_exp()?,
        )?;
        if s.transient {
            let tr = out.transient.as_ref().ok_or_else(|| AprError::Config {
                arg: "transient".into(),
                message: "the field returned no transient outputs".into(),
            })?;
            let tau_t = dense(&tr.sigma.f_mul(&dl)?)?;
            let tau = tau_s.f_add(&tau_t)?;
            let excl = tau.f_cumsum(-1, None::<Kind>)?.f_sub(&tau)?;
            let ta = trans_all.f_unsqueeze(1)?.f_mul(&excl.f_neg()?.f_exp()?)?;
            let ws = packed(&ta.f_mul(&alpha(&tau_s)?)?)?;
            let wt = packed(&ta.f_mul(&alpha(&tau_t)?)?)?;
            rgb_tr = rgb_tr.f_index_add(
                0,
                &ray,
                &out.rgb
                    .f_mul(&ws.f_unsqueeze(-1)?)?
                    .f_add(&tr.rgb.f_mul(&wt.f_unsqueeze(-1)?)?)?,
            )?;
            beta = beta.f_index_add(0, &ray, &wt.f_mul(&tr.beta.f_sub_scalar(BETA_MIN)?)?)?;
            trans_all = trans_all.f_mul(
                &tau.f_sum_dim_intlist(-1, false, None::<Kind>)?
                    .f_neg()?
                    .f_exp()?,
            )?;
            sig_t.push(dense(&tr.sigma)?);
        }
        if pose.is_some() {
            feats.push(out.features);
            wts.push(if s.detach_weights { wp.f_detach()? } else { wp });
            ids.push(ray);
        }
    }
    if let Some(bg) = s.background {
        rgb = rgb.f_add(&trans.f_unsqueeze(1)?.f_mul_scalar(bg)?)?;
        rgb_tr = rgb_tr.f_add(&trans_all.f_unsqueeze(1)?.f_mul_scalar(bg)?)?;
    }
    let pose_features = match pose {
        Some(p) => {
            let width = field.feature_width();
            let cat = |v: &[Tensor], empty: Tensor| -> Result<Tensor> {
                Ok(if v.is_empty() {
                    empty
                } else {
                    Tensor::f_cat(v, 0)?
                })
            };
            Some(p.composite_packed(
                &cat(&feats, zeros(&[0, width])?)?,
                &cat(&wts, zeros(&[0])?)?,
                &cat(&ids, Tensor::f_zeros([0], (Kind::Int64, dev))?)?,
                rays,
            )?)
        }
        None => None,
    };
    let transient = if s.transient {
        Some(TransientRender {
            rgb: rgb_tr,
            beta: beta.f_add_scalar(BETA_MIN)?,
            sigma: Tensor::f_cat(&sig_t, 1)?,
        })
    } else {
        None
    };
    Ok(RenderedRays {
        rgb_coarse: rgb.shallow_clone(),
        rgb,
        depth,
        opacity,
        pose_features,
        transient,
        samples: evaluated,
    })
}

fn composite_transient(
    sigma: &Tensor,
    rgb: &Tensor,
    tr: &TransientOutput,
    deltas: &Tensor,
    background: Option<f64>,
) -> Result<TransientRender> {
    let tau_s = sigma.f_mul(deltas)?;
    let tau_t = tr.sigma.f_mul(deltas)?;
    let tau = tau_s.f_add(&tau_t)?;
    // Exclusive cumulative optical depth: T_i = exp(-sum_{j<i} tau_j).
    let excl = tau.f_cumsum(-1, None::<Kind>)?.f_sub(&tau)?;
    let trans = excl.f_neg()?.f_exp()?;
    let w_s = trans.f_mul(&tau_s.f_neg()?.f_exp()?.f_neg()?.f_add_scalar(1.0)?)?;
    let w_t = trans.f_mul(&tau_t.f_neg()?.f_exp()?.f_neg()?.f_add_scalar(1.0)?)?;
    let mut out = w_s
        .f_unsqueeze(-1)?
        .f_mul(rgb)?
        .f_sum_dim_intlist(1, false, None::<Kind>)?
        .f_add(&w_t.f_unsqueeze(-1)?.f_mul(&tr.rgb)?.f_sum_dim_intlist(
            1,
            false,
            None::<Kind>,
        )?)?;
    if let Some(bg) = background {
        // Leftover transmittance after the last sample.
        let total = tau.f_sum_dim_intlist(-1, true, None::<Kind>)?;
        out = out.f_add(&total.f_neg()?.f_exp()?.f_mul_scalar(bg)?)?;
    }
    let beta = w_t
        .f_mul(&tr.beta.f_sub_scalar(BETA_MIN)?)?
        .f_sum_dim_intlist(-1, false, None::<Kind>)?
        .f_add_scalar(BETA_MIN)?;
    Ok(TransientRender {
        rgb: out,
        beta,
        sigma: tr.sigma.shallow_clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nerf::NerfHConfig;
    use pm_render::camera::{posemap_rays, Intrinsics};
    use tch::{nn, Device, Kind};

    /// A small hash field with an occupancy grid of 8 cells per side and a pose branch of 8
    /// channels, and `n` random rays starting inside its box with per-ray histograms, all
    /// drawn after `tch::manual_seed(seed)`.
    struct HashScene {
        _vs: nn::VarStore,
        field: HashField,
        grid: crate::hashgrid::OccupancyGrid,
        pose: PoseBranch,
        origins: Tensor,
        dirs: Tensor,
        hist: Tensor,
    }

    fn hash_scene(seed: i64, n: i64) -> HashScene {
        use crate::hashgrid::testing::{small_field, small_hash};
        use crate::hashgrid::OccupancyGrid;
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(Device::Cpu);
        let field = HashField::new(&vs.root(), small_field(), small_hash()).expect("field");
        let grid = OccupancyGrid::new(&vs.root().sub("occ"), 8, 1.0).expect("grid");
        let pose = PoseBranch::new(&vs.root().sub("pose"), field.feature_width(), 8).expect("pose");
        let o = (Kind::Float, Device::Cpu);
        let origins = Tensor::rand([n, 3], o) * 0.4 - 0.2;
        let dirs = Tensor::randn([n, 3], o);
        let dirs = &dirs / dirs.norm_scalaropt_dim(2.0, [-1], true);
        let hist = Tensor::rand([n, 10], o);
        HashScene {
            _vs: vs,
            field,
            grid,
            pose,
            origins,
            dirs,
            hist,
        }
    }

    /// More rays than one pass are rendered in passes of [`RAY_CHUNK`] and joined: the same
    /// colours, depths, PoseMap features, transient outputs and sample count as two renders
    /// split elsewhere, jitter included (the depths are drawn for all rays at once).
    #[test]
    fn a_render_in_passes_equals_the_render_split_elsewhere() {
        let n = RAY_CHUNK + 5;
        let HashScene {
            field,
            grid,
            pose,
            origins,
            dirs,
            hist,
            ..
        } = hash_scene(5, n);
        let s = RenderSettings {
            near: 0.05,
            far: 1.5,
            march_steps: 40,
            transient: true,
            seed: Some(9),
            ..Default::default()
        };
        let all = tch::no_grad(|| {
            render_rays_hash(&field, &grid, Some(&pose), &origins, &dirs, &hist, &s)
        })
        .expect("all");
        // Reference: the same rays in two calls split at 2000, each with the slice of the
        // depths that the one call drew (a call draws its own jitter from the seed).
        let (near, far) = sampling::near_far_constant(n, s.near, s.far, &origins).expect("nf");
        let t = sampling::stratified(&near, &far, 40, false, s.seed).expect("t");
        let part = |a: i64, len: i64| {
            let rays = RaysIn {
                origins: &origins.narrow(0, a, len),
                directions: &dirs.narrow(0, a, len),
                histogram: &hist.narrow(0, a, len),
                per_ray: true,
                t: &t.narrow(0, a, len),
                deltas: &sampling::deltas(&t.narrow(0, a, len), (s.far - s.near) / 40.0)
                    .expect("deltas"),
            };
            tch::no_grad(|| march_hash(&field, &grid, Some(&pose), &rays, &s)).expect("part")
        };
        let joined = concat_rendered(vec![part(0, 2000), part(2000, n - 2000)]).expect("join");
        let same =
            |a: &Tensor, b: &Tensor| a.size() == b.size() && a.allclose(b, 1e-5, 1e-6, false);
        assert!(same(&all.rgb, &joined.rgb));
        assert!(same(&all.depth, &joined.depth));
        assert!(same(&all.opacity, &joined.opacity));
        assert!(same(
            all.pose_features.as_ref().expect("f"),
            joined.pose_features.as_ref().expect("f")
        ));
        let (ta, tj) = (all.transient.expect("ta"), joined.transient.expect("tj"));
        assert!(same(&ta.rgb, &tj.rgb) && same(&ta.beta, &tj.beta) && same(&ta.sigma, &tj.sigma));
        assert_eq!(all.samples, joined.samples);
        assert!(all.samples > 0);
    }

    /// Without the colour branch (`colour: false`, as PoseMap renders ask) the pose features,
    /// their gradient with respect to the rays, the depths and opacities are those of the
    /// full render, and `rgb` is the background alone.
    #[test]
    fn a_render_without_colour_keeps_the_pose_features_and_their_gradient() {
        let n = 64;
        let HashScene {
            field,
            grid,
            pose,
            origins,
            dirs,
            hist,
            ..
        } = hash_scene(7, n);
        let origins = origins.set_requires_grad(true);
        let o = (Kind::Float, Device::Cpu);
        let target = Tensor::randn([n, 8], o);
        let run = |colour: bool| {
            let s = RenderSettings {
                near: 0.05,
                far: 1.5,
                march_steps: 40,
                seed: Some(3),
                detach_weights: false,
                background: Some(0.25),
                colour,
                ..Default::default()
            };
            let out = render_rays_hash(&field, &grid, Some(&pose), &origins, &dirs, &hist, &s)
                .expect("render");
            let f = out.pose_features.as_ref().expect("features");
            let g =
                Tensor::run_backward(&[(f * &target).sum(Kind::Float)], &[&origins], false, false);
            (out, g[0].shallow_clone())
        };
        let (full, g_full) = run(true);
        let (bare, g_bare) = run(false);
        let pf = |r: &RenderedRays| r.pose_features.as_ref().expect("f").shallow_clone();
        assert!(pf(&full).equal(&pf(&bare)));
        assert!(g_full.equal(&g_bare) && g_full.abs().sum(Kind::Float).double_value(&[]) > 0.0);
        assert!(full.depth.equal(&bare.depth) && full.opacity.equal(&bare.opacity));
        assert_eq!(full.samples, bare.samples);
        let bg = bare
            .opacity
            .neg()
            .f_add_scalar(1.0)
            .expect("t")
            .unsqueeze(1)
            * 0.25;
        assert!(bare
            .rgb
            .allclose(&bg.expand([n, 3], false), 1e-6, 1e-7, false));
        assert!(!full.rgb.allclose(&bare.rgb, 1e-3, 1e-3, false));
    }

    fn small() -> NerfHConfig {
        NerfHConfig {
            width: 16,
            depth: 2,
            skip: 1,
            pos_freqs: 3,
            dir_freqs: 2,
            appearance_dim: 4,
            transient: false,
            pose_feature_dim: 8,
            ..NerfHConfig::default()
        }
    }

    #[test]
    fn shapes_ranges_and_exact_linear_head() {
        let vs = nn::VarStore::new(Device::Cpu);
        let coarse = NerfH::new(&(vs.root() / "coarse"), small()).expect("coarse");
        let fine = NerfH::new(&(vs.root() / "fine"), small()).expect("fine");
        let pose = PoseBranch::new(&(vs.root() / "pose"), 16, 8).expect("pose");
        let o = Tensor::zeros([5, 3], (Kind::Float, Device::Cpu));
        let d = Tensor::from_slice(&[0.0f32, 0.0, -1.0])
            .view([1, 3])
            .repeat([5, 1]);
        let hist = Tensor::full([1, 10], 0.1, (Kind::Float, Device::Cpu));
        let s = RenderSettings {
            n_coarse: 8,
            n_fine: 8,
            background: Some(1.0),
            ..Default::default()
        };
        let out = render_rays(&coarse, &fine, Some(&pose), &o, &d, &hist, &s).expect("render");
        assert_eq!(out.rgb.size(), vec![5, 3]);
        assert_eq!(out.pose_features.as_ref().expect("pose").size(), vec![5, 8]);
        assert!(
            out.rgb.min().double_value(&[]) >= 0.0 && out.rgb.max().double_value(&[]) <= 1.0 + 1e-6
        );
        // The composited linear head equals compositing the per-sample pose features.
        let feats = Tensor::randn([5, 12, 16], (Kind::Float, Device::Cpu));
        let w = Tensor::rand([5, 12], (Kind::Float, Device::Cpu)) * 0.1;
        let per_sample = pose.forward(&feats).expect("pose");
        let want = (w.unsqueeze(-1) * per_sample).sum_dim_intlist(1, false, None::<Kind>);
        let got = pose.composite(&feats, &w).expect("composite");
        assert!((got - want).abs().max().double_value(&[]) < 1e-5);
    }

    /// L_posemap's path: PoseMap rendered at a pose is differentiable w.r.t. the pose, and the
    /// gradient matches central finite differences (float64).
    #[test]
    fn posemap_gradient_wrt_pose_matches_finite_differences() {
        let mut vs = nn::VarStore::new(Device::Cpu);
        let coarse = NerfH::new(&(vs.root() / "coarse"), small()).expect("coarse");
        let fine = NerfH::new(&(vs.root() / "fine"), small()).expect("fine");
        let pose = PoseBranch::new(&(vs.root() / "pose"), 16, 8).expect("pose");
        vs.double();
        vs.freeze();
        let k = Intrinsics::new(20.0, 20.0, 16.0, 12.0, 32, 24).expect("k");
        let hist = Tensor::full([1, 10], 0.1, (Kind::Double, Device::Cpu));
        let s = RenderSettings {
            near: 0.5,
            far: 2.0,
            n_coarse: 8,
            n_fine: 0,
            detach_weights: false,
            ..Default::default()
        };
        let target = Tensor::randn([6 * 8], (Kind::Double, Device::Cpu));
        let loss = |c2w: &Tensor| -> Tensor {
            let rays = posemap_rays(c2w, &k, 8).expect("rays"); // 3 x 4 grid
            let o = rays.origins.reshape([-1, 3]);
            let d = rays.directions.reshape([-1, 3]);
            let out = render_rays(&coarse, &fine, Some(&pose), &o, &d, &hist, &s).expect("render");
            let f = out.pose_features.expect("features").reshape([-1]);
            (f.narrow(0, 0, 48) * &target).sum(Kind::Double)
        };
        let c2w = Tensor::from_slice(&[
            1.0f64, 0.0, 0.0, 0.1, 0.0, 1.0, 0.0, -0.2, 0.0, 0.0, 1.0, 0.3,
        ])
        .view([1, 3, 4]);
        let x = c2w.detach().set_requires_grad(true);
        let g = Tensor::run_backward(&[loss(&x)], &[&x], false, false).remove(0);
        let eps = 1e-6;
        let mut worst = 0.0f64;
        for idx in [3i64, 7, 11, 0, 5] {
            let e = Tensor::zeros([12], (Kind::Double, Device::Cpu));
            let _ = e.get(idx).fill_(eps);
            let e = e.view([1, 3, 4]);
            let fd = (loss(&(&c2w + &e)).double_value(&[]) - loss(&(&c2w - &e)).double_value(&[]))
                / (2.0 * eps);
            let an = g.view([-1]).double_value(&[idx]);
            worst = worst.max((fd - an).abs() / (1e-6 + fd.abs().max(an.abs())));
        }
        assert!(worst < 1e-4, "relative gradient error {worst}");
    }
}
