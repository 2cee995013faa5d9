//! An experiment's records as flat tables that pandas, polars or R read as they are: CSV and
//! Arrow IPC (the Feather v2 file), one schema for both, built from the experiment's full view
//! (what `GET /experiments/{id}` returns).
//!
//! - `iterations`: one row per IRL iteration — `experiment`, `iteration`, `t`, `seconds`,
//!   `backend`, `kernel`, `selected` (the deployed iteration), then `w_0 … w_{d−1}`,
//!   `mu_0 …`, `mu_std_0 …` (φ's d entries).
//! - `dqn`: one row per DQN training episode — `experiment`, `iteration`, `episode`,
//!   `return`, `loss`, `epsilon`.
//! - `steps`: one row per step of the final evaluation's cases — `experiment`, `evaluation`,
//!   `agent`, `case` (its index), `seed`, `step`, the camera reading `cx`, `cy`, `ugv_x`,
//!   `ugv_y`, `ra_i`, `ra_a`, `in_view`, and the step's `distance_error` (px) and
//!   `radius_error` (px²) as the evaluation measures them.
//!
//! Missing values (a backend not recorded, a t the first iteration lacks) are empty in CSV and
//! null in Arrow.

use std::sync::Arc;

use anyhow::{Context as _, Result, anyhow, bail};
use arrow_array::{
    ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray, UInt64Array,
};
use serde_json::Value;

/// The tables an experiment exports.
pub const TABLES: [&str; 3] = ["iterations", "dqn", "steps"];

/// One column of a table.
#[derive(Debug, Clone, PartialEq)]
pub enum Column {
    /// Floating point.
    Float(Vec<Option<f64>>),
    /// Signed integers.
    Int(Vec<i64>),
    /// Unsigned integers (world seeds, which use all 64 bits).
    Unsigned(Vec<u64>),
    /// Text.
    Text(Vec<Option<String>>),
    /// Flags.
    Flag(Vec<bool>),
}

impl Column {
    fn len(&self) -> usize {
        match self {
            Column::Float(v) => v.len(),
            Column::Int(v) => v.len(),
            Column::Unsigned(v) => v.len(),
            Column::Text(v) => v.len(),
            Column::Flag(v) => v.len(),
        }
    }

    fn cell(&self, row: usize) -> String {
        match self {
            Column::Float(v) => v[row].map_or_else(String::new, |x| format!("{x:?}")),
            Column::Int(v) => v[row].to_string(),
            Column::Unsigned(v) => v[row].to_string(),
            Column::Text(v) => v[row].as_deref().map_or_else(String::new, quoted),
            Column::Flag(v) => if v[row] { "true" } else { "false" }.to_owned(),
        }
    }

    fn array(&self) -> ArrayRef {
        match self {
            Column::Float(v) => Arc::new(Float64Array::from(v.clone())),
            Column::Int(v) => Arc::new(Int64Array::from(v.clone())),
            Column::Unsigned(v) => Arc::new(UInt64Array::from(v.clone())),
            Column::Text(v) => Arc::new(StringArray::from(v.clone())),
            Column::Flag(v) => Arc::new(BooleanArray::from(v.clone())),
        }
    }
}

/// A CSV field: quoted when it holds a comma, a quote or a line break (RFC 4180).
fn quoted(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

/// A table: named columns of one length.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Table {
    /// Column names and columns, in order.
    pub columns: Vec<(String, Column)>,
}

impl Table {
    fn push(&mut self, name: impl Into<String>, column: Column) {
        self.columns.push((name.into(), column));
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.columns.first().map_or(0, |(_, c)| c.len())
    }

    /// The table as CSV: a header row, then one line per row. Floats are written so that they
    /// read back to the same `f64`.
    pub fn csv(&self) -> Vec<u8> {
        let mut out = String::new();
        let header: Vec<String> = self.columns.iter().map(|(name, _)| quoted(name)).collect();
        out.push_str(&header.join(","));
        out.push('\n');
        for row in 0..self.rows() {
            let cells: Vec<String> = self.columns.iter().map(|(_, c)| c.cell(row)).collect();
            out.push_str(&cells.join(","));
            out.push('\n');
        }
        out.into_bytes()
    }

    /// The table as an Arrow IPC file (Feather v2: `pyarrow.feather.read_table`,
    /// `pandas.read_feather`, `polars.read_ipc`).
    pub fn arrow(&self) -> Result<Vec<u8>> {
        let batch = RecordBatch::try_from_iter_with_nullable(
            self.columns.iter().map(|(name, column)| (name.as_str(), column.array(), true)),
        )?;
        let mut bytes = Vec::new();
        {
            let mut writer = arrow_ipc::writer::FileWriter::try_new(&mut bytes, &batch.schema())?;
            writer.write(&batch)?;
            writer.finish()?;
        }
        Ok(bytes)
    }
}

