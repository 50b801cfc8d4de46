//! Records to and from a CSV file, one row each: what the analyses write and `hobble report`
//! reads back to redraw their tables and figures.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{de::DeserializeOwned, Serialize};

/// Writes `rows` to `path` with a header row, atomically.
pub fn write<T: Serialize>(path: &Path, rows: &[T]) -> Result<()> {
    let mut writer = csv::Writer::from_writer(Vec::new());
    for row in rows {
        writer
            .serialize(row)
            .with_context(|| format!("a row of {}", path.display()))?;
    }
    let bytes = writer.into_inner().context("finishing the CSV")?;
    crate::atomic_file::write(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

/// Every row of `path`.
pub fn read<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    reader
        .deserialize()
        .collect::<Result<Vec<T>, _>>()
        .with_context(|| format!("reading {}", path.display()))
}
