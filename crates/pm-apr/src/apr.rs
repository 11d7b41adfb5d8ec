//! APRNet: DFNet / PoseMap's absolute pose regressor, a VGG-16 backbone with a linear pose head
//! and DFNet's hypercolumn feature extractor.
//!
//! ```text
//! images [B, H, W, 3] in [0, 1]
//!   --> NCHW, (x - ImageNet mean) / ImageNet std              (inside the model)
//!   --> VGG-16 `features` (13 conv 3x3 pad 1 + ReLU, 5 max-pools 2x2 stride 2)
//!         conv1_2 (features.2), conv3_3 (features.14), conv5_3 (features.28): hypercolumn taps
//!         (after their ReLU, before the pool)
//!   --> global average pool of the last pool's output [B, 512] --> pose_head: Linear 512 -> 12
//!         (a row-major 3x4 c2w [R | t]; no activation)
//! taps --> adapt{1,2,3}: conv1 1x1 (C_in -> adapt_hidden) + ReLU, conv2 5x5 pad 2
//!          (adapt_hidden -> feature_dim), bn BatchNorm2d(feature_dim)
//!      --> at (h, w) = (floor(H / s), floor(W / s)), s = feature_stride: a tap larger than
//!          that (conv1_2 for s > 1) is area-averaged down to it *before* its block (the 5x5
//!          conv at full resolution dominates the cost on CPU); smaller ones are adapted at
//!          their resolution, then resized bilinearly (align_corners = false)
//!      --> stacked [B, 3, feature_dim, h, w]
//! ```
//!
//! Variable names (the checkpoint format, torchvision-compatible for the backbone):
//! `features.{0,2,5,7,10,12,14,17,19,21,24,26,28}.{weight,bias}` (weights `[out, in, 3, 3]`,
//! as `torchvision.models.vgg16().features`; the indices 1, 3, ... are ReLUs and 4, 9, 16, 23,
//! 30 the max-pools, which hold no variables), `pose_head.{weight,bias}` (`[12, 512]`, `[12]`),
//! `adapt{1,2,3}.conv1.{weight,bias}`, `adapt{1,2,3}.conv2.{weight,bias}` and
//! `adapt{1,2,3}.bn.{weight,bias,running_mean,running_var}` (batch norm: eps 1e-5, momentum
//! 0.1, as `torch.nn.BatchNorm2d`; there is no `num_batches_tracked`).
//!
//! Initialisation (fresh models; pretrained weights are loaded with
//! [`AprNet::load_variables`]): convolution weights Kaiming-uniform (tch's default, fan-in,
//! ReLU gain), biases `U(-1/sqrt(fan_in), 1/sqrt(fan_in))` as PyTorch; batch norm weight 1,
//! bias 0, running mean 0, running variance 1; `pose_head.weight` `U(-1e-3, 1e-3)` and
//! `pose_head.bias` 0, so that the pose output starts near zero.

use crate::{AprError, Result};
use pm_render::{check, RenderError};
use tch::{nn, Device, Kind, Tensor};

/// ImageNet channel means (RGB) subtracted inside [`AprNet`].
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];

/// ImageNet channel standard deviations (RGB) dividing inside [`AprNet`].
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// Smallest image height and width: five 2x2 max-pools need 32 pixels.
pub const MIN_IMAGE_SIZE: i64 = 32;

/// Number of pose outputs (a row-major 3x4 `[R | t]`).
pub const POSE_DIM: i64 = 12;

/// Bound of the uniform initialisation of `pose_head.weight`.
pub const POSE_HEAD_INIT: f64 = 1e-3;

/// Batch norm epsilon and momentum (PyTorch's defaults).
const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

/// One entry of VGG-16's `features`: a 3x3 convolution + ReLU (torchvision index, in, out
/// channels), or a 2x2 max-pool.
#[derive(Debug, Clone, Copy)]
enum VggLayer {
    Conv(i64, i64, i64),
    Pool,
}

/// torchvision's `vgg16().features` (configuration "D").
const VGG16: [VggLayer; 18] = [
    VggLayer::Conv(0, 3, 64),
    VggLayer::Conv(2, 64, 64),
    VggLayer::Pool,
    VggLayer::Conv(5, 64, 128),
    VggLayer::Conv(7, 128, 128),
    VggLayer::Pool,
    VggLayer::Conv(10, 128, 256),
    VggLayer::Conv(12, 256, 256),
    VggLayer::Conv(14, 256, 256),
    VggLayer::Pool,
    VggLayer::Conv(17, 256, 512),
    VggLayer::Conv(19, 512, 512),
    VggLayer::Conv(21, 512, 512),
    VggLayer::Pool,
    VggLayer::Conv(24, 512, 512),
    VggLayer::Conv(26, 512, 512),
    VggLayer::Conv(28, 512, 512),
    VggLayer::Pool,
];

