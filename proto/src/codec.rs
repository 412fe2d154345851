//! The gRPC codec of every `boxpush.v1` service: prost's, with a bulk path for the large
//! packed `float` arrays of a [`pb::TrajectoryChunk`], an [`pb::ActRequest`] and an
//! [`pb::ActResponse`].
//!
//! prost encodes and decodes a packed `repeated float` one element at a time, and its decoder
//! grows the vector by pushes without reserving, which shows in profiles of the learner (a
//! warehouse chunk is 400 k floats), the actors and a policy server. Here those arrays are written as
//! one slice each and read into a vector reserved to size; the bytes on the wire are standard
//! protobuf (each array one packed field), so any client built from the .proto reads and
//! writes them. Every other field, and every other message, goes through prost unchanged.

use std::any::{Any, TypeId};
use std::marker::PhantomData;

use prost::bytes::{Buf, BufMut, Bytes};
use prost::encoding::{
    DecodeContext, WireType, decode_key, decode_varint, encode_key, encode_varint, skip_field,
};
use prost::{Message, Name};
use tonic::Status;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};

use crate::pb;

/// [`tonic_prost::ProstCodec`] with the bulk path for the messages of [`Bulk`] (module docs).
#[derive(Debug, Clone)]
pub struct BulkCodec<T, U> {
    _pd: PhantomData<(T, U)>,
}

impl<T, U> Default for BulkCodec<T, U> {
    fn default() -> Self {
        Self { _pd: PhantomData }
    }
}

impl<T, U> Codec for BulkCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Name + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = BulkEncoder<T>;
    type Decoder = BulkDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        BulkEncoder(PhantomData)
    }

    fn decoder(&mut self) -> Self::Decoder {
        BulkDecoder(PhantomData)
    }
}

/// Encoder half of [`BulkCodec`].
#[derive(Debug)]
pub struct BulkEncoder<T>(PhantomData<T>);

/// Decoder half of [`BulkCodec`].
#[derive(Debug)]
pub struct BulkDecoder<U>(PhantomData<U>);

/// `a` as a `B` when `A` and `B` are the same type, else `a` back.
fn same<A: 'static, B: 'static>(a: A) -> Result<B, A> {
    if TypeId::of::<A>() != TypeId::of::<B>() {
        return Err(a);
    }
    let mut slot = Some(a);
    let taken = (&mut slot as &mut dyn Any)
        .downcast_mut::<Option<B>>()
        .and_then(Option::take);
    match (taken, slot) {
        (Some(b), _) => Ok(b),
        (None, Some(a)) => Err(a),
        (None, None) => unreachable!("the value is in one of the two slots"),
    }
}

/// A message whose large packed `repeated float` fields are coded in bulk.
pub trait Bulk: Message + Default + Sized + 'static {
    /// Field number and contents of each array.
    fn arrays(&mut self) -> Vec<(u32, &mut Vec<f32>)>;
}

impl Bulk for pb::TrajectoryChunk {
    fn arrays(&mut self) -> Vec<(u32, &mut Vec<f32>)> {
        vec![
            (12, &mut self.obs),
            (13, &mut self.state),
            (14, &mut self.actions),
            (15, &mut self.logp),
            (16, &mut self.rewards),
            (21, &mut self.last_obs),
            (22, &mut self.last_state),
            (24, &mut self.agent_rewards),
        ]
    }
}

impl Bulk for pb::ActRequest {
    fn arrays(&mut self) -> Vec<(u32, &mut Vec<f32>)> {
        vec![(1, &mut self.obs)]
    }
}

impl Bulk for pb::ActResponse {
    fn arrays(&mut self) -> Vec<(u32, &mut Vec<f32>)> {
        vec![(1, &mut self.actions), (2, &mut self.logp)]
    }
}

/// Encodes `item` in bulk if it is an `M`, else hands it back.
fn encode_as<M: Bulk, T: 'static>(item: T, buf: &mut impl BufMut) -> Result<(), T> {
    same::<T, M>(item).map(|m| encode_bulk(m, buf))
}

