//! The wire protocol of `must serve`, version [`VERSION`]: one msgpack map per websocket
//! binary message, each way (docs/serve.md is the reference a client is written from).
//!
//! Every request carries `v` (the protocol version), `type` and optionally `id`, which the
//! reply echoes. Requests are decoded field by field, so that a refusal names the field
//! (`pick.height`, `tool.rot`, `goal.instruction`) and says what is wrong in one line; a
//! field the protocol does not know is refused too, so a misspelt one is never ignored.

use rmpv::Value;
use skill_api::{Action, Corner, Pose, ToolView};

use crate::cell::{self, HEIGHT, Image, WIDTH, class};

/// The protocol version this build speaks.
pub const VERSION: u64 = 1;
/// The largest message either side sends: a request with two depth images is under 40 KB.
pub const MAX_MESSAGE: usize = 1 << 20;
/// Nesting deeper than any message of the protocol (a bomb of nested arrays is refused
/// before it costs the stack).
const MAX_DEPTH: usize = 32;
/// Pixels of one image channel.
const PIXELS: usize = HEIGHT * WIDTH;

/// A request refused: the field it names and why (one line).
#[derive(Clone, Debug, PartialEq)]
pub struct Refusal {
    /// The field's path (`pick.height`), `message` for the message as a whole, `session`
    /// for a session that is not open, `model` for a model that diverged.
    pub field: String,
    pub message: String,
}

impl Refusal {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Refusal {
        Refusal {
            field: field.into(),
            message: message.into(),
        }
    }
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{}: {}", self.field, self.message)
    }
}

type Checked<T> = Result<T, Refusal>;

/// One tote image as a client sends it: the cell's two channels, or a depth image that the
/// server turns into heights as the cell's camera does.
#[derive(Clone, Debug, PartialEq)]
pub enum ImageInput {
    /// Height (0–255 for 0–[`cell::MAX_HEIGHT`] m above the tote floor) and class mask.
    Height(Image),
    /// Metres from a camera [`cell::EYE_HEIGHT`] m above the tote floor, looking down
    /// (row-major `HEIGHT × WIDTH`; not finite: no return), and the class mask.
    Depth { depth: Vec<f32>, mask: Vec<u8> },
}

impl ImageInput {
    /// The image as the cell's camera gives it (before cleaning, which the policy does).
    pub fn to_image(&self) -> Image {
        match self {
            ImageInput::Height(img) => img.clone(),
            ImageInput::Depth { depth, mask } => {
                let mut data: Vec<u8> = depth
                    .iter()
                    .map(|&d| if d.is_finite() { cell::height_value(d) } else { 0 })
                    .collect();
                data.extend_from_slice(mask);
                Image { data }
            }
        }
    }
}

/// What the arm reports: the tool's pose (a unit quaternion `[x, y, z, w]`), whether
/// suction is on, and whether the cup holds the object.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ToolState {
    pub pose: Pose,
    pub suction_on: bool,
    pub attached: bool,
}

impl ToolState {
    pub fn of(view: &ToolView) -> ToolState {
        ToolState {
            pose: view.pose,
            suction_on: view.suction_on,
            attached: view.attached,
        }
    }

    /// The tool as the policy reads it (contact and the cup's size are not read).
    pub fn view(&self) -> ToolView {
        ToolView {
            pose: self.pose,
            suction_on: self.suction_on,
            attached: self.attached,
            in_contact: self.attached,
            cup_radius: 0.0,
        }
    }
}

/// One look: both totes' images and the tool, at `step` (the server counts the session's
/// inferences when it is absent).
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    pub step: Option<u64>,
    pub pick: ImageInput,
    pub pack: ImageInput,
    pub tool: ToolState,
}

/// How a session is told its goal.
#[derive(Clone, Debug, PartialEq)]
pub enum Goal {
    /// A corner of the packing tote, given to the model as its instruction.
    Corner(Corner),
    /// An instruction in the model's vocabulary.
    Instruction(String),
    /// The packing tote with the goal corner marked (class 3), for a model with that path.
    Image(Image),
}

#[derive(Clone, Debug, PartialEq)]
pub enum Request {
    /// What the server runs: the model, its skills, image shape, closed-loop settings.
    Hello,
    /// A session for a task: its skills in order and its goal.
    Open { sequence: Vec<String>, goal: Goal },
    /// ProGSS's choice and the next chunk for one look.
    Infer { session: u64, observation: Observation },
    Close { session: u64 },
}

/// A request and the number the reply echoes.
#[derive(Clone, Debug, PartialEq)]
pub struct Envelope {
    pub id: Option<u64>,
    pub request: Request,
}

/// What the server runs (the reply to `hello`).
#[derive(Clone, Debug, PartialEq)]
pub struct Hello {
    /// `must` and its version.
    pub server: String,
    /// The model folder, as the server was given it.
    pub model: String,
    /// `MuST` or `single-head`.
    pub kind: String,
    pub device: String,
    /// The model's skills (its heads, in order).
    pub skills: Vec<String>,
    pub chunk_len: u64,
    /// The closed loop the model was measured with: steps between inferences, temporal
    /// ensembling's decay (run by the client, which steps the chunk), ProGSS hysteresis.
    pub infer_every: u64,
    pub ensemble: Option<f32>,
    pub hysteresis: f32,
    pub goal_image: bool,
}

