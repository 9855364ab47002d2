//! The Zenoh key expressions of an instance, all under `gantry-hil/<instance>/`:
//!
//! | key | payload | from |
//! | --- | --- | --- |
//! | `sample` | a `Sample`'s 128 wire bytes | plant side |
//! | `command/<controller_id>` | a `Command`'s 128 wire bytes | controller side |
//! | `scenario` | queryable: the resolved scenario and the remote ids (JSON) | plant side |
//! | `alive/plant` | liveliness token | plant side |
//! | `alive/controller/<controller_id>` | liveliness token, once the controller is connected | controller side |

/// The root of every key of gantry-hil.
pub const ROOT: &str = "gantry-hil";

/// The key expressions of one instance.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    /// `gantry-hil/<instance>`.
    pub prefix: String,
}

impl Keys {
    /// The keys of `instance` (a valid instance name is a valid key chunk).
    pub fn new(instance: &str) -> Self {
        Self {
            prefix: format!("{ROOT}/{instance}"),
        }
    }

    /// Samples, plant to controllers.
    pub fn sample(&self) -> String {
        format!("{}/sample", self.prefix)
    }

    /// Commands of controller `id`.
    pub fn command(&self, id: u32) -> String {
        format!("{}/command/{id}", self.prefix)
    }

    /// Commands of every controller.
    pub fn commands(&self) -> String {
        format!("{}/command/*", self.prefix)
    }

    /// The scenario queryable.
    pub fn scenario(&self) -> String {
        format!("{}/scenario", self.prefix)
    }

    /// The scenario queryable of any instance (the controller side without `--instance`).
    pub fn any_scenario() -> String {
        format!("{ROOT}/*/scenario")
    }

    /// The plant side's liveliness token.
    pub fn plant_alive(&self) -> String {
        format!("{}/alive/plant", self.prefix)
    }

    /// Controller `id`'s liveliness token.
    pub fn controller_alive(&self, id: u32) -> String {
        format!("{}/alive/controller/{id}", self.prefix)
    }

    /// Every controller's liveliness token.
    pub fn controllers_alive(&self) -> String {
        format!("{}/alive/controller/*", self.prefix)
    }
}

/// The controller id at the end of a `command/<id>` or `alive/controller/<id>` key.
pub fn trailing_id(key: &str) -> Option<u32> {
    key.rsplit('/').next()?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_scoped_by_instance_and_end_with_the_controller_id() {
        let keys = Keys::new("bench-1");
        assert_eq!(keys.sample(), "gantry-hil/bench-1/sample");
        assert_eq!(keys.command(7), "gantry-hil/bench-1/command/7");
        assert_eq!(trailing_id(&keys.command(7)), Some(7));
        assert_eq!(trailing_id(&keys.controller_alive(12)), Some(12));
        assert_eq!(trailing_id(&keys.sample()), None);
        assert_ne!(Keys::new("a").sample(), Keys::new("b").sample());
    }
}
