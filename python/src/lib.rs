//! The native module of suncal's Python bindings, `suncal._suncal` (issue 16). The package's
//! `__init__.py` re-exports it and adds the `Dataset` and `CalibrationResult` classes; the
//! documented API, with units, is `suncal/__init__.pyi`.
//!
//! Rules kept throughout: numpy arrays in and out (outputs are handed to numpy without a copy,
//! float32 frames are read in place when C-contiguous), the GIL released during every batch
//! computation, and every library error raised as `ValueError` (bad input) or `RuntimeError`
//! (the GPU) with the one-line message the command line prints after `error: `.

use numpy::ndarray::Array2;
use numpy::{
    AllowTypeChange, IntoPyArray, PyArray2, PyArrayDyn, PyArrayLikeDyn, PyArrayMethods, PyReadonlyArrayDyn,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyAttributeError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use suncal::calibrate::params::{parse_params, CalState, PARAMS};
use suncal::calibrate::{calibration_pass, CalibrateError, Cost, Domain, ErrorStats, PassOptions, SolverKind};
use suncal::dataset::manifest::RenderInfo;
use suncal::dataset::npy::Dtype;
use suncal::dataset::save::{save_dataset as write_dataset, DatasetContents, FrameData};
use suncal::dataset::{Dataset, Truth};
use suncal::engine::{Backend, Choice, Engine};
use suncal::estimate::width_model::{WidthModel, DEFAULT_SIGMA_PX, MAX_SIGMA_PX, MIN_SIGMA_PX};
use suncal::estimate::{estimate_frames, Algorithm, EstimateOptions};
use suncal::mounting::PlatformCommand;
use suncal::render::run::{Renderer, CHUNK};
use suncal::render::RenderOptions;
use suncal::sensor::config::validate;
use suncal::sensor::geometry::unit;
use suncal::sensor::{load_sensor, parse_sensor, ConfigError};
use suncal::Sensor;

// ---------------------------------------------------------------------------------------------
// Errors

/// The command line's rendering of an error: the whole chain on one line.
fn one_line(e: &anyhow::Error) -> String {
    format!("{e:#}").replace('\n', " ")
}

/// A library error about the input: `ValueError` with the CLI's message.
fn value_err(e: impl Into<anyhow::Error>) -> PyErr {
    PyValueError::new_err(one_line(&e.into()))
}

/// A GPU failure: `RuntimeError` with the CLI's message.
fn gpu_err(e: suncal::gpu::GpuError) -> PyErr {
    PyRuntimeError::new_err(one_line(&e.into()))
}

fn bad(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

// ---------------------------------------------------------------------------------------------
// Sensor

/// A sensor: every parameter of a sensor file (SI units, angles in radians), immutable.
#[pyclass(name = "Sensor", module = "suncal", frozen, eq)]
pub struct PySensor {
    sensor: Sensor,
    /// The sensor as a TOML table: what attribute access and `to_dict` read.
    table: toml::Table,
}

impl PartialEq for PySensor {
    fn eq(&self, other: &Self) -> bool {
        self.sensor == other.sensor
    }
}

impl PySensor {
    fn wrap(sensor: Sensor) -> PyResult<PySensor> {
        let table = match toml::Value::try_from(&sensor) {
            Ok(toml::Value::Table(t)) => t,
            Ok(_) => return Err(PyRuntimeError::new_err("sensor did not serialise to a table")),
            Err(e) => return Err(PyRuntimeError::new_err(format!("cannot serialise the sensor: {e}"))),
        };
        Ok(PySensor { sensor, table })
    }
}

/// Deserialise and validate a sensor table; `label` names it in errors, as a file name would.
fn sensor_from_table(table: toml::Table, label: &str) -> PyResult<Sensor> {
    let sensor: Sensor = toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| {
        bad(format!("{label}: {}", e.message().split_whitespace().collect::<Vec<_>>().join(" ")))
    })?;
    validate(&sensor)
        .map_err(|(key, message)| value_err(ConfigError::Invalid { file: label.to_string(), key, message }))?;
    Ok(sensor)
}

/// A Python value as TOML: bool, int, float, str, dicts, lists/tuples, numpy scalars and arrays.
fn py_to_toml(obj: &Bound<'_, PyAny>, key: &str) -> PyResult<toml::Value> {
    if obj.is_instance_of::<PyBool>() {
        return Ok(toml::Value::Boolean(obj.extract()?));
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(toml::Value::String(s.to_cow()?.into_owned()));
    }
    if let Ok(d) = obj.cast::<PyDict>() {
        let mut t = toml::Table::new();
        for (k, v) in d.iter() {
            let k: String = k.extract().map_err(|_| PyTypeError::new_err(format!("`{key}`: keys must be str")))?;
            let sub = if key.is_empty() { k.clone() } else { format!("{key}.{k}") };
            t.insert(k, py_to_toml(&v, &sub)?);
        }
        return Ok(toml::Value::Table(t));
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let items: Vec<Bound<'_, PyAny>> = obj.extract()?;
        return Ok(toml::Value::Array(items.iter().map(|v| py_to_toml(v, key)).collect::<PyResult<_>>()?));
    }
    if obj.is_instance_of::<PyInt>() {
        return Ok(toml::Value::Integer(obj.extract()?));
    }
    if obj.is_instance_of::<PyFloat>() {
        return Ok(toml::Value::Float(obj.extract()?));
    }
    if obj.hasattr("tolist")? && obj.hasattr("ndim")? && obj.getattr("ndim")?.extract::<usize>()? > 0 {
        return py_to_toml(&obj.call_method0("tolist")?, key);
    }
    if let Ok(i) = obj.extract::<i64>() {
        return Ok(toml::Value::Integer(i));
    }
    if let Ok(f) = obj.extract::<f64>() {
        return Ok(toml::Value::Float(f));
    }
    Err(PyTypeError::new_err(format!(
        "`{key}`: cannot use a {} as a sensor value (numbers, strings, bools, lists and dicts)",
        obj.get_type().name()?
    )))
}

fn toml_to_py<'py>(py: Python<'py>, v: &toml::Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        toml::Value::String(s) => s.into_pyobject(py)?.into_any(),
        toml::Value::Integer(i) => i.into_pyobject(py)?.into_any(),
        toml::Value::Float(f) => f.into_pyobject(py)?.into_any(),
        toml::Value::Boolean(b) => b.into_pyobject(py)?.to_owned().into_any(),
        toml::Value::Datetime(d) => d.to_string().into_pyobject(py)?.into_any(),
        toml::Value::Array(a) => {
            PyList::new(py, a.iter().map(|x| toml_to_py(py, x)).collect::<PyResult<Vec<_>>>()?)?.into_any()
        }
        toml::Value::Table(t) => table_to_py(py, t)?.into_any(),
    })
}

