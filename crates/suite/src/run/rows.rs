//! The rows of `eval.csv` and `train.csv`, read and written by column name (serde + csv).
//! Numbers are written as Rust prints them (shortest round-trip form), wall-clock seconds
//! with millisecond precision, success as 1, 0 or empty.

use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::run::{SCHEMA_VERSION, write_atomic};
use crate::{Result, SuiteError};

/// Which run a row belongs to: the first columns of every row.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct RunKey {
    pub suite: String,
    pub task: String,
    pub algo: String,
    pub seed: u64,
}

/// One evaluation episode: a row of eval.csv.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalRow {
    pub schema: u32,
    pub suite: String,
    pub task: String,
    pub algo: String,
    pub seed: u64,
    /// The step on the learning curve that this evaluation answers: the multiple of
    /// `eval_every` (or the budget) it was due at. Empty in rows of schema 1, which were
    /// evaluated at that env step exactly.
    #[serde(default, serialize_with = "maybe_u64")]
    pub nominal_step: Option<u64>,
    /// Env steps collected when it ran, which the training loop may take past the nominal step
    /// (TD-MPC's reference evaluates after the episode that starts there).
    pub env_step: u64,
    pub agent_step: u64,
    pub episode: usize,
    #[serde(rename = "return", serialize_with = "shortest")]
    pub ret: f64,
    #[serde(serialize_with = "flag", deserialize_with = "read_flag")]
    pub success: Option<bool>,
    pub length: u64,
    #[serde(serialize_with = "millis")]
    pub wall_s: f64,
}

/// One training episode, with the mean losses of the updates that followed it: a row of
/// train.csv. A loss is empty where the algorithm has no such loss or no update ran.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainRow {
    pub schema: u32,
    pub suite: String,
    pub task: String,
    pub algo: String,
    pub seed: u64,
    pub episode: u64,
    pub env_step: u64,
    pub agent_step: u64,
    #[serde(rename = "return", serialize_with = "shortest")]
    pub ret: f64,
    pub length: u64,
    pub updates: usize,
    #[serde(serialize_with = "maybe_shortest")]
    pub consistency_loss: Option<f64>,
    #[serde(serialize_with = "maybe_shortest")]
    pub reward_loss: Option<f64>,
    #[serde(serialize_with = "maybe_shortest")]
    pub value_loss: Option<f64>,
    #[serde(serialize_with = "maybe_shortest")]
    pub pi_loss: Option<f64>,
    #[serde(serialize_with = "maybe_shortest")]
    pub grad_norm: Option<f64>,
    /// A Python agent's own numbers: the mean of each key that its `observe` returned over the
    /// episode, as a JSON object (docs/agents.md); empty for the built-in algorithms and in
    /// rows written before the column.
    #[serde(default)]
    pub metrics: Option<String>,
    #[serde(serialize_with = "millis")]
    pub wall_s: f64,
}

impl EvalRow {
    pub fn key(&self) -> RunKey {
        RunKey { suite: self.suite.clone(), task: self.task.clone(), algo: self.algo.clone(), seed: self.seed }
    }

    /// Where the evaluation sits on the learning curve: its nominal step (env steps).
    pub fn curve_step(&self) -> u64 {
        self.nominal_step.unwrap_or(self.env_step)
    }
}

impl TrainRow {
    /// A row of `key` with every measured field zero or empty, to fill in.
    pub fn of(key: &RunKey) -> Self {
        TrainRow {
            schema: SCHEMA_VERSION,
            suite: key.suite.clone(),
            task: key.task.clone(),
            algo: key.algo.clone(),
            seed: key.seed,
            episode: 0,
            env_step: 0,
            agent_step: 0,
            ret: 0.0,
            length: 0,
            updates: 0,
            consistency_loss: None,
            reward_loss: None,
            value_loss: None,
            pi_loss: None,
            grad_norm: None,
            metrics: None,
            wall_s: 0.0,
        }
    }

    pub fn losses(&self) -> [Option<f64>; 5] {
        [self.consistency_loss, self.reward_loss, self.value_loss, self.pi_loss, self.grad_norm]
    }
}

fn shortest<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(x)
}

fn maybe_shortest<S: Serializer>(x: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
    match x {
        Some(x) => s.collect_str(x),
        None => s.serialize_str(""),
    }
}

fn maybe_u64<S: Serializer>(x: &Option<u64>, s: S) -> Result<S::Ok, S::Error> {
    match x {
        Some(x) => s.serialize_u64(*x),
        None => s.serialize_str(""),
    }
}

