"""Camera centres onto GPS that survives a consumer camera: level from the photos, the rest from the GPS.

A similarity fitted in 3D to GPS positions takes its tilt from the GPS altitudes. A consumer camera's
altitude drifts (114 m over a 75-photo flight on a real one), and in a lawnmower flight the time runs
across the lines, so a drift in time is a tilt in space: the 3D fit tilted such a site by 45 degrees
and kept only the 10 photos that agreed with the tilt. Here each part comes from what can give it:

- the vertical from the photos: drone surveys look down, so the mean viewing direction of the nadir
  photos is the vertical (a gimbal holds it to about a degree, and the mean of many to a fraction);
  where there are no nadir photos, the ground's plane in the sparse cloud;
- heading, scale and horizontal position from the horizontal GPS, over all cameras with a robust
  (Huber) loss, so that a few bad fixes weigh less but no camera is dropped unless it is off by more
  than four times the noise;
- the vertical position from the GPS altitude, through an offset plus a linear drift over the flight
  (in capture order), which is reported and never tilts the site.

The scale's one sigma comes from the horizontal residuals (the altitude says nothing of the scale here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime

import numpy as np

from ..geo.georef import Similarity

NADIR_CONE_DEG = 20.0  # photos within this of the group's mean direction belong to it: a camera pitched forward
# by up to 10 degrees on lines flown both ways is one group (and its mean is the vertical); oblique passes
# (25 degrees or more) are not
HUBER_K = 2.0  # in noise sigmas (per axis): beyond, a residual counts linearly (2D norm: 86 % are within)
REJECT_K = 5.0  # in noise sigmas: beyond, a fix counts not at all (a 2D norm is beyond it once in 270,000)
RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))  # median of a 2D residual's norm, in per-axis sigmas
MIN_CONSISTENT_SHARE = 0.5  # under this share of cameras within the threshold, the fit is not trusted
MAX_SCALE_SIGMA = 0.03  # over this, neither
TILT_WARN_DEG = 10.0  # between the nadir photos' vertical and the sparse ground's normal


@dataclass(frozen=True)
class Level:
    """A rotation of the model that puts the vertical on +z, and where the vertical came from."""

    R: np.ndarray
    source: str  # "nadir photos", "ground plane" or "" (the photos give none)
    nadir_photos: int
    ground_tilt_deg: float | None  # angle between the sparse ground's normal and the vertical used


@dataclass(frozen=True)
class GpsFit:
    similarity: Similarity
    level: Level
    used: np.ndarray  # (N,) bool: cameras that weigh in the horizontal fit
    horizontal: np.ndarray  # (N,) m: horizontal residual
    vertical: np.ndarray  # (N,) m: vertical residual after the altitude offset and drift (nan: no altitude)
    drift_m: float  # altitude drift over the flight (GPS minus fit, last photo minus first)
    scale_sigma: float | None
    consistent: np.ndarray  # (N,) bool: within the threshold horizontally and vertically


def capture_order(names: list[str], times: list[str | None]) -> tuple[np.ndarray, str]:
    """Capture time of each photo (s from the first, or its rank), and what it came from.

    EXIF DateTimeOriginal when every photo has a readable one and they are not all the same (a camera
    without a clock writes one stamp on all); else the order of the file names, which is the capture
    order on every drone and camera that numbers its files.
    """
    stamps = []
    for t in times:
        try:
            stamps.append(datetime.strptime(str(t).strip()[:26], "%Y:%m:%d %H:%M:%S.%f" if "." in str(t)
                                            else "%Y:%m:%d %H:%M:%S").timestamp())  # fmt: skip
        except ValueError:
            break
    if len(stamps) == len(names) and len(names) > 1 and max(stamps) > min(stamps):
        s = np.array(stamps)
        return s - s.min(), "EXIF DateTimeOriginal"
    rank = np.empty(len(names))
    rank[np.argsort(np.array(names, dtype=object), kind="stable")] = np.arange(len(names))
    return rank, "file names"


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def nadir_cluster(view_dirs: np.ndarray) -> np.ndarray:
    """Mask of the largest group of photos looking the same way within NADIR_CONE_DEG: the nadir grid of a
    survey (oblique passes look 20-45 degrees off it, each pass its own way)."""
    d = _unit(np.asarray(view_dirs, np.float64))
    cos = math.cos(math.radians(NADIR_CONE_DEG))
    # The photo with most others in its cone starts the group (2,000 candidates at most: the count is N^2).
    candidates = d if len(d) <= 2000 else d[np.random.default_rng(0).choice(len(d), 2000, replace=False)]
    centre = candidates[int(np.argmax((candidates @ d.T > cos).sum(axis=1)))]
    mask = d @ centre > cos
    for _ in range(5):  # the group's mean, not its best-connected photo, is its direction
        centre = _unit(d[mask].mean(axis=0))
        new = d @ centre > cos
        if np.array_equal(new, mask):
            break
        mask = new
    return mask


def ground_normal(points: np.ndarray, cameras: np.ndarray, seed: int = 0) -> np.ndarray | None:
    """Unit normal (towards the cameras) of the dominant plane of the sparse cloud, or None when it has no
    clear plane. RANSAC with a threshold of 1 % of the cloud's extent, refined on the inliers."""
    P = np.asarray(points, np.float64)
    if len(P) < 50:
        return None
    rng = np.random.default_rng(seed)
    if len(P) > 20000:
        P = P[rng.choice(len(P), 20000, replace=False)]
    extent = float(np.linalg.svd(P - P.mean(0), compute_uv=False)[0] / math.sqrt(len(P)))
    thr = 0.01 * 4 * extent
    best, best_n = None, 0
    for _ in range(300):
        a, b, c = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n = n / np.linalg.norm(n)
        count = int((np.abs((P - a) @ n) < thr).sum())
        if count > best_n:
            best, best_n = (a, n), count
    if best is None or best_n < 0.3 * len(P):
        return None
    inl = np.abs((P - best[0]) @ best[1]) < thr
    c = P[inl].mean(0)
    sv, vt = np.linalg.svd(P[inl] - c, full_matrices=False)[1:]
    if sv[2] > 0.2 * sv[1]:
        return None  # not a plane
    n = vt[2]
    return n if float(np.mean((cameras - c) @ n)) > 0 else -n


