"""Click → object Gaussians (paper §4.2, first paragraph).

The object O is the set of Gaussians whose affinity feature points the same
way as the α-blended feature ξ(p) under the user's click p (cosine ≥ τ) and,
when a class head exists, falls in the same class. A statistical outlier
removal on the selected centres then drops the residual floaters the paper
removes with KNN, and only the parts of the selection connected in space to a
click stay (:func:`connected_to_clicks`). The same function serves the CLI and
an interactive viewer.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..cameras import Camera
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..render.helpers import render_planar
from .config import SegmentConfig
from .features import AffinityModel, render_features

_CLICK = re.compile(r"^\s*([^:]+):\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*$")


@dataclass(frozen=True)
class Click:
    """A pixel ``(x, y)`` (column, row; pixel centres at +0.5) in view ``view`` (index into the cameras)."""

    view: int
    x: float
    y: float

    def pixel(self) -> tuple[int, int]:
        return int(np.floor(self.x)), int(np.floor(self.y))


def parse_click(text: str, cameras: list[Camera], flag: str = "--click") -> Click:
    """``"V:X,Y"`` with V a view index or camera name; raises :class:`UserError` naming ``flag``."""
    m = _CLICK.match(text)
    if m is None:
        raise UserError(f"{flag} {text!r}: expected VIEW:X,Y (e.g. 0:64,80)")
    view, x, y = m.group(1).strip(), float(m.group(2)), float(m.group(3))
    names = [c.name for c in cameras]
    if view in names:
        index = names.index(view)
    elif view.isdigit() and int(view) < len(cameras):
        index = int(view)
    else:
        raise UserError(f"{flag} {text!r}: no view '{view}' (indices 0..{len(cameras) - 1} or a camera name)")
    cam = cameras[index]
    if not (0 <= x < cam.width and 0 <= y < cam.height):
        raise UserError(f"{flag} {text!r}: pixel outside the {cam.width}x{cam.height} image of view {index}")
    return Click(index, x, y)


@dataclass
class Selection:
    """Which Gaussians are the object, and what the selection saw on the way."""

    mask: torch.Tensor  # [N] bool, after outlier removal
    matched: int  # Gaussians passing the similarity (and class) test
    outliers: int  # of those, removed as outliers
    disconnected: int  # of the rest, removed as not connected to a click (connected_to_clicks)
    query_class: int | None  # class of the clicked feature, None without a head
    support_rim: int = 0  # of the rest, moved to the scene as the support's (segment.stage.without_support_rim)


def clicked_feature(cloud: GaussianCloud, features: torch.Tensor, cameras: list[Camera], click: Click,
                    what: str = "click") -> torch.Tensor:
    """The α-blended feature ξ(p) at the click, divided by α(p) so it is a convex mix of the Gaussians' ones."""
    with torch.no_grad():
        image, alpha = render_features(cloud, features, cameras[click.view])
    x, y = click.pixel()
    a = float(alpha[y, x, 0])
    if a < 0.5:
        raise UserError(f"{what} {click.view}:{click.x:g},{click.y:g} hits no surface (accumulated opacity {a:.2f}); "
                        "click where the trained scene renders something")
    return image[y, x] / a


def remove_outliers(means: torch.Tensor, keep: torch.Tensor, k: int, std_ratio: float) -> torch.Tensor:
    """``keep`` minus the statistical outliers (Open3D) among the kept centres."""
    import open3d as o3d

    idx = torch.nonzero(keep).flatten()
    if len(idx) <= k:
        return keep.clone()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(means[idx].detach().cpu().double().numpy()))
    _, inliers = pcd.remove_statistical_outlier(nb_neighbors=k, std_ratio=std_ratio)
    out = torch.zeros_like(keep)
    out[idx[torch.as_tensor(np.asarray(inliers, dtype=np.int64), device=idx.device)]] = True
    return out


