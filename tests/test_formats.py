"""CSV readers (README: File formats) and writers: round trips and clear errors naming file, line and column."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusion.formats import (
    AttitudeTable,
    FormatError,
    ImuTable,
    read_attitude_csv,
    read_imu_csv,
    write_attitude_csv,
    write_imu_csv,
)

DEG_RESOLUTION = 1e-6  # the writer keeps 6 decimals of degrees


def _table(n: int = 50) -> AttitudeTable:
    rng = np.random.default_rng(1)
    t = np.arange(n) * 0.01
    e = rng.uniform(-1, 1, (n, 3))
    from fusion.conventions import quaternion_from_euler

    return AttitudeTable(
        t_s=t,
        euler_rad=e,
        euler_rate_rad_s=rng.normal(size=(n, 3)),
        sigma_rad=np.full((n, 3), 1e-3),
        q_eb=quaternion_from_euler(e),
        body_rate_rad_s=rng.normal(size=(n, 3)),
        extra={"nis": rng.uniform(0, 5, n)},
    )


def test_attitude_round_trip(tmp_path: Path) -> None:
    table = _table()
    path = tmp_path / "a.csv"
    write_attitude_csv(path, table, comments=["produced by a test"])
    back = read_attitude_csv(path)
    assert path.read_text().startswith("# produced by a test\nt_s,roll_deg,pitch_deg,yaw_deg,roll_rate_deg_s")
    np.testing.assert_allclose(back.t_s, table.t_s, atol=1e-6)
    np.testing.assert_allclose(np.rad2deg(back.euler_rad), np.rad2deg(table.euler_rad), atol=DEG_RESOLUTION)
    assert back.q_eb is not None and back.sigma_rad is not None and back.body_rate_rad_s is not None
    np.testing.assert_allclose(back.sigma_rad, table.sigma_rad, rtol=1e-5)
    np.testing.assert_allclose(back.extra["nis"], table.extra["nis"], rtol=1e-8)


def test_imu_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    n = 40
    table = ImuTable(
        t_s=np.arange(n) / 400.0,
        gyro_rad_s=rng.normal(size=(n, 3)),
        accel_m_s2=rng.normal(size=(n, 3)),
        temp_c=np.full(n, 25.0),
    )
    write_imu_csv(tmp_path / "imu.csv", table)
    back = read_imu_csv(tmp_path / "imu.csv")
    np.testing.assert_allclose(back.gyro_rad_s, table.gyro_rad_s, rtol=1e-8)
    assert back.temp_c is not None


HEADER = "t_s,roll_deg,pitch_deg,yaw_deg"


@pytest.mark.parametrize(
    ("body", "match"),
    [
        (f"{HEADER}\n0,1,2,3\n0.1,1,nan,3\n", r"bad\.csv:3: column 'pitch_deg' is nan"),
        (f"{HEADER}\n0,1,2,3\n0.1,1,x,3\n", r"bad\.csv:3: column 'pitch_deg': 'x' is not a number"),
        (f"# c\n{HEADER}\n0,1,2,3\n0,1,2,3\n", r"bad\.csv:4: column 't_s': time 0.0 does not increase"),
        ("t_s,roll_deg,pitch_deg\n0,1,2\n", r"bad\.csv:1: missing required column 'yaw_deg'"),
        ("t_s,roll_rad,pitch_deg,yaw_deg\n0,1,2,3\n", r"bad\.csv:1: column 'roll_rad' has the wrong unit"),
        (f"{HEADER}\n0,1,2\n", r"bad\.csv:2: 3 fields, header has 4"),
        ("# only comments\n", r"no header row"),
        (f"{HEADER},qw,qx,qy,qz\n0,1,2,3,2,0,0,0\n", r"bad\.csv:2: quaternion qw..qz has norm 2"),
        (f"{HEADER},roll_sigma_deg\n0,1,2,3,1\n", r"column group incomplete"),
    ],
)
def test_bad_attitude_files_name_file_line_column(tmp_path: Path, body: str, match: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(body)
    with pytest.raises(FormatError, match=match):
        read_attitude_csv(path)


def test_bad_imu_unit(tmp_path: Path) -> None:
    path = tmp_path / "imu.csv"
    path.write_text("t_s,gx_deg_s,gy_rad_s,gz_rad_s,ax_m_s2,ay_m_s2,az_m_s2\n0,0,0,0,0,0,-9.8\n")
    with pytest.raises(FormatError, match=r"imu\.csv:1: column 'gx_deg_s' has the wrong unit"):
        read_imu_csv(path)


def test_extra_columns_ignored_comments_allowed(tmp_path: Path) -> None:
    path = tmp_path / "ok.csv"
    path.write_text(f"# a comment\n{HEADER},note,z_m\n0,1,2,3,hello,0.5\n\n# mid\n0.5,1,2,3,world,0.25\n")
    table = read_attitude_csv(path)
    assert len(table) == 2
    assert "note" not in table.extra
    np.testing.assert_allclose(table.extra["z_m"], [0.5, 0.25])


def test_files_of_other_tools_bom_crlf_quoted_header(tmp_path: Path) -> None:
    """What spreadsheets and csv.writer(quoting=QUOTE_ALL) write: a UTF-8 byte-order mark, CRLF line ends and a
    quoted header (and quoted fields) read the same as the plain file."""
    plain = tmp_path / "plain.csv"
    plain.write_text("t_s,gx_rad_s,gy_rad_s,gz_rad_s,ax_m_s2,ay_m_s2,az_m_s2,status\n"
                     "0.0,0.1,0.2,0.3,0.0,0.0,-9.8,ok\n0.004,0.1,0.2,0.3,0.0,0.0,-9.8,\"ok, late\"\n")
    other = tmp_path / "other.csv"
    other.write_bytes(b"\xef\xbb\xbf# logger v2\r\n"
                      b'"t_s","gx_rad_s","gy_rad_s","gz_rad_s","ax_m_s2","ay_m_s2","az_m_s2","status"\r\n'
                      b'"0.0","0.1","0.2","0.3","0.0","0.0","-9.8","ok"\r\n'
                      b'0.004,0.1,0.2,0.3,0.0,0.0,-9.8,"ok, late"\r\n')
    a, b = read_imu_csv(plain), read_imu_csv(other)
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_array_equal(a.gyro_rad_s, b.gyro_rad_s)
    np.testing.assert_array_equal(a.accel_m_s2, b.accel_m_s2)
    att = tmp_path / "att.csv"
    att.write_bytes(b"\xef\xbb\xbft_s,roll_deg,pitch_deg,yaw_deg\r\n0,1,2,3\r\n0.5,1,2,3\r\n")
    np.testing.assert_allclose(read_attitude_csv(att).euler_deg[1], [1.0, 2.0, 3.0])
