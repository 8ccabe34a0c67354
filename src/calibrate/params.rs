//! The calibratable parameters: sensor-file key names, the mounting's, and their scales.

use super::CalibrateError;
use crate::mounting::BoresightMounting;
use crate::Sensor;

/// Everything a calibration can move: the sensor (with its lab mounting) and, for sets whose
/// truth is a sun vector, the boresight alignment between truth frame and sensor frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CalState {
    pub sensor: Sensor,
    pub boresight: BoresightMounting,
}

impl CalState {
    /// A state with the sensor's own boresight alignment.
    pub fn new(sensor: Sensor) -> CalState {
        let boresight = sensor.boresight;
        CalState { sensor, boresight }
    }
}

/// One parameter: its name as `--params` takes it, and a typical scale used to condition the
/// search (the solvers work in units of this scale).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamSpec {
    pub name: &'static str,
    pub scale: f64,
    /// Moving it changes the fitted peak positions (pair spacing and chip geometry).
    pub refits_peaks: bool,
}

const fn p(name: &'static str, scale: f64, refits_peaks: bool) -> ParamSpec {
    ParamSpec { name, scale, refits_peaks }
}

/// Every calibratable parameter (sensor file keys first, then mounting and boresight).
pub const PARAMS: &[ParamSpec] = &[
    p("rho_x", 1e-4, false),
    p("rho_y", 1e-4, false),
    p("phi", 1e-3, false),
    p("psi", 1e-3, true),
    p("h", 1e-4, false),
    p("d_x", 1e-5, true),
    p("d_y", 1e-5, true),
    p("n_glass", 1e-2, false),
    p("pixel_pitch", 1e-7, true),
    p("gap_long", 1e-5, true),
    p("gap_trans", 1e-5, true),
    p("mounting.eta1", 1e-3, false),
    p("mounting.eta2", 1e-3, false),
    p("mounting.r1_y", 1e-3, false),
    p("mounting.r1_z", 1e-3, false),
    p("mounting.r2_x", 1e-3, false),
    p("mounting.r2_y", 1e-3, false),
    p("mounting.r2_z", 1e-3, false),
    p("boresight.rx", 1e-3, false),
    p("boresight.ry", 1e-3, false),
    p("boresight.rz", 1e-3, false),
];

/// The unit of a parameter's value and standard error: `m` for lengths, `rad` for angles, `1` for
/// the refractive index and the lab mounting's positions (in units of `r1_x`, eq 2.42).
pub fn unit(name: &str) -> &'static str {
    match name {
        "rho_x" | "rho_y" | "h" | "d_x" | "d_y" | "pixel_pitch" | "gap_long" | "gap_trans" => "m",
        "n_glass" | "mounting.r1_y" | "mounting.r1_z" | "mounting.r2_x" | "mounting.r2_y" | "mounting.r2_z" => "1",
        _ => "rad",
    }
}

/// Short aliases: the mounting's and boresight's keys without their section.
fn canonical(name: &str) -> String {
    match name {
        "eta1" | "eta2" | "r1_y" | "r1_z" | "r2_x" | "r2_y" | "r2_z" => format!("mounting.{name}"),
        "rx" | "ry" | "rz" => format!("boresight.{name}"),
        "tip_tilt" => "mounting.eta1".into(),
        _ => name.to_string(),
    }
}

/// Parse a `--params` list: comma separated names; `r1` and `r2` expand to their free
/// components, `tip_tilt` to eta1,eta2, `mounting` to all lab mounting parameters and
/// `boresight` to rx,ry,rz.
pub fn parse_params(list: &str) -> Result<Vec<ParamSpec>, CalibrateError> {
    let mut out: Vec<ParamSpec> = Vec::new();
    for raw in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let names: Vec<String> = match raw {
            "r1" | "mounting.r1" => vec!["mounting.r1_y".into(), "mounting.r1_z".into()],
            "r2" | "mounting.r2" => ["x", "y", "z"].iter().map(|c| format!("mounting.r2_{c}")).collect(),
            "tip_tilt" => vec!["mounting.eta1".into(), "mounting.eta2".into()],
            "mounting" => {
                PARAMS.iter().filter(|p| p.name.starts_with("mounting.")).map(|p| p.name.to_string()).collect()
            }
            "boresight" => {
                PARAMS.iter().filter(|p| p.name.starts_with("boresight.")).map(|p| p.name.to_string()).collect()
            }
            other => vec![canonical(other)],
        };
        for n in names {
            let Some(spec) = PARAMS.iter().find(|p| p.name == n) else {
                let known: Vec<&str> = PARAMS.iter().map(|p| p.name).collect();
                return Err(CalibrateError::Invalid(format!(
                    "--params: unknown parameter `{raw}` (known: {})",
                    known.join(",")
                )));
            };
            if !out.iter().any(|p| p.name == spec.name) {
                out.push(*spec);
            }
        }
    }
    if out.is_empty() {
        return Err(CalibrateError::Invalid("--params: no parameter named".into()));
    }
    Ok(out)
}