/// A session opened: its number and ProGSS's θ and hysteresis margin per skill.
#[derive(Clone, Debug, PartialEq)]
pub struct Opened {
    pub session: u64,
    pub sequence: Vec<String>,
    pub thresholds: Vec<f32>,
    pub margins: Vec<f32>,
}

/// One inference: ρ per skill of the session's sequence, the skill and segment ProGSS
/// chose (none once all are done), the head that ran and its chunk in world coordinates.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    pub session: u64,
    pub step: u64,
    pub progress: Vec<f32>,
    pub skill: Option<String>,
    pub segment: Option<String>,
    pub head: Option<String>,
    pub chunk: Vec<Action>,
    /// Microseconds in the forward pass, and in the server's whole handling of the
    /// request (decoding, cleaning the images, the pass, ProGSS).
    pub forward_us: u64,
    pub server_us: u64,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Reply {
    Hello(Hello),
    Opened(Opened),
    Action(Decision),
    Closed { session: u64 },
    Error(Refusal),
}

// --- encoding ---------------------------------------------------------------------------

fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}

fn floats(v: &[f32]) -> Value {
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

// --- decoding ---------------------------------------------------------------------------

/// A msgpack map being read, with its path for refusals.
struct Fields<'a> {
    path: String,
    entries: &'a [(Value, Value)],
}

impl<'a> Fields<'a> {
    /// `v` as a map whose keys are all among `known`.
    fn of(v: &'a Value, path: &str, known: &[&str]) -> Checked<Fields<'a>> {
        let Value::Map(entries) = v else {
            return Err(Refusal::new(path, format!("expected a map, got {}", kind(v))));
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

    fn path(&self, key: &str) -> String {
        join(&self.path, key)
    }

    fn get(&self, key: &str) -> Option<&'a Value> {
        self.entries
            .iter()
            .rev()
            .find(|(k, _)| k.as_str() == Some(key))
            .map(|(_, v)| v)
            .filter(|v| !v.is_nil())
    }

    fn need(&self, key: &str) -> Checked<&'a Value> {
        self.get(key)
            .ok_or_else(|| Refusal::new(self.path(key), "missing"))
    }

    fn u64(&self, key: &str) -> Checked<u64> {
        let v = self.need(key)?;
        v.as_u64().ok_or_else(|| {
            Refusal::new(self.path(key), format!("expected a whole number ≥ 0, got {}", kind(v)))
        })
    }

    fn bool(&self, key: &str) -> Checked<bool> {
        let v = self.need(key)?;
        v.as_bool()
            .ok_or_else(|| Refusal::new(self.path(key), format!("expected true or false, got {}", kind(v))))
    }

    fn str(&self, key: &str) -> Checked<&'a str> {
        let v = self.need(key)?;
        v.as_str()
            .ok_or_else(|| Refusal::new(self.path(key), format!("expected a string, got {}", kind(v))))
    }

