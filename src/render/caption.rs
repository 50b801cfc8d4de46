//! The caption drawn into each picture: a band with the clip's title, the time, the speed and x,
//! and a top view of the robot whose 8 motor dots are green when healthy, red when broken
//! (blended for a weak motor).

use plotters::prelude::*;

use super::{Image, RobotPose};
use crate::sim::{MOTOR_NAMES, NUM_MOTORS};

const HEALTHY: [f64; 3] = [40.0, 160.0, 70.0];
const BROKEN: [f64; 3] = [225.0, 30.0, 30.0];

fn motor_colour(health: f64) -> RGBColor {
    let h = health.clamp(0.0, 1.0);
    let c = |i: usize| (BROKEN[i] + (HEALTHY[i] - BROKEN[i]) * h).round() as u8;
    RGBColor(c(0), c(1), c(2))
}

/// The broken motors in words: `healthy`, or `dead/locked: fl_hip; weak: hr_knee 0.50`.
pub fn damage_words(health: &[f64]) -> String {
    let zero: Vec<&str> = (0..NUM_MOTORS)
        .filter(|&m| health[m] <= 0.0)
        .map(|m| MOTOR_NAMES[m])
        .collect();
    let weak: Vec<String> = (0..NUM_MOTORS)
        .filter(|&m| health[m] > 0.0 && health[m] < 1.0)
        .map(|m| format!("{} {:.2}", MOTOR_NAMES[m], health[m]))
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

/// Draws the caption into `image`: the speed shown is the torso's ground speed, x its position
/// along +x (a reset after a fall puts the robot back near 0).
pub fn draw(image: &mut Image, title: &str, pose: &RobotPose) {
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
            damage_words(&pose.health),
            (6, (size * 1.35) as i32),
            font,
        ))?;
        // Top view, forward to the right, left (+y) up: a hip dot at each corner of the body,
        // its knee dot outward of it, joined by the thigh.
        let unit = (size * 0.5) as i32;
        let (cx, cy) = (w as i32 - 5 * unit, band + 4 * unit);
        root.draw(&Rectangle::new(
            [(cx - 3 * unit, cy - unit), (cx + 3 * unit, cy + unit)],
            RGBColor(150, 150, 160).filled(),
        ))?;
        for leg in 0..4 {
            let (front, left) = (leg < 2, leg % 2 == 0);
            let hip = (
                cx + if front { 2 * unit } else { -2 * unit },
                cy + if left { -unit } else { unit },
            );
            let knee = (hip.0, hip.1 + if left { -2 * unit } else { 2 * unit });
            root.draw(&PathElement::new(
                vec![hip, knee],
                RGBColor(60, 60, 70).stroke_width(2),
            ))?;
            for (joint, at) in [(0, hip), (1, knee)] {
                root.draw(&Circle::new(
                    at,
                    (unit * 2 / 3).max(2),
                    motor_colour(pose.health[2 * leg + joint])
                        .filled()
                        .stroke_width(1),
                ))?;
            }
        }
        root.present()
    })();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_words_name_broken_and_weak_motors() {
        let mut health = vec![1.0; NUM_MOTORS];
        assert_eq!(damage_words(&health), "healthy");
        health[0] = 0.0;
        health[7] = 0.5;
        assert_eq!(damage_words(&health), "broken: fl_hip; weak: hr_knee 0.50");
    }
}
