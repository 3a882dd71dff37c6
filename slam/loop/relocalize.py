"""Relocalization: the metric pose of the current frame relative to a loop-candidate keyframe.

Pipeline (gslog's replacement for the paper's MASt3R step, PAPER.md "Loop detection"):

1. ORB features in both images, matched by Hamming distance with Lowe's ratio test and a mutual
   (cross) check.
2. Both ends of every match are lifted to 3D with their own measured depth (the features' own, from
   the session's full-resolution depth, when they carry it: slam.loop.features). Keypoints on a depth
   edge (their 3×3 depth neighbourhood spans more than ``depth_edge`` of their depth) are dropped:
   ORB corners sit on object boundaries, where the depth at the keypoint mixes fore- and background.
3. RANSAC over 3-point Kabsch (3D–3D) hypotheses — metric because both sides are measured depth —
   with our own seeded sampler (no global RNG state, no thread dependence). A correspondence is an
   inlier when it reprojects within ``reprojection_px`` in *both* images and its depth agrees
   within ``depth_tolerance``·z: reprojection is what the sensor measures precisely, depth only
   roughly (Kinect-class noise grows with z²). Reprojection errors are in units of the keypoint's
   pyramid scale (an ORB keypoint found at octave o is localised to about 1.2^o pixels).
4. Gauss–Newton refinement of the symmetric reprojection error (Huber) over the inliers, inliers
   re-selected with the refined pose, until they settle (``refine_rounds``).
5. Guided matching (``guided_rounds``, ORB-SLAM's search by projection): every lifted keypoint of
   the current image is moved into the candidate with the pose, and matched to the nearest
   descriptor (Hamming ≤ ``guided_max_hamming``, each candidate keypoint at most once) among the
   candidate's keypoints that lie within the inlier window there; the pose is refined on these
   matches as in step 4. The ratio test of step 1 throws away most true matches of a view seen
   10–30° apart (similar corners elsewhere in the image make the second neighbour close); once a
   pose is known, where to look settles that, and a wrong pose finds few matches. The Gauss–Newton
   covariance of the final refinement gives the pose uncertainty, used as a check and to weigh the
   pose against ICP's when the loop edge is refined (slam.loop.icp).
6. Verification, in this order; the first failing check is the reason of a rejection:
   matches, inliers (of the guided matches), inlier ratio (of the ratio-test matches, against the
   final pose), image coverage of the inliers (a pose from one small patch is
   ill-conditioned), inlier RMS reprojection error, pose uncertainty, the paper's overlap ratio
   O_lc (τ_d = 0.05 m, δ_o = 0.5) and photometric agreement of the overlap (normalised
   cross-correlation of grey values: a pose shifted along a flat, textured wall passes the depth
   test but not this one).

The SLAM refines an accepted pose by tracking in the active map and applies its own e_t < ε_t
test; this module is already conservative on its own.

Pose convention: ``T_candidate_current`` maps points from the current camera frame into the
candidate keyframe's camera frame, so ``T_wc = T_wk @ T_candidate_current`` (camera-to-world).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from slam.loop.features import FrameFeatures, OrbParams, extract_orb, lift_depth
from slam.types import Intrinsics


@dataclass(frozen=True)
class RelocalizationParams:
    """Thresholds of relocalization; the overlap test uses the paper's τ_d and δ_o."""

    orb: OrbParams = field(default_factory=OrbParams)
    ratio: float = 0.8  # Lowe ratio test on the two nearest Hamming neighbours
    depth_min: float = 0.1  # metres; keypoints outside [depth_min, depth_max] are not lifted
    depth_max: float = 10.0
    depth_edge: float = 0.05  # drop keypoints whose 3x3 depth range exceeds this share of their depth
    ransac_iterations: int = 1000
    reprojection_px: float = 3.0  # inlier threshold, in both images
    depth_tolerance: float = 0.05  # inlier threshold on depth disagreement, share of depth
    seed: int = 0
    refine_rounds: int = 3  # refine on the inliers, re-select them, until they no longer change
    guided_rounds: int = 2  # search-by-projection rounds after RANSAC (0: the ratio-test matches only)
    guided_max_hamming: int = 50  # descriptor distance a guided match may have (ORB-SLAM's TH_LOW, of 256 bits)
    min_matches: int = 30
    min_inliers: int = 30
    min_inlier_ratio: float = 0.1  # ratio-test matches with depth that the final pose keeps, their share
    min_coverage: float = 0.1  # share of a 8x8 image grid with at least one inlier (current image)
    max_rms_px: float = 1.5  # RMS symmetric reprojection error of the inliers after refinement
    max_sigma_translation: float = 0.03  # metres, 1-sigma along the worst direction
    max_sigma_rotation_deg: float = 1.0
    overlap_depth: float = 0.05  # tau_d
    overlap_ratio: float = 0.5  # delta_o
    overlap_stride: int = 2  # overlap evaluated on every stride-th pixel of each axis
    min_photometric_ncc: float = 0.5


