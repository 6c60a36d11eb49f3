//! Feeds arbitrary text to the configuration parser every binary uses: it must never panic,
//! and a configuration it accepts, written back as TOML, must read back the same (nothing
//! accepted that cannot be said again, no NaN slipping through).
//! Run: `cargo fuzz run config_file` in shm-schema/ (see shm-schema/fuzz/README.md).
#![no_main]

use std::path::Path;

use focusd_core::config::Config;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    // A directory that does not exist: files a config names are never read.
    let origin = Path::new("/nonexistent/focusd-fuzz/focusd.toml");
    if let Ok(cfg) = Config::from_toml(text, origin) {
        let back = toml::to_string(&cfg).expect("an accepted config serialises");
        let again = Config::from_toml(&back, origin)
            .unwrap_or_else(|e| panic!("accepted config does not read back: {e}\n{back}"));
        assert_eq!(cfg, again, "{back}");
    }
});
