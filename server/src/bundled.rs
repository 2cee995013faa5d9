//! The bundled demonstration sets of `data/`, compiled into the binary so `abs reproduce`
//! (and later `abs up`) work from any directory.

use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use anyhow::{Context, Result};

/// The files, by task name.
pub const FILES: [(&str, &[u8]); 4] = [
    ("fixed-altitude", include_bytes!("../../data/fixed-altitude.json")),
    ("climb", include_bytes!("../../data/climb.json")),
    ("descend", include_bytes!("../../data/descend.json")),
    ("combined", include_bytes!("../../data/combined.json")),
];

/// Every bundled set, parsed and validated.
pub fn all() -> Result<Vec<DemonstrationSet>> {
    FILES
        .iter()
        .map(|(name, bytes)| {
            demonstration::read(Format::Json, bytes, &ReadOptions::default())
                .with_context(|| format!("bundled data/{name}.json"))
        })
        .collect()
}
