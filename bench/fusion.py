"""Fusion benchmark: our filter vs imufusion (x-io Fusion AHRS) and ahrs (EKF, Madgwick) on the same data.

Data (seeded Monte Carlo): ``paper-pitch`` and ``rig-3dof`` truth; a low-cost MEMS IMU (the ``mpu6050`` preset
of :mod:`imu.presets` — 0.005 °/s/√Hz, bias instability, g-sensitivity, 42 Hz low-pass, quantisation,
temperature drift — with its turn-on bias set to 0.5 °/s 1σ and scale factor / misalignment to 0.3 % 1σ)
at 200 Hz through :func:`imu.simulator.simulate_imu`; vision = truth ⊗ a random rotation of 0.05° 1σ per
axis at 100 Hz (paper-pitch) / 50 Hz (rig-3dof), stamped at capture, delivered 30 ms late.

Methods: ours IMU only; ours IMU + vision live (online, in arrival order: the state runs 50 ms behind the newest
IMU sample so the 30 ms-late vision is applied in time order, outputs predicted to the newest sample); ours offline
(``fuse_offline``) and smoothed (RTS); vision alone; imufusion AHRS; ahrs EKF; ahrs Madgwick (IMU only —
they have no attitude-measurement input). Errors from t ≥ ``--warmup`` s. Peers' quaternion conventions are
calibrated once on an ideal-IMU run (printed). Peers' Euler rates: their attitude with the raw gyro through
the kinematic relation.

Studies per seed: 5 s vision dropout (20–25 s), 5 % of the vision measurements replaced by 5° outliers.
Targets of issue 6 are checked at the end (mean over seeds and worst seed) and the tables are written to
``bench/out/fusion.md``.

Speed (``--speed``, on its own): one 5-minute rig-3dof data set, 1 kHz IMU (``mpu6050`` preset: 31 error states
with the time offset) and 100 Hz vision as CSV files; ``rig fuse`` as a real subprocess (start-up and I/O
included) with the compiled kernels and with ``RIG_FUSION_KERNELS=numpy`` (the reference), imufusion driven per
sample from Python on the same IMU samples, the live per-sample API (``AttitudeFilter``, estimate after every
sample) with either kernel set; import, first-call compile (empty numba cache) and cached-load times. Wall time
and per-CPU-second rates (the latter robust to other jobs on the machine). ``--baseline DIR`` (a source tree of
other code, e.g. ``git archive <commit> | tar -x -C DIR``) runs that tree's ``rig fuse`` (alternating with this
tree's, best of ``--speed-repeat``; the fused files compared byte for byte) and live API on the same data.

Run: ``.venv/bin/python bench/fusion.py [--seeds N] [--duration S] [--quick] [--no-peers] [--ablation]``
(20 seeds × 40 s: about 10 min on 2 cores; ``--quick``: 3 seeds × 32 s, about a minute).
Timings are process CPU time, best of ``--repeat`` runs (robust to other processes running alongside).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


from fusion.conventions import (
    attitude_error_rotvec,
    euler_from_quaternion,
    quaternion_conjugate,
    quaternion_multiply,
    wrap_angle_rad,
)
from fusion.ekf import AttitudeFilter, FilterSettings
from fusion.filter_math import euler_rate_matrix
from fusion.filter_sim import SimulatedVision, simulate_vision, truth_table
from fusion.formats import ImuTable
from fusion.motion import Scenario, make_scenario
from fusion.offline import fuse_offline
from imu.filter_presets import settings_for_imu_model
from imu.model import ImuModel
from imu.presets import get_preset
from imu.simulator import ImuSimulator

FloatArray = NDArray[np.float64]
DEG = math.pi / 180.0
IMU_RATE_HZ = 200.0
VISION_SIGMA_RAD = 0.05 * DEG
LATENCY_S = 0.030
VISION_RATE_HZ = {"paper-pitch": 100.0, "rig-3dof": 50.0}
DROPOUT_S = (20.0, 25.0)
WARMUP_NIS_S = 5.0

# Targets of issue 6.
TARGET_RMS_RATIO = 0.3
TARGET_RATE_RMS = 0.003
TARGET_BIAS_DEG_S = 0.01
TARGET_DROPOUT_MAX_DEG = 0.2
TARGET_RECOVERY_DEG = 0.02
TARGET_OUTLIER_CHANGE = 0.10
TARGET_SAMPLES_PER_S = 20000.0
BIAS_AFTER_S = 30.0
OUT_MD = Path(__file__).resolve().parent / "out" / "fusion.md"


def low_cost_mems() -> ImuModel:
    """The mpu6050 preset with the issue's error levels: turn-on bias 0.5 °/s, scale/misalignment 0.3 % (1σ)."""
    m = get_preset("mpu6050")
    g = dataclasses.replace(m.gyro, turn_on_bias_rad_s=0.5 * DEG, scale_factor_ppm=3000.0, misalignment_rad=0.003)
    return dataclasses.replace(m, gyro=g)


@dataclass
class Run:
    """One seeded data set."""

    scenario: Scenario
    imu: ImuTable
    true_bias: FloatArray
    vision: SimulatedVision


def make_run(
    sc: Scenario, model: ImuModel, seed: int, duration_s: float, *, outliers: float = 0.0, dropout: bool = False
) -> Run:
    sim = ImuSimulator(sc, model, IMU_RATE_HZ, (0.0, 0.0, 0.0), seed, ())
    chunk = sim.next_chunk(duration_s)
    # The filter's bias output is the effective gyro offset b + G f (g-sensitivity included): compare like.
    f_true = sc.sample(chunk.table.t_s).specific_force_b()
    true_bias = chunk.gyro_bias_rad_s + f_true @ sim.device.gyro_g_matrix_rad_s_per_m_s2.T
    vis = simulate_vision(
        sc,
        rate_hz=VISION_RATE_HZ.get(sc.name, 100.0),
        duration_s=duration_s,
        sigma_rad=VISION_SIGMA_RAD,
        seed=10_000 + seed,
        t0_s=0.0021,
        latency_s=LATENCY_S,
        outlier_fraction=outliers,
        dropouts_s=(DROPOUT_S,) if dropout else (),
    )
    return Run(sc, chunk.table, true_bias, vis)


@dataclass
class Output:
    """An estimate at its own time stamps."""

    t_s: FloatArray
    q_eb: FloatArray
    rate_b: FloatArray | None = None
    euler_rate: FloatArray | None = None
    P_att: FloatArray | None = None
    bias: FloatArray | None = None
    nis: list[float] = field(default_factory=list)
    elapsed_s: float = 0.0
    n_imu: int = 0


# --- our filter ------------------------------------------------------------------------------------------------


