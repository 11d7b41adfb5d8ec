//! # pm-apr
//!
//! Networks of pmrs, written with tch: NeRF-H/NeRF-P fields and the APRNet regressor.
//! [`encoding`] holds NeRF's positional encoding, the input layer of every field; [`nerf`] the
//! NeRF-H field, NeRF-P's pose branch and the PoseMap pose decoder; [`render`] renders rays
//! through them; [`model`] holds a whole NeRF-P model (colour and pose variable groups) with
//! image and PoseMap rendering.

pub mod apr;
pub mod checkpoint;
pub mod encoding;
pub mod eval;
pub mod hashgrid;
pub mod model;
pub mod nerf;
pub mod refine;
pub mod render;

pub use apr::{AprConfig, AprNet, AprOutput, Backbone};
pub use encoding::positional_encoding;
pub use hashgrid::{HashConfig, HashEncoding, HashField, OccupancyGrid, OccupancyUpdate};
pub use model::{FieldConfig, Group, ImageRender, NerfModel};
pub use nerf::{
    luminance_histogram, nerfw_loss, FieldOutput, NerfH, NerfHConfig, NerfP, NerfPOutput,
    PoseBranch, PoseDecoder, TransientOutput,
};
pub use refine::{loss_and_grad, refine, Jacobian, Method, RefineConfig, RefineOutput, Robust};
pub use render::{RenderSettings, RenderedRays, TransientRender};

/// Errors of the network crate.
#[derive(Debug, thiserror::Error)]
pub enum AprError {
    /// Bad input, from the rendering core's checks.
    #[error(transparent)]
    Render(#[from] pm_render::RenderError),
    /// A bad configuration value.
    #[error("{arg}: {message}")]
    Config {
        /// Name of the setting.
        arg: String,
        /// What is wrong with it.
        message: String,
    },
    /// An error reported by libtorch itself.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Result alias of this crate.
pub type Result<T, E = AprError> = std::result::Result<T, E>;
