//! Token bucket with injected time: the link's bit budget.

/// A bucket refilled at `rate_bit_s` up to `burst_bits`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TokenBucket {
    rate_bit_s: f64,
    burst_bits: f64,
    tokens_bits: f64,
    last_ns: Option<u64>,
}

impl TokenBucket {
    /// A full bucket.
    pub fn new(rate_bit_s: f64, burst_bits: f64) -> Self {
        let rate_bit_s = if rate_bit_s.is_finite() { rate_bit_s.max(0.0) } else { 0.0 };
        let burst_bits = if burst_bits.is_finite() { burst_bits.max(0.0) } else { 0.0 };
        Self { rate_bit_s, burst_bits, tokens_bits: burst_bits, last_ns: None }
    }

    /// Add the tokens earned since the last call (time going backwards earns nothing).
    pub fn refill(&mut self, now_ns: u64) {
        if let Some(last) = self.last_ns {
            if now_ns > last {
                let dt = (now_ns - last) as f64 * 1e-9;
                self.tokens_bits = (self.tokens_bits + dt * self.rate_bit_s).min(self.burst_bits);
            }
        }
        self.last_ns = Some(self.last_ns.map_or(now_ns, |l| l.max(now_ns)));
    }

    /// Bits available now.
    pub fn available_bits(&self) -> f64 {
        self.tokens_bits
    }

    /// Time (ns) from the last refill until `bits` are available; `None` if never (more than
    /// the bucket holds, or a zero rate with too few tokens).
    pub fn time_until_ns(&self, bits: f64) -> Option<u64> {
        if bits <= self.tokens_bits {
            return Some(0);
        }
        if bits > self.burst_bits || self.rate_bit_s <= 0.0 {
            return None;
        }
        Some(((bits - self.tokens_bits) / self.rate_bit_s * 1e9).ceil() as u64)
    }

    /// Time of the last refill (ns), if any.
    pub fn last_refill_ns(&self) -> Option<u64> {
        self.last_ns
    }

    /// Spend `bits` if available.
    pub fn try_consume(&mut self, bits: f64) -> bool {
        if bits <= self.tokens_bits {
            self.tokens_bits -= bits;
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
}