def ours_online(run: Run, settings: FilterSettings, *, use_vision: bool = True, keep: bool = True) -> Output:
    """Live use: IMU samples and late vision messages in arrival order; the estimate after each sample.

    ``keep=False`` (timing): each estimate is made and dropped, as a publisher would, instead of being
    collected (tens of thousands of kept tuples make Python's cyclic GC the largest cost of the loop)."""
    imu = run.imu
    tl, gl, al = imu.t_s.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist()
    temps: list[float | None] = imu.temp_c.tolist() if imu.temp_c is not None else [None] * len(tl)
    vis = run.vision
    order = np.argsort(vis.arrival_s, kind="stable")
    arr = vis.arrival_s[order].tolist() if use_vision else []
    tv, qv = vis.t_s[order].tolist(), vis.q_eb[order].tolist()
    filt = AttitudeFilter(settings)
    filt.nis_log = {}
    rows = []
    j = 0
    t0 = time.process_time()
    for i in range(len(tl)):
        ti = tl[i]
        while j < len(arr) and arr[j] <= ti:
            filt.add_vision(tv[j], qv[j])
            j += 1
        if filt.advance_imu(ti, gl[i], al[i], temps[i]):
            r = filt.raw_state()
            if keep:
                rows.append(r)
    elapsed = time.process_time() - t0
    nis = [v for t, v in filt.nis_log.items() if t >= WARMUP_NIS_S]
    t = np.array([r[0] for r in rows])
    return Output(
        t_s=t,
        q_eb=np.array([r[1] for r in rows]),
        rate_b=np.array([r[2] for r in rows]),
        P_att=np.array([r[3] for r in rows]),
        bias=np.array([r[4] for r in rows]),
        nis=nis,
        elapsed_s=elapsed,
        n_imu=len(tl),
    )


def ours_offline(run: Run, settings: FilterSettings, *, smooth: bool) -> Output:
    t0 = time.process_time()
    out = fuse_offline(run.imu, run.vision.table(), settings, smooth=smooth)
    elapsed = time.process_time() - t0
    return Output(
        t_s=out.t_s,
        q_eb=out.q_eb if out.q_eb is not None else np.zeros((0, 4)),
        euler_rate=out.euler_rate_rad_s,
        elapsed_s=elapsed,
        n_imu=len(run.imu),
    )


def vision_alone(run: Run) -> Output:
    return Output(t_s=run.vision.t_s, q_eb=run.vision.q_eb)


# --- peers -------------------------------------------------------------------------------------------------------

Peer = Callable[[FloatArray, FloatArray, float], FloatArray]
"""(gyro (N,3) rad/s, accel (N,3) m/s² — already in the peer's input convention, rate_hz) → q (N, 4)."""


def peer_imufusion(gyro: FloatArray, accel: FloatArray, rate_hz: float) -> FloatArray:
    import imufusion

    ahrs = imufusion.Ahrs()
    ahrs.set_settings(
        imufusion.AhrsSettings(
            sample_rate=rate_hz,
            convention=imufusion.CONVENTION_NED,
            gain=0.5,
            gyroscope_range=2000.0,
            acceleration_rejection=10.0,
            magnetic_rejection=0.0,
            rejection_timeout=5 * int(rate_hz),
        )
    )
    g_deg = np.rad2deg(gyro)
    a_g = accel / 9.80665
    out = np.empty((gyro.shape[0], 4))
    for i in range(gyro.shape[0]):
        ahrs.update_no_magnetometer(g_deg[i], a_g[i])
        out[i] = ahrs.get_quaternion()
    return out


def peer_ahrs_ekf(gyro: FloatArray, accel: FloatArray, rate_hz: float) -> FloatArray:
    from ahrs.filters import EKF

    return np.asarray(EKF(gyr=gyro, acc=accel, frequency=rate_hz, frame="NED").Q, dtype=np.float64)


def peer_madgwick(gyro: FloatArray, accel: FloatArray, rate_hz: float) -> FloatArray:
    from ahrs.filters import Madgwick

    return np.asarray(Madgwick(gyr=gyro, acc=accel, frequency=rate_hz, gain=0.033).Q, dtype=np.float64)


PEERS: dict[str, Peer] = {"imufusion": peer_imufusion, "ahrs-ekf": peer_ahrs_ekf, "ahrs-madgwick": peer_madgwick}

_RX_PI = np.array([0.0, 1.0, 0.0, 0.0])  # 180° about x: FRD ↔ FLU, NED ↔ NWU


@dataclass(frozen=True)
class PeerConvention:
    """How to feed a peer and read its quaternion back as our q_eb."""

    flu: bool  # feed FLU axes (x, −y, −z) instead of FRD
    conj: bool  # the peer's q is earth → body
    flip_accel: bool  # the peer wants the gravity reaction with the opposite sign

    def inputs(self, gyro: FloatArray, accel: FloatArray) -> tuple[FloatArray, FloatArray]:
        g, a = gyro.copy(), accel.copy()
        if self.flu:
            g[:, 1:] *= -1.0
            a[:, 1:] *= -1.0
        if self.flip_accel:
            a = -a
        return g, a

    def q_eb(self, q: FloatArray) -> FloatArray:
        qq = quaternion_conjugate(q) if self.conj else q
        if self.flu:
            qq = quaternion_multiply(quaternion_multiply(_RX_PI, qq), _RX_PI)
        return np.asarray(qq, dtype=np.float64)


def calibrate_peer(peer: Peer) -> tuple[PeerConvention, float]:
    """Pick the input/output convention under which the peer tracks an ideal-IMU rig-3dof run best."""
    sc = make_scenario("rig-3dof")
    t = np.arange(0.0, 8.0, 1.0 / IMU_RATE_HZ)
    st = sc.sample(t)
    gyro, accel = st.omega_b_rad_s, st.specific_force_b()
    best: tuple[float, PeerConvention] | None = None
    for flu in (False, True):
        for conj in (False, True):
            for flip in (False, True):
                conv = PeerConvention(flu, conj, flip)
                g, a = conv.inputs(gyro, accel)
                q = conv.q_eb(peer(g, a, IMU_RATE_HZ))
                e = euler_from_quaternion(q)
                k = t > 3.0
                err = float(np.sqrt(np.mean(wrap_angle_rad(e[k, :2] - st.euler_rad[k, :2]) ** 2)))
                if best is None or err < best[0]:
                    best = (err, conv)
    assert best is not None
    return best[1], best[0]


def run_peer(peer: Peer, conv: PeerConvention, run: Run) -> Output:
    g, a = conv.inputs(run.imu.gyro_rad_s, run.imu.accel_m_s2)
    t0 = time.process_time()
    q = peer(g, a, IMU_RATE_HZ)
    elapsed = time.process_time() - t0
    return Output(t_s=run.imu.t_s, q_eb=conv.q_eb(q), rate_b=run.imu.gyro_rad_s, elapsed_s=elapsed, n_imu=len(run.imu))


# --- metrics -----------------------------------------------------------------------------------------------------


@dataclass
class Errors:
    angle_deg: FloatArray  # (N, 3) wrapped Euler errors
    rate: FloatArray | None  # (N, 3) Euler-rate errors rad/s
    total_deg: FloatArray  # (N,)
    t_s: FloatArray
    nees: FloatArray | None


