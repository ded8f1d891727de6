//! Per-texel normals of a height field seen as a triangle mesh (dissertation
//! 8.2.2, "Computing Derived Features"): vertices at texel centres
//! `(x, y, z[y W + x])`, each grid cell split along its (x, y)-(x+1, y+1)
//! diagonal, and the normal of a texel the normalised mean of the unit
//! normals of its adjacent triangles (six inside, fewer on a free border).
//! Here x is the column and y the row; the normals returned are in the
//! surface frame, whose +y runs up the image (against the row index).

use crate::vec3::{cross, unit_or_z};
/// Unit normals (+z up), row-major. `periodic` wraps the mesh around the
/// borders (a tileable height field); otherwise border texels use only the
/// triangles inside the grid. A plane gives its exact normal everywhere; a
/// single texel gets +z.
pub fn mesh_normals(z: &[f64], width: usize, height: usize, periodic: bool) -> Vec<[f64; 3]> {
    assert_eq!(z.len(), width * height, "height field size");
    let mut acc = vec![[0.0f64; 3]; width * height];
    let (cw, ch) = if periodic { (width, height) } else { (width.saturating_sub(1), height.saturating_sub(1)) };
    if width > 1 || height > 1 {
        for cy in 0..ch {
            for cx in 0..cw {
                let (x1, y1) = ((cx + 1) % width, (cy + 1) % height);
                let i00 = cy * width + cx;
                let i10 = cy * width + x1;
                let i01 = y1 * width + cx;
                let i11 = y1 * width + x1;
                let (p00, p10) = ([0.0, 0.0, z[i00]], [1.0, 0.0, z[i10]]);
                let (p01, p11) = ([0.0, 1.0, z[i01]], [1.0, 1.0, z[i11]]);
                // Counter-clockwise in (x, y), so the cross product points to +z.
                for (tri, [a, b, c]) in [([i00, i10, i11], [p00, p10, p11]), ([i00, i11, i01], [p00, p11, p01])] {
                    let n = unit_or_z(cross(sub(b, a), sub(c, a)));
                    for &v in &tri {
                        for k in 0..3 {
                            acc[v][k] += n[k];
                        }
                    }
                }
            }
        }
    }
    acc.into_iter()
        .map(|v| {
            let [a, b, c] = unit_or_z(v);
            [a, -b, c]
        })
        .collect()
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plane_gets_its_exact_normal_everywhere() {
        let (w, h) = (7, 5);
        let (a, b) = (0.4, -1.3);
        let z: Vec<f64> = (0..w * h).map(|i| a * (i % w) as f64 + b * (i / w) as f64 + 2.0).collect();
        let m = (1.0 + a * a + b * b).sqrt();
        // Rows run against +y, so dz/dy = -b.
        let want = [-a / m, b / m, 1.0 / m];
        for n in mesh_normals(&z, w, h, false) {
            for k in 0..3 {
                assert!((n[k] - want[k]).abs() < 1e-12, "{n:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn smooth_surfaces_get_normals_close_to_the_analytic_ones() {
        // z = 4 sin(2 pi x / 64): a periodic wave; the mesh normal errs by
        // O(h^2 z''') in slope, far below 1 degree at this resolution.
        let (w, h) = (64, 8);
        let k = std::f64::consts::TAU / 64.0;
        let z: Vec<f64> = (0..w * h).map(|i| 4.0 * (k * (i % w) as f64).sin()).collect();
        let normals = mesh_normals(&z, w, h, true);
        for (i, n) in normals.iter().enumerate() {
            let p = 4.0 * k * (k * (i % w) as f64).cos();
            let m = (1.0 + p * p).sqrt();
            let cos = n[0] * (-p / m) + n[2] * (1.0 / m);
            assert!(cos.clamp(-1.0, 1.0).acos().to_degrees() < 0.5, "texel {i}: {n:?}");
            assert!(n[1].abs() < 1e-12);
        }
    }

    #[test]
    fn degenerate_grids_give_up_normals() {
        assert_eq!(mesh_normals(&[3.0], 1, 1, false), vec![[0.0, 0.0, 1.0]]);
        let n = mesh_normals(&[0.0, 1.0, 2.0], 3, 1, false);
        assert!(n.iter().all(|v| v.iter().all(|c| c.is_finite())));
    }
}
