//! The bytes between the host and a plugin's child process: the contract's own `#[repr(C)]`
//! types, written field by field in their declared order (little-endian), so that no
//! padding byte is read and every value the host takes from a child is checked (a child
//! runs untrusted code and may send anything).
//!
//! A frame is a `u32` length and that many bytes: a tag, then its payload.

use std::io::{self, Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::net::UnixStream;

use skill_api::{
    CellGeometry, CellView, Context, Corner, ExpertStep, HeadSpec, ObjectShape, ObjectSpec,
    ObjectView, Pose, RegressionFloor, SceneSpec, SkillDescriptor, SkillError, ToolLimits,
    ToolView, ToteView,
};

/// Largest frame either side accepts: a descriptor with long strings is a few KiB.
const MAX_FRAME: u32 = 1 << 20;

/// What the host asks of a child.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Request {
    /// A fresh instance of the skill, replacing the child's current one.
    New = 1,
    Descriptor = 2,
    SampleScene = 3,
    SetContext = 4,
    Reset = 5,
    Act = 6,
    /// `success` and every segment's `segment_success` on one view, each with its own
    /// result (see `RemoteSkill::prefetch_tests`).
    Tests = 7,
    /// [`Tests`](Request::Tests), then `act` on the same view unless (when asked so) the
    /// success test held: the one exchange of an expert's control step.
    TestsAct = 8,
    /// [`Tests`](Request::Tests) on each of several views in turn (at most
    /// [`MAX_VIEWS`]): the views of a model's steps up to its next inference, scored at
    /// once, so that a chunk's steps cost one exchange.
    TestsMany = 9,
    /// [`TestsMany`](Request::TestsMany) for several of the child's plugins at once, sent
    /// on the first one's connection: their indices, then the views. The reply holds each
    /// plugin's results in turn, so that a model's chunk costs one exchange with the
    /// episode's child, whatever the number of its isolated skills.
    TestsGroup = 10,
}

/// Most views one [`Request::TestsMany`] carries.
pub const MAX_VIEWS: u32 = 1024;

impl Request {
    pub fn from_u8(b: u8) -> Option<Request> {
        use Request::*;
        [
            New,
            Descriptor,
            SampleScene,
            SetContext,
            Reset,
            Act,
            Tests,
            TestsAct,
            TestsMany,
            TestsGroup,
        ]
        .into_iter()
        .find(|r| *r as u8 == b)
    }

    /// The contract call a request makes first, as a fault names it.
    pub fn call(self) -> &'static str {
        use Request::*;
        match self {
            New => "new",
            Descriptor => "descriptor",
            SampleScene => "sample_scene",
            SetContext => "set_context",
            Reset => "reset",
            Act => "act",
            Tests | TestsAct | TestsMany | TestsGroup => "success",
        }
    }
}

/// Reply status: the call's value follows, or the skill's error message.
pub const OK: u8 = 0;
pub const PANICKED: u8 = 1;
pub const INVALID: u8 = 2;

/// Writes to a Unix socket with `MSG_NOSIGNAL`. A plain `write` to a socket whose other
/// end has closed raises `SIGPIPE`, and the host keeps that signal at its default (so that
/// `must eval ... | head` ends quietly): a child or zygote that died between two calls
/// would then kill the host with no report. Sent this way, the write fails with `EPIPE`
/// instead and the caller reports the plugin that went away.
pub struct NoSigPipe<'a>(pub &'a UnixStream);

impl Write for NoSigPipe<'_> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        loop {
            // SAFETY: sending from a live buffer of `buf.len()` bytes on an open socket.
            let n = unsafe {
                libc::send(
                    self.0.as_raw_fd(),
                    buf.as_ptr() as *const libc::c_void,
                    buf.len(),
                    libc::MSG_NOSIGNAL,
                )
            };
            if n >= 0 {
                return Ok(n as usize);
            }
            let e = io::Error::last_os_error();
            if e.kind() != io::ErrorKind::Interrupted {
                return Err(e);
            }
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// `Ok` when a reply's `tag` is that of the request `asked`.
pub fn expect_tag(tag: u8, asked: Request) -> Got<()> {
    if tag == asked as u8 {
        Ok(())
    } else {
        Err(format!(
            "a reply tagged {tag} came to a {asked:?} request (tag {})",
            asked as u8
        ))
    }
}

/// A frame being written.
#[derive(Default)]
pub struct Writer(pub Vec<u8>);

impl Writer {
    pub fn frame(tag: u8) -> Writer {
        let mut w = Writer(Vec::with_capacity(256));
        w.0.extend_from_slice(&[0; 4]);
        w.u8(tag);
        w
    }

    /// The request (or reply) tag it was made with.
    pub fn tag(&self) -> Request {
        Request::from_u8(self.0[4]).expect("frames are made with a request's tag")
    }

    /// Fill in the length and write the frame in one call.
    pub fn send(&mut self, to: &mut impl Write) -> io::Result<()> {
        let len = (self.0.len() - 4) as u32;
        self.0[..4].copy_from_slice(&len.to_le_bytes());
        to.write_all(&self.0)
    }

