"""How much of the ``surface`` error comes from the reference frame pair itself: the run's model rendered at a
reference attitude and at the true poses of some frames of a run, the reference points aligned at the *true*
pose (warped there, started at the true projections, no learnt offsets, no tracking), and the pose fitted to them
(joint, and per camera at the true position).

    python bench/reference_phase.py RUN_DIR [--frames 2,10,25] [--reference-deg R,P,Y] [--set KEY=VALUE ...]

``--set`` overrides a ``[render]`` setting (``psf_sigma_px=0.5``, ``read_noise_dn=0`` …). An error there is the
reference's own: e.g. a texture of thin lines parallel to the pixel rows at the reference attitude (one
sub-pixel phase per line) gives every later frame the same pose error (docs/vision.md, "Monoplane at 640×512").
"""

from __future__ import annotations

import argparse
import ast
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.conventions import euler_error_rad, euler_from_matrix, matrix_from_quaternion, quaternion_from_euler
from fusion.formats import read_attitude_csv
from services.rigfile import load_rig
from vision.estimators.geometry import undistort_to_ideal_pixels
from vision.estimators.posefit import PoseObservations, fit_pose
from vision.reference import capture_reference, referenced_estimator
from vision.sim.render import Renderer, frame_seed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--frames", default="2,10,25")
    ap.add_argument("--reference-deg", default="0,0,0")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    a = ap.parse_args()
    cfg = load_rig(a.run_dir / "rig.toml")
    truth = read_attitude_csv(a.run_dir / "truth.csv")
    frames = [int(x) for x in a.frames.split(",")]
    overrides = {k: ast.literal_eval(v) for k, v in (s.split("=", 1) for s in a.set)}
    q_ref = quaternion_from_euler(np.radians([float(x) for x in a.reference_deg.split(",")]))
    centre = np.zeros(3)
    with Renderer(cfg.model, cfg.cameras, replace(cfg.render, **overrides)) as r:
        ref_images = r.render(q_ref, centre, seed=frame_seed(cfg.run.seed, 0, 0))
        images = [r.render(truth.q_eb[k], centre, seed=frame_seed(cfg.run.seed, k, 0)) for k in frames]
    est = referenced_estimator(cfg.cameras, cfg.model, capture_reference(cfg.cameras, cfg.model, ref_images, q_ref,
                                                                          centre))
    for k, imgs in zip(frames, images, strict=True):
        R_t = matrix_from_quaternion(truth.q_eb[k])
        obs, parts = [], []
        for v, cam in enumerate(cfg.cameras):
            st = est.views[v]
            X_e = st.X_b @ R_t.T + centre
            facing = np.sum((st.n_b @ R_t.T) * (cam.center_e_m - X_e), axis=1) > 0
            est._occlusion(v, R_t, centre, facing)
            idx = np.nonzero(facing & ~st.occluded)[0]
            A, warp_off, uv = est._surface_warp.warp_xy(cam, st.X_sub_b[idx], R_t, centre)
            pos, good = est._align(st, imgs[v], uv.copy(), A, warp_off, idx)
            idx, pos, uv = idx[good], pos[good], uv[good]
            o = PoseObservations(cam, undistort_to_ideal_pixels(cam, pos), st.X_b[idx], np.ones(len(idx)),
                                 st.cluster[idx])
            one = fit_pose([o], R_t, centre, fit_position=False)
            err_one = np.degrees(euler_error_rad(euler_from_matrix(one.R_eb), truth.euler_rad[k]))
            parts.append(f"{cam.name}: {len(idx)} points, RMS at truth {np.sqrt(np.mean((pos - uv) ** 2)):.3f} px, "
                         f"alone {np.round(err_one, 3).tolist()}")
            obs.append(o)
        fit = fit_pose(obs, R_t, centre, fit_position=True)
        err = np.degrees(euler_error_rad(euler_from_matrix(fit.R_eb), truth.euler_rad[k]))
        sig = np.degrees(np.sqrt(np.diag(fit.cov)[:3]))
        print(f"frame {k}: joint error {np.round(err, 3).tolist()} deg (fit 1σ {np.round(sig, 3).tolist()}); "
              + "; ".join(parts))


if __name__ == "__main__":
    main()
