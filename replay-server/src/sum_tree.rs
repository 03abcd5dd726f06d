//! A sum tree over item priorities: O(log n) update and proportional
//! sampling (Schaul et al., 2016).

/// Binary tree whose leaves hold priorities and whose inner nodes hold the
/// sum of their children. Leaf `i` is item slot `i`; priority 0 means "not
/// sampleable".
#[derive(Debug, Clone)]
pub struct SumTree {
    leaves: usize,
    capacity: usize,
    nodes: Vec<f64>,
    nonzero: usize,
}

impl SumTree {
    /// A tree of `capacity` leaves, all zero.
    pub fn new(capacity: usize) -> Self {
        let leaves = capacity.max(1).next_power_of_two();
        Self {
            leaves,
            capacity,
            nodes: vec![0.0; 2 * leaves],
            nonzero: 0,
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Leaves with a positive priority.
    pub fn nonzero(&self) -> usize {
        self.nonzero
    }

    /// Sum of all priorities.
    pub fn total(&self) -> f64 {
        self.nodes[1]
    }

    /// Priority of leaf `i`.
    pub fn get(&self, i: usize) -> f64 {
        self.nodes[self.leaves + i]
    }

    /// Sets leaf `i` to `priority` (negative or NaN are stored as 0).
    pub fn set(&mut self, i: usize, priority: f64) {
        assert!(i < self.capacity, "leaf {i} out of {}", self.capacity);
        let p = if priority.is_finite() && priority > 0.0 {
            priority
        } else {
            0.0
        };
        let mut n = self.leaves + i;
        let old = self.nodes[n];
        match (old > 0.0, p > 0.0) {
            (false, true) => self.nonzero += 1,
            (true, false) => self.nonzero -= 1,
            _ => {}
        }
        self.nodes[n] = p;
        // Recompute sums from the children rather than adding deltas, so
        // rounding errors do not accumulate over millions of updates.
        while n > 1 {
            n /= 2;
            self.nodes[n] = self.nodes[2 * n] + self.nodes[2 * n + 1];
        }
    }

    /// The leaf where the prefix sum of priorities first exceeds `mass`
    /// (`0 <= mass < total`). Never returns a zero-priority leaf while the
    /// total is positive. `None` when the tree is empty.
    pub fn find(&self, mass: f64) -> Option<usize> {
        if self.total() <= 0.0 {
            return None;
        }
        let mut u = mass.clamp(0.0, self.total());
        let mut n = 1;
        while n < self.leaves {
            let left = 2 * n;
            let (l, r) = (self.nodes[left], self.nodes[left + 1]);
            if (u < l && l > 0.0) || r <= 0.0 {
                n = left;
            } else {
                u -= l;
                n = left + 1;
            }
        }
        Some(n - self.leaves)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn sums_and_updates() {
        let mut t = SumTree::new(5);
        for (i, p) in [1.0, 2.0, 3.0, 4.0, 5.0].iter().enumerate() {
            t.set(i, *p);
        }
        assert_eq!(t.total(), 15.0);
        assert_eq!(t.nonzero(), 5);
        t.set(2, 0.0);
        assert_eq!(t.total(), 12.0);
        assert_eq!(t.nonzero(), 4);
        t.set(4, 1.0);
        assert_eq!(t.total(), 8.0);
        assert_eq!(t.find(0.5), Some(0));
        assert_eq!(t.find(1.0), Some(1));
        assert_eq!(t.find(2.99), Some(1));
        // leaf 2 is zero: mass 3.0 falls on leaf 3
        assert_eq!(t.find(3.0), Some(3));
        assert_eq!(t.find(7.99), Some(4));
        assert_eq!(
            t.find(100.0),
            Some(4),
            "mass past the end clamps to a nonzero leaf"
        );
        t.set(1, f64::NAN);
        assert_eq!(t.get(1), 0.0);
    }

    #[test]
    fn empty_tree_samples_nothing() {
        let t = SumTree::new(8);
        assert_eq!(t.find(0.0), None);
    }

    #[test]
    fn sampling_frequencies_follow_priorities() {
        let priorities = [1.0, 0.0, 2.0, 5.0, 0.5, 1.5];
        let mut t = SumTree::new(priorities.len());
        for (i, p) in priorities.iter().enumerate() {
            t.set(i, *p);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let n = 200_000;
        let mut counts = [0usize; 6];
        for _ in 0..n {
            let u = rng.random::<f64>() * t.total();
            counts[t.find(u).unwrap()] += 1;
        }
        let total: f64 = priorities.iter().sum();
        for (i, p) in priorities.iter().enumerate() {
            let expected = p / total;
            let got = counts[i] as f64 / n as f64;
            assert!(
                (got - expected).abs() < 0.01,
                "leaf {i}: expected {expected:.4}, got {got:.4}"
            );
        }
        assert_eq!(counts[1], 0, "a zero-priority leaf is never drawn");
    }
}
