//! Bounded decoding: a pre-scan of a message's bytes, before anything is allocated, that
//! refuses a message whose decoded form would be far larger than its wire form.
//!
//! A protobuf message can ask for much more memory than it occupies on the wire: an empty
//! entry of a repeated message field is two bytes on the wire and a whole struct (plus the
//! vector's growth) once decoded, so 15 MB of empty `EpisodeSummary` entries decode to several
//! hundred MB. The scan walks the message with the schema of `boxpush.v1` (read from the
//! descriptor set the build compiles), adds up what decoding would allocate, and refuses the
//! message when that exceeds [`MAX_AMPLIFICATION`] × its wire size. Counts that the message
//! declares bounds for are checked too: a chunk's episodes, bootstrap entries and high-level
//! decisions cannot outnumber its `steps × envs` slots, a `Register` carries at most
//! [`MAX_CAPABILITIES`] capabilities, and an `Act` request at most one plan per env.

use std::collections::HashMap;
use std::sync::OnceLock;

use prost::Message as _;
use prost::encoding::{WireType, decode_key, decode_varint};
use prost_types::field_descriptor_proto::{Label, Type};

/// Decoded bytes allowed per wire byte.
pub const MAX_AMPLIFICATION: usize = 4;
/// Allowance for small messages (fixed struct sizes dominate them).
const SLACK: usize = 64 * 1024;
/// Capabilities a `RegisterRequest` may list.
pub const MAX_CAPABILITIES: u64 = 64;
/// Reward components an episode summary may list.
pub const MAX_COMPONENTS: u64 = 64;
/// Robots a plan may assign.
pub const MAX_AGENTS: u64 = 1024;
/// Nesting a message may use (`boxpush.v1` nests two levels).
const MAX_DEPTH: usize = 8;

/// Why a message was refused before decoding.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BoundError {
    /// Decoding would allocate too much for the message's size.
    #[error(
        "{message} of {wire} bytes would decode to about {decoded} bytes (more than {MAX_AMPLIFICATION}× its size)"
    )]
    Amplification {
        message: String,
        wire: usize,
        decoded: usize,
    },
    /// A repeated field holds more entries than the message's own dims allow.
    #[error("{message}.{field} has {count} entries; at most {limit} are allowed")]
    TooMany {
        message: String,
        field: &'static str,
        count: u64,
        limit: u64,
    },
    /// The bytes are not a well-formed message.
    #[error("malformed {message}: {reason}")]
    Malformed { message: String, reason: String },
}

#[derive(Clone, Debug)]
enum Kind {
    /// A varint scalar (ints, bools, enums) of this in-memory size.
    Varint(usize),
    Fixed32,
    Fixed64,
    /// string or bytes
    Bytes,
    /// A message of this full name (with the leading dot).
    Message(String),
}

#[derive(Clone, Debug)]
struct Field {
    name: String,
    kind: Kind,
    repeated: bool,
}

type Schema = HashMap<String, HashMap<u32, Field>>;

fn schema() -> &'static Schema {
    static SCHEMA: OnceLock<Schema> = OnceLock::new();
    SCHEMA.get_or_init(|| {
        let mut out = Schema::new();
        let Ok(fds) = prost_types::FileDescriptorSet::decode(crate::FILE_DESCRIPTOR_SET) else {
            return out;
        };
        for file in fds.file {
            let pkg = file.package.clone().unwrap_or_default();
            for m in &file.message_type {
                let mut fields = HashMap::new();
                for f in &m.field {
                    let kind = match f.r#type() {
                        Type::Message => Kind::Message(f.type_name().to_string()),
                        Type::String | Type::Bytes => Kind::Bytes,
                        Type::Float | Type::Fixed32 | Type::Sfixed32 => Kind::Fixed32,
                        Type::Double | Type::Fixed64 | Type::Sfixed64 => Kind::Fixed64,
                        Type::Bool => Kind::Varint(1),
                        Type::Int64 | Type::Uint64 | Type::Sint64 => Kind::Varint(8),
                        _ => Kind::Varint(4),
                    };
                    fields.insert(
                        f.number() as u32,
                        Field {
                            name: f.name().to_string(),
                            kind,
                            repeated: f.label() == Label::Repeated,
                        },
                    );
                }
                out.insert(format!(".{pkg}.{}", m.name()), fields);
            }
        }
        out
    })
}

