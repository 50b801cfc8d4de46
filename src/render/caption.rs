//! The caption drawn into each picture: a band with the clip's title, the time, the speed and x,
//! and a top view of the robot with one dot per motor, green when healthy, red when broken
//! (blended for a weak motor). The top view is laid out from the robot's own MJCF
//! ([`RobotLinks::top_view`]), so every robot gets its own.

use plotters::prelude::*;

use super::{Image, RobotLinks, RobotPose};

const HEALTHY: [f64; 3] = [40.0, 160.0, 70.0];
const BROKEN: [f64; 3] = [225.0, 30.0, 30.0];

fn motor_colour(health: f64) -> RGBColor {
    let h = health.clamp(0.0, 1.0);
    let c = |i: usize| (BROKEN[i] + (HEALTHY[i] - BROKEN[i]) * h).round() as u8;
    RGBColor(c(0), c(1), c(2))
}

/// The broken motors in words: `healthy`, or `broken: fl_hip; weak: hr_knee 0.50`. `names` are
/// the motors' names in the order of `health`.
pub fn damage_words(health: &[f64], names: &[impl AsRef<str>]) -> String {
    let named = || health.iter().zip(names.iter().map(AsRef::as_ref));
    let zero: Vec<&str> = named().filter(|(&h, _)| h <= 0.0).map(|(_, n)| n).collect();
    let weak: Vec<String> = named()
        .filter(|(&h, _)| h > 0.0 && h < 1.0)
        .map(|(h, n)| format!("{n} {h:.2}"))
        .collect();
    let mut parts = Vec::new();
    if !zero.is_empty() {
        parts.push(format!("broken: {}", zero.join(", ")));
    }
    if !weak.is_empty() {
        parts.push(format!("weak: {}", weak.join(", ")));
    }
    if parts.is_empty() {
        "healthy".into()
    } else {
        parts.join("; ")
    }
}

/// The caption's top view in pixels, centred on (0, 0), y down: per motor its dot and its hinge's
/// own place (the two differ where a dot was moved off another), and the torso's box. A
/// schematic: the hinges' spread is scaled to +-2 `unit`s fore and aft and +-1 across, each axis
/// on its own, so a long hexapod and a short quadruped read alike. A leg's hinges lie one above
/// the other, so each dot that would cover an earlier one moves outward, away from the body's
/// centre line, until clear: hip at the body, knee outside it, as a leg seen from above.
pub fn top_view_layout(points: &[[f64; 2]], unit: f64) -> TopView {
    let extent = |axis: usize| {
        points
            .iter()
            .map(|p| p[axis].abs())
            .fold(0.0_f64, f64::max)
            .max(1e-3)
    };
    let (along, across) = (2.0 * unit / extent(0), unit / extent(1));
    let anchors: Vec<(f64, f64)> = points
        .iter()
        .map(|p| (p[0] * along, -p[1] * across))
        .collect();
    let mut dots: Vec<(f64, f64)> = Vec::with_capacity(anchors.len());
    for &(x, y) in &anchors {
        let outward = if y < 0.0 { -1.0 } else { 1.0 };
        let mut dot = (x, y);
        let covers = |dot: (f64, f64), dots: &[(f64, f64)]| {
            dots.iter()
                .any(|d: &(f64, f64)| (d.0 - dot.0).hypot(d.1 - dot.1) < 1.2 * unit)
        };
        // Bounded: each move clears at least one more dot's disc.
        for _ in 0..=dots.len() {
            if !covers(dot, &dots) {
                break;
            }
            dot.1 += outward * 2.0 * unit;
        }
        dots.push(dot);
    }
    let (mut low, mut high) = ((-unit, -unit), (unit, unit));
    for &(x, y) in &anchors {
        low = (low.0.min(x - unit), low.1.min(y));
        high = (high.0.max(x + unit), high.1.max(y));
    }
    let round = |p: (f64, f64)| (p.0.round() as i32, p.1.round() as i32);
    TopView {
        dots: dots.into_iter().map(round).collect(),
        anchors: anchors.into_iter().map(round).collect(),
        body: (round(low), round(high)),
    }
}

/// A robot seen from above, in pixels ([`top_view_layout`]).
#[derive(Debug, Clone, PartialEq)]
pub struct TopView {
    /// Per motor, where its dot is drawn.
    pub dots: Vec<(i32, i32)>,
    /// Per motor, its hinge's own place.
    pub anchors: Vec<(i32, i32)>,
    /// The torso's box: its corners.
    pub body: ((i32, i32), (i32, i32)),
}

