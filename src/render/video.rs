//! Video files from frames. GIF is written in process (the `gif` crate, a NeuQuant palette per
//! frame) so that the default output needs nothing installed; `.mp4` and `.webm` go through
//! ffmpeg when it is on the PATH, and are refused with a hint when it is not.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

use super::Image;

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("writing {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("encoding the GIF {path}: {message}")]
    Gif { path: PathBuf, message: String },
    #[error(
        "{path}: .{extension} needs ffmpeg, which is not on the PATH; write a .gif (no \
         install needed) or install ffmpeg"
    )]
    NoFfmpeg { path: PathBuf, extension: String },
    #[error("ffmpeg failed writing {path}: {message}")]
    Ffmpeg { path: PathBuf, message: String },
    #[error("{path}: unknown video type; use .gif, .mp4 or .webm")]
    UnknownType { path: PathBuf },
    #[error("a {got_width}x{got_height} frame in a {width}x{height} video")]
    FrameSize {
        width: usize,
        height: usize,
        got_width: usize,
        got_height: usize,
    },
    #[error("GIF frames are at most 65535 pixels wide and high, not {width}x{height}")]
    TooLarge { width: usize, height: usize },
}

/// Where frames go.
pub trait FrameSink {
    fn push(&mut self, frame: &Image) -> Result<(), VideoError>;
    /// Closes the file; only then is it complete (a GIF appears under its name only now).
    fn finish(self: Box<Self>) -> Result<(), VideoError>;
}

/// A video file for `width` x `height` frames at `fps`, by the file's extension.
pub fn open_video(
    path: &Path,
    width: usize,
    height: usize,
    fps: f64,
) -> Result<Box<dyn FrameSink>, VideoError> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match extension.as_str() {
        "gif" => Ok(Box::new(GifSink::create(path, width, height, fps)?)),
        "mp4" | "webm" => {
            if !ffmpeg_available() {
                return Err(VideoError::NoFfmpeg {
                    path: path.to_path_buf(),
                    extension,
                });
            }
            Ok(Box::new(FfmpegSink::spawn(path, width, height, fps)?))
        }
        _ => Err(VideoError::UnknownType {
            path: path.to_path_buf(),
        }),
    }
}

