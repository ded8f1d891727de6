//! Normal integration: a height field from its gradient field (p, q) =
//! (dz/du, dz/dv) given at texel centres, in grid coordinates (u the column,
//! v the row index; x below means u and y means v), by least squares in the frequency
//! domain. Frankot-Chellappa [FC89] projects the gradients onto the
//! integrable periodic fields with spectral derivatives (exact for
//! band-limited periodic surfaces); the Poisson solver minimises the
//! forward-difference mismatch with free (Neumann) boundaries, for tiles that
//! do not wrap, and the central variant fits central differences instead. Both return zero-mean heights in texel widths, and both are
//! linear in (p, q) and deterministic (FFTs of fixed size, no reductions that
//! depend on thread count).

use rayon::prelude::*;
use rustfft::num_complex::Complex;
use rustfft::FftPlanner;
use serde::{Deserialize, Serialize};

/// Which integrator turns gradients into heights.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Integration {
    /// Least squares against central differences with free (mirrored)
    /// boundaries, see [`integrate_central`]. Right for tiles that are not
    /// periodic and for normals that, as in most renderers, come from central
    /// differences of the height field; keeps detail up to near Nyquist.
    #[default]
    Central,
    /// Least squares against central differences on the periodic grid (no
    /// mirroring): exact, up to the unobservable checkerboard component, for
    /// tileable fields whose normals are central differences (as `synth`'s).
    CentralPeriodic,
    /// Least squares on forward differences against the trapezoid gradient
    /// with free boundaries (a discrete Neumann Poisson problem, solved
    /// exactly by a cosine transform), see [`integrate_poisson`]. Exact on
    /// quadratic surfaces; low-passes detail near Nyquist.
    Poisson,
    /// Frankot-Chellappa: the periodic least-squares projection with spectral
    /// derivatives. Right for tileable textures.
    FrankotChellappa,
}

impl Integration {
    /// Whether the method treats the tile as periodic (so derived features wrap too).
    pub fn is_periodic(self) -> bool {
        matches!(self, Integration::FrankotChellappa | Integration::CentralPeriodic)
    }
}

/// A height field with the integrability figures of the gradients it came from.
#[derive(Clone, Debug, PartialEq)]
pub struct Integrated {
    /// Row-major `y W + x`, zero mean, in texel widths.
    pub height: Vec<f64>,
    /// RMS over edges of `z[n+1] - z[n] - (g[n] + g[n+1]) / 2` (the height's
    /// forward differences against the trapezoid gradient); edges wrap for
    /// Frankot-Chellappa.
    pub gradient_residual_rms: f64,
    /// RMS over grid cells of the discrete curl of the input gradients (the
    /// circulation of the trapezoid edge values around each cell): zero for
    /// an integrable field.
    pub curl_rms: f64,
}

/// Integrates (p, q) with the chosen method and reports the residuals.
/// Panics if the slices do not have `width * height` entries (a caller bug);
/// inputs must be finite (the caller checks).
pub fn integrate(p: &[f64], q: &[f64], width: usize, height: usize, method: Integration) -> Integrated {
    let z = match method {
        Integration::Central => integrate_central(p, q, width, height, false),
        Integration::CentralPeriodic => integrate_central(p, q, width, height, true),
        Integration::Poisson => integrate_poisson(p, q, width, height),
        Integration::FrankotChellappa => integrate_frankot_chellappa(p, q, width, height),
    };
    let periodic = method.is_periodic();
    Integrated {
        gradient_residual_rms: gradient_residual_rms(&z, p, q, width, height, periodic),
        curl_rms: curl_rms(p, q, width, height),
        height: z,
    }
}

/// Frankot-Chellappa integration: `Z = -i (wx P + wy Q) / (wx^2 + wy^2)` in
/// the Fourier domain with `w = 2 pi k / N`; the mean and the Nyquist
/// derivative (not representable on samples) are set to zero. Exact up to
/// rounding for periodic surfaces band-limited below Nyquist.
pub fn integrate_frankot_chellappa(p: &[f64], q: &[f64], width: usize, height: usize) -> Vec<f64> {
    let n = width * height;
    assert!(p.len() == n && q.len() == n, "gradient sizes");
    let mut pf: Vec<Complex<f64>> = p.iter().map(|&v| Complex::new(v, 0.0)).collect();
    let mut qf: Vec<Complex<f64>> = q.iter().map(|&v| Complex::new(v, 0.0)).collect();
    fft2(&mut pf, width, height, false);
    fft2(&mut qf, width, height, false);
    let wx: Vec<f64> = (0..width).map(|k| spectral_frequency(k, width)).collect();
    let wy: Vec<f64> = (0..height).map(|k| spectral_frequency(k, height)).collect();
    let mut z = pf;
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            let d = wx[x] * wx[x] + wy[y] * wy[y];
            z[i] = if d > 0.0 {
                let s = pf_mul(z[i], wx[x]) + pf_mul(qf[i], wy[y]);
                Complex::new(s.im, -s.re) / d
            } else {
                Complex::new(0.0, 0.0)
            };
        }
    }
    fft2(&mut z, width, height, true);
    let scale = 1.0 / n as f64;
    zero_mean(z.iter().map(|c| c.re * scale).collect())
}

