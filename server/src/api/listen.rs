//! Connections, before any protocol: every listener's accept loop, the limits a
//! connection must meet before it reaches tonic or hyper, and TLS.
//!
//! An accepted TCP connection first takes a place under `--max-connections` (shared by
//! all listeners; over the cap it takes the place of the connection that has had no
//! open stream for longest, or, when every one has a stream open, it is closed at once
//! and counted: [`super::conns`]), then has
//! `--handshake-timeout-secs` to complete its TLS handshake, or, without TLS, to send its
//! first byte. Only then is it handed on, so idle sockets never reach a protocol stack.
//! HTTP/1 headers have the same time to arrive (hyper's header timeout), and HTTP/2
//! connections (gRPC, and HTTP/2 on the HTTP port) are pinged every
//! `--keepalive-interval-secs` and closed when a ping goes unanswered, which ends bare
//! dead peers. A connection with no open stream for `--idle-connection-secs` is
//! closed, however it answers pings. When accept fails for want of resources (file descriptors
//! above all) the loop backs off, up to a second, and logs once per episode instead of
//! spinning on the error.
//!
//! TLS (rustls, ring) is reloadable: a handshake takes the configuration current when it
//! starts, and [`Tls::reload`] (on SIGHUP) swaps in a new one without touching
//! connections already made.

use std::io;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::{Arc, RwLock};
use std::task::{Context, Poll};
use std::time::Duration;

use anyhow::Context as _;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use super::conns::{ConnInfo, Place, Registry};
use crate::metrics::{ACCEPT_ERRORS_TOTAL, CONNECTIONS_REFUSED_TOTAL};

/// What every connection must meet, on every listener.
#[derive(Debug, Clone)]
pub struct ConnectionLimits {
    /// Open connections over all listeners; one more takes the place of the one idle
    /// longest, or is closed as soon as it is accepted when none is idle.
    pub max_connections: usize,
    /// A connection with no open stream for this long is closed (None: never), so that
    /// connections that carry nothing do not keep places.
    pub idle_after: Option<Duration>,
    /// Time a new connection has for its TLS handshake (or first byte) and, on HTTP/1,
    /// for each request's headers.
    pub handshake_timeout: Duration,
    /// HTTP/2 ping interval: a peer that is gone, or never spoke HTTP/2 past its preface,
    /// is found by the ping it does not answer.
    pub keepalive_interval: Duration,
    /// How long a ping may go unanswered before its connection is closed.
    pub keepalive_timeout: Duration,
    /// HTTP/2 streams (gRPC calls) open at once on one connection.
    pub max_streams: u32,
    /// Kernel send buffer of HTTP/WebSocket connections (None: the kernel's autotuning):
    /// what a client that stopped reading can have queued before the session sees it.
    pub http_send_buffer: Option<usize>,
}

/// The files a TLS configuration is read from, again on each reload.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    /// Certificate chain, PEM, leaf first.
    pub cert: PathBuf,
    /// Its private key, PEM (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
    /// CA certificates, PEM: when given, clients must present a certificate they signed.
    pub client_ca: Option<PathBuf>,
}

/// The server's TLS configuration, replaced whole on reload.
pub struct Tls {
    /// Reread on every [`Tls::reload`].
    files: TlsFiles,
    /// What a handshake starting now uses; replaced whole, so a handshake in flight keeps
    /// the configuration it began with.
    current: RwLock<Arc<rustls::ServerConfig>>,
}

impl std::fmt::Debug for Tls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tls").field("files", &self.files).finish()
    }
}

impl Tls {
    pub fn load(files: TlsFiles) -> anyhow::Result<Self> {
        let config = server_config(&files)?;
        Ok(Self {
            files,
            current: RwLock::new(Arc::new(config)),
        })
    }

    /// Reads the files again; on any error the configuration in force stays.
    pub fn reload(&self) -> anyhow::Result<()> {
        let config = server_config(&self.files)?;
        *self.current.write().unwrap_or_else(|e| e.into_inner()) = Arc::new(config);
        Ok(())
    }

