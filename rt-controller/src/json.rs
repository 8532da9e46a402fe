//! The JSON form of numbers and metrics: the service's run summary and the
//! workbench's `summary.json` and `campaign.json` write them alike.

use serde_json::{Map, Value, json};
use shield_control::metrics::Metrics;

/// A JSON number, or null for NaN / infinity (JSON has neither).
pub fn num(v: f64) -> Value {
    serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number)
}

/// The SPEC metrics as a JSON object under their documented keys.
pub fn metrics_json(m: &Metrics) -> Map<String, Value> {
    let mut o = Map::new();
    for (k, v) in m.fields() {
        o.insert(k.to_string(), num(v));
    }
    o.insert("safe_state_entries".into(), json!(m.safe_state_entries));
    o.insert("samples".into(), json!(m.samples));
    o
}
