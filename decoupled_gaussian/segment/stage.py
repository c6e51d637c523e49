"""The segment stage as one function: a prepared workspace in, object O and scene S out (paper §4.1.2, §4.2).

Writes the workspace's :class:`~decoupled_gaussian.workspace.SegmentFiles`
(the Gaussians with their affinity features, the selection and its
complement, the class head, projected object masks, the support plane, and
click masks when the labels came from clicks) and a ``segment`` entry in
``report.json``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from .. import log
from ..cameras import Camera, scene_extent, split_views
from ..errors import UserError
from ..gaussians import GaussianCloud
from ..io.atomic import StagedFolder, write_json
from ..io.images import load_images, write_contact_sheet
from ..io.masks import write_masks
from ..io.ply import read_ply, write_ply
from ..render.helpers import camera_tensors
from ..render.rasterize import rasterize
from ..support import SupportPlane, fit_support_plane, support_rim
from ..timing import StepTimer
from ..workspace import SegmentFiles, Workspace
from .config import SegmentConfig
from .features import IGNORE, AffinityModel, smooth_features, train_affinity
from .masks import ClickGrabCut, LabelSource, PlanePrior, SegmentInputs, drop_unlabelled
from .select import Click, Selection, select_object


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


@dataclass
class ObjectSplit:
    """The selection, and the Gaussians on either side of it (both keep their affinity features)."""

    selection: Selection
    clicks: list[Click]
    object: GaussianCloud
    scene: GaussianCloud


@dataclass
class ObjectOnSupport:
    """The support plane, and how the object sits on it."""

    plane: SupportPlane
    object_points: np.ndarray  # [N, 3] float64 object Gaussian centres
    fraction_on_plane: float  # of the object's centres within the plane's RANSAC threshold
    height: float  # the object's extent along gravity


def load_prepared(ws: Workspace, cameras: list[Camera] | None, config: SegmentConfig, device: str) -> SegmentInputs:
    """The prepared Gaussians (without a previous run's affinity features), the cameras and their images."""
    scene_path = ws.prepare.scene_ply
    if not scene_path.exists():
        raise UserError(f"{scene_path}: not found; run dgs prepare on this workspace first")
    if cameras is None:
        cameras = ws.cameras()
    images = load_images(cameras)
    cloud = read_ply(scene_path).to(device)
    cloud.extras.pop("affinity", None)
    return SegmentInputs(cloud, cameras, images, config)


def label_maps(source: LabelSource, inputs: SegmentInputs) -> list[np.ndarray]:
    """The source's label map of every view; click masks with no object in any view are an error."""
    labels = source.label_maps(inputs)
    if isinstance(source, ClickGrabCut) and not any((m > 0).any() for m in labels):
        raise UserError(f"the click masks are empty (written to {source.out_dir}): GrabCut found no object around "
                        "the click; click the object in more places (several --click, e.g. its top, middle and "
                        "base) and the surface and background beside it (--click-negative)")
    return labels


def affinity_features(inputs: SegmentInputs, labels: list[np.ndarray], train: list[int]) -> AffinityModel:
    """ξ_g and ζ fitted to the training views' label maps (§4.1.2), the features smoothed over neighbours."""
    cfg = inputs.config
    model = train_affinity(inputs.cloud, [inputs.cameras[i] for i in train], [labels[i] for i in train], cfg)
    model.features = smooth_features(inputs.cloud.means, model.features, cfg.smooth_k)
    return model


def split_object(inputs: SegmentInputs, model: AffinityModel, source: LabelSource, clicks: list[Click],
                 negatives: list[Click], labels: list[np.ndarray]) -> ObjectSplit:
    """The Gaussians the clicks select (less those the label maps leave out: :func:`drop_unlabelled`), and the
    rest."""
    sel = select_object(inputs.cloud, model, inputs.cameras, clicks, inputs.config, list(negatives))
    if sel.query_class == 0:
        raise UserError(f"the click {clicks[0].view}:{clicks[0].x:g},{clicks[0].y:g} falls in the background class "
                        f"of the {source.name} label maps; check the masks (or click elsewhere)")
    sel.mask = drop_unlabelled(sel.mask, source, inputs, labels, sel.query_class)
    inputs.cloud.extras["affinity"] = model.features
    return ObjectSplit(sel, clicks, inputs.cloud.subset(sel.mask), inputs.cloud.subset(~sel.mask))


def object_on_support(split: ObjectSplit, cameras: list[Camera], config: SegmentConfig, up: np.ndarray | None,
                      source: LabelSource) -> ObjectOnSupport:
    """The contact plane under the object (:func:`fit_scene_support`, near the plane the label source stood the
    object on when it has one), the object's share on it and its height."""
    plane = fit_scene_support(split.object, split.scene, cameras, config, up, getattr(source, "plane", None))
    return _sitting_on(plane, split.object)


def _sitting_on(plane: SupportPlane, obj: GaussianCloud) -> ObjectOnSupport:
    obj_pts = obj.means.detach().cpu().numpy().astype(np.float64)
    on_plane = float((np.abs(plane.distance(obj_pts)) <= plane.threshold).mean())
    height = float((obj_pts @ -plane.gravity).max() - (obj_pts @ -plane.gravity).min())
    return ObjectOnSupport(plane, obj_pts, on_plane, height)


def without_support_rim(inputs: SegmentInputs, split: ObjectSplit,
                        support: ObjectOnSupport) -> tuple[ObjectSplit, ObjectOnSupport]:
    """The split with the selected Gaussians that are the support's (:func:`support_rim`) moved to the scene."""
    cfg = inputs.config
    if cfg.rim_band == 0:
        return split, support
    normals = split.object.extras.get("normals")
    rim = support_rim(support.object_points, support.plane, cfg.rim_band * support.plane.threshold, cfg.base_slab,
                      None if normals is None else normals.detach().cpu().numpy(), cfg.rim_up_deg)
    if not rim.any() or rim.all():
        return split, support
    mask = split.selection.mask.clone()
    mask[torch.nonzero(mask).flatten()[torch.from_numpy(rim).to(mask.device)]] = False
    log.info(f"{int(rim.sum())} selected Gaussians lie on the support outside the object's base (or below it): "
             "they go to the scene")
    selection = replace(split.selection, mask=mask, support_rim=int(rim.sum()))
    split = ObjectSplit(selection, split.clicks, inputs.cloud.subset(mask), inputs.cloud.subset(~mask))
    return split, _sitting_on(support.plane, split.object)


def write_outputs(out: SegmentFiles, inputs: SegmentInputs, model: AffinityModel, split: ObjectSplit,
                  support: ObjectOnSupport) -> list[np.ndarray]:
    """Every file of :class:`SegmentFiles`; returns the projected masks M_O^proj it wrote.

    object.ply, what a rerun takes as "segmented", goes last: a failed segment leaves no half of its outputs
    for the next stage to pick up.
    """
    plane, obj_pts = support.plane, support.object_points
    write_ply(out.features_ply, inputs.cloud)
    write_ply(out.scene_ply, split.scene)
    write_json(out.head, model.head_json())
    masks = [projected_mask(split.object, cam, inputs.config.mask_threshold)
             for cam in log.track(inputs.cameras, "projected masks")]
    write_masks(out.masks, inputs.cameras, masks)
    write_contact_sheet(out.contact_sheet, *mask_overlays(inputs.images, masks))
    write_json(out.support_json, {
        "plane": {"normal": plane.normal.tolist(), "offset": plane.offset},
        "gravity": plane.gravity.tolist(), "gravity_source": plane.gravity_source,
        "object_bbox": {"min": obj_pts.min(0).tolist(), "max": obj_pts.max(0).tolist()},
        "object_height_along_gravity": support.height, "object_fraction_on_plane": support.fraction_on_plane,
        "ransac": {"inliers": int(len(plane.inliers)), "candidates": plane.candidates,
                   "threshold": plane.threshold},
    })
    write_ply(out.object_ply, split.object)
    return masks


def segment(workspace: str | Path, source: LabelSource, config: SegmentConfig, clicks: list[Click] | None = None,
            negatives: list[Click] = (), up: np.ndarray | None = None, device: str = "cpu",
            cameras: list[Camera] | None = None) -> SegmentResult:
    """Split a prepared workspace into object and scene Gaussians and find the support plane.

    ``clicks`` pick the object (an interior pixel of the label maps' largest
    object when omitted); ``cameras`` may be given when the caller already
    loaded them from the workspace (clicks index into them).
    """
    config.validate()
    clock = StepTimer()
    ws = Workspace(workspace, writable=True)
    staged = StagedFolder(ws.segment.dir)  # this run's outputs, click masks included, appear when it completes
    if isinstance(source, ClickGrabCut) and source.out_dir == ws.segment.click_masks:
        source = replace(source, out_dir=SegmentFiles(staged.path).click_masks)
    inputs = load_prepared(ws, cameras, config, device)
    torch.manual_seed(config.seed)
    clock.lap("load")
    labels = label_maps(source, inputs)
    clock.lap("labels")
    train, test = split_views(inputs.cameras, config.test_every)
    model = affinity_features(inputs, labels, train)
    clock.lap("features")
    split = split_object(inputs, model, source, list(clicks) if clicks else [auto_click(labels, train)], negatives,
                         labels)
    clock.lap("select")
    # the support is checked before anything is written
    support = object_on_support(split, inputs.cameras, config, up, source)
    split, support = without_support_rim(inputs, split, support)
    clock.lap("support")
    masks = write_outputs(SegmentFiles(staged.path), inputs, model, split, support)
    clock.lap("write")
    label_iou = {name: _mean_iou(masks, labels, split.selection.query_class, idx)
                 for name, idx in (("train", train), ("heldout", test))}
    metrics = _metrics(ws.segment, source, inputs.cloud, model, split, support, label_iou, negatives)
    ws.publish_stage(staged, "segment", config.to_json(), {**clock.timings, "total_s": clock.total()}, metrics)
    return SegmentResult(ws.segment.object_ply, ws.segment.scene_ply, support.plane, split.selection, split.clicks,
                         metrics)


def _metrics(out: SegmentFiles, source: LabelSource, cloud: GaussianCloud, model: AffinityModel, split: ObjectSplit,
             support: ObjectOnSupport, label_iou: dict[str, float | None], negatives: list[Click]) -> dict:
    """The stage's counts and checks, for its report."""
    sel, plane = split.selection, support.plane
    return {
        "label_source": source.name, "gaussians": len(cloud), "object_gaussians": len(split.object),
        "matched_gaussians": sel.matched, "outliers_removed": sel.outliers, "support_rim_removed": sel.support_rim,
        "query_class": sel.query_class,
        "classes": model.num_classes, "final_feature_loss": model.final_loss,
        "mask_iou_vs_labels_train": label_iou["train"], "mask_iou_vs_labels_heldout": label_iou["heldout"],
        "plane_normal": plane.normal.tolist(), "gravity": plane.gravity.tolist(),
        "plane_inliers": int(len(plane.inliers)), "object_fraction_on_plane": support.fraction_on_plane,
        "clicks": [[c.view, c.x, c.y] for c in split.clicks],
        "negative_clicks": [[c.view, c.x, c.y] for c in negatives],
        "outputs": {p.name: str(p) for p in (out.object_ply, out.scene_ply, out.features_ply, out.head, out.masks,
                                             out.support_json, out.contact_sheet)},
    }


def mask_overlays(images: list[torch.Tensor], masks: list[np.ndarray],
                  views: int = 8) -> tuple[list[np.ndarray], list[str]]:
    """Up to ``views`` evenly spaced views (RGB uint8) with the projected mask tinted red and outlined in cyan,
    and their view numbers: the contact sheet's tiles and labels."""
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
                      up: np.ndarray | None, prior: PlanePrior | None = None) -> SupportPlane:
    """The RANSAC contact plane among the visible scene Gaussians near the object (near ``prior`` when given)."""
    solid = (scene.opacities >= config.min_plane_opacity).cpu().numpy()
    scene_pts = scene.means.detach().cpu().numpy().astype(np.float64)[solid]
    centres = np.stack([c.center for c in cameras])
    band = None if prior is None else (prior.normal, prior.offset, prior.tolerance)
    return fit_support_plane(scene_pts, obj.means.detach().cpu().numpy().astype(np.float64), centres,
                             scene_extent(cameras), config, up, band)


def _mean_iou(masks: list[np.ndarray], labels: list[np.ndarray], cls: int | None, views: list[int]) -> float | None:
    """Mean IoU of projected masks against the source's label maps (its own labels, not ground truth)."""
    if cls is None or not views:
        return None
    scores = [iou(masks[i], labels[i] == cls, labels[i] != IGNORE) for i in views if (labels[i] != IGNORE).any()]
    return float(np.mean(scores)) if scores else None
