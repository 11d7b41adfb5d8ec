//! A whole NeRF-P model: coarse and fine NeRF-H fields (the **colour** variables), the pose
//! branch and the PoseMap pose decoder (the **pose** variables), each group in its own
//! [`nn::VarStore`] so that stage 2 trains the pose group with the colour group frozen.
//!
//! Rendering entry points:
//! - [`NerfModel::render_rays`]: rays in, colour / depth / opacity (and, for training, the
//!   NeRF-W transient composite and the PoseMap features) out, with gradients;
//! - [`NerfModel::render_image`]: a whole image at any resolution, in chunks of rays (bounded
//!   memory), without gradients (evaluation);
//! - [`NerfModel::render_posemap`]: PoseMaps `[B, H/stride, W/stride, C]` at camera poses,
//!   differentiable with respect to the poses and the pose group;
//! - [`NerfModel::decode_pose`]: PoseMap -> the 12 numbers of a 3x4 `c2w` `[R | t]`.
//!
//! Variable names (the checkpoint format) are `coarse.<layer>.{weight,bias}` and
//! `fine.<layer>.{weight,bias}` (colour group; layer names as in [`crate::nerf`]),
//! `pose.pose_{1,2}.*` and `decoder.decoder_{1,2,3}.*` (pose group). The coarse field has no
//! transient branch (NeRF-W's coarse model is static only).

use crate::hashgrid::{HashConfig, HashField, OccupancyGrid, OccupancyUpdate};
use crate::nerf::{NerfH, NerfHConfig, PoseBranch, PoseDecoder};
use crate::render::{render_rays, render_rays_hash, RenderSettings, RenderedRays};
use crate::{AprError, Result};
use pm_render::camera::{check_c2w, image_rays, posemap_rays, Intrinsics};
use pm_render::{check, RenderError};
use tch::{nn, Device, Kind, Tensor};

/// The two variable groups of a [`NerfModel`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    /// Coarse and fine fields (stage 1).
    Color,
    /// Pose branch and pose decoder (stage 2).
    Pose,
    /// Untrained state: the hash field's occupancy grid (empty for the MLP field).
    State,
}

/// Which field a [`NerfModel`] renders with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FieldConfig {
    /// DFNet's NeRF-H MLPs, coarse + fine (the default).
    Mlp,
    /// One hash-grid field with an occupancy grid ([`crate::hashgrid`]).
    Hash(HashConfig),
}

#[derive(Debug)]
enum Fields {
    Mlp {
        coarse: NerfH,
        fine: NerfH,
    },
    Hash {
        field: HashField,
        grid: OccupancyGrid,
    },
}

/// Coarse + fine NeRF-H fields, the NeRF-P pose branch and the pose decoder.
#[derive(Debug)]
pub struct NerfModel {
    config: NerfHConfig,
    field_config: FieldConfig,
    kind: Kind,
    color_vs: nn::VarStore,
    pose_vs: nn::VarStore,
    state_vs: nn::VarStore,
    fields: Fields,
    pose: PoseBranch,
    decoder: PoseDecoder,
}

/// A rendered image (evaluation, no gradients).
#[derive(Debug)]
pub struct ImageRender {
    /// Fine static colour `[H, W, 3]`.
    pub rgb: Tensor,
    /// Expected depth along each pixel's unit ray `[H, W]`.
    pub depth: Tensor,
    /// Accumulated opacity `[H, W]`.
    pub opacity: Tensor,
}

impl NerfModel {
    /// A freshly initialised model (tch's default initialisers, drawn from libtorch's global
    /// generator: seed it with `tch::manual_seed` for reproducible weights) with variables of
    /// `kind` (float32 or float64) on `device`.
    pub fn new(config: NerfHConfig, kind: Kind, device: Device) -> Result<Self> {
        Self::with_field(config, FieldConfig::Mlp, kind, device)
    }