/// Why a message did not decode.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// Not a valid protobuf message of the type.
    #[error(transparent)]
    Protobuf(#[from] prost::DecodeError),
    /// A packed float field whose length is past the message or not a multiple of 4.
    #[error("a packed float field is truncated or not a whole number of floats")]
    PackedFloats,
}

/// Decodes an `M` in bulk if `U` is one (`None` if it is not).
fn decode_as<M: Bulk, U: 'static>(bytes: &Bytes) -> Option<Result<U, DecodeError>> {
    if TypeId::of::<U>() != TypeId::of::<M>() {
        return None;
    }
    let bytes = bytes.clone();
    // `U` is `M` (checked above), so the cast cannot fail.
    decode_bulk::<M>(bytes)
        .map(|m| same::<M, U>(m).ok())
        .transpose()
}

impl<T: Message + 'static> Encoder for BulkEncoder<T> {
    type Item = T;
    type Error = Status;

    fn encode(&mut self, item: T, buf: &mut EncodeBuf<'_>) -> Result<(), Status> {
        let Err(item) = encode_as::<pb::TrajectoryChunk, T>(item, buf)
            .or_else(|item| encode_as::<pb::ActRequest, T>(item, buf))
            .or_else(|item| encode_as::<pb::ActResponse, T>(item, buf))
        else {
            return Ok(());
        };
        item.encode(buf)
            .map_err(|e| Status::internal(format!("encoding a message: {e}")))
    }
}

impl<U: Message + Name + Default + 'static> Decoder for BulkDecoder<U> {
    type Item = U;
    type Error = Status;

    /// Checks the message's bounds ([`crate::bounded`]) before anything is allocated for it,
    /// answering RESOURCE_EXHAUSTED when decoding would take too much, then decodes it.
    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        let bytes = buf.copy_to_bytes(buf.remaining());
        crate::bounded::check(&U::full_name(), &bytes)
            .map_err(|e| Status::resource_exhausted(e.to_string()))?;
        let decoded = decode_as::<pb::TrajectoryChunk, U>(&bytes)
            .or_else(|| decode_as::<pb::ActRequest, U>(&bytes))
            .or_else(|| decode_as::<pb::ActResponse, U>(&bytes))
            .unwrap_or_else(|| U::decode(bytes).map_err(DecodeError::from));
        decoded
            .map(Some)
            .map_err(|e| Status::internal(format!("decoding a message: {e}")))
    }
}

/// Writes `m`: prost for everything but the big arrays, then each array as one packed field
/// (protobuf parsers accept fields in any order).
pub fn encode_bulk<M: Bulk>(mut m: M, buf: &mut impl BufMut) {
    let big: Vec<(u32, Vec<f32>)> = m
        .arrays()
        .into_iter()
        .map(|(tag, v)| (tag, std::mem::take(v)))
        .collect();
    // Only fails for want of space, and a BytesMut-backed buffer grows.
    let _ = m.encode(buf);
    for (tag, v) in big {
        if v.is_empty() {
            continue;
        }
        encode_key(tag, WireType::LengthDelimited, buf);
        encode_varint(4 * v.len() as u64, buf);
        put_f32s(&v, buf);
    }
}

#[cfg(target_endian = "little")]
fn put_f32s(v: &[f32], buf: &mut impl BufMut) {
    buf.put_slice(bytemuck::cast_slice(v));
}

#[cfg(not(target_endian = "little"))]
fn put_f32s(v: &[f32], buf: &mut impl BufMut) {
    for x in v {
        buf.put_f32_le(*x);
    }
}

