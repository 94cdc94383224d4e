//! Real Gymnasium, dm_control and Meta-World episodes through the pyo3 bridge.

#![allow(clippy::unwrap_used)] // test helpers: a failure here is a test failure

use gym::{ActionRepeat, Env, GymError, PyEnv, Space, TaskId};

/// Python runs these tests one at a time. With several test threads inside the interpreter
/// at once, a MuJoCo warning callback (NaN control) and another thread's GIL hand-over once
/// deadlocked here; the product itself drives Python from one thread per process.
static PYTHON: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    PYTHON.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn task(id: &str) -> TaskId {
    id.parse().unwrap()
}

/// A fixed, seed-free action sequence in [-1, 1].
fn action(t: usize, dim: usize) -> Vec<f32> {
    (0..dim).map(|i| ((t * 7 + i * 3) as f32 * 0.37).sin()).collect()
}

/// Run one episode with the fixed action sequence; return observations and rewards.
fn episode(env: &mut impl Env, seed: u64) -> (Vec<Vec<f32>>, Vec<f64>, gym::Step) {
    let dim = env.action_space().flat_dim();
    let (obs, _) = env.reset(seed).unwrap();
    let (mut observations, mut rewards) = (vec![obs], vec![]);
    for t in 0.. {
        let step = env.step(&action(t, dim)).unwrap();
        observations.push(step.obs.clone());
        rewards.push(step.reward);
        if step.done() {
            return (observations, rewards, step);
        }
    }
    unreachable!()
}

fn box_shape(space: &Space) -> Vec<usize> {
    match space {
        Space::Box { shape, .. } => shape.clone(),
        other => panic!("expected a Box, got {other}"),
    }
}

#[test]
fn dmc_cartpole_swingup_episodes() {
    let _python = serial();
    let id = task("dmc:cartpole-swingup");
    let mut env = gym::make(&id, 1, None).unwrap();
    assert_eq!(env.repeat(), 8);
    assert_eq!(box_shape(env.observation_space()), vec![5]);
    assert_eq!(box_shape(env.action_space()), vec![1]);
    if let Space::Box { low, high, .. } = env.action_space() {
        assert_eq!((low.as_slice(), high.as_slice()), (&[-1.0][..], &[1.0][..]));
    }
    let (obs, rewards, last) = episode(&mut env, 7);
    assert_eq!(rewards.len(), 1000 / 8, "DMControl episodes are 1000/action_repeat agent steps");
    assert!(last.truncated && !last.terminated, "DMControl time limits truncate");
    assert!(obs.iter().all(|o| o.len() == 5));
    assert!(rewards.iter().all(|r| (0.0..=8.0).contains(r)), "each agent step sums 8 rewards in [0, 1]");

    let (again, again_rewards, _) = episode(&mut env, 7);
    assert_eq!((obs, rewards), (again, again_rewards), "same seed, same trajectory");
    let other = env.reset(8).unwrap().0;
    assert_ne!(env.reset(7).unwrap().0, other, "different seeds, different first observations");
}

#[test]
fn action_repeat_equals_stepping_by_hand_and_summing() {
    let _python = serial();
    let id = task("dmc:cup-catch");
    let mut raw = PyEnv::make(&id, 3).unwrap();
    let mut repeated = ActionRepeat::new(PyEnv::make(&id, 3).unwrap(), 4).unwrap();
    assert_eq!(raw.reset(11).unwrap().0, repeated.reset(11).unwrap().0);
    for t in 0..20 {
        let a = action(t, 2);
        let step = repeated.step(&a).unwrap();
        let mut reward = 0.0;
        let mut obs = vec![];
        for _ in 0..4 {
            let s = raw.step(&a).unwrap();
            reward += s.reward;
            obs = s.obs;
        }
        assert_eq!(step.obs, obs, "agent step {t}");
        assert!((step.reward - reward).abs() < 1e-12, "agent step {t}: {} vs {reward}", step.reward);
    }
}

#[test]
fn action_repeat_stops_at_the_episode_end() {
    let _python = serial();
    let mut env = ActionRepeat::new(gym::toy::LineWalk::new(0.0, 10.0, 5), 3).unwrap();
    env.reset(0).unwrap();
    let first = env.step(&[0.0]).unwrap();
    assert!(!first.done());
    let second = env.step(&[0.0]).unwrap();
    assert!(second.truncated, "5-step limit inside the second repeat of 3");
    assert_eq!(second.obs[1], 1.0, "the inner env took exactly 5 steps");
    assert!(matches!(ActionRepeat::new(gym::toy::LineWalk::new(0.0, 1.0, 5), 0), Err(GymError::InvalidArgument(_))));
}