fn table_to_py<'py>(py: Python<'py>, t: &toml::Table) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (k, v) in t {
        d.set_item(k, toml_to_py(py, v)?)?;
    }
    Ok(d)
}

/// Put `value` at `path` of `table`; a dict merges into a section key by key.
fn apply_change(table: &mut toml::Table, path: &[&str], value: toml::Value) {
    let Some((first, rest)) = path.split_first() else { return };
    if rest.is_empty() {
        match (table.get_mut(*first), value) {
            (Some(toml::Value::Table(old)), toml::Value::Table(new)) => {
                for (k, v) in new {
                    apply_change(old, &[k.as_str()], v);
                }
            }
            (_, value) => {
                table.insert(first.to_string(), value);
            }
        }
        return;
    }
    let slot = table.entry(first.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if !slot.is_table() {
        *slot = toml::Value::Table(toml::Table::new());
    }
    if let toml::Value::Table(t) = slot {
        apply_change(t, rest, value);
    }
}

fn changed(base: &toml::Table, changes: Option<&Bound<'_, PyDict>>, label: &str) -> PyResult<Sensor> {
    let mut t = base.clone();
    if let Some(ch) = changes {
        for (k, v) in ch.iter() {
            let k: String = k.extract()?;
            let path: Vec<&str> = k.split('.').collect();
            apply_change(&mut t, &path, py_to_toml(&v, &k)?);
        }
    }
    sensor_from_table(t, label)
}

#[pymethods]
impl PySensor {
    /// `Sensor(**changes)`: the embedded default SS-411 with `changes` applied (see `replace`).
    #[new]
    #[pyo3(signature = (**changes))]
    fn py_new(changes: Option<&Bound<'_, PyDict>>) -> PyResult<PySensor> {
        let base = PySensor::wrap(Sensor::ss411())?;
        if changes.is_none_or(|c| c.is_empty()) {
            return Ok(base);
        }
        PySensor::wrap(changed(&base.table, changes, "Sensor(...)")?)
    }

    /// The embedded default sensor (`assets/ss411.toml`, thesis Table 2.1).
    #[staticmethod]
    fn default() -> PyResult<PySensor> {
        PySensor::wrap(Sensor::ss411())
    }

    /// Read and validate a sensor file (TOML).
    #[staticmethod]
    fn from_toml(path: PathBuf) -> PyResult<PySensor> {
        PySensor::wrap(load_sensor(&path).map_err(value_err)?)
    }

    /// Parse and validate sensor TOML text; `name` stands for the file in errors.
    #[staticmethod]
    #[pyo3(signature = (text, name = "<string>"))]
    fn from_toml_str(text: &str, name: &str) -> PyResult<PySensor> {
        PySensor::wrap(parse_sensor(text, name).map_err(value_err)?)
    }

    /// A sensor from a dict shaped like a sensor file (the twelve keys required; sections as dicts).
    #[staticmethod]
    fn from_dict(d: &Bound<'_, PyDict>) -> PyResult<PySensor> {
        let toml::Value::Table(t) = py_to_toml(d.as_any(), "")? else { unreachable!("a dict is a table") };
        PySensor::wrap(sensor_from_table(t, "Sensor.from_dict")?)
    }

    /// The sensor file text (TOML, complete); also written to `path` when given.
    #[pyo3(signature = (path = None))]
    fn to_toml(&self, path: Option<PathBuf>) -> PyResult<String> {
        let text = toml::to_string(&self.sensor).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        if let Some(p) = path {
            use std::io::Write;
            let mut f = suncal::io::AtomicFile::create(&p.display().to_string()).map_err(value_err)?;
            f.write_all(text.as_bytes()).map_err(|e| bad(format!("{}: {e}", p.display())))?;
            f.commit().map_err(value_err)?;
        }
        Ok(text)
    }

    /// Every key as a (nested) dict: `Sensor.from_dict(s.to_dict()) == s`.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        table_to_py(py, &self.table)
    }

    /// The top-level keys (parameters and sections).
    fn keys(&self) -> Vec<String> {
        self.table.keys().cloned().collect()
    }

    /// A copy with some keys changed and validated: `replace(h=4.1e-3, mounting={"eta1": 1e-3})`;
    /// a dict merges into its section, and dotted keys reach into one:
    /// `replace(**{"detector.read_noise_e": 20.0})`.
    #[pyo3(signature = (**changes))]
    fn replace(&self, changes: Option<&Bound<'_, PyDict>>) -> PyResult<PySensor> {
        PySensor::wrap(changed(&self.table, changes, "Sensor.replace")?)
    }

    fn __getattr__<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyAny>> {
        match self.table.get(name) {
            Some(v) => toml_to_py(py, v),
            None => Err(PyAttributeError::new_err(format!(
                "Sensor has no key `{name}` (keys: {})",
                self.table.keys().cloned().collect::<Vec<_>>().join(", ")
            ))),
        }
    }

    fn __setattr__(&self, name: &str, _value: &Bound<'_, PyAny>) -> PyResult<()> {
        Err(PyAttributeError::new_err(format!(
            "Sensor is immutable: use sensor.replace({name}=...) for a changed copy"
        )))
    }

    fn __dir__(slf: &Bound<'_, Self>) -> PyResult<Vec<String>> {
        let mut names: Vec<String> = slf.get().table.keys().cloned().collect();
        for n in slf.get_type().dir()?.iter() {
            names.push(n.extract()?);
        }
        Ok(names)
    }

    fn __repr__(&self) -> String {
        let s = &self.sensor;
        format!(
            "Sensor(phi={:?}, psi={:?}, rho_x={:?}, rho_y={:?}, h={:?}, d_x={:?}, d_y={:?}, n_glass={:?}, \
             pixel_pitch={:?}, pixels={}, gap_long={:?}, gap_trans={:?}, ...)",
            s.phi,
            s.psi,
            s.rho_x,
            s.rho_y,
            s.h,
            s.d_x,
            s.d_y,
            s.n_glass,
            s.pixel_pitch,
            s.pixels,
            s.gap_long,
            s.gap_trans
        )
    }

    fn __reduce__<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyAny>, (Bound<'py, PyDict>,))> {
        Ok((py.get_type::<PySensor>().getattr("from_dict")?, (self.to_dict(py)?,)))
    }

    fn __copy__(slf: Py<Self>) -> Py<Self> {
        slf
    }

    fn __deepcopy__(slf: Py<Self>, _memo: &Bound<'_, PyAny>) -> Py<Self> {
        slf
    }
}

