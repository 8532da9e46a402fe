//! The Grafana dashboard and the Prometheus rules in `deploy/grafana/` against the
//! exposition of `GET /metrics`: every `shield_*` series they query must be one that
//! `metrics_text` writes, so renaming a metric breaks this test, not a control room's
//! dashboard. Also the dashboard's structure: a uid, unique panel ids, a datasource on
//! every panel that any Grafana can bind at import.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use hmi_bridge::state::{CommandCounts, Latest, Snapshot};
use hmi_bridge::views::metrics_text;
use serde_json::Value;
use shield_protocol::{CommandMode, ControllerTelemetry, LawKind, SafeReason};

fn grafana_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("deploy")
        .join("grafana")
}

fn read(name: &str) -> String {
    let p = grafana_dir().join(name);
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// A snapshot in which every series of `/metrics` has a value: telemetry received
/// (so the controller's series are there), a positive kb2 (barrier ratio), a load
/// estimate and a ground limit (both left out while NaN).
fn full_snapshot() -> Snapshot {
    let mut tel = ControllerTelemetry {
        cycles: 10_000,
        overruns: 2,
        skipped_cycles: 3,
        rejected_measurements: 1,
        safe_state_entries: 1,
        x1_m: 0.2,
        x1d_m: 0.201,
        x2_mps: 0.004,
        x2d_mps: 0.004,
        v_set_mps: 0.004,
        f_u_n: 8.0e6,
        f_u_law_n: 8.1e6,
        p_max_n: 1.2e7,
        eta2: 0.01,
        kb2: 0.05,
        f_hat_n: 7.9e6,
        v_limit_mps: 0.006,
        mode: CommandMode::Normal.as_u32(),
        law_kind: LawKind::Backstepping.as_u32(),
        safe_reason: SafeReason::None.as_u32(),
        wake_latency_p99_ns: 90_000,
        wake_latency_max_ns: 900_000,
        compute_ns: 8_000,
        measurement_age_ns: 1_000_000,
        wake_latency_sum_ns: 10_000 * 40_000,
        ..Default::default()
    };
    tel.set_wake_latency_le(&[
        100, 2_000, 9_000, 9_800, 9_950, 9_990, 9_998, 10_000, 10_000, 10_000, 10_000,
    ]);
    Snapshot {
        now_s: 10.0,
        latest: Some(Latest {
            tel,
            rx_t_hmi_s: 9.99,
        }),
        samples_received: 500,
        schema_rejected: 0,
        subscriber_open: true,
        unix_ms: 1_700_000_000_000,
        events_rev: 0,
    }
}

/// The names of the sample lines of the exposition (histograms as `_bucket`, `_sum`,
/// `_count`), each with its `# TYPE`.
fn exposed() -> BTreeMap<String, String> {
    let text = metrics_text(&full_snapshot(), &CommandCounts::default(), &[0; 4]);
    let mut types = BTreeMap::new();
    let mut names = BTreeMap::new();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# TYPE ") {
            let (name, kind) = rest.split_once(' ').expect("# TYPE name kind");
            types.insert(name.to_owned(), kind.to_owned());
        } else if !line.starts_with('#') && !line.is_empty() {
            let name = line
                .split(['{', ' '])
                .next()
                .expect("a sample line has a name");
            let family = ["_bucket", "_sum", "_count"]
                .iter()
                .filter_map(|s| name.strip_suffix(s))
                .find(|f| types.get(*f).is_some_and(|k| k == "histogram"))
                .unwrap_or(name);
            let kind = types
                .get(family)
                .unwrap_or_else(|| panic!("{name}: sample before its # TYPE"));
            names.insert(name.to_owned(), kind.clone());
        }
    }
    // The snapshot is full: every family declared has its samples.
    for (family, kind) in &types {
        let want: Vec<String> = if kind == "histogram" {
            ["_bucket", "_sum", "_count"]
                .iter()
                .map(|s| format!("{family}{s}"))
                .collect()
        } else {
            vec![family.clone()]
        };
        for w in want {
            assert!(
                names.contains_key(&w),
                "{w} declared but not exposed:\n{text}"
            );
        }
    }
    names
}

