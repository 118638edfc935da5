//! A broken config file: arbitrary text into radiod's config loader (TOML parse, schema,
//! validation). Nothing may panic; every failure is a typed error with a message, and a text
//! that loads must print back to TOML that loads again.
#![no_main]

use libfuzzer_sys::fuzz_target;
use radiod::config::Config;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let (config, errors) = Config::check(text, "fuzz.toml");
    for e in &errors {
        assert!(!e.to_string().is_empty());
    }
    if let Some(config) = config {
        if errors.is_empty() {
            if let Ok(printed) = config.to_toml() {
                let again = Config::from_str_with_origin(&printed, "printed.toml");
                assert!(again.is_ok(), "printed config does not load: {again:?}\n{printed}");
            }
        }
    }
});
