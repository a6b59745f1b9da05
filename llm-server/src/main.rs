//! `asyncdriver-llm`: the LLM instruction-feature daemon (see the library docs and the process
//! contract: `--config`, `--service-prefix`, `--log-format`, `--stats-out`, SIGTERM → exit 0,
//! sd_notify READY after load and WATCHDOG every loop pass).

use anyhow::{Context, Result, bail};
use asyncdriver_llm::config::{FileConfig, LogFormat};
use asyncdriver_llm::daemon::{Daemon, notify_systemd};
use asyncdriver_llm::pipeline::{AdapterSource, PipelineEngine};
use asyncdriver_llm::stats::write_json;
use asyncdriver_model::llm::model_path;
use asyncdriver_protocol::services::prefix_from_env;
use asyncdriver_protocol::transport::{self, Wait};
use clap::Parser;
use iceoryx2::prelude::{Config, FilePath, NodeBuilder, SemanticString, ipc};
use std::path::PathBuf;
use std::process::ExitCode;

/// Loads the iceoryx2 configuration named here, if set, before any node exists.
const IOX2_CONFIG_ENV: &str = "ASYNCDRIVER_IOX2_CONFIG";

#[derive(Debug, Parser)]
#[command(
    name = "asyncdriver-llm",
    version,
    about = "LLM instruction-feature daemon of AsyncDriver",
    args_override_self = true
)]
struct Cli {
    /// TOML configuration (every key optional; flags override it).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Service prefix (default: env ASYNCDRIVER_SERVICE_PREFIX, else `asyncdriver`).
    #[arg(long)]
    service_prefix: Option<String>,
    #[arg(long, value_enum)]
    log_format: Option<LogFormat>,
    /// Write counters and latency percentiles (JSON) here on exit.
    #[arg(long)]
    stats_out: Option<PathBuf>,
    /// The LLM GGUF (default: env ASYNCDRIVER_MODEL, else the model cache).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Safetensors checkpoint of the map encoder, adapters and heads (default: env
    /// ASYNCDRIVER_LLM_WEIGHTS, else the committed aligned checkpoint, with its LoRA).
    #[arg(long, conflicts_with = "fresh_adapters")]
    adapters: Option<PathBuf>,
    /// LoRA factors of the LLM (stage A; safetensors), merged into the weights at load.
    #[arg(long, conflicts_with = "fresh_adapters")]
    lora: Option<PathBuf>,
    /// Run with freshly initialised, untrained adapters (explicit; logged and counted).
    #[arg(long)]
    fresh_adapters: bool,
    /// Seed of `--fresh-adapters`.
    #[arg(long)]
    fresh_seed: Option<u64>,
    /// Minimum time between scene-triggered features (ms).
    #[arg(long)]
    min_period_ms: Option<u64>,
    /// The paper's fixed interval: compute on scene ticks 0, N, 2N, … (0 = off).
    #[arg(long)]
    frame_interval: Option<u64>,
    /// Event-triggered features (scene change beyond thresholds, or the keep-alive).
    #[arg(long, conflicts_with = "frame_interval")]
    event_triggered: bool,
    /// Map tokens spliced into the prompt (≤ 236).
    #[arg(long)]
    map_tokens: Option<usize>,
    /// CPU threads of the LLM (exported as RAYON_NUM_THREADS).
    #[arg(long)]
    threads: Option<usize>,
    /// Longest loop sleep (ms, 1–1000).
    #[arg(long)]
    poll_ms: Option<u64>,
    /// Exit (status 0, stats written) after publishing this many features.
    #[arg(long)]
    max_features: Option<u64>,
}

impl Cli {
    /// The file configuration with every given flag applied over it.
    fn settings(&self) -> Result<FileConfig> {
        let mut c = match &self.config {
            Some(path) => FileConfig::load(path)?,
            None => FileConfig::default(),
        };
        if let Some(v) = &self.service_prefix {
            c.service_prefix = Some(v.clone());
        }
        if let Some(v) = self.log_format {
            c.log_format = v;
        }
        if let Some(v) = &self.stats_out {
            c.stats_out = Some(v.clone());
        }
        if let Some(v) = &self.model {
            c.model = Some(v.clone());
        }
        if let Some(v) = &self.adapters {
            c.adapters = Some(v.clone());
            c.fresh_adapters = false;
        }
        if let Some(v) = &self.lora {
            c.lora = Some(v.clone());
        }
        if self.fresh_adapters {
            c.fresh_adapters = true;
            c.adapters = None;
            c.lora = None;
        }
        if let Some(v) = self.fresh_seed {
            c.fresh_seed = v;
        }
        if let Some(v) = self.min_period_ms {
            c.min_period_ms = v;
        }
        if self.event_triggered {
            c.event_triggered = true;
        }
        if let Some(v) = self.frame_interval {
            c.frame_interval = v;
        }
        if let Some(v) = self.map_tokens {
            c.feature.map_tokens = v;
        }
        if let Some(v) = self.threads {
            c.feature.threads = v;
        }
        if let Some(v) = self.poll_ms {
            c.poll_ms = v;
        }
        c.resolve_default_checkpoint();
        c.validate()?;
        Ok(c)
    }
}

