//! gRPC: `facestream.v1.FaceAnimation`. `Animate` maps the request stream to session
//! messages, runs the shared driver on a tracked task, and maps its output back.

use std::pin::Pin;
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
use crate::service::Service;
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
        let inbound = request.into_inner().map(|r| match r {
            Ok(req) => convert::client_message(req),
            Err(status) => Err(inbound_error(&status)),
        });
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
