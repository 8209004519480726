//! Requests from their message bytes, field by field: a refusal names the field.

use rmpv::Value;
use skill_api::{Corner, Pose};

use super::{
    Checked, Envelope, Goal, HEIGHT, Image, ImageInput, MAX_DEPTH, Observation, PIXELS, Refusal,
    Request, ToolState, VERSION, WIDTH,
};
use crate::cell::class;

/// A msgpack map being read, with its path for refusals.
pub(super) struct Fields<'a> {
    path: String,
    entries: &'a [(Value, Value)],
}

impl<'a> Fields<'a> {
    /// `v` as a map whose keys are all among `known`.
    pub(super) fn of(v: &'a Value, path: &str, known: &[&str]) -> Checked<Fields<'a>> {
        let Value::Map(entries) = v else {
            return Err(Refusal::new(
                path,
                format!("expected a map, got {}", kind(v)),
            ));
        };
        for (k, _) in entries {
            match k.as_str() {
                Some(k) if known.contains(&k) => {}
                Some(k) => {
                    return Err(Refusal::new(
                        join(path, &k.escape_debug().to_string()),
                        format!("not a field of this message (known: {})", known.join(", ")),
                    ));
                }
                None => return Err(Refusal::new(path, "a key is not a string")),
            }
        }
        Ok(Fields {
            path: path.to_string(),
            entries,
        })
    }

    pub(super) fn path(&self, key: &str) -> String {
        join(&self.path, key)
    }

    pub(super) fn get(&self, key: &str) -> Option<&'a Value> {
        self.entries
            .iter()
            .rev()
            .find(|(k, _)| k.as_str() == Some(key))
            .map(|(_, v)| v)
            .filter(|v| !v.is_nil())
    }

    pub(super) fn need(&self, key: &str) -> Checked<&'a Value> {
        self.get(key)
            .ok_or_else(|| Refusal::new(self.path(key), "missing"))
    }

    pub(super) fn u64(&self, key: &str) -> Checked<u64> {
        let v = self.need(key)?;
        v.as_u64().ok_or_else(|| {
            Refusal::new(
                self.path(key),
                format!("expected a whole number ≥ 0, got {}", kind(v)),
            )
        })
    }

    pub(super) fn bool(&self, key: &str) -> Checked<bool> {
        let v = self.need(key)?;
        v.as_bool().ok_or_else(|| {
            Refusal::new(
                self.path(key),
                format!("expected true or false, got {}", kind(v)),
            )
        })
    }

    pub(super) fn str(&self, key: &str) -> Checked<&'a str> {
        let v = self.need(key)?;
        v.as_str().ok_or_else(|| {
            Refusal::new(
                self.path(key),
                format!("expected a string, got {}", kind(v)),
            )
        })
    }

    /// A binary of exactly `len` bytes.
    pub(super) fn bin(&self, key: &str, len: usize, what: &str) -> Checked<&'a [u8]> {
        let v = self.need(key)?;
        let b = v.as_slice().ok_or_else(|| {
            Refusal::new(
                self.path(key),
                format!("expected binary data, got {}", kind(v)),
            )
        })?;
        if b.len() != len {
            return Err(Refusal::new(
                self.path(key),
                format!("{} bytes, expected {len} ({what})", b.len()),
            ));
        }
        Ok(b)
    }

    /// `N` finite numbers.
    fn floats<const N: usize>(&self, key: &str) -> Checked<[f32; N]> {
        let path = self.path(key);
        let v = self.need(key)?;
        let Some(items) = v.as_array() else {
            return Err(Refusal::new(
                path,
                format!("expected {N} numbers, got {}", kind(v)),
            ));
        };
        if items.len() != N {
            return Err(Refusal::new(
                path,
                format!("{} numbers, expected {N}", items.len()),
            ));
        }
        let mut out = [0.0; N];
        for (i, (o, item)) in out.iter_mut().zip(items).enumerate() {
            let x = number(item).ok_or_else(|| {
                Refusal::new(
                    format!("{path}[{i}]"),
                    format!("expected a number, got {}", kind(item)),
                )
            })?;
            if !x.is_finite() {
                return Err(Refusal::new(
                    format!("{path}[{i}]"),
                    format!("{x} is not finite"),
                ));
            }
            *o = x;
        }
        Ok(out)
    }
}

fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}.{key}")
    }
}

pub(super) fn number(v: &Value) -> Option<f32> {
    match v {
        Value::F32(x) => Some(*x),
        Value::F64(x) => Some(*x as f32),
        Value::Integer(i) => i.as_f64().map(|x| x as f32),
        _ => None,
    }
}

/// What a value is, for refusals.
pub(super) fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a boolean",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "binary data",
        Value::Array(_) => "an array",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension value",
    }
}

/// One tote image: `height` and `mask`, or `depth` and `mask`. Mask classes up to
/// `max_class` (the goal patch only in goal images).
fn image_input(v: &Value, path: &str, max_class: u8) -> Checked<ImageInput> {
    let f = Fields::of(v, path, &["height", "depth", "mask"])?;
    let mask = f.bin("mask", PIXELS, &format!("{HEIGHT}×{WIDTH} classes"))?;
    if let Some(i) = mask.iter().position(|&c| c > max_class) {
        return Err(Refusal::new(
            f.path("mask"),
            format!(
                "class {} at pixel {i} (row {}, column {}); classes are 0 background, 1 object, 2 tool{}",
                mask[i],
                i / WIDTH,
                i % WIDTH,
                if max_class >= class::GOAL {
                    ", 3 goal"
                } else {
                    ""
                }
            ),
        ));
    }
    match (f.get("height"), f.get("depth")) {
        (Some(_), Some(_)) => Err(Refusal::new(path, "give `height` or `depth`, not both")),
        (None, None) => Err(Refusal::new(f.path("height"), "missing (or give `depth`)")),
        (Some(_), None) => {
            let height = f.bin("height", PIXELS, &format!("{HEIGHT}×{WIDTH} heights"))?;
            let mut data = height.to_vec();
            data.extend_from_slice(mask);
            Ok(ImageInput::Height(Image { data }))
        }
        (None, Some(_)) => {
            let bytes = f.bin(
                "depth",
                4 * PIXELS,
                &format!("{HEIGHT}×{WIDTH} little-endian f32 depths"),
            )?;
            let depth = bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            Ok(ImageInput::Depth {
                depth,
                mask: mask.to_vec(),
            })
        }
    }
}

fn tool(v: &Value) -> Checked<ToolState> {
    let f = Fields::of(v, "tool", &["pos", "rot", "suction_on", "attached"])?;
    let pos = f.floats::<3>("pos")?;
    let rot = f.floats::<4>("rot")?;
    let norm = rot.iter().map(|x| x * x).sum::<f32>().sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(Refusal::new(
            "tool.rot",
            format!("the quaternion's norm is {norm}; give a unit quaternion [x, y, z, w]"),
        ));
    }
    Ok(ToolState {
        pose: Pose { pos, rot },
        suction_on: f.bool("suction_on")?,
        attached: f.bool("attached")?,
    })
}

fn goal(v: &Value) -> Checked<Goal> {
    let f = Fields::of(v, "goal", &["corner", "instruction", "image"])?;
    let given = ["corner", "instruction", "image"]
        .into_iter()
        .filter(|k| f.get(k).is_some())
        .count();
    if given != 1 {
        return Err(Refusal::new(
            "goal",
            "give exactly one of `corner`, `instruction` and `image`",
        ));
    }
    if f.get("corner").is_some() {
        let name = f.str("corner")?;
        let c = Corner::from_name(name).ok_or_else(|| {
            Refusal::new(
                "goal.corner",
                format!(
                    "{name:?} is not a corner (top-left, top-right, bottom-left, bottom-right)"
                ),
            )
        })?;
        return Ok(Goal::Corner(c));
    }
    if f.get("instruction").is_some() {
        return Ok(Goal::Instruction(f.str("instruction")?.to_string()));
    }
    match image_input(f.need("image")?, "goal.image", class::GOAL)? {
        ImageInput::Height(img) => Ok(Goal::Image(img)),
        ImageInput::Depth { .. } => Err(Refusal::new(
            "goal.image.depth",
            "a goal image is given as `height` and `mask`",
        )),
    }
}