    /// A binary of exactly `len` bytes.
    fn bin(&self, key: &str, len: usize, what: &str) -> Checked<&'a [u8]> {
        let v = self.need(key)?;
        let b = v.as_slice().ok_or_else(|| {
            Refusal::new(self.path(key), format!("expected binary data, got {}", kind(v)))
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
            return Err(Refusal::new(path, format!("expected {N} numbers, got {}", kind(v))));
        };
        if items.len() != N {
            return Err(Refusal::new(path, format!("{} numbers, expected {N}", items.len())));
        }
        let mut out = [0.0; N];
        for (i, (o, item)) in out.iter_mut().zip(items).enumerate() {
            let x = number(item)
                .ok_or_else(|| Refusal::new(format!("{path}[{i}]"), format!("expected a number, got {}", kind(item))))?;
            if !x.is_finite() {
                return Err(Refusal::new(format!("{path}[{i}]"), format!("{x} is not finite")));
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

fn number(v: &Value) -> Option<f32> {
    match v {
        Value::F32(x) => Some(*x),
        Value::F64(x) => Some(*x as f32),
        Value::Integer(i) => i.as_f64().map(|x| x as f32),
        _ => None,
    }
}

/// What a value is, for refusals.
fn kind(v: &Value) -> &'static str {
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
                if max_class >= class::GOAL { ", 3 goal" } else { "" }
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
            let bytes = f.bin("depth", 4 * PIXELS, &format!("{HEIGHT}×{WIDTH} little-endian f32 depths"))?;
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
                Refusal::new("sequence", format!("expected an array of skill names, got {}", kind(v)))
            })?;
            let mut sequence = Vec::new();
            for (i, s) in items.iter().enumerate() {
                let s = s.as_str().ok_or_else(|| {
                    Refusal::new(format!("sequence[{i}]"), format!("expected a skill name, got {}", kind(s)))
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
fn value_of(bytes: &[u8]) -> Checked<Value> {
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
        Value::Map(m) => m.iter().find(|(k, _)| k.as_str() == Some(key)).map(|(_, v)| v),
        _ => None,
    };
    match lookup("v").map(|v| v.as_u64()) {
        None => return Err(fail(Refusal::new("v", "missing (the protocol version, 1)"))),
        Some(None) => return Err(fail(Refusal::new("v", "expected the protocol version, a whole number"))),
        Some(Some(VERSION)) => {}
        Some(Some(other)) => {
            return Err(fail(Refusal::new(
                "v",
                format!("protocol version {other} is not this server's ({VERSION}); use a client of version {VERSION}"),
            )));
        }
    }
    let name = match lookup("type").map(|t| t.as_str()) {
        None => return Err(fail(Refusal::new("type", "missing (hello, open, infer or close)"))),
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

// --- decoding replies (the client's side) ---------------------------------------------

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
    f.get(key).map(|_| f.str(key).map(str::to_string)).transpose()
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
        "v", "type", "id", "server", "model", "kind", "device", "skills", "image", "chunk_len",
        "infer_every", "ensemble", "hysteresis", "goal_image", "max_message", "session",
        "sequence", "thresholds", "margins", "step", "progress", "skill", "segment", "head",
        "chunk", "timing", "field", "message",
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

#[cfg(test)]
mod tests {
    use super::*;

    fn observation() -> Observation {
        let mut img = Image {
            data: vec![0; 2 * PIXELS],
        };
        img.data[5] = 200;
        img.data[PIXELS + 5] = class::OBJECT;
        Observation {
            step: Some(30),
            pick: ImageInput::Height(img.clone()),
            pack: ImageInput::Depth {
                depth: vec![1.0; PIXELS],
                mask: vec![0; PIXELS],
            },
            tool: ToolState {
                pose: Pose {
                    pos: [0.1, -0.2, 0.3],
                    rot: [0.0, 0.0, 0.6, 0.8],
                },
                suction_on: true,
                attached: false,
            },
        }
    }

    #[test]
    fn requests_round_trip() {
        for request in [
            Request::Hello,
            Request::Open {
                sequence: vec!["pick".into(), "pack".into()],
                goal: Goal::Corner(Corner::TopRight),
            },
            Request::Infer {
                session: 7,
                observation: observation(),
            },
            Request::Close { session: 7 },
        ] {
            let e = Envelope {
                id: Some(3),
                request,
            };
            assert_eq!(decode_request(&encode(&request_value(&e))), Ok(e));
        }
    }

    #[test]
    fn refusals_name_the_field() {
        let refused = |v: Value| decode_request(&encode(&v)).unwrap_err().1.field;
        let mut good = request_value(&Envelope {
            id: None,
            request: Request::Infer {
                session: 1,
                observation: observation(),
            },
        });
        let set = |v: &mut Value, path: &[&str], to: Value| {
            let mut at = v;
            for key in path {
                let Value::Map(m) = at else { panic!() };
                at = &mut m.iter_mut().find(|(k, _)| k.as_str() == Some(key)).unwrap().1;
            }
            *at = to;
        };
        let mut v = good.clone();
        set(&mut v, &["pick", "height"], Value::Binary(vec![0; 10]));
        assert_eq!(refused(v), "pick.height");
        let mut v = good.clone();
        set(&mut v, &["tool", "pos"], floats(&[0.0, f32::NAN, 0.0]));
        assert_eq!(refused(v), "tool.pos[1]");
        let mut v = good.clone();
        set(&mut v, &["v"], Value::from(2));
        assert_eq!(refused(v), "v");
        let mut v = good.clone();
        set(&mut v, &["pack", "mask"], Value::Binary(vec![9; PIXELS]));
        assert_eq!(refused(v), "pack.mask");
        set(&mut good, &["tool", "rot"], floats(&[0.0, 0.0, 0.0, 2.0]));
        assert_eq!(refused(good), "tool.rot");
        let bytes = encode(&request_value(&Envelope {
            id: None,
            request: Request::Hello,
        }));
        assert_eq!(decode_request(&bytes[..bytes.len() - 1]).unwrap_err().1.field, "message");
    }

    #[test]
    fn depth_becomes_the_cameras_heights() {
        // The floor, the height channel's top (and past it), no return, and the floor again.
        let mut depth = vec![cell::EYE_HEIGHT; PIXELS];
        depth[1] = cell::EYE_HEIGHT - cell::MAX_HEIGHT;
        depth[2] = 0.1;
        depth[3] = f32::NAN;
        depth[4] = cell::EYE_HEIGHT + 0.05;
        let img = ImageInput::Depth {
            depth,
            mask: vec![1; PIXELS],
        }
        .to_image();
        assert_eq!(&img.data[..5], &[0, 255, 255, 0, 0]);
        assert_eq!(img.data[PIXELS], 1);
    }
}
