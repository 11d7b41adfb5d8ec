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

use crate::encoding::{encoded_dims, positional_encoding};
use crate::nerf::{Dense, FieldOutput, NerfHConfig, TransientHeads};
use crate::{AprError, Result};
use pm_render::{check, sampling, RenderError};
use rayon::prelude::*;
use tch::{nn, Device, Kind, Tensor};

/// instant-NGP's hashing primes of the `y` and `z` coordinates (`x` uses 1).
pub const HASH_PRIMES: [u64; 3] = [1, 2_654_435_761, 805_459_861];

/// Geometry features passed from the density MLP to the colour and transient heads.
pub const GEO_FEATURES: i64 = 15;

/// Bound of the log-density before `exp` (keeps the density and its gradient finite).
pub const LOG_SIGMA_MAX: f64 = 11.0;

/// Configuration of the hash-grid field and its occupancy grid (defaults: instant-NGP's
/// encoding, a 64^3 occupancy grid over `[-1, 1]^3`, 3 pose-branch frequencies).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HashConfig {
    /// Number of levels (1..=32).
    pub levels: i64,
    /// Entries per level are at most `2^log2_table_size` (10..=24).
    pub log2_table_size: i64,
    /// Features per entry (1..=8).
    pub features_per_level: i64,
    /// Resolution of the coarsest level (>= 2).
    pub base_resolution: i64,
    /// Resolution of the finest level (>= base_resolution).
    pub max_resolution: i64,
    /// Half the side of the axis-aligned box `[-bound, bound]^3` (NeRF world units) that the
    /// grids cover; the field is empty outside.
    pub bound: f64,
    /// Cells per side of the occupancy grid (4..=256).
    pub occupancy_resolution: i64,
    /// Frequencies of the positional encoding of the NeRF-world position appended to the pose
    /// branch's input (0..=16): the input is `[h, x, sin(2^k x), cos(2^k x)]` (k <
    /// `pose_freqs`), or `h` alone at 0, where `h` is the density MLP's hidden layer.
    pub pose_freqs: i64,
}

impl Default for HashConfig {
    fn default() -> Self {
        Self {
            levels: 16,
            log2_table_size: 19,
            features_per_level: 2,
            base_resolution: 16,
            max_resolution: 2048,
            bound: 1.0,
            occupancy_resolution: 64,
            pose_freqs: 3,
        }
    }
}

fn config_err(arg: &str, message: String) -> AprError {
    AprError::Config {
        arg: arg.to_owned(),
        message,
    }
}

fn in_range(arg: &str, value: i64, lo: i64, hi: i64) -> Result<()> {
    if !(lo..=hi).contains(&value) {
        return Err(config_err(
            arg,
            format!("expected {lo}..={hi}, got {value}"),
        ));
    }
    Ok(())
}

impl HashConfig {
    /// Check every field; the error names the offending one.
    pub fn validate(&self) -> Result<()> {
        in_range("hash.levels", self.levels, 1, 32)?;
        in_range("hash.log2_table_size", self.log2_table_size, 10, 24)?;
        in_range("hash.features_per_level", self.features_per_level, 1, 8)?;
        in_range("hash.base_resolution", self.base_resolution, 2, 1 << 16)?;
        in_range(
            "hash.max_resolution",
            self.max_resolution,
            self.base_resolution,
            1 << 16,
        )?;
        if !(self.bound.is_finite() && self.bound > 0.0) {
            return Err(config_err(
                "hash.bound",
                format!("expected a finite number > 0, got {}", self.bound),
            ));
        }
        in_range(
            "hash.occupancy_resolution",
            self.occupancy_resolution,
            4,
            256,
        )?;
        in_range("hash.pose_freqs", self.pose_freqs, 0, 16)?;
        Ok(())
    }

    /// Width of the encoding (`levels * features_per_level`).
    pub fn encoded_dims(&self) -> i64 {
        self.levels * self.features_per_level
    }
}

/// Per-level layout of a [`HashEncoding`]'s table.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Level {
    /// Grid resolution (cells per side).
    pub resolution: i64,
    /// Whether the level is indexed densely (all `(res + 1)^3` vertices fit).
    pub dense: bool,
    /// First entry of the level in the table.
    pub offset: i64,
    /// Entries of the level.
    pub size: i64,
}

/// The levels of `cfg`.
pub fn levels(cfg: &HashConfig) -> Vec<Level> {
    let t = 1i64 << cfg.log2_table_size;
    let growth = if cfg.levels > 1 {
        ((cfg.max_resolution as f64).ln() - (cfg.base_resolution as f64).ln())
            / (cfg.levels - 1) as f64
    } else {
        0.0
    };
    let mut offset = 0;
    (0..cfg.levels)
        .map(|l| {
            let res = ((cfg.base_resolution as f64) * (growth * l as f64).exp()).floor() as i64;
            let res = res.max(1);
            let vertices = (res + 1).checked_pow(3).unwrap_or(i64::MAX);
            let dense = vertices <= t;
            let size = if dense { vertices } else { t };
            let level = Level {
                resolution: res,
                dense,
                offset,
                size,
            };
            offset += size;
            level
        })
        .collect()
}

/// The multiresolution hash encoding: a table `[entries, features_per_level]` and its levels.
#[derive(Debug)]
pub struct HashEncoding {
    cfg: HashConfig,
    levels: Vec<Level>,
    table: Tensor,
}

impl HashEncoding {
    /// Create `table` below `path`, initialised `U(-1e-4, 1e-4)` (instant-NGP).
    pub fn new(path: &nn::Path<'_>, cfg: HashConfig) -> Result<Self> {
        cfg.validate()?;
        let levels = levels(&cfg);
        let entries = levels.last().map(|l| l.offset + l.size).unwrap_or(0);
        let table = path.f_var(
            "table",
            &[entries, cfg.features_per_level],
            nn::Init::Uniform {
                lo: -1e-4,
                up: 1e-4,
            },
        )?;
        Ok(Self { cfg, levels, table })
    }

    /// The levels.
    pub fn levels(&self) -> &[Level] {
        &self.levels
    }

    /// The table variable.
    pub fn table(&self) -> &Tensor {
        &self.table
    }

    /// Width of the encoding.
    pub fn dims(&self) -> i64 {
        self.cfg.encoded_dims()
    }

