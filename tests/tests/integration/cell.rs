//! The cell's physics contract: speed limits, suction, determinism, faults.

use must::cell::{self, Catalogue, Cell, Fault};
use skill_api::geom::{self, Quat};
use skill_api::{Action, Corner, Pose, SceneSpec};

fn long_box() -> skill_api::ObjectSpec {
    Catalogue::builtin().get("long-box").unwrap().spec.clone()
}

fn flat_scene() -> SceneSpec {
    cell::flat_scene(&long_box(), 0.4, Corner::TopRight)
}

#[test]
fn the_tool_never_moves_faster_than_its_limit() {
    let mut c = Cell::new(&long_box(), &flat_scene());
    let g = *c.geometry();
    let before = c.view().tool.pose.pos;
    c.step(&Action {
        target: Pose::at([0.5, 0.2, 0.5]),
        suction: 0,
    });
    let moved = geom::norm(geom::sub(c.view().tool.pose.pos, before));
    assert!(
        moved <= g.limits.max_lin_speed * g.dt * 1.001,
        "moved {moved}"
    );
    assert!(moved > 0.0);
}

#[test]
fn a_non_finite_action_leaves_the_tool_in_place() {
    let mut c = Cell::new(&long_box(), &flat_scene());
    let before = c.view().tool.pose;
    c.step(&Action {
        target: Pose {
            pos: [f32::NAN, 0.0, 0.0],
            rot: [0.0, 0.0, 0.0, 1.0],
        },
        suction: 0,
    });
    assert_eq!(c.view().tool.pose.pos, before.pos);
    assert!(c.fault().is_none());
}

#[test]
fn suction_attaches_on_contact_and_releases_on_off() {
    let mut c = Cell::new(&long_box(), &flat_scene());
    let top = geom::top_point(&c.view().object);
    let mut attached_at = None;
    for i in 0..200 {
        c.step(&Action {
            target: Pose::at(geom::sub(top, [0.0, 0.0, 0.01])),
            suction: 1,
        });
        if c.view().tool.attached {
            attached_at = Some(i);
            break;
        }
    }
    assert!(attached_at.is_some(), "the cup never held the object");
    assert!(c.in_contact());
    for _ in 0..60 {
        c.step(&Action {
            target: Pose::at([top[0], top[1], 0.3]),
            suction: 0,
        });
    }
    assert!(
        c.view().object.pose.pos[2] > 0.2,
        "the held object rose with the tool"
    );
    for _ in 0..60 {
        c.step(&Action {
            target: Pose::at([top[0], top[1], 0.3]),
            suction: -1,
        });
    }
    assert!(!c.view().tool.attached);
    assert!(
        c.view().object.pose.pos[2] < 0.1,
        "released, it fell back into the tote"
    );
}

#[test]
fn the_tool_yields_instead_of_crushing_the_object_into_the_floor() {
    for suction in [1, 0] {
        let mut c = Cell::new(&long_box(), &flat_scene());
        let top = geom::top_point(&c.view().object);
        // Drive the cup far below the floor, holding the object (suction on) or just
        // pressing on it (off).
        for _ in 0..200 {
            c.step(&Action {
                target: Pose::at([top[0], top[1], -0.2]),
                suction,
            });
        }
        assert!(c.fault().is_none(), "{:?}", c.fault());
        let tool_z = c.view().tool.pose.pos[2];
        assert!(
            tool_z > top[2] - 0.02,
            "suction {suction}: the tool stopped near the top ({tool_z} vs {})",
            top[2]
        );
        let obj = c.view().object;
        assert!(obj.pose.pos[2] > 0.0 && geom::speed(&obj) < 0.5, "{obj:?}");
    }
}

/// A cell whose cup holds the long box, lying flat in the picking tote.
fn holding_the_long_box() -> (Cell, [f32; 3]) {
    let mut c = Cell::new(&long_box(), &flat_scene());
    let top = geom::top_point(&c.view().object);
    for _ in 0..200 {
        c.step(&Action {
            target: Pose::at(geom::sub(top, [0.0, 0.0, 0.01])),
            suction: 1,
        });
        if c.view().tool.attached {
            break;
        }
    }
    assert!(c.view().tool.attached, "the cup never held the object");
    (c, top)
}

