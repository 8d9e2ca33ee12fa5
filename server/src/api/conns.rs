//! Which open connections carry work, and which may go to make room.
//!
//! Every connection that passed the accept loop is in the [`Registry`], with an
//! [`Activity`] that counts its open streams: HTTP/2 streams (gRPC calls), HTTP/1
//! requests, and, for good, a WebSocket it was upgraded to. [`CountStreamsLayer`] does
//! the counting below both tonic and hyper, from the [`ConnInfo`] in each request's
//! extensions, so no handler has to. Two rules follow from the count:
//!
//! - a connection with no open stream for `--idle-connection-secs` is closed (its reads
//!   end, as if the peer had closed), whatever pings it answers;
//! - when `--max-connections` are open, a new connection takes the place of the one that
//!   has carried no stream for longest; only when every connection has a stream open is
//!   the new one refused.
//!
//! So connections that open no stream (bare prefaces, scanners, clients that never
//! authenticate, whose calls end at once) can never shut out one that works: keyed
//! sessions, health checks and metric scrapes always get a place.

use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use futures::task::AtomicWaker;

use crate::metrics::{CONNECTIONS, CONNECTIONS_CLOSED_TOTAL, CONNECTIONS_REFUSED_TOTAL};

/// One connection's work, shared by its reads (which end it when idle or evicted) and
/// the requests it carries (which count themselves in and out).
#[derive(Debug)]
pub struct Activity {
    /// Its key in the registry.
    id: u64,
    /// The listener's name, for logs and metrics.
    listener: &'static str,
    /// Streams (requests) open now.
    open: AtomicUsize,
    /// Upgraded to a WebSocket: its session's own timeouts govern it from then on.
    upgraded: AtomicBool,
    /// Milliseconds after the registry's epoch at which the last stream ended (or the
    /// connection was accepted): the age that idleness and eviction go by.
    idle_since_ms: AtomicU64,
    /// Set when the connection is evicted to make room.
    evicted: AtomicBool,
    /// The connection's reader, woken when its last stream ends so that it starts the
    /// idle clock (a reader waiting on a quiet socket would not look again otherwise).
    reader: AtomicWaker,
}

impl Activity {
    fn idle(&self) -> bool {
        self.open.load(Ordering::Acquire) == 0 && !self.upgraded.load(Ordering::Acquire)
    }

    /// A stream opens on this connection; it closes when the guard is dropped.
    pub fn open_stream(self: &Arc<Self>, epoch: Instant) -> OpenStream {
        self.open.fetch_add(1, Ordering::AcqRel);
        OpenStream {
            activity: Arc::clone(self),
            epoch,
        }
    }
}

/// An open stream, counted on its connection for as long as it lives.
#[derive(Debug)]
pub struct OpenStream {
    activity: Arc<Activity>,
    /// The registry's epoch, to stamp the time the connection went idle.
    epoch: Instant,
}

impl OpenStream {
    /// The stream became a WebSocket: the connection is no longer idle, ever.
    fn upgraded(&self) {
        self.activity.upgraded.store(true, Ordering::Release);
    }
}

impl Drop for OpenStream {
    fn drop(&mut self) {
        let a = &self.activity;
        a.idle_since_ms
            .store(millis(self.epoch.elapsed()), Ordering::Release);
        if a.open.fetch_sub(1, Ordering::AcqRel) == 1 {
            a.reader.wake();
        }
    }
}

fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

/// What tonic and hyper put in each request's extensions: the connection's addresses
/// and its [`Activity`].
#[derive(Debug, Clone)]
pub struct ConnInfo {
    pub local: Option<SocketAddr>,
    pub peer: SocketAddr,
    pub activity: Arc<Activity>,
    /// The registry's epoch.
    pub epoch: Instant,
}

