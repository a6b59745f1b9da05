//! What every benchmark table prints about the machine it ran on.
//!
//! Kernels are picked at run time by CPU flags (AVX-512, AVX512-BF16, AMX), so a timing without
//! them cannot be compared with another machine's. [`Host::detect`] reads `/proc/cpuinfo`
//! (Linux); elsewhere the model is `unknown` and no flags are listed.

#![warn(missing_docs)]

/// The flags that select different kernels in the crates the project benchmarks.
pub const KERNEL_FLAGS: [&str; 10] =
    ["avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile"];

/// The machine, as a benchmark reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Host {
    /// `model name` of the first processor.
    pub cpu_model: String,
    /// Logical cores this process may use.
    pub logical_cores: usize,
    /// Those of [`KERNEL_FLAGS`] the CPU has, in that order.
    pub kernel_flags: Vec<&'static str>,
}

impl Host {
    /// The machine this process runs on.
    pub fn detect() -> Host {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        Host::from_cpuinfo(&cpuinfo, std::thread::available_parallelism().map_or(0, |n| n.get()))
    }

    /// The machine described by a `/proc/cpuinfo` text (only its first processor is read).
    pub fn from_cpuinfo(cpuinfo: &str, logical_cores: usize) -> Host {
        let field = |name: &str| {
            cpuinfo.lines().find_map(|l| {
                let (key, value) = l.split_once(':')?;
                (key.trim() == name).then(|| value.trim().to_string())
            })
        };
        let cpu_model = field("model name").unwrap_or_else(|| "unknown".into());
        let flags = field("flags").unwrap_or_default();
        let present: Vec<&str> = flags.split_whitespace().collect();
        let kernel_flags = KERNEL_FLAGS.into_iter().filter(|f| present.contains(f)).collect();
        Host { cpu_model, logical_cores, kernel_flags }
    }

    /// One line for a table's header, e.g.
    /// `AMD EPYC 9B45, 2 logical cores, flags avx2 fma avx512f avx512_bf16 (no amx_tile)`.
    pub fn describe(&self) -> String {
        let flags = if self.kernel_flags.is_empty() { "none".to_string() } else { self.kernel_flags.join(" ") };
        let missing: Vec<&str> = KERNEL_FLAGS.into_iter().filter(|f| !self.kernel_flags.contains(f)).collect();
        let missing = if missing.is_empty() { String::new() } else { format!(" (no {})", missing.join(", ")) };
        format!("{}, {} logical cores, flags {flags}{missing}", self.cpu_model, self.logical_cores)
    }

    /// Every one of [`KERNEL_FLAGS`] with `yes` or `no`, e.g. `avx2 yes, fma yes, f16c yes, …`.
    pub fn flag_table(&self) -> String {
        KERNEL_FLAGS
            .into_iter()
            .map(|f| format!("{f} {}", if self.kernel_flags.contains(&f) { "yes" } else { "no" }))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ZEN5: &str = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9B45\n\
                        flags\t\t: fpu sse2 avx2 fma avx512f avx512_bf16 avx512_vnni\n\nprocessor\t: 1\n\
                        model name\t: something else\nflags\t\t: amx_tile\n";

    #[test]
    fn the_first_processor_names_the_machine() {
        let h = Host::from_cpuinfo(ZEN5, 2);
        assert_eq!(h.cpu_model, "AMD EPYC 9B45");
        assert_eq!(h.kernel_flags, ["avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16"]);
        assert_eq!(
            h.describe(),
            "AMD EPYC 9B45, 2 logical cores, flags avx2 fma avx512f avx512_vnni avx512_bf16 \
             (no f16c, avx512bw, avx512vl, amx_bf16, amx_tile)"
        );
        assert_eq!(
            h.flag_table(),
            "avx2 yes, fma yes, f16c no, avx512f yes, avx512bw no, avx512vl no, avx512_vnni yes, \
             avx512_bf16 yes, amx_bf16 no, amx_tile no"
        );
    }

    #[test]
    fn no_cpuinfo_is_unknown_not_an_error() {
        let h = Host::from_cpuinfo("", 4);
        assert_eq!(h.cpu_model, "unknown");
        assert!(h.kernel_flags.is_empty());
        assert!(h.describe().starts_with("unknown, 4 logical cores, flags none (no avx2"));
    }
}
