//! The wire's tests: frames round trip, replies are read as the request they answer, and
//! a write to a dead peer is an error rather than a signal.

mod frames {
    use super::super::*;

    fn view() -> CellView {
        let g = cell::geometry();
        CellView {
            step: 77,
            geometry: g,
            tool: ToolView {
                pose: Pose::at([0.1, 0.2, 0.3]),
                suction_on: true,
                attached: false,
                in_contact: true,
                cup_radius: 0.02,
            },
            object: ObjectView {
                shape: ObjectShape::Cylinder,
                half_extents: [0.03, 0.03, 0.1],
                pose: Pose {
                    pos: [-0.2, 0.0, 0.05],
                    rot: [0.0, 0.6, 0.0, 0.8],
                },
                lin_vel: [1.0, -2.0, 3.0],
                ang_vel: [-0.5, 0.25, 0.125],
            },
            goal: Corner::BottomLeft,
        }
    }

    #[test]
    fn every_type_round_trips_exactly() {
        let mut w = Writer::frame(Request::Act as u8);
        let v = view();
        w.view(&v);
        let scene = SceneSpec {
            object_pose: v.object.pose,
            tool_pose: v.tool.pose,
            object_in_cup: true,
            goal: Corner::TopRight,
        };
        w.scene(&scene);
        let step = ExpertStep {
            action: skill_api::Action {
                target: v.tool.pose,
                suction: -1,
            },
            segment: 3,
        };
        w.expert_step(&step);
        let d: SkillDescriptor = skill_api::Descriptor {
            name: "wave",
            version: "1.2.3",
            summary: "waves",
            segments: &["up", "down"],
            threshold: 0.9,
            head: HeadSpec {
                chunk_len: 50,
                action_dim: 7,
            },
            regression: RegressionFloor {
                episodes: 20,
                min_success: 0.8,
            },
            step_limit: 300,
        }
        .into();
        w.descriptor(&d);
        w.result::<bool>(Err(SkillError::Invalid("no".into())), |w, b| w.bool(b));
        let mut buf = Vec::new();
        w.send(&mut buf).unwrap();
        let mut frame = Vec::new();
        read_frame(&mut buf.as_slice(), &mut frame)
            .unwrap()
            .unwrap();
        let mut r = Reader::new(&frame);
        assert_eq!(r.u8().unwrap(), Request::Act as u8);
        assert_eq!(r.view().unwrap(), v);
        assert_eq!(r.scene().unwrap(), scene);
        assert_eq!(r.expert_step().unwrap(), step);
        assert_eq!(r.descriptor().unwrap(), d);
        assert_eq!(
            r.result(|r| r.bool()).unwrap(),
            Err(SkillError::Invalid("no".into()))
        );
        r.end().unwrap();
    }

    #[test]
    fn a_bad_value_from_a_child_is_an_error_not_a_value() {
        assert!(Reader::new(&[2]).bool().is_err());
        assert!(Reader::new(&[9]).corner().is_err());
        assert!(Reader::new(&[1, 2]).u32().is_err());
        assert!(Reader::new(&[7]).result(|r| r.bool()).is_err());
        let mut huge = Vec::new();
        huge.extend_from_slice(&(MAX_FRAME + 1).to_le_bytes());
        assert!(read_frame(&mut huge.as_slice(), &mut Vec::new()).is_err());
    }
}

mod no_sigpipe {
    use super::super::*;

    /// With `SIGPIPE` at its default, as the host has it, a plain write to a socket whose
    /// peer is gone kills the process; through `NoSigPipe` it is an `EPIPE` error.
    #[test]
    fn a_write_to_a_closed_peer_is_an_error_not_a_signal() {
        // SAFETY: setting one signal's disposition, as the host's `main` does.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
        let (ours, theirs) = UnixStream::pair().unwrap();
        drop(theirs);
        let mut frame = Writer::frame(Request::Act as u8);
        let e = frame.send(&mut NoSigPipe(&ours)).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::BrokenPipe);
    }
}

mod tags {
    use super::super::*;

    #[test]
    fn a_reply_is_read_only_as_the_request_it_is_tagged_for() {
        let reply = Writer::frame(Request::Descriptor as u8);
        assert_eq!(reply.tag(), Request::Descriptor);
        assert!(expect_tag(reply.0[4], Request::Descriptor).is_ok());
        let e = expect_tag(reply.0[4], Request::Act).unwrap_err();
        assert!(e.contains("Act request"), "{e}");
    }
}
