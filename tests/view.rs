//! `hobble view` under a virtual X display (Xvfb): the window shows the robot from the sim's
//! states on the bus, and a motor broken at run time turns its link red. The screenshots are the
//! X server's own (xwd), read here.
//!
//! Needs Xvfb and xwd (Debian: xvfb, x11-apps); deploy/test installs them where missing.
#![cfg(feature = "viewer")]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hobble::bus::codec::FaultChange;
use hobble::services::client;
use hobble::services::launch::{Ports, ServiceProcess, SIM};
use hobble::sim::MotorFault;

/// A virtual X display, killed on drop.
struct Xvfb {
    display: String,
    child: Child,
}

impl Xvfb {
    fn start() -> Xvfb {
        // The first display number no X server holds (its lock file is absent).
        let number = (90..200)
            .find(|n| !Path::new(&format!("/tmp/.X{n}-lock")).exists())
            .expect("no free X display number in 90..200");
        let child = Command::new("Xvfb")
            .arg(format!(":{number}"))
            .args(["-screen", "0", "1280x800x24", "-nolisten", "tcp"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("starting Xvfb (Debian: apt-get install xvfb x11-apps; deploy/test does)");
        let socket = PathBuf::from(format!("/tmp/.X11-unix/X{number}"));
        let began = Instant::now();
        while !socket.exists() {
            assert!(
                began.elapsed() < Duration::from_secs(20),
                "Xvfb :{number} did not open {}",
                socket.display()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        Xvfb {
            display: format!(":{number}"),
            child,
        }
    }

    /// The whole screen as the X server holds it.
    fn screenshot(&self) -> Screen {
        let out = Command::new("xwd")
            .args(["-root", "-silent", "-display", &self.display])
            .output()
            .expect("running xwd (Debian: x11-apps)");
        assert!(out.status.success(), "xwd failed: {out:?}");
        Screen::from_xwd(&out.stdout)
    }
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// An RGB screen capture.
struct Screen {
    width: usize,
    pixels: Vec<[u8; 3]>,
}

impl Screen {
    /// X Window Dump, format 7 (xwd's): a header of big-endian 32-bit fields, the window name,
    /// the colour map, then ZPixmap rows of `bytes_per_line` holding pixels of `bits_per_pixel`
    /// in `byte_order`, their channels given by the masks.
    fn from_xwd(bytes: &[u8]) -> Screen {
        let field = |i: usize| u32::from_be_bytes(bytes[i * 4..i * 4 + 4].try_into().unwrap());
        let (header_size, version, format) = (field(0) as usize, field(1), field(2));
        assert_eq!((version, format), (7, 2), "an XWD v7 ZPixmap");
        let (width, height) = (field(4) as usize, field(5) as usize);
        let msb_first = field(7) == 1;
        let bytes_per_pixel = field(11) as usize / 8;
        let bytes_per_line = field(12) as usize;
        let masks = [field(14), field(15), field(16)];
        let colours = field(19) as usize;
        let start = header_size + colours * 12;
        assert!((3..=4).contains(&bytes_per_pixel), "a true-colour dump");
        assert!(
            bytes.len() >= start + height * bytes_per_line,
            "a whole dump"
        );
        let mut pixels = Vec::with_capacity(width * height);
        for row in 0..height {
            for column in 0..width {
                let at = start + row * bytes_per_line + column * bytes_per_pixel;
                let raw = &bytes[at..at + bytes_per_pixel];
                let value = raw.iter().enumerate().fold(0u32, |v, (i, &b)| {
                    let shift = if msb_first {
                        bytes_per_pixel - 1 - i
                    } else {
                        i
                    };
                    v | (b as u32) << (8 * shift)
                });
                pixels.push(masks.map(|mask| ((value & mask) >> mask.trailing_zeros()) as u8));
            }
        }
        Screen { width, pixels }
    }

    /// Kept as a PPM under the test's target tmpdir, to look at when an assertion fails.
    fn keep(&self, name: &str) -> PathBuf {
        let path = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
        let height = self.pixels.len() / self.width;
        let mut ppm = format!("P6\n{} {height}\n255\n", self.width).into_bytes();
        ppm.extend(self.pixels.iter().flatten());
        std::fs::write(&path, ppm).unwrap();
        path
    }

    fn count(&self, what: impl Fn([u8; 3]) -> bool) -> usize {
        self.pixels.iter().filter(|&&p| what(p)).count()
    }
}

/// The torso's orange (0.85 0.55 0.2 in the MJCF), lit or in shade: red over green over blue
/// (measured (220, 140, 50) on top, (124, 80, 29) on a side).
fn orange([r, g, b]: [u8; 3]) -> bool {
    let (r, g, b) = (r as i32, g as i32, b as i32);
    r > 90 && r > g + 30 && g > b + 30
}

/// A broken link's red (0.9 0.08 0.08), lit or in shade: red over twice green and blue.
fn red([r, g, b]: [u8; 3]) -> bool {
    let (r, g, b) = (r as u32, g as u32, b as u32);
    r > 60 && r > 2 * g && r > 2 * b
}

fn wait_for_log(viewer: &mut ServiceProcess, line: &str, timeout: Duration) {
    let began = Instant::now();
    while !viewer.log_text().contains(line) {
        viewer.check_running().unwrap();
        assert!(
            began.elapsed() < timeout,
            "the viewer did not log `{line}` in {timeout:?}; log:\n{}",
            viewer.log_text()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn the_viewer_draws_the_robot_from_the_bus_and_paints_a_motor_broken_at_run_time_red() {
    let xvfb = Xvfb::start();
    let ports = Ports::free().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let binary = Path::new(env!("CARGO_BIN_EXE_hobble"));
    // The sim alone: with no planner its watchdog holds the stand pose, so the robot stays where
    // the viewer's camera starts.
    let _sim = ServiceProcess::spawn(
        binary,
        "sim",
        &ports,
        SIM,
        dir.path(),
        &["sim", "--robot", "r0"],
    )
    .unwrap();
    let mut viewer = ServiceProcess::spawn_connecting_with_env(
        binary,
        "viewer",
        &ports,
        dir.path(),
        &["view", "--robot", "r0", "--for-s", "30", "--fps", "20"],
        &[("DISPLAY", xvfb.display.as_str())],
    )
    .unwrap();
    wait_for_log(&mut viewer, "damage: healthy", Duration::from_secs(60));
    std::thread::sleep(Duration::from_secs(1));
    let healthy = xvfb.screenshot();
    println!(
        "healthy: {} orange, {} red pixels of {}x{} ({})",
        healthy.count(orange),
        healthy.count(red),
        healthy.width,
        healthy.pixels.len() / healthy.width,
        healthy.keep("view-healthy.ppm").display()
    );
    // The robot is in the window (measured: 8,400 torso pixels), and nothing is red (0).
    assert!(healthy.count(orange) > 4000);
    assert!(healthy.count(red) < 50);

    let reply = tokio::runtime::Runtime::new()
        .unwrap()
        .block_on(client::inject_fault(
            &ports.client(),
            "r0",
            FaultChange::Break {
                motor: 2,
                fault: MotorFault::Dead,
            },
            Duration::from_secs(10),
        ));
    assert!(reply.unwrap().accepted);
    wait_for_log(
        &mut viewer,
        "damage: broken: fr_hip",
        Duration::from_secs(10),
    );
    std::thread::sleep(Duration::from_millis(1500));
    let broken = xvfb.screenshot();
    println!(
        "fr_hip dead: {} orange, {} red pixels ({})",
        broken.count(orange),
        broken.count(red),
        broken.keep("view-fr_hip-dead.ppm").display()
    );
    // The front right thigh, red (measured: 1,600 pixels).
    assert!(broken.count(red) > 800);
    assert!(broken.count(orange) > 4000);

    viewer.wait_for_exit(Duration::from_secs(60)).unwrap();
    let log = viewer.log_text();
    let summary = log
        .lines()
        .find(|l| l.contains("states received"))
        .unwrap_or_else(|| panic!("no summary in the viewer's log:\n{log}"));
    println!("{summary}");
    let received: u64 = summary
        .split("states received ")
        .nth(1)
        .and_then(|rest| rest.split(',').next())
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no count in `{summary}`"));
    // Most of the 30 s of 25 Hz states the sim published while the window was open.
    assert!(received > 300, "{summary}");
    assert!(summary.contains("refused 0"), "{summary}");
}