@dataclass
class RelocalizationResult:
    """Verdict and every score that decided it.

    ``T_candidate_current`` is None when no pose could be estimated (else the last estimate, also
    when rejected). ``reason`` is "" when accepted.
    ``overlap`` is the paper's O_lc: of the candidate's valid-depth pixels that land inside the
    current image on valid depth, the share whose depth agrees within τ_d. ``overlap_of_frame``
    divides the same count by all valid-depth pixels of the candidate (how much of it is shared).
    """

    accepted: bool
    reason: str
    T_candidate_current: np.ndarray | None
    n_matches: int = 0
    n_lifted: int = 0
    n_inliers: int = 0
    inlier_ratio: float = 0.0
    coverage: float = 0.0
    rms_reprojection_px: float = float("nan")
    median_depth_residual: float = float("nan")  # metres, |z predicted - z measured| of the inliers
    sigma_translation: float = float("nan")
    sigma_rotation_deg: float = float("nan")
    overlap: float = float("nan")
    overlap_of_frame: float = float("nan")
    photometric_ncc: float = float("nan")
    covariance: np.ndarray | None = None  # 6x6 of the pose, twist (rho, phi) order, from Gauss-Newton

    def scores(self) -> dict[str, float]:
        """The numeric scores, for recording."""
        return {
            "n_matches": self.n_matches,
            "n_lifted": self.n_lifted,
            "n_inliers": self.n_inliers,
            "inlier_ratio": self.inlier_ratio,
            "coverage": self.coverage,
            "rms_reprojection_px": self.rms_reprojection_px,
            "median_depth_residual": self.median_depth_residual,
            "sigma_translation": self.sigma_translation,
            "sigma_rotation_deg": self.sigma_rotation_deg,
            "overlap": self.overlap,
            "overlap_of_frame": self.overlap_of_frame,
            "photometric_ncc": self.photometric_ncc,
        }


