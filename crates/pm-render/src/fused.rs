//! Fused CPU compositing kernel: one pass per ray over densities and values, rayon across
//! rays, with a hand-written backward.
//!
//! Same formulas as [`crate::composite`] (see there), computed as a running product
//! `T_{i+1} = T_i * exp(-sigma_i delta_i)` with one `exp` per sample. Values are read once in
//! the forward pass (the inner loop over channels is contiguous and vectorises), and once more
//! in the backward pass. When the transmittance underflows to exactly zero the remaining
//! samples of the ray have weight zero and their values are not read (exact).
//!
//! The backward pass, for upstream gradients `g_v` (values), `g_w` (weights), `g_T`
//! (transmittance), `g_o` (opacity) and `g_d` (depth), uses per sample
//! `G_i = <g_v, v_i> + g_w,i + g_o - <g_v, bg> + g_d t_i` and, with `tau_i = sigma_i delta_i`,
//!
//! ```text
//! dL/dtau_k = G_k T_k exp(-tau_k) - sum_{i>k} (G_i w_i + g_T,i T_i)
//! dL/dsigma_k = dL/dtau_k delta_k          dL/ddelta_k = dL/dtau_k sigma_k (+ g_d sum_{i>k} w_i
//!                                                          when depth is measured from deltas)
//! dL/dv_{k,c} = w_k g_v,c                   dL/dt_k = g_d w_k     dL/dbg_c = (1 - opacity) g_v,c
//! ```
//!
//! computed in one reverse sweep per ray. Inputs are validated in the kernel itself (NaN,
//! inf, negative density or interval) so that no extra pass over the data is needed.

use crate::check;
use crate::composite::{validate_layout, CompositeOptions, Composited};
use crate::error::{RenderError, Result};
use crate::host::{host_slice, host_slice_mut};
use rayon::prelude::*;
use tch::{Device, Kind, Tensor};

/// Floating-point element types the kernel runs on (`f32`, `f64`).
pub trait Real:
    Copy
    + Send
    + Sync
    + PartialOrd
    + PartialEq
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Neg<Output = Self>
    + std::ops::AddAssign
    + tch::kind::Element
    + 'static
{
    /// 1 (0 is `Element::ZERO`).
    const ONE: Self;
    /// `e^self`.
    fn exp(self) -> Self;
    /// Neither NaN nor infinite.
    fn is_finite(self) -> bool;
    /// `x[i] = e^(-x[i])` for `x[i] >= 0` (densities times intervals), in a form the compiler
    /// vectorises.
    fn exp_neg_in_place(x: &mut [Self]);
}

impl Real for f32 {
    const ONE: Self = 1.0;
    #[inline(always)]
    fn exp(self) -> Self {
        f32::exp(self)
    }
    #[inline(always)]
    fn is_finite(self) -> bool {
        f32::is_finite(self)
    }
    #[inline(always)]
    fn exp_neg_in_place(x: &mut [Self]) {
        for v in x.iter_mut() {
            *v = exp_neg_f32(*v);
        }
    }
}

impl Real for f64 {
    const ONE: Self = 1.0;
    #[inline(always)]
    fn exp(self) -> Self {
        f64::exp(self)
    }
    #[inline(always)]
    fn is_finite(self) -> bool {
        f64::is_finite(self)
    }
    #[inline(always)]
    fn exp_neg_in_place(x: &mut [Self]) {
        for v in x.iter_mut() {
            *v = (-*v).exp();
        }
    }
}

/// `e^(-x)` for `x >= 0` in float32, branch-free so that loops over it vectorise:
/// `2^k e^r` with `k = round(-x log2 e)` and a degree-7 Taylor polynomial on
/// `|r| <= ln 2 / 2` (relative error below 2e-7, about 1 ulp); 0 below `e^-87`; NaN stays NaN.
#[inline(always)]
fn exp_neg_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let y = -x;
    let yc = y.max(-87.0);
    let k = (yc * LOG2E).round();
    let r = (yc - k * LN2_HI) - k * LN2_LO;
    let mut p = 1.0 / 5040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    let scale = f32::from_bits((((k as i32) + 127) as u32) << 23);
    let out = p * scale;
    // Underflow to exactly 0 (as libm), and keep NaN.
    if y < -87.0 {
        0.0
    } else if y.is_nan() {
        f32::NAN
    } else {
        out
    }
}

/// Rays handed to one rayon task at least (amortises scheduling for small C).
const MIN_RAYS_PER_TASK: usize = 16;

/// What the in-kernel validation found wrong with one ray (the first problem wins).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Bad {
    SigmaNotFinite,
    SigmaNegative,
    DeltasNotFinite,
    DeltasNegative,
    TNotFinite,
    BackgroundNotFinite,
    ValuesNotFinite,
}

impl Bad {
    fn error(self) -> RenderError {
        let (arg, msg) = match self {
            Bad::SigmaNotFinite => ("sigma", "contains NaN or inf"),
            Bad::SigmaNegative => ("sigma", "expected all entries >= 0, found a negative one"),
            Bad::DeltasNotFinite => ("deltas", "contains NaN or inf"),
            Bad::DeltasNegative => ("deltas", "expected all entries >= 0, found a negative one"),
            Bad::TNotFinite => ("t", "contains NaN or inf"),
            Bad::BackgroundNotFinite => ("background", "contains NaN or inf"),
            Bad::ValuesNotFinite => (
                "values",
                "contains NaN or inf (the composited result is not finite)",
            ),
        };
        RenderError::value(arg, msg)
    }
}

#[inline(always)]
fn check_sample<T: Real>(s: T, d: T) -> Option<Bad> {
    if !s.is_finite() {
        Some(Bad::SigmaNotFinite)
    } else if s < T::ZERO {
        Some(Bad::SigmaNegative)
    } else if !d.is_finite() {
        Some(Bad::DeltasNotFinite)
    } else if d < T::ZERO {
        Some(Bad::DeltasNegative)
    } else {
        None
    }
}