def errors(run: Run, out: Output, warmup_s: float) -> Errors:
    k = out.t_s >= warmup_s
    t = out.t_s[k]
    tr = truth_table(run.scenario, t)
    q = out.q_eb[k]
    e = euler_from_quaternion(q)
    ang = np.rad2deg(wrap_angle_rad(e - tr.euler_rad))
    rate = None
    assert tr.euler_rate_rad_s is not None
    if out.euler_rate is not None:
        rate = out.euler_rate[k] - tr.euler_rate_rad_s
    elif out.rate_b is not None:
        w = out.rate_b[k]
        W = euler_rate_matrix(e)
        rate = np.einsum("nij,nj->ni", W, w) - tr.euler_rate_rad_s
    d = attitude_error_rotvec(tr.q_eb, q)  # q_true = q_est ⊗ exp(d): body axes of the estimate
    nees = None
    if out.P_att is not None:
        P = out.P_att[k]
        nees = np.einsum("ni,ni->n", d, np.linalg.solve(P, d[..., None])[..., 0])
    return Errors(ang, rate, np.rad2deg(np.linalg.norm(d, axis=1)), t, nees)


def rms(x: FloatArray) -> FloatArray:
    return np.asarray(np.sqrt(np.mean(x**2, axis=0)), dtype=np.float64)


@dataclass
@dataclass
class Row:
    """Per-seed results of one method."""

    name: str
    angle_rms: list[FloatArray] = field(default_factory=list)
    angle_max: list[FloatArray] = field(default_factory=list)
    rate_rms: list[FloatArray] = field(default_factory=list)
    rate_max: list[FloatArray] = field(default_factory=list)

    def add(self, e: Errors) -> None:
        self.angle_rms.append(rms(e.angle_deg))
        self.angle_max.append(np.max(np.abs(e.angle_deg), axis=0))
        if e.rate is not None:
            self.rate_rms.append(rms(e.rate))
            self.rate_max.append(np.max(np.abs(e.rate), axis=0))


def fmt3(v: FloatArray, f: str) -> str:
    return " ".join(format(float(x), f) for x in v)


@dataclass
class Target:
    """One target of issue 6 with its measured value (mean over seeds, worst seed)."""

    scenario: str
    name: str
    ok: bool
    mean: str
    worst: str
    limit: str


@dataclass
class ScenarioResult:
    name: str
    rows: dict[str, Row]
    us: dict[str, float]
    targets: list[Target]
    notes: list[str]


# --- timing ------------------------------------------------------------------------------------------------------


def _best_of(fn: Callable[[], object], repeat: int) -> float:
    """Minimum process CPU time of ``repeat`` calls (robust to other processes running alongside)."""
    best = math.inf
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def timing(run: Run, settings: FilterSettings, convs: dict[str, PeerConvention], repeat: int) -> dict[str, float]:
    """µs per IMU sample of every method on one run (best of ``repeat``)."""
    n = len(run.imu)
    us = {
        "ours IMU+vision (live)": _best_of(lambda: ours_online(run, settings, keep=False), repeat),
        "ours IMU+vision offline": _best_of(lambda: ours_offline(run, settings, smooth=False), repeat),
        "ours smoothed (RTS)": _best_of(lambda: ours_offline(run, settings, smooth=True), max(1, repeat - 1)),
        "ours IMU only": _best_of(lambda: ours_online(run, settings, use_vision=False, keep=False), repeat),
    }
    for name, conv in convs.items():
        g, a = conv.inputs(run.imu.gyro_rad_s, run.imu.accel_m_s2)
        us[name] = _best_of(lambda p=PEERS[name], g=g, a=a: p(g, a, IMU_RATE_HZ), 1 if name == "ahrs-ekf" else repeat)
    return {k: v / n * 1e6 for k, v in us.items()}


# --- one scenario ------------------------------------------------------------------------------------------------


def bias_errors(run: Run, out: Output, settings: FilterSettings, t_from: float) -> tuple[FloatArray, FloatArray]:
    """Per-axis RMS and max |error| (°/s) of the effective gyro bias estimate from ``t_from`` on."""
    assert out.bias is not None
    late = out.t_s >= t_from
    idx = np.searchsorted(run.imu.t_s, out.t_s[late] + settings.imu_delay_s - 1e-9)
    idx = np.clip(idx, 0, len(run.imu) - 1)
    err = np.rad2deg(out.bias[late] - run.true_bias[idx])
    return rms(err), np.max(np.abs(err), axis=0)


