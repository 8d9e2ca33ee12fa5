//! TLS for `grpcs://` and `wss://` targets: the system's trusted roots, plus a CA the
//! operator names (`--ca-cert`) for servers behind a private CA or a self-signed cert.
//!
//! Both transports trust the same roots, loaded once per run rather than per session (a
//! load test opens hundreds). ring is the crypto provider on both, so nothing depends on
//! a process-wide default being installed.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context};
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::CertificateDer;

/// The trust a TLS target is verified against.
#[derive(Clone)]
pub struct Tls {
    /// Whether the system store had certificates; tonic loads them itself when asked.
    system_roots: bool,
    /// The `--ca-cert` file as given, for tonic, which takes PEM.
    extra_ca_pem: Option<Arc<Vec<u8>>>,
    /// The WebSocket side's ready-made config (system roots + extra CA).
    rustls: Arc<rustls::ClientConfig>,
}

impl std::fmt::Debug for Tls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tls")
            .field("system_roots", &self.system_roots)
            .field("extra_ca", &self.extra_ca_pem.is_some())
            .finish()
    }
}

impl PartialEq for Tls {
    fn eq(&self, other: &Self) -> bool {
        self.system_roots == other.system_roots && self.extra_ca_pem == other.extra_ca_pem
    }
}
impl Eq for Tls {}

impl Tls {
    /// The system's roots, and the PEM certificates in `extra_ca` when given.
    pub fn load(extra_ca: Option<&Path>) -> anyhow::Result<Self> {
        let mut roots = rustls::RootCertStore::empty();
        let native = rustls_native_certs::load_native_certs();
        let (added, _) = roots.add_parsable_certificates(native.certs);
        let extra_ca_pem = match extra_ca {
            None => None,
            Some(path) => {
                let pem = std::fs::read(path)
                    .with_context(|| format!("cannot read --ca-cert {}", path.display()))?;
                let certs = CertificateDer::pem_slice_iter(&pem)
                    .collect::<Result<Vec<_>, _>>()
                    .with_context(|| format!("--ca-cert {} is not PEM", path.display()))?;
                if certs.is_empty() {
                    bail!("--ca-cert {} holds no certificate", path.display());
                }
                for c in certs {
                    roots.add(c).with_context(|| {
                        format!("--ca-cert {}: bad certificate", path.display())
                    })?;
                }
                Some(Arc::new(pem))
            }
        };
        if roots.is_empty() {
            bail!("no trusted TLS roots: the system store is empty; give --ca-cert");
        }
        // rustls deprecates ring's provider because it offers no post-quantum key
        // exchange; aws-lc-rs has one but needs cmake and minutes of C to build, and
        // tonic's `tls-ring` uses this same provider on the gRPC side.
        #[allow(deprecated)]
        let provider = Arc::new(rustls::crypto::ring::default_provider());
        let rustls = rustls::ClientConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()
            .context("TLS protocol versions")?
            .with_root_certificates(roots)
            .with_no_client_auth();
        Ok(Tls {
            system_roots: added > 0,
            extra_ca_pem,
            rustls: Arc::new(rustls),
        })
    }

    /// For tokio-tungstenite's connector.
    pub fn rustls_config(&self) -> Arc<rustls::ClientConfig> {
        self.rustls.clone()
    }

    /// For tonic's endpoint. gRPC always speaks HTTP/2, so a TLS terminator that does
    /// not negotiate ALPN is still accepted.
    pub fn tonic_config(&self) -> tonic::transport::ClientTlsConfig {
        let mut c = tonic::transport::ClientTlsConfig::new().assume_http2(true);
        if self.system_roots {
            c = c.with_native_roots();
        }
        if let Some(pem) = &self.extra_ca_pem {
            c = c.ca_certificate(tonic::transport::Certificate::from_pem(pem.as_slice()));
        }
        c
    }
}
