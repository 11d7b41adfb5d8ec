//! Volumetric compositing (NeRF's quadrature of the volume rendering integral).
//!
//! For a ray with samples `i = 0..N` at distances `t_i`, densities `sigma_i` and interval
//! lengths `delta_i` (NeRF-W convention: `delta_i = t_{i+1} - t_i`, the last interval being
//! "infinite", e.g. `1e10`):
//!
//! ```text
//! alpha_i = 1 - exp(-sigma_i * delta_i)
//! T_i     = exp(-sum_{j<i} sigma_j * delta_j)       (transmittance before sample i)
//! w_i     = T_i * alpha_i
//! C       = sum_i w_i * v_i  (+ (1 - sum_i w_i) * background)
//! ```
//!
//! The same weights integrate colour (`C = 3`) and pose features (`C = 256`, the PoseMap).
//! This module is written with tch ops: it runs on any device and is differentiable through
//! libtorch's autograd with respect to every input.

use crate::check;
use crate::error::{RenderError, Result};
use tch::Tensor;

/// Optional inputs of [`composite`].
#[derive(Debug, Default, Clone, Copy)]
pub struct CompositeOptions<'a> {
    /// Sample distances `t` along each ray, `[R, N]`, used for the expected depth. Without it
    /// depth is measured from the first sample: `t_i = sum_{j<i} delta_j`.
    pub t: Option<&'a Tensor>,
    /// Background value blended in with the leftover transmittance, `[C]` or `[R, C]`.
    pub background: Option<&'a Tensor>,
}

/// Everything [`composite`] computes.
#[derive(Debug)]
pub struct Composited {
    /// Composited values (colour or features), `[R, C]`.
    pub values: Tensor,
    /// Per-sample weights `w_i = T_i * alpha_i`, `[R, N]`.
    pub weights: Tensor,
    /// Transmittance before each sample `T_i`, `[R, N]`.
    pub transmittance: Tensor,
    /// Accumulated opacity `sum_i w_i`, `[R]`.
    pub opacity: Tensor,
    /// Expected depth `sum_i w_i t_i` (not normalised by opacity), `[R]`.
    pub depth: Tensor,
}

/// Validated sizes of a compositing call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CompositeShape {
    /// Number of rays.
    pub rays: i64,
    /// Samples per ray.
    pub samples: i64,
    /// Channels per sample.
    pub channels: i64,
}

/// Check shapes, dtypes, devices and values of a compositing call, naming the bad argument.
pub fn validate(
    sigma: &Tensor,
    deltas: &Tensor,
    values: &Tensor,
    opts: &CompositeOptions<'_>,
) -> Result<CompositeShape> {
    let shape = validate_layout(sigma, deltas, values, opts)?;
    if let Some(t) = opts.t {
        check::finite("t", t, None)?;
    }
    if let Some(bg) = opts.background {
        check::finite("background", bg, None)?;
    }
    check::finite("sigma", sigma, Some(0.0))?;
    check::finite("deltas", deltas, Some(0.0))?;
    Ok(shape)
}

/// The metadata-only part of [`validate`]: shapes, dtypes and devices (no pass over the data).
pub fn validate_layout(
    sigma: &Tensor,
    deltas: &Tensor,
    values: &Tensor,
    opts: &CompositeOptions<'_>,
) -> Result<CompositeShape> {
    let s = check::ndim("sigma", sigma, 2, "[R, N]")?;
    check::non_empty("sigma", &s, "[R, N]")?;
    let kind = check::floating("sigma", sigma)?;
    let device = sigma.device();

    let d = check::ndim("deltas", deltas, 2, "[R, N]")?;
    if d != s {
        return Err(RenderError::Shape {
            arg: "deltas".into(),
            expected: format!("shape {s:?} (the shape [R, N] of sigma)"),
            got: d,
        });
    }
    check::same_kind("deltas", deltas, "sigma", kind)?;
    check::same_device("deltas", deltas, "sigma", device)?;

    let v = check::ndim("values", values, 3, "[R, N, C]")?;
    if v[..2] != s[..] {
        return Err(RenderError::Shape {
            arg: "values".into(),
            expected: format!(
                "shape [{}, {}, C] ([R, N] of sigma, then channels)",
                s[0], s[1]
            ),
            got: v,
        });
    }
    check::non_empty("values", &v, "[R, N, C]")?;
    check::same_kind("values", values, "sigma", kind)?;
    check::same_device("values", values, "sigma", device)?;

    if let Some(t) = opts.t {
        let ts = check::ndim("t", t, 2, "[R, N]")?;
        if ts != s {
            return Err(RenderError::Shape {
                arg: "t".into(),
                expected: format!("shape {s:?} (the shape [R, N] of sigma)"),
                got: ts,
            });
        }
        check::same_kind("t", t, "sigma", kind)?;
        check::same_device("t", t, "sigma", device)?;
    }
    if let Some(bg) = opts.background {
        let bs = bg.size();
        let ok = bs == [v[2]] || bs == [s[0], v[2]];
        if !ok {
            return Err(RenderError::Shape {
                arg: "background".into(),
                expected: format!("shape [{}] or [{}, {}] ([C] or [R, C])", v[2], s[0], v[2]),
                got: bs,
            });
        }
        check::same_kind("background", bg, "sigma", kind)?;
        check::same_device("background", bg, "sigma", device)?;
    }
    Ok(CompositeShape {
        rays: s[0],
        samples: s[1],
        channels: v[2],
    })
}

