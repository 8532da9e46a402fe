//! Allocation-free latency statistics: a log-linear histogram with exact
//! count/min/max/sum, cheap enough to `record` every cycle.
//!
//! Layout (HDR-histogram style): values below 256 ns get one bucket per ns;
//! above that each power-of-two octave is split into 128 linear sub-buckets, so
//! a bucket is at most 1/128 (< 0.8 %) of its value wide. Octaves run up to
//! 2^30 ns (~1.07 s); larger values land in the last bucket and percentiles
//! that fall there report the exact maximum.

/// Linear sub-buckets per octave, as a power of two (128 → < 0.8 % resolution).
const SUB_BITS: u32 = 7;
const SUB_COUNT: usize = 1 << SUB_BITS;
/// Values are bucketed exactly up to here (one octave of 2 * SUB_COUNT).
const EXACT_LIMIT: u64 = 2 * SUB_COUNT as u64;
/// Highest octave is [2^(TOP_BIT), 2^(TOP_BIT+1)).
const TOP_BIT: u32 = 29;

/// Fixed-size latency histogram in nanoseconds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LatencyHistogram {
    /// Boxed so the ~24 KiB array lives on the heap (allocated once, at setup),
    /// not on an RT thread's stack or copied around by moves.
    buckets: Box<[u64; LatencyHistogram::BUCKETS]>,
    count: u64,
    sum: u64,
    min: u64,
    max: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistogram {
    /// Number of buckets (fixed at compile time).
    pub const BUCKETS: usize = (TOP_BIT - SUB_BITS + 2) as usize * SUB_COUNT;
    /// Largest value recorded with full resolution; above it only max is exact.
    pub const MAX_RESOLVED_NS: u64 = (1 << (TOP_BIT + 1)) - 1;

    /// An empty histogram (the only allocation this type makes).
    pub fn new() -> Self {
        Self {
            buckets: Box::new([0; Self::BUCKETS]),
            count: 0,
            sum: 0,
            min: u64::MAX,
            max: 0,
        }
    }

    /// Record one sample (O(1), no allocation).
    pub fn record(&mut self, ns: u64) {
        let i = bucket_index(ns.min(Self::MAX_RESOLVED_NS));
        self.buckets[i] = self.buckets[i].saturating_add(1);
        self.count += 1;
        self.sum = self.sum.saturating_add(ns);
        self.min = self.min.min(ns);
        self.max = self.max.max(ns);
    }

    /// Number of samples recorded.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Exact largest sample, 0 if empty.
    pub fn max(&self) -> u64 {
        self.max
    }

    /// Exact smallest sample, 0 if empty.
    pub fn min(&self) -> u64 {
        if self.count == 0 { 0 } else { self.min }
    }

    /// Exact mean of the samples, 0 if empty (sum saturates after ~584 years of ns).
    pub fn mean(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum as f64 / self.count as f64
        }
    }

    /// Value at percentile `p` in 0..=100 (e.g. 99.9), 0 if empty.
    ///
    /// Returns the upper edge of the bucket holding the sample of rank
    /// `ceil(p/100 * count)`, clamped to [min, max]: never below the true value
    /// and at most one bucket width (< 0.8 %) above it. p=0 gives min, p=100 max.
    pub fn percentile(&self, p: f64) -> u64 {
        if self.count == 0 {
            return 0;
        }
        let p = if p.is_nan() { 0.0 } else { p.clamp(0.0, 100.0) };
        let rank = ((p / 100.0) * self.count as f64).ceil() as u64;
        let rank = rank.clamp(1, self.count);
        let mut seen = 0u64;
        for (i, &n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= rank {
                if i == Self::BUCKETS - 1 {
                    // Overflow bucket: only the max is known exactly.
                    return self.max;
                }
                return bucket_upper(i).clamp(self.min(), self.max);
            }
        }
        self.max
    }

    /// Add another histogram's samples into this one (no allocation).
    pub fn merge(&mut self, other: &Self) {
        for (a, b) in self.buckets.iter_mut().zip(other.buckets.iter()) {
            *a = a.saturating_add(*b);
        }
        self.count += other.count;
        self.sum = self.sum.saturating_add(other.sum);
        self.min = self.min.min(other.min);
        self.max = self.max.max(other.max);
    }

    /// Forget all samples, keeping the allocation.
    pub fn reset(&mut self) {
        self.buckets.fill(0);
        self.count = 0;
        self.sum = 0;
        self.min = u64::MAX;
        self.max = 0;
    }
}

/// Cumulative counts of samples at or below each of `N` fixed bounds, with the
/// total count and sum: what a Prometheus histogram exports. Plain `Copy`
/// data (no heap), O(N) per sample, so the 1 kHz cycle can count every cycle
/// and hand the totals on inside its record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BucketCounts<const N: usize> {
    bounds: [u64; N],
    le: [u64; N],
    count: u64,
    sum: u64,
}

impl<const N: usize> BucketCounts<N> {
    /// No sample yet; `bounds` ascending [ns].
    pub const fn new(bounds: [u64; N]) -> Self {
        Self {
            bounds,
            le: [0; N],
            count: 0,
            sum: 0,
        }
    }

    /// Count one sample (no allocation).
    pub fn record(&mut self, ns: u64) {
        for (n, b) in self.le.iter_mut().zip(self.bounds.iter()) {
            *n += u64::from(ns <= *b);
        }
        self.count += 1;
        self.sum = self.sum.saturating_add(ns);
    }

    /// The bounds [ns].
    pub fn bounds(&self) -> &[u64; N] {
        &self.bounds
    }