    pub fn mutual(&self) -> bool {
        self.files.client_ca.is_some()
    }

    fn acceptor(&self) -> tokio_rustls::TlsAcceptor {
        let config = self.current.read().unwrap_or_else(|e| e.into_inner());
        tokio_rustls::TlsAcceptor::from(Arc::clone(&config))
    }
}

fn server_config(files: &TlsFiles) -> anyhow::Result<rustls::ServerConfig> {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let certs = CertificateDer::pem_file_iter(&files.cert)
        .and_then(|i| i.collect::<Result<Vec<_>, _>>())
        .with_context(|| format!("--tls-cert: cannot read {}", files.cert.display()))?;
    anyhow::ensure!(
        !certs.is_empty(),
        "--tls-cert: no certificate in {}",
        files.cert.display()
    );
    let key = PrivateKeyDer::from_pem_file(&files.key).with_context(|| {
        format!(
            "--tls-key: cannot read a private key from {}",
            files.key.display()
        )
    })?;
    // Deprecated only because ring has no post-quantum key exchange; aws-lc-rs has one
    // but needs cmake and minutes of C to build (the client makes the same choice).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let builder = rustls::ServerConfig::builder_with_provider(Arc::clone(&provider))
        .with_safe_default_protocol_versions()
        .context("TLS protocol versions")?;
    let builder = match &files.client_ca {
        Some(ca) => {
            let mut roots = rustls::RootCertStore::empty();
            let cas = CertificateDer::pem_file_iter(ca)
                .and_then(|i| i.collect::<Result<Vec<_>, _>>())
                .with_context(|| format!("--tls-client-ca: cannot read {}", ca.display()))?;
            anyhow::ensure!(
                !cas.is_empty(),
                "--tls-client-ca: no certificate in {}",
                ca.display()
            );
            for c in cas {
                roots.add(c).with_context(|| {
                    format!(
                        "--tls-client-ca: a certificate in {} is not usable",
                        ca.display()
                    )
                })?;
            }
            let verifier = rustls::server::WebPkiClientVerifier::builder_with_provider(
                Arc::new(roots),
                provider,
            )
            .build()
            .context("--tls-client-ca")?;
            builder.with_client_cert_verifier(verifier)
        }
        None => builder.with_no_client_auth(),
    };
    let mut config = builder
        .with_single_cert(certs, key)
        .context("--tls-cert and --tls-key do not make a usable pair")?;
    config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(config)
}

/// The bytes of a connection: as they come, or through TLS.
enum Stream {
    Plain(TcpStream),
    Tls(Box<tokio_rustls::server::TlsStream<TcpStream>>),
}

