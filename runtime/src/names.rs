//! Service names per plant instance, so two runs on one machine never collide.

/// The iceoryx2 service names of one plant instance: `hil/<instance>/...`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InstanceNames {
    /// The instance name itself.
    pub instance: String,
    /// The stream of Samples, plant to recorders (publish-subscribe).
    pub sample: String,
    /// The stream of the Commands the plant received, plant to recorders.
    pub command: String,
    /// The sample board, plant to controllers: the latest Sample (blackboard).
    pub sample_board: String,
    /// Ground truth and timing, plant to recorders.
    pub telemetry: String,
    /// Event: a sample was published.
    pub sample_ready: String,
    /// Event: a command was posted.
    pub command_ready: String,
    /// Recorders to the lockstep plant: how far each has taken the recording.
    pub recorder_progress: String,
}

impl InstanceNames {
    /// Names for `instance`.
    pub fn new(instance: &str) -> Self {
        let base = format!("hil/{instance}");
        Self {
            instance: instance.to_string(),
            sample: format!("{base}/sample"),
            command: format!("{base}/command"),
            sample_board: format!("{base}/sample_board"),
            telemetry: format!("{base}/telemetry"),
            sample_ready: format!("{base}/sample_ready"),
            command_ready: format!("{base}/command_ready"),
            recorder_progress: format!("{base}/recorder_progress"),
        }
    }
}

impl InstanceNames {
    /// The command board of controller `controller_id`, controller to plant: its latest
    /// Command (blackboard, one writer).
    pub fn command_board(&self, controller_id: u32) -> String {
        format!("hil/{}/command_board/{controller_id}", self.instance)
    }
}

/// Checks an instance name: it becomes part of file names in /dev/shm.
pub fn validate_instance(instance: &str) -> Result<(), String> {
    if instance.is_empty() || instance.len() > 64 {
        return Err(format!(
            "instance name must be 1 to 64 characters long (got {} characters)",
            instance.len()
        ));
    }
    if let Some(bad) = instance
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_'))
    {
        return Err(format!(
            "instance name {instance:?} contains {bad:?}; use letters, digits, '-' and '_'"
        ));
    }
    Ok(())
}

/// A fresh instance name unique on this machine: role, process id and time.
pub fn unique_instance(prefix: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!("{prefix}-{}-{:x}", std::process::id(), nanos & 0xffff_ffff)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_scoped_by_instance() {
        let a = InstanceNames::new("a");
        let b = InstanceNames::new("b");
        assert_eq!(a.sample, "hil/a/sample");
        assert_ne!(a.command, b.command);
        assert_eq!(a.command_board(3), "hil/a/command_board/3");
    }

    #[test]
    fn instance_names_with_path_characters_are_rejected() {
        assert!(validate_instance("run-1_x").is_ok());
        assert!(validate_instance("../x").unwrap_err().contains("'.'"));
        assert!(validate_instance("").is_err());
    }
}
