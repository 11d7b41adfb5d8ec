//! APRNet: DFNet / PoseMap's absolute pose regressor, a convolutional backbone with a linear
//! pose head and DFNet's hypercolumn feature extractor.
//!
//! Three backbones ([`Backbone`], [`AprConfig::backbone`]):
//!
//! * [`Backbone::Vgg16`] (the default, DFNet's): torchvision's `vgg16().features`, 13 conv
//!   3x3 pad 1 + ReLU, 5 max-pools 2x2 stride 2. Needs pretrained weights in practice: without
//!   batch norm it hardly trains from scratch.
//! * [`Backbone::Vgg16Bn`]: torchvision's `vgg16_bn().features`, the same with a batch norm
//!   between each conv and its ReLU.
//! * [`Backbone::Compact`]: a small batch-norm network for small images (tens of pixels),
//!   trainable from scratch on a CPU: 5 stages of [conv 3x3 stride 2, conv 3x3 stride 1], each
//!   conv followed by batch norm + ReLU, channels 32, 64, 128, 256, 256 (2.35 M parameters
//!   against VGG-16's 14.7 M). Its stride-2 convs (pad 1) give `ceil(H / 2)`, so stage k's
//!   output is `ceil(H / 2^k)`.
//!
//! ```text
//! images [B, H, W, 3] in [0, 1]
//!   --> NCHW, (x - ImageNet mean) / ImageNet std              (inside the model)
//!   --> backbone; three hypercolumn taps (after their ReLU, before any pool):
//!         vgg16     conv1_2 (features.2, 64 ch, H)    conv3_3 (features.14, 256 ch, H/4)
//!                   conv5_3 (features.28, 512 ch, H/16)
//!         vgg16_bn  conv1_2 (features.3..5, 64 ch, H) conv3_3 (features.20..22, 256 ch, H/4)
//!                   conv5_3 (features.40..42, 512 ch, H/16)
//!         compact   stage 1 (backbone.1, 32 ch, H/2)  stage 3 (backbone.5, 128 ch, H/8)
//!                   stage 5 (backbone.9, 256 ch, H/32)
//!   --> global average pool of the last feature map (after the last pool for VGG, of
//!       backbone.9 for compact) [B, C] --> pose_head: Linear C -> 12, C = 512 (VGG) or
//!       256 (compact) (a row-major 3x4 c2w [R | t]; no activation)
//! taps --> adapt{1,2,3}: conv1 1x1 (C_tap -> adapt_hidden) + ReLU, conv2 5x5 pad 2
//!          (adapt_hidden -> feature_dim), bn BatchNorm2d(feature_dim)
//!      --> at (h, w) = (floor(H / s), floor(W / s)), s = feature_stride: a tap larger than
//!          that along a dimension (conv1_2 for s > 1) is area-averaged down to it along that
//!          dimension *before* its block (the 5x5 conv at full resolution dominates the cost on
//!          CPU); a tap (or what remains of it) smaller than (h, w) is adapted at its
//!          resolution, then resized bilinearly (align_corners = false)
//!      --> stacked [B, 3, feature_dim, h, w]
//! ```
//!
//! Variable names (the checkpoint format, torchvision-compatible for the VGG backbones):
//!
//! * vgg16: `features.{0,2,5,7,10,12,14,17,19,21,24,26,28}.{weight,bias}` (weights
//!   `[out, in, 3, 3]`, as `torchvision.models.vgg16().features`; the indices 1, 3, ... are
//!   ReLUs and 4, 9, 16, 23, 30 the max-pools, which hold no variables).
//! * vgg16_bn: as `torchvision.models.vgg16_bn().features`: convs
//!   `features.{0,3,7,10,14,17,20,24,27,30,34,37,40}.{weight,bias}` (with bias, as
//!   torchvision's), each followed by its batch norm at the next index
//!   (`features.{1,4,8,...,41}.{weight,bias,running_mean,running_var}`) and a ReLU at the one
//!   after; max-pools at 6, 13, 23, 33, 43.
//! * compact: `backbone.{k}.conv.weight` (`[out, in, 3, 3]`, no bias: batch norm follows) and
//!   `backbone.{k}.bn.{weight,bias,running_mean,running_var}`, `k = 0..=9` (even `k`: stride
//!   2; out channels 32, 32, 64, 64, 128, 128, 256, 256, 256, 256).
//! * every backbone: `pose_head.{weight,bias}` (`[12, C]`, `[12]`),
//!   `adapt{1,2,3}.conv1.{weight,bias}`, `adapt{1,2,3}.conv2.{weight,bias}` and
//!   `adapt{1,2,3}.bn.{weight,bias,running_mean,running_var}`.
//!
//! Batch norms: eps 1e-5, momentum 0.1, as `torch.nn.BatchNorm2d`; there is no
//! `num_batches_tracked`. Train mode normalises with the batch statistics and updates the
//! running ones; eval mode uses the running ones. As PyTorch, train mode needs more than one
//! value per channel at each batch norm (`B * h * w > 1`: compact's last stage is 1x1 for
//! 32x32 images, so it needs a batch of 2 there).
//!
//! Initialisation (fresh models; pretrained weights are loaded with
//! [`AprNet::load_variables`]): convolution weights Kaiming-uniform (tch's default, fan-in,
//! ReLU gain), biases `U(-1/sqrt(fan_in), 1/sqrt(fan_in))` as PyTorch; batch norm weight 1,
//! bias 0, running mean 0, running variance 1; `pose_head.weight` `U(-1e-3, 1e-3)` and
//! `pose_head.bias` 0, so that the pose output starts near zero.

