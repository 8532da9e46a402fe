//! The fleet view's state: every Sparkplug B edge node of one group as the host side sees
//! it, fed with the topic and payload of each received message. Pure (no broker, no
//! clock: the receipt time is an argument); the I/O is in [`super::fleet_server`].
//!
//! Online and offline follow the Sparkplug session rules: an NBIRTH opens a session
//! (online, its `bdSeq` remembered); an NDEATH ends it only when its `bdSeq` is that
//! session's, so the late will of an older connection never marks a live node offline.
//! An NDATA of a node that is not online (the view started, or reconnected to the broker,
//! after its birth: this product's edge nodes answer no rebirth request) makes it online
//! without a known `bdSeq`; the next NDEATH then ends it, unless it repeats the `bdSeq` of
//! the death that ended the previous session.

use std::collections::BTreeMap;

use prost::Message as _;
use serde_json::{Value as Json, json};

use super::payload::{self, BDSEQ, EVENT, MESSAGE_SEQ, Metric, Payload, Value};

/// The Sparkplug B namespace of the topics.
pub const NAMESPACE: &str = "spBv1.0";

/// The latest values of a node, from its NBIRTH and NDATA messages.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Latest {
    /// `Thrust/actual` [N].
    pub thrust_n: Option<f64>,
    /// `Motion/velocity` [m/s].
    pub velocity_mps: Option<f64>,
    /// `Motion/displacement` [m].
    pub displacement_m: Option<f64>,
    /// `Control/mode`.
    pub mode: Option<String>,
    /// `Safety/safe`.
    pub safe: Option<bool>,
    /// `Safety/reason`.
    pub safe_reason: Option<String>,
    /// `Safety/active_faults` (comma-separated, primary first).
    pub active_faults: Option<String>,
    /// `Controller/connected`: the edge node receives its controller's telemetry.
    pub connected: Option<bool>,
    /// `Fleet/message_seq` of the message the values come from.
    pub message_seq: Option<u64>,
    /// The last non-empty `Fleet/event`.
    pub last_event: Option<String>,
    /// `Fleet/dropped`: messages the edge node dropped from its spool (when it sends one).
    pub dropped: Option<u64>,
}

/// One edge node.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Node {
    /// In a session (NBIRTH, or NDATA without a seen birth), not ended by its NDEATH.
    pub online: bool,
    /// `bdSeq` of the session's NBIRTH (None: birth not seen).
    pub bdseq: Option<u64>,
    /// Receipt time of the last NBIRTH [ms since the Unix epoch].
    pub birth_ms: Option<u64>,
    /// Receipt time of the NDEATH that ended the session [ms since the Unix epoch].
    pub death_ms: Option<u64>,
    /// `bdSeq` of that NDEATH.
    pub death_bdseq: Option<u64>,
    /// Receipt time of the last message of this node [ms since the Unix epoch].
    pub last_seen_ms: u64,
    /// NBIRTH messages received.
    pub births: u64,
    /// NDATA messages received.
    pub data: u64,
    /// NDEATH messages whose `bdSeq` was not the session's (ignored).
    pub stale_deaths: u64,
    /// Messages of this node that did not decode (counted, ignored).
    pub malformed: u64,
    /// Latest values.
    pub latest: Latest,
}

/// What [`Fleet::on_message`] did with a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// NBIRTH: the node is online.
    Birth,
    /// NDATA: values taken (or kept, when older than those held).
    Data,
    /// NDEATH of the current session: the node is offline.
    Death,
    /// NDEATH of another session: ignored.
    StaleDeath,
    /// Not a node message of this group (device messages, STATE, other groups).
    Ignored,
    /// The payload (or the NDEATH's `bdSeq`) did not decode: counted, ignored.
    Malformed,
}

