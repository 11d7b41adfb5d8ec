//! # pm-render
//!
//! The geometric and rendering core of pmrs: cameras and rays, sampling along rays,
//! volumetric compositing of colour and features (the PoseMap), SE(3) on the host (nalgebra)
//! and batched in tch, random-view-synthesis perturbation, pose metrics, and nearest-neighbour
//! image retrieval (the localisation baseline, [`retrieval`]). It knows nothing of Python; the
//! `pmrs` module in `pm-py` binds it.
//!
//! Conventions: poses are camera-to-world (`c2w`) unless named `w2c`; camera axes are OpenGL
//! (x right, y up, looking along -z) unless a name says OpenCV; quaternions are `wxyz`;
//! names carry units (`t_err_m`, `r_err_deg`).

pub mod camera;
pub mod check;
pub mod composite;
pub mod error;
pub mod fused;
pub mod host;
pub mod metrics;
pub mod retrieval;
pub mod rvs;
pub mod sampling;
pub mod se3;

pub use composite::{
    composite, composite_with, Backend, CompositeOptions, CompositeShape, Composited,
};
pub use error::{RenderError, Result};
