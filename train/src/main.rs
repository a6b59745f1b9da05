//! `asyncdriver-train`: build the imitation dataset, fit GameFormer, measure a training step.

use anyhow::{Context, Result, bail};
use asyncdriver_train::augment::AugmentSpec;
use asyncdriver_train::dataset::{self, DEFAULT_BASE_SEED, DatasetSpec, Manifest, Part};
use asyncdriver_train::fit::{FitConfig, Trainer, latest_checkpoint};
use candle_core::Device;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser)]
#[command(name = "asyncdriver-train", about = "Imitation training of the GameFormer-only planner")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate scenarios of all 14 types (evaluation seeds excluded) and cut them into shards.
    Dataset(DatasetArgs),
    /// Train GameFormer (no injection) on a dataset, with resumable checkpoints.
    Fit(FitArgs),
    /// Time training steps on a dataset (prints a table; nothing is saved).
    Bench(BenchArgs),
    /// Generate Planning-QA pairs (JSON lines) from generated and instructed scenes and print
    /// their distribution and the majority-class baseline.
    Qa(QaArgs),
    /// Stage A: align the LLM (LoRA) and the map encoder and adapter on Planning-QA pairs, with
    /// resumable checkpoints.
    Align(AlignArgs),
    /// Planning-QA accuracy per family on the test scenes: the majority-class baseline, the base
    /// LLM with fresh adapters, and stage-A runs (a text-only run is asked without map tokens),
    /// side by side on one sample.
    QaEval(QaEvalArgs),
    /// Stage B: fine-tune the planner with injection on features of the stage-A LLM (cached on
    /// disk), 0 … max-age frames old, on plain and instructed scenes; exports the planner and
    /// the adapters checkpoint with the trained Feature Adapter.
    Inject(InjectArgs),
    /// Write a planner checkpoint's `llm-fingerprint` pin: the fingerprint of the LLM side
    /// (model, adapters, LoRA, `[feature]` settings) as the LLM daemon computes it.
    Pin(PinArgs),
}

#[derive(clap::Args)]
struct PinArgs {
    /// The planner checkpoint directory that gets the `llm-fingerprint` file.
    #[arg(long)]
    planner: PathBuf,
    /// The LLM's adapters checkpoint (with the trained Feature Adapter).
    #[arg(long)]
    adapters: PathBuf,
    /// Its LoRA factors.
    #[arg(long)]
    lora: PathBuf,
    /// A TOML file with the daemon's `[feature]` table (e.g. an export's `llm-feature.toml`).
    #[arg(long)]
    feature_config: PathBuf,
    /// The LLM (GGUF); default: the fetched default model.
    #[arg(long)]
    model: Option<PathBuf>,
}

#[derive(clap::Args)]
struct InjectArgs {
    /// The GameFormer-only checkpoint directory (`model.safetensors`, `gameformer.json`); the
    /// default is the planner daemon's committed weights.
    #[arg(long, default_value = "planner-rt/weights/cpu-small")]
    planner: PathBuf,
    /// The stage-A run directory (its `latest/` LoRA and adapters).
    #[arg(long)]
    align: PathBuf,
    /// Run directory (`latest/`, `train_log.jsonl`, `export/`).
    #[arg(long)]
    out: PathBuf,
    /// Hidden-state cache directory (one file per model fingerprint).
    #[arg(long, default_value = "out/hidden-cache")]
    cache: PathBuf,
    /// The LLM (GGUF); default: the fetched default model.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Plain scenarios per type (every 10th is validation).
    #[arg(long, default_value_t = 10)]
    per_type: usize,
    /// Instructed scenarios per command family (every 10th is validation).
    #[arg(long, default_value_t = 10)]
    instructed_per_family: usize,
    #[arg(long)]
    max_age: Option<usize>,
    #[arg(long)]
    stride: Option<usize>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    batch: Option<usize>,
    #[arg(long)]
    lr: Option<f64>,
    /// Learning-rate factor of the injection blocks and the Feature Adapter (default 10).
    #[arg(long)]
    new_parts_lr_scale: Option<f64>,
    /// One sample every K log steps in the instructed scenarios (default: --stride).
    #[arg(long)]
    instructed_stride: Option<usize>,
    /// The same-budget GameFormer-only control: train on the same samples without the feature.
    #[arg(long)]
    blind: bool,
    /// Visit each sample of the first --onset-window seconds after a command's onset this many
    /// times per epoch (default 1).
    #[arg(long)]
    onset_repeat: Option<usize>,
    /// The window after a command's onset that --onset-repeat weights (s, default 3).
    #[arg(long)]
    onset_window: Option<f64>,
    /// Weight of a smooth-L1 loss on the plan's per-step velocity, added to the imitation loss
    /// (default 0: the paper's losses only).
    #[arg(long)]
    speed_loss_weight: Option<f64>,
    /// Continue from `OUT/latest` (its stored settings win, except `--epochs`).
    #[arg(long)]
    resume: bool,
    /// CPU threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
}

#[derive(clap::Args)]
struct QaEvalArgs {
    /// Planning-QA pairs (`asyncdriver-train qa --out …`); the test part is asked, the training
    /// part gives the majority baseline.
    #[arg(long)]
    qa: PathBuf,
    /// The LLM (GGUF); default: the fetched default model.
    #[arg(long)]
    model: Option<PathBuf>,
    /// A stage-A run directory (its `latest/`); repeatable.
    #[arg(long)]
    run: Vec<PathBuf>,
    /// Leave out the base LLM with fresh adapters.
    #[arg(long)]
    no_fresh: bool,
    /// Test pairs asked per family.
    #[arg(long, default_value_t = 40)]
    per_family: usize,
    /// Seed of the sample order and of the fresh adapters.
    #[arg(long, default_value_t = 11)]
    seed: u64,
    /// Longest answer decoded, in tokens.
    #[arg(long, default_value_t = 200)]
    max_tokens: usize,
    /// Write every answer and the per-class recall here (JSON).
    #[arg(long)]
    out: Option<PathBuf>,
    /// CPU threads (the models answer side by side, each on its own thread).
    #[arg(long, default_value_t = 1)]
    threads: usize,
}

