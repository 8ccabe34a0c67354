"""suncal from Python: simulate, render, estimate and calibrate two-axis slit-mask digital sun
sensors (Sinclair Interplanetary SS-256 / SS-411 class), numpy arrays in and out.

Units throughout: sun vectors are unit vectors (sensor frame: boresight +z, ``s0z > 0`` for a sun
in view), peak positions ``m`` are pixel coordinates [px], frames are ADC counts [ADU], angles
in sensor parameters are radians and lengths metres (the sensor file's SI units), field-of-view
arguments are degrees (``fov_deg``), and angular errors radians (``err_rad``).

Every call gives the same answers as the ``suncal`` command line on the same inputs: a render
with the same seed and frame ids is equal bit for bit, estimates are equal to ``suncal estimate``.
Bad input raises ``ValueError`` with the command line's one-line message; a GPU failure raises
``RuntimeError``. Batch work runs with the GIL released.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np

from . import _suncal
from ._suncal import (
    CALIBRATION_PARAMS,
    ESTIMATE_COLUMNS,
    ESTIMATE_STATUSES,
    PEAK_NAMES,
    Sensor,
    __version__,
    backend_info,
    estimate,
    fieldpoints,
    forward,
    inverse,
    render,
)

__all__ = [
    "Sensor",
    "Dataset",
    "CalibrationResult",
    "forward",
    "inverse",
    "fieldpoints",
    "render",
    "estimate",
    "calibrate",
    "load_dataset",
    "save_dataset",
    "backend_info",
    "ESTIMATE_COLUMNS",
    "ESTIMATE_STATUSES",
    "CALIBRATION_PARAMS",
    "PEAK_NAMES",
    "__version__",
]

PathLike = Union[str, "os.PathLike[str]"]


@dataclass
class Dataset:
    """A dataset directory in memory (``frames.npy``, ``truth.csv``, ``manifest.json``).

    Attributes:
        frames: ``uint16[N, pixels]`` counts [ADU] (or ``float32`` for a float set).
        sensor: the dataset's sensor (its manifest's, the one given, or the default).
        truth: ``float64[N, 3]`` unit sun vectors in the truth frame (sun-vector sets), else None.
        platform_deg: ``float64[N, 3]`` lab platform commands a1, a2, a3 [deg] (lab sets), else None.
        sun_sensor: ``float64[N, 3]`` the sun each frame shows in the sensor frame (truth seen
            through the sensor's ``boresight`` alignment, or its lab ``mounting``): what the
            estimates are scored against.
        ideal: ``float32[N, pixels]`` noise-free frames [ADU] when ``frames_ideal.npy`` exists.
        dir: the directory it was read from.
        notes: what the reader decided on the user's behalf (a fallback file, the default sensor).
        manifest: the parsed ``manifest.json``, or None.
        sensor_is_manifest: the sensor is the manifest's own (for a rendered set: the truth).
    """

    frames: np.ndarray
    sensor: Sensor
    truth: Optional[np.ndarray] = None
    platform_deg: Optional[np.ndarray] = None
    sun_sensor: Optional[np.ndarray] = None
    ideal: Optional[np.ndarray] = None
    dir: Optional[str] = None
    notes: List[str] = field(default_factory=list)
    manifest: Optional[Dict[str, Any]] = None
    sensor_is_manifest: bool = False

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    @property
    def rendered(self) -> bool:
        """True for a set written by a render (its manifest holds the true sensor)."""
        return bool(self.manifest and self.manifest.get("render"))


def load_dataset(dir: PathLike, sensor: Union[Sensor, PathLike, None] = None) -> Dataset:
    """Read a dataset directory, as every ``suncal`` command does.

    ``sensor`` (a ``Sensor`` or a sensor file) overrides the manifest's sensor; without either the
    embedded default is used (and said so in ``notes``). A missing ``frames.npy`` falls back to
    ``frames_ideal.npy``. Errors (missing files, truncated npy, ids that do not match the frames)
    raise ``ValueError`` with the command line's message.
    """
    d = _suncal._load_dataset(os.fspath(dir), sensor)
    manifest = json.loads(d["manifest"]) if d.get("manifest") else None
    return Dataset(
        frames=d["frames"],
        sensor=d["sensor"],
        truth=d.get("truth"),
        platform_deg=d.get("platform_deg"),
        sun_sensor=d.get("sun_sensor"),
        ideal=d.get("ideal"),
        dir=d["dir"],
        notes=list(d["notes"]),
        manifest=manifest,
        sensor_is_manifest=bool(d["sensor_is_manifest"]),
    )


def _frames_for_file(frames: Any, name: str) -> np.ndarray:
    a = np.asarray(frames)
    if a.dtype == np.uint16 or a.dtype == np.float32:
        return np.ascontiguousarray(a)
    if a.dtype.kind in "ui" or a.dtype == np.bool_:
        if a.size and (a.min() < 0 or a.max() > 65535):
            raise ValueError(f"{name}: integer counts must lie in 0..=65535 to be stored as uint16")
        return np.ascontiguousarray(a, dtype=np.uint16)
    if a.dtype.kind == "f":
        return np.ascontiguousarray(a, dtype=np.float32)
    raise ValueError(f"{name} must be uint16 counts or float32 frames, got dtype {a.dtype}")


def save_dataset(
    dir: PathLike,
    frames: Any = None,
    truth: Any = None,
    sensor: Union[Sensor, PathLike, None] = None,
    *,
    ideal: Any = None,
    platform_deg: Any = None,
    force: bool = False,
    render: Optional[Dict[str, Any]] = None,
    backend: Optional[str] = None,
) -> str:
    """Write a dataset directory that every ``suncal`` command reads; returns its path.

    Args:
        dir: the directory to create (atomically: it appears only when every file is complete;
            an existing one is an error unless ``force``).
        frames: ``[N, pixels]`` counts [ADU] -> ``frames.npy`` (integers as uint16, floats as
            float32). A ``Dataset`` may be passed here instead: all its parts are written.
        truth: ``[N, 3]`` sun vectors in the truth frame -> ``truth.csv`` (written as given; read
            back as unit vectors).
        sensor: the dataset's sensor (``manifest.json``); the default SS-411 when None.
        ideal: ``float32[N, pixels]`` noise-free frames [ADU] -> ``frames_ideal.npy``.
        platform_deg: ``[N, 3]`` lab platform commands a1, a2, a3 [deg], instead of ``truth``.
        render: how the frames were rendered, recorded in the manifest: ``{"seed": S,
            "noise": True, "optics_only": False, "sample_scale": 1, "repeats": 1}``.
        backend: the engine that rendered them (``"gpu"`` / ``"cpu"``), recorded in the manifest.
    """
    if isinstance(frames, Dataset):
        ds = frames
        frames, ideal = ds.frames, ds.ideal if ideal is None else ideal
        truth = ds.truth if truth is None else truth
        platform_deg = ds.platform_deg if platform_deg is None else platform_deg
        sensor = ds.sensor if sensor is None else sensor
        if render is None and ds.manifest and ds.manifest.get("render"):
            render = ds.manifest["render"]
    if frames is not None:
        frames = _frames_for_file(frames, "frames")
    if ideal is not None:
        ideal = np.ascontiguousarray(ideal, dtype=np.float32)
    _suncal._save_dataset(
        os.fspath(dir),
        sensor,
        frames,
        ideal,
        None if truth is None else np.asarray(truth, dtype=np.float64),
        None if platform_deg is None else np.asarray(platform_deg, dtype=np.float64),
        force,
        render,
        backend,
    )
    return os.fspath(dir)


class CalibrationResult(dict):
    """The outcome of ``calibrate``, shaped like ``scipy.optimize.OptimizeResult``: a dict whose
    keys are also attributes.

    Keys:
        x: fitted values of ``names``, in each parameter's own unit (the sensor file's: m, rad,
            or unitless for ``n_glass``).
        x0: the starting values.
        names: the parameters, canonical names (``mounting.eta1``, ``boresight.rx``, ...).
        std_errors: standard error of each parameter, its own unit (NaN where not identifiable).
        covariance: ``[k, k]`` covariance of the parameters (``std_errors`` and ``correlations``).
        correlations: ``[k, k]`` correlation matrix.
        fun: the final cost, as ``cost_definition`` says (Gauss-Newton and the image domain:
            scipy's ``0.5 * sum(r**2)``; Nelder-Mead: the sum of angular errors [rad] or of their
            squares [rad^2]).
        cost_definition: what ``fun`` is.
        nit: solver iterations. nfev, njev: evaluations of the cost or residual vector, and of
            the Jacobian, that the solver requested (summed over restarts and passes; as scipy,
            ``nfev`` leaves out the evaluations inside a finite-difference Jacobian).
        success, status, message: scipy's meaning: ``success`` when a convergence test held
            (``status`` 2: the change in cost, or the simplex's spread of costs, fell below the
            tolerance); ``status`` 0: stopped at the iteration cap; -1: any other stop. The
            message says how it stopped and the mean error before and after.
        stop_reason: argmin's termination text. solver: what ran.
        chi2_dof, misfit: the residuals against the noise model (the Cramer-Rao bound of the
            peak positions in the vector domain, the detector noise model in the image domain);
            ``misfit`` when ``chi2_dof`` is far from 1 (above 4 in the vector domain, outside
            [0.67, 1.5] in the image domain), and then a warning says so.
        std_errors_noise: standard errors from the noise model alone (``std_errors`` are scaled
            by the residuals' own scatter, about ``std_errors_noise * sqrt(chi2_dof)``).
        warnings: parameters the set cannot identify, and model misfit, with the reason.
        before, after: angular error statistics [rad] of the start and the fit: count, failed,
            mean, rms, p95, max.
        frames_used, frames_total: frames that gave peak positions, and all frames.
        sensor: the calibrated ``Sensor`` (boresight alignment written into it).
    """

    def __getattr__(self, name: str) -> Any:
        try:
            return self[name]
        except KeyError as e:
            raise AttributeError(name) from e

    def __setattr__(self, name: str, value: Any) -> None:
        self[name] = value

    def __dir__(self) -> List[str]:
        return list(self.keys())

    def __repr__(self) -> str:
        if not self:
            return f"{type(self).__name__}()"
        w = max(len(k) for k in self)
        return "\n".join(f"{k.rjust(w)}: {self[k]!r}" for k in self)


def calibrate(
    data: Any,
    sensor: Union[Sensor, PathLike, None] = None,
    params: Union[str, Sequence[str], None] = None,
    *,
    truth: Any = None,
    platform_deg: Any = None,
    algorithm: str = "nlsq",
    solver: str = "nelder-mead",
    cost: str = "sum",
    domain: str = "vector",
    sigma: Optional[float] = None,
    width_model: Optional[PathLike] = None,
    backend: str = "auto",
    refit: bool = True,
    bias_correction: bool = True,
    noise_check: bool = True,
) -> CalibrationResult:
    """Calibrate sensor and mounting parameters against the truth of every frame, as
    ``suncal calibrate`` does (thesis §2.4.4, §3.3).

    Args:
        data: a ``Dataset``, a dataset directory, a ``(frames, truth)`` tuple, or a frames array
            with ``truth=`` / ``platform_deg=``. Frames are ``[N, pixels]`` [ADU].
        sensor: the starting (nominal) sensor. Required for a rendered set, whose manifest holds
            the true sensor; otherwise the dataset's sensor (or the default) when None.
        params: the parameters to fit, a list or a comma-separated string of sensor-file keys
            and mounting keys (``rho_x, rho_y, phi, psi, h, n_glass, gap_long, gap_trans,
            tip_tilt, r1, r2, boresight, rx, ...``; see ``CALIBRATION_PARAMS``).
        truth: ``[N, 3]`` sun vectors in the truth frame (with an array ``data``).
        platform_deg: ``[N, 3]`` lab platform commands [deg] (with an array ``data``).
        algorithm: the peak estimator: ``"nlsq"``, ``"profile"``, ``"centroid"`` or ``"linear-phase"``.
        solver: ``"nelder-mead"`` (the thesis' fminsearch) or ``"gauss-newton"``.
        cost: ``"sum"`` of angular errors (eq 2.41) or ``"sum-sq"``.
        domain: ``"vector"`` (peak positions, the thesis) or ``"image"`` (raw frames).
        sigma: constant peak width [px] for NLSQ (default 1.15), or ``width_model``: an eq 3.4
            width-model TOML file.
        backend: ``"auto"``, ``"gpu"`` or ``"cpu"`` for NLSQ (and rendering in the image domain).
        refit: re-estimate the peaks once with the updated geometry when a fitted parameter
            shapes the peak fit (``psi, d_x, d_y, pixel_pitch, gaps``), as the command line does.
        bias_correction: remove the peak estimator's bias from the vector-domain parameters by
            indirect inference (the set rendered at the fit and estimated the same way), as the
            command line does by default; False tunes the parameters to this estimator's peaks.
        noise_check: compare the vector-domain residuals with the peak-noise model (the
            Cramér-Rao bound on rendered ideal frames: ``chi2_dof``, ``misfit``,
            ``std_errors_noise``); False leaves the model out (about a third of a calibration's
            CPU), as ``suncal calibrate --no-noise-check``: the same fit, those three None/False.

    Returns:
        a ``CalibrationResult`` (see its documentation).
    """
    frames = data
    if isinstance(data, (str, os.PathLike)):
        data = load_dataset(data)
    if isinstance(data, Dataset):
        if sensor is None:
            if data.sensor_is_manifest and data.rendered:
                raise ValueError(
                    f"{data.dir}: a rendered set's manifest holds its true sensor; give the starting "
                    "(nominal) sensor with sensor=... (e.g. suncal.Sensor.default())"
                )
            sensor = data.sensor
        frames, truth, platform_deg = data.frames, data.truth, data.platform_deg
        if truth is None and platform_deg is None:
            raise ValueError(f"{data.dir}: no truth.csv to calibrate against")
    elif isinstance(data, tuple):
        if len(data) != 2:
            raise ValueError("data as a tuple must be (frames, truth)")
        frames, truth = data
    d = _suncal._calibrate(
        sensor,
        frames,
        truth,
        platform_deg,
        params,
        algorithm,
        solver,
        cost,
        domain,
        sigma,
        None if width_model is None else os.fspath(width_model),
        backend,
        refit,
        bias_correction,
        noise_check,
    )
    order = [
        "x", "success", "status", "message", "fun", "cost_definition", "nit", "nfev", "njev", "stop_reason",
        "solver", "names", "x0", "std_errors", "std_errors_noise", "covariance", "correlations", "chi2_dof",
        "misfit", "warnings", "before", "after", "frames_used", "frames_total", "sensor",
    ]  # fmt: skip
    return CalibrationResult((k, d[k]) for k in order)