/// The `sensor` argument: a `Sensor`, a sensor file path, or None (the embedded default).
fn sensor_arg(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Sensor> {
    let Some(o) = obj.filter(|o| !o.is_none()) else { return Ok(Sensor::ss411()) };
    if let Ok(s) = o.cast::<PySensor>() {
        return Ok(s.get().sensor.clone());
    }
    if let Ok(p) = o.extract::<PathBuf>() {
        return load_sensor(&p).map_err(value_err);
    }
    Err(PyTypeError::new_err("sensor must be a suncal.Sensor, a sensor file path, or None (the default SS-411)"))
}

fn sensor_obj(py: Python<'_>, s: Sensor) -> PyResult<Py<PySensor>> {
    Py::new(py, PySensor::wrap(s)?)
}

// ---------------------------------------------------------------------------------------------
// Arguments

fn backend_arg(s: &str) -> PyResult<Backend> {
    match s {
        "auto" => Ok(Backend::Auto),
        "gpu" => Ok(Backend::Gpu),
        "cpu" => Ok(Backend::Cpu),
        _ => Err(bad(format!("backend: unknown `{s}` (one of auto, gpu, cpu)"))),
    }
}

fn algorithm_arg(s: &str) -> PyResult<Algorithm> {
    match s {
        "centroid" => Ok(Algorithm::Centroid),
        "nlsq" => Ok(Algorithm::Nlsq),
        "linear-phase" | "linear_phase" => Ok(Algorithm::LinearPhase),
        "profile" => Ok(Algorithm::Profile),
        _ => Err(bad(format!("algorithm: unknown `{s}` (one of centroid, nlsq, linear-phase, profile)"))),
    }
}

/// Resolved engines, one per backend, kept for the life of the process (finding an adapter and
/// compiling pipelines is far slower than a small batch).
static ENGINES: Mutex<Vec<(Backend, Arc<Engine>, Choice)>> = Mutex::new(Vec::new());

fn resolve(backend: Backend) -> Result<(Arc<Engine>, Choice), suncal::gpu::GpuError> {
    if backend == Backend::Cpu {
        return Ok((Arc::new(Engine::Cpu), Choice { engine: "cpu", reason: "requested".into() }));
    }
    let mut cache = ENGINES.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((_, e, c)) = cache.iter().find(|(b, _, _)| *b == backend) {
        return Ok((e.clone(), c.clone()));
    }
    suncal::cli::quiet_mesa();
    let (engine, choice) = Engine::resolve(backend)?;
    let engine = Arc::new(engine);
    cache.push((backend, engine.clone(), choice.clone()));
    Ok((engine, choice))
}

fn engine(py: Python<'_>, backend: &str) -> PyResult<Arc<Engine>> {
    let b = backend_arg(backend)?;
    py.detach(|| resolve(b)).map(|(e, _)| e).map_err(gpu_err)
}

fn shape_text(shape: &[usize]) -> String {
    match shape {
        [a] => format!("({a},)"),
        _ => format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    }
}

/// Rows of a `[N, K]` float array.
fn rows<const K: usize>(a: &PyArrayLikeDyn<'_, f64, AllowTypeChange>, name: &str) -> PyResult<Vec<[f64; K]>> {
    let v = a.as_array();
    if v.ndim() != 2 || v.shape()[1] != K {
        return Err(bad(format!("{name} must have shape [N, {K}], got {}", shape_text(v.shape()))));
    }
    Ok(v.outer_iter().map(|r| std::array::from_fn(|k| r[k])).collect())
}

/// A `[N, K]` array handed to numpy without a copy.
fn array2<'py, T: numpy::Element>(py: Python<'py>, data: Vec<T>, n: usize, k: usize) -> Bound<'py, PyArray2<T>> {
    Array2::from_shape_vec((n, k), data).expect("n * k values").into_pyarray(py)
}

/// Frames `[N, pixels]` as f32: float32 arrays are read in place (C-contiguous) or copied,
/// everything else converted; `quantised` is whether they hold integer counts.
struct FrameInput<'py> {
    borrowed: Option<PyReadonlyArrayDyn<'py, f32>>,
    owned: Vec<f32>,
    rows: usize,
    quantised: bool,
    u16: bool,
}

impl FrameInput<'_> {
    fn data(&self) -> &[f32] {
        match &self.borrowed {
            Some(a) => a.as_slice().expect("checked contiguous"),
            None => &self.owned,
        }
    }
}

fn frame_input<'py>(obj: &Bound<'py, PyAny>, pixels: u32, name: &str) -> PyResult<FrameInput<'py>> {
    let py = obj.py();
    let arr = py.import("numpy")?.call_method1("asarray", (obj,))?;
    let shape: Vec<usize> = arr.getattr("shape")?.extract()?;
    if shape.len() != 2 {
        return Err(bad(format!("{name} must have shape [N, pixels], got {}", shape_text(&shape))));
    }
    if shape[1] != pixels as usize {
        return Err(bad(format!(
            "{name} are {} pixels wide but the sensor has {pixels} pixels (shape {})",
            shape[1],
            shape_text(&shape)
        )));
    }
    let kind: String = arr.getattr("dtype")?.getattr("kind")?.extract()?;
    let rows = shape[0];
    if let Ok(a) = arr.cast::<PyArrayDyn<u16>>() {
        let r = a.readonly();
        let owned = r.as_array().iter().map(|&c| c as f32).collect();
        return Ok(FrameInput { borrowed: None, owned, rows, quantised: true, u16: true });
    }
    if !matches!(kind.as_str(), "u" | "i" | "f" | "b") {
        return Err(bad(format!("{name} must be numbers (uint16 counts or float32), got dtype kind '{kind}'")));
    }
    let arr = if arr.cast::<PyArrayDyn<f32>>().is_ok() { arr } else { arr.call_method1("astype", ("float32",))? };
    let a = arr.cast::<PyArrayDyn<f32>>()?.readonly();
    let quantised = matches!(kind.as_str(), "u" | "i" | "b");
    if a.as_slice().is_ok() {
        return Ok(FrameInput { borrowed: Some(a), owned: Vec::new(), rows, quantised, u16: false });
    }
    let owned = a.as_array().iter().copied().collect();
    Ok(FrameInput { borrowed: None, owned, rows, quantised, u16: false })
}