/// A contiguous CPU copy (or the tensor itself when already contiguous) of dtype `kind`.
fn host(t: &Tensor) -> Result<Tensor> {
    Ok(t.f_detach()?.f_contiguous()?)
}

fn fused_kind(sigma: &Tensor) -> Result<Kind> {
    if sigma.device() != Device::Cpu {
        return Err(RenderError::Device {
            arg: "sigma".into(),
            expected: "cpu (the fused backend runs on the CPU; use backend \"torch\")".into(),
            got: check::device_name(sigma.device()),
        });
    }
    match check::kind_of("sigma", sigma)? {
        k @ (Kind::Float | Kind::Double) => Ok(k),
        other => Err(RenderError::DType {
            arg: "sigma".into(),
            expected: "torch.float32 or torch.float64 for the fused backend".into(),
            got: check::kind_name(other).into(),
        }),
    }
}

/// Forward pass of the fused kernel (CPU, float32 or float64). Validates like
/// [`crate::composite::composite`]; the outputs carry no autograd graph.
pub fn composite(
    sigma: &Tensor,
    deltas: &Tensor,
    values: &Tensor,
    opts: &CompositeOptions<'_>,
) -> Result<Composited> {
    validate_layout(sigma, deltas, values, opts)?;
    match fused_kind(sigma)? {
        Kind::Float => forward_typed::<f32>(sigma, deltas, values, opts),
        _ => forward_typed::<f64>(sigma, deltas, values, opts),
    }
}

fn forward_typed<T: Real>(
    sigma: &Tensor,
    deltas: &Tensor,
    values: &Tensor,
    opts: &CompositeOptions<'_>,
) -> Result<Composited> {
    let size = values.size();
    let (r, n, c) = (size[0] as usize, size[1] as usize, size[2] as usize);
    let kind = T::KIND;
    let (sigma, deltas, values) = (host(sigma)?, host(deltas)?, host(values)?);
    let t = opts.t.map(host).transpose()?;
    let bg = opts.background.map(host).transpose()?;
    let out_v = Tensor::f_empty([r as i64, c as i64], (kind, Device::Cpu))?;
    let out_w = Tensor::f_empty([r as i64, n as i64], (kind, Device::Cpu))?;
    let out_tr = Tensor::f_empty([r as i64, n as i64], (kind, Device::Cpu))?;
    let out_op = Tensor::f_empty([r as i64], (kind, Device::Cpu))?;
    let out_d = Tensor::f_empty([r as i64], (kind, Device::Cpu))?;
    // SAFETY: all tensors are contiguous CPU tensors of element type T (checked by
    // validate_layout + fused_kind, made contiguous above) and live until the end of this
    // function; the outputs were just allocated and are not aliased.
    let bad = unsafe {
        let s = host_slice::<T>(&sigma);
        let d = host_slice::<T>(&deltas);
        let v = host_slice::<T>(&values);
        let t = t.as_ref().map(|x| host_slice::<T>(x));
        let bg = bg.as_ref().map(|x| host_slice::<T>(x));
        let bg_per_ray = bg.is_some_and(|b| b.len() == r * c);
        let (avx2, avx512) = (has_avx2(), has_avx512());
        // Channel blocks (see `accumulate`): 16 vector registers of sums (1 KB) with
        // AVX-512, 8 (256 bytes) with AVX2, so that their loads have registers left.
        let wide = std::mem::size_of::<T>() == 4;
        // Colour rays go in groups of RGB_GROUP whose transmittance scans run in lock-step;
        // wider values one ray at a time. (validate_layout: R, N, C >= 1.)
        let g = if c == 3 { RGB_GROUP } else { 1 };
        host_slice_mut::<T>(&out_v)
            .par_chunks_mut(g * c)
            .zip(host_slice_mut::<T>(&out_w).par_chunks_mut(g * n))
            .zip(host_slice_mut::<T>(&out_tr).par_chunks_mut(g * n))
            .zip(host_slice_mut::<T>(&out_op).par_chunks_mut(g))
            .zip(host_slice_mut::<T>(&out_d).par_chunks_mut(g))
            .enumerate()
            .with_min_len(MIN_RAYS_PER_TASK.div_ceil(g))
            .filter_map(|(chunk, ((((ov, ow), otr), oop), od))| {
                let (r0, k) = (chunk * g, oop.len());
                let rn = r0 * n..(r0 + k) * n;
                let rays = Rays {
                    s: &s[rn.clone()],
                    d: &d[rn.clone()],
                    v: &v[r0 * n * c..(r0 + k) * n * c],
                    t: t.map(|t| &t[rn]),
                    bg: bg.map(|b| {
                        if bg_per_ray {
                            &b[r0 * c..(r0 + k) * c]
                        } else {
                            b
                        }
                    }),
                    bg_per_ray,
                };
                let mut out = Outs {
                    v: ov,
                    w: ow,
                    tr: otr,
                    op: oop,
                    depth: od,
                };
                if c == 3 {
                    return forward_rgb(&rays, &mut out, avx2);
                }
                #[cfg(target_arch = "x86_64")]
                {
                    // SAFETY (inside the enclosing unsafe block): has_avx512() / has_avx2()
                    // checked the CPU. Narrow values (C < 3) keep the AVX2 code.
                    if avx512 && c > 3 {
                        return if wide {
                            forward_ray_avx512::<T, 256>(&rays, &mut out)
                        } else {
                            forward_ray_avx512::<T, 128>(&rays, &mut out)
                        };
                    }
                    if avx2 {
                        return if wide {
                            forward_ray_avx2::<T, 64>(&rays, &mut out)
                        } else {
                            forward_ray_avx2::<T, 32>(&rays, &mut out)
                        };
                    }
                }
                forward_ray::<T, 32>(&rays, &mut out)
            })
            .min()
    };
    // Checked in the kernel: no libtorch op runs here, so libtorch's OpenMP workers stay
    // asleep instead of spinning against the rayon workers on the same cores.
    if let Some(bad) = bad {
        return Err(bad.error());
    }
    Ok(Composited {
        values: out_v,
        weights: out_w,
        transmittance: out_tr,
        opacity: out_op,
        depth: out_d,
    })
}

