//! The result schema of one run (DESIGN.md, "The result schema"):
//! `manifest.json`, `eval.csv` (one row per evaluation episode), `train.csv` (one row per
//! training episode), `checkpoint.ot` for resume, and `done` once finished.
//! Rows are appended and flushed one at a time; whole files are written then renamed.

use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use crate::{Result, SuiteError};

pub const SCHEMA_VERSION: u32 = 1;
pub const EVAL_HEADER: &str = "schema,suite,task,algo,seed,env_step,agent_step,episode,return,success,length,wall_s";
pub const TRAIN_HEADER: &str = "schema,suite,task,algo,seed,episode,env_step,agent_step,return,length,updates,\
consistency_loss,reward_loss,value_loss,pi_loss,grad_norm,wall_s";

/// Which cell a run is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunId {
    pub suite: String,
    pub task: String,
    pub algo: String,
    pub seed: u64,
}

impl RunId {
    fn prefix(&self) -> String {
        format!("{SCHEMA_VERSION},{},{},{},{}", self.suite, self.task, self.algo, self.seed)
    }
}

/// One evaluation episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalRow {
    pub env_step: u64,
    pub agent_step: u64,
    pub episode: usize,
    pub ret: f64,
    pub success: Option<bool>,
    pub length: u64,
    pub wall_s: f64,
}

/// One training episode, with the mean losses of the updates that followed it.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainRow {
    pub episode: u64,
    pub env_step: u64,
    pub agent_step: u64,
    pub ret: f64,
    pub length: u64,
    pub updates: usize,
    /// consistency, reward, value, pi, grad norm; None where the algorithm has no such loss
    /// or no update ran.
    pub losses: [Option<f64>; 5],
    pub wall_s: f64,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SuiteError + '_ {
    move |source| SuiteError::Io { path: path.to_path_buf(), source }
}

/// An append-only CSV file that holds a known number of data rows.
#[derive(Debug)]
pub struct CsvLog {
    path: PathBuf,
    file: File,
    rows: usize,
}

impl CsvLog {
    /// Open `path` for appending. With `keep = Some(n)` (a resume), rows past the first n,
    /// written after the checkpoint, are cut so that none is duplicated.
    pub fn open(path: &Path, header: &str, keep: Option<usize>) -> Result<Self> {
        let existing: Vec<String> = match File::open(path) {
            Ok(f) => BufReader::new(f).lines().collect::<std::io::Result<_>>().map_err(io(path))?,
            Err(_) => Vec::new(),
        };
        let data: Vec<&String> = existing.iter().skip(1).collect();
        let keep = keep.unwrap_or(0).min(data.len());
        let mut text = format!("{header}\n");
        for row in &data[..keep] {
            text.push_str(row);
            text.push('\n');
        }
        write_atomic(path, text.as_bytes())?;
        let file = OpenOptions::new().append(true).open(path).map_err(io(path))?;
        Ok(CsvLog { path: path.to_path_buf(), file, rows: keep })
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn append(&mut self, line: &str) -> Result<()> {
        writeln!(self.file, "{line}").and_then(|_| self.file.flush()).map_err(io(&self.path))?;
        self.rows += 1;
        Ok(())
    }
}

/// Write a whole file so that readers see the old or the new contents, never a mix.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    fs::write(&tmp, bytes).map_err(io(&tmp))?;
    fs::rename(&tmp, path).map_err(io(path))
}

/// A run directory and its writers.
#[derive(Debug)]
pub struct RunDir {
    pub path: PathBuf,
    pub id: RunId,
    eval: CsvLog,
    train: CsvLog,
}

impl RunDir {
    pub fn manifest_path(dir: &Path) -> PathBuf {
        dir.join("manifest.json")
    }

    pub fn checkpoint_path(dir: &Path) -> PathBuf {
        dir.join("checkpoint.ot")
    }

    pub fn done_path(dir: &Path) -> PathBuf {
        dir.join("done")
    }

    /// Open (creating) `path`; `keep` gives the (eval, train) rows to keep on a resume.
    pub fn open(path: &Path, id: RunId, keep: Option<(usize, usize)>) -> Result<Self> {
        fs::create_dir_all(path).map_err(io(path))?;
        let eval = CsvLog::open(&path.join("eval.csv"), EVAL_HEADER, keep.map(|k| k.0))?;
        let train = CsvLog::open(&path.join("train.csv"), TRAIN_HEADER, keep.map(|k| k.1))?;
        Ok(RunDir { path: path.to_path_buf(), id, eval, train })
    }

    pub fn rows(&self) -> (usize, usize) {
        (self.eval.rows(), self.train.rows())
    }

    pub fn append_eval(&mut self, r: &EvalRow) -> Result<()> {
        let success = r.success.map(|s| u8::from(s).to_string()).unwrap_or_default();
        let line = format!(
            "{},{},{},{},{},{success},{},{:.3}",
            self.id.prefix(),
            r.env_step,
            r.agent_step,
            r.episode,
            r.ret,
            r.length,
            r.wall_s
        );
        self.eval.append(&line)
    }

    pub fn append_train(&mut self, r: &TrainRow) -> Result<()> {
        let losses = r.losses.map(|x| x.map(|v| v.to_string()).unwrap_or_default()).join(",");
        let line = format!(
            "{},{},{},{},{},{},{},{losses},{:.3}",
            self.id.prefix(),
            r.episode,
            r.env_step,
            r.agent_step,
            r.ret,
            r.length,
            r.updates,
            r.wall_s
        );
        self.train.append(&line)
    }

    pub fn write_manifest(&self, manifest: &serde_json::Value) -> Result<()> {
        let text = serde_json::to_string_pretty(manifest).map_err(|e| SuiteError::Invalid(e.to_string()))?;
        write_atomic(&Self::manifest_path(&self.path), text.as_bytes())
    }

    /// Record the end in the manifest, then mark the run done.
    pub fn finish(&self, manifest: &mut serde_json::Value, wall_s: f64) -> Result<()> {
        manifest["finished_unix_s"] = serde_json::json!(crate::train::unix_seconds());
        manifest["wall_s"] = serde_json::json!(wall_s);
        self.write_manifest(manifest)?;
        write_atomic(&Self::done_path(&self.path), b"")
    }
}

/// Read a manifest, if the directory has one.
pub fn read_manifest(dir: &Path) -> Result<Option<serde_json::Value>> {
    let path = RunDir::manifest_path(dir);
    match fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| SuiteError::Invalid(format!("{}: not valid JSON: {e}", path.display()))),
        Err(_) => Ok(None),
    }
}