def clicked_points(cloud: GaussianCloud, cameras: list[Camera], clicks: list[Click]) -> np.ndarray:
    """``[K, 3]``: the surface point under each click, its pixel back-projected at the rendered median depth (one
    render per clicked view: the fox's three clicks share one)."""
    depths = {}
    for view in dict.fromkeys(c.view for c in clicks):
        with torch.no_grad():
            r = render_planar(cloud.means, cloud.quats, cloud.scales, cloud.opacities,
                              torch.zeros(len(cloud), 1, device=cloud.device), cameras[view])
        depths[view] = r.median_depth[..., 0].cpu().numpy()
    points = []
    for click in clicks:
        x, y = click.pixel()
        depth = float(depths[click.view][y, x])
        if depth <= 0:
            raise UserError(f"click {click.view}:{click.x:g},{click.y:g} hits no surface; click where the trained "
                            "scene renders something")
        points.append(cameras[click.view].backproject(np.float64(x), np.float64(y), np.float64(depth)))
    return np.asarray(points, np.float64).reshape(-1, 3)


def connected_to_clicks(means: torch.Tensor, keep: torch.Tensor, points: np.ndarray, reach: float) -> torch.Tensor:
    """``keep`` less the Gaussians in no component that holds the kept Gaussian nearest a clicked point.

    Two kept centres are joined when they lie within ``reach`` times the kept centres' median nearest-neighbour
    spacing. Features trained on 2D masks pick up pieces elsewhere the colour of the object where a mask leaks
    (the fox: pieces of the picture frame and of the wall, 4,238 of 33,128 Gaussians); the outlier removal
    keeps them, being dense, and the decouple stage then took them for the object's base and patched the wall
    over the frame. Apart in space, they are cut here. ``reach`` 0 keeps ``keep``."""
    idx = torch.nonzero(keep).flatten()
    if reach <= 0 or len(idx) < 2:
        return keep.clone()
    pts = means[idx].detach().cpu().double().numpy()
    tree = cKDTree(pts)
    spacing = float(np.median(tree.query(pts, 2)[0][:, 1]))
    pairs = tree.query_pairs(reach * max(spacing, 1e-12), output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
    _, component = connected_components(graph, directed=False)
    clicked = np.unique(component[tree.query(points)[1]])
    out = torch.zeros_like(keep)
    out[idx[torch.from_numpy(np.isin(component, clicked)).to(idx.device)]] = True
    return out


def select_object(cloud: GaussianCloud, model: AffinityModel | torch.Tensor, cameras: list[Camera],
                  clicks: list[Click], config: SegmentConfig, negative: list[Click] = ()) -> Selection:
    """Object Gaussians picked by ``clicks`` (union) minus those closer to a ``negative`` click's feature.

    ``model`` is an :class:`AffinityModel` (similarity + class test) or bare
    features ``[N, D]`` (similarity only).
    """
    if not clicks:
        raise UserError("select the object with at least one click")
    head = model if isinstance(model, AffinityModel) else None
    feats = head.features if head is not None else model
    pos = [clicked_feature(cloud, feats, cameras, c) for c in clicks]
    classes = {int(head.classify(q)) for q in pos} if head is not None else set()
    if len(classes) > 1:
        raise UserError(f"the clicks fall in different classes {sorted(classes)}; click one object")

    def cos(q):
        return torch.nn.functional.cosine_similarity(feats, q[None], dim=-1)

    best_pos = torch.stack([cos(q) for q in pos]).max(0).values
    keep = best_pos >= config.tau
    if head is not None:
        keep &= head.classify(feats) == next(iter(classes))
    for c in negative:
        keep &= cos(clicked_feature(cloud, feats, cameras, c, "negative click")) < best_pos
    matched = int(keep.sum())
    if matched == 0:
        raise UserError(f"no Gaussian matches the click (tau {config.tau}); lower tau or click elsewhere")
    inliers = remove_outliers(cloud.means, keep, config.outlier_k, config.outlier_std_ratio)
    final = connected_to_clicks(cloud.means, inliers, clicked_points(cloud, cameras, clicks), config.connect_reach)
    return Selection(final, matched, matched - int(inliers.sum()), int(inliers.sum()) - int(final.sum()),
                     next(iter(classes)) if classes else None)