def relocalize(
    current_color: np.ndarray,
    current_depth: np.ndarray,
    current_intrinsics: Intrinsics,
    candidate_color: np.ndarray,
    candidate_depth: np.ndarray,
    candidate_intrinsics: Intrinsics,
    params: RelocalizationParams = RelocalizationParams(),
    current_features: FrameFeatures | None = None,
    candidate_features: FrameFeatures | None = None,
) -> RelocalizationResult:
    """Estimate and verify ``T_candidate_current`` from two RGB-D images (uint8 RGB, float32 metres).

    Precomputed ORB features (e.g. those the retrieval stored for the keyframe) may be passed in.
    """
    _check_frame("current", current_color, current_depth, current_intrinsics)
    _check_frame("candidate", candidate_color, candidate_depth, candidate_intrinsics)
    fc = current_features if current_features is not None else extract_orb(current_color, params.orb)
    fk = candidate_features if candidate_features is not None else extract_orb(candidate_color, params.orb)
    res = RelocalizationResult(False, "", None)

    qi, ti = match_orb(fc, fk, params.ratio)
    res.n_matches = len(qi)
    if res.n_matches < params.min_matches:
        res.reason = f"too few matches: {res.n_matches} < {params.min_matches}"
        return res

    z_c_all = _keypoint_depths(fc, np.arange(len(fc)), current_depth, params)
    z_k_all = _keypoint_depths(fk, np.arange(len(fk)), candidate_depth, params)
    Kc, Kk = current_intrinsics.matrix(), candidate_intrinsics.matrix()
    matched = _correspondences(fc, fk, qi, ti, z_c_all, z_k_all, Kc, Kk)  # the ratio-test matches
    res.n_lifted = len(matched.X_c)
    if res.n_lifted < params.min_inliers:
        res.reason = f"too few matches with valid depth: {res.n_lifted} < {params.min_inliers}"
        return res

    T = _ransac_kabsch(matched, params)
    if T is None:
        res.reason = "RANSAC found no hypothesis"
        return res
    geo = matched
    T, inl = _settle(geo, T, params)
    for _ in range(params.guided_rounds):
        gi, gk = guided_matches(fc, fk, z_c_all, z_k_all, T, Kc, Kk, params)
        guided = _correspondences(fc, fk, gi, gk, z_c_all, z_k_all, Kc, Kk)
        T_g, inl_g = _settle(guided, T, params)
        if inl_g.sum() <= inl.sum():
            break
        geo, T, inl = guided, T_g, inl_g
    res.T_candidate_current = T
    res.n_inliers = int(inl.sum())
    res.inlier_ratio = float(_inliers(matched, T[None], params)[0].sum()) / res.n_lifted
    if res.n_inliers < params.min_inliers:
        res.reason = f"too few inliers: {res.n_inliers} < {params.min_inliers}"
        return res
    T, cov, rms = _refine(geo, inl, T, params.reprojection_px)  # statistics of exactly these inliers
    res.T_candidate_current = T
    res.covariance = cov
    res.rms_reprojection_px = rms
    pred = geo.X_c[inl] @ T[:3, :3].T + T[:3, 3]
    res.median_depth_residual = float(np.median(np.abs(pred[:, 2] - geo.X_k[inl, 2])))
    res.sigma_translation = float(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3])[-1], 0.0)))
    res.sigma_rotation_deg = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:])[-1], 0.0))))
    res.coverage = _coverage(geo.uv_c[inl], current_depth.shape)
    res.overlap, res.overlap_of_frame, res.photometric_ncc = overlap_scores(
        candidate_depth, candidate_color, candidate_intrinsics,
        current_depth, current_color, current_intrinsics, np.linalg.inv(T), params,
    )

    checks = [
        (res.inlier_ratio >= params.min_inlier_ratio,
         f"inlier ratio {res.inlier_ratio:.2f} < {params.min_inlier_ratio}"),
        (res.coverage >= params.min_coverage,
         f"inliers cover {res.coverage:.2f} of the image < {params.min_coverage}"),
        (rms <= params.max_rms_px, f"inlier RMS reprojection {rms:.2f} px > {params.max_rms_px}"),
        (res.sigma_translation <= params.max_sigma_translation,
         f"translation uncertainty {res.sigma_translation:.3f} m > {params.max_sigma_translation}"),
        (res.sigma_rotation_deg <= params.max_sigma_rotation_deg,
         f"rotation uncertainty {res.sigma_rotation_deg:.2f} deg > {params.max_sigma_rotation_deg}"),
        (res.overlap >= params.overlap_ratio,
         f"overlap {res.overlap:.2f} < {params.overlap_ratio} (tau_d {params.overlap_depth} m)"),
        (res.photometric_ncc >= params.min_photometric_ncc,
         f"photometric NCC {res.photometric_ncc:.2f} < {params.min_photometric_ncc}"),
    ]
    for passed, why in checks:
        if not passed:
            res.reason = why
            return res
    res.accepted = True
    return res