def run_scenario(
    sc_name: str,
    model: ImuModel,
    settings: FilterSettings,
    convs: dict[str, PeerConvention],
    seeds: int,
    duration: float,
    warmup: float,
    repeat: int,
) -> ScenarioResult:
    sc = make_scenario(sc_name)
    names = ["ours IMU+vision (live)", "ours IMU+vision offline", "ours smoothed (RTS)", "ours IMU only"]
    rows = {n: Row(n) for n in (*names, "vision alone", *convs)}
    nees_runs: list[FloatArray] = []
    nis_runs: list[FloatArray] = []
    bias_rms: list[FloatArray] = []
    bias_max: list[FloatArray] = []
    drop_max, recov, clean_rms, dirty_rms = [], [], [], []
    a, b = DROPOUT_S
    t_bias = BIAS_AFTER_S
    for seed in range(seeds):
        run = make_run(sc, model, seed, duration)
        live = ours_online(run, settings)
        e_live = errors(run, live, warmup)
        rows["ours IMU+vision (live)"].add(e_live)
        assert e_live.nees is not None
        nees_runs.append(e_live.nees)
        nis_runs.append(np.array(live.nis))
        br, bm = bias_errors(run, live, settings, t_bias)
        bias_rms.append(br)
        bias_max.append(bm)
        clean_rms.append(rms(e_live.angle_deg))
        for name, smooth in (("ours IMU+vision offline", False), ("ours smoothed (RTS)", True)):
            rows[name].add(errors(run, ours_offline(run, settings, smooth=smooth), warmup))
        rows["ours IMU only"].add(errors(run, ours_online(run, settings, use_vision=False), warmup))
        rows["vision alone"].add(errors(run, vision_alone(run), warmup))
        for name, conv in convs.items():
            rows[name].add(errors(run, run_peer(PEERS[name], conv, run), warmup))
        # 5 s vision dropout
        e = errors(run := make_run(sc, model, seed, duration, dropout=True), ours_online(run, settings), warmup)
        steady = e.total_deg[(e.t_s >= 10.0) & (e.t_s < a)]
        drop_max.append(float(np.max(e.total_deg[(e.t_s >= a) & (e.t_s < b + 0.05)])))
        after = e.total_deg[(e.t_s >= b + 1.0) & (e.t_s < b + 3.0)]
        recov.append(float(np.max(after) - np.max(steady)))
        # 5 % outliers of 5°
        dirty = make_run(sc, model, seed, duration, outliers=0.05)
        dirty_rms.append(rms(errors(dirty, ours_online(dirty, settings), warmup).angle_deg))
        print(f"  {sc_name} seed {seed} done", file=sys.stderr)
    us = timing(make_run(sc, model, 0, duration), settings, convs, repeat)
    targets: list[Target] = []
    notes: list[str] = []

    def add(name: str, ok: bool, mean: str, worst: str, limit: str) -> None:
        targets.append(Target(sc_name, name, ok, mean, worst, limit))

    # consistency: the N-run average NEES per epoch against chi2(3N)/N (Bar-Shalom), time-averaged
    m = min(x.size for x in nees_runs)
    nees_mat = np.stack([x[:m] for x in nees_runs])
    avg = nees_mat.mean(axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * seeds) / seeds
    inside = float(np.mean((avg >= lo) & (avg <= hi)))
    per_seed = nees_mat.mean(axis=1)
    add(
        "average NEES (3 dof) in 95 % bounds",
        bool(lo <= avg.mean() <= hi),
        f"{avg.mean():.2f} (inside for {inside * 100:.0f} % of epochs)",
        f"{per_seed.max():.2f}",
        f"[{lo:.2f}, {hi:.2f}]",
    )
    nis_all = np.concatenate(nis_runs)
    nlo, nhi = chi2.ppf([0.025, 0.975], 3 * nis_all.size) / nis_all.size
    nis_seed = np.array([x.mean() for x in nis_runs])
    k_w = int(np.argmax(np.abs(nis_seed - 3.0)))
    wlo, whi = chi2.ppf([0.025, 0.975], 3 * nis_runs[k_w].size) / nis_runs[k_w].size
    add(
        "average NIS (3 dof) in 95 % bounds",
        bool(nlo <= nis_all.mean() <= nhi),
        f"{nis_all.mean():.3f} ({nis_all.size} updates)",
        f"{nis_seed[k_w]:.3f} (its bound [{wlo:.2f}, {whi:.2f}])",
        f"[{nlo:.3f}, {nhi:.3f}]",
    )
    vis_deg = np.rad2deg(VISION_SIGMA_RAD)
    ratio = np.array(rows["ours IMU+vision (live)"].angle_rms) / vis_deg
    add(
        "fused RMS / vision sigma (r p y)",
        bool(np.all(ratio.mean(axis=0) <= TARGET_RMS_RATIO)),
        fmt3(ratio.mean(axis=0), ".3f"),
        fmt3(ratio.max(axis=0), ".3f"),
        f"<= {TARGET_RMS_RATIO}",
    )
    rr = np.array(rows["ours IMU+vision (live)"].rate_rms)
    add(
        "Euler-rate RMS rad/s (r p y)",
        bool(np.all(rr.mean(axis=0) <= TARGET_RATE_RMS)),
        fmt3(rr.mean(axis=0), ".5f"),
        fmt3(rr.max(axis=0), ".5f"),
        f"<= {TARGET_RATE_RMS}",
    )
    brm, bmx = np.array(bias_rms), np.array(bias_max)
    add(
        f"gyro bias error RMS after {t_bias:.0f} s, deg/s (x y z)",
        bool(np.all(brm.max(axis=0) <= TARGET_BIAS_DEG_S)),
        fmt3(brm.mean(axis=0), ".4f"),
        fmt3(brm.max(axis=0), ".4f"),
        f"<= {TARGET_BIAS_DEG_S}",
    )
    add(
        f"gyro bias max abs error after {t_bias:.0f} s, deg/s (x y z)",
        bool(np.all(bmx.max(axis=0) <= TARGET_BIAS_DEG_S)),
        fmt3(bmx.mean(axis=0), ".4f"),
        fmt3(bmx.max(axis=0), ".4f"),
        f"<= {TARGET_BIAS_DEG_S}",
    )
    add(
        f"{b - a:.0f} s dropout: max total error, deg",
        max(drop_max) <= TARGET_DROPOUT_MAX_DEG,
        f"{np.mean(drop_max):.4f}",
        f"{max(drop_max):.4f}",
        f"<= {TARGET_DROPOUT_MAX_DEG}",
    )
    add(
        "1-3 s after vision returns: max error - steady max, deg",
        max(recov) <= TARGET_RECOVERY_DEG,
        f"{np.mean(recov):+.4f}",
        f"{max(recov):+.4f}",
        f"<= {TARGET_RECOVERY_DEG}",
    )
    change = np.mean(dirty_rms, axis=0) / np.mean(clean_rms, axis=0) - 1.0
    change_seed = np.array(dirty_rms) / np.array(clean_rms) - 1.0
    add(
        "5 % of 5 deg outliers: RMS change (r p y)",
        bool(np.all(np.abs(change) < TARGET_OUTLIER_CHANGE)),
        fmt3(change * 100, "+.1f") + " %",
        fmt3(change_seed.max(axis=0) * 100, "+.1f") + " %",
        f"< {TARGET_OUTLIER_CHANGE * 100:.0f} %",
    )
    for key, label in (("ours IMU+vision (live)", "live"), ("ours IMU+vision offline", "offline")):
        rate = 1e6 / us[key]
        add(f"speed, {label}: IMU samples/s", rate >= TARGET_SAMPLES_PER_S, f"{rate:,.0f}", "-", ">= 20,000")
    if convs:
        ours = np.array(rows["ours IMU+vision (live)"].angle_rms)
        best_peer = np.min([np.mean(rows[n].angle_rms, axis=0) for n in convs], axis=0)
        per_seed_ok = [
            bool(np.all(ours[k] < np.min([rows[n].angle_rms[k] for n in convs], axis=0))) for k in range(seeds)
        ]
        add(
            "ours (IMU+vision) RMS < every peer, per axis",
            bool(np.all(ours.mean(axis=0) < best_peer)),
            f"{fmt3(ours.mean(axis=0), '.4f')} vs best peer {fmt3(best_peer, '.3f')}",
            f"{sum(per_seed_ok)}/{seeds} seeds on all axes",
            "<",
        )
        imu_only = np.mean(rows["ours IMU only"].angle_rms, axis=0)
        notes.append(
            f"IMU only (no vision), roll/pitch RMS: ours {fmt3(imu_only[:2], '.3f')} deg vs best peer"
            f" {fmt3(best_peer[:2], '.3f')} deg"
        )
    return ScenarioResult(sc_name, rows, us, targets, notes)


# --- output --------------------------------------------------------------------------------------------------------


def table_lines(res: ScenarioResult) -> list[str]:
    out = [
        "| method | angle RMS deg (r p y) | angle max deg (r p y) | Euler-rate RMS rad/s (r p y) |"
        " Euler-rate max rad/s (r p y) | µs/sample |",
        "|---|---|---|---|---|---|",
    ]
    for r in res.rows.values():
        a_rms = fmt3(np.mean(r.angle_rms, axis=0), ".4f")
        a_max = fmt3(np.max(r.angle_max, axis=0), ".4f")
        rr = fmt3(np.mean(r.rate_rms, axis=0), ".5f") if r.rate_rms else "-"
        rm = fmt3(np.max(r.rate_max, axis=0), ".5f") if r.rate_max else "-"
        us = f"{res.us[r.name]:.1f}" if r.name in res.us else "-"
        out.append(f"| {r.name} | {a_rms} | {a_max} | {rr} | {rm} | {us} |")
    return out


