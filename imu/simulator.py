"""Seeded MEMS IMU simulator: truth motion → gyro and accelerometer samples through :class:`imu.model.ImuModel`.

:func:`simulate_imu` makes a whole run; :class:`ImuSimulator` makes the same samples in chunks for a live
service (``next_samples(until_t_s)``): every noise source has its own random stream (spawned from the seed)
and all filter / random-walk / Gauss–Markov states carry across chunks, so the concatenated chunks equal the
one-shot run for the same seed, whatever the chunking.

Sample ``k`` is taken at the nominal time ``t0_s + k / rate_hz``; reported times carry the model's jitter;
dropped samples (random or :class:`imu.faults.DropoutBurst`) are simply absent from the output.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import butter, lfilter, lfilter_zi

from fusion.errors import RigInputError
from fusion.formats import ImuTable
from fusion.motion import Scenario
from imu.faults import BiasStep, DropoutBurst, Fault, SaturationBurst, StuckAxis
from imu.model import LOWPASS_MAX_FRACTION_OF_RATE, ImuModel, flicker_weights

__all__ = ["DeviceErrors", "ImuChunk", "ImuSimulator", "simulate_imu"]

FloatArray = NDArray[np.float64]

MAX_CHUNK_SAMPLES = 1 << 18
"""Internal block size (samples): bounds memory on long runs; output does not depend on it."""
JITTER_CLIP_PERIODS = 0.45
"""Timestamp jitter is clipped to ± this many sample periods, so reported time stays increasing."""


@dataclass(frozen=True)
class DeviceErrors:
    """The constant errors of one simulated device (drawn once from the seed). Body FRD axes."""

    gyro_bias_rad_s: FloatArray
    """(3,) turn-on gyro bias."""
    gyro_matrix: FloatArray
    """(3, 3) gyro sensitivity matrix I + scale + misalignment (measured = M @ true)."""
    gyro_g_matrix_rad_s_per_m_s2: FloatArray
    """(3, 3) gyro g-sensitivity (added: G @ specific force)."""
    gyro_temp_coeff_rad_s_per_c: FloatArray
    """(3,) gyro bias temperature coefficients."""
    accel_bias_m_s2: FloatArray
    """(3,) turn-on accelerometer bias."""
    accel_matrix: FloatArray
    """(3, 3) accelerometer sensitivity matrix."""
    accel_temp_coeff_m_s2_per_c: FloatArray
    """(3,) accelerometer bias temperature coefficients."""


@dataclass(frozen=True)
class ImuChunk:
    """One block of simulator output with the truth of its errors (for tests and filter evaluation)."""

    table: ImuTable
    """The delivered samples."""
    gyro_bias_rad_s: FloatArray
    """(N, 3) total gyro bias at each delivered sample (turn-on + GM + RW + temperature + steps), rad/s."""
    accel_bias_m_s2: FloatArray
    """(N, 3) total accelerometer bias at each delivered sample, m/s²."""
    index: NDArray[np.int64]
    """(N,) sample index k of each delivered sample (gaps = drops)."""


def _sensitivity(rng: np.random.Generator, scale_ppm: float, misalignment_rad: float) -> FloatArray:
    m = np.eye(3) + np.diag(rng.standard_normal(3) * scale_ppm * 1e-6)
    off = rng.standard_normal((3, 3)) * misalignment_rad
    np.fill_diagonal(off, 0.0)
    return np.asarray(m + off)


def _draw_device(rng: np.random.Generator, model: ImuModel) -> DeviceErrors:
    g, a = model.gyro, model.accel
    return DeviceErrors(
        gyro_bias_rad_s=rng.standard_normal(3) * g.turn_on_bias_rad_s,
        gyro_matrix=_sensitivity(rng, g.scale_factor_ppm, g.misalignment_rad),
        gyro_g_matrix_rad_s_per_m_s2=rng.standard_normal((3, 3)) * g.g_sensitivity_rad_s_per_m_s2,
        gyro_temp_coeff_rad_s_per_c=rng.standard_normal(3) * g.temp_coeff_rad_s_per_c,
        accel_bias_m_s2=rng.standard_normal(3) * a.turn_on_bias_m_s2,
        accel_matrix=_sensitivity(rng, a.scale_factor_ppm, a.misalignment_rad),
        accel_temp_coeff_m_s2_per_c=rng.standard_normal(3) * a.temp_coeff_m_s2_per_c,
    )


@dataclass
class _Channel:
    """Noise state of one 3-axis sensor."""

    white_sigma: float
    rw_sigma_per_step: float
    gm_phi: FloatArray
    gm_gain: FloatArray
    rng_white: np.random.Generator
    rng_gm: np.random.Generator
    rng_rw: np.random.Generator
    gm_state: FloatArray  # (M, 3)
    rw_state: FloatArray = field(default_factory=lambda: np.zeros(3))

    def bias_noise(self, n: int) -> FloatArray:
        """(n, 3) Gauss–Markov sum + random walk for the next ``n`` samples."""
        out = np.zeros((n, 3))
        if self.gm_phi.size:
            w = self.rng_gm.standard_normal((n, 3, self.gm_phi.size))
            for j in range(self.gm_phi.size):
                phi = float(self.gm_phi[j])
                zi = phi * self.gm_state[j][None, :]
                y, _ = lfilter([float(self.gm_gain[j])], [1.0, -phi], w[:, :, j], axis=0, zi=zi)
                self.gm_state[j] = y[-1]
                out += y
        if self.rw_sigma_per_step > 0.0:
            steps = self.rng_rw.standard_normal((n, 3)) * self.rw_sigma_per_step
            walk = self.rw_state + np.cumsum(steps, axis=0)
            # The walk value at sample k includes the step k, so it starts at zero bias drift at k = 0 − 1.
            self.rw_state = walk[-1].copy()
            out += walk
        return out

    def white(self, n: int) -> FloatArray:
        if self.white_sigma <= 0.0:
            return np.zeros((n, 3))
        return np.asarray(self.rng_white.standard_normal((n, 3)) * self.white_sigma)


def _channel(rng_init: np.random.Generator, rngs: Sequence[np.random.Generator], rate_hz: float, noise: float,
             bias_inst: float, times: tuple[float, ...], rw: float) -> _Channel:
    dt = 1.0 / rate_hz
    variances = flicker_weights(times, bias_inst)
    keep = variances > 0
    tau = np.asarray(times, dtype=np.float64)[keep]
    var = variances[keep]
    phi = np.exp(-dt / tau)
    gain = np.sqrt(var * (1.0 - phi**2))
    state = rng_init.standard_normal((tau.size, 3)) * np.sqrt(var)[:, None]
    return _Channel(
        white_sigma=noise * math.sqrt(rate_hz),
        rw_sigma_per_step=rw * math.sqrt(dt),
        gm_phi=phi,
        gm_gain=gain,
        rng_white=rngs[0],
        rng_gm=rngs[1],
        rng_rw=rngs[2],
        gm_state=state,
    )


class _LowPass:
    """2nd-order Butterworth per column with carried state; initialised at steady state on the first sample."""

    def __init__(self, cutoff_hz: float, rate_hz: float, n_cols: int) -> None:
        self.active = 0.0 < cutoff_hz < LOWPASS_MAX_FRACTION_OF_RATE * rate_hz
        self.n_cols = n_cols
        self.zi: FloatArray | None = None
        if self.active:
            b, a = butter(2, cutoff_hz / (0.5 * rate_hz))
            self.b, self.a = np.asarray(b, dtype=np.float64), np.asarray(a, dtype=np.float64)

    def __call__(self, x: FloatArray) -> FloatArray:
        if not self.active or x.shape[0] == 0:
            return x
        if self.zi is None:
            self.zi = lfilter_zi(self.b, self.a)[:, None] * x[0][None, :]
        y, self.zi = lfilter(self.b, self.a, x, axis=0, zi=self.zi)
        return np.asarray(y)


class ImuSimulator:
    """Streaming IMU simulator. See the module docstring; arguments as :func:`simulate_imu`."""

    def __init__(
        self,
        scenario: Scenario,
        model: ImuModel,
        rate_hz: float,
        lever_arm_b_m: ArrayLike = (0.0, 0.0, 0.0),
        seed: int = 0,
        faults: Sequence[Fault] = (),
        t0_s: float = 0.0,
    ) -> None:
        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
            raise RigInputError(f"IMU rate_hz must be > 0, got {rate_hz!r}")
        lever = np.asarray(lever_arm_b_m, dtype=np.float64)
        if lever.shape != (3,) or not np.all(np.isfinite(lever)):
            raise RigInputError(f"lever_arm_b_m must be 3 finite numbers (m), got {lever_arm_b_m!r}")
        if not isinstance(seed, int | np.integer) or seed < 0:
            raise RigInputError(f"IMU seed must be an integer ≥ 0, got {seed!r}")
        self.scenario = scenario
        self.model = model
        self.rate_hz = float(rate_hz)
        self.lever_arm_b_m = lever
        self.seed = int(seed)
        self.faults = tuple(faults)
        self.t0_s = float(t0_s)
        self._next_k = 0
        streams = [np.random.Generator(np.random.PCG64(s)) for s in np.random.SeedSequence(self.seed).spawn(10)]
        self.device = _draw_device(streams[0], model)
        g, a = model.gyro, model.accel
        self._gyro = _channel(streams[1], streams[2:5], self.rate_hz, g.noise_density_rad_s_rthz,
                              g.bias_instability_rad_s, g.bias_correlation_times_s, g.rate_random_walk_rad_s2_rthz)
        self._accel = _channel(streams[1], streams[5:8], self.rate_hz, a.noise_density_m_s2_rthz,
                               a.bias_instability_m_s2, a.bias_correlation_times_s, a.bias_random_walk_m_s3_rthz)
        self._rng_jitter = streams[8]
        self._rng_drop = streams[9]
        self._lp_gyro = _LowPass(g.bandwidth_hz, self.rate_hz, 3)
        self._lp_accel = _LowPass(a.bandwidth_hz, self.rate_hz, 3)
        self._last_out: FloatArray | None = None  # (6,) last output row (after faults), for stuck axes
        self._held: dict[int, float] = {}

    @property
    def next_t_s(self) -> float:
        """Nominal time of the next sample to be produced, s."""
        return self.t0_s + self._next_k / self.rate_hz

    def next_samples(self, until_t_s: float) -> ImuTable:
        """All samples with nominal time < ``until_t_s`` not yet produced (possibly none)."""
        return self.next_chunk(until_t_s).table

    def next_chunk(self, until_t_s: float) -> ImuChunk:
        """As :meth:`next_samples`, with the truth of the bias at each sample."""
        k_end = max(self._next_k, math.ceil((until_t_s - self.t0_s) * self.rate_hz - 1e-9))
        parts: list[ImuChunk] = []
        while self._next_k < k_end:
            n = min(MAX_CHUNK_SAMPLES, k_end - self._next_k)
            parts.append(self._block(self._next_k, n))
            self._next_k += n
        if not parts:
            return _empty_chunk(self.model)
        if len(parts) == 1:
            return parts[0]
        temps = [p.table.temp_c for p in parts]
        return ImuChunk(
            table=ImuTable(
                t_s=np.concatenate([p.table.t_s for p in parts]),
                gyro_rad_s=np.concatenate([p.table.gyro_rad_s for p in parts]),
                accel_m_s2=np.concatenate([p.table.accel_m_s2 for p in parts]),
                temp_c=np.concatenate([t for t in temps if t is not None]),
            ),
            gyro_bias_rad_s=np.concatenate([p.gyro_bias_rad_s for p in parts]),
            accel_bias_m_s2=np.concatenate([p.accel_bias_m_s2 for p in parts]),
            index=np.concatenate([p.index for p in parts]),
        )

    def _block(self, k0: int, n: int) -> ImuChunk:
        model, dev = self.model, self.device
        k = np.arange(k0, k0 + n, dtype=np.int64)
        t = self.t0_s + k / self.rate_hz
        truth = self.scenario.sample(t)
        omega = truth.omega_b_rad_s
        f = truth.specific_force_b(self.lever_arm_b_m)
        temp = model.temperature.temp_c(t)
        d_temp = (temp - model.temperature.ref_c)[:, None]

        gyro_bias = dev.gyro_bias_rad_s + self._gyro.bias_noise(n) + d_temp * dev.gyro_temp_coeff_rad_s_per_c
        accel_bias = dev.accel_bias_m_s2 + self._accel.bias_noise(n) + d_temp * dev.accel_temp_coeff_m_s2_per_c
        for fault in self.faults:
            if isinstance(fault, BiasStep):
                on = t >= fault.t_s
                target = gyro_bias if fault.sensor == "gyro" else accel_bias
                target[on, fault.axis] += fault.step

        gyro = omega @ dev.gyro_matrix.T + f @ dev.gyro_g_matrix_rad_s_per_m_s2.T + gyro_bias
        accel = f @ dev.accel_matrix.T + accel_bias
        for fault in self.faults:
            if isinstance(fault, SaturationBurst):
                on = (t >= fault.t_start_s) & (t < fault.t_end_s)
                rng_lim = model.gyro.range_rad_s if fault.sensor == "gyro" else model.accel.range_m_s2
                value = fault.value if fault.value is not None else (2.0 * rng_lim if math.isfinite(rng_lim) else 1e3)
                (gyro if fault.sensor == "gyro" else accel)[on, fault.axis] += value

        gyro = self._lp_gyro(gyro) + self._gyro.white(n)
        accel = self._lp_accel(accel) + self._accel.white(n)
        gyro = _adc(gyro, model.gyro.range_rad_s, model.gyro.lsb_rad_s)
        accel = _adc(accel, model.accel.range_m_s2, model.accel.lsb_m_s2)
        out = np.concatenate([gyro, accel], axis=1)
        self._apply_stuck(t, out)
        self._last_out = out[-1].copy()

        keep = np.ones(n, dtype=bool)
        t_rep = t
        if model.timestamp_jitter_s > 0.0:
            lim = JITTER_CLIP_PERIODS / self.rate_hz
            t_rep = t + np.clip(self._rng_jitter.standard_normal(n) * model.timestamp_jitter_s, -lim, lim)
        if model.drop_probability > 0.0:
            keep &= self._rng_drop.random(n) >= model.drop_probability
        for fault in self.faults:
            if isinstance(fault, DropoutBurst):
                keep &= ~((t >= fault.t_start_s) & (t < fault.t_end_s))
        return ImuChunk(
            table=ImuTable(
                t_s=np.ascontiguousarray(t_rep[keep]),
                gyro_rad_s=np.ascontiguousarray(out[keep, :3]),
                accel_m_s2=np.ascontiguousarray(out[keep, 3:]),
                temp_c=np.ascontiguousarray(temp[keep]),
            ),
            gyro_bias_rad_s=gyro_bias[keep],
            accel_bias_m_s2=accel_bias[keep],
            index=k[keep],
        )

    def _apply_stuck(self, t: FloatArray, out: FloatArray) -> None:
        for i, fault in enumerate(self.faults):
            if not isinstance(fault, StuckAxis):
                continue
            col = fault.axis + (0 if fault.sensor == "gyro" else 3)
            on = (t >= fault.t_start_s) & (t < fault.t_end_s)
            if not on.any():
                continue
            if i not in self._held:
                first = int(np.argmax(on))
                if first > 0:
                    self._held[i] = float(out[first - 1, col])
                elif self._last_out is not None:
                    self._held[i] = float(self._last_out[col])
                else:
                    self._held[i] = float(out[0, col])
            out[on, col] = self._held[i]


def _adc(x: FloatArray, range_: float, lsb: float) -> FloatArray:
    y = np.clip(x, -range_, range_) if math.isfinite(range_) else x
    if lsb > 0.0:
        y = np.round(y / lsb) * lsb
    return np.asarray(y)


def _empty_chunk(model: ImuModel) -> ImuChunk:
    del model
    z3 = np.zeros((0, 3))
    return ImuChunk(
        table=ImuTable(t_s=np.zeros(0), gyro_rad_s=z3, accel_m_s2=z3.copy(), temp_c=np.zeros(0)),
        gyro_bias_rad_s=z3.copy(),
        accel_bias_m_s2=z3.copy(),
        index=np.zeros(0, dtype=np.int64),
    )


def simulate_imu(
    scenario: Scenario,
    *,
    rate_hz: float,
    duration_s: float,
    model: ImuModel,
    lever_arm_b_m: ArrayLike = (0.0, 0.0, 0.0),
    seed: int,
    faults: Sequence[Fault] = (),
    t0_s: float = 0.0,
) -> ImuTable:
    """Simulated IMU samples for ``scenario`` over [t0_s, t0_s + duration_s) at ``rate_hz``.

    ``lever_arm_b_m`` (3,), m, body FRD: the IMU's position from the centre of rotation (adds α×r and
    ω×(ω×r) to the specific force). Output: :class:`fusion.formats.ImuTable` in body FRD, rad/s and m/s²,
    with ``temp_c`` from the model's temperature profile.
    """
    if not (isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s > 0):
        raise RigInputError(f"IMU duration_s must be > 0, got {duration_s!r}")
    sim = ImuSimulator(scenario, model, rate_hz, lever_arm_b_m, seed, faults, t0_s)
    return sim.next_samples(t0_s + duration_s)
