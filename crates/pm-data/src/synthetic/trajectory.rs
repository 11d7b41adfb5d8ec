//! Camera trajectories of the synthetic scene: the options, the smooth noise and jitter, and the
//! training loop and test paths.

use super::*;

/// Options of [`SyntheticScene::generate`].
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryOptions {
    /// Seed of every random choice (start angles, jitter); same seed, same dataset.
    pub seed: u64,
    /// Intrinsics of every frame (default [`default_intrinsics`]).
    pub intrinsics: Intrinsics,
    /// Number of training sequences (>= 1; default 3).
    pub train_sequences: usize,
    /// Number of test sequences (>= 1; default 1); at most 99 sequences in all.
    pub test_sequences: usize,
    /// Frames per sequence (>= 1, at most 1,000,000; default 100).
    pub frames_per_sequence: usize,
    /// Bound of the smooth positional jitter per axis (metres, in `[0, 0.1]`; default 0.05).
    pub jitter_m: f64,
    /// Bound of the smooth roll/pitch/yaw jitter (degrees, in `[0, 10]`; default 3).
    pub jitter_deg: f64,
}

impl Default for TrajectoryOptions {
    fn default() -> Self {
        Self {
            seed: 0,
            intrinsics: default_intrinsics(),
            train_sequences: 3,
            test_sequences: 1,
            frames_per_sequence: 100,
            jitter_m: 0.05,
            jitter_deg: 3.0,
        }
    }
}

impl TrajectoryOptions {
    /// Check every field; errors name the field.
    pub fn validate(&self) -> Result<()> {
        let i = &self.intrinsics;
        Intrinsics::new(i.fx, i.fy, i.cx, i.cy, i.width, i.height)?;
        if self.train_sequences < 1 {
            return Err(RenderError::value(
                "train_sequences",
                "expected at least 1 training sequence, got 0",
            ));
        }
        if self.test_sequences < 1 {
            return Err(RenderError::value(
                "test_sequences",
                "expected at least 1 test sequence, got 0",
            ));
        }
        let total = self.train_sequences.saturating_add(self.test_sequences);
        if total > 99 {
            return Err(RenderError::value(
                "train_sequences",
                format!(
                    "at most 99 sequences in all (seq-01 .. seq-99), got {} + {} test",
                    self.train_sequences, self.test_sequences
                ),
            ));
        }
        if !(1..=1_000_000).contains(&self.frames_per_sequence) {
            return Err(RenderError::value(
                "frames_per_sequence",
                format!(
                    "expected 1 ..= 1000000 frames, got {}",
                    self.frames_per_sequence
                ),
            ));
        }
        if !(self.jitter_m.is_finite() && (0.0..=0.1).contains(&self.jitter_m)) {
            return Err(RenderError::value(
                "jitter_m",
                format!("expected a value in [0, 0.1] metres, got {}", self.jitter_m),
            ));
        }
        if !(self.jitter_deg.is_finite() && (0.0..=10.0).contains(&self.jitter_deg)) {
            return Err(RenderError::value(
                "jitter_deg",
                format!(
                    "expected a value in [0, 10] degrees, got {}",
                    self.jitter_deg
                ),
            ));
        }
        Ok(())
    }
}

/// A smooth bounded noise signal on `s in [0, 1)`: `sum_k a_k sin(2 pi f_k s + phi_k)` with
/// `sum_k a_k = 1` (so `|value| <= 1`) and integer frequencies 1 to 3 (periodic over a loop).
#[derive(Debug, Clone, Copy)]
struct SmoothNoise {
    comps: [(f64, f64, f64); 3],
}

impl SmoothNoise {
    fn new(rng: &mut ChaCha8Rng) -> Self {
        let mut comps = [(0.0, 0.0, 0.0); 3];
        for c in &mut comps {
            *c = (
                rng.gen_range(0.2..1.0),
                f64::from(rng.gen_range(1u32..=3)),
                rng.gen_range(0.0..TAU),
            );
        }
        let total: f64 = comps.iter().map(|c| c.0).sum();
        for c in &mut comps {
            c.0 /= total;
        }
        Self { comps }
    }

    fn at(&self, s: f64) -> f64 {
        self.comps
            .iter()
            .map(|(a, f, p)| a * (TAU * f * s + p).sin())
            .sum()
    }
}

/// Seeded jitter of one sequence: 3 positional and 3 angular channels, plus a start angle.
struct Jitter {
    pos: [SmoothNoise; 3],
    ang: [SmoothNoise; 3],
    start: f64,
    jitter_m: f64,
    jitter_rad: f64,
}

impl Jitter {
    fn new(opts: &TrajectoryOptions, stream: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        rng.set_stream(stream);
        let start = rng.gen_range(0.0..TAU);
        let pos = [(); 3].map(|_| SmoothNoise::new(&mut rng));
        let ang = [(); 3].map(|_| SmoothNoise::new(&mut rng));
        Self {
            pos,
            ang,
            start,
            jitter_m: opts.jitter_m,
            jitter_rad: opts.jitter_deg.to_radians(),
        }
    }