def match_orb(a: FrameFeatures, b: FrameFeatures, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) of mutual nearest Hamming neighbours that pass Lowe's ratio test in a→b."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    fwd = bf.knnMatch(a.descriptors, b.descriptors, k=2)
    back = bf.match(b.descriptors, a.descriptors)
    back_of = np.full(len(b), -1)
    for m in back:
        back_of[m.queryIdx] = m.trainIdx
    ia, ib = [], []
    for pair in fwd:
        if len(pair) < 2:
            continue
        m, second = pair
        if m.distance < ratio * second.distance and back_of[m.trainIdx] == m.queryIdx:
            ia.append(m.queryIdx)
            ib.append(m.trainIdx)
    return np.array(ia, int), np.array(ib, int)


def guided_matches(fc: FrameFeatures, fk: FrameFeatures, z_c: np.ndarray, z_k: np.ndarray, T: np.ndarray,
                   Kc: np.ndarray, Kk: np.ndarray, p: RelocalizationParams) -> tuple[np.ndarray, np.ndarray]:
    """Search by projection (module docstring, step 5): index pairs (current, candidate) of keypoints
    with depth whose current point lands, moved by ``T``, within the inlier window of a candidate
    keypoint (reprojection and depth) and whose descriptors are the nearest there, at most
    ``guided_max_hamming`` apart; each candidate keypoint keeps its nearest current one (ties: the
    lower index), so the pairs are a one-to-one matching."""
    ci, ki = np.flatnonzero(z_c > 0), np.flatnonzero(z_k > 0)
    if not len(ci) or not len(ki):
        return np.zeros(0, int), np.zeros(0, int)
    X = _backproject(fc.keypoints[ci], z_c[ci], Kc) @ T[:3, :3].T + T[:3, 3]
    ahead = np.flatnonzero(X[:, 2] > 0)
    ci, X = ci[ahead], X[ahead]
    uv = _project(X, Kk)
    # pairs within the widest window (the coarsest octave's), then each candidate keypoint's own
    near = cKDTree(uv).sparse_distance_matrix(cKDTree(fk.keypoints[ki]), p.reprojection_px * float(fk.scales[ki].max()),
                                              output_type="ndarray")
    near = np.sort(near, order=("i", "j"))
    a, b = near["i"].astype(np.int64), near["j"].astype(np.int64)
    z_b = z_k[ki][b]
    window = (near["v"] / fk.scales[ki][b] < p.reprojection_px) & (np.abs(X[a, 2] - z_b) < p.depth_tolerance * z_b)
    a, b = a[window], b[window]
    if not len(a):
        return np.zeros(0, int), np.zeros(0, int)
    ham = np.bitwise_count(fc.descriptors[ci[a]] ^ fk.descriptors[ki[b]]).sum(axis=1, dtype=np.int64)
    keep = ham <= p.guided_max_hamming
    a, b, ham = a[keep], b[keep], ham[keep]
    best = _nearest(a, b, ham)  # the nearest candidate of each current keypoint ...
    a, b, ham = a[best], b[best], ham[best]
    best = _nearest(b, a, ham)  # ... and the nearest of those current keypoints per candidate one
    a, b = a[best], b[best]
    order = np.argsort(a, kind="stable")
    return ci[a[order]], ki[b[order]]


