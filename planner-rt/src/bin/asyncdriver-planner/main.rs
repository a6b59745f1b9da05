//! `asyncdriver-planner`: the 10 Hz planner daemon (GameFormer with Adaptive Injection).
//!
//! Reads the newest `SceneFrame` and the newest `InstructionFeature`, never waits for the LLM,
//! publishes a `PlannedTrajectory` per tick and a `Health` message every second; see
//! [`daemon`] for the loop, [`policy`] for when a feature is injected, [`config`] for the
//! settings (`deploy/config/planner.toml` lists them with their defaults).
//!
//! Start-up: the iceoryx2 config from `ASYNCDRIVER_IOX2_CONFIG` (if set), stale-node cleanup,
//! the termination handler, the weights (a missing or corrupt file is one error line and exit
//! status 1), the ports, then `READY=1` to systemd. SIGTERM/SIGINT end the loop; the
//! statistics (`--stats-out`) are written and the exit status is 0.

mod config;
mod daemon;
mod policy;
mod stats;

use anyhow::{Context, Result, bail};
use asyncdriver_model::gameformer::GameFormerConfig;
use asyncdriver_planner::{PlanningNetwork, PostProcessMode};
use asyncdriver_protocol::dims::FEATURE_DIM;
use asyncdriver_protocol::services::prefix_from_env;
use asyncdriver_protocol::transport::{Wait, cleanup_stale_nodes, install_termination_handler};
use clap::Parser;
use config::{DaemonConfig, FreshModel, LogFormat, Mode};
use iceoryx2::prelude::{FilePath, NodeBuilder, SemanticString, ipc};
use std::path::PathBuf;
use std::process::ExitCode;

/// Env var naming an iceoryx2 config file loaded before any node is created.
const IOX2_CONFIG_ENV: &str = "ASYNCDRIVER_IOX2_CONFIG";

#[derive(Parser)]
#[command(name = "asyncdriver-planner", version, about = "AsyncDriver's real-time planner daemon")]
struct Args {
    /// TOML settings (every key optional); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Service prefix (default: env ASYNCDRIVER_SERVICE_PREFIX, else `asyncdriver`).
    #[arg(long)]
    service_prefix: Option<String>,
    #[arg(long, value_enum)]
    mode: Option<Mode>,
    /// Checkpoint directory (model.safetensors + config.json) or safetensors file
    /// (default: env ASYNCDRIVER_PLANNER_WEIGHTS, else the committed CPU-default weights).
    #[arg(long, conflicts_with = "fresh_weights")]
    weights: Option<PathBuf>,
    /// Randomly initialised weights: a pipeline check, the plans mean nothing.
    #[arg(long)]
    fresh_weights: bool,
    /// Network size for --fresh-weights.
    #[arg(long, value_enum)]
    fresh_model: Option<FreshModel>,
    /// Adaptive Injection Blocks even for a checkpoint trained without them (zero gates).
    #[arg(long)]
    injection: bool,
    /// Oldest instruction feature that is injected (ms).
    #[arg(long)]
    max_feature_age_ms: Option<u64>,
    /// Read operator commands and enforce a `stop` with the comfortable stop (deployment guard).
    #[arg(long)]
    stop_guard: bool,
    /// Inject only features with this model fingerprint (default: the weights directory's
    /// `llm-fingerprint`, else any).
    #[arg(long)]
    expected_fingerprint: Option<u64>,
    /// Ignore the weights directory's `llm-fingerprint` pin.
    #[arg(long)]
    accept_any_fingerprint: bool,
    /// Execute the projected plan (path + speed QP) or the raw network plan.
    #[arg(long, value_enum)]
    postprocess: Option<PostProcessMode>,
    /// A tick longer than this is a deadline miss (ms).
    #[arg(long)]
    tick_budget_ms: Option<u64>,
    /// Real-time timer period (ms).
    #[arg(long)]
    period_ms: Option<u64>,
    /// Real-time phase lock margin (ms; 0 = free-running timer).
    #[arg(long)]
    phase_lock_ms: Option<u64>,
    /// Lock-step poll interval (µs).
    #[arg(long)]
    poll_us: Option<u64>,
    /// Compute threads of the network.
    #[arg(long)]
    compute_threads: Option<usize>,
    #[arg(long, value_enum)]
    log_format: Option<LogFormat>,
    /// Write the statistics JSON here on exit.
    #[arg(long)]
    stats_out: Option<PathBuf>,
}

