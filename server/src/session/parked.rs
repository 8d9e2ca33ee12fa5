//! Sessions whose connection failed, taken back by a resume: every check of the
//! resume runs before the session leaves the table.

use super::messages::{Resume, ResumeFrom, SessionConfig};
use super::service::Service;
use super::state::Session;
use crate::error::{Error, Reason};
use crate::metrics as m;
use crate::rig::Rig;

/// A session whose connection failed, kept for a resume by token.
pub struct ParkedSession {
    pub(super) session: Session,
    pub(super) id: String,
}

/// The session a resume asks for, with its id and the first frame to send, or why it
/// cannot be had. The config's own fields may be unset; set, they must agree.
pub(super) fn take_back(
    service: &Service,
    tenant: &str,
    config: &SessionConfig,
    resume: Resume,
) -> Result<(Session, String, u64), Error> {
    // Every check runs before a parked session leaves the table, so a refused resume (a
    // mistaken retry, another tenant's replayed token) leaves it there for the right one.
    let check =
        |owner: &str, session: &Session| resumable_by(tenant, config, &resume, owner, session);
    let (session, id) = match &resume.from {
        ResumeFrom::Token(token) => {
            let parked = service
                .parked()
                .take_if(token, |owner, parked| check(owner, &parked.session))?
                .ok_or_else(|| {
                    Error::invalid(format!(
                        "config.resume_token is not known here: a token continues a session whose connection failed, on the replica that issued it, for {} s",
                        service.limits.resume_window.as_secs_f64()
                    ))
                    .because(Reason::ResumeTokenUnknown)
                })?;
            ::metrics::gauge!(m::PARKED_SESSIONS).set(service.parked().purge() as f64);
            (parked.session, parked.id)
        }
        ResumeFrom::Snapshot(data) => {
            let key = service.resume_key().ok_or_else(|| {
                Error::invalid("config.resume_snapshot: this server takes no snapshots (it runs without --resume-key)")
                    .because(Reason::ResumeSnapshotRejected)
            })?;
            let (session, id, owner) = key
                .open(data)
                .and_then(|body| Session::from_snapshot(service, body))
                .map_err(|e| {
                    Error::invalid(e.to_string()).because(Reason::ResumeSnapshotRejected)
                })?;
            check(&owner, &session)?;
            (session, id)
        }
    };
    Ok((session, id, resume.from_frame))
}

/// Why `session` (of tenant `owner`) cannot be resumed by this config, if it cannot: it
/// belongs to another tenant, a field the config sets differs from it, or the frame to go
/// on from is out of its reach.
pub(super) fn resumable_by(
    tenant: &str,
    config: &SessionConfig,
    resume: &Resume,
    owner: &str,
    session: &Session,
) -> Result<(), Error> {
    if owner != tenant {
        return Err(Error::invalid(
            "the session to resume belongs to another API key's tenant",
        ));
    }
    let s = &session.settings;
    let differs = [
        (
            "sample_rate",
            config.sample_rate != 0 && config.sample_rate != s.sample_rate,
        ),
        ("encoding", config.encoding.is_some_and(|e| e != s.encoding)),
        (
            "channels",
            config.channels != 0 && config.channels != u32::from(s.channels),
        ),
        ("fps", config.fps != 0.0 && config.fps != s.fps),
        (
            "model",
            !config.model.is_empty() && config.model != session.model.name,
        ),
        ("rig", config.rig != Rig::default() && config.rig != s.rig),
    ];
    if let Some((field, _)) = differs.iter().find(|(_, d)| *d) {
        return Err(Error::invalid(format!(
            "config.{field} differs from the resumed session's; leave it unset on a resume"
        )));
    }
    let next = session.frames_made();
    let oldest = session.recent.front().map_or(next, |f| f.index);
    if !(oldest..=next).contains(&resume.from_frame) {
        return Err(Error::invalid(format!(
            "config.resume_from_frame {} is out of reach: this session can go on from frame {oldest} to {next}",
            resume.from_frame
        )));
    }
    Ok(())
}
