"""Pitch sweeping through +90°: vision and fused uncertainty are carried as a body-axes rotation-vector
covariance, so both keep measuring through the gimbal band — offline (``fuse_offline`` + the CSV files) and
through the fusion service's handlers with every message encoded and decoded as on the wire."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from test_services_helpers import FakeNode, FakePub

from fusion.conventions import (
    GIMBAL_LOCK_MIN_COS_PITCH,
    GRAVITY_M_S2,
    attitude_error_rotvec,
    euler_from_quaternion,
    quaternion_from_rotvec,
    quaternion_multiply,
    rotate_vector,
)
from fusion.filter_records import FLAG_BITS
from fusion.filter_settings import FilterSettings
from fusion.formats import AttitudeTable, ImuTable, read_attitude_csv, write_attitude_csv
from fusion.offline import fuse_offline
from services.nodes.fusion import FusionService, FusionServiceSettings
from services.runtime.messages import (
    ImuSample,
    VisionAttitude,
    cov_from_wire,
    cov_to_wire,
    decode,
    encode,
)

IMU_RATE_HZ = 200.0
VISION_RATE_HZ = 50.0
PITCH_START_DEG = 70.0
PITCH_RATE_DEG_S = 10.0
DURATION_S = 4.0  # pitch 70° → 110° (through the vertical at t = 2 s, exactly on an IMU sample and a frame)
VISION_SIGMA_DEG = 0.05
MAX_ERROR_DEG = 0.1
"""Fused error bound through the sweep (vision 1σ 0.05°, perfect gyro); coasting on the gyro alone after the
band's frames were withheld gave up to 4.5°."""
T0_NS = 1_700_000_000_000_000_000
INIT_S = 0.1
"""The live filter initialises from the first frame once its state (``delay_horizon_s`` behind) reaches it."""


def _truth_q(t_s: np.ndarray) -> np.ndarray:
    """(N, 4) nose-up rotation about body y at PITCH_RATE_DEG_S from PITCH_START_DEG (roll = yaw = 0 before 90°)."""
    th = np.radians(PITCH_START_DEG + PITCH_RATE_DEG_S * t_s)
    return np.stack([np.cos(th / 2), np.zeros_like(th), np.sin(th / 2), np.zeros_like(th)], axis=-1)


def _imu() -> ImuTable:
    t = np.arange(0.0, DURATION_S + 1e-9, 1.0 / IMU_RATE_HZ)
    gyro = np.zeros((t.size, 3))
    gyro[:, 1] = math.radians(PITCH_RATE_DEG_S)
    q = _truth_q(t)
    q_be = q * np.array([1.0, -1.0, -1.0, -1.0])
    accel = rotate_vector(q_be, np.array([0.0, 0.0, -GRAVITY_M_S2]))  # f = R_ebᵀ (−g_e)
    return ImuTable(t_s=t, gyro_rad_s=gyro, accel_m_s2=accel)


