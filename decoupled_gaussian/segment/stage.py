"""The segment stage as one function: a prepared workspace in, object O and scene S out (paper §4.1.2, §4.2).

Writes the workspace's :class:`~decoupled_gaussian.workspace.SegmentFiles`
(the Gaussians with their affinity features, the selection and its
complement, the class head, projected object masks, the support plane, and
click masks when the labels came from clicks) and a ``segment`` entry in
``report.json``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .. import log
from ..cameras import Camera, scene_extent, split_views
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..io.atomic import write_json
from ..io.images import load_images, write_contact_sheet
from ..io.ply import read_ply, write_ply
from ..render.helpers import camera_tensors
from ..render.rasterize import rasterize
from ..workspace import Workspace
from .config import SegmentConfig
from .features import IGNORE, smooth_features, train_affinity
from .masks import ClickGrabCut, LabelSource, SegmentInputs, drop_unlabelled, write_masks
from .select import Click, Selection, select_object
from .support import SupportPlane, fit_support_plane


@dataclass
class SegmentResult:
    object_ply: Path
    scene_ply: Path
    support: SupportPlane
    selection: Selection
    clicks: list[Click]
    metrics: dict


def auto_click(labels: list[np.ndarray], views: list[int]) -> Click:
    """Without a click, the most interior pixel of the largest object label in the first view showing one."""
    import cv2

    for i in views:
        lab = labels[i]
        objects, counts = np.unique(lab[lab > 0], return_counts=True)
        if len(objects):
            inside = (lab == objects[counts.argmax()]).astype(np.uint8)
            dist = cv2.distanceTransform(np.pad(inside, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
            y, x = np.unravel_index(int(dist.argmax()), dist.shape)
            return Click(i, x + 0.5, y + 0.5)
    raise UserError("the label maps show no object in any training view; pass --click VIEW:X,Y")


def projected_mask(obj: GaussianCloud, cam: Camera, threshold: float) -> np.ndarray:
    """M_O^proj of one view: accumulated opacity of the object Gaussians alone > ``threshold``."""
    viewmat, K, w, h = camera_tensors(cam, obj.device)
    with torch.no_grad():
        _, alpha, _ = rasterize(obj.means, obj.quats, obj.scales, obj.opacities,
                                torch.ones(len(obj), 1, device=obj.device), viewmat, K, w, h)
    return alpha[..., 0].cpu().numpy() > threshold


def iou(a: np.ndarray, b: np.ndarray, valid: np.ndarray | None = None) -> float:
    if valid is not None:
        a, b = a[valid], b[valid]
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def segment(workspace: str | Path, source: LabelSource, config: SegmentConfig, clicks: list[Click] | None = None,
            negatives: list[Click] = (), up: np.ndarray | None = None, device: str = "cpu",
            cameras: list[Camera] | None = None) -> SegmentResult:
    """Split a prepared workspace into object and scene Gaussians and find the support plane.

    ``clicks`` pick the object (an interior pixel of the label maps' largest
    object when omitted); ``cameras`` may be given when the caller already
    loaded them from the workspace (clicks index into them).
    """
    config.validate()
    t0 = time.time()
    ws = Workspace(workspace)
    scene_path = ws.prepare.scene_ply
    if not scene_path.exists():
        raise UserError(f"{scene_path}: not found; run dgs prepare on this workspace first")
    if cameras is None:
        cameras = ws.cameras()
    images = load_images(cameras)
    cloud = read_ply(scene_path).to(device)
    cloud.extras.pop("affinity", None)
    torch.manual_seed(config.seed)
    timings = {"load_s": time.time() - t0}

    t = time.time()
    labels = source.label_maps(SegmentInputs(cloud, cameras, images, config))
    timings["labels_s"] = time.time() - t
    if isinstance(source, ClickGrabCut) and not any((m > 0).any() for m in labels):
        raise UserError(f"the click masks are empty (written to {source.out_dir}): GrabCut found no object around "
                        "the click; click the object in more places (several --click, e.g. its top, middle and "
                        "base) and the surface and background beside it (--click-negative)")
    train, test = split_views(cameras, config.test_every)
    t = time.time()
    model = train_affinity(cloud, [cameras[i] for i in train], [labels[i] for i in train], config)
    model.features = smooth_features(cloud.means, model.features, config.smooth_k)
    timings["features_s"] = time.time() - t

    t = time.time()
    clicks = list(clicks) if clicks else [auto_click(labels, train)]
    sel = select_object(cloud, model, cameras, clicks, config, list(negatives))
    sel.mask = drop_unlabelled(sel.mask, source)
    if sel.query_class == 0:
        raise UserError(f"the click {clicks[0].view}:{clicks[0].x:g},{clicks[0].y:g} falls in the background class "
                        f"of the {source.name} label maps; check the masks (or click elsewhere)")
    cloud.extras["affinity"] = model.features
    obj, scene = cloud.subset(sel.mask), cloud.subset(~sel.mask)
    timings["select_s"] = time.time() - t

    # the support is checked before anything is written, and object.ply (what a rerun takes as "segmented")
    # goes last: a failed segment leaves no half of its outputs for the next stage to pick up
    t = time.time()
    support = fit_scene_support(obj, scene, cameras, config, up)
    obj_pts = obj.means.detach().cpu().numpy().astype(np.float64)
    on_plane = float((np.abs(support.distance(obj_pts)) <= support.threshold).mean())
    height = float((obj_pts @ -support.gravity).max() - (obj_pts @ -support.gravity).min())
    timings["support_s"] = time.time() - t

    t = time.time()
    out = ws.segment
    write_ply(out.features_ply, cloud)
    write_ply(out.scene_ply, scene)
    write_json(out.head, model.head_json())
    masks = [projected_mask(obj, cam, config.mask_threshold) for cam in log.track(cameras, "projected masks")]
    write_masks(out.masks, cameras, masks)
    write_contact_sheet(out.contact_sheet, *mask_overlays(images, masks))
    write_json(out.support_json, {
        "plane": {"normal": support.normal.tolist(), "offset": support.offset},
        "gravity": support.gravity.tolist(), "gravity_source": support.gravity_source,
        "object_bbox": {"min": obj_pts.min(0).tolist(), "max": obj_pts.max(0).tolist()},
        "object_height_along_gravity": height, "object_fraction_on_plane": on_plane,
        "ransac": {"inliers": int(len(support.inliers)), "candidates": support.candidates,
                   "threshold": support.threshold},
    })
    write_ply(out.object_ply, obj)
    timings["write_s"] = time.time() - t

    q = sel.query_class
    label_iou = {name: _mean_iou(masks, labels, q, idx) for name, idx in (("train", train), ("heldout", test))}
    metrics = {
        "label_source": source.name, "gaussians": len(cloud), "object_gaussians": len(obj),
        "matched_gaussians": sel.matched, "outliers_removed": sel.outliers, "query_class": q,
        "classes": model.num_classes, "final_feature_loss": model.final_loss,
        "mask_iou_vs_labels_train": label_iou["train"], "mask_iou_vs_labels_heldout": label_iou["heldout"],
        "plane_normal": support.normal.tolist(), "gravity": support.gravity.tolist(),
        "plane_inliers": int(len(support.inliers)), "object_fraction_on_plane": on_plane,
        "clicks": [[c.view, c.x, c.y] for c in clicks], "negative_clicks": [[c.view, c.x, c.y] for c in negatives],
        "outputs": {p.name: str(p) for p in (out.object_ply, out.scene_ply, out.features_ply, out.head, out.masks,
                                             out.support_json, out.contact_sheet)},
    }
    timings["total_s"] = time.time() - t0
    ws.append_report("segment", config.to_json(), timings, metrics)
    return SegmentResult(out.object_ply, out.scene_ply, support, sel, clicks, metrics)


def mask_overlays(images: list[torch.Tensor], masks: list[np.ndarray],
                  views: int = 8) -> tuple[list[np.ndarray], list[str]]:
    """Up to ``views`` evenly spaced views (RGB uint8) with the projected mask tinted red and outlined in cyan,
    and their view numbers: the contact sheet's tiles and labels."""
    import cv2

    pick = np.unique(np.linspace(0, len(images) - 1, min(views, len(images))).round().astype(int))
    tiles = []
    for i in pick:
        img = (images[i].cpu().numpy().clip(0, 1) * 255).astype(np.uint8)
        m = masks[i].astype(np.uint8)
        img[m > 0] = (0.5 * img[m > 0] + 0.5 * np.array([255, 0, 0])).astype(np.uint8)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, (0, 255, 255), 1)
        tiles.append(img)
    return tiles, [str(i) for i in pick]


def fit_scene_support(obj: GaussianCloud, scene: GaussianCloud, cameras: list[Camera], config: SegmentConfig,
                      up: np.ndarray | None) -> SupportPlane:
    """The RANSAC contact plane among the visible scene Gaussians near the object."""
    solid = (scene.opacities >= config.min_plane_opacity).cpu().numpy()
    scene_pts = scene.means.detach().cpu().numpy().astype(np.float64)[solid]
    centres = np.stack([c.center for c in cameras])
    return fit_support_plane(scene_pts, obj.means.detach().cpu().numpy().astype(np.float64), centres,
                             scene_extent(cameras), config, up)


def _mean_iou(masks: list[np.ndarray], labels: list[np.ndarray], cls: int | None, views: list[int]) -> float | None:
    """Mean IoU of projected masks against the source's label maps (its own labels, not ground truth)."""
    if cls is None or not views:
        return None
    scores = [iou(masks[i], labels[i] == cls, labels[i] != IGNORE) for i in views if (labels[i] != IGNORE).any()]
    return float(np.mean(scores)) if scores else None
