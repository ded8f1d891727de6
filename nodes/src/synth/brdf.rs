//! Analytic BRDF models for synthetic BTFs, evaluated in a local shading
//! frame (x = tangent, y = bitangent, z = normal; both directions point away
//! from the surface). Every model is split into a *diffuse* part, which a
//! per-texel albedo map multiplies, and a *specular* part, which it leaves
//! alone; a [`Brdf::Mix`] is the weighted sum of its members, so a render is
//! linear in the BRDF (the property the analogy and interpolation issues use
//! as exact ground truth).

use super::SynthError;
use crate::vec3::dot;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Linear RGB triple, written `(r, g, b)` in RON.
pub type Rgb = [f64; 3];

/// A BRDF `f_r(w_i, w_o)` in 1/sr. RON spelling (externally tagged, named
/// fields), for example
///
/// ```ron
/// Mix([
///     (1.0, Lambertian(albedo: (0.6, 0.5, 0.4))),
///     (1.0, Ggx(specular: (0.04, 0.04, 0.04), roughness: 0.3)),
/// ])
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum Brdf {
    /// `f = albedo / pi` (diffuse). Albedo in [0, 1] keeps energy.
    Lambertian { albedo: Rgb },
    /// Blinn-Phong lobe (specular) with the usual approximate energy
    /// normalisation: `f = specular (exponent + 8) / (8 pi) (n.h)^exponent`,
    /// `exponent >= 0`; its directional albedo stays within a few percent of
    /// `specular` (up to about 4 % above it near normal incidence).
    BlinnPhong { specular: Rgb, exponent: f64 },
    /// Ward's (1992) elliptical Gaussian lobe (specular):
    /// `f = specular / (4 pi ax ay sqrt(cos_i cos_o)) exp(-((h_x/ax)^2 + (h_y/ay)^2) / h_z^2)`,
    /// roughnesses `alpha_x` along the tangent and `alpha_y` along the
    /// bitangent, both > 0; isotropic when equal.
    Ward { specular: Rgb, alpha_x: f64, alpha_y: f64 },
    /// Ashikhmin-Shirley (2000) anisotropic Phong model with both of its
    /// terms: the specular lobe
    /// `sqrt((nu+1)(nv+1)) / (8 pi) (n.h)^((nu h_x^2 + nv h_y^2)/(1 - h_z^2)) / ((k.h) max(cos_i, cos_o)) F(k.h)`
    /// with Schlick's `F = Rs + (1 - Rs)(1 - k.h)^5`, `Rs = specular`, and the
    /// coupled diffuse term
    /// `28 Rd / (23 pi) (1 - Rs) (1 - (1 - cos_i/2)^5) (1 - (1 - cos_o/2)^5)`, `Rd = diffuse`.
    /// Exponents `nu` (tangent) and `nv` (bitangent) >= 0.
    AshikhminShirley { diffuse: Rgb, specular: Rgb, nu: f64, nv: f64 },
    /// Isotropic GGX / Trowbridge-Reitz microfacet model (specular):
    /// `f = D G F / (4 cos_i cos_o)` with `D = a^2 / (pi ((n.h)^2 (a^2 - 1) + 1)^2)`,
    /// separable Smith `G = G1(cos_i) G1(cos_o)`, `G1(c) = 2c / (c + sqrt(a^2 + (1 - a^2) c^2))`,
    /// Schlick Fresnel with `F0 = specular`; `a = roughness` in (0, 1] (not squared).
    Ggx { specular: Rgb, roughness: f64 },
    /// `sum_k w_k f_k`; weights may be any finite number (a difference of two
    /// BRDFs is a valid mix, used by linearity tests).
    Mix(Vec<(f64, Brdf)>),
}

/// The two parts of a BRDF value: `f = albedo_map * diffuse + specular` (per channel).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BrdfValue {
    pub diffuse: Rgb,
    pub specular: Rgb,
}

impl BrdfValue {
    /// `albedo * diffuse + specular` per channel.
    pub fn combine(&self, albedo: Rgb) -> Rgb {
        [0, 1, 2].map(|c| albedo[c] * self.diffuse[c] + self.specular[c])
    }
}

