use pyo3::buffer::PyBuffer;
use pyo3::prelude::*;

use crate::env::{check_action, check_finite};
use crate::python::{self, to_error};
use crate::{Env, Frame, GymError, Info, Result, Space, Step, TaskId};

/// An environment made by python/tdmpc_bench/envs.py, driven through pyo3.
#[derive(Debug)]
pub struct PyEnv {
    id: String,
    bridge: Py<PyAny>,
    observation_space: Space,
    action_space: Space,
    /// Steps since the last reset, for error messages; None before the first reset and after
    /// the episode ended.
    step: Option<u64>,
    /// The frame size, where the env was made for rendering.
    render: Option<(u32, u32)>,
}

impl PyEnv {
    /// Make `task` (validated first, so an unknown id fails before anything runs).
    pub fn make(task: &TaskId, seed: u64) -> Result<Self> {
        Self::make_with(task, seed, None)
    }

    /// Make `task` able to render `width` x `height` frames; an env that cannot render (no
    /// offscreen rendering, a missing dependency) is refused here, with the reason.
    pub fn make_rendering(task: &TaskId, seed: u64, width: u32, height: u32) -> Result<Self> {
        Self::make_with(task, seed, Some((width, height)))
    }

    fn make_with(task: &TaskId, seed: u64, render: Option<(u32, u32)>) -> Result<Self> {
        task.validate()?;
        let id = task.to_string();
        Python::attach(|py| {
            let context = format!("making {id}");
            let bridge = python::module(py, "tdmpc_bench.envs")?
                .getattr("Bridge")
                .and_then(|cls| cls.call1((id.as_str(), seed, render)))
                .map_err(|e| to_error(py, e, &context))?;
            type Described = (String, Vec<usize>, Vec<f64>, Vec<f64>);
            let (obs, act): (Described, Described) =
                bridge.call_method0("spaces").and_then(|s| s.extract()).map_err(|e| to_error(py, e, &context))?;
            let observation_space = to_space(&id, obs)?;
            if !matches!(observation_space, Space::Box { ref shape, .. } if shape.len() == 1) {
                return Err(GymError::UnsupportedSpace {
                    task: id.clone(),
                    why: format!("observations must be flat boxes, got {observation_space}"),
                });
            }
            Ok(PyEnv {
                action_space: to_space(&id, act)?,
                observation_space,
                bridge: bridge.unbind(),
                id,
                step: None,
                render,
            })
        })
    }
}

fn to_space(task: &str, (kind, shape, low, high): (String, Vec<usize>, Vec<f64>, Vec<f64>)) -> Result<Space> {
    match kind.as_str() {
        "box" => Ok(Space::Box {
            shape,
            low: low.into_iter().map(|x| x as f32).collect(),
            high: high.into_iter().map(|x| x as f32).collect(),
        }),
        "discrete" => Ok(Space::Discrete { n: shape[0] }),
        other => Err(GymError::UnsupportedSpace { task: task.to_string(), why: other.to_string() }),
    }
}

/// The observation as a Vec<f32>: envs.py hands over C-contiguous float32 arrays.
fn obs_vec(py: Python<'_>, obs: &Bound<'_, PyAny>) -> PyResult<Vec<f32>> {
    PyBuffer::<f32>::get(obs)?.to_vec(py)
}

impl Env for PyEnv {
    fn id(&self) -> &str {
        &self.id
    }

    fn observation_space(&self) -> &Space {
        &self.observation_space
    }

    fn action_space(&self) -> &Space {
        &self.action_space
    }

    fn reset(&mut self, seed: u64) -> Result<(Vec<f32>, Info)> {
        let (obs, success) = Python::attach(|py| {
            let out = self.bridge.bind(py).call_method1("reset", (seed,))?;
            let (obs, success): (Bound<'_, PyAny>, Option<bool>) = out.extract()?;
            Ok((obs_vec(py, &obs)?, success))
        })
        .map_err(|e| Python::attach(|py| to_error(py, e, &format!("{}: reset(seed={seed})", self.id))))?;
        check_finite(&self.id, 0, &obs, 0.0)?;
        self.step = Some(0);
        Ok((obs, Info { success }))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        check_action(self, action)?;
        let step = self.step.ok_or_else(|| GymError::NeedsReset { task: self.id.clone() })? + 1;
        let (obs, reward, terminated, truncated, success) = Python::attach(|py| {
            let out = self.bridge.bind(py).call_method1("step", (action.to_vec(),))?;
            let (obs, reward, terminated, truncated, success): (Bound<'_, PyAny>, f64, bool, bool, Option<bool>) =
                out.extract()?;
            Ok((obs_vec(py, &obs)?, reward, terminated, truncated, success))
        })
        .map_err(|e| Python::attach(|py| to_error(py, e, &format!("{}: step {step}", self.id))))?;
        check_finite(&self.id, step, &obs, reward)?;
        self.step = (!(terminated || truncated)).then_some(step);
        Ok(Step { obs, reward, terminated, truncated, info: Info { success } })
    }

    fn render(&mut self) -> Result<Frame> {
        let Some((width, height)) = self.render else {
            return Err(GymError::CannotRender { task: self.id.clone(), why: "it was made without rendering".into() });
        };
        let rgb = Python::attach(|py| {
            let frame = self.bridge.bind(py).call_method0("render")?;
            PyBuffer::<u8>::get(&frame)?.to_vec(py)
        })
        .map_err(|e| Python::attach(|py| to_error(py, e, &format!("{}: render", self.id))))?;
        Ok(Frame { width, height, rgb })
    }
}