/// `out += w * x`, written so that it vectorises (the channel loop of PoseMap features).
#[inline(always)]
fn axpy<T: Real>(out: &mut [T], w: T, x: &[T]) {
    const L: usize = 16;
    let mut oc = out.chunks_exact_mut(L);
    let mut xc = x.chunks_exact(L);
    for (o, xx) in (&mut oc).zip(&mut xc) {
        for k in 0..L {
            o[k] += w * xx[k];
        }
    }
    for (o, &xx) in oc.into_remainder().iter_mut().zip(xc.remainder()) {
        *o += w * xx;
    }
}

/// `<a, b>` with independent lane accumulators (vectorises; summation order is fixed).
#[inline(always)]
fn dot<T: Real>(a: &[T], b: &[T]) -> T {
    const L: usize = 16;
    let mut acc = [T::ZERO; L];
    let mut ac = a.chunks_exact(L);
    let mut bc = b.chunks_exact(L);
    for (x, y) in (&mut ac).zip(&mut bc) {
        for k in 0..L {
            acc[k] += x[k] * y[k];
        }
    }
    let mut total = T::ZERO;
    for (&x, &y) in ac.remainder().iter().zip(bc.remainder()) {
        total += x * y;
    }
    for v in acc {
        total += v;
    }
    total
}

/// Rays per group of the colour forward (their scans interleave: each scan is a chain of
/// dependent products and sums, which a core can overlap across rays but not within one).
const RGB_GROUP: usize = 4;

/// Inputs of consecutive rays, each `n` samples: `bg` is the background of all of them (one
/// ray's, or theirs one after the other when `bg_per_ray`).
struct Rays<'a, T> {
    s: &'a [T],
    d: &'a [T],
    v: &'a [T],
    t: Option<&'a [T]>,
    bg: Option<&'a [T]>,
    bg_per_ray: bool,
}

impl<'a, T> Rays<'a, T> {
    /// Ray `j` of these (`n` samples, `c` channels each) on its own.
    fn ray(&self, j: usize, n: usize, c: usize) -> Rays<'a, T> {
        let rn = j * n..(j + 1) * n;
        Rays {
            s: &self.s[rn.clone()],
            d: &self.d[rn.clone()],
            v: &self.v[j * n * c..(j + 1) * n * c],
            t: self.t.map(|t| &t[rn]),
            bg: self.bg.map(|b| {
                if self.bg_per_ray {
                    &b[j * c..(j + 1) * c]
                } else {
                    b
                }
            }),
            bg_per_ray: false,
        }
    }
}

/// Outputs of consecutive rays, each `n` samples and `c` channels: composited values `v`
/// (`c` per ray), weights `w` and transmittance `tr` (`n` per ray), opacity `op` and depth
/// (one per ray).
struct Outs<'a, T> {
    v: &'a mut [T],
    w: &'a mut [T],
    tr: &'a mut [T],
    op: &'a mut [T],
    depth: &'a mut [T],
}

impl<T> Outs<'_, T> {
    /// Ray `j` of these (`n` samples, `c` channels each) on its own.
    fn ray(&mut self, j: usize, n: usize, c: usize) -> Outs<'_, T> {
        let rn = j * n..(j + 1) * n;
        Outs {
            v: &mut self.v[j * c..(j + 1) * c],
            w: &mut self.w[rn.clone()],
            tr: &mut self.tr[rn],
            op: &mut self.op[j..j + 1],
            depth: &mut self.depth[j..j + 1],
        }
    }
}

/// The least of the problems found (the caller's reduction over rays takes the least too).
fn least(bad: impl IntoIterator<Item = Option<Bad>>) -> Option<Bad> {
    bad.into_iter().flatten().min()
}

/// Pass 1 of a ray: `exp(-sigma delta)` into `out_w`; the first invalid sample, if any.
#[inline(always)]
fn ray_transmissions<T: Real>(s: &[T], d: &[T], out_w: &mut [T]) -> Option<Bad> {
    let mut ok = true;
    for i in 0..s.len() {
        let (si, di) = (s[i], d[i]);
        // Finite, non-negative sigma and deltas (NaN fails every comparison).
        ok &= (si >= T::ZERO) & (di >= T::ZERO) & si.is_finite() & di.is_finite();
        out_w[i] = si * di;
    }
    let bad = if ok {
        None
    } else {
        s.iter().zip(d).find_map(|(&si, &di)| check_sample(si, di))
    };
    T::exp_neg_in_place(out_w);
    bad
}

/// The end of one ray (`out`) whose composited values are in `out.v`: checks `t`, blends
/// the background in with the leftover transmittance, checks the values, writes opacity and
/// depth. `bad`: what the earlier passes found (it wins).
#[inline(always)]
fn ray_finish<T: Real>(
    mut bad: Option<Bad>,
    t: Option<&[T]>,
    bg: Option<&[T]>,
    opacity: T,
    depth: T,
    out: &mut Outs<'_, T>,
) -> Option<Bad> {
    let out_v = &mut *out.v;
    if let Some(t) = t {
        if bad.is_none() && !t.iter().all(|x| x.is_finite()) {
            bad = Some(Bad::TNotFinite);
        }
    }
    if let Some(bg) = bg {
        let left = T::ONE - opacity;
        for (o, &b) in out_v.iter_mut().zip(bg) {
            if !b.is_finite() {
                bad = bad.or(Some(Bad::BackgroundNotFinite));
            }
            *o += left * b;
        }
    }
    if bad.is_none() && !out_v.iter().all(|x| x.is_finite()) {
        bad = Some(Bad::ValuesNotFinite);
    }
    out.op[0] = opacity;
    out.depth[0] = depth;
    bad
}

