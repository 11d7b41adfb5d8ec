//! Sampling along rays: near/far bounds, stratified samples with seeded jitter, hierarchical
//! inverse-CDF importance sampling, and the NeRF-W interval convention.
//!
//! Distances `t` are measured along **unit** ray directions (metres in metric scenes).
//! Intervals follow NeRF-W: `delta_i = t_{i+1} - t_i`, and the last interval is a large
//! constant ([`NERFW_LAST_DELTA`] = 100 in NeRF-W/DFNet; NeRF uses 1e10), so that a ray that is
//! still transparent at its far bound sees the last sample as a wall.
//!
//! Randomness is seeded on the host (ChaCha8, platform-stable) and uploaded, so that a seed
//! gives the same samples on every machine and device.

use crate::check;
use crate::error::{RenderError, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Tensor;

/// The length NeRF-W (and DFNet's NeRF-H) give the last interval of every ray.
pub const NERFW_LAST_DELTA: f64 = 1e2;

/// Uniform [0, 1) numbers of the given shape, seeded, as a tensor like `like`.
pub fn seeded_uniform(shape: &[i64], seed: u64, like: &Tensor) -> Result<Tensor> {
    seeded_uniform_at(shape, seed, 0, like)
}

/// [`seeded_uniform`] from position `skip` of the seed's stream: the numbers `skip..` of
/// the stream, so that `seeded_uniform_at(&[k, n], seed, i * n, ..)` is rows `i..i + k` of
/// `seeded_uniform(&[rows, n], seed, ..)` (a share of a batch drawn as the whole batch).
pub fn seeded_uniform_at(shape: &[i64], seed: u64, skip: u64, like: &Tensor) -> Result<Tensor> {
    let count: i64 = shape.iter().product();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // One f64 takes one u64, two of ChaCha's 32-bit words.
    rng.set_word_pos(u128::from(skip) * 2);
    let data: Vec<f64> = (0..count).map(|_| rng.gen::<f64>()).collect();
    Ok(Tensor::from_slice(&data)
        .f_view(shape)?
        .f_to_kind(like.f_kind()?)?
        .f_to_device(like.device())?)
}

/// Per-ray near and far bounds `[R]` from constants.
pub fn near_far_constant(
    rays: i64,
    near: f64,
    far: f64,
    like: &Tensor,
) -> Result<(Tensor, Tensor)> {
    check_bounds(near, far)?;
    let o = (like.f_kind()?, like.device());
    Ok((
        Tensor::f_full([rays], near, o)?,
        Tensor::f_full([rays], far, o)?,
    ))
}

fn check_bounds(near: f64, far: f64) -> Result<()> {
    if !(near.is_finite() && near >= 0.0) {
        return Err(RenderError::value(
            "near",
            format!("expected a finite number >= 0, got {near}"),
        ));
    }
    if !(far.is_finite() && far > near) {
        return Err(RenderError::value(
            "far",
            format!("expected a finite number > near ({near}), got {far}"),
        ));
    }
    Ok(())
}

/// Near/far bounds `[R]` where rays `origins`/`directions` `[R, 3]` cross the axis-aligned
/// box `[lo, hi]` (slab method), clamped below by `min_near`. Rays that miss the box get
/// `near = far = min_near` (no samples contribute: zero-length intervals).
pub fn near_far_aabb(
    origins: &Tensor,
    directions: &Tensor,
    lo: [f64; 3],
    hi: [f64; 3],
    min_near: f64,
) -> Result<(Tensor, Tensor)> {
    let s = check::ndim("origins", origins, 2, "[R, 3]")?;
    let d = check::ndim("directions", directions, 2, "[R, 3]")?;
    if s[1] != 3 || d != s {
        return Err(RenderError::Shape {
            arg: "directions".into(),
            expected: format!("shape [{}, 3] like origins", s[0]),
            got: d,
        });
    }
    if (0..3).any(|k| lo[k].partial_cmp(&hi[k]) != Some(std::cmp::Ordering::Less)) {
        return Err(RenderError::value(
            "hi",
            format!("expected hi > lo per axis, got lo {lo:?}, hi {hi:?}"),
        ));
    }
    let o = (origins.f_kind()?, origins.device());
    let lo_t = Tensor::from_slice(&lo).f_to_kind(o.0)?.f_to_device(o.1)?;
    let hi_t = Tensor::from_slice(&hi).f_to_kind(o.0)?.f_to_device(o.1)?;
    // Avoid division by exactly zero: a tiny direction component behaves as parallel.
    let inv = directions.f_reciprocal()?;
    let t0 = lo_t.f_sub(origins)?.f_mul(&inv)?;
    let t1 = hi_t.f_sub(origins)?.f_mul(&inv)?;
    let near = t0
        .f_minimum(&t1)?
        .f_nan_to_num(Some(f64::NEG_INFINITY), None, None)?
        .f_amax([1i64].as_slice(), false)?;
    let far = t0
        .f_maximum(&t1)?
        .f_nan_to_num(Some(f64::INFINITY), None, None)?
        .f_amin([1i64].as_slice(), false)?;
    let near = near.f_clamp_min(min_near)?;
    let hit = far.f_gt_tensor(&near)?;
    let far = far.f_where_self(&hit, &near)?;
    Ok((near, far))
}

/// `n` samples per ray between `near` and `far` (`[R]` each): evenly spaced (NeRF's
/// `linspace`, endpoints included; in inverse depth when `lindisp`), and, when `jitter_seed` is
/// given, each sample drawn uniformly within its stratum (between the midpoints around it).
/// Returns `t` `[R, n]`, sorted along each ray.
pub fn stratified(
    near: &Tensor,
    far: &Tensor,
    n: i64,
    lindisp: bool,
    jitter_seed: Option<u64>,
) -> Result<Tensor> {
    stratified_at(near, far, n, lindisp, jitter_seed, 0)
}

/// [`stratified`] for rays `first_ray..` of a batch whose jitter is drawn from `jitter_seed`:
/// each ray gets the jitter it gets in the whole batch (a rank's share in distributed
/// training).
pub fn stratified_at(
    near: &Tensor,
    far: &Tensor,
    n: i64,
    lindisp: bool,
    jitter_seed: Option<u64>,
    first_ray: u64,
) -> Result<Tensor> {
    let s = check::ndim("near", near, 1, "[R]")?;
    check::non_empty("near", &s, "[R]")?;
    let f = check::ndim("far", far, 1, "[R]")?;
    if f != s {
        return Err(RenderError::Shape {
            arg: "far".into(),
            expected: format!("shape {s:?} like near"),
            got: f,
        });
    }
    check::floating("near", near)?;
    check::finite("near", near, Some(0.0))?;
    check::finite("far", far, None)?;
    if n < 1 {
        return Err(RenderError::value(
            "n",
            format!("expected >= 1 samples, got {n}"),
        ));
    }
    check::alloc_size("n", &[s[0], n], "samples")?;
    let gap = tch::no_grad(|| far.f_sub(near)?.f_min())?.f_double_value(&[])?;
    if gap < 0.0 {
        return Err(RenderError::value(
            "far",
            format!("expected far >= near on every ray, found far - near = {gap}"),
        ));
    }
    let o = (near.f_kind()?, near.device());
    let steps = Tensor::f_linspace(0.0, 1.0, n, o)?.f_unsqueeze(0)?; // [1, n]
    let (nr, fr) = (near.f_unsqueeze(1)?, far.f_unsqueeze(1)?);
    let one_minus = steps.f_neg()?.f_add_scalar(1.0)?;
    let t = if lindisp {
        // 1 / (1/near (1 - s) + 1/far s); near must be > 0.
        let inv = nr
            .f_reciprocal()?
            .f_mul(&one_minus)?
            .f_add(&fr.f_reciprocal()?.f_mul(&steps)?)?;
        inv.f_reciprocal()?
    } else {
        nr.f_mul(&one_minus)?.f_add(&fr.f_mul(&steps)?)?
    };
    match jitter_seed {
        None => Ok(t),
        Some(seed) if n > 1 => {
            let mids = t
                .f_narrow(1, 0, n - 1)?
                .f_add(&t.f_narrow(1, 1, n - 1)?)?
                .f_mul_scalar(0.5)?;
            let upper = Tensor::f_cat(&[&mids, &t.f_narrow(1, n - 1, 1)?], 1)?;
            let lower = Tensor::f_cat(&[&t.f_narrow(1, 0, 1)?, &mids], 1)?;
            let u = seeded_uniform_at(&t.size(), seed, first_ray * n as u64, &t)?;
            Ok(lower.f_add(&upper.f_sub(&lower)?.f_mul(&u)?)?)
        }
        Some(_) => Ok(t),
    }
}

/// NeRF-W intervals for sorted sample distances `t` `[R, N]`: `t_{i+1} - t_i`, then `last`.
pub fn deltas(t: &Tensor, last: f64) -> Result<Tensor> {
    let s = check::ndim("t", t, 2, "[R, N]")?;
    check::non_empty("t", &s, "[R, N]")?;
    let n = s[1];
    let tail = t.f_narrow(1, n - 1, 1)?.f_full_like(last)?;
    if n == 1 {
        return Ok(tail);
    }
    let diff = t.f_narrow(1, 1, n - 1)?.f_sub(&t.f_narrow(1, 0, n - 1)?)?;
    Ok(Tensor::f_cat(&[diff, tail], 1)?)
}

/// Sample points `o + t d` `[R, N, 3]` for rays `[R, 3]` and distances `[R, N]`.
pub fn points(origins: &Tensor, directions: &Tensor, t: &Tensor) -> Result<Tensor> {
    Ok(origins
        .f_unsqueeze(1)?
        .f_add(&directions.f_unsqueeze(1)?.f_mul(&t.f_unsqueeze(-1)?)?)?)
}

/// Inverse-CDF sampling of `n` distances per ray from the piecewise-constant density
/// `weights` `[R, M]` over the bins with edges `bins` `[R, M + 1]` (NeRF's `sample_pdf`):
/// `eps` is added to the weights (no empty pdf); without a seed the CDF is sampled at evenly
/// spaced quantiles (deterministic). Returns `[R, n]` (not sorted, no gradient).
pub fn sample_pdf(bins: &Tensor, weights: &Tensor, n: i64, seed: Option<u64>) -> Result<Tensor> {
    sample_pdf_at(bins, weights, n, seed, 0)
}

/// [`sample_pdf`] for rays `first_ray..` of a batch drawn from `seed` (see
/// [`stratified_at`]).
pub fn sample_pdf_at(
    bins: &Tensor,
    weights: &Tensor,
    n: i64,
    seed: Option<u64>,
    first_ray: u64,
) -> Result<Tensor> {
    let w = check::ndim("weights", weights, 2, "[R, M]")?;
    check::non_empty("weights", &w, "[R, M]")?;
    let b = check::ndim("bins", bins, 2, "[R, M + 1]")?;
    if b != [w[0], w[1] + 1] {
        return Err(RenderError::Shape {
            arg: "bins".into(),
            expected: format!(
                "shape [{}, {}] (one more edge than weights)",
                w[0],
                w[1] + 1
            ),
            got: b,
        });
    }
    if n < 1 {
        return Err(RenderError::value(
            "n",
            format!("expected >= 1 samples, got {n}"),
        ));
    }
    check::alloc_size("n", &[w[0], n], "samples")?;
    check::finite("weights", weights, Some(0.0))?;
    let (r, m) = (w[0], w[1]);
    tch::no_grad(|| -> Result<Tensor> {
        let eps = 1e-5;
        let wts = weights.f_detach()?.f_add_scalar(eps)?;
        let pdf = wts.f_div(&wts.f_sum_dim_intlist(-1, true, None)?)?;
        let cdf = Tensor::f_cat(
            &[
                pdf.f_narrow(1, 0, 1)?.f_zeros_like()?,
                pdf.f_cumsum(-1, None)?,
            ],
            1,
        )?; // [R, M+1]
        let u = match seed {
            Some(s) => seeded_uniform_at(&[r, n], s, first_ray * n as u64, &cdf)?,
            None => Tensor::f_linspace(0.0, 1.0, n, (cdf.f_kind()?, cdf.device()))?
                .f_unsqueeze(0)?
                .f_expand([r, n], false)?
                .f_contiguous()?,
        };
        let inds = u.f_searchsorted(&cdf, false, true, "right", None::<Tensor>)?;
        let below = inds.f_sub_scalar(1)?.f_clamp(0, m)?;
        let above = inds.f_clamp(0, m)?;
        let cdf_lo = cdf.f_gather(1, &below, false)?;
        let cdf_hi = cdf.f_gather(1, &above, false)?;
        let bin_lo = bins.f_detach()?.f_gather(1, &below, false)?;
        let bin_hi = bins.f_detach()?.f_gather(1, &above, false)?;
        let denom = cdf_hi.f_sub(&cdf_lo)?;
        let small = denom.f_lt(eps)?;
        let denom = denom.f_masked_fill(&small, 1.0)?;
        let frac = u.f_sub(&cdf_lo)?.f_div(&denom)?;
        Ok(bin_lo.f_add(&frac.f_mul(&bin_hi.f_sub(&bin_lo)?)?)?)
    })
}

/// Hierarchical sampling (NeRF's coarse-to-fine step): `n_fine` distances drawn from the
/// coarse weights `[R, N]` over the bins between the midpoints of the coarse `t_coarse`
/// `[R, N]` (the first and last weights, which have no surrounding midpoints, are dropped as in
/// NeRF), merged with the coarse samples and sorted: `[R, N + n_fine]`, detached.
pub fn importance(
    t_coarse: &Tensor,
    weights: &Tensor,
    n_fine: i64,
    seed: Option<u64>,
) -> Result<Tensor> {
    importance_at(t_coarse, weights, n_fine, seed, 0)
}

/// [`importance`] for rays `first_ray..` of a batch drawn from `seed` (see
/// [`stratified_at`]).
pub fn importance_at(
    t_coarse: &Tensor,
    weights: &Tensor,
    n_fine: i64,
    seed: Option<u64>,
    first_ray: u64,
) -> Result<Tensor> {
    let s = check::ndim("t_coarse", t_coarse, 2, "[R, N]")?;
    let w = check::ndim("weights", weights, 2, "[R, N]")?;
    if w != s {
        return Err(RenderError::Shape {
            arg: "weights".into(),
            expected: format!("shape {s:?} like t_coarse"),
            got: w,
        });
    }
    if s[1] < 3 {
        return Err(RenderError::Shape {
            arg: "t_coarse".into(),
            expected: "at least 3 coarse samples per ray".into(),
            got: s,
        });
    }
    check::alloc_size("n_fine", &[s[0], n_fine], "samples")?;
    check::finite("weights", weights, Some(0.0))?;
    let n = s[1];
    let t = t_coarse.f_detach()?;
    let mids = t
        .f_narrow(1, 0, n - 1)?
        .f_add(&t.f_narrow(1, 1, n - 1)?)?
        .f_mul_scalar(0.5)?; // [R, N-1]
    let fine = sample_pdf_at(
        &mids,
        &weights.f_narrow(1, 1, n - 2)?,
        n_fine,
        seed,
        first_ray,
    )?;
    let (sorted, _) = Tensor::f_cat(&[t, fine], 1)?.f_sort(1, false)?;
    Ok(sorted)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    const O: (Kind, Device) = (Kind::Double, Device::Cpu);

    #[test]
    fn stratified_bounds_and_jitter() {
        let near = Tensor::full([5], 2.0, O);
        let far = Tensor::full([5], 6.0, O);
        let t = stratified(&near, &far, 5, false, None).expect("t");
        let row: Vec<f64> = t.get(0).try_into().expect("row");
        assert_eq!(row, vec![2.0, 3.0, 4.0, 5.0, 6.0]);
        let j1 = stratified(&near, &far, 5, false, Some(3)).expect("j1");
        let j2 = stratified(&near, &far, 5, false, Some(3)).expect("j2");
        assert!(j1.equal(&j2));
        // Within strata: [2, 2.5], [2.5, 3.5], ..., [5.5, 6].
        let lo = Tensor::from_slice(&[2.0, 2.5, 3.5, 4.5, 5.5]);
        let hi = Tensor::from_slice(&[2.5, 3.5, 4.5, 5.5, 6.0]);
        assert!(bool::try_from(j1.ge_tensor(&lo).all()).expect("b"));
        assert!(bool::try_from(j1.le_tensor(&hi).all()).expect("b"));
        let inv = stratified(&near, &far, 3, true, None).expect("inv");
        approx::assert_relative_eq!(
            inv.double_value(&[0, 1]),
            1.0 / (0.5 * (0.5 + 1.0 / 6.0)),
            max_relative = 1e-12
        );
        assert!(stratified(&far, &near, 0, false, None).is_err());
    }

    #[test]
    fn a_share_of_a_batch_gets_the_whole_batch_jitter() {
        // Rays 3..7 of a 9-ray batch, drawn on their own from `first_ray = 3`, equal those
        // rows of the whole batch: stratified jitter and importance draws alike.
        let near = Tensor::linspace(0.5, 1.3, 9, O);
        let far = near.shallow_clone() + 4.0;
        let all = stratified(&near, &far, 7, false, Some(5)).expect("all");
        let part = stratified_at(
            &near.narrow(0, 3, 4),
            &far.narrow(0, 3, 4),
            7,
            false,
            Some(5),
            3,
        )
        .expect("part");
        assert!(part.equal(&all.narrow(0, 3, 4)));
        let w = Tensor::rand([9, 7], O) + 0.1;
        let all_f = importance(&all, &w, 5, Some(8)).expect("f");
        let part_f =
            importance_at(&all.narrow(0, 3, 4), &w.narrow(0, 3, 4), 5, Some(8), 3).expect("pf");
        assert!(part_f.equal(&all_f.narrow(0, 3, 4)));
        // Odd counts: the stream position is in numbers, not in 64-number blocks.
        let u = seeded_uniform(&[5, 3], 2, &near).expect("u");
        let v = seeded_uniform_at(&[1, 4], 2, 11, &near).expect("v");
        assert!(v.view([-1]).equal(&u.view([-1]).narrow(0, 11, 4)));
    }

    #[test]
    fn nerfw_deltas() {
        let t = Tensor::from_slice(&[1.0f64, 1.5, 3.0]).view([1, 3]);
        let d: Vec<f64> = deltas(&t, NERFW_LAST_DELTA)
            .expect("d")
            .view([-1])
            .try_into()
            .expect("v");
        assert_eq!(d, vec![0.5, 1.5, 100.0]);
    }

    #[test]
    fn pdf_sampling_concentrates_on_heavy_bins() {
        // All weight in bin 2 of [0,1,2,3,4]: samples land in [2, 3] (the deterministic
        // quantiles 0 and 1 map to the end points, 2 of 64).
        let bins = Tensor::arange(5, O).unsqueeze(0).repeat([3, 1]);
        let w = Tensor::from_slice(&[0.0f64, 0.0, 1.0, 0.0])
            .unsqueeze(0)
            .repeat([3, 1]);
        for seed in [None, Some(11)] {
            let s = sample_pdf(&bins, &w, 64, seed).expect("s");
            let inside = s
                .ge(1.999)
                .logical_and(&s.le(3.001))
                .to_kind(Kind::Double)
                .mean(Kind::Double);
            assert!(inside.double_value(&[]) > 0.95, "{seed:?}");
        }
        // Uniform weights: deterministic quantiles are evenly spread.
        let u = sample_pdf(&bins, &Tensor::ones([3, 4], O), 5, None).expect("u");
        let row: Vec<f64> = u.get(0).try_into().expect("row");
        approx::assert_abs_diff_eq!(
            row.as_slice(),
            [0.0, 1.0, 2.0, 3.0, 4.0].as_slice(),
            epsilon = 1e-4
        );
    }

    #[test]
    fn importance_merges_and_sorts() {
        let near = Tensor::full([4], 1.0, O);
        let far = Tensor::full([4], 3.0, O);
        let t = stratified(&near, &far, 16, false, Some(1)).expect("t");
        let w = Tensor::rand([4, 16], O);
        let all = importance(&t, &w, 32, Some(2)).expect("all");
        assert_eq!(all.size(), vec![4, 48]);
        let diffs = all.narrow(1, 1, 47) - all.narrow(1, 0, 47);
        assert!(diffs.min().double_value(&[]) >= 0.0);
    }

    #[test]
    fn aabb_bounds() {
        let o = Tensor::from_slice(&[0.0f64, 0.0, 5.0, 0.0, 5.0, 5.0]).view([2, 3]);
        let d = Tensor::from_slice(&[0.0f64, 0.0, -1.0, 0.0, 0.0, -1.0]).view([2, 3]);
        let (near, far) = near_far_aabb(&o, &d, [-1.0; 3], [1.0; 3], 0.1).expect("nf");
        approx::assert_abs_diff_eq!(near.double_value(&[0]), 4.0, epsilon = 1e-12);
        approx::assert_abs_diff_eq!(far.double_value(&[0]), 6.0, epsilon = 1e-12);
        // The second ray misses the box: empty interval.
        assert_eq!(near.double_value(&[1]), far.double_value(&[1]));
    }
}
