"""One task region from several views: each view's prediction moved into one frame, then fused.

    from slapjax import fusion
    weight, mean, sigma = fusion.fuse(weight_v, mean_v, sigma_v, poses)
    # weight_v [N, T, K], mean_v [N, T, K, 3] (each view's egocentric frame), sigma_v [N, T, K]:
    # what `predict_modes` answers for N images; poses [N, 4, 4]: T_ref_cam of each image.
    # weight [T, M], mean [T, M, 3] (the reference frame), sigma [T, M]

A robot that turns on the spot (or walks a little) sees a task's place from several views;
each view's region is a Gaussian in that view's own egocentric frame (docs/conventions.md,
"Frames"). The poses say where each camera was in one gravity-aligned reference frame of the
robot's choosing (its odometry or map frame, +z up): `poses[i]` is T_ref_cam of image i, the
upright camera (x right, y down, z forward, as the dataset's T_world_rgb), so a point p in
camera i's frame is at T_ref_cam[i] @ p in the reference frame. Each view's egocentric frame
is derived from its camera pose as `geometry.ego_frame` does (origin the camera centre, +x
the viewing direction on the ground plane), and its regions are moved into the reference
frame (`to_reference`); the fused regions are in the reference frame.

The fusion:

  * K = 1 (one region per view): the product of the views' Gaussians, normalised
    (`product`). Each region is isotropic on the ground plane, N(m_i, s_i^2 I), so the
    product is too: precision 1 / s^2 = sum_i 1 / s_i^2, mean m = s^2 sum_i m_i / s_i^2.
    A confident view outweighs a doubtful one. The height (the mean's z, the viewer's head
    above the floor) is averaged with the same weights. M = 1.
  * K > 1 (a mixture per view): the modes of all views, merged into one mixture of N K
    modes with the weights renormalised (each view's weights, which sum to 1, divided by
    N): the views may have seen different stations, and a product of mixtures would
    multiply out K^N combinations, most of them between stations. The modes keep the
    views' order, view-major (`merge`). M = N K.
  * One view is the identity: its regions moved into the reference frame, nothing else.

Which views to trust (`rule`, `RULES`). The product trusts every view by its sigma, and a
model trained with the Fréchet loss has no reason to make sigma say how sure it is: the
loss's best sigma is the region's own width whatever the error of the mean, so the demo's
run answers about 1 cm from every view, including views that face away from the task
(README, "Views from anywhere"). Two rules do not rely on sigma:

  * "product" (the default): every view, as above.
  * "in_view": only the views whose own prediction lies in their field of view (in front of
    the camera within `half_fov` of its heading on the ground plane, or within `near` of the
    viewer: the place it stands on) are fused; when no view's does, every view is. A view
    that does not see the task's place answers a guess; a view whose answer is a place it
    looks at has recognised the place. For mixtures a mode is kept or dropped by its own
    mean, and the merged weights are renormalised over the kept modes.
  * "consensus": only the views whose prediction agrees with the most other views (within
    `agree` m on the ground plane) are fused; when no two views agree, every view is. For
    mixtures a mode's support is the weight of the other views' modes within `agree`.
  * "familiar": only the view(s) most like the images the model was trained on are fused:
    `confidence` [N] is the caller's score per view (navigation's: the largest cosine
    similarity of the view's E_V embedding to the run's training images, `familiarity`),
    and the views within `margin` of the best are kept. The model is right where its
    training saw views like this one, and far off elsewhere (README).

The rules decide which views enter; the kept views are then fused as above.

NumPy only (float64 inside, float32 out), so the PyTorch predictor (which must not load JAX)
uses it as `slapjax.run.Run` does: both have `predict_fused(images, poses, tasks)`.
"""

from __future__ import annotations

import numpy as np

from slapjax import geometry

RULES = ("product", "in_view", "consensus", "familiar")
HALF_FOV = np.pi / 4  # rad: half the synthetic camera's 90-degree field of view
NEAR = 0.5  # m: a prediction this close to the viewer counts as in view (where it stands)
AGREE = 0.5  # m: two views agree when their predictions are this close
MARGIN = 0.0  # "familiar": the views within this of the most familiar one's confidence