/// Reads an `M`: the big arrays' packed fields in bulk, every other field by prost. A message
/// whose arrays come unpacked (legal protobuf, one key per element) is decoded by prost alone.
pub fn decode_bulk<M: Bulk>(bytes: Bytes) -> Result<M, DecodeError> {
    let mut rest: Vec<u8> = Vec::new();
    let mut big: Vec<(u32, Vec<f32>)> = M::default()
        .arrays()
        .into_iter()
        .map(|(t, _)| (t, Vec::new()))
        .collect();
    let mut cur: &[u8] = &bytes;
    while cur.has_remaining() {
        let start = bytes.len() - cur.len();
        let (tag, wire) = decode_key(&mut cur)?;
        match big.iter_mut().find(|(t, _)| *t == tag) {
            Some((_, v)) if wire == WireType::LengthDelimited => read_packed(&mut cur, v)?,
            Some(_) => return Ok(M::decode(bytes.clone())?),
            None => {
                skip_field(wire, tag, &mut cur, DecodeContext::default())?;
                rest.extend_from_slice(&bytes[start..bytes.len() - cur.len()]);
            }
        }
    }
    let mut m = M::decode(rest.as_slice())?;
    for ((_, dst), (_, v)) in m.arrays().into_iter().zip(big) {
        *dst = v;
    }
    Ok(m)
}

