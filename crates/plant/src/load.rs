//! The earth-pressure load F(t) acting against the advance: a base value,
//! sudden steps, linear ramps and a seeded random walk, evaluated from t
//! alone (pure, deterministic, no state, no allocation).
//!
//! The random walk is built by the Levy (Brownian-bridge) construction on
//! a dyadic tree of knots `WALK_KNOT_S` apart: the value at a knot is found
//! by one descent from the root, each node's split drawn from a hash of
//! (seed, level, index). Any t gives the same value however it is reached,
//! so a plant integrated at 20 us and one at 1 ms see the same ground.

/// Largest number of steps and of ramps a profile holds.
pub const MAX_LOAD_EVENTS: usize = 16;
/// Spacing of the random-walk knots [s]; the walk is linear in between.
pub const WALK_KNOT_S: f64 = 0.05;
/// Depth of the random-walk tree: 2^24 knots = 9.7 days per root block.
const WALK_LEVELS: u32 = 24;

/// A sudden change of the load by `delta_n` [N] at `t_s` [s].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LoadStep {
    /// Time of the change [s].
    pub t_s: f64,
    /// Change of F [N] (positive: harder ground).
    pub delta_n: f64,
}

/// A linear change of the load by `delta_n` [N] over `duration_s` from `t_s`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LoadRamp {
    /// Start of the ramp [s].
    pub t_s: f64,
    /// Length of the ramp [s] (> 0).
    pub duration_s: f64,
    /// Total change of F over the ramp [N].
    pub delta_n: f64,
}

/// Why a profile could not be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum LoadProfileError {
    /// More events than [`MAX_LOAD_EVENTS`].
    #[error("at most {MAX_LOAD_EVENTS} steps and {MAX_LOAD_EVENTS} ramps")]
    TooManyEvents,
    /// A value is not finite, a duration not positive, or the walk negative.
    #[error("load profile values must be finite, ramp durations > 0, walk intensity >= 0")]
    Invalid,
}

/// F(t) = max(0, base + sum of steps + sum of ramps + random walk) [N].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoadProfile {
    base_n: f64,
    steps: [LoadStep; MAX_LOAD_EVENTS],
    n_steps: usize,
    ramps: [LoadRamp; MAX_LOAD_EVENTS],
    n_ramps: usize,
    walk_n_per_sqrt_s: f64,
    seed: u64,
}

impl LoadProfile {
    /// A constant load F(t) = `base_n`.
    pub const fn constant(base_n: f64) -> Self {
        Self {
            base_n,
            steps: [LoadStep {
                t_s: 0.0,
                delta_n: 0.0,
            }; MAX_LOAD_EVENTS],
            n_steps: 0,
            ramps: [LoadRamp {
                t_s: 0.0,
                duration_s: 1.0,
                delta_n: 0.0,
            }; MAX_LOAD_EVENTS],
            n_ramps: 0,
            walk_n_per_sqrt_s: 0.0,
            seed: 0,
        }
    }

    /// A profile with steps, ramps and a random walk of intensity
    /// `walk_n_per_sqrt_s` [N/sqrt(s)] (standard deviation sigma sqrt(t)).
    pub fn new(
        base_n: f64,
        steps: &[LoadStep],
        ramps: &[LoadRamp],
        walk_n_per_sqrt_s: f64,
        seed: u64,
    ) -> Result<Self, LoadProfileError> {
        if steps.len() > MAX_LOAD_EVENTS || ramps.len() > MAX_LOAD_EVENTS {
            return Err(LoadProfileError::TooManyEvents);
        }
        let ok_steps = steps
            .iter()
            .all(|s| s.t_s.is_finite() && s.delta_n.is_finite());
        let ok_ramps = ramps.iter().all(|r| {
            r.t_s.is_finite()
                && r.delta_n.is_finite()
                && r.duration_s.is_finite()
                && r.duration_s > 0.0
        });
        if !base_n.is_finite()
            || !ok_steps
            || !ok_ramps
            || !walk_n_per_sqrt_s.is_finite()
            || walk_n_per_sqrt_s < 0.0
        {
            return Err(LoadProfileError::Invalid);
        }
        let mut p = Self::constant(base_n);
        p.steps[..steps.len()].copy_from_slice(steps);
        p.n_steps = steps.len();
        p.ramps[..ramps.len()].copy_from_slice(ramps);
        p.n_ramps = ramps.len();
        p.walk_n_per_sqrt_s = walk_n_per_sqrt_s;
        p.seed = seed;
        Ok(p)
    }

    /// F at t = 0 before any event [N].
    pub fn base_n(&self) -> f64 {
        self.base_n
    }