def _vision(seed: int = 3, noise_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame times (N,), measured q_eb (N, 4) = truth ⊗ exp(noise) and their body covariance (N, 3, 3);
    ``noise_scale`` 0: noise-free attitudes (the fused estimate then passes exactly through the vertical)."""
    t = np.arange(0.0, DURATION_S + 1e-9, 1.0 / VISION_RATE_HZ)
    rng = np.random.default_rng(seed)
    sig = math.radians(VISION_SIGMA_DEG)
    noise = rng.normal(0.0, sig, (t.size, 3)) * noise_scale
    noise[np.argmin(np.abs(t - 2.0))] = 0.0  # the frame at t = 2 s is exactly at 90° pitch
    q = quaternion_multiply(_truth_q(t), quaternion_from_rotvec(noise))
    cov = np.broadcast_to(np.eye(3) * sig**2, (t.size, 3, 3)).copy()
    return t, q, cov


def _euler_sigma_or_nan(euler: np.ndarray, cov: np.ndarray) -> np.ndarray:
    from fusion.filter_math import euler_sigma_rad

    return np.asarray(euler_sigma_rad(euler, cov), dtype=np.float64)


def test_offline_fusion_measures_through_the_vertical(tmp_path: Path) -> None:
    imu = _imu()
    tv, qv, cov = _vision()
    euler = euler_from_quaternion(qv)
    assert np.any(np.abs(np.cos(euler[:, 1])) < GIMBAL_LOCK_MIN_COS_PITCH), "a frame exactly at 90° pitch"
    sigma = _euler_sigma_or_nan(euler, cov)
    assert np.any(np.isnan(sigma)), "the Euler 1σ is undefined there"
    vis_path = tmp_path / "vision.csv"
    write_attitude_csv(vis_path, AttitudeTable(t_s=tv, euler_rad=euler, sigma_rad=sigma, q_eb=qv, cov_rotvec_rad2=cov))
    vision = read_attitude_csv(vis_path)  # empty sigma cells read back as undefined
    assert vision.cov_rotvec_rad2 is not None and np.allclose(vision.cov_rotvec_rad2, cov, rtol=1e-5)
    counters: dict[str, int] = {}
    for smooth in (False, True):
        out = fuse_offline(imu, vision, FilterSettings(), smooth=smooth, counters_out=counters)
        assert out.q_eb is not None and out.cov_rotvec_rad2 is not None and out.sigma_rad is not None
        assert np.all(np.diff(out.t_s) < 1.5 / IMU_RATE_HZ), "no hole in the output"
        assert out.t_s[-1] >= DURATION_S - 1e-9
        err = np.degrees(np.linalg.norm(attitude_error_rotvec(out.q_eb, _truth_q(out.t_s)), axis=1))
        assert np.max(err[out.t_s > 0.5]) < MAX_ERROR_DEG
        assert np.all(np.isfinite(out.cov_rotvec_rad2))
        band = np.abs(np.cos(out.euler_rad[:, 1])) < 0.1  # within ~5.7° of the vertical
        assert np.sum(band) > 0.5 * IMU_RATE_HZ
        flags = out.extra["flags"].astype(int)
        assert np.all(flags[out.t_s > 0.5] & FLAG_BITS["vision_ok"]), "vision used all through the band"
        path = tmp_path / f"fused_{smooth}.csv"
        write_attitude_csv(path, out)
        back = read_attitude_csv(path)
        assert len(back) == len(out)
    assert counters["vision_rejected"] == 0
    # All but the initialising one, and the last frame (at the final IMU sample: due at t_cam + t̂_d, after it).
    assert counters["vision_accepted"] >= tv.size - 2


def test_fusion_service_publishes_every_sample_through_the_vertical() -> None:
    imu = _imu()
    tv, qv, cov = _vision(noise_scale=0.0)
    euler = euler_from_quaternion(qv)
    sigma = _euler_sigma_or_nan(euler, cov)
    settings = FusionServiceSettings()
    pub = FakePub(through_codec=True)
    svc = FusionService(FakeNode(), pub, settings, FilterSettings(history_s=2.0))  # type: ignore[arg-type]
    j = 0
    for i, t in enumerate(imu.t_s):
        t_ns = T0_NS + round(float(t) * 1e9)
        while j < tv.size and tv[j] <= t + 1e-12:
            s_deg = [None if not math.isfinite(v) else math.degrees(v) for v in sigma[j]]
            e_deg = np.degrees(euler[j])
            msg = VisionAttitude(
                t_ns=T0_NS + round(float(tv[j]) * 1e9), seq=j, roll_deg=float(e_deg[0]), pitch_deg=float(e_deg[1]),
                yaw_deg=float(e_deg[2]), roll_sigma_deg=s_deg[0], pitch_sigma_deg=s_deg[1], yaw_sigma_deg=s_deg[2],
                qw=float(qv[j, 0]), qx=float(qv[j, 1]), qy=float(qv[j, 2]), qz=float(qv[j, 3]),
                cov_rotvec_rad2=cov_to_wire(cov[j]),
            )  # fmt: skip
            svc.on_vision(decode(encode(msg), VisionAttitude), t_ns)
            j += 1
        g, a = imu.gyro_rad_s[i], imu.accel_m_s2[i]
        sample = ImuSample(t_ns=t_ns, seq=i, gx_rad_s=float(g[0]), gy_rad_s=float(g[1]), gz_rad_s=float(g[2]),
                           ax_m_s2=float(a[0]), ay_m_s2=float(a[1]), az_m_s2=float(a[2]))  # fmt: skip
        svc.on_imu(decode(encode(sample), ImuSample), t_ns)
    msgs = pub.msgs
    assert svc.counters["imu_used"] == imu.t_s.size
    assert len(msgs) == svc.counters["fused_published"] == svc.n_imu, "every initialised sample published"
    assert len(msgs) >= imu.t_s.size - int(INIT_S * IMU_RATE_HZ)  # from initialisation (behind the delay horizon) on
    assert np.all(np.diff([m.t_ns for m in msgs]) == round(1e9 / IMU_RATE_HZ)), "no hole in the output"
    t_s = np.array([(m.t_ns - T0_NS) / 1e9 for m in msgs])
    q = np.array([[m.qw, m.qx, m.qy, m.qz] for m in msgs])
    err = np.degrees(np.linalg.norm(attitude_error_rotvec(q, _truth_q(t_s)), axis=1))
    late = t_s > 0.5
    assert np.max(err[late]) < MAX_ERROR_DEG
    assert all(m.mode == "fused" for m, keep in zip(msgs, late, strict=True) if keep)
    assert all(m.cov_rotvec_rad2 is not None for m in msgs)
    cos_pitch = np.abs(np.cos(np.radians([m.pitch_deg for m in msgs])))
    undefined = [m.roll_sigma_deg is None for m in msgs]
    # The Euler 1σ is null exactly where it is undefined, a number everywhere else.
    assert any(undefined)
    assert all(u == (c < GIMBAL_LOCK_MIN_COS_PITCH) for u, c in zip(undefined, cos_pitch, strict=True))
    c = np.array([cov_from_wire(m.cov_rotvec_rad2 or []) for m in msgs])
    sig_b = np.degrees(np.sqrt(np.diagonal(c, axis1=1, axis2=2)))
    assert np.all(sig_b[late] < VISION_SIGMA_DEG)  # the fused covariance stays that of a measured attitude
    assert svc.filter_counters()["vision_rejected"] == 0
