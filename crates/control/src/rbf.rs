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
    #[inline]
    pub fn energy<const N: usize>(&self, z: &SVector<f64, N>) -> f64 {
        let inv = 2.0 / (self.width * self.width);
        self.centres
            .iter()
            .map(|&mu| exp_or_zero(-(z.add_scalar(-mu)).norm_squared() * inv))
            .sum()
    }
}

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
