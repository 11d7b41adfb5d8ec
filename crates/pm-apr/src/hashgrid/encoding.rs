//! The multiresolution hash encoding: its configuration, levels and table, written with tch
//! ops (differentiable, CPU and CUDA) and as fused Rust CPU kernels (float32, no gradient).

use super::config_err;
use crate::Result;
use pm_render::host::{host_slice, host_slice_mut};
use pm_render::RenderError;
use rayon::prelude::*;
use tch::{nn, Device, Kind, Tensor};

/// instant-NGP's hashing primes of the `y` and `z` coordinates (`x` uses 1).
pub const HASH_PRIMES: [u64; 3] = [1, 2_654_435_761, 805_459_861];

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
                    host_slice::<f32>(&x),
                    host_slice_mut::<i64>(&idx),
                    host_slice_mut::<f32>(&w),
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
                            let (ci, cw, _) = corners(p, level, mask);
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
        let (encode, _) = kernels(f)?;
        let table = self.table.f_detach()?.f_contiguous()?;
        let out = Tensor::f_empty([m, width as i64], (Kind::Float, Device::Cpu))?;
        {
            // SAFETY: `x`, `table` are contiguous float32 CPU tensors alive for this block;
            // `out` is freshly allocated and aliased by nothing else (every element is
            // written below before it is read).
            let (xs, ts, os) = unsafe {
                (
                    host_slice::<f32>(&x),
                    host_slice::<f32>(&table),
                    host_slice_mut::<f32>(&out),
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
                        encode(xb, ts, level, mask, dst);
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

    /// [`encode_fused`](Self::encode_fused) and the encoding's Jacobian with respect to the
    /// positions, `jac` `[M, levels * features_per_level, 3]` (`jac[m, i, k] = d enc[m, i] /
    /// d x01[m, k]`; zero along an axis where the position lies outside `[0, 1]`, as the tch
    /// path's clamp), as one fused Rust CPU kernel (float32, no gradient).
    /// [`encode_differentiable`](Self::encode_differentiable) builds on it.
    pub fn encode_fused_jacobian(&self, x01: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = self.fused_inputs(x01, "x01")?;
        let m = x.size()[0];
        let f = self.cfg.features_per_level as usize;
        let width = self.levels.len() * f;
        let kernel = jacobian_kernel(f)?;
        let table = self.table.f_detach()?.f_contiguous()?;
        let out = Tensor::f_empty([m, width as i64], (Kind::Float, Device::Cpu))?;
        let jac = Tensor::f_empty([m, width as i64, 3], (Kind::Float, Device::Cpu))?;
        {
            // SAFETY: `x`, `table` are contiguous float32 CPU tensors alive for this block;
            // `out` and `jac` are freshly allocated and aliased by nothing else (every element
            // is written below before it is read).
            let (xs, ts, os, js) = unsafe {
                (
                    host_slice::<f32>(&x),
                    host_slice::<f32>(&table),
                    host_slice_mut::<f32>(&out),
                    host_slice_mut::<f32>(&jac),
                )
            };
            let mask = (1u32 << self.cfg.log2_table_size).wrapping_sub(1);
            let levels = self.levels.as_slice();
            let block = ENCODE_BLOCK;
            os.par_chunks_mut(width * block)
                .zip(js.par_chunks_mut(3 * width * block))
                .enumerate()
                .for_each(|(chunk, (rows, jrows))| {
                    let n = rows.len() / width;
                    let xb = &xs[3 * chunk * block..3 * (chunk * block + n)];
                    // Level-major scratch as in encode_fused: [l][k][j] and [l][k][j][axis].
                    let mut se = vec![0f32; n * width];
                    let mut sj = vec![0f32; 3 * n * width];
                    for (l, level) in levels.iter().enumerate() {
                        kernel(
                            xb,
                            ts,
                            level,
                            mask,
                            &mut se[l * n * f..(l + 1) * n * f],
                            &mut sj[3 * l * n * f..3 * (l + 1) * n * f],
                        );
                    }
                    for k in 0..n {
                        for l in 0..levels.len() {
                            let src = (l * n + k) * f;
                            let dst = k * width + l * f;
                            rows[dst..dst + f].copy_from_slice(&se[src..src + f]);
                            jrows[3 * dst..3 * (dst + f)]
                                .copy_from_slice(&sj[3 * src..3 * (src + f)]);
                        }
                    }
                });
        }
        Ok((out, jac))
    }

    /// The encoding of `x01` `[M, 3]` with libtorch's autograd seeing its gradient with
    /// respect to the positions (not the table): on the CPU in float32 the values of
    /// [`encode_fused`](Self::encode_fused) plus `sum_k jac[.., k] * (x01_k - detach(x01_k))`,
    /// which is zero in value and carries the Jacobian of
    /// [`encode_fused_jacobian`](Self::encode_fused_jacobian) to `x01`, so the backward is one
    /// `[M, width, 3]` product instead of the tch path's graph over `[M, levels, 8, 3]`
    /// corners; elsewhere the tch path [`encode`](Self::encode).
    pub fn encode_differentiable(&self, x01: &Tensor) -> Result<Tensor> {
        let cpu_f32 = x01.device() == Device::Cpu
            && x01.f_kind()? == Kind::Float
            && self.table.f_kind()? == Kind::Float
            && self.table.device() == Device::Cpu;
        if !cpu_f32 {
            return self.encode(x01);
        }
        let (enc, jac) = self.encode_fused_jacobian(x01)?;
        let dx = x01.f_sub(&x01.f_detach()?)?.f_unsqueeze(1)?; // [M, 1, 3], zero
        Ok(enc.f_add(&jac.f_mul(&dx)?.f_sum_dim_intlist(-1, false, None::<Kind>)?)?)
    }

    /// The gradient of `sum(encode(x01) * grad_out)` with respect to the table, as one fused
    /// Rust CPU kernel (float32): the backward scatter-add of the encoding, parallel over the
    /// levels (whose table slices are disjoint).
    pub fn table_gradient_fused(&self, x01: &Tensor, grad_out: &Tensor) -> Result<Tensor> {
        let x = self.fused_inputs(x01, "x01")?;
        let m = x.size()[0];
        let f = self.cfg.features_per_level as usize;
        let width = self.levels.len() * f;
        let (_, scatter) = kernels(f)?;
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
                    host_slice::<f32>(&x),
                    host_slice::<f32>(&g),
                    host_slice_mut::<f32>(&grad),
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
                    scatter(xs, gs, &local, mask, l, width, dst);
                });
        }
        Ok(grad)
    }
}

