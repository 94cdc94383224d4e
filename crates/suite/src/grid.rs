//! Benchmark suites (bench-suite/*.toml) and the grid that runs them: every cell (task x
//! algo x seed) in its own OS process, so that a crash loses that cell only; finished cells
//! are skipped and partial ones resume from their checkpoints.

use std::collections::{BTreeMap, VecDeque};
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use gym::TaskId;
use serde::Deserialize;
use toml::Spanned;

use crate::protocol::{EVAL_EPISODES, EVAL_EVERY_ENV_STEPS};
use crate::run_dir::{RunDir, read_manifest};
use crate::train::{Algo, TrainArgs};
use crate::{Result, SuiteError};

/// A suite file as written. Override tables hold config keys of the algorithm (any key
/// `tdmpc-bench train --set` takes).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SuiteFile {
    name: String,
    tasks: Vec<Spanned<String>>,
    algos: Vec<Spanned<String>>,
    seeds: Vec<u64>,
    env_steps: u64,
    eval_every: Option<u64>,
    eval_episodes: Option<usize>,
    /// Where the cells' run directories go, relative to the working directory
    /// (default runs/<name>).
    out: Option<String>,
    /// [algo.<algo>]: overrides for every cell of that algorithm.
    #[serde(default)]
    algo: BTreeMap<Spanned<String>, Overrides>,
    /// [task."<task id>".<algo>]: overrides for one task's cells of one algorithm, after
    /// the algorithm's own.
    #[serde(default)]
    task: BTreeMap<Spanned<String>, BTreeMap<Spanned<String>, Overrides>>,
}

type Overrides = BTreeMap<Spanned<String>, Spanned<toml::Value>>;

/// One `key = value` override, with where it was written ("file:line:column").
#[derive(Debug, Clone)]
struct Override {
    key: String,
    value: String,
    at: String,
}

