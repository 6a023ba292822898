"""The compiled (numba) kernels against the numpy reference: the drop-in kernels on seeded matrices, and the
whole filter — offline (the compiled batch pass, its hand-overs to the reference filter at IMU gaps and
re-initialisations), smoothed and live per sample — on seeded data with the time-offset state."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from fusion import filter_kernels as fk
from fusion import filter_math as fm
from fusion.conventions import quaternion_from_rotvec, quaternion_multiply
from fusion.ekf import AttitudeFilter, FilterSettings
from fusion.errors import RigInputError
from fusion.filter_sim import SimpleImuErrors, simulate_gyro_accel, simulate_vision
from fusion.formats import AttitudeTable, ImuTable
from fusion.motion import make_scenario
from fusion.offline import _run_batch, fuse_offline

EQUAL_TOL = 1e-10
"""Largest difference allowed between the compiled and the reference results (angles rad, covariances, rates)."""
NIS_REL_TOL = 1e-10
"""... and relative, for the NIS (a ratio of small numbers)."""
IMU_RATE_HZ = 200.0
DURATION_S = 12.0


def _random_cov(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.standard_normal((n, n)) * 1e-2
    return A @ A.T + np.eye(n) * 1e-6


def test_drop_in_kernels_equal_the_reference() -> None:
    rng = np.random.default_rng(11)
    for n in (16, 31):
        P = _random_cov(rng, n)
        T = rng.standard_normal((3, n))
        qd = rng.random(n) * 1e-6
        for gap, gm_from in ((0.0, 0), (0.3, n - 4)):
            a = fk.propagate_cov(P, T, qd, 0.01, gap, gm_from, 0.97, 1e-6)
            b = fm.propagate_cov(P, T, qd, 0.01, gap, gm_from, 0.97, 1e-6)
            assert np.max(np.abs(a - b)) <= EQUAL_TOL * np.max(np.abs(b))
        z = rng.standard_normal(3) * 1e-3
        R = _random_cov(rng, 3) * 1e-2
        H3 = rng.standard_normal((3, 3))
        h = rng.standard_normal(3)
        for H, hl, upd in ((None, None, True), (None, h, True), (None, h, False), (H3, None, True), (H3, h, False)):
            dx1, P1, nis1 = fk.joseph_update_att(P, z, R, H, hl, update_last=upd)
            dx2, P2, nis2 = fm.joseph_update_att(P, z, R, H, hl, update_last=upd)
            assert P1 is not None and P2 is not None
            assert np.max(np.abs(dx1 - dx2)) <= EQUAL_TOL * max(np.max(np.abs(dx2)), 1e-12)
            assert np.max(np.abs(P1 - P2)) <= EQUAL_TOL * np.max(np.abs(P2))
            assert abs(nis1 - nis2) <= NIS_REL_TOL * abs(nis2)
        _, P_sing, nis_sing = fk.joseph_update_att(np.zeros((n, n)), z, np.zeros((3, 3)), None)
        assert P_sing is None and math.isnan(nis_sing)  # a singular S fails, as the reference's
        P1, P2 = P.copy(), P.copy()
        fk.reset_attitude_cov(P1, (0.01, -0.02, 0.03))
        fm.reset_attitude_cov(P2, (0.01, -0.02, 0.03))
        assert np.max(np.abs(P1 - P2)) <= EQUAL_TOL * np.max(np.abs(P2))


def _settings() -> FilterSettings:
    """31 error states: full calibration, g-sensitivity, temperature, Gauss–Markov bias and the time offset."""
    return FilterSettings(
        g_sensitivity_states=True,
        gyro_temp_states=True,
        gyro_bias_gm_states=True,
        lever_arm_b_m=(0.05, -0.02, 0.1),
    )


def _data(seed: int) -> tuple[ImuTable, AttitudeTable]:
    """rig-3dof at 200 Hz with a temperature ramp, a 0.2 s IMU gap, 3 ms of time offset; vision at 50 Hz with
    a 1 s dropout (gravity updates) and 1.6 s of a wrong attitude (rejections, then a re-initialisation)."""
    sc = make_scenario("rig-3dof")
    imu, _ = simulate_gyro_accel(
        sc, rate_hz=IMU_RATE_HZ, duration_s=DURATION_S, seed=seed, errors=SimpleImuErrors(), t0_s=0.0
    )
    keep = ~((imu.t_s > 6.0) & (imu.t_s < 6.2))
    t = imu.t_s[keep] + 0.003
    temp = 25.0 + 0.5 * t
    imu = ImuTable(t_s=t, gyro_rad_s=imu.gyro_rad_s[keep], accel_m_s2=imu.accel_m_s2[keep], temp_c=temp)
    vis = simulate_vision(
        sc, rate_hz=50.0, duration_s=DURATION_S, sigma_rad=math.radians(0.05), seed=100 + seed, t0_s=0.0021,
        dropouts_s=((3.0, 4.0),),
    )  # fmt: skip
    q = vis.q_eb.copy()
    wrong = (vis.t_s > 8.0) & (vis.t_s < 9.6)
    q[wrong] = quaternion_multiply(q[wrong], quaternion_from_rotvec(np.array([0.0, 0.0, math.radians(8.0)])))
    table = dataclasses.replace(vis.table(math.radians(0.05)), q_eb=q)
    return imu, table


def _assert_tables_equal(a: AttitudeTable, b: AttitudeTable) -> None:
    assert len(a) == len(b)
    np.testing.assert_array_equal(a.t_s, b.t_s)
    for name in ("euler_rad", "euler_rate_rad_s", "sigma_rad", "q_eb", "body_rate_rad_s", "cov_rotvec_rad2"):
        x, y = getattr(a, name), getattr(b, name)
        assert np.max(np.abs(x - y)) <= EQUAL_TOL, name
    assert a.extra.keys() == b.extra.keys()
    for name, x in a.extra.items():
        y = b.extra[name]
        finite = np.abs(y[np.isfinite(y)])
        tol = NIS_REL_TOL * float(np.max(finite, initial=0.0)) if name == "nis" else EQUAL_TOL
        np.testing.assert_allclose(x, y, rtol=0.0, atol=tol, err_msg=name)


def test_offline_compiled_pass_equals_the_reference() -> None:
    imu, vis = _data(1)
    s = _settings()
    assert s.n_states == 31
    batch = _run_batch(imu, vis, s, None)
    assert batch is not None  # the compiled pass took the run (no fallback to the reference throughout)
    c_nb: dict[str, int] = {}
    c_np: dict[str, int] = {}
    a = fuse_offline(imu, vis, s, kernels="numba", counters_out=c_nb)
    b = fuse_offline(imu, vis, s, kernels="numpy", counters_out=c_np)
    assert c_nb == c_np
    # the data exercise what the kernel hands over or covers: a gap, a re-initialisation, gravity updates
    assert c_np["imu_gaps"] == 1 and c_np["reinitialisations"] >= 1 and c_np["gravity_accepted"] > 0
    assert c_np["vision_rejected"] > 0
    _assert_tables_equal(a, b)
    assert "time_offset_s" in a.extra


def test_offline_default_settings_and_no_vision_equal_the_reference() -> None:
    imu, vis = _data(2)
    imu = dataclasses.replace(imu, temp_c=None)
    for v in (vis, None):
        _assert_tables_equal(fuse_offline(imu, v, kernels="numba"), fuse_offline(imu, v, kernels="numpy"))


def test_smoother_and_live_paths_equal_the_reference() -> None:
    imu, vis = _data(3)
    s = _settings()
    _assert_tables_equal(fuse_offline(imu, vis, s, smooth=True, kernels="numba"),
                         fuse_offline(imu, vis, s, smooth=True, kernels="numpy"))  # fmt: skip
    # live: 30 ms late vision in arrival order, the estimate after every sample
    out = {}
    for k in ("numba", "numpy"):
        filt = AttitudeFilter(s, kernels=k)
        assert filt.kernels == k
        j, est = 0, []
        tv, qv, sv = vis.t_s, vis.q_eb, vis.sigma_rad
        assert qv is not None and sv is not None
        for i, t in enumerate(imu.t_s[:1200].tolist()):
            while j < tv.size and tv[j] + 0.03 <= t:
                filt.add_vision(float(tv[j]), qv[j], sv[j])
                j += 1
            e = filt.add_imu(t, imu.gyro_rad_s[i], imu.accel_m_s2[i], None if imu.temp_c is None else imu.temp_c[i])
            if e is not None:  # every field of the estimate (the compiled one is built by fusion.live_kernels)
                est.append(np.concatenate([
                    [e.t_s, e.nis, e.flags.to_bits(), e.time_offset_s, e.time_offset_sigma_s], e.q_eb, e.euler_rad,
                    e.euler_rate_rad_s, e.body_rate_rad_s, e.sigma_rad, e.gyro_bias_rad_s, e.gyro_correction.ravel(),
                    e.cov_rotvec_rad2.ravel(),
                ]))  # fmt: skip
        out[k] = (np.array(est), dict(filt.counters))
    assert out["numba"][1] == out["numpy"][1]
    a, b = out["numba"][0], out["numpy"][0]
    assert a.shape == b.shape and a.shape[1] == 5 + 4 + 5 * 3 + 2 * 9
    np.testing.assert_allclose(a[:, 1], b[:, 1], rtol=NIS_REL_TOL, atol=0.0)  # NIS
    a[:, 1] = b[:, 1] = 0.0
    assert np.max(np.abs(a - b)) <= EQUAL_TOL


def _live_run(kernels: str, latency_s: float, reset_at: int | None) -> tuple[np.ndarray, dict[str, int], list[
        np.ndarray], int]:  # fmt: skip
    """The live API on ``_data(5)`` (a gap, a dropout with gravity updates, rejections and a re-initialisation),
    vision ``latency_s`` late in arrival order with one duplicate, an out-of-order IMU sample, every 7th
    temperature missing and a ``reset()`` before sample ``reset_at``: every estimate field, the counters, the
    history records at the end and the samples the fast path integrated."""
    imu, vis = _data(5)
    tv, qv, sv = vis.t_s, vis.q_eb, vis.sigma_rad
    assert qv is not None and sv is not None and imu.temp_c is not None
    filt = AttitudeFilter(_settings(), kernels=kernels)
    j, est, fast = 0, [], 0
    for i, t in enumerate(imu.t_s.tolist()):
        if i == reset_at:
            fast += filt._fast.kernel_samples() if filt._fast is not None else 0
            filt.reset()
            j = int(np.searchsorted(tv, t - 0.2))
        while j < tv.size and tv[j] + latency_s <= t:
            filt.add_vision(float(tv[j]), qv[j], sv[j])
            if j == 300:
                filt.add_vision(float(tv[j]), qv[j], sv[j])  # a duplicate
            j += 1
        if i == 900:
            assert filt.add_imu(t - 0.02, imu.gyro_rad_s[i], imu.accel_m_s2[i]) is None  # out of order
        e = filt.add_imu(t, imu.gyro_rad_s[i], imu.accel_m_s2[i], None if i % 7 == 3 else float(imu.temp_c[i]))
        if e is not None:
            est.append(np.concatenate([
                [e.t_s, e.nis, e.flags.to_bits(), e.time_offset_s, e.time_offset_sigma_s], e.q_eb, e.euler_rad,
                e.euler_rate_rad_s, e.body_rate_rad_s, e.sigma_rad, e.gyro_bias_rad_s, e.gyro_correction.ravel(),
                e.cov_rotvec_rad2.ravel(),
            ]))  # fmt: skip
    if filt._fast is not None:
        fast += filt._fast.kernel_samples()
    hist = [np.concatenate([[r.t_s, -1.0 if r.temp_c is None else r.temp_c, r.state.temp_offset_c], r.state.q,
                            r.state.m, r.state.acc[:7], r.state.acc[7], r.state.P.ravel()])
            for r in filt.history]  # fmt: skip
    return np.array(est), dict(filt.counters), hist, fast


@pytest.mark.parametrize("latency_s", [0.03, 0.08])
def test_live_fast_path_hands_over_and_equals_the_reference(latency_s: float) -> None:
    """The compiled live API's steady-sample fast path (fusion.live_fast) against the numpy reference: vision on
    time (pending: due in a later sample) and late (0.08 s, past the 0.05 s output horizon: rewinds and replays),
    an IMU gap, gravity updates, a re-initialisation, a reset, a duplicate, an out-of-order sample."""
    a, ca, ha, fast = _live_run("numba", latency_s, 500)
    b, cb, hb, none = _live_run("numpy", latency_s, 500)
    assert none == 0 and fast > 0.6 * 2400  # most samples went through the kernel
    assert ca == cb
    assert cb["imu_gaps"] == 1 and cb["gravity_accepted"] > 0 and cb["reinitialisations"] >= 1
    assert cb["vision_duplicate"] == 1 and cb["imu_out_of_order"] == 1
    assert (cb["rewinds"] > 100) == (latency_s > 0.05)
    assert a.shape == b.shape
    np.testing.assert_allclose(a[:, 1], b[:, 1], rtol=NIS_REL_TOL, atol=0.0)  # NIS
    a[:, 1] = b[:, 1] = 0.0
    assert np.max(np.abs(a - b)) <= EQUAL_TOL
    assert len(ha) == len(hb) > 50
    assert max(float(np.max(np.abs(x - y))) for x, y in zip(ha, hb, strict=True)) <= EQUAL_TOL


def _estimate_row(e: object) -> np.ndarray:
    return np.concatenate([np.atleast_1d(np.asarray(getattr(e, f.name), dtype=np.float64)).ravel()
                           for f in dataclasses.fields(e) if f.name != "flags"])  # type: ignore[arg-type]  # fmt: skip


@pytest.mark.parametrize("clock", ["vision", "imu"])
def test_compiled_estimate_equals_the_python_one_through_gimbal_lock(clock: str) -> None:
    """The live estimate from one compiled call (fusion.live_kernels) against the Python one on the same state:
    random calibration, covariance, lag and attitudes, pitch through ±90° (NaN Euler rates and 1σ there)."""
    s = dataclasses.replace(_settings(), time_offset_output_clock=clock)
    filt = AttitudeFilter(s, kernels="numba")
    imu, vis = _data(4)
    assert vis.q_eb is not None
    filt.add_vision(float(imu.t_s[0]), vis.q_eb[0])
    for i in range(60):
        filt.add_imu(float(imu.t_s[i]), imu.gyro_rad_s[i], imu.accel_m_s2[i], 25.0)
    assert filt.initialised
    assert filt._est_compiled
    st = filt.state  # (hands the state back from the fast path: the estimate below is the Python filter's)
    core = filt._core
    rng = np.random.default_rng(5)
    n = st.P.shape[0]
    checked_nan = 0
    for k in range(40):
        pitch = math.pi / 2 * (1.0 - 10.0 ** -rng.uniform(0.0, 9.0)) * rng.choice([-1.0, 1.0])
        q = quaternion_from_rotvec(np.array([rng.uniform(-3, 3), 0.0, rng.uniform(-3, 3)]))
        q = quaternion_multiply(quaternion_from_rotvec(np.array([0.0, pitch, 0.0])), q) if k % 2 else q
        st.q = tuple(float(c) for c in q)  # type: ignore[assignment]
        st.b, st.m, st.K = (tuple(rng.normal(0, 1e-3, 3).tolist()) for _ in range(3))  # type: ignore[assignment]
        st.G = tuple(rng.normal(0, 1e-4, 9).tolist())
        st.C = tuple((np.eye(3) + rng.normal(0, 1e-2, (3, 3))).ravel().tolist())
        st.temp_offset_c, st.td = float(rng.normal(0, 3)), float(rng.normal(0, 5e-3))
        st.P = _random_cov(rng, n) * 1e-3
        core.vis_excess = tuple((rng.random(6) * 1e-6).tolist())
        filt._dq_window = tuple(float(c) for c in quaternion_from_rotvec(rng.normal(0, 0.02, 3)))
        filt._newest_t = float(core.t) + rng.uniform(-0.01, 0.05)  # type: ignore[operator]
        filt._last_out_key = filt._last_out_t = None
        a = filt.estimate()
        filt._est_compiled = False
        filt._last_out_key = filt._last_out_t = None
        b = filt.estimate()
        filt._est_compiled = True
        assert a is not None and b is not None and a.flags == b.flags
        ra, rb = _estimate_row(a), _estimate_row(b)
        np.testing.assert_array_equal(np.isnan(ra), np.isnan(rb))
        checked_nan += int(np.isnan(rb).any())
        assert np.nanmax(np.abs(ra - rb)) <= EQUAL_TOL
    assert checked_nan > 0  # the gimbal-lock branch ran


def test_kernel_selection(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RIG_FUSION_KERNELS", "numpy")
    assert AttitudeFilter().kernels == "numpy"
    monkeypatch.setenv("RIG_FUSION_KERNELS", "fortran")
    with pytest.raises(RigInputError, match="RIG_FUSION_KERNELS"):
        AttitudeFilter()
    monkeypatch.delenv("RIG_FUSION_KERNELS")
    assert AttitudeFilter().kernels == "numpy"  # the per-sample filter's default (fuse_offline's is numba)
    assert AttitudeFilter(kernels="numba").kernels == "numba"
    with pytest.raises(RigInputError, match="kernels must be one of"):
        AttitudeFilter(kernels="cuda")


def test_kernels_compile_without_a_writable_cache(tmp_path: object) -> None:
    """No cache location (a read-only install, no writable home): the kernels compile in memory."""
    code = (
        "import numba\n"
        "def refuse(*a, **k):\n"
        "    raise RuntimeError('cannot cache function: no locator available')\n"
        "real = numba.njit\n"
        "numba.njit = lambda *a, **k: refuse() if k.get('cache') else real(*a, **k)\n"
        "from fusion import filter_kernels as fk\n"
        "import numpy as np\n"
        "fk._bind()\n"
        "print(fk.reset_attitude_cov.__module__, fk._reset_nb._cache.__class__.__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert "NullCache" in out.stdout


def test_ahead_of_time_kernels_equal_the_jit_and_load_without_numba(monkeypatch: pytest.MonkeyPatch) -> None:
    """The ahead-of-time module (``make`` builds it) gives the JIT's results bit for bit, is ignored once the
    kernels' source changes, and spares a process numba's import."""
    from pathlib import Path

    from fusion import kernels_aot

    if not list(Path(kernels_aot.__file__).parent.glob(f"{kernels_aot.MODULE}*.so")):
        pytest.skip("the ahead-of-time module is not built (python -m fusion.kernels_aot; make builds it)")
    assert kernels_aot.load() is not None, "built from other sources: rebuild with python -m fusion.kernels_aot"
    assert kernels_aot.load_plain() is not None  # (the CSV writer's module, built without reference counting)
    imu, vis = _data(1)
    s = _settings()
    a = fuse_offline(imu, vis, s, kernels="numba")
    monkeypatch.setattr(kernels_aot, "_LOADED", [None])  # the JIT
    b = fuse_offline(imu, vis, s, kernels="numba")
    assert fk._BOUND and fk._run_batch_nb is not None  # (the JIT did run)
    for name in ("t_s", "euler_rad", "euler_rate_rad_s", "sigma_rad", "q_eb", "body_rate_rad_s", "cov_rotvec_rad2"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    assert all(a.extra[k].tobytes() == b.extra[k].tobytes() for k in a.extra)
    monkeypatch.setattr(kernels_aot, "_LOADED", [])
    monkeypatch.setattr(kernels_aot, "source_hash", lambda: 12345)
    assert kernels_aot.load() is None and kernels_aot.load_plain() is None  # stale: the JIT compiles the current source
    here = str(Path(__file__).resolve().parent)
    code = (
        f"import sys; sys.path.insert(0, {here!r})\n"
        "import numpy as np\n"
        "from test_filter_kernels import _data, _settings\n"
        "from fusion.offline import fuse_offline\n"
        "from fusion.csv_kernels import format_rows, parse_rows\n"
        "imu, vis = _data(1)\n"
        "assert len(fuse_offline(imu, vis, _settings(), kernels='numba')) > 0\n"
        "assert parse_rows(b'1.5,2\\n', 2).tolist() == [[1.5, 2.0]]\n"
        "buf, ends = format_rows(np.array([[1.5, 2.0]]), [0, 1], [3, 6], [], None)\n"
        "assert bytes(buf[: ends[-1]]) == b'1.500,2\\n'\n"
        "print('numba' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False"