    /// Table indices `[M, L, 8]` (int64) and trilinear weights `[M, L, 8]` of unit-cube
    /// positions `x01` `[M, 3]` (clamped to `[0, 1]`); the weights are differentiable with
    /// respect to `x01`.
    pub fn indices_weights(&self, x01: &Tensor) -> Result<(Tensor, Tensor)> {
        let dev = x01.device();
        let kind = x01.f_kind()?;
        let nl = self.levels.len() as i64;
        let res: Vec<f64> = self.levels.iter().map(|l| l.resolution as f64).collect();
        let res_t = Tensor::from_slice(&res)
            .f_to_kind(kind)?
            .f_to_device(dev)?
            .f_view([1, nl, 1])?;
        let x = x01.f_clamp(0.0, 1.0)?.f_unsqueeze(1)?; // [M, 1, 3]
        let pos = x.f_mul(&res_t)?; // [M, L, 3]
        let p0 = pos
            .f_detach()?
            .f_floor()?
            .f_minimum(&res_t.f_sub_scalar(1.0)?)?;
        let frac = pos.f_sub(&p0)?; // differentiable
        let p0i = p0.f_to_kind(Kind::Int64)?;
        let offs: Vec<i64> = (0..8)
            .flat_map(|c| [c & 1, (c >> 1) & 1, (c >> 2) & 1])
            .collect();
        let off = Tensor::from_slice(&offs)
            .f_to_device(dev)?
            .f_view([1, 1, 8, 3])?;
        let corner = p0i.f_unsqueeze(2)?.f_add(&off)?; // [M, L, 8, 3]
        let cx = corner.f_select(-1, 0)?;
        let cy = corner.f_select(-1, 1)?;
        let cz = corner.f_select(-1, 2)?;
        let int = |v: Vec<i64>| -> Result<Tensor> {
            Ok(Tensor::from_slice(&v)
                .f_to_device(dev)?
                .f_view([1, nl, 1])?)
        };
        let s1 = int(self.levels.iter().map(|l| l.resolution + 1).collect())?;
        let s2 = int(self
            .levels
            .iter()
            .map(|l| (l.resolution + 1) * (l.resolution + 1))
            .collect())?;
        let dense_idx = cx.f_add(&cy.f_mul(&s1)?)?.f_add(&cz.f_mul(&s2)?)?;
        let mask = (1i64 << self.cfg.log2_table_size) - 1;
        let hashed = cx
            .f_mul_scalar(HASH_PRIMES[0] as i64)?
            .f_bitwise_xor_tensor(&cy.f_mul_scalar(HASH_PRIMES[1] as i64)?)?
            .f_bitwise_xor_tensor(&cz.f_mul_scalar(HASH_PRIMES[2] as i64)?)?
            .f_bitwise_and(mask)?;
        let dense_mask = Tensor::from_slice(
            &self
                .levels
                .iter()
                .map(|l| l.dense as i64)
                .collect::<Vec<_>>(),
        )
        .f_to_device(dev)?
        .f_view([1, nl, 1])?
        .f_gt(0)?;
        let idx = dense_idx
            .f_where_self(&dense_mask, &hashed)?
            .f_add(&int(self.levels.iter().map(|l| l.offset).collect())?)?;
        let offf = off.f_to_kind(kind)?; // [1, 1, 8, 3]
        let f = frac.f_unsqueeze(2)?; // [M, L, 1, 3]
        let one_minus = f.f_neg()?.f_add_scalar(1.0)?;
        let w = offf
            .f_mul(&f)?
            .f_add(&offf.f_neg()?.f_add_scalar(1.0)?.f_mul(&one_minus)?)?
            .f_prod_dim_int(-1, false, None::<Kind>)?; // [M, L, 8]
        Ok((idx, w))
    }

    /// Encode unit-cube positions `x01` `[M, 3]` -> `[M, levels * features_per_level]` with
    /// tch ops (differentiable with respect to the table and `x01`; any device and dtype of
    /// the table).
    pub fn encode(&self, x01: &Tensor) -> Result<Tensor> {
        let m = x01.size()[0];
        let nl = self.levels.len() as i64;
        if m == 0 {
            return Ok(Tensor::f_zeros(
                [0, self.dims()],
                (self.table.f_kind()?, x01.device()),
            )?);
        }
        let fused_iw =
            !x01.requires_grad() && x01.device() == Device::Cpu && x01.f_kind()? == Kind::Float;
        let (idx, w) = if fused_iw {
            self.indices_weights_fused(x01)?
        } else {
            self.indices_weights(x01)?
        };
        let f = self.cfg.features_per_level;
        // Gather + weighted sum: the backward is one index_add (measured ~8x faster on CPU than
        // embedding_bag's sort-based backward).
        let rows = self
            .table
            .f_index_select(0, &idx.f_reshape([-1])?)?
            .f_reshape([m, nl, 8, f])?;
        Ok(rows
            .f_mul(&w.f_unsqueeze(-1)?)?
            .f_sum_dim_intlist(2, false, None::<Kind>)?
            .f_reshape([m, nl * f])?)
    }

    fn fused_inputs(&self, x01: &Tensor, arg: &str) -> Result<Tensor> {
        if x01.device() != Device::Cpu || self.table.device() != Device::Cpu {
            return Err(RenderError::Device {
                arg: arg.into(),
                expected: "the CPU (the fused hash kernels are CPU-only)".into(),
                got: format!("{:?}", x01.device()),
            }
            .into());
        }
        if x01.f_kind()? != Kind::Float || self.table.f_kind()? != Kind::Float {
            return Err(RenderError::DType {
                arg: arg.into(),
                expected: "float32 positions and table (the fused hash kernels)".into(),
                got: format!("{:?}", x01.f_kind()?),
            }
            .into());
        }
        let s = x01.size();
        if s.len() != 2 || s[1] != 3 {
            return Err(RenderError::Shape {
                arg: arg.into(),
                expected: "shape [M, 3]".into(),
                got: s,
            }
            .into());
        }
        Ok(x01.f_detach()?.f_contiguous()?)
    }

    /// [`indices_weights`](Self::indices_weights) as a fused Rust CPU kernel (float32 `x01`
    /// `[M, 3]`, no gradient; rayon over the positions). [`encode`](Self::encode) uses it when
    /// the positions need no gradient, keeping the table's gradient in libtorch's autograd.
    pub fn indices_weights_fused(&self, x01: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = self.fused_inputs(x01, "x01")?;
        let m = x.size()[0];
        let nl = self.levels.len() as i64;
        let idx = Tensor::f_zeros([m, nl, 8], (Kind::Int64, Device::Cpu))?;
        let w = Tensor::f_zeros([m, nl, 8], (Kind::Float, Device::Cpu))?;
        {
            // SAFETY: `x` is a contiguous float32 CPU tensor alive for this block; `idx`, `w`
            // are fresh contiguous tensors aliased by nothing else.
            let (xs, is, ws) = unsafe {
                (
                    std::slice::from_raw_parts(x.data_ptr() as *const f32, x.numel()),
                    std::slice::from_raw_parts_mut(idx.data_ptr() as *mut i64, idx.numel()),
                    std::slice::from_raw_parts_mut(w.data_ptr() as *mut f32, w.numel()),
                )
            };
            let mask = (1u32 << self.cfg.log2_table_size).wrapping_sub(1);
            let levels = self.levels.as_slice();
            let per = levels.len() * 8;
            is.par_chunks_mut(per * 256)
                .zip(ws.par_chunks_mut(per * 256))
                .enumerate()
                .for_each(|(chunk, (ib, wb))| {
                    for (k, (irow, wrow)) in ib.chunks_mut(per).zip(wb.chunks_mut(per)).enumerate()
                    {
                        let i = chunk * 256 + k;
                        let p = [xs[3 * i], xs[3 * i + 1], xs[3 * i + 2]];
                        for (l, level) in levels.iter().enumerate() {
                            let (ci, cw) = corners(p, level, mask);
                            for c in 0..8 {
                                irow[l * 8 + c] = ci[c] as i64;
                                wrow[l * 8 + c] = cw[c];
                            }
                        }
                    }
                });
        }
        Ok((idx, w))
    }