fn run(cli: &Cli, settings: FileConfig) -> Result<()> {
    if let Some(path) = std::env::var_os(IOX2_CONFIG_ENV) {
        let path = PathBuf::from(path);
        let file = FilePath::new(path.as_os_str().as_encoded_bytes())
            .map_err(|e| anyhow::anyhow!("{IOX2_CONFIG_ENV}={}: not a file path: {e:?}", path.display()))?;
        Config::setup_global_config_from_file(&file)
            .map_err(|e| anyhow::anyhow!("loading the iceoryx2 config {}: {e:?}", path.display()))?;
    }
    let prefix = settings.service_prefix.clone().unwrap_or_else(prefix_from_env);
    transport::cleanup_stale_nodes::<ipc::Service>().context("cleaning up stale iceoryx2 nodes")?;
    let node = NodeBuilder::new().create::<ipc::Service>().context("creating the iceoryx2 node")?;
    // From here a SIGTERM is a request that the loop sees, also during the model load.
    if transport::install_termination_handler(&node) == Wait::Shutdown {
        return Ok(());
    }

    let model = settings.model.clone().unwrap_or_else(model_path::default_model_path);
    if !model.is_file() {
        bail!(
            "model file {} does not exist (run scripts/fetch-model.sh, set {} or pass --model)",
            model.display(),
            model_path::ENV_MODEL
        );
    }
    let adapters = match (&settings.adapters, &settings.lora) {
        (Some(adapters), Some(lora)) => AdapterSource::Aligned { adapters, lora },
        (Some(path), None) => AdapterSource::Checkpoint(path),
        (None, _) => {
            tracing::warn!(
                seed = settings.fresh_seed,
                "--fresh-adapters: the published features come from UNTRAINED adapters"
            );
            AdapterSource::Fresh { seed: settings.fresh_seed }
        }
    };
    let engine = PipelineEngine::load(settings.feature.clone(), &model, adapters)
        .with_context(|| format!("loading the feature pipeline (model {})", model.display()))?;

    let mut cfg = settings.loop_config();
    cfg.max_features = cli.max_features;
    let mut daemon = Daemon::open(node, &prefix, engine, cfg)?;
    daemon.set_fresh_adapters(settings.fresh_adapters);
    tracing::info!(
        prefix,
        min_period_ms = settings.min_period_ms,
        frame_interval = settings.frame_interval,
        map_tokens = settings.feature.map_tokens,
        threads = settings.feature.threads,
        "ready for scenes"
    );
    notify_systemd(&[sd_notify::NotifyState::Ready]);
    daemon.run();
    notify_systemd(&[sd_notify::NotifyState::Stopping]);
    if let Some(path) = &settings.stats_out {
        write_json(path, &daemon.stats_json()).with_context(|| format!("writing stats to {}", path.display()))?;
    }
    tracing::info!(features = daemon.stats().features_published, "stopped");
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let settings = match cli.settings() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("asyncdriver-llm: {e:#}");
            return ExitCode::from(2);
        }
    };
    // candle reads RAYON_NUM_THREADS for every matmul and rayon sizes its pool from it once, so
    // it must be set before anything computes.
    // SAFETY: nothing else runs yet (no logger, no iceoryx2 node, no rayon pool), so no other
    // thread can read the environment concurrently.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", settings.feature.threads.to_string()) };
    // candle runs its elementwise kernels on a pool of its own whose idle workers spin; beside
    // the matmul threads on a two-core machine they only compete (two threads: 235 → 175 ms per
    // refresh with them off), so the elementwise work stays on the calling thread unless the
    // environment says otherwise.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: as above, still before any other thread exists.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    asyncdriver_logging::init("info", settings.log_format);
    match run(&cli, settings) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("asyncdriver-llm: {e:#}");
            ExitCode::FAILURE
        }
    }
}
