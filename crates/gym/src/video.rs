//! Videos of episodes: frames rendered by an env ([`crate::Env::render`]) streamed into an
//! mp4 by the ffmpeg that the imageio-ffmpeg wheel ships (python/tdmpc_bench/video.py).

use std::path::{Path, PathBuf};

use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::python::{self, to_error};
use crate::{GymError, Result};

/// The encoder's Python side, loaded on first use (runs without videos never import it).
const MODULE: &str = "tdmpc_bench.video";
const SOURCE: &str = include_str!("../../../python/tdmpc_bench/video.py");
const SOURCE_PATH: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../python/tdmpc_bench/video.py");

/// How videos are rendered and played: frame size in pixels and frames per second.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VideoSpec {
    pub width: u32,
    pub height: u32,
    pub fps: u32,
}

impl VideoSpec {
    /// The TD-MPC reference's evaluation videos: 384 x 384 at 15 frames per second
    /// (nicklashansen/tdmpc, src/logger.py, VideoRecorder).
    pub const REFERENCE: VideoSpec = VideoSpec { width: 384, height: 384, fps: 15 };

    /// A spec from `WIDTHxHEIGHT` and a frame rate, each the reference's where not given.
    /// H.264 in yuv420p needs even sizes.
    pub fn new(size: Option<&str>, fps: Option<u32>) -> Result<Self> {
        let Some(size) = size else {
            return Self::new(Some("384x384"), fps);
        };
        let fps = fps.unwrap_or(Self::REFERENCE.fps);
        let bad = |why: &str| {
            GymError::InvalidArgument(format!(
                "video size {size:?} {why}: write WIDTHxHEIGHT with even sizes from 16 to 4096, e.g. 384x384"
            ))
        };
        let (width, height) = size.trim().split_once(['x', 'X']).ok_or_else(|| bad("is not WIDTHxHEIGHT"))?;
        let parse = |s: &str| s.trim().parse::<u32>().map_err(|_| bad("has a size that is not a whole number"));
        let (width, height) = (parse(width)?, parse(height)?);
        if ![width, height].iter().all(|&d| (16..=4096).contains(&d) && d % 2 == 0) {
            return Err(bad("is out of range"));
        }
        if !(1..=240).contains(&fps) {
            return Err(GymError::InvalidArgument(format!("video fps {fps} is out of range: use 1 to 240, e.g. 15")));
        }
        Ok(VideoSpec { width, height, fps })
    }
}

/// One rendered RGB image, rows top to bottom, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// An mp4 being written. It is written under a `.partial.mp4` name and renamed when
/// finished, so a file named `<name>.mp4` is always a whole video; one dropped unfinished
/// (an error mid-episode) is removed.
#[derive(Debug)]
pub struct VideoWriter {
    /// The Python writer, until the video is finished or dropped.
    writer: Option<Py<PyAny>>,
    spec: VideoSpec,
    partial: PathBuf,
    path: PathBuf,
}

impl VideoWriter {
    /// Check that the encoder loads (imageio-ffmpeg and its ffmpeg), before a run relies on it.
    pub fn check_encoder() -> Result<()> {
        Python::attach(|py| {
            python::load_module(py, MODULE, SOURCE_PATH, SOURCE)?
                .call_method0("check")
                .map(|_| ())
                .map_err(|e| to_error(py, e, "loading the video encoder"))
        })
    }

    pub fn create(path: &Path, spec: VideoSpec) -> Result<Self> {
        let partial = path.with_extension("partial.mp4");
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)
                .map_err(|e| GymError::Io { what: format!("creating {}", dir.display()), e })?;
        }
        let context = format!("starting the video {}", path.display());
        let writer = Python::attach(|py| {
            python::load_module(py, MODULE, SOURCE_PATH, SOURCE)?
                .getattr("Writer")
                .and_then(|cls| cls.call1((partial.to_string_lossy().as_ref(), spec.width, spec.height, spec.fps)))
                .map(Bound::unbind)
                .map_err(|e| to_error(py, e, &context))
        })?;
        Ok(VideoWriter { writer: Some(writer), spec, partial, path: path.to_path_buf() })
    }

    /// Append a frame, which must have the video's size.
    pub fn push(&mut self, frame: &Frame) -> Result<()> {
        if (frame.width, frame.height) != (self.spec.width, self.spec.height)
            || frame.rgb.len() != 3 * frame.width as usize * frame.height as usize
        {
            return Err(GymError::InvalidArgument(format!(
                "{}: a {}x{} frame of {} bytes for a {}x{} video",
                self.path.display(),
                frame.width,
                frame.height,
                frame.rgb.len(),
                self.spec.width,
                self.spec.height
            )));
        }
        let Some(writer) = &self.writer else { return Ok(()) };
        Python::attach(|py| {
            writer
                .bind(py)
                .call_method1("append", (PyBytes::new(py, &frame.rgb),))
                .map(|_| ())
                .map_err(|e| to_error(py, e, &format!("writing {}", self.partial.display())))
        })
    }

    /// Close the file and give it its name.
    pub fn finish(mut self) -> Result<()> {
        self.close()?;
        std::fs::rename(&self.partial, &self.path).map_err(|e| GymError::Io {
            what: format!("renaming {} to {}", self.partial.display(), self.path.display()),
            e,
        })
    }

    fn close(&mut self) -> Result<()> {
        let Some(writer) = self.writer.take() else { return Ok(()) };
        Python::attach(|py| {
            writer
                .bind(py)
                .call_method0("close")
                .map(|_| ())
                .map_err(|e| to_error(py, e, &format!("closing {}", self.partial.display())))
        })
    }
}

impl Drop for VideoWriter {
    fn drop(&mut self) {
        if self.writer.is_some() {
            let _ = self.close();
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_and_bad_ones_say_what_would_be_right() {
        assert_eq!(VideoSpec::new(None, None).unwrap(), VideoSpec::REFERENCE);
        assert_eq!(VideoSpec::new(Some("384x384"), Some(15)).unwrap(), VideoSpec::REFERENCE);
        assert_eq!(VideoSpec::new(Some(" 64X48 "), Some(30)).unwrap(), VideoSpec { width: 64, height: 48, fps: 30 });
        for bad in ["384", "ax384", "383x384", "8x8", "5000x64", "-2x64"] {
            let message = VideoSpec::new(Some(bad), None).unwrap_err().to_string();
            assert!(message.contains("WIDTHxHEIGHT") && message.contains(bad), "{bad}: {message}");
        }
        assert!(VideoSpec::new(Some("64x64"), Some(0)).unwrap_err().to_string().contains("1 to 240"));
    }
}