/// The colour forward (`C = 3`) of consecutive rays (`out.op.len()` of them, at most
/// [`RGB_GROUP`]): a full group in lock-step, a partial last one ray by ray.
fn forward_rgb<T: Real>(rays: &Rays<'_, T>, out: &mut Outs<'_, T>, avx2: bool) -> Option<Bad> {
    let k = out.op.len();
    if k == RGB_GROUP {
        return run_rgb_group::<T, RGB_GROUP>(rays, out, avx2);
    }
    let n = out.w.len() / k;
    least((0..k).map(|j| run_rgb_group::<T, 1>(&rays.ray(j, n, 3), &mut out.ray(j, n, 3), avx2)))
}

/// [`forward_rgb_group`], compiled for AVX2 + FMA when `avx2`.
#[inline(always)]
fn run_rgb_group<T: Real, const G: usize>(
    rays: &Rays<'_, T>,
    out: &mut Outs<'_, T>,
    avx2: bool,
) -> Option<Bad> {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: the caller's has_avx2() checked the CPU.
        return unsafe { forward_rgb_group_avx2::<T, G>(rays, out) };
    }
    let _ = avx2;
    forward_rgb_group::<T, G>(rays, out)
}

/// The forward pass of `G` consecutive colour rays, their transmittance scans in lock-step.
/// Every ray's numbers are computed by the same operations in the same order as for `G = 1`
/// (the same bits). Returns the first invalid input found, if any (the least [`Bad`] over the
/// group's rays).
#[inline(always)]
fn forward_rgb_group<T: Real, const G: usize>(
    rays: &Rays<'_, T>,
    out: &mut Outs<'_, T>,
) -> Option<Bad> {
    let n = out.w.len() / G;
    let (out_w, out_tr) = (&mut *out.w, &mut *out.tr);
    let (d, v) = (rays.d, rays.v);
    let mut bad: [Option<Bad>; G] = [None; G];
    for (j, b) in bad.iter_mut().enumerate() {
        let rn = j * n..(j + 1) * n;
        *b = ray_transmissions(&rays.s[rn.clone()], &d[rn.clone()], &mut out_w[rn]);
    }
    let mut trans = [T::ONE; G];
    let mut opacity = [T::ZERO; G];
    let mut depth = [T::ZERO; G];
    let mut dist = [T::ZERO; G];
    let (mut a, mut b, mut cc) = ([T::ZERO; G], [T::ZERO; G], [T::ZERO; G]);
    for i in 0..n {
        for j in 0..G {
            let at = j * n + i;
            let e = out_w[at];
            let w = trans[j] * (T::ONE - e);
            out_tr[at] = trans[j];
            out_w[at] = w;
            opacity[j] += w;
            let ti = match rays.t {
                Some(t) => t[at],
                None => dist[j],
            };
            depth[j] += w * ti;
            dist[j] += d[at];
            trans[j] = trans[j] * e;
            let x = &v[3 * at..3 * at + 3];
            a[j] += w * x[0];
            b[j] += w * x[1];
            cc[j] += w * x[2];
        }
    }
    for j in 0..G {
        let one = rays.ray(j, n, 3);
        let mut o = out.ray(j, n, 3);
        o.v.copy_from_slice(&[a[j], b[j], cc[j]]);
        bad[j] = ray_finish(bad[j], one.t, one.bg, opacity[j], depth[j], &mut o);
    }
    least(bad)
}

/// [`forward_rgb_group`] compiled for AVX2 + FMA.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn forward_rgb_group_avx2<T: Real, const G: usize>(
    rays: &Rays<'_, T>,
    out: &mut Outs<'_, T>,
) -> Option<Bad> {
    forward_rgb_group::<T, G>(rays, out)
}

/// `out = sum_i w_i v_i` over the samples `i` (rows of `v`, `out.len()` wide), skipping zero
/// weights. Channels go in blocks of `BLOCK` whose sums stay in registers across all the
/// samples (one pass over the ray's values per block; the ray's values, at most a few hundred
/// KB, stay in L2 between the passes), so the inner loop only loads and multiplies-adds
/// instead of loading and storing the sums at every sample. Each channel's sum is taken in
/// sample order, as a plain loop would (the same bits).
#[inline(always)]
fn accumulate<T: Real, const BLOCK: usize>(out: &mut [T], w: &[T], v: &[T]) {
    let c = out.len();
    let mut cb = 0;
    while cb + BLOCK <= c {
        let mut acc = [T::ZERO; BLOCK];
        for (i, &wi) in w.iter().enumerate() {
            if wi != T::ZERO {
                let x = &v[i * c + cb..i * c + cb + BLOCK];
                for k in 0..BLOCK {
                    acc[k] += wi * x[k];
                }
            }
        }
        out[cb..cb + BLOCK].copy_from_slice(&acc);
        cb += BLOCK;
    }
    if cb < c {
        let rest = &mut out[cb..];
        rest.fill(T::ZERO);
        for (i, &wi) in w.iter().enumerate() {
            if wi != T::ZERO {
                axpy(rest, wi, &v[i * c + cb..(i + 1) * c]);
            }
        }
    }
}

/// One ray of the forward pass (values wider or narrower than colour, which goes through
/// [`forward_rgb`]; `rays` holds this ray alone). Returns the first invalid input found, if
/// any.
///
/// Pass 1 (vectorised) computes `exp(-sigma delta)` into the weights buffer and flags bad
/// input; pass 2 is the transmittance scan; pass 3 accumulates the values.
#[inline(always)]
fn forward_ray<T: Real, const BLOCK: usize>(
    rays: &Rays<'_, T>,
    out: &mut Outs<'_, T>,
) -> Option<Bad> {
    let (d, t) = (rays.d, rays.t);
    let (out_w, out_tr) = (&mut *out.w, &mut *out.tr);
    let bad = ray_transmissions(rays.s, d, out_w);
    let mut trans = T::ONE;
    let mut opacity = T::ZERO;
    let mut depth = T::ZERO;
    let mut dist = T::ZERO;
    for i in 0..out_w.len() {
        let e = out_w[i];
        let w = trans * (T::ONE - e);
        out_tr[i] = trans;
        out_w[i] = w;
        opacity += w;
        let ti = match t {
            Some(t) => t[i],
            None => dist,
        };
        depth += w * ti;
        dist += d[i];
        trans = trans * e;
    }
    accumulate::<T, BLOCK>(out.v, out.w, rays.v);
    ray_finish(bad, t, rays.bg, opacity, depth, out)
}

