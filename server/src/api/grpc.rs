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

/// A failed request stream: a message too large to decode is the client's error; any
/// other failure (reset, cancel) means the client is gone, and ends the stream.
pub(super) fn inbound_error(status: &Status) -> Option<Error> {
    let msg = status.message();
    (msg.contains("message length too large") || msg.contains("decode"))
        .then(|| Error::invalid(format!("bad request message: {msg}")))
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