fn add_scaled(acc: &mut Rgb, w: f64, v: Rgb) {
    for c in 0..3 {
        acc[c] += w * v[c];
    }
}

fn scaled(w: f64, v: Rgb) -> Rgb {
    v.map(|x| w * x)
}

fn check(name: &'static str, value: f64, ok: bool, expected: &'static str) -> Result<(), SynthError> {
    if value.is_finite() && ok {
        Ok(())
    } else {
        Err(SynthError::Parameter { name, value, expected })
    }
}

fn check_rgb(name: &'static str, v: &Rgb) -> Result<(), SynthError> {
    for &x in v {
        check(name, x, x >= 0.0, "a finite value >= 0")?;
    }
    Ok(())
}

impl Brdf {
    /// Checks every parameter; errors name the field as spelled in RON.
    pub fn validate(&self) -> Result<(), SynthError> {
        match self {
            Brdf::Lambertian { albedo } => check_rgb("albedo", albedo),
            Brdf::BlinnPhong { specular, exponent } => {
                check_rgb("specular", specular)?;
                check("exponent", *exponent, *exponent >= 0.0, "a finite value >= 0")
            }
            Brdf::Ward { specular, alpha_x, alpha_y } => {
                check_rgb("specular", specular)?;
                check("alpha_x", *alpha_x, *alpha_x > 0.0, "a finite value > 0")?;
                check("alpha_y", *alpha_y, *alpha_y > 0.0, "a finite value > 0")
            }
            Brdf::AshikhminShirley { diffuse, specular, nu, nv } => {
                check_rgb("diffuse", diffuse)?;
                check_rgb("specular", specular)?;
                for &s in specular {
                    check("specular", s, s <= 1.0, "a reflectance in [0, 1]")?;
                }
                check("nu", *nu, *nu >= 0.0, "a finite value >= 0")?;
                check("nv", *nv, *nv >= 0.0, "a finite value >= 0")
            }
            Brdf::Ggx { specular, roughness } => {
                check_rgb("specular", specular)?;
                check("roughness", *roughness, *roughness > 0.0 && *roughness <= 1.0, "a value in (0, 1]")
            }
            Brdf::Mix(parts) => {
                if parts.is_empty() {
                    return Err(SynthError::Parameter { name: "Mix", value: 0.0, expected: "at least one member" });
                }
                for (w, b) in parts {
                    check("Mix weight", *w, true, "a finite number")?;
                    b.validate()?;
                }
                Ok(())
            }
        }
    }

    /// Evaluates `f_r(w_i, w_o)` for unit local directions (`z` = normal).
    /// Directions at or below the horizon give zero.
    pub fn eval(&self, wi: [f64; 3], wo: [f64; 3]) -> BrdfValue {
        let (ci, co) = (wi[2], wo[2]);
        if ci <= 0.0 || co <= 0.0 {
            return BrdfValue::default();
        }
        let h = half_vector(wi, wo);
        match self {
            Brdf::Lambertian { albedo } => BrdfValue { diffuse: scaled(1.0 / PI, *albedo), specular: [0.0; 3] },
            Brdf::BlinnPhong { specular, exponent } => {
                let s = (exponent + 8.0) / (8.0 * PI) * h[2].max(0.0).powf(*exponent);
                BrdfValue { diffuse: [0.0; 3], specular: scaled(s, *specular) }
            }
            Brdf::Ward { specular, alpha_x, alpha_y } => {
                let (hx, hy, hz) = (h[0] / alpha_x, h[1] / alpha_y, h[2]);
                let s = (-(hx * hx + hy * hy) / (hz * hz)).exp() / (4.0 * PI * alpha_x * alpha_y * (ci * co).sqrt());
                BrdfValue { diffuse: [0.0; 3], specular: scaled(s, *specular) }
            }
            Brdf::AshikhminShirley { diffuse, specular, nu, nv } => {
                let kh = dot(wi, h).max(0.0);
                let sin2 = 1.0 - h[2] * h[2];
                let e = if sin2 > 1e-12 { (nu * h[0] * h[0] + nv * h[1] * h[1]) / sin2 } else { 0.5 * (nu + nv) };
                let lobe = ((nu + 1.0) * (nv + 1.0)).sqrt() / (8.0 * PI) * h[2].max(0.0).powf(e)
                    / (kh.max(1e-12) * ci.max(co));
                let schlick = (1.0 - kh).powi(5);
                let d_geom = 28.0 / (23.0 * PI) * (1.0 - (1.0 - 0.5 * ci).powi(5)) * (1.0 - (1.0 - 0.5 * co).powi(5));
                let mut out = BrdfValue::default();
                for c in 0..3 {
                    let rs = specular[c];
                    out.specular[c] = lobe * (rs + (1.0 - rs) * schlick);
                    out.diffuse[c] = d_geom * diffuse[c] * (1.0 - rs);
                }
                out
            }
            Brdf::Ggx { specular, roughness } => {
                let a2 = roughness * roughness;
                let nh2 = h[2] * h[2];
                let denom = nh2 * (a2 - 1.0) + 1.0;
                let d = a2 / (PI * denom * denom);
                let g1 = |c: f64| 2.0 * c / (c + (a2 + (1.0 - a2) * c * c).sqrt());
                let base = d * g1(ci) * g1(co) / (4.0 * ci * co);
                let schlick = (1.0 - dot(wi, h).max(0.0)).powi(5);
                BrdfValue { diffuse: [0.0; 3], specular: specular.map(|f0| base * (f0 + (1.0 - f0) * schlick)) }
            }
            Brdf::Mix(parts) => {
                let mut out = BrdfValue::default();
                for (w, b) in parts {
                    let v = b.eval(wi, wo);
                    add_scaled(&mut out.diffuse, *w, v.diffuse);
                    add_scaled(&mut out.specular, *w, v.specular);
                }
                out
            }
        }
    }
}

