//! Writing calibration results back into a configuration file, keeping every other line and
//! comment: the one write-back every calibration command uses.
//!
//! The edit is applied to the parsed document (`toml_edit`), the result is validated as the
//! daemon would load it, and only then written — to a temporary file beside the original that
//! is renamed over it, so a crash or a full disk never leaves a half-written configuration.

use std::path::Path;

use super::{Config, ConfigError};

/// Why a configuration file could not be edited.
#[derive(Debug, thiserror::Error)]
pub enum EditError {
    /// Reading or writing failed.
    #[error("cannot {what} {path}: {source}")]
    Io {
        /// What was attempted ("read", "write", "replace").
        what: &'static str,
        /// The file.
        path: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not TOML at all.
    #[error("{path} is not valid TOML: {message}")]
    Syntax {
        /// The file.
        path: std::path::PathBuf,
        /// The parser's message.
        message: String,
    },
    /// The edited file would not load; nothing was written.
    #[error("the edited configuration would be refused, so {path} was left as it was: {source}")]
    Invalid {
        /// The file.
        path: std::path::PathBuf,
        /// Why it would be refused.
        source: ConfigError,
    },
}

/// A TOML document being edited.
pub type Document = toml_edit::DocumentMut;

/// A value in a [`Document`].
pub type Item = toml_edit::Item;

/// An integer item.
#[must_use]
pub fn integer(v: i64) -> Item {
    toml_edit::value(v)
}

/// A float item.
#[must_use]
pub fn float(v: f64) -> Item {
    toml_edit::value(v)
}

/// The table at dotted `path` (`"camera.lens"`), created (as a standard table) where missing.
pub fn table<'a>(doc: &'a mut Document, path: &str) -> &'a mut toml_edit::Table {
    let mut t = doc.as_table_mut();
    for part in path.split('.') {
        let item = t.entry(part).or_insert_with(toml_edit::table);
        if !item.is_table() {
            *item = toml_edit::table();
        }
        t = item
            .as_table_mut()
            .unwrap_or_else(|| unreachable!("made a table above"));
    }
    t
}

/// A TOML array of floats.
#[must_use]
pub fn floats(values: &[f64]) -> Item {
    toml_edit::value(values.iter().copied().collect::<toml_edit::Array>())
}

/// Applies `change` to the file at `path`, validates the result and replaces the file
/// atomically. Returns the configuration as it now loads.
///
/// # Errors
/// [`EditError`]; the file is unchanged on every error.
pub fn edit(path: &Path, change: impl FnOnce(&mut Document)) -> Result<Config, EditError> {
    let io = |what, source| EditError::Io {
        what,
        path: path.to_owned(),
        source,
    };
    let text = std::fs::read_to_string(path).map_err(|e| io("read", e))?;
    let mut doc: Document = text
        .parse()
        .map_err(|e: toml_edit::TomlError| EditError::Syntax {
            path: path.to_owned(),
            message: e.to_string().trim_end().replace('\n', " | "),
        })?;
    change(&mut doc);
    let new_text = doc.to_string();
    let cfg = Config::from_toml(&new_text, path).map_err(|source| EditError::Invalid {
        path: path.to_owned(),
        source,
    })?;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let write = || -> std::io::Result<()> {
        use std::io::Write as _;
        let mut f = std::fs::File::create(&tmp)?;
        // Keep the original's permissions (a root-owned 0644 file stays so).
        if let Ok(meta) = std::fs::metadata(path) {
            f.set_permissions(meta.permissions())?;
        }
        f.write_all(new_text.as_bytes())?;
        f.sync_all()
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_file(&tmp);
        return Err(io("write", e));
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io("replace", e)
    })?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str, text: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("focusd-edit-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("focusd.toml");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn an_edit_keeps_comments_and_other_keys() {
        let p = scratch("keep", "# my robot\n[sim]\nseed = 3 # lucky\n");
        let cfg = edit(&p, |doc| {
            table(doc, "camera.lens")["focal-length-mm"] = toml_edit::value(3.7);
            let t = table(doc, "camera.lens");
            t["control-min"] = toml_edit::value(0);
            t["control-max"] = toml_edit::value(250);
            t["sensor-distance-at-min-mm"] = toml_edit::value(3.72);
            t["sensor-distance-at-max-mm"] = toml_edit::value(3.9);
            table(doc, "sweep")["settle-frames"] = toml_edit::value(2);
        })
        .unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(
            text.contains("# my robot") && text.contains("seed = 3 # lucky"),
            "{text}"
        );
        assert_eq!(cfg.sim.seed, 3);
        assert_eq!(cfg.sweep.settle_frames, 2);
        assert_eq!(cfg.camera.lens.map(|l| l.control_max), Some(250));
    }

    #[test]
    fn an_edit_that_would_not_load_leaves_the_file_alone() {
        let original = "[sweep]\nslices = 4\n";
        let p = scratch("refuse", original);
        let err = edit(&p, |doc| {
            table(doc, "sweep")["settle-frames"] = toml_edit::value(1000);
        })
        .unwrap_err();
        assert!(err.to_string().contains("sweep.settle-frames"), "{err}");
        assert_eq!(std::fs::read_to_string(&p).unwrap(), original);
        let mut tmp = p.as_os_str().to_owned();
        tmp.push(".tmp");
        assert!(!std::path::Path::new(&tmp).exists());
    }
}
