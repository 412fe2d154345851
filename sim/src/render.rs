//! Rendering one episode as an animated SVG (SMIL, opens in any browser) or GIF.

use std::path::Path;
use std::sync::Arc;

use crate::error::{Result, SimError};
use crate::scenario::Scenario;
use crate::scripted::ScriptedPolicy;
use crate::vec_env::{VecEnv, VecEnvConfig};

/// One robot or box at one instant.
#[derive(Clone, Copy, Debug)]
pub struct Pose {
    /// Position.
    pub pos: [f32; 2],
    /// Angle (rad).
    pub angle: f32,
    /// Boxes: number of robots touching; robots: 0.
    pub contacts: u32,
    /// Boxes: delivered.
    pub delivered: bool,
}

/// A recorded episode.
#[derive(Clone, Debug)]
pub struct Recording {
    /// Arena half extents.
    pub half: [f32; 2],
    /// Robot radii.
    pub radii: Vec<f32>,
    /// Box sizes and large flags.
    pub boxes: Vec<(f32, bool)>,
    /// Goals.
    pub goals: Vec<[f32; 2]>,
    /// Static shelves.
    pub shelves: Vec<crate::world::Shelf>,
    /// Per frame: robot poses then box poses.
    pub frames: Vec<(Vec<Pose>, Vec<Pose>)>,
    /// Control period (s).
    pub dt: f32,
}

/// Runs one episode of env 0 with `policy` and records every frame.
pub fn record(
    scenario: Arc<dyn Scenario>,
    policy: &mut dyn ScriptedPolicy,
    seed: u64,
) -> Result<Recording> {
    let dt = scenario.config().dt;
    let mut env = VecEnv::new(
        scenario,
        VecEnvConfig {
            num_envs: 1,
            seed,
            group_size: 1,
            threads: 1,
        },
    )?;
    let spec = env.spec().clone();
    let snap = |env: &VecEnv| {
        let w = env.world(0);
        let robots = w
            .robot_states
            .iter()
            .map(|s| Pose {
                pos: s.pos,
                angle: s.angle,
                contacts: 0,
                delivered: false,
            })
            .collect();
        let boxes = w
            .box_states
            .iter()
            .enumerate()
            .map(|(b, s)| Pose {
                pos: s.pos,
                angle: s.angle,
                contacts: w.contacts(b),
                delivered: w.boxes[b].delivered,
            })
            .collect();
        (robots, boxes)
    };
    let w = env.world(0);
    let mut rec = Recording {
        half: w.half,
        radii: w.robots.iter().map(|r| r.params.radius).collect(),
        boxes: w.boxes.iter().map(|b| (b.size, b.large)).collect(),
        goals: w.boxes.iter().map(|b| b.goal).collect(),
        shelves: w.shelves.clone(),
        frames: vec![snap(&env)],
        dt,
    };
    let mut actions = vec![0.0; spec.agents * spec.action_dim];
    loop {
        policy.act(&env, &mut actions);
        env.step(&actions)?;
        // Auto-reset has already replaced the world of an episode that just ended, so the
        // recording stops one control step (0.1 s) before the final pose.
        if env.terminated[0] || env.truncated[0] {
            break;
        }
        rec.frames.push(snap(&env));
    }
    Ok(rec)
}

/// Writes the recording as `.svg` or `.gif`, chosen by extension.
pub fn write(rec: &Recording, path: &Path) -> Result<()> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("svg") => Ok(std::fs::write(path, to_svg(rec))?),
        Some("gif") => gif(rec, path),
        other => Err(SimError::RenderFormat {
            ext: other.unwrap_or("").to_string(),
        }),
    }
}

const ROBOT_COLORS: [&str; 6] = [
    "#7b3fb5", "#2f6fd0", "#d07a2f", "#2fa36b", "#c23b7a", "#5b5b5b",
];

