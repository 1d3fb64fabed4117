//! Named settings laid over a config's defaults: `--set name=value` and an experiment's `ppo` and `reward` objects.

use serde::de::DeserializeOwned;
use serde::Serialize;
use std::collections::BTreeMap;

/// Setting name → JSON value, as an experiment's config stores them.
pub type Settings = BTreeMap<String, serde_json::Value>;

/// `base` with each of `settings` laid on by field name; `what` names the config in messages
/// ("PPO"), which name an unknown setting (listing the known ones) or a wrong type.
pub fn lay_settings<T: Serialize + DeserializeOwned>(
    base: &T,
    settings: &Settings,
    what: &str,
) -> Result<T, String> {
    let mut value = serde_json::to_value(base).map_err(|e| e.to_string())?;
    let fields = value
        .as_object_mut()
        .ok_or_else(|| format!("{what} settings serialise to an object"))?;
    for (name, setting) in settings {
        if !fields.contains_key(name) {
            let known: Vec<&str> = fields.keys().map(String::as_str).collect();
            return Err(format!(
                "unknown {what} setting {name:?}; known: {}",
                known.join(", ")
            ));
        }
        fields.insert(name.clone(), setting.clone());
    }
    serde_json::from_value(value)
        .map_err(|e| format!("a {what} setting has a value of the wrong type: {e}"))
}

/// One `name=value` as `--set` takes it: the value parsed as JSON, a bare word as a string.
pub fn parse_setting(pair: &str) -> Result<(String, serde_json::Value), String> {
    let (name, raw) = pair
        .split_once('=')
        .ok_or_else(|| format!("{pair:?} is not name=value"))?;
    let raw = raw.trim();
    let value =
        serde_json::from_str(raw).unwrap_or_else(|_| serde_json::Value::String(raw.to_string()));
    Ok((name.trim().to_string(), value))
}

/// `--set name=value` pairs as [`Settings`].
pub fn parse_settings(pairs: &[String]) -> Result<Settings, String> {
    pairs.iter().map(|p| parse_setting(p)).collect()
}

/// A value in `lo..=hi` (finite), or a message naming the setting.
pub fn check_range(name: &str, x: f64, lo: f64, hi: f64) -> Result<(), String> {
    if x.is_finite() && (lo..=hi).contains(&x) {
        Ok(())
    } else {
        Err(format!("{name} must be {lo}-{hi}; got {x}"))
    }
}

/// A count in `lo..=hi`, or a message naming the setting.
pub fn check_count(name: &str, n: usize, lo: usize, hi: usize) -> Result<(), String> {
    if (lo..=hi).contains(&n) {
        Ok(())
    } else {
        Err(format!("{name} must be {lo}-{hi}; got {n}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_setting_is_name_equals_a_json_value_or_a_bare_word() {
        assert_eq!(
            parse_setting(" gamma = 0.9").unwrap(),
            ("gamma".into(), serde_json::json!(0.9))
        );
        assert_eq!(
            parse_setting("mode=fast").unwrap(),
            ("mode".into(), serde_json::json!("fast"))
        );
        assert!(parse_setting("no-equals-sign").is_err());
    }
}