fn pf_mul(c: Complex<f64>, w: f64) -> Complex<f64> {
    Complex::new(c.re * w, c.im * w)
}

/// Angular frequency of FFT bin `k` of `n`, zero at DC and at Nyquist.
fn spectral_frequency(k: usize, n: usize) -> f64 {
    let tau = std::f64::consts::TAU;
    if 2 * k == n {
        0.0
    } else if 2 * k < n {
        tau * k as f64 / n as f64
    } else {
        tau * (k as f64 - n as f64) / n as f64
    }
}

/// Least-squares integration with free boundaries: minimises
/// `sum (z[x+1] - z[x] - (p[x] + p[x+1]) / 2)^2` plus the same in y. The
/// normal equations are the Neumann graph Laplacian `L z = f`; it is solved
/// exactly by mirroring `f` half-sample symmetrically to a 2W x 2H periodic
/// grid, where the periodic Laplacian of a mirrored field equals the Neumann
/// one (the DCT-II diagonalisation, done with an FFT). Exact for quadratic
/// surfaces (the trapezoid rule integrates their linear gradients exactly).
pub fn integrate_poisson(p: &[f64], q: &[f64], width: usize, height: usize) -> Vec<f64> {
    let n = width * height;
    assert!(p.len() == n && q.len() == n, "gradient sizes");
    // Divergence term of the normal equations: f = gx[x-1] - gx[x] + gy[y-1] - gy[y].
    let mut f = vec![0.0; n];
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            if x + 1 < width {
                let g = 0.5 * (p[i] + p[i + 1]);
                f[i] -= g;
                f[i + 1] += g;
            }
            if y + 1 < height {
                let g = 0.5 * (q[i] + q[i + width]);
                f[i] -= g;
                f[i + width] += g;
            }
        }
    }
    let (w2, h2) = (2 * width, 2 * height);
    let mirror = |k: usize, m: usize| if k < m { k } else { 2 * m - 1 - k };
    let mut big = vec![Complex::new(0.0, 0.0); w2 * h2];
    for y in 0..h2 {
        for x in 0..w2 {
            big[y * w2 + x] = Complex::new(f[mirror(y, height) * width + mirror(x, width)], 0.0);
        }
    }
    fft2(&mut big, w2, h2, false);
    let lx: Vec<f64> = (0..w2).map(|k| 2.0 - 2.0 * (std::f64::consts::TAU * k as f64 / w2 as f64).cos()).collect();
    let ly: Vec<f64> = (0..h2).map(|k| 2.0 - 2.0 * (std::f64::consts::TAU * k as f64 / h2 as f64).cos()).collect();
    for y in 0..h2 {
        for x in 0..w2 {
            let d = lx[x] + ly[y];
            let c = &mut big[y * w2 + x];
            // L z = f with the graph Laplacian (degree minus neighbours), whose
            // periodic eigenvalues are lx + ly >= 0; the mean is free.
            *c = if d > 1e-300 { *c / d } else { Complex::new(0.0, 0.0) };
        }
    }
    fft2(&mut big, w2, h2, true);
    let scale = 1.0 / (w2 * h2) as f64;
    let mut z = vec![0.0; n];
    for y in 0..height {
        for x in 0..width {
            z[y * width + x] = big[y * w2 + x].re * scale;
        }
    }
    zero_mean(z)
}