/// Positions per parallel block of [`HashEncoding::encode_fused`]: large enough that a
/// level's corner rows are mostly found in the cache, small enough that the scratch buffer
/// (`ENCODE_BLOCK * width` floats, 2 MiB at 16 levels of 2 features) stays near the core.
const ENCODE_BLOCK: usize = 16384;

type EncodeKernel = fn(&[f32], &[f32], &Level, u32, &mut [f32]);
type ScatterKernel = fn(&[f32], &[f32], &Level, u32, usize, usize, &mut [f32]);

/// The forward and backward kernels specialised for `f` features per level (the values
/// [`HashConfig::validate`] allows).
fn kernels(f: usize) -> Result<(EncodeKernel, ScatterKernel)> {
    macro_rules! specialised {
        ($($n:literal),*) => {
            match f {
                $($n => (encode_level::<$n> as EncodeKernel, scatter_level::<$n> as ScatterKernel),)*
                _ => {
                    return Err(config_err(
                        "hash.features_per_level",
                        format!("expected 1..=8, got {f}"),
                    ))
                }
            }
        };
    }
    Ok(specialised!(1, 2, 3, 4, 5, 6, 7, 8))
}

type JacobianKernel = fn(&[f32], &[f32], &Level, u32, &mut [f32], &mut [f32]);

/// The Jacobian kernel of [`HashEncoding::encode_fused_jacobian`] for `f` features per level.
fn jacobian_kernel(f: usize) -> Result<JacobianKernel> {
    macro_rules! specialised {
        ($($n:literal),*) => {
            match f {
                $($n => jacobian_level::<$n> as JacobianKernel,)*
                _ => {
                    return Err(config_err(
                        "hash.features_per_level",
                        format!("expected 1..=8, got {f}"),
                    ))
                }
            }
        };
    }
    Ok(specialised!(1, 2, 3, 4, 5, 6, 7, 8))
}