/// `$name`: [`forward_ray`] compiled with the target features `$features`.
macro_rules! forward_ray_with {
    ($name:ident, $features:literal, $doc:literal) => {
        #[doc = $doc]
        ///
        /// # Safety
        #[doc = concat!("The CPU must support ", $features, ".")]
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name<T: Real, const BLOCK: usize>(
            rays: &Rays<'_, T>,
            out: &mut Outs<'_, T>,
        ) -> Option<Bad> {
            forward_ray::<T, BLOCK>(rays, out)
        }
    };
}

forward_ray_with!(
    forward_ray_avx2,
    "avx2,fma",
    "[`forward_ray`] compiled for AVX2 + FMA."
);
forward_ray_with!(
    forward_ray_avx512,
    "avx512f,avx2,fma",
    "[`forward_ray`] compiled for AVX-512 (32 vector registers: a block of 1 KB of sums stays \
     in 16 of them)."
);

/// Whether the AVX-512 version of the forward kernel can run here.
fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        has_avx2() && std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the AVX2 + FMA versions of the kernels can run here.
fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Upstream gradients of the five outputs of a compositing call; `None` means zero.
#[derive(Debug, Default, Clone, Copy)]
pub struct OutputGrads<'a> {
    /// d loss / d values, `[R, C]`.
    pub values: Option<&'a Tensor>,
    /// d loss / d weights, `[R, N]`.
    pub weights: Option<&'a Tensor>,
    /// d loss / d transmittance, `[R, N]`.
    pub transmittance: Option<&'a Tensor>,
    /// d loss / d opacity, `[R]`.
    pub opacity: Option<&'a Tensor>,
    /// d loss / d depth, `[R]`.
    pub depth: Option<&'a Tensor>,
}

/// Gradients with respect to the inputs of a compositing call.
#[derive(Debug)]
pub struct InputGrads {
    /// `[R, N]`.
    pub sigma: Tensor,
    /// `[R, N]`.
    pub deltas: Tensor,
    /// `[R, N, C]`, or `None` when not requested.
    pub values: Option<Tensor>,
    /// `[R, N]` when `t` was given.
    pub t: Option<Tensor>,
    /// Shaped like the background that was given.
    pub background: Option<Tensor>,
}

/// Backward pass of the fused kernel. `weights` and `transmittance` are the forward outputs.
/// `need_values` false skips the (large) gradient of `values`.
#[allow(clippy::too_many_arguments)]
pub fn composite_backward(
    sigma: &Tensor,
    deltas: &Tensor,
    values: &Tensor,
    opts: &CompositeOptions<'_>,
    weights: &Tensor,
    transmittance: &Tensor,
    grads: &OutputGrads<'_>,
    need_values: bool,
) -> Result<InputGrads> {
    let shape = validate_layout(sigma, deltas, values, opts)?;
    let kind = fused_kind(sigma)?;
    let (r, n, c) = (shape.rays, shape.samples, shape.channels);
    let expect = |arg: &str, t: &Tensor, want: &[i64]| -> Result<()> {
        if t.size() != want {
            return Err(RenderError::Shape {
                arg: arg.into(),
                expected: format!("shape {want:?}"),
                got: t.size(),
            });
        }
        check::same_kind(arg, t, "sigma", kind)?;
        check::same_device(arg, t, "sigma", Device::Cpu)
    };
    expect("weights", weights, &[r, n])?;
    expect("transmittance", transmittance, &[r, n])?;
    let named = [
        ("grad_values", grads.values, vec![r, c]),
        ("grad_weights", grads.weights, vec![r, n]),
        ("grad_transmittance", grads.transmittance, vec![r, n]),
        ("grad_opacity", grads.opacity, vec![r]),
        ("grad_depth", grads.depth, vec![r]),
    ];
    for (arg, g, want) in &named {
        if let Some(g) = g {
            expect(arg, g, want)?;
        }
    }
    match kind {
        Kind::Float => backward_typed::<f32>(
            sigma,
            deltas,
            values,
            opts,
            weights,
            transmittance,
            grads,
            need_values,
        ),
        _ => backward_typed::<f64>(
            sigma,
            deltas,
            values,
            opts,
            weights,
            transmittance,
            grads,
            need_values,
        ),
    }
}

