//! Service (topic) names, defined once.
//!
//! A service name is `<prefix>/<topic>`. Production processes use [`DEFAULT_PREFIX`]; tests pass
//! a unique prefix so that parallel test runs never share shared-memory services.

/// Prefix of every production service name.
pub const DEFAULT_PREFIX: &str = "asyncdriver";

/// Environment variable that overrides [`DEFAULT_PREFIX`] for every process (tests, a second
/// system on the same machine).
pub const PREFIX_ENV: &str = "ASYNCDRIVER_SERVICE_PREFIX";

/// The prefix from [`PREFIX_ENV`] if set and not empty, else [`DEFAULT_PREFIX`].
pub fn prefix_from_env() -> String {
    std::env::var(PREFIX_ENV).ok().filter(|p| !p.is_empty()).unwrap_or_else(|| DEFAULT_PREFIX.to_string())
}

/// The topics of the system, one per message type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// [`crate::SceneFrame`]: simulator (or vehicle) → planner and LLM daemon.
    Scene,
    /// [`crate::InstructionFeature`]: LLM daemon → planner.
    Feature,
    /// [`crate::PlannedTrajectory`]: planner → simulator.
    Trajectory,
    /// [`crate::InstructionCommand`]: operator console → LLM daemon (and planner), an ordered
    /// lossless queue rather than a newest value.
    Instruction,
    /// [`crate::Health`]: every process → monitor.
    Health,
}

impl Topic {
    /// Every topic.
    pub const ALL: [Topic; 5] = [Topic::Scene, Topic::Feature, Topic::Trajectory, Topic::Instruction, Topic::Health];

    /// The topic's last path component.
    pub const fn suffix(self) -> &'static str {
        match self {
            Topic::Scene => "scene",
            Topic::Feature => "feature",
            Topic::Trajectory => "trajectory",
            Topic::Instruction => "instruction",
            Topic::Health => "health",
        }
    }

    /// The full service name under `prefix`, e.g. `asyncdriver/scene`.
    pub fn service_name(self, prefix: &str) -> String {
        format!("{prefix}/{}", self.suffix())
    }

    /// The production service name.
    pub fn default_service_name(self) -> String {
        self.service_name(DEFAULT_PREFIX)
    }
}

/// Production service name of [`Topic::Scene`].
pub const SCENE: &str = "asyncdriver/scene";
/// Production service name of [`Topic::Feature`].
pub const FEATURE: &str = "asyncdriver/feature";
/// Production service name of [`Topic::Trajectory`].
pub const TRAJECTORY: &str = "asyncdriver/trajectory";
/// Production service name of [`Topic::Instruction`].
pub const INSTRUCTION: &str = "asyncdriver/instruction";
/// Production service name of [`Topic::Health`].
pub const HEALTH: &str = "asyncdriver/health";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constants_match_the_topic_names() {
        let consts = [SCENE, FEATURE, TRAJECTORY, INSTRUCTION, HEALTH];
        for (t, c) in Topic::ALL.into_iter().zip(consts) {
            assert_eq!(t.default_service_name(), c);
        }
        assert_eq!(Topic::Scene.service_name("test-42"), "test-42/scene");
    }
}