/// Every node of one Sparkplug group.
#[derive(Debug, Clone)]
pub struct Fleet {
    group: String,
    nodes: BTreeMap<String, Node>,
    /// Messages that did not decode, all nodes.
    pub malformed: u64,
    /// Messages ignored (not node messages of this group).
    pub ignored: u64,
}

fn double(p: &Payload, name: &str) -> Option<f64> {
    match payload::find(p, name)?.value.as_ref()? {
        Value::DoubleValue(v) => Some(*v),
        Value::FloatValue(v) => Some(f64::from(*v)),
        _ => None,
    }
}

fn long(m: &Metric) -> Option<u64> {
    match m.value.as_ref()? {
        Value::LongValue(v) => Some(*v),
        Value::IntValue(v) => Some(u64::from(*v)),
        _ => None,
    }
}

fn uint(p: &Payload, name: &str) -> Option<u64> {
    long(payload::find(p, name)?)
}

fn boolean(p: &Payload, name: &str) -> Option<bool> {
    match payload::find(p, name)?.value.as_ref()? {
        Value::BooleanValue(v) => Some(*v),
        _ => None,
    }
}

fn string(p: &Payload, name: &str) -> Option<String> {
    match payload::find(p, name)?.value.as_ref()? {
        Value::StringValue(v) => Some(v.clone()),
        _ => None,
    }
}

impl Latest {
    /// Takes the values `p` carries; a metric absent or null keeps no value.
    fn take(&mut self, p: &Payload) {
        let event = string(p, EVENT).filter(|e| !e.is_empty());
        *self = Latest {
            thrust_n: double(p, "Thrust/actual"),
            velocity_mps: double(p, "Motion/velocity"),
            displacement_m: double(p, "Motion/displacement"),
            mode: string(p, "Control/mode"),
            safe: boolean(p, "Safety/safe"),
            safe_reason: string(p, "Safety/reason"),
            active_faults: string(p, "Safety/active_faults"),
            connected: boolean(p, "Controller/connected"),
            message_seq: uint(p, MESSAGE_SEQ),
            last_event: event.or_else(|| self.last_event.take()),
            dropped: uint(p, "Fleet/dropped").or(self.dropped),
        };
    }
}

/// A JSON number, or null for none and for NaN or infinity.
fn num(v: Option<f64>) -> Json {
    v.filter(|v| v.is_finite()).map_or(Json::Null, Json::from)
}

/// NBIRTH: the node is online in a new session (its bdSeq) and the birth's values are
/// the newest.
fn on_birth(node: &mut Node, p: &Payload, now_ms: u64) -> Outcome {
    node.online = true;
    node.bdseq = uint(p, BDSEQ);
    node.birth_ms = Some(now_ms);
    node.death_ms = None;
    node.births += 1;
    // The birth's sample is the newest: what follows replays older messages
    // (message_seq up to the birth's) before live ones.
    node.latest.take(p);
    Outcome::Birth
}

/// NDATA: counted; its values taken unless an older replayed message; a session whose
/// birth was not seen comes online with bdSeq unknown.
fn on_data(node: &mut Node, p: &Payload) -> Outcome {
    node.data += 1;
    if !node.online {
        // A session whose birth this view did not see: alive, bdSeq unknown.
        node.online = true;
        node.bdseq = None;
        // Its message_seq may have started again (a new spool): take its values.
        node.latest.message_seq = None;
    }
    let newer = match (uint(p, MESSAGE_SEQ), node.latest.message_seq) {
        (Some(new), Some(held)) => new > held,
        _ => true,
    };
    if newer {
        node.latest.take(p);
    }
    Outcome::Data
}

/// NDEATH: ends the live session when its bdSeq is the session's, else a stale death;
/// `None` for a death without bdSeq (malformed).
fn on_death(node: &mut Node, p: &Payload, now_ms: u64) -> Option<Outcome> {
    let bd = uint(p, BDSEQ)?;
    let current = match node.bdseq {
        Some(b) => b == bd,
        // Session of unknown bdSeq: any death but the one already seen.
        None => node.death_bdseq != Some(bd),
    };
    if node.online && current {
        node.online = false;
        node.death_ms = Some(now_ms);
        node.death_bdseq = Some(bd);
        Some(Outcome::Death)
    } else {
        node.stale_deaths += 1;
        Some(Outcome::StaleDeath)
    }
}

