"""Datasheet IMU presets: ``get_preset(name) -> ImuModel``.

Conventions used to turn datasheet figures into :class:`imu.model.ImuModel` settings:

* "± initial tolerance" figures (zero-rate offset, zero-g offset, sensitivity, cross-axis) are read as 3σ
  production bounds: 1σ = tolerance / 3. Temperature drifts quoted as a total over a temperature span are
  divided by the span.
* Bias instability B is the datasheet's "in-run bias stability" (Allan minimum) where the datasheet gives
  one; consumer parts (MPU-6050, ICM-20948) do not, and an assumed typical figure is used (marked
  *assumed*).
* Rate / bias random walk is rarely on a datasheet. Unless a source gives it (EuRoC/Kalibr), it is set by
  one documented rule (*assumed*): the RRW line K·√(τ/3) meets the bias floor 0.664·B at τ = 1000·τc, where
  τc = (N / 0.664·B)² is where white noise meets the floor. The Gauss–Markov time constants of the floor are
  τc, 10·τc, 100·τc, 1000·τc (floor flat from 2·τc to 1000·τc, where the random walk takes over). The Allan
  minimum is then a clean bias-instability plateau near τ ≈ 32·τc (σ_min ≈ 1.03 × 0.664·B), as in published
  Allan plots of these parts.
* Ranges and LSBs are those of the configuration named in each preset's notes.

The presets are one table (:data:`PRESETS`) of datasheet rows (:class:`Datasheet`, ± tolerances as printed,
in SI units), turned into models by one rule (:func:`model_from_datasheet`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from fusion.conventions import GRAVITY_M_S2
from fusion.errors import RigInputError
from imu.model import DEG, DEG_H, AccelModel, GyroModel, ImuModel, TemperatureProfile, log_spaced_times

__all__ = [
    "DEFAULT_PRESET",
    "PRESETS",
    "PRESET_NAMES",
    "Datasheet",
    "SensorSheet",
    "floor_design",
    "get_preset",
    "model_from_datasheet",
]

MG = 1e-3 * GRAVITY_M_S2
"""One milli-g in m/s²."""
UG = 1e-6 * GRAVITY_M_S2
"""One micro-g in m/s²."""
ROOT_HOUR = 60.0
"""√(1 h) in √s: a random walk in unit/√h is (that / 60) unit/√s."""

RRW_CROSSING_FACTOR = 1000.0
"""Assumed-RRW rule: the random-walk line meets the bias floor at this multiple of τc."""


def floor_design(noise_density: float, bias_instability: float) -> tuple[tuple[float, ...], float]:
    """(Gauss–Markov time constants (s), assumed random walk (unit/√s)) for white noise density ``noise_density``
    (unit/√Hz) and bias instability ``bias_instability`` (unit), by the rule in the module docstring."""
    floor = 0.664 * bias_instability
    tau_c = (noise_density / floor) ** 2 if noise_density > 0 else 1.0
    times = log_spaced_times(tau_c, RRW_CROSSING_FACTOR * tau_c, per_decade=1)
    k = floor * math.sqrt(3.0 / (RRW_CROSSING_FACTOR * tau_c))
    return times, k


def _tol(x: float) -> float:
    """1σ from a ± datasheet tolerance (read as 3σ)."""
    return x / 3.0


@dataclass(frozen=True)
class SensorSheet:
    """One sensor triad's datasheet figures, SI units (gyro: rad/s; accelerometer: m/s²); ``±`` = as printed
    (3σ, see the module docstring)."""

    noise_density: float
    """White noise density, unit/√Hz."""
    bias_instability: float
    """In-run bias stability (Allan minimum), unit; 0: no flicker floor."""
    turn_on_bias: float
    """± initial offset, unit."""
    scale_factor_ppm: float
    """± sensitivity tolerance, ppm."""
    misalignment_rad: float
    """± cross-axis sensitivity / misalignment, rad."""
    range: float
    """Full-scale range, unit."""
    bandwidth_hz: float
    """Low-pass bandwidth, Hz."""
    lsb: float
    """Quantisation step, unit (0: none)."""
    temp_coeff_per_c: float
    """± offset drift per °C, unit/°C."""
    random_walk: float | None = None
    """Rate / bias random walk, unit/s/√Hz; None: the assumed rule (:func:`floor_design`)."""
    g_sensitivity: float = 0.0
    """Gyro only: linear-acceleration sensitivity, (rad/s)/(m/s²)."""


@dataclass(frozen=True)
class Datasheet:
    """One preset: its datasheet rows and test conditions."""

    gyro: SensorSheet | None
    """Gyro figures (None: an ideal gyro)."""
    accel: SensorSheet | None
    """Accelerometer figures (None: an ideal accelerometer)."""
    source: str
    """Short citation."""
    notes: str
    """Where each figure comes from and what is assumed."""
    nominal_rate_hz: float = 400.0
    """Sample rate used by default, Hz."""
    temperature: TemperatureProfile = field(default_factory=TemperatureProfile)
    """Warm-up profile of the simulated part."""


def _floor(sheet: SensorSheet) -> tuple[tuple[float, ...], float]:
    times, k = floor_design(sheet.noise_density, sheet.bias_instability) if sheet.bias_instability > 0 else ((), 0.0)
    return times, k if sheet.random_walk is None else sheet.random_walk


def model_from_datasheet(name: str, sheet: Datasheet) -> ImuModel:
    """The :class:`ImuModel` of a datasheet row, by the conventions of the module docstring."""
    gyro = GyroModel()
    if sheet.gyro is not None:
        g = sheet.gyro
        t_g, k_g = _floor(g)
        gyro = GyroModel(
            noise_density_rad_s_rthz=g.noise_density,
            bias_instability_rad_s=g.bias_instability,
            bias_correlation_times_s=t_g,
            rate_random_walk_rad_s2_rthz=k_g,
            turn_on_bias_rad_s=_tol(g.turn_on_bias),
            scale_factor_ppm=_tol(g.scale_factor_ppm),
            misalignment_rad=_tol(g.misalignment_rad),
            g_sensitivity_rad_s_per_m_s2=g.g_sensitivity,
            range_rad_s=g.range,
            bandwidth_hz=g.bandwidth_hz,
            lsb_rad_s=g.lsb,
            temp_coeff_rad_s_per_c=_tol(g.temp_coeff_per_c),
        )
    accel = AccelModel()
    if sheet.accel is not None:
        a = sheet.accel
        t_a, k_a = _floor(a)
        accel = AccelModel(
            noise_density_m_s2_rthz=a.noise_density,
            bias_instability_m_s2=a.bias_instability,
            bias_correlation_times_s=t_a,
            bias_random_walk_m_s3_rthz=k_a,
            turn_on_bias_m_s2=_tol(a.turn_on_bias),
            scale_factor_ppm=_tol(a.scale_factor_ppm),
            misalignment_rad=_tol(a.misalignment_rad),
            range_m_s2=a.range,
            bandwidth_hz=a.bandwidth_hz,
            lsb_m_s2=a.lsb,
            temp_coeff_m_s2_per_c=_tol(a.temp_coeff_per_c),
        )
    return ImuModel(
        name=name,
        gyro=gyro,
        accel=accel,
        temperature=sheet.temperature,
        nominal_rate_hz=sheet.nominal_rate_hz,
        source=sheet.source,
    )


_ADIS16448_GYRO = SensorSheet(
    noise_density=0.66 * DEG / ROOT_HOUR,
    bias_instability=14.5 * DEG_H,
    turn_on_bias=0.2 * DEG,
    scale_factor_ppm=10_000.0,
    misalignment_rad=0.05 * DEG,
    range=1000.0 * DEG,
    bandwidth_hz=330.0,
    lsb=0.04 * DEG,
    temp_coeff_per_c=0.005 * DEG,
    g_sensitivity=0.01 * DEG / GRAVITY_M_S2,
)
_ADIS16448_ACCEL = SensorSheet(
    noise_density=0.11 / ROOT_HOUR,
    bias_instability=0.25 * MG,
    turn_on_bias=16.0 * MG,
    scale_factor_ppm=5_000.0,
    misalignment_rad=0.035 * DEG,
    range=18.0 * GRAVITY_M_S2,
    bandwidth_hz=330.0,
    lsb=0.833 * MG,
    temp_coeff_per_c=0.2 * MG,
)
_ADIS16448_TEMPERATURE = TemperatureProfile(start_c=25.0, final_c=30.0, time_constant_s=900.0, ref_c=25.0)

PRESETS: dict[str, Datasheet] = {
    "mpu6050": Datasheet(
        gyro=SensorSheet(
            noise_density=0.005 * DEG,
            bias_instability=15.0 * DEG_H,
            turn_on_bias=20.0 * DEG,
            scale_factor_ppm=30_000.0,
            misalignment_rad=0.02,
            range=250.0 * DEG,
            bandwidth_hz=42.0,
            lsb=DEG / 131.0,
            temp_coeff_per_c=20.0 * DEG / 125.0,
            g_sensitivity=0.1 * DEG / GRAVITY_M_S2,
        ),
        accel=SensorSheet(
            noise_density=400.0 * UG,
            bias_instability=0.1 * MG,
            turn_on_bias=50.0 * MG,
            scale_factor_ppm=30_000.0,
            misalignment_rad=0.02,
            range=2.0 * GRAVITY_M_S2,
            bandwidth_hz=44.0,
            lsb=GRAVITY_M_S2 / 16384.0,
            temp_coeff_per_c=35.0 * MG / 70.0,
        ),
        temperature=TemperatureProfile(start_c=25.0, final_c=35.0, time_constant_s=600.0, ref_c=25.0),
        nominal_rate_hz=400.0,
        source="InvenSense PS-MPU-6000A-00 rev 3.4",
        notes=(
            'InvenSense MPU-6050 (consumer 6-axis MEMS), gyro ±250 °/s, accel ±2 g, DLPF_CFG = 3 (42/44 Hz).\n\n'
            'Source: InvenSense "MPU-6000 and MPU-6050 Product Specification", PS-MPU-6000A-00 rev 3.4 (2013), '
            '§6.1–6.2: gyro sensitivity 131 LSB/(°/s), tolerance ±3 %, cross-axis ±2 %, initial ZRO ±20 °/s, ZRO '
            'drift ±20 °/s over −40…85 °C, linear-acceleration sensitivity 0.1 °/s/g, rate noise density 0.005 '
            '°/s/√Hz; accel 16384 LSB/g, tolerance ±3 %, cross-axis ±2 %, zero-g ±50 mg (x, y), drift ±35 mg over '
            '0…70 °C, noise 400 µg/√Hz. Bias instability (assumed, not in the datasheet): gyro 15 °/h, accel 0.1 '
            'mg, typical of published Allan analyses of this part. Random walks: assumed rule (module docstring).'
        ),
    ),
    "icm20948": Datasheet(
        gyro=SensorSheet(
            noise_density=0.015 * DEG,
            bias_instability=10.0 * DEG_H,
            turn_on_bias=5.0 * DEG,
            scale_factor_ppm=15_000.0,
            misalignment_rad=0.02,
            range=250.0 * DEG,
            bandwidth_hz=51.2,
            lsb=DEG / 131.0,
            temp_coeff_per_c=0.05 * DEG,
        ),
        accel=SensorSheet(
            noise_density=230.0 * UG,
            bias_instability=0.05 * MG,
            turn_on_bias=50.0 * MG,
            scale_factor_ppm=5_000.0,
            misalignment_rad=0.02,
            range=2.0 * GRAVITY_M_S2,
            bandwidth_hz=50.4,
            lsb=GRAVITY_M_S2 / 16384.0,
            temp_coeff_per_c=0.80 * MG,
        ),
        temperature=TemperatureProfile(start_c=25.0, final_c=33.0, time_constant_s=600.0, ref_c=25.0),
        nominal_rate_hz=400.0,
        source="TDK InvenSense DS-000189 rev 1.3",
        notes=(
            'TDK InvenSense ICM-20948 (9-axis consumer MEMS), gyro ±250 dps, accel ±2 g, DLPF ≈ 51 Hz.\n\n'
            'Source: TDK InvenSense "ICM-20948 Datasheet", DS-000189 rev 1.3 (2017), §3.1–3.2: gyro 131 LSB/dps, '
            'sensitivity tolerance ±1.5 %, cross-axis ±2 %, initial ZRO ±5 dps, ZRO vs temperature ±0.05 dps/°C, '
            'rate noise density 0.015 dps/√Hz; accel 16384 LSB/g, tolerance ±0.5 %, cross-axis ±2 %, zero-g ±50 '
            'mg (assumed, board level), zero-g vs temperature ±0.80 mg/°C, noise 230 µg/√Hz. Bias instability '
            '(assumed, not in the datasheet): gyro 10 °/h, accel 0.05 mg. Random walks: assumed rule (module '
            'docstring).'
        ),
    ),
    "bmi088": Datasheet(
        gyro=SensorSheet(
            noise_density=0.014 * DEG,
            bias_instability=2.0 * DEG_H,
            turn_on_bias=1.0 * DEG,
            scale_factor_ppm=10_000.0,
            misalignment_rad=0.01,
            range=2000.0 * DEG,
            bandwidth_hz=47.0,
            lsb=DEG / 16.384,
            temp_coeff_per_c=0.015 * DEG,
            g_sensitivity=0.1 * DEG / GRAVITY_M_S2,
        ),
        accel=SensorSheet(
            noise_density=175.0 * UG,
            bias_instability=0.04 * MG,
            turn_on_bias=20.0 * MG,
            scale_factor_ppm=5_000.0,
            misalignment_rad=0.005,
            range=6.0 * GRAVITY_M_S2,
            bandwidth_hz=145.0,
            lsb=6.0 * GRAVITY_M_S2 / 32768.0,
            temp_coeff_per_c=0.2 * MG,
        ),
        temperature=TemperatureProfile(start_c=25.0, final_c=32.0, time_constant_s=600.0, ref_c=25.0),
        nominal_rate_hz=400.0,
        source="Bosch Sensortec BST-BMI088-DS001",
        notes=(
            'Bosch BMI088 (vibration-robust MEMS, PX4 flight controllers), gyro ±2000 °/s, accel ±6 g, ODR 400 '
            'Hz.\n\n'
            'Source: Bosch Sensortec "BMI088 6-axis Motion Tracking for High-performance Applications", data '
            'sheet BST-BMI088-DS001 (rev 1.x): gyro 16.384 LSB/(°/s) at ±2000 °/s, zero-rate offset ±1 °/s, '
            'offset vs temperature ±0.015 °/s/K, bias stability 2 °/h, noise density 0.014 °/s/√Hz, sensitivity '
            'tolerance ±1 %, cross-axis ±1 %, g-sensitivity 0.1 °/s/g (assumed typical); filter at ODR 400 Hz: 47 '
            'Hz. Accel 16-bit over ±6 g, zero-g offset ±20 mg, offset vs temperature ±0.2 mg/K, noise density 175 '
            'µg/√Hz, sensitivity ±0.5 %, cross-axis ±0.5 %, normal filter at ODR 400 Hz ≈ 145 Hz. Accel bias '
            'instability (assumed) 0.04 mg. Random walks: assumed rule (module docstring).'
        ),
    ),
    "adis16448": Datasheet(
        gyro=_ADIS16448_GYRO,
        accel=_ADIS16448_ACCEL,
        temperature=_ADIS16448_TEMPERATURE,
        nominal_rate_hz=200.0,
        source="Analog Devices ADIS16448 data sheet Rev. F",
        notes=(
            'Analog Devices ADIS16448 (industrial MEMS IMU, factory calibrated), ±1000 °/s, ±18 g, 330 Hz '
            'bandwidth.\n\n'
            'Source: Analog Devices "ADIS16448 Compact, Precision Ten Degrees of Freedom Inertial Sensor" data '
            'sheet (Rev. F), specifications table: gyro in-run bias stability 14.5 °/h, angular random walk 0.66 '
            '°/√h, 0.04 °/s/LSB, initial bias ±0.2 °/s (assumed 3σ), linear-acceleration effect 0.01 °/s/g, axis '
            'misalignment ±0.05°, sensitivity ±1 %; accel in-run bias stability 0.25 mg, velocity random walk '
            '0.11 m/s/√h, 0.833 mg/LSB, ±16 mg initial bias, misalignment ±0.035°. Sensor bandwidth 330 Hz; '
            'output rate 819.2 SPS, here 200 Hz as in EuRoC. Random walks: assumed rule (module docstring). For '
            'the EuRoC/Kalibr noise figures of the same sensor see :func:`adis16448_euroc`.'
        ),
    ),
    "adis16448-euroc": Datasheet(
        gyro=replace(_ADIS16448_GYRO, noise_density=1.6968e-4, bias_instability=0.0, random_walk=1.9393e-5),
        accel=replace(_ADIS16448_ACCEL, noise_density=2.0e-3, bias_instability=0.0, random_walk=3.0e-3),
        temperature=_ADIS16448_TEMPERATURE,
        nominal_rate_hz=200.0,
        source="EuRoC MAV dataset sensor.yaml (Kalibr), Burri et al. 2016",
        notes=(
            "The ADIS16448 with the EuRoC MAV dataset's Kalibr noise figures (white noise + bias random walk "
            'only).\n\n'
            'Source: Burri et al., "The EuRoC micro aerial vehicle datasets", IJRR 35(10), 2016, sensor.yaml of '
            'the dataset (Kalibr IMU model): gyroscope_noise_density 1.6968e-4 rad/s/√Hz, gyroscope_random_walk '
            '1.9393e-5 rad/s²/√Hz, accelerometer_noise_density 2.0e-3 m/s²/√Hz, accelerometer_random_walk 3.0e-3 '
            "m/s³/√Hz. Kalibr's model has no flicker (bias-instability) term, so it is 0 here; the random walks "
            'are deliberately inflated (Kalibr practice) and dominate the Allan minimum. Other terms as '
            ':func:`adis16448`.'
        ),
    ),
    "hg4930": Datasheet(
        gyro=SensorSheet(
            noise_density=0.04 * DEG / ROOT_HOUR,
            bias_instability=0.25 * DEG_H,
            turn_on_bias=7.0 * DEG_H,
            scale_factor_ppm=300.0,
            misalignment_rad=0.01 * DEG,
            range=200.0 * DEG,
            bandwidth_hz=100.0,
            lsb=0.0,
            temp_coeff_per_c=0.005 * DEG_H,
            g_sensitivity=0.001 * DEG / GRAVITY_M_S2,
        ),
        accel=SensorSheet(
            noise_density=0.03 / ROOT_HOUR,
            bias_instability=0.025 * MG,
            turn_on_bias=1.7 * MG,
            scale_factor_ppm=300.0,
            misalignment_rad=0.01 * DEG,
            range=20.0 * GRAVITY_M_S2,
            bandwidth_hz=100.0,
            lsb=0.0,
            temp_coeff_per_c=1.0 * UG,
        ),
        temperature=TemperatureProfile(start_c=25.0, final_c=30.0, time_constant_s=900.0, ref_c=25.0),
        nominal_rate_hz=200.0,
        source="Honeywell HG4930 product sheet N61-1637-000-000",
        notes=(
            'Honeywell HG4930 (tactical-grade MEMS IMU), ±200 °/s, ±20 g, 600 Hz output (here 200 Hz).\n\n'
            'Source: Honeywell "HG4930 MEMS Inertial Measurement Unit" product sheet (N61-1637-000-000): gyro '
            'in-run bias stability 0.25 °/h, angle random walk 0.04 °/√h, bias repeatability 7 °/h (used as 3σ '
            'turn-on bias), scale factor 300 ppm (3σ); accel in-run bias stability 0.025 mg, velocity random walk '
            '0.03 m/s/√h, bias repeatability 1.7 mg, scale factor 300 ppm. Bandwidth, LSB, g-sensitivity and '
            'temperature coefficients are not on the sheet: compensated-output values assumed (bandwidth 100 Hz, '
            '32-bit-like LSB = none, 0.001 °/s/g, residual tempco 0.005 °/h/°C and 1 µg/°C). Random walks: '
            'assumed rule (module docstring).'
        ),
    ),
    "ideal": Datasheet(gyro=None, accel=None, source="no errors", notes=(
            'A perfect IMU: no noise, bias, scale, misalignment, range limit, filter or quantisation.'
        ), nominal_rate_hz=400.0),
}
"""Every preset by name, in order from low-cost to ideal."""

PRESET_NAMES: tuple[str, ...] = tuple(PRESETS)
"""All preset names, in order from low-cost to ideal."""
DEFAULT_PRESET = "mpu6050"
"""The default for `rig simulate --imu` (a low-cost MEMS part)."""


def get_preset(name: str) -> ImuModel:
    """The :class:`ImuModel` of preset ``name`` (one of :data:`PRESET_NAMES`); RigInputError otherwise."""
    try:
        sheet = PRESETS[name]
    except KeyError:
        raise RigInputError(f"unknown IMU preset {name!r}; choose one of {', '.join(PRESET_NAMES)}") from None
    return model_from_datasheet(name, sheet)