/// Draws the caption into `image` for `robot`: the speed shown is the torso's ground speed, x its
/// position along +x (a reset after a fall puts the robot back near 0).
pub fn draw(image: &mut Image, title: &str, pose: &RobotPose, robot: &RobotLinks) {
    crate::report::plot::ensure_font();
    let (w, h) = (image.width as u32, image.height as u32);
    let size = (h as f64 / 20.0).clamp(9.0, 28.0);
    let band = (size * 2.6) as i32;
    let root = BitMapBackend::with_buffer(&mut image.rgb, (w, h)).into_drawing_area();
    // A drawing error here can only be a font or size defect: leave the picture as rendered.
    let _ = (|| -> Result<(), DrawingAreaErrorKind<_>> {
        root.draw(&Rectangle::new(
            [(0, 0), (w as i32, band)],
            RGBAColor(20, 20, 24, 0.62).filled(),
        ))?;
        let font = ("sans-serif", size).into_font().color(&WHITE);
        let speed = pose.velocity[0].hypot(pose.velocity[1]);
        root.draw(&Text::new(
            format!(
                "{title}   t {:.1} s   {speed:.2} m/s   x {:.1} m",
                pose.t, pose.qpos[0]
            ),
            (6, (size * 0.2) as i32),
            font.clone(),
        ))?;
        root.draw(&Text::new(
            damage_words(&pose.health, &robot.motor_names()),
            (6, (size * 1.35) as i32),
            font,
        ))?;
        // Top view, forward to the right, left (+y) up: each motor's dot at its hinge, a dot
        // that would cover another moved outward and joined to its hinge (hip at the body, knee
        // outside it).
        let unit = (size * 0.5) as i32;
        let view = top_view_layout(&robot.top_view(), f64::from(unit));
        let (cx, cy) = (w as i32 - 5 * unit, band + 4 * unit);
        let at = |(x, y): (i32, i32)| (cx + x, cy + y);
        root.draw(&Rectangle::new(
            [at(view.body.0), at(view.body.1)],
            RGBColor(150, 150, 160).filled(),
        ))?;
        for (&dot, &anchor) in view.dots.iter().zip(&view.anchors) {
            if dot != anchor {
                root.draw(&PathElement::new(
                    vec![at(anchor), at(dot)],
                    RGBColor(60, 60, 70).stroke_width(2),
                ))?;
            }
        }
        for (&dot, &health) in view.dots.iter().zip(&pose.health) {
            root.draw(&Circle::new(
                at(dot),
                (unit * 2 / 3).max(2),
                motor_colour(health).filled().stroke_width(1),
            ))?;
        }
        root.present()
    })();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_words_name_broken_and_weak_motors() {
        let names = ["fl_hip", "fl_knee", "fr_hip", "hr_knee"];
        let mut health = vec![1.0; names.len()];
        assert_eq!(damage_words(&health, &names), "healthy");
        health[0] = 0.0;
        health[3] = 0.5;
        assert_eq!(
            damage_words(&health, &names),
            "broken: fl_hip; weak: hr_knee 0.50"
        );
    }

    #[test]
    fn a_leg_seen_from_above_puts_the_knee_outside_the_hip() {
        // Two legs, left front and right hind, each a hip over a knee.
        let points = [[0.2, 0.18], [0.2, 0.18], [-0.2, -0.18], [-0.2, -0.18]];
        let view = top_view_layout(&points, 10.0);
        // Hips stay at their hinges, at the body's corners, front to the right, left up.
        assert_eq!(view.dots[0], view.anchors[0]);
        assert_eq!(view.dots[2], view.anchors[2]);
        assert!(
            view.dots[0].0 > 0 && view.dots[0].1 < 0,
            "{:?}",
            view.dots[0]
        );
        // Knees move outward: the left one up, the right one down.
        assert_eq!(view.dots[1].0, view.dots[0].0);
        assert!(view.dots[1].1 < view.dots[0].1, "{:?}", view.dots);
        assert!(view.dots[3].1 > view.dots[2].1, "{:?}", view.dots);
        // Every dot clear of every other.
        for (i, a) in view.dots.iter().enumerate() {
            for b in &view.dots[..i] {
                assert!(f64::from(a.0 - b.0).hypot(f64::from(a.1 - b.1)) >= 12.0);
            }
        }
        // The body's box holds the hinges.
        let ((x0, y0), (x1, y1)) = view.body;
        assert!(view
            .anchors
            .iter()
            .all(|&(x, y)| (x0..=x1).contains(&x) && (y0..=y1).contains(&y)));
    }
}