#[allow(clippy::too_many_arguments)]
fn backward_typed<T: Real>(
    sigma: &Tensor,
    deltas: &Tensor,
    values: &Tensor,
    opts: &CompositeOptions<'_>,
    weights: &Tensor,
    transmittance: &Tensor,
    grads: &OutputGrads<'_>,
    need_values: bool,
) -> Result<InputGrads> {
    let size = values.size();
    let (r, n, c) = (size[0] as usize, size[1] as usize, size[2] as usize);
    let opt = (T::KIND, Device::Cpu);
    let (sigma, deltas, values) = (host(sigma)?, host(deltas)?, host(values)?);
    let (weights, transmittance) = (host(weights)?, host(transmittance)?);
    let t = opts.t.map(host).transpose()?;
    let bg = opts.background.map(host).transpose()?;
    let gv = grads.values.map(host).transpose()?;
    let gw = grads.weights.map(host).transpose()?;
    let gtr = grads.transmittance.map(host).transpose()?;
    let gop = grads.opacity.map(host).transpose()?;
    let gd = grads.depth.map(host).transpose()?;

    let out_s = Tensor::f_empty([r as i64, n as i64], opt)?;
    let out_d = Tensor::f_empty([r as i64, n as i64], opt)?;
    let need_v = need_values && gv.is_some();
    let out_v = if need_v {
        Tensor::f_empty([r as i64, n as i64, c as i64], opt)?
    } else {
        Tensor::f_empty([0], opt)?
    };
    let out_t = if t.is_some() {
        Tensor::f_empty([r as i64, n as i64], opt)?
    } else {
        Tensor::f_empty([0], opt)?
    };
    // Per-ray background gradient; summed over rays below when the background is [C].
    let out_bg = if bg.is_some() && gv.is_some() {
        Tensor::f_empty([r as i64, c as i64], opt)?
    } else {
        Tensor::f_empty([0], opt)?
    };
    // SAFETY: as in forward_typed: contiguous CPU tensors of type T (validated by the caller),
    // alive until the end of this function; outputs freshly allocated and unaliased. Empty
    // placeholder outputs give empty slices whose chunks are never indexed.
    unsafe {
        let s = host_slice::<T>(&sigma);
        let d = host_slice::<T>(&deltas);
        let v = host_slice::<T>(&values);
        let w = host_slice::<T>(&weights);
        let tr = host_slice::<T>(&transmittance);
        let t_s = t.as_ref().map(|x| host_slice::<T>(x));
        let bg_s = bg.as_ref().map(|x| host_slice::<T>(x));
        let bg_per_ray = bg_s.is_some_and(|b| b.len() == r * c);
        let avx2 = has_avx2();
        let gv_s = gv.as_ref().map(|x| host_slice::<T>(x));
        let gw_s = gw.as_ref().map(|x| host_slice::<T>(x));
        let gtr_s = gtr.as_ref().map(|x| host_slice::<T>(x));
        let gop_s = gop.as_ref().map(|x| host_slice::<T>(x));
        let gd_s = gd.as_ref().map(|x| host_slice::<T>(x));
        let ov = host_slice_mut::<T>(&out_v);
        let ot = host_slice_mut::<T>(&out_t);
        let obg = host_slice_mut::<T>(&out_bg);
        let ov_chunks = per_ray(ov, n * c, r);
        let ot_chunks = per_ray(ot, n, r);
        let obg_chunks = per_ray(obg, c, r);
        host_slice_mut::<T>(&out_s)
            .par_chunks_mut(n)
            .zip(host_slice_mut::<T>(&out_d).par_chunks_mut(n))
            .zip(ov_chunks.into_par_iter())
            .zip(ot_chunks.into_par_iter())
            .zip(obg_chunks.into_par_iter())
            .enumerate()
            .with_min_len(MIN_RAYS_PER_TASK)
            .for_each(|(ray, ((((gs, gdl), gvals), gt), gbg))| {
                let rn = ray * n..(ray + 1) * n;
                let bgr = bg_s.map(|b| {
                    if bg_per_ray {
                        &b[ray * c..(ray + 1) * c]
                    } else {
                        b
                    }
                });
                let ray_in = RayBackward {
                    s: &s[rn.clone()],
                    d: &d[rn.clone()],
                    v: &v[ray * n * c..(ray + 1) * n * c],
                    w: &w[rn.clone()],
                    tr: &tr[rn.clone()],
                    t: t_s.map(|x| &x[rn.clone()]),
                    bg: bgr,
                    gv: gv_s.map(|x| &x[ray * c..(ray + 1) * c]),
                    gw: gw_s.map(|x| &x[rn.clone()]),
                    gtr: gtr_s.map(|x| &x[rn.clone()]),
                    gop: gop_s.map_or(T::ZERO, |x| x[ray]),
                    gd: gd_s.map_or(T::ZERO, |x| x[ray]),
                };
                #[cfg(target_arch = "x86_64")]
                if avx2 {
                    // SAFETY (inside the enclosing unsafe block): has_avx2() checked the CPU.
                    backward_ray_avx2(&ray_in, gs, gdl, gvals, gt, gbg);
                    return;
                }
                backward_ray(&ray_in, gs, gdl, gvals, gt, gbg);
            });
    }
    let background = match (opts.background, bg.is_some() && gv.is_some()) {
        (Some(b), true) if b.dim() == 1 => Some(out_bg.f_sum_dim_intlist(0, false, None)?),
        (Some(_), true) => Some(out_bg),
        (Some(b), false) => Some(b.f_zeros_like()?),
        (None, _) => None,
    };
    let values = if need_values {
        Some(if need_v {
            out_v
        } else {
            values.f_zeros_like()?
        })
    } else {
        None
    };
    Ok(InputGrads {
        sigma: out_s,
        deltas: out_d,
        values,
        t: t.map(|_| out_t),
        background,
    })
}

/// One `chunk`-sized slice per ray of an optional output, or `rays` empty slices when the
/// output is absent (allocated empty), so that all outputs zip alike across rays.
fn per_ray<T>(buf: &mut [T], chunk: usize, rays: usize) -> Vec<&mut [T]> {
    if buf.is_empty() {
        (0..rays).map(|_| <&mut [T]>::default()).collect()
    } else {
        buf.chunks_mut(chunk).collect()
    }
}

/// Inputs of one ray's backward pass.
struct RayBackward<'a, T> {
    s: &'a [T],
    d: &'a [T],
    v: &'a [T],
    w: &'a [T],
    tr: &'a [T],
    t: Option<&'a [T]>,
    bg: Option<&'a [T]>,
    gv: Option<&'a [T]>,
    gw: Option<&'a [T]>,
    gtr: Option<&'a [T]>,
    gop: T,
    gd: T,
}

