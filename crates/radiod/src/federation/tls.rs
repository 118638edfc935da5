//! `[federation] tls_*`: the files TLS between hosts is built from, checked before Zenoh
//! opens (`docs/federation.md`, "TLS between hosts").
//!
//! Zenoh's own TLS link (rustls, ring) does the handshake and the certificate checks; this
//! module only makes a missing, unreadable or wrong file a [`FederationError::TlsFile`] that
//! names the key and the path, at start (and by `radiod --check-config`), rather than a Zenoh
//! listener that fails later or a peer that never connects. It never falls back to plain TCP:
//! with TLS on, validation admits only `tls/` endpoints.

use std::path::{Path, PathBuf};

use rustls_pki_types::pem::{PemObject, SectionKind};

use super::FederationError;
use crate::config::FederationConfig;

/// The three files of TLS between hosts, each checked to hold what its key says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The lab's CA: one or more PEM certificates.
    pub ca: PathBuf,
    /// This host's certificate chain (PEM), leaf first.
    pub cert: PathBuf,
    /// Its private key (PEM: PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
    /// Mutual TLS: connecting hosts must present a certificate of the CA.
    pub client_auth: bool,
}

/// The TLS files of `c`, checked; `None` when TLS is off. Validation has already required all
/// three keys when any is set; a config that skipped it gets the missing key named here.
pub fn check(c: &FederationConfig) -> Result<Option<TlsFiles>, FederationError> {
    if !c.tls() {
        return Ok(None);
    }
    let need = |key: &'static str, v: &Option<PathBuf>| {
        v.clone().ok_or_else(|| FederationError::TlsFile {
            key,
            path: PathBuf::from("(not set)"),
            message: "TLS needs tls_ca, tls_cert and tls_key".to_owned(),
        })
    };
    let files = TlsFiles {
        ca: need("tls_ca", &c.tls_ca)?,
        cert: need("tls_cert", &c.tls_cert)?,
        key: need("tls_key", &c.tls_key)?,
        client_auth: c.tls_client_auth,
    };
    expect_certificates("tls_ca", &files.ca)?;
    expect_certificates("tls_cert", &files.cert)?;
    expect_private_key("tls_key", &files.key)?;
    Ok(Some(files))
}

fn read(key: &'static str, path: &Path) -> Result<Vec<u8>, FederationError> {
    std::fs::read(path).map_err(|e| FederationError::TlsFile {
        key,
        path: path.to_owned(),
        message: format!("cannot read: {e}"),
    })
}

/// The PEM sections of `bytes`, or why it is not PEM.
fn sections(
    key: &'static str,
    path: &Path,
    bytes: &[u8],
) -> Result<Vec<SectionKind>, FederationError> {
    let bad = |message: String| FederationError::TlsFile {
        key,
        path: path.to_owned(),
        message,
    };
    let mut kinds = Vec::new();
    for item in <(SectionKind, Vec<u8>)>::pem_slice_iter(bytes) {
        let (kind, der) = item.map_err(|e| bad(format!("not valid PEM: {e}")))?;
        if der.is_empty() {
            return Err(bad(format!("an empty PEM section ({kind:?})")));
        }
        kinds.push(kind);
    }
    Ok(kinds)
}

fn expect_certificates(key: &'static str, path: &Path) -> Result<(), FederationError> {
    let bytes = read(key, path)?;
    let kinds = sections(key, path, &bytes)?;
    if kinds.is_empty() || kinds.iter().any(|k| *k != SectionKind::Certificate) {
        return Err(FederationError::TlsFile {
            key,
            path: path.to_owned(),
            message: format!(
                "want PEM certificates (-----BEGIN CERTIFICATE-----) only, found {}",
                describe(&kinds)
            ),
        });
    }
    Ok(())
}

