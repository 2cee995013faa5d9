//! File formats the service and the CLI write, each from data already read and checked: the
//! export tables (`export`: CSV and Arrow IPC of an experiment's records and a sweep's grouped
//! table), the field's dataset formats (`datasets`: imitation's and Minari's, in a tar archive
//! or a directory), and SVG charts (`svg`). Nothing here reads the database or answers a
//! request: the rooms above hand it what to write.

pub mod datasets;
pub mod export;
pub mod svg;
