//! Everything between a task and a results directory: the run-directory schema (CSV files,
//! manifest, checkpoints), the evaluation protocol shared by all algorithms, and the
//! training loops, and the suites and grid that run many of them.

pub mod grid;
pub mod perf;
pub mod protocol;
pub mod report;
pub mod run_dir;
pub mod sac_run;
pub mod tdmpc_run;
pub mod train;

pub use run_dir::{RunDir, RunId};
pub use train::{Algo, TrainArgs, train};

#[derive(Debug, thiserror::Error)]
pub enum SuiteError {
    #[error(transparent)]
    Gym(#[from] gym::GymError),
    #[error(transparent)]
    Tdmpc(#[from] tdmpc::TdmpcError),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
    #[error("{path}: {source}")]
    Io { path: std::path::PathBuf, source: std::io::Error },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = SuiteError> = std::result::Result<T, E>;

/// A Python exception as our error, with `context` (what we were doing) and its traceback.
fn py_err<'a>(py: pyo3::Python<'a>, context: &'a str) -> impl FnOnce(pyo3::PyErr) -> SuiteError + 'a {
    move |e| SuiteError::Gym(gym::python::to_error(py, e, context))
}
