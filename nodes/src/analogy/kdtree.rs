//! An exact k-nearest-neighbour kd-tree over f32 points (squared L2), the
//! nearest-neighbour fallback of the k-coherence search and the builder of
//! the k-coherence sets. Ties are broken by point index, so results never
//! depend on the build or the query order. Queries run best bin first (Beis
//! and Lowe): leaves in order of their lower distance bound, optionally
//! stopping after a budget of leaves, which makes high-dimensional queries
//! approximate but fast; without a budget the answer is exact.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

const LEAF: usize = 8;

#[derive(Clone, Debug)]
enum Node {
    Leaf { start: usize, end: usize },
    Split { dim: usize, value: f32, left: usize, right: usize },
}

#[derive(Clone, Debug)]
pub struct KdTree {
    dim: usize,
    /// Points permuted into tree order, `order.len() x dim`.
    points: Vec<f32>,
    /// Original index of each permuted point.
    order: Vec<u32>,
    nodes: Vec<Node>,
}

/// The k best (distance squared, index) pairs, kept sorted.
pub struct Best {
    k: usize,
    pub items: Vec<(f32, u32)>,
}

impl Best {
    pub fn new(k: usize) -> Self {
        Self { k, items: Vec::with_capacity(k + 1) }
    }
    fn worst(&self) -> f32 {
        if self.items.len() < self.k {
            f32::INFINITY
        } else {
            self.items[self.k - 1].0
        }
    }
    fn push(&mut self, d: f32, i: u32) {
        if self.items.len() == self.k && (d, i) >= self.items[self.k - 1] {
            return;
        }
        let pos = self.items.partition_point(|&e| e < (d, i));
        self.items.insert(pos, (d, i));
        self.items.truncate(self.k);
    }
}

impl KdTree {
    /// `points.len()` must be a multiple of `dim`.
    pub fn build(points: &[f32], dim: usize) -> Self {
        assert!(dim > 0 && points.len().is_multiple_of(dim), "kd-tree point layout");
        let n = points.len() / dim;
        let mut idx: Vec<u32> = (0..n as u32).collect();
        let mut nodes = Vec::new();
        Self::build_rec(points, dim, &mut idx, 0, &mut nodes);
        let mut perm = Vec::with_capacity(points.len());
        for &i in &idx {
            perm.extend_from_slice(&points[i as usize * dim..(i as usize + 1) * dim]);
        }
        Self { dim, points: perm, order: idx, nodes }
    }

    fn build_rec(points: &[f32], dim: usize, idx: &mut [u32], offset: usize, nodes: &mut Vec<Node>) -> usize {
        let me = nodes.len();
        if idx.len() <= LEAF {
            nodes.push(Node::Leaf { start: offset, end: offset + idx.len() });
            return me;
        }
        // Dimension of largest spread.
        let mut best = (0, -1.0f32);
        for d in 0..dim {
            let (lo, hi) = idx.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &i| {
                let v = points[i as usize * dim + d];
                (lo.min(v), hi.max(v))
            });
            if hi - lo > best.1 {
                best = (d, hi - lo);
            }
        }
        let d = best.0;
        let mid = idx.len() / 2;
        let key = |i: &u32| (points[*i as usize * dim + d], *i);
        idx.select_nth_unstable_by(mid, |a, b| key(a).partial_cmp(&key(b)).unwrap());
        let value = points[idx[mid] as usize * dim + d];
        nodes.push(Node::Leaf { start: 0, end: 0 });
        let (l, r) = idx.split_at_mut(mid);
        let left = Self::build_rec(points, dim, l, offset, nodes);
        let right = Self::build_rec(points, dim, r, offset + mid, nodes);
        nodes[me] = Node::Split { dim: d, value, left, right };
        me
    }

    /// The `k` nearest points to `q` for which `keep(index)` holds,
    /// sorted by (squared distance, index). Exact.
    pub fn nearest(&self, q: &[f32], k: usize, keep: impl Fn(u32) -> bool) -> Vec<(f32, u32)> {
        self.nearest_within(q, k, usize::MAX, keep)
    }

    /// Like [`Self::nearest`], but visits at most `max_leaves` leaves (of
    /// at most 8 points each), nearest bins first: approximate, deterministic.
    pub fn nearest_within(
        &self,
        q: &[f32],
        k: usize,
        max_leaves: usize,
        keep: impl Fn(u32) -> bool,
    ) -> Vec<(f32, u32)> {
        let mut best = Best::new(k.max(1));
        if self.nodes.is_empty() {
            return best.items;
        }
        // Min-heap of (lower bound, node); non-negative f32 order like their bits.
        let mut heap = BinaryHeap::new();
        heap.push(Reverse((0u32, 0usize)));
        let mut leaves = 0;
        while let Some(Reverse((bound, node))) = heap.pop() {
            if f32::from_bits(bound) > best.worst() || leaves >= max_leaves {
                break;
            }
            let mut n = node;
            loop {
                match self.nodes[n] {
                    Node::Leaf { start, end } => {
                        for p in start..end {
                            let i = self.order[p];
                            if keep(i) {
                                best.push(sq_dist(&self.points[p * self.dim..(p + 1) * self.dim], q), i);
                            }
                        }
                        leaves += 1;
                        break;
                    }
                    Node::Split { dim, value, left, right } => {
                        let diff = q[dim] - value;
                        let (near, far) = if diff < 0.0 { (left, right) } else { (right, left) };
                        // Points equal to the split value may sit on either side: `<=` visits on ties.
                        let b = f32::from_bits(bound).max(diff * diff);
                        if b <= best.worst() {
                            heap.push(Reverse((b.to_bits(), far)));
                        }
                        n = near;
                    }
                }
            }
        }
        best.items
    }
}