fn half_vector(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    let h = [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
    let n = dot(h, h).sqrt();
    if n > 0.0 {
        h.map(|x| x / n)
    } else {
        [0.0, 0.0, 1.0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Direction;

    fn models() -> Vec<Brdf> {
        vec![
            Brdf::Lambertian { albedo: [0.8, 0.5, 0.2] },
            Brdf::BlinnPhong { specular: [1.0, 0.5, 0.25], exponent: 40.0 },
            Brdf::Ward { specular: [1.0, 1.0, 1.0], alpha_x: 0.15, alpha_y: 0.4 },
            Brdf::AshikhminShirley { diffuse: [0.5, 0.4, 0.3], specular: [0.05, 0.1, 0.2], nu: 10.0, nv: 200.0 },
            Brdf::Ggx { specular: [1.0, 0.9, 0.04], roughness: 0.35 },
        ]
    }

    /// Directional albedo `int f cos_i dw_i` by midpoint quadrature over the hemisphere.
    fn directional_albedo(b: &Brdf, wo: [f64; 3], c: usize) -> f64 {
        let (nt, np) = (400, 400);
        let mut sum = 0.0;
        for it in 0..nt {
            let t = (it as f64 + 0.5) / nt as f64 * PI / 2.0;
            for ip in 0..np {
                let p = (ip as f64 + 0.5) / np as f64 * 2.0 * PI;
                let wi = [t.sin() * p.cos(), t.sin() * p.sin(), t.cos()];
                let f = b.eval(wi, wo).combine([1.0; 3])[c];
                sum += f * t.cos() * t.sin() * (PI / 2.0 / nt as f64) * (2.0 * PI / np as f64);
            }
        }
        sum
    }

    #[test]
    fn lambertian_directional_albedo_is_its_albedo() {
        let b = Brdf::Lambertian { albedo: [0.8, 0.5, 0.2] };
        let a = directional_albedo(&b, Direction::new(30.0, 10.0).vector(), 0);
        // Midpoint rule on cos t sin t: relative error ~ (pi/2/nt)^2 / 6.
        assert!((a - 0.8).abs() < 1e-4, "{a}");
    }

    #[test]
    fn every_model_is_reciprocal() {
        let dirs = [Direction::new(20.0, 30.0), Direction::new(55.0, 200.0), Direction::new(70.0, 95.0)];
        for b in models() {
            for d1 in dirs {
                for d2 in dirs {
                    let (x, y) = (b.eval(d1.vector(), d2.vector()), b.eval(d2.vector(), d1.vector()));
                    for c in 0..3 {
                        let (p, q) = (x.combine([0.7; 3])[c], y.combine([0.7; 3])[c]);
                        assert!((p - q).abs() <= 1e-12 * p.abs().max(1.0), "{b:?} {p} {q}");
                    }
                }
            }
        }
    }

    #[test]
    fn energy_normalised_models_do_not_create_energy() {
        // Specular colour 1 is the worst case for every lobe; quadrature error is
        // far below the margin for these roughnesses.
        // Blinn-Phong's (n+8)/(8 pi) factor is an approximation that overshoots
        // by a few percent near normal incidence; the others conserve energy.
        let lobes = [
            (Brdf::BlinnPhong { specular: [1.0; 3], exponent: 40.0 }, 1.05),
            (Brdf::Ggx { specular: [1.0; 3], roughness: 0.35 }, 1.002),
            (Brdf::AshikhminShirley { diffuse: [1.0; 3], specular: [0.05; 3], nu: 10.0, nv: 20.0 }, 1.002),
        ];
        for (b, limit) in lobes {
            for theta in [0.0, 30.0, 60.0] {
                let a = directional_albedo(&b, Direction::new(theta, 0.0).vector(), 0);
                assert!(a > 0.05 && a < limit, "{b:?} at {theta}: {a}");
            }
        }
    }

    #[test]
    fn ward_anisotropy_follows_the_tangent_axis() {
        // A lobe narrow along x and wide along y: tilting the half vector along y
        // must lose less than tilting it along x.
        let b = Brdf::Ward { specular: [1.0; 3], alpha_x: 0.1, alpha_y: 0.4 };
        let wo = [0.0, 0.0, 1.0];
        let along_x = b.eval(Direction::new(30.0, 0.0).vector(), wo).specular[0];
        let along_y = b.eval(Direction::new(30.0, 90.0).vector(), wo).specular[0];
        assert!(along_y > 10.0 * along_x, "{along_x} {along_y}");
    }

    #[test]
    fn mix_is_the_weighted_sum_of_its_members() {
        let ms = models();
        let mix = Brdf::Mix(vec![(0.3, ms[1].clone()), (-1.5, ms[3].clone())]);
        let (wi, wo) = (Direction::new(40.0, 10.0).vector(), Direction::new(25.0, 170.0).vector());
        let (a, b, m) = (ms[1].eval(wi, wo), ms[3].eval(wi, wo), mix.eval(wi, wo));
        for c in 0..3 {
            let want = 0.3 * a.combine([0.5; 3])[c] - 1.5 * b.combine([0.5; 3])[c];
            assert!((m.combine([0.5; 3])[c] - want).abs() < 1e-12);
        }
    }

    #[test]
    fn brdfs_parse_from_their_documented_ron_spelling() {
        let text = "Mix([(1.0, Lambertian(albedo: (0.6, 0.5, 0.4))), \
                    (0.5, Ward(specular: (0.04, 0.04, 0.04), alpha_x: 0.2, alpha_y: 0.2)), \
                    (1.0, AshikhminShirley(diffuse: (0.5, 0.5, 0.5), specular: (0.05, 0.05, 0.05), nu: 10.0, nv: 100.0)), \
                    (1.0, BlinnPhong(specular: (1.0, 1.0, 1.0), exponent: 20.0)), \
                    (1.0, Ggx(specular: (0.04, 0.04, 0.04), roughness: 0.3))])";
        let b: Brdf = ron::from_str(text).unwrap();
        match &b {
            Brdf::Mix(p) => {
                assert_eq!(p.len(), 5);
                assert_eq!(p[0].1, Brdf::Lambertian { albedo: [0.6, 0.5, 0.4] });
                assert_eq!(p[4].1, Brdf::Ggx { specular: [0.04; 3], roughness: 0.3 });
            }
            other => panic!("{other:?}"),
        }
        b.validate().unwrap();
        let bad: Brdf = ron::from_str("Ggx(specular: (0.04, 0.04, 0.04), roughness: 0.0)").unwrap();
        assert!(matches!(bad.validate(), Err(SynthError::Parameter { name: "roughness", .. })));
    }
}
