//! An exact k-nearest-neighbour kd-tree over f32 points (squared L2), the
//! nearest-neighbour fallback of the k-coherence search and the builder of
//! the k-coherence sets. Ties are broken by point index, so results never
//! depend on the build or the query order.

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
    /// sorted by (squared distance, index).
    pub fn nearest(&self, q: &[f32], k: usize, keep: impl Fn(u32) -> bool) -> Vec<(f32, u32)> {
        let mut best = Best::new(k.max(1));
        if !self.nodes.is_empty() {
            self.search(0, q, &mut best, &keep);
        }
        best.items
    }

    fn search(&self, node: usize, q: &[f32], best: &mut Best, keep: &impl Fn(u32) -> bool) {
        match self.nodes[node] {
            Node::Leaf { start, end } => {
                for p in start..end {
                    let i = self.order[p];
                    if !keep(i) {
                        continue;
                    }
                    let pt = &self.points[p * self.dim..(p + 1) * self.dim];
                    let d: f32 = pt.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum();
                    best.push(d, i);
                }
            }
            Node::Split { dim, value, left, right } => {
                let diff = q[dim] - value;
                let (near, far) = if diff < 0.0 { (left, right) } else { (right, left) };
                self.search(near, q, best, keep);
                // Points equal to the split value may sit on either side: visit on ties.
                if diff * diff <= best.worst() {
                    self.search(far, q, best, keep);
                }
            }
        }
    }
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
}
