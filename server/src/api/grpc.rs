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
/// (a reset, a cancel: a transport error under the status) means the client is gone, and
/// ends the stream.
pub(super) fn inbound_error(status: &Status) -> Option<Error> {
    use std::error::Error as _;
    let clients_fault = match status.code() {
        tonic::Code::OutOfRange => true,
        tonic::Code::Internal => status.source().is_none(),
        _ => false,
    };
    clients_fault.then(|| {
        Error::invalid(format!(
            "bad request message: {}",
            crate::error::truncate_to(status.message(), 240)
        ))
    })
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
        let inbound = request
            .into_inner()
            .map(|r| match r {
                Ok(req) => Some(convert::client_message(req)),
                Err(status) => inbound_error(&status).map(Err),
            })
            .take_while(|m| std::future::ready(m.is_some()))
            .filter_map(std::future::ready);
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
        let too_large = Status::out_of_range("decoded message length too large");
        assert!(inbound_error(&too_large).is_some());
        // What tonic's protobuf decoder returns for bytes that do not decode.
        let undecodable = Status::internal("failed to decode Protobuf message");
        assert!(inbound_error(&undecodable).is_some());
        // Transport failures carry their error under the status: the client is gone.
        let io = Status::from_error(Box::new(std::io::Error::other("connection reset")));
        assert!(inbound_error(&io).is_none());
        assert!(inbound_error(&Status::cancelled("the client cancelled")).is_none());
        let mut internal_with_cause = Status::internal("h2 protocol error");
        internal_with_cause.set_source(std::sync::Arc::new(std::io::Error::other("reset")));
        assert!(inbound_error(&internal_with_cause).is_none());
    }
}
