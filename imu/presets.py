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
* Ranges and LSBs are those of the configuration named in each docstring.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from fusion.conventions import GRAVITY_M_S2
from fusion.errors import RigInputError
from imu.model import DEG, DEG_H, AccelModel, GyroModel, ImuModel, TemperatureProfile, log_spaced_times

__all__ = ["DEFAULT_PRESET", "PRESET_NAMES", "floor_design", "get_preset"]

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


def mpu6050() -> ImuModel:
    """InvenSense MPU-6050 (consumer 6-axis MEMS), gyro ±250 °/s, accel ±2 g, DLPF_CFG = 3 (42/44 Hz).

    Source: InvenSense "MPU-6000 and MPU-6050 Product Specification", PS-MPU-6000A-00 rev 3.4 (2013), §6.1–6.2:
    gyro sensitivity 131 LSB/(°/s), tolerance ±3 %, cross-axis ±2 %, initial ZRO ±20 °/s, ZRO drift ±20 °/s over
    −40…85 °C, linear-acceleration sensitivity 0.1 °/s/g, rate noise density 0.005 °/s/√Hz; accel 16384 LSB/g,
    tolerance ±3 %, cross-axis ±2 %, zero-g ±50 mg (x, y), drift ±35 mg over 0…70 °C, noise 400 µg/√Hz.
    Bias instability (assumed, not in the datasheet): gyro 15 °/h, accel 0.1 mg, typical of published Allan
    analyses of this part. Random walks: assumed rule (module docstring).
    """
    n_g, b_g = 0.005 * DEG, 15.0 * DEG_H
    n_a, b_a = 400.0 * UG, 0.1 * MG
    t_g, k_g = floor_design(n_g, b_g)
    t_a, k_a = floor_design(n_a, b_a)
    return ImuModel(
        name="mpu6050",
        gyro=GyroModel(
            noise_density_rad_s_rthz=n_g,
            bias_instability_rad_s=b_g,
            bias_correlation_times_s=t_g,
            rate_random_walk_rad_s2_rthz=k_g,
            turn_on_bias_rad_s=_tol(20.0 * DEG),
            scale_factor_ppm=_tol(0.03) * 1e6,
            misalignment_rad=_tol(0.02),
            g_sensitivity_rad_s_per_m_s2=0.1 * DEG / GRAVITY_M_S2,
            range_rad_s=250.0 * DEG,
            bandwidth_hz=42.0,
            lsb_rad_s=DEG / 131.0,
            temp_coeff_rad_s_per_c=_tol(20.0 * DEG / 125.0),
        ),
        accel=AccelModel(
            noise_density_m_s2_rthz=n_a,
            bias_instability_m_s2=b_a,
            bias_correlation_times_s=t_a,
            bias_random_walk_m_s3_rthz=k_a,
            turn_on_bias_m_s2=_tol(50.0 * MG),
            scale_factor_ppm=_tol(0.03) * 1e6,
            misalignment_rad=_tol(0.02),
            range_m_s2=2.0 * GRAVITY_M_S2,
            bandwidth_hz=44.0,
            lsb_m_s2=GRAVITY_M_S2 / 16384.0,
            temp_coeff_m_s2_per_c=_tol(35.0 * MG / 70.0),
        ),
        temperature=TemperatureProfile(start_c=25.0, final_c=35.0, time_constant_s=600.0, ref_c=25.0),
        nominal_rate_hz=400.0,
        source="InvenSense PS-MPU-6000A-00 rev 3.4",
    )


