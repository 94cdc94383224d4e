//! `train --video`: the first evaluation episode of each evaluation as an mp4, read back
//! by decoding it, with the same results as a run without videos.

#![allow(clippy::unwrap_used)] // test helpers: a failure here is a test failure

mod common;

use common::{tempdir, text};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bench(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tdmpc-bench")).args(args).output().unwrap()
}

/// The venv's Python, as the binary finds it (TDMPC_BENCH_VENV, else the repository's .venv).
fn python() -> PathBuf {
    let venv = std::env::var_os("TDMPC_BENCH_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv"));
    venv.join("bin/python")
}

/// (frames, width, height) of an mp4, decoded by the ffmpeg of the venv's imageio-ffmpeg.
fn decode(video: &Path) -> (usize, u32, u32) {
    let script = "import sys, imageio_ffmpeg\n\
                  frames = imageio_ffmpeg.read_frames(sys.argv[1])\n\
                  meta = next(frames)\n\
                  print(sum(1 for _ in frames), *meta['size'])";
    let out = Command::new(python()).args(["-c", script]).arg(video).output().unwrap();
    assert!(out.status.success(), "decoding {}: {}", video.display(), text(&out));
    let numbers: Vec<u64> =
        String::from_utf8_lossy(&out.stdout).split_whitespace().map(|n| n.parse().unwrap()).collect();
    (numbers[0] as usize, numbers[1] as u32, numbers[2] as u32)
}

/// eval.csv without its wall_s column.
fn results(dir: &Path) -> Vec<String> {
    let eval = std::fs::read_to_string(dir.join("eval.csv")).unwrap();
    eval.lines().map(|line| line.rsplit_once(',').unwrap().0.to_string()).collect()
}

fn train(algo: &str, out: &Path, extra: &[&str]) -> Output {
    let fast: &[&str] = match algo {
        "tdmpc" => {
            &["--set", "seed_steps=400", "--set", "num_samples=32", "--set", "num_elites=4", "--set", "mlp_dim=32"]
        }
        _ => &["--set", "sac_protocol=sb3", "--set", "learning_starts=200"],
    };
    let args = ["train", "--algo", algo, "--task", "dmc:cartpole-swingup", "--env-steps", "1000"];
    let run = ["--eval-every", "1000", "--eval-episodes", "2", "--threads", "1", "--out", out.to_str().unwrap()];
    bench(&[&args[..], &run, fast, extra].concat())
}

#[test]
fn videos_of_the_first_eval_episode_and_the_same_results_as_without() {
    let dir = tempdir("video", "dmc");
    for algo in ["tdmpc", "sac"] {
        let (with, without) = (dir.join(format!("{algo}-video")), dir.join(algo));
        let recorded = train(algo, &with, &["--video", "--video-size", "64x48", "--video-fps", "10"]);
        assert!(recorded.status.success(), "{algo}: {}", text(&recorded));
        let plain = train(algo, &without, &[]);
        assert!(plain.status.success(), "{algo}: {}", text(&plain));
        assert_eq!(results(&with), results(&without), "{algo}: videos change no result");

        let mut names: Vec<String> = std::fs::read_dir(with.join("videos"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, ["0.mp4", "1000.mp4"], "{algo}: one video per evaluation, no partial file left");
        for name in &names {
            // cartpole-swingup: 1000 env steps at action repeat 8, a frame after the reset and
            // after each of the 125 agent steps.
            assert_eq!(decode(&with.join("videos").join(name)), (126, 64, 48), "{algo} {name}");
        }
        assert!(!without.join("videos").exists());
    }
}

#[test]
fn with_fewer_eval_envs_than_episodes_only_the_first_episode_is_recorded() {
    let dir = tempdir("video", "sequential");
    let extra = ["--eval-envs", "1", "--eval-episodes", "3", "--video", "--video-size", "32x32"];
    let args = ["train", "--task", "dmc:cartpole-swingup", "--env-steps", "1000", "--eval-every", "1000"];
    let fast = ["--set", "seed_steps=400", "--set", "num_samples=32", "--set", "num_elites=4", "--set", "mlp_dim=32"];
    let run = bench(&[&args[..], &extra, &fast, &["--threads", "1", "--out", dir.to_str().unwrap()]].concat());
    assert!(run.status.success(), "{}", text(&run));
    assert_eq!(decode(&dir.join("videos/1000.mp4")), (126, 32, 32), "one episode, not three");
    assert_eq!(results(&dir).len(), 1 + 2 * 3);
}

#[test]
fn an_env_that_cannot_render_runs_without_videos_and_says_why() {
    let dir = tempdir("video", "pendulum");
    let args = ["train", "--task", "gym:Pendulum-v1", "--algo", "sac", "--set", "sac_protocol=sb3", "--video"];
    let run =
        bench(&[&args[..], &["--env-steps", "200", "--eval-episodes", "1", "--out", dir.to_str().unwrap()]].concat());
    let message = text(&run);
    assert!(run.status.success(), "{message}");
    assert!(message.contains("no evaluation videos for this run: gym:Pendulum-v1 cannot render"), "{message}");
    assert!(!message.contains("Traceback"), "{message}");
    assert!(!dir.join("videos").exists());

    // A user's env whose constructor takes no render_mode: the same warning, no traceback.
    let fixtures = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures"));
    let out = dir.join("user");
    let args = ["train", "--task", "gym:myenvs:MyLine-v0", "--algo", "sac", "--set", "sac_protocol=sb3", "--video"];
    let run = Command::new(env!("CARGO_BIN_EXE_tdmpc-bench"))
        .args(args)
        .args(["--env-steps", "100", "--eval-episodes", "1", "--out", out.to_str().unwrap()])
        .env("PYTHONPATH", fixtures)
        .output()
        .unwrap();
    let message = text(&run);
    assert!(run.status.success(), "{message}");
    assert!(message.contains("gym:myenvs:MyLine-v0 cannot render") && !message.contains("Traceback"), "{message}");

    let bad = bench(&["train", "--task", "gym:Pendulum-v1", "--video", "--video-size", "64", "--out", "unused"]);
    assert!(!bad.status.success() && text(&bad).contains("WIDTHxHEIGHT"), "{}", text(&bad));
    assert!(!Path::new("unused").exists(), "a refused run creates nothing");
}
