//! A route: vertices visited in order (optionally as a cycle), advanced as the vehicle reaches
//! them, and the sliding window of waypoints toward them that both baselines publish.

/// Euclidean distance in 3-D (m).
pub fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Horizontal (x, y) distance (m).
pub fn horizontal_distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Vertices visited in order; `next` is the first not yet reached.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    vertices: Vec<[f64; 3]>,
    cyclic: bool,
    next: usize,
    reached: u64,
}

impl Route {
    /// A route through `vertices`; a cyclic one starts over after its last vertex.
    pub fn new(vertices: Vec<[f64; 3]>, cyclic: bool) -> Self {
        Self { vertices, cyclic, next: 0, reached: 0 }
    }

    /// The vertices.
    pub fn vertices(&self) -> &[[f64; 3]] {
        &self.vertices
    }

    /// Index of the next vertex to reach (equal to the length when a non-cyclic route is done).
    pub fn next_index(&self) -> usize {
        self.next
    }

    /// Vertices reached so far (a cyclic route counts on past its length).
    pub fn reached_count(&self) -> u64 {
        self.reached
    }

    /// Whether a non-cyclic route has been completed (a cyclic one never is; an empty one is).
    pub fn finished(&self) -> bool {
        self.vertices.is_empty() || (!self.cyclic && self.next >= self.vertices.len())
    }

    /// Marks every vertex reached that lies within `acceptance_radius_m` of `position`, in
    /// order (a vertex counts only once the previous one has); returns how many were reached.
    /// At most one lap of a cyclic route per call, so a route shorter than the radius cannot spin.
    pub fn advance(&mut self, position: [f64; 3], acceptance_radius_m: f64) -> usize {
        let mut count = 0;
        while !self.finished() && count < self.vertices.len() {
            let index = self.next % self.vertices.len();
            let Some(&vertex) = self.vertices.get(index) else { break };
            if distance(vertex, position) > acceptance_radius_m {
                break;
            }
            count += 1;
            self.reached += 1;
            self.next = if self.cyclic { (index + 1) % self.vertices.len() } else { self.next + 1 };
        }
        count
    }

    /// The next `count` waypoints from `position` toward the remaining vertices: each leg longer
    /// than `spacing_m` is cut into equal pieces no longer than it (so the trajectory through
    /// them keeps to the straight legs), each vertex itself is a waypoint. Fewer than `count`
    /// when a non-cyclic route ends first.
    pub fn window(&self, position: [f64; 3], spacing_m: f64, count: usize) -> Vec<[f64; 3]> {
        let mut out = Vec::with_capacity(count);
        if self.vertices.is_empty() || count == 0 {
            return out;
        }
        let spacing = if spacing_m.is_finite() && spacing_m > 0.0 { spacing_m } else { f64::INFINITY };
        let mut from = position;
        // a cyclic route is walked at most once round per window
        for index in (self.next..).take(self.vertices.len()) {
            if out.len() >= count || (!self.cyclic && index >= self.vertices.len()) {
                break;
            }
            let Some(&to) = self.vertices.get(index % self.vertices.len()) else { break };
            let length = distance(from, to);
            if length <= 1e-9 {
                // already there: the vertex is not a waypoint to fly to
                from = to;
                continue;
            }
            let pieces = if length.is_finite() { (length / spacing).ceil().max(1.0) as usize } else { 1 };
            for piece in 1..=pieces {
                if out.len() >= count {
                    break;
                }
                let f = piece as f64 / pieces as f64;
                out.push([from[0] + f * (to[0] - from[0]), from[1] + f * (to[1] - from[1]), from[2] + f * (to[2] - from[2])]);
            }
            from = to;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn advance_counts_reached_vertices_in_order() {
        let mut r = Route::new(vec![[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 10.0, 0.0]], false);
        assert_eq!(r.advance([5.0, 0.0, 0.0], 1.0), 0);
        assert_eq!(r.advance([0.5, 0.0, 0.0], 1.0), 1);
        // the third vertex is not reached before the second
        assert_eq!(r.advance([10.0, 10.0, 0.0], 1.0), 0);
        assert_eq!(r.advance([10.0, 0.5, 0.0], 1.0), 1);
        assert_eq!(r.advance([10.0, 10.0, 0.0], 1.0), 1);
        assert!(r.finished());
        assert!(r.window([0.0; 3], 1.0, 5).is_empty());
    }

    #[test]
    fn cyclic_route_wraps_and_cannot_spin() {
        let mut r = Route::new(vec![[0.0; 3], [0.1, 0.0, 0.0]], true);
        assert_eq!(r.advance([0.0; 3], 1.0), 2);
        assert_eq!(r.reached_count(), 2);
        assert_eq!(r.next_index(), 0);
        assert!(!r.finished());
    }

    #[test]
    fn window_cuts_legs_and_keeps_vertices() {
        let r = Route::new(vec![[10.0, 0.0, 2.0], [10.0, 3.0, 2.0]], true);
        let w = r.window([0.0, 0.0, 2.0], 4.0, 8);
        // 10 m in 3 pieces, then 3 m in 1; one lap of the cycle at most
        assert_eq!(w.len(), 4);
        assert!((w[0][0] - 10.0 / 3.0).abs() < 1e-12);
        assert_eq!(w[2], [10.0, 0.0, 2.0]);
        assert_eq!(w[3], [10.0, 3.0, 2.0]);
        for pair in w.windows(2) {
            assert!(distance(pair[0], pair[1]) <= 4.0 + 1e-12);
        }
        assert_eq!(r.window([0.0, 0.0, 2.0], 4.0, 2).len(), 2);
    }
}
