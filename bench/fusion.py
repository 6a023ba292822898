"""Fusion benchmark: our filter vs imufusion (x-io Fusion AHRS) and ahrs (EKF, Madgwick) on the same data.

Data (seeded Monte Carlo): ``paper-pitch`` and ``rig-3dof`` truth; a low-cost MEMS IMU (the ``mpu6050`` preset
of :mod:`imu.presets` — 0.005 °/s/√Hz, bias instability, g-sensitivity, 42 Hz low-pass, quantisation,
temperature drift — with its turn-on bias set to 0.5 °/s 1σ and scale factor / misalignment to 0.3 % 1σ)
at 200 Hz through :func:`imu.simulator.simulate_imu`; vision = truth ⊗ a random rotation of 0.05° 1σ per
axis at 100 Hz (paper-pitch) / 50 Hz (rig-3dof), stamped at capture, delivered 30 ms late.

Methods: ours IMU only; ours IMU + vision live (online, latency compensated by rewinding); ours offline
(``fuse_offline``) and smoothed (RTS); vision alone; imufusion AHRS; ahrs EKF; ahrs Madgwick (IMU only —
they have no attitude-measurement input). Errors from t ≥ ``--warmup`` s. Peers' quaternion conventions are
calibrated once on an ideal-IMU run (printed). Peers' Euler rates: their attitude with the raw gyro through
the kinematic relation.

Run: ``.venv/bin/python bench/fusion.py [--seeds N] [--duration S] [--quick] [--no-peers] [--ablation]``.
Timings are wall-clock on a shared 2-core machine (pessimistic).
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
from fusion.ekf import AttitudeFilter, FilterSettings, euler_rate_matrix
from fusion.filter_sim import SimulatedVision, simulate_vision, truth_table
from fusion.formats import ImuTable
from fusion.motion import Scenario, make_scenario
from fusion.offline import fuse_offline
from imu.model import ImuModel
from imu.presets import get_preset
from imu.simulator import ImuSimulator
from services.cli_fuse import settings_for_imu_model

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


def ours_online(run: Run, settings: FilterSettings, *, use_vision: bool = True) -> Output:
    """Live use: IMU samples and late vision messages in arrival order; the estimate after each sample."""
    imu = run.imu
    tl, gl, al = imu.t_s.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist()
    vis = run.vision
    order = np.argsort(vis.arrival_s, kind="stable")
    arr = vis.arrival_s[order].tolist() if use_vision else []
    tv, qv = vis.t_s[order].tolist(), vis.q_eb[order].tolist()
    filt = AttitudeFilter(settings)
    filt.nis_log = {}
    rows = []
    j = 0
    t0 = time.perf_counter()
    for i in range(len(tl)):
        ti = tl[i]
        while j < len(arr) and arr[j] <= ti:
            filt.add_vision(tv[j], qv[j])
            j += 1
        if filt.advance_imu(ti, gl[i], al[i]):
            rows.append(filt.raw_state())
    elapsed = time.perf_counter() - t0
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
    t0 = time.perf_counter()
    out = fuse_offline(run.imu, run.vision.table(), settings, smooth=smooth)
    elapsed = time.perf_counter() - t0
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
    t0 = time.perf_counter()
    q = peer(g, a, IMU_RATE_HZ)
    elapsed = time.perf_counter() - t0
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
class Row:
    name: str
    angle_rms: list[FloatArray] = field(default_factory=list)
    angle_max: list[FloatArray] = field(default_factory=list)
    rate_rms: list[FloatArray] = field(default_factory=list)
    rate_max: list[FloatArray] = field(default_factory=list)
    us: list[float] = field(default_factory=list)

    def add(self, e: Errors, out: Output) -> None:
        self.angle_rms.append(rms(e.angle_deg))
        self.angle_max.append(np.max(np.abs(e.angle_deg), axis=0))
        if e.rate is not None:
            self.rate_rms.append(rms(e.rate))
            self.rate_max.append(np.max(np.abs(e.rate), axis=0))
        if out.n_imu:
            self.us.append(out.elapsed_s / out.n_imu * 1e6)


def fmt3(v: FloatArray, f: str) -> str:
    return " ".join(format(float(x), f) for x in v)


def print_table(title: str, rows: list[Row]) -> None:
    print(f"\n{title}")
    print(
        f"{'method':<24} {'angle RMS deg (r p y)':>26} {'angle max deg (r p y)':>26}"
        f" {'Euler-rate RMS rad/s':>26} {'Euler-rate max rad/s':>26} {'us/sample':>9}"
    )
    for r in rows:
        a_rms = np.mean(r.angle_rms, axis=0)
        a_max = np.max(r.angle_max, axis=0)
        rr = fmt3(np.mean(r.rate_rms, axis=0), "8.5f") if r.rate_rms else f"{'-':>26}"
        rm = fmt3(np.max(r.rate_max, axis=0), "8.5f") if r.rate_max else f"{'-':>26}"
        us = f"{np.median(r.us):9.1f}" if r.us else f"{'-':>9}"
        print(f"{r.name:<24} {fmt3(a_rms, '8.4f'):>26} {fmt3(a_max, '8.4f'):>26} {rr:>26} {rm:>26} {us}")


# --- main ----------------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="Monte Carlo seeds per scenario (default 20)")
    ap.add_argument("--duration", type=float, default=40.0, help="run length, s (default 40)")
    ap.add_argument("--warmup", type=float, default=5.0, help="errors counted from this time, s (default 5)")
    ap.add_argument("--quick", action="store_true", help="3 seeds, 32 s, no dropout/outlier/ablation studies")
    ap.add_argument("--no-peers", action="store_true", help="skip imufusion / ahrs")
    ap.add_argument("--ablation", action="store_true", help="also compare the calibration-state choices")
    ap.add_argument("--scenarios", default="paper-pitch,rig-3dof")
    args = ap.parse_args(argv)
    seeds = 3 if args.quick else args.seeds
    duration = 32.0 if args.quick else args.duration
    model = low_cost_mems()
    settings = settings_for_imu_model(model, IMU_RATE_HZ)
    print(f"IMU: {model.name} modified (turn-on bias 0.5 deg/s, scale/misalignment 0.3 %), {IMU_RATE_HZ:.0f} Hz")
    print(
        f"vision: sigma {np.rad2deg(VISION_SIGMA_RAD):.3f} deg, latency {LATENCY_S * 1e3:.0f} ms,"
        f" rates {VISION_RATE_HZ}"
    )
    print(f"seeds {seeds}, duration {duration:.0f} s, warm-up {args.warmup:.0f} s; filter: {settings.n_states} states")
    print(f"filter settings: {settings}")
    convs: dict[str, PeerConvention] = {}
    if not args.no_peers:
        for name, peer in PEERS.items():
            conv, err = calibrate_peer(peer)
            convs[name] = conv
            print(f"peer {name}: convention {conv} (ideal-IMU roll/pitch RMS {np.rad2deg(err):.3f} deg)")
    verdicts: list[tuple[str, bool, str]] = []
    for sc_name in args.scenarios.split(","):
        sc = make_scenario(sc_name)
        rows = {
            n: Row(n)
            for n in (
                "ours IMU+vision (live)",
                "ours IMU+vision offline",
                "ours smoothed (RTS)",
                "ours IMU only",
                "vision alone",
                *convs,
            )
        }
        nees_runs: list[FloatArray] = []
        nis_all: list[float] = []
        bias_err: list[float] = []
        for seed in range(seeds):
            run = make_run(sc, model, seed, duration)
            live = ours_online(run, settings)
            e_live = errors(run, live, args.warmup)
            rows["ours IMU+vision (live)"].add(e_live, live)
            assert e_live.nees is not None
            nees_runs.append(e_live.nees)
            nis_all.extend(live.nis)
            assert live.bias is not None
            tb = np.array([run.true_bias[np.searchsorted(run.imu.t_s, t - 1e-9)] for t in live.t_s[-1:]])
            late = live.t_s >= 30.0
            if np.any(late):
                idx = np.searchsorted(run.imu.t_s, live.t_s[late] + settings.imu_delay_s - 1e-9)
                idx = np.clip(idx, 0, len(run.imu) - 1)
                bias_err.append(float(np.max(np.abs(live.bias[late] - run.true_bias[idx]))))
            del tb
            for name, smooth in (("ours IMU+vision offline", False), ("ours smoothed (RTS)", True)):
                o = ours_offline(run, settings, smooth=smooth)
                rows[name].add(errors(run, o, args.warmup), o)
            imu_only = ours_online(run, settings, use_vision=False)
            rows["ours IMU only"].add(errors(run, imu_only, args.warmup), imu_only)
            v = vision_alone(run)
            rows["vision alone"].add(errors(run, v, args.warmup), v)
            for name, conv in convs.items():
                o = run_peer(PEERS[name], conv, run)
                rows[name].add(errors(run, o, args.warmup), o)
            print(f"  {sc_name} seed {seed} done", file=sys.stderr)
        print_table(
            f"== {sc_name}: {seeds} seeds x {duration:.0f} s (errors from t = {args.warmup:.0f} s)", list(rows.values())
        )
        # consistency
        m = min(x.size for x in nees_runs)
        nees_mat = np.stack([x[:m] for x in nees_runs])
        per_epoch = nees_mat.mean(axis=0)
        lo, hi = chi2.ppf([0.025, 0.975], 3 * seeds) / seeds
        inside = float(np.mean((per_epoch >= lo) & (per_epoch <= hi)))
        n_all = nees_mat.size
        glo, ghi = chi2.ppf([0.025, 0.975], 3 * n_all) / n_all
        nis = np.array(nis_all)
        nlo, nhi = chi2.ppf([0.025, 0.975], 3 * nis.size) / nis.size
        print(
            f"NEES (live, 3 dof): mean {nees_mat.mean():.3f}; per-epoch {seeds}-run average inside"
            f" [{lo:.2f}, {hi:.2f}] for {inside * 100:.1f} % of epochs; grand-mean bound [{glo:.3f}, {ghi:.3f}]"
        )
        print(f"NIS (vision, 3 dof): mean {nis.mean():.3f} over {nis.size} updates; bound [{nlo:.3f}, {nhi:.3f}]")
        live_rms = np.mean(rows["ours IMU+vision (live)"].angle_rms, axis=0)
        ratio = live_rms / np.rad2deg(VISION_SIGMA_RAD)
        rate_rms = np.mean(rows["ours IMU+vision (live)"].rate_rms, axis=0)
        print(f"fused RMS / vision sigma (live): {fmt3(ratio, '.3f')}; Euler-rate RMS {fmt3(rate_rms, '.5f')} rad/s")
        if bias_err:
            print(
                f"gyro bias error after 30 s: max {np.rad2deg(max(bias_err)):.5f} deg/s,"
                f" median of runs {np.rad2deg(np.median(bias_err)):.5f} deg/s"
            )
            verdicts.append(
                (
                    f"{sc_name} bias < 0.01 deg/s",
                    np.rad2deg(max(bias_err)) < TARGET_BIAS_DEG_S,
                    f"{np.rad2deg(max(bias_err)):.4f}",
                )
            )
        verdicts.append((f"{sc_name} RMS <= 0.3 vision", bool(np.all(ratio <= TARGET_RMS_RATIO)), fmt3(ratio, ".3f")))
        verdicts.append(
            (f"{sc_name} rate RMS <= 0.003", bool(np.all(rate_rms <= TARGET_RATE_RMS)), fmt3(rate_rms, ".5f"))
        )
        verdicts.append((f"{sc_name} NEES mean in bounds", bool(lo <= nees_mat.mean() <= hi), f"{nees_mat.mean():.3f}"))
        verdicts.append((f"{sc_name} NIS mean in bounds", bool(nlo <= nis.mean() <= nhi), f"{nis.mean():.3f}"))
        us_live = np.median(rows["ours IMU+vision (live)"].us)
        us_off = np.median(rows["ours IMU+vision offline"].us)
        verdicts.append((f"{sc_name} speed offline", 1e6 / us_off >= TARGET_SAMPLES_PER_S, f"{1e6 / us_off:.0f}/s"))
        verdicts.append((f"{sc_name} speed live", 1e6 / us_live >= TARGET_SAMPLES_PER_S, f"{1e6 / us_live:.0f}/s"))
        if convs:
            total = {n: float(np.mean([np.sqrt(np.mean(a**2)) for a in rows[n].angle_rms])) for n in rows}
            best_peer = min(total[n] for n in convs)
            verdicts.append(
                (f"{sc_name} ours beats every peer", total["ours IMU+vision (live)"] < best_peer, f"{best_peer:.3f}")
            )
        if not args.quick:
            study_dropout_outliers(sc, model, settings, seeds, duration, args.warmup, verdicts)
        if args.ablation:
            ablation(sc, model, settings, min(seeds, 8), duration, args.warmup)
    print("\ntarget check:")
    for name, ok, val in verdicts:
        print(f"  {'PASS' if ok else 'MISS'}  {name}: {val}")
    return 0


def study_dropout_outliers(
    sc: Scenario,
    model: ImuModel,
    settings: FilterSettings,
    seeds: int,
    duration: float,
    warmup: float,
    verdicts: list[tuple[str, bool, str]],
) -> None:
    a, b = DROPOUT_S
    drop_max, recov, clean_rms, dirty_rms = [], [], [], []
    for seed in range(seeds):
        run = make_run(sc, model, seed, duration, dropout=True)
        e = errors(run, ours_online(run, settings), warmup)
        steady = e.total_deg[(e.t_s >= 10.0) & (e.t_s < a)]
        drop_max.append(float(np.max(e.total_deg[(e.t_s >= a) & (e.t_s < b + 0.05)])))
        after = e.total_deg[(e.t_s >= b + 1.0) & (e.t_s < b + 3.0)]
        recov.append(float(np.max(after) - np.max(steady)))
        clean = make_run(sc, model, seed, duration)
        dirty = make_run(sc, model, seed, duration, outliers=0.05)
        clean_rms.append(rms(errors(clean, ours_online(clean, settings), warmup).angle_deg))
        dirty_rms.append(rms(errors(dirty, ours_online(dirty, settings), warmup).angle_deg))
    change = np.mean(dirty_rms, axis=0) / np.mean(clean_rms, axis=0) - 1.0
    print(
        f"dropout {a:.0f}-{b:.0f} s: max total error during dropout {max(drop_max):.4f} deg"
        f" (median {np.median(drop_max):.4f}); 1-3 s after return, max error exceeds the steady-state max by"
        f" {max(recov):+.4f} deg at worst (median {np.median(recov):+.4f})"
    )
    print(f"5 % outliers of 5 deg: RMS change per axis {fmt3(change * 100, '+.2f')} %")
    verdicts.append(
        (f"{sc.name} dropout max <= 0.2 deg", max(drop_max) <= TARGET_DROPOUT_MAX_DEG, f"{max(drop_max):.4f}")
    )
    verdicts.append((f"{sc.name} recovery within 0.02 deg", max(recov) <= TARGET_RECOVERY_DEG, f"{max(recov):+.4f}"))
    verdicts.append(
        (
            f"{sc.name} outliers change < 10 %",
            bool(np.all(np.abs(change) < TARGET_OUTLIER_CHANGE)),
            fmt3(change, "+.3f"),
        )
    )


def ablation(
    sc: Scenario, model: ImuModel, settings: FilterSettings, seeds: int, duration: float, warmup: float
) -> None:
    print(f"ablation ({sc.name}, {seeds} seeds): fused RMS / vision sigma, us/sample (live)")
    for label, s in (
        ("15+9 (full + g-sens)", settings),
        ("15 (full: scale+misalignment)", settings.replace(g_sensitivity_states=False)),
        ("9 (scale only)", settings.replace(g_sensitivity_states=False, calibration="scale")),
        ("6 (bias only)", settings.replace(g_sensitivity_states=False, calibration="none")),
    ):
        r, us = [], []
        for seed in range(seeds):
            run = make_run(sc, model, seed, duration)
            o = ours_online(run, s)
            r.append(rms(errors(run, o, warmup).angle_deg))
            us.append(o.elapsed_s / o.n_imu * 1e6)
        ratio = np.mean(r, axis=0) / np.rad2deg(VISION_SIGMA_RAD)
        print(f"  {label:<32} {fmt3(ratio, '.3f')}   {np.median(us):.1f} us")


if __name__ == "__main__":
    raise SystemExit(main())