/// A loaded and checked suite.
#[derive(Debug, Clone)]
pub struct Suite {
    pub name: String,
    pub path: PathBuf,
    pub tasks: Vec<TaskId>,
    pub algos: Vec<Algo>,
    pub seeds: Vec<u64>,
    pub env_steps: u64,
    pub eval_every: u64,
    pub eval_episodes: usize,
    pub out: PathBuf,
    /// (task, algo) -> overrides in order.
    overrides: BTreeMap<(String, &'static str), Vec<Override>>,
}

/// One cell of a suite.
#[derive(Debug, Clone)]
pub struct Cell {
    pub index: usize,
    pub task: TaskId,
    pub algo: Algo,
    pub seed: u64,
    pub dir: PathBuf,
    overrides: Vec<Override>,
}

/// line:column (1-based) of byte offset `at` in `text`.
fn line_column(text: &str, at: usize) -> (usize, usize) {
    let before = &text[..at.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.chars().rev().take_while(|&c| c != '\n').count() + 1;
    (line, column)
}

impl Suite {
    /// Read and check a suite file: its keys, task id syntax and algorithm names. Whether
    /// each task exists and each override key is valid needs the environments and SB3:
    /// [`Suite::validate`].
    pub fn load(path: &Path) -> Result<Suite> {
        let text = std::fs::read_to_string(path).map_err(|source| SuiteError::Io { path: path.into(), source })?;
        let file: SuiteFile = toml::from_str(&text)
            .map_err(|e| SuiteError::Invalid(format!("{}: {}", path.display(), e.to_string().trim_end())))?;
        let at = |span: std::ops::Range<usize>| {
            let (line, column) = line_column(&text, span.start);
            format!("{}:{line}:{column}", path.display())
        };
        let bad = |span, what: String| SuiteError::Invalid(format!("{}: {what}", at(span)));
        let tasks = file
            .tasks
            .iter()
            .map(|t| t.get_ref().parse::<TaskId>().map_err(|e| bad(t.span(), e.to_string())))
            .collect::<Result<Vec<_>>>()?;
        let algos = file
            .algos
            .iter()
            .map(|a| Algo::parse(a.get_ref()).map_err(|e| bad(a.span(), e.to_string())))
            .collect::<Result<Vec<_>>>()?;
        if tasks.is_empty() || algos.is_empty() || file.seeds.is_empty() {
            return Err(SuiteError::Invalid(format!("{}: tasks, algos and seeds must not be empty", path.display())));
        }
        let (eval_every, eval_episodes) =
            (file.eval_every.unwrap_or(EVAL_EVERY_ENV_STEPS), file.eval_episodes.unwrap_or(EVAL_EPISODES));
        if file.env_steps == 0 || eval_every == 0 || eval_episodes == 0 {
            return Err(SuiteError::Invalid(format!(
                "{}: env_steps, eval_every and eval_episodes must be at least 1",
                path.display()
            )));
        }

        let pairs = |table: &Overrides| -> Vec<Override> {
            table
                .iter()
                .map(|(k, v)| {
                    let value = match v.get_ref() {
                        toml::Value::String(s) => s.clone(),
                        other => other.to_string(),
                    };
                    Override { key: k.get_ref().clone(), value, at: at(k.span()) }
                })
                .collect()
        };
        let mut algo_overrides: BTreeMap<&'static str, Vec<Override>> = BTreeMap::new();
        for (name, table) in &file.algo {
            let algo = Algo::parse(name.get_ref()).map_err(|e| bad(name.span(), e.to_string()))?;
            algo_overrides.insert(algo.name(), pairs(table));
        }
        let mut overrides = BTreeMap::new();
        for task in &tasks {
            for algo in &algos {
                overrides.insert(
                    (task.to_string(), algo.name()),
                    algo_overrides.get(algo.name()).cloned().unwrap_or_default(),
                );
            }
        }
        for (task_name, per_algo) in &file.task {
            let task: TaskId =
                task_name.get_ref().parse().map_err(|e: gym::GymError| bad(task_name.span(), e.to_string()))?;
            if !tasks.contains(&task) {
                return Err(bad(task_name.span(), format!("overrides for {task}, which is not in tasks")));
            }
            for (algo_name, table) in per_algo {
                let algo = Algo::parse(algo_name.get_ref()).map_err(|e| bad(algo_name.span(), e.to_string()))?;
                if let Some(list) = overrides.get_mut(&(task.to_string(), algo.name())) {
                    list.extend(pairs(table));
                }
            }
        }
        let out = PathBuf::from(file.out.unwrap_or_else(|| format!("runs/{}", file.name)));
        Ok(Suite {
            name: file.name,
            path: path.to_path_buf(),
            tasks,
            algos,
            seeds: file.seeds,
            env_steps: file.env_steps,
            eval_every,
            eval_episodes,
            out,
            overrides,
        })
    }

    /// Every cell, task-major, then algorithm, then seed.
    pub fn cells(&self) -> Vec<Cell> {
        let mut cells = Vec::new();
        for task in &self.tasks {
            for &algo in &self.algos {
                for &seed in &self.seeds {
                    let dir = self
                        .out
                        .join(task.to_string().replace(':', "-"))
                        .join(algo.name())
                        .join(format!("seed_{seed}"));
                    let overrides = self.overrides.get(&(task.to_string(), algo.name())).cloned().unwrap_or_default();
                    cells.push(Cell { index: cells.len(), task: task.clone(), algo, seed, dir, overrides });
                }
            }
        }
        cells
    }

    /// Check what needs the embedded interpreter: that every task exists and that every
    /// override is a valid key and value for its algorithm. Run before any cell starts.
    pub fn validate(&self) -> Result<()> {
        for task in &self.tasks {
            task.validate().map_err(|e| SuiteError::Invalid(format!("{}: {e}", self.path.display())))?;
        }
        for cell in self.cells().iter().filter(|c| c.seed == self.seeds[0]) {
            let args = cell.train_args(self, 1);
            let checked = match cell.algo {
                Algo::Tdmpc => crate::tdmpc_run::resolve_config(&cell.task, &args.overrides).map(|_| ()),
                Algo::Sac => crate::sac_run::check_overrides(&args),
            };
            checked.map_err(|e| {
                let places: Vec<&str> = cell.overrides.iter().map(|o| o.at.as_str()).collect();
                SuiteError::Invalid(format!(
                    "{} overrides for {} ({}): {e}",
                    cell.algo.name(),
                    cell.task,
                    if places.is_empty() { "defaults".to_string() } else { places.join(", ") }
                ))
            })?;
        }
        Ok(())
    }
}

impl Cell {
    pub fn train_args(&self, suite: &Suite, threads: usize) -> TrainArgs {
        let mut args = TrainArgs::new(self.algo, self.task.clone(), self.seed, suite.env_steps, self.dir.clone());
        args.suite = suite.name.clone();
        args.eval_every = suite.eval_every;
        args.eval_episodes = suite.eval_episodes;
        args.eval_envs = suite.eval_episodes;
        args.overrides = self.overrides.iter().map(|o| (o.key.clone(), o.value.clone())).collect();
        args.threads = threads;
        args
    }

    pub fn label(&self) -> String {
        format!("#{} {} {} seed {}", self.index, self.task, self.algo.name(), self.seed)
    }

    fn failed_path(&self) -> PathBuf {
        self.dir.join("failed.txt")
    }

    fn log_path(&self) -> PathBuf {
        self.dir.join("cell.log")
    }
}

/// Where a cell stands, read from its run directory.
#[derive(Debug, Clone, PartialEq)]
pub enum CellState {
    Pending,
    Partial { env_step: u64 },
    Failed { error: String },
    Done { final_return: Option<f64> },
}

impl CellState {
    pub fn name(&self) -> &'static str {
        match self {
            CellState::Pending => "pending",
            CellState::Partial { .. } => "partial",
            CellState::Failed { .. } => "failed",
            CellState::Done { .. } => "done",
        }
    }
}

pub fn cell_state(cell: &Cell) -> CellState {
    if RunDir::done_path(&cell.dir).exists() {
        return CellState::Done { final_return: crate::train::final_mean_return(&cell.dir).ok() };
    }
    if let Ok(error) = std::fs::read_to_string(cell.failed_path()) {
        return CellState::Failed { error: error.trim().to_string() };
    }
    match latest_env_step(&cell.dir) {
        Some(env_step) => CellState::Partial { env_step },
        None => CellState::Pending,
    }
}

/// How far a run directory has got: the env step of its last train.csv or eval.csv row,
/// if it has any.
fn latest_env_step(dir: &Path) -> Option<u64> {
    let last = |file: &str, column: usize| -> Option<u64> {
        let text = std::fs::read_to_string(dir.join(file)).ok()?;
        text.lines().skip(1).last()?.split(',').nth(column)?.parse().ok()
    };
    last("train.csv", 6).max(last("eval.csv", 5))
}

/// The hash of what a cell computes: its task, algorithm, seed, budget, evaluation protocol
/// and overrides. Written into the manifest; a grid refuses to resume a cell whose hash
/// changed (FNV-1a, 64 bits: a change detector, not a security measure).
pub fn config_hash(args: &TrainArgs) -> String {
    let spec = serde_json::json!({
        "task": args.task.to_string(),
        "algo": args.algo.name(),
        "seed": args.seed,
        "env_steps": args.env_steps,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "overrides": args.overrides,
    });
    let hash = spec
        .to_string()
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    format!("{hash:016x}")
}

/// How the grid runs.
#[derive(Debug, Clone)]
pub struct GridOptions {
    pub jobs: usize,
    pub threads_per_job: usize,
    /// Rerun from scratch the cells whose config changed, instead of refusing.
    pub force: bool,
    /// Passed on to the cell processes.
    pub venv: Option<PathBuf>,
}

impl GridOptions {
    /// The default split on this machine: one single-threaded cell per core. Measured
    /// (results/perf/README.md): an agent step at 1 thread takes well under twice its time at
    /// 2 threads, so two 1-thread cells do more work than one 2-thread cell.
    pub fn default_split() -> (usize, usize) {
        (std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1), 1)
    }
}