def icm20948() -> ImuModel:
    """TDK InvenSense ICM-20948 (9-axis consumer MEMS), gyro ±250 dps, accel ±2 g, DLPF ≈ 51 Hz.

    Source: TDK InvenSense "ICM-20948 Datasheet", DS-000189 rev 1.3 (2017), §3.1–3.2: gyro 131 LSB/dps,
    sensitivity tolerance ±1.5 %, cross-axis ±2 %, initial ZRO ±5 dps, ZRO vs temperature ±0.05 dps/°C, rate
    noise density 0.015 dps/√Hz; accel 16384 LSB/g, tolerance ±0.5 %, cross-axis ±2 %, zero-g ±50 mg (assumed,
    board level), zero-g vs temperature ±0.80 mg/°C, noise 230 µg/√Hz. Bias instability (assumed, not in the
    datasheet): gyro 10 °/h, accel 0.05 mg. Random walks: assumed rule (module docstring).
    """
    n_g, b_g = 0.015 * DEG, 10.0 * DEG_H
    n_a, b_a = 230.0 * UG, 0.05 * MG
    t_g, k_g = floor_design(n_g, b_g)
    t_a, k_a = floor_design(n_a, b_a)
    return ImuModel(
        name="icm20948",
        gyro=GyroModel(
            noise_density_rad_s_rthz=n_g,
            bias_instability_rad_s=b_g,
            bias_correlation_times_s=t_g,
            rate_random_walk_rad_s2_rthz=k_g,
            turn_on_bias_rad_s=_tol(5.0 * DEG),
            scale_factor_ppm=_tol(0.015) * 1e6,
            misalignment_rad=_tol(0.02),
            g_sensitivity_rad_s_per_m_s2=0.0,
            range_rad_s=250.0 * DEG,
            bandwidth_hz=51.2,
            lsb_rad_s=DEG / 131.0,
            temp_coeff_rad_s_per_c=_tol(0.05 * DEG),
        ),
        accel=AccelModel(
            noise_density_m_s2_rthz=n_a,
            bias_instability_m_s2=b_a,
            bias_correlation_times_s=t_a,
            bias_random_walk_m_s3_rthz=k_a,
            turn_on_bias_m_s2=_tol(50.0 * MG),
            scale_factor_ppm=_tol(0.005) * 1e6,
            misalignment_rad=_tol(0.02),
            range_m_s2=2.0 * GRAVITY_M_S2,
            bandwidth_hz=50.4,
            lsb_m_s2=GRAVITY_M_S2 / 16384.0,
            temp_coeff_m_s2_per_c=_tol(0.80 * MG),
        ),
        temperature=TemperatureProfile(start_c=25.0, final_c=33.0, time_constant_s=600.0, ref_c=25.0),
        nominal_rate_hz=400.0,
        source="TDK InvenSense DS-000189 rev 1.3",
    )


def bmi088() -> ImuModel:
    """Bosch BMI088 (vibration-robust MEMS, PX4 flight controllers), gyro ±2000 °/s, accel ±6 g, ODR 400 Hz.

    Source: Bosch Sensortec "BMI088 6-axis Motion Tracking for High-performance Applications", data sheet
    BST-BMI088-DS001 (rev 1.x): gyro 16.384 LSB/(°/s) at ±2000 °/s, zero-rate offset ±1 °/s, offset vs
    temperature ±0.015 °/s/K, bias stability 2 °/h, noise density 0.014 °/s/√Hz, sensitivity tolerance ±1 %,
    cross-axis ±1 %, g-sensitivity 0.1 °/s/g (assumed typical); filter at ODR 400 Hz: 47 Hz. Accel 16-bit over
    ±6 g, zero-g offset ±20 mg, offset vs temperature ±0.2 mg/K, noise density 175 µg/√Hz, sensitivity ±0.5 %,
    cross-axis ±0.5 %, normal filter at ODR 400 Hz ≈ 145 Hz. Accel bias instability (assumed) 0.04 mg.
    Random walks: assumed rule (module docstring).
    """
    n_g, b_g = 0.014 * DEG, 2.0 * DEG_H
    n_a, b_a = 175.0 * UG, 0.04 * MG
    t_g, k_g = floor_design(n_g, b_g)
    t_a, k_a = floor_design(n_a, b_a)
    return ImuModel(
        name="bmi088",
        gyro=GyroModel(
            noise_density_rad_s_rthz=n_g,
            bias_instability_rad_s=b_g,
            bias_correlation_times_s=t_g,
            rate_random_walk_rad_s2_rthz=k_g,
            turn_on_bias_rad_s=_tol(1.0 * DEG),
            scale_factor_ppm=_tol(0.01) * 1e6,
            misalignment_rad=_tol(0.01),
            g_sensitivity_rad_s_per_m_s2=0.1 * DEG / GRAVITY_M_S2,
            range_rad_s=2000.0 * DEG,
            bandwidth_hz=47.0,
            lsb_rad_s=DEG / 16.384,
            temp_coeff_rad_s_per_c=_tol(0.015 * DEG),
        ),
        accel=AccelModel(
            noise_density_m_s2_rthz=n_a,
            bias_instability_m_s2=b_a,
            bias_correlation_times_s=t_a,
            bias_random_walk_m_s3_rthz=k_a,
            turn_on_bias_m_s2=_tol(20.0 * MG),
            scale_factor_ppm=_tol(0.005) * 1e6,
            misalignment_rad=_tol(0.005),
            range_m_s2=6.0 * GRAVITY_M_S2,
            bandwidth_hz=145.0,
            lsb_m_s2=6.0 * GRAVITY_M_S2 / 32768.0,
            temp_coeff_m_s2_per_c=_tol(0.2 * MG),
        ),
        temperature=TemperatureProfile(start_c=25.0, final_c=32.0, time_constant_s=600.0, ref_c=25.0),
        nominal_rate_hz=400.0,
        source="Bosch Sensortec BST-BMI088-DS001",
    )