impl Fleet {
    /// The fleet of Sparkplug group `group`, no node seen yet.
    #[must_use]
    pub fn new(group: &str) -> Self {
        Self {
            group: group.to_owned(),
            nodes: BTreeMap::new(),
            malformed: 0,
            ignored: 0,
        }
    }

    /// The group.
    #[must_use]
    pub fn group(&self) -> &str {
        &self.group
    }

    /// The topic filter that receives every message of the group.
    #[must_use]
    pub fn topic_filter(&self) -> String {
        format!("{NAMESPACE}/{}/#", self.group)
    }

    /// A node by edge node id.
    #[must_use]
    pub fn node(&self, id: &str) -> Option<&Node> {
        self.nodes.get(id)
    }

    /// Every node, sorted by edge node id.
    pub fn nodes(&self) -> impl Iterator<Item = (&str, &Node)> {
        self.nodes.iter().map(|(k, v)| (k.as_str(), v))
    }

    /// One received message (`now_ms`: receipt time, ms since the Unix epoch).
    pub fn on_message(&mut self, topic: &str, bytes: &[u8], now_ms: u64) -> Outcome {
        let Some((kind, edge)) = self.node_topic(topic) else {
            self.ignored += 1;
            return Outcome::Ignored;
        };
        let decoded = Payload::decode(bytes).ok();
        let node = self.nodes.entry(edge.to_owned()).or_default();
        node.last_seen_ms = now_ms;
        let Some(p) = decoded else {
            node.malformed += 1;
            self.malformed += 1;
            return Outcome::Malformed;
        };
        match kind {
            "NBIRTH" => on_birth(node, &p, now_ms),
            "NDATA" => on_data(node, &p),
            _ => {
                let Some(outcome) = on_death(node, &p, now_ms) else {
                    node.malformed += 1;
                    self.malformed += 1;
                    return Outcome::Malformed;
                };
                outcome
            }
        }
    }