/// The recording as one animated SVG (SMIL), as `sim render --out X.svg` writes it.
pub fn to_svg(rec: &Recording) -> String {
    use std::fmt::Write;
    let (hw, hh) = (rec.half[0], rec.half[1]);
    let dur = rec.frames.len() as f32 * rec.dt;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" viewBox="{} {} {} {}" width="600" height="{}">"#,
        -hw - 0.1,
        -hh - 0.1,
        2.0 * hw + 0.2,
        2.0 * hh + 0.2,
        (600.0 * hh / hw) as i32
    );
    // y up: flip the scene.
    let _ = write!(s, r#"<g transform="scale(1,-1)">"#);
    let _ = write!(
        s,
        "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"#f4f1ea\" stroke=\"#333\" stroke-width=\"0.05\"/>",
        -hw,
        -hh,
        2.0 * hw,
        2.0 * hh
    );
    for sh in &rec.shelves {
        let _ = write!(
            s,
            "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"#333\"/>",
            sh.centre[0] - sh.half[0],
            sh.centre[1] - sh.half[1],
            2.0 * sh.half[0],
            2.0 * sh.half[1]
        );
    }
    for (b, g) in rec.goals.iter().enumerate() {
        let r = rec.boxes[b].0 * 0.35;
        let _ = write!(
            s,
            "<circle cx=\"{}\" cy=\"{}\" r=\"{r}\" fill=\"#3cb44b\" fill-opacity=\"0.45\"/>",
            g[0], g[1]
        );
    }
    let anim = |s: &mut String, values: String| {
        let _ = write!(
            s,
            r#"<animateTransform attributeName="transform" type="translate" values="{values}" dur="{dur}s" repeatCount="indefinite" calcMode="linear"/>"#
        );
    };
    for (b, &(size, large)) in rec.boxes.iter().enumerate() {
        let tr: Vec<String> = rec
            .frames
            .iter()
            .map(|f| format!("{:.3},{:.3}", f.1[b].pos[0], f.1[b].pos[1]))
            .collect();
        let rot: Vec<String> = rec
            .frames
            .iter()
            .map(|f| format!("{:.1}", f.1[b].angle.to_degrees()))
            .collect();
        let stroke: Vec<&str> = rec
            .frames
            .iter()
            .map(|f| match (f.1[b].delivered, f.1[b].contacts) {
                (true, _) => "#3cb44b",
                (_, 0) => "#222",
                (_, 1) => "#f0a000",
                _ => "#ff2020",
            })
            .collect();
        let _ = write!(s, "<g>");
        anim(&mut s, tr.join(";"));
        let _ = write!(
            s,
            "<g><animateTransform attributeName=\"transform\" type=\"rotate\" values=\"{}\" dur=\"{dur}s\" repeatCount=\"indefinite\"/>",
            rot.join(";")
        );
        let _ = write!(
            s,
            "<rect x=\"{}\" y=\"{}\" width=\"{size}\" height=\"{size}\" fill=\"{}\" stroke-width=\"0.04\"><animate attributeName=\"stroke\" values=\"{}\" dur=\"{dur}s\" repeatCount=\"indefinite\" calcMode=\"discrete\"/></rect></g></g>",
            -size / 2.0,
            -size / 2.0,
            if large { "#b03030" } else { "#e07070" },
            stroke.join(";")
        );
    }
    for (i, &r) in rec.radii.iter().enumerate() {
        let tr: Vec<String> = rec
            .frames
            .iter()
            .map(|f| format!("{:.3},{:.3}", f.0[i].pos[0], f.0[i].pos[1]))
            .collect();
        let rot: Vec<String> = rec
            .frames
            .iter()
            .map(|f| format!("{:.1}", f.0[i].angle.to_degrees()))
            .collect();
        let _ = write!(s, "<g>");
        anim(&mut s, tr.join(";"));
        let _ = write!(
            s,
            "<g><animateTransform attributeName=\"transform\" type=\"rotate\" values=\"{}\" dur=\"{dur}s\" repeatCount=\"indefinite\"/><circle r=\"{r}\" fill=\"{}\"/><line x1=\"0\" y1=\"0\" x2=\"{r}\" y2=\"0\" stroke=\"#9cf\" stroke-width=\"0.03\"/></g></g>",
            rot.join(";"),
            ROBOT_COLORS[i % ROBOT_COLORS.len()]
        );
    }
    s.push_str("</g></svg>\n");
    s
}

