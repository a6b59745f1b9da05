//! The simulator bridge, `asyncdriver-llm` and `asyncdriver-planner` as three processes on one
//! service prefix, with this test as a fourth listener on the trajectory and feature topics:
//! - lock-step: the run completes, every tick is answered, and the LLM's features are injected;
//! - real time: `asyncdriver-ctl instruct stop` reaches a feature that a trajectory then uses,
//!   and after `kill -9` of the LLM the planner keeps ticking, stops injecting once the feature
//!   is older than its maximum age and injects again after a restart.
//!
//! The LLM runs the real default model (fresh adapters, 4 map tokens); where the model is
//! absent the tests follow the model crate's policy (fail, or skip with
//! `ASYNCDRIVER_ALLOW_NO_MODEL=1`). Binaries: see `support`.

mod support;

use asyncdriver_model::llm::model_path;
use asyncdriver_model::multimodal::synthetic::synthetic_frame;
use asyncdriver_protocol::services::Topic;
use asyncdriver_protocol::transport;
use asyncdriver_protocol::{RoutePoint, SceneFrame, scene_flags};
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;
use support::*;

fn model() -> Option<PathBuf> {
    model_path::model_for_tests().unwrap_or_else(|e| panic!("{e}"))
}

/// A valid scene with a straight reference path (the LLM's routing needs one).
fn warm_up_scene(seq: u64) -> Box<SceneFrame> {
    let mut f = synthetic_frame(seq, 3, 4, 0);
    for k in 0..60 {
        f.reference_path[k] = RoutePoint { x: k as f32, speed_limit: 13.9, ..RoutePoint::ZERO };
    }
    f.reference_path_len = 60;
    f.flags |= scene_flags::HAS_REFERENCE_PATH;
    (f.seq, f.tick, f.sim_time_us, f.timestamp_us) = (seq, seq, seq * 100_000, unix_us());
    f.validate().unwrap();
    f
}

/// The committed injection-trained checkpoint (open gates).
const INJECTED_WEIGHTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../planner-rt/weights/cpu-small-injected");

#[test]
fn lock_step_run_completes_and_every_tick_injects_the_llm_feature() {
    let Some(model) = model() else { return };
    let dir = tempfile::tempdir().unwrap();
    let prefix = unique_prefix("lockstep");
    let mut llm = spawn_llm(dir.path(), "llm", &prefix, &model);
    // The committed injection-trained weights, their pin of the committed LLM side off (this
    // test's LLM runs other adapters); raw plans keep a debug-build tick short. The age limit is
    // out of the way: this test is about delivery.
    let mut planner = spawn_planner(
        dir.path(),
        "planner",
        &prefix,
        &[
            "--mode",
            "lock-step",
            "--weights",
            INJECTED_WEIGHTS,
            "--accept-any-fingerprint",
            "--postprocess",
            "raw",
            "--max-feature-age-ms",
            "600000",
            "--tick-budget-ms",
            "60000",
        ],
    );
    let mut watch = Watch::new(&prefix);

    // Warm-up: the LLM computes on scenes, so play a few until its first feature is out and
    // the planner has answered a frame after it; then the bridge's run starts with a feature.
    {
        let scenes: transport::MessagePublisher<_, SceneFrame> =
            transport::open_publisher(&watch.node, &Topic::Scene.service_name(&prefix)).unwrap();
        let start = std::time::Instant::now();
        for last in 1_000_000u64.. {
            transport::publish(&scenes, &*warm_up_scene(last)).unwrap();
            let until = std::time::Instant::now() + Duration::from_millis(200);
            while std::time::Instant::now() < until {
                watch.poll();
                std::thread::sleep(Duration::from_millis(1));
            }
            if !watch.features.is_empty() && watch.plans.iter().any(|p| p.scene_seq == last) {
                break;
            }
            assert!(
                start.elapsed() < LONG_WAIT,
                "no feature or answer during the warm-up; llm log:\n{}\nplanner log:\n{}",
                llm.log_text(),
                planner.log_text()
            );
        }
    }
    let warm_up_ticks = watch.plans.len() as u64;
    watch.plans.clear();

    let mut bridge = spawn_bridge(
        dir.path(),
        "bridge",
        &prefix,
        "lock-step",
        &["0:1"],
        &["--iterations", "40", "--deadline-ms", "60000"],
    );
    let status = bridge.wait(LONG_WAIT, || watch.poll());
    assert!(status.success(), "bridge failed: {}\nplanner log:\n{}", bridge.log_text(), planner.log_text());
    let (frames, used, misses) = bridge_totals(&bridge.stats);
    assert!(frames >= 39, "{frames} frames");
    watch.until("the last answer", Duration::from_secs(10), |w| w.plans.len() as u64 >= frames);
    assert_eq!((misses, used), (0, frames), "bridge log:\n{}", bridge.log_text());

    // Every answer of the run injected one of the features the LLM published.
    assert_eq!(watch.plans.len() as u64, frames);
    for p in &watch.plans {
        let seq = injected(p).unwrap_or_else(|| panic!("answer to frame {} injected nothing", p.scene_seq));
        assert!(watch.features.iter().any(|f| f.seq == seq), "feature {seq} was never published");
    }

    let status = planner.terminate();
    assert!(status.success(), "planner exit {status}; log:\n{}", planner.log_text());
    let stats = planner.stats_json();
    assert_eq!(stats["network"]["injection"], true, "{stats:#}");
    assert!(stats["network"]["max_gate"].as_f64().is_some_and(|g| g > 0.0), "{stats:#}");
    assert_eq!(stats["configuration"], "asyncdriver", "{stats:#}");
    assert_eq!(n(&stats, "deadline_misses"), 0, "{stats:#}");
    assert!(n(&stats, "ticks") >= frames + warm_up_ticks, "{stats:#}");
    assert!(n(&stats, "injected") >= frames, "{stats:#}");
    assert_eq!(n(&stats, "published"), n(&stats, "ticks"), "{stats:#}");
    let status = llm.terminate();
    assert!(status.success(), "llm exit {status}; log:\n{}", llm.log_text());
    assert!(n(&llm.stats_json(), "features_published") >= 1);
}

