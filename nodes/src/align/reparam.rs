//! Angular reparameterization of a BTF into per-texel local frames and back
//! (dissertation ch. 5: `B_Phi(wi, x, wo) = B(R_x^T wi, x, R_x^T wo)` for
//! the data expressed in the frame; here with `R_x` mapping the local frame
//! to the BTF's, the local-frame sample at direction `w` is read from the
//! original at `R_x w`). Every texel's view and light directions are
//! resampled by [`crate::Sampling::interpolate`] (three nearest samples,
//! inverse-angle weights, a partition of unity), so the result stays within
//! the range of the data. A direction rotated below the horizon reads its
//! nearest measured directions (clamping); `restore` applies `R_x^T`, so
//! `restore(reparameterize(b))` equals `b` up to the interpolation error.

use super::{AlignError, Frames};
use crate::sh::wigner::{mat_vec, transpose, Mat3};
use crate::{Btf, Sampling};
use rayon::prelude::*;

fn check(btf: &Btf, frames: &Frames) -> Result<(), AlignError> {
    if frames.width() != btf.width() || frames.height() != btf.height() {
        return Err(AlignError::FrameShape {
            frames_w: frames.width(),
            frames_h: frames.height(),
            btf_w: btf.width(),
            btf_h: btf.height(),
        });
    }
    if let Some(texel) = (0..frames.texels()).find(|&j| frames.raw(j).iter().any(|x| !x.is_finite())) {
        return Err(AlignError::BadFrame { texel });
    }
    Ok(())
}

fn weights(s: &Sampling, r: &Mat3) -> Vec<Vec<(usize, f64)>> {
    s.vectors().iter().map(|v| s.interpolate(mat_vec(r, *v))).collect()
}

fn resample(btf: &Btf, frames: &Frames, inverse: bool) -> Result<Btf, AlignError> {
    check(btf, frames)?;
    let (nv, nl) = (btf.views().len(), btf.lights().len());
    let a = nv * nl;
    let channels = btf.channels();
    let texels = btf.texels();
    // Per texel: C resampled V x L matrices; scattered into channel-major storage after.
    let per: Vec<Vec<f32>> = (0..texels)
        .into_par_iter()
        .map(|j| {
            let r = frames.rotation(j);
            let r = if inverse { transpose(&r) } else { r };
            let wv = weights(btf.views(), &r);
            let wl = weights(btf.lights(), &r);
            let mut out = vec![0.0f32; channels * a];
            for c in 0..channels {
                let src = btf.reflectance(c, j);
                let dst = &mut out[c * a..(c + 1) * a];
                for (v, wvv) in wv.iter().enumerate() {
                    for (l, wll) in wl.iter().enumerate() {
                        let mut s = 0.0f64;
                        for &(iv, x) in wvv {
                            for &(il, y) in wll {
                                s += x * y * src[iv * nl + il] as f64;
                            }
                        }
                        dst[v * nl + l] = s as f32;
                    }
                }
            }
            out
        })
        .collect();
    let mut data = vec![0.0f32; channels * texels * a];
    for (j, o) in per.iter().enumerate() {
        for c in 0..channels {
            data[(c * texels + j) * a..(c * texels + j + 1) * a].copy_from_slice(&o[c * a..(c + 1) * a]);
        }
    }
    Ok(Btf::from_data(btf.width(), btf.height(), channels, btf.views().clone(), btf.lights().clone(), data)
        .expect("same shape as the input"))
}

/// The BTF expressed in the texels' local frames (same samplings).
pub fn reparameterize(btf: &Btf, frames: &Frames) -> Result<Btf, AlignError> {
    resample(btf, frames, false)
}

/// Inverse of [`reparameterize`] by interpolation: reads the local-frame
/// data at `R_x^T w`. Blurs a second time, so the round trip
/// `restore_interpolated(reparameterize(b))` loses more than either step.
pub fn restore_interpolated(btf: &Btf, frames: &Frames) -> Result<Btf, AlignError> {
    resample(btf, frames, true)
}

/// Default regularisation of [`restore`].
pub const RESTORE_LAMBDA: f64 = 0.05;

/// Row-major `V x V` matrix of the resampling at `R w_v` (row `v`).
fn interp_matrix(s: &Sampling, r: &Mat3) -> nalgebra::DMatrix<f64> {
    let n = s.len();
    let mut m = nalgebra::DMatrix::zeros(n, n);
    for (v, w) in weights(s, r).into_iter().enumerate() {
        for (i, x) in w {
            m[(v, i)] += x;
        }
    }
    m
}

/// Inverse of [`reparameterize`] as a regularised least-squares problem:
/// per texel, with `P = P_v (x) P_l` the (separable) resampling that
/// [`reparameterize`] applied and `Q` the interpolating inverse,
/// `B = argmin |P B - A|^2 + lambda |B - Q A|^2`. For `A = P B0` with `P`
/// of full rank this returns `B0` up to `O(lambda)`, so the round trip does
/// not blur twice; samples that `P` never read fall back to `Q A`. Solved in
/// the eigenbases of `P_v^T P_v` and `P_l^T P_l`:
/// `B = U_v [(U_v^T R U_l) / (s_v s_l^T + lambda)] U_l^T`.
pub fn restore(btf: &Btf, frames: &Frames) -> Result<Btf, AlignError> {
    restore_regularized(btf, frames, RESTORE_LAMBDA)
}