def _adis16448_base(name: str, gyro_n: float, gyro_k: float | None, accel_n: float, accel_k: float | None,
                    gyro_b: float, accel_b: float, source: str) -> ImuModel:
    t_g, k_g = floor_design(gyro_n, gyro_b) if gyro_b > 0 else ((), 0.0)
    t_a, k_a = floor_design(accel_n, accel_b) if accel_b > 0 else ((), 0.0)
    return ImuModel(
        name=name,
        gyro=GyroModel(
            noise_density_rad_s_rthz=gyro_n,
            bias_instability_rad_s=gyro_b,
            bias_correlation_times_s=t_g,
            rate_random_walk_rad_s2_rthz=k_g if gyro_k is None else gyro_k,
            turn_on_bias_rad_s=_tol(0.2 * DEG),
            scale_factor_ppm=_tol(0.01) * 1e6,
            misalignment_rad=_tol(0.05 * DEG),
            g_sensitivity_rad_s_per_m_s2=0.01 * DEG / GRAVITY_M_S2,
            range_rad_s=1000.0 * DEG,
            bandwidth_hz=330.0,
            lsb_rad_s=0.04 * DEG,
            temp_coeff_rad_s_per_c=_tol(0.005 * DEG),
        ),
        accel=AccelModel(
            noise_density_m_s2_rthz=accel_n,
            bias_instability_m_s2=accel_b,
            bias_correlation_times_s=t_a,
            bias_random_walk_m_s3_rthz=k_a if accel_k is None else accel_k,
            turn_on_bias_m_s2=_tol(16.0 * MG),
            scale_factor_ppm=_tol(0.005) * 1e6,
            misalignment_rad=_tol(0.035 * DEG),
            range_m_s2=18.0 * GRAVITY_M_S2,
            bandwidth_hz=330.0,
            lsb_m_s2=0.833 * MG,
            temp_coeff_m_s2_per_c=_tol(0.2 * MG),
        ),
        temperature=TemperatureProfile(start_c=25.0, final_c=30.0, time_constant_s=900.0, ref_c=25.0),
        nominal_rate_hz=200.0,
        source=source,
    )


def adis16448() -> ImuModel:
    """Analog Devices ADIS16448 (industrial MEMS IMU, factory calibrated), ±1000 °/s, ±18 g, 330 Hz bandwidth.

    Source: Analog Devices "ADIS16448 Compact, Precision Ten Degrees of Freedom Inertial Sensor" data sheet
    (Rev. F), specifications table: gyro in-run bias stability 14.5 °/h, angular random walk 0.66 °/√h,
    0.04 °/s/LSB, initial bias ±0.2 °/s (assumed 3σ), linear-acceleration effect 0.01 °/s/g, axis misalignment
    ±0.05°, sensitivity ±1 %; accel in-run bias stability 0.25 mg, velocity random walk 0.11 m/s/√h,
    0.833 mg/LSB, ±16 mg initial bias, misalignment ±0.035°. Sensor bandwidth 330 Hz; output rate 819.2 SPS,
    here 200 Hz as in EuRoC. Random walks: assumed rule (module docstring). For the EuRoC/Kalibr noise
    figures of the same sensor see :func:`adis16448_euroc`.
    """
    return _adis16448_base(
        "adis16448", 0.66 * DEG / ROOT_HOUR, None, 0.11 / ROOT_HOUR, None, 14.5 * DEG_H, 0.25 * MG,
        "Analog Devices ADIS16448 data sheet Rev. F",
    )


def adis16448_euroc() -> ImuModel:
    """The ADIS16448 with the EuRoC MAV dataset's Kalibr noise figures (white noise + bias random walk only).

    Source: Burri et al., "The EuRoC micro aerial vehicle datasets", IJRR 35(10), 2016, sensor.yaml of the
    dataset (Kalibr IMU model): gyroscope_noise_density 1.6968e-4 rad/s/√Hz, gyroscope_random_walk
    1.9393e-5 rad/s²/√Hz, accelerometer_noise_density 2.0e-3 m/s²/√Hz, accelerometer_random_walk
    3.0e-3 m/s³/√Hz. Kalibr's model has no flicker (bias-instability) term, so it is 0 here; the random walks
    are deliberately inflated (Kalibr practice) and dominate the Allan minimum. Other terms as
    :func:`adis16448`.
    """
    return _adis16448_base(
        "adis16448-euroc", 1.6968e-4, 1.9393e-5, 2.0e-3, 3.0e-3, 0.0, 0.0,
        "EuRoC MAV dataset sensor.yaml (Kalibr), Burri et al. 2016",
    )