#[derive(clap::Args)]
struct AlignArgs {
    /// Planning-QA pairs (`asyncdriver-train qa --out …`); the training part is used.
    #[arg(long)]
    qa: PathBuf,
    /// Run directory (`latest/`, `train_log.jsonl`).
    #[arg(long)]
    out: PathBuf,
    /// The LLM (GGUF); default: the fetched default model.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Updates in total.
    #[arg(long)]
    steps: Option<u64>,
    #[arg(long)]
    lr: Option<f64>,
    #[arg(long)]
    checkpoint_every: Option<u64>,
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    map_tokens: Option<usize>,
    /// The text-only ablation: no map tokens in the prompt.
    #[arg(long)]
    text_only: bool,
    /// Seed the LLM's scene encoder with the encoder of this GameFormer checkpoint directory
    /// (its width and layer count then set the scene encoder's).
    #[arg(long)]
    map_encoder_from: Option<PathBuf>,
    /// Turns of each scene-grounded family per round of the families (default 1); a resumed
    /// run may change it, and `state.json` records the step.
    #[arg(long)]
    scene_repeat: Option<u64>,
    /// `cpu`, or `cuda` / `cuda:N` in a build with `--features cuda`.
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    device: DeviceChoice,
    /// Continue from `OUT/latest` (its stored settings win, except `--steps` and
    /// `--scene-repeat`).
    #[arg(long)]
    resume: bool,
    /// CPU threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
}

#[derive(clap::Args)]
struct QaArgs {
    /// Output file (JSON lines, one pair each).
    #[arg(long)]
    out: PathBuf,
    /// Plain scenarios per type.
    #[arg(long, default_value_t = 20)]
    per_type: usize,
    /// Instructed scenarios per command family.
    #[arg(long, default_value_t = 10)]
    instructed_per_family: usize,
    /// One scene every K log steps.
    #[arg(long, default_value_t = 10)]
    stride: usize,
    #[arg(long, default_value_t = DEFAULT_BASE_SEED)]
    base_seed: u64,
    #[arg(long, default_value_t = dataset::DEFAULT_INSTRUCTED_BASE_SEED)]
    instructed_base_seed: u64,
    /// Worker threads.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
}

#[derive(clap::Args)]
struct DatasetArgs {
    #[arg(long)]
    out: PathBuf,
    /// Scenarios per type.
    #[arg(long, default_value_t = 40)]
    per_type: usize,
    /// Keep every K-th log step.
    #[arg(long, default_value_t = 5)]
    stride: usize,
    #[arg(long, default_value_t = DEFAULT_BASE_SEED)]
    base_seed: u64,
    /// Every N-th scenario of a type goes to validation.
    #[arg(long, default_value_t = 10)]
    val_every: usize,
    /// Instructed scenarios per command family (stop, resume, set-speed, turns, lane changes,
    /// misleading), whose expert obeys operator commands; 0: none.
    #[arg(long, default_value_t = 0)]
    instructed_per_family: usize,
    #[arg(long, default_value_t = dataset::DEFAULT_INSTRUCTED_BASE_SEED)]
    instructed_base_seed: u64,
    #[arg(long, default_value_t = 512)]
    samples_per_shard: usize,
    /// Add the recorded scenes of `real-train` / `real-val` (under `$ASYNCDRIVER_DATA`), each
    /// training sample stored this many times; 0: generated scenes only.
    #[arg(long, default_value_t = 0)]
    real_repeat: usize,
    /// One recorded sample every K log steps.
    #[arg(long, default_value_t = dataset::DEFAULT_REAL_STRIDE)]
    real_stride: usize,
    /// Scenarios per long-tail family (lane closure, construction zone, accident site, broken-down
    /// vehicle, jaywalker, unprotected left); 0: the 14 nuPlan types only.
    #[arg(long, default_value_t = 0)]
    long_tail_per_type: usize,
    /// Harder variants per nuPlan type that has one (hidden pedestrian, lane closed ahead);
    /// 0: none.
    #[arg(long, default_value_t = 0)]
    hard_variant_per_type: usize,
    /// Neighbour rows given to static objects (cones, barriers, signs) in the frames, after
    /// the agents; 0: agents only, as the reference. A planner fitted on the data keeps it.
    #[arg(long, default_value_t = 0)]
    static_object_rows: usize,
    /// Worker threads for scenario generation.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Give training samples perturbed copies (ego-state augmentation) with this probability
    /// (0: none).
    #[arg(long, default_value_t = 0.0)]
    augment_probability: f64,
    /// Standard deviation of the longitudinal offset of a perturbed copy (m).
    #[arg(long, default_value_t = AugmentSpec::default().longitudinal_sigma_m)]
    augment_longitudinal: f64,
    /// Standard deviation of the lateral offset (m).
    #[arg(long, default_value_t = AugmentSpec::default().lateral_sigma_m)]
    augment_lateral: f64,
    /// Standard deviation of the heading offset (rad).
    #[arg(long, default_value_t = AugmentSpec::default().heading_sigma_rad)]
    augment_heading: f64,
    /// Seconds over which a perturbed copy's target returns to the expert's.
    #[arg(long, default_value_t = AugmentSpec::default().return_horizon_s)]
    augment_return: f64,
}

#[derive(clap::Args)]
struct FitArgs {
    #[arg(long)]
    data: PathBuf,
    /// Checkpoint directory.
    #[arg(long)]
    out: PathBuf,
    /// TOML file with [`FitConfig`] keys; flags below override it.
    #[arg(long)]
    config_file: Option<PathBuf>,
    /// Network preset: cpu-default, cpu-small, paper or tiny.
    #[arg(long)]
    config: Option<String>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    batch: Option<usize>,
    #[arg(long)]
    lr: Option<f64>,
    #[arg(long)]
    weight_decay: Option<f64>,
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    dropout: Option<f32>,
    #[arg(long)]
    checkpoint_every: Option<u64>,
    #[arg(long)]
    max_val_samples: Option<usize>,
    #[arg(long)]
    threads: Option<usize>,
    /// Stop (with a checkpoint) after this many updates in total; `--resume` continues.
    #[arg(long)]
    stop_at_step: Option<u64>,
    /// Continue from `OUT/latest` (the stored configuration wins, except `--epochs`).
    #[arg(long, conflicts_with = "init_from")]
    resume: bool,
    /// Start a fresh run from the network weights of this checkpoint directory (for example
    /// `OLD_OUT/best`) instead of a seeded initialisation.
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Where the network trains: `cpu`, or `cuda` / `cuda:N` in a build with `--features cuda`.
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    device: DeviceChoice,
}

#[derive(clap::Args)]
struct BenchArgs {
    #[arg(long)]
    data: PathBuf,
    #[arg(long, default_value = "cpu-default")]
    config: String,
    /// Batch sizes to time.
    #[arg(long, value_delimiter = ',', default_value = "8,32")]
    batch: Vec<usize>,
    /// Timed steps per batch size (after one warm-up step).
    #[arg(long, default_value_t = 5)]
    steps: usize,
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// `cpu`, or `cuda` / `cuda:N` in a build with `--features cuda`.
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    device: DeviceChoice,
}

