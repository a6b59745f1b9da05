//! The process bridge end to end: the `SceneFrame`-only IDM planner in-process and in a second
//! process (the `asyncdriver-frame-planner` binary) through the lock-step bridge give identical
//! runs; the bridge counts and survives planners that die, hang, are slow or send garbage; the
//! `serve` command ends cleanly on SIGTERM.

use asyncdriver_sim::bridge::{BridgeConfig, BridgeMode, BridgeStats, RemotePlanner};
use asyncdriver_sim::history::SimulationHistory;
use asyncdriver_sim::metrics;
use asyncdriver_sim::planners::frame_idm::FrameIdmAdapter;
use asyncdriver_sim::scenario::{Scenario, ScenarioType};
use asyncdriver_sim::scenarios::generate;
use asyncdriver_sim::simulation::{SimulationConfig, run_scenario};
use asyncdriver_sim::state::EgoState;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

const PLANNER_BIN: &str = env!("CARGO_BIN_EXE_asyncdriver-frame-planner");
const SIM_BIN: &str = env!("CARGO_BIN_EXE_asyncdriver-sim");
/// Generous: the planner is a debug build on a shared CI box; a connection normally takes ms.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(30);

/// A service prefix no other test (or test process) uses.
fn unique_prefix(tag: &str) -> String {
    static COUNTER: AtomicUsize = AtomicUsize::new(0);
    format!("adtest-{}-{}-{tag}", std::process::id(), COUNTER.fetch_add(1, Ordering::Relaxed))
}

fn scenario(ty: &str, seed: u64, iterations: usize) -> Scenario {
    let ty = ScenarioType::from_name(ty).expect("known scenario type");
    let mut sc = generate(ty, seed).expect("scenario generates");
    sc.num_iterations = sc.num_iterations.min(iterations);
    sc
}

/// A planner process on `prefix` with extra arguments.
fn spawn_planner(prefix: &str, extra: &[&str]) -> Child {
    Command::new(PLANNER_BIN)
        .arg("--service-prefix")
        .arg(prefix)
        .args(extra)
        .stdout(Stdio::null())
        .spawn()
        .expect("planner binary starts")
}

fn send_sigterm(child: &Child) {
    let ok = Command::new("kill").arg("-TERM").arg(child.id().to_string()).status().expect("kill runs").success();
    assert!(ok, "kill -TERM failed");
}

/// SIGTERM, then the exit status.
fn terminate(mut child: Child) -> ExitStatus {
    send_sigterm(&child);
    child.wait().expect("planner exits")
}

fn bridge(prefix: &str, mode: BridgeMode, deadline: Duration) -> RemotePlanner {
    let cfg = BridgeConfig {
        mode,
        deadline,
        service_prefix: prefix.to_string(),
        planner_name: "frame-idm".to_string(),
        ..BridgeConfig::default()
    };
    let mut planner = RemotePlanner::new(cfg).expect("bridge opens");
    planner.wait_for_planner(CONNECT_TIMEOUT).expect("planner connects");
    planner
}

fn run_remote(sc: &Scenario, planner: &mut RemotePlanner) -> (SimulationHistory, BridgeStats) {
    let history = run_scenario(sc, planner, &SimulationConfig::default()).expect("run completes");
    (history, planner.take_stats())
}

fn ego_bits(e: &EgoState) -> [u64; 8] {
    [
        e.time_s,
        e.rear_axle.x,
        e.rear_axle.y,
        e.rear_axle.heading,
        e.velocity[0],
        e.velocity[1],
        e.acceleration[0],
        e.steering_angle,
    ]
    .map(f64::to_bits)
}

/// Planning calls of a scenario: nuPlan calls the planner at iterations 0 … N − 2.
fn ticks(sc: &Scenario) -> u64 {
    (sc.num_iterations - 1) as u64
}

