//! Gaussian radial-basis-function energy S_i = S(Z)^T S(Z) of the paper's
//! neural approximators (eq. 12), centres on the diagonal mu_j 1.

use nalgebra::SVector;

/// Number of RBF nodes per network (the paper uses 7).
pub const NODES: usize = 7;

/// RBF layout: node centres (all components equal) and width.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct RbfLayout {
    /// Centre value mu_j of node j; its centre vector is mu_j * 1.
    pub centres: [f64; NODES],
    /// Width nu of every node.
    pub width: f64,
}

impl RbfLayout {
    /// The paper's layout: mu_j = -2 + 0.5 j (j = 1..7), nu = 2.
    pub const PAPER: RbfLayout = RbfLayout {
        centres: [-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5],
        width: 2.0,
    };

    /// S^T S = sum_j exp(-2 |Z - mu_j 1|^2 / nu^2) (each basis function is
    /// exp(-|Z - mu_j 1|^2 / nu^2), so its square has the factor 2).
    ///
    /// For equally spaced centres (the paper's) the terms are a geometric
    /// recurrence and take 3 exponentials instead of 7
    /// ([`Self::energy_equally_spaced`]); otherwise, or where a term comes
    /// near underflow, every node is evaluated ([`Self::energy_by_node`]).
    #[inline]
    pub fn energy<const N: usize>(&self, z: &SVector<f64, N>) -> f64 {
        self.spacing()
            .and_then(|d| self.energy_equally_spaced(z, d))
            .unwrap_or_else(|| self.energy_by_node(z))
    }

    /// The step d of centres mu_j = mu_0 + j d, when they are equally
    /// spaced bit for bit (mu_0 + j d == mu_j in f64).
    #[inline]
    pub fn spacing(&self) -> Option<f64> {
        let c = &self.centres;
        let d = c[1] - c[0];
        // A d that is not finite fails at j = 0 already (0 * inf is NaN).
        let equal = c
            .iter()
            .enumerate()
            .all(|(j, &mu)| c[0] + j as f64 * d == mu);
        equal.then_some(d)
    }

    /// The energy node by node: exp(-2 |Z - mu_j 1|^2 / nu^2) summed.
    #[inline]
    pub fn energy_by_node<const N: usize>(&self, z: &SVector<f64, N>) -> f64 {
        let inv = 2.0 / (self.width * self.width);
        self.centres
            .iter()
            .map(|&mu| exp_or_zero(-(z.add_scalar(-mu)).norm_squared() * inv))
            .sum()
    }

    /// The energy for centres mu_j = mu_0 + j d: +0 where every term
    /// underflows, `None` where some term's exponent is below
    /// [`RECURRENCE_FLOOR`] (the caller evaluates node by node, which also
    /// skips the terms that underflow).
    ///
    /// With m the mean of Z's n components and w = sum_i (z_i - m)^2,
    /// |Z - mu 1|^2 = w + n (m - mu)^2 exactly. So with c = 2 n / nu^2 and
    /// a_j = m - mu_j = a_0 - j d, term j is E_j = exp(-2 w / nu^2 - c a_j^2),
    /// and E_{j+1} = E_j r_j with r_j = exp(-c (d^2 - 2 a_j d)), whose ratio
    /// r_{j+1} / r_j = exp(-2 c d^2) is the same for every j. With every
    /// exponent at or above the floor, each E_j and r_j is a normal number
    /// (r_j = E_{j+1} / E_j lies in [e^-700, e^700]); each term carries at
    /// most 2 j + 3 roundings more than its own exp (about 1e-14 relative,
    /// against the 1e-16 of the node-by-node sum).
    #[inline]
    pub fn energy_equally_spaced<const N: usize>(
        &self,
        z: &SVector<f64, N>,
        d: f64,
    ) -> Option<f64> {
        let inv = 2.0 / (self.width * self.width);
        let n = N as f64;
        let m = z.sum() / n;
        let w = z.add_scalar(-m).norm_squared();
        let c = inv * n;
        let a0 = m - self.centres[0];
        let a_last = a0 - (NODES - 1) as f64 * d;
        // Every exponent is at most -inv w: far below exp's underflow each
        // term is +0, as node by node (the third network's thrust-sized
        // input, every cycle). The margin of 1 covers the roundings of the
        // node-by-node exponent.
        if -inv * w < EXP_UNDERFLOW - 1.0 {
            return Some(0.0);
        }
        // The least exponent is at an end node (a_j^2 is convex in j).
        let least = -inv * w - c * a0.abs().max(a_last.abs()).powi(2);
        if least.is_nan() || least < RECURRENCE_FLOOR {
            return None;
        }
        let mut term = (-inv * w - c * a0 * a0).exp();
        let mut ratio = (-c * (d * d - 2.0 * a0 * d)).exp();
        let q = (-2.0 * c * d * d).exp();
        let mut sum = term;
        for _ in 1..NODES {
            term *= ratio;
            ratio *= q;
            sum += term;
        }
        Some(sum)
    }
}