/// A `--device` value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DeviceChoice {
    Cpu,
    Cuda(usize),
}

fn parse_device(s: &str) -> Result<DeviceChoice, String> {
    match s {
        "cpu" => Ok(DeviceChoice::Cpu),
        "cuda" => Ok(DeviceChoice::Cuda(0)),
        _ => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => Ok(DeviceChoice::Cuda(n)),
            _ => Err(format!("{s:?}: expected cpu, cuda or cuda:N")),
        },
    }
}

impl DeviceChoice {
    /// The candle device; a CUDA choice in a build without the `cuda` feature is an error that
    /// says so (candle's `NotCompiledWithCudaSupport`).
    fn open(self) -> Result<Device> {
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Cuda(n) => Device::new_cuda(n)
                .with_context(|| format!("--device cuda:{n} (build with `--features cuda` on a machine with CUDA)")),
        }
    }
}

/// Compute threads: candle's matrix products read `RAYON_NUM_THREADS` on every call and its
/// other parallel kernels use rayon's global pool, so both are set before any work starts.
fn set_threads(n: usize) -> Result<()> {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: called at the start of main, before any thread exists.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", n.to_string()) };
    }
    rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("rayon pool")?;
    Ok(())
}

fn main() -> Result<()> {
    asyncdriver_logging::init("info", asyncdriver_logging::LogFormat::Text);
    match Cli::parse().command {
        Command::Dataset(a) => run_dataset(a),
        Command::Qa(a) => run_qa(a),
        Command::Align(a) => run_align(a),
        Command::QaEval(a) => run_qa_eval(a),
        Command::Inject(a) => run_inject(a),
        Command::Pin(a) => run_pin(a),
        Command::Fit(a) => run_fit(a),
        Command::Bench(a) => run_bench(a),
    }
}

fn run_dataset(a: DatasetArgs) -> Result<()> {
    set_threads(a.jobs.max(1))?;
    let excluded = dataset::eval_exclusions()?;
    let spec = DatasetSpec {
        base_seed: a.base_seed,
        per_type: a.per_type,
        stride: a.stride,
        val_every: a.val_every,
        samples_per_shard: a.samples_per_shard,
        instructed_per_family: a.instructed_per_family,
        instructed_base_seed: a.instructed_base_seed,
        real_repeat: a.real_repeat,
        real_stride: a.real_stride.max(1),
        long_tail_per_type: a.long_tail_per_type,
        hard_variant_per_type: a.hard_variant_per_type,
        static_object_rows: a.static_object_rows.min(asyncdriver_protocol::dims::MAX_NEIGHBORS),
        augment: (a.augment_probability > 0.0).then(|| AugmentSpec {
            probability: a.augment_probability,
            longitudinal_sigma_m: a.augment_longitudinal,
            lateral_sigma_m: a.augment_lateral,
            heading_sigma_rad: a.augment_heading,
            return_horizon_s: a.augment_return,
            ..AugmentSpec::default()
        }),
    };
    let total = a.per_type * asyncdriver_sim::scenario::ScenarioType::ALL.len()
        + a.long_tail_per_type * asyncdriver_sim::scenario::ScenarioType::LONG_TAIL.len()
        + a.hard_variant_per_type * dataset::hard_variant_types().len()
        + a.instructed_per_family * asyncdriver_sim::scenarios::instructed::Family::ALL.len();
    let pb = ProgressBar::new(total as u64);
    pb.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} scenarios {elapsed} eta {eta} {msg}")?);
    let started = Instant::now();
    let manifest = dataset::build_dataset(
        &a.out,
        &spec,
        &excluded,
        &|r| {
            pb.inc(1);
            if let Some(e) = &r.error {
                say(&pb, format!("{} seed {}: {e}", r.scenario_type, r.seed));
            }
        },
        &|r| {
            pb.inc_length(1);
            pb.inc(1);
            if let Some(e) = &r.error {
                say(&pb, format!("recorded {}: {e}", r.scenario));
            }
        },
    )?;
    pb.finish();
    if !manifest.real_scenarios.is_empty() {
        let count = |part: Part| {
            let of_part = manifest.real_scenarios.iter().filter(|r| r.part == part && r.error.is_none());
            (of_part.clone().count(), of_part.map(|r| r.samples).sum::<usize>())
        };
        let ((train_scenes, train_samples), (val_scenes, val_samples)) = (count(Part::Train), count(Part::Val));
        let failed = manifest.real_scenarios.iter().filter(|r| r.error.is_some()).count();
        println!(
            "recorded: train {train_samples} distinct samples ×{} from {train_scenes} scenes, val {val_samples} samples \
             from {val_scenes} scenes, {failed} did not import",
            a.real_repeat
        );
    }
    let failed = manifest.scenarios.iter().filter(|r| r.error.is_some()).count();
    println!(
        "wrote {}: train {} samples ({} perturbed) / {} scenarios, val {} samples / {} scenarios, {failed} failed, \
         {} eval seeds skipped, {:.0} s",
        a.out.display(),
        manifest.train.samples,
        manifest.train.perturbed,
        manifest.train.scenarios,
        manifest.val.samples,
        manifest.val.scenarios,
        manifest.excluded_skipped,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn run_align(a: AlignArgs) -> Result<()> {
    use asyncdriver_train::align::{self, AlignSpec, Aligner};
    use asyncdriver_train::qa::{QaPair, QaPart};
    use std::io::{BufRead, Write};
    set_threads(a.threads.max(1))?;
    let model = a.model.clone().unwrap_or_else(asyncdriver_model::llm::model_path::default_model_path);
    let file = std::fs::File::open(&a.qa).with_context(|| format!("opening {}", a.qa.display()))?;
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let pair: QaPair =
            serde_json::from_str(&line?).with_context(|| format!("{} line {}", a.qa.display(), i + 1))?;
        match pair.part {
            QaPart::Train => train.push(pair),
            QaPart::Val => val.push(pair),
            QaPart::Test => {}
        }
    }
    if train.is_empty() {
        bail!("{} has no training pairs", a.qa.display());
    }
    let latest = a.out.join("latest");
    let device = a.device.open()?;
    let mut aligner = if a.resume {
        Aligner::resume(&model, &latest, &device).with_context(|| format!("resuming from {}", latest.display()))?
    } else {
        let mut spec = AlignSpec::default();
        macro_rules! set {
            ($($field:ident),*) => { $(if let Some(v) = a.$field { spec.$field = v; })* };
        }
        set!(steps, lr, checkpoint_every, seed, map_tokens, scene_repeat);
        spec.text_only = a.text_only;
        if let Some(dir) = &a.map_encoder_from {
            let path = dir.join("gameformer.json");
            let cfg: asyncdriver_model::gameformer::GameFormerConfig = serde_json::from_str(
                &std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?,
            )
            .with_context(|| format!("parsing {}", path.display()))?;
            spec.map_encoder_width = asyncdriver_model::multimodal::MapEncoderWidth::matching(&cfg)
                .with_context(|| format!("{}: the encoder matches no scene-encoder width", path.display()))?;
            spec.map_encoder_layers = cfg.encoder_layers;
            spec.map_encoder_from = Some(dir.clone());
        }
        Aligner::new(&model, spec, &device)?
    };
    if let Some(r) = a.scene_repeat {
        aligner.set_scene_repeat(r);
    }
    let steps = a.steps.unwrap_or(aligner.state().spec.steps);
    let spec = aligner.state().spec.clone();
    let groups = align::by_class(&train);
    // A fixed validation probe: the first two pairs of every family.
    let probe: Vec<&QaPair> = align::by_family(&val).values().flat_map(|v| v.iter().take(2).copied()).collect();
    std::fs::create_dir_all(&a.out)?;
    let log_path = a.out.join("train_log.jsonl");
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(&log_path)?;
    println!(
        "align: {} training pairs in {} families, {} validation probes; steps {}..{steps}, lr {}, map tokens {}{}, LoRA r {} α {}, {} thread(s)",
        train.len(),
        groups.len(),
        probe.len(),
        aligner.state().step,
        spec.lr,
        spec.map_tokens,
        if spec.text_only { " (text-only: none spliced)" } else { "" },
        spec.lora_rank,
        spec.lora_alpha,
        a.threads
    );
    let pb = ProgressBar::new(steps);
    pb.set_position(aligner.state().step);
    pb.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} steps {elapsed} eta {eta} {msg}")?);
    let validate = |aligner: &Aligner| -> Result<f64> {
        let mut sum = 0.0;
        for p in &probe {
            sum += f64::from(aligner.loss(p)?.0.to_scalar::<f32>()?);
        }
        Ok(if probe.is_empty() { f64::NAN } else { sum / probe.len() as f64 })
    };
    while aligner.state().step < steps {
        let step = aligner.state().step;
        let Some(pair) = align::pair_for_step(&groups, spec.seed, step, spec.scene_repeat) else { bail!("no pairs") };
        let entry = aligner.step(pair)?;
        serde_json::to_writer(&mut log, &entry)?;
        log.write_all(b"\n")?;
        pb.set_position(entry.step);
        pb.set_message(format!("loss ema {:.3}", aligner.state().loss_ema.unwrap_or(f64::NAN)));
        if entry.step % spec.checkpoint_every == 0 || entry.step == steps {
            aligner.save(&latest)?;
            let val_loss = validate(&aligner)?;
            say(
                &pb,
                format!(
                    "step {}: loss ema {:.4}, validation loss {val_loss:.4} (checkpoint written)",
                    entry.step,
                    aligner.state().loss_ema.unwrap_or(f64::NAN)
                ),
            );
            serde_json::to_writer(&mut log, &serde_json::json!({ "step": entry.step, "validation_loss": val_loss }))?;
            log.write_all(b"\n")?;
        }
    }
    pb.finish();
    println!("align: {} steps done; checkpoint in {}", aligner.state().step, latest.display());
    Ok(())
}