fn millis<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(&format_args!("{x:.3}"))
}

fn flag<S: Serializer>(x: &Option<bool>, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(match x {
        Some(true) => "1",
        Some(false) => "0",
        None => "",
    })
}

fn read_flag<'de, D: Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
    match String::deserialize(d)?.as_str() {
        "" => Ok(None),
        "1" => Ok(Some(true)),
        "0" => Ok(Some(false)),
        other => Err(serde::de::Error::custom(format!("success is {other:?}: expected 1, 0 or empty"))),
    }
}

/// A row type of a run's CSV files, with the header its file starts with (a test holds each
/// header to the struct's fields).
pub trait Row: Serialize + for<'de> Deserialize<'de> {
    const HEADER: &'static str;
}

impl Row for EvalRow {
    const HEADER: &'static str =
        "schema,suite,task,algo,seed,nominal_step,env_step,agent_step,episode,return,success,length,wall_s";
}

impl Row for TrainRow {
    const HEADER: &'static str = "schema,suite,task,algo,seed,episode,env_step,agent_step,return,length,updates,\
consistency_loss,reward_loss,value_loss,pi_loss,grad_norm,metrics,wall_s";
}

/// Every row of a CSV file, by column name; a malformed row is an error naming the file and
/// line.
pub fn read<R: for<'de> Deserialize<'de>>(path: &Path) -> Result<Vec<R>> {
    read_first(path, usize::MAX)
}

/// The first `rows` data rows of the CSV file at `path` (fewer if it has fewer); what follows
/// them, even a torn last line, is not read.
pub fn read_first<R: for<'de> Deserialize<'de>>(path: &Path, rows: usize) -> Result<Vec<R>> {
    let file = File::open(path).map_err(|source| SuiteError::Io { op: "reading", path: path.into(), error: source })?;
    let mut reader = csv::Reader::from_reader(file);
    reader.deserialize().take(rows).map(|row| row.map_err(|e| csv_error(path, e))).collect()
}

fn csv_error(path: &Path, e: csv::Error) -> SuiteError {
    let line = e.position().map(|p| p.line());
    SuiteError::Csv { path: path.into(), line, message: e.to_string() }
}

/// An append-only CSV file of `R`s that knows how many data rows it holds.
#[derive(Debug)]
pub struct CsvLog<R> {
    path: PathBuf,
    writer: csv::Writer<File>,
    rows: usize,
    row: std::marker::PhantomData<R>,
}

