"""Type stubs of suncal's Python API, with units.

Conventions: ``N`` frames or vectors; ``P`` = ``sensor.pixels``. Sun vectors are unit vectors
(any finite non-zero length is accepted and normalised as the CLI does) in the sensor frame
(boresight +z, ``s0z > 0`` in view) or, where named so, in the truth frame, which the sensor sees
through its ``[boresight]`` alignment. Peak positions ``m = [m_x1, m_x2, m_y1, m_y2]`` are pixel
coordinates [px]; frames are ADC counts [ADU]; sensor parameters are SI (metres, radians);
``fov_deg`` and ``platform_deg`` are degrees; errors are radians. ``sensor`` arguments take a
``Sensor``, a sensor file path, or None (the embedded default SS-411). ``backend``: ``"auto"``
(a hardware GPU, else the CPU twins), ``"gpu"`` (also a software adapter) or ``"cpu"``.
Bad input raises ``ValueError`` with the CLI's one-line message; a GPU failure ``RuntimeError``.
"""

import os
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

PathLike = Union[str, os.PathLike[str]]
SensorLike = Union["Sensor", PathLike, None]
ArrayLike = npt.ArrayLike

__version__: str
ESTIMATE_COLUMNS: List[str]
"""The columns of ``suncal estimate``'s CSV, the first keys of ``estimate``'s dict."""
ESTIMATE_STATUSES: List[str]
"""Every per-frame status of ``estimate`` (``ok``, ``no_peaks``, ``saturated``, ...)."""
CALIBRATION_PARAMS: List[str]
"""Every parameter ``calibrate`` can fit (canonical names)."""
PEAK_NAMES: List[str]
"""``["m_x1", "m_x2", "m_y1", "m_y2"]``: the order of the four logical peaks."""

class Sensor:
    """Every parameter of a sensor file, immutable; keys are attributes, sections dicts.

    The twelve calibration parameters (Table 2.1 / 3.2): ``phi`` [rad] array-mask rotation,
    ``psi`` [rad] array angle, ``rho_x``, ``rho_y`` [m] pixel 0's centre, ``h`` [m] glass
    thickness, ``d_x``, ``d_y`` [m] half slit spacings, ``n_glass`` refraction index,
    ``pixel_pitch`` [m], ``pixels`` (two chips of ``pixels / 2``), ``gap_long``, ``gap_trans`` [m]
    chip gaps. Sections (dicts): ``field`` (``fov_half_angle_deg`` [deg], ``overlap_px`` [px]),
    ``slits`` (``width``, ``length`` [m]), ``pixel`` (``active_length``, ``active_height`` [m]),
    ``mounting`` (lab platform: ``eta1``, ``eta2``, ``r1_y``, ``r1_z`` [rad], ``r2`` [rad, 3]),
    ``boresight`` (``rx``, ``ry``, ``rz`` [rad]: sensor frame = Rx Ry Rz truth frame),
    ``source`` (the solar disc or lamp) and ``detector`` (noise and ADC).
    """

    phi: float
    psi: float
    rho_x: float
    rho_y: float
    h: float
    d_x: float
    d_y: float
    n_glass: float
    pixel_pitch: float
    pixels: int
    gap_long: float
    gap_trans: float
    field: Dict[str, Any]
    slits: Dict[str, Any]
    pixel: Dict[str, Any]
    mounting: Dict[str, Any]
    boresight: Dict[str, Any]
    source: Dict[str, Any]
    detector: Dict[str, Any]

    def __init__(self, **changes: Any) -> None:
        """The embedded default SS-411 with ``changes`` applied (as ``replace``)."""
    @staticmethod
    def default() -> "Sensor":
        """The embedded default sensor (``assets/ss411.toml``, thesis Table 2.1 values)."""
    @staticmethod
    def from_toml(path: PathLike) -> "Sensor":
        """Read and validate a sensor file; errors name the file and key or line, as the CLI's."""
    @staticmethod
    def from_toml_str(text: str, name: str = "<string>") -> "Sensor":
        """Parse and validate sensor TOML text; ``name`` stands for the file in errors."""
    @staticmethod
    def from_dict(d: Dict[str, Any]) -> "Sensor":
        """A sensor from a dict shaped like a sensor file (the twelve keys required)."""
    def to_toml(self, path: Optional[PathLike] = None) -> str:
        """The complete sensor file text; also written (atomically) to ``path`` when given."""
    def to_dict(self) -> Dict[str, Any]:
        """Every key as a nested dict; ``Sensor.from_dict(s.to_dict()) == s``."""
    def keys(self) -> List[str]:
        """The top-level keys (parameters and sections)."""
    def replace(self, **changes: Any) -> "Sensor":
        """A validated copy with keys changed: ``replace(h=4.1e-3, mounting={"eta1": 1e-3})``.
        A dict merges into its section; dotted keys reach into one
        (``replace(**{"boresight.rz": 0.01})``)."""
    def __getattr__(self, name: str) -> Any: ...

