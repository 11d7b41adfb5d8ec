//! A fast field for NeRF-H / NeRF-P: a multiresolution hash encoding (instant-NGP) with small
//! MLPs, and an occupancy grid that lets the renderer skip empty space.
//!
//! ```text
//! x (NeRF world) -> x01 = (x + bound) / (2 bound) in [0, 1]^3
//!   -> hash encoding: per level l, trilinear interpolation of the 8 corner vectors of the
//!      cell of x01 * res_l in table_l (dense when (res_l + 1)^3 fits, hashed otherwise)
//!   -> enc [M, levels * features_per_level]
//! enc -> density_1: Linear + ReLU -> h [M, width]      (the static features: PoseBranch input)
//! h -> density_2: Linear -> [log sigma, geo (GEO_FEATURES)]   sigma = exp(clamp(log sigma))
//! [geo, gamma(d), a(hist)] -> color_1, color_2: Linear + ReLU -> color_3: sigmoid(.. -> 3)
//! [geo, t(hist)] -> transient_encoding: Linear + ReLU -> width/2 -> transient_sigma (softplus),
//!                   transient_rgb (sigmoid), transient_beta (softplus + BETA_MIN)
//! ```
//!
//! Level `l` has resolution `res_l = floor(base_resolution * b^l)` with
//! `b = (max_resolution / base_resolution)^(1 / (levels - 1))` and a table of
//! `min(2^log2_table_size, (res_l + 1)^3)` entries. Corner `(x, y, z)` of a hashed level is
//! entry `(x * 1 ^ y * 2654435761 ^ z * 805459861) mod 2^log2_table_size` (instant-NGP's
//! primes), of a dense level `x + y (res + 1) + z (res + 1)^2`.
//!
//! The encoding is written twice: with tch ops ([`HashEncoding::encode`], differentiable with
//! respect to the table and the positions, CPU and CUDA; a gather of the corner rows and their
//! weighted sum, whose backward is one `index_add`), and as fused Rust CPU kernels for float32
//! ([`HashEncoding::encode_fused`] and the backward scatter
//! [`HashEncoding::table_gradient_fused`]), which the renderer uses when no gradient is
//! needed (image renders, occupancy updates). tch has no custom autograd functions, so
//! training uses the tch path.
//!
//! Variable names: `hash.table` `[entries, features_per_level]` and `density_1`, `density_2`,
//! `color_1` ... `color_3`, `appearance_embedding`, `transient_embedding`,
//! `transient_encoding`, `transient_sigma`, `transient_rgb`, `transient_beta` (`weight`,
//! `bias`). The occupancy grid's state is `occupancy.density` and `occupancy.occupied` (not
//! trained; the model's `state` group).

//!
//! Files: `encoding` (the configuration, the levels, the encoding and its fused CPU kernels),
//! `field` (the MLPs around it), `occupancy` (the occupancy grid).

mod encoding;
mod field;
mod occupancy;

pub use encoding::{grad_recording, levels, HashConfig, HashEncoding, Level, HASH_PRIMES};
pub use field::{feature_width, HashField, GEO_FEATURES, LOG_SIGMA_MAX};
pub use occupancy::{OccupancyGrid, OccupancyUpdate};

use crate::AprError;

fn config_err(arg: &str, message: String) -> AprError {
    AprError::Config {
        arg: arg.to_owned(),
        message,
    }
}

/// Small configurations shared by the tests of the three files.
#[cfg(test)]
pub(crate) mod testing {
    use super::HashConfig;
    use crate::nerf::NerfHConfig;

    pub(crate) fn small_hash() -> HashConfig {
        HashConfig {
            levels: 4,
            log2_table_size: 10,
            features_per_level: 2,
            base_resolution: 4,
            max_resolution: 32,
            bound: 1.0,
            occupancy_resolution: 8,
            pose_freqs: 0,
        }
    }

    pub(crate) fn small_field() -> NerfHConfig {
        NerfHConfig {
            width: 16,
            dir_freqs: 2,
            appearance_dim: 4,
            transient: true,
            transient_dim: 3,
            pose_feature_dim: 8,
            ..NerfHConfig::default()
        }
    }
}
