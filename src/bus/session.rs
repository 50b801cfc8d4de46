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
    /// Endpoints to connect to (replace the file's). One list can serve every service: this
    /// process's own listen endpoints are dropped from it, and so are the endpoints on the host of
    /// one of them at a higher port, whose process dials this one ([`dialled_endpoints`]).
    pub connect: Vec<String>,
    /// The credentials file (`user:password` lines, mode 0600; `deploy/setup` writes
    /// `deploy/credentials`): when set, the session authenticates as `role` and enforces the
    /// role ACL (`bus::access`). Unset: no authentication, anyone who reaches the endpoint may do
    /// anything (the default for tests and single-user experiments).
    pub credentials: Option<PathBuf>,
    /// A folder of TLS files as `deploy/make-tls` writes them (ca.pem, node.pem, node.key):
    /// `tls/HOST:PORT` endpoints then run mutual TLS with them: this node presents node.pem when
    /// it listens and when it connects, and accepts only peers whose certificate ca.pem signed.
    /// Unset: a `tls/` endpoint has no certificate to offer and cannot be used. TLS encrypts and
    /// authenticates the link; `credentials` and the role ACL still decide what a peer may do.
    pub tls: Option<PathBuf>,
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
        let connect = dialled_endpoints(&listen, connect);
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
        if self.zenoh_config.is_none() && !listen.is_empty() {
            // A process that listens dials only its list: had it also dialled a peer it learned
            // of by gossip, it would race that peer's dial of it, and under authentication the
            // loser's connector is refused and retries for good (see `dialled_endpoints`).
            // Processes that only connect (monitors, probes) still find peers by gossip.
            config
                .insert_json5("scouting/gossip/autoconnect", "[]")
                .map_err(|e| anyhow!("zenoh config `scouting/gossip/autoconnect`: {e}"))?;
        }
        if let Some(dir) = &self.tls {
            apply_tls(&mut config, dir)?;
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

/// The endpoints of `connect` this process dials itself, given where it listens: not its own,
/// and not those on the host (and scheme) of one of its listen endpoints at a higher port. So of
/// two peers that each list the other, only the one on the higher port dials, and every pair of
/// peers has one transport, opened by one side. With both sides dialling, the second dial
/// meets a transport already open the other way; under usrpwd authentication zenoh refuses it
/// ("Received a close message (reason INVALID) in response to an OpenSyn"), and the connector
/// retried and logged that error every few seconds for as long as the services ran (150 lines
/// per service in 10 minutes of `deploy/run`). The side that dialled also re-dials when the
/// other restarts, which a refused connector does not do.
pub fn dialled_endpoints(listen: &[String], connect: Vec<String>) -> Vec<String> {
    let listening: Vec<(&str, &str, u16)> =
        listen.iter().filter_map(|e| endpoint_parts(e)).collect();
    connect
        .into_iter()
        .filter(|endpoint| !listen.contains(endpoint))
        .filter(|endpoint| {
            let Some((scheme, host, port)) = endpoint_parts(endpoint) else {
                return true;
            };
            !listening
                .iter()
                .any(|&(s, h, own)| s == scheme && h == host && port > own)
        })
        .collect()
}

/// `(scheme, host, port)` of `tcp/127.0.0.1:7447` (or `tls/[::1]:7447?...`); `None` when the
/// endpoint has no numeric port.
fn endpoint_parts(endpoint: &str) -> Option<(&str, &str, u16)> {
    let address = endpoint.split(['?', '#']).next()?;
    let (scheme, rest) = address.split_once('/')?;
    let (host, port) = rest.rsplit_once(':')?;
    Some((scheme, host, port.parse().ok()?))
}

/// The TLS files of `dir` (`deploy/make-tls`), each checked to exist, as zenoh's
/// `transport/link/tls` settings with mutual TLS on.
fn apply_tls(config: &mut zenoh::Config, dir: &std::path::Path) -> Result<()> {
    let file = |name: &str| -> Result<String> {
        let path = dir.join(name);
        if !path.is_file() {
            anyhow::bail!(
                "TLS folder {}: {name} is missing (deploy/make-tls {} writes it)",
                dir.display(),
                dir.display()
            );
        }
        path.to_str()
            .map(str::to_owned)
            .ok_or_else(|| anyhow!("TLS file {} is not valid UTF-8", path.display()))
    };
    let (ca, certificate, key) = (file("ca.pem")?, file("node.pem")?, file("node.key")?);
    for (key_name, value) in [
        ("root_ca_certificate", &ca),
        ("listen_certificate", &certificate),
        ("listen_private_key", &key),
        ("connect_certificate", &certificate),
        ("connect_private_key", &key),
    ] {
        let full = format!("transport/link/tls/{key_name}");
        config
            .insert_json5(
                &full,
                &serde_json::to_string(value).expect("strings serialise"),
            )
            .map_err(|e| anyhow!("zenoh config `{full}`: {e}"))?;
    }
    config
        .insert_json5("transport/link/tls/enable_mtls", "true")
        .map_err(|e| anyhow!("zenoh config `transport/link/tls/enable_mtls`: {e}"))?;
    Ok(())
}

/// `n` distinct free loopback TCP ports, found by binding port 0 (all held at once, so no two are
/// the same), for processes and tests that must choose their listen endpoints.
pub fn free_loopback_ports(n: usize) -> Result<Vec<u16>> {
    let listeners = (0..n)
        .map(|_| std::net::TcpListener::bind("127.0.0.1:0"))
        .collect::<std::io::Result<Vec<_>>>()
        .context("finding free loopback ports")?;
    listeners
        .iter()
        .map(|l| Ok(l.local_addr()?.port()))
        .collect()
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;
    use std::sync::{Arc, Mutex};

    fn endpoints(list: &[&str]) -> Vec<String> {
        list.iter().map(|e| e.to_string()).collect()
    }

    #[test]
    fn of_two_peers_that_list_each_other_only_the_higher_port_dials() {
        let deploy = endpoints(&[
            "tcp/127.0.0.1:7447",
            "tcp/127.0.0.1:7448",
            "tcp/127.0.0.1:7449",
        ]);
        let dialled = |listen: &str| dialled_endpoints(&endpoints(&[listen]), deploy.clone());
        // deploy/up's three: the model-server only listens, the sim dials it, the planner both.
        assert!(dialled("tcp/127.0.0.1:7447").is_empty());
        assert_eq!(dialled("tcp/127.0.0.1:7448"), deploy[..1]);
        assert_eq!(dialled("tcp/127.0.0.1:7449"), deploy[..2]);
        // A second robot's sim on 7450 dials all three; a process that only connects, too.
        assert_eq!(dialled("tcp/127.0.0.1:7450"), deploy);
        assert_eq!(dialled_endpoints(&[], deploy.clone()), deploy);
        // Another host or scheme is never the other side of a pair: kept (a router elsewhere).
        assert_eq!(
            dialled_endpoints(
                &endpoints(&["tcp/0.0.0.0:7440"]),
                endpoints(&["tcp/router.lan:7447", "tls/127.0.0.1:7447"])
            ),
            endpoints(&["tcp/router.lan:7447", "tls/127.0.0.1:7447"])
        );
        // Metadata after the address, IPv6 and an endpoint without a port.
        assert_eq!(
            dialled_endpoints(
                &endpoints(&["tcp/[::1]:7448"]),
                endpoints(&[
                    "tcp/[::1]:7449?iface=lo",
                    "tcp/[::1]:7447",
                    "unixsock-stream//tmp/bus"
                ])
            ),
            endpoints(&["tcp/[::1]:7447", "unixsock-stream//tmp/bus"])
        );
    }

    fn make_tls(dir: &Path) {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/make-tls");
        let status = std::process::Command::new(script)
            .arg(dir)
            .stderr(std::process::Stdio::null())
            .status()
            .expect("running deploy/make-tls (needs bash and openssl)");
        assert!(status.success(), "deploy/make-tls failed");
    }

    /// Mutual TLS on loopback with certificates from deploy/make-tls: a peer with a certificate
    /// from the same CA connects and its data arrives; a peer with another CA's certificate, one
    /// with no TLS files, and a plain TCP peer on the TLS port do not connect.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn only_peers_signed_by_the_bus_ca_connect_over_tls() {
        let ours = tempfile::tempdir().unwrap();
        let foreign = tempfile::tempdir().unwrap();
        make_tls(ours.path());
        make_tls(foreign.path());
        let port = free_loopback_ports(1).unwrap()[0];
        let endpoint = format!("tls/127.0.0.1:{port}");
        let listener = BusConfig {
            listen: vec![endpoint.clone()],
            connect: Vec::new(),
            tls: Some(ours.path().to_path_buf()),
            ..BusConfig::default()
        }
        .open()
        .await
        .unwrap();
        let received: Arc<Mutex<Vec<String>>> = Arc::default();
        let sink = received.clone();
        let _subscriber = listener
            .declare_subscriber("hobble/tls-test")
            .callback(move |sample| {
                let text = String::from_utf8_lossy(&sample.payload().to_bytes()).to_string();
                sink.lock().unwrap().push(text);
            })
            .await
            .unwrap();
        let peer = |tls: Option<&Path>, endpoint: &str| BusConfig {
            connect: vec![endpoint.to_string()],
            tls: tls.map(Path::to_path_buf),
            ..BusConfig::default()
        };

        let stranger = peer(Some(foreign.path()), &endpoint).open().await.unwrap();
        assert!(!wait_for_peers(&stranger, Duration::from_secs(2)).await);
        let bare = peer(None, &endpoint).open().await.unwrap();
        assert!(!wait_for_peers(&bare, Duration::from_secs(1)).await);
        let plain = peer(None, &format!("tcp/127.0.0.1:{port}"))
            .open()
            .await
            .unwrap();
        assert!(!wait_for_peers(&plain, Duration::from_secs(1)).await);
        for session in [&stranger, &bare, &plain] {
            session.put("hobble/tls-test", "intruder").await.unwrap();
        }

        let friend = peer(Some(ours.path()), &endpoint).open().await.unwrap();
        assert!(wait_for_peers(&friend, Duration::from_secs(5)).await);
        let deadline = Instant::now() + Duration::from_secs(5);
        while received.lock().unwrap().is_empty() && Instant::now() < deadline {
            friend.put("hobble/tls-test", "hello").await.unwrap();
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let received = received.lock().unwrap().clone();
        assert!(received.iter().any(|m| m == "hello"), "{received:?}");
        assert!(!received.iter().any(|m| m == "intruder"), "{received:?}");
    }

    #[test]
    fn a_tls_folder_without_its_files_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let error = BusConfig {
            tls: Some(dir.path().to_path_buf()),
            ..BusConfig::default()
        }
        .zenoh_config()
        .unwrap_err();
        assert!(error.to_string().contains("ca.pem is missing"), "{error}");
    }
}