    /// [`encode`](Self::encode) as one fused Rust CPU kernel (float32, no gradient; rayon over
    /// blocks of positions). Same result up to float rounding.
    ///
    /// Within a block the loop runs level by level (all the block's positions at one level,
    /// then the next), so that one level's table slice (at most `2^log2_table_size` rows)
    /// stays in the core's cache while its random corner rows are gathered, instead of every
    /// position touching all the levels' slices in turn; each level's features go to a
    /// level-major scratch buffer that is transposed into the `[M, width]` rows at the end.
    pub fn encode_fused(&self, x01: &Tensor) -> Result<Tensor> {
        let x = self.fused_inputs(x01, "x01")?;
        let m = x.size()[0];
        let f = self.cfg.features_per_level as usize;
        let width = self.levels.len() * f;
        let table = self.table.f_detach()?.f_contiguous()?;
        let out = Tensor::f_empty([m, width as i64], (Kind::Float, Device::Cpu))?;
        {
            // SAFETY: `x`, `table` are contiguous float32 CPU tensors alive for this block;
            // `out` is freshly allocated and aliased by nothing else (every element is
            // written below before it is read).
            let (xs, ts, os) = unsafe {
                (
                    std::slice::from_raw_parts(x.data_ptr() as *const f32, x.numel()),
                    std::slice::from_raw_parts(table.data_ptr() as *const f32, table.numel()),
                    std::slice::from_raw_parts_mut(out.data_ptr() as *mut f32, out.numel()),
                )
            };
            let mask = (1u32 << self.cfg.log2_table_size).wrapping_sub(1);
            let levels = self.levels.as_slice();
            let block = ENCODE_BLOCK;
            os.par_chunks_mut(width * block)
                .enumerate()
                .for_each(|(chunk, rows)| {
                    let n = rows.len() / width;
                    let xb = &xs[3 * chunk * block..3 * (chunk * block + n)];
                    // scratch[l][k][j]: level l, position k, feature j.
                    let mut scratch = vec![0f32; n * width];
                    for (l, level) in levels.iter().enumerate() {
                        let dst = &mut scratch[l * n * f..(l + 1) * n * f];
                        match f {
                            1 => encode_level::<1>(xb, ts, level, mask, dst),
                            2 => encode_level::<2>(xb, ts, level, mask, dst),
                            4 => encode_level::<4>(xb, ts, level, mask, dst),
                            8 => encode_level::<8>(xb, ts, level, mask, dst),
                            _ => encode_level_dyn(xb, ts, level, mask, f, dst),
                        }
                    }
                    for (k, row) in rows.chunks_exact_mut(width).enumerate() {
                        for l in 0..levels.len() {
                            let src = &scratch[(l * n + k) * f..(l * n + k + 1) * f];
                            row[l * f..(l + 1) * f].copy_from_slice(src);
                        }
                    }
                });
        }
        Ok(out)
    }

    /// The gradient of `sum(encode(x01) * grad_out)` with respect to the table, as one fused
    /// Rust CPU kernel (float32): the backward scatter-add of the encoding, parallel over the
    /// levels (whose table slices are disjoint).
    pub fn table_gradient_fused(&self, x01: &Tensor, grad_out: &Tensor) -> Result<Tensor> {
        let x = self.fused_inputs(x01, "x01")?;
        let m = x.size()[0];
        let f = self.cfg.features_per_level as usize;
        let width = self.levels.len() * f;
        let g = grad_out.f_detach()?.f_contiguous()?;
        if g.size() != [m, width as i64] || g.f_kind()? != Kind::Float {
            return Err(RenderError::Shape {
                arg: "grad_out".into(),
                expected: format!("a float32 tensor of shape [{m}, {width}]"),
                got: g.size(),
            }
            .into());
        }
        let grad = Tensor::f_zeros_like(&self.table.f_detach()?)?;
        {
            // SAFETY: as in encode_fused; `grad` is fresh and split into disjoint level slices.
            let (xs, gs, all) = unsafe {
                (
                    std::slice::from_raw_parts(x.data_ptr() as *const f32, x.numel()),
                    std::slice::from_raw_parts(g.data_ptr() as *const f32, g.numel()),
                    std::slice::from_raw_parts_mut(grad.data_ptr() as *mut f32, grad.numel()),
                )
            };
            let mut slices = Vec::with_capacity(self.levels.len());
            let mut rest = all;
            for level in &self.levels {
                let (head, tail) = rest.split_at_mut(level.size as usize * f);
                slices.push(head);
                rest = tail;
            }
            let mask = (1u32 << self.cfg.log2_table_size).wrapping_sub(1);
            slices
                .into_par_iter()
                .zip(self.levels.par_iter())
                .enumerate()
                .for_each(|(l, (dst, level))| {
                    let local = Level {
                        offset: 0,
                        ..level.clone()
                    };
                    match f {
                        1 => scatter_level::<1>(xs, gs, &local, mask, l, width, dst),
                        2 => scatter_level::<2>(xs, gs, &local, mask, l, width, dst),
                        4 => scatter_level::<4>(xs, gs, &local, mask, l, width, dst),
                        8 => scatter_level::<8>(xs, gs, &local, mask, l, width, dst),
                        _ => scatter_level_dyn(xs, gs, &local, mask, l, f, width, dst),
                    }
                });
        }
        Ok(grad)
    }
}

/// Positions per parallel block of [`HashEncoding::encode_fused`]: large enough that a
/// level's corner rows are mostly found in the cache, small enough that the scratch buffer
/// (`ENCODE_BLOCK * width` floats, 2 MiB at 16 levels of 2 features) stays near the core.
const ENCODE_BLOCK: usize = 16384;

/// One level of [`HashEncoding::encode_fused`] for the positions `xb` (`[n, 3]` flat) into
/// `dst` (`[n, F]` flat, zeroed), with `F` features per level known at compile time.
#[inline(never)]
fn encode_level<const F: usize>(xb: &[f32], ts: &[f32], level: &Level, mask: u32, dst: &mut [f32]) {
    for (p, out) in xb.chunks_exact(3).zip(dst.chunks_exact_mut(F)) {
        let (idx, w) = corners([p[0], p[1], p[2]], level, mask);
        let mut acc = [0f32; F];
        for c in 0..8 {
            let src: &[f32; F] = ts[idx[c] * F..(idx[c] + 1) * F]
                .try_into()
                .expect("a row of F features");
            for j in 0..F {
                acc[j] += w[c] * src[j];
            }
        }
        out.copy_from_slice(&acc);
    }
}

/// [`encode_level`] for a feature count without a specialised kernel.
fn encode_level_dyn(xb: &[f32], ts: &[f32], level: &Level, mask: u32, f: usize, dst: &mut [f32]) {
    for (p, out) in xb.chunks_exact(3).zip(dst.chunks_exact_mut(f)) {
        let (idx, w) = corners([p[0], p[1], p[2]], level, mask);
        for c in 0..8 {
            let src = &ts[idx[c] * f..(idx[c] + 1) * f];
            for j in 0..f {
                out[j] += w[c] * src[j];
            }
        }
    }
}

/// Level `l` of [`HashEncoding::table_gradient_fused`]: scatter-add the level's slice of the
/// output gradient rows `gs` (`[M, width]` flat) of the positions `xs` into the level's table
/// slice `dst`, with `F` features per level known at compile time.
#[inline(never)]
fn scatter_level<const F: usize>(
    xs: &[f32],
    gs: &[f32],
    level: &Level,
    mask: u32,
    l: usize,
    width: usize,
    dst: &mut [f32],
) {
    for (p, g) in xs.chunks_exact(3).zip(gs.chunks_exact(width)) {
        let (idx, w) = corners([p[0], p[1], p[2]], level, mask);
        let src: &[f32; F] = g[l * F..(l + 1) * F].try_into().expect("F features");
        for c in 0..8 {
            let row: &mut [f32; F] = (&mut dst[idx[c] * F..(idx[c] + 1) * F])
                .try_into()
                .expect("a row of F features");
            for j in 0..F {
                row[j] += w[c] * src[j];
            }
        }
    }
}