/// What a grid run ended with.
#[derive(Debug, Default)]
pub struct GridSummary {
    pub done: Vec<String>,
    pub failed: Vec<(String, String)>,
    pub interrupted: bool,
}

struct Running {
    cell: Cell,
    child: Child,
}

/// Run every unfinished cell of `suite`, `jobs` at a time, each as
/// `<this executable> cell SUITE --index I --threads K`.
pub fn run(suite: &Suite, opts: &GridOptions) -> Result<GridSummary> {
    suite.validate()?;
    let cells = suite.cells();
    let stale = stale_cells(suite, &cells);
    if !stale.is_empty() && !opts.force {
        return Err(SuiteError::Invalid(format!(
            "{}: the config of {} cell(s) changed since their results were written ({}); rerun with --force to discard those results and start them again",
            suite.path.display(),
            stale.len(),
            stale.iter().map(Cell::label).collect::<Vec<_>>().join("; ")
        )));
    }
    for cell in &stale {
        std::fs::remove_dir_all(&cell.dir).map_err(|source| SuiteError::Io { path: cell.dir.clone(), source })?;
    }

    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, Arc::clone(&stop))
            .map_err(|e| SuiteError::Invalid(format!("installing a signal handler: {e}")))?;
    }
    let exe = std::env::current_exe().map_err(|source| SuiteError::Io { path: "current_exe".into(), source })?;
    let mut summary = GridSummary::default();
    let mut pending: VecDeque<Cell> = VecDeque::new();
    for cell in cells {
        match cell_state(&cell) {
            CellState::Done { .. } => summary.done.push(cell.label()),
            _ => pending.push_back(cell),
        }
    }
    let mut display = Display::new(suite, summary.done.len(), pending.len());
    let mut running: Vec<Running> = Vec::new();
    loop {
        if stop.load(Ordering::SeqCst) {
            for r in &mut running {
                let _ = r.child.kill();
                let _ = r.child.wait();
            }
            summary.interrupted = true;
            display.line("interrupted: finished cells are kept; rerun the same command to resume the rest");
            break;
        }
        while running.len() < opts.jobs.max(1)
            && let Some(cell) = pending.pop_front()
        {
            let child = spawn(&exe, suite, &cell, opts)?;
            display.line(&format!("start {}", cell.label()));
            running.push(Running { cell, child });
        }
        if running.is_empty() {
            break;
        }
        let mut still = Vec::with_capacity(running.len());
        for mut r in running {
            match r.child.try_wait() {
                Ok(None) => still.push(r),
                Ok(Some(status)) => {
                    if status.success() && RunDir::done_path(&r.cell.dir).exists() {
                        display.line(&format!("done  {}", r.cell.label()));
                        display.finished(suite.env_steps);
                        summary.done.push(r.cell.label());
                    } else {
                        let error = failure(&r.cell, &status.to_string());
                        let _ = std::fs::write(r.cell.failed_path(), &error);
                        display.line(&format!("FAIL  {}: {error}", r.cell.label()));
                        display.finished(suite.env_steps);
                        summary.failed.push((r.cell.label(), error));
                    }
                }
                Err(e) => {
                    summary.failed.push((r.cell.label(), format!("waiting for the cell process: {e}")));
                }
            }
        }
        running = still;
        display.update(&running, summary.done.len(), summary.failed.len(), pending.len());
        std::thread::sleep(Duration::from_millis(250));
    }
    display.finish();
    Ok(summary)
}