/// Least squares against central differences: minimises
/// `sum ((z[x+1] - z[x-1]) / 2 - p[x])^2` plus the same in y, either on the
/// periodic W x H grid (`periodic`) or, for free boundaries, on the
/// half-sample mirrored 2W x 2H grid (z even, p odd in x, q odd in y), where
/// the central difference has the symbol `i sin w`:
/// `Z = -i (sx P + sy Q) / (sx^2 + sy^2)`. This is the integrator that
/// matches normals taken from central differences of a height field (the
/// usual renderer convention): it recovers such a field exactly up to its
/// unobservable checkerboard (Nyquist) component, where the trapezoid
/// Poisson solver low-passes by `cos^2(w / 2)`. On a finite grid the
/// non-zero `|s|` are at least `sin(2 pi / N)` (also next to Nyquist), so the
/// gain is bounded as for the lowest frequency; `s = 0` (mean, Nyquist) gives 0.
pub fn integrate_central(p: &[f64], q: &[f64], width: usize, height: usize, periodic: bool) -> Vec<f64> {
    let n = width * height;
    assert!(p.len() == n && q.len() == n, "gradient sizes");
    let f = if periodic { 1 } else { 2 };
    let (w2, h2) = (f * width, f * height);
    let mirror = |k: usize, m: usize| if k < m { (k, 1.0) } else { (2 * m - 1 - k, -1.0) };
    let mut pf = vec![Complex::new(0.0, 0.0); w2 * h2];
    let mut qf = vec![Complex::new(0.0, 0.0); w2 * h2];
    for y in 0..h2 {
        let (sy, fy) = mirror(y, height);
        for x in 0..w2 {
            let (sx, fx) = mirror(x, width);
            let i = sy * width + sx;
            pf[y * w2 + x] = Complex::new(fx * p[i], 0.0);
            qf[y * w2 + x] = Complex::new(fy * q[i], 0.0);
        }
    }
    fft2(&mut pf, w2, h2, false);
    fft2(&mut qf, w2, h2, false);
    let sx: Vec<f64> = (0..w2).map(|k| (std::f64::consts::TAU * k as f64 / w2 as f64).sin()).collect();
    let sy: Vec<f64> = (0..h2).map(|k| (std::f64::consts::TAU * k as f64 / h2 as f64).sin()).collect();
    let lowest = (std::f64::consts::PI / width.max(height) as f64).sin().powi(2);
    for y in 0..h2 {
        for x in 0..w2 {
            let i = y * w2 + x;
            let d = sx[x] * sx[x] + sy[y] * sy[y];
            pf[i] = if d > 1e-9 * lowest {
                let s = pf_mul(pf[i], sx[x]) + pf_mul(qf[i], sy[y]);
                Complex::new(s.im, -s.re) / d
            } else {
                Complex::new(0.0, 0.0)
            };
        }
    }
    fft2(&mut pf, w2, h2, true);
    let scale = 1.0 / (w2 * h2) as f64;
    let mut z = vec![0.0; n];
    for y in 0..height {
        for x in 0..width {
            z[y * width + x] = pf[y * w2 + x].re * scale;
        }
    }
    zero_mean(z)
}

fn zero_mean(mut z: Vec<f64>) -> Vec<f64> {
    let mean = z.iter().sum::<f64>() / z.len().max(1) as f64;
    for v in &mut z {
        *v -= mean;
    }
    z
}

/// RMS of the forward-difference mismatch against the trapezoid gradient.
pub fn gradient_residual_rms(z: &[f64], p: &[f64], q: &[f64], width: usize, height: usize, periodic: bool) -> f64 {
    let (mut sum, mut count) = (0.0, 0usize);
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            if x + 1 < width || (periodic && width > 1) {
                let j = y * width + (x + 1) % width;
                let r = z[j] - z[i] - 0.5 * (p[i] + p[j]);
                sum += r * r;
                count += 1;
            }
            if y + 1 < height || (periodic && height > 1) {
                let j = ((y + 1) % height) * width + x;
                let r = z[j] - z[i] - 0.5 * (q[i] + q[j]);
                sum += r * r;
                count += 1;
            }
        }
    }
    if count == 0 {
        0.0
    } else {
        (sum / count as f64).sqrt()
    }
}

/// RMS over interior cells of the circulation of the trapezoid edge gradients.
pub fn curl_rms(p: &[f64], q: &[f64], width: usize, height: usize) -> f64 {
    let (mut sum, mut count) = (0.0, 0usize);
    for y in 0..height.saturating_sub(1) {
        for x in 0..width.saturating_sub(1) {
            let i = y * width + x;
            let bottom = 0.5 * (p[i] + p[i + 1]);
            let top = 0.5 * (p[i + width] + p[i + width + 1]);
            let left = 0.5 * (q[i] + q[i + width]);
            let right = 0.5 * (q[i + 1] + q[i + width + 1]);
            let c = bottom + right - top - left;
            sum += c * c;
            count += 1;
        }
    }
    if count == 0 {
        0.0
    } else {
        (sum / count as f64).sqrt()
    }
}

