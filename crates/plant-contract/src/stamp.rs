//! Measurement stamping: turns what the sensors read into the wire
//! [`PlantMeasurement`] with a strictly increasing `seq` (from 1 at every start), a strictly
//! increasing time of validity, the applied command and the status bits.
//!
//! Pure: no clock, no I/O, no allocation.

use shield_protocol::{PlantMeasurement, SCHEMA_VERSION, measurement_status};

use crate::gate::CommandGate;

/// What a plant end read from its sensors (and its actuator's feedback).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Shield position x1 [m].
    pub x1_m: f64,
    /// Shield advance velocity x2 [m/s].
    pub x2_mps: f64,
    /// Thrust the actuator actually applies [N] (hardware: its feedback; a simulation:
    /// what it integrates with).
    pub f_u_applied_n: f64,
    /// The sensors report themselves healthy (cleared as well when x1 or x2 is not finite).
    pub sensor_ok: bool,
    /// The actuator saturated: it applies less (or more) than the gate asked for.
    pub saturated: bool,
    /// Ground truth of the bristle deflection z [m], only a simulation knows it.
    pub truth_z_m: Option<f64>,
    /// When the sensors were sampled [ns, CLOCK_MONOTONIC]; `None` lets the driver stamp
    /// the time its step ends at (the tick's deadline, or the lockstep deadline).
    pub t_valid_ns: Option<u64>,
}

impl Sample {
    /// A healthy reading of `x1_m`, `x2_mps` with the actuator applying `f_u_applied_n`.
    #[must_use]
    pub fn new(x1_m: f64, x2_mps: f64, f_u_applied_n: f64) -> Self {
        Self {
            x1_m,
            x2_mps,
            f_u_applied_n,
            sensor_ok: true,
            saturated: false,
            truth_z_m: None,
            t_valid_ns: None,
        }
    }
}

/// A measurement could not be stamped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum StampError {
    /// The time of validity does not increase: the sample is not published (the
    /// controller must not compute a zero or negative dt from it).
    #[error("time of validity {t_valid_ns} ns is not after the previous one ({last_ns} ns)")]
    TimeNotIncreasing {
        /// The time the sample was to be stamped with [ns].
        t_valid_ns: u64,
        /// The previous measurement's time of validity [ns].
        last_ns: u64,
    },
}

/// Fixed status bits of a plant end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Flags {
    /// The plant is simulated (`EMULATED`).
    pub emulated: bool,
    /// The plant is paced by commands (`LOCKSTEP`, cleared in the safe behaviour).
    pub lockstep: bool,
}

/// Seq and time-of-validity bookkeeping of one plant end's life.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stamper {
    flags: Flags,
    /// seq of the last measurement stamped (0 = none yet).
    seq: u64,
    /// Its time of validity [ns].
    last_t_valid_ns: Option<u64>,
}

impl Stamper {
    /// A stamper whose first measurement gets seq 1.
    #[must_use]
    pub fn new(flags: Flags) -> Self {
        Self {
            flags,
            seq: 0,
            last_t_valid_ns: None,
        }
    }

