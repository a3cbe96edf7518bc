//! What crosses the network: a message's bytes exactly as they lie in shared memory (the
//! layouts of `docs/messages.md`), tagged with the layout's type name (e.g.
//! `ac3mpc/PlantState/v1`, the Zenoh sample's encoding schema), so that a peer built with an
//! older or newer layout is refused instead of misread, as iceoryx2 refuses it locally.
//!
//! Each sample also carries its origin, the iceoryx2 publisher that published it on the other
//! host ([`ORIGIN_LEN`] bytes, the Zenoh sample's attachment): when it changes (a new
//! launcher, a restarted service), the importing bridge publishes from a new port too, so the
//! subscribers see a new publisher and start its sequence afresh, as they do on one host.
//!
//! When that publisher leaves its topic (a launcher that exits), the exporting bridge says so
//! with an empty sample of encoding schema [`ORIGIN_LEFT`] and the same origin, and the
//! importing bridge closes its port of the topic as well: a service that subscribes later gets
//! no history of the departed publisher (the last run's Reset and Start), as on one host.
//!
//! [`decode`] is the only way from network bytes to a message: the length must be the
//! layout's size, the tag its type name, the origin present, and the message must pass
//! `validate()`. Everything else is dropped and counted by its [`Refusal`]; nothing
//! half-checked is forwarded.

use std::mem::size_of;

use iceoryx2::prelude::ZeroCopySend;

use crate::ipc::{Message, MessageError};

/// The type name of `M`'s layout (`ac3mpc/<Message>/v<N>`).
pub fn type_name<M: Message>() -> &'static str {
    // SAFETY: `type_name` is unsafe only to implement; calling it reads a constant.
    unsafe { <M as ZeroCopySend>::type_name() }
}

/// Length of a sample's origin: the publisher's iceoryx2 id, a little-endian u128.
pub const ORIGIN_LEN: usize = 16;

/// The encoding schema of the "origin left" notice: an empty payload, the origin attached.
pub const ORIGIN_LEFT: &str = "ac3mpc/origin-left/v1";

/// The origin of an "origin left" notice (`bytes`, the attachment `origin`): the payload must
/// be empty and the origin [`ORIGIN_LEN`] bytes.
pub fn decode_origin_left(bytes: &[u8], origin: Option<&[u8]>) -> Result<u128, Refusal> {
    if !bytes.is_empty() {
        return Err(Refusal::Length {
            len: bytes.len(),
            expected: 0,
        });
    }
    decode_origin(origin)
}

fn decode_origin(origin: Option<&[u8]>) -> Result<u128, Refusal> {
    let bytes: [u8; ORIGIN_LEN] =
        origin
            .and_then(|o| o.try_into().ok())
            .ok_or(Refusal::Origin {
                len: origin.map(<[u8]>::len),
            })?;
    Ok(u128::from_le_bytes(bytes))
}

/// The origin attachment of a sample published by `publisher_id`.
pub fn encode_origin(publisher_id: u128) -> [u8; ORIGIN_LEN] {
    publisher_id.to_le_bytes()
}

/// The bytes of `msg` as they lie in shared memory. Every message is `#[repr(C)]` without
/// implicit padding (checked by `tests/ipc.rs`), so no byte is uninitialised.
pub fn encode<M: Message>(msg: &M) -> &[u8] {
    // SAFETY: `M` is `#[repr(C)]`, `Copy`, made of integers and floats with explicit
    // `reserved` fields instead of padding: all `size_of::<M>()` bytes are initialised.
    unsafe { std::slice::from_raw_parts(std::ptr::from_ref(msg).cast::<u8>(), size_of::<M>()) }
}

/// Why a sample from the network was dropped.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// Not the layout's size (truncated, oversized).
    #[error("{len} bytes, the layout has {expected}")]
    Length { len: usize, expected: usize },
    /// Another layout (version) or no type name at all.
    #[error("layout tag {found:?} is not {expected}")]
    Layout {
        found: Option<[u8; 8]>,
        expected: &'static str,
    },
    /// No origin attachment, or one of another length.
    #[error("origin attachment of {len:?} bytes, expected {ORIGIN_LEN}")]
    Origin { len: Option<usize> },
    /// The right size and layout, but `validate()` refused a field.
    #[error("invalid: {0}")]
    Invalid(MessageError),
}

