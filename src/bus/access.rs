//! Who may do what on the bus: zenoh user/password authentication plus an access-control list
//! (ACL) keyed on the authenticated user names.
//!
//! Every process authenticates as one role. A node accepts a connection only from a user in the
//! credentials file (zenoh's usrpwd dictionary: one `user:password` per line, written by
//! `deploy/setup` with mode 0600), and its ACL refuses, on ingress, what the sending role may not
//! do:
//!
//! | key | put / query by |
//! |---|---|
//! | `hobble/*/fault`, `hobble/*/reward` | `operator` only |
//! | `hobble/*/action`, `hobble/*/damage_estimate` | `planner` only |
//! | `hobble/model/update` (put), `hobble/model/latest` (reply) | `model-server` only |
//! | `hobble/*/state`, `hobble/*/transition`, `hobble/*/damage` | `sim` only |
//! | `hobble/*/spec` (reply; anyone may query) | `sim` only |
//! | anything (put, delete, reply) | never `monitor`, which only reads (and may query) |
//!
//! The ACL is enforced by the receiver: a refused message is dropped by the node it reaches, so
//! a sim never sees a fault from a monitor, whichever node the monitor is connected to.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use serde_json::json;

/// The roles of the bus, each a zenoh user name.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Role {
    Sim,
    Planner,
    ModelServer,
    /// Breaks and heals motors, sets rewards (`hobble fault`, `hobble reward`).
    Operator,
    /// Reads everything, writes nothing (`hobble monitor`, `hobble record`, examples/monitor.py).
    Monitor,
}

impl Role {
    pub const ALL: [Role; 5] = [
        Role::Sim,
        Role::Planner,
        Role::ModelServer,
        Role::Operator,
        Role::Monitor,
    ];

    /// The zenoh user name.
    pub fn user(self) -> &'static str {
        match self {
            Role::Sim => "sim",
            Role::Planner => "planner",
            Role::ModelServer => "model-server",
            Role::Operator => "operator",
            Role::Monitor => "monitor",
        }
    }
}

/// This process's user and password, and the dictionary it checks its peers against.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Credentials {
    pub role: Role,
    pub password: String,
    pub dictionary: PathBuf,
}

/// Reads `role`'s password from the credentials file. The file must not be readable by group or
/// others (as `deploy/setup` writes it), and every line must be `user:password`.
pub fn load_credentials(path: &Path, role: Role) -> Result<Credentials> {
    let metadata = std::fs::metadata(path)
        .with_context(|| format!("reading the credentials file {}", path.display()))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = metadata.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            bail!(
                "the credentials file {} has mode {mode:o}: it must be readable by its owner only (chmod 600)",
                path.display()
            );
        }
    }
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the credentials file {}", path.display()))?;
    let mut password = None;
    for (number, line) in text.lines().enumerate() {
        let line = line.trim_end();
        if line.is_empty() {
            continue;
        }
        let Some((user, secret)) = line.split_once(':') else {
            bail!(
                "{} line {}: expected `user:password`",
                path.display(),
                number + 1
            );
        };
        if secret.is_empty() {
            bail!("{} line {}: empty password", path.display(), number + 1);
        }
        if user == role.user() {
            password = Some(secret.to_string());
        }
    }
    let password = password.ok_or_else(|| {
        anyhow!(
            "{} has no password for user `{}`",
            path.display(),
            role.user()
        )
    })?;
    Ok(Credentials {
        role,
        password,
        dictionary: path.to_path_buf(),
    })
}

/// Turns on authentication as `credentials.role` and the role ACL in `config`.
pub fn apply(config: &mut zenoh::Config, credentials: &Credentials) -> Result<()> {
    let usrpwd = json!({
        "user": credentials.role.user(),
        "password": credentials.password,
        "dictionary_file": credentials.dictionary.display().to_string(),
    });
    config
        .insert_json5("transport/auth/usrpwd", &usrpwd.to_string())
        .map_err(|e| anyhow!("zenoh config `transport/auth/usrpwd`: {e}"))?;
    config
        .insert_json5("access_control", &acl().to_string())
        .map_err(|e| anyhow!("zenoh config `access_control`: {e}"))?;
    Ok(())
}

