//! NeRF positional encoding: `gamma(x) = (x, sin(2^0 x), cos(2^0 x), ..., sin(2^(L-1) x),
//! cos(2^(L-1) x))`, applied per coordinate (DFNet/NeRF-W use L = 10 for positions and L = 4
//! for directions, with the raw input kept).

use crate::{AprError, Result};
use pm_render::check;
use tch::Tensor;

/// Output width of [`positional_encoding`] for `dims` input coordinates.
pub fn encoded_dims(dims: i64, n_freqs: i64, include_input: bool) -> i64 {
    dims * (2 * n_freqs + i64::from(include_input))
}

/// Encode `x` `[..., D]` into `[..., D * (2 L + include_input)]`, frequencies `2^k`, `k < L`.
/// Layout: `[x, sin(2^0 x), cos(2^0 x), sin(2^1 x), ...]`, each block of width `D`.
pub fn positional_encoding(x: &Tensor, n_freqs: i64, include_input: bool) -> Result<Tensor> {
    check::floating("x", x)?;
    if x.dim() == 0 {
        return Err(AprError::Config {
            arg: "x".into(),
            message: "expected at least one dimension [..., D]".into(),
        });
    }
    if !(0..=30).contains(&n_freqs) {
        return Err(AprError::Config {
            arg: "n_freqs".into(),
            message: format!("expected 0..=30 frequencies, got {n_freqs}"),
        });
    }
    let mut parts = Vec::with_capacity(2 * n_freqs as usize + 1);
    if include_input {
        parts.push(x.shallow_clone());
    }
    for k in 0..n_freqs {
        let scaled = x.f_mul_scalar(f64::from(1u32 << k))?;
        parts.push(scaled.f_sin()?);
        parts.push(scaled.f_cos()?);
    }
    if parts.is_empty() {
        return Err(AprError::Config {
            arg: "n_freqs".into(),
            message: "0 frequencies without the raw input gives an empty encoding".into(),
        });
    }
    Ok(Tensor::f_cat(&parts, -1)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn layout_and_values() {
        let x = Tensor::from_slice(&[0.5f64, -1.0, 2.0]).view([1, 3]);
        let y = positional_encoding(&x, 4, true).expect("encode");
        assert_eq!(y.size(), vec![1, encoded_dims(3, 4, true)]);
        for k in 0..4 {
            for d in 0..3 {
                let xv = x.double_value(&[0, d]) * f64::from(1u32 << k);
                let base = 3 + 6 * k;
                approx::assert_abs_diff_eq!(
                    y.double_value(&[0, base + d]),
                    xv.sin(),
                    epsilon = 1e-14
                );
                approx::assert_abs_diff_eq!(
                    y.double_value(&[0, base + 3 + d]),
                    xv.cos(),
                    epsilon = 1e-14
                );
            }
        }
    }

    #[test]
    fn rejects_bad_input() {
        let ints = Tensor::zeros([2, 3], (Kind::Int64, Device::Cpu));
        assert!(positional_encoding(&ints, 4, true).is_err());
        let x = Tensor::zeros([2, 3], (Kind::Float, Device::Cpu));
        assert!(positional_encoding(&x, 31, true).is_err());
        assert!(positional_encoding(&x, 0, false).is_err());
    }
}