    /// [`new`](Self::new) with the field chosen by `field`: for [`FieldConfig::Hash`] the
    /// colour group is `field.*` (the hash field) and the state group holds the occupancy grid
    /// (`occupancy.density`, `occupancy.occupied`), every cell occupied until
    /// [`update_occupancy`](Self::update_occupancy) runs.
    pub fn with_field(
        config: NerfHConfig,
        field: FieldConfig,
        kind: Kind,
        device: Device,
    ) -> Result<Self> {
        config.validate()?;
        if !matches!(kind, Kind::Float | Kind::Double) {
            return Err(AprError::Config {
                arg: "dtype".into(),
                message: format!("expected float32 or float64, got {kind:?}"),
            });
        }
        let mut color_vs = nn::VarStore::new(device);
        let mut pose_vs = nn::VarStore::new(device);
        let mut state_vs = nn::VarStore::new(device);
        let fields = match field {
            FieldConfig::Mlp => {
                let coarse_config = NerfHConfig {
                    transient: false,
                    ..config
                };
                Fields::Mlp {
                    coarse: NerfH::new(&(color_vs.root() / "coarse"), coarse_config)?,
                    fine: NerfH::new(&(color_vs.root() / "fine"), config)?,
                }
            }
            FieldConfig::Hash(h) => Fields::Hash {
                field: HashField::new(&(color_vs.root() / "field"), config, h)?,
                grid: OccupancyGrid::new(
                    &(state_vs.root() / "occupancy"),
                    h.occupancy_resolution,
                    h.bound,
                )?,
            },
        };
        let pose_width = match &field {
            FieldConfig::Mlp => config.width,
            FieldConfig::Hash(h) => crate::hashgrid::feature_width(&config, h),
        };
        let pose = PoseBranch::new(
            &(pose_vs.root() / "pose"),
            pose_width,
            config.pose_feature_dim,
        )?;
        let decoder = PoseDecoder::new(&(pose_vs.root() / "decoder"), config.pose_feature_dim)?;
        if kind == Kind::Double {
            color_vs.double();
            pose_vs.double();
            state_vs.double();
        }
        state_vs.freeze();
        Ok(Self {
            config,
            field_config: field,
            kind,
            color_vs,
            pose_vs,
            state_vs,
            fields,
            pose,
            decoder,
        })
    }

    /// Which field the model renders with.
    pub fn field_config(&self) -> &FieldConfig {
        &self.field_config
    }

    /// Refresh the hash field's occupancy grid (see [`OccupancyGrid::update`]); an error for
    /// the MLP field. Returns the fraction of occupied cells.
    pub fn update_occupancy(&self, update: &OccupancyUpdate) -> Result<f64> {
        match &self.fields {
            Fields::Hash { field, grid } => {
                grid.update(|p| field.density(p), update)?;
                grid.occupied_fraction()
            }
            Fields::Mlp { .. } => Err(config(
                "field",
                "the MLP field has no occupancy grid (build the model with the hash field)".into(),
            )),
        }
    }

    /// The pose branch (its composites' block size: [`PoseBranch::set_composite_block`]).
    pub fn pose_branch(&self) -> &PoseBranch {
        &self.pose
    }

    /// The hash field and its occupancy grid, when the model has them.
    pub fn hash_field(&self) -> Option<(&HashField, &OccupancyGrid)> {
        match &self.fields {
            Fields::Hash { field, grid } => Some((field, grid)),
            Fields::Mlp { .. } => None,
        }
    }

    /// The field configuration (of the fine field; the coarse one has no transient branch).
    pub fn config(&self) -> &NerfHConfig {
        &self.config
    }

    /// dtype of the variables.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// Device of the variables.
    pub fn device(&self) -> Device {
        self.color_vs.device()
    }

    fn store(&self, group: Group) -> &nn::VarStore {
        match group {
            Group::Color => &self.color_vs,
            Group::Pose => &self.pose_vs,
            Group::State => &self.state_vs,
        }
    }

    /// The variables of `group`, sorted by name. The tensors alias the model's (in-place
    /// updates, e.g. by an optimizer, change the model).
    pub fn variables(&self, group: Group) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self.store(group).variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Number of scalar parameters of `group`.
    pub fn parameter_count(&self, group: Group) -> i64 {
        self.variables(group)
            .iter()
            .map(|(_, t)| t.numel() as i64)
            .sum()
    }

