//! Sensor files (TOML): parsing and physical validation, each failure one line naming file and key.

use super::Sensor;
use std::path::Path;
use thiserror::Error;

/// Why a sensor file was rejected.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: cannot read: {error}")]
    Io { file: String, error: std::io::Error },
    /// TOML syntax error, unknown key, missing key or wrong type.
    #[error("{file}:{line}: {message}")]
    Parse { file: String, line: usize, message: String },
    /// A value outside its physical range.
    #[error("{file}: key `{key}`: {message}")]
    Invalid { file: String, key: String, message: String },
    /// A bare preset name that is also a file in the working directory.
    #[error(
        "{name}: both the sensor preset `{name}` and a file in the working directory; write ./{name} for the file"
    )]
    Ambiguous { name: String },
}

/// Read and validate a sensor file, or take a preset by its bare name (`ss411`, `ss256`: see
/// [`Sensor::preset`]). A bare preset name that is also a file in the working directory is
/// refused, not guessed; `./ss256` always names the file.
pub fn load_sensor(path: &Path) -> Result<Sensor, ConfigError> {
    if let Some(name) = path.to_str().filter(|_| path.components().count() == 1) {
        if let Some(sensor) = Sensor::preset(name) {
            if path.exists() {
                return Err(ConfigError::Ambiguous { name: name.to_string() });
            }
            return Ok(sensor);
        }
    }
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io { file: file.clone(), error: source })?;
    parse_sensor(&text, &file)
}

/// Parse and validate sensor TOML text; `file` names it in errors.
pub fn parse_sensor(text: &str, file: &str) -> Result<Sensor, ConfigError> {
    let sensor: Sensor = toml::from_str(text).map_err(|e| {
        let line = e.span().map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1).unwrap_or(0);
        ConfigError::Parse { file: file.to_string(), line, message: one_line(e.message()) }
    })?;
    validate(&sensor).map_err(|(key, message)| ConfigError::Invalid { file: file.to_string(), key, message })?;
    Ok(sensor)
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

type Check = Result<(), (String, String)>;

fn require(ok: bool, key: &str, value: f64, rule: &str) -> Check {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err((key.to_string(), format!("{value} is not physical: must be {rule}")))
    }
}

/// Most pixels a sensor may have: far beyond any linear array of the class (the SS-411 has 256),
/// small enough that a frame and its per-pixel tables never strain memory.
pub const MAX_PIXELS: u32 = 65_536;