fn run_inject(a: InjectArgs) -> Result<()> {
    use asyncdriver_model::multimodal::{FeatureConfig, FeaturePipeline};
    use asyncdriver_train::inject::{self, HiddenCache, InjectTrainer};
    use asyncdriver_train::qa_eval::RunCheckpoint;
    use std::io::Write;
    set_threads(a.threads.max(1))?;
    let model = a.model.clone().unwrap_or_else(asyncdriver_model::llm::model_path::default_model_path);
    let (spec, latest) = inject_spec(&a)?;
    // The stage-A checkpoint is copied into the run, so that a later stage-A step does not
    // change what this run's cached features and export belong to.
    let snapshot = a.out.join("stage-a");
    if !a.resume {
        let from = a.align.join("latest");
        let to = snapshot.join("latest");
        std::fs::create_dir_all(&to)?;
        for name in ["lora.safetensors", "adapters.safetensors", "state.json"] {
            std::fs::copy(from.join(name), to.join(name))
                .with_context(|| format!("copying {} into the run", from.join(name).display()))?;
        }
    }
    let stage_a = RunCheckpoint::of_run(&snapshot)?;
    if stage_a.text_only {
        bail!("{} is a text-only run; stage B needs the aligned model with map tokens", a.align.display());
    }
    let config = FeatureConfig { threads: a.threads.max(1), ..stage_a.features.clone() };
    let pipeline = FeaturePipeline::load_aligned(config, &model, &stage_a.adapters, &stage_a.lora)?;
    let d = pipeline.llm().config().hidden_size;
    let mut cache = HiddenCache::open(&a.cache, pipeline.fingerprint().hash, d)?;
    let (train, val) = inject_samples(&a, &spec, &pipeline, &mut cache)?;
    if let Some(probe) = inject::command_probe(&train, &val) {
        let classes: Vec<String> = probe.per_class.iter().map(|(c, n, k)| format!("{c} {k}/{n}")).collect();
        println!(
            "inject: the hidden states name the active command with {:.1} % accuracy on validation (nearest centroid; majority {:.1} %): {}",
            100.0 * probe.accuracy,
            100.0 * probe.majority,
            classes.join(", ")
        );
        std::fs::create_dir_all(&a.out)?;
        std::fs::write(a.out.join("command-probe.json"), serde_json::to_vec_pretty(&probe)?)?;
    }
    let pool = inject::epoch_pool(&train, &spec);
    println!(
        "inject: an epoch visits {} samples ({} within {:.1} s of a command's onset, {}× each)",
        pool.len(),
        train.iter().filter(|s| s.near_onset(spec.onset_window_s)).count(),
        spec.onset_window_s,
        spec.onset_repeat.max(1)
    );
    let mut trainer = if a.resume {
        let t = InjectTrainer::resume(&latest, d)?;
        if t.state.llm_fingerprint != pipeline.fingerprint().hash || t.state.train_samples != train.len() {
            bail!(
                "{} was trained on {} samples of LLM {:016x}; this data has {} samples of {:016x}",
                latest.display(),
                t.state.train_samples,
                t.state.llm_fingerprint,
                train.len(),
                pipeline.fingerprint().hash
            );
        }
        t
    } else {
        let mut t = InjectTrainer::new(&a.planner, &stage_a.adapters, d, spec.clone())?;
        t.state.llm_fingerprint = pipeline.fingerprint().hash;
        t.state.train_samples = train.len();
        t
    };
    trainer.state.spec.epochs = spec.epochs;
    std::fs::create_dir_all(&a.out)?;
    let log_path = a.out.join("train_log.jsonl");
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(&log_path)?;
    let before = (trainer.evaluate(&val, true)?, trainer.evaluate(&val, false)?);
    let (val_plain, val_instructed): (Vec<_>, Vec<_>) = val.iter().cloned().partition(|s| !s.instructed);
    println!(
        "start: validation loss {:.4} (plan ADE {:.3} m) with the feature, {:.4} without; largest |tanh(gate)| {:.4}",
        before.0.loss, before.0.plan_ade, before.1.loss, before.0.max_gate
    );
    println!("{}", inject_parts(&trainer, &val_plain, &val_instructed)?.line());
    print_stop_agreement(&trainer, &val_instructed, |l| println!("{l}"))?;
    let steps_per_epoch = pool.len().div_ceil(spec.batch);
    let total = (steps_per_epoch * spec.epochs) as u64;
    let pb = ProgressBar::new(total);
    pb.set_position(trainer.state.step);
    pb.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} steps {elapsed} eta {eta} {msg}")?);
    while trainer.state.epoch < spec.epochs {
        let epoch = trainer.state.epoch;
        let order: Vec<usize> =
            asyncdriver_train::fit::epoch_order(pool.len(), spec.seed, epoch).into_iter().map(|i| pool[i]).collect();
        let done_in_epoch = (trainer.state.step as usize).saturating_sub(epoch * steps_per_epoch);
        for chunk in order.chunks(spec.batch).skip(done_in_epoch) {
            let batch: Vec<&inject::InjectSample> = chunk.iter().map(|&i| &train[i]).collect();
            let stats = trainer.step(&batch)?;
            serde_json::to_writer(
                &mut log,
                &serde_json::json!({"step": trainer.state.step, "epoch": epoch, "train": stats}),
            )?;
            log.write_all(b"\n")?;
            pb.inc(1);
            pb.set_message(format!("loss {:.3} gate {:.4}", stats.loss, stats.max_gate));
        }
        trainer.state.epoch += 1;
        let with = trainer.evaluate(&val, true)?;
        let without = trainer.evaluate(&val, false)?;
        let parts = inject_parts(&trainer, &val_plain, &val_instructed)?;
        trainer.save(&latest)?;
        say(
            &pb,
            format!(
                "epoch {}: validation loss {:.4} (plan ADE {:.3} m) with the feature, {:.4} ({:.3} m) without; largest |tanh(gate)| {:.4}",
                epoch + 1,
                with.loss,
                with.plan_ade,
                without.loss,
                without.plan_ade,
                with.max_gate
            ),
        );
        say(&pb, parts.line());
        print_stop_agreement(&trainer, &val_instructed, |l| say(&pb, l))?;
        serde_json::to_writer(
            &mut log,
            &serde_json::json!({"epoch": epoch + 1, "val_injected": with, "val_blind": without, "parts": parts}),
        )?;
        log.write_all(b"\n")?;
    }
    pb.finish();
    export_inject(&trainer, &a, &stage_a, &model, pipeline.fingerprint().hash)
}