/// [`scatter_level`] for a feature count without a specialised kernel.
#[allow(clippy::too_many_arguments)]
fn scatter_level_dyn(
    xs: &[f32],
    gs: &[f32],
    level: &Level,
    mask: u32,
    l: usize,
    f: usize,
    width: usize,
    dst: &mut [f32],
) {
    for (p, g) in xs.chunks_exact(3).zip(gs.chunks_exact(width)) {
        let (idx, w) = corners([p[0], p[1], p[2]], level, mask);
        let src = &g[l * f..(l + 1) * f];
        for c in 0..8 {
            let row = &mut dst[idx[c] * f..(idx[c] + 1) * f];
            for j in 0..f {
                row[j] += w[c] * src[j];
            }
        }
    }
}

/// Whether libtorch records operations for autograd at this point (not inside `no_grad`).
pub fn grad_recording() -> Result<bool> {
    let probe = Tensor::f_zeros([1], (Kind::Float, Device::Cpu))?.set_requires_grad(true);
    Ok(probe.f_mul_scalar(1.0)?.requires_grad())
}

/// Table rows and trilinear weights of the 8 corners of `p` (unit cube) at `level`, exactly as
/// [`HashEncoding::indices_weights`] computes them.
#[inline(always)]
fn corners(p: [f32; 3], level: &Level, mask: u32) -> ([usize; 8], [f32; 8]) {
    let res = level.resolution as f32;
    let mut base = [0i64; 3];
    let mut frac = [0f32; 3];
    for k in 0..3 {
        let pos = p[k].clamp(0.0, 1.0) * res;
        // pos >= 0, so truncation is the floor (and needs no libm call without SSE4.1).
        let p0 = (pos as i64).min(level.resolution - 1);
        base[k] = p0;
        frac[k] = pos - p0 as f32;
    }
    let mut idx = [0usize; 8];
    let mut w = [0f32; 8];
    let s1 = level.resolution + 1;
    for c in 0..8 {
        let o = [c & 1, (c >> 1) & 1, (c >> 2) & 1];
        let (cx, cy, cz) = (
            base[0] + o[0] as i64,
            base[1] + o[1] as i64,
            base[2] + o[2] as i64,
        );
        let i = if level.dense {
            cx + cy * s1 + cz * s1 * s1
        } else {
            let h = (cx as u32).wrapping_mul(HASH_PRIMES[0] as u32)
                ^ (cy as u32).wrapping_mul(HASH_PRIMES[1] as u32)
                ^ (cz as u32).wrapping_mul(HASH_PRIMES[2] as u32);
            (h & mask) as i64
        };
        idx[c] = (level.offset + i) as usize;
        let mut wc = 1.0f32;
        for k in 0..3 {
            wc *= if o[k] == 1 { frac[k] } else { 1.0 - frac[k] };
        }
        w[c] = wc;
    }
    (idx, w)
}

/// A boolean setting readable through `&self`.
#[derive(Debug, Default)]
struct Flag(std::sync::atomic::AtomicBool);

impl Flag {
    fn get(&self) -> bool {
        self.0.load(std::sync::atomic::Ordering::Relaxed)
    }
    fn set(&self, v: bool) {
        self.0.store(v, std::sync::atomic::Ordering::Relaxed)
    }
}

/// Width of a [`HashField`]'s pose-branch input for these configurations.
pub fn feature_width(config: &NerfHConfig, hash: &HashConfig) -> i64 {
    if hash.pose_freqs > 0 {
        config.width + encoded_dims(3, hash.pose_freqs, true)
    } else {
        config.width
    }
}

/// The hash-grid field: [`HashEncoding`] plus small MLPs for density, colour (with the
/// appearance embedding), the NeRF-W transient branch and, through [`FieldOutput::features`],
/// NeRF-P's pose branch.
#[derive(Debug)]
pub struct HashField {
    config: NerfHConfig,
    hash: HashConfig,
    deferred: Flag,
    pending: std::sync::Mutex<Vec<(Tensor, Tensor)>>,
    encoding: HashEncoding,
    density_1: Dense,
    density_2: Dense,
    color_1: Dense,
    color_2: Dense,
    color_3: Dense,
    appearance: Dense,
    transient: Option<TransientHeads>,
}

impl HashField {
    /// Create the field below `path`. From `config` it uses `width` (hidden units of every
    /// MLP, and the width of the pose branch's input), `dir_freqs`, `appearance_dim`,
    /// `histogram_bins`, `transient` and `transient_dim`; `depth`, `skip` and `pos_freqs`
    /// belong to the MLP field.
    pub fn new(path: &nn::Path<'_>, config: NerfHConfig, hash: HashConfig) -> Result<Self> {
        config.validate()?;
        hash.validate()?;
        let w = config.width;
        let encoding = HashEncoding::new(&(path / "hash"), hash)?;
        let dir_dims = encoded_dims(3, config.dir_freqs, true);
        let transient = if config.transient {
            Some(TransientHeads::new(path, &config, GEO_FEATURES, w)?)
        } else {
            None
        };
        Ok(Self {
            density_1: Dense::new(path, "density_1", encoding.dims(), w)?,
            density_2: Dense::new(path, "density_2", w, 1 + GEO_FEATURES)?,
            color_1: Dense::new(
                path,
                "color_1",
                GEO_FEATURES + dir_dims + config.appearance_dim,
                w,
            )?,
            color_2: Dense::new(path, "color_2", w, w)?,
            color_3: Dense::new(path, "color_3", w, 3)?,
            appearance: Dense::new(
                path,
                "appearance_embedding",
                config.histogram_bins,
                config.appearance_dim,
            )?,
            encoding,
            transient,
            config,
            hash,
            deferred: Flag::default(),
            pending: std::sync::Mutex::new(Vec::new()),
        })
    }

    /// The field configuration.
    pub fn config(&self) -> &NerfHConfig {
        &self.config
    }

    /// The hash configuration.
    pub fn hash_config(&self) -> &HashConfig {
        &self.hash
    }

    /// Width of the per-sample features handed to the pose branch: `width`, plus
    /// `3 + 6 pose_freqs` when `pose_freqs > 0` (see [`HashConfig::pose_freqs`]).
    pub fn feature_width(&self) -> i64 {
        feature_width(&self.config, &self.hash)
    }

    /// The encoding.
    pub fn encoding(&self) -> &HashEncoding {
        &self.encoding
    }

    /// Unit-cube coordinates of NeRF-world points.
    pub fn to_unit(&self, points: &Tensor) -> Result<Tensor> {
        Ok(points
            .f_add_scalar(self.hash.bound)?
            .f_div_scalar(2.0 * self.hash.bound)?)
    }

    fn encode(&self, points: &Tensor) -> Result<Tensor> {
        let x01 = self.to_unit(points)?;
        let cpu_f32 = points.device() == Device::Cpu
            && points.f_kind()? == Kind::Float
            && self.encoding.table.f_kind()? == Kind::Float;
        let fused = cpu_f32
            && (!grad_recording()?
                || !(points.requires_grad() || self.encoding.table.requires_grad()));
        if fused {
            return self.encoding.encode_fused(&x01);
        }
        let deferred = cpu_f32
            && self.deferred.get()
            && self.encoding.table.requires_grad()
            && !points.requires_grad();
        if deferred {
            // The fused forward, and a leaf in place of the table: the caller's backward
            // fills the leaf's gradient, which `table_gradient_fused` scatters into the table
            // (see `set_deferred_table_grad`).
            let leaf = self.encoding.encode_fused(&x01)?.set_requires_grad(true);
            self.pending
                .lock()
                .map_err(|_| config_err("field", "the pending-gradient list is poisoned".into()))?
                .push((x01.f_detach()?, leaf.shallow_clone()));
            return Ok(leaf);
        }
        self.encoding.encode(&x01)
    }