    /// The measurement for `sample`, valid at `t_valid_ns`, with the gate's applied command
    /// and status bits. An error changes nothing (seq is not consumed).
    pub fn stamp(
        &mut self,
        sample: &Sample,
        t_valid_ns: u64,
        gate: &CommandGate,
    ) -> Result<PlantMeasurement, StampError> {
        if let Some(last_ns) = self.last_t_valid_ns
            && t_valid_ns <= last_ns
        {
            return Err(StampError::TimeNotIncreasing {
                t_valid_ns,
                last_ns,
            });
        }
        self.seq += 1;
        self.last_t_valid_ns = Some(t_valid_ns);
        let mut status = gate.status_bits();
        if sample.sensor_ok && sample.x1_m.is_finite() && sample.x2_mps.is_finite() {
            status |= measurement_status::SENSOR_OK;
        }
        if self.flags.emulated {
            status |= measurement_status::EMULATED;
        }
        if self.flags.lockstep && !gate.is_safe() {
            status |= measurement_status::LOCKSTEP;
        }
        if sample.saturated {
            status |= measurement_status::ACTUATOR_SATURATED;
        }
        Ok(PlantMeasurement {
            seq: self.seq,
            t_valid_ns,
            cmd_seq_applied: gate.applied_seq(),
            x1_m: sample.x1_m,
            x2_mps: sample.x2_mps,
            truth_z_m: sample.truth_z_m.unwrap_or(f64::NAN),
            f_u_applied_n: sample.f_u_applied_n,
            schema_version: SCHEMA_VERSION,
            status,
            truth_valid: u32::from(sample.truth_z_m.is_some()),
            reserved: 0,
        })
    }

    /// seq of the last measurement stamped (0 = none yet).
    #[must_use]
    pub fn seq(&self) -> u64 {
        self.seq
    }

    /// Time of validity of the last measurement stamped.
    #[must_use]
    pub fn last_t_valid_ns(&self) -> Option<u64> {
        self.last_t_valid_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gate::GateSettings;
    use measurement_status as st;
    use shield_protocol::{CommandMode, ThrustCommand};

    fn gate() -> CommandGate {
        CommandGate::new(GateSettings::new(1.28e7, 0.05, 8.5e6).unwrap(), None)
    }

    #[test]
    fn seq_starts_at_one_and_time_must_increase() {
        let g = gate();
        let mut s = Stamper::new(Flags::default());
        let a = Sample::new(0.1, 0.001, 8.5e6);
        let m = s.stamp(&a, 100, &g).unwrap();
        assert_eq!((m.seq, m.t_valid_ns, m.cmd_seq_applied), (1, 100, 0));
        assert_eq!(
            (m.schema_version, m.status, m.truth_valid),
            (SCHEMA_VERSION, st::SENSOR_OK, 0)
        );
        assert!(m.truth_z_m.is_nan());
        for t in [100, 99] {
            assert_eq!(
                s.stamp(&a, t, &g),
                Err(StampError::TimeNotIncreasing {
                    t_valid_ns: t,
                    last_ns: 100
                })
            );
        }
        assert_eq!(s.stamp(&a, 101, &g).unwrap().seq, 2);
        assert_eq!((s.seq(), s.last_t_valid_ns()), (2, Some(101)));
    }

    #[test]
    fn status_bits_follow_sample_flags_and_gate() {
        let mut g = gate();
        let mut s = Stamper::new(Flags {
            emulated: true,
            lockstep: true,
        });
        let mut a = Sample::new(0.0, 0.0, 1e7);
        a.truth_z_m = Some(1e-3);
        a.saturated = true;
        let c = ThrustCommand {
            seq: 3,
            t_valid_ns: 1,
            f_u_n: 1e7,
            mode: CommandMode::Normal.as_u32(),
            ..ThrustCommand::default()
        };
        g.offer(&c, 10);
        let m = s.stamp(&a, 1, &g).unwrap();
        assert_eq!(
            m.status,
            st::SENSOR_OK | st::EMULATED | st::LOCKSTEP | st::ACTUATOR_SATURATED
        );
        assert_eq!(
            (m.cmd_seq_applied, m.truth_valid, m.truth_z_m),
            (3, 1, 1e-3)
        );
        a.x2_mps = f64::NAN;
        g.poll_timeout(u64::MAX);
        let m = s.stamp(&a, 2, &g).unwrap();
        assert_eq!(
            m.status,
            st::EMULATED | st::SAFE_BEHAVIOUR | st::ACTUATOR_SATURATED,
            "no SENSOR_OK for a non-finite reading, no LOCKSTEP in the safe behaviour"
        );
        assert_eq!(m.cmd_seq_applied, 0);
    }
}