    pub fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    pub fn bool(&mut self, v: bool) {
        self.0.push(v as u8);
    }
    pub fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32s(&mut self, v: &[f32]) {
        v.iter().for_each(|&x| self.f32(x));
    }
    pub fn str(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.0.extend_from_slice(s.as_bytes());
    }

    pub fn pose(&mut self, p: &Pose) {
        self.f32s(&p.pos);
        self.f32s(&p.rot);
    }
    pub fn corner(&mut self, c: Corner) {
        self.u8(c as u8);
    }
    fn tote(&mut self, t: &ToteView) {
        self.f32s(&t.center);
        self.f32s(&t.inner_half);
        self.f32(t.wall_height);
        self.f32(t.wall_thickness);
    }
    pub fn geometry(&mut self, g: &CellGeometry) {
        self.tote(&g.pick_tote);
        self.tote(&g.pack_tote);
        self.f32(g.limits.max_lin_speed);
        self.f32(g.limits.max_ang_speed);
        self.f32(g.dt);
    }
    pub fn view(&mut self, v: &CellView) {
        self.u64(v.step);
        self.geometry(&v.geometry);
        let t = &v.tool;
        self.pose(&t.pose);
        self.bool(t.suction_on);
        self.bool(t.attached);
        self.bool(t.in_contact);
        self.f32(t.cup_radius);
        let o = &v.object;
        self.u8(o.shape as u8);
        self.f32s(&o.half_extents);
        self.pose(&o.pose);
        self.f32s(&o.lin_vel);
        self.f32s(&o.ang_vel);
        self.corner(v.goal);
    }
    pub fn object_spec(&mut self, o: &ObjectSpec) {
        self.str(o.name.as_str());
        self.u8(o.shape as u8);
        self.f32s(&o.half_extents);
        self.f32(o.mass);
        self.f32(o.friction);
    }
    pub fn context(&mut self, c: &Context) {
        self.f32(c.object_mass);
        self.f32(c.object_friction);
    }
    pub fn scene(&mut self, s: &SceneSpec) {
        self.pose(&s.object_pose);
        self.pose(&s.tool_pose);
        self.bool(s.object_in_cup);
        self.corner(s.goal);
    }
    pub fn expert_step(&mut self, s: &ExpertStep) {
        self.pose(&s.action.target);
        self.0.push(s.action.suction as u8);
        self.u32(s.segment);
    }
    pub fn descriptor(&mut self, d: &SkillDescriptor) {
        self.str(d.name.as_str());
        self.str(d.version.as_str());
        self.str(d.summary.as_str());
        self.u32(d.segments.len() as u32);
        d.segments.iter().for_each(|s| self.str(s.as_str()));
        self.f32(d.threshold);
        self.u32(d.head.chunk_len);
        self.u32(d.head.action_dim);
        self.u32(d.regression.episodes);
        self.f32(d.regression.min_success);
        self.u32(d.step_limit);
    }
    /// A call's result: `OK` and the value `put` writes, or the skill's error.
    pub fn result<T>(&mut self, r: Result<T, SkillError>, put: impl FnOnce(&mut Writer, T)) {
        match r {
            Ok(v) => {
                self.u8(OK);
                put(self, v);
            }
            Err(SkillError::Panicked(m)) => {
                self.u8(PANICKED);
                self.str(m.as_str());
            }
            Err(SkillError::Invalid(m)) => {
                self.u8(INVALID);
                self.str(m.as_str());
            }
        }
    }
}

/// Read one frame (tag and payload); `Ok(None)` at a clean end of the stream.
pub fn read_frame(from: &mut impl Read, buf: &mut Vec<u8>) -> io::Result<Option<()>> {
    let mut len = [0u8; 4];
    match from.read_exact(&mut len) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let len = u32::from_le_bytes(len);
    if len == 0 || len > MAX_FRAME {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("a frame of {len} bytes"),
        ));
    }
    buf.resize(len as usize, 0);
    from.read_exact(buf)?;
    Ok(Some(()))
}

/// A frame being read; every getter checks what it reads.
pub struct Reader<'a> {
    bytes: &'a [u8],
}