#[inline(always)]
fn backward_ray<T: Real>(
    x: &RayBackward<'_, T>,
    g_sigma: &mut [T],
    g_deltas: &mut [T],
    g_values: &mut [T],
    g_t: &mut [T],
    g_bg: &mut [T],
) {
    let n = x.s.len();
    let c = x.v.len().checked_div(n).unwrap_or(0);
    // Gradient reaching the opacity: directly, and through the background blend.
    let mut g_op = x.gop;
    if let (Some(gv), Some(bg)) = (x.gv, x.bg) {
        g_op = g_op - dot(gv, bg);
        let opacity = x.w.iter().fold(T::ZERO, |a, &b| a + b);
        for (o, &g) in g_bg.iter_mut().zip(gv) {
            *o = (T::ONE - opacity) * g;
        }
    }
    // Distances from the first sample (depth convention without t), computed forwards.
    let mut dist_total = T::ZERO;
    if x.t.is_none() {
        for &di in x.d.iter().take(n.saturating_sub(1)) {
            dist_total += di;
        }
    }
    let mut suffix = T::ZERO; // sum_{i>k} (G_i w_i + gT_i T_i)
    let mut suffix_w = T::ZERO; // sum_{i>k} w_i
    let mut dist = dist_total; // distance of sample k from the first sample (exclusive sum)
    for k in (0..n).rev() {
        if x.t.is_none() && k + 1 < n {
            dist = dist - x.d[k];
        }
        let wk = x.w[k];
        let tk = x.tr[k];
        let ti = match x.t {
            Some(t) => t[k],
            None => dist,
        };
        let mut g = g_op + x.gd * ti;
        if let Some(gw) = x.gw {
            g += gw[k];
        }
        if let Some(gv) = x.gv {
            let vk = &x.v[k * c..(k + 1) * c];
            if wk != T::ZERO || tk != T::ZERO {
                g += dot(gv, vk);
            }
            if !g_values.is_empty() {
                for (o, &gc) in g_values[k * c..(k + 1) * c].iter_mut().zip(gv) {
                    *o = wk * gc;
                }
            }
        }
        // Transmittance after sample k: the forward pass's T_{k+1} = T_k exp(-tau_k).
        let t_after = if k + 1 < n {
            x.tr[k + 1]
        } else {
            tk * (-(x.s[k] * x.d[k])).exp()
        };
        let dtau = g * t_after - suffix;
        g_sigma[k] = dtau * x.d[k];
        g_deltas[k] = dtau * x.s[k]
            + if x.t.is_none() {
                x.gd * suffix_w
            } else {
                T::ZERO
            };
        if !g_t.is_empty() {
            g_t[k] = x.gd * wk;
        }
        let gtr_k = x.gtr.map_or(T::ZERO, |gtr| gtr[k]);
        suffix += g * wk + gtr_k * tk;
        suffix_w += wk;
    }
}