/// Table `name` of the experiment whose full view is `view`.
pub fn table(view: &Value, name: &str) -> Result<Table> {
    match name {
        "iterations" => iterations(view),
        "dqn" => dqn(view),
        "steps" => steps(view),
        other => bail!("table: {}, got {other:?}", TABLES.join(", ")),
    }
}

/// A sweep's grouped table (from its view, what `GET /sweeps/{id}` returns): one row per grid
/// point, task and role — `sweep`, `point`, `comparison`, one column per axis (named by its
/// path: numbers where every value on the axis is one, else the value's JSON text), `task`,
/// `role`, `runs`, then for `distance`, `radius`, `distance_ratio`, `radius_ratio`, `in_view`
/// and `p90` the `_n`, `_mean`, `_sd`, `_min` and `_max` over seeds, `worst_max`,
/// `lost_share`, `best`, `p_vs_best` and `differs_from_best` (empty for the demonstrator).
pub fn sweep_table(view: &Value) -> Result<Table> {
    let sweep = id_of(view);
    let rows = view["rows"].as_array().map(Vec::as_slice).unwrap_or_default();
    let mut table = Table::default();
    table.push("sweep", Column::Text(vec![Some(sweep); rows.len()]));
    table.push(
        "point",
        Column::Int(rows.iter().map(|r| r["point"].as_i64().unwrap_or(0)).collect()),
    );
    table.push("comparison", Column::Text(rows.iter().map(|r| text(&r["comparison"])).collect()));
    for axis in view["axes"].as_array().map(Vec::as_slice).unwrap_or_default() {
        let path = axis["path"].as_str().context("a sweep axis without a path")?;
        let values: Vec<&Value> = rows.iter().map(|r| &r["values"][path]).collect();
        let column = if values.iter().all(|v| v.is_number()) {
            Column::Float(values.iter().map(|v| v.as_f64()).collect())
        } else {
            Column::Text(
                values
                    .iter()
                    .map(|v| {
                        if v.is_null() {
                            None
                        } else {
                            Some(v.as_str().map_or_else(|| v.to_string(), str::to_owned))
                        }
                    })
                    .collect(),
            )
        };
        table.push(path, column);
    }
    table.push("task", Column::Text(rows.iter().map(|r| text(&r["task"])).collect()));
    table.push("role", Column::Text(rows.iter().map(|r| text(&r["role"])).collect()));
    table.push("runs", Column::Int(rows.iter().map(|r| r["runs"].as_i64().unwrap_or(0)).collect()));
    for figure in ["distance", "radius", "distance_ratio", "radius_ratio", "in_view", "p90"] {
        table.push(
            format!("{figure}_n"),
            Column::Int(rows.iter().map(|r| r[figure]["n"].as_i64().unwrap_or(0)).collect()),
        );
        for part in ["mean", "sd", "min", "max"] {
            table.push(
                format!("{figure}_{part}"),
                Column::Float(rows.iter().map(|r| r[figure][part].as_f64()).collect()),
            );
        }
    }
    table.push(
        "worst_max",
        Column::Float(rows.iter().map(|r| r["worst"]["max"].as_f64()).collect()),
    );
    table
        .push("lost_share", Column::Float(rows.iter().map(|r| r["lost_share"].as_f64()).collect()));
    let flag = |r: &Value, key: &str| r[key].as_bool().map(|b| b.to_string());
    table.push("best", Column::Text(rows.iter().map(|r| flag(r, "best")).collect()));
    table.push("p_vs_best", Column::Float(rows.iter().map(|r| r["p_vs_best"].as_f64()).collect()));
    table.push(
        "differs_from_best",
        Column::Text(rows.iter().map(|r| flag(r, "differs_from_best")).collect()),
    );
    Ok(table)
}

fn id_of(view: &Value) -> String {
    view["id"].as_str().map_or_else(|| view["id"].to_string(), str::to_owned)
}

fn floats(value: &Value, what: &str) -> Result<Vec<f64>> {
    match value {
        Value::Null => Ok(Vec::new()),
        Value::Array(items) => items
            .iter()
            .map(|v| v.as_f64().ok_or_else(|| anyhow!("{what}: a number, got {v}")))
            .collect(),
        other => bail!("{what}: a list of numbers, got {other}"),
    }
}

fn text(value: &Value) -> Option<String> {
    value.as_str().map(str::to_owned)
}