fn width_arg(sigma: Option<f64>, width_model: Option<PathBuf>, pixels: u32) -> PyResult<WidthModel> {
    match (sigma, width_model) {
        (Some(_), Some(_)) => Err(bad("give sigma or width_model, not both")),
        (None, Some(p)) => WidthModel::load(&p, pixels).map_err(value_err),
        (s, None) => {
            let s = s.unwrap_or(DEFAULT_SIGMA_PX);
            if !(s.is_finite() && (MIN_SIGMA_PX..=MAX_SIGMA_PX).contains(&s)) {
                return Err(bad(format!("sigma {s}: must be a width in [{MIN_SIGMA_PX}, {MAX_SIGMA_PX}] px")));
            }
            Ok(WidthModel::constant(s))
        }
    }
}

/// Sun vectors as unit vectors, by the library's rule ([`unit`]: what `suncal render` does to its
/// `--sun` rows and the dataset reader to `truth.csv`); zero-length and non-finite rows are errors.
fn unit_suns(suns: Vec<[f64; 3]>, name: &str) -> PyResult<Vec<[f64; 3]>> {
    suns.into_iter()
        .enumerate()
        .map(|(i, s)| {
            if s.iter().any(|c| !c.is_finite()) {
                return Err(bad(format!("{name}[{i}]: {s:?} is not a finite vector")));
            }
            unit(s).ok_or_else(|| bad(format!("{name}[{i}]: sun vector has zero length")))
        })
        .collect()
}

/// Truths from `truth` (sun vectors, truth frame) or `platform_deg` (lab commands [deg]).
fn truths_arg(
    truth: Option<PyArrayLikeDyn<'_, f64, AllowTypeChange>>,
    platform_deg: Option<PyArrayLikeDyn<'_, f64, AllowTypeChange>>,
) -> PyResult<Option<Vec<Truth>>> {
    match (truth, platform_deg) {
        (Some(_), Some(_)) => Err(bad("give truth (sun vectors) or platform_deg (platform commands), not both")),
        (Some(t), None) => Ok(Some(unit_suns(rows::<3>(&t, "truth")?, "truth")?.into_iter().map(Truth::Sun).collect())),
        (None, Some(p)) => {
            let cmds = rows::<3>(&p, "platform_deg")?;
            if let Some(i) = cmds.iter().position(|c| c.iter().any(|v| !v.is_finite())) {
                return Err(bad(format!("platform_deg[{i}]: not a finite command")));
            }
            Ok(Some(
                cmds.into_iter()
                    .map(|a| {
                        Truth::Platform(PlatformCommand {
                            a1: a[0].to_radians(),
                            a2: a[1].to_radians(),
                            a3: a[2].to_radians(),
                        })
                    })
                    .collect(),
            ))
        }
        (None, None) => Ok(None),
    }
}

// ---------------------------------------------------------------------------------------------
// Functions

/// forward(sensor, s0) -> (m, status)
///
/// The forward model (f64), as `suncal forward`: `s0` `[N, 3]` sun vectors (sensor frame) to
/// `m` `float64[N, 4]` logical peak positions `m_x1, m_x2, m_y1, m_y2` [px] (NaN where there is
/// none) and one status per row (`ok`, `behind_sensor`, `out_of_fov`, `off_array`, `in_gap`, ...).
#[pyfunction]
#[pyo3(signature = (sensor, s0))]
fn forward<'py>(
    py: Python<'py>,
    sensor: Option<&Bound<'py, PyAny>>,
    s0: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
) -> PyResult<(Bound<'py, PyArray2<f64>>, Vec<&'static str>)> {
    let sensor = sensor_arg(sensor)?;
    let suns = rows::<3>(&s0, "s0")?;
    let n = suns.len();
    let (m, status) = py.detach(|| {
        let mut m = Vec::with_capacity(4 * n);
        let mut status = Vec::with_capacity(n);
        for s in &suns {
            // As `suncal forward`: any finite non-zero length is a direction; the others keep
            // their status.
            match sensor.forward(unit(*s).unwrap_or(*s)) {
                Ok(p) => {
                    m.extend(p.positions());
                    status.push("ok");
                }
                Err(e) => {
                    m.extend([f64::NAN; 4]);
                    status.push(e.status());
                }
            }
        }
        (m, status)
    });
    Ok((array2(py, m, n, 4), status))
}

/// inverse(sensor, m) -> (s0, status)
///
/// The inverse model (f64), as `suncal inverse`: `m` `[N, 4]` peak positions [px] to `s0`
/// `float64[N, 3]` unit sun vectors in the sensor frame (NaN where there is none) and a status
/// per row.
#[pyfunction]
#[pyo3(signature = (sensor, m))]
fn inverse<'py>(
    py: Python<'py>,
    sensor: Option<&Bound<'py, PyAny>>,
    m: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
) -> PyResult<(Bound<'py, PyArray2<f64>>, Vec<&'static str>)> {
    let sensor = sensor_arg(sensor)?;
    let peaks = rows::<4>(&m, "m")?;
    let n = peaks.len();
    let (s, status) = py.detach(|| {
        let mut s = Vec::with_capacity(3 * n);
        let mut status = Vec::with_capacity(n);
        for p in &peaks {
            match sensor.inverse(*p) {
                Ok(v) => {
                    s.extend(v);
                    status.push("ok");
                }
                Err(e) => {
                    s.extend([f64::NAN; 3]);
                    status.push(e.status());
                }
            }
        }
        (s, status)
    });
    Ok((array2(py, s, n, 3), status))
}