/// Exclusive cumulative sum along dim 1: `out_i = sum_{j<i} x_j`, exactly 0 at `i = 0`.
pub fn exclusive_cumsum(x: &Tensor) -> Result<Tensor> {
    let size = x.size();
    let (rays, samples) = (size[0], size[1]);
    let zeros = Tensor::f_zeros([rays, 1], (x.f_kind()?, x.device()))?;
    let inclusive = x.f_cumsum(1, None)?;
    Ok(Tensor::f_cat(
        &[zeros, inclusive.f_narrow(1, 0, samples - 1)?],
        1,
    )?)
}

/// Which implementation computes a compositing call.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    /// [`Backend::Fused`] for CPU float32 inputs that need no gradient (any width: its
    /// forward is the fastest measured, BENCHMARKS.md), else [`Backend::Torch`] (the fused
    /// outputs carry no autograd graph in Rust). The Python binding also picks the fused
    /// kernel for inputs of at most [`FUSED_MAX_AUTO_CHANNELS`] channels that need gradients:
    /// it wires the hand-written backward in as a `torch.autograd.Function`.
    #[default]
    Auto,
    /// tch ops: any device and dtype, differentiable through libtorch's autograd.
    Torch,
    /// The fused Rust CPU kernel ([`crate::fused`]): float32/float64 on CPU. Its outputs carry
    /// no autograd graph in Rust; gradients come from [`crate::fused::composite_backward`].
    Fused,
}

impl std::str::FromStr for Backend {
    type Err = RenderError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "auto" => Ok(Self::Auto),
            "torch" => Ok(Self::Torch),
            "fused" => Ok(Self::Fused),
            other => Err(RenderError::value(
                "backend",
                format!("expected \"auto\", \"torch\" or \"fused\", got {other:?}"),
            )),
        }
    }
}

/// Widest `values` (channels) for which the Python binding's `backend="auto"` picks the fused
/// kernel when gradients are needed: its forward + backward measured faster than libtorch's
/// for colour (C = 3) and, since the channel-blocked forward, for the PoseMap's 256 channels
/// (BENCHMARKS.md, *composite*); wider features were not measured and go to libtorch.
pub const FUSED_MAX_AUTO_CHANNELS: i64 = 256;

/// Resolve [`Backend::Auto`] for these inputs.
pub fn resolve_backend(
    backend: Backend,
    sigma: &Tensor,
    deltas: &Tensor,
    values: &Tensor,
    opts: &CompositeOptions<'_>,
) -> Backend {
    match backend {
        Backend::Auto => {
            let cpu_f32 = sigma.device() == tch::Device::Cpu
                && matches!(sigma.f_kind(), Ok(tch::Kind::Float));
            let grad = [
                Some(sigma),
                Some(deltas),
                Some(values),
                opts.t,
                opts.background,
            ]
            .into_iter()
            .flatten()
            .any(Tensor::requires_grad);
            if cpu_f32 && !grad {
                Backend::Fused
            } else {
                Backend::Torch
            }
        }
        other => other,
    }
}

/// [`composite`] with an explicit [`Backend`]. Both backends agree to float rounding.
pub fn composite_with(
    sigma: &Tensor,
    deltas: &Tensor,
    values: &Tensor,
    opts: &CompositeOptions<'_>,
    backend: Backend,
) -> Result<Composited> {
    match resolve_backend(backend, sigma, deltas, values, opts) {
        Backend::Fused => crate::fused::composite(sigma, deltas, values, opts),
        _ => composite(sigma, deltas, values, opts),
    }
}

