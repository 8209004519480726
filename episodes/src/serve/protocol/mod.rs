//! The wire protocol of `must serve`, version [`VERSION`]: one msgpack map per websocket
//! binary message, each way (docs/serve.md is the reference a client is written from).
//!
//! Every request carries `v` (the protocol version), `type` and optionally `id`, which the
//! reply echoes. Requests are decoded field by field, so that a refusal names the field
//! (`pick.height`, `tool.rot`, `goal.instruction`) and says what is wrong in one line; a
//! field the protocol does not know is refused too, so a misspelt one is never ignored.

mod decode;
mod encode;
mod reply;

use skill_api::{Action, Corner, Pose, ToolView};

use crate::cell::{self, HEIGHT, Image, WIDTH};

pub use self::decode::decode_request;
pub use self::encode::{encode, reply_value, request_value};
pub use self::reply::decode_reply;

/// The protocol version this build speaks.
pub const VERSION: u64 = 1;
/// The largest message either side sends: a request with two depth images is under 40 KB.
pub const MAX_MESSAGE: usize = 1 << 20;
/// Nesting deeper than any message of the protocol (a bomb of nested arrays is refused
/// before it costs the stack).
pub(crate) const MAX_DEPTH: usize = 32;
/// Pixels of one image channel.
pub(crate) const PIXELS: usize = HEIGHT * WIDTH;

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

pub(crate) type Checked<T> = Result<T, Refusal>;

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
    pub fn into_image(self) -> Image {
        match self {
            ImageInput::Height(img) => img,
            ImageInput::Depth { depth, mask } => {
                let mut data: Vec<u8> = depth
                    .iter()
                    .map(|&d| {
                        if d.is_finite() {
                            cell::height_value(d)
                        } else {
                            0
                        }
                    })
                    .collect();
                data.extend_from_slice(&mask);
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
    Open {
        sequence: Vec<String>,
        goal: Goal,
    },
    /// ProGSS's choice and the next chunk for one look.
    Infer {
        session: u64,
        observation: Observation,
    },
    Close {
        session: u64,
    },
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
    /// ProGSS's looks in a row under θ before a done skill is taken up again (1: the
    /// paper's rule; absent from a server that predates it).
    pub redo_after: u64,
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

#[cfg(test)]
mod tests {
    use rmpv::Value;

    use super::encode::floats;
    use super::*;
    use crate::cell::class;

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
    fn a_hello_carries_the_redo_setting_and_an_older_servers_hello_reads_as_the_papers_rule() {
        let hello = Hello {
            server: "must 0".into(),
            model: "models/default".into(),
            kind: "must".into(),
            device: "cpu".into(),
            skills: vec!["flip".into(), "pick".into()],
            chunk_len: 50,
            infer_every: 10,
            ensemble: None,
            hysteresis: 0.0,
            redo_after: 5,
            goal_image: false,
        };
        let v = encode::reply_value(Some(1), &Reply::Hello(hello.clone()));
        assert_eq!(
            reply::decode_reply(&encode(&v)),
            Ok((Some(1), Reply::Hello(hello.clone())))
        );
        // A server from before the field.
        let Value::Map(mut m) = v else { panic!() };
        m.retain(|(k, _)| k.as_str() != Some("redo_after"));
        let Ok((_, Reply::Hello(old))) = reply::decode_reply(&encode(&Value::Map(m))) else {
            panic!("an older hello is read")
        };
        assert_eq!(old.redo_after, 1);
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
                at = &mut m
                    .iter_mut()
                    .find(|(k, _)| k.as_str() == Some(key))
                    .unwrap()
                    .1;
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
        assert_eq!(
            decode_request(&bytes[..bytes.len() - 1])
                .unwrap_err()
                .1
                .field,
            "message"
        );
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
        .into_image();
        assert_eq!(&img.data[..5], &[0, 255, 255, 0, 0]);
        assert_eq!(img.data[PIXELS], 1);
    }
}