def target_lines(results: list[ScenarioResult]) -> list[str]:
    out = ["| scenario | target | limit | mean over seeds | worst seed | |", "|---|---|---|---|---|---|"]
    for res in results:
        for t in res.targets:
            out.append(f"| {t.scenario} | {t.name} | {t.limit} | {t.mean} | {t.worst} | {'PASS' if t.ok else 'MISS'} |")
    return out


def write_markdown(path: Path, header: list[str], results: list[ScenarioResult]) -> None:
    lines = ["# Fusion benchmark (bench/fusion.py)", "", *header, "", "## Targets (issue 6)", ""]
    lines += target_lines(results)
    for res in results:
        lines += ["", f"## {res.name}", "", *table_lines(res)]
        lines += [""] + [f"- {n}" for n in res.notes] if res.notes else []
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


# --- camera-to-IMU time offsets (issue 11) -------------------------------------------------------------------------

OFFSETS_MS = (-10.0, -2.5, 0.0, 5.0, 15.0)
OFFSET_VISION_HZ = 50.0
OFFSET_TD_AFTER_S = 30.0
TARGET_TD_ERR_S = 0.2e-3
TARGET_OFFSET_RMS_RATIO = 1.10
CONVENTIONS = ("instant", "interval-mean")


def interval_mean_imu(sc: Scenario, imu: ImuTable, rate_hz: float) -> ImuTable:
    """The same samples with the motion part replaced by its mean over the interval before each stamp (an
    integrating sensor / many simulators): ``g + mean_(t−dt, t] ω − ω(t)`` (sensor errors as simulated);
    5-point Gauss–Legendre over the interval."""
    dt = 1.0 / rate_hz
    x, wq = np.polynomial.legendre.leggauss(5)
    t = imu.t_s
    st0 = sc.sample(t)
    w_mean = np.zeros_like(imu.gyro_rad_s)
    f_mean = np.zeros_like(imu.accel_m_s2)
    for xi, wi in zip(x, wq, strict=True):
        st = sc.sample(t - dt * (1.0 - xi) / 2.0)
        w_mean += 0.5 * wi * st.omega_b_rad_s
        f_mean += 0.5 * wi * st.specific_force_b()
    return ImuTable(
        t_s=t,
        gyro_rad_s=imu.gyro_rad_s + w_mean - st0.omega_b_rad_s,
        accel_m_s2=imu.accel_m_s2 + f_mean - st0.specific_force_b(),
        temp_c=imu.temp_c,
    )


@dataclass
class OffsetRun:
    rms_deg: FloatArray
    nees_avg: FloatArray
    td_30_s: float
    td_sigma_30_s: float


def offset_case(
    sc: Scenario, model: ImuModel, settings: FilterSettings, seed: int, duration: float, warmup: float,
    td_true_s: float, convention: str,
) -> OffsetRun:
    """One seeded run: IMU stamped on its own clock ``t_imu = t + t_d`` (vision at true capture times, so
    ``t_imu = t_cam + t_d``), fused live (arrival order, 30 ms latency); t̂_d read at ``OFFSET_TD_AFTER_S``;
    errors against the truth at the output stamps (the filter's default output clock is vision's)."""
    sim = ImuSimulator(sc, model, IMU_RATE_HZ, (0.0, 0.0, 0.0), seed, ())
    imu = sim.next_chunk(duration).table
    if convention == "interval-mean":
        imu = interval_mean_imu(sc, imu, IMU_RATE_HZ)
    vis = simulate_vision(
        sc, rate_hz=OFFSET_VISION_HZ, duration_s=duration, sigma_rad=VISION_SIGMA_RAD, seed=10_000 + seed,
        t0_s=0.0021, latency_s=LATENCY_S,
    )
    tl, gl, al = (imu.t_s + td_true_s).tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist()
    temps: list[float | None] = imu.temp_c.tolist() if imu.temp_c is not None else [None] * len(tl)
    arr, tv, qv = (vis.arrival_s + td_true_s).tolist(), vis.t_s.tolist(), vis.q_eb.tolist()
    filt = AttitudeFilter(settings)
    has_td = hasattr(filt, "time_offset_s")
    rows = []
    td30, sd30 = math.nan, math.nan
    j = 0
    for i in range(len(tl)):
        ti = tl[i]
        while j < len(arr) and arr[j] <= ti:
            filt.add_vision(tv[j], qv[j])
            j += 1
        if filt.advance_imu(ti, gl[i], al[i], temps[i]):
            rows.append(filt.raw_state())
        if math.isnan(td30) and ti >= OFFSET_TD_AFTER_S:
            td30 = filt.time_offset_s if has_td else 0.0
            sd30 = math.sqrt(float(filt.state.P[-1, -1])) if has_td and settings.time_offset_state else math.nan
    out = Output(
        t_s=np.array([r[0] for r in rows]), q_eb=np.array([r[1] for r in rows]), P_att=np.array([r[3] for r in rows])
    )
    run = Run(sc, imu, np.zeros((len(imu), 3)), vis)
    e = errors(run, out, warmup)
    assert e.nees is not None
    return OffsetRun(rms(e.angle_deg), e.nees, td30, sd30)


def offsets_study(
    model: ImuModel,
    settings: FilterSettings,
    scenarios: list[str],
    seeds: int,
    duration: float,
    warmup: float,
    offsets_ms: tuple[float, ...] = OFFSETS_MS,
) -> tuple[list[str], bool]:
    """The time-offset table: per scenario × sample convention × true offset, over ``seeds`` seeds."""
    lines = [
        "| scenario | IMU samples | true t_d ms | expected t̂_d ms | t̂_d err at 30 s ms: RMS / worst | 1σ ms |"
        " fused RMS deg (r p y) | RMS / zero-offset run (worst axis) | avg NEES [95 % bounds] | |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    lo, hi = chi2.ppf([0.025, 0.975], 3 * seeds) / seeds
    all_ok = True
    half = 0.5 / IMU_RATE_HZ
    for sc_name in scenarios:
        sc = make_scenario(sc_name)
        for conv in CONVENTIONS:
            base_rms: FloatArray | None = None
            for td_ms in sorted(offsets_ms, key=lambda v: v != 0.0):  # the zero-offset run first
                td = td_ms * 1e-3
                runs = [offset_case(sc, model, settings, k, duration, warmup, td, conv) for k in range(seeds)]
                # Interval-mean samples are the mean over (t − dt, t]: as instants they are dt/2 late.
                expect = td + (half if conv == "interval-mean" else 0.0)
                err = np.array([r.td_30_s - expect for r in runs])
                td_rms, td_worst = float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err)))
                rms_axes = np.mean([r.rms_deg for r in runs], axis=0)
                if base_rms is None:
                    base_rms = rms_axes
                ratio = float(np.max(rms_axes / base_rms))
                m = min(r.nees_avg.size for r in runs)
                nees = float(np.stack([r.nees_avg[:m] for r in runs]).mean(axis=0).mean())
                ok = td_rms <= TARGET_TD_ERR_S and ratio <= TARGET_OFFSET_RMS_RATIO and lo <= nees <= hi
                all_ok &= ok
                sd = float(np.mean([r.td_sigma_30_s for r in runs]))
                lines.append(
                    f"| {sc_name} | {conv} | {td_ms:+.1f} | {expect * 1e3:+.2f}"
                    f" | {td_rms * 1e3:.3f} / {td_worst * 1e3:.3f}"
                    f" | {sd * 1e3:.3f} | {fmt3(rms_axes, '.4f')} | {ratio:.3f} | {nees:.2f} [{lo:.2f}, {hi:.2f}]"
                    f" | {'PASS' if ok else 'MISS'} |"
                )
                print(lines[-1], flush=True)
    return lines, all_ok