/// The message in `bytes`, tagged `tag` (the sender's layout type name), and its origin, if it
/// is one. Copies once into a stack value (the network buffer has no alignment guarantee);
/// allocates nothing.
pub fn decode<M: Message>(
    bytes: &[u8],
    tag: Option<&[u8]>,
    origin: Option<&[u8]>,
) -> Result<(M, u128), Refusal> {
    let expected = type_name::<M>();
    if tag != Some(expected.as_bytes()) {
        return Err(Refusal::Layout {
            found: tag.map(|t| {
                let mut head = [0u8; 8];
                let n = t.len().min(8);
                head[..n].copy_from_slice(&t[..n]);
                head
            }),
            expected,
        });
    }
    if bytes.len() != size_of::<M>() {
        return Err(Refusal::Length {
            len: bytes.len(),
            expected: size_of::<M>(),
        });
    }
    let origin = decode_origin(origin)?;
    // SAFETY: the length was checked; every bit pattern is a valid `M` (integers, floats and
    // integer arrays only: enums travel as u32 and are checked by `validate`); the read is
    // unaligned because the network buffer is.
    let msg: M = unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<M>()) };
    msg.validate().map_err(Refusal::Invalid)?;
    Ok((msg, origin))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::{Command, EpisodeCommand, EpisodeControl, PlantState};

    #[test]
    fn a_valid_message_round_trips_byte_for_byte() {
        let mut state = PlantState {
            seq: 7,
            episode_id: 3,
            sim_time_s: 0.7,
            ..Default::default()
        };
        state.hop.publish_ns = 123_456_789;
        let bytes = encode(&state).to_vec();
        assert_eq!(bytes.len(), 288);
        let origin = encode_origin(0xfeed);
        let (back, from): (PlantState, u128) =
            decode(&bytes, Some(b"ac3mpc/PlantState/v1"), Some(&origin)).unwrap();
        assert_eq!((back, from), (state, 0xfeed));
        assert_eq!(encode(&back), &bytes[..]);
        let control = EpisodeControl::new(
            1,
            1,
            EpisodeCommand::Start,
            crate::ipc::ControllerKind::Mpc,
            5,
            "T3_V",
        )
        .unwrap();
        let (back, _): (EpisodeControl, _) = decode(
            encode(&control),
            Some(type_name::<EpisodeControl>().as_bytes()),
            Some(&origin),
        )
        .unwrap();
        assert_eq!(encode(&back), encode(&control));
    }

    #[test]
    fn wrong_length_layout_or_content_is_refused() {
        let state = PlantState::default();
        let bytes = encode(&state).to_vec();
        let tag = Some(type_name::<PlantState>().as_bytes());
        let origin = encode_origin(1);
        let o = Some(&origin[..]);
        let mut long = bytes.clone();
        long.push(0);
        assert_eq!(
            decode::<PlantState>(&long, tag, o),
            Err(Refusal::Length {
                len: 289,
                expected: 288
            })
        );
        assert!(matches!(
            decode::<PlantState>(&bytes[..100], tag, o),
            Err(Refusal::Length { len: 100, .. })
        ));
        assert!(matches!(
            decode::<PlantState>(&bytes, Some(b"ac3mpc/PlantState/v0"), o),
            Err(Refusal::Layout { .. })
        ));
        assert!(matches!(
            decode::<PlantState>(&bytes, None, o),
            Err(Refusal::Layout { found: None, .. })
        ));
        // A Command's bytes under the PlantState tag: the length gives it away.
        let command = Command::default();
        assert!(matches!(
            decode::<PlantState>(encode(&command), tag, o),
            Err(Refusal::Length { .. })
        ));
        assert_eq!(
            decode::<PlantState>(&bytes, tag, Some(&origin[..8])),
            Err(Refusal::Origin { len: Some(8) })
        );
        assert_eq!(
            decode::<PlantState>(&bytes, tag, None),
            Err(Refusal::Origin { len: None })
        );
        let mut nan = state;
        nan.sim_time_s = f64::NAN;
        assert!(matches!(
            decode::<PlantState>(encode(&nan), tag, o),
            Err(Refusal::Invalid(_))
        ));
    }

    #[test]
    fn an_origin_left_notice_is_an_empty_payload_with_its_origin() {
        let origin = encode_origin(0xfeed);
        assert_eq!(decode_origin_left(&[], Some(&origin)), Ok(0xfeed));
        assert_eq!(
            decode_origin_left(&[0], Some(&origin)),
            Err(Refusal::Length {
                len: 1,
                expected: 0
            })
        );
        assert_eq!(
            decode_origin_left(&[], None),
            Err(Refusal::Origin { len: None })
        );
    }
}
