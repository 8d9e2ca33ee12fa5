//! The `facestream.v1` wire types, the tonic client and server stubs, the encoded file
//! descriptor set that the server's reflection service publishes, and the WebSocket
//! session's JSON messages ([`ws`]).
//!
//! Only the transports (`server::api`) and the client use this crate: everything below
//! the transports works on plain Rust types.

/// The `domain` of the `google.rpc.ErrorInfo` in a failed call's status details; its
/// `reason` is one of PROTOCOL.md's reasons ("Errors"), the same word a WebSocket `error`
/// message carries.
pub const REASON_DOMAIN: &str = "facestream";

pub mod output;
pub mod ws;

#[allow(clippy::all, missing_docs)]
pub mod v1 {
    tonic::include_proto!("facestream.v1");
}

/// NVIDIA Audio2Face-3D's interface (its packages, so the gRPC paths and the
/// cross-package references are NVIDIA's), for the compatible endpoint.
#[allow(clippy::all, missing_docs)]
pub mod a2f {
    /// `com.nvidia.ace.*`: the message packages.
    pub mod com {
        pub mod nvidia {
            pub mod ace {
                pub mod audio {
                    pub mod v1 {
                        tonic::include_proto!("com.nvidia.ace.audio.v1");
                    }
                }
                pub mod animation {
                    pub mod v1 {
                        tonic::include_proto!("com.nvidia.ace.animation.v1");
                    }
                }
                pub mod status {
                    pub mod v1 {
                        tonic::include_proto!("com.nvidia.ace.status.v1");
                    }
                }
                pub mod services {
                    pub mod audio2face_3d {
                        pub mod v1 {
                            tonic::include_proto!("com.nvidia.ace.services.audio2face_3d.v1");
                        }
                    }
                }
            }
        }
    }
    /// `nvidia_ace.services.a2f_controller.v1`: the service.
    pub mod nvidia_ace {
        pub mod services {
            pub mod a2f_controller {
                pub mod v1 {
                    tonic::include_proto!("nvidia_ace.services.a2f_controller.v1");
                }
            }
        }
    }
    pub use com::nvidia::ace::animation::v1 as animation;
    pub use com::nvidia::ace::audio::v1 as audio;
    pub use com::nvidia::ace::services::audio2face_3d::v1 as messages;
    pub use com::nvidia::ace::status::v1 as status;
    pub use nvidia_ace::services::a2f_controller::v1 as controller;
}

/// Encoded `FileDescriptorSet` of `facestream.v1` and the Audio2Face-3D interface, for
/// `tonic-reflection`.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/facestream_descriptor.bin"));