# --- main ----------------------------------------------------------------------------------------------------------


# --- speed ---------------------------------------------------------------------------------------------------------

SPEED_IMU_HZ = 1000.0
SPEED_VISION_HZ = 100.0
TARGET_FUSE_VS_IMUFUSION = 0.5
TARGET_LIVE_SAMPLES_PER_S = 30_000.0


def _rig_exe() -> list[str]:
    exe = Path(sys.executable).with_name("rig")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "services.cli"]


def _timed_subprocess(cmd: list[str], env: dict[str, str] | None = None) -> tuple[float, float, str]:
    """(wall s, CPU s of the child, stderr) of one run of ``cmd``."""
    import os
    import resource
    import subprocess

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})}, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {res.stderr.strip()}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, res.stderr


def _live_rate(imu: ImuTable, vis_t: FloatArray, vis_q: FloatArray, sig: FloatArray, settings: FilterSettings,
               kernels: str) -> tuple[float, float, FloatArray]:  # fmt: skip
    """Per-sample live API (add_vision 30 ms late, add_imu → estimate every sample): (samples/s wall, samples/s
    CPU, fused quaternions)."""
    tl, gl, al = imu.t_s.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist()
    temps: list[float | None] = imu.temp_c.tolist() if imu.temp_c is not None else [None] * len(tl)
    tv, qv, sv = vis_t.tolist(), vis_q.tolist(), sig.tolist()
    filt = AttitudeFilter(settings, kernels=kernels)
    q_out = []
    j = 0
    w0, c0 = time.perf_counter(), time.process_time()
    for i in range(len(tl)):
        ti = tl[i]
        while j < len(tv) and tv[j] + LATENCY_S <= ti:
            filt.add_vision(tv[j], qv[j], sv[j])
            j += 1
        est = filt.add_imu(ti, gl[i], al[i], temps[i])
        if est is not None:
            q_out.append(est.q_eb)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return len(tl) / wall, len(tl) / cpu, np.array(q_out)


def speed_study(
    duration_s: float, live_s: float, compile_check: bool, baseline: Path | None = None, repeat: int = 1
) -> list[str]:
    """`rig fuse` (a real subprocess, start-up and I/O included) vs imufusion per sample on one data set, the
    live per-sample API with the compiled kernels vs the numpy reference, import and compile times.

    ``baseline``: a source tree of other code (e.g. ``git archive`` of an earlier commit) whose `rig fuse` and
    live API run on the same data, alternately with this tree's (best of ``repeat`` each: the load of other jobs
    shifts between runs)."""
    import tempfile

    from fusion.conventions import euler_from_quaternion
    from fusion.formats import AttitudeTable, read_attitude_csv, write_attitude_csv, write_imu_csv

    lines: list[str] = []
    model = low_cost_mems()
    settings = settings_for_imu_model(model, SPEED_IMU_HZ)
    sc = make_scenario("rig-3dof")
    sim = ImuSimulator(sc, model, SPEED_IMU_HZ, (0.0, 0.0, 0.0), 0, ())
    imu = sim.next_chunk(duration_s).table
    vis = simulate_vision(sc, rate_hz=SPEED_VISION_HZ, duration_s=duration_s, sigma_rad=VISION_SIGMA_RAD,
                          seed=10_000, t0_s=0.0021)  # fmt: skip
    sig = np.full((vis.t_s.size, 3), VISION_SIGMA_RAD)
    tmp = tempfile.TemporaryDirectory()
    out_dir = Path(tmp.name)  # (~230 MB of CSV for 300 s: not kept)
    imu_csv, vis_csv = out_dir / "speed_imu.csv", out_dir / "speed_vision.csv"
    write_imu_csv(imu_csv, imu)
    write_attitude_csv(vis_csv, AttitudeTable(vis.t_s, euler_from_quaternion(vis.q_eb), sigma_rad=sig, q_eb=vis.q_eb))
    n = len(imu)
    lines.append(
        f"data: rig-3dof {duration_s:.0f} s, IMU {SPEED_IMU_HZ:.0f} Hz ({n} samples, {model.name} preset:"
        f" {settings.n_states} error states incl. the time offset), vision {SPEED_VISION_HZ:.0f} Hz"
        f" ({vis.t_s.size} rows)"
    )
    # import and compile times (subprocesses: a fresh interpreter each)
    w, c, _ = _timed_subprocess([sys.executable, "-c", "import fusion.filter_kernels"])
    w0, c0, _ = _timed_subprocess([sys.executable, "-c", "import fusion.filter_settings"])
    lines.append(f"import fusion.filter_kernels (numba bound on first use): {w:.2f} s wall, {c:.2f} s CPU"
                 f" (vs fusion.filter_settings alone {w0:.2f} s / {c0:.2f} s)")  # fmt: skip
    if compile_check:
        with tempfile.TemporaryDirectory() as cache:
            code = "from fusion.filter_kernels import warm_up; import json; print(json.dumps(warm_up()))"
            for label in ("first call, empty cache (compile)", "next process (from the cache)"):
                w, c, _ = _timed_subprocess([sys.executable, "-c", code], {"NUMBA_CACHE_DIR": cache})
                lines.append(f"kernels {label}: {w:.2f} s wall, {c:.2f} s CPU (process incl. imports)")
    # rig fuse, compiled (default) and with the numpy reference
    fuse = [*_rig_exe(), "fuse", "--imu", str(imu_csv), "--vision", str(vis_csv), "--imu-preset", model.name]
    out_nb, out_np = out_dir / "speed_fused_numba.csv", out_dir / "speed_fused_numpy.csv"
    base_env = {"PYTHONPATH": str(baseline)} if baseline is not None else None
    runs: dict[str, list[tuple[float, float]]] = {"new": [], "base": []}
    for _ in range(max(repeat, 1)):
        runs["new"].append(_timed_subprocess([*fuse, "--out", str(out_nb)])[:2])
        if base_env is not None:
            runs["base"].append(_timed_subprocess([*fuse, "--out", str(out_dir / "base.csv")], base_env)[:2])
    w_nb, c_nb = min(runs["new"])
    w_np, c_np, _ = _timed_subprocess([*fuse, "--out", str(out_np)], {"RIG_FUSION_KERNELS": "numpy"})
    w_help, _, _ = _timed_subprocess([*_rig_exe(), "fuse", "--help"])
    if base_env is not None:
        w_bh, _, _ = _timed_subprocess([*_rig_exe(), "fuse", "--help"], base_env)
        lines.append(f"rig fuse --help of {baseline}: {w_bh:.2f} s wall")
        w_b, c_b = min(runs["base"])
        same = (out_dir / "base.csv").read_bytes() == out_nb.read_bytes()
        lines.append(
            f"rig fuse of {baseline} (same data, alternating with this tree's, best of {len(runs['base'])}):"
            f" {w_b:.2f} s wall -> {n / w_b:,.0f} samples/s ({n / c_b:,.0f} per CPU s); this tree x{w_b / w_nb:.2f}"
            f" wall, x{c_b / c_nb:.2f} CPU; fused CSV {'byte-identical' if same else 'DIFFERENT'}"
        )
    a, b = read_attitude_csv(out_nb), read_attitude_csv(out_np)
    diff = max(
        float(np.max(np.abs(a.euler_rad - b.euler_rad))),
        float(np.max(np.abs(np.asarray(a.q_eb) - np.asarray(b.q_eb)))),
    )
    # imufusion per sample from Python on the same IMU samples
    import imufusion  # noqa: F401  (dev dependency)

    w0, c0 = time.perf_counter(), time.process_time()
    peer_imufusion(imu.gyro_rad_s, imu.accel_m_s2, SPEED_IMU_HZ)
    w_if, c_if = time.perf_counter() - w0, time.process_time() - c0
    r_nb, r_np, r_if = n / w_nb, n / w_np, n / w_if
    lines += [
        f"rig fuse (compiled kernels, best of {len(runs['new'])}): {w_nb:.2f} s wall -> {r_nb:,.0f} samples/s"
        f" ({n / c_nb:,.0f} per CPU s; {c_nb:.2f} CPU s)",
        f"rig fuse (RIG_FUSION_KERNELS=numpy, the reference): {w_np:.2f} s wall -> {r_np:,.0f} samples/s"
        f" ({n / c_np:,.0f} per CPU s); speed-up x{w_np / w_nb:.1f}",
        f"rig fuse --help (start-up alone): {w_help:.2f} s wall",
        f"imufusion (C AHRS, per sample from Python): {w_if:.2f} s wall -> {r_if:,.0f} samples/s"
        f" ({n / c_if:,.0f} per CPU s)",
        f"ratio rig fuse / imufusion: {r_nb / r_if:.2f} wall, {(n / c_nb) / (n / c_if):.2f} CPU"
        f"  (target >= {TARGET_FUSE_VS_IMUFUSION}: {'PASS' if r_nb / r_if >= TARGET_FUSE_VS_IMUFUSION else 'MISS'})",
        f"fused CSV compiled vs numpy reference: max |difference| {diff:.2e} (angles rad, quaternion; the files"
        " print 1e-6 deg: a last-digit flip is 1.7e-8 rad)",
    ]
    tmp.cleanup()
    # live per-sample API on the first live_s seconds
    k = imu.t_s < live_s
    imu_live = ImuTable(imu.t_s[k], imu.gyro_rad_s[k], imu.accel_m_s2[k], None if imu.temp_c is None else imu.temp_c[k])
    _live_rate(ImuTable(imu.t_s[:200], imu.gyro_rad_s[:200], imu.accel_m_s2[:200]), vis.t_s, vis.q_eb, sig,
               settings, "numba")  # (kernels loaded)  # fmt: skip
    lw_nb, lc_nb, q_nb = _live_rate(imu_live, vis.t_s, vis.q_eb, sig, settings, "numba")
    lw_np, lc_np, q_np = _live_rate(imu_live, vis.t_s, vis.q_eb, sig, settings, "numpy")
    if baseline is not None:
        lines.append(_baseline_live(baseline, live_s, duration_s))
    ok = lw_nb >= TARGET_LIVE_SAMPLES_PER_S
    lines += [
        f"live per-sample API ({int(k.sum())} samples): compiled kernels {lw_nb:,.0f} samples/s ({lc_nb:,.0f} per CPU"
        f" s), numpy reference {lw_np:,.0f} ({lc_np:,.0f} per CPU s); target >= {TARGET_LIVE_SAMPLES_PER_S:,.0f}:"
        f" {'PASS' if ok else 'MISS'}; max |q difference| {float(np.max(np.abs(q_nb - q_np))):.2e}",
    ]
    return lines