/// A connection that has met the limits, plain or TLS.
pub struct Conn {
    stream: Stream,
    /// Both addresses, for the requests' [`ConnInfo`].
    local: Option<SocketAddr>,
    peer: SocketAddr,
    /// Held for as long as the connection is open; its reads end when it is evicted or
    /// idle.
    place: Place,
    /// When the idle time runs out, while the connection has no open stream.
    idle_clock: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Conn {
    /// What requests on this connection carry in their extensions.
    pub fn info(&self) -> ConnInfo {
        self.place.info(self.local, self.peer)
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if this.place.poll_closing(&mut this.idle_clock, cx) {
            // As if the peer had closed: tonic and hyper end the connection.
            return Poll::Ready(Ok(()));
        }
        match &mut this.stream {
            Stream::Plain(s) => Pin::new(s).poll_read(cx, buf),
            Stream::Tls(s) => Pin::new(s.as_mut()).poll_read(cx, buf),
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        match &mut self.get_mut().stream {
            Stream::Plain(s) => Pin::new(s).poll_write(cx, buf),
            Stream::Tls(s) => Pin::new(s.as_mut()).poll_write(cx, buf),
        }
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        match &mut self.get_mut().stream {
            Stream::Plain(s) => Pin::new(s).poll_write_vectored(cx, bufs),
            Stream::Tls(s) => Pin::new(s.as_mut()).poll_write_vectored(cx, bufs),
        }
    }

    fn is_write_vectored(&self) -> bool {
        match &self.stream {
            Stream::Plain(s) => s.is_write_vectored(),
            Stream::Tls(s) => s.is_write_vectored(),
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut self.get_mut().stream {
            Stream::Plain(s) => Pin::new(s).poll_flush(cx),
            Stream::Tls(s) => Pin::new(s.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut self.get_mut().stream {
            Stream::Plain(s) => Pin::new(s).poll_shutdown(cx),
            Stream::Tls(s) => Pin::new(s.as_mut()).poll_shutdown(cx),
        }
    }
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = ConnInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.info()
    }
}

/// The connections of one listener that met the limits, in the order they did. Ends when
/// the drain begins.
pub struct Incoming {
    /// Fed by the listener's accept loop, which ends (closing it) at the drain.
    rx: mpsc::Receiver<Conn>,
}

impl futures::Stream for Incoming {
    type Item = io::Result<Conn>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        self.rx.poll_recv(cx).map(|c| c.map(Ok))
    }
}

/// The gate every listener's connections pass: the shared cap and the limits.
#[derive(Debug, Clone)]
pub struct Gate {
    limits: ConnectionLimits,
    /// `--max-connections` places, shared by every listener.
    places: Arc<Registry>,
}

impl Gate {
    pub fn new(limits: ConnectionLimits) -> Self {
        let places = Registry::new(limits.max_connections, limits.idle_after);
        Self { limits, places }
    }

    pub fn limits(&self) -> &ConnectionLimits {
        &self.limits
    }

    /// Starts accepting on `listener` (named `name` in logs and metrics), with TLS when
    /// `tls` is given, until `drain` is cancelled.
    pub fn accept(
        &self,
        listener: TcpListener,
        name: &'static str,
        tls: Option<Arc<Tls>>,
        drain: CancellationToken,
    ) -> Incoming {
        let (tx, rx) = mpsc::channel(64);
        tokio::spawn(accept_loop(self.clone(), listener, name, tls, drain, tx));
        Incoming { rx }
    }
}

/// Errors that are one connection's, not the listener's: the next accept may succeed.
fn per_connection(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::ConnectionRefused
    )
}

async fn accept_loop(
    gate: Gate,
    listener: TcpListener,
    name: &'static str,
    tls: Option<Arc<Tls>>,
    drain: CancellationToken,
    tx: mpsc::Sender<Conn>,
) {
    let mut backoff = Duration::ZERO;
    // The last warning, so that a listener flapping at the descriptor limit (one accept
    // succeeds, the next fails) logs once a minute, not once a connection.
    let mut warned: Option<std::time::Instant> = None;
    let mut recovered_logged = true;
    loop {
        let accepted = tokio::select! {
            r = listener.accept() => r,
            _ = drain.cancelled() => return,
        };
        let (tcp, peer) = match accepted {
            Ok(a) => a,
            Err(e) if per_connection(&e) => continue,
            Err(e) => {
                // Out of file descriptors (or memory): the pending connection stays in the
                // backlog, so retrying at once would fail at once, forever.
                metrics::counter!(ACCEPT_ERRORS_TOTAL, "listener" => name).increment(1);
                if warned.is_none_or(|t| t.elapsed() >= Duration::from_secs(60)) {
                    tracing::warn!(listener = name, error = %e, "cannot accept connections; backing off until it can");
                    warned = Some(std::time::Instant::now());
                    recovered_logged = false;
                }
                backoff = (backoff * 2).clamp(Duration::from_millis(10), Duration::from_secs(1));
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => continue,
                    _ = drain.cancelled() => return,
                }
            }
        };
        backoff = Duration::ZERO;
        if !recovered_logged {
            tracing::info!(listener = name, "accepting connections again");
            recovered_logged = true;
        }
        let Some(place) = gate.places.admit(name) else {
            tracing::debug!(listener = name, %peer, "connection refused: --max-connections reached, each with a stream open");
            continue;
        };
        let (tls, tx, timeout) = (tls.clone(), tx.clone(), gate.limits.handshake_timeout);
        // One session per WebSocket connection, so a small buffer costs it nothing; gRPC
        // connections carry many sessions and keep the kernel's.
        let send_buffer = gate.limits.http_send_buffer.filter(|_| name == "http");
        tokio::spawn(async move {
            let _ = tcp.set_nodelay(true);
            if let Some(bytes) = send_buffer {
                let _ = socket2::SockRef::from(&tcp).set_send_buffer_size(bytes);
            }
            let local = tcp.local_addr().ok();
            let stream = match tokio::time::timeout(timeout, open(tcp, tls.as_deref())).await {
                Ok(Ok(s)) => s,
                Ok(Err(e)) => {
                    metrics::counter!(CONNECTIONS_REFUSED_TOTAL, "listener" => name, "reason" => "handshake").increment(1);
                    tracing::debug!(listener = name, %peer, error = %e, "connection closed before it began");
                    return;
                }
                Err(_) => {
                    metrics::counter!(CONNECTIONS_REFUSED_TOTAL, "listener" => name, "reason" => "handshake_timeout").increment(1);
                    tracing::debug!(listener = name, %peer, "connection closed: nothing within the handshake timeout");
                    return;
                }
            };
            let _ = tx
                .send(Conn {
                    stream,
                    local,
                    peer,
                    place,
                    idle_clock: None,
                })
                .await;
        });
    }
}

/// The TLS handshake, or without TLS the first byte (peeked, not taken).
async fn open(tcp: TcpStream, tls: Option<&Tls>) -> io::Result<Stream> {
    match tls {
        Some(tls) => Ok(Stream::Tls(Box::new(tls.acceptor().accept(tcp).await?))),
        None => {
            let mut byte = [0u8; 1];
            match tcp.peek(&mut byte).await? {
                0 => Err(io::ErrorKind::UnexpectedEof.into()),
                _ => Ok(Stream::Plain(tcp)),
            }
        }
    }
}

/// Serves `app` (HTTP/1.1 with upgrades, and HTTP/2) on every connection of `incoming`
/// until `drain` is cancelled, then lets each connection finish what it is doing and
/// returns when all have closed.
pub async fn serve_http(
    mut incoming: Incoming,
    app: axum::Router,
    limits: &ConnectionLimits,
    drain: CancellationToken,
) {
    use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
    let mut builder = hyper_util::server::conn::auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.handshake_timeout);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(limits.keepalive_interval)
        .keep_alive_timeout(limits.keepalive_timeout)
        .max_concurrent_streams(limits.max_streams);
    let builder = Arc::new(builder);
    let connections = TaskTracker::new();
    loop {
        let conn = tokio::select! {
            c = futures::StreamExt::next(&mut incoming) => c,
            _ = drain.cancelled() => None,
        };
        let Some(Ok(conn)) = conn else { break };
        let (builder, app, drain) = (Arc::clone(&builder), app.clone(), drain.clone());
        let info = conn.info();
        connections.spawn(async move {
            let app = tower::ServiceBuilder::new()
                .map_request(move |mut request: http::Request<hyper::body::Incoming>| {
                    request.extensions_mut().insert(info.clone());
                    request
                })
                .layer(super::conns::CountStreamsLayer)
                .service(app);
            let service = hyper_util::service::TowerToHyperService::new(app);
            let served = builder.serve_connection_with_upgrades(TokioIo::new(conn), service);
            tokio::pin!(served);
            tokio::select! {
                _ = served.as_mut() => {}
                _ = drain.cancelled() => {
                    served.as_mut().graceful_shutdown();
                    let _ = served.await;
                }
            }
        });
    }
    connections.close();
    connections.wait().await;
}