/// Every open connection, over all listeners, and the cap on their number.
#[derive(Debug)]
pub struct Registry {
    /// `--max-connections`.
    max: usize,
    /// `--idle-connection-secs` (None: never closed for idleness).
    idle_after: Option<Duration>,
    /// Time zero of every `idle_since_ms`.
    epoch: Instant,
    /// Open connections by id; a connection leaves it when its [`Place`] drops, or
    /// at once when it is evicted (its place passes to the newcomer then).
    open: Mutex<HashMap<u64, Arc<Activity>>>,
    next_id: AtomicU64,
}

impl Registry {
    pub fn new(max: usize, idle_after: Option<Duration>) -> Arc<Self> {
        Arc::new(Self {
            max,
            idle_after,
            epoch: Instant::now(),
            open: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(0),
        })
    }

    /// A place for a new connection on `listener`: a free one, or the place of the
    /// connection idle longest, which is closed. None when every open connection has a
    /// stream open.
    pub fn admit(self: &Arc<Self>, listener: &'static str) -> Option<Place> {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let activity = Arc::new(Activity {
            id,
            listener,
            open: AtomicUsize::new(0),
            upgraded: AtomicBool::new(false),
            idle_since_ms: AtomicU64::new(millis(self.epoch.elapsed())),
            evicted: AtomicBool::new(false),
            reader: AtomicWaker::new(),
        });
        {
            let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
            if open.len() >= self.max {
                let victim = open
                    .values()
                    .filter(|a| a.idle())
                    .min_by_key(|a| a.idle_since_ms.load(Ordering::Acquire))
                    .map(Arc::clone);
                let Some(victim) = victim else {
                    metrics::counter!(CONNECTIONS_REFUSED_TOTAL, "listener" => listener, "reason" => "limit")
                        .increment(1);
                    return None;
                };
                open.remove(&victim.id);
                victim.evicted.store(true, Ordering::Release);
                victim.reader.wake();
                metrics::counter!(CONNECTIONS_CLOSED_TOTAL, "listener" => victim.listener, "reason" => "evicted")
                    .increment(1);
                tracing::debug!(
                    listener = victim.listener,
                    "connection with no open stream closed to make room for a new one"
                );
            }
            open.insert(id, Arc::clone(&activity));
        }
        metrics::gauge!(CONNECTIONS, "listener" => listener).increment(1.0);
        Some(Place {
            registry: Arc::clone(self),
            activity,
        })
    }
}

/// A connection's place under `--max-connections` and its count in the gauge, for as
/// long as it is open.
#[derive(Debug)]
pub struct Place {
    registry: Arc<Registry>,
    activity: Arc<Activity>,
}

impl Place {
    pub fn info(&self, local: Option<SocketAddr>, peer: SocketAddr) -> ConnInfo {
        ConnInfo {
            local,
            peer,
            activity: Arc::clone(&self.activity),
            epoch: self.registry.epoch,
        }
    }

    /// Whether the connection's reads should end now: it was evicted, or it has had no
    /// stream for the idle time. When not, `cx` is woken when that may change.
    pub fn poll_closing(
        &self,
        idle_clock: &mut Option<Pin<Box<tokio::time::Sleep>>>,
        cx: &mut Context<'_>,
    ) -> bool {
        let a = &self.activity;
        // Registered before the checks, so an eviction or a last stream's end between
        // them still wakes this reader.
        a.reader.register(cx.waker());
        if a.evicted.load(Ordering::Acquire) {
            return true;
        }
        let Some(after) = self.registry.idle_after else {
            return false;
        };
        if !a.idle() {
            *idle_clock = None;
            return false;
        }
        let since = Duration::from_millis(a.idle_since_ms.load(Ordering::Acquire));
        let deadline = tokio::time::Instant::from_std(self.registry.epoch + since + after);
        let clock = idle_clock.get_or_insert_with(|| Box::pin(tokio::time::sleep_until(deadline)));
        if clock.deadline() != deadline {
            clock.as_mut().reset(deadline);
        }
        if clock.as_mut().poll(cx).is_ready() {
            metrics::counter!(CONNECTIONS_CLOSED_TOTAL, "listener" => a.listener, "reason" => "idle")
                .increment(1);
            tracing::debug!(
                listener = a.listener,
                "connection closed: no open stream for --idle-connection-secs"
            );
            return true;
        }
        false
    }
}