def _rotation_onto_z(up: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the unit vector `up` onto +z."""
    up = _unit(up)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(up, z), float(up @ z)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def level_from_photos(view_dirs: np.ndarray, centres: np.ndarray, points: np.ndarray | None = None,
                      seed: int = 0) -> Level:  # fmt: skip
    """The model's vertical from the photos: the nadir group's mean viewing direction (at least 3 photos and
    a fifth of them), else the sparse ground's plane; R is the identity with source "" when neither."""
    d = _unit(np.asarray(view_dirs, np.float64))
    mask = nadir_cluster(d)
    normal = ground_normal(points, centres, seed) if points is not None else None
    if mask.sum() >= 3 and mask.sum() >= 0.2 * len(d):
        up, source = -_unit(d[mask].mean(axis=0)), "nadir photos"
    elif normal is not None:
        up, source = normal, "ground plane"
    else:
        return Level(np.eye(3), "", int(mask.sum()), None)
    tilt = None if normal is None else math.degrees(math.acos(min(1.0, abs(float(up @ normal)))))
    return Level(_rotation_onto_z(up), source, int(mask.sum()), tilt)


def _similarity_2d(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[complex, complex]:
    """Weighted least squares dst = a * src + b on complex numbers (a = scale * e^(i heading)): a proper
    2D similarity, no reflection possible."""
    ws = w / w.sum()
    ms, md = (ws * src).sum(), (ws * dst).sum()
    a = complex((ws * (dst - md) * np.conj(src - ms)).sum() / (ws * np.abs(src - ms) ** 2).sum())
    return a, complex(md - a * ms)


def _robust_sigma_2d(r: np.ndarray) -> float:
    return float(np.median(r)) / RAYLEIGH_MEDIAN


def fit_horizontal(src: np.ndarray, dst: np.ndarray, seed: int = 0) -> tuple[complex, complex, np.ndarray]:
    """Robust 2D similarity dst ~ a * src + b (complex (N,) arrays) and the weights (0: rejected).

    Started from the least median of squares over pairs of cameras (so that a share of bad fixes under
    half cannot pull the start), then Huber-weighted least squares with the noise re-estimated from the
    median residual at every step."""
    n = len(src)
    rng = np.random.default_rng(seed)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)] if n <= 32 else \
        [tuple(rng.choice(n, 2, replace=False)) for _ in range(500)]  # fmt: skip
    best, best_med = None, math.inf
    for i, j in pairs:
        if abs(src[j] - src[i]) < 1e-12:
            continue
        a = (dst[j] - dst[i]) / (src[j] - src[i])
        med = float(np.median(np.abs(dst - a * src - (dst[i] - a * src[i]))))
        if med < best_med:
            best, best_med = (a, dst[i] - a * src[i]), med
    a, b = best if best is not None else _similarity_2d(src, dst, np.ones(n))
    w = np.ones(n)
    for _ in range(50):
        r = np.abs(dst - a * src - b)
        sigma = max(_robust_sigma_2d(r), 1e-9 * (np.abs(dst - dst.mean()).max() + 1.0))
        w_new = np.where(r <= HUBER_K * sigma, 1.0, HUBER_K * sigma / np.maximum(r, 1e-300))
        w_new[r > REJECT_K * sigma] = 0.0
        if (w_new > 0).sum() < 2:
            break
        a_new, b_new = _similarity_2d(src, dst, w_new)
        done = abs(a_new - a) < 1e-12 * abs(a) and np.allclose(w_new, w)
        a, b, w = a_new, b_new, w_new
        if done:
            break
    return a, b, w