/// [`backward_ray`] compiled for AVX2 + FMA.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn backward_ray_avx2<T: Real>(
    x: &RayBackward<'_, T>,
    g_sigma: &mut [T],
    g_deltas: &mut [T],
    g_values: &mut [T],
    g_t: &mut [T],
    g_bg: &mut [T],
) {
    backward_ray(x, g_sigma, g_deltas, g_values, g_t, g_bg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::composite::composite as composite_torch;

    fn inputs(r: i64, n: i64, c: i64, kind: Kind) -> (Tensor, Tensor, Tensor, Tensor) {
        let o = (kind, Device::Cpu);
        let sigma = Tensor::rand([r, n], o) * 3.0;
        let deltas = Tensor::rand([r, n], o) * 0.2 + 0.01;
        let values = Tensor::randn([r, n, c], o);
        let t = Tensor::rand([r, n], o) * 5.0;
        (sigma, deltas, values, t)
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = 0.0f32;
        while x < 90.0 {
            let got = f64::from(exp_neg_f32(x));
            let want = (-f64::from(x)).exp();
            if want > 1e-37 {
                worst = worst.max(((got - want) / want).abs());
            }
            x += 0.001_7;
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert_eq!(exp_neg_f32(1e10), 0.0);
        assert_eq!(exp_neg_f32(f32::INFINITY), 0.0);
        assert!(exp_neg_f32(f32::NAN).is_nan());
        assert_eq!(exp_neg_f32(0.0), 1.0);
    }

    #[test]
    fn forward_matches_torch_backend() {
        for (kind, tol) in [(Kind::Float, 1e-5), (Kind::Double, 1e-12)] {
            for c in [1, 3, 256] {
                let (sigma, deltas, values, t) = inputs(37, 64, c, kind);
                let bg = Tensor::rand([c], (kind, Device::Cpu));
                let opts = CompositeOptions {
                    t: Some(&t),
                    background: Some(&bg),
                };
                let a = composite(&sigma, &deltas, &values, &opts).expect("fused");
                let b = composite_torch(&sigma, &deltas, &values, &opts).expect("torch");
                assert!(max_diff(&a.values, &b.values) < tol);
                assert!(max_diff(&a.weights, &b.weights) < tol);
                assert!(max_diff(&a.transmittance, &b.transmittance) < tol);
                assert!(max_diff(&a.opacity, &b.opacity) < tol);
                assert!(max_diff(&a.depth, &b.depth) < tol * 10.0);
                let no_t = CompositeOptions::default();
                let a = composite(&sigma, &deltas, &values, &no_t).expect("fused");
                let b = composite_torch(&sigma, &deltas, &values, &no_t).expect("torch");
                assert!(max_diff(&a.depth, &b.depth) < tol * 10.0);
            }
        }
    }

    /// Colour rays go through the grouped kernel: every output equals, bit for bit, the
    /// kernel of one ray (full groups and a partial last one; with and without `t` and a
    /// per-ray background), and a bad sample in a later ray of a group is still reported.
    #[test]
    fn colour_groups_equal_ray_by_ray_bit_for_bit() {
        for kind in [Kind::Float, Kind::Double] {
            for (with_t, per_ray_bg) in [(false, false), (true, true), (true, false)] {
                let r = 4 * RGB_GROUP as i64 + 3;
                let (sigma, deltas, values, t) = inputs(r, 19, 3, kind);
                let o = (kind, Device::Cpu);
                let bg = if per_ray_bg {
                    Tensor::rand([r, 3], o)
                } else {
                    Tensor::rand([3], o)
                };
                let opts = CompositeOptions {
                    t: with_t.then_some(&t),
                    background: Some(&bg),
                };
                let all = composite(&sigma, &deltas, &values, &opts).expect("grouped");
                for ray in 0..r {
                    let one = |x: &Tensor| x.narrow(0, ray, 1);
                    let bg1 = if per_ray_bg {
                        one(&bg)
                    } else {
                        bg.shallow_clone()
                    };
                    let t1 = one(&t);
                    let single = composite(
                        &one(&sigma),
                        &one(&deltas),
                        &one(&values),
                        &CompositeOptions {
                            t: with_t.then_some(&t1),
                            background: Some(&bg1),
                        },
                    )
                    .expect("one ray");
                    for (a, b) in [
                        (one(&all.values), &single.values),
                        (one(&all.weights), &single.weights),
                        (one(&all.transmittance), &single.transmittance),
                        (one(&all.opacity), &single.opacity),
                        (one(&all.depth), &single.depth),
                    ] {
                        assert!(a.equal(b), "ray {ray} ({kind:?}, t {with_t})");
                    }
                }
            }
        }
        let (sigma, deltas, values, _) = inputs(8, 5, 3, Kind::Float);
        let bad = sigma.copy();
        let _ = bad.get(6).get(2).fill_(-1.0);
        let err = composite(&bad, &deltas, &values, &CompositeOptions::default())
            .expect_err("negative density");
        assert!(format!("{err}").contains("sigma"), "{err}");
    }

    /// Gradients of a random linear functional of all five outputs, against tch autograd.
    #[test]
    fn backward_matches_autograd() {
        for bg_per_ray in [false, true] {
            for with_t in [false, true] {
                let (r, n, c) = (13i64, 24i64, 5i64);
                let o = (Kind::Double, Device::Cpu);
                let (sigma, deltas, values, t) = inputs(r, n, c, Kind::Double);
                let bg = if bg_per_ray {
                    Tensor::rand([r, c], o)
                } else {
                    Tensor::rand([c], o)
                };
                let leaves: Vec<Tensor> = [&sigma, &deltas, &values, &t, &bg]
                    .iter()
                    .map(|x| x.detach().set_requires_grad(true))
                    .collect();
                let opts = CompositeOptions {
                    t: with_t.then_some(&leaves[3]),
                    background: Some(&leaves[4]),
                };
                let out =
                    composite_torch(&leaves[0], &leaves[1], &leaves[2], &opts).expect("torch");
                let g = [
                    Tensor::randn([r, c], o),
                    Tensor::randn([r, n], o),
                    Tensor::randn([r, n], o),
                    Tensor::randn([r], o),
                    Tensor::randn([r], o),
                ];
                let loss = (&out.values * &g[0]).sum(Kind::Double)
                    + (&out.weights * &g[1]).sum(Kind::Double)
                    + (&out.transmittance * &g[2]).sum(Kind::Double)
                    + (&out.opacity * &g[3]).sum(Kind::Double)
                    + (&out.depth * &g[4]).sum(Kind::Double);
                let want = Tensor::run_backward(&[loss], &leaves, false, false);
                let fopts = CompositeOptions {
                    t: with_t.then_some(&t),
                    background: Some(&bg),
                };
                let fw = composite(&sigma, &deltas, &values, &fopts).expect("fused");
                let got = composite_backward(
                    &sigma,
                    &deltas,
                    &values,
                    &fopts,
                    &fw.weights,
                    &fw.transmittance,
                    &OutputGrads {
                        values: Some(&g[0]),
                        weights: Some(&g[1]),
                        transmittance: Some(&g[2]),
                        opacity: Some(&g[3]),
                        depth: Some(&g[4]),
                    },
                    true,
                )
                .expect("backward");
                assert!(max_diff(&got.sigma, &want[0]) < 1e-10);
                assert!(max_diff(&got.deltas, &want[1]) < 1e-10);
                assert!(max_diff(got.values.as_ref().expect("values"), &want[2]) < 1e-10);
                if with_t {
                    assert!(max_diff(got.t.as_ref().expect("t"), &want[3]) < 1e-10);
                }
                assert!(max_diff(got.background.as_ref().expect("bg"), &want[4]) < 1e-10);
            }
        }
    }

    /// A copy of `t` with one entry set to `value`.
    fn with_entry(t: &Tensor, value: f64) -> Tensor {
        let out = t.copy();
        let _ = out.narrow(0, 1, 1).narrow(1, 2, 1).fill_(value);
        out
    }

    #[test]
    fn in_kernel_validation_names_the_argument() {
        let (sigma, deltas, values, t) = inputs(4, 8, 3, Kind::Float);
        let cases = [
            (
                with_entry(&sigma, f64::NAN),
                deltas.shallow_clone(),
                "sigma",
            ),
            (with_entry(&sigma, -1.0), deltas.shallow_clone(), "sigma"),
            (
                sigma.shallow_clone(),
                with_entry(&deltas, f64::INFINITY),
                "deltas",
            ),
            (sigma.shallow_clone(), with_entry(&deltas, -0.5), "deltas"),
        ];
        for (s, d, arg) in cases {
            let err = composite(&s, &d, &values, &CompositeOptions::default())
                .expect_err("bad input must be rejected");
            assert!(err.to_string().starts_with(&format!("{arg}:")), "{err}");
        }
        let bad_t = with_entry(&t, f64::NAN);
        let err = composite(
            &sigma,
            &deltas,
            &values,
            &CompositeOptions {
                t: Some(&bad_t),
                background: None,
            },
        )
        .expect_err("bad t");
        assert!(err.to_string().starts_with("t:"), "{err}");
        let half = sigma.to_kind(Kind::Half);
        assert!(composite(
            &half,
            &deltas.to_kind(Kind::Half),
            &values.to_kind(Kind::Half),
            &CompositeOptions::default()
        )
        .is_err());
    }
}
