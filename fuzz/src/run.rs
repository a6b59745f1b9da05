//! The fuzzing loop: mutants of a target's seeds, each run under `catch_unwind` and timed, with
//! a watchdog that ends the process (saving the input) if one never returns.

use std::cell::RefCell;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Once};
use std::time::{Duration, Instant};

use crate::mutate::Mutator;

/// What a target made of one input.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verdict {
    /// The reader accepted it (and whatever the target checks of an accepted input held).
    Accepted,
    /// The reader refused it with this error.
    Rejected(String),
}

impl Verdict {
    /// `Accepted` for `Ok`, the error's text for `Err`.
    pub fn of<T, E: std::fmt::Display>(r: Result<T, E>) -> Verdict {
        match r {
            Ok(_) => Verdict::Accepted,
            Err(e) => Verdict::Rejected(e.to_string()),
        }
    }
}

/// Where scratch directories go: `$ASYNCDRIVER_FUZZ_SCRATCH`, else `/dev/shm` where it exists,
/// else the system's temporary directory. Path-based targets rewrite a file for every input (up
/// to a few MB at hundreds of inputs per second); on a disk the page cache's writeback throttles
/// the whole machine, in memory it does not.
pub fn scratch_root() -> PathBuf {
    if let Some(dir) = std::env::var_os("ASYNCDRIVER_FUZZ_SCRATCH") {
        return PathBuf::from(dir);
    }
    let shm = Path::new("/dev/shm");
    if shm.is_dir() { shm.to_path_buf() } else { std::env::temp_dir() }
}

/// Files and directories a target may write its input to (readers that take a path).
#[derive(Debug)]
pub struct Scratch {
    dir: PathBuf,
}

impl Scratch {
    /// A fresh directory, removed on drop, under [`scratch_root`].
    pub fn new(tag: &str) -> std::io::Result<Self> {
        let dir = scratch_root().join(format!("asyncdriver-fuzz-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)?;
        Ok(Self { dir })
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes `data` to `name` inside the directory and returns its path.
    pub fn write(&self, name: &str, data: &[u8]) -> std::io::Result<PathBuf> {
        let path = self.dir.join(name);
        std::fs::write(&path, data)?;
        Ok(path)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Where seeds come from besides the code: the real-data root for the importers.
#[derive(Debug, Clone)]
pub struct SeedSource {
    /// `$ASYNCDRIVER_DATA` or its default; the importers' seeds are its smallest files.
    pub data_root: PathBuf,
}

/// One reader of outside input and the inputs it starts from.
pub struct Target {
    /// Short name (`--targets`).
    pub name: &'static str,
    /// What it reads, for the report.
    pub about: &'static str,
    /// Valid inputs to mutate; `Err` with the reason when they cannot be made here (e.g. the
    /// real-data samples are missing).
    pub seeds: fn(&SeedSource) -> Result<Vec<Vec<u8>>, String>,
    /// Feeds one input to the reader.
    pub run: fn(&Scratch, &[u8]) -> Verdict,
}

/// Knobs of one run.
#[derive(Debug, Clone)]
pub struct FuzzConfig {
    /// Mutated inputs per target.
    pub inputs: u64,
    /// Seed of the mutation stream.
    pub seed: u64,
    /// An input that takes longer than this counts as a hang (it is saved).
    pub hang_after: Duration,
    /// An input still running after this long ends the process (it is saved first).
    pub abort_after: Duration,
    /// Longest mutant, as a multiple of the longest seed (at least 4 KiB).
    pub growth: usize,
    /// Where panicking and hanging inputs are saved (`None`: not saved).
    pub crash_dir: Option<PathBuf>,
}

impl Default for FuzzConfig {
    fn default() -> Self {
        Self {
            inputs: 10_000,
            seed: 1,
            hang_after: Duration::from_secs(2),
            abort_after: Duration::from_secs(60),
            growth: 2,
            crash_dir: None,
        }
    }
}

/// The figures of one target's run.
#[derive(Debug, Clone, Default)]
pub struct FuzzReport {
    pub target: &'static str,
    pub seeds: usize,
    /// Bytes of the largest seed.
    pub largest_seed: usize,
    /// Seeds the reader refused (each should be accepted: a refused seed means the target's
    /// harness is broken, not the reader).
    pub seeds_refused: usize,
    pub inputs: u64,
    pub accepted: u64,
    pub rejected: u64,
    /// Distinct error texts (digits stripped, first 60 characters; at most 100 000 kept): a
    /// rough count of the refusal paths the mutants reached.
    pub distinct_errors: usize,
    pub panics: u64,
    pub hangs: u64,
    /// The first panic's message (or, before any panic, the first refused seed's verdict).
    pub first_panic: Option<String>,
    pub slowest: Duration,
    pub elapsed: Duration,
    /// Files the panicking and hanging inputs were saved to.
    pub saved: Vec<PathBuf>,
}

impl FuzzReport {
    /// Inputs per second.
    pub fn rate(&self) -> f64 {
        self.inputs as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }
}

thread_local! {
    static LAST_PANIC: RefCell<Option<String>> = const { RefCell::new(None) };
}

static QUIET_PANICS: AtomicBool = AtomicBool::new(false);
static HOOK: Once = Once::new();

/// Panics on the fuzzing thread are recorded instead of printed while a run is in progress;
/// every other panic still reaches the previous hook.
fn install_hook() {
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if QUIET_PANICS.load(Ordering::Relaxed) {
                let location = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
                let payload = info
                    .payload()
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| info.payload().downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "non-string payload".into());
                LAST_PANIC.with(|p| *p.borrow_mut() = Some(format!("{payload}{location}")));
            } else {
                previous(info);
            }
        }));
    });
}

