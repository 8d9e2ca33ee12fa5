//! The end-to-end tests, one binary (linking the whole stack once, not once per file):
//! real servers on 127.0.0.1 port 0, in process and as child processes, and real
//! clients. `cargo test -p facestream-tests -- connections::` runs one file's tests.

mod a2f;
mod auth;
mod avatars;
mod bad_input;
mod connections;
mod lifecycle;
mod properties;
mod rates;
mod resume;
mod streaming;
mod tls;
