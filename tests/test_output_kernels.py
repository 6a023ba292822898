"""The compiled output rows of the offline forward pass (:mod:`fusion.output_kernels`) against the numpy
conversions they replace, on the same forward-pass rows: the same bits in every column (31 states with the time
offset in either output clock, no time-offset state, a pitch sweep through the vertical), and the fused CSV written
from the compiled table's one row-major array byte for byte as from stacked columns."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from test_filter_kernels import _data, _settings
from test_gimbal_sweep import _imu, _vision

from fusion import offline
from fusion.conventions import euler_from_quaternion
from fusion.ekf import FilterSettings
from fusion.formats import AttitudeTable, ImuTable, write_attitude_csv

FIELDS = ("t_s", "t_ns", "euler_rad", "euler_rate_rad_s", "sigma_rad", "q_eb", "body_rate_rad_s", "cov_rotvec_rad2")


def _both(
    monkeypatch: pytest.MonkeyPatch, imu: ImuTable, vis: AttitudeTable, s: FilterSettings
) -> tuple[AttitudeTable, AttitudeTable]:
    """(compiled output rows, numpy conversions) of one compiled forward pass's rows."""
    a = offline.fuse_offline(imu, vis, s, kernels="numba")
    with monkeypatch.context() as m:
        m.setattr(offline, "_compiled_table", lambda *args: None)
        b = offline.fuse_offline(imu, vis, s, kernels="numba")
    assert isinstance(a.t_s.base, np.ndarray) and a.t_s.base.shape[1] in (28, 30), "the compiled rows were used"
    return a, b


def _assert_same_bits(a: AttitudeTable, b: AttitudeTable) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.shape == y.shape and np.ascontiguousarray(x).tobytes() == np.ascontiguousarray(y).tobytes(), name
    assert list(a.extra) == list(b.extra)
    for name, x in a.extra.items():
        assert np.ascontiguousarray(x).tobytes() == b.extra[name].tobytes(), name


def test_compiled_output_rows_are_the_numpy_conversions_bit_for_bit(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    imu, vis = _data(1)
    s = _settings()
    for settings in (s, s.replace(time_offset_output_clock="imu"), s.replace(time_offset_state=False)):
        a, b = _both(monkeypatch, imu, vis, settings)
        _assert_same_bits(a, b)
        assert ("time_offset_s" in a.extra) == settings.time_offset_state
    # the file: from the one row-major array (no stacking) and from columns, byte for byte
    cols = {f: None if getattr(a, f) is None else np.array(getattr(a, f)) for f in FIELDS}
    copied = AttitudeTable(**cols, extra={k: np.array(v) for k, v in a.extra.items()})  # type: ignore[arg-type]
    assert copied.t_s.base is None
    write_attitude_csv(tmp_path / "rows.csv", a, comments=["c"])
    write_attitude_csv(tmp_path / "cols.csv", copied, comments=["c"])
    text = (tmp_path / "rows.csv").read_bytes()
    assert text == (tmp_path / "cols.csv").read_bytes()
    assert text.count(b"\n") == len(a) + 2


def test_compiled_output_rows_through_the_vertical(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Pitch through 90°: NaN Euler rates and 1σ in the band, the same as numpy's; empty cells in the file."""
    imu = _imu()
    tv, qv, cov = _vision(noise_scale=0.0)  # (the fused estimate then passes exactly through the vertical)
    vis = AttitudeTable(t_s=tv, euler_rad=euler_from_quaternion(qv), q_eb=qv, cov_rotvec_rad2=cov)
    a, b = _both(monkeypatch, imu, vis, FilterSettings())
    assert a.sigma_rad is not None and np.any(np.isnan(a.sigma_rad))
    _assert_same_bits(a, b)
    write_attitude_csv(tmp_path / "rows.csv", a)
    write_attitude_csv(tmp_path / "cols.csv", dataclasses.replace(a, t_s=a.t_s.copy()))
    assert (tmp_path / "rows.csv").read_bytes() == (tmp_path / "cols.csv").read_bytes()