fn off_square_deg(c: &Cell) -> f32 {
    geom::yaw_to_square(geom::long_axis_yaw(&c.view().object))
        .abs()
        .to_degrees()
}

#[test]
fn a_held_object_stops_at_a_wall_and_the_command_records_the_lean() {
    let (mut c, top) = holding_the_long_box();
    // Slide it along the floor far past the picking tote's +x wall.
    let g = *c.geometry();
    let wall = g.pick_tote.center[0] + g.pick_tote.inner_half[0];
    let z = c.view().tool.pose.pos[2];
    for _ in 0..400 {
        c.step(&Action {
            target: Pose::at([wall + 0.3, top[1], z]),
            suction: 1,
        });
    }
    assert!(c.fault().is_none(), "{:?}", c.fault());
    let obj = c.view().object;
    let gap = wall - (obj.pose.pos[0] + geom::footprint(&obj)[0]);
    assert!((0.0..0.005).contains(&gap), "stopped {gap} m from the wall");
    assert!(geom::speed(&obj) < 0.05, "{obj:?}");
    let (tool, command) = (c.view().tool.pose.pos[0], c.last_command().pos[0]);
    assert!(command > tool + 1e-3, "command {command} vs tool {tool}");
    // Moving away from the wall is not held back.
    for _ in 0..50 {
        c.step(&Action {
            target: Pose::at([top[0], top[1], z]),
            suction: 1,
        });
    }
    assert!(c.view().tool.pose.pos[0] < tool - 0.02);
}

#[test]
fn a_held_object_pressed_into_a_wall_squares_up_only_from_a_small_misalignment() {
    for (turn_deg, squares) in [(8.0_f32, true), (-8.0, true), (25.0, false)] {
        let (mut c, top) = holding_the_long_box();
        let z = c.view().tool.pose.pos[2];
        // Turn the tool so that the box lies `turn_deg` off square (the scene lays it askew).
        let start = Quat(c.view().tool.pose.rot);
        let to_square = geom::yaw_to_square(geom::long_axis_yaw(&c.view().object));
        let rot = (Quat::from_yaw(to_square + turn_deg.to_radians()) * start)
            .normalized()
            .0;
        let at = |x: f32| Action {
            target: Pose {
                pos: [x, top[1], z],
                rot,
            },
            suction: 1,
        };
        for _ in 0..60 {
            c.step(&at(top[0]));
        }
        let before = off_square_deg(&c);
        assert!((before - turn_deg.abs()).abs() < 1.0, "turned to {before}°");
        // Press it on past the picking tote's +x wall, the turned command held throughout.
        let wall = c.geometry().pick_tote.center[0] + c.geometry().pick_tote.inner_half[0];
        for _ in 0..300 {
            c.step(&at(wall + 0.3));
        }
        assert!(c.fault().is_none(), "{:?}", c.fault());
        let after = off_square_deg(&c);
        if squares {
            assert!(
                after < 1.0,
                "{turn_deg}°: still {after}° off square at the wall"
            );
        } else {
            assert!(
                (after - before).abs() < 1.0,
                "{turn_deg}°: turned to {after}°"
            );
        }
        let obj = c.view().object;
        let gap = wall - (obj.pose.pos[0] + geom::footprint(&obj)[0]);
        assert!(
            (0.0..0.005).contains(&gap),
            "{turn_deg}°: stopped {gap} m from the wall"
        );
    }
}

#[test]
fn the_same_actions_give_the_same_states() {
    let run = || {
        let mut c = Cell::new(&long_box(), &flat_scene());
        let mut trace = Vec::new();
        for i in 0..300 {
            let x = -0.32 + 0.05 * ((i as f32) * 0.05).sin();
            c.step(&Action {
                target: Pose::at([x, 0.02, 0.02]),
                suction: if i > 150 { 1 } else { 0 },
            });
            trace.push(c.view());
        }
        trace
    };
    assert_eq!(run(), run());
}

#[test]
fn a_non_finite_body_ends_the_episode_with_a_reason() {
    let mut c = Cell::new(&long_box(), &flat_scene());
    c.poison_object_for_test();
    c.step(&Action {
        target: Pose::at([0.0, 0.0, 0.3]),
        suction: 0,
    });
    let f = c.fault().cloned().expect("a fault");
    assert!(matches!(f, Fault::NonFinite(_)), "{f}");
    let steps = c.steps();
    c.step(&Action {
        target: Pose::at([0.0, 0.0, 0.3]),
        suction: 0,
    });
    assert_eq!(c.steps(), steps, "a faulted cell does not step");
}

