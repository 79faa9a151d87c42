//! Replay protection: a per-sender sliding window over monotonic frame counters (RFC 4303
//! §3.4.3 style, 64-bit bitmap).

/// Largest supported window (bits of the bitmap).
pub const MAX_WINDOW: u32 = 64;

/// One sender's window: the highest counter accepted and which of the `window` below it were.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReplayWindow {
    highest: u64,
    /// bit i set ⇔ counter `highest − i` was accepted
    seen: u64,
    window: u32,
}

impl ReplayWindow {
    /// A window starting at `first` (accepted), of `window` counters (1..=64).
    pub fn new(first: u64, window: u32) -> Self {
        Self { highest: first, seen: 1, window: window.clamp(1, MAX_WINDOW) }
    }

    /// Would `counter` be accepted?
    pub fn check(&self, counter: u64) -> bool {
        if counter > self.highest {
            return true;
        }
        let behind = self.highest - counter;
        behind < u64::from(self.window) && self.seen & (1u64 << behind) == 0
    }

    /// Record `counter` as accepted (call only after `check` and authentication).
    pub fn accept(&mut self, counter: u64) {
        if counter > self.highest {
            let shift = counter - self.highest;
            self.seen = if shift >= 64 { 0 } else { self.seen << shift };
            self.seen |= 1;
            self.highest = counter;
        } else {
            let behind = self.highest - counter;
            if behind < 64 {
                self.seen |= 1u64 << behind;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::HashSet;

    #[test]
    fn window_semantics() {
        let mut w = ReplayWindow::new(100, 8);
        assert!(!w.check(100));
        assert!(w.check(99) && w.check(93) && !w.check(92));
        w.accept(95);
        assert!(!w.check(95));
        w.accept(200);
        assert!(!w.check(100) && w.check(199) && !w.check(192));
    }

    proptest! {
        /// Reference model: accept iff never accepted before and within `window` of the max so far.
        #[test]
        fn matches_a_set_model(counters in proptest::collection::vec(0u64..300, 1..200), window in 1u32..=64) {
            let mut w = ReplayWindow::new(counters[0], window);
            let mut accepted: HashSet<u64> = [counters[0]].into();
            let mut highest = counters[0];
            for &c in &counters[1..] {
                let model = !accepted.contains(&c) && (c > highest || highest - c < u64::from(window));
                prop_assert_eq!(w.check(c), model);
                if model {
                    w.accept(c);
                    accepted.insert(c);
                    highest = highest.max(c);
                }
            }
        }
    }
}