impl CalState {
    /// Current value of a parameter.
    pub fn get(&self, name: &str) -> f64 {
        let s = &self.sensor;
        let m = &s.mounting;
        match name {
            "rho_x" => s.rho_x,
            "rho_y" => s.rho_y,
            "phi" => s.phi,
            "psi" => s.psi,
            "h" => s.h,
            "d_x" => s.d_x,
            "d_y" => s.d_y,
            "n_glass" => s.n_glass,
            "pixel_pitch" => s.pixel_pitch,
            "gap_long" => s.gap_long,
            "gap_trans" => s.gap_trans,
            "mounting.eta1" => m.eta1,
            "mounting.eta2" => m.eta2,
            "mounting.r1_y" => m.r1_y,
            "mounting.r1_z" => m.r1_z,
            "mounting.r2_x" => m.r2[0],
            "mounting.r2_y" => m.r2[1],
            "mounting.r2_z" => m.r2[2],
            "boresight.rx" => self.boresight.rx,
            "boresight.ry" => self.boresight.ry,
            "boresight.rz" => self.boresight.rz,
            _ => f64::NAN,
        }
    }

    /// Set a parameter (names from [`PARAMS`]).
    pub fn set(&mut self, name: &str, v: f64) {
        let s = &mut self.sensor;
        let slot: &mut f64 = match name {
            "rho_x" => &mut s.rho_x,
            "rho_y" => &mut s.rho_y,
            "phi" => &mut s.phi,
            "psi" => &mut s.psi,
            "h" => &mut s.h,
            "d_x" => &mut s.d_x,
            "d_y" => &mut s.d_y,
            "n_glass" => &mut s.n_glass,
            "pixel_pitch" => &mut s.pixel_pitch,
            "gap_long" => &mut s.gap_long,
            "gap_trans" => &mut s.gap_trans,
            "mounting.eta1" => &mut s.mounting.eta1,
            "mounting.eta2" => &mut s.mounting.eta2,
            "mounting.r1_y" => &mut s.mounting.r1_y,
            "mounting.r1_z" => &mut s.mounting.r1_z,
            "mounting.r2_x" => &mut s.mounting.r2[0],
            "mounting.r2_y" => &mut s.mounting.r2[1],
            "mounting.r2_z" => &mut s.mounting.r2[2],
            "boresight.rx" => &mut self.boresight.rx,
            "boresight.ry" => &mut self.boresight.ry,
            "boresight.rz" => &mut self.boresight.rz,
            _ => return,
        };
        *slot = v;
    }

    /// The parameters in scaled units.
    pub fn to_scaled(&self, specs: &[ParamSpec]) -> Vec<f64> {
        specs.iter().map(|p| self.get(p.name) / p.scale).collect()
    }

    /// A copy with the parameters set from scaled units.
    pub fn with_scaled(&self, specs: &[ParamSpec], x: &[f64]) -> CalState {
        let mut s = self.clone();
        for (p, v) in specs.iter().zip(x) {
            s.set(p.name, v * p.scale);
        }
        s
    }

    /// Whether the state is physical (the sensor file's own validation rules).
    pub fn is_valid(&self) -> bool {
        crate::sensor::config::validate(&self.sensor).is_ok()
    }

    /// The sensor with the boresight alignment written into it, ready for a sensor file.
    pub fn to_sensor(&self) -> Sensor {
        let mut s = self.sensor.clone();
        s.boresight = self.boresight;
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_parameter_round_trips_through_get_and_set() {
        let mut s = CalState::new(Sensor::ss411());
        for (i, p) in PARAMS.iter().enumerate() {
            let v = (i as f64 + 1.0) * 1.234e-4;
            s.set(p.name, v);
            assert_eq!(s.get(p.name), v, "{}", p.name);
        }
    }

    #[test]
    fn lists_expand_and_reject_unknown_names() {
        let v = parse_params("rho_x, h,r2,tip_tilt,eta1").unwrap();
        let names: Vec<&str> = v.iter().map(|p| p.name).collect();
        assert_eq!(
            names,
            ["rho_x", "h", "mounting.r2_x", "mounting.r2_y", "mounting.r2_z", "mounting.eta1", "mounting.eta2"]
        );
        let e = parse_params("rho_x,hh").unwrap_err().to_string();
        assert!(e.contains("`hh`"), "{e}");
        let e = parse_params(" , ").unwrap_err();
        assert!(matches!(e, CalibrateError::Invalid(_)), "{e:?}");
        assert_eq!(e.to_string(), "--params: no parameter named");
    }
}