def _baseline_live(baseline: Path, live_s: float, duration_s: float) -> str:
    """The live per-sample API of the ``baseline`` tree on the same data (a subprocess importing that tree)."""
    import json
    import subprocess

    here = Path(__file__).resolve()
    # the baseline's packages first (their submodules then resolve inside that tree), then this module's study
    code = (
        "import sys, json, importlib.util as u\n"
        "import fusion, imu\n"
        f"spec = u.spec_from_file_location('bench_speed', {str(here)!r}); bf = u.module_from_spec(spec)\n"
        "sys.modules['bench_speed'] = bf; spec.loader.exec_module(bf)\n"
        "assert fusion.__file__.startswith(sys.argv[1]), fusion.__file__\n"
        f"print(json.dumps(bf._live_only({live_s!r}, {duration_s!r})))\n"
    )
    res = subprocess.run([sys.executable, "-c", code, str(baseline)], cwd=baseline, capture_output=True, text=True,
                         check=False)  # fmt: skip
    if res.returncode != 0:
        return f"live API of {baseline}: failed ({res.stderr.strip().splitlines()[-1:]})"
    r = json.loads(res.stdout.strip().splitlines()[-1])
    return (
        f"live per-sample API of {baseline} (same data): compiled kernels {r['numba'][0]:,.0f} samples/s"
        f" ({r['numba'][1]:,.0f} per CPU s), numpy reference {r['numpy'][0]:,.0f} ({r['numpy'][1]:,.0f} per CPU s)"
    )