/// Every `shield_[a-z0-9_]+` identifier in `s`.
fn shield_identifiers(s: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let bytes = s.as_bytes();
    let mut from = 0;
    while let Some(i) = s[from..].find("shield_").map(|i| i + from) {
        let starts_word = i == 0 || {
            let c = bytes[i - 1];
            !(c.is_ascii_alphanumeric() || c == b'_' || c == b':')
        };
        let end = s[i..]
            .find(|c: char| !(c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_'))
            .map_or(s.len(), |n| n + i);
        if starts_word {
            out.insert(s[i..end].to_owned());
        }
        from = end.max(i + 1);
    }
    out
}

/// The values of every `key:` in a YAML file, with block scalars (`key: |`,
/// `key: >-`) joined from their more-indented lines.
fn yaml_values(text: &str, key: &str) -> Vec<String> {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i];
        let trimmed = line.trim_start().trim_start_matches("- ");
        i += 1;
        let Some(rest) = trimmed.strip_prefix(key).and_then(|r| r.strip_prefix(':')) else {
            continue;
        };
        let rest = rest.trim();
        if rest.starts_with('|') || rest.starts_with('>') {
            let indent = line.len() - line.trim_start().len();
            let mut block = String::new();
            while i < lines.len()
                && (lines[i].trim().is_empty()
                    || lines[i].len() - lines[i].trim_start().len() > indent)
            {
                block.push_str(lines[i].trim());
                block.push('\n');
                i += 1;
            }
            out.push(block);
        } else {
            out.push(rest.to_owned());
        }
    }
    out
}

/// Every query string of the dashboard: `expr` of every target, and the `query` and
/// `definition` of the template variables, at any depth (rows' nested panels too).
fn dashboard_queries(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Object(m) => {
            for (k, v) in m {
                match (k.as_str(), v) {
                    ("expr" | "query" | "definition", Value::String(s)) => out.push(s.clone()),
                    _ => dashboard_queries(v, out),
                }
            }
        }
        Value::Array(a) => a.iter().for_each(|v| dashboard_queries(v, out)),
        _ => {}
    }
}

fn dashboard() -> Value {
    serde_json::from_str(&read("shield-thrust.json")).expect("shield-thrust.json is JSON")
}

/// Every panel, rows' collapsed panels included.
fn all_panels(d: &Value) -> Vec<&Value> {
    let mut out = Vec::new();
    let mut stack: Vec<&Value> = d["panels"]
        .as_array()
        .expect("panels")
        .iter()
        .rev()
        .collect();
    while let Some(p) = stack.pop() {
        out.push(p);
        if let Some(inner) = p["panels"].as_array() {
            stack.extend(inner.iter().rev());
        }
    }
    out
}

fn assert_all_exposed(what: &str, used: &BTreeSet<String>, exposed: &BTreeMap<String, String>) {
    let missing: Vec<&String> = used.iter().filter(|n| !exposed.contains_key(*n)).collect();
    assert!(
        missing.is_empty(),
        "{what} references series that /metrics does not expose: {missing:?}\nexposed: {:?}",
        exposed.keys().collect::<Vec<_>>()
    );
}

#[test]
fn dashboard_queries_only_exposed_metrics_and_shows_all_of_them() {
    let exposed = exposed();
    let mut queries = Vec::new();
    dashboard_queries(&dashboard(), &mut queries);
    let used: BTreeSet<String> = queries.iter().flat_map(|q| shield_identifiers(q)).collect();
    assert_all_exposed("deploy/grafana/shield-thrust.json", &used, &exposed);
    // And the other way: each family of the exposition is on the dashboard (the
    // histogram through its buckets).
    let not_shown: Vec<&String> = exposed
        .keys()
        .filter(|n| !n.ends_with("_seconds_sum") && !n.ends_with("_seconds_count"))
        .filter(|n| !used.contains(*n))
        .collect();
    assert!(
        not_shown.is_empty(),
        "exposed by /metrics but on no dashboard panel: {not_shown:?}"
    );
}

