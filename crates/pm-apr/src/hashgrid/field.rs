//! The hash-grid field: the encoding followed by small MLPs for density, colour, the NeRF-W
//! transient branch and NeRF-P's pose-branch input.

use super::config_err;
use super::encoding::{grad_recording, HashConfig, HashEncoding};
use crate::encoding::{encoded_dims, positional_encoding};
use crate::nerf::{Dense, FieldOutput, NerfHConfig, TransientHeads};
use crate::Result;
use pm_render::{check, RenderError};
use tch::{nn, Device, Kind, Tensor};

/// Geometry features passed from the density MLP to the colour and transient heads.
pub const GEO_FEATURES: i64 = 15;

/// Bound of the log-density before `exp` (keeps the density and its gradient finite).
pub const LOG_SIGMA_MAX: f64 = 11.0;

/// A boolean setting readable through `&self`.
#[derive(Debug, Default)]
struct Flag(std::sync::atomic::AtomicBool);

impl Flag {
    fn get(&self) -> bool {
        self.0.load(std::sync::atomic::Ordering::Relaxed)
    }
    fn set(&self, v: bool) {
        self.0.store(v, std::sync::atomic::Ordering::Relaxed)
    }
}

/// Width of a [`HashField`]'s pose-branch input for these configurations.
pub fn feature_width(config: &NerfHConfig, hash: &HashConfig) -> i64 {
    if hash.pose_freqs > 0 {
        config.width + encoded_dims(3, hash.pose_freqs, true)
    } else {
        config.width
    }
}

/// The hash-grid field: [`HashEncoding`] plus small MLPs for density, colour (with the
/// appearance embedding), the NeRF-W transient branch and, through [`FieldOutput::features`],
/// NeRF-P's pose branch.
#[derive(Debug)]
pub struct HashField {
    config: NerfHConfig,
    hash: HashConfig,
    deferred: Flag,
    tch_position_grad: Flag,
    pending: std::sync::Mutex<Vec<(Tensor, Tensor)>>,
    encoding: HashEncoding,
    density_1: Dense,
    density_2: Dense,
    color_1: Dense,
    color_2: Dense,
    color_3: Dense,
    appearance: Dense,
    transient: Option<TransientHeads>,
}

impl HashField {
    /// Create the field below `path`. From `config` it uses `width` (hidden units of every
    /// MLP, and the width of the pose branch's input), `dir_freqs`, `appearance_dim`,
    /// `histogram_bins`, `transient` and `transient_dim`; `depth`, `skip` and `pos_freqs`
    /// belong to the MLP field.
    pub fn new(path: &nn::Path<'_>, config: NerfHConfig, hash: HashConfig) -> Result<Self> {
        config.validate()?;
        hash.validate()?;
        let w = config.width;
        let encoding = HashEncoding::new(&(path / "hash"), hash)?;
        let dir_dims = encoded_dims(3, config.dir_freqs, true);
        let transient = if config.transient {
            Some(TransientHeads::new(path, &config, GEO_FEATURES, w)?)
        } else {
            None
        };
        Ok(Self {
            density_1: Dense::new(path, "density_1", encoding.dims(), w)?,
            density_2: Dense::new(path, "density_2", w, 1 + GEO_FEATURES)?,
            color_1: Dense::new(
                path,
                "color_1",
                GEO_FEATURES + dir_dims + config.appearance_dim,
                w,
            )?,
            color_2: Dense::new(path, "color_2", w, w)?,
            color_3: Dense::new(path, "color_3", w, 3)?,
            appearance: Dense::new(
                path,
                "appearance_embedding",
                config.histogram_bins,
                config.appearance_dim,
            )?,
            encoding,
            transient,
            config,
            hash,
            deferred: Flag::default(),
            tch_position_grad: Flag::default(),
            pending: std::sync::Mutex::new(Vec::new()),
        })
    }

    /// The field configuration.
    pub fn config(&self) -> &NerfHConfig {
        &self.config
    }

    /// The hash configuration.
    pub fn hash_config(&self) -> &HashConfig {
        &self.hash
    }

    /// Width of the per-sample features handed to the pose branch: `width`, plus
    /// `3 + 6 pose_freqs` when `pose_freqs > 0` (see [`HashConfig::pose_freqs`]).
    pub fn feature_width(&self) -> i64 {
        feature_width(&self.config, &self.hash)
    }

    /// The encoding.
    pub fn encoding(&self) -> &HashEncoding {
        &self.encoding
    }

    /// Unit-cube coordinates of NeRF-world points.
    pub fn to_unit(&self, points: &Tensor) -> Result<Tensor> {
        Ok(points
            .f_add_scalar(self.hash.bound)?
            .f_div_scalar(2.0 * self.hash.bound)?)
    }

