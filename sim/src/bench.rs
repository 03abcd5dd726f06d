//! Throughput figures: MuJoCo physics alone, Debian's `mujoco-testspeed` on
//! the same MJCF, one rendered frame, one control step with its frame. All
//! single-threaded.

use std::io::Write;
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use protocol::config::Task;
use serde::Serialize;

use crate::mujoco::{Data, Model};
use crate::{SimError, make_env};

/// What [`run`] measured.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BenchFigures {
    /// Task measured (`"stack"` or `"walker"`).
    pub task: String,
    /// `mj_step` calls per second on the task's model, one thread (best of
    /// three rounds interleaved with testspeed's).
    pub physics_steps_per_s: f64,
    /// `mujoco-testspeed` on the same MJCF, one thread, no control noise
    /// (best of three runs).
    pub testspeed_steps_per_s: f64,
    /// `physics_steps_per_s / testspeed_steps_per_s`.
    pub physics_vs_testspeed: f64,
    /// Mean milliseconds per frame: `mjv_updateScene`, conversion, render,
    /// readback.
    pub render_ms: f64,
    /// Control steps per second, each with its physics substeps and a frame.
    pub env_steps_per_s: f64,
    /// Frame side in pixels.
    pub image_size: u32,
    /// The renderer's adapter.
    pub adapter: String,
}

fn task_xml(task: Task) -> (&'static str, &'static str) {
    match task {
        Task::Stack => (crate::stack::JACO_STACK_FILE, crate::stack::JACO_STACK_XML),
        Task::Walker => (crate::walker::WALKER_FILE, crate::walker::WALKER_XML),
    }
}

/// Runs `body` repeatedly for about `seconds` and returns calls per second.
fn rate(seconds: f64, mut body: impl FnMut()) -> f64 {
    // Warm up.
    for _ in 0..10 {
        body();
    }
    let start = Instant::now();
    let mut n = 0u64;
    loop {
        for _ in 0..50 {
            body();
        }
        n += 50;
        let t = start.elapsed().as_secs_f64();
        if t >= seconds {
            return n as f64 / t;
        }
    }
}

/// Steps per second of `mj_step` alone on the task's model, from its reset
/// state with zero controls.
pub fn physics_steps_per_s(task: Task, seconds: f64) -> Result<f64, SimError> {
    let (name, xml) = task_xml(task);
    let model = Arc::new(Model::from_xml_str(name, xml)?);
    let mut data = Data::new(model)?;
    data.reset();
    data.forward();
    let mut k = 0u64;
    Ok(rate(seconds, || {
        data.step();
        k += 1;
        if k.is_multiple_of(20_000) {
            data.reset();
        }
    }))
}

/// Parses `mujoco-testspeed` output: "Steps per second : N".
pub fn parse_testspeed(output: &str) -> Option<f64> {
    output.lines().find_map(|line| {
        let (key, value) = line.split_once(':')?;
        if key.trim().eq_ignore_ascii_case("steps per second") {
            value.trim().parse::<f64>().ok()
        } else {
            None
        }
    })
}

/// Runs `mujoco-testspeed <mjcf> <nstep> 1 0` on the task's MJCF written to
/// a temporary file and returns its steps per second.
pub fn testspeed_steps_per_s(task: Task, nstep: u64) -> Result<f64, SimError> {
    let (name, xml) = task_xml(task);
    let dir = tempfile::tempdir().map_err(|source| SimError::Io {
        path: "temporary directory".into(),
        source,
    })?;
    let path = dir.path().join(name);
    let mut f = std::fs::File::create(&path).map_err(|source| SimError::Io {
        path: path.display().to_string(),
        source,
    })?;
    f.write_all(xml.as_bytes()).map_err(|source| SimError::Io {
        path: path.display().to_string(),
        source,
    })?;
    drop(f);
    let out = Command::new("mujoco-testspeed")
        .arg(&path)
        .arg(nstep.to_string())
        .arg("1")
        .arg("0")
        .current_dir(dir.path())
        .output()
        .map_err(|e| SimError::Testspeed {
            message: format!("cannot run mujoco-testspeed (install libmujoco-samples): {e}"),
        })?;
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    parse_testspeed(&text).ok_or_else(|| SimError::Testspeed {
        message: format!(
            "no 'Steps per second' in output (status {}): {}",
            out.status,
            text.trim()
        ),
    })
}

/// Measures all figures, spending about `seconds_per_figure` on each.
pub fn run(task: Task, image_size: u32, seconds_per_figure: f64) -> Result<BenchFigures, SimError> {
    // Three interleaved rounds of our physics and testspeed; each figure is
    // the best round, so that a burst of load from other processes on the
    // machine does not decide the ratio.
    let round = seconds_per_figure / 3.0;
    let mut physics = 0.0f64;
    let mut testspeed = 0.0f64;
    for _ in 0..3 {
        let ours = physics_steps_per_s(task, round)?;
        physics = physics.max(ours);
        // Size testspeed's run to about the same duration.
        let nstep = ((ours * round) as u64).max(1000);
        testspeed = testspeed.max(testspeed_steps_per_s(task, nstep)?);
    }

    let mut env = make_env(task, image_size)?;
    let mut frame = vec![0u8; image_size as usize * image_size as usize * 3];
    env.reset(1);
    env.render(&mut frame)?;
    let mut render_result = Ok(());
    let frames_per_s = rate(seconds_per_figure, || {
        if let Err(e) = env.render(&mut frame) {
            render_result = Err(e);
        }
    });
    render_result?;

    let action_dim = env.action_dim();
    let mut action = vec![0.0f32; action_dim];
    let mut k = 0u64;
    let mut step_result = Ok(());
    let env_rate = rate(seconds_per_figure, || {
        // A slow sweep so the arm moves but stays in its workspace.
        let phase = (k as f32) * 0.05;
        for (i, a) in action.iter_mut().enumerate() {
            *a = 0.3 * (phase + i as f32).sin();
        }
        env.step(&action);
        if let Err(e) = env.render(&mut frame) {
            step_result = Err(e);
        }
        k += 1;
        if k.is_multiple_of(200) {
            env.reset(k);
        }
    });
    step_result?;

    let adapter = env.adapter_info().unwrap_or_else(|| "unknown".to_string());
    Ok(BenchFigures {
        task: match task {
            Task::Stack => "stack".into(),
            Task::Walker => "walker".into(),
        },
        physics_steps_per_s: physics,
        testspeed_steps_per_s: testspeed,
        physics_vs_testspeed: physics / testspeed,
        render_ms: 1000.0 / frames_per_s,
        env_steps_per_s: env_rate,
        image_size,
        adapter,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_testspeed_output() {
        let text = "\nRunning 2000 steps at dt = 0.005 ...\n\n Simulation time      : 0.07 s\n Steps per second     : 30588\n Realtime factor      : 152.94 x\n";
        assert_eq!(parse_testspeed(text), Some(30588.0));
        assert_eq!(parse_testspeed("garbage"), None);
    }
}