#[test]
fn real_time_stop_instruction_and_llm_kill_restart_reach_the_planner() {
    let Some(model) = model() else { return };
    let dir = tempfile::tempdir().unwrap();
    let prefix = unique_prefix("realtime");
    const MAX_AGE_US: u64 = 1_000_000;
    let mut llm = spawn_llm(dir.path(), "llm-first", &prefix, &model);
    // A tiny fresh network (injection built in) keeps a debug-build tick well inside 100 ms.
    let mut planner = spawn_planner(
        dir.path(),
        "planner",
        &prefix,
        &["--mode", "real-time", "--fresh-weights", "--postprocess", "raw", "--max-feature-age-ms", "1000"],
    );
    // More scenarios than the test needs: it ends the bridge itself.
    let scenarios = ["0:1", "3:2", "0:3", "3:4", "0:5", "3:6", "0:7", "3:8", "0:9", "3:10"];
    let mut bridge = spawn_bridge(dir.path(), "bridge", &prefix, "real-time", &scenarios, &[]);
    let mut watch = Watch::new(&prefix);
    watch.until("a first injected trajectory", LONG_WAIT, |w| w.plans.iter().any(|p| injected(p).is_some()));

    // The operator's stop: ctl prints the command's seq; the LLM's feature names it and says
    // "stop."; a trajectory then injects exactly that feature.
    let out = Command::new(bin("asyncdriver-ctl"))
        .args(["--prefix", &prefix, "instruct", "stop", "--wait", "120"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "ctl failed: {} {}", out.status, String::from_utf8_lossy(&out.stderr));
    let command_seq: u64 = stdout.trim().parse().unwrap_or_else(|_| panic!("ctl printed {stdout:?}"));
    watch.until("the stop feature", LONG_WAIT, |w| w.features.iter().any(|f| f.applied_command_seq == command_seq));
    let stop = watch.features.iter().find(|f| f.applied_command_seq == command_seq).unwrap().clone();
    assert_eq!(stop.text, "stop.", "{stop:?}");
    watch.until("a trajectory injecting the stop feature", LONG_WAIT, |w| {
        w.plans.iter().any(|p| injected(p) == Some(stop.seq))
    });

    // kill -9 of the LLM: the planner keeps its copy until it is older than the maximum age,
    // then plans without it, and goes on ticking.
    let killed_at_us = unix_us();
    llm.kill9();
    let at_kill = watch.plans.len();
    watch.until("a trajectory without the feature", LONG_WAIT, |w| {
        w.plans[at_kill..].iter().any(|p| injected(p).is_none())
    });
    let first_plain = at_kill + watch.plans[at_kill..].iter().position(|p| injected(p).is_none()).unwrap();
    watch.until("ticks after the feature went stale", LONG_WAIT, |w| w.plans.len() >= first_plain + 5);
    let after = &watch.plans[first_plain..];
    assert!(after.iter().all(|p| injected(p).is_none()), "a dead LLM's feature was injected again");
    assert!(after.windows(2).all(|w| w[1].seq > w[0].seq && w[1].scene_seq >= w[0].scene_seq));
    for p in &watch.plans {
        if injected(p).is_some() {
            assert!(p.feature_age_us <= MAX_AGE_US, "injected a feature {} µs old", p.feature_age_us);
        }
    }

    // Restart: injection resumes with a feature the new process published after the kill.
    let mut llm = spawn_llm(dir.path(), "llm-second", &prefix, &model);
    let resumed_from = watch.plans.len();
    watch.until("an injected trajectory after the restart", LONG_WAIT, |w| {
        w.plans[resumed_from..].iter().any(|p| injected(p).is_some())
    });
    let p = *watch.plans[resumed_from..].iter().find(|p| injected(p).is_some()).unwrap();
    // The age is at least the time since the feature's publication, and the feature was read
    // after the tick began (publish time − total); so this bounds its publication after the kill.
    let since_kill_at_tick_start = p.timestamp_us.saturating_sub(u64::from(p.timing.total_us) + killed_at_us);
    assert!(p.feature_age_us <= since_kill_at_tick_start, "{p:?} killed at {killed_at_us}");
    let fresh = watch.features.iter().filter(|f| f.timestamp_us > killed_at_us).any(|f| f.seq == p.feature_seq);
    assert!(fresh, "feature {} is not one published after the kill: {:?}", p.feature_seq, watch.features);

    bridge.terminate();
    let status = planner.terminate();
    assert!(status.success(), "planner exit {status}; log:\n{}", planner.log_text());
    let stats = planner.stats_json();
    assert!(n(&stats, "not_injected.stale") >= 5, "{stats:#}");
    assert!(n(&stats, "injected") >= 2, "{stats:#}");
    assert_eq!(n(&stats, "withheld"), 0, "{stats:#}");
    let status = llm.terminate();
    assert!(status.success(), "llm exit {status}; log:\n{}", llm.log_text());
}