    /// Freeze (`trainable = false`) or unfreeze the variables of `group`.
    pub fn set_trainable(&mut self, group: Group, trainable: bool) {
        let vs = match group {
            Group::Color => &mut self.color_vs,
            Group::Pose => &mut self.pose_vs,
            // The state is never trained.
            Group::State => return,
        };
        if trainable {
            vs.unfreeze();
        } else {
            vs.freeze();
        }
    }

    /// Copy named tensors into the variables in place (e.g. from a checkpoint). Every variable of
    /// the model must be given exactly once, with its shape; dtype and device are converted.
    /// Errors name the first missing, unexpected or mis-shaped tensor.
    pub fn load_variables(&mut self, named: &[(String, Tensor)]) -> Result<()> {
        let mut all: Vec<(String, Tensor)> = self.variables(Group::Color);
        all.extend(self.variables(Group::Pose));
        all.extend(self.variables(Group::State));
        let mut given = std::collections::HashMap::new();
        for (name, t) in named {
            if given.insert(name.as_str(), t).is_some() {
                return Err(config(name, "given twice".into()));
            }
        }
        for (name, _) in named {
            if !all.iter().any(|(n, _)| n == name) {
                return Err(config(name, "not a variable of this model".into()));
            }
        }
        for (name, var) in &all {
            let src = given
                .get(name.as_str())
                .ok_or_else(|| config(name, "missing".into()))?;
            if src.size() != var.size() {
                return Err(config(
                    name,
                    format!("expected shape {:?}, got {:?}", var.size(), src.size()),
                ));
            }
        }
        tch::no_grad(|| -> Result<()> {
            for (name, var) in &all {
                let src = given[name.as_str()]
                    .f_to_kind(self.kind)?
                    .f_to_device(var.device())?;
                let mut dst = var.shallow_clone();
                dst.f_copy_(&src)?;
            }
            Ok(())
        })
    }

    /// Render rays `origins`, unit `directions` `[R, 3]` with appearance histograms `[1, bins]`
    /// or `[R, bins]`; `with_pose` adds the PoseMap features `[R, C]`, `settings.transient` the
    /// NeRF-W training composite. Gradients flow to both groups and to the rays.
    pub fn render_rays(
        &self,
        origins: &Tensor,
        directions: &Tensor,
        histogram: &Tensor,
        settings: &RenderSettings,
        with_pose: bool,
    ) -> Result<RenderedRays> {
        self.check_input("origins", origins)?;
        let pose = with_pose.then_some(&self.pose);
        match &self.fields {
            Fields::Mlp { coarse, fine } => {
                render_rays(coarse, fine, pose, origins, directions, histogram, settings)
            }
            Fields::Hash { field, grid } => {
                render_rays_hash(field, grid, pose, origins, directions, histogram, settings)
            }
        }
    }

    /// Render the image of `intr` seen from `c2w` (`[3, 4]`, `[4, 4]` or a batch of one; NeRF
    /// world, OpenGL axes) with the appearance `histogram` `[1, bins]`, `chunk` rays at a time,
    /// without gradients. The transient branch is left out (NeRF-W renders the static scene).
    pub fn render_image(
        &self,
        c2w: &Tensor,
        intr: &Intrinsics,
        histogram: &Tensor,
        settings: &RenderSettings,
        chunk: i64,
    ) -> Result<ImageRender> {
        if chunk < 1 {
            return Err(config("chunk", format!("expected >= 1 rays, got {chunk}")));
        }
        let c2w = single_pose(c2w)?;
        self.check_input("c2w", &c2w)?;
        let settings = RenderSettings {
            transient: false,
            ..*settings
        };
        tch::no_grad(|| {
            let rays = image_rays(&c2w, intr)?;
            let o = rays.origins.f_reshape([-1, 3])?;
            let d = rays.directions.f_reshape([-1, 3])?;
            let n = o.size()[0];
            let (mut rgb, mut depth, mut opacity) = (Vec::new(), Vec::new(), Vec::new());
            let mut start = 0;
            while start < n {
                let len = chunk.min(n - start);
                let out = self.render_rays(
                    &o.f_narrow(0, start, len)?,
                    &d.f_narrow(0, start, len)?,
                    histogram,
                    &settings,
                    false,
                )?;
                rgb.push(out.rgb);
                depth.push(out.depth);
                opacity.push(out.opacity);
                start += len;
            }
            let (h, w) = (intr.height, intr.width);
            Ok(ImageRender {
                rgb: Tensor::f_cat(&rgb, 0)?.f_reshape([h, w, 3])?,
                depth: Tensor::f_cat(&depth, 0)?.f_reshape([h, w])?,
                opacity: Tensor::f_cat(&opacity, 0)?.f_reshape([h, w])?,
            })
        })
    }