use crate::{AprError, Result};
use pm_render::{check, RenderError};
use std::fmt;
use std::str::FromStr;
use tch::{nn, Device, Kind, Tensor};

/// ImageNet channel means (RGB) subtracted inside [`AprNet`].
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];

/// ImageNet channel standard deviations (RGB) dividing inside [`AprNet`].
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// Smallest image height and width: every backbone downsamples by 32 (five 2x2 max-pools or
/// five stride-2 convolutions).
pub const MIN_IMAGE_SIZE: i64 = 32;

/// Number of pose outputs (a row-major 3x4 `[R | t]`).
pub const POSE_DIM: i64 = 12;

/// Bound of the uniform initialisation of `pose_head.weight`.
pub const POSE_HEAD_INIT: f64 = 1e-3;

/// Batch norm epsilon and momentum (PyTorch's defaults).
const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

/// torchvision's VGG-16 (configuration "D"): output channels of each 3x3 conv, 0 for a 2x2
/// max-pool.
const VGG16_CFG: [i64; 18] = [
    64, 64, 0, 128, 128, 0, 256, 256, 256, 0, 512, 512, 512, 0, 512, 512, 512, 0,
];

/// The hypercolumn taps of the VGG backbones: ordinals (among the 13 convs) of conv1_2,
/// conv3_3 and conv5_3 (DFNet's layers).
const VGG_TAPS: [usize; 3] = [1, 6, 12];

/// Output channels of the compact backbone's 5 stages (2 convs each, the first of stride 2).
const COMPACT_STAGES: [i64; 5] = [32, 64, 128, 256, 256];

/// The compact backbone's taps: conv indices `k` (end of stages 1, 3 and 5).
const COMPACT_TAPS: [usize; 3] = [1, 5, 9];

/// The backbone of [`AprNet`] (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Backbone {
    /// torchvision's `vgg16().features` (DFNet's backbone).
    #[default]
    Vgg16,
    /// torchvision's `vgg16_bn().features`.
    Vgg16Bn,
    /// A small batch-norm network (10 convs, 2.35 M parameters) for small images.
    Compact,
}

impl Backbone {
    /// Every backbone.
    pub const ALL: [Self; 3] = [Self::Vgg16, Self::Vgg16Bn, Self::Compact];

    /// The name (`"vgg16"`, `"vgg16_bn"` or `"compact"`), as [`FromStr`] parses it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Vgg16 => "vgg16",
            Self::Vgg16Bn => "vgg16_bn",
            Self::Compact => "compact",
        }
    }

    /// Channels of the three hypercolumn taps (the adaptation blocks' inputs).
    pub fn tap_channels(self) -> [i64; 3] {
        match self {
            Self::Vgg16 | Self::Vgg16Bn => [64, 256, 512],
            Self::Compact => [COMPACT_STAGES[0], COMPACT_STAGES[2], COMPACT_STAGES[4]],
        }
    }

    /// Channels of the last feature map: the pose head's input width.
    pub fn out_channels(self) -> i64 {
        match self {
            Self::Vgg16 | Self::Vgg16Bn => 512,
            Self::Compact => COMPACT_STAGES[4],
        }
    }

    /// The layers, in order.
    fn layers(self) -> Vec<LayerSpec> {
        let mut out = Vec::new();
        match self {
            Self::Vgg16 | Self::Vgg16Bn => {
                let with_bn = self == Self::Vgg16Bn;
                let (mut index, mut ordinal, mut c_in) = (0i64, 0usize, 3i64);
                for c_out in VGG16_CFG {
                    if c_out == 0 {
                        out.push(LayerSpec::Pool);
                        index += 1;
                        continue;
                    }
                    out.push(LayerSpec::Conv {
                        conv: format!("features.{index}"),
                        bn: with_bn.then(|| format!("features.{}", index + 1)),
                        c_in,
                        c_out,
                        stride: 1,
                        bias: true,
                        tap: VGG_TAPS.contains(&ordinal),
                    });
                    // conv, [batch norm,] ReLU.
                    index += if with_bn { 3 } else { 2 };
                    ordinal += 1;
                    c_in = c_out;
                }
            }
            Self::Compact => {
                let mut c_in = 3;
                for k in 0..2 * COMPACT_STAGES.len() {
                    let c_out = COMPACT_STAGES[k / 2];
                    out.push(LayerSpec::Conv {
                        conv: format!("backbone.{k}.conv"),
                        bn: Some(format!("backbone.{k}.bn")),
                        c_in,
                        c_out,
                        stride: if k % 2 == 0 { 2 } else { 1 },
                        bias: false,
                        tap: COMPACT_TAPS.contains(&k),
                    });
                    c_in = c_out;
                }
            }
        }
        out
    }
}

