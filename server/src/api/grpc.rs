//! gRPC: `facestream.v1.FaceAnimation`. `Animate` maps the request stream to session
//! messages, runs the shared driver on a tracked task, and maps its output back.

use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use facestream_proto::v1 as pb;
use facestream_proto::v1::face_animation_server::FaceAnimation;
use futures::{Stream, StreamExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::task::TaskTracker;
use tonic::{Request, Response, Status, Streaming};

use super::convert;
use crate::error::Error;
use crate::session::Service;
use crate::session::{self, Transport};

pub struct GrpcApi {
    service: Arc<Service>,
    /// Session tasks, waited for at shutdown.
    tracker: TaskTracker,
}

impl GrpcApi {
    pub fn new(service: Arc<Service>, tracker: TaskTracker) -> Self {
        Self { service, tracker }
    }
}

/// A failed request stream, told apart by the status tonic made of it: a message over the
/// size limit (OUT_OF_RANGE) or one that does not decode (INTERNAL, made from the decoder's
/// error, so with no transport error under it) is the client's error; any other failure
/// (a reset, a cancel: a transport error under the status) means the client is gone
/// (CANCELLED). A request stream that simply ends is the client's half-close, not this.
pub(super) fn inbound_error(status: &Status) -> Error {
    use std::error::Error as _;
    let clients_fault = match status.code() {
        tonic::Code::OutOfRange => true,
        tonic::Code::Internal => status.source().is_none(),
        _ => false,
    };
    let message = crate::error::truncate_to(status.message(), 240);
    if clients_fault {
        Error::invalid(format!("bad request message: {message}"))
    } else {
        Error::cancelled(format!("the client's stream failed: {message}"))
    }
}

/// Set when a call's request body failed under tonic. tonic's decoder reads a request
/// stream that ends with RST_STREAM(CANCEL) (a client's `cancel()`, a deadline, a proxy
/// whose downstream went away) as its clean end, so the handler would take a lost client
/// for a half-close and end the session; this flag, set by [`watch_request_body`] below
/// tonic, tells the two apart.
#[derive(Clone, Default)]
pub(crate) struct RequestBodyFailed(Arc<AtomicBool>);

impl RequestBodyFailed {
    fn get(&self) -> bool {
        self.0.load(Ordering::Acquire)
    }
}

/// The gRPC servers' request hook (`tower::util::MapRequestLayer`): every request body
/// reports its failure to a [`RequestBodyFailed`] in the request's extensions.
pub(crate) fn watch_request_body(
    mut request: http::Request<tonic::body::Body>,
) -> http::Request<tonic::body::Body> {
    let failed = RequestBodyFailed::default();
    request.extensions_mut().insert(failed.clone());
    request.map(|inner| tonic::body::Body::new(WatchedBody { inner, failed }))
}

struct WatchedBody {
    inner: tonic::body::Body,
    failed: RequestBodyFailed,
}

impl http_body::Body for WatchedBody {
    type Data = bytes::Bytes;
    type Error = Status;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let this = self.get_mut();
        let polled = Pin::new(&mut this.inner).poll_frame(cx);
        if let std::task::Poll::Ready(Some(Err(_))) = &polled {
            this.failed.0.store(true, Ordering::Release);
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// A request stream whose end is checked: it ends as the client's half-close only when
/// its body did not fail; a body that failed (the cancel tonic hides) ends it with a
/// transport failure instead, so the session is parked for a resume, not ended.
fn checked_end<S>(
    inbound: S,
    failed: Option<RequestBodyFailed>,
) -> impl Stream<Item = Result<session::ClientMessage, Error>>
where
    S: Stream<Item = Result<session::ClientMessage, Error>>,
{
    let tail = futures::stream::once(async move {
        failed.filter(RequestBodyFailed::get).map(|_| {
            Err(Error::cancelled(
                "the client's request stream was cancelled or reset",
            ))
        })
    })
    .filter_map(futures::future::ready);
    inbound.chain(tail)
}

/// The API key of a call's `authorization: Bearer KEY` metadata. A value that is not
/// valid text or not a bearer token is no key at all.
pub(super) fn bearer_key(metadata: &tonic::metadata::MetadataMap) -> Option<String> {
    let value = metadata.get("authorization")?.to_str().ok()?;
    crate::auth::bearer(value).map(str::to_owned)
}

type ResponseStream = Pin<Box<dyn Stream<Item = Result<pb::AnimateResponse, Status>> + Send>>;

#[tonic::async_trait]
impl FaceAnimation for GrpcApi {
    type AnimateStream = ResponseStream;

    async fn animate(
        &self,
        request: Request<Streaming<pb::AnimateRequest>>,
    ) -> Result<Response<ResponseStream>, Status> {
        let key = bearer_key(request.metadata());
        let failed = request.extensions().get::<RequestBodyFailed>().cloned();
        let inbound = request.into_inner().map(|r| match r {
            Ok(req) => convert::client_message(req),
            Err(status) => Err(inbound_error(&status)),
        });
        let inbound = checked_end(inbound, failed);
        let (tx, rx) = mpsc::channel(64);
        self.tracker.spawn(session::drive(
            Arc::clone(&self.service),
            Transport::Grpc,
            key,
            Box::pin(inbound),
            tx,
        ));
        let out = ReceiverStream::new(rx).map(|msg| match msg {
            Ok(m) => Ok(convert::response(&m, Transport::Grpc)),
            Err(e) => Err(convert::status(e)),
        });
        Ok(Response::new(Box::pin(out)))
    }

    async fn list_models(
        &self,
        request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        self.service
            .authenticate(bearer_key(request.metadata()).as_deref())
            .map_err(|e| {
                ::metrics::counter!(crate::metrics::ERRORS_TOTAL, "kind" => e.kind.label())
                    .increment(1);
                convert::status(e)
            })?;
        Ok(Response::new(pb::ListModelsResponse {
            models: self
                .service
                .models()
                .iter()
                .map(|m| convert::model_info(m))
                .collect(),
            default_model: self.service.default_model().name.clone(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_stream_failures_are_told_apart_by_type() {
        use crate::error::ErrorKind::{Cancelled, InvalidArgument};
        let too_large = Status::out_of_range("decoded message length too large");
        assert_eq!(inbound_error(&too_large).kind, InvalidArgument);
        // What tonic's protobuf decoder returns for bytes that do not decode.
        let undecodable = Status::internal("failed to decode Protobuf message");
        assert_eq!(inbound_error(&undecodable).kind, InvalidArgument);
        // Transport failures carry their error under the status: the client is gone.
        let io = Status::from_error(Box::new(std::io::Error::other("connection reset")));
        assert_eq!(inbound_error(&io).kind, Cancelled);
        assert_eq!(
            inbound_error(&Status::cancelled("the client cancelled")).kind,
            Cancelled
        );
        let mut internal_with_cause = Status::internal("h2 protocol error");
        internal_with_cause.set_source(std::sync::Arc::new(std::io::Error::other("reset")));
        assert_eq!(inbound_error(&internal_with_cause).kind, Cancelled);
    }
}