/// (rule id, key expressions, messages, the roles allowed to send them).
type OwnedKeys = (
    &'static str,
    Vec<&'static str>,
    Vec<&'static str>,
    Vec<Role>,
);

/// The role ACL (module docs): allow by default, deny on ingress what a role may not send.
pub fn acl() -> serde_json::Value {
    let others = |allowed: &[Role]| -> Vec<&'static str> {
        Role::ALL
            .iter()
            .filter(|r| !allowed.contains(r))
            .map(|r| r.user())
            .collect()
    };
    let owned: [OwnedKeys; 6] = [
        (
            "operator-commands",
            vec!["hobble/*/fault", "hobble/*/reward"],
            vec!["put", "delete", "query"],
            vec![Role::Operator],
        ),
        (
            "planner-outputs",
            vec!["hobble/*/action", "hobble/*/damage_estimate"],
            vec!["put", "delete"],
            vec![Role::Planner],
        ),
        (
            "model-updates",
            vec!["hobble/model/update"],
            vec!["put", "delete"],
            vec![Role::ModelServer],
        ),
        (
            "model-latest",
            vec!["hobble/model/latest"],
            vec!["reply"],
            vec![Role::ModelServer],
        ),
        (
            "sim-outputs",
            vec!["hobble/*/state", "hobble/*/transition", "hobble/*/damage"],
            vec!["put", "delete"],
            vec![Role::Sim],
        ),
        (
            "sim-spec",
            vec!["hobble/*/spec"],
            vec!["put", "delete", "reply"],
            vec![Role::Sim],
        ),
    ];
    let mut rules = Vec::new();
    let mut policies = Vec::new();
    for (id, keys, messages, allowed) in &owned {
        rules.push(json!({
            "id": id,
            "key_exprs": keys,
            "messages": messages,
            "flows": ["ingress"],
            "permission": "deny",
        }));
        policies.push(json!({
            "id": id,
            "rules": [id],
            "subjects": others(allowed),
        }));
    }
    rules.push(json!({
        "id": "read-only",
        "key_exprs": ["hobble/**"],
        "messages": ["put", "delete", "reply"],
        "flows": ["ingress"],
        "permission": "deny",
    }));
    policies.push(json!({
        "id": "read-only",
        "rules": ["read-only"],
        "subjects": [Role::Monitor.user()],
    }));
    let subjects: Vec<serde_json::Value> = Role::ALL
        .iter()
        .map(|r| json!({ "id": r.user(), "usernames": [r.user()] }))
        .collect();
    json!({
        "enabled": true,
        "default_permission": "allow",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str, mode: u32) -> PathBuf {
        use std::os::unix::fs::PermissionsExt;
        let path = dir.join("credentials");
        std::fs::write(&path, text).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        path
    }

    #[test]
    fn credentials_are_read_per_role_and_bad_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), "sim:s3cret\nmonitor:look\n", 0o600);
        let sim = load_credentials(&path, Role::Sim).unwrap();
        assert_eq!(sim.password, "s3cret");
        let error = load_credentials(&path, Role::Operator).unwrap_err();
        assert!(error.to_string().contains("`operator`"), "{error}");
        let open = write(dir.path(), "sim:s3cret\n", 0o644);
        let error = load_credentials(&open, Role::Sim).unwrap_err();
        assert!(error.to_string().contains("chmod 600"), "{error}");
        let bad = write(dir.path(), "sim\n", 0o600);
        let error = load_credentials(&bad, Role::Sim).unwrap_err();
        assert!(error.to_string().contains("line 1"), "{error}");
    }

    /// On a real loopback bus: who may connect, and what the sim's node lets through.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn only_known_users_connect_and_each_role_sends_only_its_own_keys() {
        use crate::bus::session::wait_for_peers;
        use crate::bus::BusConfig;
        use std::sync::{Arc, Mutex};
        use std::time::Duration;

        let dir = tempfile::tempdir().unwrap();
        let lines: Vec<String> = Role::ALL
            .iter()
            .map(|r| format!("{}:pw-{}", r.user(), r.user()))
            .collect();
        let path = write(dir.path(), &(lines.join("\n") + "\n"), 0o600);
        let port = crate::bus::session::free_loopback_ports(1).unwrap()[0];
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let node = |role: Option<Role>, credentials: Option<PathBuf>, listen: bool| BusConfig {
            listen: if listen {
                vec![endpoint.clone()]
            } else {
                Vec::new()
            },
            connect: vec![endpoint.clone()],
            credentials,
            role,
            ..BusConfig::default()
        };
        let sim = node(Some(Role::Sim), Some(path.clone()), true)
            .open()
            .await
            .unwrap();
        let received: Arc<Mutex<Vec<(String, String)>>> = Arc::default();
        let sink = received.clone();
        let _subscriber = sim
            .declare_subscriber("hobble/r0/*")
            .callback(move |sample| {
                let payload = String::from_utf8_lossy(&sample.payload().to_bytes()).to_string();
                sink.lock()
                    .unwrap()
                    .push((sample.key_expr().to_string(), payload));
            })
            .await
            .unwrap();
        let _queryable = sim
            .declare_queryable("hobble/r0/fault")
            .callback(|query| {
                let key = query.key_expr().clone();
                tokio::spawn(async move {
                    let _ = query.reply(key, "done").await;
                });
            })
            .await
            .unwrap();

        // No credentials, or a wrong password: the sim's node refuses the connection.
        let anonymous = node(None, None, false).open().await.unwrap();
        assert!(!wait_for_peers(&anonymous, Duration::from_secs(2)).await);
        let other = tempfile::tempdir().unwrap();
        let wrong_file = write(other.path(), "operator:guess\nsim:guess\n", 0o600);
        let impostor = node(Some(Role::Operator), Some(wrong_file), false)
            .open()
            .await
            .unwrap();
        assert!(!wait_for_peers(&impostor, Duration::from_secs(2)).await);

        let mut sessions = std::collections::HashMap::new();
        for role in [Role::Operator, Role::Planner, Role::Monitor] {
            let session = node(Some(role), Some(path.clone()), false)
                .open()
                .await
                .unwrap();
            assert!(
                wait_for_peers(&session, Duration::from_secs(5)).await,
                "{role:?} connects"
            );
            sessions.insert(role.user(), session);
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        for (user, key) in [
            ("monitor", "hobble/r0/fault"),
            ("planner", "hobble/r0/fault"),
            ("operator", "hobble/r0/fault"),
            ("operator", "hobble/r0/action"),
            ("monitor", "hobble/r0/action"),
            ("planner", "hobble/r0/action"),
            ("planner", "hobble/r0/state"),
        ] {
            sessions[user].put(key, user).await.unwrap();
        }
        let mut replies = std::collections::HashMap::new();
        for user in ["monitor", "operator"] {
            let answers = sessions[user]
                .get("hobble/r0/fault")
                .timeout(Duration::from_secs(1))
                .await
                .unwrap();
            let mut count = 0;
            while let Ok(reply) = answers.recv_async().await {
                count += reply.result().is_ok() as usize;
            }
            replies.insert(user, count);
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        let mut got = received.lock().unwrap().clone();
        got.sort();
        assert_eq!(
            got,
            vec![
                ("hobble/r0/action".to_string(), "planner".to_string()),
                ("hobble/r0/fault".to_string(), "operator".to_string()),
            ],
            "only the operator's fault and the planner's action reach the sim"
        );
        assert_eq!(
            replies["operator"], 1,
            "the operator's fault query is answered"
        );
        assert_eq!(
            replies["monitor"], 0,
            "the monitor's fault query never reaches the sim"
        );
    }

    #[test]
    fn the_acl_is_a_valid_zenoh_config() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), "planner:p\n", 0o600);
        let mut config = zenoh::Config::default();
        apply(
            &mut config,
            &load_credentials(&path, Role::Planner).unwrap(),
        )
        .unwrap();
        let acl = config.get_json("access_control").unwrap();
        assert!(acl.contains("operator-commands"), "{acl}");
    }
}
