//! File names: `{prefix}-{run_id}-{index:05}.mcap`.
//!
//! The prefix may not contain `-`, so a name splits unambiguously: the prefix ends at the first
//! `-`, the index starts after the last one, and the run id (which may contain `-`, e.g. a
//! UUID) is what lies between.

/// File name extension of recordings.
pub(crate) const EXTENSION: &str = "mcap";

/// Parts of a recording file name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct FileName {
    pub prefix: String,
    pub run_id: String,
    pub index: u32,
}

/// The file name of file `index` of run `run_id`.
pub(crate) fn file_name(prefix: &str, run_id: &str, index: u32) -> String {
    format!("{prefix}-{run_id}-{index:05}.{EXTENSION}")
}

/// Splits a recording file name; `None` when it does not follow the pattern.
pub(crate) fn parse_file_name(name: &str) -> Option<FileName> {
    let stem = name.strip_suffix(".mcap")?;
    let (prefix, rest) = stem.split_once('-')?;
    let (run_id, index) = rest.rsplit_once('-')?;
    if prefix.is_empty() || run_id.is_empty() || index.len() < 5 {
        return None;
    }
    if !index.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    Some(FileName {
        prefix: prefix.to_owned(),
        run_id: run_id.to_owned(),
        index: index.parse().ok()?,
    })
}

fn name_chars_ok(s: &str, allow_dash: bool) -> bool {
    s.bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'.' || (allow_dash && b == b'-'))
}

/// Why `prefix` cannot be a file prefix, if it cannot.
pub(crate) fn check_prefix(prefix: &str) -> Option<String> {
    if prefix.is_empty() || !name_chars_ok(prefix, false) {
        return Some(format!(
            "file prefix {prefix:?} must be non-empty and use only ASCII letters, digits, '_' and '.'"
        ));
    }
    None
}

/// Why `run_id` cannot be a run id, if it cannot.
pub(crate) fn check_run_id(run_id: &str) -> Option<String> {
    if run_id.is_empty() || !name_chars_ok(run_id, true) || run_id.starts_with('.') {
        return Some(format!(
            "run id {run_id:?} must be non-empty and use only ASCII letters, digits, '_', '.' and '-'"
        ));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let n = file_name("bb", "2025-06-01T10.00-ab", 7);
        assert_eq!(n, "bb-2025-06-01T10.00-ab-00007.mcap");
        assert_eq!(
            parse_file_name(&n),
            Some(FileName {
                prefix: "bb".into(),
                run_id: "2025-06-01T10.00-ab".into(),
                index: 7
            })
        );
        assert_eq!(
            parse_file_name("bb-run-123456.mcap").map(|f| f.index),
            Some(123_456)
        );
    }

    #[test]
    fn rejects_other_names() {
        for n in [
            "bb-run.mcap",
            "bb-run-0001.mcap",
            "bb--00001.mcap",
            "bb-run-0000x.mcap",
            "x.txt",
        ] {
            assert_eq!(parse_file_name(n), None, "{n}");
        }
        assert!(check_prefix("a-b").is_some());
        assert!(check_prefix("").is_some());
        assert!(check_prefix("blackbox").is_none());
        assert!(check_run_id("a/b").is_some());
        assert!(check_run_id("0f9c-11").is_none());
    }
}