/// fieldpoints(count, annuli, fov_deg) -> s0
///
/// The annulus field points (eq 2.35–2.39), as `suncal fieldpoints`: `count` unit sun vectors
/// `float64[count, 3]`, the centre and `annuli` rings out to `fov_deg` [deg].
#[pyfunction]
fn fieldpoints<'py>(py: Python<'py>, count: usize, annuli: usize, fov_deg: f64) -> PyResult<Bound<'py, PyArray2<f64>>> {
    if !fov_deg.is_finite() {
        return Err(bad("--fov-deg must be a finite angle in degrees"));
    }
    let pts = suncal::fieldpoints::annulus_points(count, annuli, fov_deg.to_radians()).map_err(value_err)?;
    let n = pts.len();
    Ok(array2(py, pts.into_iter().flat_map(|p| p.s0).collect(), n, 3))
}

/// What `render` returns: counts and noise-free frames.
type RenderedFrames<'py> = (Bound<'py, PyArray2<u16>>, Bound<'py, PyArray2<f32>>);

/// render(sensor, s0, seed, noise=True, first_id=0, backend="auto", optics_only=False, sample_scale=1)
///     -> (frames, ideal)
///
/// Render one frame per sun vector, as `suncal render --sun`: `s0` `[N, 3]` sun vectors in the
/// truth frame, each seen through the sensor's `[boresight]` alignment (zero by default).
/// Returns `frames` `uint16[N, pixels]` counts [ADU] (clamped to 65535) and `ideal`
/// `float32[N, pixels]` noise-free frames [ADU]. Frame `i` has id `first_id + i`: its noise
/// depends only on (seed, id), so the CLI's frames are reproduced bit for bit.
#[pyfunction]
#[pyo3(signature = (sensor, s0, seed, noise = true, first_id = 0, backend = "auto", optics_only = false, sample_scale = 1))]
#[allow(clippy::too_many_arguments)]
fn render<'py>(
    py: Python<'py>,
    sensor: Option<&Bound<'py, PyAny>>,
    s0: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
    seed: u64,
    noise: bool,
    first_id: u32,
    backend: &str,
    optics_only: bool,
    sample_scale: u32,
) -> PyResult<RenderedFrames<'py>> {
    let sensor = sensor_arg(sensor)?;
    let suns = unit_suns(rows::<3>(&s0, "s0")?, "s0")?;
    if sample_scale == 0 || sample_scale > 8 {
        return Err(bad("--sample-scale must be in 1..=8"));
    }
    let n = suns.len();
    if first_id as u64 + n as u64 > 1u64 << 32 {
        return Err(bad(format!("{n} frames from id {first_id} exceed the 2^32 frame ids of the noise generator")));
    }
    let px = sensor.pixels as usize;
    if n == 0 {
        return Ok((array2(py, Vec::new(), 0, px), array2(py, Vec::new(), 0, px)));
    }
    let engine = engine(py, backend)?;
    let (counts, ideal) = py
        .detach(|| {
            let renderer = Renderer::new(&sensor, RenderOptions { noise, optics_only, sample_scale }, seed);
            let setup = renderer.setup();
            let seen: Vec<[f64; 3]> = suns.iter().map(|&s| Truth::Sun(s).sensor_sun(&sensor)).collect();
            let mut counts: Vec<u16> = Vec::with_capacity(n * px);
            let mut ideal: Vec<f32> = Vec::with_capacity(n * px);
            for (k, chunk) in seen.chunks(CHUNK).enumerate() {
                let out = engine.render(&setup, first_id + (k * CHUNK) as u32, chunk)?;
                counts.extend(out.counts.iter().map(|&c| c.min(u16::MAX as u32) as u16));
                if ideal.is_empty() && chunk.len() == n {
                    ideal = out.ideal;
                } else {
                    ideal.extend_from_slice(&out.ideal);
                }
            }
            Ok((counts, ideal))
        })
        .map_err(gpu_err)?;
    Ok((array2(py, counts, n, px), array2(py, ideal, n, px)))
}