def _nearest(owner: np.ndarray, other: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """Per value of ``owner``, the index of its pair of least ``distance`` (ties: the lower ``other``)."""
    order = np.lexsort((other, distance, owner))
    return order[np.r_[True, owner[order][1:] != owner[order][:-1]]]


def _correspondences(fc: FrameFeatures, fk: FrameFeatures, qi: np.ndarray, ti: np.ndarray, z_c_all: np.ndarray,
                     z_k_all: np.ndarray, Kc: np.ndarray, Kk: np.ndarray) -> _Correspondences:
    """The matches (qi, ti) whose two keypoints have depth, lifted to 3D."""
    ok = (z_c_all[qi] > 0) & (z_k_all[ti] > 0)
    qi, ti = qi[ok], ti[ok]
    uv_c, uv_k = fc.keypoints[qi], fk.keypoints[ti]
    return _Correspondences(uv_c, uv_k, _backproject(uv_c, z_c_all[qi], Kc), _backproject(uv_k, z_k_all[ti], Kk),
                            fc.scales[qi], fk.scales[ti], Kc, Kk)


def _settle(geo: _Correspondences, T: np.ndarray, p: RelocalizationParams) -> tuple[np.ndarray, np.ndarray]:
    """Refine ``T`` on its inliers and re-select them until they no longer change (``refine_rounds``)."""
    inl = _inliers(geo, T[None], p)[0]
    for _ in range(p.refine_rounds):
        if inl.sum() < p.min_inliers:
            break
        T, _, _ = _refine(geo, inl, T, p.reprojection_px)
        updated = _inliers(geo, T[None], p)[0]
        converged = np.array_equal(updated, inl)
        inl = updated
        if converged:
            break
    return T, inl


@dataclass
class _Correspondences:
    uv_c: np.ndarray  # (N,2) current pixels
    uv_k: np.ndarray  # (N,2) candidate pixels
    X_c: np.ndarray  # (N,3) current camera points
    X_k: np.ndarray  # (N,3) candidate camera points
    s_c: np.ndarray  # (N,) pyramid scale of the current keypoint (its pixel uncertainty)
    s_k: np.ndarray  # (N,) and of the candidate keypoint
    Kc: np.ndarray
    Kk: np.ndarray


def _check_frame(name: str, color: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics) -> None:
    if depth.ndim != 2 or color.shape[:2] != depth.shape:
        raise ValueError(f"{name} frame: color {color.shape} and depth {depth.shape} differ in size")
    if (intrinsics.height, intrinsics.width) != depth.shape:
        raise ValueError(f"{name} frame: intrinsics are for {intrinsics.width}x{intrinsics.height}, "
                         f"the images are {depth.shape[1]}x{depth.shape[0]}")


def _keypoint_depths(feats: FrameFeatures, index: np.ndarray, depth: np.ndarray, p: RelocalizationParams
                     ) -> np.ndarray:
    """Depth of the keypoints at ``index``: the features' own (from the session's finer depth) when they
    carry it, else lifted from ``depth`` at their pixels."""
    if feats.depths is not None:
        z = feats.depths[index]
        return np.where((z >= p.depth_min) & (z <= p.depth_max), z, 0.0)
    return lift_depth(depth, feats.keypoints[index], p.depth_edge, p.depth_min, p.depth_max)


def _backproject(uv: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def _project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels of (..., 3) camera points (z clamped away from 0)."""
    z = np.maximum(X[..., 2], 1e-6)
    return np.stack([K[0, 0] * X[..., 0] / z + K[0, 2], K[1, 1] * X[..., 1] / z + K[1, 2]], axis=-1)


def _kabsch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Batched rigid transforms (..., 4, 4) minimising ||R a + t − b|| over (..., n, 3) point sets."""
    ca, cb = A.mean(axis=-2, keepdims=True), B.mean(axis=-2, keepdims=True)
    H = np.swapaxes(A - ca, -1, -2) @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R = np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
    t = cb[..., 0, :] - (R @ ca[..., 0, :, None])[..., 0]
    T = np.zeros(H.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def _errors(geo: _Correspondences, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per hypothesis (H,4,4) and correspondence: reprojection error in the candidate and the
    current image (in units of the keypoint's pyramid scale) and the depth disagreement in the
    candidate frame (m)."""
    R, t = T[:, None, :3, :3], T[:, None, :3, 3]
    pk = (R @ geo.X_c[None, :, :, None])[..., 0] + t  # current points in the candidate frame
    pc = (np.swapaxes(R, -1, -2) @ (geo.X_k[None] - t)[..., None])[..., 0]  # and back
    ek = np.linalg.norm(_project(pk, geo.Kk) - geo.uv_k[None], axis=-1) / geo.s_k
    ec = np.linalg.norm(_project(pc, geo.Kc) - geo.uv_c[None], axis=-1) / geo.s_c
    ez = np.abs(pk[..., 2] - geo.X_k[None, :, 2])
    ek = np.where(pk[..., 2] > 0, ek, np.inf)
    ec = np.where(pc[..., 2] > 0, ec, np.inf)
    return ek, ec, ez


def _inliers(geo: _Correspondences, T: np.ndarray, p: RelocalizationParams) -> np.ndarray:
    ek, ec, ez = _errors(geo, T)
    return (ek < p.reprojection_px) & (ec < p.reprojection_px) & (ez < p.depth_tolerance * geo.X_k[None, :, 2])


def _ransac_kabsch(geo: _Correspondences, p: RelocalizationParams) -> np.ndarray | None:
    """Best 3-point Kabsch hypothesis by inlier count (ties: lower summed clipped error).

    Hypotheses are drawn in chunks of 100 from a generator seeded with ``p.seed``; sampling stops
    once the best inlier ratio makes a clean sample certain at 99.9 % (or at ``ransac_iterations``).
    """
    n = len(geo.X_c)
    rng = np.random.default_rng(p.seed)
    best_T, best_key, drawn, needed = None, None, 0, p.ransac_iterations
    while drawn < min(needed, p.ransac_iterations):
        idx = rng.integers(0, n, size=(100, 3))
        drawn += 100
        A, B = geo.X_c[idx], geo.X_k[idx]
        # skip degenerate samples: repeated, closer than 5 cm or nearly collinear points
        e1, e2 = A[:, 1] - A[:, 0], A[:, 2] - A[:, 0]
        area = np.linalg.norm(np.cross(e1, e2), axis=1)
        span = np.minimum(np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1))
        distinct = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
        keep = distinct & (span > 0.05) & (area > 0.05 * 0.05)
        if not keep.any():
            continue
        T = _kabsch(A[keep], B[keep])
        ek, ec, ez = _errors(geo, T)
        inl = (ek < p.reprojection_px) & (ec < p.reprojection_px) & (ez < p.depth_tolerance * geo.X_k[None, :, 2])
        count = inl.sum(axis=1)
        cost = np.where(inl, ek + ec, 2 * p.reprojection_px).sum(axis=1)
        order = np.lexsort((cost, -count))[0]
        key = (-int(count[order]), float(cost[order]))
        if best_key is None or key < best_key:
            best_key, best_T = key, T[order]
            w = -best_key[0] / n
            needed = np.log(1e-3) / np.log(1 - w**3) if 0 < w < 1 else 0
    return best_T


def _se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exp of se(3) twist (ρ, φ), translation first."""
    rho, phi = xi[:3], xi[3:]
    theta = np.linalg.norm(phi)
    W = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    if theta < 1e-10:
        R, V = np.eye(3) + W, np.eye(3) + 0.5 * W
    else:
        a, b = np.sin(theta) / theta, (1 - np.cos(theta)) / theta**2
        c = (1 - a) / theta**2
        R = np.eye(3) + a * W + b * W @ W
        V = np.eye(3) + b * W + c * W @ W
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = V @ rho
    return T


def _refine(
    geo: _Correspondences, inl: np.ndarray, T: np.ndarray, huber_px: float, iterations: int = 10
) -> tuple[np.ndarray, np.ndarray, float]:
    """Gauss–Newton (left perturbation, numeric Jacobian) of the symmetric reprojection error.

    Returns the pose, its 6x6 covariance (ρ, φ) and the RMS reprojection error (px) of the inliers.
    """
    uv_c, uv_k, X_c, X_k = geo.uv_c[inl], geo.uv_k[inl], geo.X_c[inl], geo.X_k[inl]
    s_c, s_k = geo.s_c[inl, None], geo.s_k[inl, None]

    def residuals(Tx: np.ndarray) -> np.ndarray:
        R, t = Tx[:3, :3], Tx[:3, 3]
        rk = (_project(X_c @ R.T + t, geo.Kk) - uv_k) / s_k
        rc = (_project((X_k - t) @ R, geo.Kc) - uv_c) / s_c
        return np.concatenate([rk.ravel(), rc.ravel()])

    def jacobian(T, n, eps=1e-6):
        """Central-difference Jacobian of the residuals w.r.t. a left se(3) perturbation of T."""
        J = np.empty((n, 6))
        for j in range(6):
            d = np.zeros(6)
            d[j] = eps
            J[:, j] = (residuals(_se3_exp(d) @ T) - residuals(_se3_exp(-d) @ T)) / (2 * eps)
        return J

    for _ in range(iterations):
        r = residuals(T)
        J = jacobian(T, r.size)
        a = np.abs(r)
        w = np.where(a <= huber_px, 1.0, huber_px / np.maximum(a, 1e-12))
        H = J.T @ (J * w[:, None])
        step = -np.linalg.solve(H + 1e-9 * np.eye(6), J.T @ (w * r))
        T = _se3_exp(step) @ T
        if np.linalg.norm(step) < 1e-10:
            break
    r = residuals(T)
    J = jacobian(T, r.size)
    dof = max(r.size - 6, 1)
    sigma2 = float(r @ r) / dof
    cov = sigma2 * np.linalg.inv(J.T @ J + 1e-12 * np.eye(6))
    rms = float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2))
    return T, cov, rms


def _coverage(uv: np.ndarray, shape: tuple[int, int], cells: int = 8) -> float:
    h, w = shape
    gx = np.clip((uv[:, 0] * cells / w).astype(int), 0, cells - 1)
    gy = np.clip((uv[:, 1] * cells / h).astype(int), 0, cells - 1)
    return len(set(zip(gx.tolist(), gy.tolist()))) / cells**2


def overlap_scores(
    src_depth: np.ndarray,
    src_color: np.ndarray,
    src_intrinsics: Intrinsics,
    dst_depth: np.ndarray,
    dst_color: np.ndarray,
    dst_intrinsics: Intrinsics,
    T_dst_src: np.ndarray,
    p: RelocalizationParams = RelocalizationParams(),
) -> tuple[float, float, float]:
    """Warp src's valid-depth pixels into dst with ``T_dst_src`` (src camera → dst camera).

    Returns (O_lc, the same count over all valid src pixels, grey-value NCC over the agreeing
    pixels) — see ``RelocalizationResult``. Usable again after the SLAM refined a pose.
    """
    Ks, Kd = src_intrinsics.matrix(), dst_intrinsics.matrix()
    s = p.overlap_stride
    d = src_depth[::s, ::s].astype(np.float64)
    vv, uu = np.nonzero((d >= p.depth_min) & (d <= p.depth_max))
    if len(vv) == 0:
        return 0.0, 0.0, 0.0
    z = d[vv, uu]
    u, v = uu * s, vv * s
    X = _backproject(np.stack([u, v], 1).astype(np.float64), z, Ks)
    Y = X @ T_dst_src[:3, :3].T + T_dst_src[:3, 3]
    uvd = _project(Y, Kd)
    h, w = dst_depth.shape
    xi, yi = np.rint(uvd[:, 0]).astype(int), np.rint(uvd[:, 1]).astype(int)
    inside = (Y[:, 2] > 1e-6) & (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    zd = np.zeros_like(z)
    zd[inside] = dst_depth[yi[inside], xi[inside]]
    in_view = inside & (zd >= p.depth_min) & (zd <= p.depth_max)
    agree = in_view & (np.abs(zd - Y[:, 2]) < p.overlap_depth)
    n_view = int(in_view.sum())
    overlap = float(agree.sum()) / n_view if n_view else 0.0
    overlap_of_frame = float(agree.sum()) / len(z)
    if agree.sum() < 10:
        return overlap, overlap_of_frame, 0.0
    gs = _gray(src_color)[v[agree], u[agree]]
    gd = _gray(dst_color)[yi[agree], xi[agree]]
    gs, gd = gs - gs.mean(), gd - gd.mean()
    denom = np.sqrt((gs @ gs) * (gd @ gd))
    ncc = float(gs @ gd / denom) if denom > 0 else 0.0
    return overlap, overlap_of_frame, ncc


def _gray(color: np.ndarray) -> np.ndarray:
    g = color if color.ndim == 2 else cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    return g.astype(np.float64)
