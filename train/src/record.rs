//! The training record: what a weights folder was trained on and how it
//! measured (data, settings, losses, metrics, times), in a JSON file beside
//! the config that serving reads (`phy_ldm.training.json` beside
//! `phy_ldm.json`, `control.training.json` beside `control.json`).
//!
//! Folders written before the split carried the record inline, as the
//! config's `training` key; [`read`] falls back to it, and the next
//! [`write`] moves it out. The service never reads a record to start.

use std::path::{Path, PathBuf};

use serde_json::Value;

/// Errors reading or writing a record.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The file is not JSON.
    #[error("{path}: not JSON: {message}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
}

fn read_json(path: &Path) -> Result<Option<Value>, RecordError> {
    match std::fs::read(path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| RecordError::Corrupt {
                path: path.to_path_buf(),
                message: e.to_string(),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(RecordError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

/// The record of `dir`: `record_file`, else the legacy `training` key of
/// `config_file`, else an empty object. Reads at most two small files.
pub fn read(dir: &Path, config_file: &str, record_file: &str) -> Result<Value, RecordError> {
    if let Some(v) = read_json(&dir.join(record_file))? {
        return Ok(v);
    }
    let legacy = read_json(&dir.join(config_file))?
        .and_then(|mut c| c.get_mut("training").map(Value::take))
        .filter(|v| !v.is_null());
    Ok(legacy.unwrap_or_else(|| Value::Object(Default::default())))
}

/// Writes `record` to `dir/record_file`, pretty-printed.
pub fn write(dir: &Path, record_file: &str, record: &Value) -> Result<(), RecordError> {
    let path = dir.join(record_file);
    let io = |source| RecordError::Io {
        path: path.clone(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    // Plain JSON values always serialise.
    let bytes = serde_json::to_vec_pretty(record).unwrap_or_default();
    std::fs::write(&path, bytes).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_file_wins_over_the_legacy_key_and_an_absent_one_is_empty() {
        let dir = std::env::temp_dir().join(format!("phytac-record-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let config = r#"{"format_version": 5, "training": {"steps": 7}}"#;
        std::fs::write(dir.join("c.json"), config).unwrap();
        assert_eq!(read(&dir, "c.json", "c.training.json").unwrap()["steps"], 7);
        write(&dir, "c.training.json", &serde_json::json!({"steps": 9})).unwrap();
        assert_eq!(read(&dir, "c.json", "c.training.json").unwrap()["steps"], 9);
        assert_eq!(
            read(&dir, "none.json", "none.training.json").unwrap(),
            serde_json::json!({})
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