pub type Got<T> = Result<T, String>;

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Reader<'a> {
        Reader { bytes }
    }

    fn take(&mut self, n: usize) -> Got<&'a [u8]> {
        if self.bytes.len() < n {
            return Err(format!(
                "a frame ended {} bytes early",
                n - self.bytes.len()
            ));
        }
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        Ok(head)
    }
    fn array<const N: usize>(&mut self) -> Got<[u8; N]> {
        Ok(self.take(N)?.try_into().expect("took N bytes"))
    }
    pub fn u8(&mut self) -> Got<u8> {
        Ok(self.take(1)?[0])
    }
    pub fn bool(&mut self) -> Got<bool> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            b => Err(format!("a bool of value {b}")),
        }
    }
    pub fn u32(&mut self) -> Got<u32> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    pub fn u64(&mut self) -> Got<u64> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    pub fn f32(&mut self) -> Got<f32> {
        Ok(f32::from_le_bytes(self.array()?))
    }
    pub fn f32s<const N: usize>(&mut self) -> Got<[f32; N]> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f32()?;
        }
        Ok(out)
    }
    pub fn str(&mut self) -> Got<String> {
        let n = self.u32()? as usize;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|_| "a string that is not UTF-8".into())
    }
    /// The frame must end here.
    pub fn end(&self) -> Got<()> {
        if self.bytes.is_empty() {
            Ok(())
        } else {
            Err(format!(
                "{} bytes after the frame's value",
                self.bytes.len()
            ))
        }
    }

    pub fn pose(&mut self) -> Got<Pose> {
        Ok(Pose {
            pos: self.f32s()?,
            rot: self.f32s()?,
        })
    }
    pub fn corner(&mut self) -> Got<Corner> {
        let b = self.u8()?;
        Corner::ALL
            .into_iter()
            .find(|c| *c as u8 == b)
            .ok_or_else(|| format!("a goal corner of value {b}"))
    }
    fn shape(&mut self) -> Got<ObjectShape> {
        match self.u8()? {
            b if b == ObjectShape::Cuboid as u8 => Ok(ObjectShape::Cuboid),
            b if b == ObjectShape::Cylinder as u8 => Ok(ObjectShape::Cylinder),
            b => Err(format!("an object shape of value {b}")),
        }
    }
    fn tote(&mut self) -> Got<ToteView> {
        Ok(ToteView {
            center: self.f32s()?,
            inner_half: self.f32s()?,
            wall_height: self.f32()?,
            wall_thickness: self.f32()?,
        })
    }
    pub fn geometry(&mut self) -> Got<CellGeometry> {
        Ok(CellGeometry {
            pick_tote: self.tote()?,
            pack_tote: self.tote()?,
            limits: ToolLimits {
                max_lin_speed: self.f32()?,
                max_ang_speed: self.f32()?,
            },
            dt: self.f32()?,
        })
    }
    pub fn view(&mut self) -> Got<CellView> {
        Ok(CellView {
            step: self.u64()?,
            geometry: self.geometry()?,
            tool: ToolView {
                pose: self.pose()?,
                suction_on: self.bool()?,
                attached: self.bool()?,
                in_contact: self.bool()?,
                cup_radius: self.f32()?,
            },
            object: ObjectView {
                shape: self.shape()?,
                half_extents: self.f32s()?,
                pose: self.pose()?,
                lin_vel: self.f32s()?,
                ang_vel: self.f32s()?,
            },
            goal: self.corner()?,
        })
    }
    pub fn object_spec(&mut self) -> Got<ObjectSpec> {
        Ok(ObjectSpec {
            name: self.str()?.into(),
            shape: self.shape()?,
            half_extents: self.f32s()?,
            mass: self.f32()?,
            friction: self.f32()?,
        })
    }
    pub fn context(&mut self) -> Got<Context> {
        Ok(Context {
            object_mass: self.f32()?,
            object_friction: self.f32()?,
        })
    }
    pub fn scene(&mut self) -> Got<SceneSpec> {
        Ok(SceneSpec {
            object_pose: self.pose()?,
            tool_pose: self.pose()?,
            object_in_cup: self.bool()?,
            goal: self.corner()?,
        })
    }
    pub fn expert_step(&mut self) -> Got<ExpertStep> {
        let target = self.pose()?;
        let suction = self.u8()? as i8;
        Ok(ExpertStep {
            action: skill_api::Action { target, suction },
            segment: self.u32()?,
        })
    }
    pub fn descriptor(&mut self) -> Got<SkillDescriptor> {
        let name = self.str()?;
        let version = self.str()?;
        let summary = self.str()?;
        let n = self.u32()?;
        if n > 1024 {
            return Err(format!("a descriptor of {n} segments"));
        }
        let segments = (0..n)
            .map(|_| self.str().map(Into::into))
            .collect::<Got<_>>()?;
        Ok(SkillDescriptor {
            name: name.into(),
            version: version.into(),
            summary: summary.into(),
            segments,
            threshold: self.f32()?,
            head: HeadSpec {
                chunk_len: self.u32()?,
                action_dim: self.u32()?,
            },
            regression: RegressionFloor {
                episodes: self.u32()?,
                min_success: self.f32()?,
            },
            step_limit: self.u32()?,
        })
    }
    /// A call's result as [`Writer::result`] wrote it.
    pub fn result<T>(
        &mut self,
        get: impl FnOnce(&mut Reader<'a>) -> Got<T>,
    ) -> Got<Result<T, SkillError>> {
        match self.u8()? {
            OK => Ok(Ok(get(self)?)),
            PANICKED => Ok(Err(SkillError::Panicked(self.str()?.into()))),
            INVALID => Ok(Err(SkillError::Invalid(self.str()?.into()))),
            b => Err(format!("a reply status of value {b}")),
        }
    }
}

#[cfg(test)]
mod tests;