def forward(sensor: SensorLike, s0: ArrayLike) -> Tuple[npt.NDArray[np.float64], List[str]]:
    """The forward model (f64), as ``suncal forward``.

    Args:
        s0: ``[N, 3]`` sun vectors in the sensor frame.
    Returns:
        ``m``: ``float64[N, 4]`` logical peak positions [px] (NaN where there is none), and a
        status per row: ``ok``, ``behind_sensor``, ``out_of_fov``, ``off_array``, ``in_gap``,
        ``invalid_input``.
    """

def inverse(sensor: SensorLike, m: ArrayLike) -> Tuple[npt.NDArray[np.float64], List[str]]:
    """The inverse model (f64), as ``suncal inverse``.

    Args:
        m: ``[N, 4]`` peak positions ``m_x1, m_x2, m_y1, m_y2`` [px].
    Returns:
        ``float64[N, 3]`` unit sun vectors in the sensor frame (NaN where there is none) and a
        status per row (``ok``, ``off_array``, ``in_gap``, ``out_of_fov``, ``no_solution``, ...).
    """

def fieldpoints(count: int, annuli: int, fov_deg: float) -> npt.NDArray[np.float64]:
    """The annulus calibration field points (eq 2.35-2.39), as ``suncal fieldpoints``.

    Args:
        count: total points M, the centre sample included.
        annuli: number of rings m.
        fov_deg: outer edge of the outermost ring, zeta_max [deg].
    Returns:
        ``float64[count, 3]`` unit sun vectors.
    """

def render(
    sensor: SensorLike,
    s0: ArrayLike,
    seed: int,
    noise: bool = True,
    first_id: int = 0,
    backend: str = "auto",
    optics_only: bool = False,
    sample_scale: int = 1,
) -> Tuple[npt.NDArray[np.uint16], npt.NDArray[np.float32]]:
    """Render one frame per sun vector, as ``suncal render --sun``.

    Args:
        s0: ``[N, 3]`` sun vectors in the truth frame; each frame shows the sun the sensor
            sees through its ``[boresight]`` alignment (zero by default: the frames coincide),
            the rule ``suncal render`` applies to its ``--sun`` rows.
        seed: seed of the noise draws.
        noise: shot and read noise on (off: ``frames`` is the rounded noise-free ADC output).
        first_id: id of the first frame; the noise of frame ``i`` depends only on
            ``(seed, first_id + i)``, so a dataset rendered in pieces equals one rendered whole.
        optics_only: direct light only (no stray light, ghost, gain pattern, dark charge, bias).
        sample_scale: multiplies the disc sample counts (1..=8; convergence studies).
    Returns:
        ``frames``: ``uint16[N, P]`` counts [ADU] (clamped to 65535), equal bit for bit to the
        CLI's ``frames.npy`` for the same seed and ids; ``ideal``: ``float32[N, P]`` noise-free
        frames [ADU] (``frames_ideal.npy``).
    """

def estimate(
    sensor: SensorLike,
    frames: ArrayLike,
    algorithm: str = "nlsq",
    sigma: Optional[float] = None,
    width_model: Optional[PathLike] = None,
    backend: str = "auto",
    truth: Optional[ArrayLike] = None,
    quantised: Optional[bool] = None,
) -> Dict[str, np.ndarray]:
    """Frames -> peaks -> sun vectors, as ``suncal estimate``.

    Args:
        frames: ``[N, P]`` frames [ADU]: integer counts (uint16 is read as is; any integer dtype
            adds the quantisation term to the noise model) or floats (float32 C-contiguous
            arrays are read in place).
        algorithm: ``"nlsq"`` or ``"profile"`` (GPU batch or CPU), ``"centroid"`` or ``"linear-phase"`` (CPU).
        sigma: constant peak width [px] (default 1.15), or ``width_model``: an eq 3.4 TOML file.
        truth: ``[N, 3]`` truth-frame sun vectors (seen through the sensor's boresight
            alignment) for ``err_rad``; NaN without.
        quantised: override the integer-counts rule above.
    Returns:
        a dict of ``N``-long arrays with the CSV's columns ``id`` (int64), ``status`` (str),
        ``peaks`` (int64), ``m_x1, m_x2, m_y1, m_y2`` [px], ``s0x, s0y, s0z`` (unit vector,
        sensor frame), ``err_rad`` [rad], ``iterations`` (int64), ``residual_rms`` (NLSQ [ADU],
        linear phase [rad]); empty CSV cells are NaN. Also ``m`` ``[N, 4]`` and ``s0`` ``[N, 3]``.
    """

def backend_info(backend: str = "auto") -> Dict[str, str]:
    """What ``backend`` resolves to: ``{"engine": "gpu" | "cpu", "reason": ...}``."""

