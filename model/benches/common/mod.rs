//! What every bench table prints about the machine.

/// The CPU (model and the flags that select kernels) and the logical core count.
pub fn cpu_and_cores() -> (String, usize) {
    let host = asyncdriver_hostinfo::Host::detect();
    let flags = if host.kernel_flags.is_empty() { "none".to_string() } else { host.kernel_flags.join(" ") };
    (format!("{} [{flags}]", host.cpu_model), host.logical_cores)
}