    /// PoseMaps `[B, floor(H/stride), floor(W/stride), C]` of the cameras `c2w` `[B, 3|4, 4]`
    /// (NeRF world, OpenGL axes) with intrinsics `intr` of the full image and histograms
    /// `[1, bins]` or `[B, bins]`. Differentiable with respect to `c2w` (through the rays and,
    /// with `settings.detach_weights = false`, the weights) and to the pose group.
    pub fn render_posemap(
        &self,
        c2w: &Tensor,
        intr: &Intrinsics,
        histogram: &Tensor,
        settings: &RenderSettings,
        stride: i64,
    ) -> Result<Tensor> {
        let b = check_c2w("c2w", c2w)?;
        self.check_input("c2w", c2w)?;
        let bins = self.config.histogram_bins;
        let hs = histogram.size();
        if !(hs.len() == 2 && (hs[0] == 1 || hs[0] == b) && hs[1] == bins) {
            return Err(RenderError::Shape {
                arg: "histogram".into(),
                expected: format!("shape [1, {bins}] or [{b}, {bins}] (one per pose)"),
                got: hs,
            }
            .into());
        }
        let rays = posemap_rays(c2w, intr, stride)?;
        let grid = rays.origins.size(); // [B, h, w, 3]
        let (h, w) = (grid[1], grid[2]);
        let o = rays.origins.f_reshape([-1, 3])?;
        let d = rays.directions.f_reshape([-1, 3])?;
        let hist = histogram
            .f_unsqueeze(1)?
            .f_expand([b, h * w, bins], false)?
            .f_reshape([-1, bins])?;
        // Only the pose features are read: the hash field skips its colour branch.
        let settings = RenderSettings {
            transient: false,
            colour: false,
            ..*settings
        };
        let out = self.render_rays(&o, &d, &hist, &settings, true)?;
        let features = out.pose_features.ok_or_else(|| {
            config(
                "pose_features",
                "the renderer returned no pose features".into(),
            )
        })?;
        Ok(features.f_reshape([b, h, w, self.config.pose_feature_dim])?)
    }

    /// The 12 numbers `[B, 12]` (row-major 3x4 `c2w` `[R | t]`, NeRF world) of PoseMaps
    /// `[B, h, w, C]`.
    pub fn decode_pose(&self, posemap: &Tensor) -> Result<Tensor> {
        self.check_input("posemap", posemap)?;
        self.decoder.forward(posemap)
    }

    fn check_input(&self, arg: &str, t: &Tensor) -> Result<()> {
        check::floating(arg, t)?;
        check::same_kind(arg, t, "the model's variables", self.kind)?;
        check::same_device(arg, t, "the model's variables", self.device())?;
        Ok(())
    }
}

fn config(arg: &str, message: String) -> AprError {
    AprError::Config {
        arg: arg.to_owned(),
        message,
    }
}

