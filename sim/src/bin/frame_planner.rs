//! `asyncdriver-frame-planner`: a planner process for `asyncdriver-sim serve`.
//!
//! Loops until SIGINT/SIGTERM: newest `SceneFrame` → validate → plan → `PlannedTrajectory`.
//! The planner sees nothing but the frame. The `--fault` options make it misbehave on purpose,
//! for the bridge's robustness tests.

use anyhow::Result;
use asyncdriver_protocol::PlannedTrajectory;
use asyncdriver_protocol::services::DEFAULT_PREFIX;
use asyncdriver_sim::bridge::PlannerEndpoint;
use asyncdriver_sim::planners::frame_idm::{FrameIdmPlanner, constant_velocity_plan};
use clap::{Parser, ValueEnum};
use iceoryx2::prelude::ipc;
use std::time::Duration;

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum PlannerChoice {
    /// IDM along the frame's reference path.
    FrameIdm,
    /// Constant speed straight ahead (the bench's trivial planner).
    ConstantVelocity,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Fault {
    /// Read frames but never answer.
    Hang,
    /// Answer with NaN poses.
    Nan,
}

#[derive(Parser)]
#[command(name = "asyncdriver-frame-planner", version, about)]
struct Args {
    /// Services are `<prefix>/scene` and `<prefix>/trajectory`.
    #[arg(long, default_value = DEFAULT_PREFIX)]
    service_prefix: String,
    #[arg(long, value_enum, default_value = "frame-idm")]
    planner: PlannerChoice,
    /// Misbehave on purpose (robustness tests).
    #[arg(long, value_enum)]
    fault: Option<Fault>,
    /// Crash (abort, no cleanup) when this many answers have been sent.
    #[arg(long)]
    abort_after: Option<u64>,
    /// Sleep this long before each answer (ms), to simulate a slow planner.
    #[arg(long, default_value_t = 0)]
    delay_ms: u64,
    /// Busy-poll window after each frame (µs).
    #[arg(long, default_value_t = 0)]
    spin_us: u64,
    /// Sleep between polls (µs).
    #[arg(long, default_value_t = 50)]
    poll_us: u64,
}

fn main() -> Result<()> {
    asyncdriver_logging::init("error", asyncdriver_logging::LogFormat::Text);
    let args = Args::parse();
    let mut endpoint = PlannerEndpoint::<ipc::Service>::open(&args.service_prefix)?;
    let planner = FrameIdmPlanner::default();
    let mut sent = 0u64;
    let stats = endpoint.run(Duration::from_micros(args.spin_us), Duration::from_micros(args.poll_us), |frame| {
        if args.abort_after.is_some_and(|n| sent >= n) {
            eprintln!("asyncdriver-frame-planner: aborting after {sent} answers (--abort-after)");
            std::process::abort();
        }
        if args.delay_ms > 0 {
            std::thread::sleep(Duration::from_millis(args.delay_ms));
        }
        let mut plan: PlannedTrajectory = match args.planner {
            PlannerChoice::FrameIdm => planner.plan(frame),
            PlannerChoice::ConstantVelocity => constant_velocity_plan(frame),
        };
        match args.fault {
            Some(Fault::Hang) => return None,
            Some(Fault::Nan) => plan.poses.iter_mut().for_each(|p| p.x = f32::NAN),
            None => {}
        }
        sent += 1;
        Some(plan)
    })?;
    eprintln!(
        "asyncdriver-frame-planner: terminated; {} frames, {} invalid, {} answers, {} unanswered",
        stats.frames_received, stats.invalid_frames, stats.answers_sent, stats.unanswered
    );
    Ok(())
}