/// The stage-B settings: the arguments over the defaults, or a resumed run's stored ones (only
/// `--epochs` overrides them); and the checkpoint directory to write (or resume from).
fn inject_spec(a: &InjectArgs) -> Result<(asyncdriver_train::inject::InjectSpec, PathBuf)> {
    use asyncdriver_train::inject::{self, InjectSpec, InjectTrainer};
    let mut latest = a.out.join("latest");
    let mut spec = InjectSpec::default();
    if a.resume {
        latest = InjectTrainer::latest(&a.out)
            .with_context(|| format!("resuming: {} has no checkpoint", a.out.display()))?;
        let text = std::fs::read_to_string(latest.join("state.json"))
            .with_context(|| format!("resuming from {}", latest.display()))?;
        let state: inject::InjectState = serde_json::from_str(&text)?;
        spec = state.spec;
    } else {
        macro_rules! set {
            ($($field:ident),*) => { $(if let Some(v) = a.$field { spec.$field = v; })* };
        }
        set!(max_age, stride, epochs, batch, lr, new_parts_lr_scale, onset_repeat, speed_loss_weight);
        if let Some(w) = a.onset_window {
            spec.onset_window_s = w;
        }
        spec.blind = a.blind;
        spec.instructed_stride = a.instructed_stride.or(spec.instructed_stride);
    }
    if let Some(e) = a.epochs {
        spec.epochs = e;
    }
    Ok((spec, latest))
}

/// The training and validation samples of stage B with their hidden states (cached, or
/// computed by `pipeline` and cached), with a progress bar over the scenarios.
fn inject_samples(
    a: &InjectArgs,
    spec: &asyncdriver_train::inject::InjectSpec,
    pipeline: &asyncdriver_model::multimodal::FeaturePipeline,
    cache: &mut asyncdriver_train::inject::HiddenCache,
) -> Result<(Vec<asyncdriver_train::inject::InjectSample>, Vec<asyncdriver_train::inject::InjectSample>)> {
    use asyncdriver_train::inject;
    let excluded = dataset::eval_exclusions()?;
    let (mut plans, _) = dataset::plan_scenarios(DEFAULT_BASE_SEED, a.per_type, 10, &excluded);
    plans.extend(dataset::plan_instructed(
        dataset::DEFAULT_INSTRUCTED_BASE_SEED,
        a.instructed_per_family,
        10,
        &excluded,
    )?);
    println!(
        "inject: {} scenarios ({} per type, {} instructed per family), features 0..={} steps old, LLM {} ({} cached hidden states)",
        plans.len(),
        a.per_type,
        a.instructed_per_family,
        spec.max_age,
        pipeline.fingerprint().name,
        cache.len()
    );
    let pb = ProgressBar::new(plans.len() as u64);
    pb.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} scenarios {elapsed} eta {eta} {msg}")?);
    let (mut train, mut val) = (Vec::new(), Vec::new());
    let mut computed = 0;
    for plan in &plans {
        let (samples, n) = inject::scenario_inject_samples(plan, spec, pipeline, cache)?;
        computed += n;
        match plan.part {
            Part::Train => train.extend(samples),
            Part::Val => val.extend(samples),
        }
        pb.inc(1);
        pb.set_message(format!("{computed} hidden states computed"));
    }
    pb.finish_and_clear();
    println!(
        "inject: {} training and {} validation samples; {computed} hidden states computed, the rest cached",
        train.len(),
        val.len()
    );
    if train.is_empty() {
        bail!("no training samples");
    }
    if val.is_empty() {
        bail!("no validation samples: every 10th scenario of a type is validation, so ask for --per-type 10 or more");
    }
    Ok((train, val))
}

