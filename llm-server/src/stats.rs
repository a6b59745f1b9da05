//! Counters and latency percentiles written by `--stats-out` (one JSON object).

use crate::instructions::InstructionCounters;
use crate::schedule::SkipCounters;
use asyncdriver_protocol::transport::{NewestStats, QueueStats};
use serde_json::{Value, json};
use std::path::Path;

/// Samples kept per latency series: percentiles are over the newest this many.
pub const LATENCY_WINDOW: usize = 65_536;

/// A bounded series of latency samples (ms).
#[derive(Debug, Clone, Default)]
pub struct Series {
    samples: Vec<f64>,
    /// Next slot to overwrite once the window is full.
    next: usize,
    count: u64,
}

impl Series {
    /// Adds one sample (ms), overwriting the oldest once [`LATENCY_WINDOW`] are held;
    /// non-finite samples are ignored.
    pub fn push(&mut self, ms: f64) {
        if !ms.is_finite() {
            return;
        }
        self.count += 1;
        if self.samples.len() < LATENCY_WINDOW {
            self.samples.push(ms);
        } else {
            self.samples[self.next] = ms;
            self.next = (self.next + 1) % LATENCY_WINDOW;
        }
    }

    /// Nearest-rank percentile `p` ∈ [0, 100]; `None` without samples.
    pub fn percentile(&self, p: f64) -> Option<f64> {
        if self.samples.is_empty() {
            return None;
        }
        let mut sorted = self.samples.clone();
        sorted.sort_by(f64::total_cmp);
        let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
        Some(sorted[rank.clamp(1, sorted.len()) - 1])
    }

    /// Finite samples pushed in all, including those the window has dropped.
    pub fn count(&self) -> u64 {
        self.count
    }

    fn to_json(&self) -> Value {
        let r = |v: Option<f64>| v.map_or(Value::from(0.0), |x| Value::from((x * 1000.0).round() / 1000.0));
        let max = self.samples.iter().copied().fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x))));
        json!({ "count": self.count, "p50": r(self.percentile(50.0)), "p99": r(self.percentile(99.0)), "max": r(max) })
    }
}

/// Everything the daemon reports.
#[derive(Debug, Clone, Default)]
pub struct DaemonStats {
    /// Features published successfully.
    pub features_published: u64,
    /// Computed features whose publish failed.
    pub publish_errors: u64,
    /// Computations triggered by a new scene (period mode).
    pub triggered_new_scene: u64,
    /// Computations triggered by a change of the instruction text.
    pub triggered_instruction_change: u64,
    /// Computations triggered by a scene on the frame interval.
    pub triggered_frame_interval: u64,
    /// Event-triggered computations on a changed scene.
    pub triggered_scene_change: u64,
    /// Event-triggered keep-alive computations.
    pub triggered_keep_alive: u64,
    /// Wall time of one computation (ms).
    pub compute_ms: Series,
    /// The engine's tokenise stage (ms).
    pub tokenize_ms: Series,
    /// The engine's scene-encoder stage (ms).
    pub scene_encode_ms: Series,
    /// The engine's LLM prefill stage (ms).
    pub prefill_ms: Series,
    /// The engine's adapter and head stage (ms).
    pub adapters_ms: Series,
    /// Publish time minus the source scene's publish time (ms).
    pub feature_age_ms: Series,
    /// The adapters were freshly initialised, not loaded: the features carry no learned
    /// meaning.
    pub fresh_adapters: bool,
    /// The engine's fingerprint of its weights and output-changing knobs.
    pub model_fingerprint: u64,
    /// The engine's model name.
    pub model_name: String,
    /// Failed receives of scenes or operator commands.
    pub transport_errors: u64,
}

impl DaemonStats {
    /// The JSON object of `--stats-out`.
    pub fn to_json(
        &self,
        skips: SkipCounters,
        scenes: NewestStats,
        queue: QueueStats,
        instructions: InstructionCounters,
    ) -> Value {
        json!({
            "features_published": self.features_published,
            "publish_errors": self.publish_errors,
            "transport_errors": self.transport_errors,
            "triggers": {
                "new_scene": self.triggered_new_scene,
                "instruction_change": self.triggered_instruction_change,
                "frame_interval": self.triggered_frame_interval,
                "scene_change": self.triggered_scene_change,
                "keep_alive": self.triggered_keep_alive,
            },
            "scenes": {
                "received": scenes.updates,
                "skipped_invalid": skips.invalid,
                "skipped_stale": skips.stale,
                "skipped_off_interval": skips.off_interval,
                "superseded": skips.superseded,
                "unchanged": skips.unchanged,
                "compute_errors": skips.compute_error,
            },
            "instructions": {
                "received": queue.received,
                "invalid": queue.invalid + instructions.invalid,
                "gaps": queue.gaps,
                "seq_resets": queue.seq_resets,
                "applied": instructions.applied,
                "expired_on_arrival": instructions.expired_on_arrival,
                "ttl_expiries": instructions.ttl_expiries,
                "rejected_text": instructions.rejected_text,
                "routing_truncated": instructions.routing_truncated,
                "refused_infeasible": instructions.refused_infeasible,
            },
            "compute_ms": self.compute_ms.to_json(),
            "stage_ms": {
                "tokenize": self.tokenize_ms.to_json(),
                "scene_encode": self.scene_encode_ms.to_json(),
                "prefill": self.prefill_ms.to_json(),
                "adapters": self.adapters_ms.to_json(),
            },
            "feature_age_ms": self.feature_age_ms.to_json(),
            "fresh_adapters": u8::from(self.fresh_adapters),
            "model_fingerprint": format!("{:016x}", self.model_fingerprint),
            "model_name": self.model_name,
            "process_cpu_s": process_cpu_seconds().map(|c| json!({
                "user": c.user,
                "system": c.system,
                "total": c.user + c.system,
            })),
        })
    }
}