/// The `iterations` table.
pub fn iterations(view: &Value) -> Result<Table> {
    let experiment = id_of(view);
    let items = view["iterations"].as_array().map(Vec::as_slice).unwrap_or_default();
    let selected = view["selected"].as_i64();
    let mut vectors: Vec<[Vec<f64>; 3]> = Vec::with_capacity(items.len());
    for (row, item) in items.iter().enumerate() {
        vectors.push([
            floats(&item["w"], &format!("iterations[{row}].w"))?,
            floats(&item["mu"], &format!("iterations[{row}].mu"))?,
            floats(&item["mu_std"], &format!("iterations[{row}].mu_std"))?,
        ]);
    }
    let width = |k: usize| vectors.iter().map(|v| v[k].len()).max().unwrap_or(0);
    let mut table = Table::default();
    table.push("experiment", Column::Text(vec![Some(experiment); items.len()]));
    table.push(
        "iteration",
        Column::Int(items.iter().map(|i| i["index"].as_i64().unwrap_or(0)).collect()),
    );
    table.push("t", Column::Float(items.iter().map(|i| i["t"].as_f64()).collect()));
    table.push("seconds", Column::Float(items.iter().map(|i| i["seconds"].as_f64()).collect()));
    table.push("backend", Column::Text(items.iter().map(|i| text(&i["backend"])).collect()));
    table.push("kernel", Column::Text(items.iter().map(|i| text(&i["kernel"])).collect()));
    table.push(
        "selected",
        Column::Flag(
            items.iter().map(|i| selected.is_some() && i["index"].as_i64() == selected).collect(),
        ),
    );
    for (k, prefix) in ["w", "mu", "mu_std"].iter().enumerate() {
        for j in 0..width(k) {
            table.push(
                format!("{prefix}_{j}"),
                Column::Float(vectors.iter().map(|v| v[k].get(j).copied()).collect()),
            );
        }
    }
    Ok(table)
}

/// The `dqn` table.
pub fn dqn(view: &Value) -> Result<Table> {
    let experiment = id_of(view);
    let (mut iteration, mut episode) = (Vec::new(), Vec::new());
    let (mut returns, mut losses, mut epsilons) = (Vec::new(), Vec::new(), Vec::new());
    for (row, item) in
        view["iterations"].as_array().map(Vec::as_slice).unwrap_or_default().iter().enumerate()
    {
        let curve = &item["dqn"];
        let r = floats(&curve["returns"], &format!("iterations[{row}].dqn.returns"))?;
        let l = floats(&curve["losses"], &format!("iterations[{row}].dqn.losses"))?;
        let e = floats(&curve["epsilons"], &format!("iterations[{row}].dqn.epsilons"))?;
        for k in 0..r.len().max(l.len()).max(e.len()) {
            iteration.push(item["index"].as_i64().unwrap_or(0));
            episode.push(i64::try_from(k).context("episode index")?);
            returns.push(r.get(k).copied());
            losses.push(l.get(k).copied());
            epsilons.push(e.get(k).copied());
        }
    }
    let mut table = Table::default();
    table.push("experiment", Column::Text(vec![Some(experiment); iteration.len()]));
    table.push("iteration", Column::Int(iteration));
    table.push("episode", Column::Int(episode));
    table.push("return", Column::Float(returns));
    table.push("loss", Column::Float(losses));
    table.push("epsilon", Column::Float(epsilons));
    Ok(table)
}

