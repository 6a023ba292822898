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


def _awkward_values(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,) values over 30 decades with both signs, plus the cases printf rounding is easy to get wrong."""
    v = rng.standard_normal(n) * 10.0 ** rng.integers(-16, 12, n)
    special = [0.0, -0.0, 0.5, 1.5, 2.5, 0.0078125, -0.0078125, 999999.5, 9.9999995, 0.00001, 1e-5 / 3,
               -1e-9, 123456789.0, 1e22, 1e300, -1e-300, 5e-324, np.inf, -np.inf, np.nan, 1.0, 100.0, 0.1, 2.0**52,
               2.0**53 + 2, 4.35e15, 0.0001234565, 1e-4, 9.99999e-5, 12345678.9, 1234567.5]  # fmt: skip
    v[: len(special)] = special
    round_decimals = rng.integers(-10**7, 10**7, n // 4) / 10.0 ** rng.integers(0, 10, n // 4)
    v[len(special) : len(special) + round_decimals.size] = round_decimals  # as read from other files
    return v


def test_compiled_writer_writes_what_printf_writes(tmp_path: Path) -> None:
    """The compiled writer (big tables) and numpy.savetxt (Python's % per cell) write identical bytes: every
    format of the attitude and IMU writers, empty cells for NaN in the gimbal-band columns, the exact epoch time
    column from t_ns, and the rows it leaves to Python (infinities, huge values)."""
    from fusion import formats

    rng = np.random.default_rng(7)
    n = 4000
    cols = [rng.permutation(_awkward_values(rng, n)) for _ in range(14)]
    fmts = ["%.6f", "%.6f", "%.6g", "%.9f", "%.8f", "%.6g", "%.9g", "%.3f", "%.0f", "%.1g", "%.12g", "%.15f",
            "%.15g", "%.2f"]  # fmt: skip
    names = [f"c{j}" for j in range(len(cols))]
    for empty in ((), (2, 5)):
        a, b = tmp_path / "compiled.csv", tmp_path / "printf.csv"
        formats._write(a, names, cols, fmts, ["c"], empty, compiled=True)
        formats._write(b, names, cols, fmts, ["c"], empty, compiled=False)
        assert a.read_bytes() == b.read_bytes()
    # exact epoch stamps from integer nanoseconds (column 0)
    t_ns = 1_765_000_000_000_000_000 + np.cumsum(rng.integers(1, 3_000_000, n))
    t_ns[5] = t_ns[4] + 500  # a half microsecond: rounded up
    cols[0] = t_ns * 1e-9
    for flag in (True, False):
        formats._write(tmp_path / f"epoch_{flag}.csv", names, cols, fmts, [], (2,), t_ns, compiled=flag)
    assert (tmp_path / "epoch_True.csv").read_bytes() == (tmp_path / "epoch_False.csv").read_bytes()
    # a whole fused-looking table through the public writer, and back to the same numbers
    table = _table(3000)
    sig = table.sigma_rad.copy()
    sig[100:110] = np.nan
    A = rng.normal(size=(3000, 3, 3)) * 1e-4
    cov = np.einsum("nij,nkj->nik", A, A)
    table = AttitudeTable(table.t_s, table.euler_rad, table.euler_rate_rad_s, sig, table.q_eb,
                          table.body_rate_rad_s, cov, table.extra)  # fmt: skip
    real_write = formats._write

    def writer(flag: bool):  # type: ignore[no-untyped-def]
        return lambda *a, **k: real_write(*a, **k, compiled=flag)

    for flag in (True, False):
        formats._write = writer(flag)
        try:
            write_attitude_csv(tmp_path / f"att_{flag}.csv", table)
        finally:
            formats._write = real_write
    assert (tmp_path / "att_True.csv").read_bytes() == (tmp_path / "att_False.csv").read_bytes()
    back = read_attitude_csv(tmp_path / "att_True.csv")
    assert back.sigma_rad is not None and np.all(np.isnan(back.sigma_rad[100:110]))
    np.testing.assert_allclose(np.rad2deg(back.euler_rad), np.rad2deg(table.euler_rad), atol=DEG_RESOLUTION)


def test_compiled_reader_parses_what_numpy_parses(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled reader (big plain files) gives the same float64 bits as numpy.loadtxt for decimals of every
    length, exponents, nan/inf; any other cell form (more digits than 2^53, exponents past ±22, spaces, NaN
    spelled otherwise) makes it hand the file to loadtxt, with the same result."""
    from fusion import formats
    from fusion.csv_kernels import parse_rows

    rng = np.random.default_rng(11)
    v = _awkward_values(rng, 3000)
    v = v[np.isfinite(v) & (np.abs(v) < 1e7) & ((np.abs(v) > 1e-7) | (v == 0.0))]  # (15 digits: 10^±22)
    cells = np.array([[f"{x:.6f}", f"{x:.9g}", f"{x:.6g}", f"{x:.3e}", f"{x:.15g}", f"{x:.1f}"] for x in v])
    cells[::50, 1] = "nan"
    cells[1::50, 2] = "-inf"
    cells[2::50, 3] = "+12"
    body = "\n".join(",".join(row) for row in cells) + "\n"
    got = parse_rows(body.encode(), cells.shape[1])
    ref = np.loadtxt(body.splitlines(), delimiter=",", ndmin=2)
    assert got is not None and got.view(np.int64).tolist() == ref.view(np.int64).tolist()
    for odd in ("1.2345678901234567891", "1e-30", " 1.5", "NaN", "0x10", "1.5e", "", "1,2"):
        assert parse_rows(f"1.0,2.0\n{odd},3.0\n".encode(), 2) is None, odd
    # through the public reader, compiled (threshold 0) and not, on a file with one cell beyond the exact form
    path = tmp_path / "imu.csv"
    n = 500
    t = np.arange(n) / 1000.0
    rows = [f"{t[i]:.6f},{v[i]:.17g},{v[i + 1]:.9g},0.1,0.2,0.3,-9.8" for i in range(n)]
    path.write_text("t_s,gx_rad_s,gy_rad_s,gz_rad_s,ax_m_s2,ay_m_s2,az_m_s2\n" + "\n".join(rows) + "\n")
    monkeypatch.setattr(formats, "_COMPILED_MIN_BYTES", 0)
    a = read_imu_csv(path)
    monkeypatch.setattr(formats, "_COMPILED_MIN_BYTES", 10**12)
    b = read_imu_csv(path)
    assert a.gyro_rad_s.tobytes() == b.gyro_rad_s.tobytes() and a.t_s.tobytes() == b.t_s.tobytes()


def test_fast_reader_leaves_every_other_file_form_to_the_row_parser(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Comments between rows, CRLF, quotes, blank lines, a byte-order mark, non-ASCII text: the same table whether
    the compiled parse is tried (threshold 0) or not."""
    from fusion import formats

    head = "t_s,gx_rad_s,gy_rad_s,gz_rad_s,ax_m_s2,ay_m_s2,az_m_s2"
    rows = [f"{i / 100:.6f},0.{i:03d},0.2,0.3,0.1,0.2,-9.8" for i in range(40)]
    variants = {
        "comment": "# made by hand\n" + head + "\n" + "\n".join(rows[:20]) + "\n# mid\n" + "\n".join(rows[20:]) + "\n",
        "crlf": (head + "\n" + "\n".join(rows) + "\n").replace("\n", "\r\n"),
        "quotes": '"t_s","gx_rad_s","gy_rad_s","gz_rad_s","ax_m_s2","ay_m_s2","az_m_s2"\n' + "\n".join(rows) + "\n",
        "blank": head + "\n" + "\n".join(rows[:20]) + "\n\n" + "\n".join(rows[20:]) + "\n",
        "bom": "\ufeff" + head + "\n" + "\n".join(rows) + "\n",
        "utf8": "# température ±0.5 °C\n" + head + "\n" + "\n".join(rows) + "\n",
        "plain": head + "\n" + "\n".join(rows),
    }
    for name, text in variants.items():
        path = tmp_path / f"{name}.csv"
        path.write_bytes(text.encode("utf-8"))
        monkeypatch.setattr(formats, "_COMPILED_MIN_BYTES", 0)
        a = read_imu_csv(path)
        monkeypatch.setattr(formats, "_COMPILED_MIN_BYTES", 10**12)
        b = read_imu_csv(path)
        assert len(a) == 40, name
        assert a.t_s.tobytes() == b.t_s.tobytes() and a.gyro_rad_s.tobytes() == b.gyro_rad_s.tobytes(), name


def _f_cases(rng: np.random.Generator, prec: int, n: int) -> np.ndarray:
    """Doubles for ``%.{prec}f``: random magnitudes up to past 2^53 / 10^prec, exact ties (k / 2^(prec+1), k odd:
    x · 10^prec is an odd multiple of 1/2 exactly), their neighbours a few ulps away, zeros of both signs."""
    top = 2.0**53 / 10.0**prec
    mags = np.exp(rng.uniform(np.log(1e-12), np.log(top * 2.0), n))
    k = 2 * rng.integers(0, 2**40, n // 4) + 1
    ties = k / 2.0 ** (prec + 1)
    ties = ties[ties * 10.0**prec < 2.0**53]
    near = np.concatenate([np.nextafter(ties, np.inf), np.nextafter(ties, -np.inf)])
    up, down = np.nextafter(near, np.inf), np.nextafter(near, -np.inf)
    near2 = np.concatenate([np.nextafter(up, np.inf), np.nextafter(down, -np.inf)])
    small_ties = (2 * np.arange(0, 400) + 1) / 2.0 ** (prec + 1)  # small ones: halves of the last digit
    edge = np.array([top, top / 2, np.nextafter(top / 2, 0), np.nextafter(top, 0), 0.0, -0.0, 1e-30, 0.5, 1.5, 2.5])
    x = np.concatenate([mags, ties, near, near2, small_ties, edge])
    return x * rng.choice([-1.0, 1.0], x.size)


def _g_cases(rng: np.random.Generator, prec: int, n: int) -> np.ndarray:
    """Doubles for ``%.{prec}g``: 60 decades, integers (flags), exact ties of the last significant digit (x in
    [10^X, 10^(X+1)) with x · 10^(P-1-X) an odd multiple of 1/2) and their neighbours, the values where the
    exponent form starts."""
    p = max(prec, 1)
    x = [np.exp(rng.uniform(np.log(1e-30), np.log(1e30), n)), rng.integers(0, 300, 200).astype(float)]
    for e in range(-8, 20):
        s = p - 1 - e
        if s >= 0:  # k / 2^(s+1), k odd
            lo, hi = 10.0**e * 2.0 ** (s + 1), 10.0 ** (e + 1) * 2.0 ** (s + 1)
            if hi >= 2.0**53 or int(hi) // 2 <= int(lo) // 2:
                continue
            t = (2 * rng.integers(int(lo) // 2, int(hi) // 2, 50) + 1) / 2.0 ** (s + 1)
        else:  # (j + 1/2) · 10^-s, an integer
            t = (rng.integers(10 ** (p - 1), 10**p, 50) + 0.5) * 10.0**-s
            t = t[t < 2.0**53]
        x += [t, np.nextafter(t, np.inf), np.nextafter(t, -np.inf)]
    for b in (1e-4, 1.0, 10.0**p):
        edge = b * (1 - 0.5 * 10.0**-p)
        x.append(np.array([edge, np.nextafter(edge, 0), np.nextafter(edge, np.inf), b, b - 1, b + 1, 0.0, -0.0]))
    v = np.concatenate(x)
    return v * rng.choice([-1.0, 1.0], v.size)


def test_compiled_writer_is_printf_on_random_doubles_ties_and_edges(tmp_path: Path) -> None:
    """Cell by cell against Python's ``%.Nf`` / ``%.Ng`` (round half to even on the exact binary value) for random
    doubles, exact ties and their neighbours, signed zeros and magnitudes around the exact path's limit (rows past
    it are left to Python's ``%``): every precision the writer takes."""
    from fusion import formats

    rng = np.random.default_rng(11)
    for kind, precs, cases in (("f", range(18), _f_cases), ("g", range(16), _g_cases)):
        for prec in precs:
            fmt = f"%.{prec}{kind}"
            x = cases(rng, prec, 3000)
            x = x[: x.size // 2 * 2].reshape(-1, 2)  # two columns (a row falls back when either cell does)
            path = tmp_path / f"{kind}{prec}.csv"
            formats._write(path, ["a", "b"], [x[:, 0], x[:, 1]], [fmt, fmt], [], compiled=True)
            want = "a,b\n" + "".join(f"{fmt % a},{fmt % b}\n" for a, b in x.tolist())
            assert path.read_text() == want, fmt


def _row_major_table(owner: np.ndarray, n: int) -> AttitudeTable:
    """An AttitudeTable whose columns are views of ``owner``'s first ``n`` rows in the fused file's order (as
    fuse_offline's compiled path makes it: 30 columns, the covariance's upper triangle at 17)."""
    out = owner[:n]
    cov = np.empty((n, 3, 3))
    for k, (a, b) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        cov[:, a, b] = cov[:, b, a] = out[:, 17 + k]
    extra = {name: out[:, 23 + k] for k, name in enumerate(("bx", "by", "bz", "nis", "flags", "td", "td_sigma"))}
    return AttitudeTable(
        t_s=out[:, 0], euler_rad=out[:, 1:4], euler_rate_rad_s=out[:, 4:7], sigma_rad=out[:, 7:10],
        q_eb=out[:, 10:14], body_rate_rad_s=out[:, 14:17], cov_rotvec_rad2=cov, extra=extra,
    )  # fmt: skip


def test_threaded_writer_writes_the_single_threads_bytes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled writer's blocks formatted on two threads (written in order by the caller) give the bytes of one
    thread and of Python's %: many blocks, rows left to Python (infinities, huge values), empty NaN cells, epoch
    stamps, and a fused-layout table (rows of a larger array, scaled to degrees block by block)."""
    from fusion import formats

    monkeypatch.setattr(formats, "_BLOCK_ROWS", 97)  # (43 blocks)
    rng = np.random.default_rng(5)
    n = 4100
    cols = [rng.permutation(_awkward_values(rng, n)) for _ in range(6)]
    fmts = ["%.6f", "%.6f", "%.6g", "%.9f", "%.8f", "%.9g"]
    names = [f"c{j}" for j in range(len(cols))]
    t_ns = 1_765_000_000_000_000_000 + np.cumsum(rng.integers(1, 3_000_000, n))
    for stamps in (None, t_ns):
        if stamps is not None:
            cols[0] = stamps * 1e-9
        files = []
        for threads in (1, 2):
            monkeypatch.setattr(formats, "writer_threads", lambda threads=threads: threads)
            files.append(tmp_path / f"t{threads}.csv")
            formats._write(files[-1], names, cols, fmts, ["c"], (2,), stamps, compiled=True)
        formats._write(tmp_path / "printf.csv", names, cols, fmts, ["c"], (2,), stamps, compiled=False)
        want = (tmp_path / "printf.csv").read_bytes()
        assert files[0].read_bytes() == want and files[1].read_bytes() == want
    owner = rng.normal(size=(n + 5, 30))
    owner[50:60, 7:10] = np.nan
    owner[70, 1] = np.inf
    table = _row_major_table(owner, n)
    real_rows_of = formats._rows_of
    seen: list[tuple[np.ndarray, np.ndarray] | None] = []
    monkeypatch.setattr(formats, "_rows_of", lambda *a: seen.append(real_rows_of(*a)) or seen[-1])
    written = []
    for threads in (1, 2):
        monkeypatch.setattr(formats, "writer_threads", lambda threads=threads: threads)
        written.append(tmp_path / f"fused{threads}.csv")
        write_attitude_csv(written[-1], table)
    stacked = AttitudeTable(
        table.t_s.copy(), table.euler_rad.copy(), table.euler_rate_rad_s.copy(), table.sigma_rad.copy(),
        table.q_eb.copy(), table.body_rate_rad_s.copy(), table.cov_rotvec_rad2,
        {k: v.copy() for k, v in table.extra.items()},
    )  # fmt: skip
    write_attitude_csv(tmp_path / "stacked.csv", stacked)
    # the fused layout's rows were written as one array (n of the owner's n + 5 rows); the copies were stacked
    assert seen[0] is not None and seen[0][0].shape == (n, 30) and seen[-1] is None
    want = (tmp_path / "stacked.csv").read_bytes()
    assert written[0].read_bytes() == want and written[1].read_bytes() == want


def test_threaded_writer_raises_a_formatting_error_after_the_blocks_before_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An error in the formatting thread is raised in the caller's thread, naming the rows, with the file holding
    the blocks before the failing one (as the single-threaded writer leaves it)."""
    from fusion import csv_kernels, formats

    monkeypatch.setattr(formats, "_BLOCK_ROWS", 100)
    real = csv_kernels.format_rows

    def failing(data, *args, **kwargs):  # type: ignore[no-untyped-def]
        if data[0, 0] == 700.0:  # (block 7: rows 700..799)
            raise MemoryError("no buffer")
        return real(data, *args, **kwargs)

    monkeypatch.setattr(csv_kernels, "format_rows", failing)
    x = np.arange(1000.0)
    for threads in (1, 2):
        monkeypatch.setattr(formats, "writer_threads", lambda threads=threads: threads)
        path = tmp_path / f"t{threads}.csv"
        with pytest.raises(MemoryError, match="no buffer") as info:
            formats._write(path, ["a", "b"], [x, x], ["%.3f", "%.1f"], [], compiled=True)
        assert any("rows 700..799 of 1000" in note for note in info.value.__notes__)
        assert path.read_text() == "a,b\n" + "".join(f"{v:.3f},{v:.1f}\n" for v in x[:700])


def test_reader_parses_two_halves_side_by_side_as_one() -> None:
    """The compiled reader's split parse (the second half of the lines on a helper thread) gives one pass's values,
    with or without a last line end, and None for a cell of another form in either half."""
    from fusion.csv_kernels import parse_rows

    rng = np.random.default_rng(3)
    x = rng.normal(size=(2001, 4)) * 10.0 ** rng.integers(-4, 6, (2001, 4))
    body = "".join(f"{a:.9g},{b:.6f},{c:.3f},{d:.12g}\n" for a, b, c, d in x.tolist()).encode()
    head = b"a,b,c,d\n"
    three = b"\n".join(body.split(b"\n")[:3]) + b"\n"
    for text in (head + body, head + body[:-1], head + three, head + three[:-1]):
        one, two = parse_rows(text, 4, start=len(head), threads=1), parse_rows(text, 4, start=len(head), threads=2)
        assert one is not None and two is not None and one.shape[0] in (2001, 3)
        assert np.array_equal(one.view(np.int64), two.view(np.int64))
    lines = body.split(b"\n")
    for bad_row in (10, 1990):  # (first half, second half)
        bad = lines.copy()
        bad[bad_row] = bad[bad_row].replace(b",", b";", 1)
        text = head + b"\n".join(bad)
        assert parse_rows(text, 4, start=len(head), threads=1) is None
        assert parse_rows(text, 4, start=len(head), threads=2) is None