fn request(name: &str, f: &Fields) -> Checked<Request> {
    match name {
        "hello" => Ok(Request::Hello),
        "open" => {
            let v = f.need("sequence")?;
            let items = v.as_array().ok_or_else(|| {
                Refusal::new(
                    "sequence",
                    format!("expected an array of skill names, got {}", kind(v)),
                )
            })?;
            let mut sequence = Vec::new();
            for (i, s) in items.iter().enumerate() {
                let s = s.as_str().ok_or_else(|| {
                    Refusal::new(
                        format!("sequence[{i}]"),
                        format!("expected a skill name, got {}", kind(s)),
                    )
                })?;
                sequence.push(s.to_string());
            }
            Ok(Request::Open {
                sequence,
                goal: goal(f.need("goal")?)?,
            })
        }
        "infer" => Ok(Request::Infer {
            session: f.u64("session")?,
            observation: Observation {
                step: f.get("step").map(|_| f.u64("step")).transpose()?,
                pick: image_input(f.need("pick")?, "pick", class::TOOL)?,
                pack: image_input(f.need("pack")?, "pack", class::TOOL)?,
                tool: tool(f.need("tool")?)?,
            },
        }),
        "close" => Ok(Request::Close {
            session: f.u64("session")?,
        }),
        other => Err(Refusal::new(
            "type",
            format!("{other:?} is not a request (hello, open, infer, close)"),
        )),
    }
}

/// The fields each request may have.
fn known(kind: &str) -> &'static [&'static str] {
    match kind {
        "open" => &["v", "type", "id", "sequence", "goal"],
        "infer" => &["v", "type", "id", "session", "step", "pick", "pack", "tool"],
        "close" => &["v", "type", "id", "session"],
        _ => &["v", "type", "id"],
    }
}

/// Read one msgpack value that is the whole of `bytes`.
pub(super) fn value_of(bytes: &[u8]) -> Checked<Value> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| Refusal::new("message", format!("not a msgpack value: {e}")))?;
    if !rd.is_empty() {
        return Err(Refusal::new(
            "message",
            format!("{} bytes follow the msgpack value", rd.len()),
        ));
    }
    Ok(v)
}

/// A request from its message bytes, or why not (with the request's `id` where it could
/// be read, for the reply).
pub fn decode_request(bytes: &[u8]) -> Result<Envelope, (Option<u64>, Refusal)> {
    let v = value_of(bytes).map_err(|r| (None, r))?;
    let id = match &v {
        Value::Map(m) => m
            .iter()
            .find(|(k, _)| k.as_str() == Some("id"))
            .and_then(|(_, v)| v.as_u64()),
        _ => None,
    };
    let fail = |r| (id, r);
    let Value::Map(_) = &v else {
        return Err(fail(Refusal::new(
            "message",
            format!("expected a map, got {}", kind(&v)),
        )));
    };
    // The version first: a client of another version is told so, whatever else it sent.
    let lookup = |key: &str| match &v {
        Value::Map(m) => m
            .iter()
            .find(|(k, _)| k.as_str() == Some(key))
            .map(|(_, v)| v),
        _ => None,
    };
    match lookup("v").map(|v| v.as_u64()) {
        None => return Err(fail(Refusal::new("v", "missing (the protocol version, 1)"))),
        Some(None) => {
            return Err(fail(Refusal::new(
                "v",
                "expected the protocol version, a whole number",
            )));
        }
        Some(Some(VERSION)) => {}
        Some(Some(other)) => {
            return Err(fail(Refusal::new(
                "v",
                format!(
                    "protocol version {other} is not this server's ({VERSION}); use a client of version {VERSION}"
                ),
            )));
        }
    }
    let name = match lookup("type").map(|t| t.as_str()) {
        None => {
            return Err(fail(Refusal::new(
                "type",
                "missing (hello, open, infer or close)",
            )));
        }
        Some(None) => return Err(fail(Refusal::new("type", "expected a string"))),
        Some(Some(k)) => k.to_string(),
    };
    let f = Fields::of(&v, "", known(&name)).map_err(fail)?;
    if f.get("id").is_some() {
        f.u64("id").map_err(fail)?;
    }
    let request = request(&name, &f).map_err(fail)?;
    Ok(Envelope { id, request })
}