fn gif(rec: &Recording, path: &Path) -> Result<()> {
    const W: u16 = 360;
    let (hw, hh) = (rec.half[0], rec.half[1]);
    let h = ((W as f32) * hh / hw) as u16;
    let px = W as f32 / (2.0 * hw);
    // Palette: 0 floor, 1 wall, 2 goal, 3 small box, 4 large box, 5 contact, 6 delivered, 7 heading, 8.. robots
    let palette: Vec<u8> = vec![
        0xf4, 0xf1, 0xea, 0x33, 0x33, 0x33, 0x9f, 0xd8, 0xa5, 0xe0, 0x70, 0x70, 0xb0, 0x30, 0x30,
        0xff, 0x20, 0x20, 0x3c, 0xb4, 0x4b, 0x99, 0xcc, 0xff, 0x7b, 0x3f, 0xb5, 0x2f, 0x6f, 0xd0,
        0xd0, 0x7a, 0x2f, 0x2f, 0xa3, 0x6b, 0xc2, 0x3b, 0x7a, 0x5b, 0x5b, 0x5b,
    ];
    let file = std::fs::File::create(path)?;
    let mut enc = gif::Encoder::new(file, W, h, &palette).map_err(|e| SimError::Gif {
        reason: e.to_string(),
    })?;
    enc.set_repeat(gif::Repeat::Infinite)
        .map_err(|e| SimError::Gif {
            reason: e.to_string(),
        })?;
    let to_px = |p: [f32; 2]| ((p[0] + hw) * px, (hh - p[1]) * px);
    for f in &rec.frames {
        let mut buf = vec![0u8; W as usize * h as usize];
        let mut paint = |inside: &dyn Fn(f32, f32) -> bool, c: u8, bbox: (f32, f32, f32)| {
            let (cx, cy, r) = bbox;
            let (x0, x1) = (
                ((cx - r).floor().max(0.0)) as usize,
                ((cx + r).ceil() as usize).min(W as usize),
            );
            let (y0, y1) = (
                ((cy - r).floor().max(0.0)) as usize,
                ((cy + r).ceil() as usize).min(h as usize),
            );
            for y in y0..y1 {
                for x in x0..x1 {
                    if inside(x as f32 + 0.5, y as f32 + 0.5) {
                        buf[y * W as usize + x] = c;
                    }
                }
            }
        };
        for sh in &rec.shelves {
            let (cx, cy) = to_px(sh.centre);
            let (ex, ey) = (sh.half[0] * px, sh.half[1] * px);
            paint(
                &|x, y| (x - cx).abs() <= ex && (y - cy).abs() <= ey,
                1,
                (cx, cy, ex.max(ey)),
            );
        }
        for (b, g) in rec.goals.iter().enumerate() {
            let (cx, cy) = to_px(*g);
            let r = rec.boxes[b].0 * 0.35 * px;
            paint(
                &|x, y| (x - cx).powi(2) + (y - cy).powi(2) <= r * r,
                2,
                (cx, cy, r),
            );
        }
        // A thin line from every undelivered box to its goal, so each box's goal is clear.
        for (b, p) in f.1.iter().enumerate() {
            if p.delivered {
                continue;
            }
            let (ax, ay) = to_px(p.pos);
            let (gx, gy) = to_px(rec.goals[b]);
            let (dx, dy) = (gx - ax, gy - ay);
            let len2 = (dx * dx + dy * dy).max(1e-6);
            let r = len2.sqrt();
            paint(
                &|x, y| {
                    let t = (((x - ax) * dx + (y - ay) * dy) / len2).clamp(0.0, 1.0);
                    let (px_, py_) = (ax + t * dx - x, ay + t * dy - y);
                    px_ * px_ + py_ * py_ <= 0.36
                },
                2,
                ((ax + gx) / 2.0, (ay + gy) / 2.0, r / 2.0 + 1.0),
            );
        }
        for (b, p) in f.1.iter().enumerate() {
            let (size, large) = rec.boxes[b];
            let (cx, cy) = to_px(p.pos);
            let half = size / 2.0 * px;
            let (c, s) = (p.angle.cos(), -p.angle.sin());
            let edge = if p.delivered {
                6
            } else if p.contacts >= 2 {
                5
            } else {
                1
            };
            let fill = if large { 4 } else { 3 };
            for (col, shrink) in [(edge, 0.0), (fill, 1.5)] {
                let hl = half - shrink;
                paint(
                    &|x, y| {
                        let (dx, dy) = (x - cx, y - cy);
                        let u = dx * c + dy * s;
                        let v = -dx * s + dy * c;
                        u.abs() <= hl && v.abs() <= hl
                    },
                    col,
                    (cx, cy, half * 1.5),
                );
            }
        }
        for (i, p) in f.0.iter().enumerate() {
            let (cx, cy) = to_px(p.pos);
            let r = rec.radii[i] * px;
            paint(
                &|x, y| (x - cx).powi(2) + (y - cy).powi(2) <= r * r,
                8 + (i % 6) as u8,
                (cx, cy, r),
            );
            let (hx, hy) = (p.angle.cos(), -p.angle.sin());
            paint(
                &|x, y| {
                    let (dx, dy) = (x - cx, y - cy);
                    let along = dx * hx + dy * hy;
                    let across = (dx * hy - dy * hx).abs();
                    along > 0.0 && along <= r && across <= 1.0
                },
                7,
                (cx, cy, r),
            );
        }
        let mut frame = gif::Frame::from_indexed_pixels(W, h, buf, None);
        frame.delay = (rec.dt * 100.0).round() as u16;
        enc.write_frame(&frame).map_err(|e| SimError::Gif {
            reason: e.to_string(),
        })?;
    }
    Ok(())
}
