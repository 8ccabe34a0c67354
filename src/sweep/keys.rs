//! Sensor keys by their dotted path in the sensor file (`h`, `slits.width`,
//! `detector.read_noise_e`): read, set and validate through the file's own serde form, so every
//! numeric key of [`Sensor`] can be varied without a list to keep in step.

use crate::sensor::Sensor;
use serde::Serialize;
use serde_json::Value;

/// How a key's values are written in the sensor file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum KeyKind {
    Float,
    Integer,
}

fn tree(sensor: &Sensor) -> Value {
    serde_json::to_value(sensor).unwrap_or(Value::Null)
}

fn node<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    key.split('.').try_fold(v, |v, part| v.as_object()?.get(part))
}

/// Every numeric key of `sensor` by its dotted path (for error messages and docs).
pub fn numeric_keys(sensor: &Sensor) -> Vec<String> {
    fn walk(v: &Value, prefix: &str, out: &mut Vec<String>) {
        if let Some(m) = v.as_object() {
            for (k, c) in m {
                let p = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                if c.is_number() {
                    out.push(p);
                } else {
                    walk(c, &p, out);
                }
            }
        }
    }
    let mut out = Vec::new();
    walk(&tree(sensor), "", &mut out);
    out
}

/// The kind and the value of `key` in `sensor`, or why it cannot be varied.
pub fn lookup(sensor: &Sensor, key: &str) -> Result<(KeyKind, f64), String> {
    let t = tree(sensor);
    match node(&t, key) {
        None => Err(format!(
            "not a sensor key (numeric keys: {})",
            numeric_keys(sensor).iter().take(60).cloned().collect::<Vec<_>>().join(", ")
        )),
        Some(Value::Number(n)) if n.is_f64() => Ok((KeyKind::Float, n.as_f64().unwrap_or(f64::NAN))),
        Some(Value::Number(n)) => Ok((KeyKind::Integer, n.as_f64().unwrap_or(f64::NAN))),
        Some(_) => Err("not a number: sweeps vary numeric keys".into()),
    }
}

/// `sensor` with `key` set to `value`, validated as a sensor file would be: `Err((key, reason))`
/// for a non-physical result (the reason names the violated range and its unit).
pub fn with_value(sensor: &Sensor, key: &str, value: f64) -> Result<Sensor, (String, String)> {
    with_values(sensor, &[(key, value)])
}

/// `sensor` with several keys set at once, then validated once (ranges that couple keys, such as
/// a slit narrower than the slit spacing, are judged on the whole point).
pub fn with_values(sensor: &Sensor, set: &[(&str, f64)]) -> Result<Sensor, (String, String)> {
    let mut t = tree(sensor);
    for &(key, value) in set {
        let bad = |m: &str| (key.to_string(), m.to_string());
        let (parent, leaf) = match key.rsplit_once('.') {
            Some((p, l)) => (Some(p), l),
            None => (None, key),
        };
        let obj = match parent {
            Some(p) => p.split('.').try_fold(&mut t, |v, part| v.as_object_mut()?.get_mut(part)),
            None => Some(&mut t),
        }
        .and_then(|v| v.as_object_mut())
        .ok_or_else(|| bad("not a sensor key"))?;
        let slot = obj.get_mut(leaf).ok_or_else(|| bad("not a sensor key"))?;
        *slot = match slot {
            Value::Number(n) if !n.is_f64() => {
                if value.fract() != 0.0 || value < 0.0 || value > u32::MAX as f64 {
                    return Err(bad(&format!("{value} is not a whole number in 0..=4294967295")));
                }
                Value::from(value as u64)
            }
            Value::Number(_) => serde_json::Number::from_f64(value)
                .map(Value::Number)
                .ok_or_else(|| bad(&format!("{value} is not finite")))?,
            _ => return Err(bad("not a number")),
        };
    }
    let s: Sensor = serde_json::from_value(t).map_err(|e| ("sensor".to_string(), e.to_string()))?;
    crate::sensor::config::validate(&s)?;
    Ok(s)
}

/// Keys that change the frame's layout: frames of a sensor drawn with another value cannot be
/// read with the nominal sensor.
pub fn is_structural(key: &str) -> bool {
    key == "pixels"
}

/// The SI unit of a key as plots and tables label it (`""` for pure numbers).
pub fn unit(key: &str) -> &'static str {
    let leaf = key.rsplit('.').next().unwrap_or(key);
    match leaf {
        "phi" | "psi" | "rx" | "ry" | "rz" | "eta1" | "eta2" => "rad",
        "h" | "d_x" | "d_y" | "rho_x" | "rho_y" | "pixel_pitch" | "gap_long" | "gap_trans" | "width" | "length"
        | "active_length" | "active_height" | "edge_shift" => "m",
        "signal_e" | "read_noise_e" | "dark_e" => "e-",
        "e_per_adu" => "e-/ADU",
        "bias_adu" => "ADU",
        "temperature_k" => "K",
        "pixels" => "px",
        "overlap_px" => "px",
        _ if leaf.ends_with("_deg") => "deg",
        _ => "",
    }
}

/// `key [unit]`, or the key alone for pure numbers.
pub fn label(key: &str) -> String {
    match unit(key) {
        "" => key.to_string(),
        u => format!("{key} [{u}]"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_read_and_set_through_the_file_form() {
        let s = Sensor::ss411();
        assert_eq!(lookup(&s, "h").unwrap(), (KeyKind::Float, 4.0e-3));
        assert_eq!(lookup(&s, "slits.width").unwrap(), (KeyKind::Float, 140e-6));
        assert_eq!(lookup(&s, "pixels").unwrap(), (KeyKind::Integer, 256.0));
        assert_eq!(lookup(&s, "detector.read_noise_e").unwrap().1, 30.0);
        let t = with_value(&s, "source.angular_diameter_deg", 0.6).unwrap();
        assert_eq!(t.source.angular_diameter_deg, 0.6);
        assert_eq!(with_value(&s, "pixels", 128.0).unwrap().pixels, 128);
        assert!(numeric_keys(&s).iter().any(|k| k == "detector.signal_e"));
    }

    #[test]
    fn non_physical_values_are_refused_with_their_key() {
        let s = Sensor::ss411();
        let (k, m) = with_value(&s, "h", 4e-6).unwrap_err();
        assert_eq!(k, "h");
        assert!(m.contains('m'), "{m}");
        assert_eq!(with_value(&s, "slits.width", 1e-3).unwrap_err().0, "slits.width");
        assert!(with_value(&s, "pixels", 2.5).is_err());
        assert!(lookup(&s, "slits.widht").unwrap_err().contains("not a sensor key"));
        assert!(lookup(&s, "slits").unwrap_err().contains("not a number"));
    }

    #[test]
    fn units_label_axes() {
        assert_eq!(label("h"), "h [m]");
        assert_eq!(label("detector.signal_e"), "detector.signal_e [e-]");
        assert_eq!(label("n_glass"), "n_glass");
        assert_eq!(label("source.angular_diameter_deg"), "source.angular_diameter_deg [deg]");
    }
}
