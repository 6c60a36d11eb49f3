//! Service names under a configurable instance prefix, so two daemons (or parallel tests)
//! never collide.

/// Why a prefix or name was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ServiceNameError {
    /// Empty or malformed prefix.
    #[error("service prefix {0:?} is invalid: use 1–100 characters of [A-Za-z0-9_.-] separated by '/', e.g. \"focusd\" or \"robot1/focusd\"")]
    BadPrefix(String),
    /// Empty or malformed name component (method or stats name).
    #[error("service name component {0:?} is invalid: use 1–32 characters of [A-Za-z0-9_.-]")]
    BadComponent(String),
}

/// The names of every focusd service under one prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    prefix: String,
}

fn valid_component(c: &str, max: usize) -> bool {
    !c.is_empty()
        && c.len() <= max
        && c.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.')
}

impl ServiceNames {
    /// Checks and stores `prefix`.
    ///
    /// # Errors
    /// [`ServiceNameError::BadPrefix`] when it is empty, too long or has odd characters.
    pub fn new(prefix: &str) -> Result<Self, ServiceNameError> {
        let ok = prefix.len() <= 100 && prefix.split('/').all(|c| valid_component(c, 100));
        if ok {
            Ok(Self {
                prefix: prefix.to_owned(),
            })
        } else {
            Err(ServiceNameError::BadPrefix(prefix.to_owned()))
        }
    }

    /// The prefix.
    #[must_use]
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// `{prefix}/stack`: focal stacks, publish-subscribe.
    #[must_use]
    pub fn stack(&self) -> String {
        format!("{}/stack", self.prefix)
    }

    /// `{prefix}/stack/ready`: event notified after each stack is sent.
    #[must_use]
    pub fn stack_ready(&self) -> String {
        format!("{}/stack/ready", self.prefix)
    }

    /// `{prefix}/slice`: in sweep mode, each slice as it is captured (a one-slice stack
    /// message), publish-subscribe.
    #[must_use]
    pub fn slice(&self) -> String {
        format!("{}/slice", self.prefix)
    }

    /// `{prefix}/slice/ready`: event notified after every slice and every stack, so one
    /// listener wakes for both.
    #[must_use]
    pub fn slice_ready(&self) -> String {
        format!("{}/slice/ready", self.prefix)
    }

    /// `{prefix}/sample`: registered samples (`focus-register`).
    #[must_use]
    pub fn sample(&self) -> String {
        format!("{}/sample", self.prefix)
    }

    /// `{prefix}/sample/ready`: notified after every sample.
    #[must_use]
    pub fn sample_ready(&self) -> String {
        format!("{}/sample/ready", self.prefix)
    }

    /// `{prefix}/stats/{name}`: a process's statistics.
    ///
    /// # Errors
    /// [`ServiceNameError::BadComponent`] for a malformed name.
    pub fn stats(&self, name: &str) -> Result<String, ServiceNameError> {
        Self::component(name)?;
        Ok(format!("{}/stats/{name}", self.prefix))
    }

    /// `{prefix}/depth/{method}`: depth maps.
    ///
    /// # Errors
    /// [`ServiceNameError::BadComponent`] for a malformed method.
    pub fn depth(&self, method: &str) -> Result<String, ServiceNameError> {
        Self::component(method)?;
        Ok(format!("{}/depth/{method}", self.prefix))
    }

    /// `{prefix}/depth/{method}/ready`: event after each depth map.
    ///
    /// # Errors
    /// [`ServiceNameError::BadComponent`] for a malformed method.
    pub fn depth_ready(&self, method: &str) -> Result<String, ServiceNameError> {
        Ok(format!("{}/ready", self.depth(method)?))
    }

    /// `{prefix}/obstacles/{method}`: per-band nearest depth.
    ///
    /// # Errors
    /// [`ServiceNameError::BadComponent`] for a malformed method.
    pub fn obstacles(&self, method: &str) -> Result<String, ServiceNameError> {
        Self::component(method)?;
        Ok(format!("{}/obstacles/{method}", self.prefix))
    }

    fn component(c: &str) -> Result<(), ServiceNameError> {
        if valid_component(c, 32) {
            Ok(())
        } else {
            Err(ServiceNameError::BadComponent(c.to_owned()))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_under_the_prefix() {
        let n = ServiceNames::new("robot1/focusd").unwrap();
        assert_eq!(n.stack(), "robot1/focusd/stack");
        assert_eq!(n.stack_ready(), "robot1/focusd/stack/ready");
        assert_eq!(n.slice(), "robot1/focusd/slice");
        assert_eq!(n.slice_ready(), "robot1/focusd/slice/ready");
        assert_eq!(n.stats("focusd").unwrap(), "robot1/focusd/stats/focusd");
        assert_eq!(n.depth("dff").unwrap(), "robot1/focusd/depth/dff");
        assert_eq!(
            n.depth_ready("dff").unwrap(),
            "robot1/focusd/depth/dff/ready"
        );
    }

    #[test]
    fn bad_prefixes_are_refused() {
        for p in ["", "/a", "a/", "a//b", "a b", "ä", &"x".repeat(101)] {
            assert!(ServiceNames::new(p).is_err(), "{p:?} accepted");
        }
        let n = ServiceNames::new("p").unwrap();
        assert!(n.stats("a/b").is_err());
        assert!(n.depth("").is_err());
    }
}