/// CPU time this process has used so far, all threads together (seconds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CpuSeconds {
    /// Time in user mode (s).
    pub user: f64,
    /// Time in the kernel on the process's behalf (s).
    pub system: f64,
}

/// Linux's `USER_HZ`: the unit of the times in `/proc/*/stat` (100 on every architecture Linux
/// runs on; `sysconf(_SC_CLK_TCK)` reports the same constant).
const USER_HZ: f64 = 100.0;

/// The process's own CPU time from `/proc/self/stat` (`utime`, `stime`: every thread, living
/// and exited), or `None` where that file is missing or unreadable (not Linux).
pub fn process_cpu_seconds() -> Option<CpuSeconds> {
    parse_proc_stat(&std::fs::read_to_string("/proc/self/stat").ok()?)
}

/// `utime` and `stime` (fields 14 and 15) of a `/proc/PID/stat` line. The command name (field
/// 2) is in parentheses and may hold spaces, so fields are counted after its closing one.
fn parse_proc_stat(line: &str) -> Option<CpuSeconds> {
    let rest = &line[line.rfind(')')? + 1..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // After the name: state is field 3, so utime (14) and stime (15) are at 11 and 12.
    let ticks = |i: usize| fields.get(i)?.parse::<u64>().ok();
    Some(CpuSeconds { user: ticks(11)? as f64 / USER_HZ, system: ticks(12)? as f64 / USER_HZ })
}

/// Writes `value` to `path` (through a temporary file and a rename, so that a reader never
/// sees half a file).
pub fn write_json(path: &Path, value: &Value) -> std::io::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(value).map_err(std::io::Error::other)?;
    std::fs::write(&tmp, text + "\n")?;
    std::fs::rename(&tmp, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_time_is_read_from_proc_stat_lines() {
        let line = "4242 (asyncdriver (llm)) S 1 4242 4242 0 -1 4194560 1234 0 0 0 250 37 0 0 20 0 3 0 99 0 0";
        assert_eq!(parse_proc_stat(line), Some(CpuSeconds { user: 2.5, system: 0.37 }));
        assert_eq!(parse_proc_stat("garbage"), None);
        assert_eq!(parse_proc_stat("1 (x) S 1 2"), None);
        if cfg!(target_os = "linux") {
            let spent = process_cpu_seconds().expect("/proc/self/stat on Linux");
            assert!(spent.user >= 0.0 && spent.system >= 0.0);
        }
    }

    #[test]
    fn percentiles_are_nearest_rank_and_windowed() {
        let mut s = Series::default();
        assert_eq!(s.percentile(50.0), None);
        for v in 1..=100 {
            s.push(v as f64);
        }
        s.push(f64::NAN);
        assert_eq!(
            (s.percentile(50.0), s.percentile(99.0), s.percentile(100.0)),
            (Some(50.0), Some(99.0), Some(100.0))
        );
        assert_eq!(s.count(), 100);
        for _ in 0..LATENCY_WINDOW {
            s.push(7.0);
        }
        assert_eq!(s.percentile(99.0), Some(7.0), "old samples left the window");
        assert_eq!(s.count(), 100 + LATENCY_WINDOW as u64);
    }

    #[test]
    fn json_has_every_section() {
        let st = DaemonStats { fresh_adapters: true, model_fingerprint: 0xabc, ..Default::default() };
        let v = st.to_json(SkipCounters::default(), NewestStats::default(), QueueStats::default(), Default::default());
        for key in ["features_published", "scenes", "instructions", "compute_ms", "feature_age_ms", "stage_ms"] {
            assert!(v.get(key).is_some(), "{key}");
        }
        assert_eq!(v["fresh_adapters"], 1);
        assert_eq!(v["model_fingerprint"], "0000000000000abc");
        let dir = std::env::temp_dir().join(format!("llm-stats-test-{}", std::process::id()));
        let path = dir.join("s.json");
        write_json(&path, &v).unwrap();
        let back: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        // serde_json's default float parser may land one ulp off (its exact `float_roundtrip`
        // feature is not enabled), and the process's CPU seconds are arbitrary floats.
        fn same(a: &Value, b: &Value) -> bool {
            match (a, b) {
                (Value::Number(x), Value::Number(y)) => match (x.as_f64(), y.as_f64()) {
                    (Some(x), Some(y)) => (x - y).abs() <= 1e-12 * x.abs().max(1.0),
                    _ => x == y,
                },
                (Value::Object(x), Value::Object(y)) => {
                    x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| same(v, w)))
                }
                (Value::Array(x), Value::Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(v, w)| same(v, w)),
                _ => a == b,
            }
        }
        assert!(same(&back, &v), "{back} != {v}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