    /// The jittered camera at progress `s` with nominal `eye` looking at `target`.
    fn pose(&self, s: f64, eye: Vector3<f64>, target: Vector3<f64>) -> Matrix4<f64> {
        let e = eye + self.jitter_m * Vector3::from_fn(|k, _| self.pos[k].at(s));
        let base = look_at(&e, &target);
        let [roll, pitch, yaw] = [0, 1, 2].map(|k| self.jitter_rad * self.ang[k].at(s));
        let jitter = Rotation3::from_axis_angle(&Vector3::z_axis(), roll)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), yaw)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), pitch);
        let rot = base * jitter.matrix();
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&rot);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&e);
        m
    }
}

/// OpenGL camera rotation at `eye` looking at `target` with world y up: columns
/// `(right, up, -forward)`. Falls back to looking along -z if the two coincide or the view
/// is vertical.
fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>) -> Matrix3<f64> {
    let f = target - eye;
    let f = if f.norm() > 1e-9 {
        f.normalize()
    } else {
        -Vector3::z()
    };
    let r = f.cross(&Vector3::y());
    let r = if r.norm() > 1e-9 {
        r.normalize()
    } else {
        Vector3::x()
    };
    let u = r.cross(&f);
    Matrix3::from_columns(&[r, u, -f])
}

/// The look-at target of a camera at `eye` looking through `centre`: `beyond_m` past the
/// centre along the horizontal direction from the eye (far enough that the view turns slowly).
fn through(eye: &Vector3<f64>, centre: &Vector3<f64>, beyond_m: f64) -> Vector3<f64> {
    let mut h = centre - eye;
    h.y = 0.0;
    let n = h.norm();
    if n > 1e-9 {
        centre + beyond_m / n * h
    } else {
        *centre
    }
}

/// Half-extents of the camera ellipses (metres along x and z) about the room's vertical axis.
const LOOP_SEMI_AXES: (f64, f64) = (0.9, 0.6);

/// Poses of training sequence `k` of `n`.
pub(super) fn train_path(
    scene: &SyntheticScene,
    opts: &TrajectoryOptions,
    k: usize,
    n: usize,
) -> Vec<Matrix4<f64>> {
    let q = if n > 1 {
        k as f64 / (n - 1) as f64
    } else {
        0.5
    };
    let rho = 0.5 + 0.5 * q;
    let height = 1.05 + 0.5 * q;
    let sense = if k % 2 == 0 { 1.0 } else { -1.0 };
    let jit = Jitter::new(opts, 1 + k as u64);
    let c = scene.room_centre();
    let centre = Vector3::new(c.x, 1.0, c.z);
    let nf = opts.frames_per_sequence;
    (0..nf)
        .map(|i| {
            let s = i as f64 / nf as f64;
            let th = jit.start + sense * TAU * s;
            let eye = Vector3::new(
                c.x + rho * LOOP_SEMI_AXES.0 * th.cos(),
                height + 0.08 * (2.0 * th).sin(),
                c.z + rho * LOOP_SEMI_AXES.1 * th.sin(),
            );
            let wander = 0.25
                * Vector3::new(
                    (2.0 * th + jit.start).cos(),
                    0.4 * (3.0 * th).sin(),
                    (2.0 * th + jit.start).sin(),
                );
            jit.pose(s, eye, through(&eye, &centre, 1.0) + wander)
        })
        .collect()
}

/// Poses of test sequence `j` of `m`: a three-lobed loop, unlike the training ellipses.
pub(super) fn test_path(
    scene: &SyntheticScene,
    opts: &TrajectoryOptions,
    j: usize,
    m: usize,
) -> Vec<Matrix4<f64>> {
    let q = (j as f64 + 0.5) / m as f64;
    let height = 1.2 + 0.2 * q;
    let sense = if j % 2 == 0 { 1.0 } else { -1.0 };
    let jit = Jitter::new(opts, 1001 + j as u64);
    let c = scene.room_centre();
    let centre = Vector3::new(c.x, 1.0, c.z);
    let nf = opts.frames_per_sequence;
    (0..nf)
        .map(|i| {
            let s = i as f64 / nf as f64;
            let th = jit.start + sense * TAU * s;
            let rho = 0.75 + 0.2 * (3.0 * th + jit.start).cos();
            let eye = Vector3::new(
                c.x + rho * LOOP_SEMI_AXES.0 * th.cos(),
                height + 0.12 * (2.0 * th + 0.5).sin(),
                c.z + rho * LOOP_SEMI_AXES.1 * th.sin(),
            );
            let wander = 0.3 * Vector3::new((3.0 * th).sin(), 0.3 * (2.0 * th).cos(), th.cos());
            jit.pose(s, eye, through(&eye, &centre, 0.8) + wander)
        })
        .collect()
}