    /// The message kind and edge node id of a topic `spBv1.0/<group>/<kind>/<edge>` of
    /// this group with a node message kind (NBIRTH, NDATA, NDEATH); `None` for any
    /// other topic.
    fn node_topic<'t>(&self, topic: &'t str) -> Option<(&'t str, &'t str)> {
        let mut parts = topic.split('/');
        let (Some(ns), Some(group), Some(kind), Some(edge), None) = (
            parts.next(),
            parts.next(),
            parts.next(),
            parts.next(),
            parts.next(),
        ) else {
            return None;
        };
        if ns != NAMESPACE
            || group != self.group
            || edge.is_empty()
            || !matches!(kind, "NBIRTH" | "NDATA" | "NDEATH")
        {
            return None;
        }
        Some((kind, edge))
    }

    /// The machines as `GET /api/fleet` serves them: one object per edge node, sorted by
    /// id; `age_s` from `now_ms`.
    #[must_use]
    pub fn machines_json(&self, now_ms: u64) -> Json {
        Json::Array(
            self.nodes
                .iter()
                .map(|(id, n)| {
                    let l = &n.latest;
                    json!({
                        "id": id,
                        "online": n.online,
                        "state": if n.online { "online" } else { "offline" },
                        "bdseq": n.bdseq,
                        "birth_ms": n.birth_ms,
                        "death_ms": n.death_ms,
                        "last_seen_ms": n.last_seen_ms,
                        "age_s": now_ms.saturating_sub(n.last_seen_ms) as f64 / 1e3,
                        "thrust_n": num(l.thrust_n),
                        "velocity_mps": num(l.velocity_mps),
                        "displacement_m": num(l.displacement_m),
                        "mode": l.mode,
                        "safe": l.safe,
                        "safe_reason": l.safe_reason,
                        "active_faults": l.active_faults,
                        "connected": l.connected,
                        "message_seq": l.message_seq,
                        "last_event": l.last_event,
                        "dropped": l.dropped,
                        "births": n.births,
                        "data_messages": n.data,
                        "stale_deaths": n.stale_deaths,
                        "malformed": n.malformed,
                    })
                })
                .collect(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mqtt::payload::{Sample, birth, data, death, topic};
    use shield_protocol::{ControllerTelemetry, SafeReason};

    fn tel(x1: f64, safe: bool) -> ControllerTelemetry {
        ControllerTelemetry {
            x1_m: x1,
            x2_mps: 0.002,
            f_u_n: 1.2e7,
            safe: u32::from(safe),
            safe_reason: if safe {
                SafeReason::OperatorHold.as_u32()
            } else {
                SafeReason::None.as_u32()
            },
            active_faults: if safe {
                1 << SafeReason::OperatorHold.as_u32()
            } else {
                0
            },
            ..Default::default()
        }
    }

    fn sample(t: &ControllerTelemetry) -> Sample<'_> {
        Sample {
            tel: Some(t),
            connected: true,
        }
    }

    fn nbirth(x1: f64, seq: u64, bd: u64) -> Vec<u8> {
        birth(sample(&tel(x1, true)), 1, seq, bd).encode_to_vec()
    }

    fn ndata(x1: f64, seq: u64, event: &str) -> Vec<u8> {
        data(sample(&tel(x1, false)), 1, seq, event).encode_to_vec()
    }

    fn ndeath(bd: u64) -> Vec<u8> {
        death(1, bd).encode_to_vec()
    }

    fn t(kind: &str, edge: &str) -> String {
        topic("shield", kind, edge)
    }

    #[test]
    fn birth_data_death() {
        let mut f = Fleet::new("shield");
        assert_eq!(f.topic_filter(), "spBv1.0/shield/#");
        assert_eq!(
            f.on_message(&t("NBIRTH", "tbm-1"), &nbirth(1.5, 0, 3), 100),
            Outcome::Birth
        );
        let n = f.node("tbm-1").unwrap();
        assert!(n.online);
        assert_eq!(n.bdseq, Some(3));
        assert_eq!(n.birth_ms, Some(100));
        assert_eq!(n.latest.safe, Some(true));
        assert_eq!(n.latest.safe_reason.as_deref(), Some("operator hold"));
        assert_eq!(n.latest.active_faults.as_deref(), Some("operator hold"));
        assert_eq!(n.latest.displacement_m, Some(1.5));

        assert_eq!(
            f.on_message(&t("NDATA", "tbm-1"), &ndata(1.6, 1, "safe_state_exit"), 200),
            Outcome::Data
        );
        let n = f.node("tbm-1").unwrap();
        assert_eq!(n.latest.displacement_m, Some(1.6));
        assert_eq!(n.latest.velocity_mps, Some(0.002));
        assert_eq!(n.latest.thrust_n, Some(1.2e7));
        assert_eq!(n.latest.safe, Some(false));
        assert_eq!(n.latest.active_faults.as_deref(), Some(""));
        assert_eq!(n.latest.connected, Some(true));
        assert_eq!(n.latest.message_seq, Some(1));
        assert_eq!(n.latest.last_event.as_deref(), Some("safe_state_exit"));
        assert_eq!(n.last_seen_ms, 200);
        // A summary keeps the last event.
        f.on_message(&t("NDATA", "tbm-1"), &ndata(1.7, 2, ""), 300);
        let n = f.node("tbm-1").unwrap();
        assert_eq!(n.latest.last_event.as_deref(), Some("safe_state_exit"));
        assert_eq!(n.latest.message_seq, Some(2));

        assert_eq!(
            f.on_message(&t("NDEATH", "tbm-1"), &ndeath(3), 400),
            Outcome::Death
        );
        let n = f.node("tbm-1").unwrap();
        assert!(!n.online);
        assert_eq!(n.death_ms, Some(400));
        // The last values stay, marked offline.
        assert_eq!(n.latest.displacement_m, Some(1.7));
        let j = f.machines_json(1400);
        assert_eq!(j[0]["id"], "tbm-1");
        assert_eq!(j[0]["state"], "offline");
        assert_eq!(j[0]["age_s"], 1.0);
        assert_eq!(j[0]["displacement_m"], 1.7);
    }

    #[test]
    fn a_stale_death_does_not_end_the_live_session() {
        let mut f = Fleet::new("shield");
        f.on_message(&t("NBIRTH", "a"), &nbirth(1.0, 0, 7), 1);
        f.on_message(&t("NBIRTH", "a"), &nbirth(1.0, 5, 8), 2);
        // The will of the session with bdSeq 7 arrives after the new birth.
        assert_eq!(
            f.on_message(&t("NDEATH", "a"), &ndeath(7), 3),
            Outcome::StaleDeath
        );
        let n = f.node("a").unwrap();
        assert!(n.online);
        assert_eq!(n.stale_deaths, 1);
        assert_eq!(n.bdseq, Some(8));
        assert_eq!(
            f.on_message(&t("NDEATH", "a"), &ndeath(8), 4),
            Outcome::Death
        );
        assert!(!f.node("a").unwrap().online);
    }

    #[test]
    fn rebirth_after_death_is_online_with_the_new_bdseq() {
        let mut f = Fleet::new("shield");
        f.on_message(&t("NBIRTH", "a"), &nbirth(1.0, 0, 1), 1);
        f.on_message(&t("NDATA", "a"), &ndata(1.0, 10, ""), 2);
        f.on_message(&t("NDEATH", "a"), &ndeath(1), 3);
        assert!(!f.node("a").unwrap().online);
        // A restart with a fresh spool: message_seq starts again.
        assert_eq!(
            f.on_message(&t("NBIRTH", "a"), &nbirth(2.0, 0, 2), 4),
            Outcome::Birth
        );
        f.on_message(&t("NDATA", "a"), &ndata(2.5, 1, ""), 5);
        let n = f.node("a").unwrap();
        assert!(n.online);
        assert_eq!(n.bdseq, Some(2));
        assert_eq!(n.births, 2);
        assert_eq!(n.death_ms, None);
        assert_eq!(
            n.latest.displacement_m,
            Some(2.5),
            "values after the rebirth"
        );
        assert_eq!(n.latest.message_seq, Some(1));
    }

    #[test]
    fn replayed_older_messages_do_not_overwrite_newer_values() {
        let mut f = Fleet::new("shield");
        f.on_message(&t("NBIRTH", "a"), &nbirth(9.0, 20, 1), 1);
        // The spool's historical messages 18..20 follow the birth.
        for seq in 18..=20 {
            f.on_message(&t("NDATA", "a"), &ndata(1.0, seq, ""), 2);
        }
        let n = f.node("a").unwrap();
        assert_eq!(n.latest.displacement_m, Some(9.0));
        assert_eq!(n.latest.message_seq, Some(20));
        assert_eq!(n.data, 3);
        f.on_message(&t("NDATA", "a"), &ndata(9.5, 21, ""), 3);
        assert_eq!(f.node("a").unwrap().latest.displacement_m, Some(9.5));
    }

    #[test]
    fn data_without_a_seen_birth_is_online_and_a_new_death_ends_it() {
        let mut f = Fleet::new("shield");
        f.on_message(&t("NDATA", "b"), &ndata(3.0, 44, ""), 1);
        let n = f.node("b").unwrap();
        assert!(n.online);
        assert_eq!(n.bdseq, None);
        assert_eq!(
            f.on_message(&t("NDEATH", "b"), &ndeath(9), 2),
            Outcome::Death
        );
        assert!(!f.node("b").unwrap().online);
        // A death of an offline node changes nothing.
        assert_eq!(
            f.on_message(&t("NDEATH", "b"), &ndeath(10), 3),
            Outcome::StaleDeath
        );
        // Data after the death: a session whose birth was missed (the view was away).
        f.on_message(&t("NDATA", "b"), &ndata(3.5, 1, ""), 4);
        let n = f.node("b").unwrap();
        assert!(n.online);
        assert_eq!(n.latest.displacement_m, Some(3.5));
        // The will of the ended session again is stale; another one ends this session.
        assert_eq!(
            f.on_message(&t("NDEATH", "b"), &ndeath(9), 5),
            Outcome::StaleDeath
        );
        assert!(f.node("b").unwrap().online);
        assert_eq!(
            f.on_message(&t("NDEATH", "b"), &ndeath(11), 6),
            Outcome::Death
        );
        assert!(!f.node("b").unwrap().online);
    }

    #[test]
    fn unknown_topics_are_ignored() {
        let mut f = Fleet::new("shield");
        let p = nbirth(1.0, 0, 1);
        for topic in [
            "spBv1.0/other/NBIRTH/a",
            "spBv1.0/shield/DBIRTH/a/dev",
            "spBv1.0/shield/NBIRTH/a/dev",
            "spBv1.0/shield/NCMD/a",
            "spBv1.0/STATE/host",
            "spBv1.0/shield/NBIRTH/",
            "spAv1.0/shield/NBIRTH/a",
            "plain",
        ] {
            assert_eq!(f.on_message(topic, &p, 1), Outcome::Ignored, "{topic}");
        }
        assert_eq!(f.nodes().count(), 0);
        assert_eq!(f.ignored, 8);
        assert_eq!(f.machines_json(0), json!([]));
    }

    #[test]
    fn a_malformed_payload_is_counted_not_fatal() {
        let mut f = Fleet::new("shield");
        f.on_message(&t("NBIRTH", "a"), &nbirth(1.0, 0, 4), 1);
        assert_eq!(
            f.on_message(&t("NDATA", "a"), &[0xFF, 0xFF, 0xFF], 2),
            Outcome::Malformed
        );
        // An NDEATH without bdSeq cannot be matched to a session.
        let no_bd = Payload {
            timestamp: Some(1),
            ..Default::default()
        }
        .encode_to_vec();
        assert_eq!(
            f.on_message(&t("NDEATH", "a"), &no_bd, 3),
            Outcome::Malformed
        );
        let n = f.node("a").unwrap();
        assert!(n.online);
        assert_eq!(n.malformed, 2);
        assert_eq!(f.malformed, 2);
        assert_eq!(n.latest.displacement_m, Some(1.0));
        // And the next good message is taken.
        f.on_message(&t("NDATA", "a"), &ndata(1.25, 1, ""), 4);
        assert_eq!(f.node("a").unwrap().latest.displacement_m, Some(1.25));
        assert_eq!(f.machines_json(4)[0]["malformed"], 2);
    }

    #[test]
    fn machines_are_sorted_by_id_and_nan_is_null() {
        let mut f = Fleet::new("shield");
        for id in ["tbm-c", "tbm-a", "tbm-b"] {
            f.on_message(&t("NBIRTH", id), &nbirth(f64::NAN, 0, 1), 1);
        }
        let j = f.machines_json(1);
        let ids: Vec<&str> = j
            .as_array()
            .unwrap()
            .iter()
            .map(|m| m["id"].as_str().unwrap())
            .collect();
        assert_eq!(ids, ["tbm-a", "tbm-b", "tbm-c"]);
        assert_eq!(j[0]["displacement_m"], Json::Null);
        assert_eq!(j[0]["dropped"], Json::Null);
    }
}