    /// Opt in to the fused backward scatter of the table gradient (CPU, float32): while on,
    /// renders that need the table's gradient but not the positions' encode with the fused
    /// kernel into fresh leaf tensors and record `(x01, leaf)` pairs, which
    /// [`take_pending`](Self::take_pending) hands out. The caller must then, after its
    /// backward pass, add `encoding().table_gradient_fused(x01, leaf.grad)` to the table's
    /// gradient (the Python `NerfModel` does it with tensor hooks). Off by default: libtorch's
    /// autograd alone then computes every gradient.
    pub fn set_deferred_table_grad(&self, on: bool) {
        self.deferred.set(on);
    }

    /// The `(x01, leaf)` pairs recorded since the last call (see
    /// [`set_deferred_table_grad`](Self::set_deferred_table_grad)).
    pub fn take_pending(&self) -> Result<Vec<(Tensor, Tensor)>> {
        Ok(std::mem::take(&mut *self.pending.lock().map_err(|_| {
            config_err("field", "the pending-gradient list is poisoned".into())
        })?))
    }

    fn trunk(&self, points: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let h = self.density_1.relu(&self.encode(points)?)?;
        let out = self.density_2.forward(&h)?;
        let sigma = out.f_select(-1, 0)?.f_clamp_max(LOG_SIGMA_MAX)?.f_exp()?;
        let geo = out.f_narrow(-1, 1, GEO_FEATURES)?;
        Ok((sigma, geo, h))
    }

    /// Static density `[M]` at NeRF-world `points` `[M, 3]` (0 outside the box).
    pub fn density(&self, points: &Tensor) -> Result<Tensor> {
        let (sigma, _, _) = self.trunk(points)?;
        Ok(sigma.f_mul(&self.inside(points)?.f_to_kind(sigma.f_kind()?)?)?)
    }

    /// Whether `points` `[..., 3]` lie in the box.
    pub fn inside(&self, points: &Tensor) -> Result<Tensor> {
        let b = self.hash.bound;
        Ok(points
            .f_abs()?
            .f_le(b)?
            .f_all_dims(Some(&[-1i64][..]), false)?)
    }

    /// Evaluate the field at packed `points` `[M, 3]` seen along `dirs` `[M, 3]` (unit) with
    /// histograms `[M, bins]` or `[1, bins]`. Outputs are per sample (`[M]`, `[M, 3]`,
    /// features `[M, feature_width()]`).
    pub fn forward(
        &self,
        points: &Tensor,
        dirs: &Tensor,
        histogram: &Tensor,
    ) -> Result<FieldOutput> {
        self.evaluate(points, dirs, histogram, true)
    }

    /// [`HashField::forward`], building the pose-branch input only when `pose_input`: without
    /// it, `features` is the hidden layer `h` alone `[M, width]` (the renderer passes `false`
    /// when no pose branch reads the features, which saves the encoding and concatenation).
    pub(crate) fn evaluate(
        &self,
        points: &Tensor,
        dirs: &Tensor,
        histogram: &Tensor,
        pose_input: bool,
    ) -> Result<FieldOutput> {
        let p = check::ndim("points", points, 2, "[M, 3]")?;
        if p[1] != 3 || dirs.size() != p {
            return Err(RenderError::Shape {
                arg: "points".into(),
                expected: "points and dirs of shape [M, 3]".into(),
                got: p,
            }
            .into());
        }
        let m = p[0];
        let bins = self.config.histogram_bins;
        let hs = histogram.size();
        if !(hs.len() == 2 && (hs[0] == m || hs[0] == 1) && hs[1] == bins) {
            return Err(RenderError::Shape {
                arg: "histogram".into(),
                expected: format!("shape [{m}, {bins}] or [1, {bins}]"),
                got: hs,
            }
            .into());
        }
        let (sigma, geo, h) = self.trunk(points)?;
        let d_enc = positional_encoding(dirs, self.config.dir_freqs, true)?;
        let a = self
            .appearance
            .forward(histogram)?
            .f_expand([m, -1], false)?;
        let c = self
            .color_1
            .relu(&Tensor::f_cat(&[&geo, &d_enc, &a], -1)?)?;
        let rgb = self.color_3.forward(&self.color_2.relu(&c)?)?.f_sigmoid()?;
        let transient = match &self.transient {
            None => None,
            Some(t) => {
                let emb = t.embedding(histogram)?.f_expand([m, -1], false)?;
                Some(t.forward(&geo, &emb)?)
            }
        };
        let features = if pose_input && self.hash.pose_freqs > 0 {
            let x = positional_encoding(points, self.hash.pose_freqs, true)?;
            Tensor::f_cat(&[&h, &x], -1)?
        } else {
            h
        };
        Ok(FieldOutput {
            sigma,
            rgb,
            transient,
            features,
        })
    }
}

/// The occupancy grid: a `res^3` grid of cells over `[-bound, bound]^3` with a running maximum
/// of the density seen in each cell; the renderer samples only occupied cells.
///
/// State (both `[res^3]`, x fastest, then y, then z): `density` (`-1`: never measured, counted
/// as occupied) and `occupied` (0 or 1).
#[derive(Debug)]
pub struct OccupancyGrid {
    resolution: i64,
    bound: f64,
    density: Tensor,
    occupied: Tensor,
}

/// How an [`OccupancyGrid`] is refreshed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OccupancyUpdate {
    /// Factor applied to the stored densities before the new maxima (instant-NGP: 0.95).
    pub decay: f64,
    /// A cell is occupied when its density exceeds `min(mean density, -ln(1 - alpha) / dt)`
    /// with this opacity `alpha` per step `dt` (instant-NGP: 0.01).
    pub alpha_threshold: f64,
    /// Ray-marching step `dt` the threshold refers to (NeRF world units).
    pub step: f64,
    /// Fraction of the cells measured in this update (0 < f <= 1; random cells, seeded).
    pub fraction: f64,
    /// Seed of the random points in the cells (and of the cell choice).
    pub seed: u64,
}

impl OccupancyGrid {
    /// A grid of `resolution^3` cells over `[-bound, bound]^3`, every cell occupied, its state
    /// created below `path` (not trainable).
    pub fn new(path: &nn::Path<'_>, resolution: i64, bound: f64) -> Result<Self> {
        let n = resolution * resolution * resolution;
        let density = path.f_var("density", &[n], nn::Init::Const(-1.0))?;
        let occupied = path.f_var("occupied", &[n], nn::Init::Const(1.0))?;
        let _ = density.set_requires_grad(false);
        let _ = occupied.set_requires_grad(false);
        Ok(Self {
            resolution,
            bound,
            density,
            occupied,
        })
    }

    /// Cells per side.
    pub fn resolution(&self) -> i64 {
        self.resolution
    }

    /// The stored densities `[res^3]`.
    pub fn density(&self) -> &Tensor {
        &self.density
    }

    /// The occupancy `[res^3]` (1 occupied, 0 empty).
    pub fn occupied(&self) -> &Tensor {
        &self.occupied
    }

    /// Fraction of occupied cells.
    pub fn occupied_fraction(&self) -> Result<f64> {
        Ok(self.occupied.f_mean(None::<Kind>)?.f_double_value(&[])?)
    }

    /// Flat cell index `[...]` (int64, clamped into the grid) and whether each point `[..., 3]`
    /// lies in the box.
    pub fn cells(&self, points: &Tensor) -> Result<(Tensor, Tensor)> {
        let r = self.resolution;
        let p = points.f_detach()?;
        let inside = p
            .f_abs()?
            .f_le(self.bound)?
            .f_all_dims(Some(&[-1i64][..]), false)?;
        let ijk = p
            .f_add_scalar(self.bound)?
            .f_mul_scalar(r as f64 / (2.0 * self.bound))?
            .f_floor()?
            .f_clamp(0.0, (r - 1) as f64)?
            .f_to_kind(Kind::Int64)?;
        let idx = ijk
            .f_select(-1, 0)?
            .f_add(&ijk.f_select(-1, 1)?.f_mul_scalar(r)?)?
            .f_add(&ijk.f_select(-1, 2)?.f_mul_scalar(r * r)?)?;
        Ok((idx, inside))
    }