/// Cells whose run directory was written by a different config.
fn stale_cells(suite: &Suite, cells: &[Cell]) -> Vec<Cell> {
    cells
        .iter()
        .filter(|cell| {
            let want = config_hash(&cell.train_args(suite, 1));
            matches!(read_manifest(&cell.dir), Ok(Some(m)) if m["config_hash"].as_str() != Some(want.as_str()))
        })
        .cloned()
        .collect()
}

fn spawn(exe: &Path, suite: &Suite, cell: &Cell, opts: &GridOptions) -> Result<Child> {
    fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SuiteError + '_ {
        move |source| SuiteError::Io { path: path.to_path_buf(), source }
    }
    std::fs::create_dir_all(&cell.dir).map_err(io(&cell.dir))?;
    let _ = std::fs::remove_file(cell.failed_path());
    let log =
        std::fs::OpenOptions::new().create(true).append(true).open(cell.log_path()).map_err(io(&cell.log_path()))?;
    let err = log.try_clone().map_err(io(&cell.log_path()))?;
    // A resumed cell keeps the thread count it started with (resume = uninterrupted).
    let threads = read_manifest(&cell.dir)
        .ok()
        .flatten()
        .and_then(|m| m["threads"].as_u64())
        .map_or(opts.threads_per_job, |t| t as usize);
    let mut command = Command::new(exe);
    command.arg("cell").arg(&suite.path).args(["--index", &cell.index.to_string(), "--threads", &threads.to_string()]);
    if let Some(venv) = &opts.venv {
        command.arg("--venv").arg(venv);
    }
    command
        .env("TDMPC_BENCH_SUPERVISOR", std::process::id().to_string())
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .spawn()
        .map_err(io(exe))
}