impl fmt::Display for Backbone {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Backbone {
    type Err = AprError;
    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|b| b.as_str() == s)
            .ok_or_else(|| {
                let names: Vec<String> = Self::ALL
                    .iter()
                    .map(|b| format!("{:?}", b.as_str()))
                    .collect();
                config_err(
                    "backbone",
                    format!("expected one of {}, got {s:?}", names.join(", ")),
                )
            })
    }
}

/// One layer of a backbone: a 3x3 convolution (pad 1; variable path, optional batch norm
/// path, channels, stride, bias; hypercolumn tap after its ReLU), or a 2x2 max-pool.
#[derive(Debug, Clone)]
enum LayerSpec {
    Conv {
        conv: String,
        bn: Option<String>,
        c_in: i64,
        c_out: i64,
        stride: i64,
        bias: bool,
        tap: bool,
    },
    Pool,
}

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
    /// The backbone (default [`Backbone::Vgg16`], DFNet's).
    pub backbone: Backbone,
}

impl Default for AprConfig {
    fn default() -> Self {
        Self {
            feature_dim: 128,
            adapt_hidden: 64,
            feature_stride: 2,
            backbone: Backbone::Vgg16,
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

/// A 2-d convolution (`padding = k / 2`), `torch.nn.Conv2d` layout.
#[derive(Debug)]
struct Conv {
    ws: Tensor,
    bs: Option<Tensor>,
    padding: i64,
    stride: i64,
}

impl Conv {
    /// Stride 1, with bias.
    fn new(p: &nn::Path<'_>, c_in: i64, c_out: i64, k: i64) -> Result<Self> {
        Self::with(p, c_in, c_out, k, 1, true)
    }

    fn with(
        p: &nn::Path<'_>,
        c_in: i64,
        c_out: i64,
        k: i64,
        stride: i64,
        bias: bool,
    ) -> Result<Self> {
        let bound = 1.0 / ((c_in * k * k) as f64).sqrt();
        let mut ws = p.f_var(
            "weight",
            &[c_out, c_in, k, k],
            nn::init::DEFAULT_KAIMING_UNIFORM,
        )?;
        // The activations are channels-last (the images arrive `[B, H, W, 3]` and are
        // permuted, not copied), so libtorch's convolution would convert a contiguous weight to
        // that layout on every call and its gradient back (measured on a lego PMNet step:
        // about 7 copies of every weight, 1.09x on the step). The same values, held in that
        // layout from the start; checkpoints store them contiguous.
        tch::no_grad(|| -> Result<()> {
            let cl = ws
                .f_permute([0, 2, 3, 1])?
                .f_contiguous()?
                .f_permute([0, 3, 1, 2])?;
            ws.f_set_data(&cl)?;
            Ok(())
        })?;
        let bs = if bias {
            Some(p.f_var(
                "bias",
                &[c_out],
                nn::Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?)
        } else {
            None
        };
        Ok(Self {
            ws,
            bs,
            padding: k / 2,
            stride,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (p, s) = (self.padding, self.stride);
        Ok(x.f_conv2d(&self.ws, self.bs.as_ref(), [s, s], [p, p], [1, 1], 1)?)
    }

    fn relu(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward(x)?.f_relu()?)
    }
}

/// `torch.nn.BatchNorm2d` (affine, tracked running statistics).
#[derive(Debug)]
struct BatchNorm {
    /// Variable path (for errors).
    name: String,
    ws: Tensor,
    bs: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
}

impl BatchNorm {
    fn new(p: &nn::Path<'_>, channels: i64) -> Result<Self> {
        Ok(Self {
            name: p.components().collect::<Vec<_>>().join("."),
            ws: p.f_var("weight", &[channels], nn::Init::Const(1.0))?,
            bs: p.f_var("bias", &[channels], nn::Init::Const(0.0))?,
            running_mean: p.f_zeros_no_train("running_mean", &[channels])?,
            running_var: p.f_ones_no_train("running_var", &[channels])?,
        })
    }

    /// The first `train_rows` images of `x` with batch statistics (train mode: the running
    /// ones updated from those images alone), the rest with the running statistics (eval).
    fn forward(&self, x: &Tensor, train_rows: i64) -> Result<Tensor> {
        let b = x.size().first().copied().unwrap_or(0);
        if train_rows <= 0 {
            self.forward_all(x, false)
        } else if train_rows >= b {
            self.forward_all(x, true)
        } else {
            // The train rows first: they update the running statistics, which the eval rows
            // then read, as an eval pass after a train pass would (PMNet's rendered views
            // after its real batch).
            let train = self.forward_all(&x.f_narrow(0, 0, train_rows)?, true)?;
            let eval = self.forward_all(&x.f_narrow(0, train_rows, b - train_rows)?, false)?;
            Ok(Tensor::f_cat(&[train, eval], 0)?)
        }
    }

    fn forward_all(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let s = x.size();
        // As torch.nn.functional.batch_norm: one value per channel has no variance (and would
        // make the unbiased running variance NaN).
        if train && s.len() == 4 && s[0] * s[2] * s[3] <= 1 {
            return Err(RenderError::Shape {
                arg: "images".into(),
                expected: format!(
                    "more than one value per channel at batch norm {} in train mode (a batch \
                     of at least 2, or larger images)",
                    self.name
                ),
                got: s,
            }
            .into());
        }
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

/// A backbone convolution with its optional batch norm, then ReLU.
#[derive(Debug)]
struct ConvBn {
    conv: Conv,
    bn: Option<BatchNorm>,
    /// A hypercolumn tap is taken after the ReLU.
    tap: bool,
}

impl ConvBn {
    fn forward(&self, x: &Tensor, train_rows: i64) -> Result<Tensor> {
        let y = self.conv.forward(x)?;
        let y = match &self.bn {
            Some(bn) => bn.forward(&y, train_rows)?,
            None => y,
        };
        Ok(y.f_relu()?)
    }
}

/// A backbone layer.
#[derive(Debug)]
enum Layer {
    Conv(ConvBn),
    Pool,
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

    fn forward(&self, x: &Tensor, train_rows: i64) -> Result<Tensor> {
        let h = self.conv1.relu(x)?;
        self.bn.forward(&self.conv2.forward(&h)?, train_rows)
    }
}

/// Output of [`AprNet::forward`].
#[derive(Debug)]
pub struct AprOutput {
    /// The 12 pose numbers `[B, 12]` (row-major 3x4 c2w `[R | t]`).
    pub pose: Tensor,
    /// The adapted hypercolumn features `[B, 3, feature_dim, h, w]` (the three taps, shallow
    /// to deep: conv1_2, conv3_3, conv5_3 for VGG), when asked for.
    pub features: Option<Tensor>,
}

/// APRNet: a backbone, linear pose head, DFNet feature extractor (see the module docs).
#[derive(Debug)]
pub struct AprNet {
    config: AprConfig,
    kind: Kind,
    vs: nn::VarStore,
    /// The backbone's layers, in order.
    layers: Vec<Layer>,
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
        let mut layers = Vec::new();
        for spec in config.backbone.layers() {
            layers.push(match spec {
                LayerSpec::Conv {
                    conv,
                    bn,
                    c_in,
                    c_out,
                    stride,
                    bias,
                    tap,
                } => Layer::Conv(ConvBn {
                    conv: Conv::with(&sub_path(&root, &conv), c_in, c_out, 3, stride, bias)?,
                    bn: match bn {
                        Some(path) => Some(BatchNorm::new(&sub_path(&root, &path), c_out)?),
                        None => None,
                    },
                    tap,
                }),
                LayerSpec::Pool => Layer::Pool,
            });
        }
        let head = root.sub("pose_head");
        let pose_head_ws = head.f_var(
            "weight",
            &[POSE_DIM, config.backbone.out_channels()],
            nn::Init::Uniform {
                lo: -POSE_HEAD_INIT,
                up: POSE_HEAD_INIT,
            },
        )?;
        let pose_head_bs = head.f_var("bias", &[POSE_DIM], nn::Init::Const(0.0))?;
        let taps = config.backbone.tap_channels();
        let adapt = [
            Adapt::new(&root.sub("adapt1"), taps[0], &config)?,
            Adapt::new(&root.sub("adapt2"), taps[1], &config)?,
            Adapt::new(&root.sub("adapt3"), taps[2], &config)?,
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
            layers,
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
    /// `train` selects the batch norms' mode (the adaptation blocks' and, for vgg16_bn and
    /// compact, the backbone's): batch statistics, updating the running ones (train; needs more
    /// than one value per channel at each, see the module docs), or the running statistics
    /// (eval). Without `with_features` the adaptation blocks do not run, so their running
    /// statistics stay unchanged.
    pub fn forward(&self, images: &Tensor, train: bool, with_features: bool) -> Result<AprOutput> {
        let b = images.size().first().copied().unwrap_or(0);
        self.forward_split(images, if train { b } else { 0 }, with_features)
    }

    /// [`Self::forward`] with the batch norms in train mode for the first `train_rows` images
    /// (batch statistics of those images alone, which alone update the running ones) and in
    /// eval mode for the rest (the running statistics as they stand after that update): one
    /// pass where a training step would run a batch of real images in train mode and then a
    /// batch of rendered ones in eval mode (PMNet's RVS views), with the same values up to
    /// float rounding, the convolutions running once on the whole batch. `train_rows` in
    /// `0..=B` (0: eval, `B`: train).
    pub fn forward_split(
        &self,
        images: &Tensor,
        train_rows: i64,
        with_features: bool,
    ) -> Result<AprOutput> {
        let (h, w) = self.check_images(images)?;
        let b = images.size()[0];
        if !(0..=b).contains(&train_rows) {
            return Err(config_err(
                "train_rows",
                format!("{train_rows}: expected 0..={b} (the images in train mode)"),
            ));
        }
        let train = train_rows;
        let mut x = images
            .f_permute([0, 3, 1, 2])?
            .f_sub(&self.mean)?
            .f_div(&self.std)?;
        let mut taps: Vec<Tensor> = Vec::with_capacity(3);
        for layer in &self.layers {
            match layer {
                Layer::Conv(c) => {
                    x = c.forward(&x, train)?;
                    if with_features && c.tap {
                        taps.push(x.shallow_clone());
                    }
                }
                Layer::Pool => {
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
                // A tap larger than the output along a dimension (conv1_2 when
                // feature_stride > 1) is area-averaged down along it *before* its block: the
                // 5x5 convolution then runs at the output resolution (4x cheaper at stride 2).
                // What is smaller is adapted at its own resolution and upsampled afterwards.
                let ts = tap.size();
                let inner = [ts[2].min(size[0]), ts[3].min(size[1])];
                let tap = if inner != [ts[2], ts[3]] {
                    tap.f_adaptive_avg_pool2d(inner)?
                } else {
                    tap.shallow_clone()
                };
                let f = block.forward(&tap, train)?;
                levels.push(if inner == size {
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
                    "H and W >= {MIN_IMAGE_SIZE} ([B, H, W, 3]; the backbone downsamples by 32)"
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

/// The sub-path of `root` at a dotted `path` (`"features.3"`: tch's `sub` takes one component).
fn sub_path<'a>(root: &nn::Path<'a>, path: &str) -> nn::Path<'a> {
    let mut parts = path.split('.');
    let first = root.sub(parts.next().unwrap_or_default());
    parts.fold(first, |p, c| p.sub(c))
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
            backbone: Backbone::Vgg16,
        }
    }

    fn small_with(backbone: Backbone) -> AprConfig {
        AprConfig {
            backbone,
            ..small()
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
    fn conv_weights_are_channels_last_and_change_no_value() {
        tch::manual_seed(4);
        let net = AprNet::new(small(), Kind::Float, Device::Cpu).expect("net");
        let x = images(2, 32, 32, Kind::Float);
        let weights: Vec<(String, Tensor)> = net
            .variables()
            .into_iter()
            .filter(|(n, v)| n.ends_with("weight") && v.dim() == 4)
            .collect();
        let spatial: Vec<&(String, Tensor)> =
            weights.iter().filter(|(_, v)| v.size()[2] > 1).collect();
        assert!(!spatial.is_empty());
        for (n, v) in &spatial {
            // Channels-last strides: the input channel is the innermost dimension.
            let (size, stride) = (v.size(), v.stride());
            assert_eq!(stride[1], 1, "{n}: strides {stride:?}");
            assert_eq!(stride[3], size[1], "{n}: strides {stride:?}");
        }
        let run = || -> (Tensor, Tensor, Vec<Tensor>) {
            for (_, v) in &weights {
                v.shallow_clone().zero_grad();
            }
            let out = net.forward(&x, true, true).expect("forward");
            let loss = out.pose.square().sum(Kind::Float)
                + out.features.as_ref().expect("features").sum(Kind::Float);
            loss.backward();
            let grads = weights.iter().map(|(_, v)| v.grad().copy()).collect();
            (
                out.pose.detach(),
                out.features.expect("features").detach(),
                grads,
            )
        };
        let (p0, f0, g0) = run();
        // The same values in the contiguous layout give the same outputs and gradients.
        tch::no_grad(|| {
            for (_, v) in &weights {
                let mut w = v.shallow_clone();
                let c = w.contiguous().copy();
                w.set_data(&c);
            }
        });
        assert!(weights.iter().all(|(_, v)| v.is_contiguous()));
        let (p1, f1, g1) = run();
        assert!(p0.equal(&p1));
        assert!(f0.equal(&f1));
        for ((n, _), (a, b)) in weights.iter().zip(g0.iter().zip(g1.iter())) {
            assert!(a.equal(b), "{n}: gradient differs");
        }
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
    fn apr_split_batch_norm_equals_a_train_then_an_eval_pass() {
        // forward_split(x, k): the first k images in train mode, the rest in eval mode, one
        // pass; against two nets with the same variables, the first running a train pass on
        // x[..k] and then an eval pass on x[k..]: outputs, gradients and running statistics.
        tch::manual_seed(5);
        for backbone in Backbone::ALL {
            let one = AprNet::new(small_with(backbone), Kind::Float, Device::Cpu).expect("net");
            let mut two = AprNet::new(small_with(backbone), Kind::Float, Device::Cpu).expect("net");
            two.load_variables(&copies(&one.variables())).expect("load");
            let x = images(5, 36, 40, Kind::Float);
            let loss = |pose: &Tensor, f: &Tensor| {
                let w = Tensor::arange(12, (Kind::Float, Device::Cpu))
                    .f_sin()
                    .expect("w");
                (pose * w).sum(Kind::Float) + f.square().mean(Kind::Float)
            };
            let a = one.forward_split(&x, 3, true).expect("split");
            let (fa, pa) = (a.features.expect("features"), a.pose);
            loss(&pa, &fa).backward();
            let t = two.forward(&x.narrow(0, 0, 3), true, true).expect("train");
            let e = two.forward(&x.narrow(0, 3, 2), false, true).expect("eval");
            let pb = Tensor::cat(&[t.pose, e.pose], 0);
            let fb = Tensor::cat(&[t.features.expect("f"), e.features.expect("f")], 0);
            loss(&pb, &fb).backward();
            assert!(
                pa.allclose(&pb, 1e-5, 1e-6, false),
                "{backbone}: poses differ"
            );
            assert!(
                fa.allclose(&fb, 1e-5, 1e-6, false),
                "{backbone}: features differ"
            );
            for ((n, va), (_, vb)) in one.variables().iter().zip(two.variables().iter()) {
                assert!(
                    va.allclose(vb, 1e-5, 1e-6, false),
                    "{backbone} {n}: values differ"
                );
                let (ga, gb) = (va.grad(), vb.grad());
                assert_eq!(ga.defined(), gb.defined(), "{backbone} {n}");
                if ga.defined() {
                    assert!(
                        ga.allclose(&gb, 1e-4, 1e-6, false),
                        "{backbone} {n}: gradient"
                    );
                }
            }
            // 0 and B are the eval and train modes.
            let ev = tch::no_grad(|| one.forward(&x, false, true)).expect("eval");
            let sp = tch::no_grad(|| one.forward_split(&x, 0, true)).expect("split 0");
            assert!(ev.pose.equal(&sp.pose));
            for bad in [-1, 6] {
                err_starts(one.forward_split(&x, bad, false), "train_rows");
            }
        }
    }

    #[test]
    fn apr_gradients_reach_every_trainable_variable() {
        tch::manual_seed(3);
        for backbone in Backbone::ALL {
            let net = AprNet::new(small_with(backbone), Kind::Float, Device::Cpu).expect("net");
            let x = images(2, 36, 40, Kind::Float);
            for train in [true, false] {
                for (_, v) in net.variables() {
                    let mut g = v.grad();
                    if g.defined() {
                        let _ = g.zero_();
                    }
                }
                let out = net.forward(&x, train, true).expect("forward");
                let f = out.features.expect("features");
                // Random weights: a plain sum of batch-normalised maps has zero gradient in
                // train mode (sum over the batch of x_hat is 0).
                let wts = Tensor::randn(f.size(), (Kind::Float, Device::Cpu));
                let pw = Tensor::randn(out.pose.size(), (Kind::Float, Device::Cpu));
                let loss = (out.pose * pw).sum(Kind::Float) + (f * wts).sum(Kind::Float);
                loss.backward();
                for (name, var) in net.trainable_variables() {
                    let g = var.grad();
                    assert!(
                        g.defined(),
                        "{backbone} {name}: no gradient (train={train})"
                    );
                    assert!(
                        g.abs().sum(Kind::Float).double_value(&[]) > 0.0,
                        "{backbone} {name}: zero gradient (train={train})"
                    );
                }
                for (name, var) in net.variables() {
                    if is_running_stat(&name) {
                        assert!(!var.requires_grad(), "{name}");
                    }
                }
            }
        }
        let mut net = AprNet::new(small(), Kind::Float, Device::Cpu).expect("net");
        let x = images(2, 32, 32, Kind::Float);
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

    /// torchvision's `vgg16_bn().features`, written out by hand: (index of each conv, in,
    /// out channels); its batch norm is at index + 1, the ReLU at + 2, max-pools at 6, 13, 23,
    /// 33 and 43.
    const TORCHVISION_VGG16_BN_CONVS: [(i64, i64, i64); 13] = [
        (0, 3, 64),
        (3, 64, 64),
        (7, 64, 128),
        (10, 128, 128),
        (14, 128, 256),
        (17, 256, 256),
        (20, 256, 256),
        (24, 256, 512),
        (27, 512, 512),
        (30, 512, 512),
        (34, 512, 512),
        (37, 512, 512),
        (40, 512, 512),
    ];

    fn shapes(net: &AprNet, prefix: &str) -> Vec<(String, Vec<i64>)> {
        let mut v: Vec<(String, Vec<i64>)> = net
            .variables()
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(n, t)| (n.clone(), t.size()))
            .collect();
        v.sort();
        v
    }

    fn sorted(mut v: Vec<(String, Vec<i64>)>) -> Vec<(String, Vec<i64>)> {
        v.sort();
        v
    }

    /// Parameters of the pose head and the three adaptation blocks (feature_dim 8,
    /// adapt_hidden 4) for taps of `c` channels and a last map of `last` channels.
    fn head_and_adapt(c: [i64; 3], last: i64) -> i64 {
        let adapt: i64 = c.iter().map(|c| c * 4 + 4 + 4 * 8 * 25 + 8 + 2 * 8).sum();
        last * 12 + 12 + adapt
    }

    #[test]
    fn apr_vgg16_bn_names_match_torchvision() {
        let net =
            AprNet::new(small_with(Backbone::Vgg16Bn), Kind::Float, Device::Cpu).expect("net");
        let mut expected = Vec::new();
        for (i, c_in, c_out) in TORCHVISION_VGG16_BN_CONVS {
            expected.push((format!("features.{i}.weight"), vec![c_out, c_in, 3, 3]));
            expected.push((format!("features.{i}.bias"), vec![c_out]));
            for s in ["weight", "bias", "running_mean", "running_var"] {
                expected.push((format!("features.{}.{s}", i + 1), vec![c_out]));
            }
        }
        assert_eq!(shapes(&net, "features."), sorted(expected));
        let head = shapes(&net, "pose_head.");
        assert_eq!(
            head,
            sorted(vec![
                ("pose_head.weight".into(), vec![12, 512]),
                ("pose_head.bias".into(), vec![12]),
            ])
        );
        for (i, c) in [(1, 64), (2, 256), (3, 512)] {
            assert_eq!(
                shapes(&net, &format!("adapt{i}.conv1.weight")),
                [(format!("adapt{i}.conv1.weight"), vec![4, c, 1, 1])]
            );
        }
        // 14,723,136: torchvision's vgg16_bn (138,365,992) less its classifier (123,642,856).
        assert_eq!(
            net.parameter_count(),
            14_723_136 + head_and_adapt([64, 256, 512], 512)
        );
        // 13 backbone + 3 adaptation batch norms, two running statistics each.
        let stats = net
            .variables()
            .iter()
            .filter(|(n, _)| is_running_stat(n))
            .count();
        assert_eq!(stats, 32);
        assert_eq!(net.config().backbone, Backbone::Vgg16Bn);
    }

    #[test]
    fn apr_compact_names_and_shapes() {
        let net =
            AprNet::new(small_with(Backbone::Compact), Kind::Float, Device::Cpu).expect("net");
        assert!(shapes(&net, "features.").is_empty());
        let channels = [32, 32, 64, 64, 128, 128, 256, 256, 256, 256];
        let mut expected = Vec::new();
        let mut c_in = 3;
        for (k, c) in channels.into_iter().enumerate() {
            expected.push((format!("backbone.{k}.conv.weight"), vec![c, c_in, 3, 3]));
            for s in ["weight", "bias", "running_mean", "running_var"] {
                expected.push((format!("backbone.{k}.bn.{s}"), vec![c]));
            }
            c_in = c;
        }
        assert_eq!(shapes(&net, "backbone."), sorted(expected));
        assert_eq!(
            shapes(&net, "pose_head."),
            sorted(vec![
                ("pose_head.weight".into(), vec![12, 256]),
                ("pose_head.bias".into(), vec![12]),
            ])
        );
        for (i, c) in [(1, 32), (2, 128), (3, 256)] {
            assert_eq!(
                shapes(&net, &format!("adapt{i}.conv1.weight")),
                [(format!("adapt{i}.conv1.weight"), vec![4, c, 1, 1])]
            );
        }
        // Convs: 9 * (3*32 + 32*32 + 32*64 + 64*64 + 64*128 + 128*128 + 128*256 + 3*256*256);
        // batch norms: 2 * 1472.
        let convs = 9 * (96 + 1024 + 2048 + 4096 + 8192 + 16384 + 32768 + 3 * 65536);
        assert_eq!(convs, 2_350_944);
        assert_eq!(
            net.parameter_count(),
            convs + 2944 + head_and_adapt([32, 128, 256], 256)
        );
    }

    #[test]
    fn apr_backbone_output_shapes() {
        tch::manual_seed(6);
        for backbone in Backbone::ALL {
            for stride in [1, 2, 3] {
                let config = AprConfig {
                    feature_stride: stride,
                    ..small_with(backbone)
                };
                let net = AprNet::new(config, Kind::Float, Device::Cpu).expect("net");
                let sizes: &[(i64, i64)] = if stride == 2 {
                    &[(50, 50), (45, 80), (32, 32), (33, 64)]
                } else {
                    &[(50, 50), (45, 80)]
                };
                for &(h, w) in sizes {
                    let x = images(2, h, w, Kind::Float);
                    for train in [false, true] {
                        let out = tch::no_grad(|| net.forward(&x, train, true)).expect("forward");
                        assert_eq!(out.pose.size(), [2, 12], "{backbone} {h}x{w}");
                        assert_eq!(
                            out.features.as_ref().map(Tensor::size),
                            Some(vec![2, 3, 8, h / stride, w / stride]),
                            "{backbone} {h}x{w} stride {stride}"
                        );
                        let f = out.features.expect("features");
                        assert!(
                            f.isfinite().all().int64_value(&[]) == 1,
                            "{backbone} {h}x{w}"
                        );
                    }
                }
            }
        }
        // A compact tap larger along one dimension and smaller along the other: stage 3 of
        // 33x64 is 5x8, the output at stride 7 is 4x9.
        let net = AprNet::new(
            AprConfig {
                feature_stride: 7,
                ..small_with(Backbone::Compact)
            },
            Kind::Float,
            Device::Cpu,
        )
        .expect("net");
        let f = tch::no_grad(|| net.features(&images(1, 33, 64, Kind::Float), false))
            .expect("features");
        assert_eq!(f.size(), [1, 3, 8, 4, 9]);
    }

    #[test]
    fn apr_backbone_batch_norm_modes() {
        tch::manual_seed(7);
        for backbone in [Backbone::Vgg16Bn, Backbone::Compact] {
            let net = AprNet::new(small_with(backbone), Kind::Float, Device::Cpu).expect("net");
            let stats = || -> Vec<(String, Tensor)> {
                copies(
                    &net.variables()
                        .into_iter()
                        .filter(|(n, _)| is_running_stat(n) && !n.starts_with("adapt"))
                        .collect::<Vec<_>>(),
                )
            };
            let before = stats();
            assert_eq!(
                before.len(),
                if backbone == Backbone::Compact {
                    20
                } else {
                    26
                }
            );
            let x = images(2, 40, 40, Kind::Float);
            let e1 = tch::no_grad(|| net.forward(&x, false, false)).expect("eval");
            for ((n, a), (_, b)) in before.iter().zip(stats().iter()) {
                assert!(a.equal(b), "{backbone}: {n} changed in eval mode");
            }
            // Train mode: the backbone's statistics change (with or without features) and the
            // output differs from eval mode (batch statistics, not the initial 0 / 1).
            let t = tch::no_grad(|| net.forward(&x, true, false)).expect("train");
            for ((n, a), (_, b)) in before.iter().zip(stats().iter()) {
                assert!(!a.equal(b), "{backbone}: {n} did not change in train mode");
            }
            assert!(!t.pose.equal(&e1.pose), "{backbone}");
            // Eval mode again: deterministic, with the updated running statistics.
            let after = stats();
            let e2 = tch::no_grad(|| net.forward(&x, false, false)).expect("eval");
            let e3 = tch::no_grad(|| net.forward(&x, false, false)).expect("eval");
            assert!(e2.pose.equal(&e3.pose));
            assert!(!e2.pose.equal(&e1.pose), "{backbone}");
            for ((n, a), (_, b)) in after.iter().zip(stats().iter()) {
                assert!(a.equal(b), "{backbone}: {n} changed in eval mode");
            }
        }
        // One value per channel at a batch norm in train mode is refused (compact: 1x1 at the
        // last stage of a 32x32 image), as PyTorch does; eval mode and a batch of 2 are fine.
        let net =
            AprNet::new(small_with(Backbone::Compact), Kind::Float, Device::Cpu).expect("net");
        let one = images(1, 32, 32, Kind::Float);
        let e = net.forward(&one, true, false).expect_err("1x1").to_string();
        assert!(
            e.starts_with("images: ") && e.contains("backbone.8.bn"),
            "{e}"
        );
        net.forward(&one, false, true).expect("eval");
        net.forward(&images(2, 32, 32, Kind::Float), true, true)
            .expect("batch of 2");
        net.forward(&images(1, 33, 32, Kind::Float), true, true)
            .expect("2x1");
    }

    #[test]
    fn apr_backbone_names_parse() {
        for b in Backbone::ALL {
            assert_eq!(b.as_str().parse::<Backbone>().expect("parse"), b);
            assert_eq!(b.to_string(), b.as_str());
        }
        assert_eq!(
            ["vgg16", "vgg16_bn", "compact"].map(|s| s.parse::<Backbone>().expect("p")),
            [Backbone::Vgg16, Backbone::Vgg16Bn, Backbone::Compact]
        );
        assert_eq!(Backbone::default(), Backbone::Vgg16);
        assert_eq!(AprConfig::default().backbone, Backbone::Vgg16);
        for bad in ["VGG16", "vgg16bn", "", "resnet"] {
            let e = bad.parse::<Backbone>().expect_err("bad");
            assert!(matches!(&e, AprError::Config { arg, .. } if arg == "backbone"));
            let msg = e.to_string();
            assert!(msg.starts_with("backbone: "), "{msg}");
            for name in ["\"vgg16\"", "\"vgg16_bn\"", "\"compact\""] {
                assert!(msg.contains(name), "{msg}");
            }
            assert!(msg.contains(&format!("{bad:?}")), "{msg}");
        }
    }
}