impl Args {
    /// The file's settings with the flags applied over them.
    fn merged(&self) -> Result<DaemonConfig> {
        let mut c = match &self.config {
            Some(path) => DaemonConfig::from_file(path)?,
            None => DaemonConfig::default(),
        };
        if let Some(v) = &self.service_prefix {
            c.service_prefix = Some(v.clone());
        }
        if let Some(v) = self.mode {
            c.mode = v;
        }
        if let Some(v) = &self.weights {
            c.weights = Some(v.clone());
            c.fresh_weights = false;
        }
        if self.fresh_weights {
            c.fresh_weights = true;
            c.weights = None;
        }
        if let Some(v) = self.fresh_model {
            c.fresh_model = v;
        }
        if self.injection {
            c.injection = true;
        }
        if let Some(v) = self.max_feature_age_ms {
            c.max_feature_age_ms = v;
        }
        if self.stop_guard {
            c.stop_guard = true;
        }
        if let Some(v) = self.expected_fingerprint {
            c.expected_fingerprint = Some(v);
        }
        if self.accept_any_fingerprint {
            c.accept_any_fingerprint = true;
        }
        if let Some(v) = self.postprocess {
            c.postprocess.mode = v;
        }
        if let Some(v) = self.tick_budget_ms {
            c.tick_budget_ms = v;
        }
        if let Some(v) = self.phase_lock_ms {
            c.phase_lock_ms = v;
        }
        if let Some(v) = self.period_ms {
            c.period_ms = v;
        }
        if let Some(v) = self.poll_us {
            c.poll_us = v;
        }
        if let Some(v) = self.compute_threads {
            c.compute_threads = v;
        }
        if let Some(v) = self.log_format {
            c.log_format = v;
        }
        if let Some(v) = &self.stats_out {
            c.stats_out = Some(v.clone());
        }
        c.check()?;
        Ok(c)
    }
}

/// The network the configuration asks for, and how to name it in the statistics.
fn load_network(cfg: &DaemonConfig) -> Result<(PlanningNetwork, String)> {
    if cfg.fresh_weights {
        let base = match cfg.fresh_model {
            FreshModel::Tiny => GameFormerConfig::tiny(),
            FreshModel::CpuSmall => GameFormerConfig::cpu_small(),
            FreshModel::CpuDefault => GameFormerConfig::cpu_default(),
            FreshModel::Paper => GameFormerConfig::paper(),
        };
        // Features on the wire are FEATURE_DIM wide; a network built here takes them.
        let model = GameFormerConfig { feature_dim: FEATURE_DIM, injection: base.injection || cfg.injection, ..base };
        tracing::warn!(size = ?cfg.fresh_model, "--fresh-weights: randomly initialised planner, its plans mean nothing");
        let net = PlanningNetwork::fresh(&model).context("building the fresh network")?;
        return Ok((net, format!("fresh:{:?}", cfg.fresh_model).to_lowercase()));
    }
    let file = cfg.weights_file();
    if !file.is_file() {
        bail!(
            "planner weights {} not found (pass --weights DIR|FILE, set ASYNCDRIVER_PLANNER_WEIGHTS, \
             or --fresh-weights for a pipeline check)",
            file.display()
        );
    }
    let net = if cfg.injection { PlanningNetwork::load_with_injection(&file) } else { PlanningNetwork::load(&file) }
        .context("loading the planner weights")?;
    Ok((net, file.display().to_string()))
}