/// The least exponent [`RbfLayout::energy_equally_spaced`] takes: its terms
/// and ratios stay normal numbers (exp(-700) ~ 1e-304).
pub const RECURRENCE_FLOOR: f64 = -700.0;

/// Below this exp(x) is +0 in f64 (exp(-745.14) is under half the least
/// subnormal, 2^-1075), so it need not be evaluated.
const EXP_UNDERFLOW: f64 = -746.0;

/// exp(x), bit for bit, without calling exp where the result is +0: the
/// third network's input holds thrust-sized components (|Z3|^2 ~ 1e19), so
/// all of its nodes underflow every cycle, and libm's underflow path is slow.
#[inline]
fn exp_or_zero(x: f64) -> f64 {
    if x < EXP_UNDERFLOW { 0.0 } else { x.exp() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn energy_of_small_inputs_is_about_3_5() {
        // Z1 = [x1, x1d] ~ 0: sum_j exp(-2 * 2 mu_j^2 / 4) = sum exp(-mu_j^2)
        let s = RbfLayout::PAPER.energy(&SVector::<f64, 2>::zeros());
        let expect: f64 = RbfLayout::PAPER
            .centres
            .iter()
            .map(|m| (-m * m).exp())
            .sum();
        assert!((s - expect).abs() < 1e-15);
        assert!((s - 3.504).abs() < 1e-3, "{s}");
    }

    #[test]
    fn energy_vanishes_far_away() {
        let s = RbfLayout::PAPER.energy(&SVector::<f64, 3>::from([6e6, 0.0, 0.0]));
        assert_eq!(s, 0.0);
    }

    /// |a - b| <= rel |b|.
    fn close(a: f64, b: f64, rel: f64) -> bool {
        (a - b).abs() <= rel * b.abs()
    }

    /// Inputs spread over the range the law's networks see (a fixed
    /// linear-congruential sequence in [-span, span]).
    fn inputs<const N: usize>(count: usize, span: f64, seed: u64) -> Vec<SVector<f64, N>> {
        let mut x = seed;
        let mut next = move || {
            x = x
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) * span
        };
        (0..count)
            .map(|_| SVector::<f64, N>::from_fn(|_, _| next()))
            .collect()
    }

    fn recurrence_matches_node_by_node_for<const N: usize>(layout: RbfLayout, span: f64) {
        let d = layout.spacing().expect("equally spaced");
        for z in inputs::<N>(2000, span, 7 + N as u64) {
            let want = layout.energy_by_node(&z);
            let got = layout
                .energy_equally_spaced(&z, d)
                .unwrap_or_else(|| panic!("{z:?} fell back"));
            assert!(close(got, want, 1e-13), "{z:?}: {got} vs {want}");
            assert_eq!(layout.energy(&z).to_bits(), got.to_bits());
        }
    }

    #[test]
    fn the_recurrence_over_equally_spaced_centres_is_the_node_by_node_sum() {
        recurrence_matches_node_by_node_for::<2>(RbfLayout::PAPER, 3.0);
        recurrence_matches_node_by_node_for::<5>(RbfLayout::PAPER, 2.0);
        recurrence_matches_node_by_node_for::<11>(RbfLayout::PAPER, 1.0);
        // Off the origin, wider, and a descending layout.
        let shifted = RbfLayout {
            centres: [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0],
            width: 3.0,
        };
        recurrence_matches_node_by_node_for::<2>(shifted, 6.0);
        let descending = RbfLayout {
            centres: [3.0, 2.0, 1.0, 0.0, -1.0, -2.0, -3.0],
            width: 2.0,
        };
        recurrence_matches_node_by_node_for::<3>(descending, 4.0);
        // Every centre the same: the ratio is 1 and each term equal.
        let one = RbfLayout {
            centres: [0.25; NODES],
            width: 2.0,
        };
        assert_eq!(one.spacing(), Some(0.0));
        recurrence_matches_node_by_node_for::<2>(one, 3.0);
    }

    #[test]
    fn only_centres_equally_spaced_bit_for_bit_take_the_recurrence() {
        assert_eq!(RbfLayout::PAPER.spacing(), Some(0.5));
        let uneven = RbfLayout {
            centres: [-1.5, -1.0, -0.4, 0.0, 0.5, 1.0, 1.5],
            width: 2.0,
        };
        assert_eq!(uneven.spacing(), None);
        let last_off = RbfLayout {
            centres: [-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.6],
            width: 2.0,
        };
        assert_eq!(last_off.spacing(), None);
        let infinite = RbfLayout {
            centres: [f64::NEG_INFINITY, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5],
            width: 2.0,
        };
        assert_eq!(infinite.spacing(), None);
        for z in inputs::<2>(200, 3.0, 3) {
            assert_eq!(
                uneven.energy(&z).to_bits(),
                uneven.energy_by_node(&z).to_bits()
            );
        }
    }

    #[test]
    fn terms_near_underflow_are_evaluated_node_by_node() {
        let l = RbfLayout::PAPER;
        // Exponents -(25 - mu_j)^2 in [-702.25, -552.25]: the end node is
        // below the floor, yet every term is a normal number.
        let z = SVector::<f64, 2>::from([25.0, 25.0]);
        assert_eq!(l.energy_equally_spaced(&z, 0.5), None);
        let want = l.energy_by_node(&z);
        assert!(want > 0.0 && want.is_normal());
        assert_eq!(l.energy(&z).to_bits(), want.to_bits());
        // Just inside the floor the recurrence still holds.
        let z = SVector::<f64, 2>::from([24.9, 24.9]);
        let got = l.energy_equally_spaced(&z, 0.5).expect("inside the floor");
        assert!(close(got, l.energy_by_node(&z), 1e-13));
        // The same on the other side, where the last node is the far one.
        let z = SVector::<f64, 2>::from([-25.0, -25.0]);
        assert_eq!(l.energy_equally_spaced(&z, 0.5), None);
        assert_eq!(l.energy(&z).to_bits(), l.energy_by_node(&z).to_bits());
        let z = SVector::<f64, 2>::from([-24.9, -24.9]);
        let got = l.energy_equally_spaced(&z, 0.5).expect("inside the floor");
        assert!(close(got, l.energy_by_node(&z), 1e-13));
        // The third network's thrust-sized inputs: all terms +0, without
        // evaluating a node.
        let z3 = SVector::<f64, 3>::from([6e6, 1.0, -2.0]);
        assert_eq!(l.energy_equally_spaced(&z3, 0.5), Some(0.0));
        assert_eq!(l.energy_by_node(&z3).to_bits(), 0.0f64.to_bits());
        // Where the spread alone is just short of underflow, the terms are
        // subnormal or +0 and node by node decides them.
        // z = [s/2, -s/2]: w = s^2 / 2, so -inv w = -s^2 / 4 and term j is
        // exp(-s^2 / 4 - mu_j^2): about -744 to -755 for these s.
        for spread in [54.4, 54.5, 54.55, 54.592, 54.593, 54.6, 54.65, 54.7, 55.0] {
            let z = SVector::<f64, 2>::from([0.5 * spread, -0.5 * spread]);
            assert_eq!(
                l.energy(&z).to_bits(),
                l.energy_by_node(&z).to_bits(),
                "{spread}"
            );
        }
        // The two bounds, hit exactly (integers, so every sum is exact).
        // Deviations (15, -15, 15, -15, 0) about a mean of 8.5: w = 900, and
        // the end node's |a_0| = 10, so the least exponent is
        // -900 / 2 - 2.5 * 100 = -700: the floor itself takes the recurrence.
        let at_floor = SVector::<f64, 5>::from([23.5, -6.5, 23.5, -6.5, 8.5]);
        let got = l
            .energy_equally_spaced(&at_floor, 0.5)
            .expect("at the floor");
        assert!(close(got, l.energy_by_node(&at_floor), 1e-13));
        // Deviations (25, -25, 11, -11, 1, -1): w = 1494, -w / 2 = -747, not
        // below the all-underflow bound: decided by the floor instead.
        let at_bound = SVector::<f64, 6>::from([25.0, -25.0, 11.0, -11.0, 1.0, -1.0]);
        assert_eq!(l.energy_equally_spaced(&at_bound, 0.5), None);
        assert_eq!(l.energy(&at_bound), 0.0);
        // Not a number in, not a number out.
        let nan = SVector::<f64, 2>::from([f64::NAN, 0.0]);
        assert!(l.energy(&nan).is_nan());
    }

    #[test]
    fn skipping_underflowing_nodes_is_exp_bit_for_bit() {
        for x in [
            -2000.0, -800.0, -746.0, -745.5, -745.2, -745.1, -744.0, -700.0, -1.0,
        ] {
            assert_eq!(exp_or_zero(x).to_bits(), f64::exp(x).to_bits(), "{x}");
        }
        assert_eq!(f64::exp(EXP_UNDERFLOW).to_bits(), 0.0f64.to_bits());
    }
}
