//! The Zenoh session of a bridge side: its configuration from the scenario's `[remote]`
//! section and the command-line flags, over Zenoh's defaults.

use runtime::scenario::RemoteConfig;

use crate::{zenoh_error, BridgeError};

/// The settings of one side's Zenoh session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SessionConfig {
    /// `peer` or `client`.
    pub mode: String,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Zenoh's multicast scouting.
    pub multicast_scouting: bool,
    /// Zenoh's low-latency unicast transport (QoS off).
    pub lowlatency: bool,
    /// A Zenoh JSON5 configuration file applied first (everything else overrides it).
    pub file: Option<std::path::PathBuf>,
}

impl SessionConfig {
    /// The plant side's session as the scenario's `[remote]` section says.
    pub fn plant_side(remote: &RemoteConfig) -> Self {
        Self {
            mode: remote.mode.clone(),
            listen: remote.listen.clone(),
            connect: remote.connect.clone(),
            multicast_scouting: remote.multicast_scouting,
            lowlatency: remote.lowlatency,
            file: None,
        }
    }

    /// The Zenoh configuration.
    pub fn to_zenoh(&self) -> Result<zenoh::Config, BridgeError> {
        let mut config = match &self.file {
            Some(path) => zenoh::Config::from_file(path).map_err(zenoh_error(format!(
                "configuration file {}",
                path.display()
            )))?,
            None => zenoh::Config::default(),
        };
        let settings: [(&str, String); 6] = [
            ("mode", json(&self.mode)),
            ("listen/endpoints", json(&self.listen)),
            ("connect/endpoints", json(&self.connect)),
            ("scouting/multicast/enabled", json(&self.multicast_scouting)),
            ("transport/unicast/lowlatency", json(&self.lowlatency)),
            // Zenoh refuses the low-latency transport with QoS on.
            ("transport/unicast/qos/enabled", json(&!self.lowlatency)),
        ];
        for (key, value) in settings {
            config
                .insert_json5(key, &value)
                .map_err(zenoh_error(format!("configuration {key} = {value}")))?;
        }
        Ok(config)
    }

    /// Opens the session.
    pub fn open(&self) -> Result<zenoh::Session, BridgeError> {
        use zenoh::Wait;
        let config = self.to_zenoh()?;
        zenoh::open(config).wait().map_err(zenoh_error(format!(
            "cannot open a {} session (listen {:?}, connect {:?})",
            self.mode, self.listen, self.connect
        )))
    }
}

/// A plain value as the JSON5 text `insert_json5` takes.
fn json<T: serde::Serialize>(value: &T) -> String {
    serde_json::to_string(value).expect("plain values serialize")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scenario_settings_make_a_valid_zenoh_configuration() {
        let mut remote = RemoteConfig::new(vec![1]);
        remote.listen = vec!["tcp/127.0.0.1:7447".to_string()];
        let config = SessionConfig::plant_side(&remote);
        let zenoh = config.to_zenoh().unwrap();
        let text = format!("{zenoh}");
        assert!(text.contains("127.0.0.1:7447"), "{text}");
        let mut bad = config.clone();
        bad.mode = "router-ish".to_string();
        assert!(bad.to_zenoh().is_err());
    }
}
