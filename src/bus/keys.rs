//! Key expressions. Per robot:
//! `hobble/<robot>/{state,action,damage,fault,reward,transition,damage_estimate,spec}`;
//! shared: `hobble/model/update`, `hobble/model/latest`; per service instance:
//! `hobble/service/<instance>/stats` and the liveliness token `hobble/service/<instance>/alive`.

/// Segments that cannot be robot ids because shared keys use them.
const RESERVED: [&str; 2] = ["model", "service"];

pub const ALL_STATES: &str = "hobble/*/state";
pub const ALL_ACTIONS: &str = "hobble/*/action";
pub const ALL_DAMAGE: &str = "hobble/*/damage";
pub const ALL_TRANSITIONS: &str = "hobble/*/transition";
pub const ALL_DAMAGE_ESTIMATES: &str = "hobble/*/damage_estimate";
pub const MODEL_UPDATE: &str = "hobble/model/update";
pub const MODEL_LATEST: &str = "hobble/model/latest";
pub const ALL_STATS: &str = "hobble/service/*/stats";
pub const ALL_ALIVE: &str = "hobble/service/*/alive";

pub fn state(robot: &str) -> String {
    format!("hobble/{robot}/state")
}
pub fn action(robot: &str) -> String {
    format!("hobble/{robot}/action")
}
pub fn damage(robot: &str) -> String {
    format!("hobble/{robot}/damage")
}
pub fn fault(robot: &str) -> String {
    format!("hobble/{robot}/fault")
}
pub fn reward(robot: &str) -> String {
    format!("hobble/{robot}/reward")
}
pub fn transition(robot: &str) -> String {
    format!("hobble/{robot}/transition")
}
pub fn spec(robot: &str) -> String {
    format!("hobble/{robot}/spec")
}
pub fn damage_estimate(robot: &str) -> String {
    format!("hobble/{robot}/damage_estimate")
}
pub fn stats(instance: &str) -> String {
    format!("hobble/service/{instance}/stats")
}
pub fn alive(instance: &str) -> String {
    format!("hobble/service/{instance}/alive")
}

/// The protobuf message (`hobble.v1.*`) that travels on `key`, for recorders and replayers;
/// None for keys that carry none of hobble's (queryables' replies, liveliness tokens, others).
pub fn message_type(key: &str) -> Option<&'static str> {
    let parts: Vec<&str> = key.split('/').collect();
    match parts.as_slice() {
        ["hobble", "model", "update"] => Some("hobble.v1.ModelUpdate"),
        ["hobble", "service", instance, "stats"] if validate_name("", instance).is_ok() => {
            Some("hobble.v1.ServiceStats")
        }
        ["hobble", robot, kind] if validate_name("", robot).is_ok() => match *kind {
            "state" => Some("hobble.v1.State"),
            "action" => Some("hobble.v1.Action"),
            "transition" => Some("hobble.v1.Transition"),
            "damage" => Some("hobble.v1.DamageEvent"),
            "damage_estimate" => Some("hobble.v1.DamageEstimate"),
            "fault" => Some("hobble.v1.FaultCommand"),
            "reward" => Some("hobble.v1.RewardSpec"),
            _ => None,
        },
        _ => None,
    }
}

/// The `<robot>` (or `<instance>`) segment of a per-robot (per-service) key.
pub fn robot_of(key: &str) -> Option<&str> {
    let mut parts = key.split('/');
    match (parts.next(), parts.next()) {
        (Some("hobble"), Some("service")) => parts.next(),
        (Some("hobble"), Some(robot)) => Some(robot),
        _ => None,
    }
}

/// Robot ids and instance names become key segments: ASCII letters, digits, `-` and `_` only.
pub fn validate_name(what: &str, name: &str) -> Result<(), String> {
    if name.is_empty() || name.len() > 64 {
        return Err(format!("{what} must have 1 to 64 characters"));
    }
    if !name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(format!(
            "{what} `{name}` may contain only ASCII letters, digits, `-` and `_`"
        ));
    }
    if RESERVED.contains(&name) {
        return Err(format!(
            "{what} `{name}` is reserved (it names shared keys)"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_segments() {
        assert_eq!(robot_of(&state("r0")), Some("r0"));
        assert_eq!(robot_of(&stats("planner-r0")), Some("planner-r0"));
        assert_eq!(robot_of("other/r0/state"), None);
        assert!(validate_name("robot id", "r0").is_ok());
        assert!(validate_name("robot id", "r/0").is_err());
        assert!(validate_name("robot id", "*").is_err());
        assert!(validate_name("robot id", "").is_err());
        assert!(validate_name("robot id", "model").is_err());
    }
}
