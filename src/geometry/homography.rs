//! Planar homographies: reading Oxford/HPatches-style text files and mapping points.

use std::path::Path;

use crate::error::{Error, Result};

/// A 3×3 homography, row-major, mapping (x, y, 1) of one image to another.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Homography(pub [[f64; 3]; 3]);

impl Homography {
    /// Reads nine whitespace-separated numbers (three rows of three).
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let values: Vec<f64> = text
            .split_whitespace()
            .map(|t| t.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| Error::Input(format!("{}: not a 3x3 homography ({e})", path.display())))?;
        if values.len() != 9 || values.iter().any(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "{}: a homography needs 9 finite numbers, found {}",
                path.display(),
                values.len()
            )));
        }
        let mut h = [[0.0; 3]; 3];
        for (i, v) in values.into_iter().enumerate() {
            h[i / 3][i % 3] = v;
        }
        Ok(Self(h))
    }

    /// The inverse map, by the adjugate; `None` when singular.
    pub fn inverse(&self) -> Option<Self> {
        let m = &self.0;
        let cof = |r0: usize, r1: usize, c0: usize, c1: usize| m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0];
        let adj = [
            [cof(1, 2, 1, 2), -cof(0, 2, 1, 2), cof(0, 1, 1, 2)],
            [-cof(1, 2, 0, 2), cof(0, 2, 0, 2), -cof(0, 1, 0, 2)],
            [cof(1, 2, 0, 1), -cof(0, 2, 0, 1), cof(0, 1, 0, 1)],
        ];
        let det = m[0][0] * adj[0][0] + m[0][1] * adj[1][0] + m[0][2] * adj[2][0];
        if det.abs() < 1e-15 {
            return None;
        }
        Some(Self(adj.map(|row| row.map(|v| v / det))))
    }

    /// Maps a point; `None` where it goes to infinity.
    pub fn map(&self, [x, y]: [f64; 2]) -> Option<[f64; 2]> {
        let h = &self.0;
        let w = h[2][0] * x + h[2][1] * y + h[2][2];
        if w.abs() < 1e-12 {
            return None;
        }
        Some([(h[0][0] * x + h[0][1] * y + h[0][2]) / w, (h[1][0] * x + h[1][1] * y + h[1][2]) / w])
    }

    /// Whether each match (p in image 0, q in image 1) lands within `threshold` px of H·p.
    pub fn correct(&self, pairs: &[([f32; 2], [f32; 2])], threshold: f64) -> Vec<bool> {
        pairs
            .iter()
            .map(|(p, q)| {
                self.map([p[0] as f64, p[1] as f64])
                    .is_some_and(|m| ((m[0] - q[0] as f64).powi(2) + (m[1] - q[1] as f64).powi(2)).sqrt() < threshold)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_undoes_the_map() {
        let h = Homography([[1.1, 0.05, 3.0], [-0.02, 0.95, -2.0], [1e-4, -2e-4, 1.0]]);
        let p = [17.0, 33.0];
        let back = h.inverse().unwrap().map(h.map(p).unwrap()).unwrap();
        assert!((back[0] - p[0]).abs() < 1e-9 && (back[1] - p[1]).abs() < 1e-9);
        assert!(Homography([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]).inverse().is_none());
    }
}
