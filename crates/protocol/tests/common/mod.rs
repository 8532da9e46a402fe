//! Shared helpers of the iceoryx2 experiment tests.
#![allow(dead_code)]

/// A measurement with every field set to something recognisable.
pub fn sample_measurement(seq: u64) -> shield_protocol::PlantMeasurement {
    shield_protocol::PlantMeasurement {
        seq,
        t_valid_ns: 1_000_000 * seq,
        cmd_seq_applied: seq.saturating_sub(1),
        x1_m: 0.001 * seq as f64,
        x2_mps: 0.02,
        truth_z_m: 1e-6,
        f_u_applied_n: 12_345.0,
        status: shield_protocol::measurement_status::SENSOR_OK
            | shield_protocol::measurement_status::EMULATED,
        truth_valid: 1,
        ..Default::default()
    }
}