def ego_poses(poses) -> tuple[np.ndarray, np.ndarray]:
    """(origin [N, 3], yaw [N]) of the egocentric frames of camera poses [N, 4, 4] (T_ref_cam).

    ValueError for a pose that is not [N, 4, 4], not finite, or not a rigid transform.
    """
    T = np.asarray(poses, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"poses must be [N, 4, 4] camera poses T_ref_cam, got shape {T.shape}")
    for i, t in enumerate(T):
        if not np.all(np.isfinite(t)):
            raise ValueError(f"poses[{i}] is not finite")
        R = t[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            det = np.linalg.det(R)
            raise ValueError(f"poses[{i}]: its 3x3 part is not a rotation (det {det:.4g})")
        if not np.allclose(t[3], [0, 0, 0, 1]):
            raise ValueError(f"poses[{i}]: last row must be [0, 0, 0, 1], got {t[3].tolist()}")
    return geometry.ego_frame(T)


def to_reference(mean, origin, yaw) -> np.ndarray:
    """Means [N, ..., 3] of view i's egocentric frame moved into the reference frame.

    origin [N, 3] and yaw [N] are each view's egocentric frame in the reference frame.
    """
    mean = np.asarray(mean, np.float64)
    extra = mean.ndim - 2  # the axes between the view and the coordinates
    origin = np.asarray(origin, np.float64).reshape((len(origin),) + (1,) * extra + (3,))
    yaw = np.asarray(yaw, np.float64).reshape((len(yaw),) + (1,) * extra)
    return geometry.ego_to_world(mean, origin, yaw)


def product(mean, sigma, keep=None) -> tuple[np.ndarray, np.ndarray]:
    """The normalised product of N isotropic ground-plane Gaussians, per region.

    mean [N, ..., 3] and sigma [N, ...] in one frame -> (mean [..., 3], sigma [...]).
    keep [N, ...] bool: the views that enter each region's product (None: all); a region
    with none kept takes every view.
    """
    mean = np.asarray(mean, np.float64)
    sigma = np.asarray(sigma, np.float64)
    precision = 1.0 / np.square(sigma)
    if keep is not None:
        keep = _or_all(keep)
        precision = np.where(keep, precision, 0.0)
    total = precision.sum(axis=0)
    fused = np.einsum("n...,n...c->...c", precision, mean) / total[..., None]
    return fused, 1.0 / np.sqrt(total)


def _or_all(keep) -> np.ndarray:
    """keep [N, ...] bool with every view kept where none is (the rules' fallback)."""
    keep = np.asarray(keep, bool)
    return keep | ~keep.any(axis=0, keepdims=True)


def in_view(mean, half_fov: float = HALF_FOV, near: float = NEAR) -> np.ndarray:
    """[N, ...] bool: whether each egocentric mean [N, ..., 3] (x forward, y left) lies in its
    view's field of view on the ground plane: within `half_fov` of the heading and in front,
    or within `near` of the viewer."""
    mean = np.asarray(mean, np.float64)
    x, y = mean[..., 0], mean[..., 1]
    ahead = (x > 0) & (np.abs(np.arctan2(y, x)) <= half_fov)
    return ahead | (np.hypot(x, y) <= near)


def consensus(ref, weight, agree: float = AGREE) -> np.ndarray:
    """keep [N, T, K] bool: the modes with the most support from the other views.

    ref [N, T, K, 3] reference-frame means, weight [N, T, K]. A mode's support is the summed
    weight of the other views' modes within `agree` m of it on the ground plane (K = 1: the
    number of other views that agree); per task the modes of the highest support are kept,
    none when no two views agree (then `_or_all` keeps every view).
    """
    ref = np.asarray(ref, np.float64)[..., :2]
    w = np.asarray(weight, np.float64)
    n = ref.shape[0]
    # d[i, j, t, k, l]: mode k of view i to mode l of view j.
    d = np.linalg.norm(ref[:, None, :, :, None] - ref[None, :, :, None, :], axis=-1)
    close = (d <= agree) & ~np.eye(n, dtype=bool)[:, :, None, None, None]
    support = np.einsum("ijtkl,jtl->itk", close.astype(np.float64), w)
    best = support.max(axis=(0, 2), keepdims=True)
    return (support > 0) & np.isclose(support, best)


def familiarity(embeddings, reference) -> np.ndarray:
    """[N] the largest cosine similarity of each embedding [N, D] to the reference [M, D]
    (both L2-normalised, e.g. E_V of N views and of the training images), in chunks."""
    e = np.asarray(embeddings, np.float32)
    ref = np.asarray(reference, np.float32)
    if e.ndim != 2 or ref.ndim != 2 or e.shape[1] != ref.shape[1] or not len(ref):
        raise ValueError(f"embeddings {e.shape} and reference {ref.shape} must be [N, D], [M, D]")
    out = np.full(len(e), -np.inf, np.float32)
    for i in range(0, len(ref), 4096):
        out = np.maximum(out, (e @ ref[i : i + 4096].T).max(axis=1))
    return out


def merge(weight, mean, sigma, keep=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mixtures of N views as one: weight [N, ..., K] -> [..., N K] (renormalised),
    mean [N, ..., K, 3] -> [..., N K, 3], sigma [N, ..., K] -> [..., N K]; view-major.
    keep [N, ..., K] bool: the modes kept (the others get weight 0; None: all)."""
    weight = np.asarray(weight, np.float64)
    if keep is not None:
        keep = np.asarray(keep, bool)
        none = ~keep.any(axis=(0, -1), keepdims=True)
        weight = np.where(keep | none, weight, 0.0)
    mean = np.asarray(mean, np.float64)
    sigma = np.asarray(sigma, np.float64)
    w = np.moveaxis(weight, 0, -2)  # [..., N, K]
    w = w.reshape(w.shape[:-2] + (-1,))
    w = w / w.sum(axis=-1, keepdims=True)
    m = np.moveaxis(mean, 0, -3)  # [..., N, K, 3]
    m = m.reshape(m.shape[:-3] + (-1, 3))
    s = np.moveaxis(sigma, 0, -2)
    return w, m, s.reshape(s.shape[:-2] + (-1,))


def fuse(
    weight,
    mean,
    sigma,
    poses,
    *,
    rule: str = "product",
    half_fov: float = HALF_FOV,
    near: float = NEAR,
    agree: float = AGREE,
    confidence=None,
    margin: float = MARGIN,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The regions of N views fused in the reference frame (module docstring).

    weight [N, T, K], mean [N, T, K, 3] (each view's egocentric frame), sigma [N, T, K]:
    `predict_modes`' answers for the N images; poses [N, 4, 4] T_ref_cam. Returns weight
    [T, M], mean [T, M, 3] (reference frame), sigma [T, M], float32; M = 1 for K = 1 (the
    product), N K for K > 1 (the merged modes), K for N = 1. `rule` (RULES) picks the views
    that enter: "product" every view; "in_view" those whose prediction is in their field of
    view (`half_fov`, `near`); "consensus" those that agree with the most others (`agree`);
    "familiar" those within `margin` of the highest `confidence` [N] (required for it).
    """
    if rule not in RULES:
        raise ValueError(f"fusion rule must be one of {', '.join(RULES)}, got {rule!r}")
    weight = np.asarray(weight)
    mean = np.asarray(mean)
    sigma = np.asarray(sigma)
    if mean.ndim != 4 or mean.shape[-1] != 3:
        raise ValueError(f"mean must be [N views, T tasks, K modes, 3], got shape {mean.shape}")
    if weight.shape != mean.shape[:-1] or sigma.shape != mean.shape[:-1]:
        raise ValueError(
            f"weight {weight.shape} and sigma {sigma.shape} must both be mean's {mean.shape[:-1]}"
        )
    origin, yaw = ego_poses(poses)
    if len(origin) != mean.shape[0]:
        raise ValueError(f"{len(origin)} poses for {mean.shape[0]} views")
    if not np.all(sigma > 0) or not np.all(np.isfinite(mean)):
        raise ValueError("every sigma must be > 0 and every mean finite")
    ref = to_reference(mean, origin, yaw)  # [N, T, K, 3]
    n, k = mean.shape[0], mean.shape[2]
    keep = None
    if rule == "in_view":
        keep = in_view(mean, half_fov, near)
    elif rule == "consensus":
        keep = consensus(ref, weight, agree)
    elif rule == "familiar":
        if confidence is None:
            raise ValueError('fusion rule "familiar" needs a confidence per view')
        c = np.asarray(confidence, np.float64).reshape(-1)
        if len(c) != n or not np.all(np.isfinite(c)):
            raise ValueError(f"confidence must be {n} finite numbers, one per view, got {c}")
        keep = np.broadcast_to((c >= c.max() - margin)[:, None, None], mean.shape[:-1])
    if n == 1:
        w, m, s = weight[0], ref[0], sigma[0]
    elif k == 1:
        m, s = product(ref[:, :, 0], sigma[:, :, 0], None if keep is None else keep[:, :, 0])
        w, m, s = np.ones(s.shape + (1,)), m[:, None], s[:, None]
    else:
        w, m, s = merge(weight, ref, sigma, keep)
    return tuple(np.asarray(x, np.float32) for x in (w, m, s))


def turn_poses(T_ref_cam, n: int) -> np.ndarray:
    """n camera poses [n, 4, 4] turned on the spot: `T_ref_cam` rotated about the reference
    frame's vertical through the camera centre by 2 pi i / n, i = 0 .. n - 1 (pitch and
    roll kept); pose 0 is `T_ref_cam` itself. The views of a robot that looks around."""
    if n < 1:
        raise ValueError(f"the number of views must be >= 1, got {n}")
    T = np.asarray(T_ref_cam, np.float64)
    out = np.repeat(T[None], n, axis=0)
    turns = geometry.yaw_matrix(2 * np.pi * np.arange(n) / n)  # [n, 3, 3]
    out[:, :3, :3] = turns @ T[:3, :3]
    out[0] = T
    return out