def hg4930() -> ImuModel:
    """Honeywell HG4930 (tactical-grade MEMS IMU), ±200 °/s, ±20 g, 600 Hz output (here 200 Hz).

    Source: Honeywell "HG4930 MEMS Inertial Measurement Unit" product sheet (N61-1637-000-000): gyro in-run bias
    stability 0.25 °/h, angle random walk 0.04 °/√h, bias repeatability 7 °/h (used as 3σ turn-on bias), scale
    factor 300 ppm (3σ); accel in-run bias stability 0.025 mg, velocity random walk 0.03 m/s/√h, bias
    repeatability 1.7 mg, scale factor 300 ppm. Bandwidth, LSB, g-sensitivity and temperature coefficients
    are not on the sheet: compensated-output values assumed (bandwidth 100 Hz, 32-bit-like LSB = none,
    0.001 °/s/g, residual tempco 0.005 °/h/°C and 1 µg/°C). Random walks: assumed rule (module docstring).
    """
    n_g, b_g = 0.04 * DEG / ROOT_HOUR, 0.25 * DEG_H
    n_a, b_a = 0.03 / ROOT_HOUR, 0.025 * MG
    t_g, k_g = floor_design(n_g, b_g)
    t_a, k_a = floor_design(n_a, b_a)
    return ImuModel(
        name="hg4930",
        gyro=GyroModel(
            noise_density_rad_s_rthz=n_g,
            bias_instability_rad_s=b_g,
            bias_correlation_times_s=t_g,
            rate_random_walk_rad_s2_rthz=k_g,
            turn_on_bias_rad_s=_tol(7.0 * DEG_H),
            scale_factor_ppm=_tol(300.0),
            misalignment_rad=_tol(0.01 * DEG),
            g_sensitivity_rad_s_per_m_s2=0.001 * DEG / GRAVITY_M_S2,
            range_rad_s=200.0 * DEG,
            bandwidth_hz=100.0,
            lsb_rad_s=0.0,
            temp_coeff_rad_s_per_c=_tol(0.005 * DEG_H),
        ),
        accel=AccelModel(
            noise_density_m_s2_rthz=n_a,
            bias_instability_m_s2=b_a,
            bias_correlation_times_s=t_a,
            bias_random_walk_m_s3_rthz=k_a,
            turn_on_bias_m_s2=_tol(1.7 * MG),
            scale_factor_ppm=_tol(300.0),
            misalignment_rad=_tol(0.01 * DEG),
            range_m_s2=20.0 * GRAVITY_M_S2,
            bandwidth_hz=100.0,
            lsb_m_s2=0.0,
            temp_coeff_m_s2_per_c=_tol(1.0 * UG),
        ),
        temperature=TemperatureProfile(start_c=25.0, final_c=30.0, time_constant_s=900.0, ref_c=25.0),
        nominal_rate_hz=200.0,
        source="Honeywell HG4930 product sheet N61-1637-000-000",
    )


def ideal() -> ImuModel:
    """A perfect IMU: no noise, bias, scale, misalignment, range limit, filter or quantisation."""
    return ImuModel(name="ideal", nominal_rate_hz=400.0, source="no errors")


_PRESETS: dict[str, Callable[[], ImuModel]] = {
    "mpu6050": mpu6050,
    "icm20948": icm20948,
    "bmi088": bmi088,
    "adis16448": adis16448,
    "adis16448-euroc": adis16448_euroc,
    "hg4930": hg4930,
    "ideal": ideal,
}
PRESET_NAMES: tuple[str, ...] = tuple(_PRESETS)
"""All preset names, in order from low-cost to ideal."""
DEFAULT_PRESET = "mpu6050"
"""The default for `rig simulate --imu` (a low-cost MEMS part)."""


def get_preset(name: str) -> ImuModel:
    """The :class:`ImuModel` of preset ``name`` (one of :data:`PRESET_NAMES`); RigInputError otherwise."""
    try:
        return _PRESETS[name]()
    except KeyError:
        raise RigInputError(f"unknown IMU preset {name!r}; choose one of {', '.join(PRESET_NAMES)}") from None