    /// Whether each point `[..., 3]` lies in an occupied cell of the box.
    pub fn mask(&self, points: &Tensor) -> Result<Tensor> {
        let (idx, inside) = self.cells(points)?;
        let occ = self
            .occupied
            .f_to_device(points.device())?
            .f_gt(0.5)?
            .f_index_select(0, &idx.f_reshape([-1])?)?
            .f_reshape(idx.size())?;
        Ok(occ.f_logical_and(&inside)?)
    }

    /// Centres of the cells `[res^3, 3]` (NeRF world, in the flat-index order).
    pub fn cell_centres(&self, kind: Kind, device: Device) -> Result<Tensor> {
        let r = self.resolution;
        let i = Tensor::f_arange(r * r * r, (Kind::Int64, device))?;
        let x = i.f_remainder(r)?;
        let y = i.f_floor_divide_scalar(r)?.f_remainder(r)?;
        let z = i.f_floor_divide_scalar(r * r)?;
        let cell = 2.0 * self.bound / r as f64;
        Ok(Tensor::f_stack(&[x, y, z], -1)?
            .f_to_kind(kind)?
            .f_add_scalar(0.5)?
            .f_mul_scalar(cell)?
            .f_sub_scalar(self.bound)?)
    }

    /// Measure `density` at one random point in each chosen cell, fold it into the running
    /// maxima and re-threshold (no gradients).
    pub fn update(
        &self,
        density: impl Fn(&Tensor) -> Result<Tensor>,
        u: &OccupancyUpdate,
    ) -> Result<()> {
        if !(u.decay > 0.0 && u.decay <= 1.0) {
            return Err(config_err(
                "decay",
                format!("expected 0 < decay <= 1, got {}", u.decay),
            ));
        }
        if !(u.alpha_threshold > 0.0 && u.alpha_threshold < 1.0) {
            return Err(config_err(
                "alpha_threshold",
                format!("expected 0 < alpha < 1, got {}", u.alpha_threshold),
            ));
        }
        if !(u.step.is_finite() && u.step > 0.0) {
            return Err(config_err("step", format!("expected > 0, got {}", u.step)));
        }
        if !(u.fraction > 0.0 && u.fraction <= 1.0) {
            return Err(config_err(
                "fraction",
                format!("expected 0 < fraction <= 1, got {}", u.fraction),
            ));
        }
        tch::no_grad(|| -> Result<()> {
            let kind = self.density.f_kind()?;
            let dev = self.density.device();
            let n = self.resolution.pow(3);
            let centres = self.cell_centres(kind, dev)?;
            let chosen = if u.fraction < 1.0 {
                let keys = sampling::seeded_uniform(&[n], u.seed ^ 0x5eed, &self.density)?;
                Some(keys.f_lt(u.fraction)?.f_nonzero()?.f_squeeze_dim(-1)?)
            } else {
                None
            };
            let centres = match &chosen {
                Some(c) => centres.f_index_select(0, c)?,
                None => centres,
            };
            let k = centres.size()[0];
            if k > 0 {
                let cell = 2.0 * self.bound / self.resolution as f64;
                let jitter = sampling::seeded_uniform(&[k, 3], u.seed, &self.density)?
                    .f_sub_scalar(0.5)?
                    .f_mul_scalar(cell)?;
                let pts = centres.f_add(&jitter)?;
                let mut sig = Vec::new();
                let chunk = 1 << 16;
                let mut s = 0;
                while s < k {
                    let len = chunk.min(k - s);
                    sig.push(density(&pts.f_narrow(0, s, len)?)?.f_to_kind(kind)?);
                    s += len;
                }
                let sigma = Tensor::f_cat(&sig, 0)?;
                let old = match &chosen {
                    Some(c) => self.density.f_index_select(0, c)?,
                    None => self.density.shallow_clone(),
                };
                let new = sigma.f_where_self(
                    &old.f_lt(0.0)?,
                    &old.f_mul_scalar(u.decay)?.f_maximum(&sigma)?,
                )?;
                let mut d = self.density.shallow_clone();
                match &chosen {
                    Some(c) => {
                        let _ = d.f_index_copy_(0, c, &new)?;
                    }
                    None => {
                        d.f_copy_(&new)?;
                    }
                }
            }
            self.rethreshold(u.alpha_threshold, u.step)
        })
    }