/// The error of a failed cell: the last `error:` line of its log, else its exit status.
fn failure(cell: &Cell, status: &str) -> String {
    let log = std::fs::read_to_string(cell.log_path()).unwrap_or_default();
    match log.lines().rev().find(|l| l.starts_with("error:")) {
        Some(line) => {
            format!("{} ({status}; log: {})", line.trim_start_matches("error:").trim(), cell.log_path().display())
        }
        None => format!("{status} (log: {})", cell.log_path().display()),
    }
}

/// The grid's progress: a live line on a terminal, plain log lines otherwise.
struct Display {
    bar: Option<indicatif::ProgressBar>,
    total_cells: usize,
    budget: u64,
    start: Instant,
    steps_at_start: Option<u64>,
    /// Env steps of the cells that ended in this grid run (a failed cell counts as its budget,
    /// which no longer needs running).
    ended_steps: u64,
    last_plain: Instant,
}

impl Display {
    fn new(suite: &Suite, done: usize, pending: usize) -> Self {
        let total_cells = done + pending;
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = indicatif::ProgressBar::new_spinner();
            bar.enable_steady_tick(Duration::from_millis(500));
            bar
        });
        let display = Display {
            bar,
            total_cells,
            budget: pending as u64 * suite.env_steps,
            start: Instant::now(),
            steps_at_start: None,
            ended_steps: 0,
            last_plain: Instant::now(),
        };
        display.line(&format!("grid {}: {total_cells} cells, {done} already done, {pending} to run", suite.name));
        display
    }

    fn line(&self, text: &str) {
        match &self.bar {
            Some(bar) => bar.println(text),
            None => {
                let _ = writeln!(std::io::stderr(), "{text}");
            }
        }
    }

    fn update(&mut self, running: &[Running], done: usize, failed: usize, pending: usize) {
        let steps: u64 = self.ended_steps + running.iter().filter_map(|r| latest_env_step(&r.cell.dir)).sum::<u64>();
        let base = *self.steps_at_start.get_or_insert(steps);
        let elapsed = self.start.elapsed().as_secs_f64().max(1e-3);
        let rate = steps.saturating_sub(base) as f64 / elapsed;
        let remaining = self.budget.saturating_sub(steps) as f64;
        let eta = if rate > 0.0 { format!("{:.0} min", remaining / rate / 60.0) } else { "-".into() };
        let text = format!(
            "cells: {done}/{} done, {} running, {failed} failed, {pending} waiting | {rate:.0} env steps/s | eta {eta}",
            self.total_cells,
            running.len()
        );
        match &self.bar {
            Some(bar) => bar.set_message(text),
            None if self.last_plain.elapsed() >= Duration::from_secs(60) => {
                self.last_plain = Instant::now();
                self.line(&text);
            }
            None => {}
        }
    }

    fn finished(&mut self, budget: u64) {
        self.ended_steps += budget;
    }

    fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// `tdmpc-bench cell`: run cell `index` of `suite` in this process (what the grid and a