#[test]
fn cameras_see_the_object_and_the_goal_image_marks_the_corner() {
    let c = Cell::new(&long_box(), &flat_scene());
    let g = *c.geometry();
    let img = cell::render(&c, &g.pick_tote);
    let objects = (0..cell::HEIGHT)
        .flat_map(|r| (0..cell::WIDTH).map(move |col| (r, col)))
        .filter(|&(r, col)| img.class_at(r, col) == cell::class::OBJECT)
        .count();
    // The long box lies flat: 0.07 × 0.24 m ≈ 200 pixels of 9 mm.
    assert!((120..320).contains(&objects), "{objects} object pixels");
    let goal = cell::goal_image(&c, Corner::TopRight);
    // Top-right is row 0 side, last column side.
    assert_eq!(goal.class_at(8, cell::WIDTH - 8), cell::class::GOAL);
    assert_ne!(goal.class_at(cell::HEIGHT - 8, 8), cell::class::GOAL);
}

/// What the model reads of a goal image: the goal corner's squares lit, the far ones dark.
#[test]
fn the_goal_images_features_light_the_goal_corner() {
    let c = Cell::new(&long_box(), &flat_scene());
    for corner in Corner::ALL {
        let img = cell::goal_image(&c, corner);
        let t = tch::Tensor::from_slice(&img.data).view([
            1,
            2,
            cell::HEIGHT as i64,
            cell::WIDTH as i64,
        ]);
        let f = Vec::<f32>::try_from(backbone::layers::goal_features(&t).view([-1])).unwrap();
        assert_eq!(f.len(), 20);
        // 4 rows × 5 columns of 12-pixel squares; row 0 is the tote's +y (top) edge.
        let (top, left) = match corner {
            Corner::TopLeft => (true, true),
            Corner::TopRight => (true, false),
            Corner::BottomLeft => (false, true),
            Corner::BottomRight => (false, false),
        };
        let near = (if top { 0 } else { 3 }) * 5 + if left { 0 } else { 4 };
        let far = (if top { 3 } else { 0 }) * 5 + if left { 4 } else { 0 };
        assert!(f[near] > 0.5, "{corner:?}: {f:?}");
        assert_eq!(f[far], 0.0, "{corner:?}: {f:?}");
    }
}

#[test]
fn a_render_equals_every_ray_through_the_whole_world_pixel_for_pixel() {
    // Every object, several yaws: reach it, hold it, carry it over the pack tote, let go.
    let catalogue = Catalogue::builtin();
    let mut frames = 0;
    for name in ["long-box", "cracker-box", "bottle-1", "oil-tin"] {
        let object = catalogue.get(name).unwrap().spec.clone();
        for yaw in [0.0, 0.4, 1.3] {
            let mut c = Cell::new(&object, &cell::flat_scene(&object, yaw, Corner::BottomLeft));
            let g = *c.geometry();
            let top = geom::top_point(&c.view().object);
            let above_pack = [
                g.pack_tote.center[0] + 0.05,
                g.pack_tote.center[1] - 0.03,
                0.3,
            ];
            let legs: [([f32; 3], i8, usize); 5] = [
                ([top[0], top[1], top[2] + 0.1], -1, 60),
                (geom::sub(top, [0.0, 0.0, 0.01]), 1, 80),
                ([top[0], top[1], 0.35], 1, 80),
                (above_pack, 1, 200),
                (above_pack, -1, 60),
            ];
            for (target, suction, steps) in legs {
                for _ in 0..steps {
                    c.step(&Action {
                        target: Pose::at(target),
                        suction,
                    });
                    for tote in [&g.pick_tote, &g.pack_tote] {
                        assert_eq!(
                            cell::render(&c, tote),
                            cell::render_reference(&c, tote),
                            "{name}, yaw {yaw}, step {}",
                            c.steps()
                        );
                    }
                    frames += 1;
                }
            }
        }
    }
    assert!(frames > 5000);
}