    fn encode(&self, points: &Tensor) -> Result<Tensor> {
        let x01 = self.to_unit(points)?;
        let cpu_f32 = points.device() == Device::Cpu
            && points.f_kind()? == Kind::Float
            && self.encoding.table().f_kind()? == Kind::Float;
        let fused = cpu_f32
            && (!grad_recording()?
                || !(points.requires_grad() || self.encoding.table().requires_grad()));
        if fused {
            return self.encoding.encode_fused(&x01);
        }
        let deferred = cpu_f32
            && self.deferred.get()
            && self.encoding.table().requires_grad()
            && !points.requires_grad();
        if deferred {
            // The fused forward, and a leaf in place of the table: the caller's backward
            // fills the leaf's gradient, which `table_gradient_fused` scatters into the table
            // (see `set_deferred_table_grad`).
            let leaf = self.encoding.encode_fused(&x01)?.set_requires_grad(true);
            self.pending
                .lock()
                .map_err(|_| config_err("field", "the pending-gradient list is poisoned".into()))?
                .push((x01.f_detach()?, leaf.shallow_clone()));
            return Ok(leaf);
        }
        if cpu_f32 && !self.tch_position_grad.get() && !self.encoding.table().requires_grad() {
            // Positions that need a gradient (L_posemap, refinement by gradient) in a frozen
            // field: the fused forward with its Jacobian.
            return self.encoding.encode_differentiable(&x01);
        }
        self.encoding.encode(&x01)
    }

    /// Opt in to the fused backward scatter of the table gradient (CPU, float32): while on,
    /// renders that need the table's gradient but not the positions' encode with the fused
    /// kernel into fresh leaf tensors and record `(x01, leaf)` pairs, which
    /// [`take_pending`](Self::take_pending) hands out. The caller must then, after its
    /// backward pass, add `encoding().table_gradient_fused(x01, leaf.grad)` to the table's
    /// gradient (the Python `NerfModel` does it with tensor hooks). Off by default: libtorch's
    /// autograd alone then computes every gradient.
    pub fn set_deferred_table_grad(&self, on: bool) {
        self.deferred.set(on);
    }

    /// Renders whose positions need a gradient in a frozen field (CPU, float32) use the fused
    /// encoding with its Jacobian ([`HashEncoding::encode_differentiable`]; on, the default)
    /// or the tch path's autograd graph (off: the earlier code path, kept for side-by-side
    /// benchmarks and checks). Same values; gradients equal up to float rounding.
    pub fn set_fused_position_grad(&self, on: bool) {
        self.tch_position_grad.set(!on);
    }

    /// The `(x01, leaf)` pairs recorded since the last call (see
    /// [`set_deferred_table_grad`](Self::set_deferred_table_grad)).
    pub fn take_pending(&self) -> Result<Vec<(Tensor, Tensor)>> {
        Ok(std::mem::take(&mut *self.pending.lock().map_err(|_| {
            config_err("field", "the pending-gradient list is poisoned".into())
        })?))
    }

    fn trunk(&self, points: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let h = self.density_1.relu(&self.encode(points)?)?;
        let out = self.density_2.forward(&h)?;
        let sigma = out.f_select(-1, 0)?.f_clamp_max(LOG_SIGMA_MAX)?.f_exp()?;
        let geo = out.f_narrow(-1, 1, GEO_FEATURES)?;
        Ok((sigma, geo, h))
    }

    /// Static density `[M]` at NeRF-world `points` `[M, 3]` (0 outside the box).
    pub fn density(&self, points: &Tensor) -> Result<Tensor> {
        let (sigma, _, _) = self.trunk(points)?;
        Ok(sigma.f_mul(&self.inside(points)?.f_to_kind(sigma.f_kind()?)?)?)
    }

    /// Whether `points` `[..., 3]` lie in the box.
    pub fn inside(&self, points: &Tensor) -> Result<Tensor> {
        let b = self.hash.bound;
        Ok(points
            .f_abs()?
            .f_le(b)?
            .f_all_dims(Some(&[-1i64][..]), false)?)
    }

    /// Evaluate the field at packed `points` `[M, 3]` seen along `dirs` `[M, 3]` (unit) with
    /// histograms `[M, bins]` or `[1, bins]`. Outputs are per sample (`[M]`, `[M, 3]`,
    /// features `[M, feature_width()]`).
    pub fn forward(
        &self,
        points: &Tensor,
        dirs: &Tensor,
        histogram: &Tensor,
    ) -> Result<FieldOutput> {
        self.evaluate(points, dirs, histogram, true, true)
    }