/// Whether `ffmpeg -version` runs.
pub fn ffmpeg_available() -> bool {
    Command::new("ffmpeg")
        .arg("-version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

fn check_size(width: usize, height: usize, frame: &Image) -> Result<(), VideoError> {
    if frame.width != width || frame.height != height {
        return Err(VideoError::FrameSize {
            width,
            height,
            got_width: frame.width,
            got_height: frame.height,
        });
    }
    Ok(())
}

/// Writes `<name>.part` and renames it at `finish`: a killed render leaves no half GIF under the
/// asked name.
struct GifSink {
    encoder: gif::Encoder<BufWriter<File>>,
    path: PathBuf,
    partial: PathBuf,
    width: usize,
    height: usize,
    /// Frame delay, hundredths of a second (GIF's unit).
    delay: u16,
}

impl GifSink {
    fn create(path: &Path, width: usize, height: usize, fps: f64) -> Result<Self, VideoError> {
        if width > u16::MAX as usize || height > u16::MAX as usize {
            return Err(VideoError::TooLarge { width, height });
        }
        let partial = path.with_extension("gif.part");
        let io = |source| VideoError::Io {
            path: partial.clone(),
            source,
        };
        let file = File::create(&partial).map_err(io)?;
        let gif_error = |e: gif::EncodingError| VideoError::Gif {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let mut encoder = gif::Encoder::new(BufWriter::new(file), width as u16, height as u16, &[])
            .map_err(gif_error)?;
        encoder
            .set_repeat(gif::Repeat::Infinite)
            .map_err(gif_error)?;
        Ok(Self {
            encoder,
            path: path.to_path_buf(),
            partial,
            width,
            height,
            delay: (100.0 / fps).round().clamp(1.0, u16::MAX as f64) as u16,
        })
    }
}

impl FrameSink for GifSink {
    fn push(&mut self, frame: &Image) -> Result<(), VideoError> {
        check_size(self.width, self.height, frame)?;
        // Speed 10 of NeuQuant's 1-30: a fine palette for flat-shaded scenes at a few ms a frame.
        let mut gif_frame =
            gif::Frame::from_rgb_speed(self.width as u16, self.height as u16, &frame.rgb, 10);
        gif_frame.delay = self.delay;
        self.encoder
            .write_frame(&gif_frame)
            .map_err(|e| VideoError::Gif {
                path: self.path.clone(),
                message: e.to_string(),
            })
    }

    fn finish(self: Box<Self>) -> Result<(), VideoError> {
        let Self {
            encoder,
            path,
            partial,
            ..
        } = *self;
        let mut writer = encoder.into_inner().map_err(|e| VideoError::Gif {
            path: path.clone(),
            message: e.to_string(),
        })?;
        writer.flush().map_err(|source| VideoError::Io {
            path: partial.clone(),
            source,
        })?;
        drop(writer);
        std::fs::rename(&partial, &path).map_err(|source| VideoError::Io {
            path: path.clone(),
            source,
        })
    }
}

/// Raw RGB frames into ffmpeg's stdin, H.264 (.mp4) or VP9 (.webm) out.
struct FfmpegSink {
    child: Child,
    stdin: Option<ChildStdin>,
    path: PathBuf,
    width: usize,
    height: usize,
}

impl FfmpegSink {
    fn spawn(path: &Path, width: usize, height: usize, fps: f64) -> Result<Self, VideoError> {
        let codec = if path.extension().is_some_and(|e| e == "webm") {
            "libvpx-vp9"
        } else {
            "libx264"
        };
        let mut child = Command::new("ffmpeg")
            .args([
                "-y",
                "-loglevel",
                "error",
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgb24",
            ])
            .args(["-s", &format!("{width}x{height}"), "-r", &format!("{fps}")])
            .args(["-i", "-", "-c:v", codec, "-pix_fmt", "yuv420p"])
            // yuv420p needs even sizes: pad by a pixel rather than refuse odd ones.
            .args(["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2"])
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| VideoError::Ffmpeg {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        let stdin = child.stdin.take();
        Ok(Self {
            child,
            stdin,
            path: path.to_path_buf(),
            width,
            height,
        })
    }

    fn failure(&mut self, what: String) -> VideoError {
        drop(self.stdin.take());
        let stderr = stderr_after_exit(&mut self.child).unwrap_or_else(|e| e.to_string());
        VideoError::Ffmpeg {
            path: self.path.clone(),
            message: format!("{what}: {}", stderr.trim()),
        }
    }
}

/// What ffmpeg said, once it has exited (its input closed first).
fn stderr_after_exit(child: &mut Child) -> std::io::Result<String> {
    let mut text = String::new();
    if let Some(mut stderr) = child.stderr.take() {
        std::io::Read::read_to_string(&mut stderr, &mut text)?;
    }
    child.wait()?;
    Ok(text)
}

impl FrameSink for FfmpegSink {
    fn push(&mut self, frame: &Image) -> Result<(), VideoError> {
        check_size(self.width, self.height, frame)?;
        let written = match self.stdin.as_mut() {
            Some(stdin) => stdin.write_all(&frame.rgb),
            None => Err(std::io::Error::other("ffmpeg's input is closed")),
        };
        written.map_err(|e| self.failure(e.to_string()))
    }

    fn finish(mut self: Box<Self>) -> Result<(), VideoError> {
        drop(self.stdin.take());
        let status = self.child.wait().map_err(|e| VideoError::Ffmpeg {
            path: self.path.clone(),
            message: e.to_string(),
        })?;
        if status.success() {
            Ok(())
        } else {
            Err(self.failure(format!("exit status {status}")))
        }
    }
}
