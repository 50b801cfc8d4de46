//! The three long-lived processes on the bus (sim, model-server, planner) and the operator tools
//! (fault, reward, monitor). Each service keeps its math in a bus-free core (`SimCore`,
//! `ControlLoop`, `ReplayStore`, ...) that the tests drive directly, and wires it to zenoh here.
//!
//! Shared plumbing: a tokio runtime, the liveliness token, the once-a-second ServiceStats
//! publisher, shutdown on SIGINT / SIGTERM, and [`mailbox::Mailbox`] (newest-value hand-off
//! between the bus tasks and the compute threads).

pub mod client;
pub mod config;
pub mod explore;
pub mod launch;
pub mod mailbox;
pub mod model_server;
pub mod monitor;
pub mod planner;
pub mod record;
pub mod replay_store;
pub mod sim;
#[cfg(feature = "viewer")]
pub mod view;
pub mod walk;

use std::sync::Arc;
use std::time::Duration;

use anyhow::{anyhow, Context, Result};
use prost::Message;

use crate::bus::{keys, ServiceStats, Stamper};

/// A multi-threaded runtime for the bus side of a service: two workers are plenty (the heavy
/// work runs on dedicated threads) and leave the cores to physics and planning.
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the tokio runtime")
}

/// Runs `work` on a named OS thread (physics, planning, training: not on the async runtime). The
/// receiver resolves with its result, also when it panicked. Dropping the receiver does not wait
/// for the thread: a process that stops mid-training exits without finishing the fit.
pub fn spawn_worker(
    name: &str,
    work: impl FnOnce() -> Result<()> + Send + 'static,
) -> Result<tokio::sync::oneshot::Receiver<Result<()>>> {
    let (done, receiver) = tokio::sync::oneshot::channel();
    let thread_name = name.to_string();
    std::thread::Builder::new()
        .name(thread_name.clone())
        .spawn(move || {
            let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(work))
                .unwrap_or_else(|_| Err(anyhow!("the {thread_name} thread panicked")));
            let _ = done.send(result);
        })
        .with_context(|| format!("starting the {name} thread"))?;
    Ok(receiver)
}

/// What a worker's receiver gives: its own result, or an error if it vanished without one.
pub fn worker_result(
    received: Result<Result<()>, tokio::sync::oneshot::error::RecvError>,
    name: &str,
) -> Result<()> {
    received.map_err(|_| anyhow!("the {name} thread ended without a result"))?
}

/// Resolves when the process is asked to stop (SIGINT or SIGTERM).
pub async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    let mut terminate = match signal(SignalKind::terminate()) {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!(error = %e, "cannot listen for SIGTERM; stop with Ctrl-C");
            let _ = tokio::signal::ctrl_c().await;
            return;
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = terminate.recv() => {}
    }
}

/// Declares the instance's liveliness token (held until the returned value drops) and publishes
/// its stats every `period` until the session closes.
pub async fn announce(
    session: &zenoh::Session,
    stats: Arc<ServiceStats>,
    period: Duration,
) -> Result<zenoh::liveliness::LivelinessToken> {
    let instance = stats.instance.clone();
    let token = session
        .liveliness()
        .declare_token(keys::alive(&instance))
        .await
        .map_err(|e| anyhow!("declaring the liveliness token of {instance}: {e}"))?;
    let publisher = session
        .declare_publisher(keys::stats(&instance))
        .await
        .map_err(|e| anyhow!("declaring the stats publisher: {e}"))?;
    tokio::spawn(async move {
        let mut stamper = Stamper::new(instance);
        let mut tick = tokio::time::interval(period);
        loop {
            tick.tick().await;
            let message = stats.snapshot(stamper.header());
            if let Err(e) = publisher.put(message.encode_to_vec()).await {
                tracing::debug!(error = %e, "stats publish failed; the session is closing");
                break;
            }
        }
    });
    Ok(token)
}