    /// The steps of the profile.
    pub fn steps(&self) -> &[LoadStep] {
        &self.steps[..self.n_steps]
    }

    /// The ramps of the profile.
    pub fn ramps(&self) -> &[LoadRamp] {
        &self.ramps[..self.n_ramps]
    }

    /// True when F does not depend on t.
    pub fn is_constant(&self) -> bool {
        self.n_steps == 0 && self.n_ramps == 0 && self.walk_n_per_sqrt_s == 0.0
    }

    /// F(t) [N], never negative.
    #[inline]
    pub fn at(&self, t: f64) -> f64 {
        self.at_with(t, |n| walk_knot(self.seed, n))
    }

    /// F(t) with the random walk's knot interval n given by `knot(n)`
    /// (W at its left knot, increment over it).
    #[inline]
    fn at_with(&self, t: f64, knot: impl FnOnce(u64) -> (f64, f64)) -> f64 {
        if self.is_constant() {
            return self.base_n.max(0.0);
        }
        let mut f = self.base_n;
        for s in self.steps() {
            if t >= s.t_s {
                f += s.delta_n;
            }
        }
        for r in self.ramps() {
            let x = ((t - r.t_s) / r.duration_s).clamp(0.0, 1.0);
            f += r.delta_n * x;
        }
        if self.walk_n_per_sqrt_s > 0.0 && t > 0.0 {
            let (n, frac) = knot_position(t);
            let (w, sum) = knot(n);
            // W(t), linear between the knots.
            f += self.walk_n_per_sqrt_s * (w + frac * sum);
        }
        f.max(0.0)
    }
}

/// F(t) of one profile for a caller that asks for times in order (the
/// loopback's integrator, four times per millisecond): the random walk's
/// descent (25 hashed levels) depends only on the knot interval
/// (`WALK_KNOT_S` long), so the last interval's descent is kept. Bit for bit
/// [`LoadProfile::at`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoadSampler {
    profile: LoadProfile,
    /// (interval index, W at its left knot, increment over it).
    knot: Option<(u64, f64, f64)>,
}

impl LoadSampler {
    /// A sampler of `profile` with nothing kept yet.
    pub fn new(profile: LoadProfile) -> Self {
        Self {
            profile,
            knot: None,
        }
    }

    /// The profile sampled.
    pub fn profile(&self) -> &LoadProfile {
        &self.profile
    }

    /// The kept descent if it is interval n's.
    fn kept(&self, n: u64) -> Option<(f64, f64)> {
        self.knot
            .filter(|&(k, _, _)| k == n)
            .map(|(_, w, sum)| (w, sum))
    }

    /// F(t) [N]; t's knot interval is kept for the next call.
    #[inline]
    pub fn sample(&mut self, t: f64) -> f64 {
        let seed = self.profile.seed;
        let kept = &mut self.knot;
        self.profile.at_with(t, |n| match *kept {
            Some((k, w, sum)) if k == n => (w, sum),
            _ => {
                let (w, sum) = walk_knot(seed, n);
                *kept = Some((n, w, sum));
                (w, sum)
            }
        })
    }

    /// F(t) [N] without changing what is kept (for a look at another time,
    /// such as the deadline, between samples).
    #[inline]
    pub fn at(&self, t: f64) -> f64 {
        self.profile.at_with(t, |n| {
            self.kept(n)
                .unwrap_or_else(|| walk_knot(self.profile.seed, n))
        })
    }
}

/// splitmix64 of a key.
#[inline]
fn mix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// A standard normal variate (approximately: the sum of four uniforms,
/// variance-normalised) drawn from the node (level, index).
#[inline]
fn normal(seed: u64, level: u32, index: u64) -> f64 {
    let h = mix(seed ^ mix((u64::from(level) << 56) ^ index));
    let u = |k: u32| f64::from(((h >> (16 * k)) & 0xFFFF) as u32) / 65535.0;
    // Sum of 4 U(0,1): mean 2, variance 1/3.
    (u(0) + u(1) + u(2) + u(3) - 2.0) * 3f64.sqrt()
}

/// Where t > 0 lies on the knot grid: the index of its knot interval and
/// the fraction of the interval before t.
#[inline]
fn knot_position(t: f64) -> (u64, f64) {
    let pos = t / WALK_KNOT_S;
    // pos > 0: truncation is floor (a conversion instruction, where
    // `f64::floor` is a library call on baseline x86-64).
    let n = pos as u64;
    (n, pos - n as f64)
}