    fn rethreshold(&self, alpha: f64, step: f64) -> Result<()> {
        let known = self.density.f_ge(0.0)?;
        let count = known.f_sum(Kind::Float)?.f_double_value(&[])?;
        let mean = if count > 0.0 {
            self.density
                .f_clamp_min(0.0)?
                .f_sum(Kind::Double)?
                .f_double_value(&[])?
                / count
        } else {
            0.0
        };
        let thr = (-(1.0 - alpha).ln() / step).min(mean);
        let occ = self
            .density
            .f_gt(thr)?
            .f_logical_or(&known.f_logical_not()?)?
            .f_to_kind(self.occupied.f_kind()?)?;
        let mut o = self.occupied.shallow_clone();
        o.f_copy_(&occ)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::{render_rays_hash, RenderSettings};
    use pm_render::composite::{composite, CompositeOptions};

    fn small_hash() -> HashConfig {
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

    fn small_field() -> NerfHConfig {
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

    #[test]
    fn levels_dense_then_hashed() {
        let lv = levels(&small_hash());
        assert_eq!(lv.len(), 4);
        assert_eq!(lv[0].resolution, 4);
        assert_eq!(lv[3].resolution, 32);
        assert!(lv[0].dense && lv[0].size == 125);
        assert!(!lv[3].dense && lv[3].size == 1024);
        assert_eq!(lv[1].offset, 125);
        assert!(HashConfig {
            levels: 0,
            ..small_hash()
        }
        .validate()
        .unwrap_err()
        .to_string()
        .contains("hash.levels"));
    }

    /// The pose branch's input is the density MLP's hidden layer followed, when
    /// `pose_freqs > 0`, by the positional encoding of the position; the other outputs do not
    /// depend on `pose_freqs`, nor on whether the pose input is built.
    #[test]
    fn pose_input_appends_the_position_encoding() {
        let make = |pose_freqs: i64| {
            tch::manual_seed(4);
            let mut vs = nn::VarStore::new(Device::Cpu);
            let hash = HashConfig {
                pose_freqs,
                ..small_hash()
            };
            let field = HashField::new(&vs.root(), small_field(), hash).expect("field");
            vs.double();
            (vs, field)
        };
        let (_v0, plain) = make(0);
        let (_v3, rich) = make(3);
        assert_eq!(plain.feature_width(), 16);
        assert_eq!(rich.feature_width(), 16 + 3 * 7);
        let pts = Tensor::rand([11, 3], (Kind::Double, Device::Cpu)) * 1.6 - 0.8;
        let dirs = Tensor::randn([11, 3], (Kind::Double, Device::Cpu));
        let dirs = &dirs / dirs.norm_scalaropt_dim(2, [-1i64], true);
        let hist = Tensor::full([1, 10], 0.1, (Kind::Double, Device::Cpu));
        let a = plain.forward(&pts, &dirs, &hist).expect("plain");
        let b = rich.forward(&pts, &dirs, &hist).expect("rich");
        assert_eq!(b.features.size(), vec![11, 37]);
        assert!(a.features.equal(&b.features.narrow(-1, 0, 16)));
        let pe = positional_encoding(&pts, 3, true).expect("pe");
        assert!(pe.equal(&b.features.narrow(-1, 16, 21)));
        assert!(a.sigma.equal(&b.sigma) && a.rgb.equal(&b.rgb));
        // Without a pose branch to feed, the renderer's evaluation skips the encoding.
        let c = rich
            .evaluate(&pts, &dirs, &hist, false)
            .expect("no pose input");
        assert_eq!(c.features.size(), vec![11, 16]);
        assert!(c.features.equal(&a.features));
        assert!(c.sigma.equal(&b.sigma) && c.rgb.equal(&b.rgb));
        assert!(HashConfig {
            pose_freqs: 17,
            ..small_hash()
        }
        .validate()
        .unwrap_err()
        .to_string()
        .contains("hash.pose_freqs"));
    }

    /// The encoding's gradient with respect to the table and the positions against central
    /// finite differences (float64).
    #[test]
    fn encoding_gradient_matches_finite_differences() {
        tch::manual_seed(0);
        let mut vs = nn::VarStore::new(Device::Cpu);
        let enc = HashEncoding::new(&vs.root(), small_hash()).expect("enc");
        vs.double();
        tch::no_grad(|| {
            enc.table().shallow_clone().copy_(&Tensor::randn(
                enc.table().size(),
                (Kind::Double, Device::Cpu),
            ))
        });
        let x = Tensor::rand([7, 3], (Kind::Double, Device::Cpu)) * 0.9 + 0.05;
        let proj = Tensor::randn([7, enc.dims()], (Kind::Double, Device::Cpu));
        let loss = |x: &Tensor| (enc.encode(x).expect("encode") * &proj).sum(Kind::Double);
        let xg = x.detach().set_requires_grad(true);
        let grads = Tensor::run_backward(&[loss(&xg)], &[&xg, enc.table()], false, false);
        let eps = 1e-6;
        for i in 0..7 {
            for k in 0..3 {
                let e = Tensor::zeros([7, 3], (Kind::Double, Device::Cpu));
                let _ = e.get(i).get(k).fill_(eps);
                let fd = (loss(&(&x + &e)).double_value(&[]) - loss(&(&x - &e)).double_value(&[]))
                    / (2.0 * eps);
                let an = grads[0].double_value(&[i, k]);
                assert!(
                    (fd - an).abs() < 1e-5 * (1.0 + fd.abs()),
                    "x[{i},{k}]: {fd} vs {an}"
                );
            }
        }
        // The table enters linearly: the gradient of entry j is sum over uses of w * proj.
        let (idx, w) = enc.indices_weights(&x).expect("iw");
        let table_grad = grads[1].copy();
        let t0 = enc.table().detach().copy();
        for probe in [0i64, 40, 130, 777, 1500] {
            let row = idx
                .view([-1])
                .int64_value(&[probe * 3 % idx.numel() as i64]);
            for col in 0..2 {
                let bump = |sgn: f64| {
                    let t = t0.copy();
                    let _ = t
                        .get(row)
                        .get(col)
                        .fill_(t0.double_value(&[row, col]) + sgn * eps);
                    tch::no_grad(|| enc.table().shallow_clone().copy_(&t));
                    loss(&x).double_value(&[])
                };
                let fd = (bump(1.0) - bump(-1.0)) / (2.0 * eps);
                tch::no_grad(|| enc.table().shallow_clone().copy_(&t0));
                let an = table_grad.double_value(&[row, col]);
                assert!(
                    (fd - an).abs() < 1e-6 * (1.0 + fd.abs()),
                    "table[{row},{col}]: {fd} vs {an}"
                );
            }
        }
        assert_eq!(w.size(), vec![7, 4, 8]);
        let wsum = w.sum_dim_intlist(-1, false, None::<Kind>);
        assert!((wsum - 1.0).abs().max().double_value(&[]) < 1e-12);
    }

    /// The fused CPU kernels agree with the tch path: forward values, and the table gradient
    /// (backward scatter) with libtorch's autograd.
    #[test]
    fn fused_kernels_agree_with_tch() {
        // Specialised (1, 2 features per level) and generic (3) kernels; more positions than
        // one parallel block, so that the blocks' seams are covered too.
        for features_per_level in [2, 1, 3] {
            fused_kernels_agree_with_tch_at(features_per_level);
        }
    }

    fn fused_kernels_agree_with_tch_at(features_per_level: i64) {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = HashConfig {
            levels: 6,
            log2_table_size: 12,
            max_resolution: 128,
            features_per_level,
            ..small_hash()
        };
        let enc = HashEncoding::new(&vs.root(), cfg).expect("enc");
        tch::no_grad(|| {
            enc.table().shallow_clone().copy_(&Tensor::randn(
                enc.table().size(),
                (Kind::Float, Device::Cpu),
            ))
        });
        // Include points on the faces and outside the unit cube (clamped alike).
        let m = ENCODE_BLOCK as i64 + 1000;
        let x = Tensor::rand([m, 3], (Kind::Float, Device::Cpu)) * 1.2 - 0.1;
        let _ = x.get(0).fill_(1.0);
        let _ = x.get(1).fill_(0.0);
        let (i1, w1) = enc.indices_weights(&x).expect("tch iw");
        let (i2, w2) = enc.indices_weights_fused(&x).expect("fused iw");
        assert!(i1.equal(&i2), "corner indices differ");
        assert!((&w1 - &w2).abs().max().double_value(&[]) < 1e-5);
        // encode() with positions that require a gradient takes the pure tch path.
        let xg = x.detach().set_requires_grad(true);
        let a = enc.encode(&xg).expect("tch");
        let b = enc.encode_fused(&x).expect("fused");
        let diff = (a.detach() - &b).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "forward differs by {diff}");
        let g = Tensor::randn(a.size(), (Kind::Float, Device::Cpu));
        let want =
            Tensor::run_backward(&[(&a * &g).sum(Kind::Float)], &[enc.table()], false, false)
                .remove(0);
        let got = enc.table_gradient_fused(&x, &g).expect("backward");
        let diff = (&want - &got).abs().max().double_value(&[]);
        assert!(
            diff < 1e-3 * (1.0 + want.abs().max().double_value(&[])),
            "backward differs by {diff}"
        );
        // Errors name the argument.
        let e = enc
            .encode_fused(&x.to_kind(Kind::Double))
            .expect_err("f64")
            .to_string();
        assert!(e.contains("x01"), "{e}");
        assert!(enc.table_gradient_fused(&x, &g.narrow(0, 0, 5)).is_err());
    }

    fn host_cell(p: [f64; 3], res: i64, bound: f64) -> Option<i64> {
        if p.iter().any(|v| v.abs() > bound) {
            return None;
        }
        let ijk: Vec<i64> = p
            .iter()
            .map(|v| (((v + bound) / (2.0 * bound) * res as f64).floor() as i64).clamp(0, res - 1))
            .collect();
        Some(ijk[0] + ijk[1] * res + ijk[2] * res * res)
    }

    fn rays(n: i64, kind: Kind) -> (Tensor, Tensor) {
        let o = (Tensor::rand([n, 3], (kind, Device::Cpu)) - 0.5) * 0.4;
        let d = Tensor::randn([n, 3], (kind, Device::Cpu));
        let d = &d / d.norm_scalaropt_dim(2.0, [1], true);
        (o, d)
    }

    /// Occupancy skipping never drops a sample in an occupied cell and never keeps one in an
    /// empty cell: the packed render equals a dense composite of every sample with the density
    /// masked by an independently computed (host) occupancy.
    #[test]
    fn occupancy_skipping_is_exact() {
        tch::manual_seed(2);
        let vs = nn::VarStore::new(Device::Cpu);
        let svs = nn::VarStore::new(Device::Cpu);
        let mut vs = vs;
        let mut svs = svs;
        let field = HashField::new(&vs.root(), small_field(), small_hash()).expect("field");
        let grid = OccupancyGrid::new(&svs.root(), 8, 1.0).expect("grid");
        vs.double();
        svs.double();
        let occ_host: Vec<f64> = (0..512)
            .map(|i| ((i * 7919) % 3 != 0) as i64 as f64)
            .collect();
        tch::no_grad(|| {
            grid.occupied()
                .shallow_clone()
                .copy_(&Tensor::from_slice(&occ_host))
        });
        let (o, d) = rays(40, Kind::Double);
        let hist = Tensor::full([1, 10], 0.1, (Kind::Double, Device::Cpu));
        let s = RenderSettings {
            near: 0.1,
            far: 1.8,
            n_coarse: 40,
            n_fine: 30,
            min_transmittance: 0.0,
            background: Some(1.0),
            ..Default::default()
        };
        let got = render_rays_hash(&field, &grid, None, &o, &d, &hist, &s).expect("render");
        // Dense reference: all 70 samples, sigma times the host occupancy of each sample.
        let (near, far) = sampling::near_far_constant(40, 0.1, 1.8, &o).expect("nf");
        let t = sampling::stratified(&near, &far, 70, false, None).expect("t");
        let pts = sampling::points(&o, &d, &t).expect("pts");
        let dirs = d.unsqueeze(1).expand([40, 70, 3], false).reshape([-1, 3]);
        let out = field
            .forward(&pts.reshape([-1, 3]), &dirs, &hist)
            .expect("field");
        let flat: Vec<f64> = Vec::<f64>::try_from(pts.reshape([-1])).expect("host");
        let mask: Vec<f64> = flat
            .chunks(3)
            .map(|p| match host_cell([p[0], p[1], p[2]], 8, 1.0) {
                Some(c) => occ_host[c as usize],
                None => 0.0,
            })
            .collect();
        let kept = mask.iter().sum::<f64>();
        assert!(
            kept > 100.0 && kept < 2700.0,
            "{kept} of 2800 samples occupied"
        );
        let m = Tensor::from_slice(&mask).view([40, 70]);
        let sigma = out.sigma.view([40, 70]) * &m;
        let bg = Tensor::ones([3], (Kind::Double, Device::Cpu));
        let want = composite(
            &sigma,
            &sampling::deltas(&t, 1.7 / 70.0).expect("d"),
            &out.rgb.view([40, 70, 3]),
            &CompositeOptions {
                t: Some(&t),
                background: Some(&bg),
            },
        )
        .expect("composite");
        let diff = (&got.rgb - &want.values).abs().max().double_value(&[]);
        assert!(diff < 1e-10, "rgb differs by {diff}");
        let diff = (&got.depth - &want.depth).abs().max().double_value(&[]);
        assert!(diff < 1e-10, "depth differs by {diff}");
        // And the grid's own mask agrees with the host cell computation.
        let gm = grid
            .mask(&pts)
            .expect("mask")
            .to_kind(Kind::Double)
            .view([-1]);
        assert!(gm.equal(&Tensor::from_slice(&mask)));
    }

    /// Early ray termination changes a render by at most the transmittance it gives up.
    #[test]
    fn early_termination_is_bounded() {
        tch::manual_seed(3);
        let mut vs = nn::VarStore::new(Device::Cpu);
        let svs = nn::VarStore::new(Device::Cpu);
        let field = HashField::new(&vs.root(), small_field(), small_hash()).expect("field");
        let grid = OccupancyGrid::new(&svs.root(), 8, 1.0).expect("grid");
        vs.double();
        let mut svs = svs;
        svs.double();
        // Dense density so rays saturate early.
        for (name, t) in vs.variables() {
            if name == "density_2.bias" {
                let _ = tch::no_grad(|| t.shallow_clone().fill_(3.0));
            }
        }
        let (o, d) = rays(64, Kind::Double);
        let hist = Tensor::full([1, 10], 0.1, (Kind::Double, Device::Cpu));
        let base = RenderSettings {
            near: 0.05,
            far: 1.5,
            march_steps: 128,
            min_transmittance: 0.0,
            ..Default::default()
        };
        let full = render_rays_hash(&field, &grid, None, &o, &d, &hist, &base).expect("full");
        let ert = render_rays_hash(
            &field,
            &grid,
            None,
            &o,
            &d,
            &hist,
            &RenderSettings {
                min_transmittance: 1e-3,
                ..base
            },
        )
        .expect("ert");
        let diff = (&full.rgb - &ert.rgb).abs().max().double_value(&[]);
        assert!(diff <= 1e-3 + 1e-12, "ERT changed colour by {diff}");
        assert!(full.opacity.min().double_value(&[]) > 0.99);
    }

    /// The occupancy update marks the cells of a dense blob occupied and far-away cells empty.
    #[test]
    fn occupancy_update_follows_the_density() {
        let svs = nn::VarStore::new(Device::Cpu);
        let grid = OccupancyGrid::new(&svs.root(), 16, 1.0).expect("grid");
        assert_eq!(grid.occupied_fraction().expect("f"), 1.0);
        let blob = |p: &Tensor| -> Result<Tensor> {
            let r = p.f_norm_scalaropt_dim(2.0, [-1], false)?;
            Ok(r.f_lt(0.4)?.f_to_kind(Kind::Float)?.f_mul_scalar(100.0)?)
        };
        let u = OccupancyUpdate {
            decay: 0.95,
            alpha_threshold: 0.01,
            step: 0.01,
            fraction: 1.0,
            seed: 4,
        };
        grid.update(blob, &u).expect("update");
        let centres = grid.cell_centres(Kind::Float, Device::Cpu).expect("c");
        let r = centres.norm_scalaropt_dim(2.0, [-1], false);
        let occ = grid.occupied().gt(0.5);
        let cell_diag = 2.0 / 16.0 * 3f64.sqrt() / 2.0;
        // Cells entirely inside the blob are occupied, cells entirely outside are empty.
        assert!(
            occ.masked_select(&r.lt(0.4 - cell_diag))
                .all()
                .int64_value(&[])
                == 1
        );
        assert!(
            occ.masked_select(&r.gt(0.4 + cell_diag))
                .any()
                .int64_value(&[])
                == 0
        );
        // A partial update keeps the other cells' state and decays the measured ones.
        let before = grid.density().copy();
        let zero = |p: &Tensor| -> Result<Tensor> { Ok(p.f_select(-1, 0)?.f_zeros_like()?) };
        grid.update(zero, &OccupancyUpdate { fraction: 0.5, ..u })
            .expect("partial");
        let after = grid.density();
        let blob_cells = before.gt(0.0);
        let changed = after.ne_tensor(&before).masked_select(&blob_cells);
        let frac = changed
            .to_kind(Kind::Float)
            .mean(Kind::Float)
            .double_value(&[]);
        assert!(
            (0.3..0.7).contains(&frac),
            "{frac} of the blob's cells measured"
        );
        // Measured blob cells decayed (0.95 x, not replaced by the zero density).
        let ratio = (after.masked_select(&blob_cells) / before.masked_select(&blob_cells))
            .masked_select(&changed);
        assert!((ratio - 0.95).abs().max().double_value(&[]) < 1e-6);
        assert!(grid
            .update(blob, &OccupancyUpdate { decay: 0.0, ..u })
            .is_err());
    }
}