/// The in-memory size of one struct of message `name` (its own fields, not their heap): a
/// vector or string field is three words, a scalar one, a nested message its own size.
fn struct_size(s: &Schema, name: &str, depth: usize) -> usize {
    let Some(fields) = s.get(name) else {
        return 24;
    };
    fields
        .values()
        .map(|f| match (&f.kind, f.repeated) {
            (_, true) | (Kind::Bytes, _) => 24,
            (Kind::Message(m), false) if depth < MAX_DEPTH => 8 + struct_size(s, m, depth + 1),
            _ => 8,
        })
        .sum()
}

/// What the scan learnt of a message: the heap its decoding allocates, and the top-level
/// counts of repeated fields and values of varint fields (for the dims checks).
#[derive(Default)]
struct Scan {
    heap: usize,
    counts: HashMap<String, u64>,
    values: HashMap<String, u64>,
    /// Counts inside nested messages, as `field.inner`: the largest of any one entry of a
    /// repeated field, the sum over the occurrences of a singular one (which prost merges).
    nested: HashMap<String, u64>,
}

impl Scan {
    /// Takes in the scan of one occurrence of nested message field `f`.
    fn absorb(&mut self, f: &Field, inner: Scan) {
        let mut put = |k: String, c: u64| {
            let e = self.nested.entry(k).or_default();
            *e = if f.repeated {
                (*e).max(c)
            } else {
                e.saturating_add(c)
            };
        };
        for (k, c) in inner.counts.into_iter().chain(inner.nested) {
            put(format!("{}.{k}", f.name), c);
        }
        if !f.repeated {
            for (k, v) in inner.values {
                self.values.insert(format!("{}.{k}", f.name), v);
            }
        }
    }
}

fn malformed(name: &str, reason: impl ToString) -> BoundError {
    BoundError::Malformed {
        message: name.trim_start_matches('.').to_string(),
        reason: reason.to_string(),
    }
}

/// Walks `bytes` as message `name`. A repeated field's heap is doubled: a vector filled by
/// pushes may hold twice its length.
fn scan(s: &Schema, name: &str, mut bytes: &[u8], depth: usize) -> Result<Scan, BoundError> {
    if depth > MAX_DEPTH {
        return Err(malformed(name, "nested too deeply"));
    }
    let fields = s.get(name);
    let mut out = Scan::default();
    while !bytes.is_empty() {
        let (tag, wire) = decode_key(&mut bytes).map_err(|e| malformed(name, e))?;
        let field = fields.and_then(|f| f.get(&tag));
        let len = match wire {
            WireType::LengthDelimited => {
                let len = decode_varint(&mut bytes).map_err(|e| malformed(name, e))?;
                let len = usize::try_from(len).map_err(|e| malformed(name, e))?;
                if len > bytes.len() {
                    return Err(malformed(name, "a field runs past the message"));
                }
                Some(len)
            }
            _ => None,
        };
        let value = match (wire, len) {
            (WireType::Varint, _) => {
                Some(decode_varint(&mut bytes).map_err(|e| malformed(name, e))?)
            }
            (WireType::ThirtyTwoBit, _) => {
                bytes = bytes
                    .get(4..)
                    .ok_or_else(|| malformed(name, "truncated fixed32"))?;
                None
            }
            (WireType::SixtyFourBit, _) => {
                bytes = bytes
                    .get(8..)
                    .ok_or_else(|| malformed(name, "truncated fixed64"))?;
                None
            }
            (WireType::LengthDelimited, Some(n)) => {
                let (body, rest) = bytes.split_at(n);
                bytes = rest;
                match field {
                    Some(
                        f @ Field {
                            kind: Kind::Message(m),
                            ..
                        },
                    ) => {
                        let inner = scan(s, m, body, depth + 1)?;
                        let own = if f.repeated {
                            2 * struct_size(s, m, depth + 1)
                        } else {
                            0
                        };
                        out.heap = out.heap.saturating_add(own).saturating_add(inner.heap);
                        *out.counts.entry(f.name.clone()).or_default() += 1;
                        out.absorb(f, inner);
                    }
                    Some(f) => {
                        let (heap, entries) = length_delimited(f, body);
                        out.heap = out.heap.saturating_add(heap);
                        *out.counts.entry(f.name.clone()).or_default() += entries;
                    }
                    None => {}
                }
                continue;
            }
            _ => return Err(malformed(name, "groups are not supported")),
        };
        if let Some(f) = field {
            if f.repeated {
                // An unpacked repeated scalar: one entry per key.
                let size = match f.kind {
                    Kind::Varint(n) => n,
                    Kind::Fixed32 => 4,
                    _ => 8,
                };
                out.heap = out.heap.saturating_add(2 * size);
                *out.counts.entry(f.name.clone()).or_default() += 1;
            } else if let Some(v) = value {
                out.values.insert(f.name.clone(), v);
            }
        }
    }
    Ok(out)
}