fn expect_private_key(key: &'static str, path: &Path) -> Result<(), FederationError> {
    let bytes = read(key, path)?;
    let kinds = sections(key, path, &bytes)?;
    let is_key = |k: &SectionKind| {
        matches!(
            k,
            SectionKind::PrivateKey | SectionKind::RsaPrivateKey | SectionKind::EcPrivateKey
        )
    };
    if !matches!(kinds.as_slice(), [k] if is_key(k)) {
        return Err(FederationError::TlsFile {
            key,
            path: path.to_owned(),
            message: format!(
                "want one PEM private key (PKCS#8, PKCS#1 or SEC1), found {}",
                describe(&kinds)
            ),
        });
    }
    Ok(())
}

fn describe(kinds: &[SectionKind]) -> String {
    if kinds.is_empty() {
        "no PEM section".to_owned()
    } else {
        let names: Vec<String> = kinds.iter().map(|k| format!("{k:?}")).collect();
        names.join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(dir: &Path, ca: &str, cert: &str, key: &str) -> FederationConfig {
        let write = |name: &str, text: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        FederationConfig {
            tls_ca: Some(write("ca.pem", ca)),
            tls_cert: Some(write("host.pem", cert)),
            tls_key: Some(write("host.key", key)),
            ..FederationConfig::default()
        }
    }

    // Not real certificates: the check reads PEM sections, and Zenoh's rustls the DER.
    const CERT: &str = "-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n";
    const KEY: &str = "-----BEGIN PRIVATE KEY-----\nMIIB\n-----END PRIVATE KEY-----\n";

    #[test]
    fn tls_off_checks_nothing_and_good_files_pass() {
        assert_eq!(check(&FederationConfig::default()).unwrap(), None);
        let dir = tempfile::tempdir().unwrap();
        let c = config(dir.path(), CERT, &format!("{CERT}{CERT}"), KEY);
        let files = check(&c).unwrap().unwrap();
        assert!(files.client_auth);
        assert_eq!(files.key, dir.path().join("host.key"));
    }

    #[test]
    fn a_missing_or_wrong_file_names_its_key_and_path() {
        let dir = tempfile::tempdir().unwrap();
        let msg = |c: &FederationConfig| check(c).unwrap_err().to_string();

        let mut c = config(dir.path(), CERT, CERT, KEY);
        c.tls_key = Some(dir.path().join("absent.key"));
        let e = msg(&c);
        assert!(e.starts_with("[federation] tls_key: "), "{e}");
        assert!(e.contains("absent.key: cannot read: "), "{e}");

        let e = msg(&config(dir.path(), "not a certificate\n", CERT, KEY));
        assert!(e.starts_with("[federation] tls_ca: "), "{e}");
        assert!(e.contains("ca.pem: want PEM certificates"), "{e}");
        assert!(e.contains("found no PEM section"), "{e}");

        // The key given as the certificate, and the certificate as the key.
        let e = msg(&config(dir.path(), CERT, KEY, CERT));
        assert!(e.starts_with("[federation] tls_cert: "), "{e}");
        assert!(e.contains("found PrivateKey"), "{e}");
        let e = msg(&config(dir.path(), CERT, CERT, CERT));
        assert!(e.starts_with("[federation] tls_key: "), "{e}");
        assert!(e.contains("want one PEM private key"), "{e}");

        let broken = "-----BEGIN CERTIFICATE-----\n!!!!\n-----END CERTIFICATE-----\n";
        let e = msg(&config(dir.path(), broken, CERT, KEY));
        assert!(e.contains("tls_ca: ") && e.contains("not valid PEM"), "{e}");
        let e = msg(&config(dir.path(), CERT, CERT, &format!("{KEY}{KEY}")));
        assert!(e.contains("found PrivateKey, PrivateKey"), "{e}");

        let mut c = config(dir.path(), CERT, CERT, KEY);
        c.tls_ca = None;
        assert!(msg(&c).starts_with("[federation] tls_ca: "));
    }
}