def fit_altitude(dz: np.ndarray, tau: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Robust line dz ~ c + beta * (tau - mean tau): the GPS altitude's offset and its drift per unit of
    capture time; the weights (0: rejected). Offset only with fewer than 4 altitudes or one capture time."""
    ok = np.isfinite(dz)
    w = ok.astype(float)
    t = np.where(ok, tau - tau[ok].mean(), 0.0) if ok.any() else tau * 0
    z = np.where(ok, dz, 0.0)
    with_drift = ok.sum() >= 4 and np.ptp(tau[ok]) > 0
    c, beta = (float(np.median(z[ok])) if ok.any() else 0.0), 0.0
    for _ in range(50):
        r = np.abs(z - c - beta * t)
        sigma = max(1.4826 * float(np.median(r[ok])) if ok.any() else 0.0, 1e-9)
        w_new = np.where(r <= HUBER_K * sigma, 1.0, HUBER_K * sigma / np.maximum(r, 1e-300)) * ok
        w_new[r > REJECT_K * sigma] = 0.0
        if w_new.sum() == 0:
            break
        if with_drift and (w_new > 0).sum() >= 3:
            A = np.column_stack([np.ones_like(t), t]) * np.sqrt(w_new)[:, None]
            c_new, beta_new = np.linalg.lstsq(A, z * np.sqrt(w_new), rcond=None)[0]
        else:
            c_new, beta_new = float((w_new * z).sum() / w_new.sum()), 0.0
        done = np.allclose(w_new, w) and abs(c_new - c) < 1e-9 and abs(beta_new - beta) < 1e-12
        c, beta, w = float(c_new), float(beta_new), w_new
        if done:
            break
    return c, beta, w


def fit_gps(centres: np.ndarray, view_dirs: np.ndarray, enu: np.ndarray, tau: np.ndarray, threshold: float,
            points: np.ndarray | None = None, seed: int = 0) -> GpsFit | None:  # fmt: skip
    """The similarity from model camera centres (N, 3) onto GPS positions (local ENU, N x 3; nan heights
    allowed) with the vertical from the photos; None when the photos give no vertical (the caller falls
    back on a 3D fit). `tau`: capture time or order per camera; `threshold`: m, for `consistent`."""
    C, E = np.asarray(centres, np.float64), np.asarray(enu, np.float64)
    level = level_from_photos(view_dirs, C, points, seed)
    if not level.source:
        return None
    L = C @ level.R.T
    a, b, w = fit_horizontal(L[:, 0] + 1j * L[:, 1], E[:, 0] + 1j * E[:, 1], seed)
    s, heading = abs(a), math.atan2(a.imag, a.real)
    ch, sh = math.cos(heading), math.sin(heading)
    Rz = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])
    pred = L @ Rz.T * s + np.array([b.real, b.imag, 0.0])
    c, beta, _ = fit_altitude(E[:, 2] - pred[:, 2], np.asarray(tau, np.float64))
    sim = Similarity(s, Rz @ level.R, np.array([b.real, b.imag, c]))
    pred = sim.apply(C)
    tau_ok = np.asarray(tau, np.float64)[np.isfinite(E[:, 2])]
    t_mean = tau_ok.mean() if len(tau_ok) else 0.0
    horizontal = np.linalg.norm(pred[:, :2] - E[:, :2], axis=1)
    vertical = E[:, 2] - pred[:, 2] - beta * (np.asarray(tau, np.float64) - t_mean)
    used = w > 0
    drift = beta * float(np.ptp(tau_ok)) if len(tau_ok) else 0.0
    consistent = (horizontal < threshold) & ~(np.abs(vertical) >= threshold)  # nan height: horizontal alone
    return GpsFit(sim, level, used, horizontal, vertical, drift, horizontal_scale_sigma(E[used, :2],
                  horizontal[used]), consistent)  # fmt: skip


def horizontal_scale_sigma(dst: np.ndarray, residuals: np.ndarray) -> float | None:
    """Relative one sigma of a 2D similarity's scale from its residual norms: sigma per axis from the
    residuals with the 4 parameters taken off the 2 N degrees of freedom, over the root of the positions'
    summed squared spread (as `georef.scale_sigma` in 3D)."""
    dof = 2 * len(dst) - 4
    spread = float(((dst - dst.mean(axis=0)) ** 2).sum())
    if dof <= 0 or spread <= 0:
        return None
    return float(math.sqrt(float((residuals**2).sum()) / dof) / math.sqrt(spread))


def trust(n_cameras: int, n_consistent: int, scale_sigma: float | None) -> str | None:
    """Why a GPS fit cannot be trusted, or None when it can."""
    if n_consistent < MIN_CONSISTENT_SHARE * n_cameras:
        return f"only {n_consistent} of {n_cameras} cameras agree with the GPS fit"
    if scale_sigma is not None and scale_sigma > MAX_SCALE_SIGMA:
        return f"the scale is uncertain by {100 * scale_sigma:.1f} % (one sigma, over {100 * MAX_SCALE_SIGMA:g} %)"
    return None


def _rms(v: np.ndarray) -> float | None:
    v = v[np.isfinite(v)]
    return round(float(np.sqrt(np.mean(v * v))), 4) if len(v) else None


def fit_info(fit: GpsFit, names: list[str], time_order: str, threshold: float) -> tuple[dict, list[str]]:
    """The figures of a fit for reconstruction.json's "georef" (residuals over the cameras the fit used),
    and its warnings."""
    used, h, v = fit.used, fit.horizontal, fit.vertical
    total = np.sqrt(h * h + np.nan_to_num(v) ** 2)
    n, n_ok = len(names), int(fit.consistent.sum())
    reason = trust(n, n_ok, fit.scale_sigma)
    info = {
        "fit": "level from photos, horizontal GPS",
        "level_from": fit.level.source,
        "nadir_photos": fit.level.nadir_photos,
        "ground_tilt_deg": None if fit.level.ground_tilt_deg is None else round(fit.level.ground_tilt_deg, 2),
        "images_with_gps": n,
        "cameras_used": int(used.sum()),
        "inliers": n_ok,  # within the threshold horizontally and (after the drift) vertically
        "rms_m": _rms(total[used]),
        "max_m": round(float(total[used].max()), 4),
        "horizontal_rms_m": _rms(h[used]),
        "vertical_rms_m": _rms(v[used]),
        "altitude_drift_m": round(fit.drift_m, 3),
        "time_order": time_order,
        "scale_sigma": None if fit.scale_sigma is None else round(fit.scale_sigma, 5),
        "trusted": reason is None,
        "untrusted_reason": reason,
        "residuals_m": {k: round(float(r), 4) for k, r in zip(names, total, strict=True)},
        "gps_outliers": [k for k, ok in zip(names, fit.consistent, strict=True) if not ok],
    }
    warnings = []
    if not used.all():
        left = [k for k, u in zip(names, used, strict=True) if not u]
        warnings.append(f"GPS of {len(left)} image(s) is off the fit by more than {REJECT_K:g} times the GPS noise and "
                        f"left out: {', '.join(left[:5])}")  # fmt: skip
    if abs(fit.drift_m) >= threshold:
        warnings.append(f"GPS altitude drifts by {fit.drift_m:+.1f} m over the flight (in {time_order} order): "
                        "taken as an offset plus that drift, not as a tilt; the site's height above sea level is "
                        f"uncertain by about {abs(fit.drift_m) / 2:.0f} m (volumes are not)")  # fmt: skip
    if fit.level.ground_tilt_deg is not None and fit.level.ground_tilt_deg > TILT_WARN_DEG:
        warnings.append(f"the sparse ground slopes {fit.level.ground_tilt_deg:.0f} deg from the nadir photos' "
                        "vertical: a steep site, or a camera that did not look straight down")  # fmt: skip
    if reason:
        warnings.append(untrusted_warning(reason))
    return info, warnings


def untrusted_warning(reason: str) -> str:
    """The one line that says a GPS georeference cannot be trusted (console and report)."""
    return (f"georeference not trusted: {reason}; positions, scale and every volume may be off: add ground "
            "control points (--gcp)")


__all__ = ["GpsFit", "Level", "capture_order", "fit_altitude", "fit_gps", "fit_horizontal", "fit_info",
           "ground_normal", "horizontal_scale_sigma", "level_from_photos", "nadir_cluster", "trust",
           "untrusted_warning"]
