//! The operator's side: inject a fault and get the sim's reply, change a robot's reward, ask a
//! robot's spec.

use std::time::Duration;

use anyhow::{anyhow, bail, Result};
use prost::Message;

use crate::bus::codec::{fault_command, reward_message, robot_spec_of, FaultChange, RobotShape};
use crate::bus::session::wait_for_peers;
use crate::bus::{decode, keys, proto, BusConfig, Stamper};
use crate::plan::RewardSpec;

async fn connect(bus: &BusConfig, timeout: Duration) -> Result<zenoh::Session> {
    let session = bus.open().await?;
    if !wait_for_peers(&session, timeout).await {
        let hint = if bus.credentials.is_none() {
            "; deploy/up's bus refuses sessions without `--credentials deploy/credentials`"
        } else {
            "; or the credentials are not the bus's"
        };
        bail!(
            "no hobble service reachable on the bus within {timeout:?} (is `deploy/up` running? endpoints: {:?}{hint})",
            bus_endpoints(bus)
        );
    }
    Ok(session)
}

fn bus_endpoints(bus: &BusConfig) -> Vec<String> {
    bus.zenoh_config()
        .ok()
        .and_then(|c| c.get_json("connect/endpoints").ok())
        .and_then(|j| serde_json::from_str::<Vec<String>>(&j).ok())
        .unwrap_or_default()
}

/// Queries `key` (with `payload`) and returns the first reply's bytes; `hint` follows the
/// message when nobody answers in time.
async fn first_reply(
    session: &zenoh::Session,
    key: &str,
    payload: Option<Vec<u8>>,
    timeout: Duration,
    hint: &str,
) -> Result<Vec<u8>> {
    let query = session.get(key).timeout(timeout);
    let replies = match payload {
        Some(bytes) => query.payload(bytes).await,
        None => query.await,
    }
    .map_err(|e| anyhow!("querying {key}: {e}"))?;
    let reply = replies
        .recv_async()
        .await
        .map_err(|_| anyhow!("no sim answered on {key} within {timeout:?}: {hint}"))?;
    let sample = reply.result().map_err(|e| {
        anyhow!(
            "the sim replied with an error: {}",
            String::from_utf8_lossy(&e.payload().to_bytes())
        )
    })?;
    Ok(sample.payload().to_bytes().into_owned())
}

/// Sends a FaultCommand as a query on `hobble/<robot>/fault` and returns the sim's reply.
pub async fn inject_fault(
    bus: &BusConfig,
    robot: &str,
    change: FaultChange,
    timeout: Duration,
) -> Result<proto::FaultReply> {
    keys::validate_name("robot id", robot).map_err(|e| anyhow!(e))?;
    let session = connect(bus, timeout).await?;
    let command = fault_command(Stamper::new("cli-fault").header(), robot, change);
    let key = keys::fault(robot);
    let bytes = first_reply(
        &session,
        &key,
        Some(command.encode_to_vec()),
        timeout,
        &format!("is robot `{robot}` running? (`hobble monitor` lists the robots)"),
    )
    .await?;
    let message: proto::FaultReply =
        decode(&bytes).map_err(|e| anyhow!("the sim's reply does not decode: {e}"))?;
    session.close().await.map_err(|e| anyhow!("{e}"))?;
    Ok(message)
}

/// Puts a RewardSpec on `hobble/<robot>/reward` (the planner logs and counts it).
pub async fn set_reward(
    bus: &BusConfig,
    robot: &str,
    spec: &RewardSpec,
    timeout: Duration,
) -> Result<()> {
    keys::validate_name("robot id", robot).map_err(|e| anyhow!(e))?;
    spec.validate().map_err(|e| anyhow!("reward: {e}"))?;
    let session = connect(bus, timeout).await?;
    let message = reward_message(Stamper::new("cli-reward").header(), robot, spec);
    let key = keys::reward(robot);
    // The planner must have discovered this new peer's publication before the put goes out.
    let alive = session
        .liveliness()
        .get(keys::alive(&format!("planner-{robot}")))
        .timeout(timeout)
        .await
        .map_err(|e| anyhow!("{e}"))?;
    if alive.recv_async().await.is_err() {
        bail!("no planner for robot `{robot}` is alive on the bus");
    }
    session
        .put(&key, message.encode_to_vec())
        .await
        .map_err(|e| anyhow!("publishing on {key}: {e}"))?;
    // Let the sample leave before the session closes.
    tokio::time::sleep(Duration::from_millis(300)).await;
    session.close().await.map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// Asks `hobble/<robot>/spec` on an open session and checks the sim's answer.
pub async fn query_robot_spec(
    session: &zenoh::Session,
    robot: &str,
    timeout: Duration,
) -> Result<RobotShape> {
    let key = keys::spec(robot);
    let bytes = first_reply(session, &key, None, timeout, "is its sim running?").await?;
    let spec: proto::RobotSpec =
        decode(&bytes).map_err(|e| anyhow!("the robot spec on {key} does not decode: {e}"))?;
    let shape = robot_spec_of(&spec).map_err(|e| anyhow!("the robot spec on {key}: {e}"))?;
    if shape.robot_id != robot {
        bail!("{key} answered for robot `{}`", shape.robot_id);
    }
    Ok(shape)
}

/// Connects and asks robot `robot`'s spec.
pub async fn robot_spec(bus: &BusConfig, robot: &str, timeout: Duration) -> Result<RobotShape> {
    keys::validate_name("robot id", robot).map_err(|e| anyhow!(e))?;
    let session = connect(bus, timeout).await?;
    let shape = query_robot_spec(&session, robot, timeout).await;
    session.close().await.map_err(|e| anyhow!("{e}"))?;
    shape
}
