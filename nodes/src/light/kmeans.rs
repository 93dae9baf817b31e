//! Weighted k-means with k-means++ seeding on 2-D points, deterministic for a seed.
//!
//! Light detection clusters the contour normals weighted by how bright the contour is
//! there (\[LMHRG10\]); the `kmeans` crate needs a nightly compiler and linfa is far larger
//! than these few dozen lines.

use rand::Rng;
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

/// The result of one clustering.
#[derive(Clone, Debug, PartialEq)]
pub struct Clustering {
    /// Weighted mean of each cluster's points.
    pub centers: Vec<[f64; 2]>,
    /// Total weight of each cluster.
    pub weights: Vec<f64>,
    /// Cluster of each point (points of zero weight are assigned too).
    pub labels: Vec<usize>,
    /// Weighted sum of squared distances of the points to their centres.
    pub energy: f64,
}

fn dist2(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)
}

fn nearest(p: [f64; 2], centers: &[[f64; 2]]) -> (usize, f64) {
    let mut best = (0, f64::INFINITY);
    for (i, c) in centers.iter().enumerate() {
        let d = dist2(p, *c);
        if d < best.1 {
            best = (i, d);
        }
    }
    best
}

/// An index drawn with probability proportional to `weights`; `None` when they sum to 0.
fn draw(rng: &mut Xoshiro256PlusPlus, weights: impl Iterator<Item = f64> + Clone) -> Option<usize> {
    let total: f64 = weights.clone().sum();
    if !(total > 0.0 && total.is_finite()) {
        return None;
    }
    let mut target = rng.random::<f64>() * total;
    let mut last = None;
    for (i, w) in weights.enumerate() {
        if w > 0.0 {
            last = Some(i);
            if target < w {
                return Some(i);
            }
            target -= w;
        }
    }
    // Rounding can leave a sliver past the last positive weight.
    last
}

/// One run of k-means++ seeding followed by Lloyd iterations.
fn run_once(points: &[[f64; 2]], weights: &[f64], k: usize, rng: &mut Xoshiro256PlusPlus) -> Option<Clustering> {
    let mut centers: Vec<[f64; 2]> = Vec::with_capacity(k);
    centers.push(points[draw(rng, weights.iter().copied())?]);
    let mut d2: Vec<f64> = points.iter().map(|p| dist2(*p, centers[0])).collect();
    while centers.len() < k {
        let i = draw(rng, weights.iter().zip(&d2).map(|(w, d)| w * d))?;
        centers.push(points[i]);
        for (d, p) in d2.iter_mut().zip(points) {
            *d = d.min(dist2(*p, points[i]));
        }
    }
    let mut labels = vec![usize::MAX; points.len()];
    for _ in 0..100 {
        let mut changed = false;
        for (label, p) in labels.iter_mut().zip(points) {
            let (i, _) = nearest(*p, &centers);
            if *label != i {
                *label = i;
                changed = true;
            }
        }
        let mut sums = vec![[0.0f64; 3]; k];
        for ((p, w), l) in points.iter().zip(weights).zip(&labels) {
            sums[*l][0] += w * p[0];
            sums[*l][1] += w * p[1];
            sums[*l][2] += w;
        }
        for (i, s) in sums.iter().enumerate() {
            if s[2] > 0.0 {
                centers[i] = [s[0] / s[2], s[1] / s[2]];
            } else {
                // An emptied cluster restarts at the weighted point worst served by the others.
                let far = (0..points.len()).filter(|&j| weights[j] > 0.0).max_by(|&a, &b| {
                    let da = weights[a] * nearest(points[a], &centers).1;
                    let db = weights[b] * nearest(points[b], &centers).1;
                    da.total_cmp(&db)
                })?;
                centers[i] = points[far];
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    let mut cluster_weights = vec![0.0; k];
    let mut energy = 0.0;
    for ((p, w), l) in points.iter().zip(weights).zip(&labels) {
        cluster_weights[*l] += w;
        energy += w * dist2(*p, centers[*l]);
    }
    Some(Clustering { centers, weights: cluster_weights, labels, energy })
}

/// The lowest-energy clustering of `restarts` seeded runs, or `None` when fewer than `k`
/// points have a positive weight.
pub fn kmeans(points: &[[f64; 2]], weights: &[f64], k: usize, seed: u64, restarts: usize) -> Option<Clustering> {
    debug_assert_eq!(points.len(), weights.len());
    let positive = weights.iter().filter(|w| **w > 0.0 && w.is_finite()).count();
    if k == 0 || positive < k || weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
        return None;
    }
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut best: Option<Clustering> = None;
    for _ in 0..restarts.max(1) {
        if let Some(c) = run_once(points, weights, k, &mut rng) {
            if best.as_ref().is_none_or(|b| c.energy < b.energy) {
                best = Some(c);
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blobs() -> (Vec<[f64; 2]>, Vec<f64>) {
        let mut pts = Vec::new();
        let mut w = Vec::new();
        for (cx, cy, weight) in [(0.0, 0.0, 1.0), (5.0, 0.0, 2.0), (0.0, 5.0, 0.5)] {
            for i in 0..20 {
                let a = i as f64 * 0.7;
                pts.push([cx + 0.3 * a.cos(), cy + 0.3 * a.sin()]);
                w.push(weight);
            }
        }
        (pts, w)
    }

    #[test]
    fn finds_three_separated_blobs_with_their_weights() {
        let (pts, w) = blobs();
        let c = kmeans(&pts, &w, 3, 7, 4).unwrap();
        let mut found: Vec<(f64, f64, f64)> =
            c.centers.iter().zip(&c.weights).map(|(p, w)| (p[0].round(), p[1].round(), *w)).collect();
        found.sort_by(|a, b| a.2.total_cmp(&b.2));
        assert_eq!(found, vec![(0.0, 5.0, 10.0), (0.0, 0.0, 20.0), (5.0, 0.0, 40.0)]);
        // Every point sits at 0.3 (or a little less) from its centre.
        assert!(c.energy < 70.0 * 0.3f64.powi(2) + 1e-9, "{}", c.energy);
    }

    #[test]
    fn deterministic_for_a_seed_and_energy_drops_with_k() {
        let (pts, w) = blobs();
        assert_eq!(kmeans(&pts, &w, 2, 3, 3), kmeans(&pts, &w, 2, 3, 3));
        let e: Vec<f64> = (1..=3).map(|k| kmeans(&pts, &w, k, 1, 4).unwrap().energy).collect();
        assert!(e[0] > e[1] && e[1] > e[2], "{e:?}");
    }

    #[test]
    fn zero_weights_and_too_few_points_are_none() {
        let pts = vec![[0.0, 0.0], [1.0, 1.0]];
        assert!(kmeans(&pts, &[0.0, 0.0], 1, 1, 1).is_none());
        assert!(kmeans(&pts, &[1.0, 0.0], 2, 1, 1).is_none());
        assert!(kmeans(&pts, &[1.0, f64::NAN], 1, 1, 1).is_none());
        let c = kmeans(&pts, &[1.0, 0.0], 1, 1, 1).unwrap();
        assert_eq!(c.centers, vec![[0.0, 0.0]]);
    }
}