/// The hypercolumn taps: (torchvision index of the conv, its output channels) for conv1_2,
/// conv3_3 and conv5_3 (DFNet's layers).
const TAPS: [(i64, i64); 3] = [(2, 64), (14, 256), (28, 512)];

/// Configuration of [`AprNet`] (defaults: DFNet's feature extractor, at half resolution).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AprConfig {
    /// Channels of each adapted feature map (DFNet: 128).
    pub feature_dim: i64,
    /// Hidden channels of the adaptation blocks (the 1x1 conv's output; DFNet: 64).
    pub adapt_hidden: i64,
    /// The feature maps are resized to the input resolution divided by this (rounded down),
    /// `1..=32`. Default 2 (half resolution) to bound memory; DFNet uses 1.
    pub feature_stride: i64,
}

impl Default for AprConfig {
    fn default() -> Self {
        Self {
            feature_dim: 128,
            adapt_hidden: 64,
            feature_stride: 2,
        }
    }
}

fn config_err(arg: &str, message: String) -> AprError {
    AprError::Config {
        arg: arg.to_owned(),
        message,
    }
}

impl AprConfig {
    /// Check every field; the error names the offending one.
    pub fn validate(&self) -> Result<()> {
        for (arg, value) in [
            ("feature_dim", self.feature_dim),
            ("adapt_hidden", self.adapt_hidden),
        ] {
            if value < 1 {
                return Err(config_err(arg, format!("expected >= 1, got {value}")));
            }
        }
        if !(1..=MIN_IMAGE_SIZE).contains(&self.feature_stride) {
            return Err(config_err(
                "feature_stride",
                format!(
                    "expected 1..={MIN_IMAGE_SIZE} (images are at least {MIN_IMAGE_SIZE} pixels), \
                     got {}",
                    self.feature_stride
                ),
            ));
        }
        Ok(())
    }
}

/// A 2-d convolution (stride 1, `padding = k / 2`), `torch.nn.Conv2d` layout.
#[derive(Debug)]
struct Conv {
    ws: Tensor,
    bs: Tensor,
    padding: i64,
}

