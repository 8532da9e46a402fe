//! Sensor model, the one definition the emulator and the loopback link
//! share: seeded Gaussian noise (xorshift64* + Box-Muller) and displacement
//! quantisation. Deterministic: the same seed gives the same sequence, bit
//! for bit.

/// xorshift64* pseudo-random generator (Vigna 2016): 64-bit state, period 2^64 - 1.
///
/// Not cryptographic; good enough for sensor noise and, above all, reproducible.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct XorShift64Star {
    state: u64,
}

/// splitmix64 step: spreads a small seed (1, 2, 3, ...) over all 64 bits.
const fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

impl XorShift64Star {
    /// A generator seeded with `seed` (any value, 0 included).
    #[must_use]
    pub const fn new(seed: u64) -> Self {
        let s = splitmix64(seed);
        // xorshift must never hold 0; splitmix64 maps exactly one seed to 0.
        Self {
            state: if s == 0 { 0x2545_F491_4F6C_DD1D } else { s },
        }
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.state;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.state = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in (0, 1] (never 0, so `ln` in Box-Muller stays finite).
    pub fn next_unit_open0(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

/// Standard normal samples by the Box-Muller transform (pairs; the second is kept).
#[derive(Debug, Clone, PartialEq)]
pub struct Gaussian {
    rng: XorShift64Star,
    spare: Option<f64>,
}

impl Gaussian {
    /// A generator seeded with `seed`.
    #[must_use]
    pub const fn new(seed: u64) -> Self {
        Self {
            rng: XorShift64Star::new(seed),
            spare: None,
        }
    }

    /// One N(0, 1) sample.
    pub fn sample(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let u1 = self.rng.next_unit_open0();
        let u2 = self.rng.next_unit_open0();
        let r = (-2.0 * u1.ln()).sqrt();
        let (sin, cos) = (core::f64::consts::TAU * u2).sin_cos();
        self.spare = Some(r * sin);
        r * cos
    }
}

/// Round `x` to the nearest multiple of `step`; `step <= 0` means no quantisation.
#[must_use]
pub fn quantize(x: f64, step: f64) -> f64 {
    if step > 0.0 {
        round_half_away(x / step) * step
    } else {
        x
    }
}

/// `x.round()` (half way rounds away from zero), bit for bit, by integer
/// conversion: on baseline x86-64 (no SSE4.1) `f64::round` is a library
/// call, and the sensor model quantises every sample.
#[inline]
#[must_use]
pub fn round_half_away(x: f64) -> f64 {
    // From 2^52 on every f64 is an integer; NaN and infinities round to
    // themselves.
    if x.is_nan() || x.abs() >= 4_503_599_627_370_496.0 {
        return x;
    }
    let t = (x as i64) as f64; // toward zero, exactly
    let d = x - t; // exact below 2^52, with the sign of x (or 0)
    // A select, not a branch: for noisy samples the half is a coin toss.
    let away = f64::from(u8::from(d.abs() >= 0.5));
    // round(-0.3) is -0.
    (t + away.copysign(x)).copysign(x)
}

/// What the emulated sensors add to the true state.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorModel {
    /// Displacement noise standard deviation [m].
    noise_x1_m: f64,
    /// Velocity noise standard deviation [m/s].
    noise_x2_mps: f64,
    /// Displacement quantisation step [m] (0 = none).
    quantization_x1_m: f64,
    gauss: Gaussian,
}

impl SensorModel {
    /// A sensor model; negative or non-finite settings are treated as 0 (the config
    /// validator already refuses them).
    #[must_use]
    pub fn new(noise_x1_m: f64, noise_x2_mps: f64, quantization_x1_m: f64, seed: u64) -> Self {
        let clean = |v: f64| if v.is_finite() && v > 0.0 { v } else { 0.0 };
        Self {
            noise_x1_m: clean(noise_x1_m),
            noise_x2_mps: clean(noise_x2_mps),
            quantization_x1_m: clean(quantization_x1_m),
            gauss: Gaussian::new(seed),
        }
    }

    /// The measured (x1 [m], x2 [m/s]) for the true (x1, x2).
    ///
    /// With zero noise no random number is drawn and the truth passes unchanged (except the
    /// quantisation), so a noiseless emulator is bit-exact against the plant crate.
    pub fn measure(&mut self, x1_m: f64, x2_mps: f64) -> (f64, f64) {
        let x1 = if self.noise_x1_m > 0.0 {
            x1_m + self.noise_x1_m * self.gauss.sample()
        } else {
            x1_m
        };
        let x2 = if self.noise_x2_mps > 0.0 {
            x2_mps + self.noise_x2_mps * self.gauss.sample()
        } else {
            x2_mps
        };
        (quantize(x1, self.quantization_x1_m), x2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_half_away_is_f64_round_bit_for_bit() {
        let mut edge = vec![
            0.0,
            -0.0,
            0.3,
            -0.3,
            0.5,
            -0.5,
            1.5,
            -1.5,
            2.5,
            -2.5,
            0.499_999_999_999_999_94,
            -0.499_999_999_999_999_94,
            4_503_599_627_370_495.5,
            -4_503_599_627_370_495.5,
            4_503_599_627_370_496.0,
            9.3e18,
            -9.3e18,
            1e300,
            f64::MIN_POSITIVE,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ];
        let mut g = XorShift64Star::new(5);
        for _ in 0..20_000 {
            let u = g.next_unit_open0();
            let scale = [1.0, 10.0, 1e3, 1e6, 1e12][(g.next_u64() % 5) as usize];
            edge.push((u - 0.5) * scale);
            // Halves and their neighbours.
            let h = ((g.next_u64() % 2001) as f64 - 1000.0) + 0.5;
            edge.extend([h, h.next_up(), h.next_down()]);
        }
        for x in edge {
            assert_eq!(round_half_away(x).to_bits(), x.round().to_bits(), "{x:e}");
        }
    }

    #[test]
    fn same_seed_same_sequence_and_zero_seed_works() {
        let mut a = XorShift64Star::new(7);
        let mut b = XorShift64Star::new(7);
        let mut c = XorShift64Star::new(8);
        let va: Vec<u64> = (0..100).map(|_| a.next_u64()).collect();
        let vb: Vec<u64> = (0..100).map(|_| b.next_u64()).collect();
        let vc: Vec<u64> = (0..100).map(|_| c.next_u64()).collect();
        assert_eq!(va, vb);
        assert_ne!(va, vc);
        let mut z = XorShift64Star::new(0);
        assert!((0..1000).map(|_| z.next_u64()).any(|x| x != 0));
    }

    #[test]
    fn uniform_is_in_open0_closed1() {
        let mut r = XorShift64Star::new(3);
        for _ in 0..100_000 {
            let u = r.next_unit_open0();
            assert!(u > 0.0 && u <= 1.0);
        }
    }

    #[test]
    fn gaussian_has_unit_moments() {
        let mut g = Gaussian::new(42);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| g.sample()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "variance {var}");
        assert!(xs.iter().all(|x| x.is_finite()));
        // about 0.27 % beyond 3 sigma
        let tail = xs.iter().filter(|x| x.abs() > 3.0).count() as f64 / n as f64;
        assert!((0.0015..0.004).contains(&tail), "tail {tail}");
    }

    #[test]
    fn quantisation_rounds_to_the_step() {
        assert_eq!(quantize(1.234e-3, 1e-4), (12.34f64).round() * 1e-4);
        assert_eq!(quantize(-0.26, 0.5), -0.5);
        assert_eq!(quantize(0.123, 0.0), 0.123);
        let q = quantize(0.0123456, 1e-6);
        assert!((q - 0.012346).abs() < 1e-15);
    }

    #[test]
    fn noiseless_sensor_is_the_truth() {
        let mut s = SensorModel::new(0.0, 0.0, 0.0, 1);
        assert_eq!(s.measure(1.25e-3, 9.9e-4), (1.25e-3, 9.9e-4));
    }

    #[test]
    fn noisy_sensor_has_the_configured_spread_and_is_reproducible() {
        let mut a = SensorModel::new(1e-6, 1e-5, 0.0, 5);
        let mut b = SensorModel::new(1e-6, 1e-5, 0.0, 5);
        let n = 50_000;
        let mut sum2 = (0.0, 0.0);
        for _ in 0..n {
            let m = a.measure(0.0, 0.0);
            assert_eq!(m, b.measure(0.0, 0.0));
            sum2.0 += m.0 * m.0;
            sum2.1 += m.1 * m.1;
        }
        let sd1 = (sum2.0 / n as f64).sqrt();
        let sd2 = (sum2.1 / n as f64).sqrt();
        assert!((sd1 / 1e-6 - 1.0).abs() < 0.03, "{sd1}");
        assert!((sd2 / 1e-5 - 1.0).abs() < 0.03, "{sd2}");
    }

    #[test]
    fn quantised_sensor_outputs_multiples_of_the_step() {
        let mut s = SensorModel::new(1e-6, 0.0, 1e-5, 9);
        for k in 0..1000 {
            let (x1, _) = s.measure(k as f64 * 3.3e-6, 0.0);
            let r = x1 / 1e-5;
            assert!((r - r.round()).abs() < 1e-9, "{x1}");
        }
    }
}