/// `[3, 4]`, `[4, 4]` or `[1, 3|4, 4]` -> `[1, 3|4, 4]`.
fn single_pose(c2w: &Tensor) -> Result<Tensor> {
    let s = c2w.size();
    let batched = match s.as_slice() {
        [3 | 4, 4] => c2w.f_unsqueeze(0)?,
        [1, 3 | 4, 4] => c2w.shallow_clone(),
        _ => {
            return Err(RenderError::Shape {
                arg: "c2w".into(),
                expected: "one pose: shape [3, 4], [4, 4] or [1, 3|4, 4]".into(),
                got: s,
            }
            .into())
        }
    };
    check_c2w("c2w", &batched)?;
    Ok(batched)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nerf::nerfw_loss;
    use tch::nn::OptimizerConfig;

    fn small() -> NerfHConfig {
        NerfHConfig {
            width: 16,
            depth: 3,
            skip: 1,
            pos_freqs: 3,
            dir_freqs: 2,
            appearance_dim: 4,
            transient: true,
            transient_dim: 3,
            pose_feature_dim: 8,
            ..NerfHConfig::default()
        }
    }

    fn settings() -> RenderSettings {
        RenderSettings {
            near: 0.5,
            far: 3.0,
            n_coarse: 8,
            n_fine: 8,
            background: Some(1.0),
            ..Default::default()
        }
    }

    fn eye(b: i64) -> Tensor {
        let p = Tensor::eye(4, (Kind::Float, Device::Cpu))
            .narrow(0, 0, 3)
            .unsqueeze(0)
            .repeat([b, 1, 1]);
        let _ = p.narrow(2, 3, 1).narrow(1, 2, 1).fill_(1.5);
        p
    }

    #[test]
    fn names_groups_and_counts() {
        let m = NerfModel::new(small(), Kind::Float, Device::Cpu).expect("model");
        let color: Vec<String> = m.variables(Group::Color).into_iter().map(|v| v.0).collect();
        let pose: Vec<String> = m.variables(Group::Pose).into_iter().map(|v| v.0).collect();
        assert!(color.contains(&"coarse.xyz_encoding_1.weight".to_owned()));
        assert!(color.contains(&"fine.transient_beta.bias".to_owned()));
        // NeRF-W's coarse model is static only.
        assert!(!color.iter().any(|n| n.starts_with("coarse.transient")));
        assert!(pose.contains(&"pose.pose_2.weight".to_owned()));
        assert!(pose.contains(&"decoder.decoder_3.bias".to_owned()));
        assert!(color.windows(2).all(|w| w[0] < w[1]));
        // decoder_1: 6 * 8 -> 256.
        let d1 = m
            .variables(Group::Pose)
            .into_iter()
            .find(|v| v.0 == "decoder.decoder_1.weight")
            .expect("d1");
        assert_eq!(d1.1.size(), vec![256, 48]);
        assert!(m.parameter_count(Group::Color) > 0);
    }

    #[test]
    fn image_render_chunks_agree_and_match_rays() {
        tch::manual_seed(1);
        let m = NerfModel::new(small(), Kind::Float, Device::Cpu).expect("model");
        let k = Intrinsics::new(8.0, 8.0, 5.0, 3.5, 10, 7).expect("k");
        let hist = Tensor::full([1, 10], 0.1, (Kind::Float, Device::Cpu));
        let c2w = eye(1);
        let a = m.render_image(&c2w, &k, &hist, &settings(), 7).expect("a");
        let b = m
            .render_image(&c2w.get(0), &k, &hist, &settings(), 1000)
            .expect("b");
        assert_eq!(a.rgb.size(), vec![7, 10, 3]);
        assert_eq!(a.depth.size(), vec![7, 10]);
        assert!(a.rgb.allclose(&b.rgb, 1e-6, 1e-6, false));
        assert!(!a.rgb.requires_grad());
        let rays = image_rays(&c2w, &k).expect("rays");
        let direct = m
            .render_rays(
                &rays.origins.reshape([-1, 3]),
                &rays.directions.reshape([-1, 3]),
                &hist,
                &settings(),
                false,
            )
            .expect("direct");
        assert!(a
            .rgb
            .reshape([-1, 3])
            .allclose(&direct.rgb, 1e-6, 1e-6, false));
        assert!(m.render_image(&eye(2), &k, &hist, &settings(), 8).is_err());
        assert!(m.render_image(&c2w, &k, &hist, &settings(), 0).is_err());
    }

    #[test]
    fn transient_composite_reduces_to_static_without_transient_density() {
        tch::manual_seed(2);
        let m = NerfModel::new(small(), Kind::Double, Device::Cpu).expect("model");
        // Zero the transient density head: the NeRF-W composite becomes the static one.
        for (name, t) in m.variables(Group::Color) {
            if name.starts_with("fine.transient_sigma") {
                let _ = tch::no_grad(|| t.shallow_clone().fill_(-60.0));
            }
        }
        let o = Tensor::zeros([4, 3], (Kind::Double, Device::Cpu));
        let d = Tensor::from_slice(&[0.0f64, 0.0, -1.0])
            .view([1, 3])
            .repeat([4, 1]);
        let hist = Tensor::full([4, 10], 0.1, (Kind::Double, Device::Cpu));
        let s = RenderSettings {
            transient: true,
            ..settings()
        };
        let out = m.render_rays(&o, &d, &hist, &s, false).expect("render");
        let tr = out.transient.expect("transient");
        assert!((&tr.rgb - &out.rgb).abs().max().double_value(&[]) < 1e-12);
        assert!(
            (&tr.beta - crate::nerf::BETA_MIN)
                .abs()
                .max()
                .double_value(&[])
                < 1e-12
        );
        assert_eq!(tr.sigma.size(), vec![4, 16]);
    }

    #[test]
    fn posemap_shapes_and_decoder() {
        let m = NerfModel::new(small(), Kind::Float, Device::Cpu).expect("model");
        let k = Intrinsics::new(40.0, 40.0, 24.0, 16.0, 48, 32).expect("k");
        let hist = Tensor::full([3, 10], 0.1, (Kind::Float, Device::Cpu));
        let pm = m
            .render_posemap(&eye(3), &k, &hist, &settings(), 16)
            .expect("posemap");
        assert_eq!(pm.size(), vec![3, 2, 3, 8]);
        let pose = m.decode_pose(&pm).expect("decode");
        assert_eq!(pose.size(), vec![3, 12]);
        // Per-pose histograms: posemap i only depends on histogram i.
        let h2 = hist.copy();
        let _ = h2.get(1).fill_(0.0);
        let _ = h2.get(1).narrow(0, 0, 1).fill_(1.0);
        let pm2 = m
            .render_posemap(&eye(3), &k, &h2, &settings(), 16)
            .expect("posemap");
        assert!(pm2.get(0).allclose(&pm.get(0), 1e-6, 1e-6, false));
        let bad = Tensor::full([2, 10], 0.1, (Kind::Float, Device::Cpu));
        assert!(m
            .render_posemap(&eye(3), &k, &bad, &settings(), 16)
            .is_err());
    }

    /// Stage 2 leaves every colour variable bit-identical; the pose branch does not change the
    /// colour output.
    #[test]
    fn stage_two_freezes_colour_bit_exactly() {
        tch::manual_seed(3);
        let mut m = NerfModel::new(small(), Kind::Float, Device::Cpu).expect("model");
        let before: Vec<Tensor> = m
            .variables(Group::Color)
            .iter()
            .map(|v| v.1.copy())
            .collect();
        let k = Intrinsics::new(40.0, 40.0, 24.0, 16.0, 48, 32).expect("k");
        let hist = Tensor::full([1, 10], 0.1, (Kind::Float, Device::Cpu));
        let o = Tensor::zeros([6, 3], (Kind::Float, Device::Cpu));
        let d = Tensor::from_slice(&[0.0f32, 0.6, -0.8])
            .view([1, 3])
            .repeat([6, 1]);
        let rgb_before = m
            .render_rays(&o, &d, &hist, &settings(), false)
            .expect("r")
            .rgb;
        m.set_trainable(Group::Color, false);
        let mut opt = nn::Adam::default().build(&m.pose_vs, 1e-2).expect("adam");
        let target = eye(2).reshape([2, 12]);
        let mut first = None;
        let mut last = 0.0;
        for _ in 0..30 {
            let pm = m
                .render_posemap(&eye(2), &k, &hist, &settings(), 16)
                .expect("pm");
            let loss = (m.decode_pose(&pm).expect("dec") - &target)
                .square()
                .mean(Kind::Float);
            last = loss.double_value(&[]);
            first.get_or_insert(last);
            opt.backward_step(&loss);
        }
        assert!(last < first.expect("first") * 0.5, "{first:?} -> {last}");
        for ((name, after), b) in m.variables(Group::Color).iter().zip(&before) {
            assert!(after.equal(b), "{name} changed");
        }
        let with_pose = m.render_rays(&o, &d, &hist, &settings(), true).expect("p");
        assert!(with_pose.rgb.equal(&rgb_before));
        assert!(with_pose.pose_features.is_some());
    }

    #[test]
    fn stage_one_lowers_the_nerfw_loss() {
        tch::manual_seed(4);
        let m = NerfModel::new(small(), Kind::Float, Device::Cpu).expect("model");
        let mut opt = nn::Adam::default().build(&m.color_vs, 1e-2).expect("adam");
        let o = Tensor::zeros([32, 3], (Kind::Float, Device::Cpu));
        let d = (Tensor::rand([32, 3], (Kind::Float, Device::Cpu)) - 0.5) * 0.4
            + Tensor::from_slice(&[0.0f32, 0.0, -1.0]).view([1, 3]);
        let d = &d / d.norm_scalaropt_dim(2.0, [1], true);
        let target = (d.narrow(1, 0, 3) + 0.5).clamp(0.0, 1.0);
        let hist = Tensor::full([1, 10], 0.1, (Kind::Float, Device::Cpu));
        let s = RenderSettings {
            transient: true,
            seed: Some(5),
            ..settings()
        };
        let mut losses = Vec::new();
        for _ in 0..60 {
            let out = m.render_rays(&o, &d, &hist, &s, false).expect("render");
            let tr = out.transient.expect("transient");
            let loss = nerfw_loss(&tr.rgb, Some(&tr.beta), Some(&tr.sigma), &target, 0.01)
                .expect("loss")
                + (out.rgb_coarse - &target).square().mean(Kind::Float) * 0.5;
            losses.push(loss.double_value(&[]));
            opt.backward_step(&loss);
        }
        assert!(losses[59] < losses[0], "{losses:?}");
    }

    #[test]
    fn load_variables_round_trip_and_errors() {
        tch::manual_seed(5);
        let a = NerfModel::new(small(), Kind::Float, Device::Cpu).expect("a");
        tch::manual_seed(6);
        let mut b = NerfModel::new(small(), Kind::Float, Device::Cpu).expect("b");
        let mut named = a.variables(Group::Color);
        named.extend(a.variables(Group::Pose));
        b.load_variables(&named).expect("load");
        for ((n, x), (_, y)) in a
            .variables(Group::Pose)
            .iter()
            .zip(b.variables(Group::Pose).iter())
        {
            assert!(x.equal(y), "{n}");
        }
        let copy = |v: &[(String, Tensor)]| -> Vec<(String, Tensor)> {
            v.iter()
                .map(|(n, t)| (n.clone(), t.shallow_clone()))
                .collect()
        };
        let mut missing = copy(&named);
        missing.pop();
        let e = b.load_variables(&missing).expect_err("missing").to_string();
        assert!(e.contains("missing"), "{e}");
        let mut wrong = copy(&named);
        wrong[0].1 = Tensor::zeros([1], (Kind::Float, Device::Cpu));
        let e = b.load_variables(&wrong).expect_err("shape").to_string();
        assert!(e.contains(&wrong[0].0) && e.contains("shape"), "{e}");
        let mut extra = named;
        extra.push((
            "nope".into(),
            Tensor::zeros([1], (Kind::Float, Device::Cpu)),
        ));
        assert!(b.load_variables(&extra).is_err());
    }
}
