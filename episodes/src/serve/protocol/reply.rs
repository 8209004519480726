//! Replies from their message bytes (the client's side).

use rmpv::Value;
use skill_api::{Action, Pose};

use super::decode::{Fields, number, value_of};
use super::{Checked, Decision, Hello, MAX_MESSAGE, Opened, Refusal, Reply, VERSION};

fn reply_floats(f: &Fields, key: &str) -> Checked<Vec<f32>> {
    let v = f.need(key)?;
    let items = v
        .as_array()
        .ok_or_else(|| Refusal::new(f.path(key), "expected numbers"))?;
    items
        .iter()
        .map(|x| number(x).ok_or_else(|| Refusal::new(f.path(key), "expected numbers")))
        .collect()
}

fn reply_strings(f: &Fields, key: &str) -> Checked<Vec<String>> {
    let v = f.need(key)?;
    let items = v
        .as_array()
        .ok_or_else(|| Refusal::new(f.path(key), "expected strings"))?;
    items
        .iter()
        .map(|x| {
            x.as_str()
                .map(str::to_string)
                .ok_or_else(|| Refusal::new(f.path(key), "expected strings"))
        })
        .collect()
}

fn opt_string(f: &Fields, key: &str) -> Checked<Option<String>> {
    f.get(key)
        .map(|_| f.str(key).map(str::to_string))
        .transpose()
}

fn chunk(v: &Value) -> Checked<Vec<Action>> {
    let f = Fields::of(v, "chunk", &["len", "pos", "rot", "suction"])?;
    let n = usize::try_from(f.u64("len")?)
        .ok()
        .filter(|&n| n <= MAX_MESSAGE)
        .ok_or_else(|| Refusal::new("chunk.len", "too long"))?;
    let numbers = |key: &str, per: usize| -> Checked<Vec<f32>> {
        let b = f.bin(key, 4 * per * n, "little-endian f32s")?;
        Ok(b.chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    };
    let (pos, rot) = (numbers("pos", 3)?, numbers("rot", 4)?);
    let suction = f.bin("suction", n, "one signed byte an action")?;
    Ok((0..n)
        .map(|i| Action {
            target: Pose {
                pos: [pos[3 * i], pos[3 * i + 1], pos[3 * i + 2]],
                rot: [rot[4 * i], rot[4 * i + 1], rot[4 * i + 2], rot[4 * i + 3]],
            },
            suction: suction[i] as i8,
        })
        .collect())
}

/// A reply from its message bytes (the client's side).
pub fn decode_reply(bytes: &[u8]) -> Checked<(Option<u64>, Reply)> {
    let v = value_of(bytes)?;
    let all = [
        "v",
        "type",
        "id",
        "server",
        "model",
        "kind",
        "device",
        "skills",
        "image",
        "chunk_len",
        "infer_every",
        "ensemble",
        "hysteresis",
        "redo_after",
        "goal_image",
        "max_message",
        "session",
        "sequence",
        "thresholds",
        "margins",
        "step",
        "progress",
        "skill",
        "segment",
        "head",
        "chunk",
        "timing",
        "field",
        "message",
    ];
    let f = Fields::of(&v, "", &all)?;
    let version = f.u64("v")?;
    if version != VERSION {
        return Err(Refusal::new(
            "v",
            format!("the server speaks protocol version {version}, this client {VERSION}"),
        ));
    }
    let id = f.get("id").map(|_| f.u64("id")).transpose()?;
    let reply = match f.str("type")? {
        "hello" => Reply::Hello(Hello {
            server: f.str("server")?.to_string(),
            model: f.str("model")?.to_string(),
            kind: f.str("kind")?.to_string(),
            device: f.str("device")?.to_string(),
            skills: reply_strings(&f, "skills")?,
            chunk_len: f.u64("chunk_len")?,
            infer_every: f.u64("infer_every")?,
            ensemble: f.get("ensemble").and_then(number),
            hysteresis: f.get("hysteresis").and_then(number).unwrap_or(0.0),
            redo_after: f
                .get("redo_after")
                .map(|_| f.u64("redo_after"))
                .transpose()?
                .unwrap_or(1),
            goal_image: f.bool("goal_image")?,
        }),
        "opened" => Reply::Opened(Opened {
            session: f.u64("session")?,
            sequence: reply_strings(&f, "sequence")?,
            thresholds: reply_floats(&f, "thresholds")?,
            margins: reply_floats(&f, "margins")?,
        }),
        "action" => {
            let timing = Fields::of(f.need("timing")?, "timing", &["forward_us", "server_us"])?;
            Reply::Action(Decision {
                session: f.u64("session")?,
                step: f.u64("step")?,
                progress: reply_floats(&f, "progress")?,
                skill: opt_string(&f, "skill")?,
                segment: opt_string(&f, "segment")?,
                head: opt_string(&f, "head")?,
                chunk: chunk(f.need("chunk")?)?,
                forward_us: timing.u64("forward_us")?,
                server_us: timing.u64("server_us")?,
            })
        }
        "closed" => Reply::Closed {
            session: f.u64("session")?,
        },
        "error" => Reply::Error(Refusal::new(f.str("field")?, f.str("message")?)),
        other => return Err(Refusal::new("type", format!("{other:?} is not a reply"))),
    };
    Ok((id, reply))
}