/// Squared distance, in eight independent lanes so it vectorizes.
#[inline]
pub fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ac.remainder().iter().zip(bc.remainder()).map(|(x, y)| (x - y) * (x - y)).sum();
    for (x, y) in ac.zip(bc) {
        for ((l, a), b) in lanes.iter_mut().zip(x).zip(y) {
            *l += (a - b) * (a - b);
        }
    }
    lanes.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn kd_tree_finds_the_same_neighbours_as_brute_force() {
        let mut rng = Rng::new(3);
        let dim = 5;
        // Quantised values create many exact ties.
        let pts: Vec<f32> = (0..3000 * dim).map(|_| (rng.below(7) as f32) * 0.5).collect();
        let tree = KdTree::build(&pts, dim);
        for t in 0..50 {
            let q: Vec<f32> = (0..dim).map(|_| rng.f64() as f32 * 3.0).collect();
            let got = tree.nearest(&q, 6, |i| i % 5 != t % 5);
            let mut all: Vec<(f32, u32)> = (0..3000u32)
                .filter(|i| i % 5 != t % 5)
                .map(|i| {
                    let p = &pts[i as usize * dim..(i as usize + 1) * dim];
                    (p.iter().zip(&q).map(|(a, b)| (a - b) * (a - b)).sum(), i)
                })
                .collect();
            all.sort_by(|a, b| a.partial_cmp(b).unwrap());
            assert_eq!(got, all[..6].to_vec());
        }
    }

    #[test]
    fn a_leaf_budget_gives_true_distances_in_order_and_near_neighbours() {
        let mut rng = Rng::new(8);
        let dim = 12;
        let n = 4000;
        let pts: Vec<f32> = (0..n * dim).map(|_| rng.normal() as f32).collect();
        let tree = KdTree::build(&pts, dim);
        let dist = |i: u32, q: &[f32]| sq_dist(&pts[i as usize * dim..(i as usize + 1) * dim], q);
        let mut good = 0;
        for _ in 0..100 {
            let q: Vec<f32> = (0..dim).map(|_| rng.normal() as f32).collect();
            let got = tree.nearest_within(&q, 4, 32, |_| true);
            assert_eq!(got.len(), 4);
            assert!(got.windows(2).all(|w| w[0] < w[1]));
            assert!(got.iter().all(|&(d, i)| d == dist(i, &q)));
            // Unbounded is exact; 32 leaves (256 of 4000 points) mostly find one of the true 10 nearest.
            let exact = tree.nearest_within(&q, 10, usize::MAX, |_| true);
            assert_eq!(exact[..4], tree.nearest(&q, 4, |_| true)[..]);
            good += (got[0].0 <= exact[9].0) as usize;
        }
        assert!(good >= 80, "{good} of 100 approximate queries found one of the 10 nearest");
    }
}