/// estimate(sensor, frames, algorithm="nlsq", sigma=None, width_model=None, backend="auto",
///          truth=None, quantised=None) -> dict
///
/// Frames `[N, pixels]` [ADU] to peaks and sun vectors, as `suncal estimate`: a dict of arrays
/// with the CSV's columns (`id, status, peaks, m_x1..m_y2` [px], `s0x..s0z` (sensor frame),
/// `err_rad` [rad], `iterations, residual_rms`; NaN for empty cells) plus `m` `[N, 4]` and `s0`
/// `[N, 3]`. `sigma` [px] or `width_model` (TOML) set the peak widths; `truth` `[N, 3]`
/// truth-frame sun vectors give `err_rad`. Integer frames get the quantisation noise term.
#[pyfunction]
#[pyo3(signature = (sensor, frames, algorithm = "nlsq", sigma = None, width_model = None, backend = "auto", truth = None, quantised = None))]
#[allow(clippy::too_many_arguments)]
fn estimate<'py>(
    py: Python<'py>,
    sensor: Option<&Bound<'py, PyAny>>,
    frames: &Bound<'py, PyAny>,
    algorithm: &str,
    sigma: Option<f64>,
    width_model: Option<PathBuf>,
    backend: &str,
    truth: Option<PyArrayLikeDyn<'py, f64, AllowTypeChange>>,
    quantised: Option<bool>,
) -> PyResult<Bound<'py, PyDict>> {
    let sensor = sensor_arg(sensor)?;
    let algorithm = algorithm_arg(algorithm)?;
    let width = width_arg(sigma, width_model, sensor.pixels)?;
    backend_arg(backend)?;
    let input = frame_input(frames, sensor.pixels, "frames")?;
    let n = input.rows;
    let truth = match truth {
        Some(t) => {
            let t = unit_suns(rows::<3>(&t, "truth")?, "truth")?;
            if t.len() != n {
                return Err(bad(format!("truth has {} rows but there are {n} frames", t.len())));
            }
            Some(t.into_iter().map(|s| Truth::Sun(s).sensor_sun(&sensor)).collect::<Vec<_>>())
        }
        None => None,
    };
    let mut opts = EstimateOptions::new(&sensor, algorithm);
    opts.width = width;
    opts.noise.quantised = quantised.unwrap_or(input.quantised);
    // As `suncal estimate`: NLSQ and profile have GPU kernels; the others always run on the CPU.
    let engine = if algorithm.has_gpu_kernel() { engine(py, backend)? } else { Arc::new(Engine::Cpu) };
    let data = input.data();
    let results = if n == 0 {
        Vec::new()
    } else {
        py.detach(|| estimate_frames(&sensor, data, &opts, &engine)).map_err(gpu_err)?
    };
    let errs = truth.as_ref().map(|t| suncal::estimate::report::frame_errors(&results, t));
    let opt = |v: Option<f64>| v.unwrap_or(f64::NAN);
    let out = PyDict::new(py);
    out.set_item("id", (0..n as i64).collect::<Vec<i64>>().into_pyarray(py))?;
    let status: Vec<&str> = results.iter().map(|r| r.status.as_str()).collect();
    out.set_item("status", py.import("numpy")?.call_method1("array", (PyList::new(py, status)?, "U"))?)?;
    out.set_item("peaks", results.iter().map(|r| r.peaks as i64).collect::<Vec<_>>().into_pyarray(py))?;
    let m: Vec<f64> = results.iter().flat_map(|r| r.m.map_or([f64::NAN; 4], |m| m)).collect();
    let s: Vec<f64> = results.iter().flat_map(|r| r.s0.map_or([f64::NAN; 3], |s| s)).collect();
    for (k, name) in ["m_x1", "m_x2", "m_y1", "m_y2"].iter().enumerate() {
        out.set_item(name, m.iter().skip(k).step_by(4).copied().collect::<Vec<_>>().into_pyarray(py))?;
    }
    for (k, name) in ["s0x", "s0y", "s0z"].iter().enumerate() {
        out.set_item(name, s.iter().skip(k).step_by(3).copied().collect::<Vec<_>>().into_pyarray(py))?;
    }
    let err: Vec<f64> = match &errs {
        Some(e) => e.iter().map(|&v| opt(v)).collect(),
        None => vec![f64::NAN; n],
    };
    out.set_item("err_rad", err.into_pyarray(py))?;
    out.set_item("iterations", results.iter().map(|r| r.iterations as i64).collect::<Vec<_>>().into_pyarray(py))?;
    out.set_item("residual_rms", results.iter().map(|r| opt(r.residual_rms)).collect::<Vec<_>>().into_pyarray(py))?;
    out.set_item("m", array2(py, m, n, 4))?;
    out.set_item("s0", array2(py, s, n, 3))?;
    Ok(out)
}

fn stats_dict<'py>(py: Python<'py>, s: &ErrorStats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("count", s.count)?;
    d.set_item("failed", s.failed)?;
    d.set_item("mean", s.mean)?;
    d.set_item("rms", s.rms)?;
    d.set_item("p95", s.p95)?;
    d.set_item("max", s.max)?;
    Ok(d)
}

/// Calibrate sensor and mounting parameters against the truth of every frame (vector or image
/// domain), as `suncal calibrate` does; returns a dict the package turns into a `CalibrationResult`.
#[pyfunction]
#[pyo3(signature = (sensor, frames, truth = None, platform_deg = None, params = None, algorithm = "nlsq", solver = "nelder-mead", cost = "sum", domain = "vector", sigma = None, width_model = None, backend = "auto", refit = true, bias_correction = true, noise_check = true))]
#[allow(clippy::too_many_arguments)]
fn _calibrate<'py>(
    py: Python<'py>,
    sensor: Option<&Bound<'py, PyAny>>,
    frames: &Bound<'py, PyAny>,
    truth: Option<PyArrayLikeDyn<'py, f64, AllowTypeChange>>,
    platform_deg: Option<PyArrayLikeDyn<'py, f64, AllowTypeChange>>,
    params: Option<&Bound<'py, PyAny>>,
    algorithm: &str,
    solver: &str,
    cost: &str,
    domain: &str,
    sigma: Option<f64>,
    width_model: Option<PathBuf>,
    backend: &str,
    refit: bool,
    bias_correction: bool,
    noise_check: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let start_sensor = sensor_arg(sensor)?;
    let list: String = match params {
        None => return Err(bad("--params: no parameter named")),
        Some(p) if p.is_instance_of::<PyString>() => p.extract()?,
        Some(p) => p.extract::<Vec<String>>()?.join(","),
    };
    let specs = parse_params(&list).map_err(value_err)?;
    let algorithm = algorithm_arg(algorithm)?;
    let solver = match solver {
        "nelder-mead" | "nelder_mead" => SolverKind::NelderMead,
        "gauss-newton" | "gauss_newton" => SolverKind::GaussNewton,
        _ => return Err(bad(format!("solver: unknown `{solver}` (one of nelder-mead, gauss-newton)"))),
    };
    let cost = match cost {
        "sum" => Cost::Sum,
        "sum-sq" | "sum_sq" => Cost::SumSq,
        _ => return Err(bad(format!("cost: unknown `{cost}` (one of sum, sum-sq)"))),
    };
    let domain = match domain {
        "vector" => Domain::Vector,
        "image" => Domain::Image,
        _ => return Err(bad(format!("domain: unknown `{domain}` (one of vector, image)"))),
    };
    if !noise_check && domain == Domain::Image {
        return Err(bad("noise_check: the image domain's misfit test is its pixel chi2, which renders nothing"));
    }
    let width = match (sigma, &width_model) {
        (None, None) => WidthModel::default(),
        _ => width_arg(sigma, width_model, start_sensor.pixels)?,
    };
    let input = frame_input(frames, start_sensor.pixels, "frames")?;
    let n = input.rows;
    let truths = truths_arg(truth, platform_deg)?
        .ok_or_else(|| bad("no truth to calibrate against: give truth or platform_deg"))?;
    if truths.len() != n {
        return Err(bad(format!("{} truth rows but there are {n} frames", truths.len())));
    }
    let engine = engine(py, backend)?;
    let ds = Dataset {
        dir: PathBuf::from("<arrays>"),
        frames: input.data().to_vec(),
        n_frames: n,
        dtype: if input.u16 { Dtype::U16 } else { Dtype::F32 },
        frames_file: PathBuf::from("<arrays>"),
        sensor: start_sensor.clone(),
        sensor_from: "argument".into(),
        sensor_is_manifest: false,
        manifest: None,
        truth: Some(truths.iter().map(|t| t.sensor_sun(&start_sensor)).collect()),
        truths: Some(truths.clone()),
        notes: Vec::new(),
    };
    let start = CalState::new(start_sensor.clone());
    let mut opts = PassOptions::new(algorithm);
    opts.cost = cost;
    opts.solver = solver;
    opts.domain = domain;
    opts.width = width;
    opts.refit = refit;
    opts.bias_correction = bias_correction;
    opts.noise_check = noise_check;
    // The library's pass, the one `suncal calibrate` runs.
    let (r, used) = py
        .detach(|| calibration_pass(&ds, &truths, &start, &specs, &opts, &engine).map(|(r, o)| (r, o.len())))
        .map_err(|e| match e {
            CalibrateError::Gpu(g) => gpu_err(g),
            other => value_err(other),
        })?;
    let k = r.specs.len();
    let names: Vec<&str> = r.specs.iter().map(|p| p.name).collect();
    let x: Vec<f64> = names.iter().map(|p| r.state.get(p)).collect();
    let x0: Vec<f64> = names.iter().map(|p| start.get(p)).collect();
    let corr: Vec<f64> = r.correlations.iter().flatten().copied().collect();
    let cov: Vec<f64> = r.covariance.iter().flatten().copied().collect();
    let d = PyDict::new(py);
    d.set_item("x", x.into_pyarray(py))?;
    d.set_item("x0", x0.into_pyarray(py))?;
    d.set_item("names", names)?;
    d.set_item("std_errors", r.std_errors.clone().into_pyarray(py))?;
    d.set_item("correlations", array2(py, corr, k, k))?;
    d.set_item("covariance", array2(py, cov, k, k))?;
    d.set_item("fun", r.cost)?;
    d.set_item("cost_definition", r.cost_definition)?;
    d.set_item("nit", r.iterations)?;
    d.set_item("nfev", r.nfev())?;
    d.set_item("njev", r.njev())?;
    d.set_item("success", r.success)?;
    d.set_item("status", r.status)?;
    d.set_item("message", r.message.clone())?;
    d.set_item("stop_reason", r.stop_reason.clone())?;
    d.set_item("solver", r.solver.clone())?;
    d.set_item("chi2_dof", r.residuals.chi2_dof)?;
    d.set_item("misfit", r.residuals.misfit)?;
    d.set_item("std_errors_noise", r.std_errors_noise.clone().map(|v| v.into_pyarray(py)))?;
    d.set_item("warnings", r.warnings.clone())?;
    d.set_item("before", stats_dict(py, &r.before)?)?;
    d.set_item("after", stats_dict(py, &r.after)?)?;
    d.set_item("frames_used", used)?;
    d.set_item("frames_total", n)?;
    d.set_item("sensor", sensor_obj(py, r.state.to_sensor())?)?;
    Ok(d)
}