#[test]
fn frame_idm_in_process_and_through_the_lock_step_bridge_are_identical() {
    let prefix = unique_prefix("identity");
    let child = spawn_planner(&prefix, &[]);
    // The deadline is far above any answer time so that a loaded machine cannot cause a miss;
    // lock-step waits only as long as the answer takes.
    let mut remote = bridge(&prefix, BridgeMode::LockStep, Duration::from_secs(20));
    let sim = SimulationConfig::default();
    for ty in ["following_lane_with_lead", "stopping_with_lead"] {
        let sc = scenario(ty, 1, 60);
        let local = run_scenario(&sc, &mut FrameIdmAdapter::default(), &sim).expect("in-process run");
        let (through, stats) = run_remote(&sc, &mut remote);

        assert_eq!(stats.frames_published, ticks(&sc), "{ty}");
        assert_eq!(stats.answers_used, ticks(&sc), "{ty}: {stats:?}");
        assert_eq!((stats.misses, stats.invalid_answers, stats.stale_answers), (0, 0, 0), "{ty}: {stats:?}");
        assert_eq!(local.faults, through.faults, "{ty}");
        assert_eq!(local.faults.errors + local.faults.invalid_trajectories, 0, "{ty}: {:?}", local.faults);

        // Bitwise identical ego states and followed trajectories at every iteration.
        assert_eq!(local.samples.len(), through.samples.len());
        for (a, b) in local.samples.iter().zip(&through.samples) {
            assert_eq!(ego_bits(&a.ego), ego_bits(&b.ego), "{ty} iteration {}", a.iteration);
            assert_eq!(a.trajectory.states.len(), b.trajectory.states.len());
            for (x, y) in a.trajectory.states.iter().zip(&b.trajectory.states) {
                assert_eq!(ego_bits(x), ego_bits(y), "{ty} iteration {}", a.iteration);
            }
        }
        // The planner really drove: not a stationary ego that would match trivially.
        let first = local.samples.first().expect("samples").ego.rear_axle;
        let last = local.samples.last().expect("samples").ego.rear_axle;
        assert!(first.distance_to(&last) > 5.0, "{ty}: ego moved only {:.2} m", first.distance_to(&last));

        let m_local = metrics::evaluate(&local, &sc, &sim.vehicle);
        let m_remote = metrics::evaluate(&through, &sc, &sim.vehicle);
        assert_eq!(m_local.scores, m_remote.scores, "{ty}");
        assert_eq!(m_local.score.to_bits(), m_remote.score.to_bits(), "{ty}");
    }
    assert!(terminate(child).success(), "planner did not exit cleanly on SIGTERM");
}

#[test]
fn planner_that_dies_mid_run_leaves_misses_and_the_run_finishes() {
    let prefix = unique_prefix("dies");
    let child = spawn_planner(&prefix, &["--planner", "constant-velocity", "--abort-after", "5"]);
    let mut remote = bridge(&prefix, BridgeMode::LockStep, Duration::from_secs(20));
    let sc = scenario("following_lane_with_lead", 1, 20);
    let (history, stats) = run_remote(&sc, &mut remote);
    let mut child = child;
    let status = child.wait().expect("planner exited");
    assert!(!status.success(), "the planner should have crashed: {status:?}");

    assert_eq!(history.samples.len() as u64, ticks(&sc));
    assert_eq!(stats.answers_used, 5, "{stats:?}");
    assert_eq!(stats.misses, ticks(&sc) - 5, "{stats:?}");
    // Detected as gone (not merely slow), so the 20 s deadline was not sat out each tick.
    assert_eq!(stats.misses_planner_absent, stats.misses, "{stats:?}");
    assert_eq!(history.faults.errors as u64, stats.misses);
    assert!(!remote.planner_connected());
}

#[test]
fn planner_that_hangs_gives_misses_after_the_deadline() {
    let prefix = unique_prefix("hangs");
    let child = spawn_planner(&prefix, &["--fault", "hang"]);
    let deadline = Duration::from_millis(50);
    let mut remote = bridge(&prefix, BridgeMode::LockStep, deadline);
    let sc = scenario("following_lane_with_lead", 1, 8);
    let (history, stats) = run_remote(&sc, &mut remote);
    assert_eq!(stats.misses, ticks(&sc), "{stats:?}");
    assert_eq!((stats.answers_received, stats.misses_planner_absent), (0, 0), "{stats:?}");
    // Every call waited out its deadline (a lower bound only: no upper timing assertion).
    assert!(history.planning_time_s.iter().all(|&t| t >= deadline.as_secs_f64()), "{:?}", history.planning_time_s);
    // The ego fell back to braking, then to the last valid trajectory: the run completed.
    assert_eq!(history.samples.len() as u64, ticks(&sc));
    assert!(terminate(child).success());
}