/// Physical ranges of every parameter, wide enough for any sensor of the SS-256/SS-411 class and
/// narrow enough that a unit slip (mm written as m, µm as mm: a factor of 1000) is caught rather
/// than rendered. Returns (key, reason) of the first violation; the reason carries the unit.
pub fn validate(s: &Sensor) -> Check {
    use std::f64::consts::{FRAC_PI_2, PI};
    require(s.phi.abs() <= PI, "phi", s.phi, "finite, in [-pi, pi] rad")?;
    require(s.psi > 0.0 && s.psi < FRAC_PI_2, "psi", s.psi, "in (0, pi/2) rad")?;
    require(s.rho_x.abs() < 0.1, "rho_x", s.rho_x, "finite, |rho_x| < 0.1 m")?;
    require(s.rho_y.abs() < 0.1, "rho_y", s.rho_y, "finite, |rho_y| < 0.1 m")?;
    require(s.h >= 1e-4 && s.h <= 5e-2, "h", s.h, "in [1e-4, 5e-2] m (0.1 to 50 mm of glass)")?;
    require(s.d_x >= 1e-5 && s.d_x <= 5e-2, "d_x", s.d_x, "in [1e-5, 5e-2] m")?;
    require(s.d_y >= 1e-5 && s.d_y <= 5e-2, "d_y", s.d_y, "in [1e-5, 5e-2] m")?;
    require(s.n_glass >= 1.0 && s.n_glass < 5.0, "n_glass", s.n_glass, "in [1, 5)")?;
    require(
        s.pixel_pitch >= 1e-6 && s.pixel_pitch <= 1e-3,
        "pixel_pitch",
        s.pixel_pitch,
        "in [1e-6, 1e-3] m (1 um to 1 mm)",
    )?;
    if s.pixels < 2 || s.pixels % 2 != 0 || s.pixels > MAX_PIXELS {
        return Err((
            "pixels".into(),
            format!("{} is not physical: must be an even count in 2..={MAX_PIXELS} (two chips)", s.pixels),
        ));
    }
    let g = s.gap_long / s.pixel_pitch;
    require(g > -1.0 && g < s.pixels as f64, "gap_long", s.gap_long, "finite, > -pixel_pitch")?;
    let gt = s.gap_trans / s.pixel_pitch;
    require(gt.abs() < s.pixels as f64, "gap_trans", s.gap_trans, "finite, |gap_trans| < array length")?;
    let f = &s.field;
    require(
        f.fov_half_angle_deg > 0.0 && f.fov_half_angle_deg < 90.0,
        "field.fov_half_angle_deg",
        f.fov_half_angle_deg,
        "in (0, 90) deg",
    )?;
    require(f.overlap_px >= 0.0, "field.overlap_px", f.overlap_px, ">= 0 px")?;
    require(s.slits.width > 0.0, "slits.width", s.slits.width, "> 0 m")?;
    require(s.slits.width < 2.0 * s.d_y.min(s.d_x), "slits.width", s.slits.width, "narrower than the slit spacing")?;
    require(s.slits.length > 0.0 && s.slits.length <= 1.0, "slits.length", s.slits.length, "in (0, 1] m")?;
    if s.slits.diffraction != "none" && s.slits.diffraction != "fresnel" {
        return Err((
            "slits.diffraction".into(),
            format!("'{}' is not one of \"none\", \"fresnel\"", s.slits.diffraction),
        ));
    }
    let p = &s.pixel;
    require(
        p.active_length > 0.0 && p.active_length <= s.pixel_pitch,
        "pixel.active_length",
        p.active_length,
        "in (0, pixel_pitch]",
    )?;
    require(
        p.active_height > 0.0 && p.active_height <= 1e-2,
        "pixel.active_height",
        p.active_height,
        "in (0, 1e-2] m",
    )?;
    for (k, v) in [("boresight.rx", s.boresight.rx), ("boresight.ry", s.boresight.ry), ("boresight.rz", s.boresight.rz)]
    {
        require(v.abs() <= PI, k, v, "finite, in [-pi, pi] rad")?;
    }
    crate::mounting::validate(&s.mounting)?;
    super::detector::validate(&s.source, &s.detector)
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWELVE: &str = "phi = 0.0\npsi = 0.7853981633974483\nrho_x = -5.7e-3\nrho_y = -5.7e-3\nh = 4.0e-3\n\
        d_x = 7.5e-4\nd_y = 2.5e-4\nn_glass = 1.51\npixel_pitch = 63.5e-6\npixels = 256\ngap_long = 0.0\ngap_trans = 0.0\n";

    #[test]
    fn twelve_keys_make_a_complete_sensor() {
        let s = parse_sensor(TWELVE, "t.toml").unwrap();
        assert_eq!(s.field.fov_half_angle_deg, 70.0);
        assert_eq!(s.chip_pixels(), 128);
    }

    #[test]
    fn embedded_default_parses() {
        let s = Sensor::ss411();
        assert_eq!(s.pixels, 256);
        assert_eq!(s.n_glass, 1.51);
    }

    fn err(text: &str) -> String {
        let e = parse_sensor(text, "bad.toml").unwrap_err().to_string();
        assert!(!e.contains('\n'), "multi-line error: {e}");
        assert!(e.starts_with("bad.toml"), "error does not name the file: {e}");
        e
    }

    #[test]
    fn missing_key_is_named() {
        let e = err(&TWELVE.replace("h = 4.0e-3\n", ""));
        assert!(e.contains("missing field `h`"), "{e}");
    }

    #[test]
    fn unknown_key_is_named_with_line() {
        let e = err(&format!("{TWELVE}hh = 1.0\n"));
        assert!(e.contains("unknown field `hh`") && e.contains(":13:"), "{e}");
        let e = err(&format!("{TWELVE}[slits]\nwidht = 1e-4\n"));
        assert!(e.contains("unknown field `widht`"), "{e}");
    }

    #[test]
    fn non_physical_values_are_named() {
        for (from, to, key) in [
            ("h = 4.0e-3", "h = 0.0", "`h`"),
            ("h = 4.0e-3", "h = -1e-3", "`h`"),
            ("n_glass = 1.51", "n_glass = 0.9", "`n_glass`"),
            ("pixel_pitch = 63.5e-6", "pixel_pitch = 0.0", "`pixel_pitch`"),
            ("psi = 0.7853981633974483", "psi = 1.6", "`psi`"),
            ("psi = 0.7853981633974483", "psi = 0.0", "`psi`"),
            ("psi = 0.7853981633974483", "psi = -0.5", "`psi`"),
            ("pixels = 256", "pixels = 255", "`pixels`"),
            ("d_x = 7.5e-4", "d_x = nan", "`d_x`"),
            ("rho_x = -5.7e-3", "rho_x = inf", "`rho_x`"),
            // Unit slips: mm written as m would be 4 um of glass; 1e-300 is no glass at all.
            ("h = 4.0e-3", "h = 4.0e-6", "`h`"),
            ("h = 4.0e-3", "h = 1e-300", "`h`"),
            ("h = 4.0e-3", "h = 4.0", "`h`"),
            ("pixel_pitch = 63.5e-6", "pixel_pitch = 63.5e-9", "`pixel_pitch`"),
            ("pixels = 256", "pixels = 1000000000", "`pixels`"),
        ] {
            let e = err(&TWELVE.replace(from, to));
            assert!(e.contains(key), "{to}: {e}");
        }
    }

    #[test]
    fn every_section_float_is_checked() {
        for (section, bad, key) in [
            ("[boresight]\nrx = nan\n", "boresight.rx", "rad"),
            ("[boresight]\nry = 1e300\n", "boresight.ry", "rad"),
            ("[boresight]\nrz = inf\n", "boresight.rz", "rad"),
            ("[detector]\nedge_response = 1e300\n", "detector.edge_response", ""),
            ("[detector]\nsignal_e = 1e300\n", "detector.signal_e", ""),
            ("[source]\nrings = 4294967295\nsectors = 4294967295\n", "source.rings", ""),
        ] {
            let e = err(&format!("{TWELVE}{section}"));
            assert!(e.contains(bad) && e.contains(key), "{section}: {e}");
        }
    }

    #[test]
    fn wrong_type_is_an_error() {
        let e = err(&TWELVE.replace("h = 4.0e-3", "h = \"four\""));
        assert!(e.contains(":5:"), "{e}");
    }
}