/// Composite `values` `[R, N, C]` along each ray with densities `sigma` `[R, N]` and interval
/// lengths `deltas` `[R, N]`. See the module documentation for the formulas.
///
/// Errors name the argument that is wrong: shapes, dtypes (floating point, all alike),
/// devices (all alike), NaN/inf or negative `sigma`/`deltas`, and non-finite values (detected on
/// the composited result).
pub fn composite(
    sigma: &Tensor,
    deltas: &Tensor,
    values: &Tensor,
    opts: &CompositeOptions<'_>,
) -> Result<Composited> {
    validate(sigma, deltas, values, opts)?;
    let out = composite_unchecked(sigma, deltas, values, opts)?;
    check::finite_output("values", &out.values)?;
    Ok(out)
}

/// [`composite`] without validation, for callers that have already validated their inputs.
pub fn composite_unchecked(
    sigma: &Tensor,
    deltas: &Tensor,
    values: &Tensor,
    opts: &CompositeOptions<'_>,
) -> Result<Composited> {
    let tau = sigma.f_mul(deltas)?;
    // 1 - exp(-tau), accurate for small tau.
    let alpha = tau.f_neg()?.f_expm1()?.f_neg()?;
    let transmittance = exclusive_cumsum(&tau)?.f_neg()?.f_exp()?;
    let weights = transmittance.f_mul(&alpha)?;
    // [R, 1, N] x [R, N, C] -> [R, C]: a batched matrix product, the fastest tch form.
    let mut out = weights.f_unsqueeze(1)?.f_matmul(values)?.f_squeeze_dim(1)?;
    let opacity = weights.f_sum_dim_intlist(-1, false, None)?;
    let depth = match opts.t {
        Some(t) => weights.f_mul(t)?.f_sum_dim_intlist(-1, false, None)?,
        None => weights
            .f_mul(&exclusive_cumsum(deltas)?)?
            .f_sum_dim_intlist(-1, false, None)?,
    };
    if let Some(bg) = opts.background {
        let leftover = opacity.f_neg()?.f_add_scalar(1.0)?.f_unsqueeze(-1)?;
        out = out.f_add(&leftover.f_mul(bg)?)?;
    }
    Ok(Composited {
        values: out,
        weights,
        transmittance,
        opacity,
        depth,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    fn opts() -> (Kind, Device) {
        (Kind::Double, Device::Cpu)
    }

    #[test]
    fn auto_picks_fused_for_cpu_float32_without_gradients_at_any_width() {
        let f32s = (Kind::Float, Device::Cpu);
        let (sigma, deltas) = (Tensor::ones([2, 4], f32s), Tensor::ones([2, 4], f32s));
        let o = CompositeOptions::default();
        for c in [3, FUSED_MAX_AUTO_CHANNELS + 1, 256] {
            let values = Tensor::ones([2, 4, c], f32s);
            let got = resolve_backend(Backend::Auto, &sigma, &deltas, &values, &o);
            assert_eq!(got, Backend::Fused, "C = {c}");
            let grad = values.set_requires_grad(true);
            let got = resolve_backend(Backend::Auto, &sigma, &deltas, &grad, &o);
            assert_eq!(got, Backend::Torch, "C = {c} with a gradient");
        }
        let f64s = Tensor::ones([2, 4, 3], opts());
        let (s64, d64) = (Tensor::ones([2, 4], opts()), Tensor::ones([2, 4], opts()));
        assert_eq!(
            resolve_backend(Backend::Auto, &s64, &d64, &f64s, &o),
            Backend::Torch
        );
        assert_eq!(
            resolve_backend(Backend::Torch, &sigma, &deltas, &f64s, &o),
            Backend::Torch
        );
    }

    #[test]
    fn single_opaque_sample_takes_its_value() {
        // One sample of huge density: weight 1, value copied, depth = its t.
        let sigma = Tensor::from_slice(&[1e6f64, 1.0]).view([1, 2]);
        let deltas = Tensor::from_slice(&[1.0f64, 1.0]).view([1, 2]);
        let values = Tensor::from_slice(&[0.25f64, 0.5, 0.75, 9.0, 9.0, 9.0]).view([1, 2, 3]);
        let t = Tensor::from_slice(&[2.0f64, 3.0]).view([1, 2]);
        let out = composite(
            &sigma,
            &deltas,
            &values,
            &CompositeOptions {
                t: Some(&t),
                background: None,
            },
        )
        .expect("composite");
        let v: Vec<f64> = out.values.view([-1]).try_into().expect("vec");
        approx::assert_abs_diff_eq!(v.as_slice(), [0.25, 0.5, 0.75].as_slice(), epsilon = 1e-12);
        approx::assert_abs_diff_eq!(out.depth.double_value(&[0]), 2.0, epsilon = 1e-12);
        approx::assert_abs_diff_eq!(out.opacity.double_value(&[0]), 1.0, epsilon = 1e-12);
    }

    #[test]
    fn empty_space_shows_background_and_zero_opacity() {
        let sigma = Tensor::zeros([4, 8], opts());
        let deltas = Tensor::ones([4, 8], opts());
        let values = Tensor::rand([4, 8, 3], opts());
        let bg = Tensor::from_slice(&[1.0f64, 0.5, 0.0]);
        let out = composite(
            &sigma,
            &deltas,
            &values,
            &CompositeOptions {
                t: None,
                background: Some(&bg),
            },
        )
        .expect("composite");
        let diff = (&out.values - bg.unsqueeze(0))
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 1e-15, "background not shown: {diff}");
        assert_eq!(out.opacity.abs().max().double_value(&[]), 0.0);
    }

    #[test]
    fn constant_density_matches_closed_form() {
        // sigma constant, delta constant: T_i = exp(-i s d), w_i = T_i (1 - exp(-s d)).
        let (s, d, n) = (0.3f64, 0.5f64, 16i64);
        let sigma = Tensor::full([1, n], s, opts());
        let deltas = Tensor::full([1, n], d, opts());
        let values = Tensor::ones([1, n, 1], opts());
        let out =
            composite(&sigma, &deltas, &values, &CompositeOptions::default()).expect("composite");
        for i in 0..n {
            let expected = (-(i as f64) * s * d).exp() * (1.0 - (-s * d).exp());
            approx::assert_relative_eq!(
                out.weights.double_value(&[0, i]),
                expected,
                max_relative = 1e-13
            );
        }
        let total = 1.0 - (-(n as f64) * s * d).exp();
        approx::assert_relative_eq!(
            out.values.double_value(&[0, 0]),
            total,
            max_relative = 1e-13
        );
        // Depth without t: t_i = i * d.
        let depth: f64 = (0..n)
            .map(|i| (i as f64) * d * out.weights.double_value(&[0, i]))
            .sum();
        approx::assert_relative_eq!(out.depth.double_value(&[0]), depth, max_relative = 1e-13);
    }

    #[test]
    fn errors_name_the_argument() {
        let sigma = Tensor::ones([2, 3], opts());
        let deltas = Tensor::ones([2, 3], opts());
        let values = Tensor::ones([2, 3, 4], opts());
        let cases: Vec<(Tensor, Tensor, Tensor, &str)> = vec![
            (
                sigma.view([6]),
                deltas.shallow_clone(),
                values.shallow_clone(),
                "sigma",
            ),
            (
                sigma.shallow_clone(),
                deltas.view([3, 2]),
                values.shallow_clone(),
                "deltas",
            ),
            (
                sigma.shallow_clone(),
                deltas.shallow_clone(),
                values.view([3, 2, 4]),
                "values",
            ),
            (
                sigma.to_kind(Kind::Float),
                deltas.shallow_clone(),
                values.shallow_clone(),
                "deltas",
            ),
            (
                sigma.to_kind(Kind::Int64),
                deltas.shallow_clone(),
                values.shallow_clone(),
                "sigma",
            ),
            (
                -&sigma,
                deltas.shallow_clone(),
                values.shallow_clone(),
                "sigma",
            ),
            (
                sigma.shallow_clone(),
                deltas.shallow_clone(),
                values.full_like(f64::NAN),
                "values",
            ),
            (
                sigma.shallow_clone(),
                deltas.full_like(f64::INFINITY),
                values.shallow_clone(),
                "deltas",
            ),
            (
                Tensor::ones([0, 3], opts()),
                Tensor::ones([0, 3], opts()),
                Tensor::ones([0, 3, 4], opts()),
                "sigma",
            ),
        ];
        for (s, d, v, arg) in cases {
            let err = composite(&s, &d, &v, &CompositeOptions::default())
                .expect_err("bad input must be rejected");
            let msg = err.to_string();
            assert!(msg.starts_with(&format!("{arg}:")), "{msg}");
        }
    }
}