/// One level of [`HashEncoding::encode_fused_jacobian`]: the features (`dst` `[n, F]` flat)
/// and their derivatives along the three axes (`jac` `[n, F, 3]` flat) of the positions `xb`.
#[inline(never)]
fn jacobian_level<const F: usize>(
    xb: &[f32],
    ts: &[f32],
    level: &Level,
    mask: u32,
    dst: &mut [f32],
    jac: &mut [f32],
) {
    let res = level.resolution as f32;
    for ((p, out), jout) in xb
        .chunks_exact(3)
        .zip(dst.chunks_exact_mut(F))
        .zip(jac.chunks_exact_mut(3 * F))
    {
        let p = [p[0], p[1], p[2]];
        let (idx, w, frac) = corners(p, level, mask);
        // d frac_k / d x_k: the resolution inside [0, 1], 0 where the clamp holds the position.
        let scale = p.map(|x| if (0.0..=1.0).contains(&x) { res } else { 0.0 });
        let mut acc = [0f32; F];
        let mut dacc = [[0f32; 3]; F];
        for c in 0..8 {
            let o = [c & 1, (c >> 1) & 1, (c >> 2) & 1];
            let lin = |k: usize| if o[k] == 1 { frac[k] } else { 1.0 - frac[k] };
            let sign = |k: usize| if o[k] == 1 { 1.0f32 } else { -1.0 };
            let dw = [
                sign(0) * lin(1) * lin(2) * scale[0],
                lin(0) * sign(1) * lin(2) * scale[1],
                lin(0) * lin(1) * sign(2) * scale[2],
            ];
            let src: &[f32; F] = ts[idx[c] * F..(idx[c] + 1) * F]
                .try_into()
                .expect("a row of F features");
            for j in 0..F {
                acc[j] += w[c] * src[j];
                for k in 0..3 {
                    dacc[j][k] += dw[k] * src[j];
                }
            }
        }
        out.copy_from_slice(&acc);
        for j in 0..F {
            jout[3 * j..3 * j + 3].copy_from_slice(&dacc[j]);
        }
    }
}

/// One level of [`HashEncoding::encode_fused`] for the positions `xb` (`[n, 3]` flat) into
/// `dst` (`[n, F]` flat, every element written), with `F` features per level known at compile
/// time.
#[inline(never)]
fn encode_level<const F: usize>(xb: &[f32], ts: &[f32], level: &Level, mask: u32, dst: &mut [f32]) {
    for (p, out) in xb.chunks_exact(3).zip(dst.chunks_exact_mut(F)) {
        let (idx, w, _) = corners([p[0], p[1], p[2]], level, mask);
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
        let (idx, w, _) = corners([p[0], p[1], p[2]], level, mask);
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

/// Whether libtorch records operations for autograd at this point (not inside `no_grad`).
pub fn grad_recording() -> Result<bool> {
    let probe = Tensor::f_zeros([1], (Kind::Float, Device::Cpu))?.set_requires_grad(true);
    Ok(probe.f_mul_scalar(1.0)?.requires_grad())
}

/// Table rows and trilinear weights of the 8 corners of `p` (unit cube) at `level`, exactly as
/// [`HashEncoding::indices_weights`] computes them, and the position's offsets within its
/// cell (the weights' factors).
#[inline(always)]
fn corners(p: [f32; 3], level: &Level, mask: u32) -> ([usize; 8], [f32; 8], [f32; 3]) {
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
    (idx, w, frac)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hashgrid::testing::small_hash;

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
        // Kernels specialised for 1, 2 and 3 features per level; more positions than one
        // parallel block, so that the blocks' seams are covered too.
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
        // The positions' gradient through the fused Jacobian equals libtorch's autograd of
        // the tch path (zero along a clamped axis), and its value the fused forward.
        let xj = x.detach().set_requires_grad(true);
        let c = enc.encode_differentiable(&xj).expect("differentiable");
        assert!(
            c.detach().equal(&b),
            "differentiable forward differs from encode_fused"
        );
        let a2 = enc.encode(&xg).expect("tch");
        let want =
            Tensor::run_backward(&[(&a2 * &g).sum(Kind::Float)], &[&xg], false, false).remove(0);
        let got =
            Tensor::run_backward(&[(&c * &g).sum(Kind::Float)], &[&xj], false, false).remove(0);
        let diff = (&want - &got).abs().max().double_value(&[]);
        assert!(
            diff < 1e-3 * (1.0 + want.abs().max().double_value(&[])),
            "position gradient differs by {diff}"
        );
        let outside = x.lt(0.0).logical_or(&x.gt(1.0));
        assert!(
            outside.any().int64_value(&[]) == 1,
            "no clamped coordinate tested"
        );
        assert_eq!(
            got.masked_select(&outside).abs().max().double_value(&[]),
            0.0,
            "a clamped coordinate got a gradient"
        );
        // Errors name the argument.
        let e = enc
            .encode_fused(&x.to_kind(Kind::Double))
            .expect_err("f64")
            .to_string();
        assert!(e.contains("x01"), "{e}");
        assert!(enc.table_gradient_fused(&x, &g.narrow(0, 0, 5)).is_err());
    }
}