/// The `steps` table (empty before the final evaluation has results).
pub fn steps(view: &Value) -> Result<Table> {
    let experiment = id_of(view);
    let evaluation = &view["evaluation"];
    let evaluation_id = text(&evaluation["id"]);
    let agent = text(&evaluation["agent"]);
    let mut table = Table::default();
    let names = ["cx", "cy", "ugv_x", "ugv_y", "ra_i", "ra_a"];
    let mut case = Vec::new();
    let mut seed = Vec::new();
    let mut step = Vec::new();
    let mut readings: Vec<Vec<Option<f64>>> = vec![Vec::new(); names.len()];
    let mut in_view = Vec::new();
    let (mut distance, mut radius) = (Vec::new(), Vec::new());
    for (index, result) in
        evaluation["results"].as_array().map(Vec::as_slice).unwrap_or_default().iter().enumerate()
    {
        let case_seed = match &result["case"]["seed"] {
            Value::String(s) => s.parse::<u64>().ok(),
            other => other.as_u64(),
        }
        .ok_or_else(|| anyhow!("evaluation.results[{index}].case.seed: not a seed"))?;
        let points = result["trajectory"].as_array().map(Vec::as_slice).unwrap_or_default();
        for (k, point) in points.iter().enumerate() {
            let values: Vec<Option<f64>> = names.iter().map(|n| point[*n].as_f64()).collect();
            case.push(i64::try_from(index).context("case index")?);
            seed.push(case_seed);
            step.push(i64::try_from(k).context("step index")?);
            // A reading the record lacks leaves its errors missing, not NaN.
            let reading: Option<Vec<f64>> = values.iter().copied().collect();
            distance.push(
                reading.as_ref().map(|r| abs_core::metrics::distance_error(r[0], r[1], r[2], r[3])),
            );
            radius.push(reading.as_ref().map(|r| abs_core::metrics::radius_error(r[4], r[5])));
            for (column, value) in readings.iter_mut().zip(values) {
                column.push(value);
            }
            in_view.push(point["in_view"].as_bool().unwrap_or(false));
        }
    }
    let rows = case.len();
    table.push("experiment", Column::Text(vec![Some(experiment); rows]));
    table.push("evaluation", Column::Text(vec![evaluation_id; rows]));
    table.push("agent", Column::Text(vec![agent; rows]));
    table.push("case", Column::Int(case));
    table.push("seed", Column::Unsigned(seed));
    table.push("step", Column::Int(step));
    for (name, column) in names.iter().zip(readings) {
        table.push(*name, Column::Float(column));
    }
    table.push("in_view", Column::Flag(in_view));
    table.push("distance_error", Column::Float(distance));
    table.push("radius_error", Column::Float(radius));
    Ok(table)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn view() -> Value {
        json!({
            "id": "7", "selected": 1,
            "iterations": [
                {"index": 0, "t": null, "w": [0.5, -0.5], "mu": [1.0, 0.0], "mu_std": [0.0, 0.0],
                 "dqn": {"returns": [], "losses": [], "epsilons": []}, "seconds": 0.25, "backend": null, "kernel": null},
                {"index": 1, "t": 0.1, "w": [0.25, 0.75], "mu": [0.5, 0.5], "mu_std": [0.1, 0.2],
                 "dqn": {"returns": [-1.5, -0.5], "losses": [0.0, 0.125], "epsilons": [0.1, 0.1]},
                 "seconds": 1.5, "backend": "native", "kernel": "avx2"}
            ],
            "evaluation": {"id": "3", "agent": "apprentice", "results": [
                {"case": {"seed": "18446744073709551615"}, "trajectory": [
                    {"cx": 320.0, "cy": 240.0, "ugv_x": 323.0, "ugv_y": 244.0, "ra_i": 90.0, "ra_a": 92.0, "in_view": true}
                ]}
            ]}
        })
    }

    #[test]
    fn iterations_are_one_row_each_with_phis_entries_as_columns() {
        let table = iterations(&view()).unwrap();
        let names: Vec<&str> = table.columns.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "experiment",
                "iteration",
                "t",
                "seconds",
                "backend",
                "kernel",
                "selected",
                "w_0",
                "w_1",
                "mu_0",
                "mu_1",
                "mu_std_0",
                "mu_std_1"
            ]
        );
        let csv = String::from_utf8(table.csv()).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[1], "7,0,,0.25,,,false,0.5,-0.5,1.0,0.0,0.0,0.0");
        assert_eq!(lines[2], "7,1,0.1,1.5,native,avx2,true,0.25,0.75,0.5,0.5,0.1,0.2");
    }

    #[test]
    fn the_dqn_curve_is_long_and_the_steps_carry_their_errors_and_full_seeds() {
        let curve = dqn(&view()).unwrap();
        assert_eq!(curve.rows(), 2);
        assert_eq!(
            String::from_utf8(curve.csv()).unwrap().lines().nth(2),
            Some("7,1,1,-0.5,0.125,0.1")
        );
        let steps = steps(&view()).unwrap();
        let csv = String::from_utf8(steps.csv()).unwrap();
        assert_eq!(
            csv.lines().nth(1),
            Some(
                "7,3,apprentice,0,18446744073709551615,0,320.0,240.0,323.0,244.0,90.0,92.0,true,5.0,4.0"
            )
        );
        let bytes = steps.arrow().unwrap();
        let reader =
            arrow_ipc::reader::FileReader::try_new(std::io::Cursor::new(bytes), None).unwrap();
        let batch = reader.into_iter().next().unwrap().unwrap();
        assert_eq!(batch.num_rows(), 1);
        assert_eq!(
            batch.schema().field_with_name("seed").unwrap().data_type(),
            &arrow_schema::DataType::UInt64
        );
    }

    #[test]
    fn text_that_would_break_a_csv_row_is_quoted() {
        assert_eq!(quoted("a,b"), "\"a,b\"");
        assert_eq!(quoted("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(quoted("plain"), "plain");
        assert!(table(&view(), "nope").unwrap_err().to_string().contains("iterations, dqn, steps"));
    }
}