fn read_packed(cur: &mut &[u8], v: &mut Vec<f32>) -> Result<(), DecodeError> {
    let len = decode_varint(cur)?;
    if len > cur.len() as u64 || len % 4 != 0 {
        return Err(DecodeError::PackedFloats);
    }
    let (data, tail) = cur.split_at(len as usize);
    v.reserve(data.len() / 4);
    v.extend(
        data.chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
    );
    *cur = tail;
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn sample() -> pb::TrajectoryChunk {
        let f = |n: usize, k: f32| (0..n).map(|i| i as f32 * k - 3.5).collect::<Vec<_>>();
        pb::TrajectoryChunk {
            session: "s-1".into(),
            actor_id: "actor-7".into(),
            chunk_id: 41,
            policy_version: 9,
            steps: 3,
            envs: 2,
            agents: 2,
            obs_dim: 5,
            state_dim: 4,
            action_dim: 2,
            group_size: 1,
            obs: f(60, 0.25),
            state: f(24, -1.5),
            actions: f(24, 0.01),
            logp: f(12, -0.3),
            rewards: f(6, 2.0),
            terminated: vec![false, true, false, false, false, true],
            truncated: vec![false; 6],
            valid: vec![true; 6],
            bootstrap: vec![pb::Bootstrap {
                t: 1,
                env: 1,
                obs: f(10, 0.5),
                state: f(4, 0.5),
            }],
            last_obs: f(20, 1.0),
            last_state: f(8, 1.0),
            episodes: vec![pb::EpisodeSummary {
                env: 1,
                ret: 4.5,
                length: 2,
                components: vec![1.0, 2.0],
                ..Default::default()
            }],
            agent_rewards: f(12, 0.5),
            stage: 2,
            high: Some(pb::HighLevelSteps {
                dim: 3,
                rows: vec![0, 2],
                obs: f(12, 0.1),
                actions: vec![1.0, 0.0, 2.0, 1.0],
                logp: f(4, -0.1),
                last_obs: f(12, 0.2),
                forced: vec![false, true, false, false],
                rewards: f(6, 0.3),
                robot_rewards: f(12, 0.1),
                teacher: vec![1.0, 2.0, 0.0, 1.0],
            }),
        }
    }

    /// Both directions agree with prost: our bytes decode with prost, prost's with ours.
    #[test]
    fn chunks_round_trip_against_prost_both_ways() {
        let c = sample();
        let mut ours = Vec::new();
        encode_bulk(c.clone(), &mut ours);
        assert_eq!(pb::TrajectoryChunk::decode(ours.as_slice()).unwrap(), c);
        assert_eq!(ours.len(), c.encoded_len());
        let theirs = Bytes::from(c.encode_to_vec());
        assert_eq!(decode_bulk::<pb::TrajectoryChunk>(theirs).unwrap(), c);
        // Empty arrays are omitted, as prost does.
        let empty = pb::TrajectoryChunk::default();
        let mut buf = Vec::new();
        encode_bulk(empty.clone(), &mut buf);
        assert!(buf.is_empty());
        assert_eq!(
            decode_bulk::<pb::TrajectoryChunk>(Bytes::new()).unwrap(),
            empty
        );
    }

    /// A packed field split in two parts concatenates; unpacked elements fall back to prost;
    /// truncated input is an error, not a panic.
    #[test]
    fn split_unpacked_and_truncated_fields() {
        let mut buf = Vec::new();
        for part in [[1.0f32, 2.0], [3.0, 4.0]] {
            encode_key(15, WireType::LengthDelimited, &mut buf);
            encode_varint(8, &mut buf);
            for x in part {
                buf.put_f32_le(x);
            }
        }
        assert_eq!(
            decode_bulk::<pb::TrajectoryChunk>(Bytes::from(buf.clone()))
                .unwrap()
                .logp,
            [1.0, 2.0, 3.0, 4.0]
        );
        let mut unpacked = buf.clone();
        encode_key(15, WireType::ThirtyTwoBit, &mut unpacked);
        unpacked.put_f32_le(5.0);
        assert_eq!(
            decode_bulk::<pb::TrajectoryChunk>(Bytes::from(unpacked))
                .unwrap()
                .logp,
            [1.0, 2.0, 3.0, 4.0, 5.0]
        );
        let bytes = sample().encode_to_vec();
        for cut in [1, 7, bytes.len() / 2, bytes.len() - 1] {
            assert!(
                decode_bulk::<pb::TrajectoryChunk>(Bytes::copy_from_slice(&bytes[..cut])).is_err()
            );
        }
        let mut odd = Vec::new();
        encode_key(12, WireType::LengthDelimited, &mut odd);
        encode_varint(3, &mut odd);
        odd.extend_from_slice(&[0, 0, 0]);
        assert!(decode_bulk::<pb::TrajectoryChunk>(Bytes::from(odd)).is_err());
    }

    /// `Act`'s messages, with plans and every scalar set, agree with prost both ways.
    #[test]
    fn act_messages_round_trip_against_prost_both_ways() {
        let plans = vec![pb::Plan {
            assignment: vec![2, -1, 0],
            age: 3,
            delivered: 5,
            via: vec![1, 0, 0, 1],
        }];
        let req = pb::ActRequest {
            obs: (0..75).map(|i| i as f32 * 0.3 - 7.0).collect(),
            num_envs: 3,
            deterministic: true,
            seed: 1 << 40,
            plans: plans.clone(),
        };
        let resp = pb::ActResponse {
            actions: vec![0.25, -1.0, 3.5, 1e-7, f32::MAX, -0.0],
            logp: vec![-1.5, -2.25, 0.0],
            policy_version: 17,
            plans,
        };
        fn check<M: Bulk + Clone + PartialEq + std::fmt::Debug>(m: M) {
            let mut ours = Vec::new();
            encode_bulk(m.clone(), &mut ours);
            assert_eq!(M::decode(ours.as_slice()).unwrap(), m);
            assert_eq!(ours.len(), m.encoded_len());
            assert_eq!(decode_bulk::<M>(Bytes::from(m.encode_to_vec())).unwrap(), m);
        }
        check(req);
        check(resp);
    }

    #[test]
    fn the_codec_picks_the_bulk_path_for_the_bulk_messages_only() {
        let mut buf = Vec::new();
        assert!(encode_as::<pb::TrajectoryChunk, _>(sample(), &mut buf).is_ok());
        assert!(encode_as::<pb::ActRequest, _>(pb::ActRequest::default(), &mut buf).is_ok());
        assert!(encode_as::<pb::ActResponse, _>(pb::ActResponse::default(), &mut buf).is_ok());
        assert!(encode_as::<pb::TrajectoryChunk, _>(pb::Bootstrap::default(), &mut buf).is_err());
        assert!(encode_as::<pb::ActRequest, _>(pb::ActResponse::default(), &mut buf).is_err());
    }
}