/// The heap a length-delimited scalar field's body allocates, and its number of entries.
fn length_delimited(f: &Field, body: &[u8]) -> (usize, u64) {
    match &f.kind {
        Kind::Bytes | Kind::Message(_) => (body.len() + if f.repeated { 2 * 24 } else { 0 }, 1),
        // Packed scalars: floats are 4 bytes on the wire and in memory; a varint is at least
        // one byte on the wire and its full size in memory.
        Kind::Fixed32 => (2 * body.len(), (body.len() / 4) as u64),
        Kind::Fixed64 => (2 * body.len(), (body.len() / 8) as u64),
        Kind::Varint(size) => {
            let n = body.iter().filter(|b| **b & 0x80 == 0).count();
            (2 * n * size, n as u64)
        }
    }
}

fn too_many(message: &str, field: &'static str, count: u64, limit: u64) -> Result<(), BoundError> {
    if count > limit {
        return Err(BoundError::TooMany {
            message: message.to_string(),
            field,
            count,
            limit,
        });
    }
    Ok(())
}

/// Checks a message of `full_name` (e.g. `boxpush.v1.TrajectoryChunk`) before it is decoded.
pub fn check(full_name: &str, bytes: &[u8]) -> Result<(), BoundError> {
    let s = schema();
    let name = format!(".{full_name}");
    if !s.contains_key(&name) {
        return Ok(());
    }
    let sc = scan(s, &name, bytes, 0)?;
    // The message's own bytes stay buffered while it is decoded.
    let decoded = sc
        .heap
        .saturating_add(struct_size(s, &name, 0))
        .saturating_add(bytes.len());
    if decoded > MAX_AMPLIFICATION * bytes.len() + SLACK {
        return Err(BoundError::Amplification {
            message: full_name.to_string(),
            wire: bytes.len(),
            decoded,
        });
    }
    let count = |f: &str| sc.counts.get(f).copied().unwrap_or(0);
    let nested = |f: &str| sc.nested.get(f).copied().unwrap_or(0);
    let value = |f: &str| sc.values.get(f).copied().unwrap_or(0);
    match full_name {
        "boxpush.v1.TrajectoryChunk" => {
            let slots = value("steps").saturating_mul(value("envs"));
            too_many(full_name, "episodes", count("episodes"), slots)?;
            too_many(full_name, "bootstrap", count("bootstrap"), slots)?;
            too_many(
                full_name,
                "episodes.components",
                nested("episodes.components"),
                MAX_COMPONENTS,
            )?;
            let obs = value("agents").saturating_mul(value("obs_dim"));
            too_many(full_name, "bootstrap.obs", nested("bootstrap.obs"), obs)?;
            too_many(
                full_name,
                "bootstrap.state",
                nested("bootstrap.state"),
                value("state_dim"),
            )?;
            // The learned high level's arrays: at most one decision per slot, each at most
            // agents x dim values.
            let per_slot = value("agents").saturating_mul(value("high.dim").max(1));
            let high = slots.max(value("envs")).saturating_mul(per_slot);
            for f in [
                "high.rows",
                "high.obs",
                "high.actions",
                "high.logp",
                "high.last_obs",
                "high.forced",
                "high.rewards",
                "high.robot_rewards",
                "high.teacher",
            ] {
                too_many(full_name, f, nested(f), high)?;
            }
        }
        "boxpush.v1.RegisterRequest" => {
            too_many(
                full_name,
                "capabilities",
                count("capabilities"),
                MAX_CAPABILITIES,
            )?;
        }
        "boxpush.v1.ActRequest" => {
            too_many(full_name, "plans", count("plans"), value("num_envs"))?;
            too_many(
                full_name,
                "plans.assignment",
                nested("plans.assignment"),
                MAX_AGENTS,
            )?;
            too_many(full_name, "plans.via", nested("plans.via"), MAX_AGENTS)?;
        }
        _ => {}
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::pb;

    #[test]
    fn honest_messages_pass_and_amplifying_ones_are_refused() {
        let chunk = pb::TrajectoryChunk {
            steps: 4,
            envs: 2,
            obs: vec![0.5; 4096],
            valid: vec![true; 8],
            episodes: vec![pb::EpisodeSummary::default(); 3],
            ..Default::default()
        };
        let bytes = chunk.encode_to_vec();
        check("boxpush.v1.TrajectoryChunk", &bytes).unwrap();
        // Empty episode entries: 2 bytes each on the wire, a whole struct each decoded.
        let flood = pb::TrajectoryChunk {
            steps: u32::MAX,
            envs: u32::MAX,
            episodes: vec![pb::EpisodeSummary::default(); 200_000],
            ..Default::default()
        };
        let e = check("boxpush.v1.TrajectoryChunk", &flood.encode_to_vec()).unwrap_err();
        assert!(matches!(e, BoundError::Amplification { .. }), "{e}");
        // More episodes than the chunk has slots.
        let many = pb::TrajectoryChunk {
            steps: 2,
            envs: 2,
            episodes: vec![pb::EpisodeSummary::default(); 5],
            ..Default::default()
        };
        let e = check("boxpush.v1.TrajectoryChunk", &many.encode_to_vec()).unwrap_err();
        assert!(
            matches!(
                e,
                BoundError::TooMany {
                    field: "episodes",
                    count: 5,
                    limit: 4,
                    ..
                }
            ),
            "{e}"
        );
        let reg = pb::RegisterRequest {
            capabilities: vec![String::new(); 100],
            ..Default::default()
        };
        let e = check("boxpush.v1.RegisterRequest", &reg.encode_to_vec()).unwrap_err();
        assert!(
            matches!(
                e,
                BoundError::TooMany {
                    field: "capabilities",
                    ..
                }
            ),
            "{e}"
        );
        let act = pb::ActRequest {
            num_envs: 1,
            plans: vec![pb::Plan::default(); 2],
            ..Default::default()
        };
        assert!(check("boxpush.v1.ActRequest", &act.encode_to_vec()).is_err());
        // Packed varints: one wire byte, four bytes decoded (doubled for growth) — refused at
        // this amplification in bulk.
        let plan = pb::ActRequest {
            num_envs: 1,
            plans: vec![pb::Plan {
                assignment: vec![0; 1_000_000],
                ..Default::default()
            }],
            ..Default::default()
        };
        assert!(check("boxpush.v1.ActRequest", &plan.encode_to_vec()).is_err());
        assert!(check("boxpush.v1.TrajectoryChunk", &[0xff, 0xff]).is_err());
        // Nested arrays are bounded by the chunk's dims: one episode with a huge components
        // array, a bootstrap entry longer than agents x obs_dim, high-level arrays past the
        // chunk's slots.
        let comp = pb::TrajectoryChunk {
            steps: 1,
            envs: 1,
            episodes: vec![pb::EpisodeSummary {
                components: vec![0.0; 65],
                ..Default::default()
            }],
            ..Default::default()
        };
        let e = check("boxpush.v1.TrajectoryChunk", &comp.encode_to_vec()).unwrap_err();
        assert!(e.to_string().contains("episodes.components has 65"), "{e}");
        let boot = pb::TrajectoryChunk {
            steps: 1,
            envs: 1,
            agents: 2,
            obs_dim: 3,
            bootstrap: vec![pb::Bootstrap {
                obs: vec![0.0; 7],
                ..Default::default()
            }],
            ..Default::default()
        };
        let e = check("boxpush.v1.TrajectoryChunk", &boot.encode_to_vec()).unwrap_err();
        assert!(
            e.to_string()
                .contains("bootstrap.obs has 7 entries; at most 6"),
            "{e}"
        );
        // A singular nested message sent twice is merged by prost: its counts add up.
        let high = |n: usize| pb::TrajectoryChunk {
            high: Some(pb::HighLevelSteps {
                dim: 1,
                rows: vec![0; n],
                ..Default::default()
            }),
            ..Default::default()
        };
        let mut twice = pb::TrajectoryChunk {
            steps: 2,
            envs: 2,
            agents: 1,
            ..Default::default()
        }
        .encode_to_vec();
        twice.extend(high(3).encode_to_vec());
        check("boxpush.v1.TrajectoryChunk", &twice).unwrap();
        twice.extend(high(3).encode_to_vec());
        let e = check("boxpush.v1.TrajectoryChunk", &twice).unwrap_err();
        assert!(
            e.to_string().contains("high.rows has 6 entries; at most 4"),
            "{e}"
        );
        let plan = pb::ActRequest {
            num_envs: 1,
            plans: vec![pb::Plan {
                assignment: vec![0; 2000],
                ..Default::default()
            }],
            ..Default::default()
        };
        let e = check("boxpush.v1.ActRequest", &plan.encode_to_vec()).unwrap_err();
        assert!(e.to_string().contains("plans.assignment"), "{e}");
    }
}