#[test]
fn metaworld_reach_episodes() {
    let _python = serial();
    let id = task("mw:reach-v3");
    let mut env = gym::make(&id, 1, None).unwrap();
    assert_eq!(env.repeat(), 2, "the published protocol's action repeat");
    assert_eq!(box_shape(env.observation_space()), vec![39]);
    assert_eq!(box_shape(env.action_space()), vec![4]);
    let (obs, rewards, last) = episode(&mut env, 5);
    assert_eq!(rewards.len(), 100, "100 agent steps per episode");
    assert!(last.truncated && !last.terminated, "a time limit, not a terminal state");
    assert!(last.info.success.is_some(), "Meta-World exposes info success");
    // The same actions one simulator step at a time: 200 steps, rewards summed in pairs.
    let mut single = gym::make(&id, 1, Some(1)).unwrap();
    single.reset(5).unwrap();
    let mut inner = Vec::new();
    for t in 0.. {
        let step = single.step(&action(t / 2, 4)).unwrap();
        inner.push(step.reward);
        if step.done() {
            break;
        }
    }
    assert_eq!(inner.len(), 200, "200 simulator steps per episode");
    let summed: Vec<f64> = inner.chunks(2).map(|pair| pair.iter().sum()).collect();
    assert!(summed.iter().zip(&rewards).all(|(a, b)| (a - b).abs() < 1e-9), "rewards summed over the repeat");
    // Goal-observable: the last three entries are the goal position, not zeros.
    assert!(obs[0][36..].iter().any(|&g| g != 0.0));
    let (again, again_rewards, _) = episode(&mut env, 5);
    assert_eq!(
        (obs, rewards),
        (again, again_rewards),
        "reset(seed) determines the episode despite Meta-World ignoring it"
    );
    let goal = |env: &mut gym::ActionRepeat<PyEnv>, seed| env.reset(seed).unwrap().0[36..].to_vec();
    assert_ne!(goal(&mut env, 5), goal(&mut env, 6), "each episode seed draws its own goal");
    assert_eq!(goal(&mut env, 5), goal(&mut env, 5));
}

#[test]
fn gymnasium_pendulum_episodes() {
    let _python = serial();
    let id = task("gym:Pendulum-v1");
    let mut env = gym::make(&id, 1, None).unwrap();
    assert_eq!(box_shape(env.observation_space()), vec![3]);
    if let Space::Box { low, high, .. } = env.action_space() {
        assert_eq!((low.as_slice(), high.as_slice()), (&[-1.0][..], &[1.0][..]), "actions rescaled to [-1, 1]");
    }
    let (obs, rewards, last) = episode(&mut env, 2);
    assert_eq!(rewards.len(), 200);
    assert!(last.truncated && last.info.success.is_none());
    let (again, _, _) = episode(&mut env, 2);
    assert_eq!(obs, again);
    assert_ne!(env.reset(2).unwrap().0, env.reset(3).unwrap().0);
}

#[test]
fn unknown_task_names_the_near_matches() {
    let _python = serial();
    let err = PyEnv::make(&task("dmc:cartpole-swingp"), 0).unwrap_err();
    match &err {
        GymError::UnknownTask { near, .. } => assert_eq!(near[0], "dmc:cartpole-swingup"),
        other => panic!("expected UnknownTask, got {other}"),
    }
    assert!(err.to_string().contains("did you mean dmc:cartpole-swingup"));
    assert!(matches!(PyEnv::make(&task("gym:Pendulum-v9"), 0), Err(GymError::UnknownTask { .. })));
    assert!(matches!(PyEnv::make(&task("mw:reach-v2"), 0), Err(GymError::UnknownTask { .. })));
    assert!(matches!("pendulum".parse::<TaskId>(), Err(GymError::MalformedTaskId { .. })));
}

#[test]
fn bad_actions_and_non_finite_values_are_errors() {
    let _python = serial();
    let id = task("dmc:cartpole-swingup");
    let mut env = PyEnv::make(&id, 0).unwrap();
    assert!(matches!(env.step(&[0.0]), Err(GymError::NeedsReset { .. })));
    env.reset(0).unwrap();
    assert!(matches!(env.step(&[0.0, 0.0]), Err(GymError::ActionShape { expected: 1, got: 2, .. })));
    // dm_control refuses a NaN control itself: a Python exception with its traceback.
    match env.step(&[f32::NAN]) {
        Err(GymError::Python { message, traceback, .. }) => {
            assert!(message.contains("PhysicsError"), "{message}");
            assert!(traceback.contains("dm_control"), "{traceback}");
        }
        other => panic!("expected a Python error, got {other:?}"),
    }
    // Pendulum integrates a NaN torque into a NaN state: the bridge names the task and step.
    let mut env = PyEnv::make(&task("gym:Pendulum-v1"), 0).unwrap();
    env.reset(0).unwrap();
    env.step(&[0.5]).unwrap();
    match env.step(&[f32::NAN]) {
        Err(GymError::NonFinite { task, step, what }) => {
            assert_eq!((task.as_str(), step, what), ("gym:Pendulum-v1", 2, "observation"));
        }
        other => panic!("expected NonFinite, got {other:?}"),
    }
}