/// Writes `OUT/export/`: the planner (with its pin unless blind), the adapters with the trained
/// Feature Adapter, the stage-A LoRA and the `[feature]` settings they were trained with.
fn export_inject(
    trainer: &asyncdriver_train::inject::InjectTrainer,
    a: &InjectArgs,
    stage_a: &asyncdriver_train::qa_eval::RunCheckpoint,
    model: &Path,
    trained_on: u64,
) -> Result<()> {
    use asyncdriver_model::multimodal::FeatureConfig;
    let export = a.out.join("export");
    trainer.export(&export.join("planner"), &export.join("llm-adapters.safetensors"))?;
    std::fs::copy(&stage_a.lora, export.join("llm-lora.safetensors"))?;
    // The planner daemon pins the fingerprint of the exported LLM side (its adapters hold the
    // trained Feature Adapter, so it is not the training pipeline's). The blind control learned
    // nothing from the feature, so it pins none.
    if !trainer.state.spec.blind {
        let features = FeatureConfig { threads: a.threads.max(1), ..stage_a.features.clone() };
        write_pin(
            &export.join("planner"),
            features,
            model,
            &export.join("llm-adapters.safetensors"),
            &export.join("llm-lora.safetensors"),
        )?;
    }
    // The daemon's [feature] knobs the adapters were trained with.
    #[derive(serde::Serialize)]
    struct FeatureTable<'a> {
        feature: &'a FeatureConfig,
    }
    let table = toml::to_string(&FeatureTable { feature: &stage_a.features })?;
    std::fs::write(
        export.join("llm-feature.toml"),
        format!("# The LLM daemon's [feature] settings these adapters were trained with.\n{table}"),
    )?;
    println!(
        "inject: done; in {}: the planner (planner/), the LLM's adapters and LoRA (llm-adapters.safetensors, llm-lora.safetensors) and their [feature] settings (llm-feature.toml); trained on hidden states of LLM {:016x}",
        export.display(),
        trained_on
    );
    Ok(())
}

/// Validation plan ADE of the plain and the instructed samples, and of the instructed ones in
/// the first seconds after a command's onset (where only the feature can tell), injected and
/// blind.
#[derive(serde::Serialize)]
struct InjectParts {
    plain: [f64; 2],
    instructed: [f64; 2],
    onset: [f64; 2],
    plain_samples: usize,
    instructed_samples: usize,
    onset_samples: usize,
}

impl InjectParts {
    fn line(&self) -> String {
        format!(
            "  plan ADE injected / blind: plain {:.3} / {:.3} m ({} samples), instructed {:.3} / {:.3} m ({} samples), after an onset {:.3} / {:.3} m ({} samples)",
            self.plain[0],
            self.plain[1],
            self.plain_samples,
            self.instructed[0],
            self.instructed[1],
            self.instructed_samples,
            self.onset[0],
            self.onset[1],
            self.onset_samples
        )
    }
}

fn inject_parts(
    trainer: &asyncdriver_train::inject::InjectTrainer,
    plain: &[asyncdriver_train::inject::InjectSample],
    instructed: &[asyncdriver_train::inject::InjectSample],
) -> Result<InjectParts> {
    let ade = |s: &[asyncdriver_train::inject::InjectSample]| -> Result<[f64; 2]> {
        Ok([trainer.evaluate(s, true)?.plan_ade, trainer.evaluate(s, false)?.plan_ade])
    };
    let window = trainer.state.spec.onset_window_s;
    let onset: Vec<_> = instructed.iter().filter(|s| s.near_onset(window)).cloned().collect();
    Ok(InjectParts {
        plain: ade(plain)?,
        instructed: ade(instructed)?,
        onset: ade(&onset)?,
        plain_samples: plain.len(),
        instructed_samples: instructed.len(),
        onset_samples: onset.len(),
    })
}

/// The open-loop stop agreement of the validation samples after a `stop`, injected and blind, at
/// the planner's default stop-intent speed.
fn print_stop_agreement(
    trainer: &asyncdriver_train::inject::InjectTrainer,
    instructed: &[asyncdriver_train::inject::InjectSample],
    mut out: impl FnMut(String),
) -> Result<()> {
    // The planner's default `stop_intent_speed` (m/s).
    let speed = 0.5;
    // The first seconds are where only the feature can tell: later the ego's own history
    // already decelerates.
    let window = trainer.state.spec.onset_window_s;
    for (within, when) in [(Some(window), format!("within {window:.0} s of a stop")), (None, "after a stop".into())] {
        for (inject, name) in [(true, "injected"), (false, "blind")] {
            let a = trainer.stop_agreement(instructed, inject, speed, within)?;
            out(format!("  {when}, {name}: {}", a.line()));
        }
    }
    Ok(())
}

/// Loads the LLM side as the daemon does (which also checks that it loads) and writes its
/// fingerprint into `planner_dir/llm-fingerprint`.
fn write_pin(
    planner_dir: &Path,
    features: asyncdriver_model::multimodal::FeatureConfig,
    model: &Path,
    adapters: &Path,
    lora: &Path,
) -> Result<u64> {
    let pipeline = asyncdriver_model::multimodal::FeaturePipeline::load_aligned(features, model, adapters, lora)
        .with_context(|| format!("loading the LLM side {} + {}", adapters.display(), lora.display()))?;
    let fp = pipeline.fingerprint();
    let path = planner_dir.join("llm-fingerprint");
    std::fs::write(
        &path,
        format!("# The LLM feature this planner was fine-tuned with: {}\n{:016x}\n", fp.name, fp.hash),
    )
    .with_context(|| format!("writing {}", path.display()))?;
    println!("pin: {} = {:016x} ({})", path.display(), fp.hash, fp.name);
    Ok(fp.hash)
}