/// cluster array task run). Holds an exclusive lock on the cell directory for its whole life,
/// so that two processes never write one cell; under a grid it dies with its supervisor.
pub fn run_cell(suite: &Suite, index: usize, threads: usize) -> Result<f64> {
    let cells = suite.cells();
    let cell = cells.get(index).ok_or_else(|| {
        SuiteError::Invalid(format!(
            "{}: no cell {index}: the suite has {} cells (0-{})",
            suite.path.display(),
            cells.len(),
            cells.len() - 1
        ))
    })?;
    if let Some(supervisor) = std::env::var("TDMPC_BENCH_SUPERVISOR").ok().and_then(|p| p.parse::<i32>().ok()) {
        // SAFETY: prctl and getppid only read or set this process's own attributes.
        let orphaned = unsafe {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            libc::getppid() != supervisor
        };
        if orphaned {
            return Err(SuiteError::Invalid("the grid that started this cell has exited".into()));
        }
    }
    std::fs::create_dir_all(&cell.dir).map_err(|source| SuiteError::Io { path: cell.dir.clone(), source })?;
    let lock_path = cell.dir.join(".lock");
    let lock =
        std::fs::File::create(&lock_path).map_err(|source| SuiteError::Io { path: lock_path.clone(), source })?;
    // SAFETY: flock on a file descriptor this function owns; released when `lock` is dropped.
    if unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&lock), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        return Err(SuiteError::Invalid(format!("{} is being run by another process", cell.label())));
    }
    let result = crate::train(&cell.train_args(suite, threads));
    drop(lock);
    result
}

/// A Slurm batch script that runs the suite's unfinished cells as one job array, one
/// `tdmpc-bench cell` per array task (the same command the local grid runs). Cells resume
/// from their checkpoints, so resubmitting the script after a preemption continues them.
pub fn slurm_script(suite: &Suite, exe: &Path, threads: usize, extra: &[String]) -> Result<String> {
    let pending: Vec<usize> =
        suite.cells().iter().filter(|c| !matches!(cell_state(c), CellState::Done { .. })).map(|c| c.index).collect();
    if pending.is_empty() {
        return Err(SuiteError::Invalid(format!("{}: every cell is done", suite.path.display())));
    }
    let absolute = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let logs = absolute(&suite.out).join("slurm");
    let mut script = format!(
        "#!/bin/bash\n#SBATCH --job-name={name}\n#SBATCH --array={array}\n#SBATCH --cpus-per-task={threads}\n#SBATCH --output={logs}/%A_%a.log\n",
        name = suite.name,
        array = index_ranges(&pending),
        logs = logs.display()
    );
    for line in extra {
        script += &format!("#SBATCH {line}\n");
    }
    script += &format!(
        "mkdir -p {logs}\ncd {cwd}\nexec {exe} cell {suite} --index \"$SLURM_ARRAY_TASK_ID\" --threads {threads}\n",
        logs = logs.display(),
        cwd = absolute(Path::new(".")).display(),
        exe = exe.display(),
        suite = absolute(&suite.path).display()
    );
    Ok(script)
}

/// Sorted indices as Slurm writes an array: runs of consecutive indices as "a-b".
fn index_ranges(indices: &[usize]) -> String {
    let mut ranges: Vec<(usize, usize)> = Vec::new();
    for &i in indices {
        match ranges.last_mut() {
            Some((_, end)) if *end + 1 == i => *end = i,
            _ => ranges.push((i, i)),
        }
    }
    let text: Vec<String> =
        ranges.iter().map(|&(a, b)| if a == b { a.to_string() } else { format!("{a}-{b}") }).collect();
    text.join(",")
}