    /// Samples at or below each bound (cumulative, as Prometheus' `le`).
    pub fn le(&self) -> &[u64; N] {
        &self.le
    }

    /// Every sample (the `+Inf` bucket).
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Sum of the samples [ns] (saturating).
    pub fn sum(&self) -> u64 {
        self.sum
    }
}

/// Bucket of a value `<= MAX_RESOLVED_NS`.
fn bucket_index(v: u64) -> usize {
    if v < EXACT_LIMIT {
        return v as usize;
    }
    // v in [2^msb, 2^(msb+1)) with msb >= SUB_BITS + 1; keep the top
    // SUB_BITS + 1 bits (a value in [128, 256)) and offset by octave.
    let msb = 63 - v.leading_zeros();
    let shift = msb - SUB_BITS;
    (shift as usize) * SUB_COUNT + (v >> shift) as usize
}

/// Largest value that maps to bucket `i` (inverse of `bucket_index`).
fn bucket_upper(i: usize) -> u64 {
    if (i as u64) < EXACT_LIMIT {
        return i as u64;
    }
    let shift = (i / SUB_COUNT - 1) as u32;
    let mantissa = (i - (shift as usize) * SUB_COUNT) as u64;
    ((mantissa + 1) << shift) - 1
}

#[cfg(test)]
mod tests {
    use super::*;

    struct XorShift(u64);
    impl XorShift {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
        /// Log-uniform in [lo, hi): latencies span decades.
        fn log_uniform(&mut self, lo: f64, hi: f64) -> u64 {
            let u = (self.next() >> 11) as f64 / (1u64 << 53) as f64;
            (lo.ln() + u * (hi.ln() - lo.ln())).exp() as u64
        }
    }

    #[test]
    fn bucket_mapping_is_monotone_and_inverse() {
        let mut prev = 0;
        for v in (0..5000).chain((5000..LatencyHistogram::MAX_RESOLVED_NS).step_by(9973)) {
            let i = bucket_index(v);
            assert!(i >= prev && i < LatencyHistogram::BUCKETS);
            assert!(bucket_upper(i) >= v);
            // Bucket width is within the resolution.
            assert!(bucket_upper(i) - v <= v / 128, "v={v}");
            if i > 0 {
                assert!(bucket_upper(i - 1) < v);
            }
            prev = i;
        }
        assert_eq!(
            bucket_index(LatencyHistogram::MAX_RESOLVED_NS),
            LatencyHistogram::BUCKETS - 1
        );
        assert_eq!(
            bucket_upper(LatencyHistogram::BUCKETS - 1),
            LatencyHistogram::MAX_RESOLVED_NS
        );
    }

    #[test]
    fn bucket_counts_are_cumulative() {
        let mut b = BucketCounts::new([10, 20, 50]);
        for v in [0, 10, 11, 20, 49, 51, 1_000_000] {
            b.record(v);
        }
        assert_eq!(b.le(), &[2, 4, 5]);
        assert_eq!(b.count(), 7);
        assert_eq!(b.sum(), 1_000_141);
    }

    #[test]
    fn empty_histogram() {
        let h = LatencyHistogram::new();
        assert_eq!(
            (h.count(), h.min(), h.max(), h.percentile(50.0)),
            (0, 0, 0, 0)
        );
        assert_eq!(h.mean(), 0.0);
    }

    #[test]
    fn percentiles_match_sorted_vector() {
        let mut rng = XorShift(42);
        let mut h = LatencyHistogram::new();
        let mut v: Vec<u64> = (0..100_000).map(|_| rng.log_uniform(50.0, 1e9)).collect();
        for &x in &v {
            h.record(x);
        }
        v.sort_unstable();
        assert_eq!(h.count(), v.len() as u64);
        assert_eq!(h.min(), v[0]);
        assert_eq!(h.max(), *v.last().unwrap());
        let exact_mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        assert!((h.mean() - exact_mean).abs() < 1e-6 * exact_mean);
        for p in [
            0.0, 0.1, 1.0, 10.0, 25.0, 50.0, 75.0, 90.0, 99.0, 99.9, 99.99, 100.0,
        ] {
            let rank = ((p / 100.0 * v.len() as f64).ceil() as usize).max(1);
            let exact = v[rank - 1];
            let got = h.percentile(p);
            assert!(
                got >= exact && got - exact <= exact / 100,
                "p{p}: got {got}, exact {exact}"
            );
        }
        assert_eq!(h.percentile(0.0), v[0]);
        assert_eq!(h.percentile(100.0), *v.last().unwrap());
        assert_eq!(h.percentile(f64::NAN), v[0]);
    }

    #[test]
    fn values_beyond_range_keep_exact_max() {
        let mut h = LatencyHistogram::new();
        h.record(1_000);
        h.record(5_000_000_000);
        assert_eq!(h.max(), 5_000_000_000);
        assert_eq!(h.percentile(100.0), 5_000_000_000);
        // Within one bucket (upper edge) of the true value.
        assert!((1_000..=1_007).contains(&h.percentile(50.0)));
    }

    #[test]
    fn merge_and_reset() {
        let mut rng = XorShift(7);
        let mut a = LatencyHistogram::new();
        let mut b = LatencyHistogram::new();
        let mut both = LatencyHistogram::new();
        for i in 0..10_000 {
            let x = rng.log_uniform(100.0, 1e7);
            if i % 3 == 0 {
                a.record(x)
            } else {
                b.record(x)
            }
            both.record(x);
        }
        a.merge(&b);
        assert_eq!(a, both);
        a.merge(&LatencyHistogram::new());
        assert_eq!(a, both);
        a.reset();
        assert_eq!(a, LatencyHistogram::new());
    }
}