fn run_pin(a: PinArgs) -> Result<()> {
    set_threads(1)?;
    #[derive(serde::Deserialize)]
    struct FeatureTable {
        feature: asyncdriver_model::multimodal::FeatureConfig,
    }
    let text = std::fs::read_to_string(&a.feature_config)
        .with_context(|| format!("reading {}", a.feature_config.display()))?;
    let table: FeatureTable =
        toml::from_str(&text).with_context(|| format!("parsing {}", a.feature_config.display()))?;
    let model = a.model.clone().unwrap_or_else(asyncdriver_model::llm::model_path::default_model_path);
    write_pin(&a.planner, table.feature, &model, &a.adapters, &a.lora)?;
    Ok(())
}

fn run_qa_eval(a: QaEvalArgs) -> Result<()> {
    use asyncdriver_train::qa::{self, QaPair, QaPart};
    use asyncdriver_train::qa_eval::{self, Answerer, Scores};
    use std::io::BufRead;
    set_threads(a.threads.max(1))?;
    let model = a.model.clone().unwrap_or_else(asyncdriver_model::llm::model_path::default_model_path);
    let file = std::fs::File::open(&a.qa).with_context(|| format!("opening {}", a.qa.display()))?;
    let mut pairs = Vec::new();
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let pair: QaPair =
            serde_json::from_str(&line?).with_context(|| format!("{} line {}", a.qa.display(), i + 1))?;
        pairs.push(pair);
    }
    let sample = qa_eval::test_sample(&pairs, a.per_family, a.seed);
    if sample.is_empty() {
        bail!("{} has no test pairs", a.qa.display());
    }
    let train: Vec<QaPair> = pairs.iter().filter(|p| p.part == QaPart::Train).cloned().collect();
    let sampled: Vec<QaPair> = sample.iter().map(|p| (*p).clone()).collect();
    let majority = qa::majority_baseline(&train, &sampled);
    let mut answerers = Vec::new();
    if !a.no_fresh {
        answerers.push(Answerer::fresh(&model, a.seed)?);
    }
    for run in &a.run {
        answerers.push(Answerer::of_run(&model, run).with_context(|| format!("loading run {}", run.display()))?);
    }
    println!(
        "qa-eval: {} test pairs ({} per family at most, seed {}), {} model(s), greedy decoding up to {} tokens, {} thread(s)",
        sample.len(),
        a.per_family,
        a.seed,
        answerers.len(),
        a.max_tokens,
        a.threads
    );
    // Each model answers on its own thread (the models are independent; with `--threads` equal
    // to the model count every one has a core).
    let bars = indicatif::MultiProgress::new();
    let style = ProgressStyle::with_template("{bar:40} {pos}/{len} pairs {elapsed} eta {eta} {msg}")?;
    let results: Vec<Result<(Scores, f64)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = answerers
            .iter()
            .map(|answerer| {
                let pb = bars.add(ProgressBar::new(sample.len() as u64));
                pb.set_style(style.clone());
                pb.set_message(answerer.name.clone());
                let sample = &sample;
                scope.spawn(move || -> Result<(Scores, f64)> {
                    let started = std::time::Instant::now();
                    let mut s = Scores::default();
                    for pair in sample {
                        s.add(pair, answerer.answer(pair, a.max_tokens)?);
                        pb.inc(1);
                    }
                    pb.finish_and_clear();
                    Ok((s, started.elapsed().as_secs_f64()))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("an answering thread panicked"))))
            .collect()
    });
    let mut scores: Vec<Scores> = Vec::new();
    for (answerer, result) in answerers.iter().zip(results) {
        let (s, seconds) = result?;
        println!(
            "{}: {} ({}) answered {} pairs in {seconds:.0} s",
            answerer.name,
            answerer.weights_name(),
            if answerer.name.starts_with("text-only") { "no map tokens" } else { "map tokens" },
            sample.len(),
        );
        scores.push(s);
    }
    let mut columns: Vec<(&str, &qa::Accuracy)> = vec![("majority class", &majority)];
    for (answerer, s) in answerers.iter().zip(&scores) {
        columns.push((answerer.name.as_str(), &s.accuracy));
    }
    println!("\n{}", qa_eval::table(&columns));
    for (answerer, s) in answerers.iter().zip(&scores) {
        let recall: Vec<String> = s
            .recall
            .iter()
            .filter(|((f, _), _)| f.is_categorical())
            .map(|((f, c), (r, n))| format!("{f}/{c} {r}/{n}"))
            .collect();
        println!("recall per class, {}: {}", answerer.name, recall.join(", "));
    }
    if let Some(out) = &a.out {
        let record: Vec<serde_json::Value> = answerers
            .iter()
            .zip(&scores)
            .map(|(answerer, s)| {
                serde_json::json!({
                    "model": answerer.name,
                    "weights": answerer.weights_name(),
                    "recall": s.recall.iter().map(|((f, c), (r, n))| serde_json::json!({"family": f, "class": c, "right": r, "asked": n})).collect::<Vec<_>>(),
                    "answers": s.answered,
                })
            })
            .collect();
        std::fs::write(out, serde_json::to_vec_pretty(&record)?)
            .with_context(|| format!("writing {}", out.display()))?;
        println!("answers written to {}", out.display());
    }
    Ok(())
}

