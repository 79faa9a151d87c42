//! Token bucket with injected time: the link's bit budget.
//!
//! The bucket's state changes only when bits are spent: the tokens at any time are computed
//! from the last spend, so polling it more or less often (every simulator tick, or only when
//! a frame could go out) gives the same tokens to the last bit.

/// A bucket refilled at `rate_bit_s` up to `burst_bits`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TokenBucket {
    rate_bit_s: f64,
    burst_bits: f64,
    /// Tokens right after the last spend (or at the first refill).
    anchor_bits: f64,
    /// Time of the last spend (or of the first refill): the tokens grow from here.
    anchor_ns: Option<u64>,
    /// Latest time seen by `refill` (never goes back).
    last_ns: Option<u64>,
}

impl TokenBucket {
    /// A full bucket.
    pub fn new(rate_bit_s: f64, burst_bits: f64) -> Self {
        let rate_bit_s = if rate_bit_s.is_finite() { rate_bit_s.max(0.0) } else { 0.0 };
        let burst_bits = if burst_bits.is_finite() { burst_bits.max(0.0) } else { 0.0 };
        Self { rate_bit_s, burst_bits, anchor_bits: burst_bits, anchor_ns: None, last_ns: None }
    }

    /// Moves the bucket's time to `now_ns` (time going backwards earns nothing). The first call
    /// starts the clock.
    pub fn refill(&mut self, now_ns: u64) {
        self.anchor_ns.get_or_insert(now_ns);
        self.last_ns = Some(self.last_ns.map_or(now_ns, |l| l.max(now_ns)));
    }

    /// Bits available now (at the last refill).
    pub fn available_bits(&self) -> f64 {
        match (self.anchor_ns, self.last_ns) {
            (Some(anchor), Some(last)) if last > anchor => {
                let earned = (last - anchor) as f64 * 1e-9 * self.rate_bit_s;
                (self.anchor_bits + earned).min(self.burst_bits)
            }
            _ => self.anchor_bits,
        }
    }

    /// Time (ns) from the last refill until `bits` are available; `None` if never (more than
    /// the bucket holds, or a zero rate with too few tokens).
    pub fn time_until_ns(&self, bits: f64) -> Option<u64> {
        let available = self.available_bits();
        if bits <= available {
            return Some(0);
        }
        if bits > self.burst_bits || self.rate_bit_s <= 0.0 {
            return None;
        }
        Some(((bits - available) / self.rate_bit_s * 1e9).ceil() as u64)
    }

    /// Time of the last refill (ns), if any.
    pub fn last_refill_ns(&self) -> Option<u64> {
        self.last_ns
    }

    /// Spend `bits` if available.
    pub fn try_consume(&mut self, bits: f64) -> bool {
        let available = self.available_bits();
        if bits <= available {
            self.anchor_bits = available - bits;
            self.anchor_ns = self.last_ns.or(self.anchor_ns);
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_run_rate_is_the_configured_rate() {
        let mut b = TokenBucket::new(1000.0, 2000.0);
        let mut sent = 0.0;
        // try to send 100-bit units every 1 ms for 10 s, irregularly
        let mut t = 0u64;
        for k in 0..10_000u64 {
            t += 500_000 + (k % 3) * 500_000 / 2;
            b.refill(t);
            if b.try_consume(100.0) {
                sent += 100.0;
            }
        }
        let seconds = t as f64 * 1e-9;
        assert!((sent - (2000.0 + 1000.0 * seconds)).abs() <= 100.0, "{sent} bits in {seconds} s");
        b.refill(t - 1); // backwards: no refill, no panic
    }

    #[test]
    fn refills_without_a_spend_change_nothing() {
        // the same spends at the same times, with and without refills in between
        let spends = [(1_000_000u64, 1500.0), (3_700_000, 900.0), (9_100_000, 1999.0), (9_100_001, 1.0), (40_000_000, 700.0)];
        let (mut sparse, mut dense) = (TokenBucket::new(1000.0, 2000.0), TokenBucket::new(1000.0, 2000.0));
        sparse.refill(0);
        dense.refill(0);
        let mut t = 0;
        for &(at, bits) in &spends {
            while t + 333_333 < at {
                t += 333_333;
                dense.refill(t);
                assert!(dense.available_bits() <= 2000.0);
            }
            sparse.refill(at);
            dense.refill(at);
            t = at;
            assert_eq!(sparse.available_bits().to_bits(), dense.available_bits().to_bits());
            assert_eq!(sparse.try_consume(bits), dense.try_consume(bits));
            assert_eq!(sparse.time_until_ns(1800.0), dense.time_until_ns(1800.0));
        }
    }
}
