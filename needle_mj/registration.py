"""Point-based rigid registration of the CT frame to the tracker frame from noisy fiducials.

The lung experiment of the paper picks targets in a CT scan and maps them into the EM
tracker frame with a registration computed from fiducials glued to the lung surface
(Fitzpatrick et al. 1998). Here the true CT→tracker transform is drawn per trial; each
fiducial is localised with independent noise in the CT (segmentation) and in the tracker
(EM); the estimate is the least-squares rigid fit (Arun/Horn/Umeyama SVD solution). The
commanded target is the estimate applied to the CT target; the target registration error
(TRE) is its distance from the true target.

Frames: p_tracker = R·p_ct + t. Units: m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from needle_mj.config import RegistrationParams
from needle_mj.geometry import so3_exp


def register_points(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform (R, t) minimising Σ‖R·src_k + t − dst_k‖².

    src, dst: (n, 3) corresponding points, n ≥ 3 and not collinear. Returns R (3, 3) proper
    rotation and t (3,). The SVD solution with the reflection guard (Umeyama 1991).
    """
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(f"need matching (n≥3, 3) point sets, got {src.shape} and {dst.shape}")
    cs, cd = src.mean(0), dst.mean(0)
    H = (src - cs).T @ (dst - cd)
    U, S, Vt = np.linalg.svd(H)
    if S[1] < 1e-12 * max(S[0], 1e-300):
        raise ValueError("fiducials are collinear: the registration is undetermined")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def fiducial_registration_error(R: np.ndarray, t: np.ndarray, src: np.ndarray, dst: np.ndarray) -> float:
    """RMS residual of the fit over the fiducials (m)."""
    return float(np.sqrt(np.mean(np.sum((src @ R.T + t - dst) ** 2, axis=1))))


def expected_tre_rms(fiducials: np.ndarray, target: np.ndarray, fle_rms: float) -> float:
    """Fitzpatrick et al. 1998: ⟨TRE²⟩ ≈ (⟨FLE²⟩/n)·(1 + ⅓·Σ_k d_k²/f_k²), with d_k the target's
    distance from principal axis k of the fiducial configuration and f_k the fiducials' RMS
    distance from that axis. fle_rms is the 3-D RMS localisation error (m)."""
    X = np.asarray(fiducials) - np.mean(fiducials, 0)
    _, _, Vt = np.linalg.svd(X, full_matrices=False)
    r = np.asarray(target) - np.mean(fiducials, 0)
    ratio = 0.0
    for k in range(3):
        a = Vt[k]
        d2 = np.sum(r**2) - (r @ a) ** 2
        f2 = np.mean(np.sum(X**2, 1) - (X @ a) ** 2)
        ratio += d2 / f2
    n = len(X)
    return float(np.sqrt(fle_rms**2 / n * (1.0 + ratio / 3.0)))


@dataclass(frozen=True)
class Registration:
    """One trial's registration: true and estimated CT→tracker transforms and the fiducials."""

    R_true: np.ndarray
    t_true_m: np.ndarray
    R_est: np.ndarray
    t_est_m: np.ndarray
    fiducials_ct: np.ndarray
    fre_m: float

    def to_tracker_true(self, p_ct: np.ndarray) -> np.ndarray:
        return self.R_true @ np.asarray(p_ct) + self.t_true_m

    def to_tracker_est(self, p_ct: np.ndarray) -> np.ndarray:
        return self.R_est @ np.asarray(p_ct) + self.t_est_m

    def tre_m(self, p_ct: np.ndarray) -> float:
        return float(np.linalg.norm(self.to_tracker_est(p_ct) - self.to_tracker_true(p_ct)))


def simulate_registration(
    params: RegistrationParams, rng: np.random.Generator, centre_tracker: np.ndarray | None = None
) -> Registration:
    """Draw a CT→tracker transform and fiducials around the workspace, localise them with
    noise and register. The fiducial noise is split equally between the CT and the tracker
    (each with 3-D RMS fiducial_noise_m/√2), so the total FLE RMS is fiducial_noise_m."""
    # default centre: the tissue block's (models/scene.xml), around the 40-75 mm targets
    centre = np.array([0.0, 0.0, 0.05]) if centre_tracker is None else np.asarray(centre_tracker, float)
    # the CT frame in any orientation, offset by ~10 cm: a scanner's origin is not the tracker's
    R_true = so3_exp(rng.normal(0.0, 1.0, 3))
    t_true = rng.normal(0.0, 0.1, 3)
    # fiducials on a shell around the workspace centre (glued on the lung surface)
    dirs = rng.normal(size=(params.n_fiducials, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    fid_tracker = centre + params.fiducial_spread_m * dirs
    fid_ct = (fid_tracker - t_true) @ R_true  # R_trueᵀ(p − t)
    sigma = params.fiducial_noise_m / np.sqrt(2.0) / np.sqrt(3.0)  # per axis, per modality
    seen_ct = fid_ct + rng.normal(0.0, sigma, fid_ct.shape)
    seen_tracker = fid_tracker + rng.normal(0.0, sigma, fid_tracker.shape)
    R_est, t_est = register_points(seen_ct, seen_tracker)
    return Registration(
        R_true=R_true, t_true_m=t_true, R_est=R_est, t_est_m=t_est, fiducials_ct=fid_ct,
        fre_m=fiducial_registration_error(R_est, t_est, seen_ct, seen_tracker),
    )