class Dataset:
    """A dataset directory in memory; see ``load_dataset``."""

    frames: np.ndarray
    """``uint16[N, P]`` counts [ADU] (``float32`` for a float set)."""
    sensor: Sensor
    truth: Optional[npt.NDArray[np.float64]]
    """``[N, 3]`` unit sun vectors in the truth frame (sun-vector sets)."""
    platform_deg: Optional[npt.NDArray[np.float64]]
    """``[N, 3]`` lab platform commands a1, a2, a3 [deg] (lab sets)."""
    sun_sensor: Optional[npt.NDArray[np.float64]]
    """``[N, 3]`` the sun each frame shows, sensor frame (what estimates are scored against)."""
    ideal: Optional[npt.NDArray[np.float32]]
    """``[N, P]`` noise-free frames [ADU] when ``frames_ideal.npy`` exists."""
    dir: Optional[str]
    notes: List[str]
    manifest: Optional[Dict[str, Any]]
    sensor_is_manifest: bool
    @property
    def rendered(self) -> bool: ...
    def __len__(self) -> int: ...

def load_dataset(dir: PathLike, sensor: SensorLike = None) -> Dataset:
    """Read a dataset directory (``frames.npy`` or ``frames_ideal.npy``, optional ``truth.csv``
    and ``manifest.json``); ``sensor`` overrides the manifest's sensor."""

def save_dataset(
    dir: PathLike,
    frames: Any = None,
    truth: Optional[ArrayLike] = None,
    sensor: SensorLike = None,
    *,
    ideal: Optional[ArrayLike] = None,
    platform_deg: Optional[ArrayLike] = None,
    force: bool = False,
    render: Optional[Dict[str, Any]] = None,
    backend: Optional[str] = None,
) -> str:
    """Write a dataset directory every ``suncal`` command reads (atomically; an existing one
    only with ``force``): ``frames.npy`` (``[N, P]`` counts [ADU], integers as uint16, floats as
    float32; or pass a ``Dataset``), ``frames_ideal.npy`` (``ideal``), ``truth.csv`` (``truth``
    ``[N, 3]`` truth-frame sun vectors, or ``platform_deg`` ``[N, 3]`` [deg]), ``manifest.json``
    (``sensor``; ``render={"seed": S, ...}`` and ``backend`` recorded when given)."""

class CalibrationResult(Dict[str, Any]):
    """Like ``scipy.optimize.OptimizeResult``: a dict whose keys are attributes."""

    x: npt.NDArray[np.float64]
    """Fitted values of ``names``, each in its own unit (m, rad, or none for ``n_glass``)."""
    x0: npt.NDArray[np.float64]
    names: List[str]
    std_errors: npt.NDArray[np.float64]
    """Standard errors, the parameters' units (NaN where not identifiable)."""
    covariance: npt.NDArray[np.float64]
    correlations: npt.NDArray[np.float64]
    fun: float
    """Final cost, as ``cost_definition`` says (Gauss-Newton, image domain: ``0.5 * sum(r**2)``)."""
    cost_definition: str
    nit: int
    nfev: int
    """Cost or residual-vector evaluations the solver requested (not those inside a Jacobian)."""
    njev: int
    """Jacobian evaluations the solver requested."""
    success: bool
    """A convergence test held (``status > 0``)."""
    status: int
    """2: converged; 0: stopped at the iteration cap; -1: any other stop."""
    message: str
    stop_reason: str
    solver: str
    std_errors_noise: Optional[npt.NDArray[np.float64]]
    """Standard errors from the noise model alone (``std_errors`` are scaled by the residuals)."""
    chi2_dof: Optional[float]
    """Residuals against the noise model: about 1 when the model fits."""
    misfit: bool
    warnings: List[str]
    before: Dict[str, float]
    """Angular errors [rad] at the start: count, failed, mean, rms, p95, max."""
    after: Dict[str, float]
    frames_used: int
    frames_total: int
    sensor: Sensor
    """The calibrated sensor (boresight alignment written into it)."""

def calibrate(
    data: Any,
    sensor: SensorLike = None,
    params: Union[str, Sequence[str], None] = None,
    *,
    truth: Optional[ArrayLike] = None,
    platform_deg: Optional[ArrayLike] = None,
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
    """Fit sensor and mounting parameters to the truth, as ``suncal calibrate``.

    ``data``: a ``Dataset``, a dataset directory, ``(frames, truth)``, or frames with
    ``truth=`` / ``platform_deg=``. ``sensor``: the starting (nominal) sensor (required for a
    rendered set). ``params``: e.g. ``["rho_x", "rho_y", "phi", "psi", "h", "rx", "ry"]`` or
    ``"h,n_glass,tip_tilt,r1,r2"`` (see ``CALIBRATION_PARAMS``). ``solver``: ``"nelder-mead"``
    or ``"gauss-newton"``; ``cost``: ``"sum"`` or ``"sum-sq"``; ``domain``: ``"vector"`` or
    ``"image"``; ``sigma`` [px] / ``width_model``: NLSQ peak widths. ``noise_check=False``
    leaves out the vector domain's peak-noise model (``chi2_dof``, ``std_errors_noise`` None).
    """