/// `tdmpc-bench status`: one line per cell.
pub fn status(suite: &Suite) -> String {
    let mut text = format!(
        "{:>4}  {:<32} {:<6} {:>4}  {:<8} {:>15}  {}\n",
        "cell", "task", "algo", "seed", "state", "env steps", "last"
    );
    for cell in suite.cells() {
        let state = cell_state(&cell);
        let (steps, last) = match &state {
            CellState::Done { final_return } => {
                (suite.env_steps, final_return.map(|r| format!("final return {r:.1}")).unwrap_or_default())
            }
            CellState::Partial { env_step } => (*env_step, String::new()),
            CellState::Failed { error } => (latest_env_step(&cell.dir).unwrap_or(0), error.clone()),
            CellState::Pending => (0, String::new()),
        };
        text += &format!(
            "{:>4}  {:<32} {:<6} {:>4}  {:<8} {:>15}  {last}\n",
            cell.index,
            cell.task.to_string(),
            cell.algo.name(),
            cell.seed,
            state.name(),
            format!("{steps}/{}", suite.env_steps)
        );
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, text: &str) -> PathBuf {
        let path = std::env::temp_dir().join(format!("tdmpc-bench-suite-{}-{name}.toml", std::process::id()));
        std::fs::write(&path, text).unwrap();
        path
    }

    const GOOD: &str = r#"
name = "t"
tasks = ["gym:Pendulum-v1", "dmc:cartpole-swingup"]
algos = ["tdmpc", "sac"]
seeds = [1, 2]
env_steps = 1000

[algo.tdmpc]
horizon = 3
precision = "bf16"

[task."gym:Pendulum-v1".tdmpc]
horizon = 2
"#;

    #[test]
    fn a_suite_expands_into_cells_with_their_overrides() {
        let suite = Suite::load(&write("good", GOOD)).unwrap();
        let cells = suite.cells();
        assert_eq!(cells.len(), 8);
        let first = &cells[0];
        assert_eq!((first.task.to_string().as_str(), first.algo, first.seed), ("gym:Pendulum-v1", Algo::Tdmpc, 1));
        assert_eq!(first.dir, PathBuf::from("runs/t/gym-Pendulum-v1/tdmpc/seed_1"));
        let args = first.train_args(&suite, 1);
        let keys: Vec<(&str, &str)> = args.overrides.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
        assert_eq!(keys, [("horizon", "3"), ("precision", "bf16"), ("horizon", "2")], "task overrides come last");
        let sac = cells.iter().find(|c| c.algo == Algo::Sac).unwrap();
        assert!(sac.train_args(&suite, 1).overrides.is_empty());
        assert_eq!(suite.eval_every, EVAL_EVERY_ENV_STEPS);
    }

    #[test]
    fn bad_suites_say_where_and_what() {
        let unknown =
            Suite::load(&write("unknown-key", &GOOD.replace("env_steps", "env_stepz"))).unwrap_err().to_string();
        assert!(unknown.contains("line 6") && unknown.contains("env_stepz"), "{unknown}");
        let algo = Suite::load(&write("bad-algo", &GOOD.replace(r#""sac"]"#, r#""sacc"]"#))).unwrap_err().to_string();
        assert!(algo.contains(":4:") && algo.contains("sacc") && algo.contains("tdmpc or sac"), "{algo}");
        let task =
            Suite::load(&write("bad-task", &GOOD.replace("dmc:cartpole", "dmx:cartpole"))).unwrap_err().to_string();
        assert!(task.contains(":3:") && task.contains("dmx"), "{task}");
        let stray = Suite::load(&write("stray", &GOOD.replace(r#"task."gym:Pendulum-v1""#, r#"task."mw:reach-v3""#)))
            .unwrap_err()
            .to_string();
        assert!(stray.contains("not in tasks"), "{stray}");
    }

    #[test]
    fn the_slurm_script_is_a_job_array_of_the_unfinished_cells() {
        let suite = Suite::load(&write("slurm", GOOD)).unwrap();
        let script = slurm_script(&suite, Path::new("/opt/tdmpc-bench"), 2, &["--partition=cpu".into()]).unwrap();
        assert!(script.starts_with("#!/bin/bash\n#SBATCH --job-name=t\n#SBATCH --array=0-7\n"), "{script}");
        assert_eq!(index_ranges(&[0, 1, 2, 5, 7, 8]), "0-2,5,7-8");
        assert!(script.contains("#SBATCH --cpus-per-task=2\n") && script.contains("#SBATCH --partition=cpu\n"));
        assert!(
            script.contains("exec /opt/tdmpc-bench cell /")
                && script.contains(r#"--index "$SLURM_ARRAY_TASK_ID" --threads 2"#)
        );
    }

    #[test]
    fn the_config_hash_follows_what_a_cell_computes() {
        let suite = Suite::load(&write("hash", GOOD)).unwrap();
        let cells = suite.cells();
        let args = cells[0].train_args(&suite, 1);
        assert_eq!(config_hash(&args), config_hash(&cells[0].train_args(&suite, 2)), "threads are not config");
        let mut changed = args.clone();
        changed.overrides.push(("iterations".into(), "2".into()));
        assert_ne!(config_hash(&args), config_hash(&changed));
        assert_ne!(config_hash(&args), config_hash(&cells[1].train_args(&suite, 1)), "seed");
    }
}
