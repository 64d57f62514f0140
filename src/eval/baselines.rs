//! The paper's baselines on the same descriptors: nearest neighbour with a mutual check, and
//! with Lowe's ratio test.

/// Row-major descriptors [K·D], L2-normalised.
pub struct Descriptors<'a> {
    pub values: &'a [f32],
    pub dim: usize,
}

impl Descriptors<'_> {
    fn len(&self) -> usize {
        self.values.len() / self.dim
    }
    fn row(&self, i: usize) -> &[f32] {
        &self.values[i * self.dim..(i + 1) * self.dim]
    }
}

/// For each row of `a`, the best and second-best squared distance to `b` and the best index.
fn nearest(a: &Descriptors, b: &Descriptors) -> Vec<(usize, f32, f32)> {
    (0..a.len())
        .map(|i| {
            let mut best = (usize::MAX, f32::INFINITY, f32::INFINITY);
            for j in 0..b.len() {
                let d: f32 = a.row(i).iter().zip(b.row(j)).map(|(x, y)| (x - y) * (x - y)).sum();
                if d < best.1 {
                    best = (j, d, best.1);
                } else if d < best.2 {
                    best.2 = d;
                }
            }
            best
        })
        .collect()
}

/// Mutual nearest neighbours: i↔j where each is the other's nearest.
pub fn nn_mutual(a: &Descriptors, b: &Descriptors) -> Vec<(usize, usize)> {
    let forward = nearest(a, b);
    let backward = nearest(b, a);
    forward
        .iter()
        .enumerate()
        .filter(|(i, (j, _, _))| *j != usize::MAX && backward[*j].0 == *i)
        .map(|(i, (j, _, _))| (i, *j))
        .collect()
}

/// Mutual nearest neighbours that also pass the ratio test d1/d2 < `ratio` (distances, not
/// squared) in both directions.
pub fn nn_ratio(a: &Descriptors, b: &Descriptors, ratio: f32) -> Vec<(usize, usize)> {
    let forward = nearest(a, b);
    let backward = nearest(b, a);
    let passes = |(_, d1, d2): (usize, f32, f32)| d1.sqrt() < ratio * d2.sqrt();
    nn_mutual(a, b).into_iter().filter(|&(i, j)| passes(forward[i]) && passes(backward[j])).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutual_and_ratio_checks() {
        // a0 = b1, a1 = b0; a2 lies between b2 and b3, a little nearer b2 (squared distances
        // 0.0174 and 0.023): mutual with b2, but its distance ratio is 0.87.
        let a = [1.0, 0.0, 0.0, 1.0, 0.7, 0.714];
        let b = [0.0, 1.0, 1.0, 0.0, 0.6, 0.8, 0.8, 0.6];
        let (a, b) = (Descriptors { values: &a, dim: 2 }, Descriptors { values: &b, dim: 2 });
        assert_eq!(nn_mutual(&a, &b), vec![(0, 1), (1, 0), (2, 2)]);
        assert_eq!(nn_ratio(&a, &b, 0.8), vec![(0, 1), (1, 0)]);
    }
}