fn run_qa(a: QaArgs) -> Result<()> {
    use asyncdriver_train::qa;
    use rayon::prelude::*;
    use std::io::Write;
    set_threads(a.jobs.max(1))?;
    let started = Instant::now();
    let plan = qa::plan(a.base_seed, a.per_type, a.instructed_base_seed, a.instructed_per_family)?;
    let pb = ProgressBar::new(plan.len() as u64);
    pb.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} scenarios {elapsed} eta {eta} {msg}")?);
    let file = std::fs::File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut out = std::io::BufWriter::new(file);
    let mut dist = qa::Distribution::default();
    let (mut train, mut test) = (Vec::new(), Vec::new());
    let (mut pairs, mut failed) = (0usize, 0usize);
    // Chunks in plan order, so the file does not depend on the thread count.
    for chunk in plan.chunks(4 * a.jobs.max(1)) {
        let results: Vec<_> = chunk.par_iter().map(|p| (p, qa::scenario_pairs(p, a.stride))).collect();
        for (p, r) in results {
            pb.inc(1);
            match r {
                Ok(list) => {
                    for pair in list {
                        dist.add(&pair);
                        serde_json::to_writer(&mut out, &pair)?;
                        out.write_all(b"\n")?;
                        pairs += 1;
                        match pair.part {
                            qa::QaPart::Train => train.push(pair),
                            qa::QaPart::Test => test.push(pair),
                            qa::QaPart::Val => {}
                        }
                    }
                }
                Err(e) => {
                    failed += 1;
                    say(&pb, format!("{} seed {}: {e}", p.scenario_type, p.seed));
                }
            }
        }
    }
    out.flush()?;
    pb.finish_and_clear();
    println!("{}", dist.table());
    println!("majority-class baseline: each family answered with its most frequent training answer, scored on test");
    let baseline = qa::majority_baseline(&train, &test);
    for family in qa::QaFamily::ALL {
        if let (Some(share), Some(&(_, n))) = (baseline.share(family), baseline.per_family.get(&family)) {
            let most = dist.majority_share(family).map(|(a, _)| a).unwrap_or_default();
            println!("  {:<22} {:>5.1} % of {n:>5}  (most frequent overall: {most})", family.name(), 100.0 * share);
        }
    }
    println!(
        "wrote {}: {pairs} pairs from {} scenarios ({failed} failed) in {:.1} s",
        a.out.display(),
        plan.len() - failed,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn fit_config(a: &FitArgs) -> Result<FitConfig> {
    let mut cfg = match &a.config_file {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => FitConfig::default(),
    };
    if let Some(v) = &a.config {
        cfg.preset = v.clone();
    }
    macro_rules! set {
        ($($field:ident),*) => { $(if let Some(v) = a.$field { cfg.$field = v; })* };
    }
    set!(epochs, batch, lr, weight_decay, seed, checkpoint_every, threads);
    if a.dropout.is_some() {
        cfg.dropout = a.dropout;
    }
    if a.max_val_samples.is_some() {
        cfg.max_val_samples = a.max_val_samples;
    }
    Ok(cfg)
}

fn run_fit(a: FitArgs) -> Result<()> {
    let cfg = fit_config(&a)?;
    set_threads(cfg.threads)?;
    let device = a.device.open()?;
    let manifest = Manifest::read(&a.data)?;
    let load_started = Instant::now();
    let train = dataset::load_part(&a.data, &manifest, Part::Train)?;
    let val = dataset::load_part(&a.data, &manifest, Part::Val)?;
    let bytes: usize = train.iter().chain(&val).map(Vec::len).sum();
    tracing::info!(
        train = train.len(),
        val = val.len(),
        mib = bytes / (1 << 20),
        seconds = load_started.elapsed().as_secs_f64(),
        "dataset loaded"
    );
    let mut trainer = if a.resume {
        let Some(dir) = latest_checkpoint(&a.out) else { bail!("--resume: no checkpoint in {}", a.out.display()) };
        tracing::info!(from = %dir.display(), "resuming");
        Trainer::resume(&dir, train.len(), a.epochs, &device)?
    } else {
        if latest_checkpoint(&a.out).is_some() {
            bail!("{} already holds a run; pass --resume or choose another --out", a.out.display());
        }
        match &a.init_from {
            Some(dir) => {
                tracing::info!(from = %dir.display(), "initial weights");
                Trainer::init_from(cfg, train.len(), dir, &device)?
            }
            None => Trainer::new(cfg, train.len(), &device)?,
        }
    };
    trainer.set_static_object_rows(manifest.spec.static_object_rows)?;
    let s = &trainer.state;
    tracing::info!(
        preset = %s.config.preset,
        epochs = s.config.epochs,
        batch = s.config.batch,
        steps_per_epoch = s.steps_per_epoch,
        total_steps = s.total_steps,
        at_step = s.global_step,
        threads = s.config.threads,
        "fit"
    );
    let pb = ProgressBar::new(s.total_steps);
    pb.set_position(s.global_step);
    pb.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} steps {elapsed} eta {eta} {msg}")?);
    trainer.run(&a.out, &train, &val, a.stop_at_step, &mut |state, stats, step_s| {
        pb.set_position(state.global_step);
        pb.set_message(format!(
            "epoch {} loss {:.3} plan {:.3} {:.0} ms/step",
            state.epoch,
            stats.loss,
            stats.planning,
            step_s * 1e3
        ));
    })?;
    pb.finish();
    let s = &trainer.state;
    println!(
        "done: {} steps, best val loss {:?} (epoch {:?}); checkpoints in {}",
        s.global_step,
        s.best_val_loss,
        s.best_epoch,
        a.out.display()
    );
    Ok(())
}

fn run_bench(a: BenchArgs) -> Result<()> {
    set_threads(a.threads)?;
    let device = a.device.open()?;
    let manifest = Manifest::read(&a.data)?;
    let train = dataset::load_part(&a.data, &manifest, Part::Train)?;
    let samples = train.iter().take(a.batch.iter().copied().max().unwrap_or(1)).map(|b| dataset::decode_sample(b));
    let samples = samples.collect::<Result<Vec<_>, _>>()?;
    println!("preset {}, {} compute thread(s), {}, device {:?}", a.config, a.threads, std::env::consts::ARCH, a.device);
    println!("{:>6} {:>12} {:>14}", "batch", "ms/step", "ms/sample");
    for &b in &a.batch {
        if b == 0 || b > samples.len() {
            bail!("batch {b}: the dataset has {} training samples", samples.len());
        }
        let cfg = FitConfig { preset: a.config.clone(), batch: b, threads: a.threads, ..FitConfig::default() };
        let mut trainer = Trainer::new(cfg, samples.len(), &device)?;
        trainer.train_step(&samples[..b])?;
        let started = Instant::now();
        for _ in 0..a.steps {
            trainer.train_step(&samples[..b])?;
        }
        let ms = started.elapsed().as_secs_f64() * 1e3 / a.steps as f64;
        println!("{b:>6} {ms:>12.1} {:>14.2}", ms / b as f64);
    }
    Ok(())
}

/// Prints a line above the progress bar, or plainly when the bar is hidden (output not a
/// terminal): indicatif drops `println` on a hidden bar, and a training log must keep it.
fn say(pb: &ProgressBar, line: impl AsRef<str>) {
    if pb.is_hidden() {
        println!("{}", line.as_ref());
    } else {
        pb.println(line);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_choices_parse() {
        assert_eq!(parse_device("cpu"), Ok(DeviceChoice::Cpu));
        assert_eq!(parse_device("cuda"), Ok(DeviceChoice::Cuda(0)));
        assert_eq!(parse_device("cuda:2"), Ok(DeviceChoice::Cuda(2)));
        assert!(parse_device("gpu").is_err() && parse_device("cuda:x").is_err());
        assert!(matches!(DeviceChoice::Cpu.open(), Ok(Device::Cpu)));
        #[cfg(not(feature = "cuda"))]
        {
            let err = DeviceChoice::Cuda(0).open().unwrap_err();
            assert!(format!("{err:#}").contains("--features cuda"), "{err:#}");
        }
    }
}
