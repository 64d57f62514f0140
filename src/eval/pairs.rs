//! SuperGlue's pairs files: `name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)` per line.

use std::path::Path;

use crate::error::{Error, Result};
use crate::geometry::Mat3;

#[derive(Clone, Debug, PartialEq)]
pub struct PosePair {
    pub name0: String,
    pub name1: String,
    pub k0: Mat3,
    pub k1: Mat3,
    /// Rotation and translation of T_0to1: X1 = R·X0 + t.
    pub r: Mat3,
    pub t: [f64; 3],
}

pub fn read_pairs(path: &Path) -> Result<Vec<PosePair>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, line)| !line.trim().is_empty() && !line.trim_start().starts_with('#'))
        .map(|(i, line)| parse_line(line).map_err(|e| Error::data(format!("{}:{}", path.display(), i + 1), e)))
        .collect()
}

fn parse_line(line: &str) -> std::result::Result<PosePair, String> {
    let fields: Vec<&str> = line.split_whitespace().collect();
    if fields.len() != 38 {
        return Err(format!("expected 38 fields (names, rotations, K0, K1, T_0to1), found {}", fields.len()));
    }
    let numbers: Vec<f64> = fields[2..]
        .iter()
        .map(|f| f.parse::<f64>().map_err(|_| format!("`{f}` is not a number")))
        .collect::<std::result::Result<_, _>>()?;
    if numbers[0] != 0.0 || numbers[1] != 0.0 {
        return Err("EXIF rotations other than 0 are not supported".into());
    }
    if let Some(bad) = fields[2..].iter().zip(&numbers).find(|(_, v)| !v.is_finite()) {
        return Err(format!("`{}` is not a finite number", bad.0));
    }
    let mat3 = |v: &[f64]| [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]];
    let t = &numbers[20..36];
    let pair = PosePair {
        name0: fields[0].to_string(),
        name1: fields[1].to_string(),
        k0: mat3(&numbers[2..11]),
        k1: mat3(&numbers[11..20]),
        r: [[t[0], t[1], t[2]], [t[4], t[5], t[6]], [t[8], t[9], t[10]]],
        t: [t[3], t[7], t[11]],
    };
    for (name, k) in [("K0", &pair.k0), ("K1", &pair.k1)] {
        if !(k[0][0] > 0.0 && k[1][1] > 0.0 && k[2] == [0.0, 0.0, 1.0] && k[1][0] == 0.0) {
            return Err(format!("{name} is not an intrinsic matrix (fx, fy > 0; last row 0 0 1)"));
        }
    }
    if t[12..16] != [0.0, 0.0, 0.0, 1.0] {
        return Err("T_0to1's last row is not 0 0 0 1".into());
    }
    // R·Rᵀ = I and det R = 1, to the precision of the 6-8 digits pairs files are written with.
    let rrt_error = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| {
            let dot: f64 = (0..3).map(|c| pair.r[i][c] * pair.r[j][c]).sum();
            (dot - if i == j { 1.0 } else { 0.0 }).abs()
        })
        .fold(0.0, f64::max);
    if rrt_error > 1e-3 || crate::geometry::linalg::det(&pair.r) < 0.0 {
        return Err("T_0to1 is not a rigid motion (its rotation block is not a rotation)".into());
    }
    if pair.t.iter().map(|v| v * v).sum::<f64>().sqrt() < 1e-9 {
        return Err("T_0to1 has no translation: the relative pose's direction (and the metric) is undefined".into());
    }
    Ok(pair)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_a_line_and_names_bad_ones() {
        let line = "a.jpg b.jpg 0 0 100 0 50 0 100 40 0 0 1 200 0 60 0 200 45 0 0 1 \
                    1 0 0 0.5 0 1 0 -0.25 0 0 1 2 0 0 0 1";
        let pair = parse_line(line).unwrap();
        assert_eq!((pair.name0.as_str(), pair.k1[0][2], pair.t), ("a.jpg", 60.0, [0.5, -0.25, 2.0]));
        assert_eq!(pair.r, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        assert!(parse_line("a b 0 0 1").unwrap_err().contains("38 fields"));
        assert!(parse_line(&line.replace(" 0.5 ", " x ")).unwrap_err().contains("`x`"));
        let bad = |from: &str, to: &str| parse_line(&line.replacen(from, to, 1)).unwrap_err();
        assert!(bad(" 0.5 ", " NaN ").contains("`NaN` is not a finite number"));
        assert!(bad("0 0 100 0 50", "0 0 0 0 50").contains("K0 is not an intrinsic matrix"));
        assert!(bad(" 1 0 0 0.5 0 1 0 ", " 2 0 0 0.5 0 1 0 ").contains("not a rigid motion"));
        assert!(bad(" 1 0 0 0.5 0 1 0 ", " -1 0 0 0.5 0 1 0 ").contains("not a rigid motion"));
        let zero_t = line.replace(" 0.5 ", " 0 ").replace(" -0.25 ", " 0 ");
        assert!(parse_line(&zero_t.replacen("0 0 1 2 0 0 0 1", "0 0 1 0 0 0 0 1", 1))
            .unwrap_err()
            .contains("no translation"));
    }
}