fn run(args: Args) -> Result<()> {
    let mut cfg = args.merged()?;
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: no other thread exists yet (nothing has been spawned before this point of
        // `main`), so nobody reads the environment concurrently.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", cfg.compute_threads.to_string()) };
    }
    asyncdriver_logging::init("info", cfg.log_format);
    if let Some(path) = std::env::var_os(IOX2_CONFIG_ENV).filter(|p| !p.is_empty()) {
        let shown = PathBuf::from(&path).display().to_string();
        let fp = FilePath::new(path.as_encoded_bytes())
            .map_err(|e| anyhow::anyhow!("{IOX2_CONFIG_ENV}={shown} is not a valid path: {e:?}"))?;
        iceoryx2::config::Config::setup_global_config_from_file(&fp)
            .map_err(|e| anyhow::anyhow!("loading the iceoryx2 config {shown}: {e:?}"))?;
    }
    let prefix = cfg.service_prefix.clone().unwrap_or_else(prefix_from_env);
    cleanup_stale_nodes::<ipc::Service>().context("cleaning up stale iceoryx2 nodes")?;
    let node = NodeBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("creating the iceoryx2 node: {e:?}"))?;
    if install_termination_handler(&node) == Wait::Shutdown {
        return Ok(());
    }

    let (network, weights_name) = load_network(&cfg)?;
    match cfg.fingerprint_pin().context("the LLM fingerprint pin")? {
        Some((fp, source)) => {
            tracing::info!(fingerprint = %format!("{fp:016x}"), source, "only features of this LLM are injected");
            cfg.expected_fingerprint = Some(fp);
        }
        None if network.has_injection() => {
            tracing::warn!("no LLM fingerprint pinned: features of any LLM adapters are injected")
        }
        None => {}
    }
    let mut ports = daemon::Ports::open(node, &prefix, cfg.stop_guard).context("opening the planner's services")?;
    let mut d = daemon::Daemon::new(cfg.clone(), network);
    if !d.policy().network_has_injection {
        tracing::info!(
            "the network has no Adaptive Injection Block: features are counted, never injected (--injection adds zero-gated blocks)"
        );
    } else if d.policy().network_max_gate <= 0.0 {
        tracing::info!(
            "every injection gate of the network is zero: an injected feature would change nothing, so none is counted as injected (GameFormer alone)"
        );
    } else if d.policy().network_feature_dim != FEATURE_DIM {
        tracing::warn!(
            network = d.policy().network_feature_dim,
            wire = FEATURE_DIM,
            "the network takes features of another width; no feature will be injected"
        );
    }
    tracing::info!(
        prefix,
        mode = cfg.mode.as_str(),
        weights = weights_name,
        max_feature_age_ms = cfg.max_feature_age_ms,
        postprocess = ?cfg.postprocess.mode,
        "planner ready"
    );
    if let Err(e) = sd_notify::notify(false, &[sd_notify::NotifyState::Ready]) {
        tracing::warn!(error = %e, "READY notification failed");
    }
    d.run(&mut ports);
    if let Err(e) = sd_notify::notify(false, &[sd_notify::NotifyState::Stopping]) {
        tracing::debug!(error = %e, "STOPPING notification failed");
    }
    let s = &d.stats;
    tracing::info!(
        ticks = s.ticks,
        deadline_misses = s.deadline_misses,
        fallbacks = s.fallback_ticks,
        injected = s.injected,
        not_injected = s.not_injected_total(),
        errors = s.errors,
        "planner stopped"
    );
    if let Some(path) = &cfg.stats_out {
        let mut json = s.to_json(cfg.mode.as_str(), &weights_name, cfg.tick_budget_ms, d.uptime().as_secs_f64());
        json["network"] = serde_json::json!({
            "injection": d.network().has_injection(),
            "injection_initialised": d.network().initialised_injection(),
            "max_gate": d.network().max_gate(),
        });
        let pp = d.planner_counters().postprocess;
        json["postprocess"] = serde_json::json!({
            "optimised": pp.optimised,
            "fallbacks": pp.fallbacks,
            "slack_active": pp.slack_active,
            "lane_paths": pp.lane_paths,
            "stop_intents": pp.stop_intents,
        });
        // What ran, in the paper's terms: the LLM-enhanced planner only when a feature was
        // injected through an open gate at least once.
        json["configuration"] = serde_json::json!(if s.injected > 0 { "asyncdriver" } else { "gameformer-only" });
        let guard = d.stop_guard.as_ref().map(|g| g.counters()).unwrap_or_default();
        json["stop_guard"] = serde_json::json!({
            "enabled": d.stop_guard.is_some(),
            "commands": guard.commands,
            "stops": guard.stops,
            "overrides": guard.overrides,
        });
        let text = serde_json::to_string_pretty(&json)?;
        std::fs::write(path, text).with_context(|| format!("writing statistics {}", path.display()))?;
    }
    drop(ports);
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("asyncdriver-planner: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