fn error_class(text: &str) -> String {
    text.chars().filter(|c| !c.is_ascii_digit()).take(60).collect()
}

fn save(dir: &Path, target: &str, kind: &str, data: &[u8]) -> Option<PathBuf> {
    std::fs::create_dir_all(dir).ok()?;
    let hash = data.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    let path = dir.join(format!("{target}-{kind}-{hash:016x}"));
    std::fs::write(&path, data).ok()?;
    Some(path)
}

/// Runs `target` on `cfg.inputs` mutants of `seeds`; `progress` is called with the number of
/// inputs done every so often.
pub fn fuzz(target: &Target, seeds: &[Vec<u8>], cfg: &FuzzConfig, mut progress: impl FnMut(u64)) -> FuzzReport {
    install_hook();
    let mut report = FuzzReport {
        target: target.name,
        seeds: seeds.len(),
        largest_seed: seeds.iter().map(Vec::len).max().unwrap_or(0),
        ..Default::default()
    };
    let Ok(scratch) = Scratch::new(target.name) else {
        report.first_panic = Some("no scratch directory".into());
        return report;
    };
    // The watchdog: the input in flight and when it started (ms since `origin`, 0 = idle).
    let origin = Instant::now();
    let started_ms = Arc::new(AtomicU64::new(0));
    let in_flight = Arc::new(Mutex::new(Vec::<u8>::new()));
    let done = Arc::new(AtomicBool::new(false));
    let watchdog = {
        let (started_ms, in_flight, done) = (started_ms.clone(), in_flight.clone(), done.clone());
        let (abort_after, crash_dir, name) = (cfg.abort_after, cfg.crash_dir.clone(), target.name);
        std::thread::spawn(move || {
            while !done.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
                let s = started_ms.load(Ordering::Relaxed);
                if s != 0 && origin.elapsed().as_millis() as u64 > s + abort_after.as_millis() as u64 {
                    let data = in_flight.lock().map(|d| d.clone()).unwrap_or_default();
                    let saved = crash_dir.as_deref().and_then(|d| save(d, name, "timeout", &data));
                    eprintln!(
                        "asyncdriver-fuzz: {name}: an input of {} bytes ran for more than {:?}{}",
                        data.len(),
                        abort_after,
                        saved.map(|p| format!(" (saved as {})", p.display())).unwrap_or_default()
                    );
                    std::process::exit(3);
                }
            }
        })
    };
    let mut distinct: HashSet<String> = HashSet::new();
    let mut record = |verdict: Verdict, report: &mut FuzzReport| match verdict {
        Verdict::Accepted => report.accepted += 1,
        Verdict::Rejected(e) => {
            report.rejected += 1;
            if distinct.len() < 100_000 {
                distinct.insert(error_class(&e));
            }
        }
    };
    QUIET_PANICS.store(true, Ordering::Relaxed);
    let run_one = |data: &[u8], report: &mut FuzzReport| -> Option<Verdict> {
        if let Ok(mut slot) = in_flight.lock() {
            slot.clear();
            slot.extend_from_slice(data);
        }
        started_ms.store(origin.elapsed().as_millis() as u64 + 1, Ordering::Relaxed);
        let t0 = Instant::now();
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| (target.run)(&scratch, data)));
        let took = t0.elapsed();
        started_ms.store(0, Ordering::Relaxed);
        report.slowest = report.slowest.max(took);
        if took > cfg.hang_after {
            report.hangs += 1;
            if let Some(p) = cfg.crash_dir.as_deref().and_then(|d| save(d, target.name, "slow", data)) {
                report.saved.push(p);
            }
        }
        match outcome {
            Ok(v) => Some(v),
            Err(_) => {
                report.panics += 1;
                if report.first_panic.is_none() {
                    report.first_panic = LAST_PANIC.with(|p| p.borrow_mut().take()).or(Some("panic".into()));
                }
                if let Some(p) = cfg.crash_dir.as_deref().and_then(|d| save(d, target.name, "panic", data)) {
                    report.saved.push(p);
                }
                None
            }
        }
    };
    let t_start = Instant::now();
    for seed in seeds {
        if let Some(v) = run_one(seed, &mut report)
            && v != Verdict::Accepted
        {
            report.seeds_refused += 1;
            if report.first_panic.is_none() {
                report.first_panic = Some(format!("a seed was refused: {v:?}"));
            }
        }
    }
    if !seeds.is_empty() {
        let longest = seeds.iter().map(Vec::len).max().unwrap_or(0);
        let mut mutator = Mutator::new(cfg.seed, (longest * cfg.growth.max(1)).max(4096));
        let mut input = Vec::new();
        for i in 0..cfg.inputs {
            let a = mutator.rng().below(seeds.len());
            let b = mutator.rng().below(seeds.len());
            mutator.mutate(&seeds[a], &seeds[b], &mut input);
            if let Some(v) = run_one(&input, &mut report) {
                record(v, &mut report);
            }
            report.inputs += 1;
            if i % 256 == 255 {
                progress(i + 1);
            }
        }
    }
    QUIET_PANICS.store(false, Ordering::Relaxed);
    report.elapsed = t_start.elapsed();
    report.distinct_errors = distinct.len();
    done.store(true, Ordering::Relaxed);
    let _ = watchdog.join();
    progress(cfg.inputs);
    report
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seeds(_: &SeedSource) -> Result<Vec<Vec<u8>>, String> {
        Ok(vec![b"12345678".to_vec()])
    }

    /// A reader with a planted bug: it panics on any input that starts with a zero byte.
    fn buggy(_: &Scratch, data: &[u8]) -> Verdict {
        if data.first() == Some(&0) {
            let v: Vec<u8> = Vec::new();
            return Verdict::Rejected(format!("{}", v[data.len()]));
        }
        if data.len() == 8 { Verdict::Accepted } else { Verdict::Rejected(format!("length {}", data.len())) }
    }

    #[test]
    fn a_planted_panic_is_found_counted_and_saved() {
        let target = Target { name: "planted", about: "test", seeds, run: buggy };
        let dir = std::env::temp_dir().join(format!("asyncdriver-fuzz-test-{}", std::process::id()));
        let cfg = FuzzConfig { inputs: 5_000, crash_dir: Some(dir.clone()), ..Default::default() };
        let s = seeds(&SeedSource { data_root: PathBuf::new() }).unwrap();
        let r = fuzz(&target, &s, &cfg, |_| {});
        assert_eq!(r.inputs, 5_000);
        assert_eq!(r.seeds_refused, 0);
        assert!(r.panics > 0, "the planted bug was not found in 5000 inputs");
        assert_eq!(r.accepted + r.rejected + r.panics, 5_000);
        assert!(r.first_panic.as_deref().is_some_and(|m| m.contains("index out of bounds")), "{:?}", r.first_panic);
        assert!(!r.saved.is_empty() && r.saved.iter().all(|p| std::fs::read(p).is_ok_and(|d| d.first() == Some(&0))));
        assert!(r.distinct_errors >= 1);
        let _ = std::fs::remove_dir_all(dir);
    }
}
