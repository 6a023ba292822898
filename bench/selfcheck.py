"""Self-checks of the ``surface`` measurements: withheld shares of bad (error > 5σ) and good frames, and 3σ
coverage, on a run directory with its stored reference, optionally with a deliberate fault on the vision side.

    python bench/selfcheck.py RUN_DIR [--fault NAME] [--every N] [--no-gate]

Faults (what vision believes, not what was rendered): ``extrinsics`` (top camera rotated 1° about its x
axis), ``mesh`` (the model scaled by 1.03 about the centre of rotation), ``winding`` (faces in reverse order,
each wound the other way). A reference for the faulty belief is captured from the run's first frame pair at its
true attitude (as a lab would, with the wrong model or cameras). A run rendered with a wrong appearance (e.g.
a mirrored texture) is measured with ``--reference OTHER_RUN/reference``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.conventions import attitude_error_rotvec, euler_error_rad, matrix_from_euler
from fusion.formats import read_attitude_csv
from services.io.frames import read_frames_csv
from services.rigfile import load_rig
from vision.estimators.surface.selfcheck import SelfCheckSettings
from vision.reference import capture_reference, load_reference, referenced_estimator

BAD_SIGMA = 5.0


class _Model:
    def __init__(self, vertices_b_m: Any, faces: Any, skeleton_b_m: Any) -> None:
        self.vertices_b_m = vertices_b_m
        self.faces = faces
        self.skeleton_b_m = skeleton_b_m


def faulty(cfg: Any, fault: str | None) -> tuple[Any, Any]:
    """(cameras, model) as the faulty vision believes them."""
    cams, model = cfg.cameras, cfg.model
    if fault is None:
        return cams, model
    if fault == "extrinsics":
        top = cams[0]
        dR = matrix_from_euler(np.radians([1.0, 0.0, 0.0]))
        return (replace(top, R_ce=dR @ top.R_ce, t_ce_m=dR @ top.t_ce_m), cams[1]), model
    if fault == "mesh":
        return cams, _Model(model.vertices_b_m * 1.03, model.faces, model.skeleton_b_m)
    if fault == "winding":
        return cams, _Model(model.vertices_b_m, np.ascontiguousarray(model.faces[::-1, ::-1]), model.skeleton_b_m)
    raise SystemExit(f"unknown fault {fault!r}")


def run(run_dir: Path, fault: str | None = None, every: int = 1, gate: bool = True,
        reference_dir: Path | None = None, limit: int | None = None) -> dict[str, Any]:
    cfg = load_rig(run_dir / "rig.toml")
    cams, model = faulty(cfg, fault)
    truth = read_attitude_csv(run_dir / "truth.csv")
    rows = read_frames_csv(run_dir, ["top", "side"])
    if limit is not None:
        rows = rows[:limit]

    def images(k: int) -> list[Any]:
        return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in rows[k][2]]

    if reference_dir is not None:
        ref = load_reference(reference_dir)
    elif fault is None:
        ref = load_reference(cfg.reference_dir)
    else:
        ref = capture_reference(cams, model, images(0), truth.q_eb[0], np.zeros(3))
    sc = None if gate else SelfCheckSettings(min_accept_fraction=0.0, max_view_rms_px=1e9, max_view_noise_ratio=1e9,
                                             max_disagreement_sigma=1e9)
    est = referenced_estimator(cams, model, ref, self_check=sc)
    out: list[dict[str, Any]] = []
    for k in range(0, len(rows), every):
        t = rows[k][1]
        m = est.process(t, images(k))
        i = int(np.argmin(np.abs(truth.t_s - t)))
        err = np.degrees(euler_error_rad(m.euler_rad, truth.euler_rad[i]))
        sig = np.degrees(m.sigma_rad)
        c = est.last_check
        out.append({"t": t, "ok": bool(m.ok), "flags": list(m.flags), "err": err.tolist(), "sig": sig.tolist(),
                    "rot_err": float(np.degrees(np.linalg.norm(attitude_error_rotvec(m.q_eb, truth.q_eb[i])))),
                    "accept": None if c is None else c.accept_fraction,
                    "view_rms": None if c is None else list(c.view_rms_px),
                    "dis_deg": None if c is None else c.disagreement_deg,
                    "dis_sigma": None if c is None else c.disagreement_sigma,
                    "noise_ratio": None if c is None else list(c.view_noise_ratio),
                    "views": None if c is None else len(c.view_rms_px), "n_points": int(m.n_points),
                    "pos_m": np.asarray(m.position_e_m).tolist()})
    return summarize(out)


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    err = np.array([r["err"] for r in rows])
    sig = np.array([r["sig"] for r in rows])
    ok = np.array([r["ok"] for r in rows])
    finite = np.all(np.isfinite(sig), axis=1)
    z = np.where(finite[:, None], np.abs(err) / np.where(finite[:, None], sig, 1.0), np.inf)
    bad = np.any(z > BAD_SIGMA, axis=1)
    measured = finite  # a fit was made (withheld frames without one report an infinite 1σ)
    bad_m = bad & measured
    good_m = ~bad & measured
    from collections import Counter

    ok_z = z[ok]
    return {
        "frames": len(rows), "ok": int(ok.sum()),
        "bad": int(bad_m.sum()), "bad_withheld": int((bad_m & ~ok).sum()),
        "good": int(good_m.sum()), "good_withheld": int((good_m & ~ok).sum()),
        "coverage_3sigma_ok": (np.mean(ok_z <= 3.0, axis=0).round(4).tolist() if len(ok_z) else None),
        "max_err_ok_deg": (np.max(np.abs(err[ok]), axis=0).round(4).tolist() if ok.any() else None),
        "flags": dict(Counter(f for r in rows for f in r["flags"])),
        "rows": rows,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--fault", default=None)
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--no-gate", action="store_true")
    ap.add_argument("--reference", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    res = run(a.run_dir, a.fault, a.every, not a.no_gate, a.reference, a.limit)
    if a.json:
        a.json.write_text(json.dumps(res, indent=1, default=float))
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}, default=float))


if __name__ == "__main__":
    main()
