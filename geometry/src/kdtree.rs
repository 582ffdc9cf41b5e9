//! A static 3-D k-d tree for k-nearest-neighbour queries.
//!
//! Built once per point set (median split on the widest axis, O(n log n)),
//! queried many times (O(log n + k) expected per query for surface-like
//! point sets). Nodes are stored implicitly in a permuted index array, so the
//! tree costs one `u32` per point beyond the points themselves.

use nalgebra::Point3;

/// Leaves hold at most this many points; below it a linear scan beats
/// descending further.
const LEAF_SIZE: usize = 8;

/// A k-d tree over borrowed points.
pub struct KdTree<'a> {
    points: &'a [Point3<f64>],
    /// Point indices, permuted so every node's points are contiguous.
    order: Vec<u32>,
    nodes: Vec<Node>,
}

#[derive(Clone, Copy)]
enum Node {
    Leaf {
        start: u32,
        end: u32,
    },
    Split {
        axis: u8,
        value: f64,
        left: u32,
        right: u32,
    },
}

impl<'a> KdTree<'a> {
    /// Builds the tree. O(n log n) time, O(n) memory.
    pub fn build(points: &'a [Point3<f64>]) -> Self {
        let mut order: Vec<u32> = (0..points.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * points.len() / LEAF_SIZE + 1);
        if !points.is_empty() {
            build_node(points, &mut order, 0, &mut nodes);
        }
        Self {
            points,
            order,
            nodes,
        }
    }

    /// The points the tree was built over.
    pub fn points(&self) -> &'a [Point3<f64>] {
        self.points
    }

    /// Writes the indices of the `k` points nearest to `query` (including a
    /// point equal to it) into `out`, nearest first, with their squared
    /// distances. Fewer when the tree has fewer points.
    pub fn knn_into(&self, query: &Point3<f64>, k: usize, out: &mut Vec<(f64, u32)>) {
        out.clear();
        if self.nodes.is_empty() || k == 0 {
            return;
        }
        self.search(0, query, k, out);
    }

    fn search(&self, node: usize, q: &Point3<f64>, k: usize, best: &mut Vec<(f64, u32)>) {
        match self.nodes[node] {
            Node::Leaf { start, end } => {
                for &idx in &self.order[start as usize..end as usize] {
                    let d2 = (self.points[idx as usize] - q).norm_squared();
                    if best.len() < k {
                        insert_sorted(best, (d2, idx));
                    } else if d2 < best[k - 1].0 {
                        best.truncate(k - 1);
                        insert_sorted(best, (d2, idx));
                    }
                }
            }
            Node::Split {
                axis,
                value,
                left,
                right,
            } => {
                let diff = q[axis as usize] - value;
                let (near, far) = if diff < 0.0 {
                    (left, right)
                } else {
                    (right, left)
                };
                self.search(near as usize, q, k, best);
                if best.len() < k || diff * diff < best[best.len() - 1].0 {
                    self.search(far as usize, q, k, best);
                }
            }
        }
    }
}

/// Insertion into a short sorted list; a hand loop, because `Vec::insert`'s
/// memmove call dominated queries with k ≈ 16.
fn insert_sorted(best: &mut Vec<(f64, u32)>, item: (f64, u32)) {
    best.push(item);
    let mut i = best.len() - 1;
    while i > 0 && best[i - 1].0 > item.0 {
        best[i] = best[i - 1];
        i -= 1;
    }
    best[i] = item;
}

fn build_node(
    points: &[Point3<f64>],
    order: &mut [u32],
    offset: u32,
    nodes: &mut Vec<Node>,
) -> u32 {
    let me = nodes.len() as u32;
    if order.len() <= LEAF_SIZE {
        nodes.push(Node::Leaf {
            start: offset,
            end: offset + order.len() as u32,
        });
        return me;
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &i in order.iter() {
        let p = &points[i as usize];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let axis = (0..3)
        .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
        .unwrap_or(0);
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&a, &b| {
        points[a as usize][axis].total_cmp(&points[b as usize][axis])
    });
    let value = points[order[mid] as usize][axis];
    nodes.push(Node::Leaf { start: 0, end: 0 });
    let (left_half, right_half) = order.split_at_mut(mid);
    let left = build_node(points, left_half, offset, nodes);
    let right = build_node(points, right_half, offset + mid as u32, nodes);
    nodes[me as usize] = Node::Split {
        axis: axis as u8,
        value,
        left,
        right,
    };
    me
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn knn_equals_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let pts: Vec<Point3<f64>> = (0..2000)
            .map(|_| Point3::new(rng.random(), rng.random(), rng.random::<f64>() * 0.1))
            .collect();
        let tree = KdTree::build(&pts);
        let mut out = Vec::new();
        for _ in 0..50 {
            let q = Point3::new(rng.random(), rng.random(), rng.random::<f64>() * 0.1);
            tree.knn_into(&q, 12, &mut out);
            let mut brute: Vec<(f64, u32)> = pts
                .iter()
                .enumerate()
                .map(|(i, p)| ((p - q).norm_squared(), i as u32))
                .collect();
            brute.sort_by(|a, b| a.0.total_cmp(&b.0));
            let got: Vec<f64> = out.iter().map(|x| x.0).collect();
            let want: Vec<f64> = brute[..12].iter().map(|x| x.0).collect();
            assert_eq!(got, want);
        }
    }

    #[test]
    fn small_sets_return_all_points() {
        let pts = vec![Point3::new(0.0, 0.0, 0.0), Point3::new(1.0, 0.0, 0.0)];
        let tree = KdTree::build(&pts);
        let mut out = Vec::new();
        tree.knn_into(&Point3::origin(), 5, &mut out);
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].1, 0);
    }
}