/// Read a dataset directory: a dict of its arrays, sensor and notes.
#[pyfunction]
#[pyo3(signature = (dir, sensor = None))]
fn _load_dataset<'py>(
    py: Python<'py>,
    dir: PathBuf,
    sensor: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let given = match sensor.filter(|s| !s.is_none()) {
        Some(s) if s.cast::<PySensor>().is_ok() => Some(sensor_arg(Some(s))?),
        _ => None,
    };
    let file: Option<PathBuf> = match sensor.filter(|s| !s.is_none()) {
        Some(s) if s.cast::<PySensor>().is_err() => Some(s.extract()?),
        _ => None,
    };
    let ds = py.detach(|| Dataset::load(&dir, file.as_deref())).map_err(value_err)?;
    let ds = match given {
        Some(s) => {
            if s.pixels != ds.sensor.pixels {
                return Err(bad(format!(
                    "{}: frames are {} pixels wide but the sensor has {} pixels",
                    ds.frames_file.display(),
                    ds.sensor.pixels,
                    s.pixels
                )));
            }
            ds.with_sensor(s, "argument")
        }
        None => ds,
    };
    let px = ds.sensor.pixels as usize;
    let n = ds.n_frames;
    let d = PyDict::new(py);
    d.set_item("dir", ds.dir.display().to_string())?;
    d.set_item("frames_file", ds.frames_file.display().to_string())?;
    match ds.dtype {
        // Integer files of any width read as counts; they come back as uint16 when they fit.
        Dtype::U16 if ds.frames.iter().all(|&v| (0.0..=65535.0).contains(&v)) => {
            d.set_item("frames", array2(py, ds.frames.iter().map(|&v| v as u16).collect(), n, px))?;
            d.set_item("dtype", "uint16")?;
        }
        Dtype::U16 => {
            d.set_item("frames", array2(py, ds.frames.iter().map(|&v| v as i32).collect(), n, px))?;
            d.set_item("dtype", "int32")?;
        }
        Dtype::F32 => {
            d.set_item("frames", array2(py, ds.frames.clone(), n, px))?;
            d.set_item("dtype", "float32")?;
        }
    }
    let ideal = ds.dir.join("frames_ideal.npy");
    if ideal.exists() && ds.frames_file != ideal {
        let a = suncal::dataset::npy::read_npy(&ideal).map_err(value_err)?;
        if a.rows == n && a.cols == px {
            d.set_item("ideal", array2(py, a.data, n, px))?;
        }
    }
    if let Some(truths) = &ds.truths {
        let lab = truths.iter().any(|t| matches!(t, Truth::Platform(_)));
        if lab {
            let p: Vec<f64> = truths
                .iter()
                .flat_map(|t| match t {
                    Truth::Platform(c) => [c.a1, c.a2, c.a3].map(f64::to_degrees),
                    Truth::Sun(_) => [f64::NAN; 3],
                })
                .collect();
            d.set_item("platform_deg", array2(py, p, n, 3))?;
        } else {
            let s: Vec<f64> =
                truths.iter().flat_map(|t| if let Truth::Sun(s) = t { *s } else { [f64::NAN; 3] }).collect();
            d.set_item("truth", array2(py, s, n, 3))?;
        }
    }
    if let Some(t) = &ds.truth {
        d.set_item("sun_sensor", array2(py, t.iter().flatten().copied().collect(), n, 3))?;
    }
    d.set_item("sensor", sensor_obj(py, ds.sensor.clone())?)?;
    d.set_item("sensor_from", ds.sensor_from.clone())?;
    d.set_item("sensor_is_manifest", ds.sensor_is_manifest)?;
    d.set_item("notes", ds.notes.clone())?;
    d.set_item("manifest", ds.manifest.as_ref().map(|m| m.to_json()))?;
    Ok(d)
}