impl<R: Row> CsvLog<R> {
    /// Open `path` for appending, with its header. With `keep = Some(n)` (a resume), rows
    /// past the first n, written after the checkpoint, are cut so that none is duplicated.
    pub fn open(path: &Path, keep: Option<usize>) -> Result<Self> {
        let mut text = format!("{}\n", R::HEADER);
        let mut rows = 0;
        if let Some(keep) = keep.filter(|&k| k > 0) {
            let mut kept = csv::WriterBuilder::new().has_headers(false).from_writer(Vec::new());
            let file = File::open(path).map_err(|source| SuiteError::Io {
                op: "reading",
                path: path.into(),
                error: source,
            })?;
            // Read and written as rows, so that rows of an older schema come back in today's
            // columns (a column added since is empty in them).
            for row in csv::Reader::from_reader(file).deserialize::<R>().take(keep) {
                kept.serialize(row.map_err(|e| csv_error(path, e))?).map_err(|e| csv_error(path, e))?;
                rows += 1;
            }
            let bytes = kept.into_inner().map_err(|e| SuiteError::Io {
                op: "writing",
                path: path.into(),
                error: e.into_error(),
            })?;
            text.push_str(&String::from_utf8_lossy(&bytes));
        }
        write_atomic(path, text.as_bytes())?;
        let file = OpenOptions::new().append(true).open(path).map_err(|source| SuiteError::Io {
            op: "opening",
            path: path.into(),
            error: source,
        })?;
        let writer = csv::WriterBuilder::new().has_headers(false).from_writer(file);
        Ok(CsvLog { path: path.to_path_buf(), writer, rows, row: std::marker::PhantomData })
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The rows appended so far, on disk (fsync).
    pub fn sync(&mut self) -> Result<()> {
        self.writer.get_ref().sync_data().map_err(|source| SuiteError::Io {
            op: "syncing",
            path: self.path.clone(),
            error: source,
        })
    }

    /// Append one row and flush it, so that a reader (or a crash) never sees half a row.
    pub fn append(&mut self, row: &R) -> Result<()> {
        self.writer.serialize(row).map_err(|e| csv_error(&self.path, e))?;
        self.writer.flush().map_err(|source| SuiteError::Io {
            op: "writing",
            path: self.path.clone(),
            error: source,
        })?;
        self.rows += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(suite: &str) -> EvalRow {
        EvalRow {
            schema: SCHEMA_VERSION,
            suite: suite.into(),
            task: "gym:Pendulum-v1".into(),
            algo: "tdmpc".into(),
            seed: 2,
            nominal_step: Some(400),
            env_step: 400,
            agent_step: 400,
            episode: 1,
            ret: -1324.0,
            success: None,
            length: 200,
            wall_s: 1.23456,
        }
    }

    #[test]
    fn rows_are_written_as_before_and_read_back_by_column_name() {
        let dir = std::env::temp_dir().join(format!("tdmpc-bench-rows-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("eval.csv");
        let mut with_header = csv::Writer::from_writer(Vec::new());
        with_header.serialize(row("smoke")).unwrap();
        let written = String::from_utf8(with_header.into_inner().unwrap()).unwrap();
        assert_eq!(written.lines().next(), Some(EvalRow::HEADER), "the header is the struct's fields");
        let mut log = CsvLog::<EvalRow>::open(&path, None).unwrap();
        log.append(&row("smoke")).unwrap();
        log.append(&EvalRow { success: Some(true), ..row("a, \"quoted\"\nsuite") }).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.lines().nth(1), Some("2,smoke,gym:Pendulum-v1,tdmpc,2,400,400,400,1,-1324,,200,1.235"));
        let back: Vec<EvalRow> = read(&path).unwrap();
        assert_eq!(back[0], EvalRow { wall_s: 1.235, ..row("smoke") });
        assert_eq!(back[1].suite, "a, \"quoted\"\nsuite", "free text survives commas, quotes and newlines");
        assert_eq!(back[1].success, Some(true));

        let resumed = CsvLog::<EvalRow>::open(&path, Some(1)).unwrap();
        assert_eq!(resumed.rows(), 1);
        assert_eq!(read::<EvalRow>(&path).unwrap().len(), 1, "rows past the checkpoint are cut");
        std::fs::write(&path, format!("{}\n2,s,t,a,x,0,0,0,0,1,,1,0\n", EvalRow::HEADER)).unwrap();
        let bad = read::<EvalRow>(&path).unwrap_err().to_string();
        assert!(bad.contains("eval.csv:2:") && bad.contains("invalid digit"), "{bad}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn train_rows_leave_missing_losses_empty() {
        let key = RunKey { suite: "s".into(), task: "t".into(), algo: "sac".into(), seed: 1 };
        let mut writer = csv::WriterBuilder::new().has_headers(true).from_writer(Vec::new());
        writer.serialize(TrainRow { value_loss: Some(0.5), wall_s: 2.0, ..TrainRow::of(&key) }).unwrap();
        let text = String::from_utf8(writer.into_inner().unwrap()).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(TrainRow::HEADER), "the header is the struct's fields");
        assert_eq!(
            lines.next(),
            Some("2,s,t,sac,1,0,0,0,0,0,0,,,0.5,,,,2.000"),
            "metrics empty, as for every built-in"
        );
    }

    #[test]
    fn rows_of_schema_1_are_read_and_resumed_in_todays_columns() {
        let dir = std::env::temp_dir().join(format!("tdmpc-bench-rows-v1-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("eval.csv");
        let v1 = "schema,suite,task,algo,seed,env_step,agent_step,episode,return,success,length,wall_s\n\
                  1,s,t,sac,1,2000,1000,0,-5.5,,1000,3.000\n1,s,t,sac,1,4000,2000,0,-4,,1000,6.000\n";
        std::fs::write(&path, v1).unwrap();
        let old: Vec<EvalRow> = read(&path).unwrap();
        assert_eq!((old[1].nominal_step, old[1].curve_step()), (None, 4000), "evaluated at its env step");
        let resumed = CsvLog::<EvalRow>::open(&path, Some(1)).unwrap();
        assert_eq!(resumed.rows(), 1);
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text, format!("{}\n1,s,t,sac,1,,2000,1000,0,-5.5,,1000,3.000\n", EvalRow::HEADER));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