#[test]
fn garbage_answers_are_counted_as_invalid() {
    let prefix = unique_prefix("garbage");
    let child = spawn_planner(&prefix, &["--fault", "nan"]);
    let mut remote = bridge(&prefix, BridgeMode::LockStep, Duration::from_secs(20));
    let sc = scenario("following_lane_with_lead", 1, 8);
    let (history, stats) = run_remote(&sc, &mut remote);
    assert_eq!(stats.invalid_answers, ticks(&sc), "{stats:?}");
    assert_eq!(stats.misses, ticks(&sc), "{stats:?}");
    assert_eq!(stats.answers_used, 0);
    assert_eq!(history.faults.errors as u64, ticks(&sc));
    assert!(terminate(child).success());
}

#[test]
fn slow_answers_arrive_stale_in_lock_step() {
    let prefix = unique_prefix("slow");
    // Each answer takes 3× the deadline, so it always lands during a later tick.
    let child = spawn_planner(&prefix, &["--planner", "constant-velocity", "--delay-ms", "150"]);
    let mut remote = bridge(&prefix, BridgeMode::LockStep, Duration::from_millis(50));
    let sc = scenario("following_lane_with_lead", 1, 12);
    let (_, stats) = run_remote(&sc, &mut remote);
    assert_eq!(stats.answers_used, 0, "{stats:?}");
    assert_eq!(stats.misses, ticks(&sc), "{stats:?}");
    assert!(stats.stale_answers >= 1, "{stats:?}");
    assert!(terminate(child).success());
}

#[test]
fn real_time_mode_uses_the_newest_answer_each_slot() {
    let prefix = unique_prefix("realtime");
    let child = spawn_planner(&prefix, &["--planner", "constant-velocity"]);
    let mut remote = bridge(&prefix, BridgeMode::RealTime, Duration::from_millis(200));
    let sc = scenario("following_lane_with_lead", 1, 11);
    let started = Instant::now();
    let (_, stats) = run_remote(&sc, &mut remote);
    let wall = started.elapsed();
    assert_eq!(stats.frames_published, ticks(&sc));
    assert_eq!(stats.answers_used + stats.late_answers + stats.misses, ticks(&sc), "{stats:?}");
    assert!(stats.answers_used + stats.late_answers >= 1, "{stats:?}");
    // Each tick owns a 100 ms slot on a fixed-rate clock (an overrun starts a fresh slot), so the
    // run can never take less than one period per tick, however fast or slow the machine is. How
    // much of a slot the planner call itself waits depends on how long the simulation step took
    // before it, so per-call times are not checked.
    let period = Duration::from_millis(100);
    assert!(wall >= period * ticks(&sc) as u32, "{} ticks in {wall:?}", ticks(&sc));
    assert!(terminate(child).success());
}

#[test]
fn serve_stops_cleanly_on_sigterm() {
    let prefix = unique_prefix("serve");
    let mut serve = Command::new(SIM_BIN)
        .args(["serve", "--scenario", "following_lane_with_lead:1", "--deadline-ms", "100"])
        .args(["--service-prefix", &prefix, "--connect-timeout-s", "60"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("serve starts");
    let mut stderr = BufReader::new(serve.stderr.take().expect("stderr piped"));
    // The bridge (and iceoryx2's signal handler) is up once serve says it waits.
    let mut line = String::new();
    loop {
        line.clear();
        assert!(stderr.read_line(&mut line).expect("stderr readable") > 0, "serve exited early");
        if line.contains("waiting for a planner") {
            break;
        }
    }
    let planner = spawn_planner(&prefix, &["--fault", "hang"]);
    std::thread::sleep(Duration::from_millis(500));
    send_sigterm(&serve);
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut stderr, &mut rest).expect("stderr readable");
    let status = serve.wait().expect("serve exits");
    // A handled termination is an ordinary error exit, not death by signal.
    assert_eq!(status.code(), Some(1), "{status:?}; stderr: {rest}");
    assert!(rest.contains("terminated by signal"), "{rest}");
    assert!(terminate(planner).success());
}
