//! From a key and its payload to a core [`Input`]: the one decoding path of the zenoh shell and
//! the offline evaluator.

use cirrus_protocol::keyspace::Key;
use cirrus_protocol::mesh::{self, MeshError, NodeStatus, TargetPath};

use crate::core::Input;

/// Why a sample was not used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum WireError {
    /// The payload does not decode as the key's message.
    #[error("{key}: {error}")]
    Payload {
        /// The key.
        key: String,
        /// What is wrong.
        error: MeshError,
    },
    /// The message names other devices than its key.
    #[error("{key}: the message's devices differ from the key's")]
    Mismatch {
        /// The key.
        key: String,
    },
}

/// Decode the sample `payload` published on `key`. `Ok(None)` for keys the core does not use
/// (liveliness, its own outputs).
pub fn decode(key: &Key, payload: &[u8]) -> Result<Option<Input>, WireError> {
    let bad = |error| WireError::Payload {
        key: key.to_string(),
        error,
    };
    let mismatch = || WireError::Mismatch {
        key: key.to_string(),
    };
    match key {
        Key::TargetPath { device, tx, .. } => {
            let tp: TargetPath = mesh::decode(payload).map_err(bad)?;
            if tp.rx != *device || tp.tx != *tx {
                return Err(mismatch());
            }
            Ok(Some(Input::TargetPath(tp)))
        }
        Key::Range { device, peer, .. } => {
            let r: mesh::Range = mesh::decode(payload).map_err(bad)?;
            let ok = (r.a == *device && r.b == *peer) || (r.b == *device && r.a == *peer);
            if !ok {
                return Err(mismatch());
            }
            Ok(Some(Input::Range(r)))
        }
        Key::Cir { device, tx, .. } => {
            let w: mesh::CirWindow = mesh::decode(payload).map_err(bad)?;
            if w.rx != *device || w.tx != *tx {
                return Err(mismatch());
            }
            Ok(Some(Input::CirWindow(w)))
        }
        Key::Odometry { device, .. } => {
            let o: mesh::Odometry = mesh::decode(payload).map_err(bad)?;
            if o.device != *device {
                return Err(mismatch());
            }
            Ok(Some(Input::Odometry(o)))
        }
        Key::Imu { device, .. } => {
            let m: mesh::Imu = mesh::decode(payload).map_err(bad)?;
            if m.device != *device {
                return Err(mismatch());
            }
            Ok(Some(Input::Imu(m)))
        }
        Key::Status { device, .. } => {
            let s: NodeStatus = mesh::from_json(payload).map_err(bad)?;
            if s.device != *device {
                return Err(mismatch());
            }
            Ok(Some(Input::Status(s)))
        }
        _ => Ok(None),
    }
}
