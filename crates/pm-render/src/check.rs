//! Argument validation shared by the public entry points. Every check names the argument.

use crate::error::{RenderError, Result};
use tch::{Device, Kind, Tensor};

/// Human-readable name of a tensor's dtype, matching PyTorch's spelling.
pub fn kind_name(kind: Kind) -> &'static str {
    match kind {
        Kind::Uint8 => "torch.uint8",
        Kind::Int8 => "torch.int8",
        Kind::Int16 => "torch.int16",
        Kind::Int => "torch.int32",
        Kind::Int64 => "torch.int64",
        Kind::Half => "torch.float16",
        Kind::Float => "torch.float32",
        Kind::Double => "torch.float64",
        Kind::BFloat16 => "torch.bfloat16",
        Kind::Bool => "torch.bool",
        Kind::ComplexHalf => "torch.complex32",
        Kind::ComplexFloat => "torch.complex64",
        Kind::ComplexDouble => "torch.complex128",
        _ => "an unsupported dtype",
    }
}

/// Human-readable name of a device, matching PyTorch's spelling.
pub fn device_name(device: Device) -> String {
    match device {
        Device::Cpu => "cpu".to_owned(),
        Device::Cuda(i) => format!("cuda:{i}"),
        Device::Mps => "mps".to_owned(),
        Device::Vulkan => "vulkan".to_owned(),
    }
}

/// The tensor's dtype, or a `DType` error naming `arg` when libtorch reports one tch cannot name.
pub fn kind_of(arg: &str, t: &Tensor) -> Result<Kind> {
    t.f_kind().map_err(|_| RenderError::DType {
        arg: arg.to_owned(),
        expected: "a floating-point dtype".to_owned(),
        got: "a dtype unknown to tch".to_owned(),
    })
}

/// Require a floating-point dtype (float16, bfloat16, float32 or float64).
pub fn floating(arg: &str, t: &Tensor) -> Result<Kind> {
    let kind = kind_of(arg, t)?;
    match kind {
        Kind::Half | Kind::BFloat16 | Kind::Float | Kind::Double => Ok(kind),
        other => Err(RenderError::DType {
            arg: arg.to_owned(),
            expected: "a floating-point dtype (torch.float32 or torch.float64)".to_owned(),
            got: kind_name(other).to_owned(),
        }),
    }
}

/// Require `t` to have the same dtype as a reference argument.
pub fn same_kind(arg: &str, t: &Tensor, ref_arg: &str, ref_kind: Kind) -> Result<()> {
    let kind = kind_of(arg, t)?;
    if kind != ref_kind {
        return Err(RenderError::DType {
            arg: arg.to_owned(),
            expected: format!("{} (the dtype of {ref_arg})", kind_name(ref_kind)),
            got: kind_name(kind).to_owned(),
        });
    }
    Ok(())
}

/// Require `t` to live on the same device as a reference argument.
pub fn same_device(arg: &str, t: &Tensor, ref_arg: &str, ref_device: Device) -> Result<()> {
    let device = t.device();
    if device != ref_device {
        return Err(RenderError::Device {
            arg: arg.to_owned(),
            expected: format!("{} (the device of {ref_arg})", device_name(ref_device)),
            got: device_name(device),
        });
    }
    Ok(())
}

/// Require exactly `ndim` dimensions; `what` describes the expected layout, e.g. "[R, N]".
pub fn ndim(arg: &str, t: &Tensor, ndim: usize, what: &str) -> Result<Vec<i64>> {
    let size = t.size();
    if size.len() != ndim {
        return Err(RenderError::Shape {
            arg: arg.to_owned(),
            expected: format!("a {ndim}-d tensor of shape {what}"),
            got: size,
        });
    }
    Ok(size)
}

/// Require every listed dimension to be at least one (no empty batches).
pub fn non_empty(arg: &str, size: &[i64], what: &str) -> Result<()> {
    if size.contains(&0) {
        return Err(RenderError::Shape {
            arg: arg.to_owned(),
            expected: format!("a non-empty tensor of shape {what}"),
            got: size.to_vec(),
        });
    }
    Ok(())
}

/// The most elements one tensor made from a user-given size may have (2^32: 16 GiB of float32),
/// checked *before* anything is allocated, so that an absurd request is an error and not an
/// abort of the process.
pub const MAX_ELEMENTS: u128 = 1 << 32;

/// Require `count` (the product of user-given sizes, computed without overflow) elements to
/// be at most [`MAX_ELEMENTS`]; the error names `arg` and what they are.
pub fn alloc_size(arg: &str, sizes: &[i64], what: &str) -> Result<()> {
    let mut n: u128 = 1;
    for &s in sizes {
        n = n.saturating_mul(u128::from(s.max(0).unsigned_abs()));
    }
    if n > MAX_ELEMENTS {
        return Err(RenderError::value(
            arg,
            format!(
                "{sizes:?} asks for {n} {what}, more than the {MAX_ELEMENTS} one tensor may hold \
                 here; use smaller sizes or chunks"
            ),
        ));
    }
    Ok(())
}

/// Require all entries to be finite and, when `min` is given, at least `min`.
/// One fused min/max reduction, outside the autograd graph.
pub fn finite(arg: &str, t: &Tensor, min: Option<f64>) -> Result<()> {
    let (lo, hi) = tch::no_grad(|| t.f_aminmax(None::<i64>, false))?;
    let lo = lo.f_double_value(&[])?;
    let hi = hi.f_double_value(&[])?;
    if !(lo.is_finite() && hi.is_finite()) {
        return Err(RenderError::value(arg, "contains NaN or inf"));
    }
    if let Some(min) = min {
        if lo < min {
            return Err(RenderError::value(
                arg,
                format!("expected all entries >= {min}, found {lo}"),
            ));
        }
    }
    Ok(())
}

/// Require a computed output to be finite; a NaN or inf there means an input `arg` held one.
pub fn finite_output(arg: &str, out: &Tensor) -> Result<()> {
    let ok = tch::no_grad(|| out.f_isfinite()?.f_all())?.f_int64_value(&[])? != 0;
    if ok {
        Ok(())
    } else {
        Err(RenderError::value(
            arg,
            "contains NaN or inf (the composited result is not finite)",
        ))
    }
}