/// Write a dataset directory (frames.npy, frames_ideal.npy, truth.csv, manifest.json).
#[pyfunction]
#[pyo3(signature = (dir, sensor = None, frames = None, ideal = None, truth = None, platform_deg = None, force = false, render = None, backend = None))]
#[allow(clippy::too_many_arguments)]
fn _save_dataset<'py>(
    py: Python<'py>,
    dir: PathBuf,
    sensor: Option<&Bound<'py, PyAny>>,
    frames: Option<&Bound<'py, PyAny>>,
    ideal: Option<&Bound<'py, PyAny>>,
    truth: Option<PyArrayLikeDyn<'py, f64, AllowTypeChange>>,
    platform_deg: Option<PyArrayLikeDyn<'py, f64, AllowTypeChange>>,
    force: bool,
    render: Option<&Bound<'py, PyDict>>,
    backend: Option<String>,
) -> PyResult<usize> {
    let sensor = sensor_arg(sensor)?;
    let px = sensor.pixels as usize;
    let check = |shape: &[usize], name: &str| -> PyResult<()> {
        if shape.len() != 2 || shape[1] != px {
            return Err(bad(format!(
                "{name} must have shape [N, {px}] (the sensor's pixels), got {}",
                shape_text(shape)
            )));
        }
        Ok(())
    };
    let f16 = frames.map(|f| f.cast::<PyArrayDyn<u16>>().map(|a| a.readonly()));
    let f32_ = frames.map(|f| f.cast::<PyArrayDyn<f32>>().map(|a| a.readonly()));
    let (mut u16_data, mut f32_data) = (None, None);
    match (f16, f32_) {
        (Some(Ok(a)), _) => {
            check(a.shape(), "frames")?;
            u16_data = Some(a.as_array().iter().copied().collect::<Vec<u16>>());
        }
        (_, Some(Ok(a))) => {
            check(a.shape(), "frames")?;
            f32_data = Some(a.as_array().iter().copied().collect::<Vec<f32>>());
        }
        (Some(Err(_)), _) => return Err(PyTypeError::new_err("frames must be a uint16 or float32 array")),
        _ => {}
    }
    let ideal_data = match ideal {
        Some(i) => {
            let a = i.cast::<PyArrayDyn<f32>>().map_err(|_| PyTypeError::new_err("ideal must be a float32 array"))?;
            let a = a.readonly();
            check(a.shape(), "ideal")?;
            Some(a.as_array().iter().copied().collect::<Vec<f32>>())
        }
        None => None,
    };
    let truths = truths_arg(truth, platform_deg)?;
    let render = match render {
        Some(r) => {
            let get = |k: &str| r.get_item(k).ok().flatten();
            let seed: u64 = get("seed").ok_or_else(|| bad("render: needs its `seed`"))?.extract()?;
            let noise: bool = get("noise").map(|v| v.extract()).transpose()?.unwrap_or(true);
            let optics_only: bool = get("optics_only").map(|v| v.extract()).transpose()?.unwrap_or(false);
            let repeats: usize = get("repeats").map(|v| v.extract()).transpose()?.unwrap_or(1);
            let sample_scale: u32 = get("sample_scale").map(|v| v.extract()).transpose()?.unwrap_or(1);
            let source: String = get("source").map(|v| v.extract()).transpose()?.unwrap_or_else(|| "sun".into());
            let first_id: u32 = get("first_id").map(|v| v.extract()).transpose()?.unwrap_or(0);
            let disc = suncal::render::disc_samples(&sensor.source, sensor.n_glass, sample_scale.max(1)).len();
            Some(RenderInfo { seed, noise, optics_only, repeats, sample_scale, disc_samples: disc, source, first_id })
        }
        None => None,
    };
    let contents = DatasetContents {
        sensor: &sensor,
        frames: u16_data.as_deref().map(FrameData::U16).or(f32_data.as_deref().map(FrameData::F32)),
        ideal: ideal_data.as_deref(),
        truths: truths.as_deref(),
        render,
        backend,
    };
    py.detach(|| write_dataset(Path::new(&dir), &contents, force)).map_err(value_err)
}

/// Which engine `backend` resolves to, and why: `{"engine": "gpu"|"cpu", "reason": str}`.
#[pyfunction]
#[pyo3(signature = (backend = "auto"))]
fn backend_info<'py>(py: Python<'py>, backend: &str) -> PyResult<Bound<'py, PyDict>> {
    let b = backend_arg(backend)?;
    let (_, choice) = py.detach(|| resolve(b)).map_err(gpu_err)?;
    let d = PyDict::new(py);
    d.set_item("engine", choice.engine)?;
    d.set_item("reason", choice.reason)?;
    Ok(d)
}

#[pymodule]
fn _suncal(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PySensor>()?;
    m.add_function(wrap_pyfunction!(forward, m)?)?;
    m.add_function(wrap_pyfunction!(inverse, m)?)?;
    m.add_function(wrap_pyfunction!(fieldpoints, m)?)?;
    m.add_function(wrap_pyfunction!(render, m)?)?;
    m.add_function(wrap_pyfunction!(estimate, m)?)?;
    m.add_function(wrap_pyfunction!(_calibrate, m)?)?;
    m.add_function(wrap_pyfunction!(_load_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(_save_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(backend_info, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("ESTIMATE_COLUMNS", suncal::estimate::COLUMNS.to_vec())?;
    m.add("CALIBRATION_PARAMS", PARAMS.iter().map(|p| p.name).collect::<Vec<_>>())?;
    m.add("PEAK_NAMES", suncal::sensor::PEAK_NAMES.to_vec())?;
    m.add("ESTIMATE_STATUSES", suncal::estimate::Status::ALL.iter().map(|s| s.as_str()).collect::<Vec<_>>())?;
    Ok(())
}
