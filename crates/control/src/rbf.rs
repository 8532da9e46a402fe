//! Gaussian radial-basis-function energy S_i = S(Z)^T S(Z) of the paper's
//! neural approximators (eq. 12), centres on the diagonal mu_j 1.

use nalgebra::SVector;

/// Number of RBF nodes per network (the paper uses 7).
pub const NODES: usize = 7;

/// RBF layout: node centres (all components equal) and width.
#[derive(Debug, Clone, Copy, PartialEq)]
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
            .map(|&mu| (-(z.add_scalar(-mu)).norm_squared() * inv).exp())
            .sum()
    }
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
}