/// Standard Brownian motion W (variance t) at knot n and its increment to
/// knot n + 1: one descent of the tree. W(t) is linear in between.
fn walk_knot(seed: u64, n: u64) -> (f64, f64) {
    let block = n >> WALK_LEVELS;
    let within = n & ((1u64 << WALK_LEVELS) - 1);
    let root_len = (1u64 << WALK_LEVELS) as f64 * WALK_KNOT_S;
    // Whole root blocks before this one (only after 9.7 days).
    let mut w = 0.0;
    for b in 0..block {
        w += normal(seed, WALK_LEVELS + 1, b) * root_len.sqrt();
    }
    // Descend: `sum` is the increment over the current node, `w` the value
    // at its left end.
    let mut sum = normal(seed, WALK_LEVELS + 1, block) * root_len.sqrt();
    let mut index = block;
    for level in (0..WALK_LEVELS).rev() {
        let parent_len = (1u64 << (level + 1)) as f64 * WALK_KNOT_S;
        let left = 0.5 * sum + 0.5 * parent_len.sqrt() * normal(seed, level + 1, index);
        let right = sum - left;
        index <<= 1;
        if (within >> level) & 1 == 1 {
            w += left;
            sum = right;
            index |= 1;
        } else {
            sum = left;
        }
    }
    (w, sum)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_and_ramps_add_up() {
        let p = LoadProfile::new(
            7e6,
            &[LoadStep {
                t_s: 1.0,
                delta_n: 1.5e6,
            }],
            &[LoadRamp {
                t_s: 2.0,
                duration_s: 4.0,
                delta_n: -2e6,
            }],
            0.0,
            1,
        )
        .unwrap();
        assert_eq!(p.at(0.5), 7e6);
        assert_eq!(p.at(1.0), 8.5e6);
        assert_eq!(p.at(4.0), 7.5e6);
        assert_eq!(p.at(100.0), 6.5e6);
        assert!(LoadProfile::constant(-1.0).at(3.0) == 0.0, "never negative");
    }

    #[test]
    fn walk_is_deterministic_continuous_and_has_the_right_variance() {
        let p = LoadProfile::new(1e6, &[], &[], 1.0, 7).unwrap();
        let q = LoadProfile::new(1e6, &[], &[], 1.0, 7).unwrap();
        assert_eq!(p.at(12.345).to_bits(), q.at(12.345).to_bits());
        assert_eq!(p.at(0.0), 1e6);
        // Continuous across knots.
        let k = 40.0 * WALK_KNOT_S;
        assert!((p.at(k - 1e-9) - p.at(k + 1e-9)).abs() < 1e-6);
        // Var W(T) = T over many seeds.
        let t = 100.0;
        let n = 4000;
        let mut m2 = 0.0;
        let mut inc2 = 0.0;
        for s in 0..n {
            // A large base keeps F away from its clamp at 0.
            let w = LoadProfile::new(1e6, &[], &[], 1.0, s).unwrap();
            m2 += (w.at(t) - 1e6).powi(2);
            inc2 += (w.at(t + 1.0) - w.at(t)).powi(2);
        }
        let var = m2 / f64::from(n as u32);
        let var_inc = inc2 / f64::from(n as u32);
        assert!((var / t - 1.0).abs() < 0.1, "Var W(100) = {var}");
        assert!(
            (var_inc - 1.0).abs() < 0.1,
            "Var of a 1 s increment {var_inc}"
        );
    }

    #[test]
    fn sampler_is_the_profile_bit_for_bit() {
        let p = LoadProfile::new(
            7e6,
            &[LoadStep {
                t_s: 0.3,
                delta_n: 1e5,
            }],
            &[LoadRamp {
                t_s: 0.1,
                duration_s: 0.5,
                delta_n: -2e5,
            }],
            2e5,
            11,
        )
        .unwrap();
        let mut s = LoadSampler::new(p);
        // Forwards in substeps, across knots, then back and far ahead.
        let times = (0..4000)
            .map(|k| k as f64 * 2.5e-4 + 1.25e-4)
            .chain([0.0, 0.05, 0.73, 1e3, 0.2]);
        for t in times {
            let look = s.at(t + 0.01);
            assert_eq!(look.to_bits(), p.at(t + 0.01).to_bits(), "at {t}");
            assert_eq!(s.sample(t).to_bits(), p.at(t).to_bits(), "sample {t}");
        }
    }

    #[test]
    fn rejects_bad_profiles() {
        let bad = LoadRamp {
            t_s: 0.0,
            duration_s: 0.0,
            delta_n: 1.0,
        };
        assert_eq!(
            LoadProfile::new(0.0, &[], &[bad], 0.0, 0),
            Err(LoadProfileError::Invalid)
        );
        let many = [LoadStep::default(); MAX_LOAD_EVENTS + 1];
        assert_eq!(
            LoadProfile::new(0.0, &many, &[], 0.0, 0),
            Err(LoadProfileError::TooManyEvents)
        );
    }
}