/// In-place 2D FFT of a row-major `height x width` array (unnormalised;
/// `inverse` uses the positive exponent). Rows are transformed in parallel;
/// each row's result does not depend on the thread count.
fn fft2(data: &mut [Complex<f64>], width: usize, height: usize, inverse: bool) {
    assert_eq!(data.len(), width * height);
    let mut planner = FftPlanner::<f64>::new();
    let plan = |planner: &mut FftPlanner<f64>, n: usize| {
        if inverse {
            planner.plan_fft_inverse(n)
        } else {
            planner.plan_fft_forward(n)
        }
    };
    let row_fft = plan(&mut planner, width);
    data.par_chunks_mut(width).for_each(|row| row_fft.process(row));
    let mut t = transpose(data, width, height);
    let col_fft = plan(&mut planner, height);
    t.par_chunks_mut(height).for_each(|col| col_fft.process(col));
    data.copy_from_slice(&transpose(&t, height, width));
}

/// Transpose of a row-major `height x width` array.
fn transpose(data: &[Complex<f64>], width: usize, height: usize) -> Vec<Complex<f64>> {
    let mut out = vec![Complex::new(0.0, 0.0); data.len()];
    for y in 0..height {
        for x in 0..width {
            out[x * height + y] = data[y * width + x];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_abs_diff_zero_mean(a: &[f64], b: &[f64]) -> f64 {
        let ma = a.iter().sum::<f64>() / a.len() as f64;
        let mb = b.iter().sum::<f64>() / b.len() as f64;
        a.iter().zip(b).map(|(x, y)| ((x - ma) - (y - mb)).abs()).fold(0.0, f64::max)
    }

    fn range(a: &[f64]) -> f64 {
        a.iter().cloned().fold(f64::NEG_INFINITY, f64::max) - a.iter().cloned().fold(f64::INFINITY, f64::min)
    }

    /// A periodic band-limited surface on a W x H grid with its analytic gradient.
    fn periodic_surface(w: usize, h: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let terms = [(1.0, 0, 1, 0.3), (0.7, 2, 1, 1.1), (0.4, 3, -2, 2.0), (0.25, 5, 4, 0.5)];
        let (mut z, mut p, mut q) = (vec![0.0; w * h], vec![0.0; w * h], vec![0.0; w * h]);
        let tau = std::f64::consts::TAU;
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                for &(a, kx, ky, ph) in &terms {
                    let (ax, ay) = (tau * kx as f64 / w as f64, tau * ky as f64 / h as f64);
                    let arg = ax * x as f64 + ay * y as f64 + ph;
                    z[i] += a * arg.sin();
                    p[i] += a * ax * arg.cos();
                    q[i] += a * ay * arg.cos();
                }
            }
        }
        (z, p, q)
    }

    #[test]
    fn frankot_chellappa_recovers_a_band_limited_periodic_surface() {
        for &(w, h) in &[(32, 32), (48, 40), (33, 27)] {
            let (z, p, q) = periodic_surface(w, h);
            let r = integrate(&p, &q, w, h, Integration::FrankotChellappa);
            let err = max_abs_diff_zero_mean(&r.height, &z) / range(&z);
            assert!(err < 1e-6, "{w}x{h}: relative error {err}");
            assert!(r.gradient_residual_rms.is_finite());
        }
    }

    #[test]
    fn periodic_central_integration_inverts_central_differences() {
        // Any periodic field without components at the Nyquist frequency of
        // either axis is recovered from its central differences.
        for &(w, h) in &[(32, 24), (27, 31)] {
            let (z, _, _) = periodic_surface(w, h);
            let at = |x: usize, y: usize| z[(y % h) * w + (x % w)];
            let p: Vec<f64> = (0..w * h).map(|i| (at(i % w + 1, i / w) - at(i % w + w - 1, i / w)) / 2.0).collect();
            let q: Vec<f64> = (0..w * h).map(|i| (at(i % w, i / w + 1) - at(i % w, i / w + h - 1)) / 2.0).collect();
            let r = integrate(&p, &q, w, h, Integration::CentralPeriodic);
            let err = max_abs_diff_zero_mean(&r.height, &z) / range(&z);
            assert!(err < 1e-6, "{w}x{h}: {err}");
            // The mirrored variant sees inconsistent borders but stays close.
            let m = integrate_central(&p, &q, w, h, false);
            assert!(max_abs_diff_zero_mean(&m, &z) / range(&z) < 0.2);
        }
    }

    #[test]
    fn poisson_is_exact_on_quadratic_surfaces() {
        let (w, h) = (37, 23);
        let (mut z, mut p, mut q) = (vec![0.0; w * h], vec![0.0; w * h], vec![0.0; w * h]);
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                let i = y * w + x;
                z[i] = 0.01 * xf * xf - 0.02 * yf * yf + 0.015 * xf * yf + 0.3 * xf - 0.1 * yf;
                p[i] = 0.02 * xf + 0.015 * yf + 0.3;
                q[i] = -0.04 * yf + 0.015 * xf - 0.1;
            }
        }
        let r = integrate(&p, &q, w, h, Integration::Poisson);
        let err = max_abs_diff_zero_mean(&r.height, &z);
        assert!(err < 1e-9 * range(&z), "error {err}");
        assert!(r.gradient_residual_rms < 1e-9, "{}", r.gradient_residual_rms);
        assert!(r.curl_rms < 1e-12, "{}", r.curl_rms);
    }

    /// A smooth non-periodic surface: the trapezoid rule errs by at most
    /// tau = max|z'''| / 12 per edge. The least-squares solution error e
    /// satisfies ||grad e|| <= ||r|| (a projection), and the discrete Neumann
    /// Poincare inequality gives RMS(e - mean) <= RMS(grad e) / (2 sin(pi / 2N))
    /// with N = max(W, H), so RMS error <= sqrt(2) tau / (2 sin(pi / 2N)).
    #[test]
    fn poisson_error_on_a_smooth_non_periodic_surface_is_within_the_trapezoid_bound() {
        let (w, h) = (40, 30);
        let (a, b) = (0.13, 0.09);
        let (mut z, mut p, mut q) = (vec![0.0; w * h], vec![0.0; w * h], vec![0.0; w * h]);
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                let i = y * w + x;
                z[i] = 3.0 * (a * xf + 0.2).sin() * (b * yf - 0.4).cos() + 0.05 * xf;
                p[i] = 3.0 * a * (a * xf + 0.2).cos() * (b * yf - 0.4).cos() + 0.05;
                q[i] = -3.0 * b * (a * xf + 0.2).sin() * (b * yf - 0.4).sin();
            }
        }
        let tau = 3.0 * a.powi(3).max(b.powi(3)) / 12.0;
        let n = w.max(h) as f64;
        let bound = 2f64.sqrt() * tau / (2.0 * (std::f64::consts::PI / (2.0 * n)).sin());
        let r = integrate_poisson(&p, &q, w, h);
        let mz = z.iter().sum::<f64>() / z.len() as f64;
        let rms = (r.iter().zip(&z).map(|(u, v)| (u - (v - mz)).powi(2)).sum::<f64>() / z.len() as f64).sqrt();
        assert!(rms <= bound, "rms {rms} > bound {bound}");
        assert!(rms < 0.01 * range(&z), "rms {rms}");
        // Frankot-Chellappa on the same non-periodic data is much worse: the
        // wrap-around makes the boundary inconsistent.
        let fc = integrate_frankot_chellappa(&p, &q, w, h);
        let rms_fc = (fc.iter().zip(&z).map(|(u, v)| (u - (v - mz)).powi(2)).sum::<f64>() / z.len() as f64).sqrt();
        assert!(rms_fc > 3.0 * rms, "fc {rms_fc} vs poisson {rms}");
    }

    #[test]
    fn curl_of_a_rotational_field_is_reported() {
        let (w, h) = (16, 16);
        // p = -y, q = x: circulation 2 per unit cell.
        let mut p = vec![0.0; w * h];
        let mut q = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                p[y * w + x] = -(y as f64);
                q[y * w + x] = x as f64;
            }
        }
        let r = integrate(&p, &q, w, h, Integration::Poisson);
        assert!((r.curl_rms - 2.0).abs() < 1e-12, "{}", r.curl_rms);
        assert!(r.gradient_residual_rms > 0.5);
        assert!(r.height.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn tiny_grids_do_not_panic() {
        for &(w, h) in &[(1, 1), (1, 5), (4, 1), (2, 2)] {
            let p = vec![0.5; w * h];
            let q = vec![-0.25; w * h];
            for m in [Integration::Poisson, Integration::FrankotChellappa] {
                let r = integrate(&p, &q, w, h, m);
                assert!(r.height.iter().all(|v| v.is_finite()), "{w}x{h} {m:?}");
            }
        }
    }
}