#[test]
fn alert_rules_query_only_exposed_metrics() {
    let exposed = exposed();
    let rules = read("shield-alerts.yml");
    let exprs = yaml_values(&rules, "expr");
    assert!(
        exprs.len() >= 5,
        "too few expr: in shield-alerts.yml: {exprs:?}"
    );
    let used: BTreeSet<String> = exprs.iter().flat_map(|e| shield_identifiers(e)).collect();
    for needed in [
        "shield_safe_state",
        "shield_cycle_overruns_total",
        "shield_controller_connected",
        "shield_cycle_wake_latency_seconds_bucket",
        "shield_fault_active",
    ] {
        assert!(used.contains(needed), "no rule on {needed}: {used:?}");
    }
    assert_all_exposed("deploy/grafana/shield-alerts.yml", &used, &exposed);
    // The unit tests feed the same names the exporter writes.
    let tests = read("shield-alerts.test.yml");
    let fed: BTreeSet<String> = yaml_values(&tests, "series")
        .iter()
        .flat_map(|s| shield_identifiers(s))
        .collect();
    assert!(!fed.is_empty(), "no input series in shield-alerts.test.yml");
    assert_all_exposed("deploy/grafana/shield-alerts.test.yml", &fed, &exposed);
}

#[test]
fn dashboard_has_a_uid_unique_panel_ids_and_a_datasource_everywhere() {
    let d = dashboard();
    let uid = d["uid"].as_str().expect("the dashboard has a uid");
    assert!(
        !uid.is_empty()
            && uid.len() <= 40
            && uid
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'),
        "uid {uid:?}: 1-40 characters of [A-Za-z0-9_-]"
    );
    assert!(
        d["schemaVersion"].as_u64().is_some_and(|v| v >= 36),
        "schemaVersion {}",
        d["schemaVersion"]
    );
    // No other dashboard in deploy/grafana has the same uid.
    for entry in std::fs::read_dir(grafana_dir()).expect("deploy/grafana") {
        let p = entry.expect("dir entry").path();
        if p.extension().is_some_and(|e| e == "json") && !p.ends_with("shield-thrust.json") {
            let other: Value = serde_json::from_str(&std::fs::read_to_string(&p).expect("read"))
                .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_ne!(other["uid"].as_str(), Some(uid), "{}", p.display());
        }
    }
    // The datasource is a template variable, so the JSON imports (UI or
    // provisioning) on any Grafana with a Prometheus datasource.
    let vars = d["templating"]["list"].as_array().expect("templating.list");
    assert!(
        vars.iter().any(|v| v["type"] == "datasource"
            && v["name"] == "datasource"
            && v["query"] == "prometheus"),
        "no datasource variable: {vars:?}"
    );
    assert!(
        vars.iter().any(|v| v["name"] == "instance"),
        "no instance variable for a fleet: {vars:?}"
    );
    let ds_ok = |ds: &Value| ds["uid"] == "${datasource}" && ds["type"] == "prometheus";
    let panels = all_panels(&d);
    assert!(panels.len() >= 20, "{} panels", panels.len());
    let mut ids = BTreeSet::new();
    for p in &panels {
        let title = p["title"].as_str().unwrap_or("(untitled)");
        let id = p["id"]
            .as_u64()
            .unwrap_or_else(|| panic!("panel {title:?} without a numeric id"));
        assert!(ids.insert(id), "panel id {id} twice ({title:?})");
        assert!(
            ds_ok(&p["datasource"]),
            "panel {title:?}: datasource {} is not the ${{datasource}} variable",
            p["datasource"]
        );
        for t in p["targets"].as_array().into_iter().flatten() {
            assert!(
                t["datasource"].is_null() || ds_ok(&t["datasource"]),
                "panel {title:?}: target datasource {}",
                t["datasource"]
            );
            assert!(
                t["expr"].as_str().is_some_and(|e| !e.trim().is_empty()),
                "panel {title:?}: target without expr: {t}"
            );
        }
        if p["type"] != "row" {
            assert!(
                p["targets"].as_array().is_some_and(|t| !t.is_empty()),
                "panel {title:?} has no query"
            );
        }
    }
}

#[test]
fn identifiers_and_yaml_blocks_are_read_as_meant() {
    assert_eq!(
        shield_identifiers(r#"rate(shield_a_total{job="shield-x"}[5m]) / xshield_b + shield_c1"#),
        ["shield_a_total", "shield_c1"]
            .into_iter()
            .map(String::from)
            .collect()
    );
    let y = "  - alert: A\n    expr: |\n      shield_a == 1\n        and shield_b\n    for: 1m\n  - expr: shield_c > 0\n";
    assert_eq!(
        yaml_values(y, "expr"),
        vec![
            "shield_a == 1\nand shield_b\n".to_owned(),
            "shield_c > 0".to_owned()
        ]
    );
}
