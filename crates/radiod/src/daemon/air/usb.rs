//! Real Crazyradios: each `[[radio]]` opened over rusb on its own OS thread
//! ([`crate::radio::RadioThread`]), with a scheduler over it.

use std::collections::BTreeMap;

use tokio_util::sync::CancellationToken;

use super::Started;
use crate::config::Config;
use crate::daemon::{scheduler_config, DaemonOptions, StartError};

/// How to open the dongle of `[[radio]]` `r`: its `power_dbm` and `arc`, the rest default.
pub fn open_config(r: &crate::config::RadioSection) -> crate::radio::OpenConfig {
    use crtp::usb::Power;
    let mut o = crate::radio::OpenConfig::default();
    o.radio.arc = r.arc;
    // Validation allows only these four.
    o.radio.power = match r.power_dbm {
        -18 => Power::Neg18Dbm,
        -12 => Power::Neg12Dbm,
        -6 => Power::Neg6Dbm,
        _ => Power::Dbm0,
    };
    o
}

/// Open every `[[radio]]` dongle and start its scheduler.
pub async fn start(
    config: &Config,
    options: &DaemonOptions,
    shutdown: &CancellationToken,
) -> Result<Started, StartError> {
    let mut schedulers = BTreeMap::new();
    if config.radios.is_empty() {
        return Ok(Started::default());
    }
    let ctx = rusb::Context::new().map_err(|e| StartError::Radio {
        name: "usb".to_owned(),
        source: crate::radio::RadioError::from_usb(e, "libusb"),
    })?;
    for r in &config.radios {
        let wanted = match &r.dongle {
            None => crtp::uri::Dongle::Any,
            Some(crate::config::DongleSpec::Index(n)) => crtp::uri::Dongle::Index(*n),
            Some(crate::config::DongleSpec::Serial(s)) => crtp::uri::Serial::new(s)
                .map(crtp::uri::Dongle::Serial)
                .map_err(|e| StartError::Radio {
                    name: r.name.clone(),
                    source: crate::radio::RadioError::NotFound {
                        wanted: format!("{s} ({e})"),
                        found: 0,
                    },
                })?,
        };
        // Opened so that its scheduler can find it again, by serial, after an unplug.
        let (radio, info) =
            crate::radio::usb_backend::open_reopenable(&ctx, &wanted, open_config(r))
                .await
                .map_err(|source| StartError::Radio {
                    name: r.name.clone(),
                    source,
                })?;
        tracing::info!(radio = %r.name, dongle = %info.describe(), "opened");
        let (h, _join) = crate::scheduler::spawn(
            radio,
            scheduler_config(config, options.scheduler),
            shutdown.child_token(),
        );
        schedulers.insert(r.name.clone(), h);
    }
    Ok(Started {
        schedulers,
        ..Started::default()
    })
}
