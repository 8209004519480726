//! Requests and replies as msgpack values.

use rmpv::Value;

use super::{Envelope, Goal, ImageInput, MAX_MESSAGE, Reply, Request, VERSION};
use crate::cell::{self, HEIGHT, Image, WIDTH};

const PIXELS: usize = super::PIXELS;

fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}

pub(super) fn floats(v: &[f32]) -> Value {
    Value::Array(v.iter().map(|&x| Value::F32(x)).collect())
}

fn opt_str(s: &Option<String>) -> Value {
    s.as_ref().map_or(Value::Nil, |s| Value::from(s.as_str()))
}

fn strings(v: &[String]) -> Value {
    Value::Array(v.iter().map(|s| Value::from(s.as_str())).collect())
}

/// Numbers as one binary of little-endian `f32`s (a chunk: exact, and `numpy.frombuffer`
/// reads it as it is).
fn f32_bytes(v: impl Iterator<Item = f32>) -> Value {
    Value::Binary(v.flat_map(f32::to_le_bytes).collect())
}

/// An image as its two channels, each a binary of `HEIGHT × WIDTH` bytes.
fn image_value(img: &Image) -> Value {
    map(vec![
        ("height", Value::Binary(img.data[..PIXELS].to_vec())),
        ("mask", Value::Binary(img.data[PIXELS..].to_vec())),
    ])
}

fn image_input_value(img: &ImageInput) -> Value {
    match img {
        ImageInput::Height(img) => image_value(img),
        ImageInput::Depth { depth, mask } => map(vec![
            (
                "depth",
                Value::Binary(depth.iter().flat_map(|d| d.to_le_bytes()).collect()),
            ),
            ("mask", Value::Binary(mask.clone())),
        ]),
    }
}

fn envelope(kind: &str, id: Option<u64>, mut rest: Vec<(&str, Value)>) -> Value {
    let mut entries = vec![("v", Value::from(VERSION)), ("type", Value::from(kind))];
    if let Some(id) = id {
        entries.push(("id", Value::from(id)));
    }
    entries.append(&mut rest);
    map(entries)
}

/// The message bytes of `value`.
pub fn encode(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, value).expect("writing to a Vec cannot fail");
    out
}

/// A request as a msgpack value (what a client sends).
pub fn request_value(e: &Envelope) -> Value {
    match &e.request {
        Request::Hello => envelope("hello", e.id, vec![]),
        Request::Open { sequence, goal } => {
            let goal = match goal {
                Goal::Corner(c) => map(vec![("corner", Value::from(c.name()))]),
                Goal::Instruction(s) => map(vec![("instruction", Value::from(s.as_str()))]),
                Goal::Image(img) => map(vec![("image", image_value(img))]),
            };
            envelope(
                "open",
                e.id,
                vec![("sequence", strings(sequence)), ("goal", goal)],
            )
        }
        Request::Infer {
            session,
            observation: o,
        } => {
            let mut rest = vec![("session", Value::from(*session))];
            if let Some(step) = o.step {
                rest.push(("step", Value::from(step)));
            }
            rest.push(("pick", image_input_value(&o.pick)));
            rest.push(("pack", image_input_value(&o.pack)));
            rest.push((
                "tool",
                map(vec![
                    ("pos", floats(&o.tool.pose.pos)),
                    ("rot", floats(&o.tool.pose.rot)),
                    ("suction_on", Value::from(o.tool.suction_on)),
                    ("attached", Value::from(o.tool.attached)),
                ]),
            ));
            envelope("infer", e.id, rest)
        }
        Request::Close { session } => {
            envelope("close", e.id, vec![("session", Value::from(*session))])
        }
    }
}

/// A reply as a msgpack value (what the server sends).
pub fn reply_value(id: Option<u64>, reply: &Reply) -> Value {
    match reply {
        Reply::Hello(h) => envelope(
            "hello",
            id,
            vec![
                ("server", Value::from(h.server.as_str())),
                ("model", Value::from(h.model.as_str())),
                ("kind", Value::from(h.kind.as_str())),
                ("device", Value::from(h.device.as_str())),
                ("skills", strings(&h.skills)),
                (
                    "image",
                    map(vec![
                        ("height", Value::from(HEIGHT as u64)),
                        ("width", Value::from(WIDTH as u64)),
                        ("pixel_m", Value::F32(cell::PIXEL)),
                        ("max_height_m", Value::F32(cell::MAX_HEIGHT)),
                        ("eye_height_m", Value::F32(cell::EYE_HEIGHT)),
                    ]),
                ),
                ("chunk_len", Value::from(h.chunk_len)),
                ("infer_every", Value::from(h.infer_every)),
                ("ensemble", h.ensemble.map_or(Value::Nil, Value::F32)),
                ("hysteresis", Value::F32(h.hysteresis)),
                ("redo_after", Value::from(h.redo_after)),
                ("goal_image", Value::from(h.goal_image)),
                ("max_message", Value::from(MAX_MESSAGE as u64)),
            ],
        ),
        Reply::Opened(o) => envelope(
            "opened",
            id,
            vec![
                ("session", Value::from(o.session)),
                ("sequence", strings(&o.sequence)),
                ("thresholds", floats(&o.thresholds)),
                ("margins", floats(&o.margins)),
            ],
        ),
        Reply::Action(d) => envelope(
            "action",
            id,
            vec![
                ("session", Value::from(d.session)),
                ("step", Value::from(d.step)),
                ("progress", floats(&d.progress)),
                ("skill", opt_str(&d.skill)),
                ("segment", opt_str(&d.segment)),
                ("head", opt_str(&d.head)),
                (
                    "chunk",
                    map(vec![
                        ("len", Value::from(d.chunk.len() as u64)),
                        ("pos", f32_bytes(d.chunk.iter().flat_map(|a| a.target.pos))),
                        ("rot", f32_bytes(d.chunk.iter().flat_map(|a| a.target.rot))),
                        (
                            "suction",
                            Value::Binary(d.chunk.iter().map(|a| a.suction as u8).collect()),
                        ),
                    ]),
                ),
                (
                    "timing",
                    map(vec![
                        ("forward_us", Value::from(d.forward_us)),
                        ("server_us", Value::from(d.server_us)),
                    ]),
                ),
            ],
        ),
        Reply::Closed { session } => {
            envelope("closed", id, vec![("session", Value::from(*session))])
        }
        Reply::Error(r) => envelope(
            "error",
            id,
            vec![
                ("field", Value::from(r.field.as_str())),
                ("message", Value::from(r.message.as_str())),
            ],
        ),
    }
}
