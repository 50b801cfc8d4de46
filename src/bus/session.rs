//! Opening a zenoh session the way every hobble process does: the settings of deploy/zenoh.json5
//! (peer mode, multicast scouting off, gossip on), with this process's listen and connect
//! endpoints from the command line.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use serde::{Deserialize, Serialize};

use super::access::{self, Role};

/// deploy/zenoh.json5, compiled in: the default when no file is given.
pub const DEFAULT_ZENOH_CONFIG: &str = include_str!("../../deploy/zenoh.json5");

/// Where a process meets the bus.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BusConfig {
    /// A zenoh json5 config file; `None`: deploy/zenoh.json5 as compiled in.
    pub zenoh_config: Option<PathBuf>,
    /// Endpoints to listen on (replace the file's), e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to (replace the file's). This process's own listen endpoints are
    /// dropped from the list, so one list can serve every service.
    pub connect: Vec<String>,
    /// The credentials file (`user:password` lines, mode 0600; `deploy/setup` writes
    /// `deploy/credentials`): when set, the session authenticates as `role` and enforces the
    /// role ACL (`bus::access`). Unset: no authentication, anyone who reaches the endpoint may do
    /// anything (the default for tests and single-user experiments).
    pub credentials: Option<PathBuf>,
    /// The role this process authenticates as; each command sets its own (`--role` replaces it).
    /// Not a file key: one services file serves every role.
    #[serde(skip)]
    pub role: Option<Role>,
}

impl BusConfig {
    pub fn zenoh_config(&self) -> Result<zenoh::Config> {
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| anyhow!("{e}"))
                .with_context(|| format!("reading zenoh config {}", path.display()))?,
            None => zenoh::Config::from_json5(DEFAULT_ZENOH_CONFIG)
                .map_err(|e| anyhow!("built-in zenoh config: {e}"))?,
        };
        let file_list = |key: &str| -> Result<Vec<String>> {
            let json = config
                .get_json(key)
                .map_err(|e| anyhow!("zenoh config `{key}`: {e}"))?;
            serde_json::from_str(&json)
                .with_context(|| format!("zenoh config `{key}` is not a list of endpoints"))
        };
        let listen = if self.listen.is_empty() {
            file_list("listen/endpoints")?
        } else {
            self.listen.clone()
        };
        let connect = if self.connect.is_empty() {
            file_list("connect/endpoints")?
        } else {
            self.connect.clone()
        };
        let connect: Vec<String> = connect
            .into_iter()
            .filter(|e| !listen.contains(e))
            .collect();
        for (key, list) in [
            ("listen/endpoints", &listen),
            ("connect/endpoints", &connect),
        ] {
            config
                .insert_json5(
                    key,
                    &serde_json::to_string(list).expect("strings serialise"),
                )
                .map_err(|e| anyhow!("zenoh config `{key}` = {list:?}: {e}"))?;
        }
        if let Some(path) = &self.credentials {
            let role = self.role.ok_or_else(|| {
                anyhow!(
                    "credentials {} given but no role to authenticate as",
                    path.display()
                )
            })?;
            access::apply(&mut config, &access::load_credentials(path, role)?)?;
        }
        Ok(config)
    }

    pub async fn open(&self) -> Result<zenoh::Session> {
        let config = self.zenoh_config()?;
        zenoh::open(config)
            .await
            .map_err(|e| anyhow!("opening the zenoh session: {e}"))
    }
}

/// Waits until the session is connected to at least one peer or router. `zenoh::open` succeeds
/// without any, so a tool that must reach a service checks this first.
pub async fn wait_for_peers(session: &zenoh::Session, timeout: Duration) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        let info = session.info();
        let peers = info.peers_zid().await.count() + info.routers_zid().await.count();
        if peers > 0 {
            return true;
        }
        if Instant::now() >= deadline {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
