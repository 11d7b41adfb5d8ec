//! # pm-render
//!
//! The geometric and rendering core of pmrs: volumetric compositing of colour and features
//! (the PoseMap), with rays, sampling, SE(3) and pose metrics to follow. It knows nothing of
//! Python; the `pmrs` module in `pm-py` binds it.
//!
//! Conventions: poses are camera-to-world (`c2w`) unless named `w2c`; camera axes are OpenGL
//! (x right, y up, looking along -z) unless a name says OpenCV; quaternions are `wxyz`.

pub mod check;
pub mod composite;
pub mod error;

pub use composite::{composite, CompositeOptions, CompositeShape, Composited};
pub use error::{RenderError, Result};