    /// [`HashField::forward`], building the pose-branch input only when `pose_input`: without
    /// it, `features` is the hidden layer `h` alone `[M, width]` (the renderer passes `false`
    /// when no pose branch reads the features, which saves the encoding and concatenation).
    /// Without `colour` the colour branch is skipped and `rgb` is zero (`[M, 3]`, expanded
    /// from one row): a PoseMap render reads only density and features.
    pub(crate) fn evaluate(
        &self,
        points: &Tensor,
        dirs: &Tensor,
        histogram: &Tensor,
        pose_input: bool,
        colour: bool,
    ) -> Result<FieldOutput> {
        let p = check::ndim("points", points, 2, "[M, 3]")?;
        if p[1] != 3 || dirs.size() != p {
            return Err(RenderError::Shape {
                arg: "points".into(),
                expected: "points and dirs of shape [M, 3]".into(),
                got: p,
            }
            .into());
        }
        let m = p[0];
        let bins = self.config.histogram_bins;
        let hs = histogram.size();
        if !(hs.len() == 2 && (hs[0] == m || hs[0] == 1) && hs[1] == bins) {
            return Err(RenderError::Shape {
                arg: "histogram".into(),
                expected: format!("shape [{m}, {bins}] or [1, {bins}]"),
                got: hs,
            }
            .into());
        }
        let (sigma, geo, h) = self.trunk(points)?;
        let rgb = if colour {
            let d_enc = positional_encoding(dirs, self.config.dir_freqs, true)?;
            let a = self
                .appearance
                .forward(histogram)?
                .f_expand([m, -1], false)?;
            let c = self
                .color_1
                .relu(&Tensor::f_cat(&[&geo, &d_enc, &a], -1)?)?;
            self.color_3.forward(&self.color_2.relu(&c)?)?.f_sigmoid()?
        } else {
            Tensor::f_zeros([1, 3], (sigma.f_kind()?, sigma.device()))?.f_expand([m, 3], false)?
        };
        let transient = match &self.transient {
            None => None,
            Some(t) => {
                let emb = t.embedding(histogram)?.f_expand([m, -1], false)?;
                Some(t.forward(&geo, &emb)?)
            }
        };
        let features = if pose_input && self.hash.pose_freqs > 0 {
            let x = positional_encoding(points, self.hash.pose_freqs, true)?;
            Tensor::f_cat(&[&h, &x], -1)?
        } else {
            h
        };
        Ok(FieldOutput {
            sigma,
            rgb,
            transient,
            features,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hashgrid::testing::{small_field, small_hash};

    /// The pose branch's input is the density MLP's hidden layer followed, when
    /// `pose_freqs > 0`, by the positional encoding of the position; the other outputs do not
    /// depend on `pose_freqs`, nor on whether the pose input is built.
    #[test]
    fn pose_input_appends_the_position_encoding() {
        let make = |pose_freqs: i64| {
            let mut vs = nn::VarStore::new(Device::Cpu);
            let hash = HashConfig {
                pose_freqs,
                ..small_hash()
            };
            let field = HashField::new(&vs.root(), small_field(), hash).expect("field");
            vs.double();
            (vs, field)
        };
        let (mut v0, plain) = make(0);
        let (v3, rich) = make(3);
        // The same variables in both (copied, not drawn from the global seed, which tests
        // running in parallel share).
        v0.copy(&v3).expect("copy");
        assert_eq!(plain.feature_width(), 16);
        assert_eq!(rich.feature_width(), 16 + 3 * 7);
        let pts = Tensor::rand([11, 3], (Kind::Double, Device::Cpu)) * 1.6 - 0.8;
        let dirs = Tensor::randn([11, 3], (Kind::Double, Device::Cpu));
        let dirs = &dirs / dirs.norm_scalaropt_dim(2, [-1i64], true);
        let hist = Tensor::full([1, 10], 0.1, (Kind::Double, Device::Cpu));
        let a = plain.forward(&pts, &dirs, &hist).expect("plain");
        let b = rich.forward(&pts, &dirs, &hist).expect("rich");
        assert_eq!(b.features.size(), vec![11, 37]);
        assert!(a.features.equal(&b.features.narrow(-1, 0, 16)));
        let pe = positional_encoding(&pts, 3, true).expect("pe");
        assert!(pe.equal(&b.features.narrow(-1, 16, 21)));
        assert!(a.sigma.equal(&b.sigma) && a.rgb.equal(&b.rgb));
        // Without a pose branch to feed, the renderer's evaluation skips the encoding.
        let c = rich
            .evaluate(&pts, &dirs, &hist, false, true)
            .expect("no pose input");
        assert_eq!(c.features.size(), vec![11, 16]);
        assert!(c.features.equal(&a.features));
        assert!(c.sigma.equal(&b.sigma) && c.rgb.equal(&b.rgb));
        assert!(HashConfig {
            pose_freqs: 17,
            ..small_hash()
        }
        .validate()
        .unwrap_err()
        .to_string()
        .contains("hash.pose_freqs"));
    }
}
