//! The law's building blocks against values worked out by hand from their
//! definitions (SPEC §1 and eq. 12 of the paper), not by calling the code a
//! second time: the nominal Stribeck curve g(x2) and its slope, J1(x2) and J2
//! of the paper's shield, and the RBF energy S^T S of the paper's seven-node
//! layout at inputs where no symmetry of the centres hides a sign.
//!
//! The expected values were computed with Python's `math` module:
//! g = Fc + (Fs - Fc) exp(-(x2/vs)^2), g' = -(Fs - Fc) 2 x2 / vs^2 exp(-(x2/vs)^2),
//! J1 = sigma0 - sigma0 sigma1 |x2| / g, J2 = sigma1 + sigma2, and
//! S^T S = sum_j (exp(-|Z - mu_j 1|^2 / nu^2))^2.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use nalgebra::SVector;
use shield_control::NominalModel;
use shield_control::rbf::RbfLayout;

const M: NominalModel = NominalModel::PAPER;

/// |got - want| <= rel |want| (or <= rel when want is 0).
fn assert_rel(what: &str, got: f64, want: f64, rel: f64) {
    let tol = rel * want.abs().max(1.0);
    assert!(
        (got - want).abs() <= tol,
        "{what}: {got}, worked out {want} (relative tolerance {rel})"
    );
}

/// (x2 [m/s], g [N], g' [N s/m], J1 [N/m]): at rest, on both sides of the
/// Stribeck velocity, at the paper's 1 mm/s and backwards at 2 mm/s.
const STRIBECK: [(f64, f64, f64, f64); 6] = [
    (0.0, 7_770_000.0, 0.0, 500_000_000.0),
    (
        1e-4,
        7_026_408.809194408,
        -14_060_908_464.876467,
        499_999_998.57679784,
    ),
    (
        3e-4,
        3_300_275.5285232686,
        -17_341_836_856.821793,
        499_999_990.9098499,
    ),
    (
        -3e-4,
        3_300_275.5285232686,
        17_341_836_856.821793,
        499_999_990.9098499,
    ),
    (
        1e-3,
        699_105.6784887087,
        -2_348_410.860193989,
        499_999_856.96010906,
    ),
    (-2e-3, 699_000.0, 1.567910778509037e-8, 499_999_713.8769671),
];

#[test]
fn the_stribeck_curve_its_slope_and_j1_are_the_papers() {
    for (x2, g, slope, j1) in STRIBECK {
        let (g_got, slope_got) = M.g_and_slope(x2);
        assert_rel(&format!("g({x2})"), g_got, g, 1e-12);
        assert_rel(&format!("g({x2}) alone"), M.g(x2), g, 1e-12);
        assert_rel(&format!("g'({x2})"), slope_got, slope, 1e-10);
        assert_rel(&format!("J1({x2})"), M.j1(x2), j1, 1e-13);
    }
    assert_eq!(M.j2(), 4_100_000_200.0, "J2 = sigma1 + sigma2");
}

#[test]
fn the_slope_is_the_derivative_of_the_curve() {
    // Central differences, independent of how the slope is written.
    for x2 in [5e-5, 2e-4, -4e-4, 7e-4] {
        let h = 1e-9;
        let fd = (M.g(x2 + h) - M.g(x2 - h)) / (2.0 * h);
        let (_, slope) = M.g_and_slope(x2);
        assert_rel(&format!("g'({x2})"), slope, fd, 1e-5);
    }
}

#[test]
fn the_rbf_energy_is_the_papers_sum_of_squared_gaussians() {
    let l = RbfLayout::PAPER;
    assert_rel(
        "S^T S at [0.3, -0.2]",
        l.energy(&SVector::<f64, 2>::from([0.3, -0.2])),
        3.2911347029722005,
        1e-14,
    );
    assert_rel(
        "S^T S at [1.1, 0.4, -0.7]",
        l.energy(&SVector::<f64, 3>::from([1.1, 0.4, -0.7])),
        1.2652459617054423,
        1e-14,
    );
    // Far out on one side: only the nearest centres contribute, so a centre
    // taken with the wrong sign shows at once.
    assert_rel(
        "S^T S at [-2.5, 3.0]",
        l.energy(&SVector::<f64, 2>::from([-2.5, 3.0])),
        0.001810398318130003,
        1e-12,
    );
    // A wider layout spreads each node: the width enters as 2 / nu^2.
    let wide = RbfLayout { width: 4.0, ..l };
    let want: f64 = l
        .centres
        .iter()
        .map(|m| (-2.0 * ((0.3 - m) * (0.3 - m) + (-0.2 - m) * (-0.2 - m)) / 16.0).exp())
        .sum();
    assert_rel(
        "S^T S at [0.3, -0.2], nu = 4",
        wide.energy(&SVector::<f64, 2>::from([0.3, -0.2])),
        want,
        1e-14,
    );
    // The paper's centres are symmetric about 0, so a sum over Z + mu_j
    // equals the sum over Z - mu_j there; a layout off the origin tells them
    // apart. Worked out: sum_j exp(-2 ((0.3 - mu_j)^2 + (-0.2 - mu_j)^2) / 4).
    let shifted = RbfLayout {
        centres: [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0],
        width: 2.0,
    };
    assert_rel(
        "S^T S at [0.3, -0.2], centres 0..3",
        shifted.energy(&SVector::<f64, 2>::from([0.3, -0.2])),
        SHIFTED_ENERGY,
        1e-14,
    );
}

/// S^T S of the layout with centres 0, 0.5, ..., 3 and width 2 at [0.3, -0.2].
const SHIFTED_ENERGY: f64 = 2.2234483302847936;