impl Conv {
    fn new(p: &nn::Path<'_>, c_in: i64, c_out: i64, k: i64) -> Result<Self> {
        let bound = 1.0 / ((c_in * k * k) as f64).sqrt();
        let ws = p.f_var(
            "weight",
            &[c_out, c_in, k, k],
            nn::init::DEFAULT_KAIMING_UNIFORM,
        )?;
        let bs = p.f_var(
            "bias",
            &[c_out],
            nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        Ok(Self {
            ws,
            bs,
            padding: k / 2,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let p = self.padding;
        Ok(x.f_conv2d(&self.ws, Some(&self.bs), [1, 1], [p, p], [1, 1], 1)?)
    }

    fn relu(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward(x)?.f_relu()?)
    }
}

/// `torch.nn.BatchNorm2d` (affine, tracked running statistics).
#[derive(Debug)]
struct BatchNorm {
    ws: Tensor,
    bs: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
}

impl BatchNorm {
    fn new(p: &nn::Path<'_>, channels: i64) -> Result<Self> {
        Ok(Self {
            ws: p.f_var("weight", &[channels], nn::Init::Const(1.0))?,
            bs: p.f_var("bias", &[channels], nn::Init::Const(0.0))?,
            running_mean: p.f_zeros_no_train("running_mean", &[channels])?,
            running_var: p.f_ones_no_train("running_var", &[channels])?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        Ok(x.f_batch_norm(
            Some(&self.ws),
            Some(&self.bs),
            Some(&self.running_mean),
            Some(&self.running_var),
            train,
            BN_MOMENTUM,
            BN_EPS,
            true,
        )?)
    }
}

/// DFNet's adaptation block: 1x1 conv + ReLU, 5x5 conv, batch norm.
#[derive(Debug)]
struct Adapt {
    conv1: Conv,
    conv2: Conv,
    bn: BatchNorm,
}

impl Adapt {
    fn new(p: &nn::Path<'_>, c_in: i64, config: &AprConfig) -> Result<Self> {
        Ok(Self {
            conv1: Conv::new(&p.sub("conv1"), c_in, config.adapt_hidden, 1)?,
            conv2: Conv::new(&p.sub("conv2"), config.adapt_hidden, config.feature_dim, 5)?,
            bn: BatchNorm::new(&p.sub("bn"), config.feature_dim)?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.conv1.relu(x)?;
        self.bn.forward(&self.conv2.forward(&h)?, train)
    }
}

/// Output of [`AprNet::forward`].
#[derive(Debug)]
pub struct AprOutput {
    /// The 12 pose numbers `[B, 12]` (row-major 3x4 c2w `[R | t]`).
    pub pose: Tensor,
    /// The adapted hypercolumn features `[B, 3, feature_dim, h, w]` (levels conv1_2, conv3_3,
    /// conv5_3), when asked for.
    pub features: Option<Tensor>,
}

/// APRNet: VGG-16 backbone, linear pose head, DFNet feature extractor (see the module docs).
#[derive(Debug)]
pub struct AprNet {
    config: AprConfig,
    kind: Kind,
    vs: nn::VarStore,
    /// The 13 convolutions of the backbone, in order (pools between them per [`VGG16`]).
    convs: Vec<Conv>,
    pose_head_ws: Tensor,
    pose_head_bs: Tensor,
    adapt: [Adapt; 3],
    mean: Tensor,
    std: Tensor,
}

impl AprNet {
    /// A freshly initialised network (see the module docs; drawn from libtorch's global
    /// generator: seed it with `tch::manual_seed` for reproducible weights) with variables of
    /// `kind` (float32 or float64) on `device`.
    pub fn new(config: AprConfig, kind: Kind, device: Device) -> Result<Self> {
        config.validate()?;
        if !matches!(kind, Kind::Float | Kind::Double) {
            return Err(config_err(
                "dtype",
                format!("expected float32 or float64, got {kind:?}"),
            ));
        }
        let mut vs = nn::VarStore::new(device);
        let root = vs.root();
        let features = root.sub("features");
        let mut convs = Vec::with_capacity(13);
        for layer in VGG16 {
            if let VggLayer::Conv(idx, c_in, c_out) = layer {
                convs.push(Conv::new(&features.sub(idx.to_string()), c_in, c_out, 3)?);
            }
        }
        let head = root.sub("pose_head");
        let pose_head_ws = head.f_var(
            "weight",
            &[POSE_DIM, 512],
            nn::Init::Uniform {
                lo: -POSE_HEAD_INIT,
                up: POSE_HEAD_INIT,
            },
        )?;
        let pose_head_bs = head.f_var("bias", &[POSE_DIM], nn::Init::Const(0.0))?;
        let adapt = [
            Adapt::new(&root.sub("adapt1"), TAPS[0].1, &config)?,
            Adapt::new(&root.sub("adapt2"), TAPS[1].1, &config)?,
            Adapt::new(&root.sub("adapt3"), TAPS[2].1, &config)?,
        ];
        if kind == Kind::Double {
            vs.double();
        }
        let stats = |v: &[f64; 3]| -> Result<Tensor> {
            Ok(Tensor::from_slice(v)
                .f_to_kind(kind)?
                .f_to_device(device)?
                .f_view([1, 3, 1, 1])?)
        };
        Ok(Self {
            config,
            kind,
            convs,
            pose_head_ws,
            pose_head_bs,
            adapt,
            mean: stats(&IMAGENET_MEAN)?,
            std: stats(&IMAGENET_STD)?,
            vs,
        })
    }

    /// The configuration the network was built with.
    pub fn config(&self) -> &AprConfig {
        &self.config
    }

    /// dtype of the variables.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// Device of the variables.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Every variable (parameters and the batch norms' running statistics), sorted by name.
    /// The tensors alias the network's (in-place updates, e.g. by an optimizer, change it).
    pub fn variables(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// The trainable variables (all but the batch norms' `running_mean` / `running_var`),
    /// sorted by name, aliasing the network's.
    pub fn trainable_variables(&self) -> Vec<(String, Tensor)> {
        self.variables()
            .into_iter()
            .filter(|(name, _)| !is_running_stat(name))
            .collect()
    }

    /// Number of scalar parameters (of [`Self::trainable_variables`], as PyTorch's
    /// `sum(p.numel() for p in model.parameters())`: running statistics are not counted).
    pub fn parameter_count(&self) -> i64 {
        self.trainable_variables()
            .iter()
            .map(|(_, t)| t.numel() as i64)
            .sum()
    }

    /// Freeze (`trainable = false`: no gradients tracked) or unfreeze every parameter.
    pub fn set_trainable(&mut self, trainable: bool) {
        if trainable {
            self.vs.unfreeze();
        } else {
            self.vs.freeze();
        }
    }

    /// Copy named tensors into the variables in place (e.g. imported pretrained weights or a
    /// checkpoint). Every variable of [`Self::variables`] (running statistics included) must be
    /// given exactly once, with its shape; dtype and device are converted. Errors name the
    /// first missing, unexpected, repeated or mis-shaped tensor.
    pub fn load_variables(&mut self, named: &[(String, Tensor)]) -> Result<()> {
        let all = self.variables();
        let mut given = std::collections::HashMap::new();
        for (name, t) in named {
            if given.insert(name.as_str(), t).is_some() {
                return Err(config_err(name, "given twice".into()));
            }
        }
        for (name, _) in named {
            if !all.iter().any(|(n, _)| n == name) {
                return Err(config_err(name, "not a variable of this model".into()));
            }
        }
        for (name, var) in &all {
            let src = given
                .get(name.as_str())
                .ok_or_else(|| config_err(name, "missing".into()))?;
            if src.size() != var.size() {
                return Err(config_err(
                    name,
                    format!("expected shape {:?}, got {:?}", var.size(), src.size()),
                ));
            }
            check::floating(name, src)?;
        }
        tch::no_grad(|| -> Result<()> {
            for (name, var) in &all {
                if let Some(src) = given.get(name.as_str()) {
                    let src = src.f_to_kind(self.kind)?.f_to_device(var.device())?;
                    let mut dst = var.shallow_clone();
                    dst.f_copy_(&src)?;
                }
            }
            Ok(())
        })
    }

    /// Pose `[B, 12]` of `images` `[B, H, W, 3]` in `[0, 1]` (`H, W >= 32`, the dtype and
    /// device of the variables) and, with `with_features`, the adapted hypercolumn features
    /// `[B, 3, feature_dim, floor(H / s), floor(W / s)]` (`s = feature_stride`).
    ///
    /// `train` selects the batch norms' mode: batch statistics, updating the running ones
    /// (train), or the running statistics (eval). Without `with_features` the adaptation blocks
    /// do not run, so their running statistics stay unchanged.
    pub fn forward(&self, images: &Tensor, train: bool, with_features: bool) -> Result<AprOutput> {
        let (h, w) = self.check_images(images)?;
        let mut x = images
            .f_permute([0, 3, 1, 2])?
            .f_sub(&self.mean)?
            .f_div(&self.std)?;
        let mut taps: Vec<Tensor> = Vec::with_capacity(TAPS.len());
        let mut convs = self.convs.iter();
        for layer in VGG16 {
            match layer {
                VggLayer::Conv(idx, _, _) => {
                    let conv = convs
                        .next()
                        .ok_or_else(|| config_err("features", "missing a convolution".into()))?;
                    x = conv.relu(&x)?;
                    if with_features && TAPS.iter().any(|(t, _)| *t == idx) {
                        taps.push(x.shallow_clone());
                    }
                }
                VggLayer::Pool => {
                    x = x.f_max_pool2d([2, 2], [2, 2], [0, 0], [1, 1], false)?;
                }
            }
        }
        let pooled = x.f_mean_dim([2i64, 3].as_slice(), false, None::<Kind>)?;
        let pose = pooled.f_linear(&self.pose_head_ws, Some(&self.pose_head_bs))?;
        let features = if with_features {
            let s = self.config.feature_stride;
            let size = [h / s, w / s];
            let mut levels = Vec::with_capacity(taps.len());
            for (tap, block) in taps.iter().zip(&self.adapt) {
                // A tap larger than the output (conv1_2 when feature_stride > 1) is
                // area-averaged down *before* its block: the 5x5 convolution then runs at the
                // output resolution (4x cheaper at stride 2). Smaller taps are adapted at
                // their own resolution and upsampled afterwards.
                let ts = tap.size();
                let tap = if ts[2] > size[0] || ts[3] > size[1] {
                    tap.f_adaptive_avg_pool2d(size)?
                } else {
                    tap.shallow_clone()
                };
                let f = block.forward(&tap, train)?;
                let fs = f.size();
                levels.push(if fs[2] == size[0] && fs[3] == size[1] {
                    f
                } else {
                    f.f_upsample_bilinear2d(size, false, None, None)?
                });
            }
            Some(Tensor::f_stack(&levels, 1)?)
        } else {
            None
        };
        Ok(AprOutput { pose, features })
    }

    /// The adapted hypercolumn features `[B, 3, feature_dim, h, w]` of `images` (see
    /// [`Self::forward`]).
    pub fn features(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        self.forward(images, train, true)?
            .features
            .ok_or_else(|| config_err("features", "the network returned no features".into()))
    }

    /// Check `images` `[B, H, W, 3]`; returns `(H, W)`.
    fn check_images(&self, images: &Tensor) -> Result<(i64, i64)> {
        let what = "[B, H, W, 3]";
        let s = check::ndim("images", images, 4, what)?;
        if s[3] != 3 {
            return Err(RenderError::Shape {
                arg: "images".into(),
                expected: "3 colour channels last ([B, H, W, 3])".into(),
                got: s,
            }
            .into());
        }
        check::non_empty("images", &s, what)?;
        if s[1] < MIN_IMAGE_SIZE || s[2] < MIN_IMAGE_SIZE {
            return Err(RenderError::Shape {
                arg: "images".into(),
                expected: format!(
                    "H and W >= {MIN_IMAGE_SIZE} ([B, H, W, 3]; VGG-16 has five 2x2 max-pools)"
                ),
                got: s,
            }
            .into());
        }
        check::floating("images", images)?;
        check::same_kind("images", images, "the model's variables", self.kind)?;
        check::same_device("images", images, "the model's variables", self.device())?;
        Ok((s[1], s[2]))
    }
}

fn is_running_stat(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> AprConfig {
        AprConfig {
            feature_dim: 8,
            adapt_hidden: 4,
            feature_stride: 2,
        }
    }

    fn images(b: i64, h: i64, w: i64, kind: Kind) -> Tensor {
        Tensor::rand([b, h, w, 3], (kind, Device::Cpu))
    }

    fn err_starts(r: Result<impl std::fmt::Debug>, arg: &str) {
        let msg = r.expect_err("expected an error").to_string();
        assert!(msg.starts_with(&format!("{arg}: ")), "{msg}");
    }

    fn copies(v: &[(String, Tensor)]) -> Vec<(String, Tensor)> {
        v.iter().map(|(n, t)| (n.clone(), t.copy())).collect()
    }

    fn shallow(v: &[(String, Tensor)]) -> Vec<(String, Tensor)> {
        v.iter()
            .map(|(n, t)| (n.clone(), t.shallow_clone()))
            .collect()
    }

    /// torchvision's `vgg16().features` parameters, written out by hand.
    const TORCHVISION_VGG16: [(&str, &[i64]); 26] = [
        ("features.0.weight", &[64, 3, 3, 3]),
        ("features.0.bias", &[64]),
        ("features.2.weight", &[64, 64, 3, 3]),
        ("features.2.bias", &[64]),
        ("features.5.weight", &[128, 64, 3, 3]),
        ("features.5.bias", &[128]),
        ("features.7.weight", &[128, 128, 3, 3]),
        ("features.7.bias", &[128]),
        ("features.10.weight", &[256, 128, 3, 3]),
        ("features.10.bias", &[256]),
        ("features.12.weight", &[256, 256, 3, 3]),
        ("features.12.bias", &[256]),
        ("features.14.weight", &[256, 256, 3, 3]),
        ("features.14.bias", &[256]),
        ("features.17.weight", &[512, 256, 3, 3]),
        ("features.17.bias", &[512]),
        ("features.19.weight", &[512, 512, 3, 3]),
        ("features.19.bias", &[512]),
        ("features.21.weight", &[512, 512, 3, 3]),
        ("features.21.bias", &[512]),
        ("features.24.weight", &[512, 512, 3, 3]),
        ("features.24.bias", &[512]),
        ("features.26.weight", &[512, 512, 3, 3]),
        ("features.26.bias", &[512]),
        ("features.28.weight", &[512, 512, 3, 3]),
        ("features.28.bias", &[512]),
    ];

    #[test]
    fn apr_names_and_shapes() {
        let net = AprNet::new(AprConfig::default(), Kind::Float, Device::Cpu).expect("net");
        let vars = net.variables();
        let mut backbone: Vec<(String, Vec<i64>)> = vars
            .iter()
            .filter(|(n, _)| n.starts_with("features."))
            .map(|(n, t)| (n.clone(), t.size()))
            .collect();
        let mut expected: Vec<(String, Vec<i64>)> = TORCHVISION_VGG16
            .iter()
            .map(|(n, s)| ((*n).to_owned(), s.to_vec()))
            .collect();
        backbone.sort();
        expected.sort();
        assert_eq!(backbone, expected);

        let mut rest: Vec<(String, Vec<i64>)> = vars
            .iter()
            .filter(|(n, _)| !n.starts_with("features."))
            .map(|(n, t)| (n.clone(), t.size()))
            .collect();
        let mut expected_rest = vec![
            ("pose_head.weight".to_owned(), vec![12, 512]),
            ("pose_head.bias".to_owned(), vec![12]),
        ];
        for (i, c_in) in [(1, 64), (2, 256), (3, 512)] {
            for (name, shape) in [
                ("conv1.weight", vec![64, c_in, 1, 1]),
                ("conv1.bias", vec![64]),
                ("conv2.weight", vec![128, 64, 5, 5]),
                ("conv2.bias", vec![128]),
                ("bn.weight", vec![128]),
                ("bn.bias", vec![128]),
                ("bn.running_mean", vec![128]),
                ("bn.running_var", vec![128]),
            ] {
                expected_rest.push((format!("adapt{i}.{name}"), shape));
            }
        }
        rest.sort();
        expected_rest.sort();
        assert_eq!(rest, expected_rest);

        let names: Vec<&String> = vars.iter().map(|v| &v.0).collect();
        assert!(names.windows(2).all(|w| w[0] < w[1]));
        let trainable = net.trainable_variables();
        assert_eq!(trainable.len(), vars.len() - 6);
        assert!(!trainable.iter().any(|(n, _)| n.contains("running")));
        // 14,714,688 (torchvision's VGG-16 features) + head + three adaptation blocks.
        let adapt: i64 = [64i64, 256, 512]
            .iter()
            .map(|c| c * 64 + 64 + 64 * 128 * 25 + 128 + 2 * 128)
            .sum();
        assert_eq!(net.parameter_count(), 14_714_688 + 512 * 12 + 12 + adapt);
        assert_eq!(net.kind(), Kind::Float);
        assert_eq!(net.device(), Device::Cpu);
        assert_eq!(*net.config(), AprConfig::default());
    }

    #[test]
    fn apr_output_shapes() {
        tch::manual_seed(0);
        let net = AprNet::new(AprConfig::default(), Kind::Float, Device::Cpu).expect("net");
        let x = images(2, 64, 96, Kind::Float);
        let out = tch::no_grad(|| net.forward(&x, false, true)).expect("forward");
        assert_eq!(out.pose.size(), [2, 12]);
        assert_eq!(
            out.features.as_ref().map(Tensor::size),
            Some(vec![2, 3, 128, 32, 48])
        );
        // The head starts near zero: weights within the init bound, zero bias. (A bound on the
        // output itself would depend on the random backbone, drawn from libtorch's global
        // generator that tests running in parallel share.)
        for (name, t) in net.variables() {
            if name == "pose_head.weight" {
                assert!(t.abs().max().double_value(&[]) <= POSE_HEAD_INIT);
            } else if name == "pose_head.bias" {
                assert_eq!(t.abs().max().double_value(&[]), 0.0);
            }
        }
        let plain = tch::no_grad(|| net.forward(&x, false, false)).expect("plain");
        assert!(plain.features.is_none());
        assert!(plain.pose.equal(&out.pose));

        // Odd sizes (pools round down) and stride 1.
        let net = AprNet::new(
            AprConfig {
                feature_stride: 1,
                ..small()
            },
            Kind::Float,
            Device::Cpu,
        )
        .expect("net");
        let x = images(1, 33, 47, Kind::Float);
        let f = tch::no_grad(|| net.features(&x, false)).expect("features");
        assert_eq!(f.size(), [1, 3, 8, 33, 47]);
    }

    /// An image equal to the ImageNet mean reaches the first convolution as zeros: its output
    /// is the bias alone, whatever `features.0.weight` holds.
    #[test]
    fn apr_normalisation_is_inside() {
        tch::manual_seed(1);
        let net = AprNet::new(small(), Kind::Float, Device::Cpu).expect("net");
        let mean = Tensor::from_slice(&IMAGENET_MEAN)
            .to_kind(Kind::Float)
            .view([1, 1, 1, 3])
            .expand([2, 32, 32, 3], false)
            .contiguous();
        let other = images(2, 32, 32, Kind::Float);
        let run = |x: &Tensor| {
            tch::no_grad(|| net.forward(x, false, true))
                .map(|o| (o.pose, o.features.expect("features")))
                .expect("forward")
        };
        let (p0, f0) = run(&mean);
        let (q0, _) = run(&other);
        let w = net
            .variables()
            .into_iter()
            .find(|v| v.0 == "features.0.weight")
            .expect("w")
            .1;
        tch::no_grad(|| {
            let _ = w.shallow_clone().uniform_(-1.0, 1.0);
        });
        let (p1, f1) = run(&mean);
        let (q1, _) = run(&other);
        assert!(p0.equal(&p1));
        assert!(f0.equal(&f1));
        assert!(!q0.equal(&q1));
        // And the first conv's input is exactly zero: normalise by hand.
        let x = mean.permute([0, 3, 1, 2]);
        let z = (x - &net.mean) / &net.std;
        assert_eq!(z.abs().max().double_value(&[]), 0.0);
    }

    #[test]
    fn apr_batch_norm_modes() {
        tch::manual_seed(2);
        let net = AprNet::new(small(), Kind::Float, Device::Cpu).expect("net");
        let stats = || -> Vec<(String, Tensor)> {
            copies(
                &net.variables()
                    .into_iter()
                    .filter(|(n, _)| is_running_stat(n))
                    .collect::<Vec<_>>(),
            )
        };
        let x = images(2, 32, 32, Kind::Float);
        let before = stats();
        assert_eq!(before.len(), 6);
        let eval = tch::no_grad(|| net.forward(&x, false, true)).expect("eval");
        for ((n, a), (_, b)) in before.iter().zip(stats().iter()) {
            assert!(a.equal(b), "{n} changed in eval mode");
        }
        // Without features the adaptation blocks do not run, even in train mode.
        tch::no_grad(|| net.forward(&x, true, false)).expect("train, no features");
        for ((n, a), (_, b)) in before.iter().zip(stats().iter()) {
            assert!(a.equal(b), "{n} changed without features");
        }
        let train = tch::no_grad(|| net.forward(&x, true, true)).expect("train");
        for ((n, a), (_, b)) in before.iter().zip(stats().iter()) {
            assert!(!a.equal(b), "{n} did not change in train mode");
        }
        // Train mode normalises with batch statistics: per channel mean ~0 over (B, h, w)
        // (the affine is still the identity); eval mode uses the running ones.
        // (Level 0, conv1_2, is resized from 32x32 to 16x16: an exact 2x2 box average.)
        let f = train.features.expect("features");
        let m = f
            .select(1, 0)
            .mean_dim([0i64, 2, 3].as_slice(), false, Kind::Float);
        assert!(m.abs().max().double_value(&[]) < 1e-4);
        assert!(!eval.features.expect("features").equal(&f));
        assert!(eval.pose.equal(&train.pose));
    }

    #[test]
    fn apr_gradients_reach_every_trainable_variable() {
        tch::manual_seed(3);
        let mut net = AprNet::new(small(), Kind::Float, Device::Cpu).expect("net");
        let x = images(2, 32, 32, Kind::Float);
        for train in [true, false] {
            for (_, v) in net.variables() {
                let mut g = v.grad();
                if g.defined() {
                    let _ = g.zero_();
                }
            }
            let out = net.forward(&x, train, true).expect("forward");
            let f = out.features.expect("features");
            // Random weights: a plain sum of batch-normalised maps has zero gradient in train
            // mode (sum over the batch of x_hat is 0).
            let wts = Tensor::randn(f.size(), (Kind::Float, Device::Cpu));
            let loss = out.pose.sum(Kind::Float) + (f * wts).sum(Kind::Float);
            loss.backward();
            for (name, var) in net.trainable_variables() {
                let g = var.grad();
                assert!(g.defined(), "{name}: no gradient (train={train})");
                assert!(
                    g.abs().sum(Kind::Float).double_value(&[]) > 0.0,
                    "{name}: zero gradient (train={train})"
                );
            }
            for (name, var) in net.variables() {
                if is_running_stat(&name) {
                    assert!(!var.requires_grad(), "{name}");
                }
            }
        }
        net.set_trainable(false);
        assert!(net.variables().iter().all(|(_, v)| !v.requires_grad()));
        let out = net.forward(&x, false, true).expect("frozen");
        assert!(!out.pose.requires_grad());
        net.set_trainable(true);
        assert!(net
            .trainable_variables()
            .iter()
            .all(|(_, v)| v.requires_grad()));
    }

    #[test]
    fn apr_load_variables_round_trip_and_errors() {
        tch::manual_seed(4);
        let a = AprNet::new(small(), Kind::Float, Device::Cpu).expect("a");
        tch::manual_seed(5);
        let mut b = AprNet::new(small(), Kind::Float, Device::Cpu).expect("b");
        // Make the running statistics differ too.
        tch::no_grad(|| {
            for (n, v) in a.variables() {
                if is_running_stat(&n) {
                    let _ = v.shallow_clone().uniform_(0.5, 1.5);
                }
            }
        });
        let x = images(1, 32, 32, Kind::Float);
        let named = a.variables();
        // Given as float64: converted to the model's dtype (exactly, float32 -> 64 -> 32).
        let doubles: Vec<(String, Tensor)> = named
            .iter()
            .map(|(n, t)| (n.clone(), t.to_kind(Kind::Double)))
            .collect();
        b.load_variables(&doubles).expect("load");
        for ((n, x), (_, y)) in a.variables().iter().zip(b.variables().iter()) {
            assert_eq!(y.kind(), Kind::Float, "{n}");
            assert!(x.equal(y), "{n}");
        }
        let pa = tch::no_grad(|| a.forward(&x, false, true)).expect("a");
        let pb = tch::no_grad(|| b.forward(&x, false, true)).expect("b");
        assert!(pa.pose.equal(&pb.pose));
        assert!(pa
            .features
            .expect("features")
            .equal(&pb.features.expect("features")));
        // Aliasing: variables() sees the loaded values in place.
        let w = b
            .variables()
            .into_iter()
            .find(|v| v.0 == "pose_head.bias")
            .expect("bias")
            .1;
        tch::no_grad(|| {
            let _ = w.shallow_clone().fill_(7.0);
        });
        let pb2 = tch::no_grad(|| b.forward(&x, false, false)).expect("b2");
        assert!((pb2.pose - &pb.pose - 7.0).abs().max().double_value(&[]) < 1e-5);

        let mut missing = shallow(&named);
        let gone = missing.remove(3).0;
        let e = b.load_variables(&missing).expect_err("missing").to_string();
        assert!(e.starts_with(&format!("{gone}: missing")), "{e}");
        let mut wrong = shallow(&named);
        wrong[0].1 = Tensor::zeros([1], (Kind::Float, Device::Cpu));
        let e = b.load_variables(&wrong).expect_err("shape").to_string();
        assert!(e.starts_with(&wrong[0].0) && e.contains("shape"), "{e}");
        let mut extra = shallow(&named);
        extra.push((
            "nope".into(),
            Tensor::zeros([1], (Kind::Float, Device::Cpu)),
        ));
        err_starts(b.load_variables(&extra), "nope");
        let mut twice = shallow(&named);
        twice.push((named[1].0.clone(), named[1].1.shallow_clone()));
        err_starts(b.load_variables(&twice), &named[1].0);
        let mut ints = shallow(&named);
        ints[2].1 = ints[2].1.to_kind(Kind::Int64);
        err_starts(b.load_variables(&ints), &named[2].0);
    }

    #[test]
    fn apr_errors_name_the_argument() {
        for (config, arg) in [
            (
                AprConfig {
                    feature_dim: 0,
                    ..small()
                },
                "feature_dim",
            ),
            (
                AprConfig {
                    adapt_hidden: -1,
                    ..small()
                },
                "adapt_hidden",
            ),
            (
                AprConfig {
                    feature_stride: 0,
                    ..small()
                },
                "feature_stride",
            ),
            (
                AprConfig {
                    feature_stride: 33,
                    ..small()
                },
                "feature_stride",
            ),
        ] {
            err_starts(AprNet::new(config, Kind::Float, Device::Cpu), arg);
        }
        err_starts(AprNet::new(small(), Kind::Int64, Device::Cpu), "dtype");
        err_starts(AprNet::new(small(), Kind::Half, Device::Cpu), "dtype");

        let net = AprNet::new(small(), Kind::Float, Device::Cpu).expect("net");
        let o = (Kind::Float, Device::Cpu);
        for bad in [
            Tensor::zeros([32, 32, 3], o),
            Tensor::zeros([1, 32, 32, 4], o),
            Tensor::zeros([1, 3, 32, 32], o),
            Tensor::zeros([1, 31, 32, 3], o),
            Tensor::zeros([1, 32, 16, 3], o),
            Tensor::zeros([0, 32, 32, 3], o),
            Tensor::zeros([1, 32, 32, 3], (Kind::Int64, Device::Cpu)),
            Tensor::zeros([1, 32, 32, 3], (Kind::Double, Device::Cpu)),
        ] {
            err_starts(net.forward(&bad, false, true), "images");
            err_starts(net.features(&bad, false), "images");
        }
    }
}