impl Drop for Place {
    fn drop(&mut self) {
        let mut open = self.registry.open.lock().unwrap_or_else(|e| e.into_inner());
        open.remove(&self.activity.id);
        drop(open);
        metrics::gauge!(CONNECTIONS, "listener" => self.activity.listener).decrement(1.0);
    }
}

/// Counts every request below it as an open stream of its connection (from the
/// [`ConnInfo`] in its extensions) until its response body is done or dropped; a
/// response that switches protocols (a WebSocket) leaves its connection counted busy.
#[derive(Debug, Clone, Copy, Default)]
pub struct CountStreamsLayer;

impl<S> tower::Layer<S> for CountStreamsLayer {
    type Service = CountStreams<S>;

    fn layer(&self, inner: S) -> Self::Service {
        CountStreams { inner }
    }
}

/// The service [`CountStreamsLayer`] makes.
#[derive(Debug, Clone)]
pub struct CountStreams<S> {
    inner: S,
}

impl<S, ReqBody, ResBody> tower::Service<http::Request<ReqBody>> for CountStreams<S>
where
    S: tower::Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
    S::Future: Send + 'static,
{
    type Response = http::Response<Counted<ResBody>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<ReqBody>) -> Self::Future {
        let stream = request
            .extensions()
            .get::<ConnInfo>()
            .map(|c| c.activity.open_stream(c.epoch));
        let response = self.inner.call(request);
        Box::pin(async move {
            let response = response.await?;
            if response.status() == http::StatusCode::SWITCHING_PROTOCOLS {
                if let Some(s) = &stream {
                    s.upgraded();
                }
            }
            Ok(response.map(|inner| Counted {
                inner,
                _stream: stream,
            }))
        })
    }
}

pin_project_lite::pin_project! {
    /// A response body that holds its stream open until it is done or dropped.
    pub struct Counted<B> {
        #[pin]
        inner: B,
        _stream: Option<OpenStream>,
    }
}

impl<B: http_body::Body> http_body::Body for Counted<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        self.project().inner.poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_table_evicts_the_longest_idle_and_refuses_when_all_are_busy() {
        let registry = Registry::new(2, None);
        let first = registry.admit("grpc").unwrap();
        let second = registry.admit("grpc").unwrap();
        let busy = first.info(None, "127.0.0.1:1".parse().unwrap());
        let stream = busy.activity.open_stream(busy.epoch);
        // `first` is busy, so the newcomer takes `second`'s place.
        let third = registry.admit("http").unwrap();
        assert!(second.activity.evicted.load(Ordering::Acquire));
        assert!(!first.activity.evicted.load(Ordering::Acquire));
        let held = third.info(None, "127.0.0.1:2".parse().unwrap());
        let third_stream = held.activity.open_stream(held.epoch);
        assert!(
            registry.admit("http").is_none(),
            "every place has a stream open"
        );
        drop(second);
        assert_eq!(
            registry.open.lock().unwrap().len(),
            2,
            "the evicted place was passed on"
        );
        drop(stream);
        assert!(
            registry.admit("metrics").is_some(),
            "first went idle, so it makes room"
        );
        assert!(first.activity.evicted.load(Ordering::Acquire));
        drop(third_stream);
    }

    #[test]
    fn an_upgraded_connection_is_never_idle() {
        let registry = Registry::new(1, None);
        let place = registry.admit("http").unwrap();
        let info = place.info(None, "127.0.0.1:1".parse().unwrap());
        let stream = info.activity.open_stream(info.epoch);
        stream.upgraded();
        drop(stream);
        assert!(!info.activity.idle());
        assert!(registry.admit("http").is_none());
    }
}