def _live_only(live_s: float, duration_s: float) -> dict[str, tuple[float, float]]:
    """The live API rates of the code this module imports, on the speed study's data (for ``--baseline``)."""
    model = low_cost_mems()
    settings = settings_for_imu_model(model, SPEED_IMU_HZ)
    sc = make_scenario("rig-3dof")
    sim = ImuSimulator(sc, model, SPEED_IMU_HZ, (0.0, 0.0, 0.0), 0, ())
    imu = sim.next_chunk(min(live_s, duration_s)).table
    vis = simulate_vision(sc, rate_hz=SPEED_VISION_HZ, duration_s=duration_s, sigma_rad=VISION_SIGMA_RAD,
                          seed=10_000, t0_s=0.0021)  # fmt: skip
    sig = np.full((vis.t_s.size, 3), VISION_SIGMA_RAD)
    k = imu.t_s < live_s
    imu_live = ImuTable(imu.t_s[k], imu.gyro_rad_s[k], imu.accel_m_s2[k], None if imu.temp_c is None else imu.temp_c[k])
    _live_rate(ImuTable(imu.t_s[:200], imu.gyro_rad_s[:200], imu.accel_m_s2[:200]), vis.t_s, vis.q_eb, sig,
               settings, "numba")  # fmt: skip
    out = {}
    for kern in ("numba", "numpy"):
        w, c, _ = _live_rate(imu_live, vis.t_s, vis.q_eb, sig, settings, kern)
        out[kern] = (w, c)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="Monte Carlo seeds per scenario (default 20)")
    ap.add_argument("--duration", type=float, default=40.0, help="run length, s (default 40)")
    ap.add_argument("--warmup", type=float, default=5.0, help="errors counted from this time, s (default 5)")
    ap.add_argument("--quick", action="store_true", help="3 seeds x 32 s (about a minute); not for the record")
    ap.add_argument("--no-peers", action="store_true", help="skip imufusion / ahrs")
    ap.add_argument("--ablation", action="store_true", help="also compare the calibration-state choices")
    ap.add_argument("--scenarios", default="paper-pitch,rig-3dof")
    ap.add_argument("--repeat", type=int, default=3, help="timing: best of N runs (default 3)")
    ap.add_argument("--out", type=Path, default=OUT_MD, help=f"markdown table (default {OUT_MD})")
    ap.add_argument(
        "--offsets",
        action="store_true",
        help="camera-to-IMU time-offset study only (true offsets × sample conventions × scenarios)",
    )
    ap.add_argument(
        "--offset-values",
        default=",".join(f"{v:g}" for v in OFFSETS_MS),
        help="true offsets for --offsets, ms (comma-separated; 0 first is the reference)",
    )
    ap.add_argument("--speed", action="store_true", help="speed study only: rig fuse vs imufusion, live API")
    ap.add_argument("--speed-duration", type=float, default=300.0, help="speed study data length, s (default 300)")
    ap.add_argument("--speed-live", type=float, default=30.0, help="live API timing over the first S s (default 30)")
    ap.add_argument("--no-compile-check", action="store_true", help="speed study: skip the cold-cache compile")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="speed study: a source tree of other code (git archive of a commit) run on the same data")
    ap.add_argument("--speed-repeat", type=int, default=3, help="speed study: best of N rig fuse runs (default 3)")
    args = ap.parse_args(argv)
    if args.speed:
        lines = speed_study(args.speed_duration, args.speed_live, not args.no_compile_check, args.baseline,
                            args.speed_repeat)  # fmt: skip
        print("\n".join(lines))
        return 0
    if args.offsets:
        model = low_cost_mems()
        settings = settings_for_imu_model(model, IMU_RATE_HZ)
        seeds = 3 if args.quick else args.seeds
        print(
            f"time offsets: {model.name} preset at {IMU_RATE_HZ:.0f} Hz, vision {np.rad2deg(VISION_SIGMA_RAD):.2f} deg"
            f" at {OFFSET_VISION_HZ:.0f} Hz ({LATENCY_S * 1e3:.0f} ms late, live),"
            f" {seeds} seeds x {args.duration:.0f} s,"
            f" errors from {args.warmup:.0f} s; filter: {settings.n_states} error states"
        )
        values = tuple(float(v) for v in args.offset_values.split(","))
        if 0.0 not in values:
            ap.error("--offset-values must include 0 (the reference run)")
        lines, ok = offsets_study(
            model, settings, args.scenarios.split(","), seeds, args.duration, args.warmup, values
        )
        print("\n".join(lines))
        print("all offset targets:", "PASS" if ok else "MISS")
        return 0
    seeds = 3 if args.quick else args.seeds
    duration = 32.0 if args.quick else args.duration
    if duration < DROPOUT_S[1] + 3.0 or duration <= BIAS_AFTER_S:
        ap.error(f"--duration must be >= {DROPOUT_S[1] + 3.0:.0f} s (dropout study) and > {BIAS_AFTER_S:.0f} s")
    model = low_cost_mems()
    settings = settings_for_imu_model(model, IMU_RATE_HZ)
    cmd = "bench/fusion.py " + " ".join(sys.argv[1:] if argv is None else argv)
    header = [
        f"Command: `.venv/bin/python {cmd.strip()}`",
        "",
        f"- IMU: `{model.name}` preset (noise 0.005 °/s/√Hz, bias instability 15 °/h, g-sensitivity 0.1 °/s/g,"
        f" 42 Hz low-pass, 131 LSB/(°/s), temperature drift) with turn-on bias 0.5 °/s and scale factor /"
        f" misalignment 0.3 % (1σ), {IMU_RATE_HZ:.0f} Hz, `imu.simulator`",
        f"- vision: truth ⊗ noise {np.rad2deg(VISION_SIGMA_RAD):.2f}° 1σ per axis, "
        + ", ".join(f"{k} {v:.0f} Hz" for k, v in VISION_RATE_HZ.items())
        + f", stamped at capture, delivered {LATENCY_S * 1e3:.0f} ms late (live filter: arrival order)",
        f"- {seeds} seeds × {duration:.0f} s per scenario; errors from t = {args.warmup:.0f} s; dropout"
        f" {DROPOUT_S[0]:.0f}–{DROPOUT_S[1]:.0f} s; filter: {settings.n_states} error states",
        "- µs/sample: process CPU time, best of the timing runs (seed 0)",
    ]
    for line in header:
        print(line)
    print(f"filter settings: {settings}")
    convs: dict[str, PeerConvention] = {}
    if not args.no_peers:
        for name, peer in PEERS.items():
            conv, err = calibrate_peer(peer)
            convs[name] = conv
            print(f"peer {name}: convention {conv} (ideal-IMU roll/pitch RMS {np.rad2deg(err):.3f} deg)")
    results: list[ScenarioResult] = []
    for sc_name in args.scenarios.split(","):
        res = run_scenario(sc_name, model, settings, convs, seeds, duration, args.warmup, args.repeat)
        results.append(res)
        print(f"\n== {sc_name}")
        print("\n".join(table_lines(res)))
        for n in res.notes:
            print(n)
        if args.ablation:
            ablation(make_scenario(sc_name), model, settings, min(seeds, 8), duration, args.warmup)
    print("\n== targets")
    print("\n".join(target_lines(results)))
    write_markdown(args.out, header, results)
    print(f"\nwrote {args.out}")
    return 0


def ablation(
    sc: Scenario, model: ImuModel, settings: FilterSettings, seeds: int, duration: float, warmup: float
) -> None:
    print(f"ablation ({sc.name}, {seeds} seeds): fused RMS / vision sigma; bias RMS after 30 s (deg/s); us/sample")
    for label, s in (
        ("15+9 (full + g-sens)", settings),
        ("15 (full: scale+misalignment)", settings.replace(g_sensitivity_states=False)),
        ("9 (scale only)", settings.replace(g_sensitivity_states=False, calibration="scale")),
        ("6 (bias only)", settings.replace(g_sensitivity_states=False, calibration="none")),
    ):
        r, us, br = [], [], []
        for seed in range(seeds):
            run = make_run(sc, model, seed, duration)
            o = ours_online(run, s)
            r.append(rms(errors(run, o, warmup).angle_deg))
            br.append(bias_errors(run, o, s, BIAS_AFTER_S)[0])
            us.append(o.elapsed_s / o.n_imu * 1e6)
        ratio = np.mean(r, axis=0) / np.rad2deg(VISION_SIGMA_RAD)
        print(f"  {label:<32} {fmt3(ratio, '.3f')}   {fmt3(np.mean(br, axis=0), '.4f')}   {np.median(us):.1f} us")


if __name__ == "__main__":
    raise SystemExit(main())