/// [`restore`] with an explicit `lambda > 0`.
pub fn restore_regularized(btf: &Btf, frames: &Frames, lambda: f64) -> Result<Btf, AlignError> {
    check(btf, frames)?;
    let (views, lights) = (btf.views(), btf.lights());
    let (nv, nl) = (views.len(), lights.len());
    let a = nv * nl;
    let channels = btf.channels();
    let texels = btf.texels();
    let per: Vec<Vec<f32>> = (0..texels)
        .into_par_iter()
        .map(|j| {
            let r = frames.rotation(j);
            let rt = transpose(&r);
            let (pv, pl) = (interp_matrix(views, &r), interp_matrix(lights, &r));
            let (qv, ql) = (interp_matrix(views, &rt), interp_matrix(lights, &rt));
            let ev = (pv.transpose() * &pv).symmetric_eigen();
            let el = (pl.transpose() * &pl).symmetric_eigen();
            let mut out = vec![0.0f32; channels * a];
            for c in 0..channels {
                let src = btf.reflectance(c, j);
                let am = nalgebra::DMatrix::from_fn(nv, nl, |v, l| src[v * nl + l] as f64);
                let rhs = pv.transpose() * &am * &pl + (&qv * &am * ql.transpose()) * lambda;
                let mut cm = ev.eigenvectors.transpose() * rhs * &el.eigenvectors;
                for v in 0..nv {
                    for l in 0..nl {
                        cm[(v, l)] /= ev.eigenvalues[v].max(0.0) * el.eigenvalues[l].max(0.0) + lambda;
                    }
                }
                let b = &ev.eigenvectors * cm * el.eigenvectors.transpose();
                let dst = &mut out[c * a..(c + 1) * a];
                for v in 0..nv {
                    for l in 0..nl {
                        dst[v * nl + l] = b[(v, l)] as f32;
                    }
                }
            }
            out
        })
        .collect();
    let mut data = vec![0.0f32; channels * texels * a];
    for (j, o) in per.iter().enumerate() {
        for c in 0..channels {
            data[(c * texels + j) * a..(c * texels + j + 1) * a].copy_from_slice(&o[c * a..(c + 1) * a]);
        }
    }
    Ok(Btf::from_data(btf.width(), btf.height(), channels, views.clone(), lights.clone(), data)
        .expect("same shape as the input"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sh::wigner::{euler_zyz, IDENTITY};

    #[test]
    fn identity_frames_leave_the_btf_unchanged_and_shapes_are_checked() {
        let s = Sampling::rings(2, 60.0);
        let mut b = Btf::zeros(2, 2, 2, s.clone(), s.clone(), 1 << 24).unwrap();
        for (i, x) in b.data_mut().iter_mut().enumerate() {
            *x = (i as f32 * 0.37).sin();
        }
        let f = Frames::from_rotations(2, 2, &[IDENTITY; 4]);
        assert_eq!(reparameterize(&b, &f).unwrap(), b);
        let wrong = Frames::identity(3, 1);
        assert!(matches!(reparameterize(&b, &wrong), Err(AlignError::FrameShape { .. })));
    }

    #[test]
    fn a_rotation_about_the_normal_by_a_sampling_symmetry_permutes_samples_exactly() {
        // rings(2, 60): 6 and 12 azimuths per ring, so a twist of 60 degrees maps
        // samples onto samples; reparameterize then restore is exact.
        let s = Sampling::rings(2, 60.0);
        let mut b = Btf::zeros(1, 1, 1, s.clone(), s.clone(), 1 << 24).unwrap();
        for (i, x) in b.data_mut().iter_mut().enumerate() {
            *x = (i as f32 * 0.11).cos();
        }
        let r = euler_zyz(std::f64::consts::FRAC_PI_3, 0.0, 0.0);
        let f = Frames::from_rotations(1, 1, &[r]);
        let a = reparameterize(&b, &f).unwrap();
        // Local-frame sample at w equals the original at R w.
        for v in 0..s.len() {
            let rv = s.nearest(mat_vec(&r, s.vector(v)));
            for l in 0..s.len() {
                let rl = s.nearest(mat_vec(&r, s.vector(l)));
                assert!((a.get(0, 0, 0, v, l) - b.get(0, 0, 0, rv, rl)).abs() < 1e-5);
            }
        }
        for back in [restore(&a, &f).unwrap(), restore_interpolated(&a, &f).unwrap()] {
            let e = back.data().iter().zip(b.data()).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(e < 1e-5, "{e}");
        }
    }

    #[test]
    fn least_squares_restore_undoes_a_full_rank_resampling_up_to_the_regularisation() {
        // After a 7 degree tilt the forward resampling still reads almost every
        // sample of rings(3, 60), so the least-squares inverse recovers the data
        // nearly exactly (measured 0.012 RMS on values in [0, 2]), while
        // interpolating back blurs a second time (0.47).
        let s = Sampling::rings(3, 60.0);
        let mut b = Btf::zeros(1, 1, 1, s.clone(), s.clone(), 1 << 24).unwrap();
        for (i, x) in b.data_mut().iter_mut().enumerate() {
            *x = 1.0 + (i as f32 * 0.37).sin();
        }
        let f = Frames::from_rotations(1, 1, &[euler_zyz(0.4, 7f64.to_radians(), -0.2)]);
        let a = reparameterize(&b, &f).unwrap();
        let err = |x: &Btf| {
            let s: f64 = x.data().iter().zip(b.data()).map(|(p, q)| ((p - q) as f64).powi(2)).sum();
            (s / x.data().len() as f64).sqrt()
        };
        let (ls, ip) = (err(&restore_regularized(&a, &f, 1e-6).unwrap()), err(&restore_interpolated(&a, &f).unwrap()));
        assert!(ls < 0.05 * ip, "least squares {ls}, interpolated {ip}");
    }
}
